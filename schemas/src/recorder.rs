//! The process's trace recorder: request and work-unit slices on
//! `CLOCK_MONOTONIC`, as Chrome trace events ([`TraceEvent`]).
//!
//! Off by default, and then each recording call costs one relaxed atomic
//! load. The daemon turns it on while someone records (`s2m2 trace`), a
//! client with `S2M2_TRACE=1` likewise, and `s2m2 infer --local --trace`
//! for its one run. Whoever turned it on [`drain`]s the events: the
//! daemon and clients publish them on the trace service, `infer` writes
//! them to a file.
//!
//! Why not `tracing-chrome` / `tracing-perfetto`: they stamp events with a
//! clock that starts with the process, so the traces of the daemon and its
//! clients do not line up, and they have no flows between processes. The
//! format is plain JSON; writing it is a few lines of `serde_json`.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard, OnceLock};
use std::time::Instant;

use crate::{TraceEvent, monotonic_now_ns};
use serde_json::{Map, Value};

/// Most events held between two drains; more are counted as dropped.
pub const MAX_BUFFERED_EVENTS: usize = 1 << 20;

static ON: AtomicBool = AtomicBool::new(false);
static DROPPED: AtomicU64 = AtomicU64::new(0);

/// A slice's or flow's arguments (shown in the trace viewer's details).
pub type Args = Map<String, Value>;

#[derive(Debug, Default)]
struct State {
    events: Vec<TraceEvent>,
    /// Track names by id − 1.
    tracks: Vec<String>,
    process: String,
}

fn state() -> MutexGuard<'static, State> {
    static STATE: OnceLock<Mutex<State>> = OnceLock::new();
    STATE
        .get_or_init(|| Mutex::new(State::default()))
        .lock()
        .unwrap_or_else(|p| p.into_inner())
}

/// Whether events are being recorded.
#[inline]
pub fn is_on() -> bool {
    ON.load(Ordering::Relaxed)
}

/// Starts or stops recording. Stopping forgets what was not drained.
pub fn set_on(on: bool) {
    if ON.swap(on, Ordering::Relaxed) != on && !on {
        state().events.clear();
        DROPPED.store(0, Ordering::Relaxed);
    }
}

/// The process's name in traces (`"s2m2d"`, `"s2m2 infer"`).
pub fn set_process_name(name: &str) {
    name.clone_into(&mut state().process);
}

/// A named track of this process (a row in the viewer): the same name
/// always gives the same track.
pub fn track(name: &str) -> Track {
    let mut s = state();
    let index = match s.tracks.iter().position(|t| t == name) {
        Some(i) => i,
        None => {
            s.tracks.push(name.to_owned());
            s.tracks.len() - 1
        }
    };
    Track(index as u64 + 1)
}

/// A track id, from [`track`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Track(u64);

/// `CLOCK_MONOTONIC` nanoseconds of an `Instant` (on Linux the clock
/// `Instant` reads), through one pair of readings taken at first use.
pub fn ns_of(t: Instant) -> u64 {
    static BASE: OnceLock<(Instant, u64)> = OnceLock::new();
    let (base, base_ns) = *BASE.get_or_init(|| (Instant::now(), monotonic_now_ns()));
    match t.checked_duration_since(base) {
        Some(d) => base_ns.saturating_add(d.as_nanos() as u64),
        None => base_ns.saturating_sub(base.duration_since(t).as_nanos() as u64),
    }
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

fn push(event: TraceEvent) {
    let mut s = state();
    if s.events.len() < MAX_BUFFERED_EVENTS {
        s.events.push(event);
    } else {
        DROPPED.fetch_add(1, Ordering::Relaxed);
    }
}

fn event(name: &str, ph: &str, ts_ns: u64, track: Track) -> TraceEvent {
    TraceEvent {
        name: name.to_owned(),
        cat: String::new(),
        ph: ph.to_owned(),
        ts: us(ts_ns),
        dur: None,
        pid: std::process::id(),
        tid: track.0,
        id: None,
        bp: None,
        args: Map::new(),
    }
}

/// A complete slice on `track` from `start` to `end`; `args` runs only
/// while recording.
pub fn slice(track: Track, name: &str, start: Instant, end: Instant, args: impl FnOnce(&mut Args)) {
    if !is_on() {
        return;
    }
    let (a, b) = (ns_of(start), ns_of(end));
    let mut e = event(name, "X", a, track);
    e.dur = Some(us(b.saturating_sub(a)));
    args(&mut e.args);
    push(e);
}

/// An async slice of the request `id` (category `"request"`): its own row
/// under the process, nested with the request's other async slices.
pub fn request_slice(
    id: u64,
    name: &str,
    start: Instant,
    end: Instant,
    args: impl FnOnce(&mut Args),
) {
    if !is_on() {
        return;
    }
    let mut b = event(name, "b", ns_of(start), Track(0));
    b.cat = "request".into();
    b.id = Some(id);
    args(&mut b.args);
    let mut e = event(name, "e", ns_of(end), Track(0));
    e.cat = "request".into();
    e.id = Some(id);
    push(b);
    push(e);
}

/// Where a request's flow arrow goes through.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlowPoint {
    /// Its first slice (the client's submit).
    Start,
    /// A slice on the way (the daemon's receive, units, responses).
    Step,
    /// Its last slice (the client's read).
    End,
}

/// Binds the flow `id` to the slice of `track` that encloses `at`.
pub fn flow(track: Track, id: u64, point: FlowPoint, at: Instant) {
    if !is_on() {
        return;
    }
    let ph = match point {
        FlowPoint::Start => "s",
        FlowPoint::Step => "t",
        FlowPoint::End => "f",
    };
    let mut e = event("request", ph, ns_of(at), track);
    e.cat = "flow".into();
    e.id = Some(id);
    e.bp = Some("e".into());
    push(e);
}

/// Events recorded and not drained yet.
pub fn buffered() -> usize {
    state().events.len()
}

/// Takes what was recorded, preceded by the process's and tracks' names,
/// and how many events were dropped since the last drain.
pub fn drain() -> (Vec<TraceEvent>, u64) {
    let dropped = DROPPED.swap(0, Ordering::Relaxed);
    let mut s = state();
    let pid = std::process::id();
    let meta = |name: &str, tid: u64, value: &str| {
        let mut e = event(name, "M", 0, Track(tid));
        e.pid = pid;
        e.args
            .insert("name".into(), Value::String(value.to_owned()));
        e
    };
    let process = if s.process.is_empty() {
        format!("pid {pid}")
    } else {
        s.process.clone()
    };
    let mut out = vec![meta("process_name", 0, &process)];
    for (i, t) in s.tracks.iter().enumerate() {
        out.push(meta("thread_name", i as u64 + 1, t));
    }
    out.append(&mut s.events);
    (out, dropped)
}

/// Serialises a whole trace as the JSON object format
/// (`{"traceEvents": [...]}`) that ui.perfetto.dev and chrome://tracing open.
pub fn chrome_json(events: &[TraceEvent]) -> Vec<u8> {
    let doc = serde_json::json!({
        "traceEvents": events,
        "displayTimeUnit": "ms",
    });
    serde_json::to_vec(&doc).unwrap_or_default()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use std::time::Duration;

    use super::*;

    // One test: the recorder is process-wide.
    #[test]
    fn records_only_while_on_and_drains_with_names() {
        let t = track("engine");
        assert_eq!(track("engine"), t);
        let t0 = Instant::now();
        let t1 = t0 + Duration::from_micros(1500);
        slice(t, "off", t0, t1, |_| panic!("args are not built while off"));
        set_on(true);
        set_process_name("test");
        slice(t, "unit", t0, t1, |a| {
            a.insert("stage".into(), "features".into());
        });
        request_slice(7, "request", t0, t1, |_| {});
        flow(t, 7, FlowPoint::Step, t0);
        let (events, dropped) = drain();
        set_on(false);
        assert_eq!(dropped, 0);
        let names: Vec<(&str, &str)> = events
            .iter()
            .map(|e| (e.name.as_str(), e.ph.as_str()))
            .collect();
        assert_eq!(
            names,
            [
                ("process_name", "M"),
                ("thread_name", "M"),
                ("unit", "X"),
                ("request", "b"),
                ("request", "e"),
                ("request", "t"),
            ]
        );
        let unit = &events[2];
        assert!((unit.dur.unwrap() - 1500.0).abs() < 1e-6);
        assert_eq!(unit.tid, t.0);
        assert_eq!(unit.args["stage"], "features");
        // Microseconds on CLOCK_MONOTONIC: within a second of now.
        let now_us = monotonic_now_ns() as f64 / 1e3;
        assert!((now_us - unit.ts).abs() < 1e6, "{now_us} {}", unit.ts);
        assert_eq!(events[1].args["name"], "engine");
        let doc: Value = serde_json::from_slice(&chrome_json(&events)).unwrap();
        assert_eq!(doc["traceEvents"].as_array().unwrap().len(), events.len());
        // Off again: nothing more is kept.
        slice(t, "after", t0, t1, |_| {});
        assert_eq!(drain().0.len(), 2);
    }

    #[test]
    fn instants_map_onto_the_monotonic_clock() {
        let before = monotonic_now_ns();
        let t = Instant::now();
        let after = monotonic_now_ns();
        let ns = ns_of(t);
        // The pair of readings is taken within microseconds.
        assert!(
            ns + 1_000_000 >= before && ns <= after + 1_000_000,
            "{before} {ns} {after}"
        );
        let earlier = ns_of(t - Duration::from_millis(5));
        assert_eq!(ns - earlier, 5_000_000);
    }
}
