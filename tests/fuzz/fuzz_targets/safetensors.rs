//! A `.safetensors` checkpoint as bytes in memory (the loader tells the
//! format by content, so this target's seeds are what make it safetensors).
//! Same checks as `pth`.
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
