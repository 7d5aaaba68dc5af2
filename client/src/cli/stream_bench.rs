//! `s2m2 bench-stream NAME`: a camera stream's transport measured from one
//! process — a publisher and K subscriber threads — for each K asked for:
//! per result the time from the daemon publishing it to each subscriber
//! receiving it, and from capture to received; then the daemon's CPU while
//! the stream is idle. A measurement, not a check.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_client::{DepthSubscriber, StreamPublisher, SubmitOptions, WaitError};
use s2m2_schemas::{PixelFormat, monotonic_now_ns};

use super::{DaemonArgs, Outcome, emit, nearest_rank};

#[derive(Debug, Args)]
pub struct StreamBenchArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// The stream (a `[[stream]]` of the daemon's config).
    #[arg(value_name = "NAME")]
    name: String,
    /// Subscriber counts to measure, comma-separated.
    #[arg(
        long,
        value_name = "K,K,…",
        default_value = "1,3,8",
        value_delimiter = ','
    )]
    subscribers: Vec<usize>,
    /// Frames per subscriber count.
    #[arg(long, value_name = "N", default_value_t = 200)]
    frames: u64,
    /// Frame size.
    #[arg(long, value_name = "WxH", default_value = "640x480", value_parser = super::bench::parse_size)]
    size: (usize, usize),
    /// Frames per second published (slow enough for the daemon to answer each).
    #[arg(long, value_name = "N", default_value_t = 30.0)]
    fps: f64,
    /// Seconds of idle stream over which the daemon's CPU is read.
    #[arg(long, value_name = "S", default_value_t = 5.0)]
    idle_seconds: f64,
    /// Results as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// What one subscriber thread saw: (published → received, capture →
/// received) per result, ns, and the results it missed.
struct Seen {
    latencies: Vec<(u64, u64)>,
    missed: u64,
}

/// The nearest-rank `p` quantile of sorted values, ms.
fn percentile(sorted: &[u64], p: f64) -> f64 {
    nearest_rank(sorted, p) as f64 / 1e6
}

/// utime + stime of `pid`, in clock ticks.
fn cpu_ticks(pid: u32) -> anyhow::Result<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .with_context(|| format!("cannot read /proc/{pid}/stat (the daemon must run here)"))?;
    // Fields after the command name (which may hold spaces) start at ") ".
    let rest = stat.rsplit_once(") ").map_or("", |(_, r)| r);
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let field = |i: usize| -> u64 { fields.get(i).and_then(|v| v.parse().ok()).unwrap_or(0) };
    // utime and stime are fields 14 and 15 of stat, 12 and 13 after the name.
    Ok(field(11) + field(12))
}

pub fn run(args: StreamBenchArgs) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    if !(args.fps.is_finite() && args.fps > 0.0 && args.fps <= 1000.0) {
        bail!("--fps must be a positive rate up to 1000, not {}", args.fps);
    }
    if args.subscribers.iter().any(|&k| k == 0 || k > 32) || args.frames == 0 {
        bail!("--subscribers takes counts 1..=32 and --frames at least 1");
    }
    if !(args.idle_seconds.is_finite() && args.idle_seconds >= 0.0) {
        bail!("--idle-seconds must be ≥ 0");
    }
    let options = args.daemon.options();
    let (w, h) = args.size;
    let (w32, h32) = (u32::try_from(w)?, u32::try_from(h)?);
    let pattern: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let mut camera = StreamPublisher::open(&options, &args.name)
        .with_context(|| format!("cannot open stream {:?}", args.name))?;
    if !camera.daemon_present() {
        bail!("no daemon serves stream {:?}", args.name);
    }
    let period = Duration::from_secs_f64(1.0 / args.fps);
    let mut rows = Vec::new();
    for &k in &args.subscribers {
        // The sequence number after which the subscribers stop.
        let last = Arc::new(AtomicU64::new(u64::MAX));
        let ready = Arc::new(Barrier::new(k + 1));
        let threads: Vec<_> = (0..k)
            .map(|_| {
                let (options, name) = (options.clone(), args.name.clone());
                let (last, ready) = (Arc::clone(&last), Arc::clone(&ready));
                std::thread::spawn(move || -> anyhow::Result<Seen> {
                    let sub = DepthSubscriber::open(&options, &name);
                    ready.wait();
                    let sub = sub?;
                    let mut seen = Seen {
                        latencies: Vec::new(),
                        missed: 0,
                    };
                    let mut prev: Option<u64> = None;
                    let mut quiet = Instant::now();
                    loop {
                        // The last frame's number is known once it is published.
                        if prev.is_some_and(|p| p >= last.load(Ordering::Acquire)) {
                            return Ok(seen);
                        }
                        let r = match sub.next(Duration::from_millis(200)) {
                            Ok(r) => r,
                            Err(WaitError::Timeout(_))
                                if quiet.elapsed() < Duration::from_secs(30) =>
                            {
                                continue;
                            }
                            Err(WaitError::Timeout(_)) => bail!("no result for 30 s"),
                            Err(e) => return Err(e.into()),
                        };
                        quiet = Instant::now();
                        let received = monotonic_now_ns();
                        let seq = r.header().request_id;
                        if let Some(p) = prev {
                            seen.missed += seq.saturating_sub(p).saturating_sub(1);
                        }
                        prev = Some(seq);
                        if let Some(s) = r.stream_stamp() {
                            seen.latencies.push((
                                received.saturating_sub(s.published_ns),
                                received.saturating_sub(s.capture_ns),
                            ));
                        }
                    }
                })
            })
            .collect();
        ready.wait();
        let started = Instant::now();
        let mut next_due = started;
        let mut seq = 0;
        for _ in 0..args.frames {
            let wait = next_due.saturating_duration_since(Instant::now());
            if !wait.is_zero() {
                std::thread::sleep(wait);
            }
            let mut frame = camera.loan_frame(w32, h32, PixelFormat::Rgb8)?;
            let (a, b) = frame.images_mut();
            a.copy_from_slice(&pattern);
            b.copy_from_slice(&pattern);
            seq = frame.publish(&SubmitOptions::default())?;
            next_due += period;
        }
        last.store(seq, Ordering::Release);
        let mut to_receive = Vec::new();
        let mut total = Vec::new();
        let mut missed = 0;
        for t in threads {
            let seen = t
                .join()
                .map_err(|_| anyhow::anyhow!("a subscriber thread panicked"))??;
            missed += seen.missed;
            for (a, b) in seen.latencies {
                to_receive.push(a);
                total.push(b);
            }
        }
        to_receive.sort_unstable();
        total.sort_unstable();
        rows.push((k, to_receive, total, missed));
    }
    // The daemon's CPU while nothing is published.
    let report = s2m2_client::read_status(&options, Duration::from_secs(10))?;
    let pid = report.daemon_pid;
    let before = cpu_ticks(pid)?;
    std::thread::sleep(Duration::from_secs_f64(args.idle_seconds));
    let idle_ticks = cpu_ticks(pid)?.saturating_sub(before);
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) }.max(1) as f64;
    let idle_cpu_percent = if args.idle_seconds > 0.0 {
        100.0 * idle_ticks as f64 / hz / args.idle_seconds
    } else {
        0.0
    };
    if args.json {
        let runs: Vec<serde_json::Value> = rows
            .iter()
            .map(|(k, a, b, missed)| {
                serde_json::json!({
                    "subscribers": k, "results": a.len(), "missed": missed,
                    "published_to_received_ms": {"p50": percentile(a, 0.5), "p99": percentile(a, 0.99), "max": percentile(a, 1.0)},
                    "capture_to_received_ms": {"p50": percentile(b, 0.5), "p99": percentile(b, 0.99), "max": percentile(b, 1.0)},
                })
            })
            .collect();
        let v = serde_json::json!({
            "stream": args.name, "size": format!("{w}x{h}"), "frames": args.frames, "fps": args.fps,
            "runs": runs, "idle_seconds": args.idle_seconds, "idle_cpu_ticks": idle_ticks,
            "idle_cpu_percent": idle_cpu_percent,
        });
        emit(&format!("{v}\n"))?;
    } else {
        let mut out = String::new();
        outln!(
            out,
            "stream {:?}, {w}x{h}, {} frames at {} fps per subscriber count",
            args.name,
            args.frames,
            args.fps
        );
        outln!(
            out,
            "subscribers  results  missed  published→received p50 / p99 / max ms  capture→received p50 / p99 / max ms"
        );
        for (k, a, b, missed) in &rows {
            outln!(
                out,
                "{k:>11}  {:>7}  {missed:>6}  {:>8.3} / {:>7.3} / {:>7.3}            {:>8.2} / {:>7.2} / {:>7.2}",
                a.len(),
                percentile(a, 0.5),
                percentile(a, 0.99),
                percentile(a, 1.0),
                percentile(b, 0.5),
                percentile(b, 0.99),
                percentile(b, 1.0)
            );
        }
        outln!(
            out,
            "daemon idle: {idle_ticks} clock tick(s) of CPU over {:.1} s ({idle_cpu_percent:.2} %)",
            args.idle_seconds
        );
        emit(&out)?;
    }
    Ok(Outcome::Success)
}
