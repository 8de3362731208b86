//! Partition and placement: every mapped population is cut into core-sized
//! blocks under every per-core limit, and the blocks are placed on tiles and
//! chips.
//!
//! Contract. A block is a run of consecutive sites (raster order) times a
//! group of consecutive channels; all blocks of a population have the same
//! shape (the last ones may be smaller). Per block:
//!
//! * neurons: `sites x channels <= core.neurons`;
//! * input axons: per incoming projection, the distinct presynaptic sites
//!   that reach the block, times `c_in` (one axon per presynaptic neuron), or
//!   times 1 with weight sharing (one population axon per presynaptic site);
//! * synapse memory: without sharing, each presynaptic neuron's targets in the
//!   block form lists of at most `synapses_per_block` synapses, each list
//!   costing `n x (weight + delay + tag + index bits) + header` bits rounded
//!   up to whole words; with sharing, the kernel is stored once per
//!   compartment window: `windows x (kernel offsets the block's sites use)
//!   x c_in` lists of the block's channels (a strided transposed conv's
//!   site uses only its phase's offsets). Index bits are `ceil(log2(neurons per core))`, clamped;
//! * output axons: per neuron and outgoing projection, one axon per distinct
//!   destination core (or, with sharing, `population_axon_slots` per
//!   presynaptic site and destination core); spikes to the host count as one
//!   destination.
//!
//! Every in-range synapse is counted, zero weights included (the hardware
//! stores a dense kernel). The block shape is the one with the fewest blocks:
//! for 1, 2, 4, ... channel groups, the largest site count that fits (binary
//! search on a sample of blocks, then every block checked). Blocks are placed
//! in layer order on consecutive cores: tile `i` of a chip at `x = i /
//! tiles_y, y = i % tiles_y`, chips filled one after another, so a layer's
//! successor sits next to it along the mesh. A layer whose single neuron
//! does not fit, or a network needing more chips than the board has, is an
//! error naming the layer or the count.

use serde::Serialize;

use super::hw::{CoreLimits, Hardware};
use super::placement::Placement;
use crate::error::{Error, Result, Setting};
use crate::graph::{Projection, SynapticGraph};

/// Where a core sits: chip, tile within the chip, core within the tile.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct CoreAddr {
    pub chip: u32,
    pub tile: u32,
    pub core: u32,
}

impl std::fmt::Display for CoreAddr {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "chip{}.tile{}.core{}", self.chip, self.tile, self.core)
    }
}

/// Per-core limits (used and allowed).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Usage {
    pub neurons: u64,
    pub input_axons: u64,
    pub output_axons: u64,
    pub synapse_bits: u64,
}

pub const LIMITS: [&str; 4] = [
    "neurons",
    "input_axons",
    "output_axons",
    "synapse_memory_bits",
];

impl Usage {
    fn get(&self, i: usize) -> u64 {
        [
            self.neurons,
            self.input_axons,
            self.output_axons,
            self.synapse_bits,
        ][i]
    }
    fn max(&self, o: &Usage) -> Usage {
        Usage {
            neurons: self.neurons.max(o.neurons),
            input_axons: self.input_axons.max(o.input_axons),
            output_axons: self.output_axons.max(o.output_axons),
            synapse_bits: self.synapse_bits.max(o.synapse_bits),
        }
    }
    fn caps(c: &CoreLimits) -> Usage {
        Usage {
            neurons: c.neurons as u64,
            input_axons: c.input_axons as u64,
            output_axons: c.output_axons as u64,
            synapse_bits: c.synapse_memory_bits,
        }
    }
    /// The first limit exceeded, with the used and allowed values.
    fn exceeds(&self, caps: &Usage) -> Option<(usize, u64, u64)> {
        (0..4)
            .find(|&i| self.get(i) > caps.get(i))
            .map(|i| (i, self.get(i), caps.get(i)))
    }
}

/// The block shape and cores of one population.
#[derive(Debug, Clone, Serialize)]
pub struct PopMap {
    pub sites_per_block: usize,
    pub channels_per_block: usize,
    pub channel_groups: usize,
    pub site_blocks: usize,
    /// Index of the population's first block in `Mapping::block_core`.
    pub first_block: usize,
}

impl PopMap {
    pub fn blocks(&self) -> usize {
        self.site_blocks * self.channel_groups
    }
    /// Block of neuron (site, channel), relative to the population.
    #[inline(always)]
    pub fn block_of(&self, site: usize, ch: usize) -> usize {
        (site / self.sites_per_block) * self.channel_groups + ch / self.channels_per_block
    }
}

/// Per-layer mapping report.
#[derive(Debug, Clone, Serialize)]
pub struct LayerMap {
    pub layer: String,
    pub cores: usize,
    pub sites_per_block: usize,
    pub channels_per_block: usize,
    /// The limit closest to its cap on the fullest core.
    pub binding_limit: &'static str,
    /// Per limit (`LIMITS` order): largest use on one core / cap.
    pub max_utilisation: [f64; 4],
    /// Per limit: mean use over the layer's cores / cap.
    pub mean_utilisation: [f64; 4],
}

/// Where every block sits.
#[derive(Debug, Clone, Serialize)]
pub struct Mapping {
    pub pops: Vec<Option<PopMap>>,
    /// Physical core of every block.
    pub block_core: Vec<usize>,
    /// Physical cores in use, sorted by address.
    pub cores: Vec<CoreAddr>,
    pub chips: usize,
    /// Tiles in use (for the barrier).
    pub tiles: usize,
    pub layers: Vec<LayerMap>,
    pub sharing: bool,
}

impl Mapping {
    /// Physical core of neuron (site, channel) of population `p`.
    #[inline(always)]
    pub fn core_of(&self, p: usize, site: usize, ch: usize) -> usize {
        let m = self.pops[p].as_ref().expect("mapped population");
        self.block_core[m.first_block + m.block_of(site, ch)]
    }

    fn finish(
        pops: Vec<Option<PopMap>>,
        addrs: Vec<CoreAddr>,
        layers: Vec<LayerMap>,
        sharing: bool,
    ) -> Mapping {
        let mut cores = addrs.clone();
        cores.sort();
        cores.dedup();
        let block_core = addrs
            .iter()
            .map(|a| cores.binary_search(a).expect("present"))
            .collect();
        let mut tiles: Vec<(u32, u32)> = cores.iter().map(|a| (a.chip, a.tile)).collect();
        tiles.dedup();
        // Chips in use (placement may skip chip numbers).
        let mut used: Vec<u32> = cores.iter().map(|a| a.chip).collect();
        used.dedup();
        let chips = used.len();
        Mapping {
            pops,
            block_core,
            cores,
            chips,
            tiles: tiles.len(),
            layers,
            sharing,
        }
    }

    /// A hand-made mapping: each listed population is one block on the given
    /// core (several populations may share a core). Limits are checked.
    pub fn manual(
        g: &SynapticGraph,
        hw: &Hardware,
        placed: &[(usize, CoreAddr)],
        sharing: bool,
    ) -> Result<Mapping> {
        let mut pops = vec![None; g.pops.len()];
        let mut addrs = Vec::new();
        let mut per_core: std::collections::BTreeMap<CoreAddr, Usage> = Default::default();
        let mut layers = Vec::new();
        for (i, &(p, a)) in placed.iter().enumerate() {
            let pop = &g.pops[p];
            let m = PopMap {
                sites_per_block: pop.grid.sites(),
                channels_per_block: pop.channels,
                channel_groups: 1,
                site_blocks: 1,
                first_block: i,
            };
            if a.chip as usize >= hw.mesh.chips()
                || a.tile as usize >= hw.mesh.tiles_per_chip()
                || a.core as usize >= hw.mesh.cores_per_tile
            {
                return Err(Error::Config(format!(
                    "layer `{}`: core {a} is not on the board",
                    pop.name
                )));
            }
            pops[p] = Some(m);
            addrs.push(a);
        }
        let mut mapped = vec![false; g.pops.len()];
        for &(p, _) in placed {
            mapped[p] = true;
        }
        for &(p, a) in placed {
            let out = destination_cores(g, &pops, &mapped, p, 1);
            let u = block_usage(g, hw, &pops, &mapped, p, 0, sharing, &out);
            let e = per_core.entry(a).or_default();
            e.neurons += u.neurons;
            e.input_axons += u.input_axons;
            e.output_axons += u.output_axons;
            e.synapse_bits += u.synapse_bits;
        }
        let caps = Usage::caps(&hw.core);
        for (a, u) in &per_core {
            if let Some((i, used, cap)) = u.exceeds(&caps) {
                return Err(Error::Config(format!(
                    "core {a}: {} {used} exceed the limit {cap} by {}",
                    LIMITS[i],
                    used - cap
                )));
            }
        }
        for &(p, a) in placed {
            let u = per_core[&a];
            layers.push(layer_report(
                &g.pops[p].name,
                1,
                pops[p].as_ref().expect("set"),
                &[u],
                &caps,
            ));
        }
        Ok(Mapping::finish(pops, addrs, layers, sharing))
    }

    /// Partitions and places the populations with `mapped[p]` (the block
    /// report on `threads` threads; the result does not depend on them).
    pub fn auto(
        g: &SynapticGraph,
        hw: &Hardware,
        mapped: &[bool],
        sharing: bool,
        placement: Placement,
        threads: usize,
    ) -> Result<Mapping> {
        let mut pops: Vec<Option<PopMap>> = vec![None; g.pops.len()];
        let caps = Usage::caps(&hw.core);
        let mut reports: Vec<Option<LayerMap>> = vec![None; g.pops.len()];
        // Destinations first: a block's output axons depend on its targets' blocks.
        // Per population: `destination_cores`, which the report reuses (its
        // destinations' shapes are fixed before it is partitioned).
        let mut outs: Vec<Vec<u64>> = vec![Vec::new(); g.pops.len()];
        for p in (0..g.pops.len()).rev().filter(|&p| mapped[p]) {
            let pop = &g.pops[p];
            let nmax = hw.core.neurons;
            outs[p] = destination_cores(g, &pops, mapped, p, threads);
            let out = &outs[p];
            let mut best: Option<PopMap> = None;
            let mut failure: Option<(usize, u64, u64)> = None;
            let mut groups = 1;
            loop {
                let cpb = pop.channels.div_ceil(groups);
                let groups_eff = pop.channels.div_ceil(cpb);
                // Fewest blocks this channel split could give (neurons limit only).
                let bound = groups_eff * pop.grid.sites().div_ceil((nmax / cpb.max(1)).max(1));
                let hopeless = best.as_ref().is_some_and(|b| bound >= b.blocks());
                if cpb <= nmax && !hopeless {
                    let shape = |spb: usize| PopMap {
                        sites_per_block: spb,
                        channels_per_block: cpb,
                        channel_groups: groups_eff,
                        site_blocks: pop.grid.sites().div_ceil(spb),
                        first_block: 0,
                    };
                    let fits =
                        |spb: usize,
                         sample: bool|
                         -> std::result::Result<Usage, (usize, u64, u64)> {
                            let mut trial = pops.clone();
                            trial[p] = Some(shape(spb));
                            let m = trial[p].as_ref().expect("set");
                            let nb = m.blocks();
                            let step = if sample { (nb / 48).max(1) } else { 1 };
                            // The blocks checked: every step-th and the last.
                            let mut checked: Vec<usize> = (0..nb).step_by(step).collect();
                            if checked.last() != Some(&(nb - 1)) {
                                checked.push(nb - 1);
                            }
                            // On the threads over ranges of them; the first
                            // failing block in order is the error, as in one pass.
                            let bounds = super::sim::aligned_bounds(checked.len(), 1, threads);
                            let ranges: Vec<&[usize]> =
                                bounds.windows(2).map(|w| &checked[w[0]..w[1]]).collect();
                            let trial = &trial;
                            let per_range = crate::par::map_parts(threads, ranges, |bs| {
                                let mut worst = Usage::default();
                                for &b in bs {
                                    let u = block_usage(g, hw, trial, mapped, p, b, sharing, out);
                                    if let Some(x) = u.exceeds(&caps) {
                                        return Err(x);
                                    }
                                    worst = worst.max(&u);
                                }
                                Ok(worst)
                            });
                            per_range
                                .into_iter()
                                .try_fold(Usage::default(), |w, r| r.map(|u| w.max(&u)))
                        };
                    let hi = (nmax / cpb).max(1).min(pop.grid.sites());
                    match fits(1, true) {
                        Err(x) => failure = Some(x),
                        Ok(_) => {
                            let (mut lo, mut hi) = (1, hi);
                            while lo < hi {
                                let mid = (lo + hi).div_ceil(2);
                                if fits(mid, true).is_ok() {
                                    lo = mid;
                                } else {
                                    hi = mid - 1;
                                }
                            }
                            // Sampled blocks can miss the worst one: confirm on every block.
                            let mut spb = lo;
                            let mut full = fits(spb, false);
                            if full.is_err() {
                                let (mut a, mut b) = (1, spb - 1);
                                while a < b {
                                    let mid = (a + b).div_ceil(2);
                                    if fits(mid, false).is_ok() {
                                        a = mid;
                                    } else {
                                        b = mid - 1;
                                    }
                                }
                                spb = a.max(1);
                                full = fits(spb, false);
                            }
                            match full {
                                Ok(_) => {
                                    let cand = shape(spb);
                                    if best.as_ref().is_none_or(|b| cand.blocks() < b.blocks()) {
                                        best = Some(cand);
                                    }
                                }
                                Err(x) => failure = Some(x),
                            }
                        }
                    }
                }
                if groups >= pop.channels {
                    break;
                }
                groups = (groups * 2).min(pop.channels);
            }
            let Some(m) = best else {
                let (i, used, cap) = failure.unwrap_or((0, nmax as u64 + 1, nmax as u64));
                return Err(Error::DoesNotFit {
                    layer: pop.name.clone(),
                    limit: LIMITS[i],
                    need: used,
                    capacity: cap,
                });
            };
            pops[p] = Some(m);
        }
        let cpc = hw.mesh.cores_per_chip();
        let blocks: usize = pops.iter().flatten().map(|m| m.blocks()).sum();
        let needed = blocks.div_ceil(cpc);
        if needed > hw.mesh.chips() {
            return Err(Error::setting(
                Setting::Chips,
                hw.mesh.chips(),
                format!(
                    "the network needs {blocks} cores = {needed} chips; the board of `{}` has {} chips ({} x {}); \
                     give more chips",
                    hw.name,
                    hw.mesh.chips(),
                    hw.mesh.chips_x,
                    hw.mesh.chips_y
                ),
            ));
        }
        let addrs = super::placement::place(g, &hw.mesh, &mut pops, placement, threads);
        for p in 0..g.pops.len() {
            let Some(m) = pops[p].as_ref() else { continue };
            let out = &outs[p];
            // Every block's use, on `threads` threads over block ranges (the same result).
            let bounds = super::sim::aligned_bounds(m.blocks(), 1, threads);
            let ranges: Vec<(usize, usize)> = bounds.windows(2).map(|w| (w[0], w[1])).collect();
            let uses: Vec<Usage> = crate::par::map_parts(threads, ranges, |(lo, hi)| {
                (lo..hi)
                    .map(|b| block_usage(g, hw, &pops, mapped, p, b, sharing, out))
                    .collect::<Vec<_>>()
            })
            .concat();
            reports[p] = Some(layer_report(&g.pops[p].name, m.blocks(), m, &uses, &caps));
        }
        Ok(Mapping::finish(
            pops,
            addrs,
            reports.into_iter().flatten().collect(),
            sharing,
        ))
    }
}

/// Bits of one presynaptic neuron's list of `n` synapses.
fn list_bits(c: &CoreLimits, n: u64, index_bits: u32) -> u64 {
    let per = c.synapses_per_block as u64;
    let syn = (c.weight_bits + c.delay_bits + c.tag_bits + index_bits) as u64;
    let block = |k: u64| {
        (k * syn + c.block_header_bits).div_ceil(c.synapse_word_bits) * c.synapse_word_bits
    };
    let (full, rem) = (n / per, n % per);
    full * block(per) + if rem > 0 { block(rem) } else { 0 }
}

thread_local! {
    /// Per presynaptic site: how many of a block's sites it reaches, and the
    /// sites counted (reset after each use).
    static REACH: std::cell::RefCell<(Vec<u32>, Vec<usize>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
    static SHARED_REACH: std::cell::RefCell<ShareScratch> = std::cell::RefCell::new(ShareScratch::default());
    /// `block_usage`'s kernel offsets in use.
    static USED_K: std::cell::RefCell<Vec<bool>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// What block `b` of population `p` uses; `out` is `destination_cores` of `p`.
#[allow(clippy::too_many_arguments)]
fn block_usage(
    g: &SynapticGraph,
    hw: &Hardware,
    pops: &[Option<PopMap>],
    mapped: &[bool],
    p: usize,
    b: usize,
    sharing: bool,
    out: &[u64],
) -> Usage {
    let c = &hw.core;
    let pop = &g.pops[p];
    let m = pops[p].as_ref().expect("shape set");
    let (sb, gi) = (b / m.channel_groups, b % m.channel_groups);
    let s0 = sb * m.sites_per_block;
    let s1 = (s0 + m.sites_per_block).min(pop.grid.sites());
    let c0 = gi * m.channels_per_block;
    let cg = (c0 + m.channels_per_block).min(pop.channels) - c0;
    let mut u = Usage {
        neurons: ((s1 - s0) * cg) as u64,
        ..Usage::default()
    };
    let per_core = (m.sites_per_block * m.channels_per_block).max(2);
    let index_bits =
        (usize::BITS - (per_core - 1).leading_zeros()).clamp(c.index_bits_min, c.index_bits_max);
    for &j in &pop.incoming {
        let pr = &g.projs[j];
        if !mapped[pr.src.index()] {
            continue;
        }
        if sharing {
            let k_used = USED_K.with_borrow_mut(|used_k| {
                used_k.clear();
                used_k.resize(pr.kernel.volume(), false);
                u.input_axons += shared_reach(pr, s0, s1, used_k);
                used_k.iter().filter(|&&b| b).count()
            });
            let windows = (u.neurons as usize).div_ceil(c.compartment_window) as u64;
            u.synapse_bits +=
                windows * (k_used * pr.c_in) as u64 * list_bits(c, cg as u64, index_bits);
            continue;
        }
        // Without sharing: presynaptic sites reaching the block, with how many
        // of its sites each reaches (counted in a per-thread scratch indexed
        // by site, no sort).
        let reach: Vec<u64> = REACH.with_borrow_mut(|(count, seen)| {
            if count.len() < pr.src_grid.sites() {
                count.resize(pr.src_grid.sites(), 0);
            }
            seen.clear();
            for s in s0..s1 {
                let [z, y, x] = pr.dst_grid.coords(s);
                for &(iz, _) in pr.inv[0].of(z) {
                    for &(iy, _) in pr.inv[1].of(y) {
                        for &(ix, _) in pr.inv[2].of(x) {
                            let i = pr.src_grid.site(iz as usize, iy as usize, ix as usize);
                            if count[i] == 0 {
                                seen.push(i);
                            }
                            count[i] += 1;
                        }
                    }
                }
            }
            seen.iter()
                .map(|&i| std::mem::take(&mut count[i]) as u64)
                .collect()
        });
        u.input_axons += (reach.len() * pr.c_in) as u64;
        u.synapse_bits += reach
            .iter()
            .map(|&t| pr.c_in as u64 * list_bits(c, t * cg as u64, index_bits))
            .sum::<u64>();
    }
    // One output axon per destination core of each of the block's sites.
    let nd = out[s1] - out[s0];
    u.output_axons += if sharing {
        nd * c.population_axon_slots as u64
    } else {
        nd * cg as u64
    };
    u
}

/// The distinct presynaptic sites of `pr` that reach destination sites
/// `s0..s1`, with the kernel offsets they use marked in `used_k`. Row by
/// row of the destination: a row's sites `xa..=xb` are reached from the
/// source rows of its (z, y) through the union of their x sources, and
/// every (kz, ky) of the row pairs with every kx of that union; the count
/// is the union over the block's rows of each source row's x set.
fn shared_reach(pr: &Projection, s0: usize, s1: usize, used_k: &mut [bool]) -> u64 {
    let (nx, words) = (pr.dst_grid.x, pr.src_grid.x.div_ceil(64));
    // Per-thread scratch, so that the thousands of blocks a partition
    // checks do not each allocate (the threads' allocations contended).
    SHARED_REACH.with_borrow_mut(|sc| {
        let ShareScratch {
            rows,
            bits,
            xs,
            kx_used,
        } = sc;
        // Per source row reached: its id in `rows`, its x sources as a
        // bitmap of `words` words in `bits`.
        rows.clear();
        bits.clear();
        xs.clear();
        xs.resize(words, 0);
        kx_used.clear();
        kx_used.resize(pr.kernel.size[2], false);
        let mut s = s0;
        while s < s1 {
            let [z, y, xa] = pr.dst_grid.coords(s);
            let xb = (nx - 1).min(xa + (s1 - s) - 1);
            xs.fill(0);
            kx_used.fill(false);
            for x in xa..=xb {
                for &(ix, kx) in pr.inv[2].of(x) {
                    xs[ix as usize / 64] |= 1 << (ix % 64);
                    kx_used[kx as usize] = true;
                }
            }
            for &(iz, kz) in pr.inv[0].of(z) {
                for &(iy, ky) in pr.inv[1].of(y) {
                    let r = iz as usize * pr.src_grid.y + iy as usize;
                    match rows.iter().position(|&e| e == r) {
                        Some(i) => bits[i * words..(i + 1) * words]
                            .iter_mut()
                            .zip(xs.iter())
                            .for_each(|(a, b)| *a |= b),
                        None => {
                            rows.push(r);
                            bits.extend_from_slice(xs);
                        }
                    }
                    for kx in (0..kx_used.len()).filter(|&kx| kx_used[kx]) {
                        used_k[pr.k_index(kz, ky, kx as u32)] = true;
                    }
                }
            }
            s += xb - xa + 1;
        }
        bits.iter().map(|w| w.count_ones() as u64).sum()
    })
}

/// `shared_reach`'s per-thread scratch.
#[derive(Default)]
struct ShareScratch {
    rows: Vec<usize>,
    bits: Vec<u64>,
    xs: Vec<u64>,
    kx_used: Vec<bool>,
}

/// Prefix sums over the sites of population `p` of their destination cores:
/// per outgoing projection, every channel group of every site block of a
/// mapped destination that the site reaches (one for a destination off
/// chip). `out[s1] - out[s0]` counts sites `s0..s1`; it depends only on the
/// destinations' block shapes, so one table serves every shape tried for `p`.
fn destination_cores(
    g: &SynapticGraph,
    pops: &[Option<PopMap>],
    mapped: &[bool],
    p: usize,
    threads: usize,
) -> Vec<u64> {
    let sites = g.pops[p].grid.sites();
    let mut out = vec![0u64; sites + 1];
    for &j in &g.pops[p].outgoing {
        let pr = &g.projs[j];
        let dm = if mapped[pr.dst.index()] {
            pops[pr.dst.index()].as_ref()
        } else {
            None
        };
        let Some(dm) = dm else {
            out[1..].iter_mut().for_each(|n| *n += 1);
            continue;
        };
        let runs = super::fixed_delivery::x_runs(pr);
        // Site ranges on the threads; each site's count is its own.
        let bounds = super::sim::aligned_bounds(sites, 1, threads);
        let ranges: Vec<(usize, usize)> = bounds.windows(2).map(|w| (w[0], w[1])).collect();
        let counts = crate::par::map_parts(threads, ranges, |(lo, hi)| {
            let mut sbs = Vec::new();
            (lo..hi)
                .map(|s| {
                    let spb = dm.sites_per_block;
                    super::fixed_delivery::target_site_blocks(pr, &runs, s, spb, &mut sbs);
                    (sbs.len() * dm.channel_groups) as u64
                })
                .collect::<Vec<_>>()
        });
        for (n, k) in out[1..].iter_mut().zip(counts.into_iter().flatten()) {
            *n += k;
        }
    }
    for s in 0..sites {
        out[s + 1] += out[s];
    }
    out
}

fn layer_report(name: &str, cores: usize, m: &PopMap, uses: &[Usage], caps: &Usage) -> LayerMap {
    let mut max_u = [0.0f64; 4];
    let mut mean_u = [0.0f64; 4];
    for u in uses {
        for i in 0..4 {
            let r = u.get(i) as f64 / caps.get(i) as f64;
            max_u[i] = max_u[i].max(r);
            mean_u[i] += r / uses.len() as f64;
        }
    }
    let bind = (0..4)
        .max_by(|&a, &b| max_u[a].total_cmp(&max_u[b]))
        .unwrap_or(0);
    LayerMap {
        layer: name.to_string(),
        cores,
        sites_per_block: m.sites_per_block,
        channels_per_block: m.channels_per_block,
        binding_limit: LIMITS[bind],
        max_utilisation: max_u,
        mean_utilisation: mean_u,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{init, network::Network, topology::Topology};

    /// `shared_reach` row by row equals the distinct sources and kernel
    /// offsets counted site by site, on every projection of the micro model
    /// (strided, transposed and BEV ones) and blocks that start and end
    /// mid-row, span rows or are one site.
    #[test]
    fn shared_reach_equals_site_by_site() {
        let toml = include_str!("../../models/spikingrtnh-micro.toml");
        let topo = Topology::from_toml(toml, "spikingrtnh-micro.toml").expect("micro");
        let net = Network::new(topo.clone(), &init::random_tensors(&topo, 3)).expect("network");
        let g = SynapticGraph::compile(&net).expect("graph");
        for pr in &g.projs {
            let n = pr.dst_grid.sites();
            for (s0, len) in [
                (0, n),
                (0, 1),
                (n / 3, 7),
                (5, pr.dst_grid.x + 3),
                (n - 1, 1),
            ] {
                let s1 = (s0 + len).min(n);
                let mut want_k = vec![false; pr.kernel.volume()];
                let mut sites = std::collections::BTreeSet::new();
                for s in s0..s1 {
                    let [z, y, x] = pr.dst_grid.coords(s);
                    for &(iz, kz) in pr.inv[0].of(z) {
                        for &(iy, ky) in pr.inv[1].of(y) {
                            for &(ix, kx) in pr.inv[2].of(x) {
                                sites.insert(pr.src_grid.site(
                                    iz as usize,
                                    iy as usize,
                                    ix as usize,
                                ));
                                want_k[pr.k_index(kz, ky, kx)] = true;
                            }
                        }
                    }
                }
                let mut got_k = vec![false; pr.kernel.volume()];
                let got = shared_reach(pr, s0, s1, &mut got_k);
                assert_eq!(got, sites.len() as u64, "sites {s0}..{s1}");
                assert_eq!(got_k, want_k, "kernel offsets of sites {s0}..{s1}");
            }
        }
    }
}
