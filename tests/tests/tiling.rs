//! Work units through the daemon, as real processes: a small frame from one
//! client is answered while another client's large frame is still in
//! progress; previews come first and equal an in-process run on the
//! downscaled pair; budgets below a frame's minimum are refused naming it;
//! deadlines are judged on the plan's predicted cost before any work.
//!
//! Every test synchronises on answers and status counters, never on time.

use std::time::Duration;

use s2m2_client::{Answer, Client, Pending, SubmitOptions, WaitError};
use s2m2_core::input::downscale;
use s2m2_core::plan::{PlanRequest, plan};
use s2m2_core::{DepthMaps, ImageView, InferOptions, Model};
use s2m2_schemas::{PixelFormat, Status};
use s2m2_tests::daemon::{
    Daemon, client, settled, status, textured, tiny_checkpoint, unique_prefix, wait_until,
};

const WAIT: Duration = Duration::from_secs(120);

fn pair(w: usize, h: usize) -> (Vec<u8>, Vec<u8>) {
    (textured(w, h, 6), textured(w, h, 0))
}

fn submit<'c>(c: &'c Client, w: usize, h: usize, opts: &SubmitOptions) -> Pending<'c> {
    let (l, r) = pair(w, h);
    c.submit_copy(&l, &r, w as u32, h as u32, PixelFormat::Rgb8, opts)
        .expect("submit")
}

fn local(w: usize, h: usize) -> DepthMaps {
    let model = Model::load(&tiny_checkpoint()).expect("tiny loads");
    let (l, r) = pair(w, h);
    model
        .infer(
            ImageView::rgb(w, h, &l),
            ImageView::rgb(w, h, &r),
            &InferOptions::default(),
        )
        .expect("in-process run")
}

fn same(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// A large frame from one client, then — once it has started — a small one
/// from another: the small one is answered while the large one still has
/// units to go, and both answers `agree` with their in-process CPU runs;
/// the daemon computes on `backend`. `wait` bounds each wait (it is a
/// limit, not a synchronisation).
fn small_frame_overtakes_a_large_one(
    prefix: &str,
    (backend, daemon_args): (&str, &[&str]),
    (bw, bh): (usize, usize),
    big_options: &SubmitOptions,
    (sw, sh): (usize, usize),
    agree: fn(&[f32], &[f32]) -> bool,
    wait: Duration,
) {
    let daemon = Daemon::start(prefix, daemon_args);
    let (big_client, small_client) = (client(prefix), client(prefix));
    let big = submit(&big_client, bw, bh, big_options);
    // The large frame has started: it is in progress with units to go.
    assert!(
        wait_until(wait, || status(prefix)
            .in_progress
            .iter()
            .any(|p| p.width == bw as u32 && p.units_done > 0)),
        "the large frame never started:\n{}",
        daemon.log_text()
    );
    let small = submit(&small_client, sw, sh, &SubmitOptions::default())
        .wait(wait)
        .expect("small frame answered");
    // The large frame is still in progress: not answered, units left.
    assert!(
        big.try_receive().expect("no error").is_none(),
        "the large frame finished first"
    );
    let s = status(prefix);
    assert_eq!(s.backend, backend);
    let p = s
        .in_progress
        .iter()
        .find(|p| p.width == bw as u32)
        .expect("the large frame is in progress");
    assert!(p.units_done < p.units_total, "{p:?}");
    assert!(s.scheduling.preemption);
    assert!(s.scheduling.longest_unit_ms > 0.0);
    assert!(agree(
        small.disparity().expect("disparity"),
        &local(sw, sh).disparity
    ));
    let big = big.wait(wait).expect("large frame answered");
    assert!(big.units() as usize > p.units_done as usize);
    assert!(agree(
        big.disparity().expect("disparity"),
        &local(bw, bh).disparity
    ));
    let s = settled(prefix);
    assert_eq!(s.totals.answered, 2);
    assert!(s.in_progress.is_empty());
    assert_eq!(s.scheduling.memory_reserved_bytes, 0);
}

#[test]
fn a_small_frame_is_answered_while_another_clients_large_frame_is_in_progress() {
    small_frame_overtakes_a_large_one(
        &unique_prefix("tiling_hol"),
        ("cpu", &[]),
        (960, 640),
        &SubmitOptions::default(),
        (96, 64),
        same,
        WAIT,
    );
}

/// The same on the wgpu backend (lavapipe in CI): the daemon switches
/// between requests at work units there too, waiting for the device at
/// each unit's end. Lavapipe is slow, so the large frame is smaller and cut
/// into many units by forcing its bands. The maps agree with the CPU's
/// within 1e-2 px (float32 on both, summed in another order). Without an
/// adapter the test says it skipped, except with `CI` set, where it fails.
#[test]
fn on_wgpu_a_small_frame_is_answered_while_another_clients_large_frame_is_in_progress() {
    if s2m2_core::backend::gpu::list_adapters().is_empty() {
        assert!(std::env::var_os("CI").is_none(), "no GPU adapter in CI");
        eprintln!("skipped: no GPU adapter");
        return;
    }
    small_frame_overtakes_a_large_one(
        &unique_prefix("tiling_wgpu_hol"),
        ("wgpu", &["--backend", "wgpu"]),
        (128, 96),
        &SubmitOptions {
            tiling: 8,
            ..SubmitOptions::default()
        },
        (64, 32),
        |got, want| {
            got.len() == want.len() && got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-2)
        },
        // Lavapipe on a busy machine: its frames take minutes, not seconds.
        Duration::from_secs(600),
    );
}

#[test]
fn a_preview_comes_first_and_equals_the_downscaled_run() {
    let prefix = unique_prefix("tiling_preview");
    let _daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    let (w, h) = (250, 130);
    let pending = submit(
        &c,
        w,
        h,
        &SubmitOptions {
            preview: Some(4),
            ..SubmitOptions::default()
        },
    );
    let model = Model::load(&tiny_checkpoint()).expect("tiny loads");
    let (l, r) = pair(w, h);
    let small = |v: &[u8]| downscale(ImageView::rgb(w, h, v), 4).expect("downscales");
    let (sl, sr) = (small(&l), small(&r));
    let expected = model
        .infer(
            ImageView::from(&sl),
            ImageView::from(&sr),
            &InferOptions::default(),
        )
        .expect("in-process preview");
    match pending.next(WAIT).expect("first answer") {
        Answer::Preview(p) => {
            assert_eq!(p.header().status(), Ok(Status::Preview));
            assert_eq!(p.scale(), 4);
            assert_eq!((p.width(), p.height()), (63, 33));
            assert!(p.units() > 0 && p.memory_bytes() > 0);
            assert!(same(
                p.disparity().expect("preview disparity"),
                &expected.disparity
            ));
            assert!(same(
                p.confidence().expect("preview confidence"),
                &expected.confidence
            ));
        }
        Answer::Final(_) => panic!("the final answer came before the preview"),
    }
    match pending.next(WAIT).expect("second answer") {
        Answer::Final(f) => {
            assert_eq!(f.scale(), 1);
            assert_eq!((f.width(), f.height()), (w, h));
            assert!(same(
                f.disparity().expect("disparity"),
                &local(w, h).disparity
            ));
        }
        Answer::Preview(_) => panic!("two previews"),
    }
    assert!(matches!(
        pending.next(Duration::from_secs(1)),
        Err(WaitError::Finished { .. })
    ));
}

#[test]
fn a_budget_below_the_frames_minimum_is_refused_naming_the_minimum() {
    let prefix = unique_prefix("tiling_budget");
    let _daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    let (w, h) = (320, 200);
    let model = Model::load(&tiny_checkpoint()).expect("tiny loads");
    let open = plan(&PlanRequest::new(model.config(), w, h)).expect("plans");
    let minimum = open.full.minimum_bytes;
    let tight = SubmitOptions {
        memory_budget: Some(1 << 20),
        ..SubmitOptions::default()
    };
    assert!(minimum > 1 << 20);
    match submit(&c, w, h, &tight).wait(WAIT) {
        Err(WaitError::BudgetTooSmall { minimum_bytes, .. }) => assert_eq!(minimum_bytes, minimum),
        other => panic!("expected budget-too-small, got {other:?}"),
    }
    // At the minimum (rounded up to whole MiB) the frame runs, within it,
    // and gives the unbudgeted maps.
    let at_min = SubmitOptions {
        memory_budget: Some(minimum),
        ..SubmitOptions::default()
    };
    let r = submit(&c, w, h, &at_min)
        .wait(WAIT)
        .expect("runs at its minimum");
    assert!(
        r.memory_bytes() <= minimum.div_ceil(1 << 20) << 20,
        "{}",
        r.memory_bytes()
    );
    assert!(same(
        r.disparity().expect("disparity"),
        &local(w, h).disparity
    ));
    let s = settled(&prefix);
    assert_eq!((s.totals.invalid, s.totals.answered), (1, 1));
}

#[test]
fn a_deadline_the_plan_cannot_meet_is_expired_before_any_work() {
    let prefix = unique_prefix("tiling_deadline");
    let _daemon = Daemon::start(&prefix, &[]);
    let c = client(&prefix);
    // One frame first, so that the daemon has measured this machine's speed.
    submit(&c, 320, 240, &SubmitOptions::default())
        .wait(WAIT)
        .expect("warm-up");
    let before = status(&prefix);
    assert!(before.scheduling.ms_per_gflop.is_some());
    let rate = before.scheduling.ms_per_gflop.unwrap_or_default();
    let model = Model::load(&tiny_checkpoint()).expect("tiny loads");
    let (w, h) = (640, 480);
    let p = plan(&PlanRequest::new(model.config(), w, h)).expect("plans");
    // A tenth of the predicted compute: still ahead when it arrives, but
    // the prediction says it cannot be met.
    let deadline = Duration::from_secs_f64(p.full.gflop() * rate / 1e3 / 10.0);
    let hurried = SubmitOptions {
        deadline: Some(deadline.max(Duration::from_millis(1))),
        ..SubmitOptions::default()
    };
    match submit(&c, w, h, &hurried).wait(WAIT) {
        Err(WaitError::Rejected { status, .. }) => assert_eq!(status, Status::Expired),
        other => panic!("expected expired, got {other:?}"),
    }
    let after = status(&prefix);
    assert_eq!(after.totals.expired, 1);
    // No unit of it ran.
    assert_eq!(after.scheduling.units_run, before.scheduling.units_run);
}

#[test]
fn the_daemons_memory_budget_plans_every_request_within_it() {
    let prefix = unique_prefix("tiling_daemon_budget");
    let model = Model::load(&tiny_checkpoint()).expect("tiny loads");
    let (w, h) = (640, 400);
    let open = plan(&PlanRequest::new(model.config(), w, h)).expect("plans");
    let (min, peak) = (open.full.minimum_bytes, open.full.peak_bytes);
    assert!(min < peak);
    let budget_mib = (min + (peak - min) / 2).div_ceil(1 << 20);
    let _daemon = Daemon::start(&prefix, &["--memory-budget", &format!("{budget_mib}MiB")]);
    let c = client(&prefix);
    let r = submit(&c, w, h, &SubmitOptions::default())
        .wait(WAIT)
        .expect("answered");
    assert!(r.memory_bytes() <= budget_mib << 20);
    assert!(r.memory_bytes() < peak, "the budget changed nothing");
    assert!(same(
        r.disparity().expect("disparity"),
        &local(w, h).disparity
    ));
    let s = status(&prefix);
    assert_eq!(s.scheduling.memory_budget_bytes, Some(budget_mib << 20));
    // A request asking for more than the daemon allows is refused.
    let greedy = SubmitOptions {
        memory_budget: Some((budget_mib + 1) << 20),
        ..SubmitOptions::default()
    };
    match submit(&c, w, h, &greedy).wait(WAIT) {
        Err(WaitError::Rejected { status, reason, .. }) => {
            assert_eq!(status, Status::InvalidRequest);
            assert_eq!(reason, Some(s2m2_schemas::Reason::BudgetAboveLimit));
        }
        other => panic!("expected budget-above-limit, got {other:?}"),
    }
}
