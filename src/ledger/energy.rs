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
