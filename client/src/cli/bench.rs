//! `s2m2 bench-model`: inference timings on a synthetic stereo pair.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_core::image_io::RgbImage;
use s2m2_core::model::MAX_ITERATIONS;
use s2m2_core::plan::{PlanRequest, fmt_bytes};
use s2m2_core::{AnyModel, InferOptions};
use serde_json::json;

use super::plan::{default_gflops, make_plan, minimum_bytes, parse_budget, parse_positive};
use super::{
    BackendArgs, Outcome, configure_threads, emit, load_model, ms, parse_threads, size_name,
};

/// Horizontal shift between the synthetic left and right images, in pixels.
const SHIFT: usize = 8;
/// Largest synthetic image, in pixels (the network's memory grows with it).
const MAX_PIXELS: usize = 64 << 20;

#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Checkpoint (.pth or .safetensors).
    #[arg(long, value_name = "CKPT")]
    model: PathBuf,
    /// Image size, WIDTHxHEIGHT (e.g. 1280x720).
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    size: (usize, usize),
    /// Worker threads (default: one per core).
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
    /// Timed runs.
    #[arg(long, value_name = "R", default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
    runs: u32,
    /// Untimed runs first.
    #[arg(long, value_name = "W", default_value_t = 1)]
    warmup: u32,
    /// Local refinement iterations.
    #[arg(long, value_name = "N", default_value_t = MAX_ITERATIONS as u8,
          value_parser = clap::value_parser!(u8).range(0..=MAX_ITERATIONS as i64))]
    iters: u8,
    /// Run under the plan for this working-memory budget (e.g. 768MiB); the
    /// report compares its predicted peak with the measured working memory.
    #[arg(long, value_name = "SIZE", value_parser = parse_budget)]
    memory_budget: Option<u64>,
    /// Cut the plan's units down to about this many ms each, as the daemon
    /// does with preemption on (`unit_target_ms`); to measure what that costs.
    #[arg(long, value_name = "MS", value_parser = parse_positive)]
    unit_target_ms: Option<f64>,
    /// Device speed the plan assumes, GFLOP/s (sizes the units for
    /// `--unit-target-ms`; default 40 on the CPU, 5000 on wgpu).
    #[arg(long, value_name = "G", value_parser = parse_positive)]
    gflops: Option<f64>,
    /// One JSON object on stdout instead of text.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    backend: BackendArgs,
}

/// Parses `WxH` (also `W×H`, `WXH`), both sides positive.
pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("{s:?} is not a size like 1280x720");
    let t = s.trim();
    let (w, h) = t.split_once(['x', 'X', '×']).ok_or_else(bad)?;
    let dim = |v: &str| -> Result<usize, String> {
        let v = v.trim();
        if v.is_empty() || !v.bytes().all(|b| b.is_ascii_digit()) {
            return Err(bad());
        }
        v.parse::<usize>().map_err(|_| format!("{v} is too large"))
    };
    let (w, h) = (dim(w)?, dim(h)?);
    if w == 0 || h == 0 {
        return Err(format!("{w}x{h}: width and height must be at least 1"));
    }
    if w.checked_mul(h).is_none_or(|n| n > MAX_PIXELS) {
        return Err(format!(
            "{w}x{h} is larger than the {MAX_PIXELS} pixels a benchmark may use"
        ));
    }
    Ok((w, h))
}

pub fn run(args: BenchArgs) -> anyhow::Result<Outcome> {
    configure_threads(args.threads)?;
    let threads = rayon::current_num_threads();
    let (width, height) = args.size;
    let (left, right) = synthetic_pair(width, height)?;
    let (model, load_time) = load_model(&args.model, &args.backend)?;
    let rss_after_load = proc_status_bytes("VmRSS");
    let backend = model.plan_backend();
    let plan = make_plan(&PlanRequest {
        iterations: usize::from(args.iters),
        backend,
        threads,
        memory_budget: args.memory_budget,
        unit_target_ms: args.unit_target_ms,
        gflops: args.gflops.unwrap_or_else(|| default_gflops(backend)),
        ..PlanRequest::new(model.config(), width, height)
    })?;
    let mut opts = InferOptions {
        iterations: usize::from(args.iters),
        allow_negative: false,
        ..InferOptions::default()
    };
    plan.full.settings.apply(&mut opts);

    for i in 0..args.warmup {
        tracing::info!("warmup {}/{}", i + 1, args.warmup);
        run_once(&model, &left, &right, &opts)?;
    }
    let memory = WorkingMemory::start(rss_after_load);
    let mut walls = Vec::with_capacity(args.runs as usize);
    let mut stages: Vec<(&'static str, Vec<Duration>)> = Vec::new();
    for i in 0..args.runs {
        let (wall, stage_times) = run_once(&model, &left, &right, &opts)?;
        tracing::info!("run {}/{}: {:.1} ms", i + 1, args.runs, ms(wall));
        walls.push(wall);
        for (name, t) in stage_times {
            match stages.iter_mut().find(|(n, _)| *n == name) {
                Some((_, v)) => v.push(t),
                None => stages.push((name, vec![t])),
            }
        }
    }
    let working = memory.finish();
    let median_wall = median(&mut walls);
    let min_wall = walls.iter().min().copied().unwrap_or_default();
    let stage_medians: Vec<(&str, Duration)> = stages
        .iter_mut()
        .map(|(name, v)| (*name, median(v)))
        .collect();
    let peak_rss = peak_rss_mib();
    let config = model.config();
    let device = model.describe();
    // On the GPU: the most device memory the buffer pool held at once (the
    // weights, a few MiB, are separate).
    let device_mib = model
        .device_memory()
        .map(|s| s.high_water_bytes as f64 / (1u64 << 20) as f64);

    let mut out = String::new();
    if args.json {
        let report = json!({
            "model": args.model.display().to_string(),
            "channels": config.channels,
            "blocks": config.blocks,
            "size_name": size_name(config),
            "width": width,
            "height": height,
            "iters": args.iters,
            "threads": threads,
            "backend": model.backend_name(),
            "device": device,
            "device_memory_high_water_mib": device_mib,
            "warmup": args.warmup,
            "runs": args.runs,
            "load_s": load_time.as_secs_f64(),
            "median_ms": ms(median_wall),
            "min_ms": ms(min_wall),
            "runs_ms": walls.iter().map(|d| ms(*d)).collect::<Vec<_>>(),
            "stages_median_ms": stage_medians
                .iter()
                .map(|(name, d)| json!({ "stage": name, "ms": ms(*d) }))
                .collect::<Vec<_>>(),
            "peak_rss_mib": peak_rss,
            "memory_budget_bytes": args.memory_budget,
            "predicted_peak_bytes": plan.full.peak_bytes,
            "minimum_budget_bytes": minimum_bytes(&plan),
            "units": plan.full.units.len(),
            "baseline_rss_bytes": working.map(|w| w.baseline),
            "working_peak_bytes": working.map(|w| w.working),
            "peak_reset": working.map(|w| w.reset),
        });
        outln!(out, "{report}");
    } else {
        outln!(
            out,
            "model       {} (C {} N {}, {})",
            args.model.display(),
            config.channels,
            config.blocks,
            size_name(config)
        );
        outln!(out, "device      {device}");
        outln!(out, "load        {:.3} s", load_time.as_secs_f64());
        outln!(
            out,
            "input       {width}x{height}, {} iteration(s), {threads} thread(s), {} warmup + {} run(s)",
            args.iters,
            args.warmup,
            args.runs
        );
        outln!(out, "median      {:.1} ms", ms(median_wall));
        outln!(out, "min         {:.1} ms", ms(min_wall));
        outln!(out, "stages (median):");
        for (name, d) in &stage_medians {
            outln!(out, "  {name:<18} {:>9.1} ms", ms(*d));
        }
        match peak_rss {
            Some(mib) => outln!(out, "peak RSS    {mib:.1} MiB"),
            None => outln!(out, "peak RSS    unknown (no VmHWM in /proc/self/status)"),
        }
        outln!(
            out,
            "plan        {} units, predicted peak {} (budget {}, minimum {})",
            plan.full.units.len(),
            fmt_bytes(plan.full.peak_bytes),
            args.memory_budget.map_or("none".into(), fmt_bytes),
            fmt_bytes(minimum_bytes(&plan))
        );
        match working {
            Some(w) if w.reset => outln!(
                out,
                "working     {} measured in the timed runs (peak RSS above the {} after loading \
                 and warm-up)",
                fmt_bytes(w.working),
                fmt_bytes(w.baseline)
            ),
            Some(w) => outln!(
                out,
                "working     {} measured (peak RSS above the {} right after loading; \
                 /proc/self/clear_refs is not writable, so the peak includes loading and warm-up)",
                fmt_bytes(w.working),
                fmt_bytes(w.baseline)
            ),
            None => outln!(
                out,
                "working     unknown (no VmRSS/VmHWM in /proc/self/status)"
            ),
        }
        if let Some(mib) = device_mib {
            outln!(
                out,
                "device mem  {mib:.1} MiB (high-water mark of activations)"
            );
        }
    }
    emit(&out)?;
    Ok(Outcome::Success)
}

fn run_once(
    model: &AnyModel,
    left: &RgbImage,
    right: &RgbImage,
    opts: &InferOptions,
) -> anyhow::Result<(Duration, Vec<(&'static str, Duration)>)> {
    let started = Instant::now();
    let maps = model.infer(left, right, opts).context("inference failed")?;
    let wall = started.elapsed();
    Ok((wall, maps.stage_times))
}

/// The median (the mean of the middle two for an even count); zero when empty.
fn median(v: &mut [Duration]) -> Duration {
    v.sort_unstable();
    match v.len() {
        0 => Duration::ZERO,
        n if n % 2 == 1 => v[n / 2],
        n => (v[n / 2 - 1] + v[n / 2]) / 2,
    }
}

/// A deterministic textured pair: the right image is the left moved `SHIFT`
/// pixels to the left, so the true disparity is `SHIFT` away from the border.
pub(crate) fn synthetic_pair(width: usize, height: usize) -> anyhow::Result<(RgbImage, RgbImage)> {
    let Some(bytes) = width.checked_mul(height).and_then(|n| n.checked_mul(3)) else {
        bail!("{width}x{height} is too large");
    };
    let mut left = Vec::with_capacity(bytes);
    let mut right = Vec::with_capacity(bytes);
    for y in 0..height {
        for x in 0..width {
            left.extend(texture(x, y));
            right.extend(texture(x + SHIFT, y));
        }
    }
    Ok((
        RgbImage::new(width, height, left)?,
        RgbImage::new(width, height, right)?,
    ))
}

/// Smooth stripes plus per-4×4-block hashed noise, so matching is unambiguous.
fn texture(x: usize, y: usize) -> [u8; 3] {
    let h = hash((x / 4) as u64, (y / 4) as u64);
    let noise = |shift: u32| ((h >> shift) & 0x7f) as f32;
    let (xf, yf) = (x as f32, y as f32);
    let wave = |fx: f32, fy: f32| 64.0 * (1.0 + (xf * fx + yf * fy).sin());
    let r = wave(0.11, 0.03) + noise(0);
    let g = wave(0.05, 0.13) + noise(8);
    let b = wave(0.17, -0.07) + noise(16);
    [r, g, b].map(|v| v.clamp(0.0, 255.0) as u8)
}

/// SplitMix64 of the two coordinates.
fn hash(a: u64, b: u64) -> u64 {
    let mut z = a.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ b.wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Peak resident set size of this process (`VmHWM`), in MiB.
fn peak_rss_mib() -> Option<f64> {
    proc_status_bytes("VmHWM").map(|b| b as f64 / (1u64 << 20) as f64)
}

/// A `kB` field of `/proc/self/status` (`VmRSS`, `VmHWM`), in bytes.
fn proc_status_bytes(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_status_kib(&status, field).map(|kib| kib * 1024)
}

/// The value of `field:  1234 kB` in a `/proc/<pid>/status` text, in kB.
fn parse_status_kib(status: &str, field: &str) -> Option<u64> {
    let line = status
        .lines()
        .find(|l| l.split_once(':').is_some_and(|(k, _)| k == field))?;
    line.split_once(':')?
        .1
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

/// Working memory of the timed runs: the peak resident set during them
/// above the resident set before them.
#[derive(Clone, Copy, Debug)]
struct Working {
    /// Resident set before the timed runs (after loading and warm-up when
    /// the peak could be reset, else right after loading), bytes.
    baseline: u64,
    /// Peak resident set during the timed runs above `baseline`, bytes.
    working: u64,
    /// Whether the kernel's peak was reset before the timed runs.
    reset: bool,
}

/// The measurement in progress.
#[derive(Debug)]
struct WorkingMemory {
    baseline: Option<u64>,
    reset: bool,
}

impl WorkingMemory {
    /// Gives the allocator's free pages back to the system (so that memory
    /// freed by the warm-up does not hide the runs' growth), resets the
    /// kernel's peak RSS to the current RSS (`5` to `/proc/self/clear_refs`)
    /// and reads the baseline. Without the reset the baseline is
    /// `rss_after_load`.
    fn start(rss_after_load: Option<u64>) -> Self {
        trim_heap();
        let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
        if !reset {
            tracing::warn!(
                "/proc/self/clear_refs is not writable: working memory is measured from right after loading"
            );
        }
        let baseline = if reset {
            proc_status_bytes("VmRSS")
        } else {
            rss_after_load
        };
        Self { baseline, reset }
    }

    /// The peak since [`WorkingMemory::start`] above the baseline.
    fn finish(self) -> Option<Working> {
        let baseline = self.baseline?;
        let peak = proc_status_bytes("VmHWM")?;
        Some(Working {
            baseline,
            working: peak.saturating_sub(baseline),
            reset: self.reset,
        })
    }
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
unsafe extern "C" {
    /// glibc: returns free memory of every arena to the system. No
    /// preconditions.
    safe fn malloc_trim(pad: usize) -> std::ffi::c_int;
}

/// Returns the heap's free pages to the system where the allocator can.
fn trim_heap() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        malloc_trim(0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_parse() {
        assert_eq!(parse_size("1280x720"), Ok((1280, 720)));
        assert_eq!(parse_size(" 64X48 "), Ok((64, 48)));
        assert_eq!(parse_size("64×48"), Ok((64, 48)));
        for bad in [
            "", "x", "64", "64x", "x48", "0x48", "64x0", "-1x4", "+1x4", "64x48x2", "axb", "6 4x4",
        ] {
            assert!(parse_size(bad).is_err(), "{bad:?}");
        }
        assert!(parse_size("99999999999999999999x1").is_err());
        assert!(parse_size("100000x100000").is_err());
    }

    #[test]
    fn pair_is_shifted() {
        let (l, r) = synthetic_pair(40, 10).expect("small pair");
        assert_eq!(r.pixel(5, 3), l.pixel(5 + SHIFT, 3));
        assert_ne!(l.data, r.data);
        assert_eq!(synthetic_pair(40, 10).expect("again").0, l);
    }

    #[test]
    fn status_fields_parse() {
        let status = "Name:\ts2m2\nVmHWM:\t  204800 kB\nVmRSS:\t   10240 kB\nVmRSSX:\t1 kB\n";
        assert_eq!(parse_status_kib(status, "VmHWM"), Some(204_800));
        assert_eq!(parse_status_kib(status, "VmRSS"), Some(10_240));
        assert_eq!(parse_status_kib(status, "VmSwap"), None);
        assert_eq!(parse_status_kib("VmRSS: lots", "VmRSS"), None);
        if cfg!(target_os = "linux") {
            assert!(proc_status_bytes("VmRSS").is_some_and(|b| b > 0));
        }
    }

    #[test]
    fn median_of_odd_and_even() {
        let d = Duration::from_millis;
        assert_eq!(median(&mut [d(3), d(1), d(2)]), d(2));
        assert_eq!(
            median(&mut [d(4), d(1), d(2), d(3)]),
            Duration::from_micros(2500)
        );
        assert_eq!(median(&mut []), Duration::ZERO);
    }
}
