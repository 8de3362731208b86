//! Event-engine state, proportional to the active sites.
//!
//! Each population is cut into chunks of whole rows (row = z * Y + y) whose
//! number depends on the grid only, never on the thread count. A chunk owns
//! its sites' state:
//!
//! * per site, 8 bytes: the membrane slot of a tracked site (`NO_SLOT` if
//!   untracked) and its accumulator row in the current step;
//! * per *tracked* site (one that received input at least once in the run),
//!   `c` membranes, in a buffer lent to the chunk for the steps of its
//!   population only (`Chunk::lend`, `Chunk::give_back`): the engine runs
//!   one population over every step before the next, so chunk `i` of every
//!   LIF population borrows membrane buffer `i` in turn;
//! * per site with input in the current step, `c` accumulators in a
//!   `Scratch` that chunk `i` of every population shares (only one
//!   population is between delivery and update at a time).
//!
//! Untracked LIF neurons (u0 = 0, never an input) all follow their channel's
//! shared bias-only trajectory, so they need no slot. With `init = uniform`
//! every site is tracked from the start; readouts hold every site too (the
//! head is a dense map). A wide-model frame therefore holds the slots of the
//! sites its spikes reach, not the 0.9 GB of the full grid.
//!
//! Spike batches (`Batch`) are CSR per chunk: for every site of the chunk a
//! start offset into its channel list, so a postsynaptic gather finds a
//! presynaptic site's spiking channels in O(1).

use std::sync::Mutex;

use crate::error::{Error, Result};
use crate::graph::{PopKind, Population};
use crate::input::VoxelFrame;
use crate::neuron::{InitMode, LifParams};
use crate::ops::Grid;

/// The slot of an untracked site.
pub const NO_SLOT: u32 = u32::MAX;

/// Rows per chunk are chosen so that a population has at most this many chunks.
pub const MAX_CHUNKS: usize = 64;

/// The row ranges `[r0, r1)` of the chunks of a grid with `rows` rows.
pub fn chunk_rows(rows: usize) -> Vec<(usize, usize)> {
    let n = rows.clamp(1, MAX_CHUNKS);
    (0..n).map(|i| (rows * i / n, rows * (i + 1) / n)).collect()
}

/// What kind of neuron state a chunk keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ChunkKind {
    /// LIF: slots for tracked sites only (all sites with `init = uniform`).
    Lif(LifParams),
    /// Readout: every site has a slot (slot = local site) and a running sum.
    Readout,
}

/// The state of one chunk of one population.
#[derive(Debug)]
pub struct Chunk {
    pub kind: ChunkKind,
    pub c: usize,
    /// Rows and sites covered.
    pub r0: usize,
    pub r1: usize,
    pub site0: usize,
    pub sites: usize,
    /// Per local site: its membrane slot, or `NO_SLOT` while untracked.
    pub slot_of: Vec<u32>,
    /// Per local site: its row in the step's accumulators (`Scratch`), or
    /// `NO_SLOT` if it has no input in the current step.
    pub in_slot: Vec<u32>,
    /// Per membrane slot, `c` each.
    pub u: Vec<f32>,
    /// Readout: per site x channel, the head's running sum.
    pub sum: Vec<f32>,
    /// Readout: the last step's values alone (a mean-readout run also gives
    /// the last-step head; `RunResult::last_step_readout`).
    pub last: Vec<f32>,
    /// LIF: tracked local sites, ascending.
    pub tracked: Vec<u32>,
    /// Local sites with input in the current step, in accumulator-row order.
    pub dirty: Vec<u32>,
}

/// The accumulators of the chunk being delivered and updated: `c` per site
/// with input in the current step. Only one population is between delivery
/// and update at a time, so chunk `i` of every population shares scratch `i`.
#[derive(Debug, Default)]
pub struct Scratch {
    pub acc: Vec<f32>,
}

impl Chunk {
    fn new(kind: ChunkKind, c: usize, grid: Grid, r0: usize, r1: usize) -> Self {
        let site0 = r0 * grid.x;
        let sites = (r1 - r0) * grid.x;
        let mut ch = Chunk {
            kind,
            c,
            r0,
            r1,
            site0,
            sites,
            slot_of: vec![NO_SLOT; sites],
            in_slot: vec![NO_SLOT; sites],
            u: Vec::new(),
            sum: Vec::new(),
            last: Vec::new(),
            tracked: Vec::new(),
            dirty: Vec::new(),
        };
        ch.reset();
        ch
    }

    /// Back to the state before a run's first step. Slots are given back,
    /// so a reused chunk is exactly a fresh one. A LIF chunk then holds no
    /// membranes until it is lent a buffer.
    pub fn reset(&mut self) {
        let c = self.c;
        self.untrack();
        for &l in &self.dirty {
            self.in_slot[l as usize] = NO_SLOT;
        }
        self.dirty.clear();
        self.sum.clear();
        self.last.clear();
        if self.kind == ChunkKind::Readout {
            self.sum.resize(self.sites * c, 0.0);
            self.last.resize(self.sites * c, 0.0);
        }
    }

    /// Every site untracked, no membranes.
    fn untrack(&mut self) {
        for &l in &self.tracked {
            self.slot_of[l as usize] = NO_SLOT;
        }
        self.tracked.clear();
        self.u.clear();
    }

    /// Before the first step of a LIF chunk's population: `buf` (cleared)
    /// becomes its membrane storage. With `init = uniform` every site is
    /// tracked from the start, with its seeded initial potentials.
    pub fn lend(&mut self, pop_index: usize, buf: Vec<f32>) {
        self.untrack();
        self.u = buf;
        self.u.clear();
        if let ChunkKind::Lif(p) = self.kind {
            if p.init == InitMode::Uniform {
                for (l, s) in self.slot_of.iter_mut().enumerate() {
                    *s = l as u32;
                }
                let first = self.site0 * self.c;
                self.u
                    .extend((0..self.sites * self.c).map(|i| p.initial(pop_index, first + i)));
                self.tracked = (0..self.sites as u32).collect();
            }
        }
    }

    /// After the last step of the chunk's population: its membrane storage,
    /// handed on to the next population; the chunk is left untracked.
    pub fn give_back(&mut self) -> Vec<f32> {
        let mut buf = std::mem::take(&mut self.u);
        self.untrack();
        buf.clear();
        buf
    }

    /// The accumulator row of local site `l` in `scratch`, created (zeroed)
    /// at the site's first input of the step.
    #[inline]
    pub fn input_row(&mut self, l: usize, scratch: &mut Scratch) -> usize {
        let s = self.in_slot[l];
        if s != NO_SLOT {
            return s as usize;
        }
        let s = self.dirty.len();
        self.in_slot[l] = s as u32;
        self.dirty.push(l as u32);
        scratch.acc.resize(scratch.acc.len() + self.c, 0.0);
        s
    }

    /// Ends the step's input: no site has an accumulator row any more.
    pub fn clear_input(&mut self, scratch: &mut Scratch) {
        for &l in &self.dirty {
            self.in_slot[l as usize] = NO_SLOT;
        }
        self.dirty.clear();
        scratch.acc.clear();
    }

    /// Tracked sites of the chunk.
    pub fn tracked_sites(&self) -> usize {
        match self.kind {
            ChunkKind::Readout => self.sites,
            ChunkKind::Lif(_) => self.tracked.len(),
        }
    }

    /// Bytes held.
    pub fn bytes(&self) -> usize {
        (self.slot_of.capacity() + self.in_slot.capacity()) * 4
            + (self.u.capacity() + self.sum.capacity()) * 4
            + (self.tracked.capacity() + self.dirty.capacity()) * 4
    }
}

/// The state of one population.
#[derive(Debug)]
pub struct PopState {
    pub chunks: Vec<Mutex<Chunk>>,
    /// Per row: its chunk.
    pub row_chunk: Vec<u32>,
}

impl PopState {
    pub fn new(p: &Population) -> Result<Self> {
        let kind = match p.kind {
            PopKind::Input => {
                return Ok(PopState {
                    chunks: Vec::new(),
                    row_chunk: Vec::new(),
                })
            }
            PopKind::Relu => {
                return Err(Error::Config(format!(
                    "layer `{}` is a ReLU: the event engine runs spiking networks; use the dense engine for the ANN",
                    p.name
                )))
            }
            PopKind::Lif(params) => ChunkKind::Lif(params),
            PopKind::Readout => ChunkKind::Readout,
        };
        let rows = p.grid.z * p.grid.y;
        let ranges = chunk_rows(rows);
        let mut row_chunk = vec![0u32; rows];
        for (i, &(r0, r1)) in ranges.iter().enumerate() {
            row_chunk[r0..r1].fill(i as u32);
        }
        let chunks = ranges
            .into_iter()
            .map(|(r0, r1)| Mutex::new(Chunk::new(kind, p.channels, p.grid, r0, r1)))
            .collect();
        Ok(PopState { chunks, row_chunk })
    }

    pub fn reset(&mut self) {
        for ch in &mut self.chunks {
            ch.get_mut().unwrap_or_else(|e| e.into_inner()).reset();
        }
    }
}

/// The spikes (or voxel values) one population emitted in one step.
#[derive(Debug, Default)]
pub struct Batch {
    pub parts: Vec<Part>,
    /// Per row of the source grid: its part.
    pub row_part: Vec<u32>,
    pub row_len: usize,
    /// Events in the batch (spikes, or voxel values).
    pub events: u64,
}

/// The events of one chunk: CSR over its sites.
#[derive(Debug, Default)]
pub struct Part {
    pub site0: usize,
    /// `ptr[l]..ptr[l + 1]`: the entries of local site `l` (length sites + 1).
    pub ptr: Vec<u32>,
    pub chans: Vec<u32>,
    /// Values of real-valued input (empty for spikes).
    pub vals: Vec<f32>,
}

impl Part {
    /// An empty part over `sites` sites.
    pub fn with_sites(site0: usize, sites: usize) -> Self {
        Part {
            site0,
            ptr: Vec::with_capacity(sites + 1),
            chans: Vec::new(),
            vals: Vec::new(),
        }
    }
}

impl Batch {
    /// The voxel input of one step as one part over the whole input grid.
    pub fn from_voxels(v: &VoxelFrame) -> Self {
        let sites = v.grid.sites();
        let mut part = Part::with_sites(0, sites);
        part.chans.reserve(v.len() * v.channels);
        part.ptr.push(0);
        let mut next = 0usize;
        for (i, &s) in v.sites.iter().enumerate() {
            let s = s as usize;
            while next < s {
                part.ptr.push(part.chans.len() as u32);
                next += 1;
            }
            part.chans.extend(0..v.channels as u32);
            part.vals
                .extend_from_slice(&v.feats[i * v.channels..(i + 1) * v.channels]);
            part.ptr.push(part.chans.len() as u32);
            next = s + 1;
        }
        while next < sites {
            part.ptr.push(part.chans.len() as u32);
            next += 1;
        }
        Batch {
            parts: vec![part],
            row_part: vec![0; v.grid.z * v.grid.y],
            row_len: v.grid.x,
            events: (v.len() * v.channels) as u64,
        }
    }

    /// The channels (and values) of presynaptic site `s`.
    #[inline(always)]
    pub fn site(&self, s: usize) -> (&[u32], Option<&[f32]>) {
        let part = &self.parts[self.row_part[s / self.row_len] as usize];
        let l = s - part.site0;
        let (a, b) = (part.ptr[l] as usize, part.ptr[l + 1] as usize);
        let vals = (!part.vals.is_empty()).then(|| &part.vals[a..b]);
        (&part.chans[a..b], vals)
    }

    /// Every spiking site of the batch with its spiking channels, in order.
    pub fn spiking_sites(&self) -> impl Iterator<Item = (usize, &[u32])> {
        self.parts.iter().flat_map(|part| {
            (0..part.ptr.len().saturating_sub(1)).map(move |l| {
                let chans = &part.chans[part.ptr[l] as usize..part.ptr[l + 1] as usize];
                (part.site0 + l, chans)
            })
        })
    }

    /// The batch's spikes as a set over the population's `neurons`.
    pub fn spike_set(&self, channels: usize, neurons: usize) -> super::SpikeSet {
        super::SpikeSet::from_sites(
            channels,
            neurons,
            self.events as usize,
            self.spiking_sites(),
        )
    }

    /// Packed `(site, channel)` spikes in canonical order (for the record).
    pub fn packed(&self) -> Vec<u64> {
        let mut out = Vec::with_capacity(self.events as usize);
        for (site, chans) in self.spiking_sites() {
            out.extend(chans.iter().map(|&ch| super::pack(site, ch as usize)));
        }
        out
    }
}

/// Merges two ascending lists into one.
pub fn merge_sorted(a: &[u32], b: &[u32]) -> Vec<u32> {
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

/// Engine state left by the last run on this thread, for reuse by the next
/// run of the same graph (its allocations, not its values: every chunk is
/// reset, and a test compares a reused run with a fresh one).
struct Cached {
    graph_id: u64,
    states: State,
}

/// Every population's state, the shared accumulator scratch and the
/// membrane buffers lent to one population at a time (both per chunk index).
#[derive(Debug)]
pub struct State {
    pub pops: Vec<PopState>,
    pub scratch: Vec<Mutex<Scratch>>,
    pub membranes: Vec<Mutex<Vec<f32>>>,
}

thread_local! {
    static CACHE: std::cell::RefCell<Option<Cached>> = const { std::cell::RefCell::new(None) };
}

/// Fresh or reset state for every population of `graph`.
pub fn take_states(graph: &crate::graph::SynapticGraph) -> Result<State> {
    if let Some(mut c) = CACHE.with(|c| c.borrow_mut().take()) {
        if c.graph_id == graph.id {
            for st in &mut c.states.pops {
                st.reset();
            }
            for s in &mut c.states.scratch {
                s.get_mut().unwrap_or_else(|e| e.into_inner()).acc.clear();
            }
            return Ok(c.states);
        }
    }
    let pops = graph
        .pops
        .iter()
        .map(PopState::new)
        .collect::<Result<Vec<_>>>()?;
    let scratch = (0..MAX_CHUNKS).map(|_| Mutex::default()).collect();
    let membranes = (0..MAX_CHUNKS).map(|_| Mutex::default()).collect();
    Ok(State {
        pops,
        scratch,
        membranes,
    })
}

/// Keeps the state for the next run on this thread.
pub fn put_states(graph: &crate::graph::SynapticGraph, states: State) {
    CACHE.with(|c| {
        *c.borrow_mut() = Some(Cached {
            graph_id: graph.id,
            states,
        })
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merge_keeps_order_and_duplicates() {
        assert_eq!(
            merge_sorted(&[1, 4, 9], &[0, 4, 5, 10]),
            [0, 1, 4, 4, 5, 9, 10]
        );
        assert_eq!(merge_sorted(&[], &[2, 3]), [2, 3]);
        assert_eq!(merge_sorted(&[7], &[]), [7]);
    }

    #[test]
    fn chunk_rows_cover_every_row_once() {
        for rows in [1usize, 2, 63, 64, 65, 1920] {
            let r = chunk_rows(rows);
            assert!(r.len() <= MAX_CHUNKS);
            assert_eq!(r[0].0, 0);
            assert_eq!(r.last().unwrap().1, rows);
            for w in r.windows(2) {
                assert_eq!(w[0].1, w[1].0);
                assert!(w[0].0 < w[0].1);
            }
        }
    }

    #[test]
    fn voxel_batch_finds_every_site() {
        let v = VoxelFrame {
            grid: Grid::new(2, 2, 3),
            channels: 2,
            sites: vec![1, 4, 11],
            feats: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
        };
        let b = Batch::from_voxels(&v);
        assert_eq!(b.events, 6);
        for s in 0..12 {
            let (ch, vals) = b.site(s);
            match v.sites.iter().position(|&x| x as usize == s) {
                Some(i) => {
                    assert_eq!(ch, [0, 1]);
                    assert_eq!(vals.unwrap(), &v.feats[i * 2..i * 2 + 2]);
                }
                None => assert!(ch.is_empty()),
            }
        }
    }

    /// A lent buffer becomes the chunk's membranes (seeded initial
    /// potentials with `init = uniform`, nothing with `init = zero`) and
    /// comes back empty with its capacity, leaving the chunk untracked; a
    /// second population lent the same buffer starts exactly as fresh.
    #[test]
    fn lent_membranes_start_fresh_and_come_back() {
        let p = |init| LifParams {
            decay: 0.25,
            threshold: 0.5,
            reset: crate::neuron::ResetMode::Zero,
            init,
            init_high: 0.5,
            init_seed: 3,
        };
        let uni = p(InitMode::Uniform);
        let mut ch = Chunk::new(ChunkKind::Lif(uni), 2, Grid::new(1, 4, 5), 1, 3);
        assert_eq!(
            ch.tracked_sites(),
            0,
            "no membranes before the population runs"
        );
        ch.lend(4, Vec::new());
        let want: Vec<f32> = (0..20).map(|i| uni.initial(4, 10 + i)).collect();
        assert_eq!(ch.u, want);
        assert_eq!(ch.tracked_sites(), 10);
        assert!(ch.slot_of.iter().enumerate().all(|(l, &s)| s == l as u32));
        let buf = ch.give_back();
        assert!(buf.is_empty() && buf.capacity() >= 20);
        assert!(ch.u.is_empty() && ch.tracked.is_empty());
        assert!(ch.slot_of.iter().all(|&s| s == NO_SLOT));
        let mut zero = Chunk::new(
            ChunkKind::Lif(p(InitMode::Zero)),
            2,
            Grid::new(1, 4, 5),
            1,
            3,
        );
        zero.lend(5, buf);
        assert!(zero.u.is_empty() && zero.tracked.is_empty());
        let mut sc = Scratch::default();
        zero.input_row(3, &mut sc);
        let bias = [0.0f32; 2];
        let x = super::super::update::Current {
            bias: &bias,
            scale: None,
        };
        super::super::update::fire_lif(&mut zero, &mut sc, x, &[0.0, 0.0], &[]);
        assert_eq!(
            (zero.tracked.as_slice(), zero.u.as_slice()),
            (&[3u32][..], &[0.0f32, 0.0][..])
        );
        assert!(
            zero.give_back().capacity() >= 20,
            "the buffer is handed on, not reallocated"
        );
    }

    #[test]
    fn input_rows_are_created_once_and_given_back() {
        let p = LifParams {
            decay: 0.25,
            threshold: 0.5,
            reset: crate::neuron::ResetMode::Zero,
            init: InitMode::Zero,
            init_high: 0.5,
            init_seed: 0,
        };
        let mut ch = Chunk::new(ChunkKind::Lif(p), 3, Grid::new(1, 4, 5), 1, 3);
        let mut sc = Scratch::default();
        assert_eq!((ch.site0, ch.sites), (5, 10));
        assert_eq!(ch.tracked_sites(), 0);
        let a = ch.input_row(7, &mut sc);
        let b = ch.input_row(2, &mut sc);
        assert_eq!((a, b, ch.input_row(7, &mut sc)), (0, 1, 0));
        assert_eq!(sc.acc.len(), 6);
        assert_eq!(ch.dirty, [7, 2]);
        ch.clear_input(&mut sc);
        assert!(ch.in_slot.iter().all(|&s| s == NO_SLOT));
        assert!(sc.acc.is_empty() && ch.dirty.is_empty());
        ch.reset();
        assert!(ch.slot_of.iter().all(|&s| s == NO_SLOT));
    }
}
