//! The whole pipeline behind one type: a compiled `Plan` (model file +
//! weights -> topology -> network -> synaptic graph) that runs frames.
//!
//! Before anything large is allocated, [`memory_estimate`] turns a model's
//! grids, channels and parameters, the engine, the time steps and the points
//! per frame into an upper estimate of the bytes a run needs, and
//! [`check_memory`] refuses a run above the limit (`--max-memory`, default
//! the machine's physical memory) with both figures.

use std::path::Path;

use crate::data::points::Points;
use crate::detect::decode::HeadDecoder;
use crate::engine::{self, EngineKind, RunOptions, RunResult};
use crate::error::{Error, Result};
use crate::graph::SynapticGraph;
use crate::input::{self, VoxelFrame};
use crate::ledger::OpCounts;
use crate::model::network::Network;
use crate::model::topology::Topology;
use crate::model::weights::{self, TensorMap};
use crate::neuron::Activation;

/// How a frame is run.
#[derive(Debug, Clone, Copy)]
pub struct FrameOptions {
    pub steps: usize,
    /// BTI density ratio; `None` repeats the full input every step.
    pub ratio: Option<f64>,
    pub engine: EngineKind,
    pub run: RunOptions,
}

impl Default for FrameOptions {
    fn default() -> Self {
        FrameOptions {
            steps: 1,
            ratio: None,
            engine: EngineKind::Event,
            run: RunOptions::default(),
        }
    }
}

/// A compiled network, ready to run frames.
#[derive(Debug, Clone)]
pub struct Plan {
    pub topology: Topology,
    pub graph: SynapticGraph,
}

impl Plan {
    /// Loads a model file and a safetensors checkpoint; `ann` swaps every LIF
    /// neuron for a ReLU.
    pub fn load(model: &Path, weights_path: &Path, ann: bool) -> Result<Self> {
        let mut topology = Topology::from_file(model)?;
        if ann {
            topology = topology.with_activation(Activation::Relu);
        }
        let map = weights::load(weights_path, &topology)?;
        Self::from_tensors(topology, &map)
    }

    /// Compiles a topology with in-memory tensors.
    pub fn from_tensors(topology: Topology, map: &TensorMap) -> Result<Self> {
        let net = Network::new(topology, map)?;
        let graph = SynapticGraph::compile(&net)?;
        Ok(Plan {
            topology: net.topology,
            graph,
        })
    }

    /// The detection-head decoder of this model (anchors over its BEV grid).
    pub fn decoder(&self) -> Result<HeadDecoder> {
        let (ny, nx) = self.topology.head_grid()?;
        let r = self.topology.geometry.roi;
        HeadDecoder::new(
            &self.topology.head,
            ny,
            nx,
            [r[0][0], r[1][0], r[2][0], r[0][1], r[1][1], r[2][1]],
        )
    }

    /// The voxel inputs of the T steps of a frame.
    pub fn inputs(
        &self,
        points: &Points,
        opts: &FrameOptions,
        at: &str,
    ) -> Result<Vec<VoxelFrame>> {
        input::step_inputs(&self.topology.geometry, points, opts.steps, opts.ratio, at)
    }

    /// Runs one frame; `at` names it in errors.
    pub fn run_points(&self, points: &Points, opts: &FrameOptions, at: &str) -> Result<RunResult> {
        let inputs = self.inputs(points, opts, at)?;
        engine::run(&self.graph, &inputs, opts.engine, opts.run)
    }
}

/// The default memory limit: the machine's physical memory (`MemTotal` in
/// `/proc/meminfo`), or 16 GiB where that cannot be read.
pub fn default_memory_limit() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("MemTotal:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<u64>().ok())
        })
        .map_or(16 << 30, |kib| kib.saturating_mul(1024))
}

/// What a memory estimate is made for.
#[derive(Debug, Clone, Copy)]
pub struct MemoryUse {
    pub engine: EngineKind,
    pub steps: usize,
    /// Points of the largest frame (0 when not yet known).
    pub points: usize,
    /// Frames run at once, each with its own engine state.
    pub workers: usize,
    /// Each worker also runs the frame on a chip (`eval --deploy`) and
    /// holds the chip run's state.
    pub deploy: bool,
}

/// What the process needs before any model is loaded (binary, libraries,
/// thread stacks, small buffers); measured about 30 MB for a tiny-model run.
pub const BASE_BYTES: u64 = 64 << 20;

/// An upper estimate, in bytes, of what running `t` as `u` says takes:
/// [`BASE_BYTES`], checkpoint tensors in up to four copies (file, tensor map, folded
/// network, delivery layout) at 4 bytes a parameter; per worker the engine
/// state of every layer (event: membrane, accumulator, stamp and tracking
/// words, 8 bytes a neuron + 8 a site; dense: membrane, accumulator, output
/// and the kept outputs of the step, 16 bytes a neuron + 2 a site), and with
/// `deploy` the chip run's state as well (the pending current and the
/// tagged voltage, 8 bytes a neuron, and three flags a site, for every
/// layer but the input);
/// per step the ledger rows and the step's voxel input, and with `deploy`,
/// per worker, the spike sets of both runs (a bit a neuron each, for every
/// layer but the input). Saturates instead of overflowing.
pub fn memory_estimate(t: &Topology, u: &MemoryUse) -> u64 {
    let params = t.parameter_count() as u64;
    let weights = params.saturating_mul(16);
    let mut state = 0u64;
    let mut sets = 0u64;
    let input_sites = t.geometry.grid.sites() as u64;
    for (i, n) in t.nodes.iter().enumerate() {
        let sites = n.out_grid.sites() as u64;
        let neurons = sites.saturating_mul(n.out_channels as u64);
        let (per_neuron, per_site) = match (u.engine, i) {
            (EngineKind::Event, 0) => (0, 0),
            (EngineKind::Dense, 0) => (4, 1),
            (EngineKind::Event, _) => (8, 8),
            (EngineKind::Dense, _) => (16, 2),
        };
        let (per_neuron, per_site) = match (u.deploy, i) {
            (true, 1..) => {
                sets = sets.saturating_add(neurons.div_ceil(4));
                (per_neuron + 8, per_site + 3)
            }
            _ => (per_neuron, per_site),
        };
        state = state
            .saturating_add(neurons.saturating_mul(per_neuron))
            .saturating_add(sites.saturating_mul(per_site));
    }
    let voxels = (u.points as u64).min(input_sites);
    let per_step = (t.nodes.len() as u64 * std::mem::size_of::<OpCounts>() as u64)
        .saturating_add(voxels.saturating_mul(4 + 4 * t.geometry.input_dim as u64))
        .saturating_add(sets.saturating_mul(u.workers.max(1) as u64));
    BASE_BYTES
        .saturating_add(weights)
        .saturating_add(state.saturating_mul(u.workers.max(1) as u64))
        .saturating_add(per_step.saturating_mul(u.steps as u64))
}

/// The estimate of `t` run as `u`, or [`Error::TooLarge`] when it is above
/// `limit` bytes.
pub fn check_memory(t: &Topology, u: &MemoryUse, limit: u64) -> Result<u64> {
    let need = memory_estimate(t, u);
    if need > limit {
        return Err(Error::TooLarge {
            what: format!(
                "model {} ({}, grid {}, T = {}, {} worker(s){})",
                t.name,
                t.source,
                t.geometry.grid,
                u.steps,
                u.workers.max(1),
                if u.deploy {
                    ", each with a chip run"
                } else {
                    ""
                }
            ),
            need,
            limit,
        });
    }
    Ok(need)
}

/// Content keys (SHA-256) of the files a plan was built from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputDigests {
    pub model_sha256: String,
    pub weights_sha256: String,
}

impl Plan {
    /// [`Plan::load_within`], also returning the SHA-256 of the exact bytes
    /// of the model file and checkpoint that were used.
    pub fn load_hashed(
        model: &Path,
        weights_path: &Path,
        ann: bool,
        u: &MemoryUse,
        limit: u64,
    ) -> Result<(Self, InputDigests)> {
        let bytes = crate::io::read_regular(model)?;
        let text = std::str::from_utf8(&bytes)
            .map_err(|_| Error::format(model, "a model file must be UTF-8 text"))?;
        let mut topology = Topology::from_toml(text, &model.display().to_string())?;
        if ann {
            topology = topology.with_activation(Activation::Relu);
        }
        check_memory(&topology, u, limit)?;
        let wbytes = weights::read_bounded(weights_path, weights::max_checkpoint_data(&topology))?;
        let map = weights::load_from_bytes(&wbytes, weights_path, &topology)?;
        let digests = InputDigests {
            model_sha256: crate::io::sha256_hex(&bytes),
            weights_sha256: crate::io::sha256_hex(&wbytes),
        };
        Ok((Self::from_tensors(topology, &map)?, digests))
    }

    /// [`Plan::load`] after checking the model's memory estimate against
    /// `limit`, before the weights are read.
    pub fn load_within(
        model: &Path,
        weights_path: &Path,
        ann: bool,
        u: &MemoryUse,
        limit: u64,
    ) -> Result<Self> {
        let mut topology = Topology::from_file(model)?;
        if ann {
            topology = topology.with_activation(Activation::Relu);
        }
        check_memory(&topology, u, limit)?;
        let map = weights::load(weights_path, &topology)?;
        Self::from_tensors(topology, &map)
    }
}
