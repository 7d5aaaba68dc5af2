//! `s2m2 eval`: error statistics of a disparity map against the ground truth.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::Args;
use s2m2_core::{eval, image_io};

use super::{Outcome, emit};

#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Predicted disparity (.pfm, or .png in KITTI encoding).
    #[arg(long, value_name = "D")]
    disparity: PathBuf,
    /// Ground-truth disparity (.pfm, or .png in KITTI encoding).
    #[arg(long, value_name = "GT")]
    gt: PathBuf,
    /// Only score pixels whose ground truth is at most this.
    #[arg(long, value_name = "X", allow_negative_numbers = true)]
    max_disp: Option<f32>,
    /// One JSON object on stdout instead of a table.
    #[arg(long)]
    json: bool,
}

pub fn run(args: EvalArgs) -> anyhow::Result<Outcome> {
    if let Some(m) = args.max_disp
        && !(m.is_finite() && m > 0.0)
    {
        bail!("--max-disp must be a positive number, not {m}");
    }
    let disp = image_io::read_disparity(&args.disparity).context("cannot read the disparity")?;
    let gt = image_io::read_disparity(&args.gt).context("cannot read the ground truth")?;
    let report = eval::evaluate(&disp, &gt, args.max_disp).with_context(|| {
        format!(
            "cannot compare {} with {}",
            args.disparity.display(),
            args.gt.display()
        )
    })?;
    let out = if args.json {
        report.to_json() + "\n"
    } else {
        report.to_table()
    };
    emit(&out)?;
    Ok(Outcome::Success)
}
