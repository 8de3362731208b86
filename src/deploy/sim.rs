//! The fixed-point, event-driven run of the deployed network, with per-core
//! counters: the step driver, its types, and the host readouts.
//!
//! Contract (the ordering of a chip step `tau`):
//!
//! 1. every on-chip neuron is updated with the current `a_in` its synapses
//!    received during step `tau - 1` (`lif_fixed`); it counts as *updated*
//!    when its v or u was non-zero before the step, input arrived, or its
//!    bias is non-zero (SANA-FE's rule), as *inactive* otherwise;
//! 2. the spikes of step `tau` (host-driven source populations emit their
//!    given spikes at `tau = t`; on-chip neurons the spikes of step 1) are
//!    delivered: one message per (spiking neuron, projection, destination
//!    core), routed X then Y (`noc`), and one synaptic op per stored
//!    (non-zero) synapse it reaches. Their current is used at `tau + 1`.
//!
//! So every projection has a delay of one step, as Lava's Dense: a
//! population at depth `d` (sources have depth 0) sees float step `t` at
//! chip step `t + d`, and the scheduler carries the spikes of different float
//! steps in one chip step. A population's bias is applied only in its window
//! of chip steps `d .. d + T` (the host switches it on when the layer's first
//! input arrives), so each layer starts from rest at its first float step, as
//! in the float model; every mapped neuron still pays its access every step.
//! Counts of step `tau` are what happens in step `tau`: messages, hops and
//! synaptic ops belong to the step that sends them.
//!
//! Schedule: the driver executes updates `(population, step)` and
//! deliveries `(projection, step)` in one of two orders (`Schedule`), with
//! the same results: step by step (every update of a step in population
//! order, then every delivery of its spikes), or layer by layer (each
//! population through every step, its update and then the deliveries of
//! its sources' spikes of that step into it). A population's state sees
//! the same sequence either way, since only its own updates and the
//! deliveries into it touch it, and its sources are done before it starts.
//! Layer by layer holds one population's state at a time, but every
//! population's spike lists until its last destination is done; step by
//! step holds every state and two steps' lists. Messages are kept (for the
//! detailed timing) only step by step, so that one step's are held. A spike
//! list leaves the run's working set after its last reader, a state after
//! its last update or delivery.
//!
//! Two implementations of the chip's state follow this contract: `fixed_pop`
//! and `fixed_delivery` (the run, event-driven: only sites that received
//! input and have not yet returned to the shared state hold state, the
//! others share one trajectory per channel, and the counts of the shared
//! neurons are added per core by arithmetic), and
//! `sim_reference` (every neuron updated one by one, every synapse visited
//! per spike; the tests' reference). Both count every mapped neuron's update
//! each step and give identical spikes, potentials and counts.
//!
//! Readout (non-spiking) populations run on the host: each float step `t`
//! gathers its sources' spikes of chip step `t + depth(source)` in f32 with
//! the float weights, in the canonical order, and averages over T steps.
//!
//! Determinism: threads own disjoint ranges of postsynaptic sites or of
//! spikes; integer sums do not depend on order; per-thread counters are added
//! in thread order. Results are identical for every thread count.

use serde::Serialize;

pub use super::fixed_pop::Prepared;
use super::hw::{EventCosts, Hardware};
use super::lif_fixed::{FixedLif, State};
use super::mapping::Mapping;
use super::quant::Quantized;
use crate::engine::{pack, unpack, SpikeSet};
use crate::error::{Error, Result};
use crate::graph::{PopKind, Projection, SynapticGraph};
use crate::output::{HeadOutput, ReadoutMap};

/// What a population is in a deployment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Not part of the deployment (the voxel input, host layers that feed no core).
    Off,
    /// Computed elsewhere (host); its given spikes enter the chip from cores it is mapped to.
    Source,
    /// LIF neurons on cores.
    Chip,
    /// Non-spiking readout on the host.
    HostReadout,
}

/// Given spikes of a source population: per float step, packed and sorted.
#[derive(Debug, Clone)]
pub struct Source {
    pub pop: usize,
    pub spikes: Vec<Vec<u64>>,
}

/// Options of one run.
#[derive(Debug, Clone, Copy)]
pub struct SimOptions {
    pub threads: usize,
    /// Chip steps to run; default: float steps + the deepest population's depth.
    pub chip_steps: Option<usize>,
    pub record_spikes: bool,
    /// Keep every source and chip population's spikes of each chip step as
    /// a `SpikeSet` (a deployment's fidelity).
    pub record_spike_sets: bool,
    pub record_potentials: bool,
    /// Keep every message in `StepCounts::messages`.
    pub record_messages: bool,
    /// Work out each step's detailed latency (`timing::detailed`) as the
    /// step ends, into `StepCounts::detailed`. Its messages are then
    /// dropped unless `record_messages`, so that only one step's are held.
    pub detailed_latency: bool,
    /// Run the per-neuron reference (`sim_reference`) instead of the
    /// event-driven state (the same results, far slower; for tests).
    pub per_neuron: bool,
    /// The order in which the run goes through populations and steps.
    pub schedule: Schedule,
}

/// The order of a run's work; the results do not depend on it.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Schedule {
    /// Layer by layer unless messages are kept (`record_messages`,
    /// `detailed_latency`): those are worked out step by step, so that
    /// only one step's messages are held.
    #[default]
    Auto,
    /// Step by step: every population's update in a step, then every
    /// delivery of that step's spikes. All on-chip state is held at once.
    Steps,
    /// Layer by layer: each population through every step (its update,
    /// then the deliveries of its sources' spikes of that step into it),
    /// so that one population's state is held at a time and its memory
    /// serves the next. Every population's spikes are held until its last
    /// destination is done, and kept messages until the run ends. Step by
    /// step where an on-chip population comes before one of its sources.
    Layers,
}

impl SimOptions {
    /// Whether the run keeps every message (for the detailed timing or
    /// for the caller).
    pub fn keeps_messages(&self) -> bool {
        self.record_messages || self.detailed_latency
    }

    /// Whether a run of `g` with these options goes layer by layer.
    pub fn layer_by_layer(&self, g: &SynapticGraph, roles: &[Role]) -> bool {
        layer_by_layer(g, roles, self.schedule, self.keeps_messages())
    }
}

impl Default for SimOptions {
    fn default() -> Self {
        SimOptions {
            threads: 1,
            chip_steps: None,
            record_spikes: false,
            record_spike_sets: false,
            record_potentials: false,
            record_messages: false,
            detailed_latency: false,
            per_neuron: false,
            schedule: Schedule::Auto,
        }
    }
}

/// Event counts (one core or a whole step).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// On-chip (non-source) neurons mapped: each pays one access per step.
    pub neurons_mapped: u64,
    pub neuron_updates_active: u64,
    pub neuron_updates_inactive: u64,
    /// Spikes of on-chip neurons.
    pub spikes: u64,
    /// Spikes of source populations.
    pub source_spikes: u64,
    pub synaptic_ops: u64,
    pub messages_out: u64,
    pub messages_in: u64,
    pub hops_ew: u64,
    pub hops_ns: u64,
    pub chip_hops: u64,
}

impl Counts {
    pub(super) fn add(&mut self, o: &Counts) {
        self.neurons_mapped += o.neurons_mapped;
        self.neuron_updates_active += o.neuron_updates_active;
        self.neuron_updates_inactive += o.neuron_updates_inactive;
        self.spikes += o.spikes;
        self.source_spikes += o.source_spikes;
        self.synaptic_ops += o.synaptic_ops;
        self.messages_out += o.messages_out;
        self.messages_in += o.messages_in;
        self.hops_ew += o.hops_ew;
        self.hops_ns += o.hops_ns;
        self.chip_hops += o.chip_hops;
    }

    /// Picojoules or nanoseconds of these counts by kind, `EventCosts::named` order.
    pub fn priced(&self, c: &EventCosts) -> [f64; 10] {
        [
            c.neuron_access * self.neurons_mapped as f64,
            c.neuron_update_active * self.neuron_updates_active as f64,
            c.neuron_update_inactive * self.neuron_updates_inactive as f64,
            c.spike * self.spikes as f64,
            c.synaptic_op * self.synaptic_ops as f64,
            c.message_out * self.messages_out as f64,
            c.message_in * self.messages_in as f64,
            c.hop_ew * self.hops_ew as f64,
            c.hop_ns * self.hops_ns as f64,
            c.chip_hop * self.chip_hops as f64,
        ]
    }
}

/// One message, kept for the detailed timing model.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub struct Message {
    pub src_core: u32,
    pub dst_core: u32,
    pub synaptic_ops: u32,
    /// When its neuron finished its soma update on the source core (ps into the step).
    pub emit_ps: u64,
    /// Position of its spike in the source core's emission order, then of the destination.
    pub order: u64,
}

impl Message {
    /// The message of spike `n` (in its population's step order) from core
    /// `src` to core `dst`, reaching `synaptic_ops` stored synapses there.
    pub fn new(src: usize, dst: usize, synaptic_ops: u32, emit_ps: u64, n: usize) -> Message {
        Message {
            src_core: src as u32,
            dst_core: dst as u32,
            synaptic_ops,
            emit_ps,
            order: ((n as u64) << 20) | (dst as u64 & 0xf_ffff),
        }
    }
}

/// One chip step.
#[derive(Debug, Clone)]
pub struct StepCounts {
    pub total: Counts,
    pub per_core: Vec<Counts>,
    /// With `SimOptions::record_messages`.
    pub messages: Vec<Message>,
    /// With `SimOptions::detailed_latency`: `timing::detailed` of the step
    /// (seconds, the core that finished last).
    pub detailed: Option<(f64, usize)>,
}

/// What a deployment run produces.
#[derive(Debug, Clone)]
pub struct SimResult {
    pub steps: Vec<StepCounts>,
    /// Depth of each population (0 for sources and populations off chip).
    pub depth: Vec<usize>,
    /// `[pop][chip step]` packed spikes (sources and chip populations).
    pub spikes: Option<Vec<Vec<Vec<u64>>>>,
    /// The same as `SpikeSet`s, with `SimOptions::record_spike_sets` (empty
    /// for populations off chip).
    pub spike_sets: Option<Vec<Vec<SpikeSet>>>,
    /// `[pop][chip step]` membrane voltage v of every neuron after the step.
    pub potentials: Option<Vec<Vec<Vec<i32>>>>,
    pub head: HeadOutput,
    /// Host synaptic accumulations of the readouts.
    pub host_acs: u64,
    /// Neuron updates whose current wrapped / whose voltage saturated.
    pub current_wraps: u64,
    pub voltage_saturations: u64,
    /// Times a tracked site went back to its channels' shared trajectories
    /// (`fixed_pop`; always 0 in the per-neuron reference). Changes no count.
    pub released_sites: u64,
    /// Population steps worked out at once in a quiet tail (`fixed_pop`'s
    /// `Tail`; 0 in the reference and step by step). Changes no count.
    pub quiet_tail_steps: u64,
    pub float_steps: usize,
}

/// The spikes of one population in one step: packed `(site, channel)` in
/// ascending order, and the same as CSR over the spiking sites.
#[derive(Debug, Clone, Default)]
pub struct SpikeList {
    pub packed: Vec<u64>,
    /// Spiking sites, ascending.
    pub sites: Vec<u32>,
    /// `chans[ptr[i]..ptr[i + 1]]` are the spiking channels of `sites[i]`.
    pub ptr: Vec<u32>,
    pub chans: Vec<u32>,
    /// The same spikes as channel quads (`dot4`), built at the first
    /// delivery that asks and shared by the population's other projections.
    quads: std::sync::OnceLock<super::dot4::SiteQuads>,
}

/// Below this many spikes a list and its quads are built on one
/// thread: a thread costs more than the work.
const PAR_SPIKES: usize = 1 << 15;

/// Threads that build a list of `spikes` spikes, or its quads.
pub(super) fn list_threads(spikes: usize, threads: usize) -> usize {
    if spikes < PAR_SPIKES {
        1
    } else {
        threads.max(1)
    }
}

/// Concatenates CSR parts in order: each part's offsets (one per row, the
/// first 0) move by the items before it, and the end offset follows.
pub(super) fn concat_csr<T>(parts: Vec<(Vec<u32>, Vec<T>)>) -> (Vec<u32>, Vec<T>) {
    let rows: usize = parts.iter().map(|(p, _)| p.len()).sum();
    let mut ptr = Vec::with_capacity(rows + 1);
    let mut items = Vec::with_capacity(parts.iter().map(|(_, x)| x.len()).sum());
    for (p, part) in parts {
        let base = items.len() as u32;
        ptr.extend(p.into_iter().map(|x| x + base));
        items.extend(part);
    }
    ptr.push(items.len() as u32);
    (ptr, items)
}

impl SpikeList {
    pub fn new(packed: Vec<u64>) -> Self {
        SpikeList::on_threads(packed, 1)
    }

    /// The list of `packed`, its CSR built on up to `threads` threads, each
    /// over a range of whole sites (its channels written in place, its sites
    /// and offsets concatenated in order). Panics unless
    /// `packed` strictly ascends: the accumulation reads a site's channels
    /// with one bounds check, on the last (largest) one (`rows8::add`).
    pub fn on_threads(packed: Vec<u64>, threads: usize) -> Self {
        let threads = list_threads(packed.len(), threads);
        // Range bounds moved forward to the next site boundary (and never
        // behind the previous bound).
        let site = |k: u64| unpack(k).0;
        let mut bounds: Vec<usize> = (0..=threads).map(|i| packed.len() * i / threads).collect();
        for i in 1..threads {
            let mut b = bounds[i].max(bounds[i - 1]);
            while b < packed.len() && b > 0 && site(packed[b]) == site(packed[b - 1]) {
                b += 1;
            }
            bounds[i] = b;
        }
        let ranges: Vec<&[u64]> = bounds.windows(2).map(|w| &packed[w[0]..w[1]]).collect();
        // Each range checks its own order; these are the seams between them.
        for &b in &bounds[1..threads] {
            assert!(
                b == 0 || b == packed.len() || packed[b - 1] < packed[b],
                "spikes not strictly ascending"
            );
        }
        // One channel per spike, so each range writes its own slice of the
        // final `chans` in place (no per-range lists to concatenate: on the
        // wide frame that copy wrote 150 MB a second time).
        let mut chans = vec![0u32; packed.len()];
        let mut slices = Vec::with_capacity(threads);
        let mut rest = &mut chans[..];
        for w in bounds.windows(2) {
            let (head, tail) = rest.split_at_mut(w[1] - w[0]);
            slices.push((w[0], ranges[slices.len()], head));
            rest = tail;
        }
        let parts = crate::par::map_parts(threads, slices, |(base, r, out)| {
            let mut sites = Vec::new();
            let mut ptr = Vec::new();
            let mut prev = None;
            for (i, (&k, c)) in r.iter().zip(out.iter_mut()).enumerate() {
                assert!(prev < Some(k), "spikes not strictly ascending");
                prev = Some(k);
                let (s, ch) = unpack(k);
                if sites.last() != Some(&(s as u32)) {
                    sites.push(s as u32);
                    ptr.push((base + i) as u32);
                }
                *c = ch as u32;
            }
            (sites, ptr)
        });
        let (sites, ptr): (Vec<Vec<u32>>, Vec<Vec<u32>>) = parts.into_iter().unzip();
        let sites = sites.concat();
        let mut ptr = ptr.concat();
        ptr.push(chans.len() as u32);
        SpikeList {
            packed,
            sites,
            ptr,
            chans,
            quads: std::sync::OnceLock::new(),
        }
    }

    /// The spiking channels of every spiking site as quads (`dot4`),
    /// built on up to `threads` threads.
    pub(super) fn quads(&self, threads: usize) -> &super::dot4::SiteQuads {
        self.quads
            .get_or_init(|| super::dot4::SiteQuads::new(self, threads))
    }

    /// The spiking channels of site `s` (empty if it did not spike).
    pub fn channels_of(&self, s: usize) -> &[u32] {
        match self.sites.binary_search(&(s as u32)) {
            Ok(i) => &self.chans[self.ptr[i] as usize..self.ptr[i + 1] as usize],
            Err(_) => &[],
        }
    }
}

/// Per-neuron soma latencies in integer picoseconds.
#[derive(Debug, Clone, Copy)]
pub(super) struct SomaPs {
    pub active: u64,
    pub inactive: u64,
    pub spike: u64,
}

/// What one run shares with the state implementations.
pub(super) struct Ctx<'a> {
    pub g: &'a SynapticGraph,
    pub q: &'a Quantized,
    pub map: &'a Mapping,
    pub roles: &'a [Role],
    pub threads: usize,
    /// Keep every message with its emission time (the detailed timing).
    pub keep_messages: bool,
    pub soma_ps: SomaPs,
    /// Per physical core: global tile x, y and chip x, y (`noc::tile_xy`).
    pub core_xy: Vec<[i64; 4]>,
    /// The event-driven state's per-network preparation.
    pub prepared: &'a Prepared,
}

impl Ctx<'_> {
    /// Counts `n` messages from core `a` to core `b` (hops by X-then-Y
    /// routing, as `noc::route`).
    #[inline(always)]
    pub fn count_messages(&self, cc: &mut [Counts], a: usize, b: usize, n: u64) {
        let (p, q) = (self.core_xy[a], self.core_xy[b]);
        let s = &mut cc[a];
        s.messages_out += n;
        s.hops_ew += n * p[0].abs_diff(q[0]);
        s.hops_ns += n * p[1].abs_diff(q[1]);
        s.chip_hops += n * (p[2].abs_diff(q[2]) + p[3].abs_diff(q[3]));
        cc[b].messages_in += n;
    }
}

/// What one part's soma did: its spikes with their emission times, and its
/// overflows.
#[derive(Default)]
pub(super) struct Soma {
    pub spikes: Vec<u64>,
    pub emit: Vec<u64>,
    pub wraps: u64,
    pub sats: u64,
    /// Tracked sites that went back to the shared trajectories.
    pub released: u64,
}

impl Soma {
    /// An updated neuron at `(site, channel)`: one LIF step, counted on its
    /// block (counts, soma ps so far).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    pub fn update(
        &mut self,
        lif: &FixedLif,
        s: &mut State,
        a_in: i64,
        bias: i64,
        block: &mut (Counts, u64),
        lat: SomaPs,
        (site, ch): (usize, usize),
    ) {
        let (cc, t) = block;
        cc.neuron_updates_active += 1;
        let o = lif.step(s, a_in, bias);
        self.wraps += o.wrapped as u64;
        self.sats += o.saturated as u64;
        *t += lat.active;
        if o.spiked {
            cc.spikes += 1;
            *t += lat.spike;
            self.spikes.push(pack(site, ch));
            self.emit.push(*t);
        }
    }

    /// A neuron that is not updated (it pays access and the inactive cost).
    #[inline(always)]
    pub fn idle(block: &mut (Counts, u64), lat: SomaPs) {
        block.0.neuron_updates_inactive += 1;
        block.1 += lat.inactive;
    }
}

/// What the update of one population produced.
#[derive(Default)]
pub(super) struct Update {
    pub spikes: Vec<u64>,
    /// Emission time (ps into the step) of each spike, with `keep_messages`.
    pub emit: Vec<u64>,
    /// (core, counts, soma ps) per block, in block order.
    pub cores: Vec<(usize, Counts, u64)>,
    pub wraps: u64,
    pub sats: u64,
    pub released: u64,
    /// Worked out ahead, in a population's quiet tail.
    pub from_tail: bool,
}

impl Update {
    /// The update of one part: its blocks' counts and soma times (blocks
    /// `first..` of the mapping, in order), spikes and overflow counts.
    pub fn from_blocks(
        blocks: Vec<(Counts, u64)>,
        first: usize,
        map: &Mapping,
        soma: Soma,
    ) -> Update {
        let cores = blocks
            .into_iter()
            .enumerate()
            .map(|(b, (cc, t))| (map.block_core[first + b], cc, t))
            .collect();
        Update {
            spikes: soma.spikes,
            emit: soma.emit,
            cores,
            wraps: soma.wraps,
            sats: soma.sats,
            released: soma.released,
            from_tail: false,
        }
    }

    pub fn merge(parts: Vec<Update>) -> Update {
        let more: usize = parts.iter().skip(1).map(|r| r.spikes.len()).sum();
        let mut parts = parts.into_iter();
        let mut out = parts.next().unwrap_or_default();
        // The first part's lists are extended in place: a fresh list would
        // copy its spikes once more, into freshly faulted pages.
        out.spikes.reserve_exact(more);
        out.emit.reserve_exact(more);
        for r in parts {
            out.spikes.extend(r.spikes);
            out.emit.extend(r.emit);
            out.cores.extend(r.cores);
            out.wraps += r.wraps;
            out.sats += r.sats;
            out.released += r.released;
            out.from_tail |= r.from_tail;
        }
        out
    }
}

/// One population's spikes of a step with their emission times (ps; empty
/// unless `Ctx::keep_messages`, the only reader).
pub(super) type Emitted = (SpikeList, Vec<u64>);

/// What a delivery counted per core, and its messages.
pub(super) type Delivered = (Vec<Counts>, Vec<Message>);

/// Where the step is when a population is updated.
pub(super) struct StepAt<'a> {
    /// The population's bias is on (its window of chip steps).
    pub window: bool,
    /// Each core's soma time so far in the step (ps).
    pub base_ps: &'a [u64],
    /// The spikes of the previous step (delivered into this step's input).
    pub prev: Prev<'a>,
    /// `Some(n)` when neither input nor bias can reach the population in
    /// any of the run's last `n` steps, this one included (known layer by
    /// layer, where every source has run through every step first), and
    /// no step's potentials are recorded: a state may then work those
    /// steps out at once (`fixed_pop`'s quiet tail).
    pub tail: Option<usize>,
}

/// Every population's spikes of the step before the one being updated.
#[derive(Clone, Copy)]
pub(super) struct Prev<'a> {
    lists: &'a [Vec<Option<Emitted>>],
    tau: Option<usize>,
}

impl<'a> Prev<'a> {
    /// The spikes of `pop` in the previous step (`None` in the first step,
    /// or for a population without spikes there).
    pub fn of(&self, pop: usize) -> Option<&'a SpikeList> {
        self.lists[pop].get(self.tau?)?.as_ref().map(|e| &e.0)
    }
}

/// The state of the on-chip populations in one implementation.
pub(super) trait ChipState: Sized {
    fn new(ctx: &Ctx<'_>) -> Self;
    /// Updates on-chip population `p` in the step `at`.
    fn update(&mut self, ctx: &Ctx<'_>, p: usize, at: &StepAt<'_>) -> Update;
    /// Delivers the spikes `em` of `j`'s source through projection `j`:
    /// per-core counts and (with `keep_messages`) the messages.
    fn deliver(&mut self, ctx: &Ctx<'_>, j: usize, em: &Emitted) -> Delivered;
    /// The voltage of every neuron of `p`.
    fn voltages(&self, ctx: &Ctx<'_>, p: usize) -> Vec<i32>;
    /// Population `p`'s state is touched no more in this run (its memory
    /// may serve a later population).
    fn release(&mut self, _ctx: &Ctx<'_>, _p: usize) {}
    /// The end of the run (the state may be kept for another).
    fn finish(self, _ctx: &Ctx<'_>) {}
}

/// Runs the deployment (event-driven, or per neuron with `opts.per_neuron`).
#[allow(clippy::too_many_arguments)]
pub fn run(
    g: &SynapticGraph,
    hw: &Hardware,
    q: &Quantized,
    map: &Mapping,
    roles: &[Role],
    sources: &[Source],
    float_steps: usize,
    opts: SimOptions,
) -> Result<SimResult> {
    let prepared = Prepared::new(g, q, map, roles);
    run_prepared(g, hw, q, map, roles, sources, float_steps, opts, &prepared)
}

/// `run` with the per-network preparation `prepared` already built
/// (`Prepared::new` of the same `g`, `q`, `map` and `roles`).
#[allow(clippy::too_many_arguments)]
pub fn run_prepared(
    g: &SynapticGraph,
    hw: &Hardware,
    q: &Quantized,
    map: &Mapping,
    roles: &[Role],
    sources: &[Source],
    float_steps: usize,
    opts: SimOptions,
    prepared: &Prepared,
) -> Result<SimResult> {
    let run: fn(&Inputs<'_>, SimOptions) -> Result<SimResult> = if opts.per_neuron {
        drive::<super::sim_reference::ReferenceState>
    } else {
        drive::<super::fixed_pop::EventState>
    };
    let inputs = Inputs {
        g,
        hw,
        q,
        map,
        roles,
        sources,
        float_steps,
        prepared,
    };
    run(&inputs, opts)
}

/// What a run is given.
struct Inputs<'a> {
    g: &'a SynapticGraph,
    hw: &'a Hardware,
    q: &'a Quantized,
    map: &'a Mapping,
    roles: &'a [Role],
    sources: &'a [Source],
    float_steps: usize,
    prepared: &'a Prepared,
}

/// One action of a run: what the driver executes, in its schedule's order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Act {
    /// Population `p` in chip step `tau`: a source emits its given spikes,
    /// an on-chip population is updated.
    Update { p: usize, tau: usize },
    /// The spikes of projection `j`'s source in chip step `tau`, delivered
    /// through `j` into its (on-chip) destination.
    Deliver { j: usize, tau: usize },
    /// Chip step `tau` is complete: its counts (and detailed latency) are
    /// summed up.
    EndStep { tau: usize },
}

/// Whether `schedule` runs layer by layer on `g`: it must be asked for (or
/// be `Auto` without kept messages), and every on-chip population's
/// sources must come before it.
fn layer_by_layer(
    g: &SynapticGraph,
    roles: &[Role],
    schedule: Schedule,
    keep_messages: bool,
) -> bool {
    let asked = match schedule {
        Schedule::Auto => !keep_messages,
        Schedule::Steps => false,
        Schedule::Layers => true,
    };
    asked
        && (0..g.pops.len())
            .filter(|&p| roles[p] == Role::Chip)
            .all(|p| {
                g.pops[p]
                    .incoming
                    .iter()
                    .all(|&j| g.projs[j].src.index() < p)
            })
}

/// The actions of a run of `chip_steps` steps, in step order (every update
/// of a step, then every delivery of its spikes, in population order) or
/// layer by layer (each population through every step: its update, then the
/// deliveries of its sources' spikes of that step into it).
fn schedule(g: &SynapticGraph, roles: &[Role], chip_steps: usize, layers: bool) -> Vec<Act> {
    let np = g.pops.len();
    let active = |p: usize| matches!(roles[p], Role::Source | Role::Chip);
    let into_chip = |j: usize| roles[g.projs[j].dst.index()] == Role::Chip;
    let mut acts = Vec::new();
    if layers {
        for p in (0..np).filter(|&p| active(p)) {
            // The deliveries into `p` in step order's order: by source, then
            // by the source's list of projections.
            let incoming: Vec<usize> = match roles[p] {
                Role::Chip => (0..p)
                    .filter(|&s| active(s))
                    .flat_map(|s| g.pops[s].outgoing.iter().copied())
                    .filter(|&j| g.projs[j].dst.index() == p)
                    .collect(),
                _ => Vec::new(),
            };
            for tau in 0..chip_steps {
                acts.push(Act::Update { p, tau });
                acts.extend(incoming.iter().map(|&j| Act::Deliver { j, tau }));
            }
        }
        acts.extend((0..chip_steps).map(|tau| Act::EndStep { tau }));
    } else {
        for tau in 0..chip_steps {
            acts.extend(
                (0..np)
                    .filter(|&p| active(p))
                    .map(|p| Act::Update { p, tau }),
            );
            for p in (0..np).filter(|&p| active(p)) {
                for &j in g.pops[p].outgoing.iter().filter(|&&j| into_chip(j)) {
                    acts.push(Act::Deliver { j, tau });
                }
            }
            acts.push(Act::EndStep { tau });
        }
    }
    acts
}

/// What is read or touched for the last time at each action of a schedule.
struct LastUses {
    /// The spike lists `(pop, step)`: a population's list of a step is read
    /// by the deliveries of that step and by its destinations' updates of
    /// the next step.
    lists: Vec<Vec<(usize, usize)>>,
    /// The populations whose state is touched for the last time.
    states: Vec<Vec<usize>>,
}

/// The `LastUses` of `acts`.
fn last_uses(g: &SynapticGraph, roles: &[Role], acts: &[Act]) -> LastUses {
    let mut list_last = std::collections::BTreeMap::new();
    let mut state_last = vec![usize::MAX; g.pops.len()];
    for (i, a) in acts.iter().enumerate() {
        match *a {
            Act::Update { p, tau } => {
                list_last.insert((p, tau), i);
                if roles[p] == Role::Chip {
                    state_last[p] = i;
                    if tau > 0 {
                        for &j in &g.pops[p].incoming {
                            let s = g.projs[j].src.index();
                            if matches!(roles[s], Role::Source | Role::Chip) {
                                list_last.insert((s, tau - 1), i);
                            }
                        }
                    }
                }
            }
            Act::Deliver { j, tau } => {
                list_last.insert((g.projs[j].src.index(), tau), i);
                state_last[g.projs[j].dst.index()] = i;
            }
            Act::EndStep { .. } => {}
        }
    }
    // In key order, so that lists retire in the same order in every run.
    let mut lists = vec![Vec::new(); acts.len()];
    for (k, i) in list_last {
        lists[i].push(k);
    }
    let mut states = vec![Vec::new(); acts.len()];
    for (p, &i) in state_last.iter().enumerate() {
        if i != usize::MAX {
            states[i].push(p);
        }
    }
    LastUses { lists, states }
}

/// Runs `S` through every chip step, in the order of `opts.schedule`
/// (`schedule`; the results do not depend on it).
fn drive<S: ChipState>(inputs: &Inputs<'_>, opts: SimOptions) -> Result<SimResult> {
    let Inputs {
        g,
        hw,
        q,
        map,
        roles,
        sources,
        float_steps,
        prepared,
    } = *inputs;
    let np = g.pops.len();
    let depth = depths(g, q, map, roles, sources, float_steps)?;
    let max_depth = depth.iter().copied().max().unwrap_or(0);
    let chip_steps = opts.chip_steps.unwrap_or(float_steps + max_depth);
    let ncores = map.cores.len();
    let ps = |ns: f64| (ns * 1000.0).round() as u64;
    let lat = &hw.latency;
    let ctx = Ctx {
        g,
        q,
        map,
        roles,
        threads: opts.threads.max(1),
        keep_messages: opts.keeps_messages(),
        soma_ps: SomaPs {
            active: ps(lat.neuron_access + lat.neuron_update_active),
            inactive: ps(lat.neuron_access + lat.neuron_update_inactive),
            spike: ps(lat.spike),
        },
        core_xy: map
            .cores
            .iter()
            .map(|&a| {
                let (x, y) = super::noc::tile_xy(&hw.mesh, a);
                [x, y, x / hw.mesh.tiles_x as i64, y / hw.mesh.tiles_y as i64]
            })
            .collect(),
        prepared,
    };
    let layers = opts.layer_by_layer(g, roles);
    let acts = schedule(g, roles, chip_steps, layers);
    let last = last_uses(g, roles, &acts);
    let mut state = S::new(&ctx);
    let mapped_per_core = mapped_per_core(g, map, roles);
    let mut rec_v = opts
        .record_potentials
        .then(|| vec![vec![Vec::new(); chip_steps]; np]);
    // Spikes needed by the host readouts, per population and chip step.
    let needed_by_host: Vec<bool> = (0..np)
        .map(|p| {
            g.pops[p]
                .outgoing
                .iter()
                .any(|&j| roles[g.projs[j].dst.index()] == Role::HostReadout)
        })
        .collect();
    // `[pop][chip step]` spikes kept after the run: every population's when
    // recording, else those the host readouts need. A step's list moves in
    // when it is read no more (no copy).
    let keep: Vec<bool> = (0..np)
        .map(|p| opts.record_spikes || needed_by_host[p])
        .collect();
    let mut kept: Vec<Vec<Vec<u64>>> = vec![vec![Vec::new(); chip_steps]; np];
    let mut sets = opts
        .record_spike_sets
        .then(|| vec![vec![SpikeSet::default(); chip_steps]; np]);
    // A step's spikes leave `lists` into what the run keeps of them.
    let mut retire = |p: usize, tau: usize, sp: SpikeList| {
        if let Some(sets) = sets.as_mut() {
            let pop = &g.pops[p];
            sets[p][tau] =
                SpikeSet::from_packed_on(&sp.packed, pop.channels, pop.neurons(), ctx.threads);
        }
        if keep[p] {
            kept[p][tau] = sp.packed;
        }
    };
    // Per chip step: each core's counts, its soma time so far in the step
    // (ps, for emission times) and the step's messages.
    let mut per_core: Vec<Vec<Counts>> = (0..chip_steps)
        .map(|_| {
            mapped_per_core
                .iter()
                .map(|&n| Counts {
                    neurons_mapped: n,
                    ..Counts::default()
                })
                .collect()
        })
        .collect();
    let mut soma_ps = vec![vec![0u64; ncores]; chip_steps];
    let mut messages: Vec<Vec<Message>> = vec![Vec::new(); chip_steps];
    // `[pop][chip step]`: the spikes emitted, held until read no more.
    let mut lists: Vec<Vec<Option<Emitted>>> = vec![vec![None; chip_steps]; np];
    let mut steps: Vec<Option<StepCounts>> = vec![None; chip_steps];
    let (mut wraps, mut sats, mut released, mut tail_steps) = (0u64, 0u64, 0u64, 0u64);
    for (i, &act) in acts.iter().enumerate() {
        match act {
            Act::Update { p, tau } if roles[p] == Role::Source => {
                let s = sources.iter().find(|s| s.pop == p);
                let sp = match s {
                    Some(s) if tau < float_steps => s.spikes[tau].clone(),
                    _ => Vec::new(),
                };
                for &k in &sp {
                    let (site, ch) = unpack(k);
                    per_core[tau][map.core_of(p, site, ch)].source_spikes += 1;
                }
                // Emission times (all 0) only where the detailed timing reads them.
                let n = if ctx.keep_messages { sp.len() } else { 0 };
                lists[p][tau] = Some((SpikeList::on_threads(sp, ctx.threads), vec![0; n]));
            }
            Act::Update { p, tau } => {
                // The bias is on only in the layer's window of float steps.
                let window = tau >= depth[p] && tau < depth[p] + float_steps;
                // Layer by layer, the lists that will feed this and every
                // later step of `p` exist: the deliveries into this step
                // were made, and those of this step's spikes on are to come.
                let quiet_rest = layers
                    && rec_v.is_none()
                    && tau >= depth[p] + float_steps
                    && g.pops[p].incoming.iter().all(|&j| {
                        let q = g.projs[j].src.index();
                        !matches!(roles[q], Role::Source | Role::Chip)
                            || lists[q][tau..]
                                .iter()
                                .all(|l| l.as_ref().is_some_and(|(sp, _)| sp.packed.is_empty()))
                    });
                let at = StepAt {
                    window,
                    base_ps: &soma_ps[tau],
                    prev: Prev {
                        lists: &lists,
                        tau: tau.checked_sub(1),
                    },
                    tail: quiet_rest.then_some(chip_steps - tau),
                };
                let up = state.update(&ctx, p, &at);
                for (core, cnt, t) in up.cores {
                    let cc = &mut per_core[tau][core];
                    cc.neuron_updates_active += cnt.neuron_updates_active;
                    cc.neuron_updates_inactive += cnt.neuron_updates_inactive;
                    cc.spikes += cnt.spikes;
                    // Populations sharing a core follow each other on its soma.
                    soma_ps[tau][core] = t;
                }
                wraps += up.wraps;
                sats += up.sats;
                released += up.released;
                tail_steps += u64::from(up.from_tail);
                if let Some(r) = rec_v.as_mut() {
                    r[p][tau] = state.voltages(&ctx, p);
                }
                lists[p][tau] = Some((SpikeList::on_threads(up.spikes, ctx.threads), up.emit));
            }
            Act::Deliver { j, tau } => {
                let em = lists[g.projs[j].src.index()][tau]
                    .as_ref()
                    .expect("a source's list is held until its last reader");
                if !em.0.packed.is_empty() {
                    let (cores, msgs) = state.deliver(&ctx, j, em);
                    for (a, b) in per_core[tau].iter_mut().zip(&cores) {
                        a.add(b);
                    }
                    messages[tau].extend(msgs);
                }
            }
            Act::EndStep { tau } => {
                let per_core = std::mem::take(&mut per_core[tau]);
                let mut total = Counts::default();
                for c in &per_core {
                    total.add(c);
                }
                let mut step = StepCounts {
                    total,
                    per_core,
                    messages: std::mem::take(&mut messages[tau]),
                    detailed: None,
                };
                if opts.detailed_latency {
                    step.detailed = Some(super::timing::detailed(hw, map, &step));
                    if !opts.record_messages {
                        step.messages = Vec::new();
                    }
                }
                steps[tau] = Some(step);
            }
        }
        for &(p, tau) in &last.lists[i] {
            if let Some((sp, _)) = lists[p][tau].take() {
                retire(p, tau, sp);
            }
        }
        for &p in &last.states[i] {
            state.release(&ctx, p);
        }
    }
    state.finish(&ctx);
    let steps: Vec<StepCounts> = steps
        .into_iter()
        .map(|s| s.expect("every step ends"))
        .collect();
    let steps_of = (float_steps, chip_steps);
    let (head, host_acs) = host_readouts(g, roles, &depth, &kept, steps_of, opts.threads);
    Ok(SimResult {
        steps,
        depth,
        spikes: opts.record_spikes.then_some(kept),
        spike_sets: sets,
        potentials: rec_v,
        head,
        host_acs,
        current_wraps: wraps,
        voltage_saturations: sats,
        released_sites: released,
        quiet_tail_steps: tail_steps,
        float_steps,
    })
}

/// Checks the inputs of a run and returns every population's depth.
fn depths(
    g: &SynapticGraph,
    q: &Quantized,
    map: &Mapping,
    roles: &[Role],
    sources: &[Source],
    float_steps: usize,
) -> Result<Vec<usize>> {
    let np = g.pops.len();
    if roles.len() != np {
        return Err(Error::Config(format!(
            "{} roles for {np} populations",
            roles.len()
        )));
    }
    let mut depth = vec![0usize; np];
    for p in 0..np {
        match roles[p] {
            Role::Chip => {
                if q.pops[p].is_none() || map.pops[p].is_none() {
                    return Err(Error::Config(format!(
                        "layer `{}` is on chip but not quantised or mapped",
                        g.pops[p].name
                    )));
                }
                let d = g.pops[p]
                    .incoming
                    .iter()
                    .map(|&j| g.projs[j].src.index())
                    .filter(|&s| matches!(roles[s], Role::Chip | Role::Source))
                    .map(|s| depth[s])
                    .max();
                depth[p] = d.map_or(0, |d| d + 1);
            }
            Role::Source if map.pops[p].is_none() => {
                return Err(Error::Config(format!(
                    "source layer `{}` is not mapped",
                    g.pops[p].name
                )));
            }
            _ => {}
        }
    }
    for s in sources {
        if roles.get(s.pop) != Some(&Role::Source) {
            return Err(Error::Config(format!(
                "spikes given for `{}`, which is not a source",
                g.pops[s.pop].name
            )));
        }
        if s.spikes.len() < float_steps {
            return Err(Error::Config(format!(
                "source `{}` has spikes for {} steps, the run has {float_steps}",
                g.pops[s.pop].name,
                s.spikes.len()
            )));
        }
    }
    Ok(depth)
}

/// Static per-core count of on-chip neurons.
fn mapped_per_core(g: &SynapticGraph, map: &Mapping, roles: &[Role]) -> Vec<u64> {
    let mut out = vec![0u64; map.cores.len()];
    for p in (0..g.pops.len()).filter(|&p| roles[p] == Role::Chip) {
        let m = map.pops[p].as_ref().expect("checked");
        let pop = &g.pops[p];
        for b in 0..m.blocks() {
            let (sb, gi) = (b / m.channel_groups, b % m.channel_groups);
            let s0 = sb * m.sites_per_block;
            let s1 = (s0 + m.sites_per_block).min(pop.grid.sites());
            let c0 = gi * m.channels_per_block;
            let c1 = (c0 + m.channels_per_block).min(pop.channels);
            out[map.block_core[m.first_block + b]] += ((s1 - s0) * (c1 - c0)) as u64;
        }
    }
    out
}

/// Parts per thread of the chip run's parallel phases: the threads take
/// them one at a time (`crate::par`), so a part whose sites hold more of
/// the spikes than others does not leave a thread idle.
pub(super) fn parts_for(threads: usize) -> usize {
    if threads <= 1 {
        1
    } else {
        threads * 4
    }
}

/// Splits `0..n` items into `parts` ranges whose bounds are multiples of
/// `align` (the last ends at `n`).
pub(super) fn aligned_bounds(n: usize, align: usize, parts: usize) -> Vec<usize> {
    let units = n.div_ceil(align.max(1));
    let parts = parts.min(units).max(1);
    (0..=parts)
        .map(|i| ((units * i / parts) * align).min(n))
        .collect()
}

/// Adds per-part per-core counts (in part order) and concatenates the messages.
pub(super) fn merge_cores(
    parts: Vec<(Vec<Counts>, Vec<Message>)>,
    ncores: usize,
) -> (Vec<Counts>, Vec<Message>) {
    let mut cores = vec![Counts::default(); ncores];
    let mut msgs = Vec::new();
    for (c, m) in parts {
        for (a, b) in cores.iter_mut().zip(&c) {
            a.add(b);
        }
        msgs.extend(m);
    }
    (cores, msgs)
}

/// A projection's weight rows padded with zeros to `cp` lanes, a multiple
/// of 8 (`[kernel offset][c_in][cp]`), for `add_rows_in_order`.
struct PaddedRows {
    w: Vec<f32>,
    cp: usize,
    c_in: usize,
}

impl PaddedRows {
    /// `pr`'s rows, when they fit `add_rows_in_order`'s registers (at most
    /// 32 lanes).
    fn of(pr: &Projection) -> Option<PaddedRows> {
        let (c, cp) = (pr.c_out, pr.c_out.next_multiple_of(8));
        if c == 0 || cp > 32 {
            return None;
        }
        let mut w = vec![0.0f32; pr.weight.len() / c * cp];
        for (dst, src) in w.chunks_exact_mut(cp).zip(pr.weight.chunks_exact(c)) {
            dst[..c].copy_from_slice(src);
        }
        Some(PaddedRows {
            w,
            cp,
            c_in: pr.c_in,
        })
    }
}

/// Adds to `acc` (one target's currents) the weight rows of kernel offset
/// `kk` for each spike of `spikes` (one site's), one spike after another:
/// the currents held in `B` registers of eight lanes, each summed in the
/// same order as adding row after row into memory (the padding lanes add
/// zeros and are not stored).
#[inline]
fn add_rows_in_order<const B: usize>(acc: &mut [f32], w: &PaddedRows, kk: usize, spikes: &[u64]) {
    let c = acc.len();
    debug_assert!(w.cp == 8 * B && c <= w.cp);
    let mut r = [[0.0f32; 8]; B];
    for (l, &a) in acc.iter().enumerate() {
        r[l / 8][l % 8] = a;
    }
    for &k in spikes {
        let at = (kk * w.c_in + unpack(k).1) * w.cp;
        for (j, blk) in r.iter_mut().enumerate() {
            let w8: &[f32; 8] = w.w[at + 8 * j..at + 8 * j + 8].try_into().expect("8 lanes");
            for (x, &v) in blk.iter_mut().zip(w8) {
                *x += v;
            }
        }
    }
    for (l, a) in acc.iter_mut().enumerate() {
        *a = r[l / 8][l % 8];
    }
}

/// `add_rows_in_order` for any width: row after row into memory.
fn add_rows_in_memory(acc: &mut [f32], pr: &Projection, kk: usize, spikes: &[u64]) {
    for &k in spikes {
        for (a, w) in acc.iter_mut().zip(pr.row(kk, unpack(k).1)) {
            *a += w;
        }
    }
}

/// The host's readouts: float gather of the aligned spikes, time-averaged;
/// the readouts on `threads` threads (each sums in the canonical order).
fn host_readouts(
    g: &SynapticGraph,
    roles: &[Role],
    depth: &[usize],
    spikes: &[Vec<Vec<u64>>],
    (float_steps, chip_steps): (usize, usize),
    threads: usize,
) -> (HeadOutput, u64) {
    let readouts: Vec<usize> = (0..g.pops.len())
        .filter(|&r| roles[r] == Role::HostReadout && g.pops[r].kind == PopKind::Readout)
        .collect();
    // One item per (readout, float step): each step's sums are independent
    // and are added to the readout's in step order afterwards, so the float
    // sums are the same however the items are spread. The heads differ in
    // width (8 and 28 channels on SpikingRTNH), so items go greedily,
    // costliest first, to the least loaded thread (cost: spikes read times
    // the readout's channels; ties by item order, so the split is fixed).
    let items: Vec<(usize, usize)> = readouts
        .iter()
        .flat_map(|&r| (0..float_steps).map(move |t| (r, t)))
        .collect();
    let costs: Vec<u64> = items
        .iter()
        .map(|&(r, t)| {
            let pop = &g.pops[r];
            let read: usize = pop
                .incoming
                .iter()
                .map(|&j| {
                    let src = g.projs[j].src.index();
                    spikes[src].get(t + depth[src]).map_or(0, Vec::len)
                })
                .sum();
            (read as u64 + 1) * pop.channels as u64
        })
        .collect();
    let mut order: Vec<usize> = (0..items.len()).collect();
    order.sort_by_key(|&i| (std::cmp::Reverse(costs[i]), i));
    let nt = threads.clamp(1, items.len().max(1));
    let (mut load, mut groups) = (vec![0u64; nt], vec![Vec::new(); nt]);
    for i in order {
        let k = (0..nt).min_by_key(|&k| (load[k], k)).expect("a thread");
        load[k] += costs[i];
        groups[k].push(i);
    }
    // Each readout projection's rows padded once, for every step's sums.
    let padded: Vec<Option<PaddedRows>> = g
        .projs
        .iter()
        .map(|pr| {
            readouts
                .contains(&pr.dst.index())
                .then(|| PaddedRows::of(pr))
                .flatten()
        })
        .collect();
    // The sums of one float step of one readout, and their synaptic ACs.
    let step_sums = |(r, t): (usize, usize)| -> (Vec<f32>, u64) {
        let pop = &g.pops[r];
        let c = pop.channels;
        let mut acs = 0u64;
        let mut acc = vec![0.0f32; pop.neurons()];
        for &j in &pop.incoming {
            let pr = &g.projs[j];
            let tau = t + depth[pr.src.index()];
            if tau >= chip_steps {
                continue;
            }
            // The spikes come site by site: a site's (target, kernel
            // offset) list is worked out once for all its channels, and
            // each target's currents stay in registers over them. Per
            // current the additions keep their order (spike after spike),
            // since a site reaches each target through one kernel offset.
            let sp = &spikes[pr.src.index()][tau];
            let mut targets = Vec::new();
            let mut i = 0;
            while i < sp.len() {
                let site = unpack(sp[i]).0;
                let mut e = i + 1;
                while e < sp.len() && unpack(sp[e]).0 == site {
                    e += 1;
                }
                targets.clear();
                let [z, y, x] = pr.src_grid.coords(site);
                for &(oz, kz) in pr.fwd[0].of(z) {
                    for &(oy, ky) in pr.fwd[1].of(y) {
                        for &(ox, kx) in pr.fwd[2].of(x) {
                            let o = pr.dst_grid.site(oz as usize, oy as usize, ox as usize);
                            targets.push((o, pr.k_index(kz, ky, kx)));
                        }
                    }
                }
                for &(o, kk) in &targets {
                    let (a, s) = (&mut acc[o * c..(o + 1) * c], &sp[i..e]);
                    match padded[j].as_ref().map(|w| (w, w.cp / 8)) {
                        Some((w, 1)) => add_rows_in_order::<1>(a, w, kk, s),
                        Some((w, 2)) => add_rows_in_order::<2>(a, w, kk, s),
                        Some((w, 3)) => add_rows_in_order::<3>(a, w, kk, s),
                        Some((w, _)) => add_rows_in_order::<4>(a, w, kk, s),
                        None => add_rows_in_memory(a, pr, kk, s),
                    }
                    acs += (c * (e - i)) as u64;
                }
                i = e;
            }
        }
        (acc, acs)
    };
    let per_thread = crate::par::map_parts(threads, groups, |is| {
        is.into_iter()
            .map(|i| (i, step_sums(items[i])))
            .collect::<Vec<_>>()
    });
    let mut done: Vec<Option<(Vec<f32>, u64)>> = vec![None; items.len()];
    for (i, x) in per_thread.into_iter().flatten() {
        done[i] = Some(x);
    }
    let (mut maps, mut acs) = (Vec::new(), 0u64);
    let mut done = done.into_iter();
    for &r in &readouts {
        let pop = &g.pops[r];
        let c = pop.channels;
        let mut sum = vec![0.0f32; pop.neurons()];
        for _ in 0..float_steps {
            let (acc, a) = done.next().flatten().expect("every item ran");
            acs += a;
            for (i, (s, a)) in sum.iter_mut().zip(&acc).enumerate() {
                *s += a + pop.bias[i % c];
            }
        }
        maps.push(ReadoutMap {
            name: pop.name.clone(),
            channels: c,
            data: sum.iter().map(|v| v / float_steps as f32).collect(),
        });
    }
    // The head's grid is the last readout's, as the maps are in population order.
    let (hy, hx) = readouts
        .last()
        .map_or((0, 0), |&r| (g.pops[r].grid.y, g.pops[r].grid.x));
    (HeadOutput { y: hy, x: hx, maps }, acs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A list whose spikes do not strictly ascend is refused (a panic), on
    /// one thread and at the seam between two threads' ranges.
    #[test]
    fn a_list_out_of_order_is_refused() {
        let one = std::panic::catch_unwind(|| SpikeList::new(vec![pack(1, 2), pack(1, 1)]));
        assert!(one.is_err());
        let n = 2 * PAR_SPIKES;
        let mut packed: Vec<u64> = (0..n).map(|s| pack(s, 0)).collect();
        packed.swap(n / 2 - 1, n / 2);
        let seam = std::panic::catch_unwind(|| SpikeList::on_threads(packed, 2));
        assert!(seam.is_err());
    }

    /// Built on several threads, a list and its channel groups are the
    /// one-thread ones: random lists above the threshold, with runs of
    /// sites of one channel and sites of every channel (so that a range
    /// bound falls inside a site and moves).
    #[test]
    fn a_list_built_on_threads_equals_the_one_built_on_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for case in 0..6 {
            let channels = [1usize, 7, 64, 300, 64, 2][case];
            let mut packed = Vec::new();
            let mut site = 0usize;
            while packed.len() < PAR_SPIKES + 5000 * case {
                site += 1 + rng.gen_range(0..3);
                let all = rng.gen_bool(0.2);
                for ch in 0..channels {
                    if all || rng.gen_bool(0.3) {
                        packed.push(pack(site, ch));
                    }
                }
            }
            let one = SpikeList::new(packed.clone());
            for threads in [2, 3, 5] {
                let par = SpikeList::on_threads(packed.clone(), threads);
                assert_eq!(
                    (&par.sites, &par.ptr, &par.chans),
                    (&one.sites, &one.ptr, &one.chans),
                    "{channels} channels, {threads} threads"
                );
                for width in [2, 4] {
                    assert_eq!(
                        super::super::dot4::group_channels(&par, width, threads),
                        super::super::dot4::group_channels(&one, width, 1),
                        "{channels} channels, {threads} threads, width {width}"
                    );
                }
            }
        }
        let empty = SpikeList::on_threads(Vec::new(), 3);
        assert_eq!((empty.sites.len(), &empty.ptr[..]), (0, &[0u32][..]));
        assert_eq!(
            super::super::dot4::group_channels(&empty, 2, 3),
            (vec![0], vec![])
        );
    }
}
