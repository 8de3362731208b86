//! The clock-driven dense reference engine.
//!
//! Every neuron of every population is updated at every step, and every
//! in-range synapse is evaluated as `acc += input * weight`, gathering over
//! presynaptic sites in ascending order and channels in ascending order:
//! the same order in which the event engine's accumulators receive their
//! events, so both engines produce bit-identical currents. (Adding the
//! product of a zero input is an exact identity.) Its ledger counts the
//! event-equivalent work (ops whose input was a spike, a non-zero ReLU value
//! or an occupied voxel) so that the two ledgers can be compared entry by
//! entry, and its neuron updates by the same rule (`update::lif_counts`):
//! a neuron without input so far counts as idle, as the event engine's
//! shared trajectory. `gather` also returns the dense work it really did.
//! Synaptic delays are honoured by reading the source's output of step
//! t - delay.

use crate::error::Result;
use crate::graph::{PopId, PopKind, Projection, SynapticGraph};
use crate::input::VoxelFrame;
use crate::ledger::{Ledger, OpCounts, OpKind};

use super::kernel::Source;
use super::{pack, update, RunOptions, RunResult, SpikeRecord, SpikeSet};

/// Runs one frame densely.
pub fn run(graph: &SynapticGraph, inputs: &[VoxelFrame], opts: RunOptions) -> Result<RunResult> {
    let steps = inputs.len();
    let np = graph.pops.len();
    let mut ledger = Ledger::new(graph, steps);
    let mut record = opts.record_spikes.then(|| SpikeRecord {
        per_pop: vec![vec![Vec::new(); steps]; np],
    });
    let mut sets = opts
        .record_spike_sets
        .then(|| vec![vec![SpikeSet::default(); steps]; np]);
    let mut membranes: Vec<Vec<f32>> = graph
        .pops
        .iter()
        .enumerate()
        .map(|(i, p)| match p.kind {
            PopKind::Lif(l) => (0..p.neurons()).map(|k| l.initial(i, k)).collect(),
            _ => Vec::new(),
        })
        .collect();
    let mut sums: Vec<Vec<f32>> = graph
        .pops
        .iter()
        .map(|p| {
            if p.kind == PopKind::Readout {
                vec![0.0; p.neurons()]
            } else {
                Vec::new()
            }
        })
        .collect();
    let mut lasts = sums.clone();
    // Sites that ever received input (the ledger rule's tracked sites).
    let mut ever: Vec<Vec<bool>> = graph
        .pops
        .iter()
        .map(|p| vec![false; p.grid.sites()])
        .collect();
    let threads = opts.threads.max(1);
    // Outputs of the last `max_delay + 1` steps: `outs[t][p]`, and which
    // input sites hold a voxel.
    let keep = graph.max_delay().saturating_add(1);
    let mut outs: Vec<Vec<Vec<f32>>> = Vec::with_capacity(steps);
    let mut occupied: Vec<Vec<bool>> = Vec::with_capacity(steps);
    for (t, inp) in inputs.iter().enumerate() {
        if t >= keep {
            outs[t - keep] = Vec::new();
            occupied[t - keep] = Vec::new();
        }
        outs.push(vec![Vec::new(); np]);
        let p0 = &graph.pops[0];
        let mut occ = vec![false; p0.grid.sites()];
        let mut x0 = vec![0.0f32; p0.neurons()];
        for (i, &s) in inp.sites.iter().enumerate() {
            occ[s as usize] = true;
            x0[s as usize * p0.channels..(s as usize + 1) * p0.channels]
                .copy_from_slice(&inp.feats[i * inp.channels..(i + 1) * inp.channels]);
        }
        outs[t][0] = x0;
        occupied.push(occ);
        ledger.layers[0].per_step[t].add(OpKind::SpikesOut, (inp.len() * inp.channels) as u64);
        for p in 1..np {
            let pop = &graph.pops[p];
            if pop.kind == PopKind::Readout && !opts.readout.evaluates(t, steps) {
                continue;
            }
            let c = pop.channels;
            let mut acc = vec![0.0f32; pop.neurons()];
            let mut has_input = vec![false; pop.grid.sites()];
            let mut counts = OpCounts::default();
            for &j in &pop.incoming {
                let proj = &graph.projs[j];
                // A batch emitted at step t - delay arrives now.
                let Some(ts) = t.checked_sub(proj.delay) else {
                    continue;
                };
                let src_out = &outs[ts][proj.src.index()];
                let live: Vec<bool> = if proj.src.is_input() {
                    occupied[ts].clone()
                } else {
                    src_out
                        .chunks_exact(proj.c_in)
                        .map(|r| r.iter().any(|&v| v != 0.0))
                        .collect()
                };
                let spikes_in = if proj.src.is_input() {
                    (inputs[ts].len() * inputs[ts].channels) as u64
                } else {
                    src_out.iter().filter(|&&v| v != 0.0).count() as u64
                };
                counts.add(OpKind::SpikesIn, spikes_in);
                let (eq_ops, _dense_ops) =
                    gather(proj, src_out, &live, &mut acc, &mut has_input, threads);
                let kind = if proj.src.is_input() || graph.pops[proj.src].kind == PopKind::Relu {
                    OpKind::Mac
                } else {
                    OpKind::SynapticAc
                };
                counts.add(kind, eq_ops);
            }
            let with_input = has_input.iter().filter(|&&b| b).count();
            let sites = pop.grid.sites();
            for (e, &h) in ever[p].iter_mut().zip(&has_input) {
                *e |= h;
            }
            let mut out = vec![0.0f32; pop.neurons()];
            match pop.kind {
                PopKind::Lif(params) => {
                    let tracked = if update::shares_trajectory(&params) {
                        ever[p].iter().filter(|&&b| b).count()
                    } else {
                        sites
                    };
                    counts += update::lif_counts(&params, c, sites, tracked, with_input);
                    let u = &mut membranes[p];
                    let mut spikes = Vec::new();
                    for (i, (a, o)) in acc.iter().zip(out.iter_mut()).enumerate() {
                        let x = a + pop.bias[i % c];
                        if params.step(&mut u[i], x) {
                            *o = 1.0;
                            spikes.push(pack(i / c, i % c));
                        }
                    }
                    counts.add(OpKind::SpikesOut, spikes.len() as u64);
                    if let Some(sets) = sets.as_mut() {
                        sets[p][t] = SpikeSet::from_packed(&spikes, c, pop.neurons());
                    }
                    if let Some(rec) = record.as_mut() {
                        rec.per_pop[p][t] = spikes;
                    }
                }
                PopKind::Relu => {
                    counts += update::dense_counts(c, sites, with_input);
                    let mut nz = 0u64;
                    for (i, (a, o)) in acc.iter().zip(out.iter_mut()).enumerate() {
                        let x = a + pop.bias[i % c];
                        if x > 0.0 {
                            *o = x;
                            nz += 1;
                        }
                    }
                    counts.add(OpKind::SpikesOut, nz);
                }
                PopKind::Readout => {
                    counts += update::dense_counts(c, sites, with_input);
                    let last = &mut lasts[p];
                    for (i, (a, s)) in acc.iter().zip(sums[p].iter_mut()).enumerate() {
                        let v = a + pop.bias[i % c];
                        *s += v;
                        last[i] = v;
                    }
                }
                PopKind::Input => unreachable!("population 0 is the only input"),
            }
            outs[t][p] = out;
            ledger.layers[p].per_step[t] += counts;
        }
    }
    let sums: Vec<(PopId, Vec<f32>)> = graph
        .readouts()
        .into_iter()
        .map(|p| (p, std::mem::take(&mut sums[p.index()])))
        .collect();
    let lasts: Vec<(PopId, Vec<f32>)> = graph
        .readouts()
        .into_iter()
        .map(|p| (p, std::mem::take(&mut lasts[p.index()])))
        .collect();
    Ok(RunResult {
        head_last_step: graph.head_output(&lasts, 1),
        head: graph.head_output(&sums, opts.readout.steps_read(steps)),
        ledger,
        spikes: record,
        spike_sets: sets,
        voxels_per_step: inputs.iter().map(VoxelFrame::len).collect(),
    })
}

/// Gathers one projection into `acc` for every postsynaptic site, in
/// parallel over site ranges. Returns (event-equivalent ops, dense ops).
fn gather(
    p: &Projection,
    src: &[f32],
    live: &[bool],
    acc: &mut [f32],
    has_input: &mut [bool],
    threads: usize,
) -> (u64, u64) {
    let sites = p.dst_grid.sites();
    let c = p.c_out;
    // More chunks than this would only add threads.
    let nchunks = threads.min(sites).clamp(1, super::state::MAX_CHUNKS);
    let mut parts = Vec::with_capacity(nchunks);
    {
        let mut a: &mut [f32] = acc;
        let mut h: &mut [bool] = has_input;
        for i in 0..nchunks {
            let s0 = sites * i / nchunks;
            let s1 = sites * (i + 1) / nchunks;
            let (x, ra) = std::mem::take(&mut a).split_at_mut((s1 - s0) * c);
            let (y, rh) = std::mem::take(&mut h).split_at_mut(s1 - s0);
            a = ra;
            h = rh;
            parts.push((s0, s1, x, y));
        }
    }
    let kern = super::kernel::select();
    let all: Vec<u32> = (0..p.c_in as u32).collect();
    let block = p.c_in * c;
    let work = |(s0, s1, a, h): (usize, usize, &mut [f32], &mut [bool])| -> (u64, u64) {
        let (mut eq, mut dense) = (0u64, 0u64);
        let sg = p.src_grid;
        let mut srcs: Vec<Source<'_>> = Vec::with_capacity(p.kernel.volume());
        for s in s0..s1 {
            let [oz, oy, ox] = p.dst_grid.coords(s);
            srcs.clear();
            for &(iz, kz) in p.inv[0].of(oz) {
                for &(iy, ky) in p.inv[1].of(oy) {
                    for &(ix, kx) in p.inv[2].of(ox) {
                        let ss = sg.site(iz as usize, iy as usize, ix as usize);
                        let k = p.k_index(kz, ky, kx);
                        let vals = &src[ss * p.c_in..(ss + 1) * p.c_in];
                        // Every weight times its input, zero or not: a dense pass.
                        srcs.push(Source {
                            w: &p.weight[k * block..(k + 1) * block],
                            chans: &all,
                            vals: Some(vals),
                        });
                        dense += block as u64;
                        let nz = if p.src.is_input() {
                            if live[ss] {
                                p.c_in as u64
                            } else {
                                0
                            }
                        } else {
                            vals.iter().filter(|&&v| v != 0.0).count() as u64
                        };
                        if nz > 0 {
                            eq += nz * c as u64;
                            h[s - s0] = true;
                        }
                    }
                }
            }
            kern(&mut a[(s - s0) * c..(s - s0 + 1) * c], c, &srcs);
        }
        (eq, dense)
    };
    if nchunks == 1 {
        parts
            .into_iter()
            .map(work)
            .fold((0, 0), |x, y| (x.0 + y.0, x.1 + y.1))
    } else {
        std::thread::scope(|sc| {
            let handles: Vec<_> = parts
                .into_iter()
                .map(|part| sc.spawn(move || work(part)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("dense worker"))
                .fold((0, 0), |x, y| (x.0 + y.0, x.1 + y.1))
        })
    }
}
