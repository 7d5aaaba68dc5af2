//! The golden check's pins of the network's threshold decisions: a decision
//! pinned the other way than the run would take it is taken as pinned (the
//! §5 `conf > 0.2` mask and the §6 in-image test), and nothing else changes
//! before the pinned stage. On the CPU backend and on wgpu (lavapipe in CI).

mod common;

use std::collections::BTreeMap;
use std::path::Path;

use s2m2_core::backend::Backend;
use s2m2_core::golden::case_input;
use s2m2_core::model::{ImageView, InferOptions, Model};
use s2m2_core::network::Pins;

type Taps = BTreeMap<String, Vec<f32>>;

fn run<B: Backend>(model: &Model<B>, pins: &Pins<'_>) -> Taps {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny");
    let (w, h, left, right) = case_input(&dir).expect("tiny input");
    let mut taps = Taps::new();
    let mut record = |stage: &str, t: &B::Tensor| {
        if stage == "global.mask" || stage.starts_with("local.iter0.") {
            let host = model.backend().download(t).expect("download");
            taps.insert(stage.to_owned(), host.data);
        }
    };
    model
        .infer_recorded(
            ImageView::rgb(w, h, &left),
            ImageView::rgb(w, h, &right),
            &InferOptions::default(),
            Some(&mut record),
            pins,
        )
        .expect("tiny runs");
    taps
}

fn check_pins<B: Backend>(backend: B) {
    let weights = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny/weights.pth");
    let model = Model::load_with(backend, &weights, &mut |_| {}).expect("tiny loads");
    let free = run(&model, &Pins::default());
    let mask = &free["global.mask"];
    let (occ, raw) = (&free["local.iter0.occ"], &free["local.iter0.occ_raw"]);
    // One pixel the mask leaves out and one it keeps, pinned the other way;
    // one visible pixel pinned outside the image.
    let off = mask
        .iter()
        .position(|&m| m == 0.0)
        .expect("a pixel below 0.2");
    let on = mask
        .iter()
        .position(|&m| m == 1.0)
        .expect("a pixel above 0.2");
    let seen = occ
        .iter()
        .zip(raw)
        .position(|(o, r)| o == r && *r > 0.0)
        .expect("a visible pixel");
    let pinned = run(
        &model,
        &Pins {
            mask: &[(off, true), (on, false)],
            visible: &[(0, seen, false)],
            ..Pins::default()
        },
    );
    let pmask = &pinned["global.mask"];
    assert_eq!((pmask[off], pmask[on]), (1.0, 0.0));
    for (i, (a, b)) in mask.iter().zip(pmask).enumerate() {
        if i != off && i != on {
            assert_eq!(a, b, "mask pixel {i} changed");
        }
    }
    assert_eq!(pinned["local.iter0.occ"][seen], 0.0);
    // An in-image pin that agrees with the run changes nothing.
    let agreed = run(
        &model,
        &Pins {
            visible: &[(0, seen, true)],
            ..Pins::default()
        },
    );
    assert_eq!(agreed["local.iter0.occ"], free["local.iter0.occ"]);
}

#[test]
fn pinned_threshold_decisions_are_taken_on_the_cpu() {
    check_pins(s2m2_core::CpuBackend);
}

#[test]
fn pinned_threshold_decisions_are_taken_on_wgpu() {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    if let Some(be) = common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any)) {
        check_pins(be);
    }
}
