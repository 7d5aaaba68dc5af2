//! Access control and misbehaving clients (daemon/README.md, *Security
//! model*): the modes of iceoryx2's files, a process of another Unix user
//! (run through `setpriv`, so these tests need root: without it they skip
//! outside CI and fail in CI, and `other_user_tests_can_run_or_are_allowed`
//! fails so that the skip shows), and clients that flood, never release
//! what they loan, forge ids or die mid-request — each may only hurt its
//! own lane. Last, the apparent size of the shared-memory segments.

use std::io::Write;
use std::path::Path;
use std::process::{Command, Output, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use s2m2_client::{Answer, Client, SubmitOptions};
use s2m2_schemas::{ClientStatus, PixelFormat, Status, StatusReport};
use s2m2_tests::daemon::{
    Daemon, client, collect_lines, held_daemon, settled, status, textured, tiny_checkpoint,
    unique_prefix, wait_for_status, wait_until,
};
use s2m2_tests::s2m2_bin;
use s2m2_tests::security::{
    OTHER_UID, as_other_user, can_run_as_other_user, other_user_or_skip, prefix_files,
    world_runnable_copy,
};

const PEER: &str = env!("CARGO_BIN_EXE_s2m2-test-peer");
const WAIT: Duration = Duration::from_secs(60);

fn euid() -> u32 {
    // SAFETY: geteuid(2) has no preconditions and touches no memory.
    unsafe { libc::geteuid() }
}

fn pair(w: u32, h: u32) -> (Vec<u8>, Vec<u8>) {
    (
        textured(w as usize, h as usize, 4),
        textured(w as usize, h as usize, 0),
    )
}

fn submit<'c>(c: &'c Client, w: u32, h: u32, options: &SubmitOptions) -> s2m2_client::Pending<'c> {
    let (l, r) = pair(w, h);
    c.submit_copy(&l, &r, w, h, PixelFormat::Rgb8, options)
        .expect("submit")
}

/// Waits until the child printed a line for which `pred` holds; returns it.
fn wait_line(lines: &Arc<Mutex<Vec<String>>>, what: &str, pred: impl Fn(&str) -> bool) -> String {
    let mut found = None;
    let ok = wait_until(WAIT, || {
        found = lines
            .lock()
            .expect("lines")
            .iter()
            .find(|l| pred(l))
            .cloned();
        found.is_some()
    });
    assert!(ok, "{what}: not printed; lines {:?}", lines.lock());
    found.unwrap_or_default()
}

/// Runs `cmd` to its end, for at most `timeout` (a hang fails the test).
fn run_bounded(mut cmd: Command, what: &str, timeout: Duration) -> Output {
    let child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: cannot start: {e}"));
    let pid = child.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => out.unwrap_or_else(|e| panic!("{what}: {e}")),
        Err(_) => {
            s2m2_tests::daemon::signal(pid, libc::SIGKILL);
            panic!("{what}: still running after {timeout:?} (a hang)");
        }
    }
}

/// The status entry of the client port `name`.
fn entry<'s>(s: &'s StatusReport, name: &str) -> Option<&'s ClientStatus> {
    s.clients.iter().find(|c| c.name == name)
}

/// The status once client `name` has nothing pending (others may go on):
/// the daemon counts an answer after sending it, so the report read right
/// after the answer may be the one before.
fn victim_settled(prefix: &str, name: &str) -> StatusReport {
    wait_for_status(prefix, WAIT, "the victim's answers counted", |s| {
        entry(s, name).is_some_and(|e| e.counters.pending == 0)
    })
}

/// Fails when this process cannot run programs as another user (root and
/// `setpriv`), unless `S2M2_ALLOW_NO_ROOT=1`: without them the tests of
/// another user's access pass without running, and this test is the one
/// that says so in the summary.
#[test]
fn other_user_tests_can_run_or_are_allowed() {
    if let Err(why) = can_run_as_other_user() {
        let allowed = std::env::var_os("S2M2_ALLOW_NO_ROOT").is_some_and(|v| v == "1");
        assert!(
            allowed,
            "{why}: the tests of another Unix user's access skipped without running. Run the \
             tests as root with setpriv (util-linux), or set S2M2_ALLOW_NO_ROOT=1 to accept the \
             skip"
        );
        println!("skipped (S2M2_ALLOW_NO_ROOT=1): {why}");
    }
}

#[test]
fn iceoryx2_files_are_owner_only_but_the_node_counter() {
    let prefix = unique_prefix("sec_modes");
    let _daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    // An answer held: the daemon's response segment, the client's request
    // segment and every event socket exist now.
    let answer = submit(&c, 64, 32, &SubmitOptions::default())
        .wait(WAIT)
        .expect("served");
    assert_eq!(answer.header().status(), Ok(Status::Ok));
    let _ = status(&prefix);
    let files = prefix_files(&prefix);
    let me = euid();
    let mut seen = std::collections::BTreeMap::<String, (u32, usize)>::new();
    for f in &files {
        let name = f.path.to_string_lossy();
        let kind = if f.is_dir {
            "folder".to_owned()
        } else if let Some(ext) = name.rsplit('.').next() {
            format!(
                "{}*.{ext}",
                if name.starts_with("/dev/shm") {
                    "/dev/shm/"
                } else {
                    "/tmp/iceoryx2/"
                }
            )
        } else {
            name.to_string()
        };
        let e = seen.entry(kind).or_insert((f.mode, 0));
        e.1 += 1;
        if f.is_dir {
            assert_eq!(
                f.mode & 0o007,
                0,
                "{name} is open to other users: {:o}",
                f.mode
            );
        } else if name.ends_with("global_mgmt") {
            // iceoryx2's per-prefix node counter, the one file it opens to
            // every user (enable_global_access); see the README.
            assert_eq!(f.mode, 0o666, "{name}: {:o}", f.mode);
        } else {
            assert_eq!(
                f.mode & 0o077,
                0,
                "{name} is open to group or others: {:o}",
                f.mode
            );
            assert_eq!(f.uid, me, "{name} belongs to uid {}", f.uid);
        }
    }
    for (kind, (mode, n)) in &seen {
        println!("{mode:04o} x{n} {kind}");
    }
    let has = |suffix: &str| {
        files
            .iter()
            .any(|f| !f.is_dir && f.path.to_string_lossy().ends_with(suffix))
    };
    for suffix in [
        ".data",
        ".dynamic",
        ".service",
        ".event",
        "node.details",
        "global_mgmt",
    ] {
        assert!(has(suffix), "no {suffix} file of the prefix: {files:?}");
    }
    drop(answer);
}

#[test]
fn another_user_can_neither_connect_nor_open_a_segment() {
    if !other_user_or_skip() {
        return;
    }
    let prefix = unique_prefix("sec_otheruser");
    let daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    // Our frame's answer is held, so its planes lie in the daemon's
    // segment while the other user tries to read it.
    let answer = submit(&c, 64, 32, &SubmitOptions::default())
        .wait(WAIT)
        .expect("served");
    let paths: Vec<String> = prefix_files(&prefix)
        .into_iter()
        .filter(|f| !f.is_dir)
        .map(|f| f.path.to_string_lossy().into_owned())
        .collect();
    assert!(paths.iter().any(|p| p.ends_with(".data")), "{paths:?}");

    let peer = world_runnable_copy(Path::new(PEER), &prefix);
    let mut snoop = as_other_user(&peer);
    snoop.arg("snoop").arg(&prefix).args(&paths);
    let out = run_bounded(snoop, "the other user's snoop", WAIT);
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{}\n{text}",
        String::from_utf8_lossy(&out.stderr)
    );
    for p in &paths {
        let line = text
            .lines()
            .find(|l| {
                l.ends_with(p.as_str())
                    || l.contains(&format!(" {p}:"))
                    || l.contains(&format!(" {p} "))
            })
            .unwrap_or_else(|| panic!("nothing said of {p}:\n{text}"));
        if p.ends_with("global_mgmt") {
            assert!(line.starts_with("open "), "{line}");
        } else {
            assert!(
                line.starts_with("denied ") && line.contains("ermission denied"),
                "uid {OTHER_UID}: {line}"
            );
        }
    }
    let connect = text
        .lines()
        .find(|l| l.starts_with("connect "))
        .unwrap_or_else(|| panic!("no connect line:\n{text}"));
    println!("uid {OTHER_UID}: {connect}");
    assert!(connect.starts_with("connect err: "), "{connect}");
    assert!(connect.contains("creating the node"), "{connect}");
    assert!(connect.contains("runs as another user"), "{connect}");

    // The CLI as that user: a clear error, not a hang, and no output file.
    let s2m2 = world_runnable_copy(&s2m2_bin(), &format!("{prefix}cli_"));
    let mut cli = as_other_user(&s2m2);
    cli.args(["status", "--ipc-prefix", &prefix]);
    let out = run_bounded(cli, "s2m2 status as another user", WAIT);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    println!("uid {OTHER_UID}: s2m2 status: {}", err.trim());
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("cannot read the daemon's status")
            && err.contains("creating the node")
            && err.contains("runs as another user"),
        "{err}"
    );
    let dir = s2m2.parent().expect("the copy's folder").to_path_buf();
    let (l, r) = pair(64, 32);
    for (name, img) in [("l.ppm", &l), ("r.ppm", &r)] {
        let mut bytes = b"P6\n64 32\n255\n".to_vec();
        bytes.extend_from_slice(img);
        std::fs::write(dir.join(name), bytes).expect("input image");
    }
    let out_file = std::env::temp_dir().join(format!("{prefix}other_out.pfm"));
    let mut infer = as_other_user(&s2m2);
    infer
        .args(["infer", "--ipc-prefix", &prefix, "--left"])
        .arg(dir.join("l.ppm"))
        .arg("--right")
        .arg(dir.join("r.ppm"))
        .arg("--out-disparity")
        .arg(&out_file);
    let out = run_bounded(infer, "s2m2 infer as another user", WAIT);
    let err = String::from_utf8_lossy(&out.stderr).into_owned();
    println!("uid {OTHER_UID}: s2m2 infer: {}", err.trim());
    assert!(!out.status.success(), "{err}");
    assert!(err.contains("creating the node"), "{err}");
    assert!(!out_file.exists());

    // Nothing of that user's in the prefix, and the daemon saw no request
    // but ours and still serves.
    for f in prefix_files(&prefix) {
        assert_ne!(
            f.uid,
            OTHER_UID,
            "{} belongs to the other user",
            f.path.display()
        );
    }
    drop(answer);
    let again = submit(&c, 64, 32, &SubmitOptions::default())
        .wait(WAIT)
        .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text()));
    assert_eq!(again.header().status(), Ok(Status::Ok));
    let s = settled(&prefix);
    assert_eq!(
        (s.totals.received, s.totals.answered),
        (2, 2),
        "{:?}",
        s.totals
    );
    let _ = std::fs::remove_dir_all(dir);
    let _ = std::fs::remove_dir_all(peer.parent().expect("folder"));
}

#[test]
fn a_flooding_client_hurts_only_its_own_lane() {
    let prefix = unique_prefix("sec_flood");
    let (daemon, hold) = held_daemon(&prefix, &["--preemption", "off"]);
    hold.hold();
    let mut flooder = Command::new(PEER)
        .args(["flood", &prefix])
        .stdout(Stdio::piped())
        .spawn()
        .expect("flooder starts");
    let lines = collect_lines(&mut flooder);
    wait_line(&lines, "the flood", |l| l == "READY");
    // The flood churns its own lane (dropped and abandoned frames) while
    // the engine is held.
    wait_for_status(&prefix, WAIT, "the flood under way", |s| {
        s.engine_busy && s.totals.received >= 50
    });
    let v = client(&prefix);
    let first = submit(&v, 64, 32, &SubmitOptions::default());
    wait_for_status(&prefix, WAIT, "the victim's frame received", |s| {
        entry(s, v.name()).is_some_and(|e| e.counters.received == 1 && e.counters.pending == 1)
    });
    hold.release();
    let mut answers = vec![first.wait(WAIT)];
    for _ in 0..5 {
        answers.push(submit(&v, 64, 32, &SubmitOptions::default()).wait(WAIT));
    }
    for a in &answers {
        let a = a
            .as_ref()
            .unwrap_or_else(|e| panic!("victim: {e}\n{}", daemon.log_text()));
        assert_eq!(a.header().status(), Ok(Status::Ok));
    }
    let s = victim_settled(&prefix, v.name());
    let mine = entry(&s, v.name()).expect("the victim's entry").counters;
    assert_eq!((mine.received, mine.answered), (6, 6), "{mine:?}");
    assert_eq!(
        (
            mine.dropped,
            mine.rejected,
            mine.abandoned,
            mine.expired,
            mine.errors
        ),
        (0, 0, 0, 0, 0),
        "{mine:?}"
    );
    let flood = s
        .clients
        .iter()
        .find(|c| c.name != v.name())
        .expect("the flooder's entry")
        .counters;
    println!("flooder: {flood:?}; victim: {mine:?}");
    assert!(flood.received >= 50, "{flood:?}");
    assert!(flood.dropped + flood.abandoned > 0, "{flood:?}");
    flooder.kill().expect("kill the flooder");
    flooder.wait().expect("reaped");
    wait_for_status(&prefix, WAIT, "the flooder's frames settled", |s| {
        s.totals.pending == 0
    });
    let last = submit(&v, 64, 32, &SubmitOptions::default()).wait(WAIT);
    assert_eq!(last.expect("served").header().status(), Ok(Status::Ok));
}

#[test]
fn never_released_loans_and_answers_hurt_only_their_own_lane() {
    let prefix = unique_prefix("sec_hog");
    // Two waiting frames per lane, so that neither of the hog's is dropped.
    let daemon = Daemon::start(&prefix, &["--max-clients", "2", "--lane-depth", "2"]);
    let mut hog = Command::new(PEER)
        .args(["hog", &prefix, "2"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("hog starts");
    let lines = collect_lines(&mut hog);
    // Two frames' previews and final answers held, and a request loaned.
    let ready = wait_line(&lines, "the hog holding", |l| l.starts_with("READY"));
    assert_eq!(ready, "READY 4", "{:?}", lines.lock());
    let v = client(&prefix);
    let preview = SubmitOptions {
        preview: Some(2),
        ..SubmitOptions::default()
    };
    // The victim holds all it may too (two frames, four answers), and again.
    for round in 0..4 {
        let pending = [submit(&v, 64, 32, &preview), submit(&v, 64, 32, &preview)];
        let mut held = Vec::new();
        for p in &pending {
            match p.next(WAIT) {
                Ok(Answer::Preview(r)) => held.push(r),
                other => panic!("round {round}: {other:?}\n{}", daemon.log_text()),
            }
            match p.next(WAIT) {
                Ok(Answer::Final(r)) => held.push(r),
                other => panic!("round {round}: {other:?}\n{}", daemon.log_text()),
            }
        }
        assert_eq!(held.len(), 4);
        assert!(held.iter().all(|r| r.disparity().is_some()));
    }
    let s = victim_settled(&prefix, v.name());
    let mine = entry(&s, v.name()).expect("victim").counters;
    assert_eq!(
        (mine.received, mine.answered, mine.pending),
        (8, 8, 0),
        "{mine:?}"
    );
    let other = s
        .clients
        .iter()
        .find(|c| c.name != v.name())
        .expect("hog")
        .counters;
    assert_eq!((other.received, other.answered), (2, 2), "{other:?}");
    assert!(
        lines
            .lock()
            .expect("lines")
            .iter()
            .all(|l| !l.starts_with("err")),
        "{:?}",
        lines.lock()
    );
    hog.kill().expect("kill the hog");
    hog.wait().expect("reaped");
    // Its responses come back to the daemon's pool once it is cleaned up.
    wait_for_status(&prefix, WAIT, "the hog gone", |s| {
        s.clients.iter().all(|c| c.name == v.name())
    });
    let last = submit(&v, 64, 32, &preview).wait(WAIT);
    assert_eq!(last.expect("served").header().status(), Ok(Status::Ok));
}

#[test]
fn forged_request_ids_get_their_own_answers() {
    let prefix = unique_prefix("sec_ids");
    let (daemon, hold) = held_daemon(&prefix, &["--lane-depth", "2", "--preemption", "off"]);
    let (victim, forger) = (client(&prefix), client(&prefix));
    hold.hold();
    let v1 = submit(&victim, 64, 32, &SubmitOptions::default());
    let v2 = submit(&victim, 64, 32, &SubmitOptions::default());
    // The forger's frames are larger and carry the victim's ids, and ids
    // nobody would use.
    let forged = |id: u64| {
        let (l, r) = pair(96, 64);
        let mut f = forger.loan_frame(96, 64, PixelFormat::Rgb8).expect("loan");
        let (a, b) = f.images_mut();
        a.copy_from_slice(&l);
        b.copy_from_slice(&r);
        f.header_mut().request_id = id;
        f.submit(&SubmitOptions::default()).expect("send")
    };
    let (f1, f2) = (forged(v1.request_id()), forged(v2.request_id()));
    wait_for_status(&prefix, WAIT, "all four received", |s| {
        s.totals.received == 4
    });
    hold.release();
    let check = |p: &s2m2_client::Pending<'_>, id: u64, w: usize, h: usize| {
        let r = p
            .wait(WAIT)
            .unwrap_or_else(|e| panic!("request {id}: {e}\n{}", daemon.log_text()));
        assert_eq!(r.header().status(), Ok(Status::Ok));
        assert_eq!(r.header().request_id, id);
        assert_eq!((r.width(), r.height()), (w, h), "request {id}");
        assert_eq!(r.disparity().map(<[f32]>::len), Some(w * h));
    };
    check(&v1, v1.request_id(), 64, 32);
    check(&f1, v1.request_id(), 96, 64);
    check(&v2, v2.request_id(), 64, 32);
    check(&f2, v2.request_id(), 96, 64);
    drop((f1, f2));
    let (f3, f4) = (forged(0), forged(u64::MAX));
    check(&f3, 0, 96, 64);
    check(&f4, u64::MAX, 96, 64);
    let s = settled(&prefix);
    for c in &s.clients {
        assert_eq!(
            (c.counters.received, c.counters.answered, c.counters.pending),
            (
                if c.name == victim.name() { 2 } else { 4 },
                if c.name == victim.name() { 2 } else { 4 },
                0
            ),
            "{}: {:?}",
            c.name,
            c.counters
        );
    }
}

#[test]
fn a_client_naming_its_listener_like_another_takes_none_of_its_wake_ups() {
    let prefix = unique_prefix("sec_listen");
    let daemon = Daemon::start(&prefix, &[]);
    // The impersonator's listener takes the first slot of the response
    // event, ahead of the victim's: the slot the placeholder leaves.
    let placeholder = client(&prefix);
    let victim = client(&prefix);
    drop(placeholder);
    let mut imp = Command::new(PEER)
        .args(["listen", &prefix, victim.name()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .expect("impersonator starts");
    let lines = collect_lines(&mut imp);
    wait_line(&lines, "the impersonator", |l| l == "READY");
    let mut stdin = imp.stdin.take().expect("piped stdin");
    for round in 0..2 {
        let p = submit(&victim, 64, 32, &SubmitOptions::default());
        // Woken by the daemon, not by the end of a wait: the answer is
        // there before a timeout.
        let started = Instant::now();
        let answer = loop {
            victim.wait_for_event(WAIT).expect("wait");
            if let Some(r) = p.try_receive().expect("receive") {
                break r;
            }
            assert!(started.elapsed() < WAIT, "round {round}: no answer");
        };
        let waited = started.elapsed();
        assert!(
            waited < WAIT / 2,
            "round {round}: the victim was not woken (its answer was found after {waited:?})\n{}",
            daemon.log_text()
        );
        assert_eq!(answer.header().status(), Ok(Status::Ok));
    }
    // Both answers' wake-ups were sent before the second answer arrived.
    writeln!(stdin, "count").expect("ask the impersonator");
    let woken = wait_line(&lines, "the impersonator's count", |l| {
        l.starts_with("woken ")
    });
    assert_eq!(
        woken, "woken 0",
        "the impersonator got the victim's wake-ups"
    );
    drop(stdin);
    let _ = imp.kill();
    let _ = imp.wait();
}

#[test]
fn a_client_dying_mid_request_hurts_only_its_own_lane() {
    let prefix = unique_prefix("sec_dying");
    // Two waiting frames per lane: the peer sends its two at once, and
    // with one the first could be dropped before it starts.
    let (daemon, hold) = held_daemon(&prefix, &["--lane-depth", "2"]);
    hold.hold();
    let mut peer = Command::new(PEER)
        .args(["hold", &prefix, "2"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("peer starts");
    let lines = collect_lines(&mut peer);
    wait_line(&lines, "the peer's requests", |l| l == "READY");
    let v = client(&prefix);
    let mine = submit(&v, 64, 32, &SubmitOptions::default());
    // The peer's first frame and the victim's in progress (held), the
    // peer's second waiting in its lane.
    wait_for_status(&prefix, WAIT, "three requests in flight", |s| {
        s.totals.received == 3 && s.totals.pending == 3 && s.engine_busy
    });
    peer.kill().expect("kill -9");
    peer.wait().expect("reaped");
    wait_for_status(&prefix, WAIT, "the dead peer's requests settled", |s| {
        s.totals.abandoned == 2 && s.totals.pending == 1
    });
    hold.release();
    let first = mine
        .wait(WAIT)
        .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text()));
    assert_eq!(first.header().status(), Ok(Status::Ok));
    for _ in 0..3 {
        let r = submit(&v, 64, 32, &SubmitOptions::default())
            .wait(WAIT)
            .expect("served");
        assert_eq!(r.header().status(), Ok(Status::Ok));
    }
    let s = settled(&prefix);
    let c = entry(&s, v.name()).expect("victim").counters;
    assert_eq!((c.received, c.answered, c.abandoned), (4, 4, 0), "{c:?}");
    assert_eq!(s.totals.received, s.totals.accounted(), "{:?}", s.totals);
}

#[test]
fn segment_files_have_the_printed_apparent_size_and_stay_sparse() {
    let prefix = unique_prefix("sec_segsize");
    let limits = [
        "--max-clients",
        "3",
        "--in-flight-per-client",
        "2",
        // Both frames below may reach the daemon before either starts:
        // room for both in the lane, so that neither is superseded.
        "--lane-depth",
        "2",
        "--max-frame",
        "512x256",
    ];
    let daemon = Daemon::start(&prefix, &limits);
    let mut config = s2m2_daemon::config::DaemonConfig::new(tiny_checkpoint());
    config.max_clients = 3;
    config.in_flight_per_client = 2;
    config.lane_depth = 2;
    config.max_frame_width = 512;
    config.max_frame_height = 256;
    let budget = s2m2_daemon::shm::ShmBudget::for_config(&config);
    let line = format!("s2m2d: shared memory: {}", budget.apparent_sizes());
    assert!(
        daemon.log_text().lines().any(|l| l == line),
        "no line\n{line}\nin\n{}",
        daemon.log_text()
    );

    let data = |files: &[s2m2_tests::security::PrefixFile]| {
        files
            .iter()
            .filter(|f| {
                f.path.starts_with("/dev/shm") && f.path.to_string_lossy().ends_with(".data")
            })
            .cloned()
            .collect::<Vec<_>>()
    };
    let at_start = data(&prefix_files(&prefix));
    let segment = at_start
        .iter()
        .max_by_key(|f| f.size)
        .expect("the daemon's segment")
        .clone();
    println!(
        "daemon segment: apparent {} bytes, allocated {} bytes; budget: reserved {}, apparent {}",
        segment.size, segment.allocated, budget.server_reserved_bytes, budget.server_apparent_bytes
    );
    // iceoryx2's own management part of the segment comes on top.
    let apparent = budget.server_apparent_bytes as u64;
    assert!(
        segment.size >= apparent && segment.size <= apparent + 64 * 1024,
        "apparent size {} against the computed {apparent}",
        segment.size
    );
    assert!(segment.size >= 64 * budget.server_reserved_bytes as u64);
    assert!(segment.allocated < 1 << 20, "{segment:?}");

    // Two full-size frames with previews, every answer held: the pages
    // written are those of the answers, within the budget's "in use".
    let c = client(&prefix);
    let options = SubmitOptions {
        preview: Some(2),
        ..SubmitOptions::default()
    };
    let pending = [
        submit(&c, 512, 256, &options),
        submit(&c, 512, 256, &options),
    ];
    let mut held = Vec::new();
    for p in &pending {
        for _ in 0..2 {
            held.push(
                p.next(WAIT)
                    .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text())),
            );
        }
    }
    let now = data(&prefix_files(&prefix));
    let seg = now
        .iter()
        .find(|f| f.path == segment.path)
        .expect("the daemon's segment still there");
    println!(
        "with 4 answers held: daemon segment allocated {} bytes",
        seg.allocated
    );
    assert_eq!(seg.size, segment.size, "the segment was resized");
    let response = budget.max_response_bytes as u64;
    assert!(seg.allocated >= 2 * response, "{seg:?}");
    assert!(
        seg.allocated <= budget.server_touched_bytes as u64,
        "{seg:?}"
    );
    // A client's segment starts at 5 chunks of its initial request size
    // (4 MiB in s2m2-client) and grows by powers of two for larger frames.
    let request_chunk = |n: usize| {
        s2m2_daemon::shm::segment_chunk_bytes(
            size_of::<iceoryx2::service::header::request_response::RequestHeader>(),
            s2m2_schemas::REQUEST_HEADER_SIZE,
            s2m2_schemas::PAYLOAD_ALIGNMENT,
            n,
        ) as u64
    };
    let client_bound = (budget.request_apparent_bytes_per_client as u64)
        .max(5 * request_chunk(4 << 20) + 63)
        + 64 * 1024;
    for f in now
        .iter()
        .filter(|f| !at_start.iter().any(|s| s.path == f.path))
    {
        println!(
            "client segment {}: apparent {} bytes, allocated {} bytes",
            f.path.display(),
            f.size,
            f.allocated
        );
        assert!(f.size <= client_bound, "{f:?} against {client_bound}");
        assert!(
            f.allocated <= 5 * (budget.max_request_bytes as u64 + 4096),
            "{f:?}"
        );
    }
    drop(held);
}
