//! The `s2m2` command-line tool, run as a real process.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use s2m2_core::image_io::{self, FloatMap, Png16Kind, RgbImage};
use s2m2_tests::{data_file, s2m2_bin, workspace_root};

fn tiny_weights() -> PathBuf {
    workspace_root().join("core/tests/fixtures/tiny/weights.pth")
}

/// A fresh, empty scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir =
        Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    dir
}

/// Runs `s2m2 ARGS` to completion.
fn s2m2<I, S>(args: I) -> Output
where
    I: IntoIterator<Item = S>,
    S: AsRef<std::ffi::OsStr>,
{
    Command::new(s2m2_bin())
        .args(args)
        .output()
        .expect("run s2m2")
}

fn stdout(out: &Output) -> String {
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Asserts success, showing stderr otherwise.
#[track_caller]
fn assert_ok(out: &Output) {
    assert!(
        out.status.success(),
        "{}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        stdout(out),
        stderr(out)
    );
}

/// Asserts a non-zero exit whose stderr holds every one of `needles`.
#[track_caller]
fn assert_fails_with(out: &Output, needles: &[&str]) {
    assert!(
        !out.status.success(),
        "unexpected success\nstderr:\n{}",
        stderr(out)
    );
    let err = stderr(out);
    for needle in needles {
        assert!(err.contains(needle), "{needle:?} not in stderr:\n{err}");
    }
    assert!(!err.contains("panicked"), "panic:\n{err}");
}

/// A deterministic textured RGB image written as PNG.
fn write_test_png(path: &Path, width: usize, height: usize, shift: usize) {
    let data = (0..height)
        .flat_map(|y| (0..width).map(move |x| (x + shift, y)))
        .flat_map(|(x, y)| {
            let v = (x * 37 + y * 91) ^ (x * y);
            [(v % 251) as u8, (v / 3 % 241) as u8, (x * 11 % 256) as u8]
        })
        .collect();
    let img = RgbImage::new(width, height, data).expect("image size");
    image_io::write_rgb_png(path, &img).expect("write test png");
}

fn path_str(p: &Path) -> &str {
    p.to_str().expect("utf-8 path")
}

#[test]
fn infer_motorcycle_writes_every_format() {
    let (Some(left), Some(right)) = (
        data_file("motorcycle_left.png"),
        data_file("motorcycle_right.png"),
    ) else {
        return;
    };
    let dir = scratch("infer-motorcycle");
    let (disp_pfm, disp_png) = (dir.join("disp.pfm"), dir.join("disp.png"));
    let (conf_png, occ_pfm, color) = (
        dir.join("conf.png"),
        dir.join("occ.pfm"),
        dir.join("color.png"),
    );
    let (conf_pfm, occ_png) = (dir.join("conf.pfm"), dir.join("occ.png"));
    let weights = tiny_weights();
    let common = [
        "infer",
        "--local",
        "--model",
        path_str(&weights),
        "--left",
        path_str(&left),
        "--right",
        path_str(&right),
    ];

    let out = s2m2(common.iter().copied().chain([
        "--iters",
        "1",
        "--out-disparity",
        path_str(&disp_pfm),
        "--out-confidence",
        path_str(&conf_png),
        "--out-occlusion",
        path_str(&occ_pfm),
        "--color",
        path_str(&color),
    ]));
    assert_ok(&out);
    // The summary goes to stderr, stdout stays clean.
    let summary = stderr(&out);
    for needle in ["741x500", "features", "upsampling", "total"] {
        assert!(
            summary.contains(needle),
            "{needle:?} not in summary:\n{summary}"
        );
    }
    assert!(stdout(&out).is_empty(), "stdout: {}", stdout(&out));

    let out = s2m2(common.iter().copied().chain([
        "--iters",
        "1",
        "--out-disparity",
        path_str(&disp_png),
        "--out-confidence",
        path_str(&conf_pfm),
        "--out-occlusion",
        path_str(&occ_png),
    ]));
    assert_ok(&out);

    let sized = |map: &FloatMap, what: &str| {
        assert_eq!(
            (map.width, map.height, map.data.len()),
            (741, 500, 741 * 500),
            "{what}"
        );
    };
    let disp = image_io::read_pfm(&disp_pfm).expect("read disparity pfm");
    sized(&disp, "disparity pfm");
    assert!(
        disp.data.iter().all(|v| v.is_finite()),
        "non-finite disparity"
    );

    let disp16 = image_io::read_png16(&disp_png, Png16Kind::Disparity).expect("read disparity png");
    sized(&disp16, "disparity png");
    let mut compared = 0;
    for (&d, &q) in disp.data.iter().zip(&disp16.data) {
        // PNG16 holds round(d·256) for 0 < d < 256; anything else is 0 (= inf) or clamped.
        if d > 1.0 / 256.0 && d < 255.0 {
            assert!((d - q).abs() <= 1.0 / 256.0, "pfm {d} vs png {q}");
            compared += 1;
        } else if d <= 0.0 {
            assert!(q.is_infinite(), "pfm {d} vs png {q}");
        }
    }
    println!("{compared} of {} disparities compared", disp.data.len());

    for (path, kind) in [(&conf_png, "confidence png"), (&occ_png, "occlusion png")] {
        let map = image_io::read_png16(path, Png16Kind::Probability).expect("read probability png");
        sized(&map, kind);
        assert!(
            map.data.iter().all(|v| (0.0..=1.0).contains(v)),
            "{kind} outside [0, 1]"
        );
    }
    for (path, kind) in [(&occ_pfm, "occlusion pfm"), (&conf_pfm, "confidence pfm")] {
        let map = image_io::read_pfm(path).expect("read probability pfm");
        sized(&map, kind);
        assert!(map.data.iter().all(|v| v.is_finite()), "non-finite {kind}");
    }
    let conf = image_io::read_pfm(&conf_pfm).expect("read confidence pfm");
    assert!(
        conf.data.iter().all(|v| (0.0..=1.0).contains(v)),
        "confidence outside [0, 1]"
    );

    let rgb = image_io::read_rgb(&color).expect("read colour preview");
    assert_eq!(
        (rgb.width, rgb.height, rgb.data.len()),
        (741, 500, 741 * 500 * 3)
    );
    let raw = std::fs::read(&color).expect("read colour png bytes");
    // PNG IHDR: colour type 2 (truecolour RGB), bit depth 8.
    assert_eq!(&raw[1..4], b"PNG");
    assert_eq!((raw[24], raw[25]), (8, 2), "not an 8-bit RGB PNG");
}

#[test]
fn infer_small_synthetic_pair() {
    let dir = scratch("infer-small");
    let (left, right, disp) = (dir.join("l.png"), dir.join("r.png"), dir.join("d.pfm"));
    write_test_png(&left, 70, 45, 0);
    write_test_png(&right, 70, 45, 4);
    let out = s2m2([
        "infer",
        "--local",
        "--model",
        path_str(&tiny_weights()),
        "--left",
        path_str(&left),
        "--right",
        path_str(&right),
        "--out-disparity",
        path_str(&disp),
        "--iters",
        "0",
        "--threads",
        "1",
        "--allow-negative",
    ]);
    assert_ok(&out);
    let map = image_io::read_pfm(&disp).expect("read disparity");
    assert_eq!((map.width, map.height), (70, 45));
    assert!(map.data.iter().all(|v| v.is_finite()));
}

#[test]
fn infer_errors() {
    let dir = scratch("infer-errors");
    let (left, right, small) = (dir.join("l.png"), dir.join("r.png"), dir.join("small.png"));
    write_test_png(&left, 40, 30, 0);
    write_test_png(&right, 40, 30, 2);
    write_test_png(&small, 39, 30, 0);
    let disp = dir.join("d.pfm");
    let weights = tiny_weights();
    let run = |model: &Path, right: &Path, extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--local",
            "--model",
            path_str(model),
            "--left",
            path_str(&left),
            "--right",
            path_str(right),
            "--out-disparity",
            path_str(&disp),
        ];
        args.extend_from_slice(extra);
        s2m2(args)
    };

    let missing = dir.join("no-such-weights.pth");
    let out = run(&missing, &right, &[]);
    assert_fails_with(&out, &["error:", "no-such-weights.pth"]);

    let out = run(&weights, &small, &[]);
    assert_fails_with(&out, &["size", "40x30", "39x30"]);

    let out = run(&weights, &right, &["--iters", "7"]);
    assert_fails_with(&out, &["--iters", "7"]);

    let out = run(&weights, &right, &["--threads", "0"]);
    assert_fails_with(&out, &["--threads"]);

    let out = run(
        &weights,
        &right,
        &["--out-confidence", path_str(&dir.join("c.tiff"))],
    );
    assert_fails_with(&out, &["c.tiff", ".pfm or .png"]);

    let out = run(&weights, &dir.join("absent.png"), &[]);
    assert_fails_with(&out, &["absent.png"]);

    let not_a_model = dir.join("not-a-model.pth");
    std::fs::write(&not_a_model, b"hello").expect("write junk");
    let out = run(&not_a_model, &right, &[]);
    assert_fails_with(&out, &["not-a-model.pth", "not a checkpoint"]);

    let out = s2m2([
        "infer",
        "--local",
        "--engine",
        "s2m2",
        "--left",
        path_str(&left),
        "--right",
        path_str(&right),
        "--out-disparity",
        path_str(&disp),
    ]);
    assert_fails_with(&out, &["--engine s2m2 with --local needs --model"]);

    // The classical engine: a range wider than the frame, a bad penalty.
    let classical = |extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--local",
            "--left",
            path_str(&left),
            "--right",
            path_str(&right),
            "--out-disparity",
            path_str(&disp),
        ];
        args.extend_from_slice(extra);
        s2m2(args)
    };
    let out = classical(&["--max-disparity", "64"]);
    assert_fails_with(&out, &["disparity range 0..64", "40 pixels wide"]);
    let out = classical(&["--p1", "20", "--p2", "10"]);
    assert_fails_with(&out, &["p2", "p1 < p2"]);
    let out = classical(&["--engine", "sgm", "--bands", "2"]);
    assert_fails_with(&out, &["--bands"]);

    assert!(!disp.exists(), "no output on failure");
}

/// The README's first command: the classical engine on the Middlebury pair,
/// without a checkpoint, scored against the ground truth.
#[test]
fn infer_without_a_model_gives_real_depth_with_the_classical_engine() {
    let (Some(left), Some(right), Some(gt)) = (
        data_file("motorcycle_left.png"),
        data_file("motorcycle_right.png"),
        data_file("motorcycle_disp0GT.pfm"),
    ) else {
        return;
    };
    let dir = scratch("infer-classical");
    let (disp, conf, occ, color) = (
        dir.join("disp.pfm"),
        dir.join("conf.pfm"),
        dir.join("occ.pfm"),
        dir.join("color.png"),
    );
    let out = s2m2([
        "infer",
        "--local",
        "--left",
        path_str(&left),
        "--right",
        path_str(&right),
        "--max-disparity",
        "80",
        "--out-disparity",
        path_str(&disp),
        "--out-confidence",
        path_str(&conf),
        "--out-occlusion",
        path_str(&occ),
        "--color",
        path_str(&color),
    ]);
    assert_ok(&out);
    let said = stderr(&out);
    assert!(said.contains("classical engine"), "stderr: {said}");
    let report = eval_json(&disp, &gt);
    let bad2 = report["bad_2"].as_f64().expect("bad_2");
    // BENCHMARKS.md measures about 8 %; a broken engine gives > 60 %.
    assert!(bad2 < 20.0, "bad-2 {bad2} %");
    assert_eq!(report["missing_pixels"].as_u64(), Some(0), "dense output");
    // Confidence ranks the pixels: the confident half is far better.
    let d = image_io::read_pfm(&disp).expect("disparity");
    let c = image_io::read_pfm(&conf).expect("confidence");
    let g = image_io::read_pfm(&gt).expect("ground truth");
    let mut scored: Vec<(f32, bool)> = (0..g.data.len())
        .filter(|&i| g.data[i].is_finite() && g.data[i] > 0.0)
        .map(|i| (c.data[i], (d.data[i] - g.data[i]).abs() > 2.0))
        .collect();
    assert!(scored.iter().all(|(c, _)| (0.0..=1.0).contains(c)));
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let half = &scored[..scored.len() / 2];
    let bad_half = 100.0 * half.iter().filter(|s| s.1).count() as f64 / half.len() as f64;
    assert!(
        bad_half < bad2 / 2.0,
        "bad-2 of the confident half {bad_half} % vs {bad2} %"
    );
    // Without filling, the occluded and unreliable pixels are holes.
    let holes = dir.join("holes.pfm");
    let out = s2m2([
        "infer",
        "--local",
        "--engine",
        "sgm",
        "--no-fill",
        "--max-disparity",
        "80",
        "--left",
        path_str(&left),
        "--right",
        path_str(&right),
        "--out-disparity",
        path_str(&holes),
    ]);
    assert_ok(&out);
    let h = image_io::read_pfm(&holes).expect("holes");
    let nan = h.data.iter().filter(|v| v.is_nan()).count();
    assert!(nan > h.data.len() / 100, "{nan} holes");
    let same = h
        .data
        .iter()
        .zip(&d.data)
        .filter(|(a, _)| a.is_finite())
        .all(|(a, b)| a == b);
    assert!(same, "valid pixels are the same with and without filling");
}

fn eval_json(disp: &Path, gt: &Path) -> serde_json::Value {
    let out = s2m2([
        "eval",
        "--disparity",
        path_str(disp),
        "--gt",
        path_str(gt),
        "--json",
    ]);
    assert_ok(&out);
    serde_json::from_str(stdout(&out).trim()).expect("eval --json prints JSON")
}

#[test]
fn eval_against_ground_truth() {
    let Some(gt) = data_file("motorcycle_disp0GT.pfm") else {
        return;
    };
    let report = eval_json(&gt, &gt);
    assert_eq!(report["epe"].as_f64(), Some(0.0), "{report}");
    assert_eq!(report["bad_1"].as_f64(), Some(0.0), "{report}");
    assert!(
        report["valid_pixels"].as_u64().is_some_and(|n| n > 0),
        "{report}"
    );

    let dir = scratch("eval");
    let mut shifted = image_io::read_pfm(&gt).expect("read gt");
    shifted.data.iter_mut().for_each(|v| *v += 1.5);
    let shifted_path = dir.join("shifted.pfm");
    image_io::write_pfm(&shifted_path, &shifted).expect("write shifted");
    let report = eval_json(&shifted_path, &gt);
    let epe = report["epe"].as_f64().expect("epe is a number");
    assert!((epe - 1.5).abs() < 1e-3, "{report}");
    assert_eq!(report["bad_1"].as_f64(), Some(100.0), "{report}");

    // The table names every metric.
    let out = s2m2([
        "eval",
        "--disparity",
        path_str(&shifted_path),
        "--gt",
        path_str(&gt),
        "--max-disp",
        "100",
    ]);
    assert_ok(&out);
    let table = stdout(&out);
    for name in ["valid", "EPE", "RMS", "bad-0.5", "bad-4"] {
        assert!(
            table.lines().any(|l| l.starts_with(name)),
            "{name} not in\n{table}"
        );
    }

    // Different sizes, bad --max-disp, unreadable files.
    let small = FloatMap::new(2, 2, vec![1.0; 4]).expect("map");
    let small_path = dir.join("small.pfm");
    image_io::write_pfm(&small_path, &small).expect("write small");
    let out = s2m2([
        "eval",
        "--disparity",
        path_str(&small_path),
        "--gt",
        path_str(&gt),
    ]);
    assert_fails_with(&out, &["2x2", "741x500"]);
    let out = s2m2([
        "eval",
        "--disparity",
        path_str(&gt),
        "--gt",
        path_str(&gt),
        "--max-disp",
        "-3",
    ]);
    assert_fails_with(&out, &["--max-disp"]);
    let out = s2m2([
        "eval",
        "--disparity",
        path_str(&dir.join("gone.pfm")),
        "--gt",
        path_str(&gt),
    ]);
    assert_fails_with(&out, &["gone.pfm"]);
}

#[test]
fn inspect_tiny_fixture() {
    let out = s2m2(["inspect", path_str(&tiny_weights())]);
    assert_ok(&out);
    let text = stdout(&out);
    let field = |key: &str| {
        text.lines()
            .find_map(|l| {
                l.strip_prefix(key)
                    .filter(|rest| rest.starts_with(' '))
                    .map(str::trim)
            })
            .unwrap_or_else(|| panic!("no {key} line in\n{text}"))
    };
    assert_eq!(field("C"), "32");
    assert_eq!(field("N"), "1");
    assert_eq!(field("tensors"), "660");
    assert_eq!(field("size"), "custom");
    assert_eq!(field("valid"), "yes");
    let params: usize = field("parameters")
        .split_whitespace()
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("parameter count in\n{text}"));
    assert!(params > 1_000_000, "{params}");

    let dir = scratch("inspect");
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a checkpoint at all").expect("write junk");
    let out = s2m2(["inspect", path_str(&junk)]);
    assert_fails_with(&out, &["junk.safetensors"]);
}

#[test]
fn check_golden_tiny_passes() {
    let dir = workspace_root().join("core/tests/fixtures/tiny");
    let out = s2m2(["check-golden", path_str(&dir)]);
    assert_eq!(
        out.status.code(),
        Some(0),
        "stdout:\n{}\nstderr:\n{}",
        stdout(&out),
        stderr(&out)
    );
    let text = stdout(&out);
    assert_eq!(text.lines().last(), Some("golden tiny: PASS"), "{text}");

    let missing = scratch("golden-missing");
    let out = s2m2(["check-golden", path_str(&missing)]);
    assert_eq!(out.status.code(), Some(2), "stderr:\n{}", stderr(&out));
    assert!(stderr(&out).contains("error:"), "{}", stderr(&out));
}

#[test]
fn bench_model_json() {
    let out = s2m2([
        "bench-model",
        "--model",
        path_str(&tiny_weights()),
        "--size",
        "64x40",
        "--runs",
        "2",
        "--warmup",
        "0",
        "--iters",
        "1",
        "--threads",
        "2",
        "--json",
    ]);
    assert_ok(&out);
    let report: serde_json::Value =
        serde_json::from_str(stdout(&out).trim()).expect("bench --json prints JSON");
    assert_eq!(report["width"].as_u64(), Some(64), "{report}");
    assert_eq!(report["height"].as_u64(), Some(40), "{report}");
    assert_eq!(report["threads"].as_u64(), Some(2), "{report}");
    assert_eq!(
        report["runs_ms"].as_array().map(Vec::len),
        Some(2),
        "{report}"
    );
    let median = report["median_ms"].as_f64().expect("median");
    let min = report["min_ms"].as_f64().expect("min");
    assert!(min > 0.0 && min <= median, "{report}");
    let stages: Vec<&str> = report["stages_median_ms"]
        .as_array()
        .expect("stages")
        .iter()
        .filter_map(|s| s["stage"].as_str())
        .collect();
    for stage in s2m2_core::network::STAGES {
        assert!(stages.contains(&stage), "{stage} missing from {report}");
    }
    if cfg!(target_os = "linux") {
        assert!(
            report["peak_rss_mib"].as_f64().is_some_and(|m| m > 1.0),
            "{report}"
        );
    }

    for bad in ["0x40", "64x0", "64", "ax b", "64x40x3", ""] {
        let out = s2m2([
            "bench-model",
            "--model",
            path_str(&tiny_weights()),
            "--size",
            bad,
        ]);
        assert_fails_with(&out, &["--size"]);
    }
}

#[test]
fn devices_lists_the_adapters_as_json() {
    let out = s2m2(["devices", "--json"]);
    assert_ok(&out);
    let list: serde_json::Value = serde_json::from_str(&stdout(&out)).expect("JSON list");
    let list = list.as_array().expect("an array");
    if std::env::var_os("CI").is_some() {
        assert!(
            !list.is_empty(),
            "CI installs a Vulkan driver, so there is an adapter"
        );
    }
    for a in list {
        assert!(
            a["name"].is_string() && a["max_storage_buffer_binding_size"].is_u64(),
            "{a}"
        );
    }
    let text = s2m2(["devices"]);
    assert_ok(&text);
    if !list.is_empty() {
        assert!(stdout(&text).contains("storage binding"));
    }
}

/// Fails when wgpu finds no adapter, unless `S2M2_ALLOW_NO_GPU=1`: without
/// one, the process tests on wgpu (here and in `daemon.rs`) pass without
/// running, and this test is the one that says so in the summary.
#[test]
fn gpu_adapter_present_or_allowed() {
    if s2m2_core::backend::gpu::list_adapters().is_empty() {
        let allowed = std::env::var_os("S2M2_ALLOW_NO_GPU").is_some_and(|v| v == "1");
        assert!(
            allowed,
            "no GPU adapter, so the process tests on wgpu skipped without running. Install a \
             Vulkan driver (Debian: apt-get install mesa-vulkan-drivers libvulkan1), or set \
             S2M2_ALLOW_NO_GPU=1 to accept the skip"
        );
        println!("skipped (S2M2_ALLOW_NO_GPU=1): no GPU adapter");
    }
}

/// Whether wgpu finds an adapter; outside CI the GPU tests skip without one.
fn gpu_available() -> bool {
    let any = !s2m2_core::backend::gpu::list_adapters().is_empty();
    if !any {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI installs a Vulkan driver"
        );
        eprintln!("skipped: no GPU adapter");
    }
    any
}

#[test]
fn bench_model_and_check_golden_on_wgpu() {
    if !gpu_available() {
        return;
    }
    let out = s2m2([
        "bench-model",
        "--model",
        path_str(&tiny_weights()),
        "--size",
        "64x40",
        "--runs",
        "2",
        "--warmup",
        "1",
        "--iters",
        "1",
        "--backend",
        "wgpu",
        "--json",
    ]);
    assert_ok(&out);
    let report: serde_json::Value =
        serde_json::from_str(stdout(&out).trim()).expect("bench --json prints JSON");
    assert_eq!(report["backend"].as_str(), Some("wgpu"), "{report}");
    assert!(
        report["device"]
            .as_str()
            .is_some_and(|d| d.starts_with("wgpu (")),
        "{report}"
    );
    let mib = report["device_memory_high_water_mib"]
        .as_f64()
        .expect("device memory reported");
    assert!(mib > 0.0 && mib < 1024.0, "{report}");
    let stages = report["stages_median_ms"].as_array().expect("stages");
    assert!(
        stages.iter().any(|s| s["stage"] == "global_matching"),
        "{report}"
    );
    assert!(
        report["median_ms"].as_f64().is_some_and(|v| v > 0.0),
        "{report}"
    );

    let tiny = workspace_root().join("core/tests/fixtures/tiny");
    let out = s2m2(["check-golden", path_str(&tiny), "--backend", "wgpu"]);
    assert_ok(&out);
    let text = stdout(&out);
    assert!(
        text.starts_with("on wgpu (") && text.contains("golden tiny: PASS"),
        "{text}"
    );
}

#[test]
fn backend_flags_are_checked() {
    let dir = scratch("flags");
    let (l, r, d) = (dir.join("l.png"), dir.join("r.png"), dir.join("d.pfm"));
    write_test_png(&l, 40, 24, 2);
    write_test_png(&r, 40, 24, 0);
    let common = [
        "infer",
        "--left",
        path_str(&l),
        "--right",
        path_str(&r),
        "--out-disparity",
        path_str(&d),
    ];
    // Backend flags without --local: the daemon chooses its own backend.
    let out = s2m2(common.iter().copied().chain(["--backend", "cpu"]));
    assert_fails_with(&out, &["--backend", "--local"]);
    let weights = tiny_weights();
    let local = ["--local", "--model", path_str(&weights)];
    let out = s2m2(
        common
            .iter()
            .copied()
            .chain(local)
            .chain(["--backend", "metal"]),
    );
    assert_fails_with(&out, &["unknown backend", "cpu, wgpu or auto"]);
    let out = s2m2(
        common
            .iter()
            .copied()
            .chain(local)
            .chain(["--backend", "cpu", "--f16"]),
    );
    assert_fails_with(&out, &["half precision", "cpu"]);
    let out = s2m2(common.iter().copied().chain(local).chain([
        "--backend",
        "wgpu",
        "--adapter",
        "no-such-adapter-xyz",
    ]));
    assert_fails_with(&out, &["no-such-adapter-xyz"]);
}

/// `s2m2 plan --json` for the tiny fixture: 1 iteration, 2 threads, `extra`.
fn plan_json(size: &str, extra: &[&str]) -> serde_json::Value {
    let weights = tiny_weights();
    let mut args = vec![
        "plan",
        "--model",
        path_str(&weights),
        "--size",
        size,
        "--iters",
        "1",
        "--threads",
        "2",
        "--json",
    ];
    args.extend_from_slice(extra);
    let out = s2m2(args);
    assert_ok(&out);
    serde_json::from_str(stdout(&out).trim()).expect("plan --json prints JSON")
}

fn field_u64(v: &serde_json::Value, key: &str) -> u64 {
    v[key]
        .as_u64()
        .unwrap_or_else(|| panic!("no integer {key} in {v}"))
}

/// The request's minimum and open (unbudgeted) peak for a frame.
fn minimum_and_open_peak(size: &str, extra: &[&str]) -> (u64, u64) {
    let open = plan_json(size, extra);
    let (min, peak) = (
        field_u64(&open, "minimum_bytes"),
        field_u64(&open, "peak_bytes"),
    );
    assert!(0 < min && min <= peak, "{open}");
    (min, peak)
}

#[test]
fn plan_fits_the_budget_and_names_the_minimum_below_it() {
    for (size, (w, h)) in [
        ("64x40", (64, 40)),
        ("320x240", (320, 240)),
        ("741x500", (741, 500)),
    ] {
        let open = plan_json(size, &[]);
        let (min, peak) = (
            field_u64(&open, "minimum_bytes"),
            field_u64(&open, "peak_bytes"),
        );
        assert!(0 < min && min <= peak, "{open}");
        assert_eq!(
            (field_u64(&open, "width"), field_u64(&open, "height")),
            (w, h)
        );
        assert!(
            open["memory_budget_bytes"].is_null() && open["preview"].is_null(),
            "{open}"
        );
        let units = open["full"]["units"].as_array().expect("units");
        assert_eq!(units.len() as u64, field_u64(&open, "units"), "{open}");
        for u in units {
            assert!(u["stage"].is_string() && u["gflop"].is_f64(), "{u}");
            assert!(
                u["predicted_ms"].is_f64() && u["peak_bytes"].is_u64(),
                "{u}"
            );
        }
        assert!(open["full"]["settings"]["band_floats"].is_u64(), "{open}");

        for budget in [min, min + (peak - min) / 2, peak] {
            let b = budget.to_string();
            let p = plan_json(size, &["--memory-budget", &b]);
            assert!(
                field_u64(&p, "peak_bytes") <= budget,
                "{size} under {budget}: {p}"
            );
            assert_eq!(field_u64(&p, "memory_budget_bytes"), budget, "{p}");
            assert!(field_u64(&p, "units") >= field_u64(&open, "units"), "{p}");
        }

        // One byte short of the minimum: refused, naming the minimum the
        // unbudgeted plan reports.
        let weights = tiny_weights();
        let short = (min - 1).to_string();
        let out = s2m2([
            "plan",
            "--model",
            path_str(&weights),
            "--size",
            size,
            "--iters",
            "1",
            "--threads",
            "2",
            "--memory-budget",
            &short,
        ]);
        let minimum = format!("minimum {min} bytes");
        let readable = s2m2_core::plan::fmt_bytes(min);
        assert_fails_with(&out, &[&minimum, &readable, size]);
    }

    // A preview pass: its own size, counted in the request's units and peak.
    let p = plan_json("741x500", &["--preview", "4"]);
    let preview = &p["preview"];
    assert_eq!(field_u64(preview, "scale"), 4, "{p}");
    assert_eq!(
        (field_u64(preview, "width"), field_u64(preview, "height")),
        (186, 125)
    );
    let units = preview["units"].as_array().map(Vec::len).unwrap_or(0)
        + p["full"]["units"].as_array().map(Vec::len).unwrap_or(0);
    assert_eq!(units as u64, field_u64(&p, "units"), "{p}");
    assert!(
        field_u64(&p, "peak_bytes") >= field_u64(preview, "peak_bytes"),
        "{p}"
    );

    // The text form names the passes; bad values are refused.
    let weights = tiny_weights();
    let base = ["plan", "--model", path_str(&weights), "--size", "64x40"];
    let out = s2m2(base.iter().copied().chain(["--preview", "2"]));
    assert_ok(&out);
    let text = stdout(&out);
    for needle in ["full pass", "preview pass (1/2)", "units", "minimum"] {
        assert!(text.contains(needle), "{needle:?} not in\n{text}");
    }
    let out = s2m2(base.iter().copied().chain(["--preview", "3"]));
    assert_fails_with(&out, &["--preview", "2 or 4"]);
    let out = s2m2(base.iter().copied().chain(["--memory-budget", "lots"]));
    assert_fails_with(&out, &["--memory-budget", "lots"]);
    let out = s2m2(base.iter().copied().chain(["--backend", "auto"]));
    assert_fails_with(&out, &["--backend", "cpu or wgpu"]);
}

#[test]
fn infer_local_under_a_budget_with_a_preview_matches_the_open_run() {
    let dir = scratch("infer-budget");
    let (left, right) = (dir.join("l.png"), dir.join("r.png"));
    write_test_png(&left, 320, 240, 0);
    write_test_png(&right, 320, 240, 5);
    let weights = tiny_weights();
    let infer = |extra: &[&str]| {
        let mut args = vec![
            "infer",
            "--local",
            "--backend",
            "cpu",
            "--model",
            path_str(&weights),
            "--left",
            path_str(&left),
            "--right",
            path_str(&right),
            "--iters",
            "1",
            "--threads",
            "2",
        ];
        args.extend_from_slice(extra);
        s2m2(args)
    };
    let (open, banded) = (dir.join("open.pfm"), dir.join("banded.pfm"));
    let out = infer(&["--out-disparity", path_str(&open)]);
    assert_ok(&out);

    // A budget a third of the way from the minimum to the open peak, for
    // the frame and its 1/4 preview: the plan must band the frame.
    let (min, peak) = minimum_and_open_peak("320x240", &["--preview", "4"]);
    let budget = (min + (peak - min) / 3).to_string();
    let budgeted = plan_json("320x240", &["--preview", "4", "--memory-budget", &budget]);
    let open_plan = plan_json("320x240", &["--preview", "4"]);
    assert!(
        field_u64(&budgeted, "units") > field_u64(&open_plan, "units"),
        "the budget should cut the frame into more units: {budgeted}"
    );
    let preview = dir.join("preview.pfm");
    let out = infer(&[
        "--out-disparity",
        path_str(&banded),
        "--memory-budget",
        &budget,
        "--preview",
        path_str(&preview),
    ]);
    assert_ok(&out);
    let err = stderr(&out);
    let units = format!("plan: {} units", field_u64(&budgeted, "units"));
    for needle in [units.as_str(), "preview (1/4, 80x60) after", "final after"] {
        assert!(err.contains(needle), "{needle:?} not in\n{err}");
    }
    assert!(
        err.find("preview (1/4")
            .is_some_and(|p| err.find("final after").is_some_and(|f| p < f)),
        "the preview comes first:\n{err}"
    );
    let bits = |m: &FloatMap| m.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    let a = image_io::read_pfm(&open).expect("read the open disparity");
    let b = image_io::read_pfm(&banded).expect("read the banded disparity");
    assert_eq!((b.width, b.height), (320, 240));
    assert!(
        bits(&a) == bits(&b),
        "the budgeted run changed the disparity"
    );
    let p = image_io::read_pfm(&preview).expect("read the preview");
    assert_eq!((p.width, p.height), (80, 60));
    assert!(p.data.iter().all(|v| v.is_finite()), "non-finite preview");

    // A 1/2 preview as 16-bit PNG, by extension.
    let (preview_png, again) = (dir.join("preview.png"), dir.join("again.pfm"));
    let out = infer(&[
        "--out-disparity",
        path_str(&again),
        "--preview",
        path_str(&preview_png),
        "--preview-scale",
        "2",
    ]);
    assert_ok(&out);
    assert!(
        stderr(&out).contains("preview (1/2, 160x120) after"),
        "{}",
        stderr(&out)
    );
    let p = image_io::read_png16(&preview_png, Png16Kind::Disparity).expect("read the png preview");
    assert_eq!((p.width, p.height), (160, 120));

    // Below the minimum: refused with the minimum, nothing written.
    let (failed, failed_preview) = (dir.join("failed.pfm"), dir.join("failed-preview.pfm"));
    let short = (min - 1).to_string();
    let out = infer(&[
        "--out-disparity",
        path_str(&failed),
        "--memory-budget",
        &short,
        "--preview",
        path_str(&failed_preview),
    ]);
    let minimum = format!("minimum {min} bytes");
    assert_fails_with(&out, &[&minimum]);
    assert!(
        !failed.exists() && !failed_preview.exists(),
        "no output on failure"
    );

    // --preview-scale needs --preview; the preview needs a map extension.
    let out = infer(&["--out-disparity", path_str(&failed), "--preview-scale", "2"]);
    assert_fails_with(&out, &["--preview"]);
    let out = infer(&["--out-disparity", path_str(&failed), "--preview", "p.tiff"]);
    assert_fails_with(&out, &["--preview", ".pfm or .png"]);
}

#[test]
fn bench_model_working_memory_stays_within_the_budget() {
    // 640x480 needs bands below its open peak; the budget lies halfway
    // between the minimum and that peak.
    let (min, peak) = minimum_and_open_peak("640x480", &[]);
    let budget = min + (peak - min) / 2;
    let b = budget.to_string();
    let weights = tiny_weights();
    let out = s2m2([
        "bench-model",
        "--model",
        path_str(&weights),
        "--backend",
        "cpu",
        "--size",
        "640x480",
        "--runs",
        "1",
        "--warmup",
        "1",
        "--iters",
        "1",
        "--threads",
        "2",
        "--memory-budget",
        &b,
        "--json",
    ]);
    assert_ok(&out);
    let report: serde_json::Value =
        serde_json::from_str(stdout(&out).trim()).expect("bench --json prints JSON");
    let predicted = field_u64(&report, "predicted_peak_bytes");
    assert_eq!(
        field_u64(&report, "memory_budget_bytes"),
        budget,
        "{report}"
    );
    assert_eq!(field_u64(&report, "minimum_budget_bytes"), min, "{report}");
    assert!(predicted <= budget, "{report}");
    let budgeted_plan = plan_json("640x480", &["--memory-budget", &b]);
    assert_eq!(
        predicted,
        field_u64(&budgeted_plan, "peak_bytes"),
        "{report}"
    );
    assert_eq!(
        field_u64(&report, "units"),
        field_u64(&budgeted_plan, "units"),
        "{report}"
    );
    if !cfg!(target_os = "linux") {
        return;
    }
    let baseline = field_u64(&report, "baseline_rss_bytes");
    let working = field_u64(&report, "working_peak_bytes");
    println!(
        "640x480 under {budget} B: predicted {predicted} B, measured {working} B above {baseline} B (reset: {})",
        report["peak_reset"]
    );
    assert!(baseline > 0, "{report}");
    // The pass holds at least the network input and its output planes.
    assert!(working >= 3 * 4 * 640 * 480, "{report}");
    assert!(
        working <= budget,
        "measured {working} B above the budget {budget} B: {report}"
    );
}

/// `s2m2 infer --local --left L --right R` and `rest`.
fn infer_pair(left: &Path, right: &Path, rest: &[&str]) -> Output {
    let mut args = vec![
        "infer",
        "--local",
        "--left",
        path_str(left),
        "--right",
        path_str(right),
    ];
    args.extend_from_slice(rest);
    s2m2(args)
}

/// `infer --calib calib.txt --out-depth --out-points`: the depth of every
/// pixel is f·B / (d + doffs) of the disparity written beside it where the
/// confidence reaches the threshold, 0 elsewhere (PFM metres, PNG
/// millimetres), and the PLY holds one point per sure, visible pixel with
/// its colour, at the hand-computed position.
#[test]
fn infer_with_a_calibration_writes_depth_and_a_point_cloud() {
    let dir = scratch("infer-depth");
    let (w, h) = (96, 64);
    let (left, right) = (dir.join("l.png"), dir.join("r.png"));
    write_test_png(&left, w, h, 0);
    write_test_png(&right, w, h, 4);
    // f = 500 px, principal point (48, 32), doffs 2 px, baseline 120 mm.
    let calib = dir.join("calib.txt");
    std::fs::write(
        &calib,
        "cam0=[500 0 48; 0 500 32; 0 0 1]\ncam1=[500 0 50; 0 500 32; 0 0 1]\n\
         doffs=2\nbaseline=120\nwidth=96\nheight=64\nndisp=32\n",
    )
    .expect("calib");
    let f = |name: &str| dir.join(name);
    let out = infer_pair(
        &left,
        &right,
        &[
            "--out-disparity",
            path_str(&f("d.pfm")),
            "--out-confidence",
            path_str(&f("c.pfm")),
            "--out-occlusion",
            path_str(&f("o.pfm")),
            "--calib",
            path_str(&calib),
            "--out-depth",
            path_str(&f("z.pfm")),
            "--out-points",
            path_str(&f("cloud.ply")),
            "--min-confidence",
            "0.3",
        ],
    );
    assert_ok(&out);
    let read = |name: &str| image_io::read_pfm(&f(name)).expect("a map").data;
    let (d, c, o, z) = (read("d.pfm"), read("c.pfm"), read("o.pfm"), read("z.pfm"));
    let depth = |d: f32| 500.0 * 0.12 / (f64::from(d) + 2.0);
    let mut expected_points = Vec::new();
    for i in 0..w * h {
        let has = d[i].is_finite() && f64::from(d[i]) + 2.0 > 0.0 && c[i] >= 0.3;
        if has {
            let want = depth(d[i]);
            assert!((f64::from(z[i]) - want).abs() < 1e-5 * want, "pixel {i}");
            if o[i] >= 0.5 {
                let (x, y) = ((i % w) as f64, (i / w) as f64);
                expected_points.push([(x - 48.0) * want / 500.0, (y - 32.0) * want / 500.0, want]);
            }
        } else {
            assert_eq!(z[i], 0.0, "pixel {i} has no depth");
        }
    }
    assert!(
        expected_points.len() > w * h / 4,
        "{} points",
        expected_points.len()
    );
    // The PLY: its header, then x y z (f32) r g b (u8) confidence (f32).
    let ply = std::fs::read(f("cloud.ply")).expect("the cloud");
    let end = b"end_header\n";
    let at = ply
        .windows(end.len())
        .position(|s| s == end)
        .expect("a header")
        + end.len();
    let header = String::from_utf8_lossy(&ply[..at]);
    assert!(header.starts_with("ply\nformat binary_little_endian 1.0\n"));
    assert!(header.contains(&format!("element vertex {}\n", expected_points.len())));
    let body = &ply[at..];
    assert_eq!(body.len(), expected_points.len() * 19);
    let f32_at = |b: &[u8]| f32::from_le_bytes(b.try_into().expect("4 bytes"));
    for (v, want) in body.chunks_exact(19).zip(&expected_points) {
        for k in 0..3 {
            let got = f64::from(f32_at(&v[4 * k..4 * k + 4]));
            assert!(
                (got - want[k]).abs() <= 1e-5 * want[2],
                "{got} against {want:?}"
            );
        }
    }
    // Depth as a 16-bit PNG in millimetres, and the refusals.
    let png = f("z.png");
    let args = |depth_out: &Path, calib: &Path| {
        infer_pair(
            &left,
            &right,
            &[
                "--out-disparity",
                path_str(&f("d2.pfm")),
                "--calib",
                path_str(calib),
                "--out-depth",
                path_str(depth_out),
                "--min-confidence",
                "0.3",
            ],
        )
    };
    assert_ok(&args(&png, &calib));
    let mm = image_io::read_png16(&png, Png16Kind::DepthMm)
        .expect("a depth png")
        .data;
    for i in 0..w * h {
        assert!((f64::from(mm[i]) - (f64::from(z[i]) * 1000.0).round() / 1000.0).abs() < 1e-6);
    }
    let wrong = dir.join("wrong.txt");
    std::fs::write(
        &wrong,
        "cam0=[500 0 48; 0 500 32; 0 0 1]\ndoffs=2\nwidth=96\nheight=64\n",
    )
    .expect("calib");
    assert_fails_with(&args(&png, &wrong), &["`baseline`", "wrong.txt"]);
    std::fs::write(
        &wrong,
        "cam0=[500 0 48; 0 500 32; 0 0 1]\ndoffs=2\nbaseline=1\nwidth=192\nheight=128\n",
    )
    .expect("calib");
    assert_fails_with(&args(&png, &wrong), &["192x128", "96x64"]);
    let out = infer_pair(
        &left,
        &right,
        &[
            "--out-disparity",
            path_str(&f("d3.pfm")),
            "--out-depth",
            path_str(&png),
        ],
    );
    assert_fails_with(&out, &["--calib"]);
}

/// A raw OpenCV calibration (`K1 D1 K2 D2 R T`) makes `infer` rectify the
/// pair first. For two identical distortion-free cameras side by side the
/// rectification is the identity, so the run gives the disparity and
/// depth of the same pair with the equivalent rectified `calib.txt`.
#[test]
fn infer_with_a_raw_calibration_rectifies_the_pair_first() {
    let dir = scratch("infer-raw-calib");
    let (w, h) = (96, 64);
    let (left, right) = (dir.join("l.png"), dir.join("r.png"));
    write_test_png(&left, w, h, 0);
    write_test_png(&right, w, h, 4);
    let k = "[ 500., 0., 47.5, 0., 500., 31.5, 0., 0., 1. ]";
    let matrix = |name: &str, rows: usize, cols: usize, data: &str| {
        format!(
            "{name}: !!opencv-matrix\n   rows: {rows}\n   cols: {cols}\n   dt: d\n   data: {data}\n"
        )
    };
    let raw = dir.join("raw.yml");
    std::fs::write(
        &raw,
        format!(
            "%YAML:1.0\n---\nimage_width: 96\nimage_height: 64\n{}{}{}{}{}{}",
            matrix("K1", 3, 3, k),
            matrix("D1", 1, 5, "[ 0., 0., 0., 0., 0. ]"),
            matrix("K2", 3, 3, k),
            matrix("D2", 1, 5, "[ 0., 0., 0., 0., 0. ]"),
            matrix("R", 3, 3, "[ 1., 0., 0., 0., 1., 0., 0., 0., 1. ]"),
            matrix("T", 3, 1, "[ -0.12, 0., 0. ]"),
        ),
    )
    .expect("raw calibration");
    let rectified = dir.join("calib.txt");
    std::fs::write(
        &rectified,
        "cam0=[500 0 47.5; 0 500 31.5; 0 0 1]\ncam1=[500 0 47.5; 0 500 31.5; 0 0 1]\n\
         doffs=0\nbaseline=120\nwidth=96\nheight=64\n",
    )
    .expect("calib");
    let run = |calib: &Path, tag: &str| {
        let (d, z) = (
            dir.join(format!("d-{tag}.pfm")),
            dir.join(format!("z-{tag}.pfm")),
        );
        let out = infer_pair(
            &left,
            &right,
            &[
                "--out-disparity",
                path_str(&d),
                "--calib",
                path_str(calib),
                "--out-depth",
                path_str(&z),
            ],
        );
        assert_ok(&out);
        let read = |p: &Path| image_io::read_pfm(p).expect("a map").data;
        (read(&d), read(&z), stderr(&out))
    };
    let (d_raw, z_raw, said) = run(&raw, "raw");
    let (d_rect, z_rect, _) = run(&rectified, "rectified");
    assert!(said.contains("rectified the pair"), "{said}");
    let same = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
    assert!(
        same(&d_raw, &d_rect),
        "the identity rectification changed the pair"
    );
    for (a, b) in z_raw.iter().zip(&z_rect) {
        assert!((a - b).abs() <= 1e-5 * b.abs(), "{a} against {b}");
    }
    assert!(z_raw.iter().filter(|z| **z > 0.0).count() > w * h / 4);
    // A raw calibration without T names it.
    let no_t = dir.join("no-t.yml");
    let text = std::fs::read_to_string(&raw).expect("raw");
    std::fs::write(&no_t, &text[..text.find("T: ").expect("T")]).expect("write");
    let out = infer_pair(
        &left,
        &right,
        &[
            "--out-disparity",
            path_str(&dir.join("d.pfm")),
            "--calib",
            path_str(&no_t),
            "--out-depth",
            path_str(&dir.join("z.pfm")),
        ],
    );
    assert_fails_with(&out, &["no-t.yml"]);
}
