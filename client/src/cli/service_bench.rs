//! `s2m2 bench`: drive the daemon from K client processes and profile the
//! latency per stage, from the timings every response carries.
//!
//! The parent spawns K copies of itself with `--worker`; each sends N frames
//! one after another and prints its measurements as one JSON line. The parent
//! prints p50/p90/p99/max per stage, the daemon-side total, the round trip the
//! client saw, and the transport overhead (round trip minus daemon-side time),
//! per client and overall. `--compare-socket` also times a Unix-socket copy of
//! the same bytes in this process, for scale.

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_client::SubmitOptions;
use s2m2_schemas::{Outputs, PixelFormat, STAGE_COUNT, Stage, response_layout};
use serde::{Deserialize, Serialize};

use super::bench::{parse_size, synthetic_pair};
use super::{DaemonArgs, Outcome, emit, parse_timeout};

#[derive(Debug, Args)]
pub struct ServiceBenchArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Client processes sending at the same time.
    #[arg(long, value_name = "K", default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=64))]
    clients: u32,
    /// Frames each client sends (after the warm-up).
    #[arg(long, value_name = "N", default_value_t = 20, value_parser = clap::value_parser!(u32).range(1..))]
    frames: u32,
    /// Frames each client sends first, not measured.
    #[arg(long, value_name = "W", default_value_t = 2)]
    warmup: u32,
    /// Frame size, WIDTHxHEIGHT.
    #[arg(long, value_name = "WxH", value_parser = parse_size)]
    size: (usize, usize),
    /// Refinement iterations (default: the daemon's).
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(0..=3))]
    iters: Option<u8>,
    /// Seconds to wait for each response.
    #[arg(long, value_name = "S", default_value_t = 600.0)]
    timeout: f64,
    /// Also time a Unix-socket round trip of the same bytes (request pair out,
    /// three float32 planes back) in this process.
    #[arg(long)]
    compare_socket: bool,
    /// Results as one JSON object on stdout.
    #[arg(long)]
    json: bool,
    /// Internal: run as one of the client processes.
    #[arg(long, hide = true)]
    worker: bool,
}

/// One measured frame.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Sample {
    round_trip_ns: u64,
    fill_ns: u64,
    queue_ns: u64,
    upload_ns: u64,
    stages_ns: [u64; STAGE_COUNT],
    download_ns: u64,
    daemon_total_ns: u64,
}

/// What one worker reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct WorkerReport {
    client: String,
    samples: Vec<Sample>,
    /// Requests answered with something other than ok (status name → count).
    failures: Vec<(String, u64)>,
    wall_ns: u64,
}

pub fn run(args: ServiceBenchArgs) -> anyhow::Result<Outcome> {
    if args.worker {
        return worker(&args);
    }
    let exe = std::env::current_exe().context("cannot find the s2m2 executable")?;
    let (w, h) = args.size;
    let started = Instant::now();
    let children: Vec<_> = (0..args.clients)
        .map(|_| {
            let mut c = Command::new(&exe);
            c.args(["bench", "--worker", "--size", &format!("{w}x{h}")])
                .args([
                    "--frames",
                    &args.frames.to_string(),
                    "--warmup",
                    &args.warmup.to_string(),
                ])
                .args(["--timeout", &args.timeout.to_string()])
                .args([
                    "--service",
                    &args.daemon.service,
                    "--ipc-prefix",
                    &args.daemon.ipc_prefix,
                ]);
            if let Some(n) = args.iters {
                c.args(["--iters", &n.to_string()]);
            }
            c.stdout(Stdio::piped())
                .stderr(Stdio::inherit())
                .spawn()
                .context("cannot start a client process")
        })
        .collect::<anyhow::Result<_>>()?;
    let mut reports = Vec::new();
    for child in children {
        let out = child
            .wait_with_output()
            .context("a client process failed")?;
        if !out.status.success() {
            bail!("a client process failed ({})", out.status);
        }
        let report: WorkerReport =
            serde_json::from_slice(&out.stdout).context("unreadable client report")?;
        reports.push(report);
    }
    let wall = started.elapsed();
    let socket = if args.compare_socket {
        Some(socket_round_trips(w, h, args.frames.max(10))?)
    } else {
        None
    };
    if args.json {
        emit(&format!(
            "{}\n",
            json_summary(&args, &reports, wall, socket.as_deref())
        ))?;
    } else {
        emit(&text_summary(&args, &reports, wall, socket.as_deref()))?;
    }
    Ok(Outcome::Success)
}

fn worker(args: &ServiceBenchArgs) -> anyhow::Result<Outcome> {
    let (w, h) = args.size;
    let (left, right) = synthetic_pair(w, h)?;
    let client = args.daemon.connect()?;
    let timeout = parse_timeout(args.timeout)?;
    let options = SubmitOptions {
        iterations: args.iters,
        ..SubmitOptions::default()
    };
    let (wu, hu) = (u32::try_from(w)?, u32::try_from(h)?);
    let mut samples = Vec::new();
    let mut failures: Vec<(String, u64)> = Vec::new();
    let started = Instant::now();
    for i in 0..args.warmup + args.frames {
        let fill = Instant::now();
        let mut frame = client.loan_frame(wu, hu, PixelFormat::Rgb8)?;
        let (l, r) = frame.images_mut();
        l.copy_from_slice(&left.data);
        r.copy_from_slice(&right.data);
        let fill_ns = fill.elapsed().as_nanos() as u64;
        let pending = frame.submit(&options)?;
        match pending.wait(timeout) {
            Ok(result) => {
                if i < args.warmup {
                    continue;
                }
                let t = result.timings();
                samples.push(Sample {
                    round_trip_ns: result.round_trip().as_nanos() as u64,
                    fill_ns,
                    queue_ns: t.queue_wait_ns,
                    upload_ns: t.upload_ns,
                    stages_ns: t.stages_ns,
                    download_ns: t.download_ns,
                    daemon_total_ns: t.total_ns,
                });
            }
            Err(s2m2_client::WaitError::Rejected { status, .. }) => {
                match failures.iter_mut().find(|(n, _)| n == status.name()) {
                    Some((_, c)) => *c += 1,
                    None => failures.push((status.name().to_owned(), 1)),
                }
            }
            Err(e) => return Err(e).context("waiting for a response"),
        }
    }
    let report = WorkerReport {
        client: client.name().to_owned(),
        samples,
        failures,
        wall_ns: started.elapsed().as_nanos() as u64,
    };
    emit(&serde_json::to_string(&report)?)?;
    Ok(Outcome::Success)
}

/// p50, p90, p99 and max of `values` (nearest rank), in ns.
fn percentiles(values: &mut [u64]) -> [u64; 4] {
    if values.is_empty() {
        return [0; 4];
    }
    values.sort_unstable();
    let rank =
        |p: f64| values[((p * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    [rank(0.50), rank(0.90), rank(0.99), values[values.len() - 1]]
}

/// One row of the table: its name and how to read it off a sample.
type Metric = (&'static str, Box<dyn Fn(&Sample) -> u64>);

/// The rows of the table.
fn metrics() -> Vec<Metric> {
    let mut rows: Vec<Metric> = vec![
        ("fill (client)", Box::new(|s: &Sample| s.fill_ns)),
        ("queue", Box::new(|s: &Sample| s.queue_ns)),
        ("padding", Box::new(|s: &Sample| s.upload_ns)),
    ];
    for stage in Stage::ALL.into_iter().filter(|s| *s != Stage::Spare) {
        rows.push((
            stage.name(),
            Box::new(move |s: &Sample| s.stages_ns[stage.index()]),
        ));
    }
    rows.push(("output", Box::new(|s: &Sample| s.download_ns)));
    rows.push(("daemon total", Box::new(|s: &Sample| s.daemon_total_ns)));
    // Daemon-side time that is neither queueing nor engine work: receive,
    // validate, loan, hand-off to the worker and back, send.
    rows.push((
        "daemon handoff",
        Box::new(|s: &Sample| {
            let engine: u64 = s.upload_ns + s.stages_ns.iter().sum::<u64>() + s.download_ns;
            s.daemon_total_ns.saturating_sub(s.queue_ns + engine)
        }),
    ));
    rows.push(("round trip", Box::new(|s: &Sample| s.round_trip_ns)));
    rows.push((
        "transport overhead",
        Box::new(|s: &Sample| s.round_trip_ns.saturating_sub(s.daemon_total_ns)),
    ));
    rows
}

fn table(out: &mut String, title: &str, samples: &[&Sample]) {
    use std::fmt::Write as _;
    let _ = writeln!(out, "{title} ({} frames)", samples.len());
    let _ = writeln!(
        out,
        "  {:<20} {:>10} {:>10} {:>10} {:>10}",
        "ms", "p50", "p90", "p99", "max"
    );
    for (name, get) in metrics() {
        let mut v: Vec<u64> = samples.iter().map(|s| get(s)).collect();
        let p = percentiles(&mut v);
        let ms = |ns: u64| ns as f64 / 1e6;
        let _ = writeln!(
            out,
            "  {name:<20} {:>10.3} {:>10.3} {:>10.3} {:>10.3}",
            ms(p[0]),
            ms(p[1]),
            ms(p[2]),
            ms(p[3])
        );
    }
}

fn text_summary(
    args: &ServiceBenchArgs,
    reports: &[WorkerReport],
    wall: Duration,
    socket: Option<&[u64]>,
) -> String {
    use std::fmt::Write as _;
    let (w, h) = args.size;
    let mut out = String::new();
    let all: Vec<&Sample> = reports.iter().flat_map(|r| &r.samples).collect();
    let _ = writeln!(
        out,
        "{} client(s) x {} frame(s) of {w}x{h}: {} answered in {:.2} s, {:.2} frames/s",
        args.clients,
        args.frames,
        all.len(),
        wall.as_secs_f64(),
        all.len() as f64 / wall.as_secs_f64()
    );
    for r in reports {
        if !r.failures.is_empty() {
            let _ = writeln!(
                out,
                "client {}: not answered ok: {:?}",
                r.client, r.failures
            );
        }
    }
    if reports.len() > 1 {
        for r in reports {
            table(
                &mut out,
                &format!("client {}", r.client),
                &r.samples.iter().collect::<Vec<_>>(),
            );
        }
    }
    table(&mut out, "overall", &all);
    if let Some(rtt) = socket {
        let mut v = rtt.to_vec();
        let p = percentiles(&mut v);
        let mut overhead: Vec<u64> = all
            .iter()
            .map(|s| s.round_trip_ns.saturating_sub(s.daemon_total_ns))
            .collect();
        let o = percentiles(&mut overhead);
        let _ = writeln!(
            out,
            "unix socket copy of the same bytes ({} round trips): p50 {:.3} ms, p99 {:.3} ms; \
             shared-memory transport overhead is {:.0}x (p50) / {:.0}x (p99) smaller",
            rtt.len(),
            p[0] as f64 / 1e6,
            p[2] as f64 / 1e6,
            p[0] as f64 / o[0].max(1) as f64,
            p[2] as f64 / o[2].max(1) as f64,
        );
    }
    out
}

fn json_summary(
    args: &ServiceBenchArgs,
    reports: &[WorkerReport],
    wall: Duration,
    socket: Option<&[u64]>,
) -> serde_json::Value {
    let stats = |samples: &[&Sample]| -> serde_json::Value {
        let mut m = serde_json::Map::new();
        for (name, get) in metrics() {
            let mut v: Vec<u64> = samples.iter().map(|s| get(s)).collect();
            let [p50, p90, p99, max] = percentiles(&mut v);
            m.insert(
                name.replace(' ', "_").replace(['(', ')'], ""),
                serde_json::json!({"p50_ns": p50, "p90_ns": p90, "p99_ns": p99, "max_ns": max}),
            );
        }
        serde_json::Value::Object(m)
    };
    let all: Vec<&Sample> = reports.iter().flat_map(|r| &r.samples).collect();
    let clients: Vec<_> = reports
        .iter()
        .map(|r| {
            serde_json::json!({
                "client": r.client,
                "frames": r.samples.len(),
                "failures": r.failures,
                "stats": stats(&r.samples.iter().collect::<Vec<_>>()),
            })
        })
        .collect();
    let socket = socket.map(|rtt| {
        let mut v = rtt.to_vec();
        let [p50, p90, p99, max] = percentiles(&mut v);
        serde_json::json!({"round_trips": rtt.len(), "p50_ns": p50, "p90_ns": p90, "p99_ns": p99, "max_ns": max})
    });
    serde_json::json!({
        "size": [args.size.0, args.size.1],
        "clients": args.clients,
        "frames_per_client": args.frames,
        "answered": all.len(),
        "wall_s": wall.as_secs_f64(),
        "frames_per_s": all.len() as f64 / wall.as_secs_f64(),
        "overall": stats(&all),
        "per_client": clients,
        "unix_socket": socket,
    })
}

/// Round trips of a Unix-socket copy: the client writes the request bytes,
/// the server thread reads them all and writes the response bytes back.
fn socket_round_trips(w: usize, h: usize, n: u32) -> anyhow::Result<Vec<u64>> {
    let request = 2 * w * h * 3;
    let response = response_layout(u32::try_from(w)?, u32::try_from(h)?, Outputs::ALL)?.total_len;
    let (mut client, mut server) = UnixStream::pair().context("cannot create a socket pair")?;
    let echo = std::thread::spawn(move || -> std::io::Result<()> {
        let mut inbuf = vec![0u8; request];
        let outbuf = vec![1u8; response];
        for _ in 0..n {
            server.read_exact(&mut inbuf)?;
            server.write_all(&outbuf)?;
        }
        Ok(())
    });
    let outbuf = vec![2u8; request];
    let mut inbuf = vec![0u8; response];
    let mut rtt = Vec::with_capacity(n as usize);
    for _ in 0..n {
        let t = Instant::now();
        client.write_all(&outbuf)?;
        client.read_exact(&mut inbuf)?;
        rtt.push(t.elapsed().as_nanos() as u64);
    }
    echo.join()
        .map_err(|_| anyhow::anyhow!("the socket thread panicked"))??;
    Ok(rtt)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<u64> = (1..=100).rev().collect();
        assert_eq!(percentiles(&mut v), [50, 90, 99, 100]);
        let mut one = vec![7];
        assert_eq!(percentiles(&mut one), [7, 7, 7, 7]);
        assert_eq!(percentiles(&mut []), [0; 4]);
    }
}
