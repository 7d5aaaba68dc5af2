//! The profiling tools against a real daemon.
//!
//! * `s2m2 bench --report DIR`: the histograms hold every measured request,
//!   every file summary.json names exists, and the plots decode to their
//!   documented size.
//! * `s2m2 top --once`: the documented snapshot, counters that add up.
//! * `s2m2 trace` and `s2m2 infer --local --trace`: every request's spans,
//!   in order, nested, linked across processes, agreeing with its header.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use s2m2_client::{Client, ClientOptions, SubmitOptions};
use s2m2_schemas::{Counters, PixelFormat, Stage, Status};
use s2m2_tests::daemon::{
    Daemon, client, held_daemon, textured, unique_prefix, wait_for_status, wait_until,
};
use s2m2_tests::s2m2_bin;

const WAIT: Duration = Duration::from_secs(60);

/// A fresh scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("profiling-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("scratch folder");
    dir
}

fn write_ppm(path: &Path, w: usize, h: usize, rgb: &[u8]) {
    let mut bytes = format!("P6\n{w} {h}\n255\n").into_bytes();
    bytes.extend_from_slice(rgb);
    std::fs::write(path, bytes).expect("write ppm");
}

/// The plots' documented size.
const PLOT_SIZE: (u32, u32) = (1200, 700);

/// A fresh report folder (one level below a fresh parent: the report
/// creates parents too).
fn report_dir(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("profiling-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir.join("report")
}

/// Runs `s2m2 bench` to its exit; panics with its stderr when it fails.
fn bench(prefix: &str, args: &[&str]) -> std::process::Output {
    let out = Command::new(s2m2_bin())
        .args(["bench", "--ipc-prefix", prefix])
        .args(args)
        .output()
        .expect("s2m2 runs");
    assert!(
        out.status.success(),
        "s2m2 bench failed: {}\n{}",
        String::from_utf8_lossy(&out.stderr),
        String::from_utf8_lossy(&out.stdout)
    );
    out
}

fn read_json(path: &Path) -> serde_json::Value {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_slice(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The files summary.json lists; asserts each exists.
fn listed_files(dir: &Path) -> Vec<String> {
    let summary = read_json(&dir.join("summary.json"));
    let files: Vec<String> = summary["files"]
        .as_array()
        .unwrap_or_else(|| panic!("no files in {summary}"))
        .iter()
        .map(|f| f.as_str().expect("a file name").to_owned())
        .collect();
    for f in &files {
        assert!(dir.join(f).is_file(), "{f} is listed but missing");
    }
    files
}

/// The `Total count` of a .hgrm footer, checked against its last row.
fn total_count(path: &Path) -> u64 {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let footer = text
        .lines()
        .find(|l| l.starts_with("#[Max"))
        .unwrap_or_else(|| panic!("no footer in {}:\n{text}", path.display()));
    let count: u64 = footer
        .rsplit('=')
        .next()
        .and_then(|c| c.trim().trim_end_matches(']').trim().parse().ok())
        .unwrap_or_else(|| panic!("bad footer {footer:?}"));
    let last_row = text
        .lines()
        .skip(2)
        .take_while(|l| !l.starts_with('#'))
        .last();
    if let Some(row) = last_row {
        assert_eq!(
            row.split_whitespace().nth(2).and_then(|c| c.parse().ok()),
            Some(count),
            "{}: last row {row:?}",
            path.display()
        );
    }
    count
}

/// Decodes a PNG: the plot size, and more than one colour.
fn assert_plot(path: &Path) {
    let image = image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_rgb8();
    assert_eq!(image.dimensions(), PLOT_SIZE, "{}", path.display());
    let first = image.get_pixel(0, 0);
    assert!(
        image.pixels().any(|p| p != first),
        "{} is one flat colour",
        path.display()
    );
}

#[test]
fn bench_report_writes_histograms_of_every_request_and_plots() {
    let prefix = unique_prefix("clients_report");
    let _daemon = Daemon::start(&prefix, &[]);
    let dir = report_dir("clients");
    let dir_arg = dir.to_string_lossy().into_owned();
    let out = bench(
        &prefix,
        &[
            "--clients",
            "2",
            "--frames",
            "6",
            "--warmup",
            "1",
            "--size",
            "64x48",
            "--report",
            &dir_arg,
        ],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains(&format!("report: {dir_arg}")) && stdout.contains("  round_trip.hgrm"),
        "{stdout}"
    );

    let files = listed_files(&dir);
    assert_eq!(total_count(&dir.join("round_trip.hgrm")), 12);
    let clients: Vec<&String> = files.iter().filter(|f| f.starts_with("client-")).collect();
    assert_eq!(clients.len(), 2, "{files:?}");
    for f in clients {
        assert_eq!(total_count(&dir.join(f)), 6, "{f}");
    }
    let network = Stage::ALL
        .into_iter()
        .filter(|s| *s != Stage::Spare)
        .map(Stage::name);
    let stages = ["fill", "queue_wait", "upload", "download", "daemon_total"];
    for stage in stages.into_iter().chain(network) {
        let f = format!("stage-{stage}.hgrm");
        assert!(files.contains(&f), "{f} not in {files:?}");
        assert_eq!(total_count(&dir.join(&f)), 12, "{f}");
    }
    let summary = read_json(&dir.join("summary.json"));
    let round_trip = &summary["histograms"][0];
    assert_eq!(round_trip["name"], "round_trip");
    assert_eq!(round_trip["count"], 12);
    for png in ["latency_cdf.png", "stages.png", "latency_over_time.png"] {
        assert!(files.iter().any(|f| f == png), "{png} not in {files:?}");
        assert_plot(&dir.join(png));
    }
    assert!(!dir.join("mix.png").exists());
}

#[test]
fn bench_report_of_a_mix_draws_the_large_frames_behind_the_small() {
    let prefix = unique_prefix("mix_report");
    let _daemon = Daemon::start(&prefix, &["--transport-only"]);
    let dir = report_dir("mix");
    let dir_arg = dir.to_string_lossy().into_owned();
    let out = bench(
        &prefix,
        &[
            "--mix",
            "64x48:1,160x120:1",
            "--frames",
            "3",
            "--warmup",
            "1",
            "--report",
            &dir_arg,
            "--json",
        ],
    );
    // The listing goes to stderr: stdout stays one JSON document.
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).expect("one JSON document");
    assert!(json["mix"].is_object(), "{json}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("  mix.png"));

    let files = listed_files(&dir);
    assert!(files.iter().any(|f| f == "mix.png"), "{files:?}");
    assert_plot(&dir.join("mix.png"));
    // The large client sent exactly --frames; the small one looped meanwhile
    // (possibly only its warm-up, on a fast daemon).
    let summary = read_json(&dir.join("summary.json"));
    let counts: Vec<u64> = summary["histograms"]
        .as_array()
        .expect("histograms")
        .iter()
        .filter(|h| h["file"].as_str().is_some_and(|f| f.starts_with("client-")))
        .filter_map(|h| h["count"].as_u64())
        .collect();
    assert_eq!(counts.len(), 2, "{summary}");
    assert!(counts.contains(&3), "{counts:?}");
}

/// `s2m2 top --once` while one client's request holds the engine and
/// another's waits: the documented snapshot, with counters that add up.
#[test]
fn top_once_reports_clients_requests_and_rates_that_add_up() {
    let prefix = unique_prefix("top");
    let (_daemon, hold) = held_daemon(&prefix, &["--preemption", "off"]);
    let (a, b) = (client(&prefix), client(&prefix));
    let (l, r) = (textured(64, 32, 3), textured(64, 32, 0));
    fn submit<'c>(c: &'c Client, l: &[u8], r: &[u8]) -> s2m2_client::Pending<'c> {
        c.submit_copy(l, r, 64, 32, PixelFormat::Rgb8, &SubmitOptions::default())
            .expect("submit")
    }
    // Five answers for a, inside the rolling window.
    for _ in 0..5 {
        let res = submit(&a, &l, &r).wait(WAIT).expect("answer");
        assert_eq!(res.header().status(), Ok(Status::Ok));
    }
    // b's request holds the engine; a's next one waits in its lane.
    hold.hold();
    let busy = submit(&b, &l, &r);
    let busy_id = busy.request_id();
    wait_for_status(&prefix, WAIT, "b's request holds the engine", |s| {
        s.in_progress
            .iter()
            .any(|p| p.request_id == busy_id && p.running)
    });
    let queued = submit(&a, &l, &r);
    wait_for_status(&prefix, WAIT, "a's request queued", |s| {
        s.totals.received == 7
    });
    let out = Command::new(s2m2_bin())
        .args(["top", "--once", "--ipc-prefix", &prefix])
        .output()
        .expect("s2m2 top runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).expect("utf-8");
    assert_eq!(text.lines().count(), 1, "one JSON line: {text}");
    let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
    let counters = |c: &serde_json::Value| -> Counters {
        serde_json::from_value(c.clone()).expect("counters")
    };
    let clients = v["clients"].as_array().expect("clients");
    let find = |name: &str| {
        clients
            .iter()
            .find(|c| c["name"] == name)
            .unwrap_or_else(|| panic!("{name} in {text}"))
    };
    let (ca, cb) = (find(a.name()), find(b.name()));
    // Every received request is accounted for, per client and in total.
    let mut sum = Counters::default();
    for c in clients {
        let k = counters(&c["counters"]);
        assert_eq!(k.received, k.accounted(), "{c}");
        sum.add(&k);
    }
    let totals = counters(&v["totals"]);
    assert_eq!(
        totals, sum,
        "no client left, so the totals are the clients' sum"
    );
    assert_eq!(totals.received, 7);
    assert_eq!(totals.pending, 2);
    let (ka, kb) = (counters(&ca["counters"]), counters(&cb["counters"]));
    assert_eq!((ka.answered, ka.pending, kb.pending), (5, 1, 1));
    assert_eq!(
        (ca["queued"].as_u64(), ca["in_progress"].as_u64()),
        (Some(1), Some(0))
    );
    assert_eq!(
        (cb["queued"].as_u64(), cb["in_progress"].as_u64()),
        (Some(0), Some(1))
    );
    // The rolling window holds a's five answers, with ordered percentiles.
    assert_eq!(ca["answers_in_window"].as_u64(), Some(5), "{ca}");
    let (p50, p99) = (
        ca["latency_p50_ms"].as_f64().expect("p50"),
        ca["latency_p99_ms"].as_f64().expect("p99"),
    );
    assert!(0.0 < p50 && p50 <= p99, "{p50} {p99}");
    assert!(ca["frames_per_s"].as_f64().expect("fps") > 0.0);
    assert!(cb["latency_p50_ms"].is_null(), "b has no answer yet: {cb}");
    let fps_sum: f64 = clients
        .iter()
        .filter_map(|c| c["frames_per_s"].as_f64())
        .sum();
    assert!((v["frames_per_s"].as_f64().expect("fps") - fps_sum).abs() < 1e-9);
    let running = v["in_progress"].as_array().expect("in_progress");
    assert_eq!(running.len(), 1, "{text}");
    assert_eq!(running[0]["request_id"].as_u64(), Some(busy_id));
    assert_eq!(running[0]["client"], b.name());
    assert_eq!(v["engine_busy"], true);
    assert!(v["recent_window_s"].as_f64().expect("window") > 0.0);
    hold.release();
    assert_eq!(
        busy.wait(WAIT).expect("answer").header().status(),
        Ok(Status::Ok)
    );
    assert_eq!(
        queued.wait(WAIT).expect("answer").header().status(),
        Ok(Status::Ok)
    );
}

// ---- traces ----

/// One trace event, as the Chrome JSON format has it.
#[derive(Debug, Clone, serde::Deserialize)]
struct Ev {
    name: String,
    #[serde(default)]
    cat: String,
    ph: String,
    #[serde(default)]
    ts: f64,
    #[serde(default)]
    dur: Option<f64>,
    pid: u32,
    #[serde(default)]
    tid: u64,
    #[serde(default)]
    id: Option<u64>,
    #[serde(default)]
    args: serde_json::Map<String, serde_json::Value>,
}

impl Ev {
    fn end(&self) -> f64 {
        self.ts + self.dur.unwrap_or(0.0)
    }
    fn request(&self) -> Option<u64> {
        self.args
            .get("request_id")
            .and_then(serde_json::Value::as_u64)
    }
}

/// Microseconds of slack between two clocks readings of one event: the
/// conversions of one process's `Instant`s onto `CLOCK_MONOTONIC`.
const SLACK_US: f64 = 5.0;

fn read_trace(path: &Path) -> Vec<Ev> {
    let doc: serde_json::Value =
        serde_json::from_slice(&std::fs::read(path).expect("trace file")).expect("trace JSON");
    serde_json::from_value(doc["traceEvents"].clone()).expect("trace events")
}

/// The track id named `name` in process `pid`.
fn track_of(events: &[Ev], pid: u32, name: &str) -> u64 {
    events
        .iter()
        .find(|e| e.ph == "M" && e.pid == pid && e.name == "thread_name" && e.args["name"] == name)
        .unwrap_or_else(|| panic!("no track {name:?} in pid {pid}"))
        .tid
}

/// The one complete slice `name` of `pid` and `tid` for request `id` of
/// `client` (slices on a client's own track do not name it).
fn one_slice<'a>(
    events: &'a [Ev],
    (pid, tid): (u32, u64),
    name: &str,
    (client, id): (&str, u64),
) -> &'a Ev {
    let found: Vec<&Ev> = events
        .iter()
        .filter(|e| e.ph == "X" && e.pid == pid && e.tid == tid && e.name == name)
        .filter(|e| e.request() == Some(id))
        .filter(|e| e.args.get("client").is_none_or(|c| c == client))
        .collect();
    assert_eq!(found.len(), 1, "{name} of request {id}: {found:?}");
    found[0]
}

/// The async slice `name` of a request's flow in `pid`: (begin, end) in µs.
fn async_slice(events: &[Ev], pid: u32, flow: u64, name: &str) -> (f64, f64) {
    let ts = |ph: &str| -> Vec<f64> {
        events
            .iter()
            .filter(|e| e.ph == ph && e.pid == pid && e.cat == "request")
            .filter(|e| e.id == Some(flow) && e.name == name)
            .map(|e| e.ts)
            .collect()
    };
    let (b, e) = (ts("b"), ts("e"));
    assert_eq!((b.len(), e.len()), (1, 1), "async {name} of flow {flow}");
    assert!(b[0] <= e[0], "{name}: ends before it begins");
    (b[0], e[0])
}

fn within(inner: (f64, f64), outer: (f64, f64), what: &str) {
    assert!(
        inner.0 + SLACK_US >= outer.0 && inner.1 <= outer.1 + SLACK_US,
        "{what}: {inner:?} not within {outer:?}"
    );
}

/// Whether a flow event of `flow` with phase `ph` sits in `slice`.
fn flow_in(events: &[Ev], flow: u64, ph: &str, slice: &Ev) -> bool {
    events.iter().any(|e| {
        e.ph == ph
            && e.id == Some(flow)
            && e.pid == slice.pid
            && e.tid == slice.tid
            && e.ts + SLACK_US >= slice.ts
            && e.ts <= slice.end() + SLACK_US
    })
}

/// Held by each test that records with `s2m2 trace`: a process's recorder
/// is process-wide, so this test process traces one daemon at a time.
static TRACING: Mutex<()> = Mutex::new(());

fn tracing_alone() -> std::sync::MutexGuard<'static, ()> {
    TRACING
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Reads a child's stderr lines on a thread.
fn stderr_lines(child: &mut std::process::Child) -> Arc<Mutex<Vec<String>>> {
    let lines = Arc::new(Mutex::new(Vec::new()));
    let err = child.stderr.take().expect("piped stderr");
    let sink = Arc::clone(&lines);
    std::thread::spawn(move || {
        for line in BufReader::new(err).lines().map_while(Result::ok) {
            sink.lock().expect("lines").push(line);
        }
    });
    lines
}

/// `s2m2 trace` against a daemon serving two traced clients: every request
/// has its spans in both processes, in order, nested, linked by its flow,
/// with durations that agree with its response header.
#[test]
fn a_trace_of_two_clients_links_their_spans_to_the_daemons() {
    let _alone = tracing_alone();
    let prefix = unique_prefix("trace");
    let daemon = Daemon::start(&prefix, &[]);
    let dir = scratch("trace");
    let out = dir.join("trace.json");
    let (recorder, lines) = start_recorder(&prefix, &out);
    let options = ClientOptions {
        ipc_prefix: prefix.clone(),
        trace: true,
        ..ClientOptions::default()
    };
    let a = Client::connect(&options).expect("a connects");
    let b = Client::connect(&options).expect("b connects");
    let (w, h) = (128, 64);
    let (l, r) = (textured(w, h, 4), textured(w, h, 0));
    fn submit<'c>(
        c: &'c Client,
        pair: (&[u8], &[u8]),
        w: usize,
        h: usize,
        preview: bool,
    ) -> s2m2_client::Pending<'c> {
        let opts = SubmitOptions {
            preview: preview.then_some(2),
            ..SubmitOptions::default()
        };
        c.submit_copy(pair.0, pair.1, w as u32, h as u32, PixelFormat::Rgb8, &opts)
            .expect("submit")
    }
    // (client, request id, header, preview asked).
    let mut done = Vec::new();
    // Both clients at once, b with a preview; then one after the other.
    let (pa, pb) = (
        submit(&a, (&l, &r), w, h, false),
        submit(&b, (&l, &r), w, h, true),
    );
    for (c, p, preview) in [(&a, pa, false), (&b, pb, true)] {
        let res = p.wait(WAIT).expect("answer");
        done.push((c.name().to_owned(), p.request_id(), *res.header(), preview));
    }
    for c in [&a, &b] {
        let p = submit(c, (&l, &r), w, h, false);
        let res = p.wait(WAIT).expect("answer");
        done.push((c.name().to_owned(), p.request_id(), *res.header(), false));
    }
    drop((a, b));
    stop_recorder(recorder, &lines);

    let events = read_trace(&out);
    let (me, dpid) = (std::process::id(), daemon.pid());
    let ipc = track_of(&events, dpid, "ipc");
    let engine = track_of(&events, dpid, "engine");
    for (name, id, header, preview) in &done {
        let what = |s: &str| format!("{s} of {name} #{id}");
        let flow = s2m2_schemas::flow_id(name, *id);
        let client = track_of(&events, me, &format!("client {name}"));
        // The client's side, in order, the flow starting and ending there.
        let fill = one_slice(&events, (me, client), "fill", (name, *id));
        let submit = one_slice(&events, (me, client), "submit", (name, *id));
        let read = one_slice(&events, (me, client), "read", (name, *id));
        assert!(
            fill.end() <= submit.ts + SLACK_US,
            "{}",
            what("fill, submit")
        );
        assert!(
            flow_in(&events, flow, "s", submit),
            "{}",
            what("flow start")
        );
        assert!(flow_in(&events, flow, "f", read), "{}", what("flow end"));
        // The daemon's side.
        let receive = one_slice(&events, (dpid, ipc), "receive", (name, *id));
        assert_eq!(receive.args["client"], name.as_str());
        let validate = events
            .iter()
            .find(|e| e.name == "validate" && e.pid == dpid && (e.ts - receive.ts).abs() < 1e-3)
            .unwrap_or_else(|| panic!("{}", what("validate")));
        within(
            (validate.ts, validate.end()),
            (receive.ts, receive.end()),
            &what("validate"),
        );
        assert!(
            flow_in(&events, flow, "t", receive),
            "{}",
            what("flow at receive")
        );
        let request = async_slice(&events, dpid, flow, "request");
        let queued = async_slice(&events, dpid, flow, "queue wait");
        let compute = async_slice(&events, dpid, flow, "compute");
        within(queued, request, &what("queue wait"));
        within(compute, request, &what("compute"));
        assert!(
            queued.1 <= compute.0 + SLACK_US,
            "{}",
            what("queue wait, compute")
        );
        let units: Vec<&Ev> = events
            .iter()
            .filter(|e| e.ph == "X" && e.pid == dpid && e.tid == engine)
            .filter(|e| e.request() == Some(*id) && e.args["client"] == name.as_str())
            .collect();
        let full: Vec<&&Ev> = units.iter().filter(|u| u.args["pass"] == "full").collect();
        assert_eq!(
            full.len() as u32,
            header.units,
            "{}",
            what("full-pass units")
        );
        assert_eq!(
            units.iter().any(|u| u.args["pass"] == "preview"),
            *preview,
            "{}",
            what("preview units")
        );
        for u in &units {
            within((u.ts, u.end()), compute, &what(&format!("unit {}", u.name)));
            assert!(
                flow_in(&events, flow, "t", u),
                "{}",
                what("flow through a unit")
            );
            for key in ["band", "unit", "backend", "device", "engine"] {
                assert!(u.args.contains_key(key), "{key} in {u:?}");
            }
        }
        let answer = one_slice(&events, (dpid, ipc), "final response", (name, *id));
        within((answer.ts, answer.end()), request, &what("final response"));
        assert!(
            flow_in(&events, flow, "t", answer),
            "{}",
            what("flow at the answer")
        );
        if *preview {
            let pv = one_slice(&events, (dpid, ipc), "preview response", (name, *id));
            within((pv.ts, pv.end()), compute, &what("preview response"));
            one_slice(&events, (me, client), "preview read", (name, *id));
        }
        // One clock: the client's submit, the daemon's work, the client's read.
        assert!(
            submit.ts <= receive.ts + SLACK_US,
            "{}",
            what("submit before receive")
        );
        assert!(
            answer.ts <= read.ts + SLACK_US,
            "{}",
            what("answer before read")
        );
        // The header's timings, from the same clock readings.
        let total_us = header.timings.total_ns as f64 / 1e3;
        assert!(
            (request.1 - request.0 - total_us).abs() < 1e3,
            "{}: {:?} against total {total_us} µs",
            what("request"),
            request
        );
        for stage in Stage::ALL {
            let traced: f64 = full
                .iter()
                .filter(|u| u.name == stage.name())
                .map(|u| u.dur.unwrap_or(0.0))
                .sum();
            let mut header_us = header.timings.stage(stage) as f64 / 1e3;
            if stage.name() == "features" {
                // The first unit includes the padding, reported as upload.
                header_us += header.timings.upload_ns as f64 / 1e3;
            }
            assert!(
                (traced - header_us).abs() < 1.0 + 1e-3 * header_us,
                "{}: {traced} µs traced, {header_us} µs in the header",
                what(stage.name())
            );
        }
    }
}

/// Runs `s2m2 infer --local` (the tiny checkpoint, with a preview) on a
/// `w` × `h` textured pair in `dir`, tracing into `trace`; `backend` are
/// the backend's arguments.
fn infer_traced(dir: &Path, (w, h): (usize, usize), backend: &[&str], trace: &Path) {
    let (l, r) = (dir.join("l.ppm"), dir.join("r.ppm"));
    write_ppm(&l, w, h, &textured(w, h, 3));
    write_ppm(&r, w, h, &textured(w, h, 0));
    let weights = s2m2_tests::workspace_root().join("core/tests/fixtures/tiny/weights.pth");
    let out = Command::new(s2m2_bin())
        .args(["infer", "--local"])
        .args(backend)
        .arg("--model")
        .arg(&weights)
        .arg("--left")
        .arg(&l)
        .arg("--right")
        .arg(&r)
        .arg("--out-disparity")
        .arg(dir.join("d.pfm"))
        .arg("--preview")
        .arg(dir.join("p.pfm"))
        .arg("--trace")
        .arg(trace)
        .output()
        .expect("s2m2 infer runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// `s2m2 infer --local --trace` writes the run's steps, passes and units.
#[test]
fn infer_local_writes_a_trace_of_its_passes_and_units() {
    let dir = scratch("infer-trace");
    let trace = dir.join("run.json");
    infer_traced(&dir, (96, 64), &["--threads", "1"], &trace);
    let events = read_trace(&trace);
    let pid = events.first().expect("events").pid;
    let (main, engine) = (
        track_of(&events, pid, "main"),
        track_of(&events, pid, "engine"),
    );
    let step = |name: &str| {
        let found: Vec<&Ev> = events
            .iter()
            .filter(|e| e.ph == "X" && e.tid == main && e.name == name)
            .collect();
        assert_eq!(found.len(), 1, "{name}: {found:?}");
        (found[0].ts, found[0].end())
    };
    let whole = step("infer");
    for name in [
        "read images",
        "load checkpoint",
        "preview pass",
        "full pass",
        "write outputs",
    ] {
        within(step(name), whole, name);
    }
    assert!(step("preview pass").1 <= step("full pass").0 + SLACK_US);
    for pass in ["preview", "full"] {
        let span = step(&format!("{pass} pass"));
        let units: Vec<&Ev> = events
            .iter()
            .filter(|e| e.ph == "X" && e.tid == engine && e.args["pass"] == pass)
            .collect();
        assert!(units.len() >= 3, "{pass}: {} units", units.len());
        for (k, u) in units.iter().enumerate() {
            within((u.ts, u.end()), span, &format!("{pass} unit {}", u.name));
            assert_eq!(u.args["unit"].as_u64(), Some(k as u64), "units in order");
            assert!(Stage::ALL.iter().any(|s| s.name() == u.name), "{}", u.name);
        }
        // One after the other on the engine's track.
        for pair in units.windows(2) {
            assert!(pair[0].end() <= pair[1].ts + SLACK_US, "{pair:?}");
        }
    }
}

/// Starts `s2m2 trace` into `out` and waits until it records.
fn start_recorder(prefix: &str, out: &Path) -> (std::process::Child, Arc<Mutex<Vec<String>>>) {
    let mut recorder = Command::new(s2m2_bin())
        .args(["trace", "--seconds", "600", "--ipc-prefix", prefix, "--out"])
        .arg(out)
        .stderr(Stdio::piped())
        .spawn()
        .expect("s2m2 trace starts");
    let lines = stderr_lines(&mut recorder);
    assert!(
        wait_until(WAIT, || lines
            .lock()
            .expect("lines")
            .iter()
            .any(|l| l.contains("recording"))),
        "s2m2 trace did not start recording: {:?}",
        lines.lock().expect("lines")
    );
    (recorder, lines)
}

/// Stops `s2m2 trace` with SIGINT; it must have written a complete trace.
fn stop_recorder(mut recorder: std::process::Child, lines: &Arc<Mutex<Vec<String>>>) {
    s2m2_tests::daemon::signal(recorder.id(), libc::SIGINT);
    let status = recorder.wait().expect("s2m2 trace exits");
    let said = lines.lock().expect("lines").clone();
    assert!(status.success(), "{status}: {said:?}");
    assert!(
        !said
            .iter()
            .any(|l| ["lost", "dropped", "missing"].iter().any(|w| l.contains(w))),
        "the trace is incomplete: {said:?}"
    );
}

/// The begin event of the async slice `name` of `flow` in `pid`.
fn async_begin<'a>(events: &'a [Ev], pid: u32, flow: u64, name: &str) -> &'a Ev {
    async_slice(events, pid, flow, name);
    events
        .iter()
        .find(|e| e.ph == "b" && e.pid == pid && e.id == Some(flow) && e.name == name)
        .expect("async begin")
}

/// A request that expires in its lane and a camera's frame are in the trace
/// as well: the expired one's `request` says so and its flow runs from the
/// client's submit through the daemon's `error response` to the client's
/// `read`; the frame's runs from the camera's submit through the daemon's
/// receive and units to the depth subscriber's `read`.
#[test]
fn a_trace_follows_an_expired_request_and_a_cameras_frame() {
    let _alone = tracing_alone();
    let prefix = unique_prefix("camtrace");
    let config = std::env::temp_dir().join(format!("{prefix}streams.toml"));
    std::fs::write(&config, "[[stream]]\nname = \"cam\"\n").expect("config file");
    let hold = s2m2_tests::daemon::EngineHold::new(&prefix);
    let [hold_flag, hold_dir] = hold.args();
    let config_arg = config.to_string_lossy().into_owned();
    let daemon = Daemon::start(
        &prefix,
        &[
            "--config",
            &config_arg,
            "--preemption",
            "off",
            &hold_flag,
            &hold_dir,
        ],
    );
    let out = scratch("camtrace").join("trace.json");
    let (recorder, lines) = start_recorder(&prefix, &out);
    // A second recorder at once, writing Perfetto's protobuf.
    let proto = scratch("camtrace").join("trace.perfetto-trace");
    let (proto_recorder, proto_lines) = start_recorder(&prefix, &proto);
    let options = ClientOptions {
        ipc_prefix: prefix.clone(),
        trace: true,
        ..ClientOptions::default()
    };
    let (a, b) = (
        Client::connect(&options).expect("a connects"),
        Client::connect(&options).expect("b connects"),
    );
    let (w, h) = (64, 32);
    let (l, r) = (textured(w, h, 4), textured(w, h, 0));
    fn submit<'c>(
        c: &'c Client,
        pair: (&[u8], &[u8]),
        opts: &SubmitOptions,
    ) -> s2m2_client::Pending<'c> {
        c.submit_copy(pair.0, pair.1, 64, 32, PixelFormat::Rgb8, opts)
            .expect("submit")
    }
    // a holds the engine; b's request expires behind it.
    hold.hold();
    let busy = submit(&a, (&l, &r), &SubmitOptions::default());
    let busy_id = busy.request_id();
    wait_for_status(&prefix, WAIT, "the first request holds the engine", |s| {
        s.in_progress
            .iter()
            .any(|p| p.request_id == busy_id && p.running)
    });
    let deadline = Duration::from_millis(1);
    let submitted = std::time::Instant::now();
    let late = submit(
        &b,
        (&l, &r),
        &SubmitOptions {
            deadline: Some(deadline),
            ..SubmitOptions::default()
        },
    );
    let late_id = late.request_id();
    wait_for_status(&prefix, WAIT, "the hurried request queued", |s| {
        s.totals.received == 2
    });
    assert!(wait_until(WAIT, || submitted.elapsed() > 2 * deadline));
    hold.release();
    match late.wait(WAIT) {
        Err(s2m2_client::WaitError::Rejected { status, .. }) => {
            assert_eq!(status, Status::Expired)
        }
        other => panic!("expected expired, got {other:?}"),
    }
    busy.wait(WAIT).expect("the busy one is answered");
    // A camera's frame, read by a depth subscriber.
    let sub = s2m2_client::DepthSubscriber::open(&options, "cam").expect("subscriber");
    let mut cam = s2m2_client::StreamPublisher::open(&options, "cam").expect("camera");
    assert!(wait_until(WAIT, || cam.daemon_present()));
    let mut frame = cam
        .loan_frame(w as u32, h as u32, PixelFormat::Rgb8)
        .expect("loan a frame");
    let (fl, fr) = frame.images_mut();
    fl.copy_from_slice(&l);
    fr.copy_from_slice(&r);
    let seq = frame.publish(&SubmitOptions::default()).expect("publish");
    let result = sub.next(WAIT).expect("a depth result");
    assert_eq!(
        (result.header().request_id, result.header().status()),
        (seq, Ok(Status::Ok))
    );
    drop(result);
    let name = b.name().to_owned();
    drop((a, b));
    stop_recorder(recorder, &lines);
    stop_recorder(proto_recorder, &proto_lines);

    let events = read_trace(&out);
    let (me, dpid) = (std::process::id(), daemon.pid());
    let ipc = track_of(&events, dpid, "ipc");
    // The expired request.
    let flow = s2m2_schemas::flow_id(&name, late_id);
    let request = async_begin(&events, dpid, flow, "request");
    assert_eq!(request.args["outcome"], "expired", "{request:?}");
    let span = async_slice(&events, dpid, flow, "request");
    within(
        async_slice(&events, dpid, flow, "queue wait"),
        span,
        "queue wait of the expired request",
    );
    let answer = one_slice(&events, (dpid, ipc), "error response", (&name, late_id));
    assert_eq!(answer.args["outcome"], "expired");
    within((answer.ts, answer.end()), span, "its error response");
    assert!(flow_in(&events, flow, "t", answer), "flow at the answer");
    let client = track_of(&events, me, &format!("client {name}"));
    let submitted = one_slice(&events, (me, client), "submit", (&name, late_id));
    assert!(flow_in(&events, flow, "s", submitted), "flow start");
    let read = one_slice(&events, (me, client), "read", (&name, late_id));
    assert!(flow_in(&events, flow, "f", read), "flow end at the read");
    assert!(answer.ts <= read.ts + SLACK_US);
    // The camera's frame.
    let lane = "stream/cam";
    let flow = s2m2_schemas::flow_id(lane, seq);
    let camera = track_of(&events, me, "camera cam");
    let fill = one_slice(&events, (me, camera), "fill", (lane, seq));
    let sent = one_slice(&events, (me, camera), "submit", (lane, seq));
    assert!(fill.end() <= sent.ts + SLACK_US);
    assert!(flow_in(&events, flow, "s", sent), "camera flow start");
    let receive = one_slice(&events, (dpid, ipc), "receive", (lane, seq));
    assert!(
        flow_in(&events, flow, "t", receive),
        "camera flow at receive"
    );
    assert!(sent.ts <= receive.ts + SLACK_US);
    let engine = track_of(&events, dpid, "engine");
    assert!(
        events.iter().any(|e| e.ph == "X"
            && e.pid == dpid
            && e.tid == engine
            && e.request() == Some(seq)
            && e.args["client"] == lane
            && flow_in(&events, flow, "t", e)),
        "the frame's units"
    );
    let subscriber = track_of(&events, me, &format!("depth subscriber cam (pid {me})"));
    let got = one_slice(&events, (me, subscriber), "read", (lane, seq));
    assert!(
        flow_in(&events, flow, "f", got),
        "camera flow end at the read"
    );
    assert!(receive.ts <= got.ts + SLACK_US);
    // The protobuf recording holds the same complete slices.
    let named: std::collections::HashMap<(u32, u64), String> = events
        .iter()
        .filter(|e| e.ph == "M" && e.name == "thread_name")
        .map(|e| {
            (
                (e.pid, e.tid),
                e.args["name"].as_str().unwrap_or_default().to_owned(),
            )
        })
        .collect();
    let mut from_json: Vec<(String, String)> = events
        .iter()
        .filter(|e| e.ph == "X")
        .map(|e| (named[&(e.pid, e.tid)].clone(), e.name.clone()))
        .collect();
    let (slices, processes) = perfetto_slices(&proto);
    assert!(processes.iter().any(|p| p == "s2m2d"), "{processes:?}");
    let tracks: std::collections::HashSet<&String> = named.values().collect();
    let mut from_proto: Vec<(String, String)> = slices
        .iter()
        .filter(|s| tracks.contains(&s.0))
        .map(|(t, n, _, _)| (t.clone(), n.clone()))
        .collect();
    from_json.sort();
    from_proto.sort();
    assert_eq!(from_proto, from_json);
    let _ = std::fs::remove_file(&config);
}

/// One protobuf field as read off the wire: its number and its varint or
/// its bytes (fixed64 and fixed32 values are read as varints of their bits).
#[derive(Debug)]
enum Field<'a> {
    Int(u64),
    Bytes(&'a [u8]),
}

/// The fields of one protobuf message, in order (proto wire format, as
/// protobuf's encoding guide gives it).
fn fields(mut b: &[u8]) -> Vec<(u32, Field<'_>)> {
    fn varint(b: &mut &[u8]) -> u64 {
        let mut v = 0u64;
        for shift in (0..64).step_by(7) {
            let (&byte, rest) = b.split_first().expect("a varint");
            *b = rest;
            v |= u64::from(byte & 0x7f) << shift;
            if byte & 0x80 == 0 {
                break;
            }
        }
        v
    }
    let mut out = Vec::new();
    while !b.is_empty() {
        let key = varint(&mut b);
        let number = (key >> 3) as u32;
        let value = match key & 7 {
            0 => Field::Int(varint(&mut b)),
            1 | 5 => {
                let n = if key & 7 == 1 { 8 } else { 4 };
                let (v, rest) = b.split_at(n);
                b = rest;
                let mut bytes = [0u8; 8];
                bytes[..n].copy_from_slice(v);
                Field::Int(u64::from_le_bytes(bytes))
            }
            2 => {
                let n = varint(&mut b) as usize;
                let (v, rest) = b.split_at(n);
                b = rest;
                Field::Bytes(v)
            }
            t => panic!("wire type {t}"),
        };
        out.push((number, value));
    }
    out
}

fn int(f: &[(u32, Field<'_>)], n: u32) -> Option<u64> {
    f.iter().find_map(|(k, v)| match v {
        Field::Int(i) if *k == n => Some(*i),
        _ => None,
    })
}

fn bytes<'a>(f: &[(u32, Field<'a>)], n: u32) -> Option<&'a [u8]> {
    f.iter().find_map(|(k, v)| match v {
        Field::Bytes(b) if *k == n => Some(*b),
        _ => None,
    })
}

fn text(f: &[(u32, Field<'_>)], n: u32) -> Option<String> {
    bytes(f, n).map(|b| String::from_utf8(b.to_vec()).expect("UTF-8"))
}

/// The complete slices of a Perfetto trace, as (track name, slice name,
/// begin ns, end ns), rebuilt from its packets: `Trace.packet` = 1;
/// `TracePacket.timestamp` = 8, `track_event` = 11, `track_descriptor` =
/// 60, `timestamp_clock_id` = 58; `TrackEvent.type` = 9 (1 begin, 2 end),
/// `track_uuid` = 11, `name` = 23; `TrackDescriptor.uuid` = 1, `name` = 2,
/// `process` = 3 (`pid` = 1, `process_name` = 6). Also the processes'
/// names. Every track's begins and ends must pair up in time order.
/// (track name, slice name, begin ns, end ns).
type Slice = (String, String, u64, u64);

fn perfetto_slices(path: &Path) -> (Vec<Slice>, Vec<String>) {
    let data = std::fs::read(path).expect("trace file");
    let mut names = std::collections::HashMap::new();
    let mut processes = Vec::new();
    let mut open: std::collections::HashMap<u64, Vec<(String, u64)>> = Default::default();
    let mut slices = Vec::new();
    let mut last_ts = 0;
    for (n, packet) in fields(&data) {
        assert_eq!(n, 1, "a Trace holds packets only");
        let Field::Bytes(packet) = packet else {
            panic!("a packet is a message")
        };
        let p = fields(packet);
        if let Some(d) = bytes(&p, 60) {
            let d = fields(d);
            let uuid = int(&d, 1).expect("a track's uuid");
            if let Some(proc) = bytes(&d, 3) {
                let proc = fields(proc);
                let name = text(&proc, 6).expect("a process name");
                assert!(int(&proc, 1).is_some(), "a process's pid");
                names.insert(uuid, name.clone());
                processes.push(name);
            } else {
                names.insert(uuid, text(&d, 2).expect("a track name"));
            }
        }
        if let Some(e) = bytes(&p, 11) {
            let ts = int(&p, 8).expect("an event's timestamp");
            assert_eq!(int(&p, 58), Some(3), "timestamps on CLOCK_MONOTONIC");
            assert!(ts >= last_ts, "packets in time order");
            last_ts = ts;
            let e = fields(e);
            let track = int(&e, 11).expect("an event's track");
            let stack = open.entry(track).or_default();
            match int(&e, 9) {
                Some(1) => stack.push((text(&e, 23).expect("a slice's name"), ts)),
                Some(2) => {
                    let (name, begin) = stack.pop().expect("an end after its begin");
                    let track = names.get(&track).expect("a described track").clone();
                    slices.push((track, name, begin, ts));
                }
                other => panic!("event type {other:?}"),
            }
        }
    }
    assert!(open.values().all(Vec::is_empty), "every slice ends");
    (slices, processes)
}

/// `--trace run.perfetto-trace` writes Perfetto's protobuf: the same slices
/// on the same tracks as the JSON trace of the same run, nested, on
/// `CLOCK_MONOTONIC`.
#[test]
fn infer_local_writes_perfetto_protobuf_with_the_slices_of_its_json() {
    let dir = scratch("infer-perfetto");
    let (json, proto) = (dir.join("run.json"), dir.join("run.perfetto-trace"));
    infer_traced(&dir, (96, 64), &["--threads", "1"], &json);
    infer_traced(&dir, (96, 64), &["--threads", "1"], &proto);
    let events = read_trace(&json);
    let track_name = |tid: u64| {
        events
            .iter()
            .find(|e| e.ph == "M" && e.name == "thread_name" && e.tid == tid)
            .map(|e| e.args["name"].as_str().unwrap_or_default().to_owned())
            .expect("a named track")
    };
    let mut from_json: Vec<(String, String)> = events
        .iter()
        .filter(|e| e.ph == "X")
        .map(|e| (track_name(e.tid), e.name.clone()))
        .collect();
    let (slices, processes) = perfetto_slices(&proto);
    assert_eq!(processes, ["s2m2 infer"]);
    let mut from_proto: Vec<(String, String)> = slices
        .iter()
        .map(|(t, n, _, _)| (t.clone(), n.clone()))
        .collect();
    from_json.sort();
    from_proto.sort();
    assert!(from_proto.len() >= 10, "{from_proto:?}");
    assert_eq!(from_proto, from_json);
    // The run's steps lie within the whole run.
    let whole = slices
        .iter()
        .find(|s| s.1 == "infer")
        .expect("the run's slice");
    for s in slices.iter().filter(|s| s.0 == "main") {
        assert!(s.2 >= whole.2 && s.3 <= whole.3, "{s:?} within {whole:?}");
    }
}

/// On a GPU with timestamp queries (lavapipe in CI), `infer --local
/// --trace` adds the device's own stage times on the device's track: per
/// pass, the network's stages in the order its units ran, back to back,
/// within the pass.
#[test]
fn infer_local_on_the_gpu_traces_the_devices_stage_times() {
    let adapters = s2m2_core::backend::gpu::list_adapters();
    if adapters.is_empty() {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        eprintln!("skipped: no GPU adapter");
        return;
    }
    let dir = scratch("infer-gpu-trace");
    let trace = dir.join("run.json");
    infer_traced(&dir, (64, 32), &["--backend", "wgpu"], &trace);
    let events = read_trace(&trace);
    let pid = events.first().expect("events").pid;
    let (main, engine) = (
        track_of(&events, pid, "main"),
        track_of(&events, pid, "engine"),
    );
    let device_track = events
        .iter()
        .find(|e| {
            e.ph == "M"
                && e.name == "thread_name"
                && e.args["name"]
                    .as_str()
                    .is_some_and(|n| n.starts_with("device: "))
        })
        .map(|e| e.tid);
    if !adapters.iter().any(|a| a.timestamp_query) {
        assert!(device_track.is_none(), "no timestamps, no device track");
        eprintln!("skipped: the adapter has no timestamp queries");
        return;
    }
    let device = device_track.expect("a device track");
    for pass in ["preview", "full"] {
        let span = events
            .iter()
            .find(|e| e.ph == "X" && e.tid == main && e.name == format!("{pass} pass"))
            .map(|e| (e.ts, e.end()))
            .expect("the pass");
        let on = |tid: u64| -> Vec<&Ev> {
            events
                .iter()
                .filter(|e| e.ph == "X" && e.tid == tid && e.args["pass"] == pass)
                .collect()
        };
        let stages = on(device);
        let mut unit_stages: Vec<&str> = on(engine).iter().map(|u| u.name.as_str()).collect();
        unit_stages.dedup();
        let names: Vec<&str> = stages.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, unit_stages, "{pass}: the device's stages");
        for s in &stages {
            within((s.ts, s.end()), span, &format!("{pass} device {}", s.name));
            assert_eq!(s.args["clock"], "gpu timestamps");
        }
        for pair in stages.windows(2) {
            assert!(
                (pair[0].end() - pair[1].ts).abs() <= SLACK_US,
                "{pass}: back to back: {pair:?}"
            );
        }
    }
}

/// A pseudo-terminal: the master's fd and the slave's file, `cols` × `rows`.
fn pseudo_terminal(cols: u16, rows: u16) -> (std::fs::File, std::fs::File) {
    use std::os::fd::FromRawFd;
    // SAFETY: plain libc calls on a descriptor this function owns; the
    // name buffer is NUL-terminated by ptsname_r on success.
    unsafe {
        let master = libc::posix_openpt(libc::O_RDWR | libc::O_NOCTTY);
        assert!(master >= 0, "posix_openpt");
        assert_eq!(libc::grantpt(master), 0, "grantpt");
        assert_eq!(libc::unlockpt(master), 0, "unlockpt");
        let size = libc::winsize {
            ws_row: rows,
            ws_col: cols,
            ws_xpixel: 0,
            ws_ypixel: 0,
        };
        assert_eq!(
            libc::ioctl(master, libc::TIOCSWINSZ, &size),
            0,
            "window size"
        );
        let mut name = [0 as libc::c_char; 128];
        assert_eq!(libc::ptsname_r(master, name.as_mut_ptr(), name.len()), 0);
        let path = std::ffi::CStr::from_ptr(name.as_ptr())
            .to_string_lossy()
            .into_owned();
        let slave = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .open(&path)
            .expect("the pseudo-terminal's slave");
        (std::fs::File::from_raw_fd(master), slave)
    }
}

/// `s2m2 top` on a terminal: it draws the daemon's view on the alternate
/// screen, quits on `q` with success and restores the terminal.
#[test]
fn top_in_a_terminal_draws_the_view_and_quits_on_q() {
    use std::io::{Read, Write};
    use std::os::unix::process::CommandExt;
    let prefix = unique_prefix("topterm");
    let daemon = Daemon::start(&prefix, &[]);
    let (mut master, slave) = pseudo_terminal(140, 30);
    let stdio = |f: &std::fs::File| Stdio::from(f.try_clone().expect("a slave fd"));
    let mut top = Command::new(s2m2_bin());
    top.args(["top", "--ipc-prefix", &prefix])
        .stdin(stdio(&slave))
        .stdout(stdio(&slave))
        .stderr(stdio(&slave));
    // SAFETY: only async-signal-safe calls between fork and exec: the child
    // leads a new session whose controlling terminal is the slave (its stdin).
    unsafe {
        top.pre_exec(|| {
            if libc::setsid() < 0 || libc::ioctl(0, libc::TIOCSCTTY, 0) < 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    let mut child = top.spawn().expect("s2m2 top starts");
    drop(slave);
    let screen = Arc::new(Mutex::new(Vec::<u8>::new()));
    let sink = Arc::clone(&screen);
    let mut reader = master.try_clone().expect("the master fd");
    std::thread::spawn(move || {
        let mut buf = [0u8; 4096];
        // Ends when the last slave closes (EIO).
        while let Ok(n) = reader.read(&mut buf) {
            if n == 0 {
                break;
            }
            sink.lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .extend_from_slice(&buf[..n]);
        }
    });
    let shown = |what: &str| {
        let s = screen
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        String::from_utf8_lossy(&s).contains(what)
    };
    // The view's words (the terminal's cursor moves between them): the
    // daemon's pid in its title line, the clients' table, the key help.
    let pid = format!("H{}", daemon.pid());
    assert!(
        wait_until(WAIT, || shown("s2m2d")
            && shown(&pid)
            && shown("clients")
            && shown("quits")),
        "top drew no view"
    );
    assert!(shown("\x1b[?1049h"), "the alternate screen");
    master.write_all(b"q").expect("type q");
    let mut status = None;
    assert!(
        wait_until(WAIT, || {
            status = child.try_wait().expect("top's status");
            status.is_some()
        }),
        "top did not quit on q"
    );
    assert!(status.is_some_and(|s| s.success()), "{status:?}");
    assert!(
        wait_until(WAIT, || shown("\x1b[?1049l")),
        "top left the alternate screen"
    );
}
