//! `s2m2 inspect`: what a checkpoint holds and whether the network accepts it.

use std::path::PathBuf;

use clap::Args;
use s2m2_core::NetworkConfig;
use s2m2_core::checkpoint::{self, TensorMap};

use super::{Outcome, emit, load_tensors, size_name};

#[derive(Debug, Args)]
pub struct InspectArgs {
    /// Checkpoint (.pth or .safetensors).
    #[arg(value_name = "CKPT")]
    checkpoint: PathBuf,
}

pub fn run(args: InspectArgs) -> anyhow::Result<Outcome> {
    let tensors = load_tensors(&args.checkpoint)?;
    let mut out = String::new();
    let outcome = describe(&mut out, &args, &tensors);
    emit(&out)?;
    Ok(outcome)
}

/// The report on `out`; `Failed` when the network would refuse the checkpoint.
fn describe(out: &mut String, args: &InspectArgs, tensors: &TensorMap) -> Outcome {
    let parameters: usize = tensors.values().map(|t| t.numel()).sum();
    outln!(out, "checkpoint  {}", args.checkpoint.display());
    outln!(out, "tensors     {}", tensors.len());
    outln!(
        out,
        "parameters  {parameters} ({:.2} M)",
        parameters as f64 / 1e6
    );
    let (channels, blocks) = match checkpoint::detect_config(tensors) {
        Ok(cn) => cn,
        Err(e) => {
            outln!(out, "config      unknown: {e}");
            outln!(out, "valid       no");
            return Outcome::Failed;
        }
    };
    let config = NetworkConfig { channels, blocks };
    outln!(out, "C           {channels}");
    outln!(out, "N           {blocks}");
    outln!(out, "size        {}", size_name(config));
    match checkpoint::validate(tensors, &config.expected_parameters()) {
        Ok(()) => {
            outln!(out, "valid       yes");
            Outcome::Success
        }
        Err(e) => {
            outln!(out, "valid       no: {e}");
            Outcome::Failed
        }
    }
}
