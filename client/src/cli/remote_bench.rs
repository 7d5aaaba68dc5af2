//! `s2m2 bench-remote`: the round trip of a pair through the Zenoh bridge,
//! beyond compute, beside the same pair through local shared memory in the
//! same run (`--compare-local`). Run the daemon with `--transport-only` to
//! measure the transports alone.

use std::time::Duration;

use anyhow::Context;
use clap::Args;
use s2m2_client::{DepthResult, SubmitOptions};
use s2m2_schemas::PixelFormat;

use super::bench::parse_size;
use super::remote::{Connection, RemoteArgs};
use super::{DaemonArgs, Outcome, emit, nearest_rank};

#[derive(Debug, Args)]
pub struct RemoteBenchArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    #[command(flatten)]
    remote: RemoteArgs,
    /// Frame size.
    #[arg(long, value_name = "WxH", default_value = "640x480", value_parser = parse_size)]
    size: (usize, usize),
    /// Measured frames per transport.
    #[arg(long, value_name = "N", default_value_t = 50, value_parser = clap::value_parser!(u32).range(1..))]
    frames: u32,
    /// Frames sent first and not counted.
    #[arg(long, value_name = "N", default_value_t = 3)]
    warmup: u32,
    /// Also measure the local shared-memory client in the same run (the
    /// daemon must be on this host).
    #[arg(long)]
    compare_local: bool,
    /// One JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// Round trip and overhead beyond compute (round trip − the daemon's
/// total), ns, per measured frame.
fn measure(
    connection: &Connection,
    size: (u32, u32),
    frames: u32,
    warmup: u32,
) -> anyhow::Result<(Vec<u64>, Vec<u64>)> {
    let n = size.0 as usize * size.1 as usize * 3;
    let left: Vec<u8> = (0..n).map(|i| (i * 7 % 251) as u8).collect();
    let right: Vec<u8> = (0..n).map(|i| (i * 5 % 241) as u8).collect();
    let (mut round, mut over) = (Vec::new(), Vec::new());
    for k in 0..warmup + frames {
        let pending = connection
            .submit_copy(
                &left,
                &right,
                size,
                PixelFormat::Rgb8,
                &SubmitOptions::default(),
            )
            .context("cannot submit")?;
        let r: DepthResult = loop {
            match pending
                .next(Duration::from_secs(600))
                .context("no answer")?
            {
                s2m2_client::Answer::Final(r) => break r,
                s2m2_client::Answer::Preview(_) => {}
            }
        };
        if k >= warmup {
            let rt = u64::try_from(r.round_trip().as_nanos()).unwrap_or(u64::MAX);
            round.push(rt);
            over.push(rt.saturating_sub(r.timings().total_ns));
        }
    }
    round.sort_unstable();
    over.sort_unstable();
    Ok((round, over))
}

fn ms(ns: u64) -> f64 {
    ns as f64 / 1e6
}

pub fn run(args: RemoteBenchArgs) -> anyhow::Result<Outcome> {
    if args.remote.remote.is_none() {
        anyhow::bail!("bench-remote needs --remote ENDPOINT (the bridge)");
    }
    let size = (
        u32::try_from(args.size.0).context("width")?,
        u32::try_from(args.size.1).context("height")?,
    );
    let mut rows = Vec::new();
    let remote = Connection::open(&args.daemon, &args.remote)?;
    let label = format!("zenoh ({})", args.remote.planes.name());
    rows.push((label, measure(&remote, size, args.frames, args.warmup)?));
    drop(remote);
    if args.compare_local {
        let no_remote = RemoteArgs {
            remote: None,
            ..args.remote.clone()
        };
        let local = Connection::open(&args.daemon, &no_remote)?;
        rows.push((
            "shared memory".to_owned(),
            measure(&local, size, args.frames, args.warmup)?,
        ));
    }
    let stats = |v: &[u64]| [0.5, 0.99, 1.0].map(|p| ms(nearest_rank(v, p)));
    if args.json {
        let items: Vec<_> = rows
            .iter()
            .map(|(label, (round, over))| {
                let (r, o) = (stats(round), stats(over));
                serde_json::json!({
                    "transport": label, "frames": round.len(),
                    "round_trip_ms": {"p50": r[0], "p99": r[1], "max": r[2]},
                    "beyond_compute_ms": {"p50": o[0], "p99": o[1], "max": o[2]},
                })
            })
            .collect();
        let v = serde_json::json!({"width": size.0, "height": size.1, "results": items});
        emit(&format!("{v}\n"))?;
    } else {
        emit(&format!(
            "{}x{} pair, {} frames after {} warm-up (ms)\n{:<16} {:>10} {:>10} {:>10} {:>14} {:>14}\n",
            size.0,
            size.1,
            args.frames,
            args.warmup,
            "transport",
            "rt p50",
            "rt p99",
            "rt max",
            "beyond p50",
            "beyond p99"
        ))?;
        for (label, (round, over)) in &rows {
            let (r, o) = (stats(round), stats(over));
            emit(&format!(
                "{label:<16} {:>10.3} {:>10.3} {:>10.3} {:>14.3} {:>14.3}\n",
                r[0], r[1], r[2], o[0], o[1]
            ))?;
        }
    }
    Ok(Outcome::Success)
}
