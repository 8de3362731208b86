//! The spike-event engine: the run loop that ties the phases together.
//!
//! Population by population in layer order (the voxel input first), each
//! over every time step, emits one batch per step; the batch is queued once
//! per outgoing projection in the destination's scheduler queue, at its
//! arrival step (emission step + the projection's delay). The network is
//! feed-forward (every projection runs from a lower to a higher population
//! index), so when a population runs its step t every batch that arrives at
//! t is already queued, and the scheduler hands it the same batches in the
//! same key order as a step-by-step loop would: the order of the loops does
//! not change a single sum. What it changes is memory: only one population
//! is between its first and last step at a time, so its membranes are lent
//! from one buffer per chunk index (`state::State::membranes`) and given
//! back when it is done, and a run holds the membranes of one population,
//! not of the whole network. A population is advanced in two parallel phases over
//! its chunks (`state`): *delivery* (`delivery`: every batch due, in
//! scheduler order, pulled into the chunk's accumulators) and *neuron
//! update* (`update`: integrate, fire, reset). A persistent `pool` runs both.
//!
//! `Stepper` exposes that loop one population at a time: `next_population` delivers the
//! next population's input, `input_stats` reads it, `fire` updates the
//! population (optionally rescaling its summed input, which the BatchNorm
//! calibration of `model::init` does). `run` drives it without pausing; the
//! phases themselves contain no hook.
//!
//! Never-stimulated neurons (u0 = 0) are not held: they all follow their
//! channel's shared bias-only trajectory, computed once per channel per step;
//! when it fires, every such neuron emits a real spike with real fan-out.

use std::sync::{Arc, Mutex, MutexGuard};

use crate::error::Result;
use crate::graph::{PopId, PopKind, SynapticGraph};
use crate::input::VoxelFrame;
use crate::ledger::{Ledger, OpKind};

use super::delivery;
use super::pool::{self, Pool};
use super::scheduler::{EventKey, Scheduler};
use super::state::{self, Batch, PopState, Scratch};
use super::update::{self, Current};
use super::{ChannelStats, RunOptions, RunResult, SpikeRecord, SpikeSet};

/// Runs one frame event by event.
pub fn run(graph: &SynapticGraph, inputs: &[VoxelFrame], opts: RunOptions) -> Result<RunResult> {
    let ((), res) = with_stepper(graph, inputs, opts, |s| {
        while s.next_population().is_some() {
            s.fire(None);
        }
    })?;
    Ok(res)
}

/// Runs `drive` over a `Stepper` of one frame; returns its result and the
/// run's result (complete if `drive` advanced to the end).
pub fn with_stepper<R>(
    graph: &SynapticGraph,
    inputs: &[VoxelFrame],
    opts: RunOptions,
    drive: impl FnOnce(&mut Stepper<'_, '_>) -> R,
) -> Result<(R, RunResult)> {
    let states = state::take_states(graph)?;
    // More threads than chunks would idle.
    let threads = opts.threads.clamp(1, state::MAX_CHUNKS);
    let out = pool::with_pool(threads, |pool| {
        let mut s = Stepper::new(graph, inputs, &states, pool, opts);
        let r = drive(&mut s);
        (r, s.finish())
    });
    state::put_states(graph, states);
    Ok(out)
}

/// The event loop, one population at a time.
pub struct Stepper<'a, 's> {
    graph: &'s SynapticGraph,
    inputs: &'s [VoxelFrame],
    states: &'s [PopState],
    scratch: &'s [Mutex<Scratch>],
    membranes: &'s [Mutex<Vec<f32>>],
    pool: &'a Pool<'s>,
    opts: RunOptions,
    queues: Vec<Scheduler<Arc<Batch>>>,
    backgrounds: Vec<Vec<f32>>,
    ledger: Ledger,
    record: Option<SpikeRecord>,
    sets: Option<Vec<Vec<SpikeSet>>>,
    /// The population `next_population` handles (0: the input), and its
    /// next step.
    p: usize,
    t: usize,
    /// Whether population `p` holds lent membranes.
    lent: bool,
    /// Population delivered and waiting for `fire`.
    pending: Option<usize>,
}

impl<'a, 's> Stepper<'a, 's> {
    fn new(
        graph: &'s SynapticGraph,
        inputs: &'s [VoxelFrame],
        states: &'s state::State,
        pool: &'a Pool<'s>,
        opts: RunOptions,
    ) -> Self {
        let steps = inputs.len();
        Stepper {
            graph,
            inputs,
            states: &states.pops,
            scratch: &states.scratch,
            membranes: &states.membranes,
            pool,
            opts,
            queues: graph.pops.iter().map(|_| Scheduler::default()).collect(),
            backgrounds: graph.pops.iter().map(|p| vec![0.0; p.channels]).collect(),
            ledger: Ledger::new(graph, steps),
            record: opts.record_spikes.then(|| SpikeRecord {
                per_pop: vec![vec![Vec::new(); steps]; graph.pops.len()],
            }),
            sets: opts
                .record_spike_sets
                .then(|| vec![vec![SpikeSet::default(); steps]; graph.pops.len()]),
            p: 0,
            t: 0,
            lent: false,
            pending: None,
        }
    }

    /// The current step (0-based).
    pub fn step(&self) -> usize {
        self.t
    }

    /// Delivers the input of the next (population, step) to update and
    /// returns the population, or `None` after the last one. A population
    /// left pending is fired first, unchanged.
    pub fn next_population(&mut self) -> Option<usize> {
        if self.pending.is_some() {
            self.fire(None);
        }
        let steps = self.inputs.len();
        let npop = self.graph.pops.len();
        loop {
            if self.p >= npop {
                return None;
            }
            if self.p == 0 {
                for t in 0..steps {
                    let batch = Batch::from_voxels(&self.inputs[t]);
                    self.ledger.layers[0].per_step[t].add(OpKind::SpikesOut, batch.events);
                    self.emit(0, t, Arc::new(batch));
                }
                self.p = 1;
                self.t = 0;
                continue;
            }
            if self.t >= steps {
                self.give_back();
                self.p += 1;
                self.t = 0;
                continue;
            }
            let p = self.p;
            let pop = &self.graph.pops[p];
            if pop.kind == PopKind::Readout && !self.opts.readout.evaluates(self.t, steps) {
                self.t += 1;
                continue;
            }
            if !self.lent {
                self.lend(p);
            }
            self.deliver(p);
            self.pending = Some(p);
            return Some(p);
        }
    }

    /// Lends population `p` the membrane buffers before its first step.
    fn lend(&mut self, p: usize) {
        self.lent = true;
        if !matches!(self.graph.pops[p].kind, PopKind::Lif(_)) {
            return;
        }
        let (st, mem) = (&self.states[p], self.membranes);
        self.pool.map(st.chunks.len(), move |i| {
            let buf = std::mem::take(&mut *lock(&mem[i]));
            lock(&st.chunks[i]).lend(p, buf);
        });
    }

    /// Takes the membrane buffers back from population `p` after its last step.
    fn give_back(&mut self) {
        if !std::mem::take(&mut self.lent) {
            return;
        }
        let (st, mem) = (&self.states[self.p], self.membranes);
        if !matches!(self.graph.pops[self.p].kind, PopKind::Lif(_)) {
            return;
        }
        self.pool.map(st.chunks.len(), move |i| {
            *lock(&mem[i]) = lock(&st.chunks[i]).give_back();
        });
    }

    /// Queues a batch emitted by `src` at step `t` on every outgoing
    /// projection whose arrival falls inside the run.
    fn emit(&mut self, src: usize, t: usize, batch: Arc<Batch>) {
        let steps = self.inputs.len();
        for &j in &self.graph.pops[src].outgoing {
            let proj = &self.graph.projs[j];
            let arrival = t.saturating_add(proj.delay);
            if arrival >= steps {
                continue;
            }
            if self.graph.pops[proj.dst].kind == PopKind::Readout
                && !self.opts.readout.evaluates(arrival, steps)
            {
                continue;
            }
            self.queues[proj.dst.index()].push(arrival, src, j, Arc::clone(&batch));
        }
    }

    /// Delivery phase of population `p`: every due batch, in key order.
    fn deliver(&mut self, p: usize) {
        let t = self.t;
        let due: Vec<(EventKey, Arc<Batch>)> = self.queues[p].drain_before((t, p));
        if due.is_empty() {
            return;
        }
        let counts = &mut self.ledger.layers[p].per_step[t];
        for (_, b) in &due {
            counts.add(OpKind::SpikesIn, b.events);
        }
        let graph = self.graph;
        let st = &self.states[p];
        let scratch = self.scratch;
        let kern = super::kernel::select();
        let ops = self.pool.map(st.chunks.len(), move |i| {
            let mut ch = lock(&st.chunks[i]);
            let mut sc = lock(&scratch[i]);
            let (mut mac, mut ac) = (0u64, 0u64);
            for (key, batch) in &due {
                let proj = &graph.projs[key.proj as usize];
                let n = delivery::deliver(proj, batch, &mut ch, &mut sc, kern);
                if proj.src.is_input() {
                    mac += n;
                } else {
                    ac += n;
                }
            }
            (mac, ac)
        });
        let counts = &mut self.ledger.layers[p].per_step[t];
        for (mac, ac) in ops {
            counts.add(OpKind::Mac, mac);
            counts.add(OpKind::SynapticAc, ac);
        }
    }

    /// Per-channel mean and mean square of the summed input of the pending
    /// population over its sites with input, in site order.
    pub fn input_stats(&self) -> Vec<ChannelStats> {
        let Some(p) = self.pending else {
            return Vec::new();
        };
        let c = self.graph.pops[p].channels;
        let mut sum = vec![0.0f64; c];
        let mut sq = vec![0.0f64; c];
        let mut n = 0u64;
        for (i, m) in self.states[p].chunks.iter().enumerate() {
            let ch = lock(m);
            let sc = lock(&self.scratch[i]);
            let mut dirty = ch.dirty.clone();
            dirty.sort_unstable();
            for l in dirty {
                let r = ch.in_slot[l as usize] as usize;
                for k in 0..c {
                    let v = sc.acc[r * c + k] as f64;
                    sum[k] += v;
                    sq[k] += v * v;
                }
                n += 1;
            }
        }
        (0..c)
            .map(|k| ChannelStats {
                count: n,
                mean: if n > 0 { sum[k] / n as f64 } else { 0.0 },
                mean_square: if n > 0 { sq[k] / n as f64 } else { 0.0 },
            })
            .collect()
    }

    /// Neuron-update phase of the pending population. `rescale` replaces its
    /// current by `acc * scale + bias` (per channel) for this step.
    pub fn fire(&mut self, rescale: Option<(&[f32], &[f32])>) {
        let Some(p) = self.pending.take() else {
            return;
        };
        let t = self.t;
        let graph = self.graph;
        let pop = &graph.pops[p];
        let st = &self.states[p];
        let scratch = self.scratch;
        let (scale, bias): (Option<Vec<f32>>, Vec<f32>) = match rescale {
            Some((s, b)) => (Some(s.to_vec()), b.to_vec()),
            None => (None, pop.bias.clone()),
        };
        match pop.kind {
            PopKind::Lif(params) => {
                let bg_before = self.backgrounds[p].clone();
                let bg_fired = if update::shares_trajectory(&params) {
                    update::step_background(&params, &mut self.backgrounds[p], &bias)
                } else {
                    Vec::new()
                };
                let out = self.pool.map(st.chunks.len(), move |i| {
                    let mut ch = lock(&st.chunks[i]);
                    let mut sc = lock(&scratch[i]);
                    let x = Current {
                        bias: &bias,
                        scale: scale.as_deref(),
                    };
                    update::fire_lif(&mut ch, &mut sc, x, &bg_before, &bg_fired)
                });
                let (mut tracked, mut with_input) = (0, 0);
                let mut parts = Vec::with_capacity(out.len());
                for (part, r) in out {
                    tracked += r.tracked;
                    with_input += r.with_input;
                    parts.push(part);
                }
                let events = parts.iter().map(|q| q.chans.len() as u64).sum();
                let batch = Batch {
                    parts,
                    row_part: st.row_chunk.clone(),
                    row_len: pop.grid.x,
                    events,
                };
                let counts = &mut self.ledger.layers[p].per_step[t];
                *counts += update::lif_counts(
                    &params,
                    pop.channels,
                    pop.grid.sites(),
                    tracked,
                    with_input,
                );
                counts.add(OpKind::SpikesOut, events);
                if let Some(rec) = self.record.as_mut() {
                    rec.per_pop[p][t] = batch.packed();
                }
                if let Some(sets) = self.sets.as_mut() {
                    sets[p][t] = batch.spike_set(pop.channels, pop.neurons());
                }
                self.emit(p, t, Arc::new(batch));
            }
            PopKind::Readout => {
                let out = self.pool.map(st.chunks.len(), move |i| {
                    let mut ch = lock(&st.chunks[i]);
                    let mut sc = lock(&scratch[i]);
                    update::integrate_readout(&mut ch, &mut sc, &bias)
                });
                let with_input = out.iter().map(|r| r.with_input).sum();
                self.ledger.layers[p].per_step[t] +=
                    update::dense_counts(pop.channels, pop.grid.sites(), with_input);
            }
            PopKind::Input | PopKind::Relu => unreachable!("rejected by PopState::new"),
        }
        self.t = t + 1;
    }

    fn finish(mut self) -> RunResult {
        if self.pending.is_some() {
            self.fire(None);
        }
        self.give_back();
        let gather = |last: bool| -> Vec<(PopId, Vec<f32>)> {
            self.graph
                .readouts()
                .into_iter()
                .map(|p| {
                    let mut v = Vec::with_capacity(self.graph.pops[p].neurons());
                    for m in &self.states[p.index()].chunks {
                        let ch = lock(m);
                        v.extend_from_slice(if last { &ch.last } else { &ch.sum });
                    }
                    (p, v)
                })
                .collect()
        };
        let sums = gather(false);
        let lasts = gather(true);
        let steps = self.inputs.len();
        RunResult {
            head_last_step: self.graph.head_output(&lasts, 1),
            head: self
                .graph
                .head_output(&sums, self.opts.readout.steps_read(steps)),
            ledger: self.ledger,
            spikes: self.record,
            spike_sets: self.sets,
            voxels_per_step: self.inputs.iter().map(VoxelFrame::len).collect(),
        }
    }
}

/// Locks a chunk or scratch; a poisoned lock (a panicked phase, re-raised
/// by the pool) still holds consistent data for the reset of the next run.
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}
