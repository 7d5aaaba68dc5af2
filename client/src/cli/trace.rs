//! `s2m2 trace`: records the running daemon (and the clients started with
//! `S2M2_TRACE=1`) for a while and writes one trace file (Chrome trace JSON
//! or Perfetto protobuf).
//!
//! Subscribing to the daemon's trace service is the request: the daemon
//! records while the service has a subscriber and publishes its events
//! every housekeeping tick (an empty batch too, which tells this command it
//! is recording). On stop (the time is up, or SIGINT) the command reads on
//! until the daemon has published once more, so its last events are in.

use std::collections::{BTreeMap, HashSet};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use iceoryx2::prelude::*;
use s2m2_schemas::{TRACE_RECORDER_BUFFER, TraceBatch, TraceEvent, monotonic_now_ns};

use super::infer::{TraceFormat, trace_format};
use super::{DaemonArgs, Outcome, parse_timeout};

#[derive(Debug, Args)]
pub struct TraceArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// How long to record (Ctrl-C stops earlier and still writes the file).
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    seconds: f64,
    /// The trace file: `.json` (Chrome trace JSON) or `.perfetto-trace`
    /// (Perfetto protobuf).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Seconds to wait for the daemon to start recording.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    timeout: f64,
}

/// How often the subscriber is read: well within a recorder buffer of
/// batches published every housekeeping tick.
const POLL: Duration = Duration::from_millis(10);

static STOP: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, Ordering::Relaxed);
}

/// SIGINT and SIGTERM end the recording instead of the process.
fn catch_stop_signals() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// What arrived from each process.
#[derive(Debug, Default)]
struct Collected {
    events: Vec<TraceEvent>,
    /// Metadata already kept: (pid, tid, name) → once.
    meta: HashSet<(u32, u64, String)>,
    /// Per process.
    processes: BTreeMap<u32, Publisher>,
}

/// What one process sent.
#[derive(Debug, Default)]
struct Publisher {
    batches: u64,
    events: u64,
    /// Events its full buffer dropped.
    dropped: u64,
    newest_ns: u64,
    /// The lowest and highest batch numbers seen: batches in between that
    /// did not arrive were lost while this command fell behind.
    seq: Option<(u64, u64)>,
}

impl Publisher {
    fn lost_batches(&self) -> u64 {
        self.seq
            .map_or(0, |(lo, hi)| (hi - lo + 1).saturating_sub(self.batches))
    }
}

impl Collected {
    fn add(&mut self, batch: TraceBatch) {
        let p = self.processes.entry(batch.pid).or_default();
        p.batches += 1;
        p.events += batch.events.len() as u64;
        p.dropped += batch.dropped;
        p.newest_ns = p.newest_ns.max(batch.published_ns);
        p.seq = Some(p.seq.map_or((batch.seq, batch.seq), |(lo, hi)| {
            (lo.min(batch.seq), hi.max(batch.seq))
        }));
        for e in batch.events {
            if e.ph == "M" && !self.meta.insert((e.pid, e.tid, e.name.clone())) {
                continue;
            }
            self.events.push(e);
        }
    }

    fn newest_from(&self, pid: u32) -> u64 {
        self.processes.get(&pid).map_or(0, |p| p.newest_ns)
    }
}

pub fn run(args: TraceArgs) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let format = trace_format(&args.out)?;
    let seconds = parse_timeout(args.seconds).context("--seconds")?;
    let timeout = parse_timeout(args.timeout).context("--timeout")?;
    let options = args.daemon.options();
    let daemon_pid = s2m2_client::read_status(&options, timeout)
        .context("cannot reach the daemon (start s2m2d first)")?
        .daemon_pid;
    let config = s2m2_schemas::iceoryx2_config(&options.ipc_prefix)?;
    let node = NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))
        .context("cannot create an iceoryx2 node")?;
    let service = s2m2_schemas::open_trace_service(&node, &options.service, false)
        .context("the daemon offers no trace service (is it older than this command?)")?;
    let subscriber = service
        .subscriber_builder()
        .buffer_size(TRACE_RECORDER_BUFFER)
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))
        .context("cannot subscribe to the trace service (two recorders already?)")?;
    catch_stop_signals();
    let mut got = Collected::default();
    let receive = |got: &mut Collected| -> anyhow::Result<()> {
        while let Some(sample) = subscriber
            .receive()
            .map_err(|e| anyhow::anyhow!("{e:?}"))
            .context("cannot read the trace service")?
        {
            match TraceBatch::from_json(sample.payload()) {
                Ok(b) => got.add(b),
                Err(e) => eprintln!("s2m2 trace: skipping a malformed batch: {e}"),
            }
        }
        Ok(())
    };
    // The daemon's first batch says it records.
    let asked = Instant::now();
    while got.newest_from(daemon_pid) == 0 {
        receive(&mut got)?;
        if asked.elapsed() > timeout {
            bail!("the daemon (pid {daemon_pid}) did not start recording within {timeout:?}");
        }
        if STOP.load(Ordering::Relaxed) {
            bail!("interrupted before the daemon started recording");
        }
        std::thread::sleep(POLL);
    }
    eprintln!(
        "s2m2 trace: recording (daemon pid {daemon_pid}) for up to {:.1} s; Ctrl-C stops",
        seconds.as_secs_f64()
    );
    let until = Instant::now() + seconds;
    while Instant::now() < until && !STOP.load(Ordering::Relaxed) {
        receive(&mut got)?;
        std::thread::sleep(POLL);
    }
    // The daemon's events up to now arrive with its next batch.
    let stop_ns = monotonic_now_ns();
    let waiting = Instant::now();
    while got.newest_from(daemon_pid) <= stop_ns && waiting.elapsed() < timeout {
        receive(&mut got)?;
        std::thread::sleep(POLL);
    }
    if got.newest_from(daemon_pid) <= stop_ns {
        eprintln!("s2m2 trace: the daemon's last batch did not come: its last events are missing");
    }
    drop(subscriber);
    write(&args, format, &got)?;
    Ok(Outcome::Success)
}

fn write(args: &TraceArgs, format: TraceFormat, got: &Collected) -> anyhow::Result<()> {
    std::fs::write(&args.out, format.encode(&got.events))
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    let flows: HashSet<u64> = got
        .events
        .iter()
        .filter(|e| e.ph == "s")
        .filter_map(|e| e.id)
        .collect();
    eprintln!(
        "s2m2 trace: {} events from {} process(es), {} traced client request(s), written to {}",
        got.events.len(),
        got.processes.len(),
        flows.len(),
        args.out.display()
    );
    for (pid, p) in &got.processes {
        if p.dropped > 0 {
            eprintln!(
                "s2m2 trace: pid {pid} dropped {} event(s) (its buffer was full; {} kept)",
                p.dropped, p.events
            );
        }
        let lost = p.lost_batches();
        if lost > 0 {
            eprintln!(
                "s2m2 trace: {lost} batch(es) of pid {pid} were lost: this command fell behind"
            );
        }
    }
    Ok(())
}
