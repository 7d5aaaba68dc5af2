//! `s2m2d`: the depth-service daemon.
//!
//! Loads the configured checkpoint once (without one it serves the
//! classical engine only), then serves depth requests over iceoryx2 shared
//! memory until SIGINT or SIGTERM. Exit status: 0 after a clean shutdown, 2
//! when it cannot start (bad configuration, unloadable checkpoint, services
//! that cannot be opened).
//!
//! `--check-config` stops after the configuration's checks: it prints the
//! effective configuration and the shared-memory budget, and exits 0 (valid)
//! or 2, without creating any iceoryx2 resource.

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Context;
use clap::Parser;
use s2m2_core::backend::Backend as _;
use s2m2_core::backend::gpu::quiet_gpu_logs;
use s2m2_core::{AnyModel, BackendChoice, BackendRequest, CpuBackend, Model};
use s2m2_daemon::check::RunMode;
use s2m2_daemon::config::{Backend, DaemonConfig, Origins, Overrides, QueuePolicy};
use s2m2_daemon::engine::{EngineOptions, EngineWorker, HOLD_FILE_NAME};
use s2m2_daemon::logging::LogStyle;
use s2m2_daemon::server::{Daemon, ModelInfo};
use s2m2_daemon::units::UnitScheduler;
use s2m2_schemas::{BackendKind, ModelStatus};
use tracing_subscriber::EnvFilter;

/// The s2m2 depth-service daemon: serves S²M² stereo depth to local
/// processes over shared memory.
#[derive(Debug, Parser)]
#[command(name = "s2m2d", version)]
struct Args {
    /// Configuration file (TOML; see daemon/s2m2d.example.toml). Without it,
    /// the defaults apply.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Model checkpoint (.pth or .safetensors); overrides `checkpoint`.
    /// Without any, the daemon serves the classical engine only.
    #[arg(long, value_name = "CKPT")]
    checkpoint: Option<PathBuf>,
    /// Base of the service names; overrides `service_name`.
    #[arg(long, value_name = "NAME")]
    service_name: Option<String>,
    /// cpu, wgpu or auto; overrides `backend`.
    #[arg(long, value_parser = parse_backend)]
    backend: Option<Backend>,
    /// Part of a GPU adapter's name; overrides `adapter`.
    #[arg(long, value_name = "NAME")]
    adapter: Option<String>,
    /// Half-precision matrix products on wgpu; sets `f16 = true`.
    #[arg(long)]
    f16: bool,
    /// Overrides `max_clients`.
    #[arg(long, value_name = "N")]
    max_clients: Option<u32>,
    /// Overrides `in_flight_per_client`.
    #[arg(long, value_name = "N")]
    in_flight_per_client: Option<u32>,
    /// Overrides `lane_depth`.
    #[arg(long, value_name = "N")]
    lane_depth: Option<u32>,
    /// Largest frame, WIDTHxHEIGHT; overrides `max_frame_width` and `max_frame_height`.
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    max_frame: Option<(u32, u32)>,
    /// latest or reject; overrides `queue_policy`.
    #[arg(long, value_parser = parse_policy)]
    queue_policy: Option<QueuePolicy>,
    /// Overrides `refinement_iterations`.
    #[arg(long, value_name = "N")]
    iters: Option<u8>,
    /// RUST_LOG-style filter; overrides `log_filter`.
    #[arg(long, value_name = "FILTER")]
    log: Option<String>,
    /// Overrides `housekeeping_interval_ms`.
    #[arg(long, value_name = "MS")]
    housekeeping_ms: Option<u64>,
    /// Overrides `ipc_prefix`.
    #[arg(long, value_name = "PREFIX")]
    ipc_prefix: Option<String>,
    /// Overrides `memory_budget` (e.g. 1.25GiB; "" for none).
    #[arg(long, value_name = "SIZE")]
    memory_budget: Option<String>,
    /// Overrides `unit_target_ms`.
    #[arg(long, value_name = "MS")]
    unit_target_ms: Option<u32>,
    /// Overrides `preemption` (on or off).
    #[arg(long, value_name = "on|off", value_parser = parse_on_off)]
    preemption: Option<bool>,
    /// Overrides `max_in_progress`.
    #[arg(long, value_name = "N")]
    max_in_progress: Option<u32>,
    /// Check the configuration (the file and the flags, as a start would),
    /// print the effective values and the shared-memory budget, and exit: 0
    /// when valid, 2 when not. Creates no shared memory and loads no model
    /// (the checkpoint is only checked to be a readable file of a known
    /// format).
    #[arg(long)]
    check_config: bool,
    /// Benchmarking aid: answer every request with zero planes without
    /// running the network, to measure the transport alone (`s2m2 bench`).
    #[arg(long)]
    transport_only: bool,
    /// Testing aid, not for production: while the file `hold` exists in
    /// DIR, a request that has the engine waits before computing anything
    /// (a request whose client leaves meanwhile stops waiting). Lets tests
    /// keep the engine busy deterministically.
    #[arg(long, value_name = "DIR")]
    test_hold_dir: Option<PathBuf>,
}

fn parse_on_off(s: &str) -> Result<bool, String> {
    match s {
        "on" | "true" => Ok(true),
        "off" | "false" => Ok(false),
        _ => Err("expected on or off".into()),
    }
}

fn parse_backend(s: &str) -> Result<Backend, String> {
    match s {
        "cpu" => Ok(Backend::Cpu),
        "wgpu" => Ok(Backend::Wgpu),
        "auto" => Ok(Backend::Auto),
        _ => Err("expected cpu, wgpu or auto".into()),
    }
}

fn parse_policy(s: &str) -> Result<QueuePolicy, String> {
    match s {
        "latest" => Ok(QueuePolicy::Latest),
        "reject" => Ok(QueuePolicy::Reject),
        _ => Err("expected latest or reject".into()),
    }
}

fn parse_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or("expected WIDTHxHEIGHT, e.g. 2448x2048")?;
    let n = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("{v:?}: {e}"));
    Ok((n(w)?, n(h)?))
}

fn main() -> ExitCode {
    match run(Args::parse()) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("s2m2d: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

/// The configuration a start uses, and where each value came from.
fn config_from(args: &Args) -> anyhow::Result<(DaemonConfig, Origins)> {
    let mut origins = Origins::default();
    let mut config = match (&args.config, &args.checkpoint) {
        (Some(path), _) => {
            let (config, keys) = DaemonConfig::from_file_with_keys(path)?;
            origins.file = keys;
            config
        }
        (None, Some(ckpt)) => DaemonConfig::new(ckpt.clone()),
        (None, None) => DaemonConfig::classical(),
    };
    let overrides = Overrides {
        service_name: args.service_name.clone(),
        checkpoint: args.checkpoint.clone(),
        backend: args.backend,
        adapter: args.adapter.clone(),
        f16: args.f16.then_some(true),
        max_clients: args.max_clients,
        in_flight_per_client: args.in_flight_per_client,
        lane_depth: args.lane_depth,
        max_frame_width: args.max_frame.map(|(w, _)| w),
        max_frame_height: args.max_frame.map(|(_, h)| h),
        queue_policy: args.queue_policy,
        refinement_iterations: args.iters,
        log_filter: args.log.clone(),
        housekeeping_interval_ms: args.housekeeping_ms,
        ipc_prefix: args.ipc_prefix.clone(),
        memory_budget: args.memory_budget.clone(),
        unit_target_ms: args.unit_target_ms,
        preemption: args.preemption,
        max_in_progress: args.max_in_progress,
    };
    config.apply_overrides(&overrides)?;
    origins.flags = overrides.keys().into_iter().collect();
    Ok((config, origins))
}

fn run(args: Args) -> anyhow::Result<()> {
    let (config, origins) = config_from(&args)?;
    if let Some(dir) = &args.test_hold_dir
        && !dir.is_dir()
    {
        anyhow::bail!("--test-hold-dir {}: not a directory", dir.display());
    }
    let filter = EnvFilter::try_new(quiet_gpu_logs(&config.log_filter))?;
    if args.check_config {
        let mode = RunMode {
            config_file: args.config.clone(),
            transport_only: args.transport_only,
            test_hold_dir: args.test_hold_dir.clone(),
        };
        let report = s2m2_daemon::check::report(
            &config,
            &origins,
            &mode,
            s2m2_daemon::shm::dev_shm_bytes(),
        )?;
        use std::io::Write as _;
        let mut out = std::io::stdout().lock();
        out.write_all(report.as_bytes())
            .and_then(|()| out.flush())
            .context("cannot write the report")?;
        return Ok(());
    }
    s2m2_daemon::logging::init(filter, LogStyle::detect())
        .map_err(|e| anyhow::anyhow!("cannot install the logger: {e}"))?;
    // iceoryx2's own log: warnings and worse.
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Warn);

    let classical_device = CpuBackend.describe();
    let (model, info) = match config.checkpoint.clone() {
        Some(checkpoint) => {
            let (model, info) = load_network(&config, &checkpoint, classical_device)?;
            (Some(model), info)
        }
        None => {
            tracing::info!(
                device = %classical_device,
                paths = config.classical_paths,
                "no checkpoint: the classical engine (census + semi-global matching) answers \
                 every request"
            );
            if config.backend != Backend::Auto || !config.adapter.is_empty() || config.f16 {
                tracing::info!(
                    "backend, adapter and f16 choose the network's device: unused without a checkpoint"
                );
            }
            (None, ModelInfo::classical_only(classical_device))
        }
    };

    let daemon = Daemon::open(config.clone(), info.clone())?;
    let service = s2m2_schemas::request_service_name(&config.service_name);
    if info.network {
        eprintln!(
            "s2m2d: model {} (C {}, N {}, {} parameters) on {}, and the classical engine ({} \
             paths) on request; service {:?}, ipc prefix {:?}",
            info.status.size_name.as_deref().unwrap_or("custom"),
            info.status.channels,
            info.status.blocks,
            info.status.parameters,
            info.device,
            config.classical_paths,
            service,
            config.ipc_prefix,
        );
    } else {
        eprintln!(
            "s2m2d: no checkpoint: the classical engine ({} paths) on {} for every request; \
             service {:?}, ipc prefix {:?}",
            config.classical_paths, info.classical_device, service, config.ipc_prefix,
        );
    }
    eprintln!("s2m2d: shared memory: {}", daemon.budget());
    eprintln!("s2m2d: shared memory: {}", daemon.budget().apparent_sizes());
    if let Some(w) =
        s2m2_daemon::shm::dev_shm_bytes().and_then(|b| daemon.budget().capacity_warning(b))
    {
        eprintln!("s2m2d: shared memory: {w}");
    }
    let (done_tx, done_rx) = crossbeam::channel::unbounded();
    if args.transport_only {
        eprintln!("s2m2d: TRANSPORT-ONLY mode: the network does not run, planes are zero");
    }
    if let Some(dir) = &args.test_hold_dir {
        eprintln!(
            "s2m2d: TEST HOLD: requests wait before computing while {} exists",
            dir.join(HOLD_FILE_NAME).display()
        );
    }
    let options = EngineOptions {
        transport_only: args.transport_only,
        test_hold_dir: args.test_hold_dir.clone(),
    };
    let (ipc, wake) = (daemon.ipc_config().clone(), daemon.wake_service());
    let units = Arc::new(UnitScheduler::new(config.preemption));
    let engine = match model {
        Some(AnyModel::Cpu(m)) => EngineWorker::start(Some(m), options, units, ipc, wake, done_tx)?,
        Some(AnyModel::Gpu(m)) => EngineWorker::start(Some(m), options, units, ipc, wake, done_tx)?,
        None => EngineWorker::start(
            None::<Model<CpuBackend>>,
            options,
            units,
            ipc,
            wake,
            done_tx,
        )?,
    };
    let totals = daemon.serve(engine, done_rx)?;
    eprintln!(
        "s2m2d: stopped after {} requests ({} answered, {} dropped, {} rejected, {} invalid, \
         {} expired, {} errors, {} abandoned, {} shutting down)",
        totals.received,
        totals.answered,
        totals.dropped,
        totals.rejected,
        totals.invalid,
        totals.expired,
        totals.errors,
        totals.abandoned,
        totals.shutting_down
    );
    Ok(())
}

/// Loads the network on the configured backend.
fn load_network(
    config: &DaemonConfig,
    checkpoint: &std::path::Path,
    classical_device: String,
) -> anyhow::Result<(AnyModel, ModelInfo)> {
    let choice = match config.backend {
        Backend::Cpu => BackendChoice::Cpu,
        Backend::Wgpu => BackendChoice::Wgpu,
        Backend::Auto => BackendChoice::Auto,
    };
    let request = BackendRequest {
        choice,
        adapter: (!config.adapter.is_empty()).then(|| config.adapter.clone()),
        f16: config.f16,
    };
    let started = Instant::now();
    let (model, note) = AnyModel::load(checkpoint, &request, &mut |_| {}).with_context(|| {
        format!(
            "cannot load the checkpoint {} on backend {}",
            checkpoint.display(),
            config.backend
        )
    })?;
    if let Some(note) = note {
        tracing::info!("backend auto: {note}");
    }
    let net = model.config();
    let info = ModelInfo {
        status: ModelStatus {
            channels: net.channels as u32,
            blocks: net.blocks as u32,
            parameters: net.parameter_count() as u64,
            size_name: net.size_name().map(str::to_owned),
            checkpoint: checkpoint.display().to_string(),
        },
        backend: match &model {
            AnyModel::Cpu(_) => BackendKind::Cpu,
            AnyModel::Gpu(_) => BackendKind::Wgpu,
        },
        device: model.describe(),
        gpu: match &model {
            AnyModel::Cpu(_) => None,
            AnyModel::Gpu(m) => Some(m.backend().context_handle()),
        },
        network: true,
        classical_device,
    };
    tracing::info!(
        channels = net.channels,
        blocks = net.blocks,
        parameters = net.parameter_count(),
        "model loaded in {:.2} s; the classical engine is served to requests that ask for it",
        started.elapsed().as_secs_f64()
    );
    Ok((model, info))
}
