//! The classical engine: census transform + semi-global matching (SGM),
//! with the outputs S²M² has (disparity, confidence, occlusion), so every
//! consumer of the service works unchanged without trained weights.
//!
//! Pipeline (each step in its own module):
//! * [`census`]: 9×7 census of the luminance (62 bits per pixel, one `u64`);
//!   the matching cost is the Hamming distance, one `u8` per (pixel, d).
//! * [`aggregate`]: 8-path aggregation in `u16` with P1 and an
//!   intensity-adaptive P2, over full-width strips of rows. The paths that
//!   come from above are carried into each strip from a first pass that keeps
//!   only their last rows at the strip boundaries, so the strips give exactly
//!   the whole-frame sums (the whole cost volume is never held).
//! * [`select`]: winner-take-all, parabola sub-pixel refinement, uniqueness,
//!   the right view's disparity from the same sums, left-right check.
//! * [`post`]: speckle removal, occlusion/mismatch classification, hole
//!   filling from the background side, confidence.

mod aggregate;
mod census;
mod kernel;
mod post;
mod select;
mod simd;
mod stream;
#[cfg(test)]
mod tests;

use std::time::{Duration, Instant};

use crate::input::{ImageView, ViewError};
use crate::model::{DepthMaps, OutputPlanes};
use crate::network::band::UnitGate;

/// Parameters of the classical engine. Costs are census Hamming distances
/// (0–62 per pixel and disparity); P1 and P2 are in the same units.
#[derive(Clone, Debug, PartialEq)]
pub struct SgmParams {
    /// Smallest disparity searched (may be negative).
    pub min_disparity: i32,
    /// Disparities searched are `min_disparity ≤ d < max_disparity` (as
    /// OpenCV's `numDisparities` when the minimum is 0). `None`: a quarter
    /// of the width rounded up to a multiple of 16 ([`default_max_disparity`]),
    /// at most the width, and at least `min_disparity + 1`.
    pub max_disparity: Option<i32>,
    /// Penalty for a disparity change of one pixel between neighbours.
    pub p1: u16,
    /// Penalty for larger changes, before the intensity adaptation: across
    /// an intensity edge of `Δ` grey levels the path uses
    /// `max(p1 + 1, p2 · γ / (γ + Δ))` with γ = [`SgmParams::p2_gamma`].
    pub p2: u16,
    /// The intensity step (grey levels) that halves P2; 0 turns the
    /// adaptation off.
    pub p2_gamma: u16,
    /// Uniqueness margin in percent: the best cost must beat every cost
    /// more than one disparity away by this much, else the pixel is invalid.
    pub uniqueness: u8,
    /// Left-right check: largest difference (pixels) between the left
    /// disparity and the right view's disparity at the matched pixel.
    pub lr_tolerance: u8,
    /// Connected regions of fewer pixels than this whose disparities differ
    /// from their surroundings by more than [`SgmParams::speckle_range`] are
    /// removed (0: no speckle filter).
    pub speckle_size: usize,
    /// Largest disparity step (pixels) inside one speckle region.
    pub speckle_range: f32,
    /// Fill occluded and invalid pixels (occluded ones from the background
    /// side); `false` leaves them NaN. Either way their confidence is 0.
    pub fill: bool,
    /// The aggregation paths.
    pub paths: SgmPaths,
}

/// Which paths the costs are aggregated along.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum SgmPaths {
    /// All eight (→ ← ↓ ↑ and the four diagonals): the best maps. The paths
    /// from below need the frame's cost sums held until they arrive, so
    /// large frames run as strips of rows.
    Eight,
    /// → ← ↓ ↘ ↙, as OpenCV's `MODE_SGBM`: none comes from below, so the
    /// frame streams row by row through a few rows of buffers. The default:
    /// nearly the maps of eight paths (BENCHMARKS.md) in a fraction of the
    /// memory and time.
    #[default]
    Five,
    /// → ← ↓: the fastest, streamed.
    Three,
}

impl SgmPaths {
    /// The path set of `count` paths (8, 5 or 3).
    pub fn from_count(count: usize) -> Option<Self> {
        match count {
            8 => Some(SgmPaths::Eight),
            5 => Some(SgmPaths::Five),
            3 => Some(SgmPaths::Three),
            _ => None,
        }
    }

    /// Paths aggregated.
    pub fn count(self) -> usize {
        match self {
            SgmPaths::Eight => 8,
            SgmPaths::Five => 5,
            SgmPaths::Three => 3,
        }
    }

    /// The paths from the row above in a streamed pass (`None`: eight paths,
    /// not streamed).
    pub(super) fn from_above_streamed(self) -> Option<usize> {
        match self {
            SgmPaths::Eight => None,
            SgmPaths::Five => Some(3),
            SgmPaths::Three => Some(1),
        }
    }
}

impl std::str::FromStr for SgmPaths {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        s.parse()
            .ok()
            .and_then(Self::from_count)
            .ok_or_else(|| format!("{s:?}: the paths are 8, 5 or 3"))
    }
}

impl std::fmt::Display for SgmPaths {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}", self.count())
    }
}

impl Default for SgmParams {
    fn default() -> Self {
        Self {
            min_disparity: 0,
            max_disparity: None,
            p1: 10,
            p2: 120,
            p2_gamma: 16,
            uniqueness: 5,
            lr_tolerance: 1,
            speckle_size: 100,
            speckle_range: 2.0,
            fill: true,
            paths: SgmPaths::default(),
        }
    }
}

/// The default `max_disparity` for a frame `width` pixels wide: `width / 4`
/// rounded up to a multiple of 16 (at least 16).
pub fn default_max_disparity(width: usize) -> i32 {
    let q = width.div_ceil(4).div_ceil(16).max(1) * 16;
    i32::try_from(q).unwrap_or(i32::MAX)
}

/// Errors of the classical engine.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum SgmError {
    #[error("left image is {left_w}x{left_h} but right image is {right_w}x{right_h}")]
    SizeMismatch {
        left_w: usize,
        left_h: usize,
        right_w: usize,
        right_h: usize,
    },
    #[error(transparent)]
    View(#[from] ViewError),
    #[error(
        "disparity range {min}..{max} does not fit a frame {width} pixels wide (need 1 ≤ max − min and |d| < width)"
    )]
    Range { min: i32, max: i32, width: usize },
    #[error("{name} = {value}: {why}")]
    Param {
        name: &'static str,
        value: String,
        why: &'static str,
    },
    #[error("output plane of {len} values does not hold {width}x{height}")]
    OutputSize {
        len: usize,
        width: usize,
        height: usize,
    },
    #[error(
        "memory budget of {budget} bytes is below the {minimum} bytes a {width}x{height} frame with {disparities} disparities needs"
    )]
    BudgetTooSmall {
        width: usize,
        height: usize,
        disparities: usize,
        budget: u64,
        minimum: u64,
    },
    #[error("stopped between work units: {0}")]
    Stopped(String),
}

/// How one frame is cut: strips of rows whose cost volume and path sums fit
/// the memory budget.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SgmPlan {
    pub width: usize,
    pub height: usize,
    pub min_disparity: i32,
    /// Disparities searched (`max − min`).
    pub disparities: usize,
    /// Rows per strip (the last may be shorter).
    pub strip_rows: usize,
    /// Strips; more than one adds the first pass over the paths from above.
    pub strips: usize,
    /// Predicted peak working memory, bytes.
    pub peak_bytes: u64,
    /// The smallest peak any plan for this frame has (strips of
    /// [`MIN_STRIP_ROWS`] rows).
    pub minimum_bytes: u64,
    /// The aggregation paths (five and three stream: one strip).
    pub paths: SgmPaths,
}

impl SgmPlan {
    /// Work units the pass runs as: one per strip, one per strip but the
    /// first in the first pass, and the whole-frame census and
    /// post-processing.
    pub fn units(&self) -> usize {
        if self.paths.from_above_streamed().is_some() {
            return self.height.div_ceil(stream::UNIT_ROWS) + 2;
        }
        self.strips + (self.strips - 1) + 2
    }

    /// Cost relative to a one-strip pass: the first pass runs one worker's
    /// four paths (those from below and the one from the right, whose sums
    /// it discards) on all strips but the first.
    pub fn work_ratio(&self) -> f64 {
        if self.paths.from_above_streamed().is_some() {
            return 1.0;
        }
        let extra = self.strips.saturating_sub(1) as f64 / self.strips as f64;
        1.0 + 4.0 / 8.0 * extra
    }
}

/// The shortest strip the planner makes.
pub const MIN_STRIP_ROWS: usize = 8;

/// Checks the frame and parameters and cuts the frame into the fewest strips
/// whose predicted peak fits `memory_budget` (`None`: about 1 GiB, or the
/// frame's minimum if that is larger). A budget below the minimum is
/// [`SgmError::BudgetTooSmall`], naming it.
pub fn plan(
    width: usize,
    height: usize,
    params: &SgmParams,
    memory_budget: Option<u64>,
) -> Result<SgmPlan, SgmError> {
    aggregate::plan(width, height, params, memory_budget)
}

/// Runs the classical engine on a rectified pair, writing the planes that are
/// present into the caller's slices. `gate` is told of every work unit's end
/// (a strip); its error stops the pass. Returns the wall time per stage.
pub fn match_into(
    left: ImageView<'_>,
    right: ImageView<'_>,
    params: &SgmParams,
    plan: &SgmPlan,
    planes: OutputPlanes<'_>,
    gate: Option<&dyn UnitGate>,
) -> Result<Vec<(&'static str, Duration)>, SgmError> {
    left.check()?;
    right.check()?;
    if (left.width, left.height) != (right.width, right.height) {
        return Err(SgmError::SizeMismatch {
            left_w: left.width,
            left_h: left.height,
            right_w: right.width,
            right_h: right.height,
        });
    }
    let (width, height) = (left.width, left.height);
    let checked = aggregate::plan(width, height, params, None)?;
    if (
        plan.width,
        plan.height,
        plan.min_disparity,
        plan.disparities,
        plan.paths,
    ) != (
        width,
        height,
        checked.min_disparity,
        checked.disparities,
        checked.paths,
    ) {
        return Err(SgmError::Param {
            name: "plan",
            value: format!("{}x{}", plan.width, plan.height),
            why: "was made for another frame size or disparity range",
        });
    }
    for plane in [&planes.disparity, &planes.confidence, &planes.occlusion]
        .into_iter()
        .flatten()
    {
        if plane.len() != width * height {
            return Err(SgmError::OutputSize {
                len: plane.len(),
                width,
                height,
            });
        }
    }
    let mut times = Vec::new();
    let started = Instant::now();
    let (lc, rc, lg) = census::census_pair(left, right);
    times.push(("census", started.elapsed()));
    unit_done(gate, "census")?;

    let started = Instant::now();
    let raw = match plan.paths.from_above_streamed() {
        None => aggregate::run(&lc, &rc, &lg, width, height, params, plan, gate)?,
        Some(v) => stream::run(&lc, &rc, &lg, params, plan, v, gate, None)?,
    };
    times.push(("aggregate", started.elapsed()));

    let started = Instant::now();
    post::finish(raw, width, height, params, plan, planes);
    times.push(("refine", started.elapsed()));
    unit_done(gate, "refine")?;
    Ok(times)
}

/// [`plan`] without a budget and [`match_planned`].
pub fn match_pair(
    left: ImageView<'_>,
    right: ImageView<'_>,
    params: &SgmParams,
) -> Result<DepthMaps, SgmError> {
    let plan = plan(left.width, left.height, params, None)?;
    match_planned(left, right, params, &plan)
}

/// [`match_into`] into new planes, without a gate.
pub fn match_planned(
    left: ImageView<'_>,
    right: ImageView<'_>,
    params: &SgmParams,
    plan: &SgmPlan,
) -> Result<DepthMaps, SgmError> {
    let n = left.width * left.height;
    let (mut disparity, mut confidence, mut occlusion) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let stage_times = match_into(
        left,
        right,
        params,
        plan,
        OutputPlanes {
            disparity: Some(&mut disparity),
            confidence: Some(&mut confidence),
            occlusion: Some(&mut occlusion),
        },
        None,
    )?;
    Ok(DepthMaps {
        width: left.width,
        height: left.height,
        disparity,
        confidence,
        occlusion,
        stage_times,
    })
}

fn unit_done(gate: Option<&dyn UnitGate>, stage: &'static str) -> Result<(), SgmError> {
    crate::network::band::unit_done(gate, stage).map_err(|e| SgmError::Stopped(e.to_string()))
}
