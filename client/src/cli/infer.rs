//! `s2m2 infer`: one stereo pair in, disparity/confidence/occlusion maps out.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, bail};
use clap::Args;
use s2m2_core::image_io::{self, FloatMap, Png16Kind, RgbImage};
use s2m2_core::model::MAX_ITERATIONS;
use s2m2_core::{DepthMaps, InferOptions};

use super::{Outcome, configure_threads, load_model, ms, parse_threads, size_name};

#[derive(Debug, Args)]
pub struct InferArgs {
    /// Checkpoint (.pth or .safetensors).
    #[arg(long, value_name = "CKPT")]
    model: PathBuf,
    /// Left image (PNG, JPEG or PNM).
    #[arg(long, value_name = "L")]
    left: PathBuf,
    /// Right image, the same size as the left.
    #[arg(long, value_name = "R")]
    right: PathBuf,
    /// Disparity output: .pfm (float32) or .png (16-bit KITTI, d·256).
    #[arg(long, value_name = "D")]
    out_disparity: PathBuf,
    /// Confidence output: .pfm or .png (16-bit, p·65535).
    #[arg(long, value_name = "C")]
    out_confidence: Option<PathBuf>,
    /// Occlusion (visibility) output: .pfm or .png (16-bit, p·65535).
    #[arg(long, value_name = "O")]
    out_occlusion: Option<PathBuf>,
    /// Colour-mapped disparity preview (RGB PNG).
    #[arg(long, value_name = "VIS")]
    color: Option<PathBuf>,
    /// Local refinement iterations.
    #[arg(long, value_name = "N", default_value_t = MAX_ITERATIONS as u8,
          value_parser = clap::value_parser!(u8).range(0..=MAX_ITERATIONS as i64))]
    iters: u8,
    /// Allow negative disparities.
    #[arg(long)]
    allow_negative: bool,
    /// Worker threads (default: one per core).
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
    /// Run in this process.
    #[arg(long)]
    local: bool,
}

/// Where the network runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// Load the checkpoint and run it in this process.
    Local,
}

impl Mode {
    /// `--local` forces in-process inference. Without it a daemon, once there
    /// is one, is the place to try first (falling back to in-process); for now
    /// in-process is the only mode.
    fn select(local: bool) -> Self {
        match local {
            true => Self::Local,
            false => Self::Local,
        }
    }
}

pub fn run(args: InferArgs) -> anyhow::Result<Outcome> {
    // Refuse unwritable formats before the expensive part.
    check_map_extension(&args.out_disparity, "--out-disparity")?;
    for (path, flag) in [
        (&args.out_confidence, "--out-confidence"),
        (&args.out_occlusion, "--out-occlusion"),
    ] {
        if let Some(path) = path {
            check_map_extension(path, flag)?;
        }
    }
    configure_threads(args.threads)?;

    let left = image_io::read_rgb(&args.left).context("cannot read the left image")?;
    let right = image_io::read_rgb(&args.right).context("cannot read the right image")?;
    if (left.width, left.height) != (right.width, right.height) {
        bail!(
            "image sizes differ: left {} is {}x{}, right {} is {}x{}",
            args.left.display(),
            left.width,
            left.height,
            args.right.display(),
            right.width,
            right.height
        );
    }
    let opts = InferOptions {
        iterations: usize::from(args.iters),
        allow_negative: args.allow_negative,
        ..InferOptions::default()
    };

    let maps = match Mode::select(args.local) {
        Mode::Local => infer_local(&args.model, &left, &right, &opts)?,
    };
    write_outputs(&args, maps)?;
    Ok(Outcome::Success)
}

fn infer_local(
    model_path: &Path,
    left: &RgbImage,
    right: &RgbImage,
    opts: &InferOptions,
) -> anyhow::Result<DepthMaps> {
    let (model, load_time) = load_model(model_path)?;
    let config = model.config();
    eprintln!(
        "model {}: C {} N {} ({}), loaded in {:.2} s",
        model_path.display(),
        config.channels,
        config.blocks,
        size_name(config),
        load_time.as_secs_f64()
    );
    let started = Instant::now();
    let maps = model.infer(left, right, opts).context("inference failed")?;
    let total = started.elapsed();
    eprintln!(
        "{}x{}, {} iteration(s){}",
        maps.width,
        maps.height,
        opts.iterations,
        if opts.allow_negative {
            ", negative disparities allowed"
        } else {
            ""
        }
    );
    for (stage, time) in &maps.stage_times {
        eprintln!("  {stage:<18} {:>9.1} ms", ms(*time));
    }
    eprintln!("  {:<18} {:>9.1} ms", "total", ms(total));
    Ok(maps)
}

fn write_outputs(args: &InferArgs, maps: DepthMaps) -> anyhow::Result<()> {
    let DepthMaps {
        width,
        height,
        disparity,
        confidence,
        occlusion,
        ..
    } = maps;
    let map = |data| {
        FloatMap::new(width, height, data).context("the network returned a map of the wrong size")
    };
    let disparity = map(disparity)?;
    image_io::write_map(&args.out_disparity, &disparity, Png16Kind::Disparity)?;
    if let Some(path) = &args.out_confidence {
        image_io::write_map(path, &map(confidence)?, Png16Kind::Probability)?;
    }
    if let Some(path) = &args.out_occlusion {
        image_io::write_map(path, &map(occlusion)?, Png16Kind::Probability)?;
    }
    if let Some(path) = &args.color {
        image_io::write_color(path, &disparity, None)?;
    }
    Ok(())
}

/// Maps are written as `.pfm` or `.png`, told by the extension.
fn check_map_extension(path: &Path, flag: &str) -> anyhow::Result<()> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase());
    match ext.as_deref() {
        Some("pfm" | "png") => Ok(()),
        _ => bail!(
            "{flag} {}: the extension must be .pfm or .png",
            path.display()
        ),
    }
}
