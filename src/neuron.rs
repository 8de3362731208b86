//! The neuron models: the LIF neuron of SpikingRTNH (both reset rules) and
//! the ReLU of its ANN counterpart.
//!
//! Shape contract: one neuron per (site, channel). Per time step, with `x` the
//! conv + folded-BN input current (`x = acc + bias`, the sum `acc` taken in
//! the canonical order described in the crate docs):
//!
//! ```text
//! u = decay * u + x
//! s = u > threshold                (strict, as the authors' code)
//! if s: u = 0            (reset = "zero",     authors' code)
//!       u = u - threshold (reset = "subtract", paper eq. 9)
//! ```
//!
//! The authors' code computes `u / V_th > 0.5` with `V_th = 1.0`, which is the
//! same as `u > 0.5`; the model files therefore state `threshold = 0.5`.

use serde::{Deserialize, Serialize};

/// What replaces the ReLU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    /// Leaky integrate-and-fire (the SNN).
    Lif,
    /// ReLU (the ANN, RTNH).
    Relu,
}

/// Reset after a spike.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ResetMode {
    /// Hard reset to 0 (the authors' code).
    Zero,
    /// Soft reset by subtracting the threshold (the paper, eq. 9).
    Subtract,
}

/// Initial membrane potential.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitMode {
    /// u0 = 0: deterministic; never-stimulated neurons of a channel share one
    /// trajectory, which the event engine exploits.
    Zero,
    /// u0 uniform in [0, init_high), seeded per neuron (the authors' code).
    Uniform,
}

/// LIF parameters of a model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LifParams {
    pub decay: f32,
    pub threshold: f32,
    pub reset: ResetMode,
    pub init: InitMode,
    pub init_high: f32,
    pub init_seed: u64,
}

impl LifParams {
    /// One membrane update. Returns whether the neuron fired; `u` holds the
    /// post-reset potential.
    #[inline(always)]
    pub fn step(&self, u: &mut f32, x: f32) -> bool {
        self.step_reset(self.reset, u, x)
    }

    /// `step` with the reset given by the caller, which must pass
    /// `self.reset`: the engine's LIF blocks match the reset once outside
    /// their lane loop, so that the loop body is straight-line code.
    #[inline(always)]
    pub fn step_reset(&self, reset: ResetMode, u: &mut f32, x: f32) -> bool {
        let v = self.decay * *u + x;
        let fired = v > self.threshold;
        let after = match reset {
            ResetMode::Zero => 0.0,
            ResetMode::Subtract => v - self.threshold,
        };
        *u = if fired { after } else { v };
        fired
    }

    /// Initial potential of neuron `index` (site * channels + channel) of
    /// population `pop`. A counter-based hash, so every engine and thread
    /// count draws the same value without sharing a generator.
    pub fn initial(&self, pop: usize, index: usize) -> f32 {
        match self.init {
            InitMode::Zero => 0.0,
            InitMode::Uniform => {
                let h = splitmix64(
                    self.init_seed
                        ^ splitmix64((pop as u64) << 40 ^ index as u64 ^ 0x5bd1_e995_0000_0000),
                );
                // 24 random bits give every representable multiple of 2^-24 in [0, 1).
                let unit = (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32);
                unit * self.init_high
            }
        }
    }
}

/// SplitMix64 finaliser: a fixed, portable bit mixer.
pub fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}
