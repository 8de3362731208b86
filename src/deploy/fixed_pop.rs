//! The event-driven state of the on-chip populations and their update.
//!
//! Contract: a site is *tracked* from a step in which a spike reaches it
//! (through any synapse, zero weights included); only tracked sites hold
//! their neurons' current and voltage. Every untracked neuron of a channel
//! equals one shared bias-only trajectory per channel, updated once per
//! step, and has no pending input: either it has had no input since the run
//! began, or its site was *released*. A tracked site is released (untracked
//! from the next step on) when, after its update, every one of its neurons
//! has the u and v of its channel's shared trajectory; its input current is
//! then zero (the update consumed it), and any input delivered later tracks
//! it again. Per step:
//!
//! * a tracked neuron is updated alone, as `sim_reference` updates it; it
//!   counts as updated when v, u, its input current or its bias is non-zero,
//!   or when it had input that summed to zero (checked against the previous
//!   step's spikes only in that rare case);
//! * a tracked site is *quiet* when its last update left every u zero; in a
//!   step without bias (outside the layer's window) and without input, a
//!   quiet site's update is a decay of v alone (`Lanes::decay_only`, for a
//!   non-negative threshold): no lane can spike, wrap or saturate, so u and
//!   the input current are neither read nor written;
//! * a population's *quiet tail*: from the first step in which the driver
//!   knows that no input and no bias can reach it any more
//!   (`StepAt::tail`, layer by layer) and every tracked site is quiet,
//!   every remaining step is worked out at once (`Tail`), each tracked
//!   site's voltages decayed through all of them in a buffer; a site
//!   released on the way is counted by its own lanes, which stay equal to
//!   the shared trajectories, so the counts are the step-by-step ones;
//! * the untracked neurons of a core are counted by arithmetic: per site,
//!   the shared trajectory's outcome of each of the core's channels (updated
//!   or not, spike or not). When a shared trajectory fires, every untracked
//!   neuron of that channel emits a real spike; when none fires, a run of
//!   untracked sites adds its counts and soma time to its block at once.
//!
//! A tracked neuron's state is Lava's in the folded form of `lif_fixed`: its
//! pending current `x` (`decay(u)`, to which delivery adds the input) and
//! its tagged voltage (`2 v + [u != 0]`), 8 bytes a neuron. A shared
//! trajectory has no input, so its u stays zero, and an untracked site's
//! `x` is zero.
//!
//! A site that becomes tracked (for the first time or again) starts from the
//! shared state of each of its channels, and a released site's neurons are
//! exactly on the shared trajectory with no input, so neither tracking nor
//! release changes any neuron's trajectory: spikes, potentials and counts
//! equal the per-neuron reference exactly. Emission times (the soma's order:
//! site by site, channel by channel within a core) are integer picoseconds,
//! as in the reference; they are worked out only for the detailed timing,
//! whose messages are their one reader.

use super::fixed_delivery::{stored_per_group, Bytes, Form};
use super::lif_fixed::{tag, untag, Lanes, State, NONZERO, SATURATED, SPIKED, WRAPPED};
use super::mapping::{Mapping, PopMap};
use super::quant::{QuantProj, Quantized};
use super::sim::{
    aligned_bounds, parts_for, ChipState, Counts, Ctx, Delivered, Emitted, Prev, Role, Soma,
    SomaPs, StepAt, Update,
};
use crate::engine::pack;
use crate::graph::SynapticGraph;

/// The neurons of one on-chip population.
pub(super) struct PopState {
    pub c: usize,
    /// Per site: holds its own state (reached by a spike since it was last
    /// released, or since the run began).
    pub tracked: Vec<bool>,
    /// Per site: received a spike in the current step's delivery.
    pub touched: Vec<bool>,
    /// Per site: its last update left every current u zero (meaningful at
    /// tracked sites only). With no input and no bias its next step is a
    /// decay of v alone (`Lanes::decay_only`).
    pub quiet: Vec<bool>,
    /// Per neuron (site-major): the pending current (`decay(u)` plus the
    /// input delivered in this step; zero at untracked sites) and the
    /// tagged voltage (meaningful at tracked sites only). Allocated zeroed,
    /// and first written where a site gets tracked, so pages of sites that
    /// are never tracked are never touched.
    pub x: Vec<i32>,
    pub v: Vec<i32>,
    /// Per channel: the state of every untracked neuron.
    pub shared: Vec<State>,
}

/// One range `[lo, hi)` of a population's sites and their state.
pub(super) struct Part<'a> {
    pub lo: usize,
    pub hi: usize,
    pub tracked: &'a mut [bool],
    pub touched: &'a mut [bool],
    pub quiet: &'a mut [bool],
    pub x: &'a mut [i32],
    pub v: &'a mut [i32],
}

/// `n` zeros whose every page has been written once. A calloc'd page first
/// *read* maps the shared zero page, and the first write after it takes a
/// second, copy-on-write fault that also flushes the other CPUs' TLBs; the
/// accumulation reads `tracked` before writing it.
fn written_zeros<T: Copy + Default>(n: usize) -> Vec<T> {
    let mut v = vec![T::default(); n];
    populate(&mut v);
    let per_page = (4096 / std::mem::size_of::<T>().max(1)).max(1);
    for x in v.iter_mut().step_by(per_page) {
        // Opaque, so the store of an equal value is not dropped.
        *x = std::hint::black_box(T::default());
    }
    v
}

/// Asks Linux to fault in the whole pages of `v` writable in one call
/// (`MADV_POPULATE_WRITE`, Linux 5.14): the same pages as writing each, without
/// a trap per page. Where it fails, the caller's page-by-page writes do it.
#[cfg(target_os = "linux")]
fn populate<T>(v: &mut [T]) {
    const PAGE: usize = 4096;
    let (a, len) = (v.as_mut_ptr() as usize, std::mem::size_of_val(v));
    let (lo, hi) = (a.next_multiple_of(PAGE), (a + len) / PAGE * PAGE);
    if hi > lo {
        // SAFETY: `lo..hi` lies inside `v`'s allocation, which we own
        // mutably; populating private anonymous pages leaves their contents
        // (zeros here) unchanged.
        unsafe {
            libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_POPULATE_WRITE);
        }
    }
}

/// Elsewhere the caller's page-by-page writes fault the pages in.
#[cfg(not(target_os = "linux"))]
fn populate<T>(_: &mut [T]) {}

impl PopState {
    /// The state of `pop` before its first step: every site untracked,
    /// every current zero. `x` and `v` are written only where a site gets
    /// tracked (its first touch is that write), unless `write_all`.
    fn new(pop: &crate::graph::Population, write_all: bool) -> PopState {
        let (s, n) = (pop.grid.sites(), pop.neurons());
        let lazy = |n: usize| {
            if write_all {
                written_zeros(n)
            } else {
                vec![0; n]
            }
        };
        PopState {
            c: pop.channels,
            tracked: written_zeros(s),
            touched: written_zeros(s),
            quiet: written_zeros(s),
            x: lazy(n),
            v: lazy(n),
            shared: vec![State::default(); pop.channels],
        }
    }

    /// The state of `pop` before its first step in `self`'s memory, which
    /// `reset` left with every current zero: the vectors are cut or grown
    /// (with zeros) to `pop`'s sizes, so only growth allocates.
    fn reshape(mut self, pop: &crate::graph::Population) -> PopState {
        let (s, n) = (pop.grid.sites(), pop.neurons());
        self.c = pop.channels;
        for f in [&mut self.tracked, &mut self.touched, &mut self.quiet] {
            f.clear();
            f.resize(s, false);
        }
        // Zeros up to the old length (`reset`); `resize` cuts, or zeroes the growth.
        self.x.resize(n, 0);
        self.v.resize(n, 0);
        self.shared.clear();
        self.shared.resize(pop.channels, State::default());
        self
    }

    /// Back to the state of `new` after a run: only tracked sites can hold a
    /// current (delivery tracks every site it reaches, and a released site's
    /// current is zero); `v` of untracked sites is never read.
    fn reset(&mut self) {
        let c = self.c;
        for (l, t) in self.tracked.iter_mut().enumerate() {
            if std::mem::take(t) {
                self.x[l * c..(l + 1) * c].fill(0);
            }
        }
        self.touched.fill(false);
        self.quiet.fill(false);
        self.shared.fill(State::default());
    }

    /// The shared trajectories, and the state split at the site `bounds`.
    pub fn parts(&mut self, bounds: &[usize]) -> (&[State], Vec<Part<'_>>) {
        let c = self.c;
        let mut parts = Vec::with_capacity(bounds.len().saturating_sub(1));
        let (mut tr, mut to, mut qu) = (
            &mut self.tracked[..],
            &mut self.touched[..],
            &mut self.quiet[..],
        );
        let (mut x, mut v) = (&mut self.x[..], &mut self.v[..]);
        for w in bounds.windows(2) {
            let (ns, nn) = (w[1] - w[0], (w[1] - w[0]) * c);
            let (x0, r0) = std::mem::take(&mut tr).split_at_mut(ns);
            let (x1, r1) = std::mem::take(&mut to).split_at_mut(ns);
            let (xq, rq) = std::mem::take(&mut qu).split_at_mut(ns);
            let (x2, r2) = std::mem::take(&mut x).split_at_mut(nn);
            let (x3, r3) = std::mem::take(&mut v).split_at_mut(nn);
            (tr, to, qu, x, v) = (r0, r1, rq, r2, r3);
            parts.push(Part {
                lo: w[0],
                hi: w[1],
                tracked: x0,
                touched: x1,
                quiet: xq,
                x: x2,
                v: x3,
            });
        }
        (&self.shared, parts)
    }
}

/// Event-driven state of the on-chip populations: a population's state
/// exists from its first update or delivery to its release, and then
/// (reset) serves the next population that starts. So a run layer by
/// layer (`sim::Schedule::Layers`) holds one population's state at a time.
pub(super) struct EventState {
    pops: Vec<Option<PopState>>,
    /// Released states, reset; the spare states of an earlier run at first.
    pool: Vec<PopState>,
    /// Per population: the rest of its run, once worked out (`Tail`).
    tails: Vec<Option<Tail>>,
}

impl EventState {
    /// The state of population `p`, taken from the pool (the smallest
    /// that holds it, else the largest) or allocated at its first use.
    fn pop(&mut self, ctx: &Ctx<'_>, p: usize) -> &mut PopState {
        let pool = &mut self.pool;
        self.pops[p].get_or_insert_with(|| {
            let pop = &ctx.g.pops[p];
            let n = pop.neurons();
            let fits = (0..pool.len())
                .filter(|&i| pool[i].x.capacity() >= n)
                .min_by_key(|&i| pool[i].x.capacity());
            let best = fits.or_else(|| (0..pool.len()).max_by_key(|&i| pool[i].x.capacity()));
            match best {
                Some(i) => pool.swap_remove(i).reshape(pop),
                None => PopState::new(pop, false),
            }
        })
    }
}

/// What the event-driven run prepares once per network (quantisation and
/// mapping), independent of the frame: built by `Deployment::new` beside the
/// float run, and shared by every frame run with it.
pub struct Prepared {
    /// Per projection into a chip population: `stored_per_group` of its weights.
    nnz: Vec<Vec<u32>>,
    /// Per projection: its weights in a narrower form (`fixed_delivery::Form`), if they fit.
    forms: Vec<Option<Form>>,
    /// The states of finished runs (each run's, reset), kept for the next
    /// runs: their pages are then already mapped. Empty before `warm` or
    /// the first run; runs at once (frames on several workers) take one
    /// each, so there are never more than the most runs that were at once.
    spare: std::sync::Mutex<Vec<Vec<PopState>>>,
}

impl Prepared {
    /// The stored-synapse counts and weight forms of every projection into
    /// an on-chip population of `g`, quantised as `q` and mapped as `map`.
    pub fn new(g: &SynapticGraph, q: &Quantized, map: &Mapping, roles: &[Role]) -> Prepared {
        let into_chip = |j: usize| -> Option<(&QuantProj, &PopMap)> {
            let d = g.projs[j].dst.index();
            let w = q.projs[j].as_ref()?;
            let dm = map.pops[d].as_ref()?;
            (roles.get(d) == Some(&Role::Chip)).then_some((w, dm))
        };
        let nnz = (0..g.projs.len())
            .map(|j| match into_chip(j) {
                Some((w, dm)) => {
                    let pr = &g.projs[j];
                    stored_per_group(w, pr.kernel.volume() * pr.c_in, pr.c_out, dm)
                }
                None => Vec::new(),
            })
            .collect();
        let bytes = Bytes::available();
        let forms = (0..g.projs.len())
            .map(|j| {
                let (w, dm) = into_chip(j)?;
                Some(Form::of(w, &g.projs[j], dm, bytes))
            })
            .collect();
        Prepared {
            nnz,
            forms,
            spare: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// Allocates the state of a run of `g` with `opts` now, every page
    /// written, and adds it to the spare states, so that the next run
    /// neither allocates nor faults it in (a caller can do this beside other
    /// work). About 8 bytes per neuron of the largest on-chip population
    /// (layer by layer, `SimOptions::layer_by_layer`), or of every one
    /// (step by step), stay allocated while `self` lives.
    pub fn warm(&self, g: &SynapticGraph, roles: &[Role], opts: &super::sim::SimOptions) {
        let chip = (0..g.pops.len()).filter(|&p| roles[p] == Role::Chip);
        let states: Vec<PopState> = if opts.layer_by_layer(g, roles) {
            chip.max_by_key(|&p| g.pops[p].neurons())
                .map(|p| PopState::new(&g.pops[p], true))
                .into_iter()
                .collect()
        } else {
            chip.map(|p| PopState::new(&g.pops[p], true)).collect()
        };
        self.spare
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(states);
    }

    /// The states of a finished run, if there is one (reset).
    fn take_spare(&self) -> Vec<PopState> {
        let mut spare = self.spare.lock().unwrap_or_else(|e| e.into_inner());
        spare.pop().unwrap_or_default()
    }
}

impl std::fmt::Debug for Prepared {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let forms = self
            .forms
            .iter()
            .filter(|x| x.as_ref().is_some_and(|f| !matches!(f, Form::Wide(_))))
            .count();
        write!(
            f,
            "Prepared {{ projections: {}, narrow forms: {forms} }}",
            self.nnz.len()
        )
    }
}

/// The shared trajectories' outcome in one step, per channel group of a core.
struct SharedStep {
    /// Per channel: whether the trajectory fired.
    spiked: Vec<bool>,
    /// Per group: active, inactive, spiking channels, and soma ps of one site.
    group: Vec<(u64, u64, u64, u64)>,
    /// Per channel: soma ps from the group's first channel up to and including it.
    prefix_ps: Vec<u64>,
    wrapped: Vec<bool>,
    saturated: Vec<bool>,
}

/// Adds one quiet site's decay (`Lanes::decay_only`: `active[gi]` updated
/// lanes in channel group `gi` of `cpb` of the `c` channels, the rest
/// inactive, none spiking) to its site block's groups `blocks`.
#[inline(always)]
fn add_quiet(blocks: &mut [(Counts, u64)], active: &[u32], cpb: usize, c: usize, lat: SomaPs) {
    for (gi, ((cc, t), &act)) in blocks.iter_mut().zip(active).enumerate() {
        let (act, all) = (act as u64, (cpb.min(c - gi * cpb)) as u64);
        cc.neuron_updates_active += act;
        cc.neuron_updates_inactive += all - act;
        *t += act * lat.active + (all - act) * lat.inactive;
    }
}

/// Adds `n` untracked sites' shared outcome without spikes (`group`: per
/// channel group, its updated and not updated lanes, spikes and soma ps;
/// `SharedStep::group`) to their site block's groups `blocks`.
#[inline(always)]
fn add_untracked(blocks: &mut [(Counts, u64)], group: &[(u64, u64, u64, u64)], n: u64) {
    for ((cc, bt), &(act, inact, _, t)) in blocks.iter_mut().zip(group) {
        cc.neuron_updates_active += n * act;
        cc.neuron_updates_inactive += n * inact;
        *bt += n * t;
    }
}

/// The rest of a population's run, worked out at once in the first step
/// from which neither input nor bias can reach it (`StepAt::tail`) and in
/// which every tracked site is quiet: every remaining step of every
/// tracked site is then `Lanes::decay_only`, and the shared trajectories
/// only decay too (no neuron spikes, wraps or saturates). A tracked site's
/// voltages are read once and decayed through all the steps in a buffer,
/// instead of from memory once per step. A site released in step k (its
/// voltages equal the shared ones) is counted by its own lanes from then
/// on as well: they stay equal to the shared trajectories, whose counts an
/// untracked site adds, so every count, soma time and release equals the
/// step-by-step update's.
struct Tail {
    /// Index of the next step in `steps`.
    next: usize,
    /// The population's first block.
    first: usize,
    /// Per step: per block, its counts and the soma ps it adds to its
    /// core's; and the sites released.
    steps: Vec<(Vec<(Counts, u64)>, u64)>,
}

impl Tail {
    /// The update of the next step, the soma times on top of `base_ps`.
    fn next(&mut self, map: &Mapping, base_ps: &[u64]) -> Update {
        let (blocks, released) = std::mem::take(&mut self.steps[self.next]);
        self.next += 1;
        let blocks = blocks
            .into_iter()
            .enumerate()
            .map(|(b, (cc, t))| (cc, base_ps[map.block_core[self.first + b]] + t))
            .collect();
        let soma = Soma {
            released,
            ..Soma::default()
        };
        Update {
            from_tail: true,
            ..Update::from_blocks(blocks, self.first, map, soma)
        }
    }
}

/// `Tail` of `p` for its last `n` steps, if every tracked site is quiet
/// and untouched, the lanes are exact and a decay cannot cross the
/// threshold; else `None` (and nothing changed).
fn quiet_tail(ctx: &Ctx<'_>, p: usize, ps: &mut PopState, n: usize) -> Option<Tail> {
    let qp = ctx.q.pops[p].as_ref().expect("checked");
    let m = ctx.map.pops[p].as_ref().expect("checked");
    let lanes = qp.lif.lanes(0).filter(|k| k.decays_quietly())?;
    let busy = |((&t, &q), &to): ((&bool, &bool), &bool)| (t && !q) || to;
    if ps.tracked.iter().zip(&ps.quiet).zip(&ps.touched).any(busy) {
        return None;
    }
    // The shared trajectories through the steps, without bias; kept only
    // if none of them spikes, wraps or saturates (a quiet decay cannot).
    let shared0 = ps.shared.clone();
    let mut shs = Vec::with_capacity(n);
    let mut svs = Vec::with_capacity(n);
    for _ in 0..n {
        let sh = step_shared(ctx, p, ps, false);
        let calm = sh.group.iter().all(|g| g.2 == 0)
            && !sh.wrapped.iter().chain(&sh.saturated).any(|&x| x);
        if !calm {
            ps.shared = shared0;
            return None;
        }
        svs.push(
            ps.shared
                .iter()
                .map(|s| tag(s.v, false))
                .collect::<Vec<i32>>(),
        );
        shs.push(sh);
    }
    let (spb, c) = (m.sites_per_block, ps.c);
    let bounds = aligned_bounds(ps.tracked.len(), spb, parts_for(ctx.threads));
    let (_, parts) = ps.parts(&bounds);
    let (shs, svs) = (&shs[..], &svs[..]);
    let work = |part: Part<'_>| {
        super::simd::dispatch(TailPart {
            m,
            c,
            lat: ctx.soma_ps,
            lanes,
            shs,
            svs,
            part,
        })
    };
    let mut steps: Vec<(Vec<(Counts, u64)>, u64)> = vec![(Vec::new(), 0); n];
    for part in crate::par::map_parts(ctx.threads, parts, work) {
        for ((blocks, released), (b, r)) in steps.iter_mut().zip(part) {
            blocks.extend(b);
            *released += r;
        }
    }
    Some(Tail {
        next: 0,
        first: m.first_block,
        steps,
    })
}

/// The tail of one part (a range of whole site blocks), compiled for the
/// CPU's SIMD: per step, its blocks' counts and soma ps, and its released sites.
struct TailPart<'a, 'b> {
    m: &'a PopMap,
    c: usize,
    lat: SomaPs,
    lanes: Lanes,
    shs: &'a [SharedStep],
    svs: &'a [Vec<i32>],
    part: Part<'b>,
}

impl super::simd::Kernel for TailPart<'_, '_> {
    type Output = Vec<(Vec<(Counts, u64)>, u64)>;

    #[inline(always)]
    fn run(self) -> Self::Output {
        let TailPart {
            m,
            c,
            lat,
            lanes,
            shs,
            svs,
            part,
        } = self;
        let (spb, groups, cpb) = (m.sites_per_block, m.channel_groups, m.channels_per_block);
        let sites = part.tracked.len();
        let nb = sites.div_ceil(spb) * groups;
        let mut out = vec![(vec![(Counts::default(), 0u64); nb], 0u64); shs.len()];
        let mut untracked = vec![0u64; sites.div_ceil(spb)];
        let mut row = vec![0i32; c];
        let mut active = vec![0u32; groups];
        for l in 0..sites {
            let sb = l / spb;
            if !part.tracked[l] {
                untracked[sb] += 1;
                continue;
            }
            let v = &mut part.v[l * c..(l + 1) * c];
            row.copy_from_slice(v);
            let mut tracked = true;
            for ((blocks, released), sv) in out.iter_mut().zip(svs) {
                let same = lanes.decay_only(&mut row, sv, cpb, &mut active);
                add_quiet(
                    &mut blocks[sb * groups..(sb + 1) * groups],
                    &active,
                    cpb,
                    c,
                    lat,
                );
                if tracked && same {
                    // Released: untracked from the next step on, its
                    // voltages (those of this step) no longer read.
                    tracked = false;
                    *released += 1;
                    part.tracked[l] = false;
                    v.copy_from_slice(&row);
                }
            }
            if tracked {
                v.copy_from_slice(&row);
            }
        }
        for ((blocks, _), sh) in out.iter_mut().zip(shs) {
            for (sb, &k) in untracked.iter().enumerate().filter(|x| *x.1 > 0) {
                add_untracked(&mut blocks[sb * groups..(sb + 1) * groups], &sh.group, k);
            }
        }
        out
    }
}

impl ChipState for EventState {
    fn new(ctx: &Ctx<'_>) -> Self {
        EventState {
            pops: (0..ctx.g.pops.len()).map(|_| None).collect(),
            pool: ctx.prepared.take_spare(),
            tails: (0..ctx.g.pops.len()).map(|_| None).collect(),
        }
    }

    fn release(&mut self, ctx: &Ctx<'_>, p: usize) {
        self.tails[p] = None;
        if let Some(mut ps) = self.pops[p].take() {
            debug_assert_eq!(ctx.roles[p], Role::Chip);
            ps.reset();
            self.pool.push(ps);
        }
    }

    fn finish(mut self, ctx: &Ctx<'_>) {
        // Kept for the next run, reset.
        for p in 0..self.pops.len() {
            self.release(ctx, p);
        }
        ctx.prepared
            .spare
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .push(self.pool);
    }

    fn update(&mut self, ctx: &Ctx<'_>, p: usize, at: &StepAt<'_>) -> Update {
        if let Some(t) = self.tails[p].as_mut() {
            return t.next(ctx.map, at.base_ps);
        }
        let ps = self.pop(ctx, p);
        if let Some(mut t) = at.tail.and_then(|n| quiet_tail(ctx, p, ps, n)) {
            let up = t.next(ctx.map, at.base_ps);
            self.tails[p] = Some(t);
            return up;
        }
        update_pop(ctx, p, ps, at.window, at.base_ps, at.prev)
    }

    fn deliver(&mut self, ctx: &Ctx<'_>, j: usize, (sp, emit): &Emitted) -> Delivered {
        let d = ctx.g.projs[j].dst.index();
        let ps = self.pop(ctx, d);
        let prep = ctx.prepared;
        let form = prep.forms[j]
            .as_ref()
            .expect("a projection into the chip has a form");
        super::fixed_delivery::deliver(ctx, j, sp, emit, &prep.nnz[j], form, ps)
    }

    fn voltages(&self, ctx: &Ctx<'_>, p: usize) -> Vec<i32> {
        let ps = self.pops[p].as_ref().expect("chip state");
        let c = ps.c;
        (0..ctx.g.pops[p].neurons())
            .map(|i| {
                if ps.tracked[i / c] {
                    untag(ps.v[i])
                } else {
                    ps.shared[i % c].v
                }
            })
            .collect()
    }
}

/// Steps the shared trajectories of `p` once.
fn step_shared(ctx: &Ctx<'_>, p: usize, ps: &mut PopState, window: bool) -> SharedStep {
    let qp = ctx.q.pops[p].as_ref().expect("checked");
    let m = ctx.map.pops[p].as_ref().expect("checked");
    let lat = ctx.soma_ps;
    let c = ps.c;
    let mut out = SharedStep {
        spiked: vec![false; c],
        group: vec![(0, 0, 0, 0); m.channel_groups],
        prefix_ps: vec![0; c],
        wrapped: vec![false; c],
        saturated: vec![false; c],
    };
    for ch in 0..c {
        let bias = if window { qp.bias[ch] } else { 0 };
        let s = &mut ps.shared[ch];
        let grp = &mut out.group[ch / m.channels_per_block];
        if s.v != 0 || s.u != 0 || bias != 0 {
            let o = qp.lif.step(s, 0, bias);
            out.spiked[ch] = o.spiked;
            out.wrapped[ch] = o.wrapped;
            out.saturated[ch] = o.saturated;
            grp.0 += 1;
            grp.2 += o.spiked as u64;
            grp.3 += lat.active + if o.spiked { lat.spike } else { 0 };
        } else {
            grp.1 += 1;
            grp.3 += lat.inactive;
        }
        out.prefix_ps[ch] = grp.3;
    }
    out
}

/// Whether neuron (site `o`, channel `co`) of `p` received a spike through
/// a stored (non-zero) synapse in the previous step's delivery.
fn had_input(ctx: &Ctx<'_>, p: usize, o: usize, co: usize, prev: Prev<'_>) -> bool {
    let g = ctx.g;
    for &j in &g.pops[p].incoming {
        let pr = &g.projs[j];
        let (Some(sp), Some(qj)) = (prev.of(pr.src.index()), ctx.q.projs[j].as_ref()) else {
            continue;
        };
        let [z, y, x] = pr.dst_grid.coords(o);
        for &(iz, kz) in pr.inv[0].of(z) {
            for &(iy, ky) in pr.inv[1].of(y) {
                for &(ix, kx) in pr.inv[2].of(x) {
                    let s = pr.src_grid.site(iz as usize, iy as usize, ix as usize);
                    let k = pr.k_index(kz, ky, kx);
                    for &ci in sp.channels_of(s) {
                        if qj.weight((k * pr.c_in + ci as usize) * pr.c_out + co) != 0 {
                            return true;
                        }
                    }
                }
            }
        }
    }
    false
}

/// Updates on-chip population `p`: the shared trajectories once, then the
/// sites in raster order, in parallel over core-aligned site ranges.
fn update_pop(
    ctx: &Ctx<'_>,
    p: usize,
    ps: &mut PopState,
    window: bool,
    base_ps: &[u64],
    prev: Prev<'_>,
) -> Update {
    let qp = ctx.q.pops[p].as_ref().expect("checked");
    let m = ctx.map.pops[p].as_ref().expect("checked");
    let sh = step_shared(ctx, p, ps, window);
    let bounds = aligned_bounds(ps.tracked.len(), m.sites_per_block, parts_for(ctx.threads));
    let bias: Vec<i64> = qp
        .bias
        .iter()
        .map(|&b| if window { b } else { 0 })
        .collect();
    let max_bias = bias.iter().map(|b| b.unsigned_abs()).max().unwrap_or(0);
    let lanes = qp.lif.lanes(max_bias.min(i64::MAX as u64) as i64);
    // The i32 copy exists only when the lanes are exact (every bias below 2^29).
    let bias32: Vec<i32> = match lanes {
        Some(_) => bias.iter().map(|&b| b as i32).collect(),
        None => Vec::new(),
    };
    let c = ps.c;
    let (shared, parts) = ps.parts(&bounds);
    // The shared state after this step as a site's tagged voltages: its u
    // is zero (no input ever reaches it).
    debug_assert!(shared.iter().all(|s| s.u == 0));
    let sv: Vec<i32> = shared.iter().map(|s| tag(s.v, false)).collect();
    // Without bias in this step, a quiet site that received nothing only
    // decays its v (`Lanes::decay_only`); its pending current stays zero.
    let decay_only = lanes.filter(|k| k.decays_quietly() && bias.iter().all(|&b| b == 0));
    let (sh, bias, bias32, sv) = (&sh, &bias[..], &bias32[..], &sv[..]);
    let work = |part: Part<'_>| {
        super::simd::dispatch(UpdatePart {
            ctx,
            p,
            c,
            prev,
            base_ps,
            sh,
            sv,
            lanes,
            decay_only,
            bias,
            bias32,
            part,
        })
    };
    Update::merge(crate::par::map_parts(ctx.threads, parts, work))
}

/// The update of one part of a population (a range of its site blocks).
struct UpdatePart<'a, 'b> {
    ctx: &'a Ctx<'a>,
    p: usize,
    c: usize,
    prev: Prev<'a>,
    base_ps: &'a [u64],
    sh: &'a SharedStep,
    /// Per channel: the shared tagged voltage after this step.
    sv: &'a [i32],
    /// The i32 step, when exact; else the scalar step on every lane.
    lanes: Option<Lanes>,
    /// The i32 step, when quiet sites may only decay in this step.
    decay_only: Option<Lanes>,
    bias: &'a [i64],
    bias32: &'a [i32],
    part: Part<'b>,
}

impl super::simd::Kernel for UpdatePart<'_, '_> {
    type Output = Update;

    #[inline(always)]
    fn run(self) -> Update {
        update_part(self)
    }
}

#[inline(always)]
fn update_part(x: UpdatePart<'_, '_>) -> Update {
    let (ctx, p, c, sh) = (x.ctx, x.p, x.c, x.sh);
    let map = ctx.map;
    let qp = ctx.q.pops[p].as_ref().expect("checked");
    let m = map.pops[p].as_ref().expect("checked");
    let (spb, groups, cpb) = (m.sites_per_block, m.channel_groups, m.channels_per_block);
    let lat = ctx.soma_ps;
    let Part {
        lo: s0,
        tracked: tr,
        touched: to,
        quiet: qu,
        x: xs,
        v,
        ..
    } = x.part;
    let first = m.first_block + (s0 / spb) * groups;
    let mut blocks: Vec<(Counts, u64)> = (0..tr.len().div_ceil(spb) * groups)
        .map(|b| (Counts::default(), x.base_ps[map.block_core[first + b]]))
        .collect();
    let mut soma = Soma::default();
    let mut untracked = 0u64;
    let mut flags = vec![0u8; c];
    let mut active = vec![0u32; groups];
    // When no shared trajectory fires, an untracked site adds the same
    // counts and soma time to its block's groups and emits nothing: runs of
    // them are added at once (`pending`: first group's block index and
    // count), before the next tracked site of the block reads the block's
    // time for its emission times, and at the block's end.
    let shared_fires = sh.group.iter().any(|g| g.2 > 0);
    let add_pending = |blocks: &mut [(Counts, u64)], (bb, n): (usize, u64)| {
        add_untracked(&mut blocks[bb..bb + groups], &sh.group, n);
    };
    let mut pending = (0usize, 0u64);
    // Emission times only feed the detailed timing's messages.
    let timed = ctx.keep_messages;
    // `bb` is `(l / spb) * groups`, kept without a division per site.
    let (mut bb, mut block_end) = (0usize, spb);
    for l in 0..tr.len() {
        let site = s0 + l;
        if l == block_end {
            bb += groups;
            block_end += spb;
        }
        if !tr[l] {
            untracked += 1;
            if !shared_fires {
                if pending.0 != bb {
                    add_pending(&mut blocks, pending);
                    pending = (bb, 0);
                }
                pending.1 += 1;
                continue;
            }
            for (gi, &(act, inact, spk, t)) in sh.group.iter().enumerate() {
                let (cc, bt) = &mut blocks[bb + gi];
                cc.neuron_updates_active += act;
                cc.neuron_updates_inactive += inact;
                cc.spikes += spk;
                if spk > 0 {
                    for ch in gi * cpb..((gi + 1) * cpb).min(c) {
                        if sh.spiked[ch] {
                            soma.spikes.push(pack(site, ch));
                            if timed {
                                soma.emit.push(*bt + sh.prefix_ps[ch]);
                            }
                        }
                    }
                }
                *bt += t;
            }
            continue;
        }
        add_pending(&mut blocks, std::mem::take(&mut pending));
        let n = l * c..(l + 1) * c;
        let (xl, v) = (&mut xs[n.clone()], &mut v[n]);
        // A quiet site without input keeps its pending current (zero)
        // unread, and none of its lanes spikes, wraps or saturates: the
        // decay counts its updated lanes per group itself.
        if let Some(k) = x.decay_only.filter(|_| qu[l] && !to[l]) {
            if k.decay_only(v, x.sv, cpb, &mut active) {
                tr[l] = false;
                soma.released += 1;
            }
            add_quiet(&mut blocks[bb..bb + groups], &active, cpb, c, lat);
            continue;
        }
        match x.lanes {
            Some(k) => qu[l] = !k.step(xl, v, x.bias32, &mut flags),
            None => {
                qp.lif.step_folded(xl, v, x.bias, &mut flags);
                qu[l] = false;
            }
        }
        // Back on the shared trajectory (every u zero, so the pending
        // current is zero too, and input delivered after this update
        // re-tracks the site from the shared state): untracked from the
        // next step on, counted by arithmetic.
        if v[..] == x.sv[..] {
            tr[l] = false;
            soma.released += 1;
        }
        // A zero current with a zero state may still come from inputs that cancel.
        // (Rare: most touched sites have every lane counted already, which
        // one vectorised AND over the flags tells.)
        if std::mem::take(&mut to[l]) && flags.iter().fold(NONZERO, |a, &f| a & f) == 0 {
            for (ch, f) in flags.iter_mut().enumerate() {
                if *f & NONZERO == 0 && had_input(ctx, p, site, ch, x.prev) {
                    *f |= NONZERO;
                }
            }
        }
        for gi in 0..groups {
            let c0 = gi * cpb;
            let fl = &flags[c0..(c0 + cpb).min(c)];
            let (act, spk) = count_flags(fl, &mut soma);
            let (cc, t) = &mut blocks[bb + gi];
            cc.neuron_updates_active += act;
            cc.neuron_updates_inactive += fl.len() as u64 - act;
            cc.spikes += spk;
            if spk == 0 {
                *t += act * lat.active + (fl.len() as u64 - act) * lat.inactive;
                continue;
            }
            // Per 64 lanes: masks of the active and spiking lanes (a loop
            // that vectorises), then one push per spike. With the detailed
            // timing each spike also gets its emission time, the soma's
            // order within the group: the group's time so far plus the
            // costs of the lanes up to and including it, from prefix counts
            // of the masks (work per spike, not per lane).
            for (w, fw) in fl.chunks(64).enumerate() {
                let (mut am, mut sm) = (0u64, 0u64);
                for (k, &f) in fw.iter().enumerate() {
                    let a = (f & NONZERO != 0) as u64;
                    am |= a << k;
                    sm |= (a & (f & SPIKED != 0) as u64) << k;
                }
                let mut m = sm;
                while m != 0 {
                    let k = m.trailing_zeros() as u64;
                    soma.spikes.push(pack(site, c0 + w * 64 + k as usize));
                    if timed {
                        let upto = u64::MAX >> (63 - k);
                        let (na, ns) = (
                            (am & upto).count_ones() as u64,
                            (sm & upto).count_ones() as u64,
                        );
                        soma.emit.push(
                            *t + na * lat.active + (k + 1 - na) * lat.inactive + ns * lat.spike,
                        );
                    }
                    m &= m - 1;
                }
                let (n, na, ns) = (
                    fw.len() as u64,
                    am.count_ones() as u64,
                    sm.count_ones() as u64,
                );
                *t += na * lat.active + (n - na) * lat.inactive + ns * lat.spike;
            }
        }
    }
    add_pending(&mut blocks, pending);
    // Every untracked neuron of a channel had the shared outcome.
    for ch in 0..c {
        soma.wraps += untracked * sh.wrapped[ch] as u64;
        soma.sats += untracked * sh.saturated[ch] as u64;
    }
    Update::from_blocks(blocks, first, map, soma)
}

/// Updated and spiking (updated and above threshold) lanes of `fl`; adds
/// the wrapped and saturated ones to `soma`. (Four plain counters: this
/// form vectorises, one packed sum does not.)
#[inline(always)]
fn count_flags(fl: &[u8], soma: &mut Soma) -> (u64, u64) {
    let (mut act, mut spk, mut wr, mut sat) = (0u32, 0u32, 0u32, 0u32);
    for &f in fl {
        let f = f as u32;
        let a = (f / NONZERO as u32) & 1;
        act += a;
        spk += f & SPIKED as u32 & a;
        wr += (f / WRAPPED as u32) & 1;
        sat += (f / SATURATED as u32) & 1;
    }
    soma.wraps += wr as u64;
    soma.sats += sat as u64;
    (act as u64, spk as u64)
}
