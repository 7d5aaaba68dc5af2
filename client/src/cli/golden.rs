//! `s2m2 check-golden`: the network against recorded reference tensors.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use s2m2_core::golden;
use s2m2_core::select::{SelectedBackend, select_backend};

use super::{BackendArgs, Outcome, emit};

#[derive(Debug, Args)]
pub struct GoldenArgs {
    /// Folder holding weights.pth and golden.safetensors.
    #[arg(value_name = "DIR")]
    dir: PathBuf,
    #[command(flatten)]
    backend: BackendArgs,
}

pub fn run(args: GoldenArgs) -> anyhow::Result<Outcome> {
    let (backend, note) =
        select_backend(&args.backend.request()).context("cannot open the backend")?;
    if let Some(note) = note {
        tracing::info!("backend auto: {note}");
    }
    let weights = args.dir.join("weights.pth");
    let (device, report) = match backend {
        SelectedBackend::Cpu(b) => (
            s2m2_core::backend::Backend::describe(&b),
            golden::check_case_on(b, &args.dir, &weights),
        ),
        SelectedBackend::Gpu(b) => (
            s2m2_core::backend::Backend::describe(&b),
            golden::check_case_on(b, &args.dir, &weights),
        ),
    };
    let report =
        report.with_context(|| format!("golden check of {} could not run", args.dir.display()))?;
    let text = report.to_string();
    emit(&format!("on {device}\n{}\n", text.trim_end()))?;
    Ok(if report.passed() {
        Outcome::Success
    } else {
        Outcome::Failed
    })
}
