//! Stage 4: a run of the compiled graph over the T time steps of one frame.
//!
//! Two engines share one contract: given the same graph and voxel inputs
//! they produce the same spikes, the same readout values (bit for bit) and
//! the same synaptic counts.
//!
//! * `event`: the spike-event engine. Work is done only where events
//!   arrive; neurons never stimulated follow their channel's shared
//!   bias-only trajectory. Its parts, one file per phase: `scheduler` (the
//!   per-destination event queues and their ordering contract), `delivery`
//!   (the push of a batch into a chunk), `update` (integrate and fire, and
//!   the ledger rule for neuron updates), `fire` (the LIF step of one
//!   site's neurons), `state` (sparse per-chunk state and spike batches),
//!   `pool` (the persistent workers), `kernel` (the accumulation both
//!   engines call).
//! * `dense`: the clock-driven reference. Every neuron, every synapse, every
//!   step; the test oracle and the engine that runs the ANN.
//!
//! Synaptic delays: a projection with `delay = d` delivers a batch emitted
//! at step t at step t + d (batches arriving after the last step are
//! dropped, uncounted). Both engines honour them; all are 0 by default.

/// Defines `$name`, a safe function that runs `$body` compiled with the
/// target feature `$feat` (so `$body`, inlined, is vectorised for it). The
/// caller selects it only after `is_x86_feature_detected!($feat)`.
macro_rules! isa_variant {
    ($name:ident, $feat:literal, $body:path, ($($a:ident: $t:ty),*)) => {
        #[cfg(target_arch = "x86_64")]
        fn $name($($a: $t),*) {
            #[target_feature(enable = $feat)]
            unsafe fn inner($($a: $t),*) {
                $body($($a),*)
            }
            // SAFETY: selected only after `is_x86_feature_detected!` for
            // the same feature.
            unsafe { inner($($a),*) }
        }
    };
}

pub mod delivery;
pub mod dense;
pub mod event;
pub mod fire;
pub mod kernel;
pub mod pool;
pub mod scheduler;
pub mod spike_set;
pub mod state;
pub mod update;

use serde::Serialize;

use crate::error::{Error, InputProblem, Result, Setting};
use crate::graph::SynapticGraph;
use crate::input::VoxelFrame;
use crate::ledger::Ledger;
use crate::output::HeadOutput;

pub use spike_set::SpikeSet;

/// Which engine runs a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EngineKind {
    Event,
    Dense,
}

/// How the head's real-valued outputs are read over the T steps.
///
/// The authors' code averages the head over all steps; the paper's text says
/// the detections come from the last step's feature maps. With `Last` the
/// head is evaluated at the last step only: spikes of earlier steps are not
/// delivered to readout populations, so their synaptic work is not done and
/// not counted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Readout {
    #[default]
    Mean,
    Last,
}

impl Readout {
    /// Whether the head is evaluated at step `t` (0-based) of `steps`.
    pub fn evaluates(self, t: usize, steps: usize) -> bool {
        match self {
            Readout::Mean => true,
            Readout::Last => t + 1 == steps,
        }
    }

    /// How many steps' readouts are summed into the head.
    pub fn steps_read(self, steps: usize) -> usize {
        match self {
            Readout::Mean => steps,
            Readout::Last => 1,
        }
    }
}

/// Options of one run.
#[derive(Debug, Clone, Copy)]
pub struct RunOptions {
    /// Worker threads (results do not depend on it).
    pub threads: usize,
    /// Keep every spike (needed for `--dump-spikes` and the tests).
    pub record_spikes: bool,
    /// Keep every spiking population's spikes of each step as a `SpikeSet`
    /// (a deployment's fidelity: a bit a neuron, not 8 bytes a spike).
    pub record_spike_sets: bool,
    /// Mean of the head over the steps, or the last step only.
    pub readout: Readout,
}

impl Default for RunOptions {
    fn default() -> Self {
        RunOptions {
            threads: 1,
            record_spikes: false,
            record_spike_sets: false,
            readout: Readout::Mean,
        }
    }
}

/// A spike packed as `site << 32 | channel`; sorting packed spikes sorts them
/// by (site, channel), the canonical order.
#[inline(always)]
pub fn pack(site: usize, channel: usize) -> u64 {
    (site as u64) << 32 | channel as u64
}

/// The (site, channel) of a packed spike.
#[inline(always)]
pub fn unpack(s: u64) -> (usize, usize) {
    ((s >> 32) as usize, (s & 0xffff_ffff) as usize)
}

/// Every spike of a run: `[population][step]`, packed and sorted. Populations
/// that do not spike (input, ReLU, readout) have empty lists.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SpikeRecord {
    pub per_pop: Vec<Vec<Vec<u64>>>,
}

/// What a run produces.
#[derive(Debug, Clone)]
pub struct RunResult {
    pub head: HeadOutput,
    /// The head of the last step alone (what `Readout::Last` reads out).
    pub head_last_step: HeadOutput,
    pub ledger: Ledger,
    pub spikes: Option<SpikeRecord>,
    /// `[population][step]`, with `RunOptions::record_spike_sets` (empty sets
    /// for populations that do not spike).
    pub spike_sets: Option<Vec<Vec<SpikeSet>>>,
    /// Occupied voxels per step.
    pub voxels_per_step: Vec<usize>,
}

impl RunResult {
    /// What a `Readout::Last` run of the same graph and inputs gives, derived
    /// from this (mean-readout) run: the same spikes, the last step's head,
    /// and the ledger without the readout layers' work before the last step
    /// (`Last` does not deliver to them then). Exact: a test compares it
    /// with a `Last` run bit for bit and count for count.
    pub fn last_step_readout(&self, graph: &SynapticGraph) -> RunResult {
        let mut ledger = self.ledger.clone();
        let steps = ledger.steps;
        for p in graph.readouts() {
            for t in 0..steps.saturating_sub(1) {
                ledger.layers[p].per_step[t] = crate::ledger::OpCounts::default();
            }
        }
        RunResult {
            head: self.head_last_step.clone(),
            head_last_step: self.head_last_step.clone(),
            ledger,
            spikes: self.spikes.clone(),
            spike_sets: self.spike_sets.clone(),
            voxels_per_step: self.voxels_per_step.clone(),
        }
    }
}

/// Mean and second moment of one channel's input current.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct ChannelStats {
    pub count: u64,
    pub mean: f64,
    pub mean_square: f64,
}

/// Runs one frame with the chosen engine.
pub fn run(
    graph: &SynapticGraph,
    inputs: &[VoxelFrame],
    kind: EngineKind,
    opts: RunOptions,
) -> Result<RunResult> {
    check_inputs(graph, inputs)?;
    match kind {
        EngineKind::Event => event::run(graph, inputs, opts),
        EngineKind::Dense => dense::run(graph, inputs, opts),
    }
}

fn check_inputs(graph: &SynapticGraph, inputs: &[VoxelFrame]) -> Result<()> {
    if inputs.is_empty() {
        return Err(Error::setting(
            Setting::Steps,
            0,
            "a run needs at least one time step",
        ));
    }
    let p = &graph.pops[0];
    for (t, f) in inputs.iter().enumerate() {
        if f.grid != p.grid || f.channels != p.channels {
            return Err(Error::Input {
                at: format!("step {}", t + 1),
                problem: InputProblem::VoxelShape {
                    got_channels: f.channels,
                    got_grid: f.grid,
                    need_channels: p.channels,
                    need_grid: p.grid,
                },
            });
        }
    }
    Ok(())
}
