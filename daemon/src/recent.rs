//! Each lane's answers over the last seconds, for the status report's
//! rolling rates and percentiles (`s2m2 top`).
//!
//! Counting is exact: answers go into one-second buckets. Latencies are
//! kept as (time, value) pairs, at most [`RECENT_LATENCY_SAMPLES`] per
//! lane, so the memory of a lane is bounded whatever its rate.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use s2m2_schemas::{RECENT_LATENCY_SAMPLES, RecentStatus};

/// The span the window covers.
pub const RECENT_WINDOW: Duration = Duration::from_secs(10);

/// One lane's recent answers.
#[derive(Debug)]
pub struct RecentAnswers {
    /// When the lane was first seen: a younger lane's rate is over its age.
    since: Instant,
    /// (second since `since`, answers in it), oldest first.
    buckets: VecDeque<(u64, u64)>,
    /// (when, latency ns), oldest first.
    latencies: VecDeque<(Instant, u64)>,
}

impl RecentAnswers {
    pub fn new(now: Instant) -> RecentAnswers {
        RecentAnswers {
            since: now,
            buckets: VecDeque::new(),
            latencies: VecDeque::new(),
        }
    }

    /// An answer sent at `now` after `latency_ns`.
    pub fn record(&mut self, now: Instant, latency_ns: u64) {
        let second = now.saturating_duration_since(self.since).as_secs();
        match self.buckets.back_mut() {
            Some((s, n)) if *s == second => *n += 1,
            _ => self.buckets.push_back((second, 1)),
        }
        if self.latencies.len() == RECENT_LATENCY_SAMPLES {
            self.latencies.pop_front();
        }
        self.latencies.push_back((now, latency_ns));
    }

    /// Forgets what fell out of the window; true when anything did (the
    /// report changed although nothing happened).
    pub fn prune(&mut self, now: Instant) -> bool {
        let window = RECENT_WINDOW.as_secs();
        let second = now.saturating_duration_since(self.since).as_secs();
        let before = (self.buckets.len(), self.latencies.len());
        // A bucket counts while any of its second lies in the window.
        while self
            .buckets
            .front()
            .is_some_and(|(s, _)| s + window <= second)
        {
            self.buckets.pop_front();
        }
        while self
            .latencies
            .front()
            .is_some_and(|(t, _)| now.saturating_duration_since(*t) > RECENT_WINDOW)
        {
            self.latencies.pop_front();
        }
        before != (self.buckets.len(), self.latencies.len())
    }

    /// Whether the window holds anything (pruning may change the report).
    pub fn is_empty(&self) -> bool {
        self.buckets.is_empty() && self.latencies.is_empty()
    }

    /// The report's entry, as of `now` (after [`prune`](Self::prune)).
    pub fn status(&self, now: Instant) -> RecentStatus {
        let answers: u64 = self.buckets.iter().map(|(_, n)| n).sum();
        let span = now
            .saturating_duration_since(self.since)
            .min(RECENT_WINDOW)
            .as_secs_f64();
        let mut sorted: Vec<u64> = self.latencies.iter().map(|(_, l)| *l).collect();
        sorted.sort_unstable();
        let ms = |ns: u64| ns as f64 / 1e6;
        RecentStatus {
            answers,
            // Under a millisecond of history the rate means nothing.
            frames_per_s: if span >= 1e-3 {
                answers as f64 / span
            } else {
                0.0
            },
            latency_samples: sorted.len() as u64,
            latency_p50_ms: nearest_rank(&sorted, 50.0).map(ms),
            latency_p99_ms: nearest_rank(&sorted, 99.0).map(ms),
            latency_max_ms: sorted.last().copied().map(ms),
        }
    }
}

/// The nearest-rank percentile `p` of ascending `sorted`.
fn nearest_rank(sorted: &[u64], p: f64) -> Option<u64> {
    if sorted.is_empty() {
        return None;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted.get(rank.clamp(1, sorted.len()) - 1).copied()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_percentiles_over_the_window() {
        let t0 = Instant::now();
        let mut r = RecentAnswers::new(t0);
        // 100 answers over 5 s, latencies 1..=100 ms.
        for i in 0..100u64 {
            r.record(t0 + Duration::from_millis(i * 50), (i + 1) * 1_000_000);
        }
        let now = t0 + Duration::from_secs(5);
        assert!(!r.prune(now));
        let s = r.status(now);
        assert_eq!(s.answers, 100);
        assert!((s.frames_per_s - 20.0).abs() < 1e-9, "{}", s.frames_per_s);
        assert_eq!(s.latency_samples, 100);
        assert_eq!(s.latency_p50_ms, Some(50.0));
        assert_eq!(s.latency_p99_ms, Some(99.0));
        assert_eq!(s.latency_max_ms, Some(100.0));
    }

    #[test]
    fn old_answers_leave_the_window() {
        let t0 = Instant::now();
        let mut r = RecentAnswers::new(t0);
        r.record(t0, 5_000_000);
        r.record(t0 + Duration::from_secs(12), 7_000_000);
        let now = t0 + Duration::from_secs(12);
        assert!(r.prune(now));
        let s = r.status(now);
        assert_eq!(s.answers, 1);
        assert!((s.frames_per_s - 0.1).abs() < 1e-9);
        assert_eq!(s.latency_p50_ms, Some(7.0));
        // Later still the window is empty and says so.
        let later = now + Duration::from_secs(11);
        assert!(r.prune(later));
        assert!(r.is_empty());
        let s = r.status(later);
        assert_eq!((s.answers, s.latency_p99_ms), (0, None));
        assert!(!r.prune(later + Duration::from_secs(1)));
    }

    #[test]
    fn latencies_are_bounded() {
        let t0 = Instant::now();
        let mut r = RecentAnswers::new(t0);
        let n = RECENT_LATENCY_SAMPLES as u64 + 500;
        for i in 0..n {
            r.record(t0 + Duration::from_micros(i), i);
        }
        let s = r.status(t0 + Duration::from_secs(1));
        assert_eq!(s.answers, n);
        assert_eq!(s.latency_samples, RECENT_LATENCY_SAMPLES as u64);
        // The oldest were dropped: the smallest kept is 500.
        assert_eq!(s.latency_max_ms, Some((n - 1) as f64 / 1e6));
        assert!(nearest_rank(&[500, 600], 1.0) == Some(500));
    }

    #[test]
    fn nearest_rank_matches_the_definition() {
        assert_eq!(nearest_rank(&[], 50.0), None);
        assert_eq!(nearest_rank(&[3], 99.0), Some(3));
        assert_eq!(nearest_rank(&[1, 2, 3, 4], 50.0), Some(2));
        assert_eq!(nearest_rank(&[1, 2, 3, 4], 51.0), Some(3));
        assert_eq!(nearest_rank(&[1, 2, 3, 4], 100.0), Some(4));
    }
}
