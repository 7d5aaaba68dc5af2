//! `s2m2 plan`: how a frame would be cut into work units within a memory
//! budget, from the checkpoint's shapes alone (no backend is opened).

use std::path::{Path, PathBuf};

use anyhow::{Context, anyhow};
use clap::Args;
use s2m2_core::NetworkConfig;
use s2m2_core::checkpoint;
use s2m2_core::model::MAX_ITERATIONS;
use s2m2_core::plan::{
    DEFAULT_GFLOPS_CPU, DEFAULT_GFLOPS_GPU, PassPlan, Plan, PlanBackend, PlanError, PlanRequest,
    parse_bytes, plan,
};
use serde_json::json;

use super::bench::parse_size;
use super::{Outcome, emit, load_tensors, parse_threads, size_name};

#[derive(Debug, Args)]
pub struct PlanArgs {
    /// Checkpoint (.pth or .safetensors); only its configuration (C, N) is read.
    #[arg(long, value_name = "CKPT")]
    model: PathBuf,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    size: (usize, usize),
    /// Working-memory budget of the pass (e.g. 768MiB, 1.5GiB); default none.
    #[arg(long, value_name = "SIZE", value_parser = parse_budget)]
    memory_budget: Option<u64>,
    /// The backend to plan for: cpu or wgpu.
    #[arg(long, value_name = "BACKEND", default_value = "cpu", value_parser = parse_plan_backend)]
    backend: PlanBackend,
    /// Local refinement iterations.
    #[arg(long, value_name = "N", default_value_t = MAX_ITERATIONS as u8,
          value_parser = clap::value_parser!(u8).range(0..=MAX_ITERATIONS as i64))]
    iters: u8,
    /// Force this many bands for the 1/4-scale refinement chains.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    bands: Option<u32>,
    /// Also plan a preview pass on the frame downscaled by 2 or 4.
    #[arg(long, value_name = "SCALE", value_parser = parse_preview_scale)]
    preview: Option<usize>,
    /// How long one work unit should take, ms (bands are cut down to it).
    #[arg(long, value_name = "MS", value_parser = parse_positive)]
    unit_target_ms: Option<f64>,
    /// CPU worker threads the plan is for (per-thread scratch; default: one per core).
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
    /// Device speed for the time predictions, GFLOP/s (default 40 on the
    /// CPU, 5000 on wgpu).
    #[arg(long, value_name = "G", value_parser = parse_positive)]
    gflops: Option<f64>,
    /// The plan as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// Parses a positive finite number (`--unit-target-ms`, `--gflops`).
pub(crate) fn parse_positive(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive number")),
    }
}

/// Parses a `--memory-budget`: a positive size such as `768MiB`.
pub(crate) fn parse_budget(s: &str) -> Result<u64, String> {
    match parse_bytes(s)? {
        0 => Err("the budget must be more than 0 bytes".into()),
        b => Ok(b),
    }
}

/// Parses a preview scale: 2 or 4.
pub(crate) fn parse_preview_scale(s: &str) -> Result<usize, String> {
    match s.trim() {
        "2" => Ok(2),
        "4" => Ok(4),
        _ => Err(format!("{s:?}: the preview scale is 2 or 4")),
    }
}

fn parse_plan_backend(s: &str) -> Result<PlanBackend, String> {
    match s.trim().to_ascii_lowercase().as_str() {
        "cpu" => Ok(PlanBackend::Cpu),
        "wgpu" => Ok(PlanBackend::Wgpu),
        _ => Err(format!("unknown backend {s:?}: cpu or wgpu")),
    }
}

/// The default device speed of a backend, GFLOP/s.
pub(crate) fn default_gflops(backend: PlanBackend) -> f64 {
    match backend {
        PlanBackend::Cpu => DEFAULT_GFLOPS_CPU,
        PlanBackend::Wgpu => DEFAULT_GFLOPS_GPU,
    }
}

/// The planner's answer, with the exact minimum in bytes added to a budget
/// that is too small.
pub(crate) fn make_plan(req: &PlanRequest) -> anyhow::Result<Plan> {
    plan(req).map_err(|e| match e {
        PlanError::BudgetTooSmall {
            minimum, budget, ..
        } => anyhow!("{e} (minimum {minimum} bytes, budget {budget} bytes)"),
        other => anyhow::Error::new(other).context("cannot plan the frame"),
    })
}

/// The network configuration of a checkpoint, from its tensor shapes.
pub(crate) fn checkpoint_config(path: &Path) -> anyhow::Result<NetworkConfig> {
    let tensors = load_tensors(path)?;
    let (channels, blocks) = checkpoint::detect_config(&tensors)
        .with_context(|| format!("cannot tell the configuration of {}", path.display()))?;
    Ok(NetworkConfig { channels, blocks })
}

pub fn run(args: PlanArgs) -> anyhow::Result<Outcome> {
    let config = checkpoint_config(&args.model)?;
    let (width, height) = args.size;
    let req = PlanRequest {
        iterations: usize::from(args.iters),
        backend: args.backend,
        threads: args.threads.unwrap_or_else(rayon::current_num_threads),
        memory_budget: args.memory_budget,
        bands: args.bands.map(|b| b as usize),
        preview_scale: args.preview,
        unit_target_ms: args.unit_target_ms,
        gflops: args.gflops.unwrap_or_else(|| default_gflops(args.backend)),
        ..PlanRequest::new(config, width, height)
    };
    let plan = make_plan(&req)?;
    let mut out = String::new();
    if args.json {
        let mut report = plan_json(&plan);
        if let Some(obj) = report.as_object_mut() {
            obj.insert("model".into(), json!(args.model.display().to_string()));
            obj.insert("channels".into(), json!(config.channels));
            obj.insert("blocks".into(), json!(config.blocks));
            obj.insert("size_name".into(), json!(size_name(config)));
            obj.insert("iters".into(), json!(req.iterations));
            obj.insert("threads".into(), json!(req.threads));
            obj.insert("gflops".into(), json!(req.gflops));
        }
        outln!(out, "{report}");
    } else {
        outln!(
            out,
            "model {} (C {} N {}, {}), {} iteration(s), {} thread(s), {} GFLOP/s",
            args.model.display(),
            config.channels,
            config.blocks,
            size_name(config),
            req.iterations,
            req.threads,
            req.gflops
        );
        out.push_str(&plan.to_string());
        outln!(
            out,
            "request: peak {} (minimum {}), {} units, predicted {:.0} ms",
            s2m2_core::plan::fmt_bytes(plan.peak_bytes()),
            s2m2_core::plan::fmt_bytes(minimum_bytes(&plan)),
            plan.unit_count(),
            plan.predicted_ms()
        );
    }
    emit(&out)?;
    Ok(Outcome::Success)
}

/// The least budget the whole request (its preview too) needs.
pub(crate) fn minimum_bytes(plan: &Plan) -> u64 {
    let preview = plan.preview.as_ref().map_or(0, |(_, p)| p.minimum_bytes);
    plan.full.minimum_bytes.max(preview)
}

/// A plan as JSON: the request's peak, minimum and units, then each pass.
pub(crate) fn plan_json(plan: &Plan) -> serde_json::Value {
    json!({
        "width": plan.full.width,
        "height": plan.full.height,
        "backend": plan.backend.as_str(),
        "memory_budget_bytes": plan.memory_budget,
        "peak_bytes": plan.peak_bytes(),
        "minimum_bytes": minimum_bytes(plan),
        "units": plan.unit_count(),
        "predicted_ms": plan.predicted_ms(),
        "full": pass_json(&plan.full),
        "preview": plan.preview.as_ref().map(|(scale, p)| {
            let mut v = pass_json(p);
            if let Some(obj) = v.as_object_mut() {
                obj.insert("scale".into(), json!(scale));
            }
            v
        }),
    })
}

fn pass_json(p: &PassPlan) -> serde_json::Value {
    let s = &p.settings;
    json!({
        "width": p.width,
        "height": p.height,
        "padded_width": p.padded_width,
        "padded_height": p.padded_height,
        "settings": {
            "band_floats": s.band_floats,
            "upsample_band_floats": s.upsample_band_floats,
            "hold_left_2x": s.hold_left_2x,
            "stem_two_pass": s.stem_two_pass,
            "match_band_rows": s.match_band_rows,
        },
        "peak_bytes": p.peak_bytes,
        "minimum_bytes": p.minimum_bytes,
        "gflop": p.gflop(),
        "predicted_ms": p.predicted_ms(),
        "longest_unit_ms": p.longest_unit_ms(),
        "units": p.units.iter().map(|u| json!({
            "stage": u.stage,
            "gflop": u.gflop,
            "predicted_ms": u.predicted_ms,
            "peak_bytes": u.peak_bytes,
            "held_bytes": u.held_bytes,
        })).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budgets_and_scales_parse() {
        assert_eq!(parse_budget("768MiB"), Ok(768 << 20));
        assert_eq!(parse_budget("1.5GiB"), Ok(3 << 29));
        assert!(parse_budget("0").is_err());
        assert!(parse_budget("lots").is_err());
        assert_eq!(parse_preview_scale("2"), Ok(2));
        assert_eq!(parse_preview_scale("4"), Ok(4));
        for bad in ["1", "3", "8", "", "x"] {
            assert!(parse_preview_scale(bad).is_err(), "{bad:?}");
        }
        assert_eq!(parse_plan_backend("WGPU"), Ok(PlanBackend::Wgpu));
        assert!(parse_plan_backend("auto").is_err());
    }
}
