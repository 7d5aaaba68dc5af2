//! The row-banded stages (stem, upsampling) give the same maps whatever the
//! band size: many small bands with halos against one band.

use std::path::Path;

use s2m2_core::{ImageView, InferOptions, Model};

fn textured(w: usize, h: usize, shift: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            let xs = x + shift;
            for c in 0..3 {
                let t = ((xs * 37 + y * 11 + c * 53) % 97) as f32 / 97.0;
                let wave = ((xs as f32 * 0.31).sin() + (y as f32 * 0.17 + c as f32).cos()) * 40.0;
                v.push((t * 120.0 + wave + 80.0).clamp(0.0, 255.0) as u8);
            }
        }
    }
    v
}

#[test]
fn small_bands_match_one_band() {
    let model =
        Model::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/weights.pth"))
            .expect("tiny fixture loads");
    // 150x90 pads to 160x96: bands also cross the padding.
    let (w, h) = (150, 90);
    let left = textured(w, h, 6);
    let right = textured(w, h, 0);
    let lv = ImageView::rgb(w, h, &left);
    let rv = ImageView::rgb(w, h, &right);
    let run = |band_floats| {
        let opts = InferOptions {
            iterations: 1,
            band_floats,
            ..InferOptions::default()
        };
        model.infer(lv, rv, &opts).expect("inference runs")
    };
    let whole = run(usize::MAX);
    // 3000 floats: one or two rows per band at every stage.
    let banded = run(3000);
    for (name, a, b) in [
        ("disparity", &whole.disparity, &banded.disparity),
        ("confidence", &whole.confidence, &banded.confidence),
        ("occlusion", &whole.occlusion, &banded.occlusion),
    ] {
        let scale = a.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let worst = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            worst <= 1e-5 * scale,
            "{name}: banded differs by {worst} (scale {scale})"
        );
    }
}

/// Large frames compute the left 1/2-scale features again for the upsampling
/// instead of holding them; both ways give the same maps, bit for bit.
#[test]
fn recomputed_half_scale_features_match_held_ones() {
    let model =
        Model::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/weights.pth"))
            .expect("tiny fixture loads");
    let (w, h) = (150, 90);
    let (left, right) = (textured(w, h, 5), textured(w, h, 0));
    let run = |hold_left_2x_floats| {
        let opts = InferOptions {
            iterations: 1,
            band_floats: 5000,
            hold_left_2x_floats,
            ..InferOptions::default()
        };
        model
            .infer(
                ImageView::rgb(w, h, &left),
                ImageView::rgb(w, h, &right),
                &opts,
            )
            .expect("inference runs")
    };
    let held = run(usize::MAX);
    let recomputed = run(0);
    assert_eq!(held.disparity, recomputed.disparity);
    assert_eq!(held.confidence, recomputed.confidence);
    assert_eq!(held.occlusion, recomputed.occlusion);
    assert!(held.disparity.iter().any(|&d| d != 0.0));
}
