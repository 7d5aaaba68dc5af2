//! Argument parsing and the pieces the subcommands share.

/// Appends a formatted line to a `String` (which cannot fail).
macro_rules! outln {
    ($buf:expr) => {
        $buf.push('\n')
    };
    ($buf:expr, $($arg:tt)*) => {{
        use std::fmt::Write as _;
        let _ = writeln!($buf, $($arg)*);
    }};
}

mod bench;
mod devices;
mod engine;
mod eval;
mod golden;
mod infer;
mod inspect;
mod plan;
mod remote;
mod remote_bench;
mod service_bench;
mod soak;
mod status;
mod stream;
mod stream_bench;
mod top;
mod trace;
mod watch;

use std::io::{IsTerminal, Write};
use std::path::Path;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use s2m2_core::backend::gpu::quiet_gpu_logs;
use s2m2_core::checkpoint::{self, LoadProgress, TensorMap};
use s2m2_core::{AnyModel, BackendChoice, BackendRequest};
use tracing_subscriber::EnvFilter;

/// Exit status of a check that ran and failed.
pub const EXIT_FAIL: u8 = 1;
/// Exit status of an error.
pub const EXIT_ERROR: u8 = 2;

/// S²M² stereo matching: disparity, confidence and occlusion from a rectified pair.
#[derive(Debug, Parser)]
#[command(
    name = "s2m2",
    version,
    after_help = "Exit status: 0 success, 1 a check failed (check-golden FAIL, inspect \
                  on an invalid checkpoint), 2 error."
)]
pub struct Cli {
    /// More log output on stderr (-v info, -vv debug, -vvv trace); without it
    /// RUST_LOG is honoured (default: warnings only).
    #[arg(short, long, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,

    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Runs the network on a stereo pair and writes the maps.
    Infer(infer::InferArgs),
    /// Checks the network against a golden case (weights.pth + golden.safetensors).
    CheckGolden(golden::GoldenArgs),
    /// Compares a disparity map with the ground truth.
    Eval(eval::EvalArgs),
    /// Describes a checkpoint: configuration, parameter count, validity.
    Inspect(inspect::InspectArgs),
    /// Times inference on a synthetic stereo pair.
    BenchModel(bench::BenchArgs),
    /// Plans a frame's work units within a memory budget (peak memory, units, time).
    Plan(plan::PlanArgs),
    /// Shows the running daemon's model, limits and per-client counters.
    Status(status::StatusArgs),
    /// Replays image pairs to the daemon at a fixed frame rate, like a camera
    /// (requests, or published on a camera stream with --publish).
    Stream(stream::StreamArgs),
    /// Reads a camera stream's depth results: latency per frame, drops.
    Watch(watch::WatchArgs),
    /// Measures a camera stream's transport with 1, 3, 8… subscribers and the
    /// daemon's idle CPU.
    BenchStream(stream_bench::StreamBenchArgs),
    /// Measures the round trip through the Zenoh bridge beyond compute,
    /// beside local shared memory (--compare-local).
    BenchRemote(remote_bench::RemoteBenchArgs),
    /// Drives the daemon from K client processes; latency per stage.
    Bench(service_bench::ServiceBenchArgs),
    /// Many requests from several clients, each counted to its one answer;
    /// the daemon's fds, shared memory and RSS before and after.
    Soak(soak::SoakArgs),
    /// Lists the GPU adapters wgpu finds, with their limits and features.
    Devices(devices::DevicesArgs),
    /// A live view of the daemon: clients, lanes, requests in progress,
    /// frames/s and latency percentiles; `--once` for one JSON snapshot.
    Top(top::TopArgs),
    /// Records the running daemon and its traced clients (S2M2_TRACE=1) for
    /// a while into a trace file for ui.perfetto.dev.
    Trace(trace::TraceArgs),
}

/// How a subcommand that did not error ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Success,
    /// The command ran, and what it checked is wrong.
    Failed,
}

impl From<Outcome> for ExitCode {
    fn from(o: Outcome) -> Self {
        match o {
            Outcome::Success => ExitCode::SUCCESS,
            Outcome::Failed => ExitCode::from(EXIT_FAIL),
        }
    }
}

pub fn run(command: Command) -> anyhow::Result<Outcome> {
    match command {
        Command::Infer(args) => infer::run(args),
        Command::CheckGolden(args) => golden::run(args),
        Command::Eval(args) => eval::run(args),
        Command::Inspect(args) => inspect::run(args),
        Command::BenchModel(args) => bench::run(args),
        Command::Plan(args) => plan::run(args),
        Command::Status(args) => status::run(args),
        Command::Stream(args) => stream::run(args),
        Command::Watch(args) => watch::run(args),
        Command::BenchStream(args) => stream_bench::run(args),
        Command::BenchRemote(args) => remote_bench::run(args),
        Command::Bench(args) => service_bench::run(args),
        Command::Soak(args) => soak::run(args),
        Command::Devices(args) => devices::run(args),
        Command::Top(args) => top::run(args),
        Command::Trace(args) => trace::run(args),
    }
}

/// Logging to stderr: `-v` levels win over `RUST_LOG`.
pub fn init_logging(verbose: u8) {
    let filter = match verbose {
        0 => EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn")),
        1 => EnvFilter::new(quiet_gpu_logs("info")),
        2 => EnvFilter::new(quiet_gpu_logs("debug")),
        _ => EnvFilter::new(quiet_gpu_logs("trace")),
    };
    // Fails only when a subscriber is already installed, which main never does.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Sizes the global rayon pool; `None` keeps rayon's default.
pub fn configure_threads(threads: Option<usize>) -> anyhow::Result<()> {
    if let Some(n) = threads {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .context("cannot start the thread pool")?;
    }
    tracing::info!(threads = rayon::current_num_threads(), "thread pool");
    Ok(())
}

/// Where the daemon is: `--service` and `--ipc-prefix`, defaulting to
/// `S2M2_SERVICE` / `S2M2_IPC_PREFIX` and then to the daemon's defaults.
#[derive(Debug, Clone, clap::Args)]
pub struct DaemonArgs {
    /// Base of the daemon's service names (its `service_name`).
    #[arg(long, value_name = "NAME", env = "S2M2_SERVICE", default_value = s2m2_schemas::DEFAULT_SERVICE_BASE)]
    pub service: String,
    /// The daemon's iceoryx2 prefix (its `ipc_prefix`).
    #[arg(long, value_name = "PREFIX", env = "S2M2_IPC_PREFIX", default_value = s2m2_schemas::DEFAULT_IPC_PREFIX)]
    pub ipc_prefix: String,
}

impl DaemonArgs {
    pub fn options(&self) -> s2m2_client::ClientOptions {
        s2m2_client::ClientOptions {
            service: self.service.clone(),
            ipc_prefix: self.ipc_prefix.clone(),
            ..s2m2_client::ClientOptions::default()
        }
    }

    /// Connects, with a hint when no daemon runs.
    pub fn connect(&self) -> anyhow::Result<s2m2_client::Client> {
        iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
        s2m2_client::Client::connect(&self.options()).map_err(|e| match e {
            s2m2_client::ConnectError::NoDaemon { .. } => anyhow::Error::new(e)
                .context("cannot reach the daemon (start s2m2d, or run with --local)"),
            other => anyhow::Error::new(other).context("cannot connect to the daemon"),
        })
    }
}

/// Parses a timeout in seconds.
pub fn parse_timeout(secs: f64) -> anyhow::Result<Duration> {
    if !(secs.is_finite() && secs > 0.0 && secs < 1e9) {
        anyhow::bail!("the timeout must be a positive number of seconds, not {secs}");
    }
    Ok(Duration::from_secs_f64(secs))
}

/// Parses `--threads`: a positive count.
pub fn parse_threads(s: &str) -> Result<usize, String> {
    match s.trim().parse::<usize>() {
        Ok(0) => Err("must be at least 1".into()),
        Ok(n) => Ok(n),
        Err(_) => Err(format!("{s:?} is not a thread count")),
    }
}

/// A progress callback drawing a byte bar on stderr, only when stderr is a terminal.
struct LoadBar {
    bar: Option<ProgressBar>,
    enabled: bool,
    label: &'static str,
}

impl LoadBar {
    fn new(label: &'static str) -> Self {
        Self {
            bar: None,
            enabled: std::io::stderr().is_terminal(),
            label,
        }
    }

    fn update(&mut self, p: LoadProgress) {
        if !self.enabled {
            return;
        }
        let bar = self.bar.get_or_insert_with(|| {
            let bar = ProgressBar::new(p.bytes_total);
            if let Ok(style) = ProgressStyle::with_template(
                "{msg} [{bar:40}] {bytes}/{total_bytes} ({binary_bytes_per_sec}, {eta})",
            ) {
                bar.set_style(style.progress_chars("=> "));
            }
            bar.set_message(self.label);
            bar
        });
        bar.set_length(p.bytes_total);
        bar.set_position(p.bytes_done);
    }

    fn finish(self) {
        if let Some(bar) = self.bar {
            bar.finish_and_clear();
        }
    }
}

/// Which backend runs the network in-process: `--backend`, `--adapter`.
#[derive(Debug, Clone, clap::Args)]
pub struct BackendArgs {
    /// cpu, wgpu, or auto (a hardware GPU when wgpu finds one, else the CPU;
    /// software adapters such as lavapipe only when asked for by name or
    /// with wgpu).
    #[arg(long, value_name = "BACKEND", value_parser = parse_backend)]
    pub backend: Option<BackendChoice>,
    /// The GPU adapter to use: a part of its name, as `s2m2 devices` lists
    /// them (case-insensitive).
    #[arg(long, value_name = "NAME")]
    pub adapter: Option<String>,
    /// On wgpu: convolutions and linear layers in half precision (needs the
    /// adapter's SHADER_F16; about 1e-2 px of disparity error, see README).
    #[arg(long)]
    pub f16: bool,
}

impl BackendArgs {
    /// The backend asked for (default auto).
    pub fn choice(&self) -> BackendChoice {
        self.backend.unwrap_or_default()
    }

    /// Whether any of the flags was given.
    pub fn given(&self) -> bool {
        self.backend.is_some() || self.adapter.is_some() || self.f16
    }

    /// The request for `s2m2_core::select`.
    pub fn request(&self) -> BackendRequest {
        BackendRequest {
            choice: self.choice(),
            adapter: self.adapter.clone(),
            f16: self.f16,
        }
    }
}

fn parse_backend(s: &str) -> Result<BackendChoice, String> {
    s.parse()
        .map_err(|e: s2m2_core::select::UnknownBackend| e.to_string())
}

/// Loads a model onto the chosen backend, with a progress bar; returns the
/// load time.
pub fn load_model(path: &Path, backend: &BackendArgs) -> anyhow::Result<(AnyModel, Duration)> {
    let started = Instant::now();
    let mut bar = LoadBar::new("loading");
    let model = AnyModel::load(path, &backend.request(), &mut |p| bar.update(p));
    bar.finish();
    let (model, note) = model.with_context(|| format!("cannot load model {}", path.display()))?;
    if let Some(note) = note {
        tracing::info!("backend auto: {note}");
    }
    let elapsed = started.elapsed();
    let config = model.config();
    tracing::info!(
        channels = config.channels,
        blocks = config.blocks,
        secs = elapsed.as_secs_f64(),
        device = model.describe(),
        "model loaded"
    );
    Ok((model, elapsed))
}

/// Loads the raw tensors of a checkpoint, with a progress bar.
pub fn load_tensors(path: &Path) -> anyhow::Result<TensorMap> {
    let mut bar = LoadBar::new("reading");
    let tensors = checkpoint::load_tensors(path, &mut |p| bar.update(p));
    bar.finish();
    tensors.with_context(|| format!("cannot load checkpoint {}", path.display()))
}

/// The nearest-rank `p` quantile (0 < p ≤ 1) of `sorted`; 0 when empty.
pub fn nearest_rank(sorted: &[u64], p: f64) -> u64 {
    let n = sorted.len();
    if n == 0 {
        return 0;
    }
    sorted[((p * n as f64).ceil() as usize).clamp(1, n) - 1]
}

/// Milliseconds, for display.
pub fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// `size_name()` or "custom".
pub fn size_name(config: s2m2_core::NetworkConfig) -> &'static str {
    config.size_name().unwrap_or("custom")
}

/// Writes a command's output to stdout. A reader that went away (`| head`)
/// is not an error: the output is simply cut short.
pub fn emit(text: &str) -> anyhow::Result<()> {
    let mut out = std::io::stdout().lock();
    match out.write_all(text.as_bytes()).and_then(|()| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => {
            Err(anyhow::Error::new(e).context("cannot write to stdout"))
        }
        _ => Ok(()),
    }
}
