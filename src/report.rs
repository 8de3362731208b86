//! The report of a run: the per-layer table printed by `run` and `demo`,
//! and the JSON written by `--report`.

use serde::Serialize;

use crate::detect::decode::Detection;
use crate::engine::{EngineKind, RunResult};
use crate::graph::SynapticGraph;
use crate::ledger::energy::CostTable;
use crate::ledger::estimate::{estimate, Estimate};
use crate::ledger::{OpCounts, OpKind};

/// One layer's exact counts.
#[derive(Debug, Clone, Serialize)]
pub struct LayerRow {
    pub name: String,
    pub neurons: u64,
    pub spikes_in: u64,
    pub spikes_out: u64,
    pub synaptic_ac: u64,
    pub mac: u64,
    pub neuron_updates: u64,
    pub updates_with_input: u64,
    pub updates_without_input: u64,
    pub idle_neurons: u64,
    pub bias_adds: u64,
    /// Spikes out / (neurons x steps); the input layer reports values / neurons.
    pub firing_rate: f64,
    pub energy_j: f64,
    pub per_step: Vec<OpCounts>,
}

/// Summary of one readout map.
#[derive(Debug, Clone, Serialize)]
pub struct MapSummary {
    pub name: String,
    pub channels: usize,
    pub min: f32,
    pub max: f32,
    pub mean: f64,
}

/// Totals of a run.
#[derive(Debug, Clone, Serialize)]
pub struct Totals {
    pub counts: OpCounts,
    pub neuron_updates: u64,
    pub energy_j: f64,
    pub energy_j_per_step: Vec<f64>,
}

/// The ANN (ReLU) counterpart on the same network, one dense pass.
#[derive(Debug, Clone, Serialize)]
pub struct AnnFigures {
    pub dense_mac: u64,
    pub energy_j: f64,
    pub thop_ops: u64,
}

/// Everything `--report` writes.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub model: String,
    pub engine: EngineKind,
    pub steps: usize,
    pub ratio: Option<f64>,
    pub threads: usize,
    pub voxels_per_step: Vec<usize>,
    pub cost_table: CostTable,
    pub layers: Vec<LayerRow>,
    pub totals: Totals,
    pub estimate: Estimate,
    pub ann: AnnFigures,
    pub head: Vec<MapSummary>,
    /// Decoded detections after NMS (score above the head's threshold).
    pub detections: Vec<Detection>,
    pub wall_time_s: f64,
}

impl Report {
    /// Builds the report of a run.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        graph: &SynapticGraph,
        res: &RunResult,
        costs: &CostTable,
        engine: EngineKind,
        ratio: Option<f64>,
        threads: usize,
        wall_time_s: f64,
    ) -> Self {
        let steps = res.ledger.steps;
        let layers: Vec<LayerRow> = res
            .ledger
            .layers
            .iter()
            .map(|l| {
                let c = l.total();
                LayerRow {
                    name: l.name.clone(),
                    neurons: l.neurons,
                    spikes_in: c.get(OpKind::SpikesIn),
                    spikes_out: c.get(OpKind::SpikesOut),
                    synaptic_ac: c.get(OpKind::SynapticAc),
                    mac: c.get(OpKind::Mac),
                    neuron_updates: c.neuron_updates(),
                    updates_with_input: c.get(OpKind::UpdatesWithInput),
                    updates_without_input: c.get(OpKind::UpdatesWithoutInput),
                    idle_neurons: c.get(OpKind::IdleNeurons),
                    bias_adds: c.get(OpKind::BiasAdds),
                    firing_rate: c.get(OpKind::SpikesOut) as f64
                        / (l.neurons as f64 * steps as f64),
                    energy_j: costs.joules(&c),
                    per_step: l.per_step.clone(),
                }
            })
            .collect();
        let total = res.ledger.total();
        let est = estimate(graph, &res.ledger, costs);
        let head = res
            .head
            .maps
            .iter()
            .map(|m| MapSummary {
                name: m.name.clone(),
                channels: m.channels,
                min: m.data.iter().copied().fold(f32::INFINITY, f32::min),
                max: m.data.iter().copied().fold(f32::NEG_INFINITY, f32::max),
                mean: m.data.iter().map(|&v| v as f64).sum::<f64>() / m.data.len().max(1) as f64,
            })
            .collect();
        Report {
            model: graph.name.clone(),
            engine,
            steps,
            ratio,
            threads,
            voxels_per_step: res.voxels_per_step.clone(),
            cost_table: *costs,
            layers,
            totals: Totals {
                counts: total,
                neuron_updates: total.neuron_updates(),
                energy_j: costs.joules(&total),
                energy_j_per_step: (0..steps)
                    .map(|t| costs.joules(&res.ledger.step_total(t)))
                    .collect(),
            },
            ann: AnnFigures {
                dense_mac: est.ann_dense_mac,
                energy_j: est.ann_energy_j,
                thop_ops: est.thop_ann_ops,
            },
            estimate: est,
            head,
            detections: Vec::new(),
            wall_time_s,
        }
    }

    /// The human-readable table.
    pub fn table(&self) -> String {
        use std::fmt::Write;
        let mut s = String::new();
        let ratio = self.ratio.map_or("none".to_string(), |r| format!("{r}"));
        let _ = writeln!(
            s,
            "model {}  engine {:?}  T = {}  BTI ratio {}  voxels per step {:?}  threads {}",
            self.model, self.engine, self.steps, ratio, self.voxels_per_step, self.threads
        );
        let _ = writeln!(
            s,
            "{:<16} {:>11} {:>13} {:>13} {:>7} {:>16} {:>14} {:>13} {:>12}",
            "layer",
            "neurons",
            "events in",
            "spikes out",
            "rate",
            "synaptic AC",
            "MAC",
            "updates",
            "energy mJ"
        );
        for l in &self.layers {
            let _ = writeln!(
                s,
                "{:<16} {:>11} {:>13} {:>13} {:>7.4} {:>16} {:>14} {:>13} {:>12.4}",
                l.name,
                l.neurons,
                l.spikes_in,
                l.spikes_out,
                l.firing_rate,
                l.synaptic_ac,
                l.mac,
                l.neuron_updates,
                l.energy_j * 1e3
            );
        }
        let c = &self.totals.counts;
        let _ = writeln!(
            s,
            "{:<16} {:>11} {:>13} {:>13} {:>7} {:>16} {:>14} {:>13} {:>12.4}",
            "total",
            "",
            c.get(OpKind::SpikesIn),
            c.get(OpKind::SpikesOut),
            "",
            c.get(OpKind::SynapticAc),
            c.get(OpKind::Mac),
            self.totals.neuron_updates,
            self.totals.energy_j * 1e3
        );
        let e = &self.estimate;
        let _ = writeln!(
            s,
            "exact:    {} MAC + {} AC, {} neuron updates, {} idle neurons = {:.6} J/frame (cost table: MAC {} pJ, AC {} pJ, ...)",
            c.get(OpKind::Mac),
            c.get(OpKind::SynapticAc),
            self.totals.neuron_updates,
            c.get(OpKind::IdleNeurons),
            self.totals.energy_j,
            self.cost_table.mac_pj,
            self.cost_table.ac_pj
        );
        let _ = writeln!(
            s,
            "estimate (first layer dense MAC, rate x dense AC): {:.4e} MAC + {:.4e} AC = {:.6} J/frame ({:.4} J as the paper's tables print, x10)",
            e.mac, e.ac, e.energy_j, e.paper_table_energy_j
        );
        let _ = writeln!(
            s,
            "ANN (ReLU), one dense pass: {} MAC = {:.6} J/frame; thop convention {} ops = {:.6} J ({:.4} J x10)",
            e.ann_dense_mac, e.ann_energy_j, e.thop_ann_ops, e.thop_ann_energy_j, e.thop_ann_paper_table_energy_j
        );
        let _ = writeln!(
            s,
            "detections (score > head threshold, after NMS): {}",
            self.detections.len()
        );
        for d in self.detections.iter().take(10) {
            let b = &d.bbox;
            let _ = writeln!(
                s,
                "  {:<13} score {:.3}  x {:7.2} y {:7.2} z {:6.2}  l {:5.2} w {:5.2} h {:5.2}  yaw {:6.3}",
                b.class.kradar_name(),
                d.score,
                b.x,
                b.y,
                b.z,
                b.l,
                b.w,
                b.h,
                b.yaw
            );
        }
        let _ = writeln!(s, "wall time {:.3} s", self.wall_time_s);
        s
    }
}
