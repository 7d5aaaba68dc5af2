//! A 16-bit disparity or probability PNG (KITTI encoding) as bytes in
//! memory; the first byte picks the kind, the rest is the file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_core::image_io::{Png16Kind, parse_png16};
use s2m2_fuzz::Budget;

/// The image crate's default decoding limit (512 MiB) plus the f32 map
/// (twice the 16-bit samples).
const BUDGET: Budget = Budget {
    per_byte: 0,
    fixed: 1600 << 20,
};

fuzz_target!(|data: &[u8]| {
    let Some((&kind, file)) = data.split_first() else {
        return;
    };
    let kind = if kind & 1 == 0 {
        Png16Kind::Disparity
    } else {
        Png16Kind::Probability
    };
    let parsed = BUDGET.check(file.len(), || parse_png16(file, kind));
    if let Ok(map) = parsed {
        assert_eq!(map.data.len(), map.width * map.height);
    }
});
