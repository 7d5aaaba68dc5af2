//! The daemon's TOML configuration, parsed and validated as `s2m2d
//! --config` does; a configuration that validates must give usable limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_daemon::DaemonConfig;
use s2m2_fuzz::Budget;

const BUDGET: Budget = Budget {
    per_byte: 256,
    fixed: 4 << 20,
};

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    let Ok(config) = BUDGET.check(data.len(), || DaemonConfig::from_toml_str(text)) else {
        return;
    };
    assert_eq!(
        config.memory_budget_bytes().is_some(),
        !config.memory_budget.trim().is_empty(),
        "a validated memory_budget parses"
    );
    let limits = config.limits();
    assert_eq!(limits.max_width, config.max_frame_width);
    assert_eq!(limits.max_height, config.max_frame_height);
    assert!(config.in_progress_limit() >= 1);
    let _ = config.housekeeping_interval();
    // Validation is idempotent, and applying no overrides changes nothing.
    assert!(config.validate().is_ok());
    let mut again = config.clone();
    assert!(again.apply_overrides(&Default::default()).is_ok());
    assert_eq!(again, config);
});
