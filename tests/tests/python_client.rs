//! The Python client package (`python/`, `s2m2` on top of iceoryx2's Python
//! bindings) against the Rust side.
//!
//! The Python comes from `S2M2_PYTHON` (a virtual environment's `python`
//! with the package installed: `pip install ./python`; `.ci/run` makes
//! one). Without it, or when it cannot import `s2m2`, the tests print that
//! they skipped; with `CI` set they fail instead.
//!
//! * The package's own unit test (`python/tests/test_wire.py`: the header
//!   layouts of schemas/README.md, the option checks, the refusals as
//!   exceptions) passes, every code it defines has the value and the
//!   name of the Rust one, and every header field has the offset and size
//!   of the Rust field (`offset_of!`).
//! * Against a daemon on the tiny checkpoint, `python/tests/test_against_daemon.py`
//!   sends the Middlebury pair to the classical engine and a synthetic pair
//!   to the network, each as packed RGB8 through `Client.infer` and as BGR8
//!   with padded rows through the producer API (a preview first, then the
//!   final answer), and six malformed requests. Every plane it writes is
//!   bit for bit the plane `s2m2 infer --local` writes for the same pair
//!   and options; the planes and the loaned images lie in the prefix's
//!   /dev/shm files (zero copy); each malformed request raised
//!   `InvalidRequest` with its reason. The daemon has one rectified rig
//!   (a Middlebury `calib.txt` for the classical case's frames, with a
//!   confidence threshold): the classical case asks for depth with it, and
//!   the depth plane is bit for bit `depth_map` of the CLI's disparity and
//!   confidence; depth without a rig, an unknown rig and a frame of another
//!   size are refused with their reasons.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use std::mem::{offset_of, size_of};

use s2m2_core::depth::{depth_map, read_calibration};
use s2m2_core::image_io::{self, RgbImage};
use s2m2_schemas::{
    BackendKind, Engine, Outputs, PAYLOAD_ALIGNMENT, PROTOCOL_MAGIC, PROTOCOL_VERSION, PixelFormat,
    REQUEST_HEADER_SIZE, RESPONSE_HEADER_SIZE, Reason, RequestHeader, ResponseHeader, Stage,
    Status, TIMINGS_SIZE, Timings,
};
use s2m2_tests::daemon::{Daemon, textured, tiny_checkpoint, unique_prefix};
use s2m2_tests::{data_file, s2m2_bin, workspace_root};
use serde_json::{Value, json};

const PLANES: [&str; 3] = ["disparity", "confidence", "occlusion"];

/// The Python to run, or `None` (after printing why) outside CI.
///
/// # Panics
/// When `CI` is set and there is no usable Python.
fn python() -> Option<PathBuf> {
    let skip = |why: String| -> Option<PathBuf> {
        assert!(
            std::env::var_os("CI").is_none(),
            "{why} (CI must run the Python client's tests: see .ci/run)"
        );
        println!("skipped: {why}");
        None
    };
    let Some(py) = std::env::var_os("S2M2_PYTHON").map(PathBuf::from) else {
        return skip(
            "S2M2_PYTHON is not set: point it at a Python with the client installed \
             (python3 -m venv v && v/bin/pip install ./python; S2M2_PYTHON=v/bin/python)"
                .into(),
        );
    };
    match Command::new(&py)
        .args(["-c", "import s2m2, iceoryx2, numpy"])
        .output()
    {
        Ok(out) if out.status.success() => Some(py),
        Ok(out) => skip(format!(
            "{} cannot import s2m2 (pip install ./python into it): {}",
            py.display(),
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Err(e) => skip(format!("cannot run S2M2_PYTHON={}: {e}", py.display())),
    }
}

/// A fresh, empty scratch folder for one test.
fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("python-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("create scratch folder");
    dir
}

/// Asserts that a child succeeded, showing what it printed otherwise.
#[track_caller]
fn assert_ok(what: &str, out: &Output) {
    assert!(
        out.status.success(),
        "{what}: {}\nstdout:\n{}\nstderr:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

fn python_dir() -> PathBuf {
    workspace_root().join("python")
}

/// Prints the package's codes and sizes as JSON: `{kind: {value: name}}`.
const DUMP_CODES: &str = r#"
import json, s2m2, s2m2.wire as w
codes = {
    cls.__name__: {str(int(m)): m.wire_name for m in cls}
    for cls in (s2m2.Status, s2m2.Reason, s2m2.PixelFormat, s2m2.Engine, s2m2.BackendKind, s2m2.Stage)
}
codes["Outputs"] = {str(int(m)): n.lower() for n, m in s2m2.Outputs.__members__.items()}
codes["bytes_per_pixel"] = {str(int(p)): p.bytes_per_pixel for p in s2m2.PixelFormat}
codes["sizes"] = {"request": w.REQUEST_HEADER_SIZE, "response": w.RESPONSE_HEADER_SIZE,
                  "timings": w.TIMINGS_SIZE, "magic": s2m2.PROTOCOL_MAGIC,
                  "alignment": s2m2.PAYLOAD_ALIGNMENT, "version": s2m2.PROTOCOL_VERSION}
codes["fields"] = {
    cls.type_name(): [[n, getattr(cls, n).offset, getattr(cls, n).size] for n, _ in cls._fields_]
    for cls in (s2m2.RequestHeader, s2m2.ResponseHeader, s2m2.Timings)
}
print(json.dumps(codes))
"#;

#[test]
fn python_wire_mirrors_pass_their_unit_test_and_match_the_rust_codes() {
    let Some(py) = python() else {
        return;
    };
    let out = Command::new(&py)
        .arg(python_dir().join("tests/test_wire.py"))
        .output()
        .expect("run test_wire.py");
    assert_ok("python/tests/test_wire.py", &out);
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(said.contains("OK"), "unittest's summary: {said}");

    let out = Command::new(&py)
        .args(["-c", DUMP_CODES])
        .output()
        .expect("dump codes");
    assert_ok("dumping the package's codes", &out);
    let codes: Value = serde_json::from_slice(&out.stdout).expect("codes JSON");
    let kind = |name: &str| -> Vec<(u32, String)> {
        codes[name]
            .as_object()
            .unwrap_or_else(|| panic!("{name} in {codes}"))
            .iter()
            .map(|(v, n)| {
                (
                    v.parse().expect("code"),
                    n.as_str().expect("name").to_owned(),
                )
            })
            .collect()
    };
    // Every code the package defines is the Rust code of that value, by
    // name; all of each enum's codes but the reasons of later protocol
    // versions are there (0 is Python's "none"/"daemon default").
    let check = |name: &str, rust: &dyn Fn(u32) -> Option<String>, rust_count: usize| {
        let py = kind(name);
        let mut mirrored = 0;
        for (value, py_name) in &py {
            match rust(*value) {
                Some(r) => {
                    assert_eq!(&r, py_name, "{name} {value}");
                    mirrored += 1;
                }
                None => assert_eq!(*value, 0, "{name} {value} ({py_name}) is no Rust code"),
            }
        }
        assert_eq!(mirrored, rust_count, "{name}: {py:?}");
    };
    let name_of = |r: Result<&'static str, _>| r.ok().map(str::to_owned);
    check(
        "Status",
        &|v| name_of(Status::try_from(v).map(Status::name)),
        Status::ALL.len(),
    );
    check(
        "PixelFormat",
        &|v| name_of(PixelFormat::try_from(v).map(PixelFormat::name)),
        PixelFormat::ALL.len(),
    );
    check(
        "Engine",
        &|v| name_of(Engine::try_from(v).map(Engine::name)),
        Engine::ALL.len(),
    );
    check(
        "BackendKind",
        &|v| name_of(BackendKind::try_from(v).map(BackendKind::name)),
        BackendKind::ALL.len(),
    );
    check(
        "Stage",
        &|v| Stage::ALL.get(v as usize).map(|s| s.name().to_owned()),
        Stage::ALL.len(),
    );
    check(
        "Reason",
        &|v| name_of(Reason::try_from(v).map(Reason::name)),
        Reason::ALL.len(),
    );
    for (value, name) in kind("Outputs") {
        let rust = match name.as_str() {
            "disparity" => Outputs::DISPARITY,
            "confidence" => Outputs::CONFIDENCE,
            "occlusion" => Outputs::OCCLUSION,
            "depth" => Outputs::DEPTH,
            "all" => Outputs::ALL,
            other => panic!("Outputs {other}"),
        };
        assert_eq!(u32::from(rust.bits()), value, "Outputs {name}");
    }
    for format in PixelFormat::ALL {
        assert_eq!(
            codes["bytes_per_pixel"][(*format as u32).to_string()],
            json!(format.bytes_per_pixel()),
            "{format}"
        );
    }
    assert_eq!(
        codes["sizes"],
        json!({
            "request": REQUEST_HEADER_SIZE, "response": RESPONSE_HEADER_SIZE,
            "timings": TIMINGS_SIZE, "magic": PROTOCOL_MAGIC, "alignment": PAYLOAD_ALIGNMENT,
            "version": PROTOCOL_VERSION,
        })
    );
    // Every field of the three structs, in order, at the Rust offset and
    // of the Rust size; the Rust lists tile their structs (so none is left
    // out).
    for (name, size, rust) in [
        (
            "S2m2RequestHeader",
            size_of::<RequestHeader>(),
            request_fields(),
        ),
        (
            "S2m2ResponseHeader",
            size_of::<ResponseHeader>(),
            response_fields(),
        ),
        ("S2m2Timings", size_of::<Timings>(), timings_fields()),
    ] {
        let mut end = 0;
        for (field, offset, len) in &rust {
            assert_eq!(
                *offset, end,
                "{name}.{field} does not follow the field before it"
            );
            end = offset + len;
        }
        assert_eq!(end, size, "{name}: the fields do not fill the struct");
        let rust: Vec<Value> = rust
            .iter()
            .map(|(field, offset, len)| json!([field, offset, len]))
            .collect();
        assert_eq!(codes["fields"][name], Value::from(rust), "{name}");
    }
}

/// The size of the field `project` picks.
fn field_size<T, F>(_project: fn(&T) -> &F) -> usize {
    size_of::<F>()
}

/// `(name, offset, size)` of each listed field of a struct.
macro_rules! fields {
    ($t:ty: $($f:ident),+ $(,)?) => {{
        vec![$((stringify!($f), offset_of!($t, $f), field_size(|x: &$t| &x.$f))),+]
    }};
}

fn request_fields() -> Vec<(&'static str, usize, usize)> {
    fields!(RequestHeader: magic, version, request_id, capture_timestamp_ns, deadline_ns, width,
        height, row_stride, pixel_format, rig, left_offset, right_offset, tiling, fallback,
        min_disparity, outputs, preview, allow_negative_disparity, refinement_iterations,
        memory_budget_mib, preview_scale, engine, max_disparity)
}

fn response_fields() -> Vec<(&'static str, usize, usize)> {
    fields!(ResponseHeader: magic, version, request_id, status, reason, width, height,
        disparity_offset, confidence_offset, occlusion_offset, model_channels, model_blocks,
        backend, scale, timings, device, memory_bytes, units, engine, fallback, rectified,
        reserved1)
}

fn timings_fields() -> Vec<(&'static str, usize, usize)> {
    fields!(Timings: queue_wait_ns, upload_ns, stages_ns, depth_offset, download_ns, total_ns)
}

/// The id of the daemon's rig, one no rig has, and the rig's depth threshold.
const RIG: u16 = 41;
const UNKNOWN_RIG: u16 = 4242;
const MIN_CONFIDENCE: f32 = 0.25;

/// A Middlebury `calib.txt` of a rectified rig for `w` × `h` frames (the
/// rig of `tests/rigs.rs`, sized to the frame).
fn calib_txt(w: usize, h: usize) -> String {
    let (cx, cy) = ((w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0);
    format!(
        "cam0=[120.5 0 {cx}; 0 120.5 {cy}; 0 0 1]\n\
         cam1=[120.5 0 {}; 0 120.5 {cy}; 0 0 1]\n\
         doffs=2.25\nbaseline=95.5\nwidth={w}\nheight={h}\nndisp=32\n",
        cx + 2.25
    )
}

/// One pair the Python script sends and `s2m2 infer --local` computes.
struct Case {
    name: &'static str,
    left_png: PathBuf,
    right_png: PathBuf,
    width: usize,
    height: usize,
    /// What the script passes to `Client.infer` / `Request.submit`.
    options: Value,
    /// The engine that must answer.
    engine: Engine,
    /// The same options as `s2m2 infer` flags.
    cli: Vec<String>,
    /// Also ask for two planes of three.
    subset: bool,
    /// Also ask for depth with the daemon's rig.
    rig: bool,
}

/// A synthetic pair of `w` × `h` with a disparity of 5 pixels (the right
/// image is the texture shifted left), written as PNG.
fn synthetic_pair(dir: &Path, name: &str, w: usize, h: usize) -> (PathBuf, PathBuf) {
    let (l, r) = (
        dir.join(format!("{name}-l.png")),
        dir.join(format!("{name}-r.png")),
    );
    for (path, shift) in [(&l, 0), (&r, 5)] {
        let img = RgbImage::new(w, h, textured(w, h, shift)).expect("image size");
        image_io::write_rgb_png(path, &img).expect("write png");
    }
    (l, r)
}

/// Writes a PNG's pixels as the packed RGB8 bytes the script reads.
fn raw_rgb(png: &Path, out: &Path) -> (usize, usize) {
    let img = image_io::read_rgb(png).expect("read png");
    std::fs::write(out, &img.data).expect("write raw rgb");
    (img.width, img.height)
}

/// A raw native float32 plane the script wrote.
fn read_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(bytes.len() % 4, 0, "{}", path.display());
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_ne_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// The index and both bit patterns of the first pixel where `a` and `b` differ.
fn first_difference(a: &[f32], b: &[f32]) -> Option<(usize, u32, u32)> {
    a.iter()
        .zip(b)
        .enumerate()
        .find(|(_, (x, y))| x.to_bits() != y.to_bits())
        .map(|(i, (x, y))| (i, x.to_bits(), y.to_bits()))
}

#[test]
fn python_client_against_the_daemon_matches_infer_local_bit_for_bit() {
    let Some(py) = python() else {
        return;
    };
    let dir = scratch("daemon");
    let tiny = tiny_checkpoint();
    let tiny = tiny.to_str().expect("utf-8 path").to_owned();

    let mut cases = Vec::new();
    // The classical engine on the Middlebury pair, or on a synthetic one
    // where the data is missing (outside CI).
    let (left_png, right_png, max_disparity) = match (
        data_file("motorcycle_left.png"),
        data_file("motorcycle_right.png"),
    ) {
        (Some(l), Some(r)) => (l, r, 80),
        _ => {
            let (l, r) = synthetic_pair(&dir, "classical", 200, 120);
            (l, r, 32)
        }
    };
    cases.push(Case {
        name: "classical",
        left_png,
        right_png,
        width: 0,
        height: 0,
        options: json!({"engine": "classical", "max_disparity": max_disparity}),
        engine: Engine::Classical,
        cli: vec![
            "--engine".into(),
            "sgm".into(),
            "--max-disparity".into(),
            max_disparity.to_string(),
        ],
        subset: false,
        rig: true,
    });
    // The tiny network on a synthetic pair, one refinement iteration.
    let (left_png, right_png) = synthetic_pair(&dir, "network", 130, 70);
    cases.push(Case {
        name: "network",
        left_png,
        right_png,
        width: 0,
        height: 0,
        options: json!({"engine": "s2m2", "refinement_iterations": 1}),
        engine: Engine::S2m2,
        cli: vec![
            "--model".into(),
            tiny.clone(),
            "--engine".into(),
            "s2m2".into(),
            "--iters".into(),
            "1".into(),
        ],
        subset: true,
        rig: false,
    });

    let mut spec_cases = Vec::new();
    for case in &mut cases {
        let (l, r) = (
            dir.join(format!("{}-l.rgb", case.name)),
            dir.join(format!("{}-r.rgb", case.name)),
        );
        let size = raw_rgb(&case.left_png, &l);
        assert_eq!(
            raw_rgb(&case.right_png, &r),
            size,
            "{}: pair sizes",
            case.name
        );
        (case.width, case.height) = size;
        spec_cases.push(json!({
            "name": case.name,
            "left": l,
            "right": r,
            "width": case.width,
            "height": case.height,
            "options": case.options,
            "engine": case.engine.name(),
            "subset": case.subset,
            "rig": if case.rig { RIG } else { 0 },
        }));
    }

    // One rectified rig, calibrated for the classical case's frames.
    let classical = cases.iter().find(|c| c.rig).expect("the rig's case");
    let calib = dir.join("calib.txt");
    std::fs::write(&calib, calib_txt(classical.width, classical.height)).expect("calib.txt");
    let config = dir.join("rigs.toml");
    std::fs::write(
        &config,
        format!(
            "[[rig]]\nname = \"bench\"\nid = {RIG}\ncalibration = {:?}\nmin_confidence = \
             {MIN_CONFIDENCE}\n",
            calib.to_str().expect("utf-8 path")
        ),
    )
    .expect("config");
    let rig = read_calibration(&calib).expect("read calib.txt");

    let prefix = unique_prefix("pyclient");
    let daemon = Daemon::start(&prefix, &["--config", config.to_str().expect("utf-8 path")]);
    let out_dir = dir.join("out");
    let spec = dir.join("spec.json");
    let spec_json = json!({
        "prefix": prefix,
        "service": s2m2_schemas::DEFAULT_SERVICE_BASE,
        "out": out_dir,
        "cases": spec_cases,
        "rig": RIG,
        "unknown_rig": UNKNOWN_RIG,
    });
    std::fs::write(&spec, spec_json.to_string()).expect("write spec");
    let out = Command::new(&py)
        .arg(python_dir().join("tests/test_against_daemon.py"))
        .arg(&spec)
        .output()
        .expect("run test_against_daemon.py");
    assert_ok(
        &format!(
            "python/tests/test_against_daemon.py (daemon log {})",
            daemon.log.display()
        ),
        &out,
    );
    println!("{}", String::from_utf8_lossy(&out.stdout).trim());
    let results: Value = serde_json::from_str(
        &std::fs::read_to_string(out_dir.join("results.json")).expect("results.json"),
    )
    .expect("results JSON");
    assert_eq!(results["failures"], json!([]), "{results:#}");
    assert!(results["checks"].as_u64().unwrap_or(0) >= 40, "{results:#}");
    let shm = format!("/dev/shm/{prefix}");

    for case in &cases {
        let got = &results["cases"][case.name];
        // What `s2m2 infer --local` writes for the same pair and options.
        let cli_dir = dir.join(format!("{}-cli", case.name));
        std::fs::create_dir_all(&cli_dir).expect("cli folder");
        let pfm = |plane: &str| cli_dir.join(format!("{plane}.pfm"));
        let mut cmd = Command::new(s2m2_bin());
        cmd.args(["infer", "--local", "--left"])
            .arg(&case.left_png)
            .arg("--right")
            .arg(&case.right_png)
            .arg("--out-disparity")
            .arg(pfm("disparity"))
            .arg("--out-confidence")
            .arg(pfm("confidence"))
            .arg("--out-occlusion")
            .arg(pfm("occlusion"))
            .args(&case.cli);
        assert_ok(
            &format!("s2m2 infer --local ({})", case.name),
            &cmd.output().expect("run s2m2 infer"),
        );
        let mut local_planes = Vec::new();
        for plane in PLANES {
            let local = image_io::read_pfm(&pfm(plane)).expect("read pfm");
            assert_eq!((local.width, local.height), (case.width, case.height));
            assert!(
                local.data.iter().any(|v| v.is_finite() && *v != 0.0),
                "{}: the {plane} plane is not all zeros or NaN",
                case.name
            );
            for run in ["rgb", "bgr"] {
                let path = out_dir.join(format!("{}.{run}.{plane}.f32", case.name));
                let python = read_f32(&path);
                assert_eq!(python.len(), case.width * case.height, "{}", path.display());
                assert_eq!(
                    first_difference(&python, &local.data),
                    None,
                    "{}: the {run} request's {plane} differs from s2m2 infer --local (pixel, \
                     Python's bits, the CLI's bits)",
                    case.name
                );
            }
            let held = got["rgb_shm"][plane].as_str().unwrap_or_default();
            assert!(
                held.starts_with(&shm),
                "{}: {plane} read from {held:?}",
                case.name
            );
            local_planes.push(local.data);
        }
        if case.rig {
            // The depth plane: the CLI's disparity through the rig, gated
            // by the rig's threshold.
            let want = depth_map(&rig, &local_planes[0], &local_planes[1], MIN_CONFIDENCE);
            let path = out_dir.join(format!("{}.rig.depth.f32", case.name));
            let python = read_f32(&path);
            assert_eq!(
                first_difference(&python, &want),
                None,
                "{}: the depth plane differs from depth_map of the CLI's planes (pixel, \
                 Python's bits, Rust's bits)",
                case.name
            );
            let with_depth = want.iter().filter(|&&z| z > 0.0).count();
            let ungated = depth_map(&rig, &local_planes[0], &[], 0.0)
                .iter()
                .filter(|&&z| z > 0.0)
                .count();
            assert!(
                with_depth > 0 && with_depth < ungated,
                "{}: {with_depth} of {ungated} pixels have depth: the threshold gates some",
                case.name
            );
            assert_eq!(
                got["rig"]["planes"],
                json!(["disparity", "confidence", "occlusion", "depth"]),
                "{got:#}"
            );
            assert_eq!(got["rig"]["rectified"], json!(false), "{got:#}");
            let held = got["rig_shm"].as_str().unwrap_or_default();
            assert!(
                held.starts_with(&shm),
                "{}: depth read from {held:?}",
                case.name
            );
        } else {
            assert_eq!(got.get("rig"), None, "{got:#}");
        }
        let loaned = got["request_shm"].as_str().unwrap_or_default();
        assert!(
            loaned.starts_with(&shm),
            "{}: loaned in {loaned:?}",
            case.name
        );
        assert_eq!(got["rgb"]["engine"], json!(case.engine.name()), "{got:#}");
        assert_eq!(got["rgb"]["scale"], json!(1));
        let statuses: Vec<&Value> = got["bgr"]
            .as_array()
            .expect("bgr answers")
            .iter()
            .map(|a| &a["status"])
            .collect();
        assert_eq!(statuses, [&json!("preview"), &json!("ok")], "{got:#}");
        let preview = &got["bgr"][0];
        assert_eq!(preview["scale"], json!(4));
        assert_eq!(
            (&preview["width"], &preview["height"]),
            (
                &json!(case.width.div_ceil(4)),
                &json!(case.height.div_ceil(4))
            )
        );
        // The daemon answered the Python client's requests in order.
        let first = got["rgb"]["request_id"].as_u64().expect("request id");
        assert_eq!(got["bgr"][1]["request_id"], json!(first + 1));
        if case.subset {
            assert_eq!(
                got["subset"]["planes"],
                json!(["disparity", "occlusion"]),
                "{got:#}"
            );
        }
    }

    let malformed = results["malformed"].as_array().expect("malformed");
    let expected = [
        ("bad-pixel-format", Reason::UnknownPixelFormat),
        ("payload-too-short", Reason::PayloadTooShort),
        ("range-wider-than-the-frame", Reason::BadDisparityRange),
        ("depth-without-rig", Reason::DepthWithoutRig),
        ("unknown-rig", Reason::UnknownRig),
        ("rig-size-mismatch", Reason::RigSizeMismatch),
    ];
    assert_eq!(malformed.len(), expected.len(), "{malformed:#?}");
    for (entry, (case, reason)) in malformed.iter().zip(expected) {
        assert_eq!(entry["case"], json!(case));
        assert_eq!(entry["exception"], json!("InvalidRequest"), "{entry:#}");
        assert_eq!(entry["status"], json!(Status::InvalidRequest.name()));
        assert_eq!(entry["reason"], json!(reason.name()), "{entry:#}");
        assert_eq!(entry["reason_code"], json!(reason as u32), "{entry:#}");
    }
    drop(daemon);
}
