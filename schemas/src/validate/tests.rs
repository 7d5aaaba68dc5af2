use proptest::prelude::*;

use super::*;
use crate::ResponseHeader;

const LIMITS: Limits = Limits {
    max_width: 2448,
    max_height: 2048,
    max_payload_bytes: 64 << 20,
    max_memory_budget: None,
};

/// [`LIMITS`] with a daemon budget of 1 GiB.
const BUDGETED: Limits = Limits {
    max_memory_budget: Some(1 << 30),
    ..LIMITS
};

/// 8×4 RGB8, packed rows (stride 24), left at 0, right right after it (96).
fn valid() -> (RequestHeader, usize) {
    let h = RequestHeader {
        request_id: 1,
        width: 8,
        height: 4,
        row_stride: 24,
        pixel_format: PixelFormat::Rgb8 as u32,
        left_offset: 0,
        right_offset: 96,
        ..RequestHeader::default()
    };
    (h, 192)
}

fn reason_of(h: &RequestHeader, len: usize) -> Reason {
    validate_request(h, len, &LIMITS).unwrap_err().reason()
}

#[test]
fn a_valid_request_passes() {
    let (h, len) = valid();
    let f = validate_request(&h, len, &LIMITS).unwrap();
    assert_eq!(
        (f.width, f.height, f.stride, f.format),
        (8, 4, 24, PixelFormat::Rgb8)
    );
    assert_eq!((f.left_offset, f.right_offset), (0, 96));
    assert_eq!(f.row_bytes(), 24);
    assert_eq!(
        f.options,
        RequestOptions {
            outputs: Outputs::ALL,
            preview: false,
            allow_negative_disparity: false,
            refinement_iterations: None,
            tiling_strips: None,
            memory_budget: None,
            preview_scale: 4,
        }
    );
    let payload: Vec<u8> = (0..len as u32).map(|i| i as u8).collect();
    assert_eq!(f.row(&payload, Eye::Left, 0), Some(&payload[0..24]));
    assert_eq!(f.row(&payload, Eye::Right, 3), Some(&payload[168..192]));
    assert_eq!(f.row(&payload, Eye::Right, 4), None);
    assert_eq!(f.row(&payload[..100], Eye::Right, 0), None);
}

#[test]
fn options_are_decoded() {
    let (mut h, len) = valid();
    h.outputs = 1 | 4;
    h.preview = 1;
    h.allow_negative_disparity = 1;
    h.refinement_iterations = 0;
    h.tiling = MAX_TILING_STRIPS;
    h.memory_budget_mib = 1;
    h.preview_scale = 2;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!(o.memory_budget, Some(1 << 20));
    assert_eq!(o.preview_scale, 2);
    assert_eq!(o.outputs, Outputs::DISPARITY | Outputs::OCCLUSION);
    assert!(o.preview && o.allow_negative_disparity);
    assert_eq!(o.refinement_iterations, Some(0));
    assert_eq!(o.tiling_strips, Some(MAX_TILING_STRIPS));
    h.refinement_iterations = 3;
    h.tiling = 1;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!(
        (o.refinement_iterations, o.tiling_strips),
        (Some(3), Some(1))
    );
    h.preview_scale = 4;
    h.memory_budget_mib = 0;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!((o.preview_scale, o.memory_budget), (4, None));
    h.preview_scale = 0;
    h.preview = 0;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!((o.preview, o.preview_scale), (false, PREVIEW_SCALE_DEFAULT));
}

#[test]
fn memory_budget_against_the_daemon_budget() {
    let (mut h, len) = valid();
    // No daemon budget: any request budget, up to u32::MAX MiB, is accepted.
    h.memory_budget_mib = u32::MAX;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!(o.memory_budget, Some(u64::from(u32::MAX) << 20));
    // A daemon budget of 1 GiB: 1024 MiB fits exactly, 1025 does not.
    h.memory_budget_mib = 1024;
    let o = validate_request(&h, len, &BUDGETED).unwrap().options;
    assert_eq!(o.memory_budget, Some(1 << 30));
    h.memory_budget_mib = 1025;
    let e = validate_request(&h, len, &BUDGETED).unwrap_err();
    assert_eq!(
        e,
        RequestError::BudgetAboveLimit {
            mib: 1025,
            bytes: 1025 << 20,
            max: 1 << 30
        }
    );
    assert_eq!(e.reason(), Reason::BudgetAboveLimit);
    assert!(e.to_string().contains("1025"), "{e}");
    h.memory_budget_mib = u32::MAX;
    assert_eq!(
        validate_request(&h, len, &BUDGETED).unwrap_err().reason(),
        Reason::BudgetAboveLimit
    );
    // 0 = the daemon's budget, whatever it is.
    h.memory_budget_mib = 0;
    let o = validate_request(&h, len, &BUDGETED).unwrap().options;
    assert_eq!(o.memory_budget, None);
    // A daemon budget that is not a whole number of MiB.
    let odd = Limits {
        max_memory_budget: Some((3 << 20) - 1),
        ..LIMITS
    };
    h.memory_budget_mib = 2;
    assert!(validate_request(&h, len, &odd).is_ok());
    h.memory_budget_mib = 3;
    assert_eq!(
        validate_request(&h, len, &odd).unwrap_err().reason(),
        Reason::BudgetAboveLimit
    );
    // Bad option bytes are reported before the budget.
    h.memory_budget_mib = 4096;
    h.preview_scale = 3;
    assert_eq!(
        validate_request(&h, len, &BUDGETED).unwrap_err(),
        RequestError::BadPreviewScale { value: 3 }
    );
}

#[test]
fn budget_too_small_is_not_decided_here() {
    // However small, a request budget is the planner's to judge.
    let (mut h, len) = valid();
    h.memory_budget_mib = 1;
    assert!(validate_request(&h, len, &BUDGETED).is_ok());
    let tiny = Limits {
        max_memory_budget: Some(1),
        ..LIMITS
    };
    h.memory_budget_mib = 0;
    assert!(validate_request(&h, len, &tiny).is_ok());
}

#[test]
fn gray_and_bgr_use_their_pixel_size() {
    let (mut h, _) = valid();
    h.pixel_format = PixelFormat::Gray8 as u32;
    h.row_stride = 8;
    h.right_offset = 32;
    assert_eq!(validate_request(&h, 64, &LIMITS).unwrap().row_bytes(), 8);
    assert_eq!(reason_of(&h, 63), Reason::PayloadTooShort);
    h.pixel_format = PixelFormat::Bgr8 as u32;
    assert_eq!(reason_of(&h, 64), Reason::StrideTooSmall);
}

#[test]
fn bad_magic() {
    let (mut h, len) = valid();
    h.magic = u32::from_le_bytes(*b"S2M3");
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(e.reason(), Reason::BadMagic);
    assert!(e.to_string().contains("0x334d3253"), "{e}");
}

#[test]
fn bad_version() {
    let (mut h, len) = valid();
    h.version = PROTOCOL_VERSION + 1;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(
        e,
        RequestError::BadVersion {
            found: PROTOCOL_VERSION + 1,
            expected: PROTOCOL_VERSION
        }
    );
    assert_eq!(e.reason(), Reason::BadVersion);
}

#[test]
fn zero_size() {
    let (mut h, len) = valid();
    h.width = 0;
    assert_eq!(reason_of(&h, len), Reason::ZeroSize);
    let (mut h, len) = valid();
    h.height = 0;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(e.reason(), Reason::ZeroSize);
    assert!(e.to_string().contains("8x0"), "{e}");
}

#[test]
fn unknown_pixel_format() {
    for bad in [0, 4, u32::MAX] {
        let (mut h, len) = valid();
        h.pixel_format = bad;
        let e = validate_request(&h, len, &LIMITS).unwrap_err();
        assert_eq!(e, RequestError::UnknownPixelFormat { value: bad });
        assert_eq!(e.reason(), Reason::UnknownPixelFormat);
    }
}

#[test]
fn frame_too_large() {
    let small = Limits {
        max_width: 7,
        max_height: 4,
        max_payload_bytes: 1 << 20,
        max_memory_budget: None,
    };
    let (h, len) = valid();
    let e = validate_request(&h, len, &small).unwrap_err();
    assert_eq!(e.reason(), Reason::FrameTooLarge);
    assert!(
        e.to_string().contains("8x4") && e.to_string().contains("7x4"),
        "{e}"
    );
    let short = Limits {
        max_width: 8,
        max_height: 3,
        ..small
    };
    assert_eq!(
        validate_request(&h, len, &short).unwrap_err().reason(),
        Reason::FrameTooLarge
    );
    let tiny_payload = Limits {
        max_width: 8,
        max_height: 4,
        max_payload_bytes: len - 1,
        max_memory_budget: None,
    };
    let e = validate_request(&h, len, &tiny_payload).unwrap_err();
    assert_eq!(e, RequestError::PayloadTooLarge { len, max: len - 1 });
    assert_eq!(e.reason(), Reason::FrameTooLarge);
    let exact = Limits {
        max_width: 8,
        max_height: 4,
        max_payload_bytes: len,
        max_memory_budget: None,
    };
    assert!(validate_request(&h, len, &exact).is_ok());
}

#[test]
fn stride_too_small() {
    let (mut h, len) = valid();
    h.row_stride = 23;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(
        e,
        RequestError::StrideTooSmall {
            stride: 23,
            min: 24
        }
    );
    assert_eq!(e.reason(), Reason::StrideTooSmall);
}

#[test]
fn offset_out_of_range() {
    let (mut h, len) = valid();
    h.right_offset = len as u64;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(
        e,
        RequestError::OffsetOutOfRange {
            eye: Eye::Right,
            offset: len as u64,
            payload_len: len
        }
    );
    assert_eq!(e.reason(), Reason::OffsetOutOfRange);
    let (mut h, len) = valid();
    h.left_offset = u64::MAX;
    assert_eq!(reason_of(&h, len), Reason::OffsetOutOfRange);
    let (h, _) = valid();
    assert_eq!(reason_of(&h, 0), Reason::OffsetOutOfRange);
}

#[test]
fn payload_too_short() {
    let (h, len) = valid();
    let e = validate_request(&h, len - 1, &LIMITS).unwrap_err();
    assert_eq!(
        e,
        RequestError::PayloadTooShort {
            eye: Eye::Right,
            offset: 96,
            extent: 96,
            payload_len: len - 1
        }
    );
    assert_eq!(e.reason(), Reason::PayloadTooShort);
    // A padded stride counts for every row but the last.
    let (mut h, _) = valid();
    h.row_stride = 32;
    h.right_offset = 128;
    assert!(validate_request(&h, 128 + 3 * 32 + 24, &LIMITS).is_ok());
    assert_eq!(reason_of(&h, 128 + 3 * 32 + 23), Reason::PayloadTooShort);
}

#[test]
fn extent_overflow_is_payload_too_short() {
    let huge = Limits {
        max_width: u32::MAX,
        max_height: u32::MAX,
        max_payload_bytes: usize::MAX,
        max_memory_budget: None,
    };
    let (mut h, _) = valid();
    h.row_stride = u32::MAX;
    h.height = u32::MAX;
    h.left_offset = u64::MAX - 10;
    let e = validate_request(&h, usize::MAX, &huge).unwrap_err();
    assert!(
        matches!(e, RequestError::ExtentOverflow { eye: Eye::Left, .. }),
        "{e}"
    );
    assert_eq!(e.reason(), Reason::PayloadTooShort);
}

#[test]
fn images_overlap() {
    let (mut h, len) = valid();
    h.right_offset = 95; // the last byte of the left image is the first of the right
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(e.reason(), Reason::ImagesOverlap);
    assert!(e.to_string().contains("95"), "{e}");
    let (mut h, len) = valid();
    h.right_offset = 0; // the same image twice
    assert_eq!(reason_of(&h, len), Reason::ImagesOverlap);
    // Right before left, overlapping by one byte.
    let (mut h, len) = valid();
    h.right_offset = 0;
    h.left_offset = 95;
    assert_eq!(reason_of(&h, len + 95), Reason::ImagesOverlap);
    // Interleaved rows that collide: right's row 0 starts inside left's row 1.
    let (mut h, _) = valid();
    h.row_stride = 48;
    h.right_offset = 48 + 23;
    assert_eq!(reason_of(&h, 1000), Reason::ImagesOverlap);
}

#[test]
fn interleaved_rows_that_do_not_share_bytes_are_accepted() {
    // One side-by-side 16×4 frame: left half at 0, right half at 24, stride 48.
    let (mut h, _) = valid();
    h.row_stride = 48;
    h.right_offset = 24;
    let f = validate_request(&h, 3 * 48 + 48, &LIMITS).unwrap();
    assert_eq!((f.left_offset, f.right_offset, f.stride), (0, 24, 48));
    // Right image shifted by a whole row pair plus its width: still disjoint.
    h.right_offset = 2 * 48 + 24;
    assert!(validate_request(&h, 1000, &LIMITS).is_ok());
    // A right image starting in the gap after the left image's last row.
    h.right_offset = 3 * 48 + 24;
    assert!(validate_request(&h, 1000, &LIMITS).is_ok());
}

#[test]
fn bad_options() {
    type Case = (fn(&mut RequestHeader), RequestError);
    let cases: [Case; 12] = [
        (|h| h.outputs = 0, RequestError::NoOutputs),
        (
            |h| h.outputs = 8,
            RequestError::UnknownOutputBits { bits: 8, known: 7 },
        ),
        (
            |h| h.preview = 2,
            RequestError::BadFlag {
                field: "preview",
                value: 2,
            },
        ),
        (
            |h| h.allow_negative_disparity = 255,
            RequestError::BadFlag {
                field: "allow_negative_disparity",
                value: 255,
            },
        ),
        (
            |h| h.refinement_iterations = 4,
            RequestError::BadIterations { value: 4 },
        ),
        (
            |h| h.tiling = MAX_TILING_STRIPS + 1,
            RequestError::BadTiling { value: 65, max: 64 },
        ),
        (
            |h| h.preview_scale = 1,
            RequestError::BadPreviewScale { value: 1 },
        ),
        (
            |h| h.preview_scale = 3,
            RequestError::BadPreviewScale { value: 3 },
        ),
        (
            |h| h.preview_scale = 8,
            RequestError::BadPreviewScale { value: 8 },
        ),
        (
            // Also when no preview is asked for.
            |h| {
                h.preview = 0;
                h.preview_scale = 255;
            },
            RequestError::BadPreviewScale { value: 255 },
        ),
        (
            |h| h.reserved = [0, 0, 1],
            RequestError::ReservedNotZero { bytes: [0, 0, 1] },
        ),
        (
            |h| h.reserved = [0x80, 0, 0],
            RequestError::ReservedNotZero {
                bytes: [0x80, 0, 0],
            },
        ),
    ];
    for (mutate, expected) in cases {
        let (mut h, len) = valid();
        mutate(&mut h);
        let e = validate_request(&h, len, &LIMITS).unwrap_err();
        assert_eq!(e, expected);
        assert_eq!(e.reason(), Reason::BadOptions);
        assert_eq!(Reason::from(e), Reason::BadOptions);
    }
}

#[test]
fn every_reason_has_a_case() {
    // Keeps this file honest when a Reason is added: each must appear here
    // with a header that produces it.
    let mut seen = Vec::new();
    let mut push = |h: RequestHeader, len: usize| seen.push(reason_of(&h, len));
    let (v, len) = valid();
    push(RequestHeader { magic: 0, ..v }, len);
    push(RequestHeader { version: 0, ..v }, len);
    push(RequestHeader { width: 0, ..v }, len);
    push(
        RequestHeader {
            pixel_format: 9,
            ..v
        },
        len,
    );
    push(RequestHeader { width: 4000, ..v }, len);
    push(RequestHeader { row_stride: 1, ..v }, len);
    push(
        RequestHeader {
            left_offset: 1 << 40,
            ..v
        },
        len,
    );
    push(v, len - 1);
    push(
        RequestHeader {
            right_offset: 1,
            ..v
        },
        len,
    );
    push(
        RequestHeader {
            tiling: u32::MAX,
            ..v
        },
        len,
    );
    seen.push(
        validate_request(
            &RequestHeader {
                memory_budget_mib: 1 << 20,
                ..v
            },
            len,
            &BUDGETED,
        )
        .unwrap_err()
        .reason(),
    );
    // Decided by the daemon's planner, not by validation: the constructor of
    // its answer stands in.
    let small = ResponseHeader::budget_too_small(v.request_id, 5 << 20);
    seen.push(small.reason().unwrap().unwrap());
    for &r in Reason::ALL {
        assert!(seen.contains(&r), "no test case for {r:?}");
    }
}

#[test]
fn limits_for_max_frame() {
    let l = Limits::for_max_frame(2448, 2048);
    assert_eq!((l.max_width, l.max_height), (2448, 2048));
    assert_eq!(l.max_payload_bytes, 2 * 2448 * 2048 * 4);
    assert_eq!(l.max_memory_budget, None);
    let big = Limits::for_max_frame(u32::MAX, u32::MAX);
    assert!(big.max_payload_bytes > 0);
}

/// Independent check: marks every pixel byte of both images in a bitmap.
/// Returns `None` if some byte is outside the payload, `Some(true)` if the
/// images share a byte.
fn bitmap_overlap(h: &RequestHeader, payload_len: usize) -> Option<bool> {
    let bpp = u64::from(
        PixelFormat::try_from(h.pixel_format)
            .ok()?
            .bytes_per_pixel(),
    );
    let mut owner = vec![0u8; payload_len];
    let mut shared = false;
    for (tag, offset) in [(1u8, h.left_offset), (2u8, h.right_offset)] {
        for y in 0..u64::from(h.height) {
            let start = u128::from(offset) + u128::from(y) * u128::from(h.row_stride);
            let end = start + u128::from(u64::from(h.width) * bpp);
            if end > payload_len as u128 {
                return None;
            }
            for b in &mut owner[start as usize..end as usize] {
                if *b != 0 && *b != tag {
                    shared = true;
                }
                *b = tag;
            }
        }
    }
    Some(shared)
}

/// `preview_scale` bytes, mostly valid.
fn preview_scale_byte() -> impl Strategy<Value = u8> {
    prop_oneof![
        8 => prop_oneof![Just(0u8), Just(2u8), Just(4u8)],
        1 => any::<u8>(),
    ]
}

/// `reserved` bytes, mostly zero.
fn reserved_bytes() -> impl Strategy<Value = [u8; 3]> {
    prop_oneof![9 => Just([0u8; 3]), 1 => any::<[u8; 3]>()]
}

/// `memory_budget_mib` values around [`BUDGETED`]'s 1024 MiB.
fn budget_mib() -> impl Strategy<Value = u32> {
    prop_oneof![
        3 => Just(0u32),
        3 => 1u32..=1024,
        1 => 1025u32..=4096,
        1 => any::<u32>(),
    ]
}

/// Headers near the valid region, so that both outcomes are common; to be
/// checked against [`BUDGETED`].
fn plausible() -> impl Strategy<Value = (RequestHeader, usize)> {
    (
        (1u32..=12, 1u32..=10, 1u32..=3, 0u32..=40),
        (0u64..=1200, 0u64..=1200, 0usize..=2400),
        (
            0u8..=8,
            0u8..=2,
            0u8..=2,
            prop_oneof![0u8..=4, Just(255u8)],
            0u32..=66,
        ),
        (budget_mib(), preview_scale_byte(), reserved_bytes()),
    )
        .prop_map(
            |(
                (w, h, fmt, pad),
                (lo, ro, len),
                (outputs, pv, neg, it, tiling),
                (mib, scale, reserved),
            )| {
                let bpp = PixelFormat::try_from(fmt).map_or(1, |f| f.bytes_per_pixel());
                let header = RequestHeader {
                    width: w,
                    height: h,
                    // Sometimes one byte too small.
                    row_stride: (w * bpp + pad).saturating_sub(u32::from(pad == 40)),
                    pixel_format: fmt,
                    left_offset: lo,
                    right_offset: ro,
                    outputs,
                    preview: pv,
                    allow_negative_disparity: neg,
                    refinement_iterations: it,
                    tiling,
                    memory_budget_mib: mib,
                    preview_scale: scale,
                    reserved,
                    ..RequestHeader::default()
                };
                (header, len)
            },
        )
}

fn arbitrary_header() -> impl Strategy<Value = RequestHeader> {
    (
        (
            any::<u32>(),
            any::<u32>(),
            any::<u64>(),
            any::<u64>(),
            any::<u64>(),
        ),
        (any::<u32>(), any::<u32>(), any::<u32>(), any::<u32>()),
        (any::<u64>(), any::<u64>(), any::<u32>()),
        (any::<u8>(), any::<u8>(), any::<u8>(), any::<u8>()),
        (
            prop_oneof![Just(0u32), any::<u32>()],
            prop_oneof![preview_scale_byte(), any::<u8>()],
            prop_oneof![Just([0u8; 3]), any::<[u8; 3]>()],
        ),
        any::<bool>(),
    )
        .prop_map(|(a, b, c, d, e, keep_magic)| RequestHeader {
            magic: if keep_magic { PROTOCOL_MAGIC } else { a.0 },
            version: if keep_magic { PROTOCOL_VERSION } else { a.1 },
            request_id: a.2,
            capture_timestamp_ns: a.3,
            deadline_ns: a.4,
            width: b.0,
            height: b.1,
            row_stride: b.2,
            pixel_format: b.3,
            left_offset: c.0,
            right_offset: c.1,
            tiling: c.2,
            outputs: d.0,
            preview: d.1,
            allow_negative_disparity: d.2,
            refinement_iterations: d.3,
            memory_budget_mib: e.0,
            preview_scale: e.1,
            reserved: e.2,
        })
}

/// Writes validated options back into header fields (the inverse of
/// decoding, up to `preview_scale` 0 becoming 4).
fn encode_options(o: &RequestOptions, h: &mut RequestHeader) {
    h.outputs = o.outputs.bits();
    h.preview = u8::from(o.preview);
    h.allow_negative_disparity = u8::from(o.allow_negative_disparity);
    h.refinement_iterations = o.refinement_iterations.unwrap_or(ITERATIONS_SERVER_DEFAULT);
    h.tiling = o.tiling_strips.unwrap_or(TILING_AUTO);
    h.memory_budget_mib = o
        .memory_budget
        .map_or(0, |b| u32::try_from(b >> 20).unwrap());
    h.preview_scale = u8::try_from(o.preview_scale).unwrap();
    h.reserved = [0; 3];
}

/// What validation must answer for `h`, given its answer for the same header
/// with the protocol-3 fields cleared (they are checked after everything else).
fn expected_with_v3_fields(
    h: &RequestHeader,
    without: Result<FrameLayout, RequestError>,
    limits: &Limits,
) -> Result<FrameLayout, RequestError> {
    let mut f = without?;
    f.options.preview_scale = match h.preview_scale {
        0 => 4,
        2 => 2,
        4 => 4,
        value => return Err(RequestError::BadPreviewScale { value }),
    };
    if h.reserved.iter().any(|&b| b != 0) {
        return Err(RequestError::ReservedNotZero { bytes: h.reserved });
    }
    let bytes = u64::from(h.memory_budget_mib) * 1024 * 1024;
    f.options.memory_budget = (h.memory_budget_mib != 0).then_some(bytes);
    match limits.max_memory_budget {
        Some(max) if h.memory_budget_mib != 0 && bytes > max => {
            Err(RequestError::BudgetAboveLimit {
                mib: h.memory_budget_mib,
                bytes,
                max,
            })
        }
        _ => Ok(f),
    }
}

fn without_v3_fields(h: &RequestHeader) -> RequestHeader {
    RequestHeader {
        memory_budget_mib: 0,
        preview_scale: 0,
        reserved: [0; 3],
        ..*h
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// Arbitrary fields and payload lengths never panic; a success is checked
    /// with wide arithmetic and by comparing every pair of rows.
    #[test]
    fn arbitrary_headers_never_panic(
        h in arbitrary_header(),
        len in prop_oneof![any::<usize>(), 0usize..100_000],
        max_w in 0u32..=64,
        max_h in 0u32..=64,
        max_payload in any::<usize>(),
        max_budget in prop_oneof![Just(None), any::<u64>().prop_map(Some), (0u64..=1 << 34).prop_map(Some)],
    ) {
        let limits = Limits {
            max_width: max_w,
            max_height: max_h,
            max_payload_bytes: max_payload,
            max_memory_budget: max_budget,
        };
        let result = validate_request(&h, len, &limits);
        // The bytes of any header read back as the same header, with the same verdict.
        let back: RequestHeader = bytemuck::pod_read_unaligned(bytemuck::bytes_of(&h));
        prop_assert_eq!(back, h);
        prop_assert_eq!(validate_request(&back, len, &limits), result);
        let without = validate_request(&without_v3_fields(&h), len, &limits);
        prop_assert_eq!(&result, &expected_with_v3_fields(&h, without, &limits));
        if let Ok(f) = result {
            // Valid options round trip through the header fields.
            let mut again = h;
            encode_options(&f.options, &mut again);
            prop_assert_eq!(validate_request(&again, len, &limits), Ok(f));
            prop_assert!(matches!(f.options.preview_scale, 2 | 4));
            if let (Some(b), Some(m)) = (f.options.memory_budget, limits.max_memory_budget) {
                prop_assert!(b <= m);
            }
            let row = u128::from(h.width) * u128::from(f.format.bytes_per_pixel());
            let stride = u128::from(h.row_stride);
            for off in [h.left_offset, h.right_offset] {
                let end = u128::from(off) + stride * u128::from(h.height - 1) + row;
                prop_assert!(end <= len as u128);
            }
            for i in 0..u128::from(h.height) {
                for j in 0..u128::from(h.height) {
                    let l = u128::from(h.left_offset) + i * stride;
                    let r = u128::from(h.right_offset) + j * stride;
                    prop_assert!(l + row <= r || r + row <= l, "rows {i} and {j} overlap");
                }
            }
        }
    }

    /// Near-valid headers: success means every pixel byte of both images is in
    /// the payload and owned by one image only; an overlap verdict is exact.
    #[test]
    fn success_means_inside_and_disjoint((h, len) in plausible()) {
        let result = validate_request(&h, len, &BUDGETED);
        let without = validate_request(&without_v3_fields(&h), len, &BUDGETED);
        prop_assert_eq!(&result, &expected_with_v3_fields(&h, without, &BUDGETED));
        if let Ok(f) = &result {
            let mut again = h;
            encode_options(&f.options, &mut again);
            prop_assert_eq!(validate_request(&again, len, &BUDGETED), Ok(*f));
        }
        match result {
            Ok(f) => {
                prop_assert_eq!(bitmap_overlap(&h, len), Some(false));
                let payload = vec![0u8; len];
                for y in 0..f.height {
                    prop_assert!(f.row(&payload, Eye::Left, y).is_some());
                    prop_assert!(f.row(&payload, Eye::Right, y).is_some());
                }
            }
            Err(RequestError::ImagesOverlap { .. }) => {
                prop_assert_eq!(bitmap_overlap(&h, len), Some(true));
            }
            Err(RequestError::PayloadTooShort { .. } | RequestError::OffsetOutOfRange { .. }) => {
                prop_assert_eq!(bitmap_overlap(&h, len), None);
            }
            Err(_) => {}
        }
    }

    /// The closed-form overlap test agrees with comparing every pair of rows.
    #[test]
    fn overlap_formula_matches_brute_force(
        a in 0u64..500, b in 0u64..500, row in 1u64..20, pad in 0u64..20, height in 1u64..12,
    ) {
        let stride = row + pad;
        let brute = (0..height).any(|i| (0..height).any(|j| {
            let (x, y) = (a + i * stride, b + j * stride);
            x < y + row && y < x + row
        }));
        prop_assert_eq!(rows_overlap(a, b, stride, row, height), brute);
    }
}

/// The near-valid strategy must actually reach successes and overlaps, or the
/// property above proves little.
#[test]
fn plausible_strategy_reaches_every_outcome() {
    use proptest::strategy::ValueTree;
    use proptest::test_runner::TestRunner;
    let mut runner = TestRunner::deterministic();
    let strategy = plausible();
    let (mut ok, mut overlap, mut short) = (0, 0, 0);
    let (mut scale, mut reserved, mut budget, mut budgeted_ok) = (0, 0, 0, 0);
    for _ in 0..2000 {
        let (h, len) = strategy.new_tree(&mut runner).unwrap().current();
        match validate_request(&h, len, &BUDGETED) {
            Ok(f) => {
                ok += 1;
                if f.options.memory_budget.is_some() {
                    budgeted_ok += 1;
                }
            }
            Err(RequestError::ImagesOverlap { .. }) => overlap += 1,
            Err(RequestError::PayloadTooShort { .. }) => short += 1,
            Err(RequestError::BadPreviewScale { .. }) => scale += 1,
            Err(RequestError::ReservedNotZero { .. }) => reserved += 1,
            Err(RequestError::BudgetAboveLimit { .. }) => budget += 1,
            Err(_) => {}
        }
    }
    assert!(
        ok >= 50 && overlap >= 20 && short >= 50,
        "ok {ok}, overlap {overlap}, short {short}"
    );
    assert!(
        scale >= 5 && reserved >= 5 && budget >= 5 && budgeted_ok >= 10,
        "bad preview scale {scale}, reserved {reserved}, above budget {budget}, \
         ok with a budget {budgeted_ok}"
    );
}
