//! The event scheduler: spike batches ordered by (time step, layer, sequence).
//!
//! A population that fires at step t emits one batch: its spikes in
//! canonical (site, channel) order, with a sequence number taken from a run
//! counter. Batches leave the queue by ascending key `(t, layer, seq)`, FIFO
//! among equal keys (the sequence number breaks ties in push order). This
//! fixes the order in which every postsynaptic accumulator receives its
//! inputs: by step, then presynaptic layer, then presynaptic site, then
//! presynaptic channel. Float sums therefore never depend on timing or on
//! the thread count.

use std::cmp::Reverse;

use priority_queue::PriorityQueue;

/// The ordering key of a batch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct EventKey {
    pub step: u32,
    pub layer: u32,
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
    /// Enqueues a batch emitted by `layer` at `step`.
    pub fn push(&mut self, step: usize, layer: usize, payload: T) -> EventKey {
        let key = EventKey {
            step: step as u32,
            layer: layer as u32,
            seq: self.next_seq,
        };
        self.next_seq += 1;
        self.queue.push(key.seq, Reverse(key));
        self.payloads.insert(key.seq, payload);
        key
    }

    /// Removes and returns the batch with the smallest key if it is below `bound`.
    pub fn pop_before(&mut self, bound: (usize, usize)) -> Option<(EventKey, T)> {
        let (_, Reverse(k)) = self.queue.peek()?;
        if (k.step as usize, k.layer as usize) >= bound {
            return None;
        }
        let (seq, Reverse(k)) = self.queue.pop()?;
        let payload = self
            .payloads
            .remove(&seq)
            .expect("every queued key has a payload");
        Some((k, payload))
    }

    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}
