//! The planner against the executor: the units a plan lists are the units
//! the forward pass runs, every plan gives the unbudgeted maps bit for bit
//! on the CPU, and a gate can stop a pass between units.

mod common;

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use s2m2_core::backend::BackendError;
use s2m2_core::golden::case_input;
use s2m2_core::network::band::UnitGate;
use s2m2_core::plan::{Plan, PlanRequest, plan};
use s2m2_core::{DepthMaps, ImageView, InferError, InferOptions, Model, OutputPlanes};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn golden_dir() -> PathBuf {
    std::env::var_os("S2M2_GOLDEN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden"))
}

fn tiny() -> Model {
    Model::load(&fixture("tiny/weights.pth")).expect("tiny fixture loads")
}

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

/// Records the stage of every unit boundary; stops after `stop_after` if set.
#[derive(Default)]
struct Recorder {
    stages: Mutex<Vec<&'static str>>,
    stop_after: Option<usize>,
}

impl UnitGate for Recorder {
    fn unit_done(&self, stage: &'static str) -> Result<(), BackendError> {
        let mut s = self.stages.lock().expect("not poisoned");
        s.push(stage);
        match self.stop_after {
            Some(n) if s.len() >= n => Err(BackendError::Device("stopped by the test".into())),
            _ => Ok(()),
        }
    }
}

fn run(
    model: &Model,
    w: usize,
    h: usize,
    l: &[u8],
    r: &[u8],
    opts: &InferOptions,
    gate: &dyn UnitGate,
) -> Result<DepthMaps, InferError> {
    let n = w * h;
    let (mut d, mut c, mut o) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let stage_times = model.infer_into_gated(
        ImageView::rgb(w, h, l),
        ImageView::rgb(w, h, r),
        opts,
        OutputPlanes {
            disparity: Some(&mut d),
            confidence: Some(&mut c),
            occlusion: Some(&mut o),
        },
        gate,
    )?;
    Ok(DepthMaps {
        width: w,
        height: h,
        disparity: d,
        confidence: c,
        occlusion: o,
        stage_times,
    })
}

fn options_of(p: &Plan, iterations: usize) -> InferOptions {
    let mut opts = InferOptions {
        iterations,
        ..InferOptions::default()
    };
    p.full.settings.apply(&mut opts);
    opts
}

fn same_bits(a: &DepthMaps, b: &DepthMaps) -> bool {
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    bits(&a.disparity) == bits(&b.disparity)
        && bits(&a.confidence) == bits(&b.confidence)
        && bits(&a.occlusion) == bits(&b.occlusion)
}

/// Plans that exercise every setting for a frame: the open plan, forced
/// band counts, budgets between the minimum and the open peak, a unit target.
fn plans_for(model: &Model, w: usize, h: usize, iterations: usize) -> Vec<(String, Plan)> {
    let base = PlanRequest {
        iterations,
        ..PlanRequest::new(model.config(), w, h)
    };
    let open = plan(&base).expect("open plan");
    let (min, peak) = (open.full.minimum_bytes, open.full.peak_bytes);
    let mut out = vec![("open".to_string(), open.clone())];
    for bands in [2, 3, 5] {
        if let Ok(p) = plan(&PlanRequest {
            bands: Some(bands),
            ..base.clone()
        }) {
            out.push((format!("{bands} bands"), p));
        }
    }
    for budget in [min, min + (peak - min) / 3, min + 2 * (peak - min) / 3] {
        let p = plan(&PlanRequest {
            memory_budget: Some(budget),
            ..base.clone()
        })
        .expect("fits");
        assert!(p.full.peak_bytes <= budget);
        out.push((format!("budget {budget}"), p));
    }
    let target = open.full.longest_unit_ms() / 8.0;
    let p = plan(&PlanRequest {
        unit_target_ms: Some(target),
        ..base.clone()
    })
    .expect("plans");
    out.push(("unit target".into(), p));
    out
}

#[test]
fn the_executor_runs_exactly_the_units_the_plan_lists() {
    let model = tiny();
    for (w, h) in [(96, 64), (97, 65), (200, 130), (320, 240)] {
        let (l, r) = (textured(w, h, 5), textured(w, h, 0));
        for (name, p) in plans_for(&model, w, h, 2) {
            let gate = Recorder::default();
            run(&model, w, h, &l, &r, &options_of(&p, 2), &gate).expect("runs");
            let ran = gate.stages.into_inner().expect("not poisoned");
            let planned: Vec<&str> = p.full.units.iter().map(|u| u.stage).collect();
            // The plan's last unit is the tail after the last boundary.
            // One unit per boundary: the pass ends at the last one.
            assert_eq!(ran, planned, "{w}x{h} {name}");
        }
    }
}

#[test]
fn every_plan_gives_the_unbudgeted_maps_bit_for_bit() {
    let model = tiny();
    for (w, h) in [(97, 65), (320, 240)] {
        let (l, r) = (textured(w, h, 7), textured(w, h, 0));
        let reference = model
            .infer(
                ImageView::rgb(w, h, &l),
                ImageView::rgb(w, h, &r),
                &InferOptions::default(),
            )
            .expect("runs");
        let mut distinct = std::collections::HashSet::new();
        for (name, p) in plans_for(&model, w, h, 3) {
            distinct.insert(format!("{:?}", p.full.settings));
            let maps = run(
                &model,
                w,
                h,
                &l,
                &r,
                &options_of(&p, 3),
                &Recorder::default(),
            )
            .expect("runs");
            assert!(
                same_bits(&maps, &reference),
                "{w}x{h} {name}: {:?}",
                p.full.settings
            );
        }
        // The plans really differ (bands, two-pass stem, recomputed features, matching bands).
        assert!(distinct.len() >= 4, "{w}x{h}: {distinct:?}");
    }
}

#[test]
fn every_golden_case_is_bit_identical_under_budgets_and_bands() {
    let mut cases = vec![fixture("tiny")];
    for name in ["tiny_ntr2", "tiny_sharp", "tiny_pad", "small_S"] {
        let dir = golden_dir().join(name);
        if dir.join("golden.safetensors").exists() {
            cases.push(dir);
        } else {
            assert!(
                std::env::var_os("CI").is_none(),
                "golden case {name} missing in CI"
            );
            eprintln!("skipped: golden case {name} not found at {}", dir.display());
        }
    }
    for dir in cases {
        let weights = if dir.join("weights.pth").exists() {
            dir.join("weights.pth")
        } else {
            fixture("tiny/weights.pth")
        };
        let model = Model::load(&weights).expect("loads");
        let (w, h, l, r) = case_input(&dir).expect("case input");
        let reference = model
            .infer(
                ImageView::rgb(w, h, &l),
                ImageView::rgb(w, h, &r),
                &InferOptions::default(),
            )
            .expect("runs");
        for (name, p) in plans_for(&model, w, h, 3) {
            let maps = run(
                &model,
                w,
                h,
                &l,
                &r,
                &options_of(&p, 3),
                &Recorder::default(),
            )
            .expect("runs");
            assert!(same_bits(&maps, &reference), "{} {name}", dir.display());
        }
    }
}

#[test]
fn a_gate_error_stops_the_pass_and_the_next_pass_runs() {
    let model = tiny();
    let (w, h) = (200, 130);
    let (l, r) = (textured(w, h, 5), textured(w, h, 0));
    let p = plan(&PlanRequest {
        bands: Some(4),
        ..PlanRequest::new(model.config(), w, h)
    })
    .expect("plans");
    let opts = options_of(&p, 3);
    let stopping = Recorder {
        stop_after: Some(5),
        ..Recorder::default()
    };
    let err = run(&model, w, h, &l, &r, &opts, &stopping).expect_err("stopped");
    assert!(err.to_string().contains("stopped by the test"), "{err}");
    assert_eq!(stopping.stages.lock().expect("not poisoned").len(), 5);
    let again = run(&model, w, h, &l, &r, &opts, &Recorder::default()).expect("runs again");
    let reference = model
        .infer(
            ImageView::rgb(w, h, &l),
            ImageView::rgb(w, h, &r),
            &InferOptions::default(),
        )
        .expect("runs");
    assert!(same_bits(&again, &reference));
}

#[test]
fn the_preview_input_is_the_downscaled_pair() {
    let (w, h) = (97, 65);
    let l = textured(w, h, 3);
    let small = s2m2_core::input::downscale(ImageView::rgb(w, h, &l), 4).expect("downscales");
    assert_eq!((small.width, small.height), (25, 17));
    // An independent mean of one interior block.
    let (bx, by) = (3, 2);
    for c in 0..3 {
        let mut sum = 0u32;
        for y in 4 * by..4 * by + 4 {
            for x in 4 * bx..4 * bx + 4 {
                sum += u32::from(l[3 * (y * w + x) + c]);
            }
        }
        assert_eq!(
            u32::from(small.data[3 * (by * 25 + bx) + c]),
            (sum + 8) / 16
        );
    }
}

/// On wgpu (lavapipe in CI) the plans' settings keep the maps within the
/// golden tolerance of the unbudgeted GPU run (the device sums in other
/// orders, so bits may differ); the stem's two-pass GroupNorm is a CPU
/// setting, and the planner never picks it for wgpu.
#[test]
fn on_wgpu_every_plan_stays_within_tolerance_of_the_unbudgeted_run() {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    use s2m2_core::plan::PlanBackend;
    let Some(backend) = common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any)) else {
        return;
    };
    let model = Model::load_with(backend, &fixture("tiny/weights.pth"), &mut |_| {})
        .expect("loads on wgpu");
    let (w, h) = (97, 65);
    let (l, r) = (textured(w, h, 7), textured(w, h, 0));
    let reference = model
        .infer(
            ImageView::rgb(w, h, &l),
            ImageView::rgb(w, h, &r),
            &InferOptions::default(),
        )
        .expect("runs");
    let base = PlanRequest {
        backend: PlanBackend::Wgpu,
        ..PlanRequest::new(model.config(), w, h)
    };
    let open = plan(&base).expect("plans");
    let mut tried = 0;
    for p in [
        plan(&PlanRequest {
            bands: Some(3),
            ..base.clone()
        })
        .expect("plans"),
        plan(&PlanRequest {
            memory_budget: Some(open.full.minimum_bytes),
            ..base.clone()
        })
        .expect("plans"),
        plan(&PlanRequest {
            unit_target_ms: Some(open.full.longest_unit_ms() / 8.0),
            ..base.clone()
        })
        .expect("plans"),
    ] {
        assert!(!p.full.settings.stem_two_pass);
        let mut opts = InferOptions::default();
        p.full.settings.apply(&mut opts);
        let maps = model
            .infer(ImageView::rgb(w, h, &l), ImageView::rgb(w, h, &r), &opts)
            .expect("runs");
        let worst = maps
            .disparity
            .iter()
            .zip(&reference.disparity)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // The golden tolerance of out.disp (1e-3 px on ≥ 97 % of pixels); the
        // same device and kernels give far less.
        let within = maps
            .disparity
            .iter()
            .zip(&reference.disparity)
            .filter(|(a, b)| (*a - *b).abs() <= 1e-3)
            .count();
        assert!(
            within as f64 >= 0.97 * maps.disparity.len() as f64,
            "{:?}: worst {worst}",
            p.full.settings
        );
        tried += 1;
    }
    assert_eq!(tried, 3);
}
