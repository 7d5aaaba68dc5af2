//! The input is the `data.pkl` of an otherwise valid archive (a few small
//! storages of every float dtype, keys "0" to "4"): the mutations go to the
//! pickle interpreter and the tensor checks, not to the zip structure.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_fuzz::{Budget, archive_around, check_tensors};

/// Per byte of pickle: the interpreter's stack, memo and containers are
/// linear in the pickle's length.
const BUDGET: Budget = Budget {
    per_byte: 64,
    fixed: 1 << 20,
};

fuzz_target!(|pickle: &[u8]| {
    let archive = archive_around(pickle);
    let loaded = BUDGET.check(pickle.len(), || {
        s2m2_core::checkpoint::load_tensors_from_bytes(&archive)
    });
    if let Ok(map) = loaded {
        check_tensors(&map);
    }
});
