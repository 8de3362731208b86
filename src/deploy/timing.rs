//! Latency of a chip step: SANA-FE's simple rule and a detailed model with
//! timed messages.
//!
//! Simple (SANA-FE's `simple`): each core takes the larger of its neuron
//! side (access, update and spike latencies of its neurons plus one
//! message-out latency per message it sends) and its message side (per
//! received message, `message_in` plus `synaptic_op` per synapse it reaches);
//! the step takes the slowest core plus the barrier for the tiles (and
//! chips) in use. Hops cost no time in this rule.
//!
//! Detailed: times are integer picoseconds. A core's soma processes its
//! neurons in order; a spike leaves when its neuron is done, through the
//! core's one message-out port (`message_out` each, in emission order). A
//! message then moves hop by hop along its X-then-Y path; each directed link
//! carries one message at a time for `hop_ew`/`hop_ns` (+ `chip_hop` when it
//! crosses chips), first come first served (a priority queue of message
//! events keyed by time, then a sequence number). At its destination it
//! waits for the core's synapse unit, which serves messages in arrival order
//! for `message_in + synaptic_op x synapses`. A core is done when its soma,
//! its port and its synapse unit are; the step ends when every core is done,
//! plus the barrier.

use std::cmp::Reverse;

use radix_heap::RadixHeapMap;

use super::hw::Hardware;
use super::mapping::Mapping;
use super::noc;
use super::sim::{Counts, StepCounts};

/// Which latency model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TimingModel {
    Simple,
    Detailed,
}

fn soma_ns(hw: &Hardware, c: &Counts) -> f64 {
    let l = &hw.latency;
    l.neuron_access * c.neurons_mapped as f64
        + l.neuron_update_active * c.neuron_updates_active as f64
        + l.neuron_update_inactive * c.neuron_updates_inactive as f64
        + l.spike * c.spikes as f64
}

/// Simple latency of one step in seconds, and the slowest core.
pub fn simple(hw: &Hardware, map: &Mapping, step: &StepCounts) -> (f64, usize) {
    let l = &hw.latency;
    let mut worst = (0.0f64, 0usize);
    for (i, c) in step.per_core.iter().enumerate() {
        let neuron = soma_ns(hw, c) + l.message_out * c.messages_out as f64;
        let message = l.message_in * c.messages_in as f64 + l.synaptic_op * c.synaptic_ops as f64;
        let t = neuron.max(message);
        if t > worst.0 {
            worst = (t, i);
        }
    }
    (
        (worst.0 + hw.barrier.ns(map.tiles, map.chips)) * 1e-9,
        worst.1,
    )
}

fn ps(ns: f64) -> u64 {
    (ns * 1000.0).round() as u64
}

/// Detailed latency of one step in seconds (needs the step's messages), and the slowest core.
pub fn detailed(hw: &Hardware, map: &Mapping, step: &StepCounts) -> (f64, usize) {
    let l = &hw.latency;
    let n = step.per_core.len();
    let mut done: Vec<u64> = step.per_core.iter().map(|c| ps(soma_ns(hw, c))).collect();
    // Departures: per source core, in emission order, through one port.
    let mut msgs: Vec<usize> = (0..step.messages.len()).collect();
    let m = &step.messages;
    msgs.sort_by(|&a, &b| {
        (m[a].src_core, m[a].emit_ps, m[a].order).cmp(&(m[b].src_core, m[b].emit_ps, m[b].order))
    });
    let mut port = vec![0u64; n];
    // (time, seq) -> (message, hop index). Every event a pop makes is no
    // earlier than the popped one and has a larger seq, so the keys only
    // grow and a radix heap (a monotone priority queue) pops them in the
    // same order as a binary heap, with fewer cache misses. A message's
    // route is worked out again at each of its hops (X-then-Y is a
    // formula), not stored.
    let mut heap: RadixHeapMap<Reverse<(u64, u64)>, (usize, usize)> = RadixHeapMap::new();
    let route = |i: usize| {
        noc::Route::new(
            &hw.mesh,
            map.cores[m[i].src_core as usize],
            map.cores[m[i].dst_core as usize],
        )
    };
    let mut seq = 0u64;
    for &i in &msgs {
        let s = m[i].src_core as usize;
        let t = port[s].max(m[i].emit_ps) + ps(l.message_out);
        port[s] = t;
        done[s] = done[s].max(t);
        heap.push(Reverse((t, seq)), (i, 0));
        seq += 1;
    }
    // When each directed link is free, indexed by (global tile x, y, direction).
    let (w, h) = (
        hw.mesh.chips_x * hw.mesh.tiles_x,
        hw.mesh.chips_y * hw.mesh.tiles_y,
    );
    let mut link_free = vec![0u64; w * h * 4];
    let mut syn_free = vec![0u64; n];
    while let Some((Reverse((t, _)), (i, hop))) = heap.pop() {
        let r = route(i);
        if hop < r.len() {
            let (link, cross) = r.hop(hop);
            let cost =
                if link.2 < 2 { l.hop_ew } else { l.hop_ns } + if cross { l.chip_hop } else { 0.0 };
            let free =
                &mut link_free[(link.0 as usize * h + link.1 as usize) * 4 + link.2 as usize];
            let start = t.max(*free);
            let end = start + ps(cost);
            *free = end;
            heap.push(Reverse((end, seq)), (i, hop + 1));
            seq += 1;
        } else {
            let d = m[i].dst_core as usize;
            let start = t.max(syn_free[d]);
            let end = start + ps(l.message_in + l.synaptic_op * m[i].synaptic_ops as f64);
            syn_free[d] = end;
            done[d] = done[d].max(end);
        }
    }
    let (core, worst) = done
        .iter()
        .enumerate()
        .max_by_key(|&(i, &t)| (t, Reverse(i)))
        .map_or((0, 0), |(i, &t)| (i, t));
    (
        (worst as f64 * 1e-3 + hw.barrier.ns(map.tiles, map.chips)) * 1e-9,
        core,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::deploy::hw::EventCosts;
    use crate::deploy::mapping::CoreAddr;
    use crate::deploy::sim::Message;

    /// Latencies of whole nanoseconds: 1 per message out, 10 per hop, and
    /// nothing else, on a board of one chip.
    fn hw() -> Hardware {
        let path = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/models/hw/loihi1.toml"
        ));
        let mut hw = Hardware::from_file(path).expect("shipped hardware file");
        hw.latency = EventCosts {
            neuron_access: 0.0,
            neuron_update_active: 0.0,
            neuron_update_inactive: 0.0,
            spike: 0.0,
            synaptic_op: 0.0,
            message_out: 1.0,
            message_in: 0.0,
            hop_ew: 10.0,
            hop_ns: 10.0,
            chip_hop: 0.0,
        };
        hw
    }

    /// One core on each of the tiles `x = 0, 1, 2` of row 0.
    fn row(hw: &Hardware) -> Mapping {
        let cores = (0..3)
            .map(|x| CoreAddr {
                chip: 0,
                tile: (x * hw.mesh.tiles_y) as u32,
                core: 0,
            })
            .collect();
        Mapping {
            pops: Vec::new(),
            block_core: Vec::new(),
            cores,
            chips: 1,
            tiles: 3,
            layers: Vec::new(),
            sharing: false,
        }
    }

    /// The detailed latency without the barrier, in ns.
    fn ns(hw: &Hardware, map: &Mapping, messages: Vec<Message>) -> f64 {
        let step = StepCounts {
            total: Counts::default(),
            per_core: vec![Counts::default(); 3],
            messages,
            detailed: None,
        };
        let (s, _) = detailed(hw, map, &step);
        (s * 1e9 - hw.barrier.ns(map.tiles, map.chips)).round()
    }

    /// By hand: a message that reaches a link another one holds waits for
    /// it; links of one tile in opposite directions do not wait for each
    /// other.
    #[test]
    fn links_serve_one_message_at_a_time_per_direction() {
        let hw = hw();
        let map = row(&hw);
        // Tile 0 -> 2 leaves at 1 and holds (0, E) until 11; tile 1 -> 2
        // leaves at 5 and holds (1, E) until 15, so the first waits for it
        // and arrives at 25 (21 without the wait).
        let wait = vec![Message::new(0, 2, 1, 0, 0), Message::new(1, 2, 1, 4000, 0)];
        assert_eq!(ns(&hw, &map, wait), 25.0);
        // From tile 1 west (leaves at 1, arrives at 11) and east (leaves at
        // 2 through the same port, arrives at 12): no wait between them.
        let opposite = vec![Message::new(1, 0, 1, 0, 0), Message::new(1, 2, 1, 0, 1)];
        assert_eq!(ns(&hw, &map, opposite), 12.0);
    }
}
