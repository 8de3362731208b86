//! The event scheduler: one queue of spike batches per destination
//! population, ordered by (arrival step, source layer, projection, sequence).
//!
//! Contract (what the engine relies on, and what the unit tests check):
//!
//! * A population that fires at step `t` emits one batch; the engine pushes
//!   it once per outgoing projection `j`, into the destination's queue, with
//!   the arrival step `t + delay_j`. A batch whose arrival step is past the
//!   run's last step is never pushed (its work is not done, not counted).
//! * `pop_before(bound)` hands out queued batches by ascending key
//!   `(step, layer, proj, seq)` as long as `(step, layer)` is below `bound`.
//!   Before a population fires at step `t` the engine drains its queue up to
//!   `(t, own layer)`, so it receives every batch that arrives at `t` from an
//!   upstream layer, in the order of the key.
//! * `seq` is a per-queue push counter. Each projection delivers at most one
//!   batch per arrival step, so `(step, layer, proj)` is already unique and
//!   `seq` only makes the order total (FIFO among equal keys, never needed
//!   by the engine itself).
//!
//! Hence every postsynaptic accumulator sums its inputs by arrival step,
//! then presynaptic layer, then projection, then (inside a batch) presynaptic
//! site and channel: the canonical order, independent of timing and threads.
//!
//! The event loop runs one population over every step before the next
//! (`event`), so a queue holds the batches of every step of its upstream
//! layers until its population runs, and hands them out by arrival step:
//! with every delay 0 (the float model's default) the result is that of a
//! layer-synchronous loop. Delays (`Projection::delay`) shift the arrival
//! steps.

use std::cmp::Reverse;

use priority_queue::PriorityQueue;

/// The ordering key of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EventKey {
    /// Arrival step (emission step + the projection's delay).
    pub step: u32,
    /// Source population.
    pub layer: u32,
    /// Projection index (several projections may join the same pair).
    pub proj: u32,
    /// Push counter of the queue.
    pub seq: u64,
}

/// A min-queue of batch payloads keyed by `EventKey`.
pub struct Scheduler<T> {
    queue: PriorityQueue<u64, Reverse<EventKey>>,
    payloads: hashbrown::HashMap<u64, T>,
    next_seq: u64,
}

impl<T> Default for Scheduler<T> {
    fn default() -> Self {
        Scheduler {
            queue: PriorityQueue::new(),
            payloads: hashbrown::HashMap::new(),
            next_seq: 0,
        }
    }
}

impl<T> Scheduler<T> {
    /// Enqueues a batch from `layer` through projection `proj` arriving at `step`.
    pub fn push(&mut self, step: usize, layer: usize, proj: usize, payload: T) -> EventKey {
        let key = EventKey {
            step: step as u32,
            layer: layer as u32,
            proj: proj as u32,
            seq: self.next_seq,
        };
        self.next_seq += 1;
        self.queue.push(key.seq, Reverse(key));
        self.payloads.insert(key.seq, payload);
        key
    }

    /// Removes and returns the batch with the smallest key if its
    /// `(step, layer)` is below `bound`.
    pub fn pop_before(&mut self, bound: (usize, usize)) -> Option<(EventKey, T)> {
        let (_, Reverse(k)) = self.queue.peek()?;
        if (k.step as usize, k.layer as usize) >= bound {
            return None;
        }
        let (seq, Reverse(k)) = self.queue.pop()?;
        let payload = self.payloads.remove(&seq)?;
        Some((k, payload))
    }

    /// Every batch below `bound`, in key order.
    pub fn drain_before(&mut self, bound: (usize, usize)) -> Vec<(EventKey, T)> {
        let mut out = Vec::new();
        while let Some(e) = self.pop_before(bound) {
            out.push(e);
        }
        out
    }

    /// Batches waiting.
    pub fn len(&self) -> usize {
        self.queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A queue with `(step, layer, projection, item)` pushed in table order.
    fn queue<T: Copy>(pushes: &[(usize, usize, usize, T)]) -> Scheduler<T> {
        let mut s = Scheduler::default();
        for &(step, layer, proj, item) in pushes {
            s.push(step, layer, proj, item);
        }
        s
    }

    #[test]
    fn pops_by_step_then_layer_then_projection() {
        // Pushed out of order, as delays produce them.
        let mut s = queue(&[
            (2, 1, 0, "t2 l1"),
            (1, 3, 5, "t1 l3 p5"),
            (1, 3, 4, "t1 l3 p4"),
            (1, 0, 9, "t1 l0"),
            (0, 2, 1, "t0 l2"),
        ]);
        let order: Vec<_> = s.drain_before((9, 0)).into_iter().map(|e| e.1).collect();
        assert_eq!(order, ["t0 l2", "t1 l0", "t1 l3 p4", "t1 l3 p5", "t2 l1"]);
        assert!(s.is_empty());
    }

    #[test]
    fn bound_is_exclusive_on_step_and_layer() {
        let mut s = queue(&[(1, 2, 0, 'a'), (1, 3, 0, 'b'), (2, 0, 0, 'c')]);
        assert_eq!(s.pop_before((1, 2)), None);
        assert_eq!(s.pop_before((1, 3)).map(|e| e.1), Some('a'));
        assert_eq!(s.pop_before((1, 3)), None);
        assert_eq!(s.len(), 2);
        // A later step's batch waits even behind a higher layer.
        assert_eq!(s.drain_before((1, 99)).len(), 1);
        assert_eq!(s.pop_before((2, 1)).map(|e| e.1), Some('c'));
    }

    #[test]
    fn equal_keys_leave_in_push_order() {
        let mut s = Scheduler::default();
        for i in 0..5 {
            s.push(0, 1, 1, i);
        }
        let got: Vec<_> = s.drain_before((1, 0)).into_iter().map(|e| e.1).collect();
        assert_eq!(got, [0, 1, 2, 3, 4]);
    }

    #[test]
    fn keys_carry_the_push_counter() {
        let mut s = Scheduler::default();
        let a = s.push(3, 1, 2, ());
        let b = s.push(3, 1, 2, ());
        assert_eq!((a.step, a.layer, a.proj, a.seq), (3, 1, 2, 0));
        assert_eq!(b.seq, 1);
        assert!(a < b);
    }
}
