//! The depth service as real processes: `s2m2d` plus clients (this test
//! process, `s2m2 infer`, and the `s2m2-test-peer` helper), each test in its
//! own iceoryx2 prefix, cleaned up afterwards.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use s2m2_client::{Client, SubmitOptions, WaitError};
use s2m2_schemas::{
    Outputs, PROTOCOL_MAGIC, PROTOCOL_VERSION, PixelFormat, Reason, RequestHeader, Stage, Status,
    StatusReport,
};
use s2m2_tests::daemon::{
    Daemon, EngineHold, client, collect_lines, held_daemon, leftover_shm_files, status, textured,
    tiny_checkpoint, unique_prefix, wait_for_status, wait_until,
};
use s2m2_tests::s2m2_bin;

const PEER: &str = env!("CARGO_BIN_EXE_s2m2-test-peer");
const WAIT: Duration = Duration::from_secs(60);

fn tmp(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("daemon-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

fn write_ppm(path: &Path, w: usize, h: usize, rgb: &[u8]) {
    let mut bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
    bytes.extend_from_slice(rgb);
    std::fs::write(path, bytes).expect("write ppm");
}

#[test]
fn three_clients_at_once_match_an_in_process_run_bit_for_bit() {
    let prefix = unique_prefix("three");
    let daemon = Daemon::start(&prefix, &[]);
    let dir = tmp("three");
    let (w, h) = (150, 90);
    let (l, r) = (dir.join("l.ppm"), dir.join("r.ppm"));
    write_ppm(&l, w, h, &textured(w, h, 5));
    write_ppm(&r, w, h, &textured(w, h, 0));
    let infer = |out: &Path, extra: &[&str]| {
        let mut c = Command::new(s2m2_bin());
        c.args(["infer", "--left"])
            .arg(&l)
            .arg("--right")
            .arg(&r)
            .arg("--out-disparity")
            .arg(out.join("d.pfm"));
        c.arg("--out-confidence")
            .arg(out.join("c.pfm"))
            .arg("--out-occlusion")
            .arg(out.join("o.pfm"));
        c.args(extra).stdout(Stdio::null()).stderr(Stdio::piped());
        c
    };
    let local = dir.join("local");
    std::fs::create_dir_all(&local).expect("dir");
    let out = infer(
        &local,
        &["--local", "--model", &tiny_checkpoint().to_string_lossy()],
    )
    .output()
    .expect("local run");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let children: Vec<_> = (0..3)
        .map(|i| {
            let d = dir.join(format!("client{i}"));
            std::fs::create_dir_all(&d).expect("dir");
            (
                d.clone(),
                infer(&d, &["--ipc-prefix", &prefix])
                    .spawn()
                    .expect("client starts"),
            )
        })
        .collect();
    for (d, child) in children {
        let out = child.wait_with_output().expect("client ends");
        assert!(
            out.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&out.stderr),
            daemon.log_text()
        );
        for f in ["d.pfm", "c.pfm", "o.pfm"] {
            let a = std::fs::read(local.join(f)).expect("local map");
            let b = std::fs::read(d.join(f)).expect("daemon map");
            assert!(a.len() > w * h * 4, "{f} too short");
            assert!(
                a == b,
                "{f} of {} differs from the in-process run",
                d.display()
            );
        }
    }
    let s = answered(&prefix, 3);
    assert_eq!(s.totals.received, s.totals.accounted());
}

/// The mapping of `/proc/<pid>/maps` that contains `addr..addr+len`: its file.
fn mapping_file(pid: &str, addr: usize, len: usize) -> Option<String> {
    let maps = std::fs::read_to_string(format!("/proc/{pid}/maps")).ok()?;
    maps.lines().find_map(|line| {
        let mut parts = line.split_whitespace();
        let (lo, hi) = parts.next()?.split_once('-')?;
        let (lo, hi) = (
            usize::from_str_radix(lo, 16).ok()?,
            usize::from_str_radix(hi, 16).ok()?,
        );
        let path = parts.nth(4)?;
        (lo <= addr && addr + len <= hi).then(|| path.to_owned())
    })
}

/// `0x<hex>+<len>` after `key=` in a log line.
fn logged_span(line: &str, key: &str) -> Option<(usize, usize)> {
    let rest = &line[line.find(&format!("{key}="))? + key.len() + 1..];
    let span = rest.split_whitespace().next()?;
    let (addr, len) = span.trim_start_matches("0x").split_once('+')?;
    Some((usize::from_str_radix(addr, 16).ok()?, len.parse().ok()?))
}

#[test]
fn pixels_are_read_and_results_written_in_place_in_shared_memory() {
    let prefix = unique_prefix("zerocopy");
    let daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    let (w, h) = (128u32, 64u32);
    let mut frame = c.loan_frame(w, h, PixelFormat::Rgb8).expect("loan");
    let (l, r) = frame.images_mut();
    l.copy_from_slice(&textured(w as usize, h as usize, 4));
    r.copy_from_slice(&textured(w as usize, h as usize, 0));
    let (req_addr, req_len) = frame.payload_span();
    let request_id = frame.request_id();
    let request_file = mapping_file("self", req_addr, req_len).expect("request payload is mapped");
    assert!(
        request_file.starts_with(&format!("/dev/shm/{prefix}")),
        "request lies in {request_file}"
    );

    let result = frame
        .submit(&SubmitOptions::default())
        .expect("submit")
        .wait(WAIT)
        .expect("result");
    let (resp_addr, resp_len) = result.payload_span();
    let response_file =
        mapping_file("self", resp_addr, resp_len).expect("response payload is mapped");
    assert!(
        response_file.starts_with(&format!("/dev/shm/{prefix}")),
        "response lies in {response_file}"
    );
    assert_ne!(request_file, response_file);
    // The planes are views into that same mapping.
    let disparity = result.disparity().expect("disparity plane");
    let d_addr = disparity.as_ptr() as usize;
    assert!(d_addr >= resp_addr && d_addr + disparity.len() * 4 <= resp_addr + resp_len);
    assert_eq!(
        result
            .view(s2m2_schemas::Plane::Occlusion)
            .expect("view")
            .dim(),
        (h as usize, w as usize)
    );

    // Daemon side: the engine read the request and wrote the response where
    // the same two files are mapped in the daemon's address space.
    let log = daemon.log_text();
    let line = log
        .lines()
        .find(|l| l.contains("engine start") && l.contains(&format!("request={request_id} ")))
        .unwrap_or_else(|| panic!("no engine start line for request {request_id}:\n{log}"));
    let (dreq, dreq_len) = logged_span(line, "request_payload").expect("request span logged");
    let (dresp, dresp_len) = logged_span(line, "response_payload").expect("response span logged");
    assert_eq!((dreq_len, dresp_len), (req_len, resp_len));
    let pid = daemon.pid().to_string();
    assert_eq!(
        mapping_file(&pid, dreq, dreq_len).as_deref(),
        Some(request_file.as_str())
    );
    assert_eq!(
        mapping_file(&pid, dresp, dresp_len).as_deref(),
        Some(response_file.as_str())
    );
}

#[test]
fn malformed_requests_get_their_reason_and_the_daemon_keeps_serving() {
    let prefix = unique_prefix("malformed");
    let daemon = Daemon::start(&prefix, &["--max-frame", "128x96"]);
    let c = client(&prefix);
    let (w, h) = (64u32, 32u32);
    let image = (w * h * 3) as usize;
    let good = RequestHeader {
        width: w,
        height: h,
        row_stride: w * 3,
        pixel_format: PixelFormat::Rgb8 as u16,
        left_offset: 0,
        right_offset: image as u64,
        ..RequestHeader::default()
    };
    let cases: Vec<(&str, usize, RequestHeader, Reason)> = vec![
        (
            "wrong magic",
            2 * image,
            RequestHeader {
                magic: PROTOCOL_MAGIC ^ 1,
                ..good
            },
            Reason::BadMagic,
        ),
        (
            "wrong version",
            2 * image,
            RequestHeader {
                version: PROTOCOL_VERSION + 1,
                ..good
            },
            Reason::BadVersion,
        ),
        (
            "zero width",
            2 * image,
            RequestHeader { width: 0, ..good },
            Reason::ZeroSize,
        ),
        (
            "zero height",
            2 * image,
            RequestHeader { height: 0, ..good },
            Reason::ZeroSize,
        ),
        (
            "stride smaller than a row",
            2 * image,
            RequestHeader {
                row_stride: w * 3 - 1,
                ..good
            },
            Reason::StrideTooSmall,
        ),
        (
            "offset past the payload",
            2 * image,
            RequestHeader {
                right_offset: 2 * image as u64,
                ..good
            },
            Reason::OffsetOutOfRange,
        ),
        (
            "overlapping images",
            2 * image,
            RequestHeader {
                right_offset: 30,
                ..good
            },
            Reason::ImagesOverlap,
        ),
        (
            "payload shorter than the header says",
            2 * image - 1,
            good,
            Reason::PayloadTooShort,
        ),
        (
            "unknown pixel format",
            2 * image,
            RequestHeader {
                pixel_format: 99,
                ..good
            },
            Reason::UnknownPixelFormat,
        ),
        (
            "frame larger than the maximum",
            2 * 200 * 32 * 3,
            RequestHeader {
                width: 200,
                row_stride: 600,
                right_offset: 200 * 32 * 3,
                ..good
            },
            Reason::FrameTooLarge,
        ),
        (
            "bad iterations",
            2 * image,
            RequestHeader {
                refinement_iterations: 7,
                ..good
            },
            Reason::BadOptions,
        ),
    ];
    for (what, len, header, reason) in cases {
        let mut frame = c.loan_custom(len).expect("loan");
        let id = frame.request_id();
        *frame.header_mut() = RequestHeader {
            request_id: id,
            ..header
        };
        match frame.send().expect("send").wait(WAIT) {
            Err(WaitError::Rejected {
                request_id,
                status,
                reason: got,
            }) => {
                assert_eq!(request_id, id, "{what}");
                assert_eq!(status, Status::InvalidRequest, "{what}");
                assert_eq!(got, Some(reason), "{what}");
            }
            other => panic!("{what}: expected a rejection, got {other:?}"),
        }
    }
    // Still serving, and the valid version of the same request works.
    let mut frame = c.loan_custom(2 * image).expect("loan");
    let id = frame.request_id();
    *frame.header_mut() = RequestHeader {
        request_id: id,
        ..good
    };
    frame
        .payload_mut()
        .iter_mut()
        .enumerate()
        .for_each(|(i, b)| *b = (i * 13 % 255) as u8);
    let result = frame
        .send()
        .expect("send")
        .wait(WAIT)
        .expect("valid request answered");
    assert_eq!(result.header().status(), Ok(Status::Ok));
    assert_eq!((result.width(), result.height()), (w as usize, h as usize));
    assert!(
        result
            .disparity()
            .expect("plane")
            .iter()
            .all(|v| v.is_finite())
    );
    // The daemon counts an answer once it is sent, and republishes the
    // status after: wait for that report rather than read the one before.
    let s = answered(&prefix, 1);
    assert_eq!(
        s.totals.invalid,
        11,
        "{:?}\n{}",
        s.totals,
        daemon.log_text()
    );
    assert_eq!(s.totals.received, 12, "{:?}", s.totals);
}

/// The status once the daemon has counted `n` answers: it counts an answer
/// after sending it and republishes after that, so a report read right
/// after receiving the answer may be the one before.
fn answered(prefix: &str, n: u64) -> s2m2_schemas::StatusReport {
    let s = wait_for_status(prefix, WAIT, &format!("{n} answers counted"), |s| {
        s.totals.answered >= n
    });
    assert_eq!(s.totals.answered, n, "{:?}", s.totals);
    s
}

fn pair(w: u32, h: u32) -> (Vec<u8>, Vec<u8>) {
    (
        textured(w as usize, h as usize, 4),
        textured(w as usize, h as usize, 0),
    )
}

/// Client `a` occupies the engine (held); client `b` then sends two small
/// frames into its one-deep lane; then the engine is released.
fn overload(policy: &str) -> (Vec<Result<Status, WaitError>>, StatusReport) {
    let prefix = unique_prefix(&format!("overload_{policy}"));
    // Whole frames one at a time, so that b's frames wait in its lane.
    let (_daemon, hold) = held_daemon(
        &prefix,
        &[
            "--lane-depth",
            "1",
            "--queue-policy",
            policy,
            "--preemption",
            "off",
        ],
    );
    let (a, b) = (client(&prefix), client(&prefix));
    let results = overload_with(&prefix, &hold, &a, &b);
    wait_for_status(&prefix, WAIT, "nothing pending", |s| s.totals.pending == 0);
    (results, status(&prefix))
}

/// Holds the engine, submits a frame from `a` and waits until that request
/// has the engine (it then waits for [`EngineHold::release`]).
fn occupy_engine<'c>(prefix: &str, hold: &EngineHold, a: &'c Client) -> s2m2_client::Pending<'c> {
    hold.hold();
    let busy = submit_small(a, &SubmitOptions::default());
    let id = busy.request_id();
    wait_for_status(prefix, WAIT, "the first request holds the engine", |s| {
        s.engine_busy
            && s.in_progress
                .iter()
                .any(|p| p.request_id == id && p.running && p.units_done == 0)
    });
    busy
}

/// Submits a 64x32 frame.
fn submit_small<'c>(c: &'c Client, options: &SubmitOptions) -> s2m2_client::Pending<'c> {
    let (l, r) = pair(64, 32);
    c.submit_copy(&l, &r, 64, 32, PixelFormat::Rgb8, options)
        .expect("submit")
}

fn overload_with(
    prefix: &str,
    hold: &EngineHold,
    a: &Client,
    b: &Client,
) -> Vec<Result<Status, WaitError>> {
    let busy = occupy_engine(prefix, hold, a);
    let first = submit_small(b, &SubmitOptions::default());
    let second = submit_small(b, &SubmitOptions::default());
    // Both of b's frames met the full lane while a's request held the
    // engine: one is settled by the policy, one waits, a's computes.
    let s = wait_for_status(prefix, WAIT, "b's two frames received", |s| {
        s.totals.received == 3
    });
    assert_eq!(s.totals.pending, 2, "{:?}", s.totals);
    assert_eq!(s.totals.dropped + s.totals.rejected, 1, "{:?}", s.totals);
    assert_eq!(s.in_progress.len(), 1, "{:?}", s.in_progress);
    hold.release();
    let outcome = |p: s2m2_client::Pending<'_>| match p.wait(WAIT) {
        Ok(r) => Ok(r.header().status().expect("status")),
        Err(WaitError::Rejected { status, .. }) => Ok(status),
        Err(e) => Err(e),
    };
    vec![outcome(busy), outcome(first), outcome(second)]
}

#[test]
fn overload_latest_drops_the_oldest_waiting_frame() {
    let (results, s) = overload("latest");
    let statuses: Vec<_> = results.into_iter().map(|r| r.expect("answered")).collect();
    assert_eq!(statuses, [Status::Ok, Status::Dropped, Status::Ok]);
    assert_eq!(
        (
            s.totals.received,
            s.totals.answered,
            s.totals.dropped,
            s.totals.rejected
        ),
        (3, 2, 1, 0)
    );
    assert_eq!(s.totals.received, s.totals.accounted());
    let per_client: u64 = s.clients.iter().map(|c| c.counters.received).sum();
    assert_eq!(per_client, 3);
    assert!(
        s.clients
            .iter()
            .any(|c| c.counters.dropped == 1 && c.counters.answered == 1)
    );
}

#[test]
fn overload_reject_refuses_the_new_frame() {
    let (results, s) = overload("reject");
    let statuses: Vec<_> = results.into_iter().map(|r| r.expect("answered")).collect();
    assert_eq!(statuses, [Status::Ok, Status::Ok, Status::Overloaded]);
    assert_eq!(
        (
            s.totals.received,
            s.totals.answered,
            s.totals.dropped,
            s.totals.rejected
        ),
        (3, 2, 0, 1)
    );
    assert_eq!(s.totals.received, s.totals.accounted());
}

/// With one request computing (held) and two queued, `sig` makes the daemon
/// answer the queued ones `shutting-down` while the first still computes,
/// then finish that one and exit 0.
fn a_stop_signal_answers_every_queued_request_and_exits_zero(name: &str, sig: i32) {
    let prefix = unique_prefix(name);
    let (mut daemon, hold) = held_daemon(&prefix, &["--lane-depth", "2", "--preemption", "off"]);
    let (a, b) = (client(&prefix), client(&prefix));
    let busy = occupy_engine(&prefix, &hold, &a);
    let queued: Vec<_> = (0..2)
        .map(|_| submit_small(&b, &SubmitOptions::default()))
        .collect();
    let s = wait_for_status(&prefix, WAIT, "both queued", |s| s.totals.received == 3);
    assert_eq!(s.totals.pending, 3, "{:?}", s.totals);
    daemon.send_signal(sig);
    // The queued ones are answered while the running one is still held.
    for p in queued {
        match p.wait(WAIT) {
            Err(WaitError::Rejected { status, .. }) => assert_eq!(status, Status::ShuttingDown),
            other => panic!("expected shutting-down, got {other:?}"),
        }
    }
    assert!(
        daemon.running(),
        "the daemon exited before its running request finished:\n{}",
        daemon.log_text()
    );
    hold.release();
    assert_eq!(
        busy.wait(WAIT).expect("finished").header().status(),
        Ok(Status::Ok)
    );
    let exit = daemon.wait_exit(WAIT);
    assert!(exit.success(), "exit {exit}:\n{}", daemon.log_text());
    let log = daemon.log_text();
    assert!(
        log.contains("stopped after 3 requests (1 answered") && log.contains("2 shutting down"),
        "{log}"
    );
}

#[test]
fn sigterm_answers_every_queued_request_and_exits_zero() {
    a_stop_signal_answers_every_queued_request_and_exits_zero("sigterm", libc::SIGTERM);
}

#[test]
fn sigint_answers_every_queued_request_and_exits_zero() {
    a_stop_signal_answers_every_queued_request_and_exits_zero("sigint", libc::SIGINT);
}

#[test]
fn kill9_of_a_client_with_requests_in_flight_leaves_the_others_served_and_no_files() {
    let prefix = unique_prefix("killclient");
    let (mut daemon, hold) = held_daemon(&prefix, &["--lane-depth", "2", "--preemption", "off"]);
    // The peer's first request holds the engine, its second waits in its
    // lane: both are in flight when it dies.
    hold.hold();
    let mut peer = Command::new(PEER)
        .args(["hold", &prefix, "2"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("peer starts");
    let lines = collect_lines(&mut peer);
    assert!(
        wait_until(WAIT, || lines
            .lock()
            .expect("lines")
            .iter()
            .any(|l| l == "READY")),
        "{:?}",
        lines.lock()
    );
    // Submitted is not yet received: the daemon may not have taken the two
    // requests off the channel when READY is printed.
    let s = wait_for_status(&prefix, WAIT, "the peer's requests in flight", |s| {
        s.totals.received == 2 && s.in_progress.len() == 1
    });
    assert_eq!(s.totals.pending, 2, "{:?}", s.totals);
    peer.kill().expect("kill -9");
    peer.wait().expect("reaped");
    // The daemon lets go of the dead client's requests before another client
    // connects: iceoryx2 hands a cleaned-up client's connection to the next
    // one, and a request still held on it would read as the newcomer's (a
    // known limit, see daemon/README.md). The one holding the engine stops
    // waiting when it is cut.
    let s = wait_for_status(&prefix, WAIT, "the dead client's requests settled", |s| {
        s.totals.pending == 0
    });
    assert_eq!(s.totals.abandoned, 2, "{:?}", s.totals);
    assert!(s.in_progress.is_empty(), "{:?}", s.in_progress);
    hold.release();

    let c = client(&prefix);
    for _ in 0..3 {
        let result = submit_small(&c, &SubmitOptions::default());
        let answer = result
            .wait(WAIT)
            .unwrap_or_else(|e| panic!("served: {e}\n{}", daemon.log_text()));
        assert_eq!(answer.header().status(), Ok(Status::Ok));
    }
    let s = wait_for_status(&prefix, WAIT, "the dead client no longer listed", |s| {
        s.clients.iter().all(|c| c.connected)
    });
    assert_eq!(s.totals.received, 5);
    assert_eq!((s.totals.answered, s.totals.abandoned), (3, 2));
    assert_eq!(s.totals.received, s.totals.accounted(), "{:?}", s.totals);
    drop(c);
    let exit = daemon.terminate(WAIT);
    assert!(exit.success());
    assert_eq!(
        leftover_shm_files(&prefix),
        Vec::<String>::new(),
        "files left in /dev/shm"
    );
}

#[test]
fn a_running_client_carries_on_after_the_daemon_is_killed_and_restarted() {
    let prefix = unique_prefix("restart");
    let mut daemon = Daemon::start(&prefix, &[]);
    let mut peer = Command::new(PEER)
        .args(["loop", &prefix, "1000000", "1500"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("peer starts");
    let lines = collect_lines(&mut peer);
    let oks = |lines: &Arc<Mutex<Vec<String>>>| {
        lines
            .lock()
            .expect("lines")
            .iter()
            .filter(|l| l.starts_with("ok"))
            .count()
    };
    assert!(wait_until(WAIT, || oks(&lines) >= 2), "{:?}", lines.lock());
    // Killed and reaped: nothing answers the peer any more.
    daemon.kill9();
    // The peer noticed: its latest line is a failed request (with no daemon
    // it only prints failures, so this stays so until the restart).
    assert!(
        wait_until(WAIT, || lines
            .lock()
            .expect("lines")
            .last()
            .is_some_and(|l| l.starts_with("err"))),
        "the client never noticed the daemon was gone: {:?}",
        lines.lock()
    );
    let before = oks(&lines);
    daemon.restart();
    let recovered = wait_until(WAIT, || oks(&lines) >= before + 3);
    let still_running = peer.try_wait().expect("peer state").is_none();
    let _ = peer.kill();
    let _ = peer.wait();
    assert!(still_running, "the client exited: {:?}", lines.lock());
    assert!(
        recovered,
        "no results after the restart: {:?}\n{}",
        lines.lock(),
        daemon.log_text()
    );
}

#[test]
fn the_daemon_refuses_to_start_without_a_loadable_checkpoint() {
    let dir = tmp("nockpt");
    let prefix = unique_prefix("nockpt");
    let missing = dir.join("missing.pth");
    let out = Command::new(s2m2_tests::s2m2d_bin())
        .arg("--checkpoint")
        .arg(&missing)
        .args(["--ipc-prefix", &prefix])
        .output()
        .expect("s2m2d runs");
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("missing.pth"), "{err}");
    let garbage = dir.join("garbage.pth");
    std::fs::write(&garbage, b"not a checkpoint").expect("write");
    let out = Command::new(s2m2_tests::s2m2d_bin())
        .arg("--checkpoint")
        .arg(&garbage)
        .args(["--ipc-prefix", &prefix])
        .output()
        .expect("s2m2d runs");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("garbage.pth"));
}

#[test]
fn responses_carry_the_per_stage_timings_and_the_requested_planes_only() {
    let prefix = unique_prefix("timings");
    let _daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    let opts = SubmitOptions {
        outputs: Outputs::DISPARITY | Outputs::OCCLUSION,
        iterations: Some(1),
        ..SubmitOptions::default()
    };
    let result = submit_small(&c, &opts).wait(WAIT).expect("result");
    let h = result.header();
    assert_eq!((h.model_channels, h.model_blocks), (32, 1));
    assert!(result.confidence().is_none());
    assert!(result.disparity().is_some() && result.occlusion().is_some());
    let t = result.timings();
    for stage in Stage::ALL.into_iter().filter(|s| *s != Stage::Spare) {
        assert!(t.stage(stage) > 0, "{stage} not timed");
    }
    let stages: u64 = t.stages_ns.iter().sum();
    assert!(t.total_ns >= stages + t.upload_ns + t.download_ns);
    assert!(result.round_trip().as_nanos() as u64 >= t.total_ns);
}

fn s2m2(args: &[&str]) -> std::process::Output {
    Command::new(s2m2_bin())
        .args(args)
        .output()
        .expect("s2m2 runs")
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

#[test]
fn cli_status_bench_and_stream_against_a_daemon() {
    let prefix = unique_prefix("cli");
    let _daemon = Daemon::start(&prefix, &[]);

    let out = s2m2(&[
        "bench",
        "--ipc-prefix",
        &prefix,
        "--clients",
        "2",
        "--frames",
        "3",
        "--warmup",
        "1",
        "--size",
        "64x32",
        "--iters",
        "0",
        "--json",
    ]);
    let bench = json_of(&out);
    assert_eq!(bench["answered"], 6);
    assert_eq!(bench["per_client"].as_array().map(Vec::len), Some(2));
    let overall = &bench["overall"];
    for key in [
        "queue",
        "features",
        "local_refinement",
        "daemon_total",
        "daemon_handoff",
        "round_trip",
        "transport_overhead",
    ] {
        assert!(overall[key]["p99_ns"].is_u64(), "{key} missing: {overall}");
    }
    assert!(overall["round_trip"]["max_ns"].as_u64() >= overall["daemon_total"]["max_ns"].as_u64());
    assert!(overall["features"]["p50_ns"].as_u64() > Some(0));

    let text = s2m2(&["status", "--ipc-prefix", &prefix]);
    assert!(text.status.success());
    let text = String::from_utf8_lossy(&text.stdout);
    assert!(
        text.contains("C 32, N 1") && text.contains("total"),
        "{text}"
    );
    let report = json_of(&s2m2(&["status", "--ipc-prefix", &prefix, "--json"]));
    // 2 clients x (1 warm-up + 3 frames).
    assert_eq!(report["totals"]["received"], 8);
    assert_eq!(report["totals"]["answered"], 8);

    let dir = tmp("stream");
    let (l, r) = (dir.join("l"), dir.join("r"));
    for d in [&l, &r] {
        std::fs::create_dir_all(d).expect("dir");
    }
    for i in 0..2 {
        write_ppm(
            &l.join(format!("{i}.ppm")),
            64,
            32,
            &textured(64, 32, 4 + i),
        );
        write_ppm(&r.join(format!("{i}.ppm")), 64, 32, &textured(64, 32, i));
    }
    let stream = json_of(&s2m2(&[
        "stream",
        "--ipc-prefix",
        &prefix,
        "--left-dir",
        &l.to_string_lossy(),
        "--right-dir",
        &r.to_string_lossy(),
        "--fps",
        "50",
        "--loop",
        "--frames",
        "10",
        "--json",
    ]));
    let n = |k: &str| stream[k].as_u64().unwrap_or(u64::MAX);
    assert_eq!(n("sent") + n("skipped"), 10, "{stream}");
    assert_eq!(n("ok") + n("dropped") + n("other"), n("sent"), "{stream}");
    assert!(n("ok") >= 1);
}

#[test]
fn cli_without_a_daemon_says_so() {
    let prefix = unique_prefix("nodaemon");
    let dir = tmp("nodaemon");
    let p = dir.join("x.ppm");
    write_ppm(&p, 8, 8, &[9; 8 * 8 * 3]);
    let path = p.to_string_lossy();
    let out = s2m2(&[
        "infer",
        "--ipc-prefix",
        &prefix,
        "--left",
        &path,
        "--right",
        &path,
        "--out-disparity",
        &dir.join("d.pfm").to_string_lossy(),
    ]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("no s2m2 daemon") && err.contains("--local"),
        "{err}"
    );
    let out = s2m2(&["status", "--ipc-prefix", &prefix, "--timeout", "0.2"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no s2m2 daemon"));
    s2m2_tests::daemon::remove_prefix_files(&prefix);
}

#[test]
fn a_request_past_its_deadline_is_answered_expired_without_computing() {
    let prefix = unique_prefix("deadline");
    let (_daemon, hold) = held_daemon(&prefix, &["--preemption", "off"]);
    let (a, b) = (client(&prefix), client(&prefix));
    let busy = occupy_engine(&prefix, &hold, &a);
    let deadline = Duration::from_millis(1);
    let hurried = SubmitOptions {
        deadline: Some(deadline),
        ..SubmitOptions::default()
    };
    let submitted = std::time::Instant::now();
    let late = submit_small(&b, &hurried);
    let s = wait_for_status(&prefix, WAIT, "the hurried request queued", |s| {
        s.totals.received == 2
    });
    assert_eq!(s.totals.pending, 2, "{:?}", s.totals);
    // Its deadline passes while it waits for the held engine.
    assert!(wait_until(WAIT, || submitted.elapsed() > 2 * deadline));
    hold.release();
    match late.wait(WAIT) {
        Err(WaitError::Rejected { status, .. }) => assert_eq!(status, Status::Expired),
        other => panic!("expected expired, got {other:?}"),
    }
    assert_eq!(
        busy.wait(WAIT)
            .expect("busy one finishes")
            .header()
            .status(),
        Ok(Status::Ok)
    );
    // A generous deadline is met.
    let relaxed = SubmitOptions {
        deadline: Some(Duration::from_secs(60)),
        ..SubmitOptions::default()
    };
    let ok = submit_small(&b, &relaxed).wait(WAIT).expect("in time");
    assert_eq!(ok.header().status(), Ok(Status::Ok));
    let s = answered(&prefix, 2);
    assert_eq!(s.totals.expired, 1);
}

/// The daemon on the wgpu backend (lavapipe in CI, the tiny checkpoint):
/// it serves requests whose maps match an in-process CPU run, names the
/// adapter in every response and in its status. Without an adapter the
/// test says it skipped, except with `CI` set, where it fails.
#[test]
fn the_daemon_serves_on_the_wgpu_backend() {
    if s2m2_core::backend::gpu::list_adapters().is_empty() {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        eprintln!("skipped: no GPU adapter");
        return;
    }
    let prefix = unique_prefix("wgpu");
    let daemon = Daemon::start(&prefix, &["--backend", "wgpu"]);
    let report = status(&prefix);
    assert_eq!(report.backend, "wgpu");
    let adapter = report.adapter.expect("status names the adapter");
    assert!(!adapter.name.is_empty() && !adapter.backend.is_empty());

    // The response's device string may cut a long adapter name: its first
    // characters (however short the name is) must be there.
    let adapter_head: String = adapter.name.chars().take(8).collect();
    let c = client(&prefix);
    let (w, h) = (64usize, 32usize);
    let (l, r) = pair(w as u32, h as u32);
    let opts = SubmitOptions {
        iterations: Some(1),
        ..SubmitOptions::default()
    };
    let model = s2m2_core::Model::load(&tiny_checkpoint()).expect("tiny loads");
    let want = model
        .infer(
            s2m2_core::ImageView::rgb(w, h, &l),
            s2m2_core::ImageView::rgb(w, h, &r),
            &s2m2_core::InferOptions {
                iterations: 1,
                ..s2m2_core::InferOptions::default()
            },
        )
        .expect("cpu run");
    for round in 0..2 {
        let result = c
            .submit_copy(&l, &r, w as u32, h as u32, PixelFormat::Rgb8, &opts)
            .expect("submit")
            .wait(WAIT)
            .unwrap_or_else(|e| panic!("round {round}: {e}\n{}", daemon.log_text()));
        let header = result.header();
        assert_eq!(header.backend, s2m2_schemas::BackendKind::Wgpu as u32);
        assert!(
            header.device().starts_with("wgpu (") && header.device().contains(&adapter_head),
            "device {:?}",
            header.device()
        );
        for (name, got, want) in [
            ("disparity", result.disparity(), &want.disparity),
            ("confidence", result.confidence(), &want.confidence),
            ("occlusion", result.occlusion(), &want.occlusion),
        ] {
            let got = got.expect("plane present");
            assert_eq!(got.len(), want.len());
            let worst = got
                .iter()
                .zip(want)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max);
            // Float32 on both; the GPU sums in another order. This checks
            // agreement within 1e-2 only: the per-stage golden tolerances
            // are the golden tests' (`core/tests/golden.rs`).
            assert!(worst < 1e-2, "round {round}: {name} differs by {worst}");
        }
        let t = result.timings();
        assert!(
            t.stage(Stage::GlobalMatching) > 0,
            "stages timed on the device"
        );
    }
    let after = status(&prefix);
    assert_eq!(after.totals.answered, 2);
    let adapter = after.adapter.expect("adapter");
    assert!(
        adapter.memory_held_bytes > 0
            && adapter.memory_held_bytes <= adapter.memory_high_water_bytes,
        "device memory is counted: {adapter:?}"
    );
}

/// Runs `cmd` to its end, for at most `timeout` (then kills it and fails):
/// its exit status and what it wrote to stderr.
fn run_to_end(
    mut cmd: Command,
    name: &str,
    timeout: Duration,
) -> (std::process::ExitStatus, String) {
    let err = tmp(name).join("stderr");
    let file = std::fs::File::create(&err).expect("stderr file");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(file)
        .spawn()
        .expect("starts");
    let mut exit = None;
    let ended = wait_until(timeout, || {
        exit = child.try_wait().expect("child state");
        exit.is_some()
    });
    if !ended {
        let _ = child.kill();
        let _ = child.wait();
    }
    let text = std::fs::read_to_string(&err).unwrap_or_default();
    match exit {
        Some(status) => (status, text),
        None => panic!("{name} did not end within {timeout:?}:\n{text}"),
    }
}

#[test]
fn the_daemon_prints_the_shared_memory_budget_its_limits_imply() {
    let prefix = unique_prefix("budget");
    let daemon = Daemon::start(
        &prefix,
        &[
            "--max-clients",
            "3",
            "--in-flight-per-client",
            "2",
            "--max-frame",
            "512x256",
        ],
    );
    // daemon/README.md's rules, worked out here: a response is the 64-byte
    // header and three f32 planes, a request two images of at most 4 bytes
    // a pixel; the daemon's segment holds clients x 2 x in flight x 6
    // responses, of which the final answer and the preview (scale 2,
    // 256x128) of every request in flight can be in use; a client's segment
    // 2 x in flight + 1 requests.
    let (clients, in_flight, pixels) = (3usize, 2usize, 512usize * 256);
    let response = 64 + 3 * pixels * 4;
    let preview = 64 + 3 * (pixels / 4) * 4;
    let request = 2 * pixels * 4;
    let mib = |b: usize| b as f64 / (1024.0 * 1024.0);
    let chunks = clients * 2 * in_flight * 6;
    let want = format!(
        "s2m2d: shared memory: responses up to {:.1} MiB: daemon segment {chunks} chunks = {:.0} \
         MiB reserved (sparse), at most {:.0} MiB in use; requests up to {:.1} MiB: {} chunks per \
         client segment",
        mib(response),
        mib(chunks * response),
        mib(clients * in_flight * (response + preview)),
        mib(request),
        2 * in_flight + 1,
    );
    assert_eq!(chunks, 72);
    let log = daemon.log_text();
    assert!(
        log.lines().any(|l| l == want),
        "expected the line\n{want}\nin\n{log}"
    );
    let s = status(&prefix);
    assert_eq!(
        (s.limits.max_response_bytes, s.limits.max_request_bytes),
        (response as u64, request as u64)
    );
}

#[test]
fn a_second_daemon_on_the_same_service_is_refused_and_the_first_keeps_serving() {
    let prefix = unique_prefix("second");
    let daemon = Daemon::start(&prefix, &[]);
    let mut second = Command::new(s2m2_tests::s2m2d_bin());
    second
        .arg("--checkpoint")
        .arg(tiny_checkpoint())
        .args(["--ipc-prefix", &prefix]);
    let (exit, err) = run_to_end(second, "second", WAIT);
    assert_eq!(exit.code(), Some(2), "{err}");
    assert!(err.contains("another s2m2d already serves"), "{err}");
    // The first one is untouched: it answers, and the status is its own.
    let c = client(&prefix);
    let answer = submit_small(&c, &SubmitOptions::default())
        .wait(WAIT)
        .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text()));
    assert_eq!(answer.header().status(), Ok(Status::Ok));
    let s = answered(&prefix, 1);
    assert_eq!(s.daemon_pid, daemon.pid());
    assert_eq!(s.totals.received, 1);
}

#[test]
fn a_client_beyond_max_clients_is_refused_and_the_others_are_served() {
    let prefix = unique_prefix("maxclients");
    let _daemon = Daemon::start(&prefix, &["--max-clients", "2"]);
    let (a, b) = (client(&prefix), client(&prefix));
    let options = s2m2_client::ClientOptions {
        ipc_prefix: prefix.clone(),
        ..s2m2_client::ClientOptions::default()
    };
    match Client::connect(&options) {
        Err(e @ s2m2_client::ConnectError::TooManyClients { .. }) => {
            assert!(e.to_string().contains("admits no more clients"), "{e}");
        }
        other => panic!("a third client connected: {other:?}"),
    }
    for c in [&a, &b] {
        let answer = submit_small(c, &SubmitOptions::default())
            .wait(WAIT)
            .expect("served");
        assert_eq!(answer.header().status(), Ok(Status::Ok));
    }
    // A client that leaves frees its place.
    drop(b);
    let c = Client::connect(&options).expect("a place is free again");
    let answer = submit_small(&c, &SubmitOptions::default())
        .wait(WAIT)
        .expect("served");
    assert_eq!(answer.header().status(), Ok(Status::Ok));
    let s = answered(&prefix, 3);
    assert_eq!(s.totals.received, 3);
}

#[test]
fn a_request_beyond_the_in_flight_limit_is_refused_until_one_is_answered() {
    let prefix = unique_prefix("inflight");
    let (_daemon, hold) = held_daemon(
        &prefix,
        &["--in-flight-per-client", "1", "--preemption", "off"],
    );
    let a = client(&prefix);
    let busy = occupy_engine(&prefix, &hold, &a);
    let (l, r) = pair(64, 32);
    match a.submit_copy(&l, &r, 64, 32, PixelFormat::Rgb8, &SubmitOptions::default()) {
        Err(e @ s2m2_client::SubmitError::TooManyInFlight) => {
            assert!(e.to_string().contains("too many requests in flight"), "{e}");
        }
        other => panic!("a second request went out: {other:?}"),
    }
    // Another client has its own allowance.
    let b = client(&prefix);
    let other = submit_small(&b, &SubmitOptions::default());
    wait_for_status(&prefix, WAIT, "b's request received", |s| {
        s.totals.received == 2
    });
    hold.release();
    assert_eq!(
        busy.wait(WAIT).expect("answered").header().status(),
        Ok(Status::Ok)
    );
    assert_eq!(
        other.wait(WAIT).expect("answered").header().status(),
        Ok(Status::Ok)
    );
    // Answered and let go of: a's allowance is back.
    drop(busy);
    let again = submit_small(&a, &SubmitOptions::default())
        .wait(WAIT)
        .expect("served");
    assert_eq!(again.header().status(), Ok(Status::Ok));
    let s = answered(&prefix, 3);
    // The refused request never reached the daemon.
    assert_eq!(s.totals.received, 3);
}

fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// The three planes of `result` equal `want`'s bit for bit.
fn assert_planes(what: &str, result: &s2m2_client::DepthResult, want: &s2m2_core::DepthMaps) {
    for (name, got, want) in [
        ("disparity", result.disparity(), &want.disparity),
        ("confidence", result.confidence(), &want.confidence),
        ("occlusion", result.occlusion(), &want.occlusion),
    ] {
        let got = got.unwrap_or_else(|| panic!("{what}: no {name} plane"));
        assert!(
            same_bits(got, want),
            "{what}: {name} differs from the in-process run"
        );
    }
}

/// A packed `w` x `h` image in `format`.
fn view(
    w: usize,
    h: usize,
    data: &[u8],
    format: s2m2_core::PixelOrder,
) -> s2m2_core::ImageView<'_> {
    let bytes = match format {
        s2m2_core::PixelOrder::Gray => 1,
        _ => 3,
    };
    s2m2_core::ImageView {
        width: w,
        height: h,
        row_stride: w * bytes,
        format,
        data,
    }
}

#[test]
fn gray_bgr_and_strided_frames_through_shared_memory_match_in_process_runs() {
    use s2m2_core::{ImageView, InferOptions, PixelOrder};
    let prefix = unique_prefix("formats");
    let daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    let (w, h) = (72usize, 40usize);
    let (l, r) = pair(w as u32, h as u32);
    let model = s2m2_core::Model::load(&tiny_checkpoint()).expect("tiny loads");

    let local = |left: ImageView<'_>, right: ImageView<'_>| {
        model
            .infer(left, right, &InferOptions::default())
            .expect("in-process run")
    };
    let served = |what: &str, p: Result<s2m2_client::Pending<'_>, s2m2_client::SubmitError>| {
        let result = p
            .unwrap_or_else(|e| panic!("{what}: submit: {e}"))
            .wait(WAIT)
            .unwrap_or_else(|e| panic!("{what}: {e}\n{}", daemon.log_text()));
        assert_eq!(result.header().status(), Ok(Status::Ok), "{what}");
        assert_eq!((result.width(), result.height()), (w, h), "{what}");
        result
    };
    let (wu, hu) = (w as u32, h as u32);
    let opts = SubmitOptions::default();

    let rgb_want = local(
        view(w, h, &l, PixelOrder::Rgb),
        view(w, h, &r, PixelOrder::Rgb),
    );
    let rgb = served(
        "rgb",
        c.submit_copy(&l, &r, wu, hu, PixelFormat::Rgb8, &opts),
    );
    assert_planes("rgb", &rgb, &rgb_want);

    // BGR: the same pixels with the channels in the other order give the
    // same maps.
    let swap = |v: &[u8]| -> Vec<u8> { v.chunks(3).flat_map(|p| [p[2], p[1], p[0]]).collect() };
    let (lb, rb) = (swap(&l), swap(&r));
    let bgr = served(
        "bgr",
        c.submit_copy(&lb, &rb, wu, hu, PixelFormat::Bgr8, &opts),
    );
    assert_planes("bgr", &bgr, &rgb_want);
    assert_planes(
        "bgr in process",
        &bgr,
        &local(
            view(w, h, &lb, PixelOrder::Bgr),
            view(w, h, &rb, PixelOrder::Bgr),
        ),
    );

    // Gray: one byte a pixel.
    let grey = |v: &[u8]| -> Vec<u8> {
        v.chunks(3)
            .map(|p| ((u32::from(p[0]) * 2 + u32::from(p[1]) * 5 + u32::from(p[2])) / 8) as u8)
            .collect()
    };
    let (lg, rg) = (grey(&l), grey(&r));
    let gray_want = local(
        view(w, h, &lg, PixelOrder::Gray),
        view(w, h, &rg, PixelOrder::Gray),
    );
    let gray = served(
        "gray",
        c.submit_copy(&lg, &rg, wu, hu, PixelFormat::Gray8, &opts),
    );
    assert_planes("gray", &gray, &gray_want);
    assert!(
        !same_bits(gray.disparity().expect("plane"), &rgb_want.disparity),
        "gray and colour inputs gave the same disparity: the format was not used"
    );

    // Padded rows (garbage in the padding), the right image first and at
    // an odd offset: the same maps as the packed frames.
    for (what, format, bpp, left, right, want) in [
        ("strided rgb", PixelFormat::Rgb8, 3, &l, &r, &rgb_want),
        ("strided gray", PixelFormat::Gray8, 1, &lg, &rg, &gray_want),
    ] {
        let stride = w * bpp + 13;
        let image = stride * h;
        let (right_at, left_at) = (0usize, image + 5);
        let mut frame = c.loan_custom(left_at + image).expect("loan");
        let id = frame.request_id();
        *frame.header_mut() = RequestHeader {
            request_id: id,
            width: wu,
            height: hu,
            row_stride: stride as u32,
            pixel_format: format as u16,
            left_offset: left_at as u64,
            right_offset: right_at as u64,
            ..RequestHeader::default()
        };
        let payload = frame.payload_mut();
        payload.fill(0xA5);
        for y in 0..h {
            let row = y * w * bpp..(y + 1) * w * bpp;
            payload[left_at + y * stride..][..w * bpp].copy_from_slice(&left[row.clone()]);
            payload[right_at + y * stride..][..w * bpp].copy_from_slice(&right[row]);
        }
        let result = served(what, frame.submit(&opts));
        assert_planes(what, &result, want);
    }
    let s = answered(&prefix, 5);
    assert_eq!(s.totals.received, 5);
}

/// `f16 = true` in the daemon: on an adapter with `SHADER_F16` its answers
/// are the in-process f16 run's (and not the float32 one's); on one
/// without, the daemon refuses to start naming the reason. Without an
/// adapter: skipped (see `gpu_adapter_present_or_allowed`).
#[test]
fn the_daemon_computes_in_half_precision_with_f16() {
    let adapters = s2m2_core::backend::gpu::list_adapters();
    let Some(first) = adapters.first() else {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        eprintln!("skipped: no GPU adapter");
        return;
    };
    let prefix = unique_prefix("f16");
    if !first.shader_f16 {
        let mut cmd = Command::new(s2m2_tests::s2m2d_bin());
        cmd.arg("--checkpoint").arg(tiny_checkpoint()).args([
            "--ipc-prefix",
            &prefix,
            "--backend",
            "wgpu",
            "--f16",
        ]);
        let (exit, err) = run_to_end(cmd, "f16", WAIT);
        assert_eq!(exit.code(), Some(2), "{err}");
        assert!(err.contains("SHADER_F16"), "{err}");
        s2m2_tests::daemon::remove_prefix_files(&prefix);
        return;
    }
    let adapter = first.name.clone();
    let daemon = Daemon::start(
        &prefix,
        &["--backend", "wgpu", "--adapter", &adapter, "--f16"],
    );
    let (w, h) = (64usize, 32usize);
    let (l, r) = pair(w as u32, h as u32);
    let opts = s2m2_core::InferOptions {
        iterations: 1,
        ..s2m2_core::InferOptions::default()
    };
    let on_gpu = |f16: bool| {
        let request = s2m2_core::BackendRequest {
            choice: s2m2_core::BackendChoice::Wgpu,
            adapter: Some(adapter.clone()),
            f16,
        };
        let (model, _) = s2m2_core::AnyModel::load(&tiny_checkpoint(), &request, &mut |_| {})
            .expect("loads on the GPU");
        model
            .infer(
                s2m2_core::ImageView::rgb(w, h, &l),
                s2m2_core::ImageView::rgb(w, h, &r),
                &opts,
            )
            .expect("in-process run")
    };
    let (half, single) = (on_gpu(true), on_gpu(false));
    assert!(
        !same_bits(&half.disparity, &single.disparity),
        "f16 and f32 runs agree bit for bit: half precision had no effect"
    );
    let c = client(&prefix);
    let result = c
        .submit_copy(
            &l,
            &r,
            w as u32,
            h as u32,
            PixelFormat::Rgb8,
            &SubmitOptions {
                iterations: Some(1),
                ..SubmitOptions::default()
            },
        )
        .expect("submit")
        .wait(WAIT)
        .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text()));
    assert_eq!(result.header().status(), Ok(Status::Ok));
    assert_planes("f16 daemon", &result, &half);
}
