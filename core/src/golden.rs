//! Checks the network against a golden case of the authors' implementation
//! (`weights.pth` + `golden.safetensors`, see the golden README).
//!
//! Every recorded stage is compared with the float64 reference (`f64.*`).
//! Allowed error: max(10 × the official float32 run's error at that stage
//! (`f32.*`), 1e-6 · max|ref|); cases without `f32.*` copies use 1e-4 · max|ref|,
//! After the global matching, when the official run flipped an argmax there
//! (its errors then measure the flip, not rounding), a stage is allowed
//! max(1e-4, 10 × the official run's relative error on the matching
//! probabilities) · max|ref| instead.
//!
//! The two discontinuities of the network — the argmax of the global
//! matching and the `conf > 0.2` test of the global refiner — may flip in a
//! correct float32 run where the reference sits within 1e-4 of them, and a
//! flip spreads through every later stage (in `tiny_sharp` one flipped pixel
//! moves 3 % of the output by more than 0.1 px). So the check removes what a
//! flip influences at its source: at pixels whose reference top-1/top-2 gap
//! is below the flip margin the argmax is pinned to the reference's choice,
//! and those pixels are left out of the `disp_init.argmax` comparison. The
//! margin is 1e-4, or twice the official float32 run's error on the
//! probabilities where that is larger: in `tiny_sharp` (volume values near
//! 8192) float32 rounding alone moves probabilities by 3.5e-4, so gaps below
//! that are ties at float32 precision. Pixels whose
//! reference confidence is within 1e-4 of 0.2 have their §5 mask pinned to
//! the reference's decision and are left out of `global.mask`; pixels whose
//! reference disparity after a local iteration is within 1e-4 · max(1,
//! max|disp|) of their column have the §6 in-image test pinned the same way
//! and are left out of that iteration's `occ`.
//! Everything else is compared in full, and `out.disp` must be within 1e-3 px
//! on at least 97 % of the pixels.

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use crate::backend::Backend;
use crate::backend::cpu::CpuBackend;
use crate::model::{ImageView, InferError, InferOptions, LoadError, Model};
use crate::network::Pins;
use crate::network::position::PositionTables;

/// Distance to a discontinuity below which a flip is legitimate (at least).
pub const FLIP_MARGIN: f64 = 1e-4;
/// Required share of output pixels within [`OUTPUT_PX_TOLERANCE`].
pub const OUTPUT_PX_SHARE: f64 = 0.97;
pub const OUTPUT_PX_TOLERANCE: f64 = 1e-3;

/// Errors of [`check_case`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GoldenError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("golden file {path}: {reason}")]
    Format { path: PathBuf, reason: String },
    #[error("golden tensor {name} is missing")]
    Missing { name: String },
    #[error("loading the case's weights: {0}")]
    Load(#[from] LoadError),
    #[error("running the network: {0}")]
    Infer(#[from] InferError),
}

/// One compared stage.
#[derive(Clone, Debug)]
pub struct StageRow {
    pub stage: String,
    pub max_abs_error: f64,
    pub max_abs_reference: f64,
    pub allowed: f64,
    /// Elements left out near a discontinuity.
    pub excluded: usize,
    pub passed: bool,
    pub note: String,
}

/// The outcome of one golden case.
#[derive(Clone, Debug)]
pub struct GoldenReport {
    pub name: String,
    pub rows: Vec<StageRow>,
    /// Share of output pixels within 1e-3 px of the reference disparity.
    pub output_share: f64,
    /// |output − reference| of the disparity, per pixel (empty if the case
    /// has no output reference).
    pub output_errors: Vec<f64>,
}

impl GoldenReport {
    pub fn passed(&self) -> bool {
        self.rows.iter().all(|r| r.passed) && self.output_share >= OUTPUT_PX_SHARE
    }

    /// Share of output pixels whose disparity is within `px` of the reference.
    pub fn output_share_within(&self, px: f64) -> f64 {
        let close = self.output_errors.iter().filter(|&&e| e <= px).count();
        close as f64 / self.output_errors.len().max(1) as f64
    }
}

impl fmt::Display for GoldenReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{:<28} {:>11} {:>11} {:>11} {:>8}  result",
            "stage", "max |err|", "max |ref|", "allowed", "excluded"
        )?;
        for r in &self.rows {
            writeln!(
                f,
                "{:<28} {:>11.3e} {:>11.3e} {:>11.3e} {:>8}  {}{}",
                r.stage,
                r.max_abs_error,
                r.max_abs_reference,
                r.allowed,
                r.excluded,
                if r.passed { "ok" } else { "FAIL" },
                if r.note.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", r.note)
                }
            )?;
        }
        writeln!(
            f,
            "out.disp within {OUTPUT_PX_TOLERANCE} px: {:.2} % of pixels (need {:.0} %)",
            100.0 * self.output_share,
            100.0 * OUTPUT_PX_SHARE
        )?;
        write!(
            f,
            "golden {}: {}",
            self.name,
            if self.passed() { "PASS" } else { "FAIL" }
        )
    }
}

/// A golden tensor as f64 values with its shape.
#[derive(Clone, Debug)]
struct Golden {
    shape: Vec<usize>,
    data: Vec<f64>,
}

fn read_golden(path: &Path) -> Result<BTreeMap<String, Golden>, GoldenError> {
    let bytes = std::fs::read(path).map_err(|source| GoldenError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| GoldenError::Format {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f64> = match view.dtype() {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
                .collect(),
            Dtype::F64 => raw
                .chunks_exact(8)
                .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])))
                .collect(),
            Dtype::I32 => raw
                .chunks_exact(4)
                .map(|b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
                .collect(),
            Dtype::U8 => raw.iter().map(|&b| b as f64).collect(),
            other => {
                return Err(GoldenError::Format {
                    path: path.to_path_buf(),
                    reason: format!("{name}: dtype {other:?}"),
                });
            }
        };
        out.insert(
            name,
            Golden {
                shape: view.shape().to_vec(),
                data,
            },
        );
    }
    Ok(out)
}

fn input_image(
    g: &BTreeMap<String, Golden>,
    name: &str,
) -> Result<(usize, usize, Vec<u8>), GoldenError> {
    let t = g
        .get(name)
        .ok_or_else(|| GoldenError::Missing { name: name.into() })?;
    match t.shape[..] {
        [h, w, 3] => Ok((w, h, t.data.iter().map(|&v| v as u8).collect())),
        _ => Err(GoldenError::Missing {
            name: format!("{name} as [H, W, 3]"),
        }),
    }
}

fn max_abs(v: &[f64]) -> f64 {
    v.iter().fold(0.0, |m, x| m.max(x.abs()))
}

fn max_diff(a: &[f64], b: &[f64], keep: impl Fn(usize) -> bool) -> (f64, usize) {
    let mut excluded = 0;
    let mut worst = 0.0f64;
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        if !keep(i) {
            excluded += 1;
            continue;
        }
        let d = (x - y).abs();
        worst = if d.is_nan() {
            f64::INFINITY
        } else {
            worst.max(d)
        };
    }
    (worst, excluded)
}

/// Runs one case directory with its `weights.pth`.
pub fn check_case(dir: &Path) -> Result<GoldenReport, GoldenError> {
    check_case_with_weights(dir, &dir.join("weights.pth"))
}

/// The case's input pair: width, height, left and right packed RGB.
pub fn case_input(dir: &Path) -> Result<(usize, usize, Vec<u8>, Vec<u8>), GoldenError> {
    let golden = read_golden(&dir.join("golden.safetensors"))?;
    let (w, h, left) = input_image(&golden, "input.left")?;
    let (_, _, right) = input_image(&golden, "input.right")?;
    Ok((w, h, left, right))
}

/// Runs one case directory with the given weights file (`.pth` or `.safetensors`).
pub fn check_case_with_weights(dir: &Path, weights: &Path) -> Result<GoldenReport, GoldenError> {
    check_case_on(CpuBackend, dir, weights)
}

/// Runs one case directory on `backend` with the given weights file.
pub fn check_case_on<B: Backend>(
    backend: B,
    dir: &Path,
    weights: &Path,
) -> Result<GoldenReport, GoldenError> {
    let name = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let golden = read_golden(&dir.join("golden.safetensors"))?;
    let model = Model::load_with(backend, weights, &mut |_| {})?;
    let (w, h, left) = input_image(&golden, "input.left")?;
    let (wr, hr, right) = input_image(&golden, "input.right")?;
    let mut taps: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    let mut failed_download = None;
    let mut record = |stage: &str, t: &B::Tensor| match model.backend().download(t) {
        Ok(host) => {
            taps.insert(
                stage.to_string(),
                host.data.iter().map(|&v| v as f64).collect(),
            );
        }
        Err(e) => {
            failed_download.get_or_insert(e);
        }
    };
    let (matches, mask, visible) = (
        near_ties(&golden),
        mask_pins(&golden),
        visibility_pins(&golden),
    );
    let pins = Pins {
        matches: &matches,
        mask: &mask,
        visible: &visible,
    };
    let maps = model.infer_recorded(
        ImageView::rgb(w, h, &left),
        ImageView::rgb(wr, hr, &right),
        &InferOptions::default(),
        Some(&mut record),
        &pins,
    )?;
    if let Some(e) = failed_download {
        return Err(GoldenError::Infer(e.into()));
    }
    // The cropped outputs are what the padded case records.
    for (stage, plane) in [
        ("out.disp", &maps.disparity),
        ("out.conf", &maps.confidence),
        ("out.occ", &maps.occlusion),
    ] {
        taps.insert(stage.into(), plane.iter().map(|&v| v as f64).collect());
    }
    derive_matching_stages(&mut taps, &golden);
    if let Some(pe) = golden.get("f64.pyramid.pe") {
        let hw = pe.shape[0];
        let (h32, w32) = (h.div_ceil(32), w.div_ceil(32));
        if h32 * w32 == hw {
            let t = PositionTables::new(h32, w32);
            let mut v = Vec::with_capacity(hw * hw * 32);
            for i in 0..hw {
                for j in 0..hw {
                    v.extend(t.pair(i, j).iter().map(|&x| x as f64));
                }
            }
            taps.insert("pyramid.pe".into(), v);
        }
    }
    let rows = compare(&golden, &taps, &pins);
    let output_errors: Vec<f64> = match (golden.get("f64.out.disp"), taps.get("out.disp")) {
        (Some(r), Some(o)) if r.data.len() == o.len() => {
            r.data.iter().zip(o).map(|(a, b)| (a - b).abs()).collect()
        }
        _ => Vec::new(),
    };
    let mut report = GoldenReport {
        name,
        rows,
        output_share: 0.0,
        output_errors,
    };
    if !report.output_errors.is_empty() {
        report.output_share = report.output_share_within(OUTPUT_PX_TOLERANCE);
    }
    Ok(report)
}

/// Top-2 gap below which an argmax may flip in a correct float32 run.
fn argmax_margin(golden: &BTreeMap<String, Golden>) -> f64 {
    match (
        golden.get("f32.disp_init.prob"),
        golden.get("f64.disp_init.prob"),
    ) {
        (Some(a), Some(b)) => FLIP_MARGIN.max(2.0 * max_diff(&a.data, &b.data, |_| true).0),
        _ => FLIP_MARGIN,
    }
}

/// `(pixel, reference argmax)` where the reference's top-2 gap is below the margin.
fn near_ties(golden: &BTreeMap<String, Golden>) -> Vec<(usize, usize)> {
    let margin = argmax_margin(golden);
    match (
        golden.get("f64.disp_init.argmax_gap"),
        golden.get("f64.disp_init.argmax"),
    ) {
        (Some(gap), Some(arg)) => gap
            .data
            .iter()
            .zip(&arg.data)
            .enumerate()
            .filter(|(_, (g, _))| **g < margin)
            .map(|(i, (_, &a))| (i, a as usize))
            .collect(),
        _ => Vec::new(),
    }
}

/// `(pixel, conf > 0.2)` of the reference where its confidence lies within
/// [`FLIP_MARGIN`] of the §5 threshold: the decisions a float32 run may take
/// the other way, pinned to the reference's.
fn mask_pins(golden: &BTreeMap<String, Golden>) -> Vec<(usize, bool)> {
    golden.get("f64.disp_init.conf").map_or_else(Vec::new, |g| {
        g.data
            .iter()
            .enumerate()
            .filter(|(_, v)| (**v - 0.2).abs() < FLIP_MARGIN)
            .map(|(i, &v)| (i, v > 0.2))
            .collect()
    })
}

/// `(iteration, pixel, column − disp ≥ 0)` of the reference where its
/// disparity after an iteration lies within `FLIP_MARGIN · max(1, max|disp|)`
/// of the pixel's column: the §6 in-image decisions a float32 run may take
/// the other way, pinned to the reference's.
fn visibility_pins(golden: &BTreeMap<String, Golden>) -> Vec<(usize, usize, bool)> {
    let mut pins = Vec::new();
    for iter in 0.. {
        let Some(g) = golden.get(&format!("f64.local.iter{iter}.disp")) else {
            break;
        };
        let Some(&w) = g.shape.last() else { break };
        let margin = FLIP_MARGIN * max_abs(&g.data).max(1.0);
        for (i, &d) in g.data.iter().enumerate() {
            let from_edge = (i % w.max(1)) as f64 - d;
            if from_edge.abs() < margin {
                pins.push((iter, i, from_edge >= 0.0));
            }
        }
    }
    pins
}

/// Stages the network does not keep, computed from what it taps: the raw
/// volume from the matching features, and argmax / top-2 gap from the
/// probabilities.
fn derive_matching_stages(
    taps: &mut BTreeMap<String, Vec<f64>>,
    golden: &BTreeMap<String, Golden>,
) {
    let Some(shape) = golden.get("f64.disp_init.prob").map(|g| g.shape.clone()) else {
        return;
    };
    let [_, h, w, _] = shape[..] else { return };
    if let (Some(l), Some(r)) = (
        taps.get("disp_init.left_features"),
        taps.get("disp_init.right_features"),
    ) {
        let c = l.len() / (h * w).max(1);
        let mut cv = vec![0.0; h * w * w];
        for row in 0..h {
            for i in 0..w {
                for j in 0..w {
                    cv[(row * w + i) * w + j] = (0..c)
                        .map(|ch| l[(ch * h + row) * w + i] * r[(ch * h + row) * w + j])
                        .sum();
                }
            }
        }
        taps.insert("disp_init.cv".into(), cv);
    }
    if let Some(p) = taps.get("disp_init.prob") {
        let mut argmax = Vec::with_capacity(h * w);
        let mut gap = Vec::with_capacity(h * w);
        for row in p.chunks(w) {
            let mut best = 0;
            for (j, &v) in row.iter().enumerate() {
                if v > row[best] {
                    best = j;
                }
            }
            let second = row
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != best)
                .fold(f64::MIN, |m, (_, &v)| m.max(v));
            argmax.push(best as f64);
            gap.push(row[best] - second);
        }
        taps.insert("disp_init.argmax".into(), argmax);
        taps.insert("disp_init.argmax_gap".into(), gap);
    }
}

/// Whether the official float32 run chose another match than the float64
/// reference at some pixel (its later stages then carry that flip).
fn official_run_flipped(golden: &BTreeMap<String, Golden>) -> bool {
    match (
        golden.get("f32.disp_init.argmax"),
        golden.get("f64.disp_init.argmax"),
    ) {
        (Some(a), Some(b)) => a.data.iter().zip(&b.data).any(|(x, y)| x != y),
        _ => false,
    }
}

/// Stages computed from the global matching's choice (NETWORK.md §4 on):
/// an argmax flip reaches each of them.
fn after_matching(stage: &str) -> bool {
    matches!(
        stage,
        "disp_init.argmax" | "disp_init.disp" | "disp_init.conf" | "disp_init.occ"
    ) || ["global.", "local.", "up4x.", "up1x.", "out."]
        .iter()
        .any(|p| stage.starts_with(p))
}

fn compare(
    golden: &BTreeMap<String, Golden>,
    taps: &BTreeMap<String, Vec<f64>>,
    pins: &Pins<'_>,
) -> Vec<StageRow> {
    let has_f32 = golden.keys().any(|k| k.starts_with("f32."));
    let official_flipped = official_run_flipped(golden);
    let post_flip_relative = match (
        golden.get("f32.disp_init.prob"),
        golden.get("f64.disp_init.prob"),
    ) {
        (Some(a), Some(b)) => {
            (10.0 * max_diff(&a.data, &b.data, |_| true).0 / max_abs(&b.data).max(1e-30)).max(1e-4)
        }
        _ => 1e-4,
    };
    // The pinned pixels, left out of their stage's comparison.
    let flags = |stage: &str, pixels: &mut dyn Iterator<Item = usize>| -> Option<Vec<bool>> {
        let mut f = vec![false; golden.get(&format!("f64.{stage}"))?.data.len()];
        for i in pixels {
            if let Some(x) = f.get_mut(i) {
                *x = true;
            }
        }
        Some(f)
    };
    let near_argmax = flags("disp_init.argmax", &mut pins.matches.iter().map(|p| p.0));
    let near_mask = flags("global.mask", &mut pins.mask.iter().map(|p| p.0));
    let near_edge: BTreeMap<String, Vec<bool>> = (0..)
        .map_while(|iter| {
            let stage = format!("local.iter{iter}.occ");
            let pixels = &mut pins.visible.iter().filter(|p| p.0 == iter).map(|p| p.1);
            flags(&stage, pixels).map(|f| (stage, f))
        })
        .collect();
    let mut rows = Vec::new();
    for (key, reference) in golden {
        let Some(stage) = key.strip_prefix("f64.") else {
            continue;
        };
        if stage.ends_with(".float64") {
            continue;
        }
        let max_ref = max_abs(&reference.data);
        let Some(ours) = taps.get(stage) else {
            rows.push(StageRow {
                stage: stage.into(),
                max_abs_error: f64::INFINITY,
                max_abs_reference: max_ref,
                allowed: 0.0,
                excluded: 0,
                passed: false,
                note: "not produced".into(),
            });
            continue;
        };
        if ours.len() != reference.data.len() {
            rows.push(StageRow {
                stage: stage.into(),
                max_abs_error: f64::INFINITY,
                max_abs_reference: max_ref,
                allowed: 0.0,
                excluded: 0,
                passed: false,
                note: format!(
                    "{} values, reference has {}",
                    ours.len(),
                    reference.data.len()
                ),
            });
            continue;
        }
        // After an argmax the official float32 run flipped, its errors come
        // from the flip, not from rounding (in `tiny_sharp` they exceed the
        // values themselves). Those stages are allowed 10 × the official
        // run's relative error on the matching probabilities (the last stage
        // before the flip: rounding only, and large in `tiny_sharp`, whose
        // volume values reach 8192), at least 1e-4, times their own max|ref|.
        let after_flip = official_flipped && after_matching(stage);
        let official = golden
            .get(&format!("f32.{stage}"))
            .map(|f| max_diff(&f.data, &reference.data, |_| true).0);
        let mut allowed = match (has_f32, official) {
            _ if after_flip => post_flip_relative * max_ref,
            (true, Some(e)) => (10.0 * e).max(1e-6 * max_ref),
            (true, None) => 1e-6 * max_ref,
            (false, _) => 1e-4 * max_ref,
        };
        if stage == "pyramid.pe" {
            // The reference rounds its linspaces to float32 (NETWORK.md §2).
            allowed = allowed.max(1e-6);
        }
        // Per-pixel exclusions near the discontinuities (1/4-scale pixel index).
        let flagged: Option<&Vec<bool>> = match stage {
            "disp_init.argmax" => near_argmax.as_ref(),
            "global.mask" => near_mask.as_ref(),
            _ => near_edge.get(stage),
        };
        let (err, excluded) = match flagged {
            Some(f) => max_diff(ours, &reference.data, |i| {
                !f.get(i).copied().unwrap_or(false)
            }),
            None => max_diff(ours, &reference.data, |_| true),
        };
        let exact = matches!(stage, "disp_init.argmax" | "global.mask");
        if exact {
            allowed = 0.0;
        }
        rows.push(StageRow {
            stage: stage.into(),
            max_abs_error: err,
            max_abs_reference: max_ref,
            allowed,
            excluded,
            passed: err <= allowed,
            note: String::new(),
        });
    }
    rows
}
