//! One frame deployed: the float run (which also computes the host layers),
//! the fixed-point chip run, energy, latency and fidelity.
//!
//! Contract: `Deployment::new` fixes the roles (`host`), quantises the
//! on-chip layers (`quant`), maps sources and on-chip layers (`mapping`)
//! and prepares the chip run's weight forms (`sim::Prepared`) once per
//! network; `Deployment::run` runs one frame's voxel inputs (the chip state
//! is kept in the `Prepared` for the next frame; results do not depend on
//! it). A frame is the chip run (`chip_run`, driven by the host sources'
//! spikes) and then `finish` (prices, per layer, fidelity), which refuses a
//! chip run whose sources are not the float run's; the sources come from
//! the float run itself (`run_after`) or, so that the chip run can go
//! beside the float run, from a float run of the graph's prefix up to the
//! last source (`source_spikes`), whose spikes are the same. Chip
//! energy per step is the step's counts priced by the hardware file; host
//! energy is the host layers' float ledger plus the readouts' accumulations,
//! priced by the host cost table. Latency per frame is the sum of the chip
//! steps' latencies (the host is assumed to overlap with the chip). Fidelity
//! compares, per on-chip layer, the fixed-point spikes of float step `t`
//! (chip step `t + depth`) with the float engine's: identical spikes over
//! the union of both. Both runs keep their spikes for it as `SpikeSet`s, a
//! bit a neuron.

use std::collections::BTreeMap;
use std::sync::Arc;

use serde::Serialize;

use super::hw::{EventCosts, Hardware};
use super::mapping::Mapping;
use super::placement::Placement;
use super::quant::{self, QuantOptions, Quantized};
use super::sim::{self, Role, SimOptions, SimResult, Source};
use super::timing::{self, TimingModel};
use crate::engine::{self, EngineKind, RunOptions, RunResult, SpikeSet};
use crate::error::Result;
use crate::graph::SynapticGraph;
use crate::input::VoxelFrame;
use crate::ledger::energy::CostTable;

/// Settings of a deployment.
#[derive(Debug, Clone)]
pub struct DeployConfig {
    pub hw: Hardware,
    /// Layers run on the host (empty: the layers fed by the voxel grid).
    pub host_layers: Vec<String>,
    /// Convolutional weight sharing through population axons.
    pub sharing: bool,
    /// How blocks are placed on cores.
    pub placement: Placement,
    pub quant: QuantOptions,
    pub timing: TimingModel,
    pub threads: usize,
    /// Prices of the host's work.
    pub host_costs: CostTable,
}

impl DeployConfig {
    /// The defaults of a deployment on `hw`: conv0_0 and the heads on the
    /// host priced at 45 nm, convolutional weight sharing, netx weight
    /// exponents for every layer, the chip's own weight rounding.
    pub fn new(hw: Hardware, timing: TimingModel, threads: usize) -> Self {
        DeployConfig {
            hw,
            host_layers: Vec::new(),
            sharing: true,
            placement: Placement::MinHops,
            quant: QuantOptions {
                default: Some(quant::ScaleRule::Netx),
                per_layer: Vec::new(),
                lava_truncation: false,
            },
            timing,
            threads,
            host_costs: CostTable::horowitz_45nm(),
        }
    }

    /// Every setting that changes a deployment's result, except the hardware
    /// file (which callers key by its content) and the thread count (which
    /// changes nothing): what stored deployment results are keyed by.
    pub fn result_key(&self) -> String {
        format!(
            "{:?}",
            (
                &self.host_layers,
                self.sharing,
                self.placement,
                &self.quant,
                self.timing,
                &self.host_costs,
            )
        )
    }
}

/// A network prepared for one hardware.
#[derive(Debug, Clone)]
pub struct Deployment {
    pub cfg: DeployConfig,
    pub roles: Vec<Role>,
    pub quant: Quantized,
    pub mapping: Mapping,
    /// The chip run's per-network preparation (weight forms, stored-synapse
    /// counts), built once here rather than per frame.
    pub prepared: Arc<sim::Prepared>,
}

/// One chip step of the report.
#[derive(Debug, Clone, Serialize)]
pub struct StepReport {
    pub energy_j: f64,
    /// Joules of this step by event kind (`EventCosts` keys).
    pub energy_by_kind: BTreeMap<String, f64>,
    pub latency_s: f64,
    pub latency_simple_s: f64,
    pub synaptic_ops: u64,
    pub neuron_updates_active: u64,
    pub neuron_updates_inactive: u64,
    pub spikes: u64,
    pub source_spikes: u64,
    pub messages: u64,
    pub hops: u64,
    pub chip_hops: u64,
    /// The layer of the slowest core.
    pub critical_layer: String,
}

/// Totals of a frame.
#[derive(Debug, Clone, Serialize)]
pub struct Totals {
    pub energy_j: f64,
    pub chip_energy_j: f64,
    pub host_energy_j: f64,
    pub latency_s: f64,
    pub frames_per_s: f64,
    pub energy_by_kind: BTreeMap<String, f64>,
    pub chip_steps: usize,
    pub current_wraps: u64,
    pub voltage_saturations: u64,
}

/// Per on-chip (or source) layer.
#[derive(Debug, Clone, Serialize)]
pub struct LayerRun {
    pub layer: String,
    pub role: Role,
    pub depth: usize,
    pub cores: usize,
    pub binding_limit: String,
    /// Synaptic ops on its cores (into the layer).
    pub synaptic_ops: u64,
    /// Messages and hops out of its cores.
    pub messages: u64,
    pub hops: u64,
    pub energy_j: f64,
    /// Share of the frame's latency in steps where one of its cores was the slowest.
    pub latency_share: f64,
}

/// Fixed point against float, per layer.
#[derive(Debug, Clone, Serialize)]
pub struct LayerFidelity {
    pub layer: String,
    pub float_spikes: u64,
    pub fixed_spikes: u64,
    /// |float and fixed| / |float or fixed| (1 when neither spikes).
    pub identical_share: f64,
}

/// Fidelity of a frame.
#[derive(Debug, Clone, Serialize)]
pub struct Fidelity {
    pub layers: Vec<LayerFidelity>,
    pub max_head_abs_diff: f64,
}

/// A frame's deployment run.
#[derive(Debug, Clone)]
pub struct FrameRun {
    pub float: RunResult,
    pub sim: SimResult,
    pub steps: Vec<StepReport>,
    pub totals: Totals,
    pub layers: Vec<LayerRun>,
    pub fidelity: Fidelity,
}

/// The float event engine's run of `inputs` that a deployment compares
/// against, its spikes recorded as sets (`SpikeSet`: the fidelity compares
/// them, and the host sources' spikes are read back from them).
pub fn float_run(g: &SynapticGraph, inputs: &[VoxelFrame], threads: usize) -> Result<RunResult> {
    engine::run(
        g,
        inputs,
        EngineKind::Event,
        RunOptions {
            threads,
            record_spike_sets: true,
            ..RunOptions::default()
        },
    )
}

/// One frame deployed as `spikingrtnh deploy` runs it: the deployment of
/// `g` under `cfg`, its chip run of `inputs` and the float run they are
/// compared with, and the seconds from the call until the mapping was done.
///
/// The float run does not depend on the deployment, so it runs on its own
/// thread beside the quantisation and mapping, and then beside the chip
/// run, which needs only the host sources' spikes (`source_spikes`):
/// neither leaves a core idle in its serial parts. The deployment's error,
/// if any, comes first, then the chip run's, then the float run's.
pub fn deploy_frame(
    g: &SynapticGraph,
    cfg: DeployConfig,
    inputs: &[VoxelFrame],
    threads: usize,
) -> Result<(Deployment, f64, FrameRun)> {
    let t0 = std::time::Instant::now();
    let (dep, float, chip) = std::thread::scope(|s| {
        let float = s.spawn(|| float_run(g, inputs, threads));
        let dep = Deployment::new(g, cfg).map(|d| (d, t0.elapsed().as_secs_f64()));
        let chip = dep.as_ref().ok().map(|(d, _)| {
            // The chip run's state, allocated with its pages written while
            // the float run still runs (else the chip run faults them in).
            d.warm(g);
            d.source_spikes(g, inputs, threads)
                .and_then(|src| d.chip_run(g, inputs.len(), &src))
        });
        // A panic of the float run (a bug, never user data) goes on as itself.
        let float = float
            .join()
            .unwrap_or_else(|e| std::panic::resume_unwind(e));
        (dep, float, chip)
    });
    let (dep, t_map) = dep?;
    let chip = chip.expect("a deployment")?;
    let run = dep.finish(g, inputs, float?, chip)?;
    Ok((dep, t_map, run))
}

impl Deployment {
    /// Roles, quantisation and mapping of `g`.
    pub fn new(g: &SynapticGraph, cfg: DeployConfig) -> Result<Self> {
        let roles = super::host::roles(g, &cfg.host_layers)?;
        let on_chip: Vec<bool> = roles.iter().map(|r| *r == Role::Chip).collect();
        let quant = quant::quantize(g, &cfg.hw, &on_chip, &cfg.quant)?;
        let mapped: Vec<bool> = roles
            .iter()
            .map(|r| matches!(r, Role::Chip | Role::Source))
            .collect();
        let mapping = Mapping::auto(g, &cfg.hw, &mapped, cfg.sharing, cfg.placement, cfg.threads)?;
        let prepared = Arc::new(sim::Prepared::new(g, &quant, &mapping, &roles));
        Ok(Deployment {
            cfg,
            roles,
            quant,
            mapping,
            prepared,
        })
    }

    /// Core -> population of its first block.
    fn core_pop(&self) -> Vec<usize> {
        let mut cp = vec![usize::MAX; self.mapping.cores.len()];
        for (p, m) in self.mapping.pops.iter().enumerate() {
            if let Some(m) = m {
                for b in 0..m.blocks() {
                    let c = self.mapping.block_core[m.first_block + b];
                    if cp[c] == usize::MAX {
                        cp[c] = p;
                    }
                }
            }
        }
        cp
    }

    /// Runs one frame.
    pub fn run(&self, g: &SynapticGraph, inputs: &[VoxelFrame]) -> Result<FrameRun> {
        let float = float_run(g, inputs, self.cfg.threads)?;
        self.run_after(g, inputs, float)
    }

    /// Runs one frame whose float run (`float_run` of the same `g`, `inputs`)
    /// is `float`. It does not depend on the deployment, so a caller may run
    /// it beside `Deployment::new`.
    pub fn run_after(
        &self,
        g: &SynapticGraph,
        inputs: &[VoxelFrame],
        float: RunResult,
    ) -> Result<FrameRun> {
        let sources = self.sources_of(&float);
        let r = self.chip_run(g, inputs.len(), &sources)?;
        self.finish(g, inputs, float, r)
    }

    /// The host sources' spikes of `float` (a `float_run`), as the chip run
    /// takes them.
    pub fn sources_of(&self, float: &RunResult) -> Vec<Source> {
        let sets = float.spike_sets.as_ref().expect("recorded");
        (0..self.roles.len())
            .filter(|&p| self.roles[p] == Role::Source)
            .map(|p| Source {
                pop: p,
                spikes: sets[p].iter().map(SpikeSet::to_packed).collect(),
            })
            .collect()
    }

    /// The host sources' spikes of `inputs` without the whole float run: a
    /// float run of the graph's prefix up to the last source population
    /// (`SynapticGraph::prefix`), whose spikes are the whole run's. So the
    /// chip run can start while the whole float run (for fidelity) goes on;
    /// `finish` checks that they agree.
    pub fn source_spikes(
        &self,
        g: &SynapticGraph,
        inputs: &[VoxelFrame],
        threads: usize,
    ) -> Result<Vec<Source>> {
        let Some(last) = (0..g.pops.len()).rfind(|&p| self.roles[p] == Role::Source) else {
            return Ok(Vec::new());
        };
        let prefix = g.prefix(last + 1).expect("a population's prefix");
        let lists = RunOptions {
            threads,
            record_spikes: true,
            ..RunOptions::default()
        };
        let mut r = engine::run(&prefix, inputs, EngineKind::Event, lists)?;
        let mut rec = r.spikes.take().expect("recorded");
        Ok((0..=last)
            .filter(|&p| self.roles[p] == Role::Source)
            .map(|p| Source {
                pop: p,
                spikes: std::mem::take(&mut rec.per_pop[p]),
            })
            .collect())
    }

    /// The options of the chip run of a frame.
    fn sim_options(&self) -> SimOptions {
        SimOptions {
            threads: self.cfg.threads,
            chip_steps: None,
            record_spike_sets: true,
            detailed_latency: self.cfg.timing == TimingModel::Detailed,
            ..SimOptions::default()
        }
    }

    /// Allocates the next chip run's state now, its pages written
    /// (`sim::Prepared::warm`), so that a caller can do it beside other work.
    pub fn warm(&self, g: &SynapticGraph) {
        self.prepared.warm(g, &self.roles, &self.sim_options());
    }

    /// The fixed-point chip run of one frame of `float_steps` steps, driven
    /// by the sources' spikes.
    pub fn chip_run(
        &self,
        g: &SynapticGraph,
        float_steps: usize,
        sources: &[Source],
    ) -> Result<SimResult> {
        sim::run_prepared(
            g,
            &self.cfg.hw,
            &self.quant,
            &self.mapping,
            &self.roles,
            sources,
            float_steps,
            self.sim_options(),
            &self.prepared,
        )
    }

    /// Energy, latency, per-layer figures and fidelity of the chip run `r`
    /// of `inputs`, whose float run is `float`. An error if the spikes that
    /// drove the chip are not the float run's own source spikes.
    pub fn finish(
        &self,
        g: &SynapticGraph,
        inputs: &[VoxelFrame],
        float: RunResult,
        r: SimResult,
    ) -> Result<FrameRun> {
        let hw = &self.cfg.hw;
        let detailed = self.cfg.timing == TimingModel::Detailed;
        let rec = float.spike_sets.as_ref().expect("recorded");
        let driven = r.spike_sets.as_ref().expect("recorded");
        for p in (0..g.pops.len()).filter(|&p| self.roles[p] == Role::Source) {
            if (0..inputs.len()).any(|t| driven[p].get(t) != rec[p].get(t)) {
                return Err(crate::error::Error::Config(format!(
                    "the chip run was driven by spikes of `{}` other than the float run's",
                    g.pops[p].name
                )));
            }
        }
        let core_pop = self.core_pop();
        let names: Vec<&str> = EventCosts::named(&hw.energy).map(|x| x.0).to_vec();
        let mut by_kind: BTreeMap<String, f64> =
            names.iter().map(|n| (n.to_string(), 0.0)).collect();
        let mut steps = Vec::new();
        let mut crit_latency = vec![0.0f64; g.pops.len()];
        for s in &r.steps {
            let e = s.total.priced(&hw.energy);
            for (n, v) in names.iter().zip(e) {
                *by_kind.get_mut(*n).expect("key") += v * 1e-12;
            }
            let (simple, sc) = timing::simple(hw, &self.mapping, s);
            let (lat, core) = if detailed {
                s.detailed.expect("worked out in the run")
            } else {
                (simple, sc)
            };
            let cp = core_pop.get(core).copied().unwrap_or(usize::MAX);
            if cp != usize::MAX {
                crit_latency[cp] += lat;
            }
            let t = &s.total;
            steps.push(StepReport {
                energy_j: e.iter().sum::<f64>() * 1e-12,
                energy_by_kind: names
                    .iter()
                    .zip(e)
                    .map(|(n, v)| (n.to_string(), v * 1e-12))
                    .collect(),
                latency_s: lat,
                latency_simple_s: simple,
                synaptic_ops: t.synaptic_ops,
                neuron_updates_active: t.neuron_updates_active,
                neuron_updates_inactive: t.neuron_updates_inactive,
                spikes: t.spikes,
                source_spikes: t.source_spikes,
                messages: t.messages_out,
                hops: t.hops_ew + t.hops_ns,
                chip_hops: t.chip_hops,
                critical_layer: if cp == usize::MAX {
                    String::new()
                } else {
                    g.pops[cp].name.clone()
                },
            });
        }
        let chip_energy: f64 = steps.iter().map(|s| s.energy_j).sum();
        let host_costs = &self.cfg.host_costs;
        let mut host_energy = host_costs.ac_pj * r.host_acs as f64 * 1e-12;
        for (p, role) in self.roles.iter().enumerate() {
            if matches!(role, Role::Source | Role::Off) && p > 0 {
                host_energy += host_costs.joules(&float.ledger.layers[p].total());
            }
        }
        let latency: f64 = steps.iter().map(|s| s.latency_s).sum();
        // Per layer.
        let mut layers = Vec::new();
        for (p, role) in self.roles.iter().enumerate() {
            if !matches!(role, Role::Chip | Role::Source) {
                continue;
            }
            let (mut syn, mut msg, mut hops, mut en) = (0u64, 0u64, 0u64, 0.0f64);
            for s in &r.steps {
                for (c, cc) in s.per_core.iter().enumerate() {
                    if core_pop[c] == p {
                        syn += cc.synaptic_ops;
                        msg += cc.messages_out;
                        hops += cc.hops_ew + cc.hops_ns;
                        en += cc.priced(&hw.energy).iter().sum::<f64>() * 1e-12;
                    }
                }
            }
            let lm = self
                .mapping
                .layers
                .iter()
                .find(|l| l.layer == g.pops[p].name);
            layers.push(LayerRun {
                layer: g.pops[p].name.clone(),
                role: *role,
                depth: r.depth[p],
                cores: lm.map_or(0, |l| l.cores),
                binding_limit: lm.map_or(String::new(), |l| l.binding_limit.to_string()),
                synaptic_ops: syn,
                messages: msg,
                hops,
                energy_j: en,
                latency_share: if latency > 0.0 {
                    crit_latency[p] / latency
                } else {
                    0.0
                },
            });
        }
        // Fidelity: every (layer, float step) compared on the threads, items
        // interleaved over them; the integer counts add up in any order.
        let fixed = r.spike_sets.as_ref().expect("recorded");
        let none = SpikeSet::default();
        let chip: Vec<usize> = (0..g.pops.len())
            .filter(|&p| self.roles[p] == Role::Chip)
            .collect();
        let items: Vec<(usize, usize)> = chip
            .iter()
            .enumerate()
            .flat_map(|(i, _)| (0..inputs.len()).map(move |t| (i, t)))
            .collect();
        let threads = self.cfg.threads.clamp(1, items.len().max(1));
        let per_thread = crate::par::map_parts(threads, (0..threads).collect(), |k| {
            // Per chip layer: common, union, float and fixed spikes.
            let mut acc = vec![[0u64; 4]; chip.len()];
            for &(i, t) in items.iter().skip(k).step_by(threads) {
                let p = chip[i];
                let a = &rec[p][t];
                let b = fixed[p].get(t + r.depth[p]).unwrap_or(&none);
                let common = a.common(b);
                let n = [common, a.len() + b.len() - common, a.len(), b.len()];
                acc[i].iter_mut().zip(n).for_each(|(x, y)| *x += y);
            }
            acc
        });
        let mut fl = Vec::new();
        for (i, &p) in chip.iter().enumerate() {
            let [both, union, nf, nx] = per_thread.iter().fold([0u64; 4], |mut s, acc| {
                s.iter_mut().zip(acc[i]).for_each(|(x, y)| *x += y);
                s
            });
            fl.push(LayerFidelity {
                layer: g.pops[p].name.clone(),
                float_spikes: nf,
                fixed_spikes: nx,
                identical_share: if union == 0 {
                    1.0
                } else {
                    both as f64 / union as f64
                },
            });
        }
        let mut max_diff = 0.0f64;
        for m in &r.head.maps {
            if let Some(f) = float.head.map(&m.name) {
                for (a, b) in m.data.iter().zip(&f.data) {
                    max_diff = max_diff.max((a - b).abs() as f64);
                }
            }
        }
        let totals = Totals {
            energy_j: chip_energy + host_energy,
            chip_energy_j: chip_energy,
            host_energy_j: host_energy,
            latency_s: latency,
            frames_per_s: if latency > 0.0 { 1.0 / latency } else { 0.0 },
            energy_by_kind: by_kind,
            chip_steps: r.steps.len(),
            current_wraps: r.current_wraps,
            voltage_saturations: r.voltage_saturations,
        };
        Ok(FrameRun {
            float,
            sim: r,
            steps,
            totals,
            layers,
            fidelity: Fidelity {
                layers: fl,
                max_head_abs_diff: max_diff,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A study reuses stored deployment records only under an equal key, so
    /// every setting that changes a result must change the key, and the
    /// thread count (which changes nothing) must not.
    #[test]
    fn result_key_names_every_setting_but_threads() {
        let path = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/models/hw/loihi2.toml"
        ));
        let hw = Hardware::from_file(path).expect("shipped hardware file");
        let base = DeployConfig::new(hw, TimingModel::Simple, 1);
        let key = base.result_key();
        let mut threads = base.clone();
        threads.threads = 4;
        assert_eq!(threads.result_key(), key);
        let mut changed = Vec::new();
        let mut c = base.clone();
        c.placement = Placement::LayerOrder;
        changed.push(c);
        let mut c = base.clone();
        c.sharing = false;
        changed.push(c);
        let mut c = base.clone();
        c.host_layers = vec!["conv0_0".into()];
        changed.push(c);
        let mut c = base.clone();
        c.timing = TimingModel::Detailed;
        changed.push(c);
        let mut c = base.clone();
        c.quant.default = Some(quant::ScaleRule::MinError);
        changed.push(c);
        for c in changed {
            assert_ne!(c.result_key(), key, "{c:?}");
        }
    }
}
