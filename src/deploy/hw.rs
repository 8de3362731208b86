//! Hardware description files (`models/hw/*.toml`): the chip mesh, per-core
//! limits, numeric formats and the energy and latency of every event kind.
//!
//! Contract: every section and key is required unless marked optional below;
//! unknown keys are errors (`deny_unknown_fields`), and impossible values
//! (zero cores, negative energies, a barrier table that is not ascending...)
//! are errors that name the file and the key. Energies are picojoules and
//! latencies nanoseconds per event. One cost model serves every file: a
//! mapped neuron pays `neuron_access` every step, plus `neuron_update_active`
//! when it counts as updated (potential non-zero before the step, input
//! arrived, or non-zero bias) or `neuron_update_inactive` otherwise, plus
//! `spike` when it fires; each stored synapse reached by a spike pays
//! `synaptic_op`; each message pays `message_out` at its source core and
//! `message_in` at its destination; each hop pays its direction's cost and
//! each chip-to-chip crossing `chip_hop`. Davies 2018 and SANA-FE's preset
//! are two sets of prices in this one model (see docs/deployment.md).

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

/// A whole hardware file.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Hardware {
    pub name: String,
    /// Where the figures come from (free text, printed in reports).
    pub source: String,
    pub mesh: Mesh,
    pub core: CoreLimits,
    pub format: Formats,
    pub energy: EventCosts,
    pub latency: EventCosts,
    pub barrier: Barrier,
}

/// Tiles, cores and chips.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Mesh {
    /// Tiles per chip along x and y; tile `i` sits at `x = i / tiles_y`,
    /// `y = i % tiles_y` (SANA-FE's numbering).
    pub tiles_x: usize,
    pub tiles_y: usize,
    pub cores_per_tile: usize,
    /// Chips on a board, arranged as a `chips_x` x `chips_y` mesh; chip `c`
    /// sits at `x = c / chips_y`, `y = c % chips_y`.
    pub chips_x: usize,
    pub chips_y: usize,
}

impl Mesh {
    pub fn tiles_per_chip(&self) -> usize {
        self.tiles_x * self.tiles_y
    }
    pub fn cores_per_chip(&self) -> usize {
        self.tiles_per_chip() * self.cores_per_tile
    }
    pub fn chips(&self) -> usize {
        self.chips_x * self.chips_y
    }
}

/// What one core can hold.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CoreLimits {
    pub neurons: usize,
    pub input_axons: usize,
    pub output_axons: usize,
    /// Output-axon slots one population axon uses (2 on Loihi 1).
    pub population_axon_slots: usize,
    pub synapse_memory_bits: u64,
    /// Memory word: every synapse block is rounded up to whole words.
    pub synapse_word_bits: u64,
    /// Most synapses in one block.
    pub synapses_per_block: usize,
    /// Fixed bits per block (header).
    pub block_header_bits: u64,
    pub weight_bits: u32,
    pub delay_bits: u32,
    pub tag_bits: u32,
    /// Index bits of a sparse or population synapse: enough for the
    /// compartments of a core, clamped to this range.
    pub index_bits_min: u32,
    pub index_bits_max: u32,
    /// With shared (population-axon) weights, the compartment base offset
    /// reaches this far, so the shared list is stored once per window.
    pub compartment_window: usize,
    pub decay_profiles: usize,
    pub threshold_profiles: usize,
    pub synapse_formats: usize,
}

/// Fixed-point formats of the neuron.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Formats {
    /// Signed bits of the synaptic current u (wraps on overflow).
    pub current_bits: u32,
    /// Signed bits of the membrane voltage v (saturates).
    pub voltage_bits: u32,
    /// Bits of du and dv (decay = d / 2^decay_bits).
    pub decay_bits: u32,
    pub threshold_mantissa_bits: u32,
    /// The threshold compare is `v > vth << threshold_shift`; so is the
    /// current input `a_in << threshold_shift`.
    pub threshold_shift: u32,
    /// Signed bias mantissa bits, and the largest bias exponent.
    pub bias_mantissa_bits: u32,
    pub bias_exponent_max: u32,
    pub weight_exponent_min: i32,
    pub weight_exponent_max: i32,
}

/// Picojoules (in `[energy]`) or nanoseconds (in `[latency]`) per event.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct EventCosts {
    pub neuron_access: f64,
    pub neuron_update_active: f64,
    pub neuron_update_inactive: f64,
    pub spike: f64,
    pub synaptic_op: f64,
    pub message_out: f64,
    pub message_in: f64,
    pub hop_ew: f64,
    pub hop_ns: f64,
    pub chip_hop: f64,
}

/// How the step-ending barrier's time depends on the tiles in use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BarrierRule {
    /// The value of the last row whose tile count is <= the tiles in use.
    Step,
    /// Linear interpolation between rows (clamped at the ends).
    Linear,
}

/// Time-step synchronisation.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Barrier {
    pub rule: BarrierRule,
    /// Rows `[tiles, ns]`, tiles ascending, the first row at 1 tile.
    pub table: Vec<[f64; 2]>,
    /// Extra time per chip beyond the first (chip-to-chip synchronisation).
    pub per_extra_chip_ns: f64,
}

impl Barrier {
    /// Barrier time (ns) with `tiles` tiles in use on `chips` chips.
    pub fn ns(&self, tiles: usize, chips: usize) -> f64 {
        let t = tiles as f64;
        let base = match self.rule {
            BarrierRule::Step => self
                .table
                .iter()
                .rev()
                .find(|r| r[0] <= t)
                .map_or(self.table[0][1], |r| r[1]),
            BarrierRule::Linear => {
                let last = self.table[self.table.len() - 1];
                if t <= self.table[0][0] {
                    self.table[0][1]
                } else if t >= last[0] {
                    last[1]
                } else {
                    let i = self.table.iter().position(|r| r[0] > t).unwrap_or(1);
                    let (a, b) = (self.table[i - 1], self.table[i]);
                    a[1] + (b[1] - a[1]) * (t - a[0]) / (b[0] - a[0])
                }
            }
        };
        base + self.per_extra_chip_ns * chips.saturating_sub(1) as f64
    }
}

impl Hardware {
    /// Reads and validates a hardware file.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        Self::from_str_at(&text, path)
    }

    /// Parses and validates hardware TOML; `path` names it in errors.
    pub fn from_str_at(text: &str, path: &Path) -> Result<Self> {
        let hw: Hardware = toml::from_str(text).map_err(|e| Error::format(path, e.to_string()))?;
        hw.validate(path)?;
        Ok(hw)
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |key: &str, msg: String| {
            Error::format(PathBuf::from(path), format!("key `{key}`: {msg}"))
        };
        let positive = [
            ("mesh.tiles_x", self.mesh.tiles_x),
            ("mesh.tiles_y", self.mesh.tiles_y),
            ("mesh.cores_per_tile", self.mesh.cores_per_tile),
            ("mesh.chips_x", self.mesh.chips_x),
            ("mesh.chips_y", self.mesh.chips_y),
            ("core.neurons", self.core.neurons),
            ("core.input_axons", self.core.input_axons),
            ("core.output_axons", self.core.output_axons),
            (
                "core.population_axon_slots",
                self.core.population_axon_slots,
            ),
            ("core.synapses_per_block", self.core.synapses_per_block),
            ("core.compartment_window", self.core.compartment_window),
            ("core.decay_profiles", self.core.decay_profiles),
            ("core.threshold_profiles", self.core.threshold_profiles),
            ("core.synapse_formats", self.core.synapse_formats),
        ];
        for (k, v) in positive {
            if v == 0 {
                return Err(bad(k, "must be at least 1".into()));
            }
        }
        if self.core.synapse_word_bits == 0
            || self.core.synapse_memory_bits < self.core.synapse_word_bits
        {
            return Err(bad(
                "core.synapse_memory_bits",
                format!(
                    "{} bits cannot hold one {}-bit word",
                    self.core.synapse_memory_bits, self.core.synapse_word_bits
                ),
            ));
        }
        if !(1..=16).contains(&self.core.weight_bits) {
            return Err(bad(
                "core.weight_bits",
                format!("{} is not in 1..=16", self.core.weight_bits),
            ));
        }
        if self.core.index_bits_min > self.core.index_bits_max || self.core.index_bits_max > 32 {
            return Err(bad(
                "core.index_bits_min",
                format!(
                    "range {}..={} is empty or wider than 32 bits",
                    self.core.index_bits_min, self.core.index_bits_max
                ),
            ));
        }
        let f = &self.format;
        for (k, v) in [
            ("format.current_bits", f.current_bits),
            ("format.voltage_bits", f.voltage_bits),
        ] {
            if !(8..=31).contains(&v) {
                return Err(bad(k, format!("{v} is not in 8..=31")));
            }
        }
        if !(1..=20).contains(&f.decay_bits) {
            return Err(bad(
                "format.decay_bits",
                format!("{} is not in 1..=20", f.decay_bits),
            ));
        }
        if !(1..=30).contains(&f.threshold_mantissa_bits) || f.threshold_shift > 16 {
            return Err(bad(
                "format.threshold_mantissa_bits",
                format!(
                    "mantissa {} bits (1..=30) with shift {} (0..=16) is impossible",
                    f.threshold_mantissa_bits, f.threshold_shift
                ),
            ));
        }
        if !(2..=24).contains(&f.bias_mantissa_bits) || f.bias_exponent_max > 16 {
            return Err(bad(
                "format.bias_mantissa_bits",
                format!(
                    "bias mantissa {} bits (2..=24) with exponent up to {} (<= 16) is impossible",
                    f.bias_mantissa_bits, f.bias_exponent_max
                ),
            ));
        }
        if f.weight_exponent_min > f.weight_exponent_max
            || f.weight_exponent_min < -16
            || f.weight_exponent_max > 16
        {
            return Err(bad(
                "format.weight_exponent_min",
                format!(
                    "range {}..={} is empty or outside -16..=16",
                    f.weight_exponent_min, f.weight_exponent_max
                ),
            ));
        }
        for (section, c) in [("energy", &self.energy), ("latency", &self.latency)] {
            for (k, v) in c.named() {
                if !v.is_finite() || v < 0.0 {
                    return Err(bad(
                        &format!("{section}.{k}"),
                        format!("{v} must be finite and >= 0"),
                    ));
                }
            }
        }
        let t = &self.barrier.table;
        if t.is_empty() || t[0][0] != 1.0 {
            return Err(bad(
                "barrier.table",
                "needs rows [tiles, ns] starting at 1 tile".into(),
            ));
        }
        for (i, r) in t.iter().enumerate() {
            if !r[1].is_finite() || r[1] < 0.0 || (i > 0 && r[0] <= t[i - 1][0]) {
                return Err(bad(
                    "barrier.table",
                    format!(
                        "row {} {:?}: tiles must ascend and ns be finite and >= 0",
                        i + 1,
                        r
                    ),
                ));
            }
        }
        if !self.barrier.per_extra_chip_ns.is_finite() || self.barrier.per_extra_chip_ns < 0.0 {
            return Err(bad(
                "barrier.per_extra_chip_ns",
                "must be finite and >= 0".into(),
            ));
        }
        Ok(())
    }
}

impl EventCosts {
    /// Every field with its key.
    pub fn named(&self) -> [(&'static str, f64); 10] {
        [
            ("neuron_access", self.neuron_access),
            ("neuron_update_active", self.neuron_update_active),
            ("neuron_update_inactive", self.neuron_update_inactive),
            ("spike", self.spike),
            ("synaptic_op", self.synaptic_op),
            ("message_out", self.message_out),
            ("message_in", self.message_in),
            ("hop_ew", self.hop_ew),
            ("hop_ns", self.hop_ns),
            ("chip_hop", self.chip_hop),
        ]
    }
}
