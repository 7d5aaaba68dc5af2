//! A request as the daemon receives it: the 80-byte header, the payload's
//! length and the daemon's limits, all from the input. Whatever it holds,
//! `validate_request` answers an error with a reason code or a layout whose
//! every row lies inside the payload with no byte shared by the two images —
//! checked here independently of the validator — and that layout reads
//! through `ImageView` and the preview's downscaling without a panic.
//!
//! Input: bytes 0..80 the header (zero-padded when shorter), 80..88 the
//! payload length (u64 LE), then the limits: max width and height (u16 LE
//! each, 0 = 2448 and 2048), the daemon's budget in MiB (u16 LE, 0 = none)
//! and whether the network is served (a byte, odd = yes; absent = yes).
#![no_main]

use libfuzzer_sys::fuzz_target;
use s2m2_core::input::{ImageView, PixelOrder, downscale};
use s2m2_fuzz::Budget;
use s2m2_schemas::{
    Eye, FrameLayout, Limits, Outputs, PixelFormat, REQUEST_HEADER_SIZE, RequestHeader, response_layout,
    validate_request,
};

/// Payloads up to this size are materialised to read every row through the
/// layout; larger ones are checked by arithmetic only.
const READ_LIMIT: usize = 1 << 20;

const BUDGET: Budget = Budget {
    per_byte: 0,
    fixed: 1 << 20,
};

fn le<const N: usize>(bytes: &[u8], at: usize) -> Option<[u8; N]> {
    bytes.get(at..at + N)?.try_into().ok()
}

fuzz_target!(|data: &[u8]| {
    let mut raw = [0u8; REQUEST_HEADER_SIZE];
    let n = data.len().min(REQUEST_HEADER_SIZE);
    raw[..n].copy_from_slice(&data[..n]);
    let header: RequestHeader = bytemuck::pod_read_unaligned(&raw);
    let payload_len = le::<8>(data, 80).map_or(0, u64::from_le_bytes);
    let Ok(payload_len) = usize::try_from(payload_len) else {
        return;
    };
    let side = |at, default| match le::<2>(data, at).map(u16::from_le_bytes) {
        None | Some(0) => default,
        Some(v) => u32::from(v),
    };
    let mut limits = Limits::for_max_frame(side(88, 2448), side(90, 2048));
    limits.max_memory_budget = le::<2>(data, 92)
        .map(u16::from_le_bytes)
        .filter(|&m| m != 0)
        .map(|m| u64::from(m) << 20);
    limits.network = data.get(94).is_none_or(|b| b & 1 == 1);

    let validated = BUDGET.check(data.len(), || {
        validate_request(&header, payload_len, &limits)
    });
    match validated {
        Err(e) => {
            let _ = e.reason();
            let _ = e.to_string();
        }
        Ok(layout) => check_layout(&header, &layout, payload_len, &limits),
    }
});

fn check_layout(h: &RequestHeader, l: &FrameLayout, payload_len: usize, limits: &Limits) {
    assert_eq!((l.width, l.height), (h.width, h.height));
    assert!(l.width >= 1 && l.height >= 1);
    assert!(l.width <= limits.max_width && l.height <= limits.max_height);
    assert!(payload_len <= limits.max_payload_bytes);
    assert_eq!(l.stride, h.row_stride as usize);
    assert_eq!(l.format, h.pixel_format().expect("validated format"));
    // Depth needs a rig; below version 5 there is neither.
    if l.options.outputs.contains(Outputs::DEPTH) {
        assert!(l.options.rig.is_some() && h.version >= 5);
    }
    let (stride, rb, height) = (
        l.stride as u128,
        l.row_bytes() as u128,
        u128::from(l.height),
    );
    assert!(rb >= 1 && rb <= stride);
    for off in [l.left_offset, l.right_offset] {
        let end = off as u128 + stride * (height - 1) + rb;
        assert!(
            end <= payload_len as u128,
            "an image ends at {end}, past {payload_len}"
        );
    }
    // No byte in a row of both images: brute force over row pairs for
    // short frames, the two nearest rows otherwise.
    let (a, b) = (l.left_offset as u128, l.right_offset as u128);
    let (lo, hi) = if a <= b { (a, b) } else { (b, a) };
    let disjoint = |i: u128, j: u128| {
        let (x, y) = (lo + i * stride, hi + j * stride);
        x + rb <= y || y + rb <= x
    };
    if height <= 48 {
        for i in 0..height {
            for j in 0..height {
                assert!(disjoint(i, j), "rows {i} and {j} of the two images overlap");
            }
        }
    } else {
        // Row i of the lower image against row 0 of the upper one is the
        // general case (shift both by j); only i near (hi - lo) / stride
        // can come close.
        let q = (hi - lo) / stride;
        for i in [q.saturating_sub(1), q, q + 1] {
            if i < height {
                assert!(
                    disjoint(i, 0),
                    "row {i} of the lower image meets the upper one"
                );
            }
        }
    }
    let _ = response_layout(l.width, l.height, l.options.outputs);
    assert!(l.options.disparity_range.min < l.options.disparity_range.max);

    if payload_len <= READ_LIMIT {
        let payload = vec![0x5au8; payload_len];
        for eye in [Eye::Left, Eye::Right] {
            for y in [0, l.height / 2, l.height - 1] {
                let row = l
                    .row(&payload, eye, y)
                    .expect("a validated row is inside the payload");
                assert_eq!(row.len(), l.row_bytes());
            }
            assert!(l.row(&payload, eye, l.height).is_none());
            let view = ImageView {
                width: l.width as usize,
                height: l.height as usize,
                row_stride: l.stride,
                format: match l.format {
                    PixelFormat::Rgb8 => PixelOrder::Rgb,
                    PixelFormat::Bgr8 => PixelOrder::Bgr,
                    PixelFormat::Gray8 => PixelOrder::Gray,
                },
                data: &payload[l.offset(eye)..],
            };
            view.check().expect("a validated image is a valid view");
            if l.width as usize * l.height as usize <= 1 << 16 {
                let small = downscale(view, l.options.preview_scale as usize)
                    .expect("a checked view downscales");
                assert_eq!(small.data.len(), 3 * small.width * small.height);
            }
        }
    }
}
