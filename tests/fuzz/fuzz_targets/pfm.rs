//! A PFM disparity map (Middlebury's format) as bytes in memory.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_fuzz::Budget;

/// The map holds at most one f32 per 4 data bytes.
const BUDGET: Budget = Budget {
    per_byte: 2,
    fixed: 64 << 10,
};

fuzz_target!(|data: &[u8]| {
    let parsed = BUDGET.check(data.len(), || s2m2_core::image_io::parse_pfm(data));
    if let Ok(map) = parsed {
        assert!(map.width > 0 && map.height > 0);
        assert_eq!(map.data.len(), map.width * map.height);
    }
});
