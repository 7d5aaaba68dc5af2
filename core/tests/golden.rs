//! Golden parity: the CPU backend against the authors' float64 reference for
//! every case of the golden set (tolerances and the handling of the two
//! discontinuities are described in `s2m2_core::golden`).
//!
//! `tiny` ships with the repository; the other cases are read from
//! `S2M2_GOLDEN_DIR` (default: `../shared/golden` beside the checkout). When
//! `CI` is set a missing case fails; elsewhere it is reported as skipped.

mod common;

use std::path::{Path, PathBuf};

use s2m2_core::golden::{GoldenReport, check_case, check_case_with_weights};

fn golden_dir() -> PathBuf {
    std::env::var_os("S2M2_GOLDEN_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/golden"))
}

/// The case directory, or `None` (skip) when it is absent outside CI.
fn case(name: &str) -> Option<PathBuf> {
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    if fixture.join("golden.safetensors").exists() {
        return Some(fixture);
    }
    let dir = golden_dir().join(name);
    if dir.join("golden.safetensors").exists() {
        return Some(dir);
    }
    assert!(
        std::env::var_os("CI").is_none(),
        "golden case {name} not found at {}",
        dir.display()
    );
    eprintln!("skipped: golden case {name} not found at {}", dir.display());
    None
}

fn assert_passes(report: &GoldenReport) {
    println!("{report}");
    let failed: Vec<_> = report
        .rows
        .iter()
        .filter(|r| !r.passed)
        .map(|r| r.stage.as_str())
        .collect();
    assert!(
        report.passed(),
        "golden {} failed at {failed:?} (output share {:.4})",
        report.name,
        report.output_share
    );
    // Every stage the README lists is compared, not just a few.
    assert!(
        report.rows.len() >= 5,
        "only {} stages compared",
        report.rows.len()
    );
}

#[test]
fn tiny_from_pth() {
    let Some(dir) = case("tiny") else { return };
    let report = check_case(&dir).expect("tiny runs");
    assert_passes(&report);
    assert!(report.rows.len() > 50, "tiny records every stage");
}

#[test]
fn tiny_from_safetensors() {
    let Some(dir) = case("tiny") else { return };
    let weights = golden_dir().join("tiny/weights.safetensors");
    if !weights.exists() {
        assert!(
            std::env::var_os("CI").is_none(),
            "{} not found",
            weights.display()
        );
        eprintln!("skipped: {} not found", weights.display());
        return;
    }
    assert_passes(&check_case_with_weights(&dir, &weights).expect("tiny runs from safetensors"));
}

#[test]
fn tiny_ntr2_two_transformer_blocks() {
    let Some(dir) = case("tiny_ntr2") else { return };
    assert_passes(&check_case(&dir).expect("tiny_ntr2 runs"));
}

#[test]
fn tiny_sharp_with_an_argmax_near_tie() {
    let Some(dir) = case("tiny_sharp") else {
        return;
    };
    let report = check_case(&dir).expect("tiny_sharp runs");
    assert_passes(&report);
    let argmax = report
        .rows
        .iter()
        .find(|r| r.stage == "disp_init.argmax")
        .expect("argmax compared");
    assert!(
        argmax.excluded >= 1,
        "the near-tie pixels are pinned and excluded"
    );
    // The official float32 run flipped an argmax, so its errors after the
    // matching measure the flip (18 px on `global.disp`, max|ref| 9.5):
    // those stages are allowed rounding-level errors instead, far below
    // the values themselves, so that they can fail.
    for row in report.rows.iter().filter(|r| {
        [
            "disp_init.disp",
            "disp_init.conf",
            "global.",
            "local.",
            "out.",
        ]
        .iter()
        .any(|p| r.stage.starts_with(p))
    }) {
        assert!(
            row.allowed <= 0.01 * row.max_abs_reference,
            "{}: allowed {} against max|ref| {}",
            row.stage,
            row.allowed,
            row.max_abs_reference
        );
    }
}

#[test]
fn small_s_real_configuration() {
    let Some(dir) = case("small_S") else { return };
    assert_passes(&check_case(&dir).expect("small_S runs"));
}

#[test]
fn tiny_pad_size_not_a_multiple_of_32() {
    let Some(dir) = case("tiny_pad") else { return };
    let report = check_case(&dir).expect("tiny_pad runs");
    assert_passes(&report);
    for stage in ["pad.left", "pad.right", "out.disp", "out.conf", "out.occ"] {
        assert!(
            report.rows.iter().any(|r| r.stage == stage),
            "{stage} compared"
        );
    }
}

/// The same cases on the wgpu backend (lavapipe in CI), with the same
/// tolerances.
mod wgpu {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    use s2m2_core::golden::check_case_on;

    use super::{assert_passes, case};

    /// Any adapter, or `None` (skip) outside CI when there is none.
    fn backend() -> Option<GpuBackend> {
        crate::common::opened_or_skip(GpuBackend::new(&AdapterChoice::Any))
    }

    fn run(name: &str) -> Option<s2m2_core::golden::GoldenReport> {
        let dir = case(name)?;
        let be = backend()?;
        let report = check_case_on(be, &dir, &dir.join("weights.pth"))
            .unwrap_or_else(|e| panic!("{name} on wgpu: {e}"));
        assert_passes(&report);
        Some(report)
    }

    #[test]
    fn tiny() {
        if let Some(report) = run("tiny") {
            assert!(report.rows.len() > 50, "tiny records every stage");
        }
    }

    #[test]
    fn tiny_ntr2() {
        run("tiny_ntr2");
    }

    #[test]
    fn tiny_sharp() {
        if let Some(report) = run("tiny_sharp") {
            let argmax = report
                .rows
                .iter()
                .find(|r| r.stage == "disp_init.argmax")
                .expect("argmax compared");
            assert!(
                argmax.excluded >= 1,
                "the near-tie pixels are pinned and excluded"
            );
        }
    }

    #[test]
    fn tiny_pad() {
        if let Some(report) = run("tiny_pad") {
            assert!(report.rows.iter().any(|r| r.stage == "out.disp"));
        }
    }

    #[test]
    fn small_s() {
        run("small_S");
    }
}

/// The whole network on wgpu with a 1 MiB binding limit (the largest
/// weight of the tiny model is 0.6 MiB): the full-resolution tensors of the
/// upsampling are larger, so those operations run split, and the outputs
/// still match the reference with the same tolerances.
#[test]
fn tiny_on_wgpu_with_small_bindings() {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend};
    let Some(dir) = case("tiny") else { return };
    let Some(be) = common::opened_or_skip(GpuBackend::with_binding_limit(
        &AdapterChoice::Any,
        Some(1 << 20),
    )) else {
        return;
    };
    let ctx = be.context_handle();
    let report = s2m2_core::golden::check_case_on(be, &dir, &dir.join("weights.pth"))
        .unwrap_or_else(|e| panic!("tiny with small bindings: {e}"));
    assert_passes(&report);
    assert!(
        ctx.splits() > 0,
        "no operation was split: the limit proves nothing"
    );
    println!("{} operations split", ctx.splits());
}

/// Half precision (`GpuOptions::f16`) on the golden cases: it does not meet
/// the float32 tolerances, so this measures instead: the report is printed
/// (the numbers in the README come from it) and the output disparity must
/// stay within 0.05 px of the reference everywhere. The README quotes the
/// measured errors (9.0e-3 px for tiny, 8.6e-3 px for small_S on lavapipe)
/// as measurements and this bound as what is asserted: f16 rounding differs
/// between adapters, and a bound at the measurement would fail on them.
#[test]
fn half_precision_error_on_wgpu() {
    use s2m2_core::backend::gpu::{AdapterChoice, GpuBackend, GpuOptions, list_adapters};
    if !list_adapters().iter().any(|a| a.shader_f16) {
        assert!(
            std::env::var_os("CI").is_none(),
            "no adapter with SHADER_F16 in CI"
        );
        eprintln!("skipped: no adapter with SHADER_F16");
        return;
    }
    for name in ["tiny", "small_S"] {
        let Some(dir) = case(name) else { continue };
        let options = GpuOptions {
            f16: true,
            ..GpuOptions::default()
        };
        let be = GpuBackend::with_options(&AdapterChoice::Any, &options).expect("f16 backend");
        assert!(be.half_precision());
        let report = s2m2_core::golden::check_case_on(be, &dir, &dir.join("weights.pth"))
            .unwrap_or_else(|e| panic!("{name} in f16: {e}"));
        println!("{name}, f16:\n{report}");
        let worst = report.output_errors.iter().fold(0.0f64, |m, &e| m.max(e));
        println!(
            "{name}, f16: out.disp max error {worst:.3e} px; within 1e-3 px {:.2} %, 1e-2 px {:.2} %",
            report.output_share_within(1e-3) * 100.0,
            report.output_share_within(1e-2) * 100.0
        );
        assert!(
            !report.output_errors.is_empty(),
            "{name} has an output reference"
        );
        assert!(worst <= 0.05, "{name}: f16 disparity off by {worst} px");
    }
}
