//! The conventional cost figures, computed beside the exact ledger so that
//! the two can be compared. None of these is a count of work done.
//!
//! * `thop`: the convention of the `thop` library the paper counted with:
//!   a conv costs `output elements x c_in x kernel volume` (for a
//!   ConvTranspose2d this is stride^2 too many), a BatchNorm 4 ops per
//!   element, padding included.
//! * The paper's SNN estimate (SpikingJelly-style): MAC = the first layer
//!   (and its BatchNorm) by the thop rule over the whole dense grid, every
//!   step; AC = for each later layer and step, the firing rate of its input
//!   population times the layer's thop ops.
//! * `ann_dense_mac`: the exact MAC count of one dense ReLU pass of the same
//!   network: every in-range synapse (padding excluded), enumerated from the
//!   graph's tables.
//!
//! The paper's tables print 10x the product of their op counts and the
//! per-op energies (docs/model.md); `paper_table_energy_j` reproduces that.

use serde::Serialize;

use super::energy::CostTable;
use super::{Ledger, OpKind};
use crate::graph::SynapticGraph;

/// Conventional figures of one layer.
#[derive(Debug, Clone, Serialize)]
pub struct LayerEstimate {
    pub name: String,
    /// thop ops of one step (convs only).
    pub thop_ops: u64,
    /// thop ops of the folded BatchNorm, one step.
    pub thop_bn_ops: u64,
    /// In-range synapses of one dense step.
    pub dense_synapses: u64,
    /// Estimated MACs of the run (first layer only).
    pub est_mac: f64,
    /// Estimated ACs of the run (rate x dense ops).
    pub est_ac: f64,
}

/// Conventional figures of a run.
#[derive(Debug, Clone, Serialize)]
pub struct Estimate {
    pub layers: Vec<LayerEstimate>,
    pub mac: f64,
    pub ac: f64,
    pub energy_j: f64,
    pub paper_table_energy_j: f64,
    pub ann_dense_mac: u64,
    pub ann_energy_j: f64,
    pub thop_ann_ops: u64,
    pub thop_ann_energy_j: f64,
    pub thop_ann_paper_table_energy_j: f64,
}

/// Computes the conventional figures of a run from its graph and ledger.
pub fn estimate(graph: &SynapticGraph, ledger: &Ledger, costs: &CostTable) -> Estimate {
    let steps = ledger.steps;
    let mut layers = Vec::new();
    let (mut mac, mut ac) = (0.0, 0.0);
    let (mut ann, mut thop_all) = (0u64, 0u64);
    for pop in graph.pops.iter().skip(1) {
        let out_elems = pop.neurons() as u64;
        let mut thop = 0u64;
        let mut dense = 0u64;
        let mut est_ac = 0.0;
        let mut est_mac = 0.0;
        let bn = if pop.bn { 4 * out_elems } else { 0 };
        for &j in &pop.incoming {
            let pr = &graph.projs[j];
            let ops = crate::ops::thop_ops(out_elems, pr.c_in, &pr.kernel);
            thop += ops;
            dense += pr.synapses();
            if pr.src == 0 {
                est_mac += (steps as u64 * ops) as f64;
            } else {
                let src = &graph.pops[pr.src];
                for t in 0..steps {
                    let rate = ledger.layers[pr.src].per_step[t].get(OpKind::SpikesOut) as f64
                        / src.neurons() as f64;
                    est_ac += rate * ops as f64;
                }
            }
        }
        if pop.incoming.iter().any(|&j| graph.projs[j].src == 0) {
            est_mac += (steps as u64 * bn) as f64;
        }
        mac += est_mac;
        ac += est_ac;
        ann += dense;
        thop_all += thop + bn;
        layers.push(LayerEstimate {
            name: pop.name.clone(),
            thop_ops: thop,
            thop_bn_ops: bn,
            dense_synapses: dense,
            est_mac,
            est_ac,
        });
    }
    let pj = 1e-12;
    let energy_j = (mac * costs.mac_pj + ac * costs.ac_pj) * pj;
    Estimate {
        layers,
        mac,
        ac,
        energy_j,
        paper_table_energy_j: 10.0 * energy_j,
        ann_dense_mac: ann,
        ann_energy_j: ann as f64 * costs.mac_pj * pj,
        thop_ann_ops: thop_all,
        thop_ann_energy_j: thop_all as f64 * costs.mac_pj * pj,
        thop_ann_paper_table_energy_j: 10.0 * thop_all as f64 * costs.mac_pj * pj,
    }
}
