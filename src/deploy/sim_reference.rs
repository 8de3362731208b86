//! The plain per-neuron implementation of the chip's state, kept as the
//! reference the event-driven run (`fixed_pop`, `fixed_delivery`) is tested
//! against: every mapped neuron has its own state and is updated one by one
//! every step; every spike visits every synapse it reaches, adding the
//! stored weight to the target's current and counting per target core.
//!
//! Contract: the step contract of `sim` (`SimOptions::per_neuron` selects
//! it); it is slow (its time grows with the
//! mapped neurons times the steps), so it serves small networks in tests.

use super::lif_fixed::State;
use super::quant::QuantProj;
use super::sim::{
    aligned_bounds, merge_cores, ChipState, Counts, Ctx, Delivered, Emitted, Message, Role, Soma,
    StepAt, Update,
};
use crate::engine::unpack;

struct PopState {
    st: Vec<State>,
    a_in: Vec<i32>,
    input: Vec<bool>,
}

/// Every neuron of every on-chip population.
pub(super) struct ReferenceState {
    pops: Vec<Option<PopState>>,
}

impl ChipState for ReferenceState {
    fn new(ctx: &Ctx<'_>) -> Self {
        let pops = (0..ctx.g.pops.len())
            .map(|p| {
                (ctx.roles[p] == Role::Chip).then(|| {
                    let n = ctx.g.pops[p].neurons();
                    PopState {
                        st: vec![State::default(); n],
                        a_in: vec![0; n],
                        input: vec![false; n],
                    }
                })
            })
            .collect();
        ReferenceState { pops }
    }

    fn update(&mut self, ctx: &Ctx<'_>, p: usize, at: &StepAt<'_>) -> Update {
        let ps = self.pops[p].as_mut().expect("chip state");
        update_pop(ctx, p, ps, at.window, at.base_ps)
    }

    fn deliver(&mut self, ctx: &Ctx<'_>, j: usize, (sp, emit): &Emitted) -> Delivered {
        let d = ctx.g.projs[j].dst.index();
        let ps = self.pops[d].as_mut().expect("chip");
        deliver(ctx, j, &sp.packed, emit, ps)
    }

    fn voltages(&self, _ctx: &Ctx<'_>, p: usize) -> Vec<i32> {
        let ps = self.pops[p].as_ref().expect("chip state");
        ps.st.iter().map(|s| s.v).collect()
    }
}

/// Updates every neuron of on-chip population `p`, in parallel over
/// core-aligned site ranges.
fn update_pop(ctx: &Ctx<'_>, p: usize, ps: &mut PopState, window: bool, base_ps: &[u64]) -> Update {
    let (g, map) = (ctx.g, ctx.map);
    let qp = ctx.q.pops[p].as_ref().expect("checked");
    let m = map.pops[p].as_ref().expect("checked");
    let pop = &g.pops[p];
    let c = pop.channels;
    let bounds = aligned_bounds(pop.grid.sites(), m.sites_per_block, ctx.threads);
    let mut parts = Vec::with_capacity(bounds.len() - 1);
    {
        let (mut st, mut a, mut f): (&mut [State], &mut [i32], &mut [bool]) =
            (&mut ps.st, &mut ps.a_in, &mut ps.input);
        for w in bounds.windows(2) {
            let n = (w[1] - w[0]) * c;
            let (x, rs) = std::mem::take(&mut st).split_at_mut(n);
            let (y, ra) = std::mem::take(&mut a).split_at_mut(n);
            let (z, rf) = std::mem::take(&mut f).split_at_mut(n);
            st = rs;
            a = ra;
            f = rf;
            parts.push((w[0], x, y, z));
        }
    }
    let lat = ctx.soma_ps;
    let work = |(s0, st, a, f): (usize, &mut [State], &mut [i32], &mut [bool])| -> Update {
        let sb0 = s0 / m.sites_per_block;
        let nsb = (st.len() / c).div_ceil(m.sites_per_block);
        let first = m.first_block + sb0 * m.channel_groups;
        let mut blocks: Vec<(Counts, u64)> = (0..nsb * m.channel_groups)
            .map(|b| (Counts::default(), base_ps[map.block_core[first + b]]))
            .collect();
        let mut soma = Soma::default();
        for (i, s) in st.iter_mut().enumerate() {
            let (site, ch) = (s0 + i / c, i % c);
            let bias = if window { qp.bias[ch] } else { 0 };
            let b = (site / m.sites_per_block - sb0) * m.channel_groups + ch / m.channels_per_block;
            if s.v != 0 || s.u != 0 || f[i] || bias != 0 {
                soma.update(
                    &qp.lif,
                    s,
                    a[i] as i64,
                    bias,
                    &mut blocks[b],
                    lat,
                    (site, ch),
                );
            } else {
                Soma::idle(&mut blocks[b], lat);
            }
        }
        a.iter_mut().for_each(|v| *v = 0);
        f.iter_mut().for_each(|v| *v = false);
        Update::from_blocks(blocks, first, map, soma)
    };
    Update::merge(crate::par::map_parts(ctx.threads, parts, work))
}

/// Delivers the spikes `sp` through projection `j`, every synapse one by one.
fn deliver(
    ctx: &Ctx<'_>,
    j: usize,
    sp: &[u64],
    emit: &[u64],
    dst: &mut PopState,
) -> (Vec<Counts>, Vec<Message>) {
    let (g, map) = (ctx.g, ctx.map);
    let pr = &g.projs[j];
    let p = pr.src.index();
    let dm = map.pops[pr.dst.index()].as_ref().expect("mapped");
    let qw = ctx.q.projs[j].as_ref().expect("quantised");
    let c_out = pr.c_out;
    let ncores = map.cores.len();
    let bounds = aligned_bounds(pr.dst_grid.sites(), dm.sites_per_block, ctx.threads);
    let mut parts = Vec::with_capacity(bounds.len() - 1);
    {
        let (mut a, mut f): (&mut [i32], &mut [bool]) = (&mut dst.a_in, &mut dst.input);
        for b in bounds.windows(2) {
            let n = (b[1] - b[0]) * c_out;
            let (x, ra) = std::mem::take(&mut a).split_at_mut(n);
            let (y, rf) = std::mem::take(&mut f).split_at_mut(n);
            a = ra;
            f = rf;
            parts.push((b[0], b[1], x, y));
        }
    }
    // Stored synapses per (kernel offset, input channel, destination channel group).
    let nnz = super::fixed_delivery::stored_per_group(qw, pr.kernel.volume() * pr.c_in, c_out, dm);
    let work =
        |(lo, hi, a, f): (usize, usize, &mut [i32], &mut [bool])| -> (Vec<Counts>, Vec<Message>) {
            let mut cc = vec![Counts::default(); ncores];
            let mut msgs = Vec::new();
            let mut per_dst: Vec<(usize, u32)> = Vec::new();
            // Slot of a destination core in `per_dst` for the current spike (stamped).
            let mut stamp = vec![u32::MAX; ncores];
            let mut slot = vec![0u32; ncores];
            for (n, &k) in sp.iter().enumerate() {
                let (site, ci) = unpack(k);
                let [z, y, x] = pr.src_grid.coords(site);
                per_dst.clear();
                let epoch = n as u32;
                for &(oz, kz) in pr.fwd[0].of(z) {
                    for &(oy, ky) in pr.fwd[1].of(y) {
                        for &(ox, kx) in pr.fwd[2].of(x) {
                            let o = pr.dst_grid.site(oz as usize, oy as usize, ox as usize);
                            if o < lo || o >= hi {
                                continue;
                            }
                            let kk = pr.k_index(kz, ky, kx);
                            let r = kk * pr.c_in + ci;
                            let row = &qw.mantissa[r * c_out..(r + 1) * c_out];
                            let base = (o - lo) * c_out;
                            for ((av, fv), &m) in a[base..base + c_out]
                                .iter_mut()
                                .zip(&mut f[base..base + c_out])
                                .zip(row)
                            {
                                let wv = QuantProj::current(m, qw.shift);
                                *av = av.wrapping_add(wv);
                                *fv |= wv != 0;
                            }
                            for grp in 0..dm.channel_groups {
                                let ops = nnz[r * dm.channel_groups + grp];
                                let core = map.block_core[dm.first_block
                                    + (o / dm.sites_per_block) * dm.channel_groups
                                    + grp];
                                if stamp[core] == epoch {
                                    per_dst[slot[core] as usize].1 += ops;
                                } else {
                                    stamp[core] = epoch;
                                    slot[core] = per_dst.len() as u32;
                                    per_dst.push((core, ops));
                                }
                            }
                        }
                    }
                }
                let src_core = map.core_of(p, site, ci);
                for &(core, ops) in &per_dst {
                    ctx.count_messages(&mut cc, src_core, core, 1);
                    cc[core].synaptic_ops += ops as u64;
                    if ctx.keep_messages {
                        msgs.push(Message::new(src_core, core, ops, emit[n], n));
                    }
                }
            }
            (cc, msgs)
        };
    merge_cores(crate::par::map_parts(ctx.threads, parts, work), ncores)
}
