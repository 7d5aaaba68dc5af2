//! The two engines through the daemon, as real processes: without a
//! checkpoint the classical engine answers every request (and the Middlebury
//! pair well); with one, the network is the default, a request can ask for
//! the classical engine, and a deadline the network cannot meet is answered
//! by the classical engine when the request allows a fallback, `expired`
//! otherwise; the new request fields are validated.
//!
//! Every test synchronises on answers and status counters, never on how
//! long a computation takes (the one clock condition is a deadline passing,
//! which is what that test is about).

use std::time::{Duration, Instant};

use s2m2_client::{
    Answer, Client, DepthResult, Engine, EngineChoice, Pending, SubmitOptions, WaitError,
};
use s2m2_core::ImageView;
use s2m2_core::eval::evaluate;
use s2m2_core::image_io::{FloatMap, RgbImage, read_pfm, read_rgb};
use s2m2_core::input::downscale;
use s2m2_core::sgm::{SgmParams, match_pair};
use s2m2_schemas::{BackendKind, PixelFormat, Reason, RequestHeader, Stage, Status, StatusReport};
use s2m2_tests::daemon::{
    Daemon, client, held_daemon, status, textured, unique_prefix, wait_until,
};
use s2m2_tests::data_file;

const WAIT: Duration = Duration::from_secs(300);

fn pair(w: usize, h: usize) -> (Vec<u8>, Vec<u8>) {
    (textured(w, h, 6), textured(w, h, 0))
}

fn submit<'c>(c: &'c Client, w: usize, h: usize, opts: &SubmitOptions) -> Pending<'c> {
    let (l, r) = pair(w, h);
    c.submit_copy(&l, &r, w as u32, h as u32, PixelFormat::Rgb8, opts)
        .expect("submit")
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// `r` is an `ok` fallback answer of the classical engine for the `w × h`
/// test pair, equal to the in-process classical run.
fn assert_classical_fallback(r: &DepthResult, w: usize, h: usize) {
    assert_eq!(r.header().status(), Ok(Status::Ok));
    assert_eq!(r.engine(), Some(Engine::Classical));
    assert!(r.is_fallback());
    assert_eq!((r.width(), r.height()), (w, h));
    let (l, rt) = pair(w, h);
    let local = match_pair(
        ImageView::rgb(w, h, &l),
        ImageView::rgb(w, h, &rt),
        &SgmParams::default(),
    )
    .expect("in-process classical run");
    assert!(same(r.disparity().expect("disparity"), &local.disparity));
}

/// Waits until the daemon's status satisfies `cond`; returns that report.
fn status_when(prefix: &str, cond: impl Fn(&StatusReport) -> bool) -> StatusReport {
    let mut last = None;
    let ok = wait_until(WAIT, || {
        let s = status(prefix);
        let hit = cond(&s);
        last = Some(s);
        hit
    });
    let last = last.expect("a status report");
    assert!(ok, "the status never got there: {last:#?}");
    last
}

#[test]
fn without_a_checkpoint_the_classical_engine_answers_the_middlebury_pair() {
    let (Some(lp), Some(rp), Some(gtp)) = (
        data_file("motorcycle_left.png"),
        data_file("motorcycle_right.png"),
        data_file("motorcycle_disp0GT.pfm"),
    ) else {
        return;
    };
    let prefix = unique_prefix("classical_mb");
    let daemon = Daemon::start_classical(&prefix, &[]);
    assert!(
        daemon.log_text().contains(
            "no checkpoint: the classical engine (census + semi-global matching) answers"
        ),
        "{}",
        daemon.log_text()
    );
    let s = status(&prefix);
    assert_eq!(s.engines.served, ["classical"]);
    assert_eq!(s.engines.default, "classical");
    assert_eq!((s.model.channels, s.model.checkpoint.as_str()), (0, ""));

    let c = client(&prefix);
    let (l, r) = (read_rgb(&lp).expect("left"), read_rgb(&rp).expect("right"));
    let (w, h) = (l.width, l.height);
    let pending = c
        .submit_copy(
            &l.data,
            &r.data,
            w as u32,
            h as u32,
            PixelFormat::Rgb8,
            &SubmitOptions {
                preview: Some(4),
                ..SubmitOptions::default()
            },
        )
        .expect("submit");

    // The preview: the classical engine on the pair downscaled by 4, its
    // default range (0..192 at 741 pixels) scaled to 0..48.
    let small = |img: &RgbImage| downscale(ImageView::rgb(w, h, &img.data), 4).expect("downscale");
    let (sl, sr) = (small(&l), small(&r));
    let expected_preview = match_pair(
        ImageView::from(&sl),
        ImageView::from(&sr),
        &SgmParams {
            max_disparity: Some(48),
            ..SgmParams::default()
        },
    )
    .expect("in-process preview");
    match pending.next(WAIT).expect("first answer") {
        Answer::Preview(p) => {
            assert_eq!(p.engine(), Some(Engine::Classical));
            assert!(!p.is_fallback());
            assert_eq!(p.scale(), 4);
            assert_eq!((p.width(), p.height()), (w.div_ceil(4), h.div_ceil(4)));
            assert!(same(
                p.disparity().expect("preview disparity"),
                &expected_preview.disparity
            ));
        }
        Answer::Final(_) => panic!("the final answer came before the preview"),
    }
    let result = match pending.next(WAIT).expect("final answer") {
        Answer::Final(f) => f,
        Answer::Preview(_) => panic!("two previews"),
    };
    let hd = result.header();
    assert_eq!(hd.status(), Ok(Status::Ok));
    assert_eq!(result.engine(), Some(Engine::Classical));
    assert!(!result.is_fallback());
    assert_eq!(hd.backend(), Ok(Some(BackendKind::Cpu)));
    assert_eq!((hd.model_channels, hd.model_blocks), (0, 0));
    assert!(hd.device().starts_with("cpu"), "{}", hd.device());
    assert!(result.units() >= 3 && result.memory_bytes() > 0);
    // The classical stages in their slots, nothing in the others.
    let t = result.timings();
    for stage in [
        Stage::Features,
        Stage::GlobalMatching,
        Stage::GlobalRefinement,
    ] {
        assert!(t.stage(stage) > 0, "{stage} not timed");
    }
    for stage in [
        Stage::Pyramid,
        Stage::Transformer,
        Stage::LocalRefinement,
        Stage::Upsampling,
    ] {
        assert_eq!(t.stage(stage), 0, "{stage}");
    }

    // Good depth: bad-2 below 30 % (a broken engine gives more than 60 %).
    let disparity = result.disparity().expect("disparity");
    let gt = read_pfm(&gtp).expect("ground truth");
    let report = evaluate(
        &FloatMap {
            width: w,
            height: h,
            data: disparity.to_vec(),
        },
        &gt,
        None,
    )
    .expect("evaluates");
    println!("classical engine through the daemon: {report:?}");
    assert!(report.bad_2 < 30.0, "{report:?}");
    // And exactly the in-process engine's answer.
    let local = match_pair(
        ImageView::rgb(w, h, &l.data),
        ImageView::rgb(w, h, &r.data),
        &SgmParams::default(),
    )
    .expect("in-process run");
    assert!(same(disparity, &local.disparity));
    assert!(same(
        result.confidence().expect("confidence"),
        &local.confidence
    ));

    let s = status_when(&prefix, |s| s.totals.answered == 1);
    assert_eq!(
        (
            s.engines.network_answers,
            s.engines.classical_answers,
            s.engines.fallback_answers
        ),
        (0, 1, 0)
    );
}

#[test]
fn a_deadline_the_network_cannot_meet_falls_back_to_the_classical_engine_when_allowed() {
    let prefix = unique_prefix("fallback");
    let _daemon = Daemon::start(&prefix, &[]);
    let s = status(&prefix);
    assert_eq!(s.engines.served, ["s2m2", "classical"]);
    assert_eq!(s.engines.default, "s2m2");
    let c = client(&prefix);
    // One frame first, so that the daemon has measured the network's speed.
    let warm = submit(&c, 320, 240, &SubmitOptions::default())
        .wait(WAIT)
        .expect("warm-up");
    assert_eq!(
        (warm.engine(), warm.is_fallback()),
        (Some(Engine::S2m2), false)
    );
    assert_eq!(warm.header().model_channels, 32);
    drop(warm);
    status_when(&prefix, |s| s.scheduling.ms_per_gflop.is_some());

    // A deadline 1 ms away: the network cannot meet it (it has passed by
    // the time the request's turn comes, or the prediction says so).
    let (w, h) = (320, 200);
    let hurried = SubmitOptions {
        deadline: Some(Duration::from_millis(1)),
        fallback: true,
        ..SubmitOptions::default()
    };
    let r = submit(&c, w, h, &hurried)
        .wait(WAIT)
        .expect("answered by the classical engine");
    assert_classical_fallback(&r, w, h);
    assert_eq!(r.header().model_channels, 0);
    drop(r);

    // The same request without the flag expires.
    let strict = SubmitOptions {
        deadline: Some(Duration::from_millis(1)),
        ..SubmitOptions::default()
    };
    match submit(&c, w, h, &strict).wait(WAIT) {
        Err(WaitError::Rejected { status, .. }) => assert_eq!(status, Status::Expired),
        other => panic!("expected expired, got {:?}", other.map(|r| *r.header())),
    }
    // Asking for the classical engine is no fallback.
    let chosen = submit(
        &c,
        96,
        64,
        &SubmitOptions {
            engine: EngineChoice::Classical,
            ..SubmitOptions::default()
        },
    )
    .wait(WAIT)
    .expect("classical by choice");
    assert_eq!(
        (chosen.engine(), chosen.is_fallback()),
        (Some(Engine::Classical), false)
    );
    drop(chosen);

    let s = status_when(&prefix, |s| s.totals.answered == 3 && s.totals.expired == 1);
    assert_eq!(
        (
            s.engines.network_answers,
            s.engines.classical_answers,
            s.engines.fallback_answers
        ),
        (1, 2, 1)
    );
}

#[test]
fn a_request_that_falls_behind_its_deadline_in_progress_is_cut_and_answered_by_the_classical_engine()
 {
    let prefix = unique_prefix("cut_fallback");
    let (_daemon, hold) = held_daemon(&prefix, &[]);
    let c = client(&prefix);
    // One frame first: the cut needs the network's measured speed.
    drop(
        submit(&c, 320, 240, &SubmitOptions::default())
            .wait(WAIT)
            .expect("warm-up"),
    );
    status_when(&prefix, |s| s.scheduling.ms_per_gflop.is_some());

    // Admitted to the network, which then holds the engine without
    // computing until the deadline has passed.
    hold.hold();
    let (w, h) = (320, 200);
    let deadline = Duration::from_secs(5);
    let submitted = Instant::now();
    let pending = submit(
        &c,
        w,
        h,
        &SubmitOptions {
            deadline: Some(deadline),
            fallback: true,
            ..SubmitOptions::default()
        },
    );
    let id = pending.request_id();
    status_when(&prefix, |s| {
        s.in_progress
            .iter()
            .any(|p| p.request_id == id && p.running && p.units_done == 0)
    });
    assert!(
        submitted.elapsed() < deadline,
        "admission took longer than the deadline: this run cannot tell a cut from an \
         admission fallback"
    );
    assert!(wait_until(2 * deadline, || submitted.elapsed()
        > deadline + Duration::from_millis(200)));
    hold.release();

    let r = pending
        .wait(WAIT)
        .expect("answered by the classical engine after the cut");
    assert_classical_fallback(&r, w, h);
    drop(r);
    let s = status_when(&prefix, |s| {
        s.totals.answered == 2 && s.in_progress.is_empty()
    });
    assert_eq!(
        (
            s.engines.network_answers,
            s.engines.classical_answers,
            s.engines.fallback_answers,
            s.totals.expired
        ),
        (1, 1, 1, 0)
    );
}

#[test]
fn engine_and_disparity_range_fields_are_validated() {
    let prefix = unique_prefix("engine_fields");
    let daemon = Daemon::start_classical(&prefix, &[]);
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
    let cases: Vec<(&str, RequestHeader, Reason)> = vec![
        (
            "unknown engine code 7",
            RequestHeader { engine: 7, ..good },
            Reason::UnknownEngine,
        ),
        (
            "the network from a daemon without a checkpoint",
            RequestHeader {
                engine: Engine::S2m2 as u8,
                ..good
            },
            Reason::EngineUnavailable,
        ),
        (
            "min = max",
            RequestHeader {
                min_disparity: 10,
                max_disparity: 10,
                ..good
            },
            Reason::BadDisparityRange,
        ),
        (
            "min > max",
            RequestHeader {
                min_disparity: 20,
                max_disparity: 10,
                ..good
            },
            Reason::BadDisparityRange,
        ),
        (
            "max beyond the width",
            RequestHeader {
                max_disparity: 65,
                ..good
            },
            Reason::BadDisparityRange,
        ),
        (
            "min at minus the width",
            RequestHeader {
                min_disparity: -64,
                max_disparity: 8,
                ..good
            },
            Reason::BadDisparityRange,
        ),
    ];
    for (what, header, reason) in cases {
        let mut frame = c.loan_custom(2 * image).expect("loan");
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
            other => panic!(
                "{what}: expected a rejection, got {:?}",
                other.map(|r| *r.header())
            ),
        }
    }
    // The same through the client library.
    let network = SubmitOptions {
        engine: EngineChoice::S2m2,
        ..SubmitOptions::default()
    };
    match submit(&c, 64, 32, &network).wait(WAIT) {
        Err(WaitError::Rejected { reason, .. }) => {
            assert_eq!(reason, Some(Reason::EngineUnavailable));
        }
        other => panic!(
            "expected engine-unavailable, got {:?}",
            other.map(|r| *r.header())
        ),
    }
    // Still serving; a valid range is searched.
    let ranged = SubmitOptions {
        min_disparity: 2,
        max_disparity: 18,
        ..SubmitOptions::default()
    };
    let r = submit(&c, 64, 32, &ranged)
        .wait(WAIT)
        .expect("a valid range");
    assert_eq!(r.engine(), Some(Engine::Classical));
    let (l, rt) = pair(64, 32);
    let local = match_pair(
        ImageView::rgb(64, 32, &l),
        ImageView::rgb(64, 32, &rt),
        &SgmParams {
            min_disparity: 2,
            max_disparity: Some(18),
            ..SgmParams::default()
        },
    )
    .expect("in-process run");
    assert!(same(r.disparity().expect("disparity"), &local.disparity));
    drop(r);

    // A version-3 request (an older client) is still served, and answered
    // in version 3 (which has no engine field).
    let mut frame = c.loan_custom(2 * image).expect("loan");
    let id = frame.request_id();
    *frame.header_mut() = RequestHeader {
        request_id: id,
        version: 3,
        ..good
    };
    frame
        .payload_mut()
        .iter_mut()
        .enumerate()
        .for_each(|(i, b)| *b = (i * 13 % 251) as u8);
    let old = frame
        .send()
        .expect("send")
        .wait(WAIT)
        .expect("a version-3 request is answered");
    assert_eq!(old.header().version, 3);
    assert_eq!((old.header().engine, old.engine()), (0, None));
    assert_eq!(old.header().status(), Ok(Status::Ok));
    drop(old);

    let s = status_when(&prefix, |s| s.totals.answered == 2);
    assert_eq!(s.totals.invalid, 7, "{:?}\n{}", s.totals, daemon.log_text());
}
