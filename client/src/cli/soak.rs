//! `s2m2 soak`: many requests from several clients at once, each counted to
//! its one final answer, with the daemon's file descriptors, shared-memory
//! mappings, segment files and RSS read from `/proc` before and after.
//!
//! Each client is a thread with its own connection. Its requests mix frame
//! sizes and pixel formats; some carry a 1 ms deadline (half of them with the
//! classical fallback), some are cancelled by dropping the pending request
//! right after sending it. Every other request must get exactly one final
//! answer, for its own id and size, with the same planes as every other
//! answer to the same input from the same engine. The daemon's counters must
//! account for every request it received (a cancelled request it never took
//! is not among them), and its resources must be where they were before the
//! soak once its clients have gone.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Args;
use s2m2_client::{ClientOptions, ProcessResources as Resources, SubmitOptions, WaitError};
use s2m2_schemas::{Counters, PixelFormat, Status};
use serde::Serialize;

use super::{DaemonArgs, Outcome, emit, parse_timeout};

#[derive(Debug, Args)]
pub struct SoakArgs {
    #[command(flatten)]
    daemon: DaemonArgs,
    /// Client connections sending at the same time (a thread each).
    #[arg(long, value_name = "K", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=16))]
    clients: u32,
    /// Requests each client sends.
    #[arg(long, value_name = "N", default_value_t = 10_000, value_parser = clap::value_parser!(u32).range(1..))]
    frames: u32,
    /// Requests each client sends first, before the baseline is read (they
    /// warm the daemon's allocator too).
    #[arg(long, value_name = "W", default_value_t = 20)]
    warmup: u32,
    /// Seed of the request mix.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Percent of requests with a 1 ms deadline (half of them with fallback).
    #[arg(long, value_name = "P", default_value_t = 10, value_parser = clap::value_parser!(u8).range(0..=100))]
    deadline_percent: u8,
    /// Percent of requests cancelled by dropping them right after sending.
    #[arg(long, value_name = "P", default_value_t = 5, value_parser = clap::value_parser!(u8).range(0..=100))]
    cancel_percent: u8,
    /// Seconds to wait for each answer, and for the daemon to settle.
    #[arg(long, value_name = "S", default_value_t = 60.0)]
    timeout: f64,
    /// RSS growth accepted beyond 1 % of the baseline, MiB.
    #[arg(long, value_name = "MIB", default_value_t = 16)]
    rss_slack_mib: u64,
    /// Results as one JSON object on stdout.
    #[arg(long)]
    json: bool,
}

/// The frame sizes a soak mixes (small, so that it runs in minutes).
const SIZES: [(u32, u32); 4] = [(64, 48), (96, 64), (128, 96), (160, 120)];
const FORMATS: [PixelFormat; 3] = [PixelFormat::Rgb8, PixelFormat::Gray8, PixelFormat::Bgr8];
/// Distinct image contents per size and format.
const SHIFTS: usize = 4;

/// What one departed client's connection holds in the daemon: the daemon
/// lets go of it at its next request traffic, so either reading may include
/// it (measured: 3 fds, 3 mappings — the client's request segment, its
/// management segment and an event — and the segment file).
pub const LINGER: Resources = Resources {
    fds: 3,
    shm_mappings: 3,
    shm_files: 1,
    rss_kib: 0,
    anon_kib: 0,
};

/// What one request of the mix is.
#[derive(Debug, Clone, Copy)]
struct Kind {
    size: usize,
    format: usize,
    shift: usize,
    deadline: bool,
    fallback: bool,
    cancel: bool,
}

/// xorshift64*: a small, seeded, reproducible mix.
struct Mix(u64);

impl Mix {
    fn new(seed: u64) -> Mix {
        Mix(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1)
    }

    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next() >> 33) as usize % n
    }

    fn percent(&mut self, p: u8) -> bool {
        self.below(100) < p as usize
    }

    fn kind(&mut self, deadline_percent: u8, cancel_percent: u8) -> Kind {
        let deadline = self.percent(deadline_percent);
        Kind {
            size: self.below(SIZES.len()),
            format: self.below(FORMATS.len()),
            shift: self.below(SHIFTS),
            deadline,
            fallback: deadline && self.percent(50),
            cancel: self.percent(cancel_percent),
        }
    }
}

/// A textured pair of `format` pixels, the right one `shift + 2` px to the left.
fn pair(width: u32, height: u32, format: PixelFormat, shift: usize) -> (Vec<u8>, Vec<u8>) {
    let (w, h) = (width as usize, height as usize);
    let texel = |x: usize, y: usize, c: usize| -> u8 {
        ((x * 37 + y * 11 + c * 53) % 97 + (x * x / 7 + y * 3) % 61 + 40) as u8
    };
    let image = |offset: usize| {
        let mut v = Vec::with_capacity(w * h * format.bytes_per_pixel() as usize);
        for y in 0..h {
            for x in 0..w {
                match format {
                    PixelFormat::Gray8 => v.push(texel(x + offset, y, 1)),
                    _ => v.extend((0..3).map(|c| texel(x + offset, y, c))),
                }
            }
        }
        v
    };
    (image(shift + 2), image(0))
}

/// What one client saw.
#[derive(Debug, Default, Clone, Serialize)]
struct Tally {
    sent: u64,
    cancelled: u64,
    /// Final answers by status name.
    finals: HashMap<String, u64>,
    fallbacks: u64,
    /// Requests without a final answer (timeout, disconnect, transport error).
    lost: u64,
    /// Answers for another id or size, or with other planes than an earlier
    /// answer to the same input from the same engine.
    mismatched: u64,
    submit_errors: u64,
    #[serde(skip)]
    ok_latencies_us: Vec<u64>,
    /// The first few problems, for the report.
    problems: Vec<String>,
}

impl Tally {
    fn problem(&mut self, text: String) {
        if self.problems.len() < 8 {
            self.problems.push(text);
        }
    }

    fn merge(&mut self, other: Tally) {
        self.sent += other.sent;
        self.cancelled += other.cancelled;
        for (k, v) in other.finals {
            *self.finals.entry(k).or_default() += v;
        }
        self.fallbacks += other.fallbacks;
        self.lost += other.lost;
        self.mismatched += other.mismatched;
        self.submit_errors += other.submit_errors;
        self.ok_latencies_us.extend(other.ok_latencies_us);
        for p in other.problems {
            self.problem(p);
        }
    }

    fn finals_total(&self) -> u64 {
        self.finals.values().sum()
    }
}

type Reference = Arc<Mutex<HashMap<String, u64>>>;

struct Plan<'a> {
    options: &'a ClientOptions,
    frames: u32,
    deadline_percent: u8,
    cancel_percent: u8,
    timeout: Duration,
    reference: Reference,
}

/// One client: connect, send `plan.frames` requests one after another.
fn run_client(plan: &Plan<'_>, seed: u64) -> anyhow::Result<Tally> {
    let client = s2m2_client::Client::connect(plan.options).context("a soak client connects")?;
    let mut mix = Mix::new(seed);
    let mut images: HashMap<(usize, usize, usize), (Vec<u8>, Vec<u8>)> = HashMap::new();
    let mut t = Tally::default();
    for _ in 0..plan.frames {
        let k = mix.kind(plan.deadline_percent, plan.cancel_percent);
        let (width, height) = SIZES[k.size];
        let format = FORMATS[k.format];
        let (left, right) = images
            .entry((k.size, k.format, k.shift))
            .or_insert_with(|| pair(width, height, format, k.shift));
        let options = SubmitOptions {
            deadline: k.deadline.then_some(Duration::from_millis(1)),
            fallback: k.fallback,
            ..SubmitOptions::default()
        };
        let sent_at = Instant::now();
        let pending = match client.submit_copy(left, right, width, height, format, &options) {
            Ok(p) => p,
            Err(e) => {
                t.submit_errors += 1;
                t.problem(format!("submit: {e}"));
                continue;
            }
        };
        t.sent += 1;
        if k.cancel {
            t.cancelled += 1;
            drop(pending);
            continue;
        }
        let id = pending.request_id();
        match pending.wait(plan.timeout) {
            Ok(r) => {
                *t.finals.entry(Status::Ok.name().to_owned()).or_default() += 1;
                t.fallbacks += u64::from(r.is_fallback());
                t.ok_latencies_us.push(sent_at.elapsed().as_micros() as u64);
                let header = r.header();
                if header.request_id != id
                    || r.width() != width as usize
                    || r.height() != height as usize
                {
                    t.mismatched += 1;
                    t.problem(format!(
                        "request {id} ({width}x{height}) answered as {} ({}x{})",
                        header.request_id,
                        r.width(),
                        r.height()
                    ));
                    continue;
                }
                let key = format!(
                    "{width}x{height} {} shift {} engine {:?} fallback {}",
                    format.name(),
                    k.shift,
                    r.engine(),
                    r.is_fallback()
                );
                let hash = r.fingerprint();
                let mut reference = plan.reference.lock().unwrap_or_else(|p| p.into_inner());
                let want = *reference.entry(key.clone()).or_insert(hash);
                if want != hash {
                    t.mismatched += 1;
                    t.problem(format!("request {id}: other planes than before for {key}"));
                }
            }
            Err(WaitError::Rejected { status, .. }) => {
                *t.finals.entry(status.name().to_owned()).or_default() += 1;
                if !(k.deadline && status == Status::Expired) {
                    t.problem(format!("request {id} answered {status}"));
                }
            }
            Err(WaitError::BudgetTooSmall { .. }) => {
                *t.finals
                    .entry(Status::InvalidRequest.name().to_owned())
                    .or_default() += 1;
                t.problem(format!("request {id}: budget too small"));
            }
            Err(e) => {
                t.lost += 1;
                t.problem(format!("request {id}: {e}"));
            }
        }
    }
    Ok(t)
}

/// Runs `clients` clients in threads and merges what they saw.
fn run_clients(plan: &Plan<'_>, clients: u32, seed: u64) -> anyhow::Result<Tally> {
    let results: Vec<anyhow::Result<Tally>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..clients)
            .map(|i| s.spawn(move || run_client(plan, seed ^ (u64::from(i) << 32))))
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a soak client panicked")))
            })
            .collect()
    });
    let mut all = Tally::default();
    for r in results {
        all.merge(r?);
    }
    Ok(all)
}

/// Waits until the daemon has nothing pending and lists no more clients
/// than `clients`, and returns that report.
fn settled(
    options: &ClientOptions,
    clients: usize,
    timeout: Duration,
) -> anyhow::Result<s2m2_schemas::StatusReport> {
    let started = Instant::now();
    loop {
        let s =
            s2m2_client::read_status(options, timeout).context("reading the daemon's status")?;
        if s.totals.pending == 0 && s.clients.len() <= clients {
            return Ok(s);
        }
        if started.elapsed() > timeout {
            bail!(
                "the daemon did not settle within {timeout:?}: {} pending, {} clients listed",
                s.totals.pending,
                s.clients.len()
            );
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Reads the resources of `pid` until they are no more than `before`'s
/// (fds, mappings, segment files), for at most `timeout`; the last reading.
fn back_to(
    pid: u32,
    prefix: &str,
    before: &Resources,
    timeout: Duration,
) -> anyhow::Result<Resources> {
    let started = Instant::now();
    loop {
        let now = Resources::read(pid, prefix)?;
        let back = now.fds <= before.fds
            && now.shm_mappings <= before.shm_mappings
            && now.shm_files <= before.shm_files;
        if back || started.elapsed() > timeout {
            return Ok(now);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Counters of `after` minus `before`, field by field.
fn delta(after: &Counters, before: &Counters) -> Counters {
    Counters {
        received: after.received.saturating_sub(before.received),
        answered: after.answered.saturating_sub(before.answered),
        dropped: after.dropped.saturating_sub(before.dropped),
        rejected: after.rejected.saturating_sub(before.rejected),
        invalid: after.invalid.saturating_sub(before.invalid),
        expired: after.expired.saturating_sub(before.expired),
        errors: after.errors.saturating_sub(before.errors),
        abandoned: after.abandoned.saturating_sub(before.abandoned),
        shutting_down: after.shutting_down.saturating_sub(before.shutting_down),
        pending: after.pending,
    }
}

/// The soak's figures and verdict.
#[derive(Debug, Serialize)]
struct Report {
    clients: u32,
    frames_per_client: u32,
    seconds: f64,
    #[serde(flatten)]
    tally: Tally,
    distinct_inputs: usize,
    ok_p50_us: u64,
    ok_p99_us: u64,
    daemon: Counters,
    before: Resources,
    after: Resources,
    failures: Vec<String>,
}

fn percentile(sorted: &[u64], p: f64) -> u64 {
    if sorted.is_empty() {
        return 0;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// What went wrong in a finished soak (empty: it passed).
fn verdict(
    t: &Tally,
    d: &Counters,
    before: &Resources,
    after: &Resources,
    rss_slack_kib: u64,
) -> Vec<String> {
    let mut f = Vec::new();
    if t.lost > 0 {
        f.push(format!("{} requests got no final answer", t.lost));
    }
    if t.mismatched > 0 {
        f.push(format!(
            "{} answers belonged to another request or input",
            t.mismatched
        ));
    }
    if t.submit_errors > 0 {
        f.push(format!("{} requests could not be sent", t.submit_errors));
    }
    if t.finals_total() + t.cancelled + t.lost != t.sent {
        f.push(format!(
            "{} sent, but {} final answers and {} cancelled",
            t.sent,
            t.finals_total(),
            t.cancelled
        ));
    }
    // A cancelled request ends one of three ways: dropped before the daemon
    // took it (never received), abandoned by the daemon, or answered before
    // the drop (an answer nobody read). Every other request has the final
    // answer its client saw.
    if d.pending != 0 || d.accounted() != d.received {
        f.push(format!("the daemon's counters do not add up: {d:?}"));
    }
    let never_received = t.sent.checked_sub(d.received);
    let answered_unread = d
        .received
        .checked_sub(d.abandoned)
        .and_then(|n| n.checked_sub(t.finals_total()));
    match (never_received, answered_unread) {
        (Some(unseen), Some(unread)) if unseen + unread + d.abandoned == t.cancelled => {}
        _ => f.push(format!(
            "{} sent, {} cancelled, {} final answers seen; the daemon received {}, abandoned {}",
            t.sent,
            t.cancelled,
            t.finals_total(),
            d.received,
            d.abandoned
        )),
    }
    let by_status = |name: &str| t.finals.get(name).copied().unwrap_or(0);
    for (name, daemon) in [
        (Status::Ok.name(), d.answered),
        (Status::Expired.name(), d.expired),
        (Status::Dropped.name(), d.dropped),
        (Status::Overloaded.name(), d.rejected),
        (Status::InvalidRequest.name(), d.invalid),
        (Status::EngineError.name(), d.errors),
    ] {
        if by_status(name) > daemon {
            f.push(format!(
                "clients saw {} `{name}` answers, the daemon sent {daemon}",
                by_status(name)
            ));
        }
    }
    if after.fds > before.fds + LINGER.fds {
        f.push(format!("file descriptors {} → {}", before.fds, after.fds));
    }
    if after.shm_mappings > before.shm_mappings + LINGER.shm_mappings {
        f.push(format!(
            "shared-memory mappings {} → {}",
            before.shm_mappings, after.shm_mappings
        ));
    }
    if after.shm_files > before.shm_files + LINGER.shm_files {
        f.push(format!(
            "segment files {} → {}",
            before.shm_files, after.shm_files
        ));
    }
    // The anonymous RSS: the total also counts the pages of the clients'
    // shared memory the daemon has touched, which come and go with them.
    if after.anon_kib > before.anon_kib + before.anon_kib / 100 + rss_slack_kib {
        f.push(format!(
            "anonymous RSS {} KiB → {} KiB",
            before.anon_kib, after.anon_kib
        ));
    }
    f
}

pub fn run(args: SoakArgs) -> anyhow::Result<Outcome> {
    let timeout = parse_timeout(args.timeout)?;
    let options = args.daemon.options();
    // Connecting first gives the usual hint when no daemon runs.
    drop(args.daemon.connect()?);
    let first =
        s2m2_client::read_status(&options, timeout).context("reading the daemon's status")?;
    let pid = first.daemon_pid;
    // The resources are read from /proc: the daemon must run on this host.
    Resources::read(pid, &options.ipc_prefix)
        .with_context(|| format!("the daemon (pid {pid}) must run on this host"))?;
    let others = first.clients.len();
    let reference: Reference = Arc::default();
    let plan = |frames, deadline_percent, cancel_percent| Plan {
        options: &options,
        frames,
        deadline_percent,
        cancel_percent,
        timeout,
        reference: Arc::clone(&reference),
    };
    if args.warmup > 0 {
        // Deadlines too, so that the classical engine has run before the
        // baseline; no cancels.
        let t = run_clients(
            &plan(args.warmup, args.deadline_percent, 0),
            args.clients,
            args.seed.wrapping_add(1),
        )?;
        if t.lost + t.mismatched + t.submit_errors > 0 {
            bail!("the warm-up failed: {:?}", t.problems);
        }
    }
    let base = settled(&options, others, timeout)?;
    let before = Resources::read(pid, &options.ipc_prefix)?;
    let started = Instant::now();
    let tally = run_clients(
        &plan(args.frames, args.deadline_percent, args.cancel_percent),
        args.clients,
        args.seed,
    )?;
    let seconds = started.elapsed().as_secs_f64();
    let end = settled(&options, others, timeout)?;
    if end.daemon_pid != pid {
        bail!(
            "the daemon restarted during the soak (pid {pid} → {})",
            end.daemon_pid
        );
    }
    // A departed client's connection is let go of at the daemon's next
    // request traffic ([`LINGER`]); give it a few seconds to come back
    // to the baseline before reading what is left.
    let after = back_to(
        pid,
        &options.ipc_prefix,
        &before,
        timeout.min(Duration::from_secs(5)),
    )?;
    let d = delta(&end.totals, &base.totals);
    let failures = verdict(&tally, &d, &before, &after, args.rss_slack_mib * 1024);
    let mut lat = tally.ok_latencies_us.clone();
    lat.sort_unstable();
    let report = Report {
        clients: args.clients,
        frames_per_client: args.frames,
        seconds,
        distinct_inputs: reference.lock().map(|r| r.len()).unwrap_or(0),
        ok_p50_us: percentile(&lat, 0.5),
        ok_p99_us: percentile(&lat, 0.99),
        daemon: d,
        before,
        after,
        failures,
        tally,
    };
    if args.json {
        emit(&(serde_json::to_string(&report).context("encoding the report")? + "\n"))?;
    } else {
        emit(&text_report(&report))?;
    }
    Ok(if report.failures.is_empty() {
        Outcome::Success
    } else {
        Outcome::Failed
    })
}

fn text_report(r: &Report) -> String {
    let mut s = String::new();
    let mut finals: Vec<_> = r.tally.finals.iter().collect();
    finals.sort();
    let finals: Vec<String> = finals.iter().map(|(k, v)| format!("{k} {v}")).collect();
    s += &format!(
        "soak: {} clients × {} requests in {:.1} s ({:.0} requests/s)\n",
        r.clients,
        r.frames_per_client,
        r.seconds,
        r.tally.sent as f64 / r.seconds.max(1e-9)
    );
    s += &format!(
        "  sent {}, cancelled {}, final answers: {} (fallbacks {}), lost {}, mismatched {}\n",
        r.tally.sent,
        r.tally.cancelled,
        finals.join(", "),
        r.tally.fallbacks,
        r.tally.lost,
        r.tally.mismatched
    );
    s += &format!(
        "  daemon: received {}, answered {}, expired {}, abandoned {}, other {}\n",
        r.daemon.received,
        r.daemon.answered,
        r.daemon.expired,
        r.daemon.abandoned,
        r.daemon.dropped
            + r.daemon.rejected
            + r.daemon.invalid
            + r.daemon.errors
            + r.daemon.shutting_down
    );
    s += &format!(
        "  ok latency p50 {:.2} ms, p99 {:.2} ms; {} distinct inputs × engines\n",
        r.ok_p50_us as f64 / 1e3,
        r.ok_p99_us as f64 / 1e3,
        r.distinct_inputs
    );
    let (b, a) = (&r.before, &r.after);
    s += &format!(
        "  daemon resources before → after: fds {} → {}, shm mappings {} → {}, segment files {} → {}, RSS {:.1} → {:.1} MiB (anonymous {:.1} → {:.1} MiB)\n",
        b.fds,
        a.fds,
        b.shm_mappings,
        a.shm_mappings,
        b.shm_files,
        a.shm_files,
        b.rss_kib as f64 / 1024.0,
        a.rss_kib as f64 / 1024.0,
        b.anon_kib as f64 / 1024.0,
        a.anon_kib as f64 / 1024.0
    );
    for p in &r.tally.problems {
        s += &format!("  problem: {p}\n");
    }
    if r.failures.is_empty() {
        s += "PASS\n";
    } else {
        for f in &r.failures {
            s += &format!("  FAIL: {f}\n");
        }
        s += "FAIL\n";
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mix_is_reproducible_and_covers_every_kind() {
        let mut a = Mix::new(7);
        let mut b = Mix::new(7);
        let mut seen = [[false; 3]; 4];
        let (mut cancels, mut deadlines) = (0, 0);
        for _ in 0..2000 {
            let (x, y) = (a.kind(10, 5), b.kind(10, 5));
            assert_eq!((x.size, x.format, x.shift), (y.size, y.format, y.shift));
            seen[x.size][x.format] = true;
            cancels += usize::from(x.cancel);
            deadlines += usize::from(x.deadline);
        }
        assert!(seen.iter().flatten().all(|&s| s), "{seen:?}");
        // 5 % and 10 % of 2000, loosely.
        assert!((50..=150).contains(&cancels), "{cancels}");
        assert!((130..=270).contains(&deadlines), "{deadlines}");
    }

    #[test]
    fn the_verdict_names_lost_answers_leaks_and_miscounts() {
        let mut t = Tally {
            sent: 10,
            cancelled: 2,
            ..Tally::default()
        };
        t.finals.insert("ok".into(), 8);
        let d = Counters {
            received: 10,
            answered: 9,
            abandoned: 1,
            ..Counters::default()
        };
        let r = Resources {
            fds: 10,
            shm_mappings: 3,
            shm_files: 4,
            rss_kib: 100_000,
            anon_kib: 80_000,
        };
        assert_eq!(verdict(&t, &d, &r, &r, 0), Vec::<String>::new());
        // More fds than one lingering connection, one lost answer, one
        // request too many on the daemon side.
        let leaky = Resources { fds: 14, ..r };
        assert!(verdict(&t, &d, &r, &leaky, 0)[0].contains("file descriptors"));
        let mut lost = t.clone();
        lost.finals.insert("ok".into(), 7);
        lost.lost = 1;
        let f = verdict(&lost, &d, &r, &r, 0);
        assert!(f.iter().any(|f| f.contains("no final answer")), "{f:?}");
        // A request the daemon received that no client sent, or one more
        // abandoned than cancelled.
        let extra = Counters {
            received: 11,
            answered: 10,
            ..d
        };
        assert!(!verdict(&t, &extra, &r, &r, 0).is_empty());
        let abandoned = Counters {
            answered: 7,
            abandoned: 3,
            ..d
        };
        assert!(!verdict(&t, &abandoned, &r, &r, 0).is_empty());
        let fat = Resources {
            anon_kib: 82_000,
            ..r
        };
        assert!(verdict(&t, &d, &r, &fat, 0)[0].contains("RSS"));
        assert!(verdict(&t, &d, &r, &fat, 2048).is_empty());
        // Shared pages touched (the total RSS alone) are no leak.
        let touched = Resources {
            rss_kib: 130_000,
            ..r
        };
        assert!(verdict(&t, &d, &r, &touched, 0).is_empty());
        // Cancelled requests the daemon never took are not counted by it.
        let unseen = Counters {
            received: 8,
            answered: 8,
            ..Counters::default()
        };
        assert_eq!(verdict(&t, &unseen, &r, &r, 0), Vec::<String>::new());
    }
}
