//! `s2m2 check-golden`: the network against recorded reference tensors.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use s2m2_core::golden;

use super::{Outcome, emit};

#[derive(Debug, Args)]
pub struct GoldenArgs {
    /// Folder holding weights.pth and golden.safetensors.
    #[arg(value_name = "DIR")]
    dir: PathBuf,
}

pub fn run(args: GoldenArgs) -> anyhow::Result<Outcome> {
    let report = golden::check_case(&args.dir)
        .with_context(|| format!("golden check of {} could not run", args.dir.display()))?;
    let text = report.to_string();
    emit(&format!("{}\n", text.trim_end()))?;
    Ok(if report.passed() {
        Outcome::Success
    } else {
        Outcome::Failed
    })
}
