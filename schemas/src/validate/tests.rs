use proptest::prelude::*;

use super::*;
use crate::ResponseHeader;

const LIMITS: Limits = Limits {
    max_width: 2448,
    max_height: 2048,
    max_payload_bytes: 64 << 20,
    max_memory_budget: None,
    network: true,
};

/// [`LIMITS`] of a daemon without a checkpoint.
const CLASSICAL_ONLY: Limits = Limits {
    network: false,
    ..LIMITS
};

/// Writes bytes 64..68 as protocol 3's `tiling: u32` and 77..80 as its
/// `reserved`, and sets version 3.
fn as_v3(h: &mut RequestHeader, tiling: u32, reserved: [u8; 3]) {
    h.version = MIN_PROTOCOL_VERSION;
    let b = bytemuck::bytes_of_mut(h);
    b[64..68].copy_from_slice(&tiling.to_ne_bytes());
    b[77..80].copy_from_slice(&reserved);
}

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
        pixel_format: PixelFormat::Rgb8 as u16,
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
            engine: None,
            fallback: false,
            min_disparity: 0,
            max_disparity: None,
            // 8 pixels wide: the default maximum is the width.
            disparity_range: DisparityRange { min: 0, max: 8 },
            rig: None,
        }
    );
    assert_eq!(f.version, PROTOCOL_VERSION);
    let payload: Vec<u8> = (0..len as u32).map(|i| i as u8).collect();
    assert_eq!(f.row(&payload, Eye::Left, 0), Some(&payload[0..24]));
    assert_eq!(f.row(&payload, Eye::Right, 3), Some(&payload[168..192]));
    assert_eq!(f.row(&payload, Eye::Right, 4), None);
    assert_eq!(f.row(&payload[..100], Eye::Right, 0), None);
}

#[test]
fn rigs_and_the_depth_plane() {
    let (mut h, len) = valid();
    assert_eq!(
        validate_request(&h, len, &LIMITS).unwrap().options.rig,
        None
    );
    h.outputs = 8;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(
        (e, e.reason()),
        (RequestError::DepthWithoutRig, Reason::DepthWithoutRig)
    );
    h.rig = 7;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!((o.rig, o.outputs), (Some(7), Outputs::DEPTH));
    h.outputs = 15;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert!(o.outputs.contains(Outputs::DEPTH) && o.outputs.contains(Outputs::ALL));
    // A rig without depth: rectification (or nothing) only.
    h.outputs = 1;
    assert_eq!(
        validate_request(&h, len, &LIMITS).unwrap().options.rig,
        Some(7)
    );
    // Versions 3 and 4 have no rig: those bytes belong to the pixel format,
    // and a version-4 request with them zero reads as before.
    h.rig = 0;
    h.version = 4;
    let f = validate_request(&h, len, &LIMITS).unwrap();
    assert_eq!(
        (f.version, f.options.rig, f.format),
        (4, None, PixelFormat::Rgb8)
    );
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
    h.engine = Engine::Classical as u8;
    h.fallback = 1;
    h.min_disparity = -3;
    h.max_disparity = 5;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!(o.memory_budget, Some(1 << 20));
    assert_eq!(o.preview_scale, 2);
    assert_eq!(o.outputs, Outputs::DISPARITY | Outputs::OCCLUSION);
    assert!(o.preview && o.allow_negative_disparity);
    assert_eq!(o.refinement_iterations, Some(0));
    assert_eq!(o.tiling_strips, Some(u32::from(MAX_TILING_STRIPS)));
    assert_eq!((o.engine, o.fallback), (Some(Engine::Classical), true));
    assert_eq!((o.min_disparity, o.max_disparity), (-3, Some(5)));
    assert_eq!(o.disparity_range, DisparityRange { min: -3, max: 5 });
    assert_eq!(o.disparity_range.count(), 8);
    h.engine = Engine::S2m2 as u8;
    h.max_disparity = 0;
    let o = validate_request(&h, len, &LIMITS).unwrap().options;
    assert_eq!(o.engine, Some(Engine::S2m2));
    // The default maximum: at least min + 16, at most the width.
    assert_eq!(o.disparity_range, DisparityRange { min: -3, max: 8 });
    h.engine = 0;
    h.fallback = 0;
    h.min_disparity = 0;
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
    h.pixel_format = PixelFormat::Gray8 as u16;
    h.row_stride = 8;
    h.right_offset = 32;
    assert_eq!(validate_request(&h, 64, &LIMITS).unwrap().row_bytes(), 8);
    assert_eq!(reason_of(&h, 63), Reason::PayloadTooShort);
    h.pixel_format = PixelFormat::Bgr8 as u16;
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
            oldest: MIN_PROTOCOL_VERSION,
            newest: PROTOCOL_VERSION,
        }
    );
    assert_eq!(e.reason(), Reason::BadVersion);
    h.version = MIN_PROTOCOL_VERSION - 1;
    assert_eq!(reason_of(&h, len), Reason::BadVersion);
}

#[test]
fn version_3_requests_are_read_in_their_own_layout() {
    let (mut h, len) = valid();
    // tiling = 3 as protocol 3's u32, reserved zero.
    as_v3(&mut h, 3, [0; 3]);
    let f = validate_request(&h, len, &LIMITS).unwrap();
    assert_eq!(f.version, 3);
    assert_eq!(f.options.tiling_strips, Some(3));
    assert_eq!(
        (
            f.options.engine,
            f.options.fallback,
            f.options.min_disparity
        ),
        (None, false, 0)
    );
    assert_eq!(f.options.disparity_range, DisparityRange { min: 0, max: 8 });
    // The whole u32 counts: 65 and 256 are out of range.
    as_v3(&mut h, 65, [0; 3]);
    assert_eq!(
        validate_request(&h, len, &LIMITS).unwrap_err(),
        RequestError::BadTiling { value: 65, max: 64 }
    );
    as_v3(&mut h, 256, [0; 3]);
    assert_eq!(
        validate_request(&h, len, &LIMITS).unwrap_err(),
        RequestError::BadTiling {
            value: 256,
            max: 64
        }
    );
    // Its reserved bytes (the version-4 engine and max_disparity) must be 0.
    as_v3(&mut h, 0, [2, 0, 0]);
    assert_eq!(
        validate_request(&h, len, &LIMITS).unwrap_err(),
        RequestError::ReservedNotZero { bytes: [2, 0, 0] }
    );
    assert_eq!(reason_of(&h, len), Reason::BadOptions);
    // A version-3 request asks for no engine: accepted without a network.
    as_v3(&mut h, 0, [0; 3]);
    assert!(validate_request(&h, len, &CLASSICAL_ONLY).is_ok());
}

#[test]
fn engines() {
    let (mut h, len) = valid();
    for (byte, engine) in [
        (0, None),
        (1, Some(Engine::S2m2)),
        (2, Some(Engine::Classical)),
    ] {
        h.engine = byte;
        let o = validate_request(&h, len, &LIMITS).unwrap().options;
        assert_eq!(o.engine, engine);
    }
    for value in [3, 7, 255] {
        h.engine = value;
        let e = validate_request(&h, len, &LIMITS).unwrap_err();
        assert_eq!(e, RequestError::UnknownEngine { value });
        assert_eq!(e.reason(), Reason::UnknownEngine);
        assert!(e.to_string().contains(&value.to_string()), "{e}");
    }
    // Without a checkpoint: the network is unavailable, the default and
    // the classical engine are served.
    h.engine = 1;
    let e = validate_request(&h, len, &CLASSICAL_ONLY).unwrap_err();
    assert_eq!(
        e,
        RequestError::EngineUnavailable {
            engine: Engine::S2m2
        }
    );
    assert_eq!(e.reason(), Reason::EngineUnavailable);
    for byte in [0, 2] {
        h.engine = byte;
        assert!(validate_request(&h, len, &CLASSICAL_ONLY).is_ok());
    }
    // An unknown code is reported before availability, the budget before both.
    h.engine = 9;
    assert_eq!(reason_of(&h, len), Reason::UnknownEngine);
    h.memory_budget_mib = 1 << 20;
    assert_eq!(
        validate_request(
            &h,
            len,
            &Limits {
                max_memory_budget: Some(1 << 20),
                ..CLASSICAL_ONLY
            }
        )
        .unwrap_err()
        .reason(),
        Reason::BudgetAboveLimit
    );
}

#[test]
fn disparity_ranges() {
    let (mut h, len) = valid();
    let range =
        |h: &RequestHeader| validate_request(h, len, &LIMITS).map(|f| f.options.disparity_range);
    // 8 pixels wide: min > −8, max ≤ 8, min < max.
    for (min, max, ok) in [
        (0, 0, Some((0, 8))),
        (0, 1, Some((0, 1))),
        (-7, 8, Some((-7, 8))),
        (-7, 0, Some((-7, 8))), // 0 = the default maximum
        (7, 0, Some((7, 8))),
        (8, 0, None),  // the default is clamped to the width: empty
        (3, 3, None),  // min = max
        (4, 3, None),  // min > max
        (0, 9, None),  // max > width
        (-8, 4, None), // min ≤ −width
        (-1, -1, None),
        (-5, -2, Some((-5, -2))),
    ] {
        h.min_disparity = min;
        h.max_disparity = max;
        match (range(&h), ok) {
            (Ok(r), Some((a, b))) => assert_eq!((r.min, r.max), (a, b), "{min}..{max}"),
            (Err(e), None) => {
                assert_eq!(e.reason(), Reason::BadDisparityRange, "{min}..{max}");
                assert!(matches!(
                    e,
                    RequestError::BadDisparityRange { width: 8, .. }
                ));
            }
            (got, want) => panic!("{min}..{max}: got {got:?}, want {want:?}"),
        }
    }
    // Checked whichever engine runs (as preview_scale is checked without a preview).
    h.min_disparity = 5;
    h.max_disparity = 2;
    h.engine = Engine::S2m2 as u8;
    assert_eq!(reason_of(&h, len), Reason::BadDisparityRange);
    // Wide frames: at most 4096 disparities.
    let wide = Limits::for_max_frame(16384, 4);
    let (w, rows) = (16384u32, 1u32);
    let mut h = RequestHeader {
        width: w,
        height: rows,
        row_stride: w,
        pixel_format: PixelFormat::Gray8 as u16,
        left_offset: 0,
        right_offset: u64::from(w),
        ..RequestHeader::default()
    };
    let len = 2 * w as usize;
    let range =
        |h: &RequestHeader| validate_request(h, len, &wide).map(|f| f.options.disparity_range);
    assert_eq!(range(&h), Ok(DisparityRange { min: 0, max: 4096 }));
    h.min_disparity = -100;
    h.max_disparity = 3996;
    assert_eq!(
        range(&h),
        Ok(DisparityRange {
            min: -100,
            max: 3996
        })
    );
    h.max_disparity = 3997;
    assert!(range(&h).is_err());
    h.max_disparity = 0;
    assert_eq!(
        range(&h),
        Ok(DisparityRange {
            min: -100,
            max: 3996
        })
    );
}

#[test]
fn default_max_disparity_formula() {
    // A quarter of the width rounded up to 16, at least min + 16, at most
    // the width and min + 4096.
    assert_eq!(default_max_disparity(2964, 0), 752);
    assert_eq!(default_max_disparity(640, 0), 160);
    assert_eq!(default_max_disparity(641, 0), 176);
    assert_eq!(default_max_disparity(8, 0), 8);
    assert_eq!(default_max_disparity(64, 0), 16);
    assert_eq!(default_max_disparity(64, 10), 26);
    assert_eq!(default_max_disparity(64, 60), 64);
    assert_eq!(default_max_disparity(100_000, 0), 4096);
    assert_eq!(default_max_disparity(100_000, -50), 4046);
    assert_eq!(default_max_disparity(u32::MAX, i32::MAX), i32::MAX);
    assert_eq!(default_max_disparity(1, i32::MIN), i32::MIN + 4096);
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
    for bad in [0, 4, u16::MAX] {
        let (mut h, len) = valid();
        h.pixel_format = bad;
        let e = validate_request(&h, len, &LIMITS).unwrap_err();
        let value = u32::from(bad);
        assert_eq!(e, RequestError::UnknownPixelFormat { value });
        assert_eq!(e.reason(), Reason::UnknownPixelFormat);
    }
    // Below version 5 the field is the u32 at 44..48: a "rig" there is
    // part of the pixel format.
    let (mut h, len) = valid();
    h.version = 4;
    h.rig = 1;
    let e = validate_request(&h, len, &LIMITS).unwrap_err();
    assert_eq!(
        e,
        RequestError::UnknownPixelFormat {
            value: u32::from_ne_bytes([1, 0, 1, 0])
        }
    );
}

#[test]
fn frame_too_large() {
    let small = Limits {
        max_width: 7,
        max_height: 4,
        max_payload_bytes: 1 << 20,
        max_memory_budget: None,
        network: true,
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
        network: true,
    };
    let e = validate_request(&h, len, &tiny_payload).unwrap_err();
    assert_eq!(e, RequestError::PayloadTooLarge { len, max: len - 1 });
    assert_eq!(e.reason(), Reason::FrameTooLarge);
    let exact = Limits {
        max_width: 8,
        max_height: 4,
        max_payload_bytes: len,
        max_memory_budget: None,
        network: true,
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
        network: true,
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
    let cases: [Case; 14] = [
        (|h| h.outputs = 0, RequestError::NoOutputs),
        (
            |h| h.outputs = 16 | 1,
            RequestError::UnknownOutputBits {
                bits: 17,
                known: 15,
            },
        ),
        (
            // Version 4 knows no depth bit.
            |h| {
                h.version = 4;
                h.outputs = 8 | 1;
            },
            RequestError::UnknownOutputBits { bits: 9, known: 7 },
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
            |h| h.fallback = 2,
            RequestError::BadFlag {
                field: "fallback",
                value: 2,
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
            |h| as_v3(h, 0, [0, 0, 1]),
            RequestError::ReservedNotZero { bytes: [0, 0, 1] },
        ),
        (
            |h| as_v3(h, 0, [0x80, 0, 0]),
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
    push(RequestHeader { tiling: 255, ..v }, len);
    push(RequestHeader { outputs: 8, ..v }, len);
    push(RequestHeader { engine: 3, ..v }, len);
    push(
        RequestHeader {
            min_disparity: 100,
            ..v
        },
        len,
    );
    seen.push(
        validate_request(&RequestHeader { engine: 1, ..v }, len, &CLASSICAL_ONLY)
            .unwrap_err()
            .reason(),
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
    // Decided by the daemon, which knows its rigs (tests/tests/rigs.rs).
    for r in [Reason::UnknownRig, Reason::RigSizeMismatch] {
        seen.push(ResponseHeader::rejected(1, r).reason().unwrap().unwrap());
    }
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
    assert!(l.network);
    let big = Limits::for_max_frame(u32::MAX, u32::MAX);
    assert!(big.max_payload_bytes > 0);
}

/// Independent check: marks every pixel byte of both images in a bitmap.
/// Returns `None` if some byte is outside the payload, `Some(true)` if the
/// images share a byte.
fn bitmap_overlap(h: &RequestHeader, payload_len: usize) -> Option<bool> {
    let bpp = u64::from(h.pixel_format().ok()?.bytes_per_pixel());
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

/// `reserved` bytes of a version-3 request, mostly zero.
fn reserved_bytes() -> impl Strategy<Value = [u8; 3]> {
    prop_oneof![3 => Just([0u8; 3]), 1 => any::<[u8; 3]>()]
}

/// `engine` bytes, mostly known codes.
fn engine_byte() -> impl Strategy<Value = u8> {
    prop_oneof![6 => 0u8..=2, 1 => any::<u8>()]
}

/// `(min_disparity, max_disparity)`, mostly the default, else near the
/// small widths of [`plausible`].
fn disparity_fields() -> impl Strategy<Value = (i16, i16)> {
    prop_oneof![
        5 => Just((0i16, 0i16)),
        3 => (-3i16..=3, 1i16..=12),
        1 => (-14i16..=14, -2i16..=16),
        1 => (any::<i16>(), any::<i16>()),
    ]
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
/// checked against [`BUDGETED`]. One in five is a version-3 request.
fn plausible() -> impl Strategy<Value = (RequestHeader, usize)> {
    (
        (1u32..=12, 1u32..=10, 1u32..=3, 0u32..=40),
        (0u64..=1200, 0u64..=1200, 0usize..=2400),
        (
            0u8..=8,
            0u8..=2,
            0u8..=2,
            prop_oneof![0u8..=4, Just(255u8)],
            0u8..=66,
        ),
        (
            budget_mib(),
            preview_scale_byte(),
            reserved_bytes(),
            prop_oneof![3 => Just(0u16), 1 => 1u16..=3],
        ),
        (
            engine_byte(),
            prop_oneof![4 => 0u8..=1, 1 => 2u8..=3],
            disparity_fields(),
            prop_oneof![4 => Just(false), 1 => Just(true)],
        ),
    )
        .prop_map(
            |(
                (w, h, fmt, pad),
                (lo, ro, len),
                (outputs, pv, neg, it, tiling),
                (mib, scale, reserved, rig),
                (engine, fallback, (min, max), v3),
            )| {
                let bpp = PixelFormat::try_from(fmt).map_or(1, |f| f.bytes_per_pixel());
                // 1..=3: fits.
                let fmt = fmt as u16;
                let mut header = RequestHeader {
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
                    fallback,
                    min_disparity: min,
                    memory_budget_mib: mib,
                    preview_scale: scale,
                    engine,
                    max_disparity: max,
                    rig,
                    ..RequestHeader::default()
                };
                if v3 {
                    as_v3(&mut header, u32::from(tiling), reserved);
                }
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
        (
            any::<u64>(),
            any::<u64>(),
            any::<u8>(),
            any::<u8>(),
            any::<i16>(),
        ),
        (any::<u8>(), any::<u8>(), any::<u8>(), any::<u8>()),
        (
            prop_oneof![Just(0u32), any::<u32>()],
            prop_oneof![preview_scale_byte(), any::<u8>()],
            prop_oneof![engine_byte(), any::<u8>()],
            prop_oneof![Just(0i16), any::<i16>()],
        ),
        (any::<bool>(), any::<bool>()),
    )
        .prop_map(|(a, b, c, d, e, (keep_magic, v3))| RequestHeader {
            magic: if keep_magic { PROTOCOL_MAGIC } else { a.0 },
            version: match (keep_magic, v3) {
                (true, true) => MIN_PROTOCOL_VERSION,
                (true, false) => PROTOCOL_VERSION,
                (false, _) => a.1,
            },
            request_id: a.2,
            capture_timestamp_ns: a.3,
            deadline_ns: a.4,
            width: b.0,
            height: b.1,
            row_stride: b.2,
            pixel_format: b.3 as u16,
            rig: (b.3 >> 16) as u16,
            left_offset: c.0,
            right_offset: c.1,
            tiling: c.2,
            fallback: c.3,
            min_disparity: c.4,
            outputs: d.0,
            preview: d.1,
            allow_negative_disparity: d.2,
            refinement_iterations: d.3,
            memory_budget_mib: e.0,
            preview_scale: e.1,
            engine: e.2,
            max_disparity: e.3,
        })
}

/// Writes validated options back into header fields (the inverse of
/// decoding, up to `preview_scale` 0 becoming 4), in the request's version.
fn encode_options(o: &RequestOptions, h: &mut RequestHeader) {
    h.outputs = o.outputs.bits();
    h.preview = u8::from(o.preview);
    h.allow_negative_disparity = u8::from(o.allow_negative_disparity);
    h.refinement_iterations = o.refinement_iterations.unwrap_or(ITERATIONS_SERVER_DEFAULT);
    h.memory_budget_mib = o
        .memory_budget
        .map_or(0, |b| u32::try_from(b >> 20).unwrap());
    h.preview_scale = u8::try_from(o.preview_scale).unwrap();
    let tiling = o.tiling_strips.unwrap_or(u32::from(TILING_AUTO));
    if h.version == MIN_PROTOCOL_VERSION {
        as_v3(h, tiling, [0; 3]);
    } else {
        h.tiling = u8::try_from(tiling).unwrap();
        h.fallback = u8::from(o.fallback);
        if h.version == PROTOCOL_VERSION {
            h.rig = o.rig.unwrap_or(0);
        }
        h.engine = o.engine.map_or(ENGINE_DAEMON_DEFAULT, |e| e as u8);
        h.min_disparity = i16::try_from(o.min_disparity).unwrap();
        h.max_disparity = o
            .max_disparity
            .map_or(MAX_DISPARITY_DEFAULT, |m| i16::try_from(m).unwrap());
    }
}

/// The checks that come after every other one: the preview scale, a
/// version-3 request's reserved bytes, the budget, the engine and its
/// availability, the disparity range. `without` is the verdict on the same
/// header with those fields cleared ([`without_late_fields`]); this says
/// what the verdict on `h` must be, computed independently.
fn expected_with_late_fields(
    h: &RequestHeader,
    without: Result<FrameLayout, RequestError>,
    limits: &Limits,
) -> Result<FrameLayout, RequestError> {
    let mut f = without?;
    let v3 = h.version == MIN_PROTOCOL_VERSION;
    f.options.preview_scale = match h.preview_scale {
        0 => 4,
        2 => 2,
        4 => 4,
        value => return Err(RequestError::BadPreviewScale { value }),
    };
    let bytes = bytemuck::bytes_of(h);
    let reserved = [bytes[77], bytes[78], bytes[79]];
    if v3 && reserved != [0; 3] {
        return Err(RequestError::ReservedNotZero { bytes: reserved });
    }
    let budget = u64::from(h.memory_budget_mib) * 1024 * 1024;
    f.options.memory_budget = (h.memory_budget_mib != 0).then_some(budget);
    if let Some(max) = limits.max_memory_budget
        && h.memory_budget_mib != 0
        && budget > max
    {
        return Err(RequestError::BudgetAboveLimit {
            mib: h.memory_budget_mib,
            bytes: budget,
            max,
        });
    }
    if v3 {
        return Ok(f);
    }
    f.options.engine = match h.engine {
        0 => None,
        1 => Some(Engine::S2m2),
        2 => Some(Engine::Classical),
        value => return Err(RequestError::UnknownEngine { value }),
    };
    if f.options.engine == Some(Engine::S2m2) && !limits.network {
        return Err(RequestError::EngineUnavailable {
            engine: Engine::S2m2,
        });
    }
    // The range, in wide arithmetic.
    let w = i128::from(h.width);
    let min = i128::from(h.min_disparity);
    let max = if h.max_disparity == 0 {
        let quarter = ((w + 3) / 4 + 15) / 16 * 16;
        quarter.max(16).max(min + 16).min(w).min(min + 4096)
    } else {
        i128::from(h.max_disparity)
    };
    let max32 = i32::try_from(max).unwrap();
    if !(min < max && max - min <= 4096 && max <= w && min > -w) {
        return Err(RequestError::BadDisparityRange {
            min: i32::from(h.min_disparity),
            max: max32,
            width: h.width,
        });
    }
    f.options.min_disparity = i32::from(h.min_disparity);
    f.options.max_disparity = (h.max_disparity != 0).then_some(i32::from(h.max_disparity));
    f.options.disparity_range = DisparityRange {
        min: i32::from(h.min_disparity),
        max: max32,
    };
    Ok(f)
}

/// `h` with the fields of [`expected_with_late_fields`] cleared (in a
/// version-3 request `min_disparity` is part of its `tiling` and stays).
fn without_late_fields(h: &RequestHeader) -> RequestHeader {
    RequestHeader {
        memory_budget_mib: 0,
        preview_scale: 0,
        engine: 0,
        max_disparity: 0,
        min_disparity: if h.version == MIN_PROTOCOL_VERSION {
            h.min_disparity
        } else {
            0
        },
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
        network in any::<bool>(),
    ) {
        let limits = Limits {
            max_width: max_w,
            max_height: max_h,
            max_payload_bytes: max_payload,
            max_memory_budget: max_budget,
            network,
        };
        let result = validate_request(&h, len, &limits);
        // The bytes of any header read back as the same header, with the same verdict.
        let back: RequestHeader = bytemuck::pod_read_unaligned(bytemuck::bytes_of(&h));
        prop_assert_eq!(back, h);
        prop_assert_eq!(validate_request(&back, len, &limits), result);
        let without = validate_request(&without_late_fields(&h), len, &limits);
        prop_assert_eq!(&result, &expected_with_late_fields(&h, without, &limits));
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
    fn success_means_inside_and_disjoint((h, len) in plausible(), network in any::<bool>()) {
        let limits = Limits { network, ..BUDGETED };
        let result = validate_request(&h, len, &limits);
        let without = validate_request(&without_late_fields(&h), len, &limits);
        prop_assert_eq!(&result, &expected_with_late_fields(&h, without, &limits));
        if let Ok(f) = &result {
            let mut again = h;
            encode_options(&f.options, &mut again);
            prop_assert_eq!(validate_request(&again, len, &limits), Ok(*f));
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
    let (mut engine, mut range, mut v3_ok, mut classical_ok) = (0, 0, 0, 0);
    for _ in 0..2000 {
        let (h, len) = strategy.new_tree(&mut runner).unwrap().current();
        match validate_request(&h, len, &BUDGETED) {
            Ok(f) => {
                ok += 1;
                if f.options.memory_budget.is_some() {
                    budgeted_ok += 1;
                }
                if f.version == MIN_PROTOCOL_VERSION {
                    v3_ok += 1;
                }
                if f.options.engine == Some(Engine::Classical) && f.options.max_disparity.is_some()
                {
                    classical_ok += 1;
                }
            }
            Err(RequestError::UnknownEngine { .. }) => engine += 1,
            Err(RequestError::BadDisparityRange { .. }) => range += 1,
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
    assert!(
        engine >= 5 && range >= 5 && v3_ok >= 10 && classical_ok >= 5,
        "unknown engine {engine}, bad range {range}, version 3 ok {v3_ok}, \
         classical with a range ok {classical_ok}"
    );
}
