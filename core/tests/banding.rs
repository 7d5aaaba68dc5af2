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
            upsample_band_floats: band_floats,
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
/// instead of holding them, from the stem's GroupNorm statistics (kept from
/// the whole pre-norm map, or gathered band by band by the two-pass stem);
/// every way gives the same maps, bit for bit.
#[test]
fn recomputed_half_scale_features_match_held_ones() {
    let model =
        Model::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/weights.pth"))
            .expect("tiny fixture loads");
    let (w, h) = (150, 90);
    let (left, right) = (textured(w, h, 5), textured(w, h, 0));
    let run = |hold_left_2x_floats, stem_two_pass| {
        let opts = InferOptions {
            iterations: 1,
            band_floats: 5000,
            upsample_band_floats: 5000,
            hold_left_2x_floats,
            stem_two_pass,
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
    let held = run(usize::MAX, false);
    assert!(held.disparity.iter().any(|&d| d != 0.0));
    for (what, other) in [
        ("recomputed", run(0, false)),
        ("recomputed, two-pass stem", run(0, true)),
        ("held, two-pass stem", run(usize::MAX, true)),
    ] {
        assert_eq!(held.disparity, other.disparity, "{what}: disparity");
        assert_eq!(held.confidence, other.confidence, "{what}: confidence");
        assert_eq!(held.occlusion, other.occlusion, "{what}: occlusion");
    }
}
