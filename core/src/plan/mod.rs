//! The tiling planner: how one exact forward pass of a frame is cut into
//! work units that fit a memory budget.
//!
//! A plan is data. For a network size, a frame size, a backend and a budget
//! it chooses the executor's settings — how tall the row bands of the local
//! chains are, whether the left 1/2-scale features are held or computed
//! again for the upsampling, whether the stem's pre-norm features are held
//! or computed again band by band (its GroupNorm statistics gathered first),
//! how many rows of the global matching one unit takes — and states the
//! predicted peak working memory and the predicted cost of every unit.
//!
//! Every setting gives the same maps bit for bit on the CPU backend: the
//! 1/32-scale levels (whose 2-D attention sees the whole frame) are always
//! computed whole, and what crosses them at 1/4 scale is held whole; only
//! the local chains between them are banded, with halos, and the matching's
//! epipolar rows stay whole. Independent strips, which would lose the 1/32
//! context, are not something this planner makes.
//!
//! The prediction comes from running the graph itself on [`ledger`], a
//! shape-only backend that books every tensor's bytes while it lives and
//! each kernel's scratch: the units are the executor's gate calls.

pub mod ledger;

use std::fmt;

use crate::backend::BackendError;
use crate::model::InferOptions;
use crate::network::band::BAND_FLOATS;
use crate::network::params::{MissingParam, ParamSource};
use crate::network::{ForwardOptions, Network, NetworkConfig};
use crate::padding::PaddedLayout;
use ledger::LedgerBackend;

/// One mebibyte.
pub const MIB: u64 = 1 << 20;

/// Bytes the CPU kernels hold per worker thread beyond what the ledger
/// books (GEMM packing, per-task vectors), measured.
const THREAD_OVERHEAD: u64 = 6 * MIB;

/// The smallest band intermediate the planner goes down to (floats, 4 MiB):
/// below it the halos cost far more than the memory saved (measured with S
/// at 1216x1024: 64 Ki-float bands held 300 MiB against 354 MiB at 4 Mi
/// floats, but took 4.2x as long).
const MIN_BAND_FLOATS: usize = 1 << 20;
/// Largest upsampling band the planner grows to (256 MiB per intermediate):
/// beyond it the halos cost less than 5 % even at 2448×2048.
const MAX_UPSAMPLE_BAND_FLOATS: usize = 64 << 20;

/// Under a unit target, the most extra work (halo rows computed again) that
/// smaller bands may add to a pass: preemption's throughput cost.
const UNIT_TARGET_EXTRA_WORK: f64 = 0.03;

/// Default device speed for cost predictions, GFLOP/s, until the daemon has
/// measured its own (two CPU cores; a GPU is far faster).
pub const DEFAULT_GFLOPS_CPU: f64 = 40.0;
pub const DEFAULT_GFLOPS_GPU: f64 = 5000.0;

/// Which backend the plan is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PlanBackend {
    /// Tensors in host memory; every setting available.
    Cpu,
    /// Tensors in device memory; the stem's two-pass GroupNorm is not
    /// available there (its statistics would need a read-back), so the
    /// minimum is higher.
    Wgpu,
}

impl PlanBackend {
    pub fn as_str(self) -> &'static str {
        match self {
            PlanBackend::Cpu => "cpu",
            PlanBackend::Wgpu => "wgpu",
        }
    }
}

/// What to plan.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanRequest {
    pub config: NetworkConfig,
    /// Local refinement iterations.
    pub iterations: usize,
    /// Frame size before padding.
    pub width: usize,
    pub height: usize,
    pub backend: PlanBackend,
    /// Worker threads of the CPU backend (per-thread scratch).
    pub threads: usize,
    /// Working memory allowed for the pass, bytes (`None`: no limit).
    pub memory_budget: Option<u64>,
    /// Force this many bands for the 1/4-scale refinement chains (the
    /// request's `tiling`; the other chains follow in proportion).
    pub bands: Option<usize>,
    /// Also plan a preview pass on the frame downscaled by 2 or 4.
    pub preview_scale: Option<usize>,
    /// How long one unit should take, ms (bands are cut down to it).
    pub unit_target_ms: Option<f64>,
    /// Device speed for the cost predictions, GFLOP/s.
    pub gflops: f64,
}

impl PlanRequest {
    /// A request with the defaults: 3 iterations, the CPU with rayon's
    /// threads, no budget, no preview, no unit target.
    pub fn new(config: NetworkConfig, width: usize, height: usize) -> Self {
        Self {
            config,
            iterations: crate::model::MAX_ITERATIONS,
            width,
            height,
            backend: PlanBackend::Cpu,
            threads: rayon::current_num_threads(),
            memory_budget: None,
            bands: None,
            preview_scale: None,
            unit_target_ms: None,
            gflops: DEFAULT_GFLOPS_CPU,
        }
    }
}

/// The executor's settings a plan chose.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanSettings {
    /// Floats per band intermediate ([`InferOptions::band_floats`]).
    pub band_floats: usize,
    /// Floats per band intermediate of the upsampling
    /// ([`InferOptions::upsample_band_floats`]).
    pub upsample_band_floats: usize,
    /// The left 1/2-scale features are held from the stem to the upsampling.
    pub hold_left_2x: bool,
    /// The stem gathers GroupNorm statistics band by band.
    pub stem_two_pass: bool,
    /// Rows of 1/4 scale per global-matching unit (0: one unit).
    pub match_band_rows: usize,
}

impl PlanSettings {
    /// These settings applied to `opts` (iterations and sign stay).
    pub fn apply(&self, opts: &mut InferOptions) {
        opts.band_floats = self.band_floats;
        opts.upsample_band_floats = self.upsample_band_floats;
        opts.hold_left_2x_floats = if self.hold_left_2x { usize::MAX } else { 0 };
        opts.stem_two_pass = self.stem_two_pass;
        opts.match_band_rows = self.match_band_rows;
    }
}

/// One work unit of a plan.
#[derive(Clone, Debug, PartialEq)]
pub struct PlannedUnit {
    /// The network stage it belongs to.
    pub stage: &'static str,
    /// Its arithmetic, GFLOP.
    pub gflop: f64,
    /// Its predicted time at the request's device speed, ms.
    pub predicted_ms: f64,
    /// Most working memory held during it, bytes.
    pub peak_bytes: u64,
    /// Working memory held when it ends (what a suspended request holds).
    pub held_bytes: u64,
}

/// A plan for one pass (the full frame or its preview).
#[derive(Clone, Debug, PartialEq)]
pub struct PassPlan {
    pub width: usize,
    pub height: usize,
    pub padded_width: usize,
    pub padded_height: usize,
    pub settings: PlanSettings,
    pub units: Vec<PlannedUnit>,
    /// Predicted peak working memory, bytes: every tensor of the pass and
    /// the kernels' scratch, the network input and the three output planes
    /// (host memory on the CPU, device memory on wgpu).
    pub peak_bytes: u64,
    /// The least working memory any plan of this pass needs, bytes.
    pub minimum_bytes: u64,
}

impl PassPlan {
    pub fn gflop(&self) -> f64 {
        self.units.iter().map(|u| u.gflop).sum()
    }
    pub fn predicted_ms(&self) -> f64 {
        self.units.iter().map(|u| u.predicted_ms).sum()
    }
    pub fn longest_unit_ms(&self) -> f64 {
        self.units
            .iter()
            .map(|u| u.predicted_ms)
            .fold(0.0, f64::max)
    }
}

/// The plan of one request: the full pass and optionally its preview.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    pub backend: PlanBackend,
    pub memory_budget: Option<u64>,
    pub full: PassPlan,
    /// The preview pass, run first; its memory is given back before the
    /// full pass starts.
    pub preview: Option<(usize, PassPlan)>,
}

impl Plan {
    /// Peak working memory of the request: the larger of its passes.
    pub fn peak_bytes(&self) -> u64 {
        let preview = self.preview.as_ref().map_or(0, |(_, p)| p.peak_bytes);
        self.full.peak_bytes.max(preview)
    }
    /// Units of both passes.
    pub fn unit_count(&self) -> usize {
        self.full.units.len() + self.preview.as_ref().map_or(0, |(_, p)| p.units.len())
    }
    /// Predicted time of both passes, ms.
    pub fn predicted_ms(&self) -> f64 {
        self.full.predicted_ms() + self.preview.as_ref().map_or(0.0, |(_, p)| p.predicted_ms())
    }
}

/// Why there is no plan.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum PlanError {
    #[error("frame of {width}x{height} pixels: both sides must be at least 1")]
    Empty { width: usize, height: usize },
    #[error(
        "a {width}x{height} frame needs at least {} of working memory; the budget is {}",
        fmt_bytes(*minimum),
        fmt_bytes(*budget)
    )]
    BudgetTooSmall {
        width: usize,
        height: usize,
        budget: u64,
        minimum: u64,
    },
    #[error("{bands} bands requested; 1 to {max} are possible for this frame")]
    Bands { bands: usize, max: usize },
    #[error("preview scale {0}: 2 or 4 are supported")]
    PreviewScale(usize),
    #[error("planning the graph: {0}")]
    Graph(#[from] BackendError),
    #[error("planning the graph: {0}")]
    Params(#[from] MissingParam),
}

/// `1.25 GiB`, `384 MiB`, `512 KiB`, `17 B`.
pub fn fmt_bytes(b: u64) -> String {
    const GIB: u64 = 1 << 30;
    if b >= GIB {
        format!("{:.2} GiB", b as f64 / GIB as f64)
    } else if b >= MIB {
        format!("{:.1} MiB", b as f64 / MIB as f64)
    } else if b >= 1024 {
        format!("{:.1} KiB", b as f64 / 1024.0)
    } else {
        format!("{b} B")
    }
}

/// Parses `1GiB`, `768MiB`, `1.25 GiB`, `512M`, `2G`, `1048576` (bytes).
pub fn parse_bytes(s: &str) -> Result<u64, String> {
    let t = s.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num
        .parse()
        .map_err(|_| format!("'{s}' is not a size (e.g. 768MiB, 1.25GiB)"))?;
    let mult = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1u64,
        "k" | "kib" | "kb" => 1 << 10,
        "m" | "mib" | "mb" => 1 << 20,
        "g" | "gib" | "gb" => 1 << 30,
        "t" | "tib" | "tb" => 1 << 40,
        other => {
            return Err(format!(
                "unknown size unit '{other}' in '{s}' (B, KiB, MiB, GiB)"
            ));
        }
    };
    let bytes = value * mult as f64;
    if !bytes.is_finite() || bytes < 0.0 || bytes > u64::MAX as f64 {
        return Err(format!("'{s}' is out of range"));
    }
    Ok(bytes as u64)
}

/// Hands the graph each parameter's shape.
struct Shapes;

impl ParamSource for Shapes {
    type Param = Vec<usize>;
    fn param(&mut self, _name: &str, shape: &[usize]) -> Result<Vec<usize>, MissingParam> {
        Ok(shape.to_vec())
    }
}

/// The outcome of one ledger pass under `settings`.
struct Trial {
    settings: PlanSettings,
    units: Vec<ledger::LedgerUnit>,
    peak_bytes: u64,
}

/// Runs the graph on shapes under `settings`.
fn trial(
    net: &Network<Vec<usize>>,
    req: &PlanRequest,
    layout: &PaddedLayout,
    settings: PlanSettings,
) -> Result<Trial, PlanError> {
    let be = LedgerBackend::new(req.threads, req.backend == PlanBackend::Cpu);
    // The three output planes the caller receives.
    be.hold(3 * 4 * (layout.width * layout.height) as u64);
    let shape = [2, 3, layout.padded_height, layout.padded_width];
    // The input is built on the host beside one image's plane.
    let images = crate::backend::Backend::upload(&be, shape, Vec::new())?;
    let mut opts = InferOptions {
        iterations: req.iterations,
        ..InferOptions::default()
    };
    settings.apply(&mut opts);
    let fwd = ForwardOptions {
        iterations: opts.iterations,
        allow_negative: false,
        pinned_matches: &[],
        pinned_mask: &[],
        pinned_visible: &[],
        band_floats: opts.band_floats,
        upsample_band_floats: opts.upsample_band_floats,
        hold_left_2x_floats: opts.hold_left_2x_floats,
        match_band_rows: opts.match_band_rows,
        stem_two_pass: opts.stem_two_pass,
        gate: Some(&be),
    };
    let out = net.forward(&be, images, fwd, None)?;
    drop(out);
    let report = be.finish();
    let overhead = match req.backend {
        PlanBackend::Cpu => THREAD_OVERHEAD * req.threads as u64,
        PlanBackend::Wgpu => 0,
    };
    Ok(Trial {
        settings,
        units: report.units,
        peak_bytes: report.peak_bytes + overhead,
    })
}

/// The settings the planner tries, fastest first.
fn candidates(req: &PlanRequest, band_floats: Option<usize>) -> Vec<PlanSettings> {
    let two_pass_ok = req.backend == PlanBackend::Cpu;
    let base = PlanSettings {
        band_floats: band_floats.unwrap_or(BAND_FLOATS),
        upsample_band_floats: band_floats.unwrap_or(BAND_FLOATS),
        hold_left_2x: true,
        stem_two_pass: false,
        match_band_rows: 0,
    };
    let mut out = vec![
        base,
        PlanSettings {
            hold_left_2x: false,
            ..base
        },
    ];
    if two_pass_ok {
        out.push(PlanSettings {
            hold_left_2x: false,
            stem_two_pass: true,
            ..base
        });
    }
    if band_floats.is_none() {
        let mut f = BAND_FLOATS / 2;
        while f >= MIN_BAND_FLOATS {
            out.push(PlanSettings {
                band_floats: f,
                upsample_band_floats: f,
                hold_left_2x: false,
                stem_two_pass: two_pass_ok,
                match_band_rows: 0,
            });
            f /= 2;
        }
    }
    out
}

/// Plans one pass of a `width × height` frame.
fn plan_pass(
    net: &Network<Vec<usize>>,
    req: &PlanRequest,
    width: usize,
    height: usize,
) -> Result<PassPlan, PlanError> {
    if width == 0 || height == 0 {
        return Err(PlanError::Empty { width, height });
    }
    let layout = PaddedLayout::new(width, height);
    let (h4, w4) = (layout.padded_height / 4, layout.padded_width / 4);
    let c = req.config.channels;
    // Forced bands: the refinement head's per-row floats times the rows of one band.
    let forced = match req.bands {
        None => None,
        Some(n) if n == 0 || n > h4 => return Err(PlanError::Bands { bands: n, max: h4 }),
        Some(n) => Some((256 + 3 * c) * w4 * h4.div_ceil(n)),
    };
    // Every candidate is tried, so that the minimum is the same whatever
    // the budget (a refusal names the same figure a plan reports).
    let mut chosen = None;
    let mut minimum = u64::MAX;
    for settings in candidates(req, forced) {
        let t = trial(net, req, &layout, settings)?;
        tracing::debug!(
            "plan {width}x{height}: {settings:?} peaks at {} in {} units",
            fmt_bytes(t.peak_bytes),
            t.units.len()
        );
        minimum = minimum.min(t.peak_bytes);
        let fits = req.memory_budget.is_none_or(|b| t.peak_bytes <= b);
        if fits && chosen.is_none() {
            chosen = Some(t);
        }
    }
    let mut chosen = match chosen {
        Some(t) => t,
        None => {
            return Err(PlanError::BudgetTooSmall {
                width,
                height,
                budget: req.memory_budget.unwrap_or(0),
                minimum,
            });
        }
    };
    let ms = |flops: f64| flops / (req.gflops.max(1e-3) * 1e6);
    // Units longer than the target: cut the matching into row bands and the
    // local chains into smaller bands (less memory too, so still in budget).
    if let Some(target) = req.unit_target_ms.filter(|t| *t > 0.0) {
        let m = w4 + 1;
        let row_flops = 2.0 * (w4 * w4 * c) as f64 + 30.0 * (m * m) as f64;
        let rows = ((target * req.gflops * 1e6) / row_flops).floor().max(1.0) as usize;
        let mut settings = chosen.settings;
        settings.match_band_rows = if rows >= h4 { 0 } else { rows };
        let mut t = trial(net, req, &layout, settings)?;
        let total = |t: &Trial| t.units.iter().map(|u| u.flops).sum::<f64>();
        let budget_flops = total(&t) * (1.0 + UNIT_TARGET_EXTRA_WORK);
        let longest_banded = |t: &Trial| {
            t.units
                .iter()
                .filter(|u| u.stage != "global_matching")
                .map(|u| ms(u.flops))
                .fold(0.0, f64::max)
        };
        // Smaller bands while some banded unit is too long: each step halves
        // whichever band setting (the 1/4-scale chains' or the upsampling's)
        // shortens the longest unit more, as long as the halos they
        // recompute keep the whole pass within the allowance.
        while forced.is_none() && longest_banded(&t) > target {
            let mut steps = Vec::new();
            if t.settings.band_floats / 2 >= MIN_BAND_FLOATS {
                let mut s = t.settings;
                s.band_floats /= 2;
                steps.push(s);
            }
            if t.settings.upsample_band_floats / 2 >= MIN_BAND_FLOATS {
                let mut s = t.settings;
                s.upsample_band_floats /= 2;
                steps.push(s);
            }
            let mut best: Option<Trial> = None;
            for s in steps {
                let next = trial(net, req, &layout, s)?;
                if total(&next) > budget_flops || longest_banded(&next) >= longest_banded(&t) {
                    continue;
                }
                if best
                    .as_ref()
                    .is_none_or(|b| longest_banded(&next) < longest_banded(b))
                {
                    best = Some(next);
                }
            }
            match best {
                Some(next) => t = next,
                None => break,
            }
        }
        chosen = t;
    }
    // Taller upsampling bands recompute fewer halo rows (of the mask chain,
    // and of the left 1/2-scale features when they are not held): grow them
    // while that raises neither the peak nor, under a unit target, the
    // longest unit beyond both the target and the longest unit already there
    // (so the head-of-line bound stays).
    let longest = |t: &Trial| t.units.iter().map(|u| ms(u.flops)).fold(0.0, f64::max);
    while forced.is_none() && chosen.settings.upsample_band_floats < MAX_UPSAMPLE_BAND_FLOATS {
        let mut s = chosen.settings;
        s.upsample_band_floats *= 2;
        let next = trial(net, req, &layout, s)?;
        let too_long = req
            .unit_target_ms
            .filter(|t| *t > 0.0)
            .is_some_and(|target| longest(&next) > target.max(longest(&chosen)));
        if next.peak_bytes > chosen.peak_bytes || next.units.len() == chosen.units.len() || too_long
        {
            break;
        }
        chosen = next;
    }
    let minimum = minimum.min(chosen.peak_bytes);
    Ok(PassPlan {
        width,
        height,
        padded_width: layout.padded_width,
        padded_height: layout.padded_height,
        settings: chosen.settings,
        units: chosen
            .units
            .iter()
            .map(|u| PlannedUnit {
                stage: u.stage,
                gflop: u.flops / 1e9,
                predicted_ms: ms(u.flops),
                peak_bytes: u.peak_bytes,
                held_bytes: u.live_bytes,
            })
            .collect(),
        peak_bytes: chosen.peak_bytes,
        minimum_bytes: minimum,
    })
}

/// Size of the preview of a `width × height` frame at `scale`.
pub fn preview_size(width: usize, height: usize, scale: usize) -> (usize, usize) {
    (width.div_ceil(scale.max(1)), height.div_ceil(scale.max(1)))
}

/// Plans `req`: the cheapest settings whose predicted peak fits the budget
/// (the fastest when there is none), and the preview pass if asked.
pub fn plan(req: &PlanRequest) -> Result<Plan, PlanError> {
    let net = Network::load(&mut Shapes, req.config)?;
    let full = plan_pass(&net, req, req.width, req.height)?;
    let preview = match req.preview_scale {
        None => None,
        Some(s) if s != 2 && s != 4 => return Err(PlanError::PreviewScale(s)),
        Some(s) => {
            let (w, h) = preview_size(req.width, req.height, s);
            let sub = PlanRequest {
                bands: None,
                preview_scale: None,
                ..req.clone()
            };
            Some((s, plan_pass(&net, &sub, w, h)?))
        }
    };
    Ok(Plan {
        backend: req.backend,
        memory_budget: req.memory_budget,
        full,
        preview,
    })
}

impl fmt::Display for Plan {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let p = &self.full;
        writeln!(
            f,
            "frame {}x{} (padded {}x{}) on {}, budget {}",
            p.width,
            p.height,
            p.padded_width,
            p.padded_height,
            self.backend.as_str(),
            self.memory_budget.map_or("none".into(), fmt_bytes)
        )?;
        write_pass(f, "full pass", p)?;
        if let Some((scale, pv)) = &self.preview {
            write_pass(f, &format!("preview pass (1/{scale})"), pv)?;
        }
        Ok(())
    }
}

fn write_pass(f: &mut fmt::Formatter<'_>, name: &str, p: &PassPlan) -> fmt::Result {
    let s = &p.settings;
    writeln!(
        f,
        "{name}: {} units, {:.1} GFLOP, predicted {:.0} ms, peak {} (minimum {})",
        p.units.len(),
        p.gflop(),
        p.predicted_ms(),
        fmt_bytes(p.peak_bytes),
        fmt_bytes(p.minimum_bytes)
    )?;
    writeln!(
        f,
        "  band intermediates {} floats ({} in the upsampling), left 1/2-scale features {}, stem {}, matching {}",
        s.band_floats,
        s.upsample_band_floats,
        if s.hold_left_2x { "held" } else { "recomputed" },
        if s.stem_two_pass {
            "two-pass (statistics first)"
        } else {
            "held whole"
        },
        if s.match_band_rows == 0 {
            "one unit".to_string()
        } else {
            format!("{} rows per unit", s.match_band_rows)
        }
    )?;
    let mut stage = "";
    for u in &p.units {
        if u.stage != stage {
            stage = u.stage;
            let n = p.units.iter().filter(|x| x.stage == stage).count();
            let longest = p
                .units
                .iter()
                .filter(|x| x.stage == stage)
                .map(|x| x.predicted_ms)
                .fold(0.0, f64::max);
            let gflop: f64 = p
                .units
                .iter()
                .filter(|x| x.stage == stage)
                .map(|x| x.gflop)
                .sum();
            // Where the pass's peak lies: the stage to band further.
            let peak = p
                .units
                .iter()
                .filter(|x| x.stage == stage)
                .map(|x| x.peak_bytes)
                .max()
                .unwrap_or(0);
            writeln!(
                f,
                "  {stage:<18} {n:>4} units  {gflop:>8.2} GFLOP  longest {longest:>8.1} ms  peak {}",
                fmt_bytes(peak)
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
