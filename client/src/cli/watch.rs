//! `s2m2 watch NAME`: subscribe to a camera stream's depth results and
//! print, per result, the latency from capture to the daemon publishing it
//! and to this process receiving it, and the frames missed; optionally
//! write each result's maps.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::Args;
use s2m2_client::{DepthResult, WaitError};
use s2m2_core::image_io::{FloatMap, write_pfm};
use s2m2_schemas::monotonic_now_ns;

use super::remote::{AnySubscriber, RemoteArgs};
use super::{DaemonArgs, Outcome, emit, nearest_rank};

#[derive(Debug, Args)]
pub struct WatchArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    #[command(flatten)]
    remote: RemoteArgs,
    /// The stream (a `[[stream]]` of the daemon's config).
    #[arg(value_name = "NAME")]
    name: String,
    /// Stop after this many results.
    #[arg(long, value_name = "N")]
    frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long, value_name = "S")]
    seconds: Option<f64>,
    /// Write each result's planes as `DIR/{sequence}_{plane}.pfm`.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// One JSON object per result, and one for the summary, on stdout.
    #[arg(long)]
    json: bool,
    /// Read the stream's previews (of frames that ask for one) instead of
    /// its final results.
    #[arg(long)]
    previews: bool,
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

/// The nearest-rank `p` quantile of sorted values, ms.
fn rank(sorted: &[u64], p: f64) -> f64 {
    ms(nearest_rank(sorted, p))
}

fn write_planes(dir: &std::path::Path, seq: u64, r: &DepthResult) -> anyhow::Result<()> {
    for (name, plane) in [
        ("disparity", r.disparity()),
        ("confidence", r.confidence()),
        ("occlusion", r.occlusion()),
    ] {
        if let Some(values) = plane {
            let map = FloatMap::new(r.width(), r.height(), values.to_vec())?;
            let path = dir.join(format!("{seq:08}_{name}.pfm"));
            write_pfm(&path, &map).with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    Ok(())
}

pub fn run(args: WatchArgs) -> anyhow::Result<Outcome> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    if let Some(s) = args.seconds
        && !(s.is_finite() && s > 0.0)
    {
        anyhow::bail!("--seconds must be a positive number, not {s}");
    }
    if let Some(dir) = &args.out {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let sub = AnySubscriber::open(&args.daemon, &args.remote, &args.name, args.previews)
        .with_context(|| format!("cannot watch stream {:?}", args.name))?;
    if args.remote.remote.is_some() {
        eprintln!(
            "note: published→received and capture→received compare this host's monotonic clock \
             with the daemon host's; they mean something only when both are one host"
        );
    }
    if !args.json {
        emit(&format!("watching stream {:?}\n", args.name))?;
    } else {
        emit(&format!("{}\n", serde_json::json!({"watching": args.name})))?;
    }
    let started = Instant::now();
    let limit = args.seconds.map(Duration::from_secs_f64);
    let (mut results, mut missed, mut refused) = (0u64, 0u64, 0u64);
    let mut last_seq: Option<u64> = None;
    let mut stream_dropped = 0u64;
    let mut latencies = Vec::new();
    while args.frames.is_none_or(|n| results < n) {
        let left = match limit {
            Some(l) => match l.checked_sub(started.elapsed()) {
                Some(d) if !d.is_zero() => d,
                _ => break,
            },
            None => Duration::from_secs(3600),
        };
        let r = match sub.next(left) {
            Ok(r) => r,
            Err(WaitError::Timeout(_)) => continue,
            Err(WaitError::Rejected {
                request_id, status, ..
            }) => {
                refused += 1;
                emit(&format!("frame {request_id}: {status}\n"))?;
                continue;
            }
            Err(e) => return Err(e).context("receiving a result"),
        };
        let received = monotonic_now_ns();
        let seq = r.header().request_id;
        if let Some(last) = last_seq {
            missed += seq.saturating_sub(last).saturating_sub(1);
        }
        last_seq = Some(seq);
        results += 1;
        let stamp = r.stream_stamp();
        let (capture, published) = stamp.map_or((0, 0), |s| (s.capture_ns, s.published_ns));
        stream_dropped = stamp.map_or(stream_dropped, |s| s.dropped_total);
        let to_publish = published.saturating_sub(capture);
        let to_receive = received.saturating_sub(published);
        let total = received.saturating_sub(capture);
        latencies.push(total);
        if args.json {
            let v = serde_json::json!({
                "sequence": seq, "capture_to_published_ms": ms(to_publish),
                "published_to_received_ms": ms(to_receive), "capture_to_received_ms": ms(total),
                "engine": r.engine().map(|e| e.name()), "width": r.width(), "height": r.height(),
                "stream_dropped": stream_dropped,
            });
            emit(&format!("{v}\n"))?;
        } else {
            emit(&format!(
                "frame {seq}: capture→published {:.2} ms, published→received {:.3} ms, \
                 capture→received {:.2} ms ({}, {}x{}; the stream dropped {stream_dropped} so far)\n",
                ms(to_publish),
                ms(to_receive),
                ms(total),
                r.engine().map_or("?", |e| e.name()),
                r.width(),
                r.height()
            ))?;
        }
        if let Some(dir) = &args.out {
            write_planes(dir, seq, &r)?;
        }
    }
    latencies.sort_unstable();
    let (p50, p99) = (rank(&latencies, 0.5), rank(&latencies, 0.99));
    if args.json {
        let v = serde_json::json!({
            "results": results, "missed": missed, "refused": refused,
            "stream_dropped": stream_dropped,
            "capture_to_received_ms": {"p50": p50, "p99": p99},
        });
        emit(&format!("{v}\n"))?;
    } else {
        emit(&format!(
            "{results} result(s); {missed} frame(s) missed between them, {refused} refused; \
             the stream dropped {stream_dropped}; capture→received p50 {p50:.2} ms, p99 {p99:.2} ms\n"
        ))?;
    }
    Ok(Outcome::Success)
}
