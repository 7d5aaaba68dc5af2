//! `s2m2 bench`: drive the daemon from K client processes and profile the
//! latency per stage, from the timings every response carries.
//!
//! The parent spawns K copies of itself with `--worker`; each sends N frames
//! one after another and prints its measurements as one JSON line. The parent
//! prints p50/p90/p99/max per stage, the daemon-side total, the round trip the
//! client saw, and the transport overhead (round trip minus daemon-side time),
//! per client and overall. `--compare-socket` also times a Unix-socket copy of
//! the same bytes in this process, for scale.
//!
//! `--preview` adds the time to the preview beside the time to the final
//! answer. `--mix 2448x2048:1,640x480:3` runs several frame sizes at once:
//! the clients of the largest size send `--frames` frames each, the others
//! loop their size until those are done (the parent closes their stdin), and
//! the summary gives each size's latency and the large frames' throughput.
//!
//! `--report DIR` also writes HDR histograms, a `summary.json` and PNG plots
//! of the run (see `report` and `plots`).

mod plots;
mod report;

use std::io::{Read, Write};
use std::os::unix::net::UnixStream;
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_client::{Answer, SubmitOptions, WaitError};
use s2m2_schemas::{Outputs, PixelFormat, STAGE_COUNT, Stage, monotonic_now_ns, response_layout};
use serde::{Deserialize, Serialize};

use super::bench::{parse_size, synthetic_pair};
use super::plan::{parse_budget, parse_preview_scale};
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
    #[arg(long, value_name = "WxH", value_parser = parse_size,
          required_unless_present = "mix", conflicts_with = "mix")]
    size: Option<(usize, usize)>,
    /// Mixed workload: SIZE:CLIENTS pairs, e.g. 2448x2048:1,640x480:3. The
    /// largest size's clients send --frames frames each; the others loop
    /// their size until those are done.
    #[arg(long, value_name = "WxH:K,...", value_parser = parse_mix, conflicts_with = "clients")]
    mix: Option<Mix>,
    /// Ask for a preview at this downscale (2 or 4) and time it too.
    #[arg(long, value_name = "SCALE", value_parser = parse_preview_scale)]
    preview: Option<usize>,
    /// Working-memory budget per request (e.g. 768MiB; default: the daemon's).
    #[arg(long, value_name = "SIZE", value_parser = parse_budget)]
    memory_budget: Option<u64>,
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
    /// Also write latency histograms (.hgrm), summary.json and PNG plots
    /// into DIR (created with its parents).
    #[arg(long, value_name = "DIR")]
    report: Option<PathBuf>,
    /// Internal: run as one of the client processes.
    #[arg(long, hide = true)]
    worker: bool,
    /// Internal (worker): send frames until stdin is closed, not --frames.
    #[arg(long, hide = true)]
    until_eof: bool,
}

/// One size of a mixed workload and its client count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Group {
    width: usize,
    height: usize,
    clients: u32,
}

/// The groups of `--mix`.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Mix(Vec<Group>);

/// Parses `--mix`: comma-separated `WxH:K`, K from 1 to 64, 64 clients in all.
fn parse_mix(s: &str) -> Result<Mix, String> {
    let mut groups = Vec::new();
    for part in s.split(',').map(str::trim) {
        let (size, k) = part
            .rsplit_once(':')
            .ok_or_else(|| format!("{part:?} is not SIZE:CLIENTS (e.g. 640x480:3)"))?;
        let (width, height) = parse_size(size)?;
        let clients: u32 = k
            .trim()
            .parse()
            .ok()
            .filter(|k| (1..=64).contains(k))
            .ok_or_else(|| format!("{k:?} in {part:?}: the client count is 1 to 64"))?;
        groups.push(Group {
            width,
            height,
            clients,
        });
    }
    if groups.iter().map(|g| g.clients).sum::<u32>() > 64 {
        return Err("more than 64 clients in all".into());
    }
    Ok(Mix(groups))
}

impl ServiceBenchArgs {
    /// The groups to run: `--mix`, or `--clients` of `--size`.
    fn groups(&self) -> anyhow::Result<Vec<Group>> {
        match (&self.mix, self.size) {
            (Some(Mix(groups)), _) => Ok(groups.clone()),
            (None, Some((width, height))) => Ok(vec![Group {
                width,
                height,
                clients: self.clients,
            }]),
            (None, None) => bail!("--size or --mix is needed"),
        }
    }
}

/// The index of the largest group (by pixels; the first of equals).
fn largest(groups: &[Group]) -> usize {
    let mut best = 0;
    for (i, g) in groups.iter().enumerate() {
        let b = &groups[best];
        if g.width * g.height > b.width * b.height {
            best = i;
        }
    }
    best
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
    /// From submitting to receiving the preview, when one came.
    #[serde(default)]
    preview_ns: Option<u64>,
    /// CLOCK_MONOTONIC at submit: comparable across the worker processes.
    #[serde(default)]
    submitted_ns: u64,
}

/// What one worker reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct WorkerReport {
    client: String,
    /// The frame size it sent.
    #[serde(default)]
    width: usize,
    #[serde(default)]
    height: usize,
    samples: Vec<Sample>,
    /// (submitted, answered) on CLOCK_MONOTONIC of the warm-up frames: not
    /// measured, but they occupy the daemon (the report's mix plot shades
    /// them too).
    #[serde(default)]
    warmup_ns: Vec<(u64, u64)>,
    /// Requests answered with something other than ok (status name → count).
    failures: Vec<(String, u64)>,
    wall_ns: u64,
}

pub fn run(args: ServiceBenchArgs) -> anyhow::Result<Outcome> {
    if args.worker {
        return worker(&args);
    }
    let exe = std::env::current_exe().context("cannot find the s2m2 executable")?;
    let groups = args.groups()?;
    let large = largest(&groups);
    let (lw, lh) = (groups[large].width, groups[large].height);
    // Only sizes other than the largest loop until the large ones are done.
    let loops = |g: &Group| args.mix.is_some() && (g.width, g.height) != (lw, lh);
    let spawn = |g: &Group| -> anyhow::Result<Child> {
        let mut c = Command::new(&exe);
        c.args([
            "bench",
            "--worker",
            "--size",
            &format!("{}x{}", g.width, g.height),
        ])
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
        if let Some(p) = args.preview {
            c.args(["--preview", &p.to_string()]);
        }
        if let Some(b) = args.memory_budget {
            c.args(["--memory-budget", &b.to_string()]);
        }
        if loops(g) {
            c.arg("--until-eof").stdin(Stdio::piped());
        } else {
            c.stdin(Stdio::null());
        }
        c.stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .context("cannot start a client process")
    };
    let started = Instant::now();
    let mut timed = Vec::new();
    let mut looping = Vec::new();
    for g in &groups {
        for _ in 0..g.clients {
            let mut child = spawn(g)?;
            if loops(g) {
                let stdin = child.stdin.take();
                looping.push((child, stdin));
            } else {
                timed.push(child);
            }
        }
    }
    let mut reports = Vec::new();
    let collect = |child: Child, reports: &mut Vec<WorkerReport>| -> anyhow::Result<()> {
        let out = child
            .wait_with_output()
            .context("a client process failed")?;
        if !out.status.success() {
            bail!("a client process failed ({})", out.status);
        }
        reports.push(serde_json::from_slice(&out.stdout).context("unreadable client report")?);
        Ok(())
    };
    for child in timed {
        collect(child, &mut reports)?;
    }
    let wall = started.elapsed();
    // The large frames are done: stop the looping clients.
    let (children, stdins): (Vec<Child>, Vec<Option<ChildStdin>>) = looping.into_iter().unzip();
    drop(stdins);
    for child in children {
        collect(child, &mut reports)?;
    }
    let socket = if args.compare_socket {
        Some(socket_round_trips(lw, lh, args.frames.max(10))?)
    } else {
        None
    };
    if args.json {
        let mut summary = json_summary(&args, &groups[large], &reports, wall, socket.as_deref());
        if let Some(obj) = summary.as_object_mut() {
            if args.preview.is_some() {
                let all: Vec<&Sample> = reports.iter().flat_map(|r| &r.samples).collect();
                obj.insert("preview".into(), preview_json(&all));
            }
            if args.mix.is_some() {
                obj.insert("mix".into(), mix_json(&groups, large, &reports, wall));
            }
        }
        emit(&format!("{summary}\n"))?;
    } else if args.mix.is_some() {
        emit(&mix_summary(&args, &groups, large, &reports, wall))?;
    } else {
        emit(&text_summary(
            &args,
            &groups[large],
            &reports,
            wall,
            socket.as_deref(),
        ))?;
    }
    if let Some(dir) = &args.report {
        write_report(&args, dir, &reports, (lw, lh))?;
    }
    Ok(Outcome::Success)
}

/// Writes `--report DIR` and lists its files after the summary (on stderr
/// with `--json`, so that stdout stays one JSON document).
fn write_report(
    args: &ServiceBenchArgs,
    dir: &std::path::Path,
    reports: &[WorkerReport],
    large: (usize, usize),
) -> anyhow::Result<()> {
    let written = report::write(dir, reports, args.mix.is_some().then_some(large))?;
    let listing = written.listing();
    if args.json {
        eprint!("{listing}");
        Ok(())
    } else {
        emit(&listing)
    }
}

fn worker(args: &ServiceBenchArgs) -> anyhow::Result<Outcome> {
    let Some((w, h)) = args.size else {
        bail!("a worker needs --size");
    };
    let (left, right) = synthetic_pair(w, h)?;
    let client = args.daemon.connect()?;
    let timeout = parse_timeout(args.timeout)?;
    let options = SubmitOptions {
        iterations: args.iters,
        preview: args.preview.map(|p| p as u8),
        memory_budget: args.memory_budget,
        ..SubmitOptions::default()
    };
    // With --until-eof: frames until the parent closes stdin.
    let stop = Arc::new(AtomicBool::new(false));
    if args.until_eof {
        let stop = Arc::clone(&stop);
        std::thread::spawn(move || {
            let _ = std::io::copy(&mut std::io::stdin().lock(), &mut std::io::sink());
            stop.store(true, Ordering::Relaxed);
        });
    }
    let (wu, hu) = (u32::try_from(w)?, u32::try_from(h)?);
    let mut samples = Vec::new();
    let mut warmup_ns = Vec::new();
    let mut failures: Vec<(String, u64)> = Vec::new();
    let started = Instant::now();
    let mut i = 0;
    loop {
        let more = if args.until_eof {
            !stop.load(Ordering::Relaxed)
        } else {
            i < args.warmup + args.frames
        };
        if !more {
            break;
        }
        let warmup = i < args.warmup;
        i += 1;
        let fill = Instant::now();
        let mut frame = client.loan_frame(wu, hu, PixelFormat::Rgb8)?;
        let (l, r) = frame.images_mut();
        l.copy_from_slice(&left.data);
        r.copy_from_slice(&right.data);
        let fill_ns = fill.elapsed().as_nanos() as u64;
        let submitted_ns = monotonic_now_ns();
        let pending = frame.submit(&options)?;
        let deadline = Instant::now() + timeout;
        let mut preview_ns = None;
        let outcome = loop {
            match pending.next(deadline.saturating_duration_since(Instant::now())) {
                Ok(Answer::Preview(p)) => preview_ns = Some(p.round_trip().as_nanos() as u64),
                Ok(Answer::Final(r)) => break Ok(r),
                Err(e) => break Err(e),
            }
        };
        match outcome {
            Ok(result) => {
                let round_trip_ns = result.round_trip().as_nanos() as u64;
                if warmup {
                    warmup_ns.push((submitted_ns, submitted_ns.saturating_add(round_trip_ns)));
                    continue;
                }
                let t = result.timings();
                samples.push(Sample {
                    round_trip_ns,
                    fill_ns,
                    queue_ns: t.queue_wait_ns,
                    upload_ns: t.upload_ns,
                    stages_ns: t.stages_ns,
                    download_ns: t.download_ns,
                    daemon_total_ns: t.total_ns,
                    preview_ns,
                    submitted_ns,
                });
            }
            Err(WaitError::Rejected { status, .. }) => {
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
        width: w,
        height: h,
        samples,
        warmup_ns,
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
    let rank = |p: f64| super::nearest_rank(values, p);
    [rank(0.50), rank(0.90), rank(0.99), rank(1.0)]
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
    group: &Group,
    reports: &[WorkerReport],
    wall: Duration,
    socket: Option<&[u64]>,
) -> String {
    use std::fmt::Write as _;
    let (w, h) = (group.width, group.height);
    let mut out = String::new();
    let all: Vec<&Sample> = reports.iter().flat_map(|r| &r.samples).collect();
    let _ = writeln!(
        out,
        "{} client(s) x {} frame(s) of {w}x{h}: {} answered in {:.2} s, {:.2} frames/s",
        group.clients,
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
    if args.preview.is_some() {
        preview_lines(&mut out, &all);
    }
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
    group: &Group,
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
        "size": [group.width, group.height],
        "clients": group.clients,
        "frames_per_client": args.frames,
        "answered": all.len(),
        "wall_s": wall.as_secs_f64(),
        "frames_per_s": all.len() as f64 / wall.as_secs_f64(),
        "overall": stats(&all),
        "per_client": clients,
        "unix_socket": socket,
    })
}

/// The percentiles of `values` (ns) as JSON.
fn percentiles_json(values: &mut [u64]) -> serde_json::Value {
    let [p50, p90, p99, max] = percentiles(values);
    serde_json::json!({"p50_ns": p50, "p90_ns": p90, "p99_ns": p99, "max_ns": max})
}

/// Time to the preview (frames that had one) and to the final answer.
fn preview_times(samples: &[&Sample]) -> (Vec<u64>, Vec<u64>) {
    let previews = samples.iter().filter_map(|s| s.preview_ns).collect();
    let finals = samples.iter().map(|s| s.round_trip_ns).collect();
    (previews, finals)
}

fn preview_lines(out: &mut String, samples: &[&Sample]) {
    use std::fmt::Write as _;
    let (mut previews, mut finals) = preview_times(samples);
    let ms = |ns: u64| ns as f64 / 1e6;
    for (name, v) in [("to preview", &mut previews), ("to final", &mut finals)] {
        let n = v.len();
        let p = percentiles(v);
        let _ = writeln!(
            out,
            "  {name:<20} {:>10.3} {:>10.3} {:>10.3} {:>10.3}   ({n} frames)",
            ms(p[0]),
            ms(p[1]),
            ms(p[2]),
            ms(p[3])
        );
    }
    if previews.len() < samples.len() {
        let _ = writeln!(
            out,
            "  {} of {} answers came without a preview",
            samples.len() - previews.len(),
            samples.len()
        );
    }
}

fn preview_json(samples: &[&Sample]) -> serde_json::Value {
    let (mut previews, mut finals) = preview_times(samples);
    serde_json::json!({
        "frames_with_preview": previews.len(),
        "frames": finals.len(),
        "to_preview": percentiles_json(&mut previews),
        "to_final": percentiles_json(&mut finals),
    })
}

/// The reports of one group (its clients sent that size).
fn group_samples<'a>(
    g: &Group,
    reports: &'a [WorkerReport],
) -> (Vec<&'a WorkerReport>, Vec<&'a Sample>) {
    let of: Vec<&WorkerReport> = reports
        .iter()
        .filter(|r| (r.width, r.height) == (g.width, g.height))
        .collect();
    let samples = of.iter().flat_map(|r| &r.samples).collect();
    (of, samples)
}

/// Frames per second of a group: its answers over its longest client's run.
fn group_rate(of: &[&WorkerReport], answered: usize) -> f64 {
    let wall = of.iter().map(|r| r.wall_ns).max().unwrap_or(0) as f64 / 1e9;
    if wall > 0.0 {
        answered as f64 / wall
    } else {
        0.0
    }
}

/// Groups of the same size are reported together.
fn distinct(groups: &[Group]) -> Vec<Group> {
    let mut out: Vec<Group> = Vec::new();
    for g in groups {
        match out
            .iter_mut()
            .find(|o| (o.width, o.height) == (g.width, g.height))
        {
            Some(o) => o.clients += g.clients,
            None => out.push(*g),
        }
    }
    out
}

fn mix_summary(
    args: &ServiceBenchArgs,
    groups: &[Group],
    large: usize,
    reports: &[WorkerReport],
    wall: Duration,
) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let l = &groups[large];
    let described: Vec<String> = distinct(groups)
        .iter()
        .map(|g| format!("{}x{} x{}", g.width, g.height, g.clients))
        .collect();
    let _ = writeln!(
        out,
        "mixed workload: {}; the {}x{} clients sent {} frame(s) each in {:.2} s, the others looped",
        described.join(", "),
        l.width,
        l.height,
        args.frames,
        wall.as_secs_f64()
    );
    let _ = writeln!(
        out,
        "  {:<12} {:>7} {:>9} {:>10} {:>10} {:>10}",
        "size", "clients", "answered", "p50 ms", "p99 ms", "frames/s"
    );
    let ms = |ns: u64| ns as f64 / 1e6;
    for g in distinct(groups) {
        let (of, samples) = group_samples(&g, reports);
        let mut rtt: Vec<u64> = samples.iter().map(|s| s.round_trip_ns).collect();
        let p = percentiles(&mut rtt);
        let _ = writeln!(
            out,
            "  {:<12} {:>7} {:>9} {:>10.1} {:>10.1} {:>10.3}",
            format!("{}x{}", g.width, g.height),
            g.clients,
            samples.len(),
            ms(p[0]),
            ms(p[2]),
            group_rate(&of, samples.len())
        );
    }
    let (_, large_samples) = group_samples(l, reports);
    let _ = writeln!(
        out,
        "large frames ({}x{}): {:.3} frames/s ({} in {:.2} s)",
        l.width,
        l.height,
        large_samples.len() as f64 / wall.as_secs_f64(),
        large_samples.len(),
        wall.as_secs_f64()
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
    for g in distinct(groups) {
        let (_, samples) = group_samples(&g, reports);
        table(&mut out, &format!("{}x{}", g.width, g.height), &samples);
        if args.preview.is_some() {
            preview_lines(&mut out, &samples);
        }
    }
    out
}

fn mix_json(
    groups: &[Group],
    large: usize,
    reports: &[WorkerReport],
    wall: Duration,
) -> serde_json::Value {
    let l = &groups[large];
    let sizes: Vec<_> = distinct(groups)
        .iter()
        .map(|g| {
            let (of, samples) = group_samples(g, reports);
            let mut rtt: Vec<u64> = samples.iter().map(|s| s.round_trip_ns).collect();
            serde_json::json!({
                "size": [g.width, g.height],
                "clients": g.clients,
                "answered": samples.len(),
                "frames_per_s": group_rate(&of, samples.len()),
                "round_trip": percentiles_json(&mut rtt),
                "preview": preview_json(&samples),
            })
        })
        .collect();
    let (_, large_samples) = group_samples(l, reports);
    serde_json::json!({
        "sizes": sizes,
        "large": {
            "size": [l.width, l.height],
            "answered": large_samples.len(),
            "wall_s": wall.as_secs_f64(),
            "frames_per_s": large_samples.len() as f64 / wall.as_secs_f64(),
        },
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
    fn mixes_parse() {
        let Mix(g) = parse_mix("2448x2048:1, 640x480:3").expect("a mix");
        assert_eq!(
            g,
            [
                Group {
                    width: 2448,
                    height: 2048,
                    clients: 1
                },
                Group {
                    width: 640,
                    height: 480,
                    clients: 3
                }
            ]
        );
        assert_eq!(largest(&g), 0);
        assert_eq!(largest(&parse_mix("64x48:2,128x96:1").expect("mix").0), 1);
        for bad in [
            "",
            "640x480",
            "640x480:0",
            "640x480:65",
            "640x480:x",
            "0x4:1",
            "640x480:40,64x48:30",
        ] {
            assert!(parse_mix(bad).is_err(), "{bad:?}");
        }
        let d = distinct(&parse_mix("64x48:2,128x96:1,64x48:3").expect("mix").0);
        assert_eq!(d.len(), 2);
        assert_eq!(d[0].clients, 5);
    }

    #[test]
    fn nearest_rank_percentiles() {
        let mut v: Vec<u64> = (1..=100).rev().collect();
        assert_eq!(percentiles(&mut v), [50, 90, 99, 100]);
        let mut one = vec![7];
        assert_eq!(percentiles(&mut one), [7, 7, 7, 7]);
        assert_eq!(percentiles(&mut []), [0; 4]);
    }
}
