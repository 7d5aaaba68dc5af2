//! Crash loops and a soak, as real processes (issue "reliability campaign"):
//! clients killed with SIGKILL at chosen and at random points of their
//! requests, the daemon killed at random points of its frames while clients
//! keep going, and `s2m2 soak` counting every request to its one answer.
//! After every round the daemon must answer the next request with the same
//! bits as before, and its file descriptors, shared-memory mappings, segment
//! files and RSS must stay where they were.

use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use s2m2_client::{Client, ProcessResources, SubmitOptions};
use s2m2_schemas::PixelFormat;
use s2m2_tests::daemon::{
    Daemon, client, collect_lines, held_daemon_with_env, leftover_shm_files, textured,
    unique_prefix, wait_for_status, wait_until,
};
use s2m2_tests::s2m2_bin;
use s2m2_tests::security::prefix_files;

const PEER: &str = env!("CARGO_BIN_EXE_s2m2-test-peer");
const WAIT: Duration = Duration::from_secs(60);

/// A reproducible stream of choices (xorshift64*), so that a failing round
/// can be replayed from the seed the test prints.
struct Dice(u64);

impl Dice {
    fn below(&mut self, n: u64) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 33) % n
    }
}

fn seed() -> u64 {
    let seed = std::env::var("S2M2_CRASH_SEED")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(0x5eed_2026);
    eprintln!("crash-loop seed {seed} (set S2M2_CRASH_SEED to replay)");
    seed | 1
}

/// One 64×48 request from `c`; the fingerprint of its answer.
fn probe(c: &Client) -> u64 {
    let (l, r) = (textured(64, 48, 3), textured(64, 48, 0));
    c.submit_copy(&l, &r, 64, 48, PixelFormat::Rgb8, &SubmitOptions::default())
        .expect("probe submits")
        .wait(WAIT)
        .expect("probe answered")
        .fingerprint()
}

fn spawn_peer(args: &[&str]) -> (Child, Arc<Mutex<Vec<String>>>) {
    let mut child = Command::new(PEER)
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("peer starts");
    let lines = collect_lines(&mut child);
    (child, lines)
}

fn has_line(lines: &Arc<Mutex<Vec<String>>>, pred: impl Fn(&str) -> bool) -> bool {
    lines.lock().expect("lines").iter().any(|l| pred(l))
}

fn kill9(mut child: Child) {
    child.kill().expect("kill -9");
    child.wait().expect("reaped");
}

/// Whether `now` holds no more fds, mappings and segment files than `limit`.
fn within(now: &ProcessResources, limit: &ProcessResources) -> bool {
    now.fds <= limit.fds
        && now.shm_mappings <= limit.shm_mappings
        && now.shm_files <= limit.shm_files
}

/// The resources of `pid`, read until they are [`within`] `limit` (a
/// departed client's connections are let go of at the daemon's next
/// housekeeping tick), for at most [`WAIT`]: the last reading.
fn resources_within(pid: u32, prefix: &str, limit: &ProcessResources) -> ProcessResources {
    let mut now = ProcessResources::read(pid, prefix).expect("daemon resources");
    wait_until(WAIT, || {
        now = ProcessResources::read(pid, prefix).expect("daemon resources");
        within(&now, limit)
    });
    now
}

/// Where in its request a killed client is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Point {
    /// Connected, nothing sent.
    BeforeSubmit,
    /// Its request waits in its lane behind its other one, which computes.
    Queued,
    /// Its request has the engine.
    Computing,
    /// It holds its answers (a preview and a final) and an unsent loan.
    HoldingResponses,
    /// In a loop of requests, after a random number of answers (1 to 4).
    Random,
}

const POINTS: [Point; 5] = [
    Point::BeforeSubmit,
    Point::Queued,
    Point::Computing,
    Point::HoldingResponses,
    Point::Random,
];

/// Drift allowed: the file descriptors, mappings and files the daemon holds
/// must come back exactly; its anonymous RSS (the heap: the total also
/// counts the clients' shared-memory pages it has touched), once the first
/// half of the rounds has warmed the allocator's arenas (every kind of
/// request has been served), may grow by 1 % plus this over the second half.
const RSS_SLACK_KIB: u64 = 4 * 1024;

#[test]
fn a_hundred_client_kills_at_every_point_of_a_request_leave_the_daemon_as_it_was() {
    let prefix = unique_prefix("clientkills");
    // Two malloc arenas: with glibc's default (8 per core) a job thread may
    // open a new arena late in the loop, and its first frame's working set
    // stays resident there (a one-time step, 17.3 MiB measured once at round
    // 70; no leak, but it reads like one).
    let (daemon, hold) = held_daemon_with_env(
        &prefix,
        &["--lane-depth", "2", "--preemption", "off"],
        &[("MALLOC_ARENA_MAX", "2")],
    );
    let pid = daemon.pid();
    let settle = |what: &str| {
        wait_for_status(&prefix, WAIT, what, |s| {
            s.totals.pending == 0
                && s.clients.is_empty()
                && s.totals.received == s.totals.accounted()
        })
    };
    // The reference answer, and the baseline once its client has gone.
    let reference = probe(&client(&prefix));
    settle("the first probe's client gone");
    let base = ProcessResources::read(pid, &prefix).expect("daemon resources");
    let mut dice = Dice(seed());
    let mut rss = Vec::new();
    let mut kills = [0u32; POINTS.len()];
    for round in 0..100 {
        // Every point at least once in the first five rounds, then at random.
        let k = if round < POINTS.len() {
            round
        } else {
            dice.below(POINTS.len() as u64) as usize
        };
        let point = POINTS[k];
        kills[k] += 1;
        let received = wait_for_status(&prefix, WAIT, "settled", |_| true)
            .totals
            .received;
        match point {
            Point::BeforeSubmit => {
                let (peer, lines) = spawn_peer(&["idle", &prefix]);
                assert!(wait_until(WAIT, || has_line(&lines, |l| l == "READY")));
                kill9(peer);
            }
            Point::Queued | Point::Computing => {
                hold.hold();
                let n = if point == Point::Queued { 2 } else { 1 };
                let (peer, lines) = spawn_peer(&["hold", &prefix, &n.to_string()]);
                assert!(wait_until(WAIT, || has_line(&lines, |l| l == "READY")));
                wait_for_status(&prefix, WAIT, "the peer's requests in flight", |s| {
                    s.totals.received == received + n && s.in_progress.len() == 1
                });
                kill9(peer);
            }
            Point::HoldingResponses => {
                hold.release();
                let (peer, lines) = spawn_peer(&["hog", &prefix, "1"]);
                assert!(
                    wait_until(WAIT, || has_line(&lines, |l| l.starts_with("READY"))),
                    "{:?}",
                    lines.lock()
                );
                assert!(has_line(&lines, |l| l == "READY 2"), "{:?}", lines.lock());
                kill9(peer);
            }
            Point::Random => {
                hold.release();
                let (peer, lines) = spawn_peer(&["loop", &prefix, "1000000", "60000"]);
                // Killed after a random number of answers (1 to 4), while its
                // next request is on its way or computing.
                let answers = 1 + dice.below(4) as usize;
                assert!(wait_until(WAIT, || oks(&lines).len() >= answers));
                kill9(peer);
            }
        }
        settle(&format!("round {round} ({point:?}) settled"));
        hold.release();
        let c = client(&prefix);
        assert_eq!(
            probe(&c),
            reference,
            "round {round} ({point:?}): another answer"
        );
        drop(c);
        settle(&format!("round {round}: the probe's client gone"));
        let now = resources_within(pid, &prefix, &base);
        assert!(
            within(&now, &base),
            "round {round} ({point:?}): fds, shm mappings, segment files drifted from {base:?} \
             to {now:?}\n{}",
            daemon.log_text()
        );
        rss.push(now.anon_kib);
    }
    eprintln!("kills per point {POINTS:?}: {kills:?}; anonymous RSS per round, KiB: {rss:?}");
    assert!(kills.iter().all(|&k| k > 0));
    let half = rss[rss.len() / 2 - 1];
    let late = rss[rss.len() / 2..].iter().copied().max().unwrap_or(0);
    assert!(
        late <= half + half / 100 + RSS_SLACK_KIB,
        "anonymous RSS still grows in the second half: {half} → {late} KiB (baseline {})",
        base.anon_kib
    );
    let s = wait_for_status(&prefix, WAIT, "final", |_| true);
    assert_eq!(s.totals.received, s.totals.accounted(), "{:?}", s.totals);
    let mut daemon = daemon;
    assert!(daemon.terminate(WAIT).success());
    assert_no_files_left(&prefix);
}

/// After a graceful shutdown nothing of `prefix` is left but iceoryx2's
/// per-prefix node counter (`…global_mgmt`, kept on purpose).
fn assert_no_files_left(prefix: &str) {
    assert_eq!(leftover_shm_files(prefix), Vec::<String>::new(), "/dev/shm");
    let left: Vec<String> = prefix_files(prefix)
        .into_iter()
        .filter(|f| !f.is_dir && !f.path.to_string_lossy().ends_with("global_mgmt"))
        .map(|f| f.path.to_string_lossy().into_owned())
        .collect();
    assert_eq!(left, Vec::<String>::new(), "files of {prefix} left behind");
}

fn oks(lines: &Arc<Mutex<Vec<String>>>) -> Vec<String> {
    lines
        .lock()
        .expect("lines")
        .iter()
        .filter_map(|l| l.strip_prefix("ok "))
        .map(str::to_owned)
        .collect()
}

#[test]
fn twenty_daemon_kills_at_random_points_and_the_clients_carry_on_with_the_same_answers() {
    let prefix = unique_prefix("daemonkills");
    let mut daemon = Daemon::start(&prefix, &[]);
    // Two clients that keep sending, each on one connection for the whole test.
    let peers: Vec<_> = (0..2)
        .map(|_| spawn_peer(&["loop", &prefix, "1000000", "1000", "stdin"]))
        .collect();
    let counts = || peers.iter().map(|(_, l)| oks(l).len()).collect::<Vec<_>>();
    assert!(wait_until(WAIT, || counts().iter().all(|&n| n >= 2)));
    let mut dice = Dice(seed());
    // What each restarted daemon holds once it serves both clients is
    // printed, not asserted: it varies between restarts (46 to 60 fds were
    // seen) with what the dead daemon left and who cleaned it up, so no
    // bound tighter than a guess holds. The leak checks are the client-kill
    // loop's and the clean shutdown at the end.
    let mut held = Vec::new();
    for round in 0..20 {
        let before = counts();
        // Killed at a random moment of the clients' back-to-back frames:
        // the delay only picks the moment, nothing waits on it.
        std::thread::sleep(Duration::from_micros(dice.below(40_000)));
        daemon.kill9();
        daemon.restart();
        let recovered = wait_until(WAIT, || {
            counts().iter().zip(&before).all(|(n, b)| *n >= b + 2)
        });
        assert!(
            recovered,
            "round {round}: the clients got no answers from the restarted daemon: {:?} → {:?}\n{}",
            before,
            counts(),
            daemon.log_text()
        );
        held.push(ProcessResources::read(daemon.pid(), &prefix).expect("daemon resources"));
    }
    eprintln!(
        "restarted daemons' (fds, shm mappings, segment files): {:?}",
        held.iter()
            .map(|r| (r.fds, r.shm_mappings, r.shm_files))
            .collect::<Vec<_>>()
    );
    // Every answer, before and after every restart, has the same bits.
    for (i, (_, lines)) in peers.iter().enumerate() {
        let hashes: std::collections::BTreeSet<String> = oks(lines)
            .iter()
            .filter_map(|l| l.split_whitespace().nth(1).map(str::to_owned))
            .collect();
        assert_eq!(hashes.len(), 1, "client {i}: answers differ: {hashes:?}");
    }
    // The clients end on their own (stdin closed), then the daemon.
    for (mut child, lines) in peers {
        drop(child.stdin.take());
        assert!(
            wait_until(WAIT, || has_line(&lines, |l| l == "done")),
            "{:?}",
            lines.lock()
        );
        assert!(child.wait().expect("peer exits").success());
    }
    wait_for_status(&prefix, WAIT, "the clients gone", |s| s.clients.is_empty());
    assert!(daemon.terminate(WAIT).success());
    assert_no_files_left(&prefix);
}

fn soak(prefix: &str, frames: &str, warmup: &str) -> serde_json::Value {
    let out = Command::new(s2m2_bin())
        .args([
            "soak",
            "--ipc-prefix",
            prefix,
            "--clients",
            "4",
            "--frames",
            frames,
            "--warmup",
            warmup,
            "--json",
        ])
        .output()
        .expect("s2m2 soak runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "s2m2 soak failed ({}):\n{text}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_str(text.trim()).unwrap_or_else(|e| panic!("{e}: {text}"))
}

fn assert_soak(r: &serde_json::Value, sent: u64) {
    let n = |k: &str| r[k].as_u64().unwrap_or_else(|| panic!("{k} in {r}"));
    assert_eq!(n("sent"), sent, "{r}");
    assert_eq!(
        (n("lost"), n("mismatched"), n("submit_errors")),
        (0, 0, 0),
        "{r}"
    );
    assert!(n("cancelled") > 0, "the mix cancels some requests: {r}");
    // A cancelled request may never have reached the daemon.
    let received = r["daemon"]["received"].as_u64().unwrap_or(0);
    assert!(received <= sent && received + n("cancelled") >= sent, "{r}");
    assert_eq!(r["failures"].as_array().map(Vec::len), Some(0), "{r}");
    let finals: u64 = r["finals"]
        .as_object()
        .expect("finals")
        .values()
        .filter_map(serde_json::Value::as_u64)
        .sum();
    assert_eq!(finals + n("cancelled"), sent, "{r}");
    // At most one departed client's connection more (the daemon lets go of
    // it at its next request traffic; `s2m2 soak`'s LINGER).
    for (k, linger) in [("fds", 3), ("shm_mappings", 3), ("shm_files", 1)] {
        let (before, after) = (r["before"][k].as_u64(), r["after"][k].as_u64());
        assert!(
            before.zip(after).is_some_and(|(b, a)| a <= b + linger),
            "{k}: {r}"
        );
    }
}

#[test]
fn a_soak_of_four_clients_gets_every_request_one_answer_on_the_transport() {
    let prefix = unique_prefix("soakt");
    let mut daemon = Daemon::start(&prefix, &["--transport-only"]);
    let r = soak(&prefix, "1500", "20");
    assert_soak(&r, 6000);
    assert!(daemon.terminate(WAIT).success());
    assert_no_files_left(&prefix);
}

#[test]
fn a_soak_of_four_clients_gets_every_request_one_answer_from_the_network() {
    let prefix = unique_prefix("soakn");
    let mut daemon = Daemon::start(&prefix, &[]);
    let r = soak(&prefix, "40", "12");
    assert_soak(&r, 160);
    // The same input from the same engine always gave the same planes, and
    // the deadlines made some requests expire or fall back.
    assert!(r["distinct_inputs"].as_u64().is_some_and(|d| d > 8), "{r}");
    assert!(daemon.terminate(WAIT).success());
    assert_no_files_left(&prefix);
}
