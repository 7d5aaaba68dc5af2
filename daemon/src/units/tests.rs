use std::sync::{Arc, Mutex};
use std::thread;
use std::time::Duration;

use super::*;

/// Runs `units` units for `token` on its own thread, logging each unit as
/// `(token, index)` while it holds the engine.
fn worker(
    s: &Arc<UnitScheduler>,
    log: &Arc<Mutex<Vec<(u64, u32)>>>,
    token: u64,
    units: u32,
) -> thread::JoinHandle<Result<(), Cut>> {
    let (s, log) = (Arc::clone(s), Arc::clone(log));
    thread::spawn(move || {
        let r = (|| {
            s.acquire(token)?;
            for i in 0..units {
                log.lock().unwrap().push((token, i));
                s.unit_done(token, Duration::from_millis(1))?;
            }
            Ok(())
        })();
        s.release(token);
        r
    })
}

#[test]
fn a_newcomer_runs_between_the_units_of_a_long_request() {
    let s = Arc::new(UnitScheduler::new(true));
    let log = Arc::new(Mutex::new(Vec::new()));
    // Both are registered before either runs, so the order is the policy's.
    s.register(1, 100, 0, vec![1.0; 10]);
    s.register(2, 200, 0, vec![1.0; 2]);
    let a = worker(&s, &log, 1, 10);
    let b = worker(&s, &log, 2, 2);
    a.join().unwrap().unwrap();
    b.join().unwrap().unwrap();
    let log = log.lock().unwrap();
    let last_b = log.iter().rposition(|&(t, _)| t == 2).unwrap();
    // Fair share: the short request is done within its own two units plus
    // at most two of the long one's.
    assert!(last_b <= 3, "{log:?}");
    assert_eq!(log.len(), 12);
    // Units of one request stay in order.
    let a_units: Vec<u32> = log
        .iter()
        .filter(|(t, _)| *t == 1)
        .map(|(_, i)| *i)
        .collect();
    assert_eq!(a_units, (0..10).collect::<Vec<_>>());
}

#[test]
fn without_preemption_a_request_keeps_the_engine() {
    let s = Arc::new(UnitScheduler::new(false));
    let log = Arc::new(Mutex::new(Vec::new()));
    s.register(1, 100, 0, vec![1.0; 5]);
    s.register(2, 200, 0, vec![1.0; 2]);
    let a = worker(&s, &log, 1, 5);
    let b = worker(&s, &log, 2, 2);
    a.join().unwrap().unwrap();
    b.join().unwrap().unwrap();
    let log = log.lock().unwrap();
    let tokens: Vec<u64> = log.iter().map(|(t, _)| *t).collect();
    assert_eq!(tokens, [1, 1, 1, 1, 1, 2, 2]);
}

#[test]
fn two_long_requests_share_the_engine_unit_by_unit() {
    let s = Arc::new(UnitScheduler::new(true));
    let log = Arc::new(Mutex::new(Vec::new()));
    s.register(1, 100, 0, vec![1.0; 6]);
    s.register(2, 200, 0, vec![1.0; 6]);
    let a = worker(&s, &log, 1, 6);
    let b = worker(&s, &log, 2, 6);
    a.join().unwrap().unwrap();
    b.join().unwrap().unwrap();
    let log = log.lock().unwrap();
    // Equal units, equal time: neither gets two turns ahead of the other.
    let mut lead = 0i32;
    for (t, _) in log.iter() {
        lead += if *t == 1 { 1 } else { -1 };
        assert!(lead.abs() <= 2, "{log:?}");
    }
}

#[test]
fn a_cut_request_stops_at_its_next_boundary_and_frees_the_engine() {
    let s = Arc::new(UnitScheduler::new(true));
    s.register(1, 100, 0, vec![1.0; 4]);
    s.acquire(1).unwrap();
    s.unit_done(1, Duration::from_millis(1)).unwrap();
    s.cut(1, Cut::Abandoned);
    assert_eq!(
        s.unit_done(1, Duration::from_millis(1)),
        Err(Cut::Abandoned)
    );
    s.release(1);
    // A request cut before its first unit never runs.
    s.register(2, 200, 0, vec![1.0; 4]);
    s.cut(2, Cut::ShuttingDown);
    assert_eq!(s.acquire(2), Err(Cut::ShuttingDown));
    s.release(2);
    assert_eq!(s.in_progress(), 0);
}

#[test]
fn a_request_that_cannot_meet_its_deadline_is_cut() {
    let s = UnitScheduler::new(true);
    // 1 GFLOP units at 100 ms each: 10 more units need a second.
    let deadline = monotonic_now_ns() + 300_000_000;
    s.register(1, 100, deadline, vec![1.0; 12]);
    s.acquire(1).unwrap();
    assert_eq!(
        s.unit_done(1, Duration::from_millis(100)),
        Err(Cut::Expired)
    );
    s.release(1);
    // Without a deadline the same unit goes on.
    s.register(2, 100, 0, vec![1.0; 12]);
    s.acquire(2).unwrap();
    assert_eq!(s.unit_done(2, Duration::from_millis(100)), Ok(()));
    let rate = s.ms_per_gflop().unwrap();
    assert!((rate - 100.0).abs() < 1e-6, "{rate}");
}

#[test]
fn progress_and_the_longest_unit_are_reported() {
    let s = UnitScheduler::new(true);
    s.register(7, 1, 0, vec![1.0; 3]);
    s.acquire(7).unwrap();
    s.unit_done(7, Duration::from_millis(5)).unwrap();
    s.unit_done(7, Duration::from_millis(9)).unwrap();
    let p = s.progress();
    assert_eq!(
        p,
        [Progress {
            token: 7,
            units_total: 3,
            units_done: 2,
            running: true
        }]
    );
    assert_eq!(s.longest_unit(), Duration::from_millis(9));
    assert_eq!(s.active_lanes(), 1);
}
