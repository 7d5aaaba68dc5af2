//! An input image (PNG, JPEG or PNM, told by content) as bytes in memory,
//! then read as the network's input reads it: through an `ImageView` and
//! the preview's downscaling.
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_core::image_io::parse_rgb;
use s2m2_core::input::{ImageView, downscale};
use s2m2_fuzz::Budget;

/// The image crate's default decoding limit (512 MiB) plus the RGB copy.
const BUDGET: Budget = Budget {
    per_byte: 0,
    fixed: 1100 << 20,
};

fuzz_target!(|data: &[u8]| {
    let Ok(img) = BUDGET.check(data.len(), || parse_rgb(data)) else {
        return;
    };
    assert_eq!(img.data.len(), 3 * img.width * img.height);
    let view = ImageView::from(&img);
    if img.width > 0 && img.height > 0 {
        assert!(view.check().is_ok());
        if img.width * img.height <= 1 << 20 {
            let small = downscale(view, 4).expect("a checked view downscales");
            assert_eq!(small.width, img.width.div_ceil(4));
            assert_eq!(small.height, img.height.div_ceil(4));
        }
    } else {
        assert!(view.check().is_err());
    }
});
