//! The asynchronous spike-event engine.
//!
//! Per time step the voxel input and then every population, in layer order,
//! emit one batch of events into the scheduler; a batch is delivered through
//! the forward tables of the source's outgoing projections, touching only the
//! postsynaptic neurons it reaches. A population integrates and fires once
//! every batch ordered before it has been delivered.
//!
//! State per population: an accumulator and a dirty stamp per site (the
//! step in which the site last received input), and for LIF populations the
//! membrane of every *tracked* site. A site becomes tracked the first time it
//! receives input (with `init = uniform` every site is tracked from the
//! start). Untracked neurons all have u0 = 0 and no input, so the neurons of
//! one channel share one trajectory `u <- decay * u + bias`, computed once per
//! channel per step; when that trajectory fires, every untracked neuron of
//! the channel emits a real spike with real fan-out.

use crate::error::{Error, Result};
use crate::graph::{PopKind, Population, Projection, SynapticGraph};
use crate::input::VoxelFrame;
use crate::ledger::{Ledger, OpCounts, OpKind};
use crate::neuron::{InitMode, LifParams};

use super::scheduler::Scheduler;
use super::{head_output, pack, unpack, ChannelStats, RunOptions, RunResult, SpikeRecord};

struct LifState {
    params: LifParams,
    u: Vec<f32>,
    /// Per site: the stamp of the step it became tracked, 0 if untracked
    /// (`u32::MAX` for `init = uniform`, tracked from the start).
    tracked_at: Vec<u32>,
    tracked_list: Vec<u32>,
    background: Vec<f32>,
}

struct PopState {
    acc: Vec<f32>,
    stamp: Vec<u32>,
    dirty: Vec<u32>,
    lif: Option<LifState>,
    readout_sum: Option<Vec<f32>>,
}

enum Payload {
    Input(usize),
    Spikes(Vec<u64>),
}

/// Events of one batch as the delivery kernels see them.
#[derive(Clone, Copy)]
enum Events<'a> {
    Spikes(&'a [u64]),
    Voxels(&'a VoxelFrame),
}

fn run_with(
    graph: &SynapticGraph,
    inputs: &[VoxelFrame],
    opts: RunOptions,
    mut hook: Option<CalibrationHook<'_>>,
) -> Result<RunResult> {
    let steps = inputs.len();
    let (mut states, base) = take_states(graph)?;
    let mut ledger = Ledger::new(graph, steps);
    let mut record = opts.record_spikes.then(|| SpikeRecord {
        per_pop: vec![vec![Vec::new(); steps]; graph.pops.len()],
    });
    let threads = opts.threads.max(1);
    let mut sched: Scheduler<Payload> = Scheduler::default();
    let npop = graph.pops.len();
    for t in 0..steps {
        let cur = base + t as u32 + 1;
        let inp = &inputs[t];
        let head_now = opts.readout.evaluates(t, steps);
        ledger.layers[0].per_step[t].add(OpKind::SpikesOut, (inp.len() * inp.channels) as u64);
        sched.push(t, 0, Payload::Input(t));
        for p in 1..=npop {
            while let Some((key, payload)) = sched.pop_before((t, p)) {
                let src = key.layer as usize;
                let events = match &payload {
                    Payload::Input(s) => Events::Voxels(&inputs[*s]),
                    Payload::Spikes(v) => Events::Spikes(v),
                };
                for &j in &graph.pops[src].outgoing {
                    let proj = &graph.projs[j];
                    if !head_now && graph.pops[proj.dst].kind == PopKind::Readout {
                        continue;
                    }
                    let counts = deliver(proj, events, &mut states[proj.dst], cur, threads);
                    ledger.layers[proj.dst].per_step[t] += counts;
                }
                if let (Some(rec), Payload::Spikes(v)) = (record.as_mut(), payload) {
                    rec.per_pop[src][t] = v;
                }
            }
            if p == npop {
                break;
            }
            let pop = &graph.pops[p];
            let st = &mut states[p];
            let mut bias: &[f32] = &pop.bias;
            let replaced;
            if let Some(h) = hook.as_mut() {
                if let Some((scale, shift)) = h(p, &probe_stats(pop, st)) {
                    rescale_dirty(st, &scale, pop.channels);
                    replaced = shift;
                    bias = &replaced;
                }
            }
            let counts = &mut ledger.layers[p].per_step[t];
            match pop.kind {
                PopKind::Lif(_) => {
                    let spikes = fire_lif(pop, bias, st, cur, threads, counts);
                    sched.push(t, p, Payload::Spikes(spikes));
                }
                PopKind::Readout if head_now => integrate_readout(pop, st, cur, counts),
                PopKind::Readout => {}
                PopKind::Input | PopKind::Relu => unreachable!("rejected by new_state"),
            }
        }
        debug_assert!(sched.is_empty());
    }
    let sums: Vec<(usize, Vec<f32>)> = graph
        .readouts()
        .into_iter()
        .map(|p| (p, states[p].readout_sum.take().expect("readout state")))
        .collect();
    put_states(graph, states, base + steps as u32);
    Ok(RunResult {
        head: head_output(graph, &sums, opts.readout.steps_read(steps)),
        ledger,
        spikes: record,
        voxels_per_step: inputs.iter().map(VoxelFrame::len).collect(),
    })
}

/// A calibration hook: called before each LIF population fires with the
/// statistics of its accumulated input; it may return a per-channel scale
/// for that input and a replacement bias.
pub type CalibrationHook<'a> =
    &'a mut dyn FnMut(usize, &[ChannelStats]) -> Option<(Vec<f32>, Vec<f32>)>;

/// Runs one frame event by event.
pub fn run(graph: &SynapticGraph, inputs: &[VoxelFrame], opts: RunOptions) -> Result<RunResult> {
    run_with(graph, inputs, opts, None)
}

/// Runs one step with a calibration hook (see `model::init`).
pub fn run_calibration(
    graph: &SynapticGraph,
    input: &VoxelFrame,
    threads: usize,
    hook: CalibrationHook<'_>,
) -> Result<RunResult> {
    let opts = RunOptions {
        threads,
        ..RunOptions::default()
    };
    run_with(graph, std::slice::from_ref(input), opts, Some(hook))
}

fn rescale_dirty(st: &mut PopState, scale: &[f32], c: usize) {
    for &s in &st.dirty {
        let s = s as usize;
        for (a, k) in st.acc[s * c..s * c + c].iter_mut().zip(scale) {
            *a *= *k;
        }
    }
}

/// Per-channel statistics of the accumulated input over the dirty sites.
fn probe_stats(pop: &Population, st: &PopState) -> Vec<ChannelStats> {
    let c = pop.channels;
    let mut sum = vec![0.0f64; c];
    let mut sq = vec![0.0f64; c];
    for &s in &st.dirty {
        let s = s as usize;
        for ch in 0..c {
            let v = st.acc[s * c + ch] as f64;
            sum[ch] += v;
            sq[ch] += v * v;
        }
    }
    let n = st.dirty.len() as u64;
    (0..c)
        .map(|ch| ChannelStats {
            count: n,
            mean: if n > 0 { sum[ch] / n as f64 } else { 0.0 },
            mean_square: if n > 0 { sq[ch] / n as f64 } else { 0.0 },
        })
        .collect()
}

/// Engine state left by the last run on this thread, for reuse by the next
/// run of the same graph: allocating and first-touching the ~0.8 GB of a
/// wide-model state costs more than resetting it. Reuse never changes a
/// result (the tests run every case twice and compare).
struct Cached {
    graph_id: u64,
    states: Vec<PopState>,
    /// Dirty stamps of later runs start above every stamp already written.
    stamp_base: u32,
}

thread_local! {
    static CACHE: std::cell::RefCell<Option<Cached>> = const { std::cell::RefCell::new(None) };
}

/// Fresh or reset state for every population, and the stamp base to use.
fn take_states(graph: &SynapticGraph) -> Result<(Vec<PopState>, u32)> {
    let cached = CACHE.with(|c| c.borrow_mut().take());
    if let Some(mut c) = cached {
        // Leave room for a run of up to 2^16 steps before the stamps wrap.
        if c.graph_id == graph.id && c.stamp_base < u32::MAX - (1 << 16) {
            for (i, (p, st)) in graph.pops.iter().zip(c.states.iter_mut()).enumerate() {
                reset_state(i, p, st);
            }
            return Ok((c.states, c.stamp_base));
        }
    }
    let states = graph
        .pops
        .iter()
        .enumerate()
        .map(|(i, p)| new_state(i, p))
        .collect::<Result<Vec<_>>>()?;
    Ok((states, 0))
}

fn put_states(graph: &SynapticGraph, states: Vec<PopState>, stamp_base: u32) {
    CACHE.with(|c| {
        *c.borrow_mut() = Some(Cached {
            graph_id: graph.id,
            states,
            stamp_base,
        })
    });
}

/// Returns a population's state to its initial condition. Accumulators are
/// already zero (every dirty site is cleared when its population fires), and
/// the membranes of untracked sites are never read before being set.
fn reset_state(index: usize, p: &Population, st: &mut PopState) {
    if let Some(l) = st.lif.as_mut() {
        if l.params.init == InitMode::Uniform {
            for (i, u) in l.u.iter_mut().enumerate() {
                *u = l.params.initial(index, i);
            }
        } else {
            for &s in &l.tracked_list {
                l.tracked_at[s as usize] = 0;
            }
            l.tracked_list.clear();
        }
        l.background.fill(0.0);
    }
    if p.kind == PopKind::Readout {
        st.readout_sum = Some(super::memory::zeroed(p.neurons()));
    }
    st.dirty.clear();
}

fn new_state(index: usize, p: &Population) -> Result<PopState> {
    let sites = p.grid.sites();
    let n = p.neurons();
    let mut st = PopState {
        acc: Vec::new(),
        stamp: Vec::new(),
        dirty: Vec::new(),
        lif: None,
        readout_sum: None,
    };
    match p.kind {
        PopKind::Input => return Ok(st),
        PopKind::Relu => {
            return Err(Error::Config(format!(
                "layer `{}` is a ReLU: the event engine runs spiking networks; use --engine dense for the ANN",
                p.name
            )))
        }
        PopKind::Lif(params) => {
            let mut lif = LifState {
                params,
                u: super::memory::zeroed(n),
                tracked_at: vec![0; sites],
                tracked_list: Vec::new(),
                background: vec![0.0; p.channels],
            };
            if params.init == InitMode::Uniform {
                for (i, u) in lif.u.iter_mut().enumerate() {
                    *u = params.initial(index, i);
                }
                lif.tracked_at.fill(u32::MAX);
                lif.tracked_list = (0..sites as u32).collect();
            }
            st.lif = Some(lif);
        }
        PopKind::Readout => st.readout_sum = Some(super::memory::zeroed(n)),
    }
    st.acc = super::memory::zeroed(n);
    st.stamp = super::memory::zeroed(sites);
    Ok(st)
}

/// Half-open presynaptic site ranges, ascending and disjoint, that cover
/// every presynaptic site able to reach postsynaptic rows `[r0, r1)`
/// (row = z * Y + y). Within one postsynaptic plane the ranges are cut per
/// presynaptic plane, so a toBEV chunk (one output plane fed by every input
/// plane) does not scan the other chunks' rows.
fn src_site_ranges(p: &Projection, r0: usize, r1: usize) -> Vec<(usize, usize)> {
    let ny = p.dst_grid.y;
    let (oz0, oz1) = (r0 / ny, (r1 - 1) / ny);
    let minmax = |t: &crate::ops::AxisTable, a: usize, b: usize| {
        let mut lo = usize::MAX;
        let mut hi = 0;
        for o in a..=b {
            for &(i, _) in t.of(o) {
                lo = lo.min(i as usize);
                hi = hi.max(i as usize);
            }
        }
        (lo != usize::MAX).then_some((lo, hi))
    };
    let Some((zlo, zhi)) = minmax(&p.inv[0], oz0, oz1) else {
        return Vec::new();
    };
    let (sy, sx) = (p.src_grid.y, p.src_grid.x);
    if oz0 != oz1 {
        return vec![(zlo * sy * sx, (zhi * sy + sy) * sx)];
    }
    let Some((ylo, yhi)) = minmax(&p.inv[1], r0 % ny, (r1 - 1) % ny) else {
        return Vec::new();
    };
    (zlo..=zhi)
        .map(|z| ((z * sy + ylo) * sx, (z * sy + yhi) * sx + sx))
        .collect()
}

/// The postsynaptic rows one worker writes during one delivery.
struct Target<'a> {
    r0: usize,
    r1: usize,
    acc: &'a mut [f32],
    stamp: &'a mut [u32],
    cur: u32,
}

struct Chunk<'a> {
    r0: usize,
    r1: usize,
    acc: &'a mut [f32],
    stamp: &'a mut [u32],
}

/// Delivers one batch through one projection. Postsynaptic rows are split in
/// chunks that workers take from a queue; each chunk owns its slice of the
/// accumulators, and within a chunk events are applied in batch order, so
/// every accumulator sums its inputs in the same order on any thread count.
fn deliver(
    p: &Projection,
    events: Events<'_>,
    dst: &mut PopState,
    cur: u32,
    threads: usize,
) -> OpCounts {
    let mut counts = OpCounts::default();
    let n_events = match events {
        Events::Spikes(s) => s.len(),
        Events::Voxels(v) => v.len() * v.channels,
    };
    counts.add(OpKind::SpikesIn, n_events as u64);
    if n_events == 0 {
        return counts;
    }
    let rows = p.dst_grid.z * p.dst_grid.y;
    let nchunks = if threads <= 1 {
        1
    } else {
        rows.min(threads * 16)
    };
    let row_sites = p.dst_grid.x;
    let c = p.c_out;
    let mut chunks = Vec::with_capacity(nchunks);
    {
        let mut acc: &mut [f32] = &mut dst.acc;
        let mut stamp: &mut [u32] = &mut dst.stamp;
        for i in 0..nchunks {
            let r0 = rows * i / nchunks;
            let r1 = rows * (i + 1) / nchunks;
            let (a, rest_a) = std::mem::take(&mut acc).split_at_mut((r1 - r0) * row_sites * c);
            let (s, rest_s) = std::mem::take(&mut stamp).split_at_mut((r1 - r0) * row_sites);
            acc = rest_a;
            stamp = rest_s;
            chunks.push(Chunk {
                r0,
                r1,
                acc: a,
                stamp: s,
            });
        }
    }
    let kern = super::kernel::select();
    let work = |ch: Chunk<'_>| -> (usize, Vec<u32>, u64) {
        let Chunk { r0, r1, acc, stamp } = ch;
        let mut tgt = Target {
            r0,
            r1,
            acc,
            stamp,
            cur,
        };
        let mut dirty = Vec::new();
        let mut n = 0u64;
        let mut tile = Tile::default();
        for (lo, hi) in src_site_ranges(p, r0, r1) {
            match events {
                Events::Spikes(sp) => {
                    let a = sp.partition_point(|&s| unpack(s).0 < lo);
                    let b = sp.partition_point(|&s| unpack(s).0 < hi);
                    let sp = &sp[a..b];
                    let row_len = p.src_grid.x;
                    let mut i = 0;
                    // One presynaptic row (z, y) at a time: a tile.
                    while i < sp.len() {
                        let row = unpack(sp[i]).0 / row_len;
                        tile.clear();
                        while i < sp.len() && unpack(sp[i]).0 / row_len == row {
                            let site = unpack(sp[i]).0;
                            let start = tile.chans.len();
                            while i < sp.len() && unpack(sp[i]).0 == site {
                                tile.chans.push(unpack(sp[i]).1 as u32);
                                i += 1;
                            }
                            tile.sites.push((site % row_len, start, tile.chans.len()));
                        }
                        n += scatter_tile(p, kern, row, &tile, false, &mut tgt, &mut dirty);
                    }
                }
                Events::Voxels(v) => {
                    let a = v.sites.partition_point(|&s| (s as usize) < lo);
                    let b = v.sites.partition_point(|&s| (s as usize) < hi);
                    let row_len = p.src_grid.x;
                    let mut i = a;
                    while i < b {
                        let row = v.sites[i] as usize / row_len;
                        tile.clear();
                        while i < b && v.sites[i] as usize / row_len == row {
                            let start = tile.chans.len();
                            tile.chans.extend(0..v.channels as u32);
                            tile.vals
                                .extend_from_slice(&v.feats[i * v.channels..(i + 1) * v.channels]);
                            tile.sites.push((
                                v.sites[i] as usize % row_len,
                                start,
                                tile.chans.len(),
                            ));
                            i += 1;
                        }
                        n += scatter_tile(p, kern, row, &tile, true, &mut tgt, &mut dirty);
                    }
                }
            }
        }
        (r0, dirty, n)
    };
    let mut results: Vec<(usize, Vec<u32>, u64)> = if nchunks == 1 {
        chunks.into_iter().map(work).collect()
    } else {
        let queue = crossbeam::queue::SegQueue::new();
        for ch in chunks {
            queue.push(ch);
        }
        let out = std::sync::Mutex::new(Vec::with_capacity(nchunks));
        std::thread::scope(|sc| {
            for _ in 0..threads {
                sc.spawn(|| {
                    while let Some(ch) = queue.pop() {
                        let r = work(ch);
                        out.lock()
                            .expect("no worker panics while holding the lock")
                            .push(r);
                    }
                });
            }
        });
        out.into_inner().expect("workers finished")
    };
    results.sort_unstable_by_key(|r| r.0);
    let mut ops = 0u64;
    for (_, d, n) in results {
        dst.dirty.extend(d);
        ops += n;
    }
    let kind = if matches!(events, Events::Voxels(_)) {
        OpKind::Mac
    } else {
        OpKind::SynapticAc
    };
    counts.add(kind, ops);
    counts
}

/// The events of one presynaptic row: per site (x, channel range), the
/// channels in ascending order, and their values for real-valued input.
#[derive(Default)]
struct Tile {
    sites: Vec<(usize, usize, usize)>,
    chans: Vec<u32>,
    vals: Vec<f32>,
}

impl Tile {
    fn clear(&mut self) {
        self.sites.clear();
        self.chans.clear();
        self.vals.clear();
    }
}

/// Adds the events of one presynaptic row to every in-range postsynaptic
/// site of the chunk; returns the synaptic ops done (one per weight added).
///
/// Kernel offsets are the outer loop, so one offset's weight block stays in
/// L1 while the row's sites sweep contiguous accumulators. Order is still
/// canonical: for one postsynaptic site, the tile reaches it once per x
/// offset, and `k_order` visits those offsets in ascending presynaptic x;
/// earlier rows were delivered before this one.
#[inline(always)]
fn scatter_tile(
    p: &Projection,
    kern: super::kernel::AccumulateFn,
    src_row: usize,
    tile: &Tile,
    valued: bool,
    ch: &mut Target<'_>,
    dirty: &mut Vec<u32>,
) -> u64 {
    let c = p.c_out;
    let cur = ch.cur;
    let (iz, iy) = (src_row / p.src_grid.y, src_row % p.src_grid.y);
    let (ny, nx) = (p.dst_grid.y, p.dst_grid.x);
    let [sz, sy, sx] = p.kernel.size;
    let block = p.c_in * c;
    let base = ch.r0 * nx;
    let mut n = 0u64;
    for &kz in &p.k_order[0] {
        let oz = p.direct[0][iz * sz + kz as usize];
        if oz == u32::MAX {
            continue;
        }
        for &ky in &p.k_order[1] {
            let oy = p.direct[1][iy * sy + ky as usize];
            if oy == u32::MAX {
                continue;
            }
            let row = oz as usize * ny + oy as usize;
            if row < ch.r0 || row >= ch.r1 {
                continue;
            }
            let row_site = row * nx;
            for &kx in &p.k_order[2] {
                let k = p.k_index(kz, ky, kx);
                let w = &p.weight[k * block..(k + 1) * block];
                for &(ix, a, b) in &tile.sites {
                    let ox = p.direct[2][ix * sx + kx as usize];
                    if ox == u32::MAX {
                        continue;
                    }
                    let s = row_site + ox as usize;
                    let ls = s - base;
                    let vals = valued.then(|| &tile.vals[a..b]);
                    kern(
                        &mut ch.acc[ls * c..ls * c + c],
                        w,
                        c,
                        &tile.chans[a..b],
                        vals,
                    );
                    if ch.stamp[ls] != cur {
                        ch.stamp[ls] = cur;
                        dirty.push(s as u32);
                    }
                    n += (c * (b - a)) as u64;
                }
            }
        }
    }
    n
}

/// Integrates and fires a LIF population; returns its spikes, sorted.
fn fire_lif(
    pop: &Population,
    bias: &[f32],
    st: &mut PopState,
    cur: u32,
    threads: usize,
    counts: &mut OpCounts,
) -> Vec<u64> {
    let c = pop.channels;
    let sites = pop.grid.sites();
    let lif = st.lif.as_mut().expect("LIF state");
    let params = lif.params;
    st.dirty.sort_unstable();
    let newly: Vec<u32> = st
        .dirty
        .iter()
        .copied()
        .filter(|&s| lif.tracked_at[s as usize] == 0)
        .collect();
    if !newly.is_empty() {
        // Their membranes start from the shared trajectory; the copy happens
        // in the parallel update below, which also spreads the first touch
        // of fresh memory over the workers.
        for &s in &newly {
            lif.tracked_at[s as usize] = cur;
        }
        lif.tracked_list = merge_sorted(&lif.tracked_list, &newly);
    }
    let background = &lif.background;
    let tracked_at = &lif.tracked_at;
    // Tracked sites are updated in parallel over contiguous site ranges;
    // each range's spikes come out sorted, so their concatenation is too.
    let list = &lif.tracked_list;
    let nchunks = if threads <= 1 || list.len() < 4096 {
        1
    } else {
        threads * 2
    };
    let mut parts = Vec::with_capacity(nchunks);
    {
        let mut u_rest: &mut [f32] = &mut lif.u;
        let mut a_rest: &mut [f32] = &mut st.acc;
        let mut done = 0usize;
        for i in 0..nchunks {
            let lo = list.len() * i / nchunks;
            let hi = list.len() * (i + 1) / nchunks;
            let site_end = if i + 1 == nchunks {
                sites
            } else {
                list[hi] as usize
            };
            let (u, ur) = std::mem::take(&mut u_rest).split_at_mut((site_end - done) * c);
            let (a, ar) = std::mem::take(&mut a_rest).split_at_mut((site_end - done) * c);
            u_rest = ur;
            a_rest = ar;
            parts.push((done, &list[lo..hi], u, a));
            done = site_end;
        }
    }
    let stamp = &st.stamp;
    let update = |(base, list, u, a): (usize, &[u32], &mut [f32], &mut [f32])| -> (Vec<u64>, u64) {
        let mut spikes = Vec::new();
        let mut with_input = 0u64;
        for &s in list {
            let s = s as usize;
            let l = s - base;
            let u = &mut u[l * c..l * c + c];
            let a = &mut a[l * c..l * c + c];
            if tracked_at[s] == cur {
                u.copy_from_slice(background);
            }
            for ch in 0..c {
                let x = a[ch] + bias[ch];
                if params.step(&mut u[ch], x) {
                    spikes.push(pack(s, ch));
                }
            }
            if stamp[s] == cur {
                a.fill(0.0);
                with_input += 1;
            }
        }
        (spikes, with_input)
    };
    let results: Vec<(Vec<u64>, u64)> = if nchunks == 1 {
        parts.into_iter().map(update).collect()
    } else {
        std::thread::scope(|sc| {
            let hs: Vec<_> = parts
                .into_iter()
                .map(|pt| sc.spawn(|| update(pt)))
                .collect();
            hs.into_iter()
                .map(|h| h.join().expect("LIF worker"))
                .collect()
        })
    };
    let mut spikes = Vec::with_capacity(results.iter().map(|r| r.0.len()).sum());
    let mut with_input = 0u64;
    for (sp, w) in results {
        spikes.extend(sp);
        with_input += w;
    }
    let tracked = lif.tracked_list.len() as u64;
    let cc = c as u64;
    counts.add(OpKind::UpdatesWithInput, with_input * cc);
    counts.add(OpKind::UpdatesWithoutInput, (tracked - with_input) * cc);
    counts.add(OpKind::IdleNeurons, (sites as u64 - tracked) * cc);
    counts.add(OpKind::BiasAdds, tracked * cc + cc);
    let mut bg_fired = Vec::new();
    for (ch, (u, b)) in lif.background.iter_mut().zip(bias).enumerate() {
        // `0.0 + b` is the dense engine's current of a neuron without input.
        if params.step(u, 0.0 + b) {
            bg_fired.push(ch);
        }
    }
    if !bg_fired.is_empty() && (tracked as usize) < sites {
        // Every untracked neuron of these channels fires: merge their spikes
        // into site order.
        let mut out =
            Vec::with_capacity(spikes.len() + (sites - tracked as usize) * bg_fired.len());
        let mut k = 0;
        for s in 0..sites {
            if lif.tracked_at[s] != 0 {
                while k < spikes.len() && unpack(spikes[k]).0 == s {
                    out.push(spikes[k]);
                    k += 1;
                }
            } else {
                out.extend(bg_fired.iter().map(|&ch| pack(s, ch)));
            }
        }
        spikes = out;
    }
    st.dirty.clear();
    counts.add(OpKind::SpikesOut, spikes.len() as u64);
    spikes
}

/// Adds one step's output of a readout population to its running sum.
fn integrate_readout(pop: &Population, st: &mut PopState, cur: u32, counts: &mut OpCounts) {
    let c = pop.channels;
    let sum = st.readout_sum.as_mut().expect("readout state");
    let mut with_input = 0u64;
    for s in 0..pop.grid.sites() {
        let a = &mut st.acc[s * c..s * c + c];
        let out = &mut sum[s * c..s * c + c];
        for ch in 0..c {
            out[ch] += a[ch] + pop.bias[ch];
        }
        if st.stamp[s] == cur {
            a.fill(0.0);
            with_input += 1;
        }
    }
    let sites = pop.grid.sites() as u64;
    let cc = c as u64;
    counts.add(OpKind::UpdatesWithInput, with_input * cc);
    counts.add(OpKind::UpdatesWithoutInput, (sites - with_input) * cc);
    counts.add(OpKind::BiasAdds, sites * cc);
    st.dirty.clear();
}

fn merge_sorted(a: &[u32], b: &[u32]) -> Vec<u32> {
    let mut out = Vec::with_capacity(a.len() + b.len());
    let (mut i, mut j) = (0, 0);
    while i < a.len() && j < b.len() {
        if a[i] <= b[j] {
            out.push(a[i]);
            i += 1;
        } else {
            out.push(b[j]);
            j += 1;
        }
    }
    out.extend_from_slice(&a[i..]);
    out.extend_from_slice(&b[j..]);
    out
}
