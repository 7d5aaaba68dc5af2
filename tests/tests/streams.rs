//! Camera streams through the daemon, as real processes: a camera publishes
//! frames on a configured stream, several subscribers read the same depth
//! results (a stalled one slows nobody), and a stream keeps no backlog —
//! while the engine is busy only the newest frame waits, the others count
//! as dropped.
//!
//! Every test synchronises on results, the engine hold and status counters,
//! never on how long a computation takes.

use std::time::Duration;

use s2m2_client::{ClientOptions, DepthResult, DepthSubscriber, StreamPublisher, SubmitOptions};
use s2m2_core::ImageView;
use s2m2_core::sgm::{SgmParams, match_pair};
use s2m2_schemas::{ClientStatus, Engine, PixelFormat, Status, StatusReport};
use s2m2_tests::daemon::{
    Daemon, EngineHold, textured, unique_prefix, wait_for_status, wait_until,
};

const WAIT: Duration = Duration::from_secs(300);
const W: usize = 96;
const H: usize = 64;

fn options(prefix: &str) -> ClientOptions {
    ClientOptions {
        ipc_prefix: prefix.to_owned(),
        ..ClientOptions::default()
    }
}

/// A config file serving stream `cam` (and `rear`).
fn stream_config(prefix: &str) -> String {
    let path = std::env::temp_dir().join(format!("{prefix}streams.toml"));
    std::fs::write(
        &path,
        "[[stream]]\nname = \"cam\"\nmax_subscribers = 4\n\n[[stream]]\nname = \"rear\"\n",
    )
    .expect("config file");
    path.to_string_lossy().into_owned()
}

/// Frame `k`'s pair: the textured pattern shifted by `k` more pixels.
fn pair(k: usize) -> (Vec<u8>, Vec<u8>) {
    (textured(W, H, 6 + k), textured(W, H, k))
}

fn publish(cam: &mut StreamPublisher, k: usize) -> u64 {
    publish_with(cam, k, &SubmitOptions::default())
}

/// Publishes frame `k` with `options`; returns its sequence number.
fn publish_with(cam: &mut StreamPublisher, k: usize, options: &SubmitOptions) -> u64 {
    let (l, r) = pair(k);
    let mut frame = cam
        .loan_frame(W as u32, H as u32, PixelFormat::Rgb8)
        .expect("loan a frame");
    let (a, b) = frame.images_mut();
    a.copy_from_slice(&l);
    b.copy_from_slice(&r);
    frame.publish(options).expect("publish")
}

/// A classical daemon serving the test streams under a fresh prefix
/// (`extra` arguments added), the prefix and the client options for it.
fn serving(name: &str, extra: &[&str]) -> (Daemon, String, ClientOptions) {
    let prefix = unique_prefix(name);
    let config = stream_config(&prefix);
    let mut args = vec!["--config", config.as_str()];
    args.extend_from_slice(extra);
    let daemon = Daemon::start_classical(&prefix, &args);
    let opts = options(&prefix);
    (daemon, prefix, opts)
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// `r` is frame `k`'s classical answer, equal bit for bit to an in-process run.
fn assert_frame(r: &DepthResult, k: usize) {
    assert_eq!(r.header().status(), Ok(Status::Ok));
    assert_eq!(r.engine(), Some(Engine::Classical));
    assert_eq!((r.width(), r.height()), (W, H));
    let (l, rt) = pair(k);
    let local = match_pair(
        ImageView::rgb(W, H, &l),
        ImageView::rgb(W, H, &rt),
        &SgmParams::default(),
    )
    .expect("in-process classical run");
    assert!(same(r.disparity().expect("disparity"), &local.disparity));
    assert!(same(r.confidence().expect("confidence"), &local.confidence));
}

fn stream_status(report: &StatusReport, name: &str) -> ClientStatus {
    report
        .clients
        .iter()
        .find(|c| c.name == format!("stream/{name}"))
        .cloned()
        .unwrap_or_else(|| panic!("no stream/{name} in {:#?}", report.clients))
}

/// Waits until the daemon's status satisfies `cond`; returns that report.
fn status_when(prefix: &str, cond: impl Fn(&StatusReport) -> bool) -> StatusReport {
    wait_for_status(prefix, WAIT, "the stream's counters", cond)
}

#[test]
fn every_subscriber_reads_each_result_and_a_stalled_one_slows_nobody() {
    let (_daemon, prefix, opts) = serving("streams_subs", &[]);
    let a = DepthSubscriber::open(&opts, "cam").expect("subscriber a");
    let b = DepthSubscriber::open(&opts, "cam").expect("subscriber b");
    // Subscribed and never read: its one-result buffer stays full.
    let _stalled = DepthSubscriber::open(&opts, "cam").expect("stalled subscriber");
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    assert!(
        wait_until(WAIT, || cam.daemon_present()),
        "the daemon subscribes to the stream"
    );
    for k in 1..=4 {
        // One frame at a time, so none is superseded.
        let seq = publish(&mut cam, k);
        for sub in [&a, &b] {
            let r = sub.next(WAIT).expect("a depth result");
            assert_eq!(r.header().request_id, seq, "the result of frame {seq}");
            assert_frame(&r, k);
            let stamp = r.stream_stamp().expect("a stream result carries its stamp");
            assert_eq!((stamp.sequence, stamp.dropped_total), (seq, 0));
            assert!(
                stamp.capture_ns > 0 && stamp.published_ns >= stamp.capture_ns,
                "{stamp:?}"
            );
        }
    }
    // A second camera on the stream numbers its frames from 1 again: a
    // sequence going backwards counts as no drop.
    let mut second = StreamPublisher::open(&opts, "cam").expect("a second camera");
    let seq = publish(&mut second, 5);
    assert_eq!(seq, 1);
    let r = a.next(WAIT).expect("the second camera's result");
    assert_eq!(r.header().request_id, 1);
    assert_frame(&r, 5);
    let report = status_when(&prefix, |s| stream_status(s, "cam").counters.answered == 5);
    let cam_status = stream_status(&report, "cam");
    assert_eq!(cam_status.counters.received, 5);
    assert_eq!(cam_status.counters.dropped, 0);
    let rear = stream_status(&report, "rear");
    assert_eq!(rear.counters.received, 0, "another stream saw nothing");
}

#[test]
fn a_busy_engine_keeps_only_the_newest_frame_of_a_stream() {
    let prefix = unique_prefix("streams_latest");
    let config = stream_config(&prefix);
    let hold = EngineHold::new(&prefix);
    let hold_args = hold.args();
    let _daemon = Daemon::start_classical(
        &prefix,
        &["--config", &config, &hold_args[0], &hold_args[1]],
    );
    let opts = options(&prefix);
    let sub = DepthSubscriber::open(&opts, "cam").expect("subscriber");
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    assert!(wait_until(WAIT, || cam.daemon_present()));
    hold.hold();
    publish(&mut cam, 1);
    // Frame 1 has the engine (and waits on the hold).
    status_when(&prefix, |s| s.in_progress.iter().any(|p| p.request_id == 1));
    for k in 2..=5 {
        publish(&mut cam, k);
    }
    // Frames 2–4 are superseded (in the lane, or in the subscriber's
    // one-frame buffer before the daemon took them); 5 waits.
    let report = status_when(&prefix, |s| {
        let c = stream_status(s, "cam").counters;
        c.received == 5 && c.dropped == 3
    });
    assert_eq!(
        stream_status(&report, "cam").queued,
        1,
        "only frame 5 waits"
    );
    hold.release();
    let mut last = 0;
    while last != 5 {
        let r = sub.next(WAIT).expect("a depth result");
        let seq = r.header().request_id;
        assert!(
            seq == 1 || seq == 5,
            "frame {seq} was superseded and must not be computed"
        );
        assert_frame(&r, seq as usize);
        last = seq;
    }
    let report = status_when(&prefix, |s| stream_status(s, "cam").counters.answered == 2);
    let c = stream_status(&report, "cam").counters;
    assert_eq!((c.received, c.dropped, c.answered), (5, 3, 2));
}

#[test]
fn a_malformed_frame_is_refused_on_the_depth_service_and_the_stream_goes_on() {
    let (_daemon, prefix, opts) = serving("streams_bad", &[]);
    let sub = DepthSubscriber::open(&opts, "cam").expect("subscriber");
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    assert!(wait_until(WAIT, || cam.daemon_present()));
    // A right image that would end past the payload.
    let mut frame = cam
        .loan_frame(W as u32, H as u32, PixelFormat::Rgb8)
        .expect("loan a frame");
    frame.header_mut().right_offset += 4096;
    let bad = frame.publish(&SubmitOptions::default()).expect("publish");
    match sub.next(WAIT) {
        Err(s2m2_client::WaitError::Rejected {
            request_id, status, ..
        }) => {
            assert_eq!((request_id, status), (bad, Status::InvalidRequest));
        }
        other => panic!("expected the refusal of frame {bad}, got {other:?}"),
    }
    let good = publish(&mut cam, 2);
    let r = sub.next(WAIT).expect("the next frame's result");
    assert_eq!(r.header().request_id, good);
    assert_frame(&r, 2);
    let report = status_when(&prefix, |s| stream_status(s, "cam").counters.answered == 1);
    let c = stream_status(&report, "cam").counters;
    assert_eq!((c.received, c.invalid, c.answered, c.pending), (2, 1, 1, 0));
}

#[test]
fn stream_ports_refuse_bad_names_and_unserved_streams() {
    let (_daemon, _, opts) = serving("streams_names", &[]);
    for bad in ["", "a/b", "sp ace"] {
        let e = DepthSubscriber::open(&opts, bad).expect_err("a bad name is refused");
        assert!(e.to_string().contains("not valid"), "{e}");
        let e = StreamPublisher::open(&opts, bad).expect_err("a bad name is refused");
        assert!(e.to_string().contains("not valid"), "{e}");
    }
    let e = DepthSubscriber::open(&opts, "nobody").expect_err("an unserved stream");
    assert!(e.to_string().contains("no daemon serves stream"), "{e}");
    // `rear` allows the default four subscribers at once.
    let four: Vec<DepthSubscriber> = (0..4)
        .map(|_| DepthSubscriber::open(&opts, "rear").expect("one of four subscribers"))
        .collect();
    let e = DepthSubscriber::open(&opts, "rear").expect_err("a fifth is refused");
    assert!(
        e.to_string().contains("as many subscribers as it allows"),
        "{e}"
    );
    drop(four);
    DepthSubscriber::open(&opts, "rear").expect("a place is free again");
}

#[test]
fn the_cli_publishes_a_folder_and_watches_the_stream() {
    use std::io::{BufRead, BufReader};
    use std::process::{Command, Stdio};

    let (_daemon, prefix, _) = serving("streams_cli", &[]);
    let dir = std::env::temp_dir().join(format!("{prefix}cli"));
    let _ = std::fs::remove_dir_all(&dir);
    let (left_dir, right_dir, out) = (dir.join("left"), dir.join("right"), dir.join("out"));
    for d in [&left_dir, &right_dir] {
        std::fs::create_dir_all(d).expect("image folder");
    }
    let (l, r) = pair(1);
    for (d, data) in [(&left_dir, l), (&right_dir, r)] {
        let img = s2m2_core::image_io::RgbImage::new(W, H, data).expect("image");
        s2m2_core::image_io::write_rgb_png(&d.join("000.png"), &img).expect("png");
    }
    let ipc = ["--ipc-prefix", &prefix];
    let mut watch = Command::new(s2m2_tests::s2m2_bin())
        .args(["watch", "cam", "--frames", "1", "--json", "--out"])
        .arg(&out)
        .args(ipc)
        .stdout(Stdio::piped())
        .spawn()
        .expect("s2m2 watch starts");
    let mut lines = BufReader::new(watch.stdout.take().expect("stdout")).lines();
    let first = lines.next().expect("a first line").expect("utf-8");
    assert!(first.contains("\"watching\":\"cam\""), "{first}");
    // Subscribed: publish the folder's one pair.
    let published = Command::new(s2m2_tests::s2m2_bin())
        .args(["stream", "--publish", "cam", "--fps", "100", "--left-dir"])
        .arg(&left_dir)
        .arg("--right-dir")
        .arg(&right_dir)
        .args(ipc)
        .output()
        .expect("s2m2 stream runs");
    assert!(published.status.success(), "{published:?}");
    assert!(
        String::from_utf8_lossy(&published.stdout)
            .contains("1 frame(s) published on stream \"cam\""),
        "{published:?}"
    );
    let frame: serde_json::Value =
        serde_json::from_str(&lines.next().expect("a result line").expect("utf-8")).expect("json");
    assert_eq!(frame["sequence"], 1, "{frame}");
    assert_eq!(frame["engine"], "classical", "{frame}");
    assert!(
        frame["capture_to_received_ms"]
            .as_f64()
            .is_some_and(|v| v >= 0.0),
        "{frame}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&lines.next().expect("a summary").expect("utf-8")).expect("json");
    assert_eq!(
        (summary["results"].as_u64(), summary["missed"].as_u64()),
        (Some(1), Some(0))
    );
    assert!(watch.wait().expect("watch exits").success());
    let map = s2m2_core::image_io::read_pfm(&out.join("00000001_disparity.pfm")).expect("map");
    let (l, rt) = pair(1);
    let local = match_pair(
        ImageView::rgb(W, H, &l),
        ImageView::rgb(W, H, &rt),
        &SgmParams::default(),
    )
    .expect("in-process classical run");
    assert!(
        same(&map.data, &local.disparity),
        "the written map is the result"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bench_stream_measures_each_subscriber_count() {
    use std::process::Command;

    let (_daemon, prefix, _) = serving("streams_bench", &["--transport-only"]);
    let out = Command::new(s2m2_tests::s2m2_bin())
        .args([
            "bench-stream",
            "cam",
            "--subscribers",
            "1,2",
            "--frames",
            "4",
            "--fps",
            "100",
            "--size",
            "64x48",
            "--idle-seconds",
            "0.2",
            "--json",
            "--ipc-prefix",
            &prefix,
        ])
        .output()
        .expect("s2m2 bench-stream runs");
    assert!(out.status.success(), "{out:?}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    let runs = v["runs"].as_array().expect("runs");
    assert_eq!(runs.len(), 2, "{v}");
    for (run, k) in runs.iter().zip([1u64, 2]) {
        assert_eq!(run["subscribers"], k, "{v}");
        let (results, missed) = (run["results"].as_u64(), run["missed"].as_u64());
        let (Some(results), Some(missed)) = (results, missed) else {
            panic!("{v}");
        };
        // Every subscriber gets the last frame's result; none more than all.
        assert!(results >= k && results + missed <= 4 * k, "{v}");
        assert!(
            run["published_to_received_ms"]["p50"]
                .as_f64()
                .is_some_and(|t| t >= 0.0)
        );
    }
    assert!(
        v["idle_cpu_percent"].as_f64().is_some_and(|p| p >= 0.0),
        "{v}"
    );
}

#[test]
fn a_frame_that_asks_for_a_preview_gets_it_on_the_preview_service_first() {
    let (_daemon, prefix, opts) = serving("streams_preview", &[]);
    let finals = DepthSubscriber::open(&opts, "cam").expect("final subscriber");
    let previews = DepthSubscriber::open_previews(&opts, "cam").expect("preview subscriber");
    // And `s2m2 watch --previews` as another process.
    let mut watch = std::process::Command::new(s2m2_tests::s2m2_bin())
        .args(["watch", "cam", "--previews", "--frames", "1", "--json"])
        .args(["--ipc-prefix", &prefix])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("s2m2 watch starts");
    let mut lines = std::io::BufRead::lines(std::io::BufReader::new(
        watch.stdout.take().expect("stdout"),
    ));
    let first = lines.next().expect("a first line").expect("utf-8");
    assert!(first.contains("\"watching\":\"cam\""), "{first}");
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    assert!(wait_until(WAIT, || cam.daemon_present()));
    let seq = publish_with(
        &mut cam,
        3,
        &SubmitOptions {
            preview: Some(4),
            ..SubmitOptions::default()
        },
    );
    let p = previews.next(WAIT).expect("the preview");
    assert_eq!(p.header().status(), Ok(Status::Preview));
    assert_eq!(p.header().request_id, seq);
    assert_eq!(
        (p.scale(), p.width(), p.height()),
        (4, W.div_ceil(4), H.div_ceil(4))
    );
    assert!(
        p.disparity()
            .is_some_and(|d| d.iter().all(|v| v.is_finite()))
    );
    let f = finals.next(WAIT).expect("the final result");
    assert_eq!(f.header().request_id, seq);
    assert_frame(&f, 3);
    let (ps, fs) = (
        p.stream_stamp().expect("the preview's stamp"),
        f.stream_stamp().expect("the final's stamp"),
    );
    assert_eq!((ps.sequence, fs.sequence), (seq, seq));
    assert!(
        ps.published_ns <= fs.published_ns,
        "the preview comes first"
    );
    let seen: serde_json::Value =
        serde_json::from_str(&lines.next().expect("a result line").expect("utf-8")).expect("json");
    assert_eq!(seen["sequence"], seq, "{seen}");
    assert_eq!(
        seen["width"],
        W.div_ceil(4),
        "watch --previews reads the preview: {seen}"
    );
    assert!(watch.wait().expect("watch exits").success());
}

#[test]
fn a_stream_frame_past_its_deadline_expires_or_falls_back_to_the_classical_engine() {
    // The tiny network serves, so the fallback to the classical engine
    // has something to fall back from.
    let prefix = unique_prefix("streams_deadline");
    let config = stream_config(&prefix);
    let _daemon = Daemon::start(&prefix, &["--config", &config]);
    let opts = options(&prefix);
    let sub = DepthSubscriber::open(&opts, "cam").expect("subscriber");
    let mut cam = StreamPublisher::open(&opts, "cam").expect("camera");
    assert!(wait_until(WAIT, || cam.daemon_present()));
    // On time: the network answers.
    let seq = publish(&mut cam, 1);
    let r = sub.next(WAIT).expect("an on-time frame's result");
    assert_eq!(
        (r.header().request_id, r.engine()),
        (seq, Some(Engine::S2m2))
    );
    assert!(!r.is_fallback());
    drop(r);
    // A deadline 1 ns after publishing has passed before the daemon can
    // start the frame, whatever the machine's speed.
    for fallback in [false, true] {
        let late = SubmitOptions {
            deadline: Some(Duration::from_nanos(1)),
            fallback,
            ..SubmitOptions::default()
        };
        let seq = publish_with(&mut cam, 2, &late);
        match sub.next(WAIT) {
            Ok(r) if fallback => {
                assert_eq!(r.header().request_id, seq);
                assert!(r.is_fallback(), "answered by the fallback");
                assert_frame(&r, 2);
            }
            Err(s2m2_client::WaitError::Rejected {
                request_id, status, ..
            }) if !fallback => {
                assert_eq!((request_id, status), (seq, Status::Expired));
            }
            other => panic!("fallback {fallback}: {other:?}"),
        }
    }
    let report = status_when(&prefix, |s| stream_status(s, "cam").counters.expired == 1);
    assert_eq!(stream_status(&report, "cam").counters.answered, 2);
}
