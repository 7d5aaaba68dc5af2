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

/// A remap table that turns, scales and shifts the image, with positions
/// beyond the border, on exact pixel centres, and NaN.
fn warp_table(w: usize, h: usize) -> s2m2_core::depth::rectify::RemapTable {
    let (cx, cy) = (w as f32 / 2.0, h as f32 / 2.0);
    let (sin, cos) = (0.12f32.sin(), 0.12f32.cos());
    let mut map_x = Vec::with_capacity(w * h);
    let mut map_y = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            let (dx, dy) = (u as f32 - cx, v as f32 - cy);
            let (x, y) = if v == 1 {
                (u as f32, 2.0)
            } else if (u, v) == (2, 2) {
                (f32::NAN, 1.0)
            } else {
                (
                    cx + 1.07 * (cos * dx - sin * dy) + 0.3,
                    cy + 1.07 * (sin * dx + cos * dy) - 0.7,
                )
            };
            map_x.push(x);
            map_y.push(y);
        }
    }
    s2m2_core::depth::rectify::RemapTable {
        width: w,
        height: h,
        map_x,
        map_y,
    }
}

/// A raw pair rectified on the device builds the network input that the
/// host's remap followed by the host's construction builds: for every pixel
/// order, odd strides, and frames with and without padding.
#[test]
fn the_gpu_rectifies_and_builds_the_input_as_the_host() {
    use s2m2_core::CpuBackend;
    use s2m2_core::backend::Backend;
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    use s2m2_core::depth::rectify::{RemapTable, remap_pair};
    use s2m2_core::padding::PaddedLayout;
    use std::sync::Arc;

    let Some(gpu) = common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any)) else {
        return;
    };
    assert!(gpu.remaps_on_device());
    assert!(!CpuBackend.remaps_on_device());
    for (sizes_done, (w, h)) in [(64, 32), (77, 45), (33, 70)].into_iter().enumerate() {
        let (l, r) = (textured(w, h, 3), textured(w, h, 0));
        let tables: [Arc<RemapTable>; 2] = [Arc::new(warp_table(w, h)), Arc::new(warp_table(w, h))];
        let maps = [&tables[0], &tables[1]];
        for order in [PixelOrder::Rgb, PixelOrder::Bgr, PixelOrder::Gray] {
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
                    .prepare_remapped_input(view(&lb), view(&rb), maps, &layout)
                    .expect("host input");
                // The host's default is the host remap, then the host input.
                let (hl, hr) =
                    remap_pair(view(&lb), view(&rb), [&tables[0], &tables[1]]).expect("host remap");
                let by_hand = CpuBackend
                    .prepare_input(hl.view(), hr.view(), &layout)
                    .expect("host input");
                assert_eq!(want.data, by_hand.data);
                let got = gpu
                    .prepare_remapped_input(view(&lb), view(&rb), maps, &layout)
                    .expect("device input");
                let got = gpu.download(&got).expect("download");
                assert_eq!(got.shape, [2, 3, layout.padded_height, layout.padded_width]);
                // The device remapped (it holds the tables), not the host.
                assert_eq!(gpu.device_remap_tables(), 2 * (sizes_done + 1));
                // A remapped byte may round the other way where the device
                // fuses a multiply-add (one level: 2/255 in [-1, 1]); the
                // border cells then differ by that over a cell's pixels.
                let diffs: Vec<f32> = got
                    .data
                    .iter()
                    .zip(&want.data)
                    .map(|(a, b)| (a - b).abs())
                    .collect();
                let worst = diffs.iter().copied().fold(0.0f32, f32::max);
                let off = diffs.iter().filter(|&&d| d > 1e-6).count();
                assert!(
                    worst <= 2.0 / 255.0 + 1e-6 && off * 1000 <= diffs.len(),
                    "{w}x{h} {order:?} stride {stride}: {off} of {} values differ, by up to {worst}",
                    diffs.len()
                );
                eprintln!("{w}x{h} {order:?} stride {stride}: {off} values differ, worst {worst}");
            }
        }
    }
}

/// Beyond a binding the device hands the remap to the host: the same input.
#[test]
fn a_pair_beyond_a_binding_is_remapped_on_the_host() {
    use s2m2_core::CpuBackend;
    use s2m2_core::backend::Backend;
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    use s2m2_core::padding::PaddedLayout;
    use std::sync::Arc;

    let Some(gpu) = common::opened_or_skip(GpuBackend::with_binding_limit(
        &AdapterChoice::Any,
        Some(4096),
    )) else {
        return;
    };
    let (w, h) = (77, 45);
    let (l, r) = (textured(w, h, 3), textured(w, h, 0));
    let tables = [Arc::new(warp_table(w, h)), Arc::new(warp_table(w, h))];
    let layout = PaddedLayout::new(w, h);
    let (lv, rv) = (ImageView::rgb(w, h, &l), ImageView::rgb(w, h, &r));
    let want = CpuBackend
        .prepare_remapped_input(lv, rv, [&tables[0], &tables[1]], &layout)
        .expect("host input");
    let got = gpu
        .prepare_remapped_input(lv, rv, [&tables[0], &tables[1]], &layout)
        .expect("device input");
    let got = gpu.download(&got).expect("download");
    assert_eq!(gpu.device_remap_tables(), 0, "the device kept no table");
    let worst = got
        .data
        .iter()
        .zip(&want.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst <= 1e-6, "differs by {worst}");
}

/// The model runs a raw pair through remap tables as it runs the pair the
/// host rectified: the same planes on the CPU.
#[test]
fn a_remapped_pair_infers_as_the_pair_rectified_first() {
    use s2m2_core::depth::rectify::remap_pair;
    use std::sync::Arc;

    let model = model();
    let (w, h) = (70, 40);
    let (l, r) = (textured(w, h, 4), textured(w, h, 0));
    let opts = InferOptions {
        iterations: 1,
        ..InferOptions::default()
    };
    let tables = [Arc::new(warp_table(w, h)), Arc::new(warp_table(w, h))];
    let (rl, rr) = remap_pair(
        ImageView::rgb(w, h, &l),
        ImageView::rgb(w, h, &r),
        [&tables[0], &tables[1]],
    )
    .expect("remap");
    let want = model
        .infer(rl.view(), rr.view(), &opts)
        .expect("rectified pair");
    let mut disparity = vec![f32::NAN; w * h];
    let planes = OutputPlanes {
        disparity: Some(&mut disparity),
        confidence: None,
        occlusion: None,
    };
    model
        .infer_remapped_into_gated(
            ImageView::rgb(w, h, &l),
            ImageView::rgb(w, h, &r),
            [&tables[0], &tables[1]],
            &opts,
            planes,
            None,
        )
        .expect("remapped pair");
    assert_eq!(disparity, want.disparity);
    // Tables of two sizes are refused, not read past.
    let small = Arc::new(warp_table(w - 1, h));
    let planes = OutputPlanes {
        disparity: Some(&mut disparity),
        ..OutputPlanes::default()
    };
    assert!(matches!(
        model.infer_remapped_into_gated(
            ImageView::rgb(w, h, &l),
            ImageView::rgb(w, h, &r),
            [&tables[0], &small],
            &opts,
            planes,
            None,
        ),
        Err(InferError::Remap(_))
    ));
}
