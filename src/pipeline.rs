//! The whole pipeline behind one type: a compiled `Plan` (model file +
//! weights -> topology -> network -> synaptic graph) that runs frames.

use std::path::Path;

use crate::data::points::Points;
use crate::detect::decode::HeadDecoder;
use crate::engine::{self, EngineKind, RunOptions, RunResult};
use crate::error::Result;
use crate::graph::SynapticGraph;
use crate::input::{self, VoxelFrame};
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
