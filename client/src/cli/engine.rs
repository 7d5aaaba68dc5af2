//! Choosing the engine (`--engine`) and the classical engine's parameters.

use clap::{Args, ValueEnum};
use s2m2_core::sgm::{SgmParams, SgmPaths};

/// Which engine computes the maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum EngineChoice {
    /// The classical engine: census + semi-global matching (no weights).
    Sgm,
    /// The S²M² network (needs a checkpoint: --model).
    S2m2,
}

/// Parameters of the classical engine (`--engine sgm`).
#[derive(Debug, Clone, Args)]
pub struct SgmArgs {
    /// Disparities searched are min ≤ d < max (classical engine; default:
    /// width/4 rounded up to a multiple of 16).
    #[arg(long, value_name = "D", allow_negative_numbers = true)]
    pub max_disparity: Option<i32>,
    /// Smallest disparity searched (classical engine).
    #[arg(
        long,
        value_name = "D",
        default_value_t = 0,
        allow_negative_numbers = true
    )]
    pub min_disparity: i32,
    /// Penalty of a one-pixel disparity step (classical engine, census units).
    #[arg(long, value_name = "P", default_value_t = SgmParams::default().p1)]
    pub p1: u16,
    /// Penalty of larger steps before the intensity adaptation (classical engine).
    #[arg(long, value_name = "P", default_value_t = SgmParams::default().p2)]
    pub p2: u16,
    /// Uniqueness margin in percent (classical engine).
    #[arg(long, value_name = "PCT", default_value_t = SgmParams::default().uniqueness)]
    pub uniqueness: u8,
    /// Leave occluded and unreliable pixels without a disparity (NaN in
    /// .pfm, 0 in .png) instead of filling them from the background side.
    #[arg(long)]
    pub no_fill: bool,
    /// Aggregation paths (classical engine): 8 (all, the best maps), 5
    /// (→ ← ↓ ↘ ↙, streamed row by row: far less memory) or 3 (→ ← ↓, the
    /// fastest).
    #[arg(long, value_name = "N", default_value_t = SgmParams::default().paths)]
    pub paths: SgmPaths,
}

impl SgmArgs {
    /// Whether a parameter other than the disparity range was changed.
    pub fn is_tuned(&self) -> bool {
        let d = SgmParams::default();
        (self.p1, self.p2, self.uniqueness, self.no_fill, self.paths)
            != (d.p1, d.p2, d.uniqueness, false, d.paths)
    }

    pub fn params(&self) -> SgmParams {
        SgmParams {
            min_disparity: self.min_disparity,
            max_disparity: self.max_disparity,
            p1: self.p1,
            p2: self.p2,
            uniqueness: self.uniqueness,
            fill: !self.no_fill,
            paths: self.paths,
            ..SgmParams::default()
        }
    }
}
