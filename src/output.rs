//! Real-valued outputs of the readout (non-spiking) layers of a run.
//!
//! Shape contract: every map covers the head's BEV grid of `y` x `x` cells and
//! stores its values channels-last, `data[(iy * x + ix) * channels + c]`, with
//! `c` the PyTorch output channel of the 1x1 conv. Values are the mean over
//! the T time steps of each step's output (the authors' code averages).

use serde::{Deserialize, Serialize};

/// One readout layer's output map.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReadoutMap {
    pub name: String,
    pub channels: usize,
    pub data: Vec<f32>,
}

/// All readout maps of a run on one frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HeadOutput {
    /// BEV rows (Y).
    pub y: usize,
    /// BEV columns (X).
    pub x: usize,
    pub maps: Vec<ReadoutMap>,
}

impl HeadOutput {
    /// The map of the readout layer called `name`.
    pub fn map(&self, name: &str) -> Option<&ReadoutMap> {
        self.maps.iter().find(|m| m.name == name)
    }
}
