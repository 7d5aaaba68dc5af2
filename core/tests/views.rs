//! Image views read pixels in place whatever their order and stride, and
//! `infer_into` writes exactly what `infer` returns into the caller's planes.

mod common;

use std::path::Path;

use s2m2_core::{ImageView, InferError, InferOptions, Model, OutputPlanes, PixelOrder};

fn textured(w: usize, h: usize, shift: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                let xs = x + shift;
                v.push(((xs * 37 + y * 11 + c * 53) % 97 + ((xs * xs + y) % 61)) as u8);
            }
        }
    }
    v
}

/// Re-lays packed RGB rows in `order` with `stride` bytes per row (pad bytes 0xAB).
fn relayout(rgb: &[u8], w: usize, h: usize, order: PixelOrder, stride: usize) -> Vec<u8> {
    let mut out = vec![0xABu8; stride * h];
    for y in 0..h {
        for x in 0..w {
            let p = &rgb[3 * (y * w + x)..3 * (y * w + x) + 3];
            let row = &mut out[y * stride..];
            match order {
                PixelOrder::Rgb => row[3 * x..3 * x + 3].copy_from_slice(p),
                PixelOrder::Bgr => row[3 * x..3 * x + 3].copy_from_slice(&[p[2], p[1], p[0]]),
                PixelOrder::Gray => row[x] = p[1],
            }
        }
    }
    out
}

fn model() -> Model {
    Model::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/weights.pth"))
        .expect("tiny fixture loads")
}

#[test]
fn bgr_and_strided_views_match_packed_rgb_bit_for_bit() {
    let model = model();
    let (w, h) = (70, 40);
    let (l, r) = (textured(w, h, 4), textured(w, h, 0));
    let opts = InferOptions {
        iterations: 1,
        ..InferOptions::default()
    };
    let reference = model
        .infer(ImageView::rgb(w, h, &l), ImageView::rgb(w, h, &r), &opts)
        .expect("rgb runs");

    let stride = 3 * w + 13;
    let (lb, rb) = (
        relayout(&l, w, h, PixelOrder::Bgr, stride),
        relayout(&r, w, h, PixelOrder::Bgr, stride),
    );
    let view = |data| ImageView {
        width: w,
        height: h,
        row_stride: stride,
        format: PixelOrder::Bgr,
        data,
    };
    let mut disparity = vec![f32::NAN; w * h];
    let mut occlusion = vec![f32::NAN; w * h];
    let planes = OutputPlanes {
        disparity: Some(&mut disparity),
        confidence: None,
        occlusion: Some(&mut occlusion),
    };
    let times = model
        .infer_into(view(&lb), view(&rb), &opts, planes)
        .expect("bgr runs");
    assert!(times.iter().any(|(s, _)| *s == "upsampling"));
    assert_eq!(disparity, reference.disparity);
    assert_eq!(occlusion, reference.occlusion);
}

#[test]
fn gray_view_replicates_luminance() {
    let model = model();
    let (w, h) = (64, 33);
    let (l, r) = (textured(w, h, 3), textured(w, h, 0));
    let gray_rgb = |rgb: &[u8]| -> Vec<u8> { rgb.chunks(3).flat_map(|p| [p[1]; 3]).collect() };
    let opts = InferOptions {
        iterations: 0,
        ..InferOptions::default()
    };
    let (lg, rg) = (gray_rgb(&l), gray_rgb(&r));
    let reference = model
        .infer(ImageView::rgb(w, h, &lg), ImageView::rgb(w, h, &rg), &opts)
        .expect("rgb runs");
    let (lv, rv) = (
        relayout(&l, w, h, PixelOrder::Gray, w),
        relayout(&r, w, h, PixelOrder::Gray, w),
    );
    let view = |data| ImageView {
        width: w,
        height: h,
        row_stride: w,
        format: PixelOrder::Gray,
        data,
    };
    let got = model.infer(view(&lv), view(&rv), &opts).expect("gray runs");
    assert_eq!(got.disparity, reference.disparity);
    assert_eq!(got.confidence, reference.confidence);
}

#[test]
fn bad_views_and_planes_are_errors() {
    let model = model();
    let (w, h) = (40, 32);
    let img = textured(w, h, 0);
    let opts = InferOptions::default();
    // Stride smaller than a row of RGB.
    let narrow = ImageView {
        width: w,
        height: h,
        row_stride: 3 * w - 1,
        format: PixelOrder::Rgb,
        data: &img,
    };
    assert!(matches!(
        model.infer(narrow, narrow, &opts),
        Err(InferError::ShortBuffer { .. })
    ));
    // Buffer one byte short.
    let short = ImageView::rgb(w, h, &img[..img.len() - 1]);
    assert!(matches!(
        model.infer(short, short, &opts),
        Err(InferError::ShortBuffer { .. })
    ));
    // Output plane of the wrong size.
    let mut small = vec![0.0; w * h - 1];
    let planes = OutputPlanes {
        disparity: Some(&mut small),
        ..OutputPlanes::default()
    };
    let v = ImageView::rgb(w, h, &img);
    assert!(matches!(
        model.infer_into(v, v, &opts, planes),
        Err(InferError::OutputSize { .. })
    ));
}

/// The wgpu backend builds the network input from the raw pixels on the
/// device (one upload of the view's bytes): it must equal the host's
/// construction for every pixel order, odd strides, and frames with and
/// without padding (the blurred border).
#[test]
fn the_gpu_builds_the_same_network_input_as_the_host() {
    use s2m2_core::CpuBackend;
    use s2m2_core::backend::Backend;
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    use s2m2_core::padding::PaddedLayout;

    let Some(gpu) = common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any)) else {
        return;
    };
    for (w, h) in [(64, 32), (77, 45), (33, 70), (5, 3)] {
        let (l, r) = (textured(w, h, 3), textured(w, h, 0));
        for order in [PixelOrder::Rgb, PixelOrder::Bgr, PixelOrder::Gray] {
            // A stride that is not a multiple of 4, and the packed one.
            for stride in [w * order.bytes_per_pixel(), w * order.bytes_per_pixel() + 3] {
                let (lb, rb) = (
                    relayout(&l, w, h, order, stride),
                    relayout(&r, w, h, order, stride),
                );
                let view = |data| ImageView {
                    width: w,
                    height: h,
                    row_stride: stride,
                    format: order,
                    data,
                };
                let layout = PaddedLayout::new(w, h);
                let want = CpuBackend
                    .prepare_input(view(&lb), view(&rb), &layout)
                    .expect("host input");
                let got = gpu
                    .prepare_input(view(&lb), view(&rb), &layout)
                    .expect("device input");
                let got = gpu.download(&got).expect("download");
                assert_eq!(got.shape, [2, 3, layout.padded_height, layout.padded_width]);
                let worst = got
                    .data
                    .iter()
                    .zip(&want.data)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0f32, f32::max);
                // One rounding of the division apart at most.
                assert!(
                    worst <= 1e-6,
                    "{w}x{h} {order:?} stride {stride}: differs by {worst}"
                );
            }
        }
    }
}
