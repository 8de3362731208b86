//! Prices per counted op, read from TOML. The default is the paper's 45 nm
//! CMOS model (Horowitz, ISSCC 2014): MAC 4.6 pJ, AC 0.9 pJ, nothing else.
//!
//! Format: a `[energy]` table of picojoules per op, every key optional:
//! `mac_pj`, `ac_pj`, `update_with_input_pj`, `update_without_input_pj`,
//! `idle_neuron_pj`, `bias_add_pj`, `spike_out_pj`, and the memory reads
//! `weight_read_pj` (one per MAC or AC: each reads one weight) and
//! `membrane_access_pj` (one per computed neuron update). Unknown keys are
//! errors, and so is a price that is not a finite number >= 0 (the error
//! names the file and the key).

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{OpCounts, OpKind};
use crate::error::{Error, Result};

/// Picojoules per op.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct CostTable {
    pub mac_pj: f64,
    pub ac_pj: f64,
    pub update_with_input_pj: f64,
    pub update_without_input_pj: f64,
    pub idle_neuron_pj: f64,
    pub bias_add_pj: f64,
    pub spike_out_pj: f64,
    pub weight_read_pj: f64,
    pub membrane_access_pj: f64,
}

impl Default for CostTable {
    fn default() -> Self {
        CostTable::horowitz_45nm()
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct CostFile {
    energy: CostTable,
}

impl CostTable {
    /// The paper's model: MAC 4.6 pJ, AC 0.9 pJ.
    pub fn horowitz_45nm() -> Self {
        CostTable {
            mac_pj: 4.6,
            ac_pj: 0.9,
            update_with_input_pj: 0.0,
            update_without_input_pj: 0.0,
            idle_neuron_pj: 0.0,
            bias_add_pj: 0.0,
            spike_out_pj: 0.0,
            weight_read_pj: 0.0,
            membrane_access_pj: 0.0,
        }
    }

    /// Reads a cost table file (`[energy]` table).
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = crate::io::read_text(path)?;
        Self::from_toml(&text, path)
    }

    /// Parses cost-table text; `path` names it in errors.
    pub fn from_toml(text: &str, path: &Path) -> Result<Self> {
        let f: CostFile = toml::from_str(text).map_err(|e| Error::format(path, e.to_string()))?;
        f.energy.validate(path)?;
        Ok(f.energy)
    }

    /// Every price with its key, in file order.
    pub fn entries(&self) -> [(&'static str, f64); 9] {
        [
            ("mac_pj", self.mac_pj),
            ("ac_pj", self.ac_pj),
            ("update_with_input_pj", self.update_with_input_pj),
            ("update_without_input_pj", self.update_without_input_pj),
            ("idle_neuron_pj", self.idle_neuron_pj),
            ("bias_add_pj", self.bias_add_pj),
            ("spike_out_pj", self.spike_out_pj),
            ("weight_read_pj", self.weight_read_pj),
            ("membrane_access_pj", self.membrane_access_pj),
        ]
    }

    /// Refuses NaN, infinite and negative prices; `path` names the table.
    pub fn validate(&self, path: &Path) -> Result<()> {
        for (key, v) in self.entries() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(Error::format(
                    path,
                    format!("[energy] {key} = {v}: a price must be a finite number >= 0 pJ"),
                ));
            }
        }
        Ok(())
    }

    /// Joules of a set of counts.
    pub fn joules(&self, c: &OpCounts) -> f64 {
        let g = |k| c.get(k) as f64;
        let pj = self.mac_pj * g(OpKind::Mac)
            + self.ac_pj * g(OpKind::SynapticAc)
            + self.update_with_input_pj * g(OpKind::UpdatesWithInput)
            + self.update_without_input_pj * g(OpKind::UpdatesWithoutInput)
            + self.idle_neuron_pj * g(OpKind::IdleNeurons)
            + self.bias_add_pj * g(OpKind::BiasAdds)
            + self.spike_out_pj * g(OpKind::SpikesOut)
            + self.weight_read_pj * (g(OpKind::Mac) + g(OpKind::SynapticAc))
            + self.membrane_access_pj * c.neuron_updates() as f64;
        pj * 1e-12
    }
}

/// One priced quantity of an energy breakdown.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EnergyItem {
    /// The cost-table key's quantity: `mac`, `synaptic_ac`, ...,
    /// `weight_reads`, `membrane_accesses`.
    pub kind: &'static str,
    /// How many (a count, or an estimate's real number).
    pub ops: f64,
    pub pj_per_op: f64,
    pub joules: f64,
}

/// Op counts as reals, indexed by `OpKind as usize`.
pub fn counts_f64(c: &OpCounts) -> [f64; 8] {
    let mut v = [0.0; 8];
    for k in OpKind::ALL {
        v[k as usize] = c.get(k) as f64;
    }
    v
}

impl CostTable {
    /// The energy by op kind of a set of counts: one item per priced
    /// quantity, in the order of the table's keys. The items sum to
    /// `joules(c)` (up to rounding).
    pub fn breakdown(&self, c: &OpCounts) -> Vec<EnergyItem> {
        self.breakdown_f64(&counts_f64(c))
    }

    /// `breakdown` of real-valued counts (an estimate), indexed by
    /// `OpKind as usize`.
    pub fn breakdown_f64(&self, c: &[f64; 8]) -> Vec<EnergyItem> {
        let g = |k: OpKind| c[k as usize];
        let item = |kind, ops: f64, pj: f64| EnergyItem {
            kind,
            ops,
            pj_per_op: pj,
            joules: ops * pj * 1e-12,
        };
        vec![
            item("mac", g(OpKind::Mac), self.mac_pj),
            item("synaptic_ac", g(OpKind::SynapticAc), self.ac_pj),
            item(
                "updates_with_input",
                g(OpKind::UpdatesWithInput),
                self.update_with_input_pj,
            ),
            item(
                "updates_without_input",
                g(OpKind::UpdatesWithoutInput),
                self.update_without_input_pj,
            ),
            item("idle_neurons", g(OpKind::IdleNeurons), self.idle_neuron_pj),
            item("bias_adds", g(OpKind::BiasAdds), self.bias_add_pj),
            item("spikes_out", g(OpKind::SpikesOut), self.spike_out_pj),
            item(
                "weight_reads",
                g(OpKind::Mac) + g(OpKind::SynapticAc),
                self.weight_read_pj,
            ),
            item(
                "membrane_accesses",
                g(OpKind::UpdatesWithInput) + g(OpKind::UpdatesWithoutInput),
                self.membrane_access_pj,
            ),
        ]
    }

    /// Joules of real-valued counts (an estimate), by the same prices as
    /// `joules`.
    pub fn joules_f64(&self, c: &[f64; 8]) -> f64 {
        self.breakdown_f64(c).iter().map(|i| i.joules).sum()
    }
}
