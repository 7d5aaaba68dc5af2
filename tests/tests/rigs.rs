//! Calibrated rigs through the daemon, as real processes: a request that
//! names a rig of the configuration gets its raw pair rectified first (the
//! response says so) and can ask for a depth plane; each is checked
//! against an in-process computation with `s2m2_core` (rectification,
//! the classical engine, `depth_map`), bit for bit. Unknown rigs, frames of
//! another size and depth without a rig are refused with their reasons.

use std::path::PathBuf;
use std::time::Duration;

use s2m2_client::{Answer, Client, ClientOptions, SubmitOptions, WaitError};
use s2m2_core::ImageView;
use s2m2_core::depth::calib::{StereoCalibration, read_stereo_calibration};
use s2m2_core::depth::rectify::{Camera, rectify_maps, remap_bilinear, stereo_rectify};
use s2m2_core::depth::{depth_map, read_calibration};
use s2m2_core::sgm::{SgmParams, match_pair};
use s2m2_schemas::{Outputs, PixelFormat, Reason, Status};
use s2m2_tests::daemon::{Daemon, textured, unique_prefix, wait_for_status};

const WAIT: Duration = Duration::from_secs(300);
const W: usize = 96;
const H: usize = 64;
/// The rectified rig's id, and the raw one's.
const RECTIFIED: u16 = 3;
const RAW: u16 = 700;
/// The rectified rig's depth threshold.
const MIN_CONFIDENCE: f32 = 0.25;

/// Middlebury-style calibration of a rectified rig for 96×64 frames.
const CALIB_TXT: &str = "cam0=[120.5 0 47.5; 0 120.5 31.5; 0 0 1]\n\
cam1=[120.5 0 49.75; 0 120.5 31.5; 0 0 1]\n\
doffs=2.25\nbaseline=95.5\nwidth=96\nheight=64\nndisp=32\n";

/// A raw OpenCV calibration with distortion and a slight rotation.
const RAW_YAML: &str = "%YAML:1.0\n---\nimage_width: 96\nimage_height: 64\n\
K1: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 110., 0., 47., 0., 111., 31.5, 0., 0., 1. ]\n\
D1: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.12, 0.02, 0.001, -0.0005, 0. ]\n\
K2: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 112., 0., 48.5, 0., 112., 32., 0., 0., 1. ]\n\
D2: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: [ -0.1, 0.015, 0., 0.0004, 0. ]\n\
R: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ 0.99995, -0.0099998, 0., 0.0099998, 0.99995, 0., 0., 0., 1. ]\n\
T: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ -0.1, 0.002, 0.001 ]\n";

struct Files {
    config: String,
    calib: PathBuf,
    raw: PathBuf,
}

/// The two calibrations and a config naming them.
fn files(prefix: &str) -> Files {
    let dir = std::env::temp_dir();
    let calib = dir.join(format!("{prefix}calib.txt"));
    let raw = dir.join(format!("{prefix}stereo.yaml"));
    std::fs::write(&calib, CALIB_TXT).expect("calib.txt");
    std::fs::write(&raw, RAW_YAML).expect("stereo.yaml");
    let config = dir.join(format!("{prefix}rigs.toml"));
    let text = format!(
        "[[rig]]\nname = \"bench\"\nid = {RECTIFIED}\ncalibration = {:?}\nmin_confidence = {MIN_CONFIDENCE}\n\n\
         [[rig]]\nname = \"raw-cam\"\nid = {RAW}\ncalibration = {:?}\nalpha = 0.0\n",
        calib.to_string_lossy(),
        raw.to_string_lossy()
    );
    std::fs::write(&config, text).expect("config");
    Files {
        config: config.to_string_lossy().into_owned(),
        calib,
        raw,
    }
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

fn client(prefix: &str) -> Client {
    Client::connect(&ClientOptions {
        ipc_prefix: prefix.to_owned(),
        ..ClientOptions::default()
    })
    .expect("client")
}

/// The raw calibration at `path` rectified by core (alpha 0, as the
/// config's raw rig): its geometry and the pair remapped.
fn rectified_by_core(
    path: &std::path::Path,
    l: &[u8],
    r: &[u8],
) -> (s2m2_core::depth::RectifiedRig, Vec<u8>, Vec<u8>) {
    let Ok(StereoCalibration::Raw(cal)) = read_stereo_calibration(path) else {
        panic!("the YAML is a raw calibration");
    };
    let rect = stereo_rectify(&cal, (W, H), 0.0).expect("rectify");
    let warp = |img: &[u8], cam| {
        remap_bilinear(img, 3, W, H, &rectify_maps(&rect, cam, (W, H))).expect("remap")
    };
    let (rl, rr) = (warp(l, Camera::Left), warp(r, Camera::Right));
    (rect.rig().expect("the rectified rig"), rl, rr)
}

fn pair() -> (Vec<u8>, Vec<u8>) {
    (textured(W, H, 9), textured(W, H, 0))
}

#[test]
fn rigs_rectify_raw_pairs_and_answer_depth() {
    let prefix = unique_prefix("rigs");
    let f = files(&prefix);
    let _daemon = Daemon::start_classical(&prefix, &["--config", &f.config]);
    let report = wait_for_status(&prefix, WAIT, "the rigs", |r| r.rigs.len() == 2);
    let (bench, raw) = (&report.rigs[0], &report.rigs[1]);
    assert_eq!(
        (bench.id, bench.name.as_str(), bench.rectifies),
        (RECTIFIED, "bench", false)
    );
    assert_eq!(
        (raw.id, raw.rectifies, raw.width, raw.height),
        (RAW, true, Some(96), Some(64))
    );
    let rig = read_calibration(&f.calib).expect("calib.txt");
    assert_eq!((bench.focal_px, bench.doffs), (rig.focal_px, rig.doffs));
    assert_eq!(bench.min_confidence, MIN_CONFIDENCE);

    let c = client(&prefix);
    let (l, r) = pair();
    let submit = |options: &SubmitOptions| {
        c.submit_copy(&l, &r, W as u32, H as u32, PixelFormat::Rgb8, options)
            .expect("submit")
            .wait(WAIT)
    };
    let local = match_pair(
        ImageView::rgb(W, H, &l),
        ImageView::rgb(W, H, &r),
        &SgmParams::default(),
    )
    .expect("in-process classical run");

    // A rectified rig: the pair is matched as it comes, and the depth plane
    // is the disparity through the rig's geometry, gated by its threshold.
    let every = Outputs::from_bits(15).expect("every plane");
    let answer = submit(&SubmitOptions {
        outputs: every,
        rig: Some(RECTIFIED),
        ..SubmitOptions::default()
    })
    .expect("an answer with depth");
    assert!(!answer.is_rectified());
    assert!(same(
        answer.disparity().expect("disparity"),
        &local.disparity
    ));
    let want = depth_map(&rig, &local.disparity, &local.confidence, MIN_CONFIDENCE);
    let depth = answer.depth().expect("a depth plane");
    assert!(
        same(depth, &want),
        "the depth plane is depth_map of the disparity"
    );
    // The threshold gates: fewer pixels have depth than without it.
    let count = |d: &[f32]| d.iter().filter(|&&z| z > 0.0).count();
    let ungated = count(&depth_map(&rig, &local.disparity, &[], 0.0));
    let with_depth = count(&want);
    assert!(
        with_depth > 0 && with_depth < ungated,
        "{with_depth} of {ungated} pixels"
    );
    // Depth alone: the engine computes the disparity and confidence aside.
    let alone = submit(&SubmitOptions {
        outputs: Outputs::DEPTH,
        rig: Some(RECTIFIED),
        ..SubmitOptions::default()
    })
    .expect("depth alone");
    assert!(alone.disparity().is_none() && alone.confidence().is_none());
    assert!(same(alone.depth().expect("depth"), &want));

    // A preview's depth: its disparity (in its own pixels) times its scale.
    let pending = c
        .submit_copy(
            &l,
            &r,
            W as u32,
            H as u32,
            PixelFormat::Rgb8,
            &SubmitOptions {
                outputs: every,
                rig: Some(RECTIFIED),
                preview: Some(2),
                ..SubmitOptions::default()
            },
        )
        .expect("submit with a preview");
    let Ok(Answer::Preview(preview)) = pending.next(WAIT) else {
        panic!("a preview comes first");
    };
    assert_eq!((preview.scale(), preview.width()), (2, W / 2));
    let scaled: Vec<f32> = preview
        .disparity()
        .expect("disparity")
        .iter()
        .map(|d| d * 2.0)
        .collect();
    let want_preview = depth_map(
        &rig,
        &scaled,
        preview.confidence().expect("confidence"),
        MIN_CONFIDENCE,
    );
    assert!(same(preview.depth().expect("preview depth"), &want_preview));
    drop(preview);
    let Ok(Answer::Final(last)) = pending.next(WAIT) else {
        panic!("then the final answer");
    };
    assert!(same(last.depth().expect("depth"), &want));

    // A raw rig: rectified first, exactly as core rectifies.
    let (raw_rig, rl, rr) = rectified_by_core(&f.raw, &l, &r);
    assert_ne!(rl, l, "the rectification moves pixels");
    let local_raw = match_pair(
        ImageView::rgb(W, H, &rl),
        ImageView::rgb(W, H, &rr),
        &SgmParams::default(),
    )
    .expect("in-process run on the rectified pair");
    let answer = submit(&SubmitOptions {
        outputs: every,
        rig: Some(RAW),
        ..SubmitOptions::default()
    })
    .expect("a rectified answer");
    assert!(
        answer.is_rectified(),
        "the response says the pair was rectified"
    );
    assert!(same(
        answer.disparity().expect("disparity"),
        &local_raw.disparity
    ));
    assert!(same(
        answer.occlusion().expect("occlusion"),
        &local_raw.occlusion
    ));
    let want = depth_map(&raw_rig, &local_raw.disparity, &[], 0.0);
    assert!(same(answer.depth().expect("depth"), &want));
    // A rig without depth still rectifies.
    let answer = submit(&SubmitOptions {
        rig: Some(RAW),
        ..SubmitOptions::default()
    })
    .expect("rectified, no depth");
    assert!(answer.is_rectified() && answer.depth().is_none());
    assert!(same(
        answer.disparity().expect("disparity"),
        &local_raw.disparity
    ));
    // `s2m2 infer --rig` asks the daemon for the same: rectified there,
    // depth from its plane.
    let dir = std::env::temp_dir();
    let png = |name: &str, data: &[u8]| {
        let path = dir.join(format!("{prefix}{name}.png"));
        let img = s2m2_core::image_io::RgbImage::new(W, H, data.to_vec()).expect("image");
        s2m2_core::image_io::write_rgb_png(&path, &img).expect("png");
        path
    };
    let (lp, rp) = (png("left", &l), png("right", &r));
    let (dp, zp) = (
        dir.join(format!("{prefix}d.pfm")),
        dir.join(format!("{prefix}z.pfm")),
    );
    let infer = |extra: &[&str]| {
        std::process::Command::new(s2m2_tests::s2m2_bin())
            .args(["infer", "--ipc-prefix", &prefix])
            .args(extra)
            .arg("--left")
            .arg(&lp)
            .arg("--right")
            .arg(&rp)
            .arg("--out-disparity")
            .arg(&dp)
            .arg("--out-depth")
            .arg(&zp)
            .output()
            .expect("s2m2 infer runs")
    };
    let out = infer(&["--rig", "700"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("rig 700: rectified by the daemon"),
        "{stderr}"
    );
    let read = |p: &std::path::Path| s2m2_core::image_io::read_pfm(p).expect("pfm").data;
    assert!(same(&read(&dp), &local_raw.disparity));
    assert!(same(&read(&zp), &want));
    // Depth needs a geometry; --rig is for the daemon only.
    for extra in [&[][..], &["--rig", "700", "--local"][..]] {
        assert_eq!(infer(extra).status.code(), Some(2), "{extra:?}");
    }

    // The classical engine rectified all three on the host.
    let report = wait_for_status(&prefix, WAIT, "three pairs rectified", |r| {
        r.rigs[1].rectified_on_host == 3
    });
    assert_eq!(report.rigs[1].rectified_on_device, 0);
    assert_eq!(report.rigs[0].rectified_on_host, 0);
    // Without a rig the same pair is not rectified.
    let plain = submit(&SubmitOptions::default()).expect("plain");
    assert!(!plain.is_rectified());
    assert!(same(
        plain.disparity().expect("disparity"),
        &local.disparity
    ));
}

/// On the wgpu backend (lavapipe in CI, the tiny checkpoint) the network
/// rectifies a raw rig's pair in its input step on the device: the maps
/// match the host's rectification followed by an in-process CPU run, and
/// the status counts the pair as rectified on the GPU. A preview needs the
/// rectified pixels on the host, so a request with one is rectified there.
#[test]
fn on_the_gpu_a_raw_rig_is_rectified_on_the_device() {
    if s2m2_core::backend::gpu::list_adapters().is_empty() {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        eprintln!("skipped: no GPU adapter");
        return;
    }
    let prefix = unique_prefix("riggpu");
    let f = files(&prefix);
    let daemon = Daemon::start(&prefix, &["--backend", "wgpu", "--config", &f.config]);
    let c = client(&prefix);
    let (l, r) = pair();
    let (raw_rig, rl, rr) = rectified_by_core(&f.raw, &l, &r);
    let model = s2m2_core::Model::load(&s2m2_tests::daemon::tiny_checkpoint()).expect("tiny");
    let want = model
        .infer(
            ImageView::rgb(W, H, &rl),
            ImageView::rgb(W, H, &rr),
            &s2m2_core::InferOptions {
                iterations: 1,
                ..s2m2_core::InferOptions::default()
            },
        )
        .expect("cpu run on the rectified pair");
    let every = Outputs::from_bits(15).expect("every plane");
    let close = |got: &[f32], want: &[f32], what: &str| {
        assert_eq!(got.len(), want.len());
        let worst = got
            .iter()
            .zip(want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // Float32 on both, summed in other orders (as daemon.rs's wgpu test).
        assert!(worst < 1e-2, "{what} differs by {worst}");
    };
    let answer = c
        .submit_copy(
            &l,
            &r,
            W as u32,
            H as u32,
            PixelFormat::Rgb8,
            &SubmitOptions {
                outputs: every,
                rig: Some(RAW),
                iterations: Some(1),
                ..SubmitOptions::default()
            },
        )
        .expect("submit")
        .wait(WAIT)
        .unwrap_or_else(|e| panic!("{e}\n{}", daemon.log_text()));
    assert!(answer.is_rectified());
    let disparity = answer.disparity().expect("disparity");
    close(disparity, &want.disparity, "disparity");
    close(
        answer.occlusion().expect("occlusion"),
        &want.occlusion,
        "occlusion",
    );
    let depth = depth_map(&raw_rig, disparity, &[], 0.0);
    assert!(same(answer.depth().expect("depth"), &depth));
    let report = wait_for_status(&prefix, WAIT, "a pair rectified on the GPU", |r| {
        r.rigs[1].rectified_on_device == 1
    });
    assert_eq!(report.rigs[1].rectified_on_host, 0);
    drop(answer);

    // With a preview the host rectifies, once for both passes.
    let pending = c
        .submit_copy(
            &l,
            &r,
            W as u32,
            H as u32,
            PixelFormat::Rgb8,
            &SubmitOptions {
                rig: Some(RAW),
                iterations: Some(1),
                preview: Some(2),
                ..SubmitOptions::default()
            },
        )
        .expect("submit with a preview");
    let Ok(Answer::Preview(preview)) = pending.next(WAIT) else {
        panic!("a preview comes first");
    };
    drop(preview);
    let Ok(Answer::Final(last)) = pending.next(WAIT) else {
        panic!("then the final answer");
    };
    close(
        last.disparity().expect("disparity"),
        &want.disparity,
        "disparity",
    );
    let report = wait_for_status(&prefix, WAIT, "a pair rectified on the host", |r| {
        r.rigs[1].rectified_on_host == 1
    });
    assert_eq!(report.rigs[1].rectified_on_device, 1);
}

#[test]
fn rig_refusals_carry_their_reasons() {
    let prefix = unique_prefix("rigref");
    let f = files(&prefix);
    let _daemon = Daemon::start_classical(&prefix, &["--config", &f.config]);
    let c = client(&prefix);
    let reason_of = |w: usize, h: usize, options: SubmitOptions| {
        let (l, r) = (textured(w, h, 4), textured(w, h, 0));
        let result = c
            .submit_copy(&l, &r, w as u32, h as u32, PixelFormat::Rgb8, &options)
            .expect("submit")
            .wait(WAIT);
        match result {
            Err(WaitError::Rejected { status, reason, .. }) => {
                assert_eq!(status, Status::InvalidRequest);
                reason
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
    };
    let depth = |rig| SubmitOptions {
        outputs: Outputs::DEPTH,
        rig,
        ..SubmitOptions::default()
    };
    assert_eq!(reason_of(W, H, depth(None)), Some(Reason::DepthWithoutRig));
    assert_eq!(reason_of(W, H, depth(Some(4))), Some(Reason::UnknownRig));
    assert_eq!(
        reason_of(W + 2, H, depth(Some(RAW))),
        Some(Reason::RigSizeMismatch)
    );
    assert_eq!(
        reason_of(W, H - 1, depth(Some(RECTIFIED))),
        Some(Reason::RigSizeMismatch)
    );
    // The daemon still answers after them.
    let report = wait_for_status(&prefix, WAIT, "four invalid requests", |r| {
        r.totals.invalid == 4
    });
    assert_eq!(report.totals.received, 4);
}

/// A rig's working memory counts in the budget: the rectified pair (bytes
/// per pixel of both images) and the planes computed aside for depth alone
/// (4 bytes a pixel each) raise the minimum a request needs by that much.
/// (The network on the CPU backend; the budget is below every minimum.)
#[test]
fn a_rigs_working_memory_counts_in_the_budget() {
    let prefix = unique_prefix("rigmem");
    let f = files(&prefix);
    // The network (tiny checkpoint) needs tens of MiB for these frames.
    let _daemon = Daemon::start(&prefix, &["--config", &f.config, "--memory-budget", "1MiB"]);
    let c = client(&prefix);
    let (l, r) = pair();
    let minimum = |options: SubmitOptions| {
        let result = c
            .submit_copy(&l, &r, W as u32, H as u32, PixelFormat::Rgb8, &options)
            .expect("submit")
            .wait(WAIT);
        match result {
            Err(WaitError::BudgetTooSmall { minimum_bytes, .. }) => minimum_bytes,
            other => panic!("expected budget-too-small, got {other:?}"),
        }
    };
    let pixels = (W * H) as u64;
    let plain = minimum(SubmitOptions::default());
    assert!(plain > 1 << 20);
    // A rectified rig adds nothing to disparity answers.
    assert_eq!(
        minimum(SubmitOptions {
            rig: Some(RECTIFIED),
            ..SubmitOptions::default()
        }),
        plain
    );
    // A raw rig: the rectified RGB pair.
    assert_eq!(
        minimum(SubmitOptions {
            rig: Some(RAW),
            ..SubmitOptions::default()
        }),
        plain + 2 * 3 * pixels
    );
    // Depth alone from a rig with a threshold: disparity and confidence aside.
    assert_eq!(
        minimum(SubmitOptions {
            rig: Some(RECTIFIED),
            outputs: Outputs::DEPTH,
            ..SubmitOptions::default()
        }),
        plain + 2 * 4 * pixels
    );
}

#[test]
fn check_config_prints_the_rigs_and_a_bad_calibration_stops_the_start() {
    let prefix = unique_prefix("rigcheck");
    let f = files(&prefix);
    let run = |config: &str, check: bool| {
        let mut cmd = std::process::Command::new(s2m2_tests::s2m2d_bin());
        cmd.args(["--config", config, "--ipc-prefix", &prefix]);
        if check {
            cmd.arg("--check-config");
        }
        let mut child = cmd
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("s2m2d runs");
        // A daemon that starts would serve until stopped: give up then.
        let exited = s2m2_tests::daemon::wait_until(WAIT, || {
            child.try_wait().map(|s| s.is_some()).unwrap_or(true)
        });
        if !exited {
            let _ = child.kill();
        }
        let out = child.wait_with_output().expect("output");
        assert!(
            exited,
            "s2m2d did not exit: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        out
    };
    let out = run(&f.config, true);
    let report = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(0), "{report}");
    assert!(report.contains("# Rigs"), "{report}");
    assert!(
        report.contains(&format!(
            "#   {RECTIFIED} \"bench\": rectified pairs, 96x64"
        )),
        "{report}"
    );
    assert!(
        report.contains(&format!("#   {RAW} \"raw-cam\": raw calibration")),
        "{report}"
    );

    let missing = std::env::temp_dir().join(format!("{prefix}missing.txt"));
    let bad = std::env::temp_dir().join(format!("{prefix}bad.toml"));
    std::fs::write(
        &bad,
        format!(
            "[[rig]]\nname = \"gone\"\nid = 1\ncalibration = {:?}\n",
            missing.to_string_lossy()
        ),
    )
    .expect("config");
    let bad = bad.to_string_lossy().into_owned();
    for check in [true, false] {
        let out = run(&bad, check);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "check {check}: {err}");
        assert!(
            err.contains("missing.txt") && err.contains("gone"),
            "check {check}: {err}"
        );
    }
}
