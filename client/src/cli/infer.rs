//! `s2m2 infer`: one stereo pair in, disparity/confidence/occlusion maps out.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_core::backend::{BackendError, DeviceSpan};
use s2m2_core::depth::calib::StereoCalibration;
use s2m2_core::depth::{self, RectifiedRig};
use s2m2_core::image_io::{self, FloatMap, Png16Kind, RgbImage};
use s2m2_core::input::downscale;
use s2m2_core::model::MAX_ITERATIONS;
use s2m2_core::network::band::UnitGate;
use s2m2_core::plan::{PlanRequest, fmt_bytes};
use s2m2_core::sgm::{self, SgmParams, SgmPaths};
use s2m2_core::{AnyModel, DepthMaps, ImageView, InferOptions};
use s2m2_schemas::recorder as trace;

use s2m2_client::{Answer, SubmitOptions, WaitError};
use s2m2_schemas::{Outputs, PixelFormat, Stage};

use super::engine::{EngineChoice, SgmArgs};
use super::plan::{default_gflops, make_plan, minimum_bytes, parse_budget, parse_preview_scale};
use super::remote::{Connection, RemoteArgs};
use super::{
    BackendArgs, DaemonArgs, Outcome, configure_threads, load_model, ms, parse_threads,
    parse_timeout, size_name,
};

#[derive(Debug, Args)]
pub struct InferArgs {
    /// S²M² checkpoint (.pth or .safetensors). Without it, --local runs the
    /// classical engine.
    #[arg(long, value_name = "CKPT")]
    model: Option<PathBuf>,
    /// The engine: `sgm` (classical, no weights) or `s2m2` (the network,
    /// needs --model with --local). Default with --local: s2m2 when --model
    /// is given, else sgm; through the daemon: the daemon's default.
    #[arg(long, value_enum, value_name = "ENGINE")]
    engine: Option<EngineChoice>,
    #[command(flatten)]
    sgm: SgmArgs,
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
    /// The rig's calibration, for --out-depth and --out-points: Middlebury
    /// `calib.txt` or an OpenCV file (YAML/XML) with stereoRectify's P1 P2
    /// or Q (the images are rectified already), or a raw OpenCV one
    /// (K1 D1 K2 D2 R T): then the pair is rectified first and every map is
    /// in the rectified left image.
    #[arg(long, value_name = "CALIB")]
    calib: Option<PathBuf>,
    /// With a raw calibration: OpenCV's stereoRectify alpha, 0 (only valid
    /// pixels) to 1 (every source pixel), or -1 (no scaling).
    #[arg(
        long,
        value_name = "A",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    alpha: f64,
    /// Through the daemon: the id of one of its calibrated rigs
    /// (`[[rig]] id`, `s2m2 status` lists them). The daemon rectifies a raw
    /// rig's pair itself and answers the depth plane for --out-depth, with
    /// the rig's own `min_confidence`.
    #[arg(long, value_name = "ID", conflicts_with_all = ["calib", "local", "out_points"],
          value_parser = clap::value_parser!(u16).range(1..))]
    rig: Option<u16>,
    /// Depth output, metres: .pfm (float32) or .png (16-bit millimetres);
    /// 0 = no depth. Needs --calib (or --rig through the daemon).
    #[arg(long, value_name = "DEPTH")]
    out_depth: Option<PathBuf>,
    /// Point cloud output (.ply, binary): x y z in metres, the left image's
    /// colour and the confidence, for confident, visible pixels. Needs --calib.
    #[arg(long, value_name = "PLY", requires = "calib")]
    out_points: Option<PathBuf>,
    /// Pixels less sure than this have no depth and no point.
    #[arg(long, value_name = "P", default_value_t = 0.5, value_parser = parse_probability)]
    min_confidence: f32,
    /// Local refinement iterations.
    #[arg(long, value_name = "N", default_value_t = MAX_ITERATIONS as u8,
          value_parser = clap::value_parser!(u8).range(0..=MAX_ITERATIONS as i64))]
    iters: u8,
    /// Allow negative disparities.
    #[arg(long)]
    allow_negative: bool,
    /// Worker threads with --local (default: one per core).
    #[arg(long, value_name = "N", value_parser = parse_threads)]
    threads: Option<usize>,
    /// Run in this process instead of asking the daemon.
    #[arg(long)]
    local: bool,
    /// Working-memory budget of the pass (e.g. 768MiB, 1.5GiB): the planner
    /// cuts the frame into work units that fit it (default: the daemon's
    /// budget; none with --local). The maps are the same.
    #[arg(long, value_name = "SIZE", value_parser = parse_budget)]
    memory_budget: Option<u64>,
    /// Force this many bands for the 1/4-scale refinement chains.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u32).range(1..))]
    bands: Option<u32>,
    /// Also compute a coarse preview first, on the pair downscaled by
    /// --preview-scale, and write its disparity here (.pfm or .png, in the
    /// preview's own pixels) as soon as it is ready.
    #[arg(long, value_name = "OUT")]
    preview: Option<PathBuf>,
    /// Downscale factor of the preview: 2 or 4.
    #[arg(long, value_name = "SCALE", default_value = "4", value_parser = parse_preview_scale,
          requires = "preview")]
    preview_scale: usize,
    /// With --local: the backend and adapter (the daemon chooses its own).
    #[command(flatten)]
    backend: BackendArgs,
    #[command(flatten)]
    daemon: DaemonArgs,
    #[command(flatten)]
    remote: RemoteArgs,
    /// Seconds to wait for the daemon's answer.
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    timeout: f64,
    /// With --local: write a trace of the run here (`.json`, Chrome trace
    /// JSON, or `.perfetto-trace`; both open in ui.perfetto.dev): the steps,
    /// each pass, every work unit (stage, band) on the engine's track, and
    /// on a GPU with timestamps the device's own stage times on its track.
    #[arg(long, value_name = "FILE", requires = "local")]
    trace: Option<PathBuf>,
}

pub fn run(args: InferArgs) -> anyhow::Result<Outcome> {
    // Refuse unwritable formats before the expensive part.
    check_map_extension(&args.out_disparity, "--out-disparity")?;
    for (path, flag) in [
        (&args.out_confidence, "--out-confidence"),
        (&args.out_occlusion, "--out-occlusion"),
        (&args.preview, "--preview"),
    ] {
        if let Some(path) = path {
            check_map_extension(path, flag)?;
        }
    }
    if let Some(path) = &args.out_depth {
        check_map_extension(path, "--out-depth")?;
        if args.calib.is_none() && args.rig.is_none() {
            bail!(
                "--out-depth needs the rig's geometry: --calib FILE, or --rig ID through the daemon"
            );
        }
    }
    if let Some(path) = &args.out_points
        && path.extension().and_then(|e| e.to_str()) != Some("ply")
    {
        bail!(
            "--out-points {}: the extension must be .ply",
            path.display()
        );
    }
    let calibration = match &args.calib {
        Some(path) => {
            let read = depth::calib::read_stereo_calibration(path);
            Some(read.with_context(|| format!("--calib {}", path.display()))?)
        }
        None => None,
    };
    // The format is told by the name: said before running, not after.
    let trace_out = match &args.trace {
        Some(path) => Some((path, trace_format(path)?)),
        None => None,
    };
    if trace_out.is_some() {
        trace::set_on(true);
        trace::set_process_name("s2m2 infer");
    }
    let run_started = Instant::now();
    if args.local && args.remote.remote.is_some() {
        bail!("--local and --remote exclude each other");
    }
    if args.local {
        configure_threads(args.threads)?;
    } else if args.threads.is_some() {
        bail!("--threads applies to --local runs; the daemon sizes its own thread pool");
    } else if args.backend.given() {
        bail!(
            "--backend, --adapter and --f16 apply to --local runs; the daemon's config chooses its backend"
        );
    }

    // Both decoded at once: PNG decoding is a good part of a small frame's run.
    let (left, right) = rayon::join(
        || image_io::read_rgb(&args.left),
        || image_io::read_rgb(&args.right),
    );
    let left = left.context("cannot read the left image")?;
    let right = right.context("cannot read the right image")?;
    trace::slice(
        main_track(),
        "read images",
        run_started,
        Instant::now(),
        |_| {},
    );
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
    let (rig, left, right) = match calibration {
        None => (None, left, right),
        Some(StereoCalibration::Rectified(rig)) => (Some(rig), left, right),
        Some(StereoCalibration::Raw(raw)) => {
            let (rig, l, r) = rectify_pair(&raw, args.alpha, &left, &right)?;
            (Some(rig), l, r)
        }
    };
    if let Some((w, h)) = rig.and_then(|r| r.size)
        && (w, h) != (left.width, left.height)
    {
        bail!(
            "the calibration is for {w}x{h} images, these are {}x{}: use the calibration \
             of this resolution (a scaled image needs f, cx, cy and doffs scaled too)",
            left.width,
            left.height
        );
    }
    let opts = InferOptions {
        iterations: usize::from(args.iters),
        allow_negative: args.allow_negative,
        ..InferOptions::default()
    };

    let (maps, daemon_depth) = if args.local {
        let engine = match (args.engine, &args.model) {
            (Some(e), _) => e,
            (None, Some(_)) => EngineChoice::S2m2,
            (None, None) => {
                eprintln!(
                    "no --model given: using the classical engine (census + SGM); \
                     pass --model CKPT for S²M²"
                );
                EngineChoice::Sgm
            }
        };
        let maps = match (engine, &args.model) {
            (EngineChoice::Sgm, _) => infer_classical(&args, &left, &right)?,
            (EngineChoice::S2m2, Some(model)) => infer_local(&args, model, &left, &right, &opts)?,
            (EngineChoice::S2m2, None) => bail!("--engine s2m2 with --local needs --model CKPT"),
        };
        (maps, None)
    } else {
        infer_daemon(&args, &left, &right, &opts)?
    };
    let writing = Instant::now();
    if let (Some(path), Some(depth)) = (&args.out_depth, daemon_depth) {
        let map = FloatMap::new(maps.width, maps.height, depth)
            .context("the daemon's depth plane has the wrong size")?;
        image_io::write_map(path, &map, Png16Kind::DepthMm)?;
    }
    write_outputs(&args, maps, rig.as_ref(), &left)?;
    if let Some((path, format)) = trace_out {
        trace::slice(
            main_track(),
            "write outputs",
            writing,
            Instant::now(),
            |_| {},
        );
        trace::slice(main_track(), "infer", run_started, Instant::now(), |_| {});
        write_trace(path, format)?;
    }
    Ok(Outcome::Success)
}

/// The trace's track of the command's steps.
fn main_track() -> trace::Track {
    trace::track("main")
}

/// The track of the work units.
fn engine_track() -> trace::Track {
    trace::track("engine")
}

/// The two trace file formats, by the file's extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum TraceFormat {
    /// Chrome trace JSON (`.json`): ui.perfetto.dev and chrome://tracing.
    ChromeJson,
    /// Perfetto's protobuf (`.perfetto-trace`, `.pftrace`): ui.perfetto.dev
    /// and Perfetto's trace processor.
    Perfetto,
}

impl TraceFormat {
    /// The events as a whole file of this format.
    pub(super) fn encode(self, events: &[s2m2_schemas::TraceEvent]) -> Vec<u8> {
        match self {
            TraceFormat::ChromeJson => trace::chrome_json(events),
            TraceFormat::Perfetto => s2m2_schemas::perfetto_trace(events),
        }
    }
}

/// The format `path` names; said before running, not after.
pub(super) fn trace_format(path: &Path) -> anyhow::Result<TraceFormat> {
    match path.extension().and_then(|e| e.to_str()) {
        Some("json") => Ok(TraceFormat::ChromeJson),
        Some("perfetto-trace" | "pftrace") => Ok(TraceFormat::Perfetto),
        _ => bail!(
            "{}: name the trace .json (Chrome trace JSON) or .perfetto-trace (Perfetto \
             protobuf); ui.perfetto.dev opens both",
            path.display()
        ),
    }
}

/// Writes what was recorded to `path`.
fn write_trace(path: &Path, format: TraceFormat) -> anyhow::Result<()> {
    let (events, dropped) = trace::drain();
    std::fs::write(path, format.encode(&events))
        .with_context(|| format!("cannot write the trace {}", path.display()))?;
    eprintln!(
        "trace: {} events written to {}{}",
        events.len(),
        path.display(),
        if dropped > 0 {
            format!(" ({dropped} dropped: the buffer was full)")
        } else {
            String::new()
        }
    );
    Ok(())
}

/// The network on one pass, its units recorded while tracing.
fn network_pass(
    model: &AnyModel,
    left: ImageView<'_>,
    right: ImageView<'_>,
    opts: &InferOptions,
    pass: &'static str,
) -> Result<DepthMaps, s2m2_core::InferError> {
    let started = Instant::now();
    let maps = if trace::is_on() {
        let units = UnitSlices::new(engine_track(), pass, model.describe());
        model.infer_gated(left, right, opts, &units)
    } else {
        model.infer(left, right, opts)
    };
    trace::slice(
        main_track(),
        &format!("{pass} pass"),
        started,
        Instant::now(),
        |a| {
            a.insert("width".into(), left.width.into());
            a.insert("height".into(), left.height.into());
            a.insert("backend".into(), model.backend_name().into());
            a.insert("device".into(), model.describe().into());
        },
    );
    maps
}

/// A [`UnitGate`] that records each work unit as a slice on `track`
/// (stage name; its unit number, band — the unit's index within its stage —
/// and pass as arguments), for an in-process run.
#[derive(Debug)]
struct UnitSlices {
    track: trace::Track,
    pass: &'static str,
    /// The backend's device, which names the track of its GPU timestamps.
    device: String,
    state: Mutex<UnitState>,
}

#[derive(Debug)]
struct UnitState {
    last: Instant,
    units: u32,
    stages: Vec<(&'static str, u32)>,
}

impl UnitSlices {
    /// Units of the pass `pass` from now on, on `track`, run on `device`.
    fn new(track: trace::Track, pass: &'static str, device: String) -> UnitSlices {
        UnitSlices {
            track,
            pass,
            device,
            state: Mutex::new(UnitState {
                last: Instant::now(),
                units: 0,
                stages: Vec::new(),
            }),
        }
    }
}

impl UnitGate for UnitSlices {
    fn unit_done(&self, stage: &'static str) -> Result<(), BackendError> {
        let now = Instant::now();
        let mut s = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let band = match s.stages.iter_mut().find(|(n, _)| *n == stage) {
            Some((_, k)) => {
                *k += 1;
                *k - 1
            }
            None => {
                s.stages.push((stage, 1));
                0
            }
        };
        let (start, unit) = (s.last, s.units);
        trace::slice(self.track, stage, start, now, |a| {
            a.insert("unit".into(), unit.into());
            a.insert("band".into(), band.into());
            a.insert("pass".into(), self.pass.into());
        });
        s.units += 1;
        s.last = now;
        Ok(())
    }

    /// The device's own times of the stages, on a track of their own.
    fn device_spans(&self, spans: &[DeviceSpan]) {
        let track = trace::track(&format!("device: {}", self.device));
        for s in spans {
            trace::slice(track, s.stage, s.start, s.end, |a| {
                a.insert("pass".into(), self.pass.into());
                a.insert("clock".into(), "gpu timestamps".into());
            });
        }
    }
}

/// A classical pass's stages as consecutive slices from `started` (the
/// engine reports their durations, not their boundaries).
fn trace_stages(started: Instant, pass: &'static str, stage_times: &[(&'static str, Duration)]) {
    if !trace::is_on() {
        return;
    }
    let mut at = started;
    for (stage, d) in stage_times {
        trace::slice(engine_track(), stage, at, at + *d, |a| {
            a.insert("pass".into(), pass.into());
            a.insert("engine".into(), "classical".into());
        });
        at += *d;
    }
    trace::slice(main_track(), &format!("{pass} pass"), started, at, |_| {});
}

fn infer_local(
    args: &InferArgs,
    model_path: &Path,
    left: &RgbImage,
    right: &RgbImage,
    opts: &InferOptions,
) -> anyhow::Result<DepthMaps> {
    let loading = Instant::now();
    let (model, load_time) = load_model(model_path, &args.backend)?;
    trace::slice(
        main_track(),
        "load checkpoint",
        loading,
        Instant::now(),
        |_| {},
    );
    let config = model.config();
    eprintln!(
        "model {}: C {} N {} ({}), loaded in {:.2} s on {}",
        model_path.display(),
        config.channels,
        config.blocks,
        size_name(config),
        load_time.as_secs_f64(),
        model.describe()
    );
    let planned = args.memory_budget.is_some() || args.bands.is_some() || args.preview.is_some();
    let plan = if planned {
        let backend = model.plan_backend();
        let req = PlanRequest {
            iterations: opts.iterations,
            backend,
            threads: rayon::current_num_threads(),
            memory_budget: args.memory_budget,
            bands: args.bands.map(|b| b as usize),
            preview_scale: args.preview.as_ref().map(|_| args.preview_scale),
            gflops: default_gflops(backend),
            ..PlanRequest::new(config, left.width, left.height)
        };
        let plan = make_plan(&req)?;
        eprintln!(
            "plan: {} units, predicted peak {} (minimum {}), budget {}",
            plan.unit_count(),
            fmt_bytes(plan.peak_bytes()),
            fmt_bytes(minimum_bytes(&plan)),
            args.memory_budget.map_or("none".into(), fmt_bytes)
        );
        Some(plan)
    } else {
        None
    };
    let started = Instant::now();
    if let (Some((scale, pass)), Some(path)) = (
        plan.as_ref().and_then(|p| p.preview.as_ref()),
        &args.preview,
    ) {
        let small_left =
            downscale(left.into(), *scale).context("cannot downscale the left image")?;
        let small_right =
            downscale(right.into(), *scale).context("cannot downscale the right image")?;
        let mut preview_opts = *opts;
        pass.settings.apply(&mut preview_opts);
        let maps = network_pass(
            &model,
            (&small_left).into(),
            (&small_right).into(),
            &preview_opts,
            "preview",
        )
        .context("the preview failed")?;
        write_preview(path, maps.width, maps.height, maps.disparity)?;
        eprintln!(
            "preview (1/{scale}, {}x{}) after {:.1} s",
            maps.width,
            maps.height,
            started.elapsed().as_secs_f64()
        );
    }
    let mut full_opts = *opts;
    if let Some(p) = &plan {
        p.full.settings.apply(&mut full_opts);
    }
    let maps = network_pass(&model, left.into(), right.into(), &full_opts, "full")
        .context("inference failed")?;
    let total = started.elapsed();
    if args.preview.is_some() {
        eprintln!("final after {:.1} s", total.as_secs_f64());
    }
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

/// The classical engine in this process.
fn infer_classical(
    args: &InferArgs,
    left: &RgbImage,
    right: &RgbImage,
) -> anyhow::Result<DepthMaps> {
    if args.bands.is_some() {
        bail!(
            "--bands applies to the network; the classical engine cuts strips by --memory-budget"
        );
    }
    let params = args.sgm.params();
    let started = Instant::now();
    let plan = sgm::plan(left.width, left.height, &params, args.memory_budget)
        .context("cannot run the classical engine")?;
    let cut = match plan.paths {
        SgmPaths::Eight => format!("{} strip(s) of {} rows", plan.strips, plan.strip_rows),
        _ => "streamed row by row".to_owned(),
    };
    eprintln!(
        "classical engine: disparities {}..{}, P1 {} P2 {}, {} paths, {cut}, predicted peak {}{}",
        plan.min_disparity,
        plan.min_disparity + plan.disparities as i32,
        params.p1,
        params.p2,
        plan.paths,
        fmt_bytes(plan.peak_bytes),
        args.memory_budget
            .map_or(String::new(), |b| format!(", budget {}", fmt_bytes(b)))
    );
    if let Some(path) = &args.preview {
        let (small_left, small_right) = (
            downscale(left.into(), args.preview_scale)
                .context("cannot downscale the left image")?,
            downscale(right.into(), args.preview_scale)
                .context("cannot downscale the right image")?,
        );
        let small = SgmParams {
            min_disparity: params.min_disparity / args.preview_scale as i32,
            max_disparity: params
                .max_disparity
                .map(|m| (m + args.preview_scale as i32 - 1) / args.preview_scale as i32),
            ..params.clone()
        };
        let preview_started = Instant::now();
        let maps = sgm::match_pair((&small_left).into(), (&small_right).into(), &small)
            .context("the preview failed")?;
        trace_stages(preview_started, "preview", &maps.stage_times);
        write_preview(path, maps.width, maps.height, maps.disparity)?;
        eprintln!(
            "preview (1/{}, {}x{}) after {:.1} ms",
            args.preview_scale,
            maps.width,
            maps.height,
            ms(started.elapsed())
        );
    }
    let full_started = Instant::now();
    let maps = sgm::match_planned(left.into(), right.into(), &params, &plan)
        .context("the classical engine failed")?;
    trace_stages(full_started, "full", &maps.stage_times);
    let total = started.elapsed();
    eprintln!(
        "{}x{} on the CPU ({} thread(s))",
        left.width,
        left.height,
        rayon::current_num_threads()
    );
    for (stage, time) in &maps.stage_times {
        eprintln!("  {stage:<18} {:>9.1} ms", ms(*time));
    }
    eprintln!("  {:<18} {:>9.1} ms", "total", ms(total));
    Ok(maps)
}

/// Writes a preview's disparity (in its own pixels) like the main output.
fn write_preview(
    path: &Path,
    width: usize,
    height: usize,
    disparity: Vec<f32>,
) -> anyhow::Result<()> {
    let map = FloatMap::new(width, height, disparity)
        .context("the preview has a map of the wrong size")?;
    image_io::write_map(path, &map, Png16Kind::Disparity)
        .with_context(|| format!("cannot write the preview {}", path.display()))
}

/// Sends the pair to the daemon and copies the planes out of shared memory
/// (they are written to files next, so they must outlive the response).
/// The maps through the daemon, and its depth plane with --rig and
/// --out-depth.
fn infer_daemon(
    args: &InferArgs,
    left: &RgbImage,
    right: &RgbImage,
    opts: &InferOptions,
) -> anyhow::Result<(DepthMaps, Option<Vec<f32>>)> {
    if args.model.is_some() {
        tracing::info!("--model is ignored without --local: the daemon serves its own model");
    }
    let timeout = parse_timeout(args.timeout)?;
    let connection = Connection::open(&args.daemon, &args.remote)?;
    let (w, h) = (dimension(left.width)?, dimension(left.height)?);
    let submit = SubmitOptions {
        iterations: Some(opts.iterations as u8),
        allow_negative: opts.allow_negative,
        memory_budget: args.memory_budget,
        preview: args.preview.as_ref().map(|_| args.preview_scale as u8),
        tiling: args.bands.unwrap_or(0),
        engine: match args.engine {
            None => s2m2_client::EngineChoice::Default,
            Some(EngineChoice::Sgm) => s2m2_client::EngineChoice::Classical,
            Some(EngineChoice::S2m2) => s2m2_client::EngineChoice::S2m2,
        },
        min_disparity: args.sgm.min_disparity,
        max_disparity: args.sgm.max_disparity.unwrap_or(0),
        rig: args.rig,
        outputs: if args.rig.is_some() && args.out_depth.is_some() {
            SubmitOptions::default().outputs | Outputs::DEPTH
        } else {
            SubmitOptions::default().outputs
        },
        ..SubmitOptions::default()
    };
    if args.sgm.is_tuned() {
        bail!(
            "--p1, --p2, --uniqueness, --no-fill and --paths apply to --local runs; the daemon uses its own \
             classical parameters (only the disparity range travels with the request)"
        );
    }
    let pending = connection
        .submit_copy(&left.data, &right.data, (w, h), PixelFormat::Rgb8, &submit)
        .context("cannot submit the pair")?;
    let deadline = Instant::now() + timeout;
    let mut previewed = false;
    let result = loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let answer = match pending.next(left) {
            Err(WaitError::Timeout(_)) => Err(WaitError::Timeout(timeout)),
            other => other,
        };
        match answer.context("the daemon did not deliver a result")? {
            Answer::Preview(p) => {
                let Some(path) = &args.preview else {
                    continue;
                };
                let disparity = p
                    .disparity()
                    .context("the daemon's preview lacks the disparity")?
                    .to_vec();
                let (pw, ph, scale, after) = (p.width(), p.height(), p.scale(), p.round_trip());
                // Give the response back before the final answer comes.
                drop(p);
                write_preview(path, pw, ph, disparity)?;
                eprintln!("preview (1/{scale}, {pw}x{ph}) after {:.1} s", secs(after));
                previewed = true;
            }
            Answer::Final(r) => break r,
        }
    };
    if let Some(path) = &args.preview {
        if previewed {
            eprintln!("final after {:.1} s", secs(result.round_trip()));
        } else {
            eprintln!(
                "warning: no preview arrived before the final answer; {} not written",
                path.display()
            );
        }
    }
    let t = result.timings();
    let engine = match result.engine() {
        Some(s2m2_schemas::Engine::Classical) if result.is_fallback() => {
            "the classical engine (fallback: the network would have missed the deadline)".to_owned()
        }
        Some(s2m2_schemas::Engine::Classical) => "the classical engine".to_owned(),
        _ => format!(
            "{} iteration(s), model C {} N {}",
            opts.iterations,
            result.header().model_channels,
            result.header().model_blocks
        ),
    };
    eprintln!(
        "{}x{}, {engine} on {}",
        result.width(),
        result.height(),
        match result.header().device() {
            "" => result
                .header()
                .backend()
                .ok()
                .flatten()
                .map_or("?", |b| b.name()),
            device => device,
        },
    );
    let line = |name: &str, ns: u64| eprintln!("  {name:<18} {:>9.1} ms", ns as f64 / 1e6);
    line("queue", t.queue_wait_ns);
    line("padding", t.upload_ns);
    for stage in Stage::ALL {
        if stage != Stage::Spare {
            line(stage.name(), t.stage(stage));
        }
    }
    line("output", t.download_ns);
    line("daemon total", t.total_ns);
    eprintln!("  {:<18} {:>9.1} ms", "round trip", ms(result.round_trip()));
    if result.units() > 0 {
        eprintln!(
            "  {} work unit(s), predicted peak {}",
            result.units(),
            fmt_bytes(result.memory_bytes())
        );
    }
    let plane = |p: Option<&[f32]>| {
        p.map(<[f32]>::to_vec)
            .context("the daemon's response lacks a plane")
    };
    if let Some(id) = args.rig {
        let how = if result.is_rectified() {
            "rectified by the daemon"
        } else {
            "rectified already"
        };
        eprintln!("  rig {id}: {how}");
    }
    let depth = match args.out_depth {
        Some(_) if args.rig.is_some() => Some(plane(result.depth())?),
        _ => None,
    };
    let maps = DepthMaps {
        width: result.width(),
        height: result.height(),
        disparity: plane(result.disparity())?,
        confidence: plane(result.confidence())?,
        occlusion: plane(result.occlusion())?,
        stage_times: Vec::new(),
    };
    Ok((maps, depth))
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

fn dimension(v: usize) -> anyhow::Result<u32> {
    u32::try_from(v).with_context(|| format!("image dimension {v} is too large"))
}

fn write_outputs(
    args: &InferArgs,
    maps: DepthMaps,
    rig: Option<&RectifiedRig>,
    left: &RgbImage,
) -> anyhow::Result<()> {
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
    if let Some(rig) = rig {
        if let Some(path) = &args.out_depth {
            let depth = depth::depth_map(rig, &disparity, &confidence, args.min_confidence);
            image_io::write_map(path, &map(depth)?, Png16Kind::DepthMm)?;
        }
        if let Some(path) = &args.out_points {
            let input = depth::CloudInput {
                width,
                height,
                disparity: &disparity,
                confidence: &confidence,
                occlusion: &occlusion,
                rgb: &left.data,
            };
            let cloud = depth::point_cloud(rig, &input, args.min_confidence);
            depth::write_ply(path, &cloud)?;
            eprintln!("{} points written to {}", cloud.len(), path.display());
        }
    }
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

/// Rectifies both images for `raw` (OpenCV's stereoRectify with `alpha`,
/// then initUndistortRectifyMap and a bilinear remap): the rectified rig
/// and pair.
fn rectify_pair(
    raw: &depth::calib::RawStereoCalibration,
    alpha: f64,
    left: &RgbImage,
    right: &RgbImage,
) -> anyhow::Result<(RectifiedRig, RgbImage, RgbImage)> {
    use depth::rectify::{Camera, rectify_maps, remap_bilinear, stereo_rectify};
    let size = (left.width, left.height);
    if let Some(s) = raw.size.filter(|s| *s != size) {
        bail!(
            "the calibration is for {}x{} images, these are {}x{}",
            s.0,
            s.1,
            size.0,
            size.1
        );
    }
    let rect = stereo_rectify(raw, size, alpha).context("cannot rectify the calibration")?;
    let rig = rect.rig().context("cannot rectify the calibration")?;
    let one = |img: &RgbImage, camera| -> anyhow::Result<RgbImage> {
        let table = rectify_maps(&rect, camera, size);
        let data = remap_bilinear(&img.data, 3, img.width, img.height, &table)?;
        Ok(RgbImage::new(table.width, table.height, data)?)
    };
    let (l, r) = rayon::join(|| one(left, Camera::Left), || one(right, Camera::Right));
    eprintln!(
        "rectified the pair (alpha {alpha}): f = {:.2} px, baseline {:.4}, doffs {:.2} px",
        rig.focal_px, rig.baseline_m, rig.doffs
    );
    Ok((rig, l?, r?))
}

/// A probability in `0..=1`.
fn parse_probability(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(p) if (0.0..=1.0).contains(&p) => Ok(p),
        _ => Err(format!("{s:?} is not a probability between 0 and 1")),
    }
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
