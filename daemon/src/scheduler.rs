//! Fair queueing between clients: one bounded lane per client, served
//! round-robin, with the configured overflow policy.
//!
//! The scheduler only orders work; it knows nothing of iceoryx2, so the
//! policies are tested here on plain values.

use std::collections::VecDeque;

use crate::config::QueuePolicy;

/// What [`Scheduler::push`] did with a new item.
#[derive(Debug, PartialEq, Eq)]
pub enum Admission<T> {
    /// Queued; nothing else changed.
    Queued,
    /// Queued, and the lane's oldest waiting item was pushed out to make room
    /// (policy `latest`); answer it `dropped`.
    Superseded(T),
    /// Not queued because the lane is full (policy `reject`); answer it
    /// `overloaded`.
    Rejected(T),
}

#[derive(Debug)]
struct Lane<K, T> {
    key: K,
    items: VecDeque<T>,
}

/// Per-client lanes of at most `depth` waiting items each.
#[derive(Debug)]
pub struct Scheduler<K, T> {
    lanes: Vec<Lane<K, T>>,
    depth: usize,
    policy: QueuePolicy,
    /// Index of the lane to look at first on the next pop.
    cursor: usize,
}

impl<K: PartialEq + Copy, T> Scheduler<K, T> {
    /// Lanes hold at most `depth` (≥ 1) items.
    pub fn new(depth: usize, policy: QueuePolicy) -> Self {
        Scheduler {
            lanes: Vec::new(),
            depth: depth.max(1),
            policy,
            cursor: 0,
        }
    }

    /// Queues `item` in `key`'s lane, applying the policy when it is full.
    pub fn push(&mut self, key: K, item: T) -> Admission<T> {
        self.push_with(key, item, self.depth, self.policy)
    }

    /// As [`Scheduler::push`] with this lane's own depth (≥ 1) and policy
    /// (a camera stream's: one frame, the newest).
    pub fn push_with(
        &mut self,
        key: K,
        item: T,
        depth: usize,
        policy: QueuePolicy,
    ) -> Admission<T> {
        let depth = depth.max(1);
        let lane = match self.lanes.iter_mut().position(|l| l.key == key) {
            Some(i) => &mut self.lanes[i],
            None => {
                self.lanes.push(Lane {
                    key,
                    items: VecDeque::with_capacity(depth),
                });
                let last = self.lanes.len() - 1;
                &mut self.lanes[last]
            }
        };
        if lane.items.len() < depth {
            lane.items.push_back(item);
            return Admission::Queued;
        }
        match policy {
            QueuePolicy::Reject => Admission::Rejected(item),
            QueuePolicy::Latest => {
                let oldest = lane.items.pop_front();
                lane.items.push_back(item);
                match oldest {
                    Some(old) => Admission::Superseded(old),
                    None => Admission::Queued,
                }
            }
        }
    }

    /// The next item, taking lanes in turn so that every client with waiting
    /// work gets one item before any gets a second.
    pub fn pop(&mut self) -> Option<(K, T)> {
        let n = self.lanes.len();
        if n == 0 {
            return None;
        }
        for step in 0..n {
            let i = (self.cursor + step) % n;
            if let Some(item) = self.lanes[i].items.pop_front() {
                // Not wrapped: a lane added before the next pop (at index n)
                // then comes next, before lane 0 gets a second turn.
                self.cursor = i + 1;
                return Some((self.lanes[i].key, item));
            }
        }
        None
    }

    /// As [`Scheduler::pop`], skipping lanes whose key `eligible` refuses
    /// (clients with a request in progress already); the cursor moves only
    /// past the lane served.
    pub fn pop_where(&mut self, mut eligible: impl FnMut(&K) -> bool) -> Option<(K, T)> {
        let n = self.lanes.len();
        for step in 0..n {
            let i = (self.cursor + step) % n;
            if !eligible(&self.lanes[i].key) {
                continue;
            }
            if let Some(item) = self.lanes[i].items.pop_front() {
                self.cursor = i + 1;
                return Some((self.lanes[i].key, item));
            }
        }
        None
    }

    /// Removes and returns every waiting item that `keep` refuses, in lane order.
    pub fn take_where(&mut self, mut remove: impl FnMut(&K, &T) -> bool) -> Vec<(K, T)> {
        let mut out = Vec::new();
        for lane in &mut self.lanes {
            let mut kept = VecDeque::with_capacity(lane.items.len());
            for item in lane.items.drain(..) {
                if remove(&lane.key, &item) {
                    out.push((lane.key, item));
                } else {
                    kept.push_back(item);
                }
            }
            lane.items = kept;
        }
        out
    }

    /// Forgets lanes that are empty and whose key `keep` refuses (clients gone).
    pub fn prune_lanes(&mut self, mut keep: impl FnMut(&K) -> bool) {
        self.lanes.retain(|l| !l.items.is_empty() || keep(&l.key));
        self.cursor = self.cursor.min(self.lanes.len());
    }

    /// Everything still waiting, lane by lane (shutdown).
    pub fn drain(&mut self) -> Vec<(K, T)> {
        self.take_where(|_, _| true)
    }

    /// Items waiting in `key`'s lane.
    pub fn queued(&self, key: &K) -> usize {
        self.lanes
            .iter()
            .find(|l| &l.key == key)
            .map_or(0, |l| l.items.len())
    }

    /// Items waiting in all lanes.
    pub fn len(&self) -> usize {
        self.lanes.iter().map(|l| l.items.len()).sum()
    }

    /// Whether nothing is waiting.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn round_robin_between_lanes() {
        let mut s = Scheduler::new(3, QueuePolicy::Reject);
        for i in 0..3 {
            assert_eq!(s.push('a', i), Admission::Queued);
        }
        assert_eq!(s.push('b', 10), Admission::Queued);
        assert_eq!(s.push('c', 20), Admission::Queued);
        let order: Vec<_> = std::iter::from_fn(|| s.pop()).collect();
        assert_eq!(order, [('a', 0), ('b', 10), ('c', 20), ('a', 1), ('a', 2)]);
        assert!(s.is_empty());
    }

    #[test]
    fn a_new_lane_waits_its_turn_after_the_cursor() {
        let mut s = Scheduler::new(2, QueuePolicy::Reject);
        s.push('a', 0);
        s.push('a', 1);
        assert_eq!(s.pop(), Some(('a', 0)));
        s.push('b', 10);
        // 'b' comes before a's second item: it has had nothing yet.
        assert_eq!(s.pop(), Some(('b', 10)));
        assert_eq!(s.pop(), Some(('a', 1)));
        assert_eq!(s.pop(), None);
    }

    #[test]
    fn latest_supersedes_the_oldest_waiting_item() {
        let mut s = Scheduler::new(2, QueuePolicy::Latest);
        assert_eq!(s.push('a', 1), Admission::Queued);
        assert_eq!(s.push('a', 2), Admission::Queued);
        assert_eq!(s.push('a', 3), Admission::Superseded(1));
        assert_eq!(s.push('a', 4), Admission::Superseded(2));
        assert_eq!(s.push('b', 9), Admission::Queued);
        assert_eq!(s.queued(&'a'), 2);
        assert_eq!(s.len(), 3);
        assert_eq!(s.pop(), Some(('a', 3)));
        assert_eq!(s.pop(), Some(('b', 9)));
        assert_eq!(s.pop(), Some(('a', 4)));
    }

    #[test]
    fn pop_where_skips_busy_lanes_and_keeps_their_turn() {
        let mut s = Scheduler::new(3, QueuePolicy::Reject);
        s.push('a', 1);
        s.push('a', 2);
        s.push('b', 10);
        assert_eq!(s.pop_where(|k| *k != 'a'), Some(('b', 10)));
        assert_eq!(s.pop_where(|k| *k != 'a'), None);
        assert_eq!(s.pop_where(|_| true), Some(('a', 1)));
        assert_eq!(s.queued(&'a'), 1);
    }

    #[test]
    fn reject_refuses_the_new_item() {
        let mut s = Scheduler::new(1, QueuePolicy::Reject);
        assert_eq!(s.push('a', 1), Admission::Queued);
        assert_eq!(s.push('a', 2), Admission::Rejected(2));
        assert_eq!(s.push('b', 3), Admission::Queued);
        assert_eq!(s.pop(), Some(('a', 1)));
        assert_eq!(s.push('a', 4), Admission::Queued);
    }

    #[test]
    fn take_where_prune_and_drain() {
        let mut s = Scheduler::new(4, QueuePolicy::Reject);
        for i in 0..4 {
            s.push('a', i);
            s.push('b', 10 + i);
        }
        let odd = s.take_where(|_, v| v % 2 == 1);
        assert_eq!(odd, [('a', 1), ('a', 3), ('b', 11), ('b', 13)]);
        let gone_b = s.take_where(|k, _| *k == 'b');
        assert_eq!(gone_b, [('b', 10), ('b', 12)]);
        s.prune_lanes(|k| *k != 'b');
        assert_eq!(s.queued(&'b'), 0);
        assert_eq!(s.drain(), [('a', 0), ('a', 2)]);
        assert_eq!(s.pop(), None);
        // Empty lanes of clients still there are kept, and the cursor stays valid.
        s.prune_lanes(|_| false);
        assert_eq!(s.pop(), None);
        assert_eq!(s.push('c', 1), Admission::Queued);
        assert_eq!(s.pop(), Some(('c', 1)));
    }
}
