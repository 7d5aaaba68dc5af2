//! Work-unit scheduling: which request in progress holds the engine.
//!
//! Every request in progress runs on a thread of its own, but only the one
//! holding the engine computes; at the end of each work unit (the gate call
//! of the executor) it hands the engine to the request the policy picks and
//! waits for its turn again. The policy:
//!
//! * fair share between clients: the request whose client (lane) has had
//!   the least engine time goes next. A lane that becomes active starts at
//!   the least time among the lanes already active, so a newcomer gets its
//!   share at once but cannot starve the others by a backlog of credit;
//! * within a lane, earliest deadline first, then arrival order;
//! * with preemption off, a request keeps the engine until it finishes.
//!
//! A request can be cut between units: its client left, its deadline can
//! no longer be met, or the daemon stops. Its next gate call returns an
//! error and the executor unwinds, freeing what it held.

use std::collections::{HashMap, VecDeque};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Duration;

use s2m2_schemas::monotonic_now_ns;

/// Why a request in progress was stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cut {
    /// Its client is gone.
    Abandoned,
    /// Its deadline cannot be met any more.
    Expired,
    /// The daemon is stopping.
    ShuttingDown,
}

impl Cut {
    pub fn as_str(self) -> &'static str {
        match self {
            Cut::Abandoned => "the client is gone",
            Cut::Expired => "the deadline cannot be met",
            Cut::ShuttingDown => "the daemon is stopping",
        }
    }
}

/// What the scheduler knows of one request in progress.
#[derive(Debug, Clone)]
struct Entry {
    token: u64,
    lane: u64,
    deadline_ns: u64,
    /// Predicted GFLOP of each unit still to run, in order.
    remaining_gflop: VecDeque<f64>,
    units_total: u32,
    units_done: u32,
    cut: Option<Cut>,
}

/// A snapshot of one request in progress (for the status report).
#[derive(Debug, Clone, PartialEq)]
pub struct Progress {
    pub token: u64,
    pub units_total: u32,
    pub units_done: u32,
    pub running: bool,
}

#[derive(Debug, Default)]
struct State {
    entries: Vec<Entry>,
    holder: Option<u64>,
    /// Engine time each lane has had, ms.
    lane_ms: HashMap<u64, f64>,
    longest_unit: Duration,
    /// Measured cost, ms per GFLOP (exponential average over units).
    ms_per_gflop: Option<f64>,
    units_run: u64,
}

/// The engine's hand-over between requests in progress.
#[derive(Debug)]
pub struct UnitScheduler {
    state: Mutex<State>,
    turn: Condvar,
    preemption: bool,
}

/// Weight of a new unit in the running average of the cost.
const RATE_WEIGHT: f64 = 0.1;

impl UnitScheduler {
    pub fn new(preemption: bool) -> Self {
        Self {
            state: Mutex::new(State::default()),
            turn: Condvar::new(),
            preemption,
        }
    }

    pub fn preemption(&self) -> bool {
        self.preemption
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// A new request in progress, with its plan's units (GFLOP each).
    pub fn register(&self, token: u64, lane: u64, deadline_ns: u64, unit_gflop: Vec<f64>) {
        let mut s = self.lock();
        let active_lanes: Vec<u64> = s.entries.iter().map(|e| e.lane).collect();
        if !active_lanes.contains(&lane) {
            let floor = active_lanes
                .iter()
                .filter_map(|l| s.lane_ms.get(l).copied())
                .fold(f64::INFINITY, f64::min);
            let floor = if floor.is_finite() { floor } else { 0.0 };
            let mine = s.lane_ms.entry(lane).or_insert(0.0);
            *mine = mine.max(floor);
        }
        s.entries.push(Entry {
            token,
            lane,
            deadline_ns,
            units_total: unit_gflop.len() as u32,
            remaining_gflop: unit_gflop.into(),
            units_done: 0,
            cut: None,
        });
    }

    /// Blocks until `token` holds the engine (or is cut).
    pub fn acquire(&self, token: u64) -> Result<(), Cut> {
        let mut s = self.lock();
        if s.holder.is_none() {
            s.holder = pick(&s);
        }
        loop {
            if let Some(cut) = entry(&s, token).and_then(|e| e.cut) {
                if s.holder == Some(token) {
                    s.holder = None;
                }
                return Err(cut);
            }
            if s.holder == Some(token) {
                return Ok(());
            }
            if s.holder.is_none() {
                s.holder = pick(&s);
                continue;
            }
            s = self.turn.wait(s).unwrap_or_else(|p| p.into_inner());
        }
    }

    /// `token` finished a unit that took `spent` of engine time: accounts
    /// it, cuts the request if it can no longer meet its deadline, and hands
    /// the engine to whoever the policy picks (waiting for the next turn).
    pub fn unit_done(&self, token: u64, spent: Duration) -> Result<(), Cut> {
        let mut s = self.lock();
        let ms = spent.as_secs_f64() * 1e3;
        s.longest_unit = s.longest_unit.max(spent);
        s.units_run += 1;
        let (lane, gflop, deadline_ns, remaining) =
            match s.entries.iter_mut().find(|e| e.token == token) {
                Some(e) => {
                    e.units_done += 1;
                    let g = e.remaining_gflop.pop_front().unwrap_or(0.0);
                    (
                        Some(e.lane),
                        g,
                        e.deadline_ns,
                        e.remaining_gflop.iter().sum::<f64>(),
                    )
                }
                None => (None, 0.0, 0, 0.0),
            };
        // Units too small to time well say little about the device's speed.
        if gflop > 0.05 {
            let sample = ms / gflop;
            s.ms_per_gflop = Some(match s.ms_per_gflop {
                None => sample,
                Some(r) => r + RATE_WEIGHT * (sample - r),
            });
        }
        if let Some(l) = lane {
            *s.lane_ms.entry(l).or_insert(0.0) += ms;
        }
        if let Some(rate) = s.ms_per_gflop.filter(|_| deadline_ns != 0) {
            let finish = monotonic_now_ns().saturating_add((remaining * rate * 1e6) as u64);
            if finish > deadline_ns
                && let Some(e) = s.entries.iter_mut().find(|e| e.token == token)
            {
                e.cut.get_or_insert(Cut::Expired);
            }
        }
        if let Some(cut) = entry(&s, token).and_then(|e| e.cut) {
            s.holder = None;
            self.turn.notify_all();
            return Err(cut);
        }
        if !self.preemption {
            return Ok(());
        }
        let next = pick(&s);
        if next == Some(token) || next.is_none() {
            return Ok(());
        }
        s.holder = next;
        self.turn.notify_all();
        drop(s);
        self.acquire(token)
    }

    /// `token` is finished (or failed): the engine goes to the next request.
    pub fn release(&self, token: u64) {
        let mut s = self.lock();
        s.entries.retain(|e| e.token != token);
        if s.holder == Some(token) || s.holder.is_none() {
            s.holder = pick(&s);
        }
        let lanes: Vec<u64> = s.entries.iter().map(|e| e.lane).collect();
        // Forget lanes with nothing in progress beyond the least active one,
        // so the table stays small (their credit is reset on return anyway).
        s.lane_ms.retain(|l, _| lanes.contains(l));
        self.turn.notify_all();
    }

    /// Stops `token` at its next unit boundary (or before its first).
    pub fn cut(&self, token: u64, why: Cut) {
        let mut s = self.lock();
        if let Some(e) = s.entries.iter_mut().find(|e| e.token == token) {
            e.cut.get_or_insert(why);
        }
        self.turn.notify_all();
    }

    /// Why `token` was cut, if it was (and is still registered).
    pub fn cut_of(&self, token: u64) -> Option<Cut> {
        entry(&self.lock(), token).and_then(|e| e.cut)
    }

    /// Requests in progress, in arrival order.
    pub fn progress(&self) -> Vec<Progress> {
        let s = self.lock();
        s.entries
            .iter()
            .map(|e| Progress {
                token: e.token,
                units_total: e.units_total,
                units_done: e.units_done,
                running: s.holder == Some(e.token),
            })
            .collect()
    }

    /// The longest unit run so far.
    pub fn longest_unit(&self) -> Duration {
        self.lock().longest_unit
    }

    /// Units run since the start.
    pub fn units_run(&self) -> u64 {
        self.lock().units_run
    }

    /// Measured cost, ms per GFLOP, once any unit has run.
    pub fn ms_per_gflop(&self) -> Option<f64> {
        self.lock().ms_per_gflop
    }

    /// Requests registered and not released.
    pub fn in_progress(&self) -> usize {
        self.lock().entries.len()
    }

    /// Distinct lanes with a request in progress.
    pub fn active_lanes(&self) -> usize {
        let s = self.lock();
        let mut lanes: Vec<u64> = s.entries.iter().map(|e| e.lane).collect();
        lanes.sort_unstable();
        lanes.dedup();
        lanes.len()
    }
}

fn entry(s: &State, token: u64) -> Option<&Entry> {
    s.entries.iter().find(|e| e.token == token)
}

/// The policy: least-served lane, then earliest deadline, then arrival.
fn pick(s: &State) -> Option<u64> {
    s.entries
        .iter()
        .filter(|e| e.cut.is_none())
        .min_by(|a, b| {
            let la = s.lane_ms.get(&a.lane).copied().unwrap_or(0.0);
            let lb = s.lane_ms.get(&b.lane).copied().unwrap_or(0.0);
            let da = if a.deadline_ns == 0 {
                u64::MAX
            } else {
                a.deadline_ns
            };
            let db = if b.deadline_ns == 0 {
                u64::MAX
            } else {
                b.deadline_ns
            };
            la.total_cmp(&lb)
                .then(da.cmp(&db))
                .then(a.token.cmp(&b.token))
        })
        .map(|e| e.token)
        .or_else(|| s.entries.first().map(|e| e.token))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
