//! A `.pth` checkpoint (zip + pickle + raw storages), as bytes in memory.
//! Any input: an error or a consistent tensor map, never a panic, and never
//! more live heap than 8 bytes per input byte plus 1 MiB (see tests/README.md).
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_fuzz::{Budget, check_tensors};

const BUDGET: Budget = Budget {
    per_byte: 8,
    fixed: 1 << 20,
};

fuzz_target!(|data: &[u8]| {
    let loaded = BUDGET.check(data.len(), || {
        s2m2_core::checkpoint::load_tensors_from_bytes(data)
    });
    if let Ok(map) = loaded {
        check_tensors(&map);
    }
});
