//! Across hosts, on loopback: the daemon, its Zenoh bridge (`s2m2-bridge`)
//! and remote peers as real processes and sessions on 127.0.0.1 only, with
//! multicast scouting off. A remote answer equals the local one; malformed
//! remote requests get the local refusals; a remote subscriber receives
//! the stream's results; a remote peer that dies mid-request leaves the
//! daemon and the bridge serving.
//!
//! Every test synchronises on answers, status counters, the engine hold and
//! the bridge's ready line, never on how long something takes.

use std::process::{Command, Stdio};
use std::time::Duration;

use s2m2_client::{
    Answer, Client, ClientOptions, DepthResult, DepthSubscriber, RemoteClient,
    RemoteDepthSubscriber, RemoteOptions, StreamPublisher, SubmitOptions, WaitError,
};
use s2m2_schemas::{PixelFormat, PlaneEncoding, Reason, RequestHeader, Status};
use s2m2_tests::bridge::Bridge;
use s2m2_tests::daemon::{
    Daemon, EngineHold, collect_lines, textured, unique_prefix, wait_for_status, wait_until,
};

const WAIT: Duration = Duration::from_secs(300);
const W: u32 = 96;
const H: u32 = 64;
const PEER: &str = env!("CARGO_BIN_EXE_s2m2-test-peer");

fn local(prefix: &str) -> Client {
    Client::connect(&ClientOptions {
        ipc_prefix: prefix.to_owned(),
        ..ClientOptions::default()
    })
    .expect("local client")
}

fn remote(bridge: &Bridge, encoding: PlaneEncoding) -> RemoteClient {
    RemoteClient::connect(&RemoteOptions {
        encoding,
        connect_timeout: WAIT,
        ..RemoteOptions::new(&bridge.endpoint)
    })
    .expect("remote client")
}

fn pair(k: u32) -> (Vec<u8>, Vec<u8>) {
    let (w, h) = (W as usize, H as usize);
    (textured(w, h, 6 + k as usize), textured(w, h, k as usize))
}

fn planes(r: &DepthResult) -> [Vec<f32>; 3] {
    let get = |p: Option<&[f32]>| p.expect("plane").to_vec();
    [get(r.disparity()), get(r.confidence()), get(r.occlusion())]
}

#[test]
fn a_remote_answer_equals_the_local_one_and_f16_keeps_its_bound() {
    let prefix = unique_prefix("rm-same");
    let _daemon = Daemon::start_classical(&prefix, &[]);
    let bridge = Bridge::start(&prefix, &[]);
    let (l, r) = pair(0);
    let opts = SubmitOptions::default();

    let here = local(&prefix)
        .submit_copy(&l, &r, W, H, PixelFormat::Rgb8, &opts)
        .expect("local submit")
        .wait(WAIT)
        .expect("local answer");
    let exact = remote(&bridge, PlaneEncoding::F32);
    let there = exact
        .submit_copy(&l, &r, W, H, PixelFormat::Rgb8, &opts)
        .expect("remote submit")
        .wait(WAIT)
        .expect("remote answer");
    assert_eq!(
        there.fingerprint(),
        here.fingerprint(),
        "bit-identical planes"
    );
    assert_eq!((there.width(), there.height()), (W as usize, H as usize));
    assert_eq!(there.engine(), here.engine());
    assert!(there.stream_stamp().is_none());

    // Half floats: within the documented bound of the exact answer.
    let half = remote(&bridge, PlaneEncoding::F16)
        .submit_copy(&l, &r, W, H, PixelFormat::Rgb8, &opts)
        .expect("remote submit")
        .wait(WAIT)
        .expect("remote f16 answer");
    let (a, b) = (planes(&here), planes(&half));
    let mut changed = 0;
    for (k, (x, y)) in a.iter().zip(&b).enumerate() {
        for (u, v) in x.iter().zip(y) {
            let bound = if k == 0 {
                u.abs() * 2f32.powi(-11)
            } else {
                2f32.powi(-12)
            };
            assert!((u - v).abs() <= bound, "plane {k}: {u} came back as {v}");
            changed += usize::from(u != v);
        }
    }
    assert!(changed > 0, "f16 planes travelled as f32");

    // A preview comes first, then the final answer, as locally.
    let p = exact
        .submit_copy(
            &l,
            &r,
            W,
            H,
            PixelFormat::Rgb8,
            &SubmitOptions {
                preview: Some(2),
                ..SubmitOptions::default()
            },
        )
        .expect("remote submit");
    match p.next(WAIT).expect("first answer") {
        Answer::Preview(pr) => {
            assert_eq!((pr.width(), pr.height(), pr.scale()), (48, 32, 2));
        }
        Answer::Final(_) => panic!("the final answer came before the preview"),
    }
    let fin = p.wait(WAIT).expect("final answer");
    assert_eq!(fin.fingerprint(), here.fingerprint());
    assert!(matches!(p.next(WAIT), Err(WaitError::Finished { .. })));
}

/// A valid packed header for the test pair.
fn good_header() -> (RequestHeader, Vec<u8>) {
    let (l, r) = pair(0);
    let right = (l.len()).next_multiple_of(64);
    let mut payload = vec![0u8; right + r.len()];
    payload[..l.len()].copy_from_slice(&l);
    payload[right..].copy_from_slice(&r);
    let h = RequestHeader {
        width: W,
        height: H,
        row_stride: W * 3,
        pixel_format: PixelFormat::Rgb8 as u16,
        left_offset: 0,
        right_offset: right as u64,
        ..RequestHeader::default()
    };
    (h, payload)
}

fn refusal<T: std::fmt::Debug>(r: Result<T, WaitError>) -> (Status, Option<Reason>) {
    match r {
        Err(WaitError::Rejected { status, reason, .. }) => (status, reason),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn malformed_remote_requests_get_the_local_refusals() {
    let prefix = unique_prefix("rm-bad");
    let _daemon = Daemon::start_classical(&prefix, &[]);
    let bridge = Bridge::start(&prefix, &["--max-request-bytes", "100000"]);
    let here = local(&prefix);
    let there = remote(&bridge, PlaneEncoding::F32);
    let (good, payload) = good_header();
    let len = payload.len() as u64;
    type Edit = fn(&mut RequestHeader, u64);
    let cases: [(Reason, Edit); 10] = [
        (Reason::BadMagic, |h, _| h.magic ^= 1),
        (Reason::BadVersion, |h, _| h.version = 99),
        (Reason::ZeroSize, |h, _| h.width = 0),
        (Reason::UnknownPixelFormat, |h, _| h.pixel_format = 77),
        (Reason::StrideTooSmall, |h, _| h.row_stride = 10),
        (Reason::OffsetOutOfRange, |h, len| h.right_offset = len + 10),
        (Reason::PayloadTooShort, |h, _| h.height = H + 1),
        (Reason::ImagesOverlap, |h, _| h.right_offset = 0),
        (Reason::BadOptions, |h, _| h.outputs = 0x80),
        (Reason::UnknownEngine, |h, _| h.engine = 9),
    ];
    for (reason, edit) in cases {
        let mut h = good;
        h.outputs = s2m2_schemas::Outputs::ALL.bits();
        h.refinement_iterations = s2m2_schemas::ITERATIONS_SERVER_DEFAULT;
        edit(&mut h, len);

        let mut frame = here.loan_custom(payload.len()).expect("loan");
        frame.payload_mut().copy_from_slice(&payload);
        let id = frame.request_id();
        *frame.header_mut() = RequestHeader {
            request_id: id,
            ..h
        };
        let local = refusal(frame.send().expect("send").wait(WAIT));

        let remote = refusal(there.send(&h, &payload).expect("remote send").wait(WAIT));
        assert_eq!(
            local,
            (Status::InvalidRequest, Some(reason)),
            "local, {reason}"
        );
        assert_eq!(remote, local, "remote and local refusals of {reason}");
    }

    // Larger than the bridge accepts: refused there, as the daemon refuses
    // frames above its limits.
    let (big_w, big_h) = (200u32, 100u32);
    let img = vec![7u8; (big_w * big_h * 3) as usize];
    let too_big = there
        .submit_copy(
            &img,
            &img,
            big_w,
            big_h,
            PixelFormat::Rgb8,
            &SubmitOptions::default(),
        )
        .expect("remote submit")
        .wait(WAIT);
    assert_eq!(
        refusal(too_big),
        (Status::InvalidRequest, Some(Reason::FrameTooLarge))
    );

    // Bytes that are no request at all get an error reply, and the bridge
    // goes on serving.
    let raw = raw_session(&bridge.endpoint);
    let replies = {
        use zenoh::Wait;
        raw.get(s2m2_schemas::remote_infer_key(
            s2m2_schemas::DEFAULT_SERVICE_BASE,
        ))
        .payload(b"not an s2m2 request".to_vec())
        .timeout(WAIT)
        .wait()
        .expect("raw query")
    };
    let reply = replies.recv().expect("a reply to garbage");
    let err = reply.result().expect_err("garbage is refused");
    let text = String::from_utf8_lossy(&err.payload().to_bytes()).into_owned();
    assert!(text.contains("shorter than"), "{text}");
    let (l, r) = pair(1);
    there
        .submit_copy(&l, &r, W, H, PixelFormat::Rgb8, &SubmitOptions::default())
        .expect("remote submit")
        .wait(WAIT)
        .expect("served after the garbage");
}

fn raw_session(endpoint: &str) -> zenoh::Session {
    use zenoh::Wait;
    let mut config = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_owned()),
        ("connect/endpoints", format!("[\"{endpoint}\"]")),
        ("listen/endpoints", "[]".to_owned()),
        ("scouting/multicast/enabled", "false".to_owned()),
    ] {
        config.insert_json5(k, &v).expect("zenoh config");
    }
    let session = zenoh::open(config).wait().expect("zenoh session");
    // Wait for the bridge's token, as the client library does.
    let key = s2m2_schemas::remote_bridge_key(s2m2_schemas::DEFAULT_SERVICE_BASE);
    assert!(
        wait_until(WAIT, || session
            .liveliness()
            .get(&key)
            .timeout(Duration::from_secs(5))
            .wait()
            .is_ok_and(|r| r.recv().is_ok())),
        "the bridge's liveliness token never showed"
    );
    session
}

/// A config file serving stream `cam`.
fn stream_config(prefix: &str) -> String {
    let path = std::env::temp_dir().join(format!("{prefix}streams.toml"));
    std::fs::write(&path, "[[stream]]\nname = \"cam\"\n").expect("config file");
    path.to_string_lossy().into_owned()
}

fn publish(cam: &mut StreamPublisher, k: u32) -> u64 {
    let (l, r) = pair(k);
    let mut frame = cam
        .loan_frame(W, H, PixelFormat::Rgb8)
        .expect("loan a frame");
    let (a, b) = frame.images_mut();
    a.copy_from_slice(&l);
    b.copy_from_slice(&r);
    frame.publish(&SubmitOptions::default()).expect("publish")
}

#[test]
fn a_remote_subscriber_receives_the_streams_results() {
    let prefix = unique_prefix("rm-sub");
    let config = stream_config(&prefix);
    let _daemon = Daemon::start_classical(&prefix, &["--config", &config]);
    // No --stream: the bridge republishes every stream the daemon serves.
    let bridge = Bridge::start(&prefix, &[]);
    let opts = ClientOptions {
        ipc_prefix: prefix.clone(),
        ..ClientOptions::default()
    };
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    let here = DepthSubscriber::open(&opts, "cam").expect("local subscriber");
    let there = RemoteDepthSubscriber::open(
        &RemoteOptions {
            connect_timeout: WAIT,
            ..RemoteOptions::new(&bridge.endpoint)
        },
        "cam",
    )
    .expect("remote subscriber");

    // The subscription takes a moment to reach the bridge: publish frame 0
    // until a result of it arrives remotely.
    let first = loop {
        let seq = publish(&mut cam, 0);
        here.next(WAIT).expect("local result");
        match there.next(Duration::from_millis(500)) {
            Ok(r) => break r,
            Err(WaitError::Timeout(_)) => {
                assert!(seq < 1000, "no remote result after {seq} frames");
            }
            Err(e) => panic!("remote subscriber: {e}"),
        }
    };
    let mut last = first.stream_stamp().expect("stamp").sequence;
    // Skip results of frame 0 still on the way.
    while let Ok(r) = there.next(Duration::ZERO) {
        last = r.stream_stamp().expect("stamp").sequence;
    }

    // In lockstep every frame arrives, with the local planes.
    for k in 1..=5 {
        let seq = publish(&mut cam, k);
        assert!(seq > last);
        let mine = here.next(WAIT).expect("local result");
        let theirs = there.next(WAIT).expect("remote result");
        let stamp = theirs.stream_stamp().expect("remote stamp");
        assert_eq!(stamp.sequence, seq, "frame {k}");
        assert_eq!(theirs.header().request_id, seq);
        assert_eq!(theirs.fingerprint(), mine.fingerprint(), "frame {k}");
        last = seq;
    }

    // A burst: the daemon keeps no backlog (latest-wins) and counts what it
    // dropped; the remote side sees increasing sequence numbers of frames
    // that were sent, the last frame arrives, and every frame the daemon
    // dropped is one of the gaps (a dropped frame is never published).
    let before = lockstep_frame(&here, &mut cam, &there, &mut last);
    let mut sent = Vec::new();
    for k in 0..20 {
        sent.push(publish(&mut cam, 10 + k));
    }
    let final_seq = *sent.last().expect("sent");
    let (mut got, mut gaps, mut dropped) = (0u64, 0u64, before);
    let mut prev = last;
    while prev < final_seq {
        let r = there.next(WAIT).expect("remote burst result");
        let s = r.stream_stamp().expect("stamp");
        assert!(s.sequence > prev, "sequence {} after {prev}", s.sequence);
        assert!(
            sent.contains(&s.sequence),
            "sequence {} was not sent",
            s.sequence
        );
        gaps += s.sequence - prev - 1;
        got += 1;
        dropped = s.dropped_total;
        prev = s.sequence;
    }
    assert!(got >= 1);
    assert!(
        dropped - before <= gaps,
        "the daemon dropped {} of the burst, but only {gaps} are missing",
        dropped - before
    );
}

/// Publishes one more frame in lockstep and returns the stream's drops so far.
fn lockstep_frame(
    here: &DepthSubscriber,
    cam: &mut StreamPublisher,
    there: &RemoteDepthSubscriber,
    last: &mut u64,
) -> u64 {
    let seq = publish(cam, 9);
    here.next(WAIT).expect("local result");
    let r = there.next(WAIT).expect("remote result");
    let s = r.stream_stamp().expect("stamp");
    assert_eq!(s.sequence, seq);
    *last = seq;
    s.dropped_total
}

#[test]
fn a_remote_peer_that_dies_mid_request_leaves_the_daemon_serving() {
    let prefix = unique_prefix("rm-die");
    let hold = EngineHold::new(&prefix);
    let hold_args = hold.args();
    let args: Vec<&str> = hold_args.iter().map(String::as_str).collect();
    let _daemon = Daemon::start_classical(&prefix, &args);
    let mut bridge = Bridge::start(&prefix, &[]);
    hold.hold();

    let mut peer = Command::new(PEER)
        .args(["remote-hold", &prefix, &bridge.endpoint])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("peer starts");
    let lines = collect_lines(&mut peer);
    assert!(
        wait_until(WAIT, || lines
            .lock()
            .expect("lines")
            .iter()
            .any(|l| l.starts_with("READY"))),
        "the peer did not send: {:?}",
        lines.lock().expect("lines")
    );
    // The request reached the daemon through the bridge and waits on the hold.
    wait_for_status(&prefix, WAIT, "the remote request is received", |s| {
        s.totals.received >= 1
    });
    peer.kill().expect("kill -9 the peer");
    peer.wait().expect("reap the peer");
    hold.release();
    // The daemon answers the orphan (the bridge's reply goes nowhere) ...
    wait_for_status(&prefix, WAIT, "the orphan is answered", |s| {
        s.totals.answered >= 1
    });
    // ... and both go on serving.
    let (l, r) = pair(2);
    let answer = remote(&bridge, PlaneEncoding::F32)
        .submit_copy(&l, &r, W, H, PixelFormat::Rgb8, &SubmitOptions::default())
        .expect("remote submit")
        .wait(WAIT)
        .expect("served after the peer died");
    assert_eq!(answer.width(), W as usize);
    assert!(
        bridge.running(),
        "the bridge survived:\n{}",
        bridge.log_text()
    );
}

#[test]
fn the_bridge_refuses_to_start_without_an_endpoint() {
    let out = Command::new(s2m2_tests::bridge_bin())
        .output()
        .expect("s2m2-bridge runs");
    assert_eq!(out.status.code(), Some(2));
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("nothing to bridge"), "{text}");
}

/// A textured pair written as PNG files for the command line.
fn write_pair_pngs(dir: &std::path::Path) -> (String, String) {
    use s2m2_core::image_io::{self, RgbImage};
    std::fs::create_dir_all(dir).expect("scratch folder");
    let (l, r) = pair(0);
    let mut paths = Vec::new();
    for (name, data) in [("left.png", l), ("right.png", r)] {
        let path = dir.join(name);
        let img = RgbImage::new(W as usize, H as usize, data).expect("image size");
        image_io::write_rgb_png(&path, &img).expect("write png");
        paths.push(path.to_string_lossy().into_owned());
    }
    (paths.remove(0), paths.remove(0))
}

fn s2m2_cli(prefix: &str, args: &[&str]) -> std::process::Output {
    let out = Command::new(s2m2_tests::s2m2_bin())
        .args(args)
        .env("S2M2_IPC_PREFIX", prefix)
        .output()
        .expect("s2m2 runs");
    assert!(
        out.status.success(),
        "s2m2 {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn s2m2_infer_remote_writes_the_map_the_local_daemon_gives() {
    let prefix = unique_prefix("rm-cli");
    let _daemon = Daemon::start_classical(&prefix, &[]);
    let bridge = Bridge::start(&prefix, &[]);
    let dir = std::env::temp_dir().join(format!("{prefix}cli"));
    let (l, r) = write_pair_pngs(&dir);
    let local_out = dir.join("local.pfm").to_string_lossy().into_owned();
    let remote_out = dir.join("remote.pfm").to_string_lossy().into_owned();
    s2m2_cli(
        &prefix,
        &[
            "infer",
            "--left",
            &l,
            "--right",
            &r,
            "--out-disparity",
            &local_out,
        ],
    );
    let out = s2m2_cli(
        &prefix,
        &[
            "infer",
            "--remote",
            &bridge.endpoint,
            "--left",
            &l,
            "--right",
            &r,
            "--out-disparity",
            &remote_out,
        ],
    );
    let a = std::fs::read(&local_out).expect("local map");
    let b = std::fs::read(&remote_out).expect("remote map");
    assert!(a.len() > (W * H * 4) as usize);
    assert_eq!(a, b, "the remote map differs from the local one");
    assert!(String::from_utf8_lossy(&out.stderr).contains("round trip"));

    // --planes needs --remote; --remote and --local exclude each other.
    let refused = Command::new(s2m2_tests::s2m2_bin())
        .args([
            "infer",
            "--left",
            &l,
            "--right",
            &r,
            "--out-disparity",
            &remote_out,
        ])
        .args(["--planes", "f16"])
        .output()
        .expect("s2m2 runs");
    assert!(!refused.status.success());
    let refused = Command::new(s2m2_tests::s2m2_bin())
        .args([
            "infer",
            "--local",
            "--remote",
            &bridge.endpoint,
            "--left",
            &l,
            "--right",
            &r,
        ])
        .args(["--out-disparity", &remote_out])
        .output()
        .expect("s2m2 runs");
    assert!(!refused.status.success());
    let text = String::from_utf8_lossy(&refused.stderr);
    assert!(text.contains("exclude each other"), "{text}");
}

#[test]
fn s2m2_watch_remote_reports_the_streams_results() {
    let prefix = unique_prefix("rm-watch");
    let config = stream_config(&prefix);
    let _daemon = Daemon::start_classical(&prefix, &["--config", &config]);
    let bridge = Bridge::start(&prefix, &["--stream", "cam", "--stream-encoding", "f16"]);
    let opts = ClientOptions {
        ipc_prefix: prefix.clone(),
        ..ClientOptions::default()
    };
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    let here = DepthSubscriber::open(&opts, "cam").expect("local subscriber");
    let mut watch = Command::new(s2m2_tests::s2m2_bin())
        .args([
            "watch",
            "cam",
            "--remote",
            &bridge.endpoint,
            "--frames",
            "3",
            "--json",
        ])
        .env("S2M2_IPC_PREFIX", &prefix)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("s2m2 watch starts");
    let lines = collect_lines(&mut watch);
    // Publish in lockstep with the local subscriber until the remote
    // watcher has its three results and exits.
    let mut k = 0;
    let status = loop {
        if let Some(status) = watch.try_wait().expect("watch status") {
            break status;
        }
        publish(&mut cam, k);
        here.next(WAIT).expect("local result");
        k += 1;
        assert!(k < 100_000, "s2m2 watch got no three results");
    };
    assert!(status.success(), "{:?}", lines.lock().expect("lines"));
    let lines = lines.lock().expect("lines").clone();
    let results: Vec<serde_json::Value> = lines
        .iter()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|v| v.get("sequence").is_some())
        .collect();
    assert_eq!(results.len(), 3, "{lines:?}");
    for v in &results {
        assert_eq!(v["width"], W);
        assert_eq!(v["engine"], "classical");
    }
    let summary: serde_json::Value =
        serde_json::from_str(lines.last().expect("summary")).expect("json summary");
    assert_eq!(summary["results"], 3);
}
