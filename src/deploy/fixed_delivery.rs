//! Delivery of one population's spikes through one projection into the
//! event-driven state (`fixed_pop`), and the message count.
//!
//! Contract: two passes over the same spikes, with the counts of
//! `sim_reference`:
//!
//! * accumulation, in parallel over row-aligned ranges of postsynaptic
//!   sites: presynaptic rows with spikes in ascending order, kernel offsets
//!   outer (one offset's weight block stays in cache), the row's spiking
//!   sites and channels inner; each (spike, target site) adds the stored
//!   weight row to the target's current (integer, so the order does not
//!   matter) and its stored (non-zero) synapses of each channel group to
//!   that group's core as synaptic ops. A target site is tracked from here on;
//! * messages, in parallel over ranges of spikes: one per (spike, destination
//!   core), the cores being every channel group of every site block the
//!   spike's targets touch (zero weights included: the hardware reaches the
//!   core either way), found per target row from the contiguous runs of
//!   its x targets. Hops by X-then-Y routing. With `keep_messages`, each
//!   message's synaptic ops are counted target by target.
//!
//! The additions are plain integer loops compiled for the widest SIMD the
//! CPU has (`simd::dispatch`). With AVX-512 VNNI and weights that fit
//! bytes (`Form::Quads`), `dot4` adds four channels' rows per instruction
//! and tallies the synaptic ops in the same pass; with AVX2 but no VNNI
//! (`Form::Rows8`), `rows8` adds byte rows one channel at a time in i16
//! lanes with the same tally.
//! The results do not depend on the path taken.

use super::dot4::{Groups, Quads, SiteQuads, Tally};
use super::fixed_pop::{Part, PopState};
use super::lif_fixed::{tag, State};
use super::mapping::PopMap;
use super::quant::QuantProj;
use super::rows8::Rows8;
use super::sim::{aligned_bounds, merge_cores, parts_for, Counts, Ctx, Message, SpikeList};
use crate::engine::delivery::src_site_ranges;
use crate::engine::unpack;
use crate::graph::Projection;

/// Stored (non-zero) synapses per (weight row, destination channel group):
/// `rows` rows of `c_out` weights of `q`.
pub(super) fn stored_per_group(q: &QuantProj, rows: usize, c_out: usize, dm: &PopMap) -> Vec<u32> {
    let shift = q.shift;
    (0..rows)
        .flat_map(|r| {
            let row = &q.mantissa[r * c_out..(r + 1) * c_out];
            (0..dm.channel_groups).map(move |grp| {
                let c0 = grp * dm.channels_per_block;
                let c1 = (c0 + dm.channels_per_block).min(c_out);
                let stored = row[c0..c1]
                    .iter()
                    .map(|&m| QuantProj::current(m, shift) != 0);
                stored.filter(|&s| s).count() as u32
            })
        })
        .collect()
}

/// Which byte-mantissa accumulation this CPU runs, if any.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Bytes {
    /// AVX-512 VNNI: four channels per instruction (`dot4`).
    Quads,
    /// AVX2 without VNNI: byte rows summed in i16 lanes (`rows8`).
    Rows8,
    /// Neither: i16 or i32 weights read channel by channel.
    None,
}

impl Bytes {
    /// The fastest this CPU has.
    pub fn available() -> Bytes {
        if super::dot4::available() {
            Bytes::Quads
        } else if super::rows8::available() {
            Bytes::Rows8
        } else {
            Bytes::None
        }
    }
}

/// How the accumulation reads a projection's stored weights.
pub(super) enum Form {
    /// Byte mantissas, four input channels per VNNI instruction (`dot4`).
    Quads(Quads),
    /// Byte mantissas, one input channel at a time in i16 lanes (`rows8`).
    Rows8(Rows8),
    /// i16 mantissas with one shift (`narrow`).
    Narrow(Vec<i16>, u32),
    /// The weights in current units, when they do not narrow.
    Wide(Vec<i32>),
}

impl Form {
    /// The narrowest form of projection `pr`'s weights `w` into `dm`:
    /// byte mantissas (in the layout of `bytes`) when every mantissa fits a
    /// byte and a block's tally cannot overflow i32, else i16 mantissas
    /// when they fit, else the i32 weights themselves.
    pub fn of(q: &QuantProj, pr: &Projection, dm: &PopMap, bytes: Bytes) -> Form {
        let Some((m, shift)) = narrow(q.weights()) else {
            return Form::Wide(q.weights().collect());
        };
        let gr = Groups {
            groups: dm.channel_groups,
            size: dm.channels_per_block,
        };
        // Spikes that can reach one block in one delivery (its sites times
        // the largest fan-in of a site times c_in); each adds at most 127
        // zero weights to a tally lane.
        let dims = [pr.dst_grid.z, pr.dst_grid.y, pr.dst_grid.x];
        let fan_in: u64 = (0..3)
            .map(|a| {
                (0..dims[a])
                    .map(|i| pr.inv[a].of(i).len())
                    .max()
                    .unwrap_or(0) as u64
            })
            .product();
        let reach = dm.sites_per_block as u64 * fan_in * pr.c_in as u64;
        let fits = reach * 128 < i32::MAX as u64;
        let form = match bytes {
            _ if !fits => None,
            Bytes::Quads => Quads::new(&m, shift, pr.c_in, pr.c_out, gr).map(Form::Quads),
            Bytes::Rows8 => Rows8::new(&m, shift, pr.c_in, pr.c_out, gr).map(Form::Rows8),
            Bytes::None => None,
        };
        form.unwrap_or(Form::Narrow(m, shift))
    }
}

/// Delivers `sp` (of `j`'s source) through projection `j` into `dst`;
/// `nnz` is `stored_per_group` of `j`'s weights, `form` the form the
/// accumulation reads them in.
pub(super) fn deliver(
    ctx: &Ctx<'_>,
    j: usize,
    sp: &SpikeList,
    emit: &[u64],
    nnz: &[u32],
    form: &Form,
    dst: &mut PopState,
) -> (Vec<Counts>, Vec<Message>) {
    let pr = &ctx.g.projs[j];
    let dm = ctx.map.pops[pr.dst.index()].as_ref().expect("mapped");
    let ops = match form {
        Form::Quads(q) => {
            let rows = QuadRows {
                q,
                sites: sp.quads(ctx.threads),
            };
            accumulate(ctx, pr, sp, &rows, nnz, dm, dst)
        }
        Form::Rows8(p) => accumulate(ctx, pr, sp, &ByteRows { p }, nnz, dm, dst),
        Form::Narrow(w, shift) => accumulate(ctx, pr, sp, &Rows::of(w, *shift, pr), nnz, dm, dst),
        Form::Wide(w) => accumulate(ctx, pr, sp, &Rows::of(w, 0, pr), nnz, dm, dst),
    };
    let (mut cores, msgs) = messages(ctx, pr, sp, emit, nnz, dm);
    for (b, &n) in ops.iter().enumerate() {
        cores[ctx.map.block_core[dm.first_block + b]].synaptic_ops += n;
    }
    (cores, msgs)
}

/// The stored weights as i16 mantissas `w >> shift` with one shift per
/// projection, when every weight is such a mantissa times `2^shift` (the
/// quantised weights are `m << (6 + exp)` with 9-bit `m`): the accumulation
/// then reads half the bytes. `None` when some weight does not fit.
pub(super) fn narrow(w: impl Iterator<Item = i32> + Clone) -> Option<(Vec<i16>, u32)> {
    // Passes without an early exit, so that they vectorise: the lowest set
    // bit of the OR of the weights is the fewest trailing zeros of a
    // non-zero one, and an arithmetic shift keeps the order, so the
    // extremes tell whether every mantissa fits.
    let (or, lo, hi) = w.clone().fold((0i32, 0i32, 0i32), |(o, lo, hi), x| {
        (o | x, lo.min(x), hi.max(x))
    });
    let shift = if or == 0 { 0 } else { or.trailing_zeros() };
    let fits = |x: i32| i16::try_from(x >> shift).is_ok();
    (fits(lo) && fits(hi)).then(|| (w.map(|x| (x >> shift) as i16).collect(), shift))
}

/// A weight as read by the accumulation: its current is `row << shift`.
pub(super) trait Row: Copy + Send + Sync {
    fn current(self, shift: u32) -> i32;
}

impl Row for i32 {
    #[inline(always)]
    fn current(self, _shift: u32) -> i32 {
        self
    }
}

impl Row for i16 {
    #[inline(always)]
    fn current(self, shift: u32) -> i32 {
        (self as i32) << shift
    }
}

/// Adds the weight rows of one spiking site's channels to one target's currents.
pub(super) trait Adder: Sync {
    /// Lanes of the block tally that `add` keeps (`dot4::Tally`); 0 when it
    /// keeps none and the caller counts the synaptic ops channel by channel.
    fn tally_lanes(&self) -> usize;

    /// `acc += ` the rows of kernel offset `k` for the channels `chans` of
    /// the `t`-th spiking site, and their tally into `tally`.
    fn add(&self, acc: &mut [i32], tally: &mut [i32], k: usize, t: usize, chans: &[u32]);
}

/// Weight rows read one channel at a time (`[offset][c_in][c_out]`).
struct Rows<'a, W> {
    w: &'a [W],
    shift: u32,
    /// Weights per kernel offset.
    block: usize,
}

impl<'a, W> Rows<'a, W> {
    /// Projection `pr`'s stored weights `w`, whose currents are `w << shift`.
    fn of(w: &'a [W], shift: u32, pr: &Projection) -> Self {
        Rows {
            w,
            shift,
            block: pr.c_in * pr.c_out,
        }
    }
}

impl<W: Row> Adder for Rows<'_, W> {
    fn tally_lanes(&self) -> usize {
        0
    }

    #[inline(always)]
    fn add(&self, acc: &mut [i32], _tally: &mut [i32], k: usize, _t: usize, chans: &[u32]) {
        let wk = &self.w[k * self.block..(k + 1) * self.block];
        add_rows(acc, wk, self.shift, chans);
    }
}

/// Weight rows read four channels at a time (`dot4`).
struct QuadRows<'a> {
    q: &'a Quads,
    sites: &'a SiteQuads,
}

impl Adder for QuadRows<'_> {
    fn tally_lanes(&self) -> usize {
        self.q.lanes
    }

    #[inline(always)]
    fn add(&self, acc: &mut [i32], tally: &mut [i32], k: usize, t: usize, _chans: &[u32]) {
        // SAFETY: a `Form::Quads` exists only when `dot4::available()`.
        unsafe { super::dot4::add(acc, tally, self.q.offset(k), self.sites.of(t), self.q.shift) }
    }
}

/// Byte weight rows read one channel at a time into i16 lanes (`rows8`).
struct ByteRows<'a> {
    p: &'a Rows8,
}

impl Adder for ByteRows<'_> {
    fn tally_lanes(&self) -> usize {
        self.p.lanes
    }

    #[inline(always)]
    fn add(&self, acc: &mut [i32], tally: &mut [i32], k: usize, _t: usize, chans: &[u32]) {
        // SAFETY: a `Form::Rows8` exists only when `rows8::available()`, and
        // a spike list's channels ascend within a site (`SpikeList::on_threads`).
        unsafe { super::rows8::add(acc, tally, self.p.offset(k), chans, self.p.shift) }
    }
}

/// The accumulation of one part, compiled for the CPU's SIMD (`simd`).
struct Accumulate<'a, 'b, A> {
    pr: &'a Projection,
    sp: &'a SpikeList,
    w: &'a A,
    nnz: &'a [u32],
    dm: &'a PopMap,
    shared: &'a [State],
    part: Part<'b>,
}

impl<A: Adder> super::simd::Kernel for Accumulate<'_, '_, A> {
    type Output = Vec<u64>;

    #[inline(always)]
    fn run(self) -> Vec<u64> {
        accumulate_part(self)
    }
}

#[inline(always)]
fn accumulate_part<A: Adder>(x: Accumulate<'_, '_, A>) -> Vec<u64> {
    let (pr, sp, w, nnz, dm) = (x.pr, x.sp, x.w, x.nnz, x.dm);
    let part = x.part;
    let c = pr.c_out;
    let groups = dm.channel_groups;
    let (ny, nx) = (pr.dst_grid.y, pr.dst_grid.x);
    let [sz, sy, sx] = pr.kernel.size;
    let (gy, gx) = (pr.src_grid.y, pr.src_grid.x);
    let mut ops = vec![0u64; dm.blocks()];
    // The adder's own tally of each site block, when it keeps one.
    let lanes = w.tally_lanes();
    let mut tally = vec![0i32; dm.site_blocks * lanes];
    let (r0, r1) = (part.lo / nx, part.hi / nx);
    for (slo, shi) in src_site_ranges(pr, r0, r1) {
        let mut i = sp.sites.partition_point(|&s| (s as usize) < slo);
        while i < sp.sites.len() && (sp.sites[i] as usize) < shi {
            // The spiking sites of one presynaptic row: sp.sites[i..end].
            let src_row = sp.sites[i] as usize / gx;
            let mut end = i;
            while end < sp.sites.len()
                && (sp.sites[end] as usize) < shi
                && sp.sites[end] as usize / gx == src_row
            {
                end += 1;
            }
            let (iz, iy) = (src_row / gy, src_row % gy);
            for &kz in &pr.k_order[0] {
                let oz = pr.direct[0][iz * sz + kz as usize];
                if oz == u32::MAX {
                    continue;
                }
                for &ky in &pr.k_order[1] {
                    let oy = pr.direct[1][iy * sy + ky as usize];
                    if oy == u32::MAX {
                        continue;
                    }
                    let row = oz as usize * ny + oy as usize;
                    if row < r0 || row >= r1 {
                        continue;
                    }
                    for &kx in &pr.k_order[2] {
                        let k = pr.k_index(kz, ky, kx);
                        let nk = &nnz[k * pr.c_in * groups..(k + 1) * pr.c_in * groups];
                        for t in i..end {
                            // sites[i..end] lie in src_row: a subtraction, not a division.
                            let ix = sp.sites[t] as usize - src_row * gx;
                            let ox = pr.direct[2][ix * sx + kx as usize];
                            if ox == u32::MAX {
                                continue;
                            }
                            let o = row * nx + ox as usize;
                            let l = o - part.lo;
                            if !part.tracked[l] {
                                // Until now it followed the shared trajectories,
                                // whose u is zero. Its pending current is already
                                // zero; writing it makes the first touch of a
                                // fresh page a write (see `fixed_pop::written_zeros`).
                                part.tracked[l] = true;
                                part.x[l * c..(l + 1) * c].fill(0);
                                for (ch, s) in x.shared.iter().enumerate() {
                                    part.v[l * c + ch] = tag(s.v, false);
                                }
                            }
                            part.touched[l] = true;
                            let chans = &sp.chans[sp.ptr[t] as usize..sp.ptr[t + 1] as usize];
                            let b = o / dm.sites_per_block;
                            let tb = &mut tally[b * lanes..(b + 1) * lanes];
                            w.add(&mut part.x[l * c..(l + 1) * c], tb, k, t, chans);
                            if lanes > 0 {
                                continue;
                            }
                            let ob = &mut ops[b * groups..][..groups];
                            for &ci in chans {
                                let ci = ci as usize;
                                for (n, &k) in
                                    ob.iter_mut().zip(&nk[ci * groups..(ci + 1) * groups])
                                {
                                    *n += k as u64;
                                }
                            }
                        }
                    }
                }
            }
            i = end;
        }
    }
    if lanes > 0 {
        let gr = Groups {
            groups,
            size: dm.channels_per_block,
        };
        for (b, t) in tally.chunks_exact(lanes).enumerate() {
            // No spike reached the block (its ops stay 0).
            if t[0] == 0 {
                continue;
            }
            for (grp, n) in ops[b * groups..(b + 1) * groups].iter_mut().enumerate() {
                *n = Tally::ops(t, grp, gr, c);
            }
        }
    }
    ops
}

/// Adds the weight rows `chans` of the block `w` (`[c_in][c]`) to the `c`
/// currents `acc`, lane block by lane block so that a block's currents stay
/// in registers over all rows.
#[inline(always)]
fn add_rows<W: Row>(acc: &mut [i32], w: &[W], shift: u32, chans: &[u32]) {
    let c = acc.len();
    let mut lo = 0;
    while lo + 64 <= c {
        lanes::<64, W>(acc, w, shift, chans, lo);
        lo += 64;
    }
    while lo + 8 <= c {
        lanes::<8, W>(acc, w, shift, chans, lo);
        lo += 8;
    }
    while lo < c {
        lanes::<1, W>(acc, w, shift, chans, lo);
        lo += 1;
    }
}

#[inline(always)]
fn lanes<const B: usize, W: Row>(acc: &mut [i32], w: &[W], shift: u32, chans: &[u32], lo: usize) {
    let c = acc.len();
    let mut r = [0i32; B];
    r.copy_from_slice(&acc[lo..lo + B]);
    for &ci in chans {
        let at = ci as usize * c + lo;
        let row: &[W; B] = w[at..at + B].try_into().expect("B lanes");
        for l in 0..B {
            r[l] = r[l].wrapping_add(row[l].current(shift));
        }
    }
    acc[lo..lo + B].copy_from_slice(&r);
}

/// Adds every spike's weight rows to its targets' currents; returns the
/// synaptic ops per block of the destination.
fn accumulate<A: Adder>(
    ctx: &Ctx<'_>,
    pr: &Projection,
    sp: &SpikeList,
    w: &A,
    nnz: &[u32],
    dm: &PopMap,
    dst: &mut PopState,
) -> Vec<u64> {
    let bounds = aligned_bounds(pr.dst_grid.sites(), pr.dst_grid.x, parts_for(ctx.threads));
    let (shared, parts) = dst.parts(&bounds);
    let per_part = crate::par::map_parts(ctx.threads, parts, |part| {
        super::simd::dispatch(Accumulate {
            pr,
            sp,
            w,
            nnz,
            dm,
            shared,
            part,
        })
    });
    let mut ops = vec![0u64; dm.blocks()];
    for o in per_part {
        for (a, b) in ops.iter_mut().zip(o) {
            *a += b;
        }
    }
    ops
}

/// Per presynaptic x: the contiguous runs `[a, b]` of its x targets.
pub(super) fn x_runs(pr: &Projection) -> Vec<Vec<(usize, usize)>> {
    (0..pr.src_grid.x)
        .map(|x| {
            let mut xs: Vec<usize> = pr.fwd[2].of(x).iter().map(|&(o, _)| o as usize).collect();
            xs.sort_unstable();
            xs.dedup();
            let mut runs: Vec<(usize, usize)> = Vec::new();
            for o in xs {
                match runs.last_mut() {
                    Some(r) if r.1 + 1 == o => r.1 = o,
                    _ => runs.push((o, o)),
                }
            }
            runs
        })
        .collect()
}

/// The site blocks (of `spb` sites) that presynaptic site `s` of `pr`
/// reaches, ascending, into `out`; `runs` is `x_runs(pr)`.
pub(super) fn target_site_blocks(
    pr: &Projection,
    runs: &[Vec<(usize, usize)>],
    s: usize,
    spb: usize,
    out: &mut Vec<usize>,
) {
    out.clear();
    let [z, y, x] = pr.src_grid.coords(s);
    let (ny, nx) = (pr.dst_grid.y, pr.dst_grid.x);
    // The axis tables list targets ascending, and a row's runs ascend and
    // lie inside the row, so the sites' intervals come in ascending order:
    // their blocks are merged as they come, without a sort.
    // Block sizes are mostly powers of two: a shift, not a division.
    let pow2 = spb.is_power_of_two().then(|| spb.trailing_zeros());
    let block = |site: usize| pow2.map_or_else(|| site / spb, |sh| site >> sh);
    for &(oz, _) in pr.fwd[0].of(z) {
        for &(oy, _) in pr.fwd[1].of(y) {
            let row0 = (oz as usize * ny + oy as usize) * nx;
            for &(a, b) in &runs[x] {
                let (lo, hi) = (block(row0 + a), block(row0 + b));
                let from = match out.last() {
                    Some(&last) => lo.max(last + 1),
                    None => lo,
                };
                out.extend(from..=hi);
            }
        }
    }
    debug_assert!(out.windows(2).all(|w| w[0] < w[1]), "blocks ascend");
}

/// Counts the messages (and hops) of every spike; keeps them with their
/// synaptic ops when the detailed timing needs them.
fn messages(
    ctx: &Ctx<'_>,
    pr: &Projection,
    sp: &SpikeList,
    emit: &[u64],
    nnz: &[u32],
    dm: &PopMap,
) -> (Vec<Counts>, Vec<Message>) {
    let map = ctx.map;
    let ncores = map.cores.len();
    let runs = x_runs(pr);
    let (spb, groups) = (dm.sites_per_block, dm.channel_groups);
    let src = ctx.map.pops[pr.src.index()].as_ref().expect("mapped");
    // Detailed timing keeps each spike's messages: split by spikes; else by spiking sites.
    let n = if ctx.keep_messages {
        sp.packed.len()
    } else {
        sp.sites.len()
    };
    // One part a thread: each part counts into a table of every core.
    let bounds = aligned_bounds(n, 1, ctx.threads);
    let ranges: Vec<(usize, usize)> = bounds.windows(2).map(|b| (b[0], b[1])).collect();
    let work = |(lo, hi): (usize, usize)| -> (Vec<Counts>, Vec<Message>) {
        let mut cc = vec![Counts::default(); ncores];
        let mut msgs = Vec::new();
        if !ctx.keep_messages {
            // Every spike of a site reaches the same site blocks, and every
            // spike of one of its channel groups leaves from the same core:
            // per site, its destination cores (with their positions) once,
            // each receiving the site's spikes; per channel group, its
            // spikes times the destinations and their summed distances.
            // (`Ctx::count_messages` per pair, summed in another order.)
            // `dests` are always the cores of `prev_sbs` (none of none).
            let (mut sbs, mut prev_sbs): (Vec<usize>, Vec<usize>) = (Vec::new(), Vec::new());
            let mut dests: Vec<(usize, [i64; 4])> = Vec::new();
            for i in lo..hi {
                let site = sp.sites[i] as usize;
                target_site_blocks(pr, &runs, site, spb, &mut sbs);
                // Neighbouring sites mostly reach the same blocks.
                if sbs != prev_sbs {
                    dests.clear();
                    for &sb in &sbs {
                        for grp in 0..groups {
                            let core = map.block_core[dm.first_block + sb * groups + grp];
                            dests.push((core, ctx.core_xy[core]));
                        }
                    }
                    std::mem::swap(&mut sbs, &mut prev_sbs);
                }
                let (a0, a1) = (sp.ptr[i] as usize, sp.ptr[i + 1] as usize);
                for &(core, _) in &dests {
                    cc[core].messages_in += (a1 - a0) as u64;
                }
                let nd = dests.len() as u64;
                for run in sp.chans[a0..a1].chunk_by(|a, b| {
                    *a as usize / src.channels_per_block == *b as usize / src.channels_per_block
                }) {
                    let src_core = map.core_of(pr.src.index(), site, run[0] as usize);
                    let p = ctx.core_xy[src_core];
                    let (mut ew, mut ns, mut chip) = (0u64, 0u64, 0u64);
                    for (_, q) in &dests {
                        ew += p[0].abs_diff(q[0]);
                        ns += p[1].abs_diff(q[1]);
                        chip += p[2].abs_diff(q[2]) + p[3].abs_diff(q[3]);
                    }
                    let n = run.len() as u64;
                    let s = &mut cc[src_core];
                    s.messages_out += n * nd;
                    s.hops_ew += n * ew;
                    s.hops_ns += n * ns;
                    s.chip_hops += n * chip;
                }
            }
            return (cc, msgs);
        }
        let mut per_block: Vec<(usize, u32)> = Vec::new();
        for (n, &k) in sp.packed.iter().enumerate().take(hi).skip(lo) {
            let (site, ci) = unpack(k);
            let [z, y, x] = pr.src_grid.coords(site);
            let src_core = map.core_of(pr.src.index(), site, ci);
            // Target by target, with each core's synaptic ops.
            per_block.clear();
            for &(oz, kz) in pr.fwd[0].of(z) {
                for &(oy, ky) in pr.fwd[1].of(y) {
                    for &(ox, kx) in pr.fwd[2].of(x) {
                        let o = pr.dst_grid.site(oz as usize, oy as usize, ox as usize);
                        let r = pr.k_index(kz, ky, kx) * pr.c_in + ci;
                        for grp in 0..groups {
                            let b = (o / spb) * groups + grp;
                            let ops = nnz[r * groups + grp];
                            match per_block.iter_mut().find(|e| e.0 == b) {
                                Some(e) => e.1 += ops,
                                None => per_block.push((b, ops)),
                            }
                        }
                    }
                }
            }
            for &(b, ops) in &per_block {
                let core = map.block_core[dm.first_block + b];
                ctx.count_messages(&mut cc, src_core, core, 1);
                msgs.push(Message::new(src_core, core, ops, emit[n], n));
            }
        }
        (cc, msgs)
    };
    merge_cores(crate::par::map_parts(ctx.threads, ranges, work), ncores)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Weights that are mantissas times one power of two narrow to i16
    /// exactly; a weight that does not fit keeps the i32 path.
    #[test]
    fn narrow_weights_are_exact_or_refused() {
        let w = [-256 << 9, 0, 255 << 9, 3 << 10, -1 << 9];
        let (m, shift) = narrow(w.iter().copied()).expect("fits");
        assert_eq!(shift, 9);
        assert_eq!(m, vec![-256, 0, 255, 6, -1]);
        for (&x, &y) in w.iter().zip(&m) {
            assert_eq!(y.current(shift), x);
        }
        assert_eq!(narrow([0, 0].into_iter()), Some((vec![0, 0], 0)));
        assert_eq!(narrow([1 << 20, 1].into_iter()), None);
        assert_eq!(narrow([-(1 << 20), 1].into_iter()), None);
        assert_eq!(
            narrow([i16::MIN as i32 * 4, i16::MAX as i32 * 4].into_iter()),
            Some((vec![i16::MIN, i16::MAX], 2))
        );
        assert_eq!(narrow([i32::MIN].into_iter()), Some((vec![-1], 31)));
    }
}
