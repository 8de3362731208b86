//! The study's results, computed from the stored integer counts: Table I
//! (AP per class, overall and per condition), Table II (energy per
//! configuration under every cost table, exact and by every convention),
//! Table III (the T x r grid), and the per-layer figures.
//!
//! Contract: `summarise` is a pure function of the inputs and the records
//! (frame order); integer counts are summed as `u64` and divided by the
//! frame count once; real-valued estimates are summed in frame, layer,
//! step order. `write_outputs` writes `study.json` (no timings, no output
//! paths, so one process and merged shards write the same bytes),
//! `study.md`, `study.csv`, `layers.csv` and the plots, atomically.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::Serialize;

use crate::boxes::ObjClass;
use crate::detect::{above_score, Detection};
use crate::error::{Error, InputProblem, Result};
use crate::eval::{evaluate, ApTable, Metric};
use crate::ledger::energy::{CostTable, EnergyItem};
use crate::ledger::estimate::{convention_ops, estimate, paper_counts, Convention, ConventionOps};
use crate::ledger::{OpCounts, OpKind};
use crate::study::config::{Configuration, StudySpec};
use crate::study::paper::{self, PaperRow};
use crate::study::record::FrameRecord;
use crate::study::runner::StudyInputs;

/// A convention's figures of one configuration, per frame.
#[derive(Debug, Clone, Serialize)]
pub struct ConventionSummary {
    pub convention: Convention,
    pub label: &'static str,
    pub mac_per_frame: f64,
    pub ac_per_frame: f64,
    /// `ac / exact synaptic_ac`.
    pub ac_ratio: f64,
    /// `mac / exact mac` (the SNN's exact MACs are all its first layer's).
    pub mac_ratio: f64,
    /// The first layer's MACs alone (a tool may count MACs elsewhere, as
    /// syops does for BatchNorm and neurons), over the exact MACs.
    pub first_layer_mac_ratio: f64,
}

/// Energy of one configuration under one cost table, per frame.
#[derive(Debug, Clone, Serialize)]
pub struct EnergyUnder {
    pub table: String,
    pub exact_j: f64,
    pub exact_breakdown: Vec<EnergyItem>,
    /// The paper's convention, every op kind priced (`paper_counts`).
    pub paper_j: f64,
    /// 10x `paper_j`, as the paper's tables print.
    pub paper_printed_j: f64,
    pub paper_breakdown: Vec<EnergyItem>,
    /// Each convention's MAC and AC priced by this table.
    pub conventions: BTreeMap<String, f64>,
    /// ANN only: one dense pass (in-range synapses) and thop's count.
    pub ann_dense_j: Option<f64>,
    pub thop_j: Option<f64>,
    pub thop_printed_j: Option<f64>,
}

/// One layer at one step, summed over frames (divide by `frames`).
#[derive(Debug, Clone, Serialize)]
pub struct LayerStep {
    pub counts: BTreeMap<&'static str, u64>,
    /// `spikes_out / (neurons x frames)`.
    pub firing_rate: f64,
    /// Per convention: MAC and AC summed over frames.
    pub conventions: BTreeMap<&'static str, ConventionOps>,
    /// Per cost table: exact joules by op kind, summed over frames.
    pub exact_j: BTreeMap<String, Vec<EnergyItem>>,
    /// Per cost table: the paper convention's joules, summed over frames.
    pub paper_j: BTreeMap<String, f64>,
}

/// One layer of one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct LayerSummary {
    pub name: String,
    pub neurons: u64,
    pub per_step: Vec<LayerStep>,
}

/// Everything about one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct ConfigSummary {
    pub configuration: Configuration,
    pub frames: usize,
    pub ap: ApTable,
    pub ap_by_condition: BTreeMap<String, ApTable>,
    /// Exact counts summed over frames, layers and steps.
    pub counts_total: BTreeMap<&'static str, u64>,
    pub mac_per_frame: f64,
    pub ac_per_frame: f64,
    pub neuron_updates_per_frame: f64,
    /// Spikes emitted by spiking layers (the input's values excluded).
    pub spikes_per_frame: f64,
    pub energy: Vec<EnergyUnder>,
    pub conventions: Vec<ConventionSummary>,
    pub paper: Option<PaperRow>,
    pub layers: Vec<LayerSummary>,
    /// Means per frame of the fixed-point deployment (`--deploy`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deployment: Option<crate::study::record::DeployFigures>,
}

/// The whole study (`study.json`).
#[derive(Debug, Clone, Serialize)]
pub struct StudySummary {
    pub study_key: String,
    pub spec: StudySpec,
    pub inputs: BTreeMap<String, String>,
    pub frames: usize,
    pub frames_by_condition: BTreeMap<String, usize>,
    pub cost_tables: Vec<(String, CostTable)>,
    pub configurations: Vec<ConfigSummary>,
    pub paper_rows: Vec<PaperRow>,
}

fn kinds_map(c: &OpCounts) -> BTreeMap<&'static str, u64> {
    OpKind::ALL.iter().map(|k| (k.key(), c.get(*k))).collect()
}

/// One value per paper counting convention, `f(index, convention)`; none
/// for the ANN, whose dense counts no convention describes.
fn per_convention<T, C: FromIterator<T>>(
    ann: bool,
    mut f: impl FnMut(usize, Convention) -> T,
) -> C {
    let all: &[Convention] = if ann { &[] } else { &Convention::ALL };
    all.iter().enumerate().map(|(i, &k)| f(i, k)).collect()
}

fn scale_items(items: Vec<EnergyItem>, f: f64) -> Vec<EnergyItem> {
    items
        .into_iter()
        .map(|i| EnergyItem {
            ops: i.ops * f,
            joules: i.joules * f,
            ..i
        })
        .collect()
}

fn mac_ac(mac: f64, ac: f64) -> [f64; 8] {
    let mut v = [0.0; 8];
    v[OpKind::Mac as usize] = mac;
    v[OpKind::SynapticAc as usize] = ac;
    v
}

fn eval_dets(r: &FrameRecord, threshold: f64) -> Vec<Detection> {
    above_score(&r.detections, threshold)
}

/// Means per frame of the deployment figures, when every record has them.
fn deployment_means(recs: &[FrameRecord]) -> Option<crate::study::record::DeployFigures> {
    let figs: Vec<_> = recs.iter().map(|r| r.deploy).collect::<Option<Vec<_>>>()?;
    let n = figs.len().max(1) as f64;
    let mean =
        |f: fn(&crate::study::record::DeployFigures) -> f64| figs.iter().map(f).sum::<f64>() / n;
    Some(crate::study::record::DeployFigures {
        chip_energy_j: mean(|d| d.chip_energy_j),
        host_energy_j: mean(|d| d.host_energy_j),
        latency_s: mean(|d| d.latency_s),
        identical_share: mean(|d| d.identical_share),
    })
}

/// Computes every table from the records, `[configuration][frame]`.
pub fn summarise(inputs: &StudyInputs, records: &[Vec<FrameRecord>]) -> Result<StudySummary> {
    let frames = inputs.frames.len();
    let gt: Vec<_> = inputs.frames.iter().map(|f| f.boxes.clone()).collect();
    let cfg = inputs.spec.protocol.config();
    let threshold = inputs.decoder.spec().eval_score_threshold;
    let mut conds: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, c) in inputs.conditions.iter().enumerate() {
        if let Some(c) = c {
            conds.entry(c.clone()).or_default().push(i);
        }
    }
    let mut configs = Vec::new();
    for (ci, c) in inputs.configurations.iter().enumerate() {
        let recs = &records[ci];
        if recs.len() != frames {
            return Err(Error::Input {
                at: format!("configuration `{}`", c.key),
                problem: InputProblem::Frames {
                    have: recs.len(),
                    frames,
                },
            });
        }
        let plan = inputs.plan(c);
        let graph = &plan.graph;
        let dt: Vec<Vec<Detection>> = recs.iter().map(|r| eval_dets(r, threshold)).collect();
        let ap = evaluate(&gt, &dt, &cfg)?;
        let mut ap_by_condition = BTreeMap::new();
        for (name, idx) in &conds {
            let g: Vec<_> = idx.iter().map(|&i| gt[i].clone()).collect();
            let d: Vec<_> = idx.iter().map(|&i| dt[i].clone()).collect();
            ap_by_condition.insert(name.clone(), evaluate(&g, &d, &cfg)?);
        }
        // Sums over frames.
        let n_layers = graph.pops.len();
        let steps = c.steps;
        let mut total = OpCounts::default();
        let mut layer_counts = vec![vec![OpCounts::default(); steps]; n_layers];
        let mut layer_conv = vec![vec![[ConventionOps::default(); 4]; steps]; n_layers];
        let mut layer_paper = vec![vec![[0.0f64; 8]; steps]; n_layers];
        let mut conv_total = [ConventionOps::default(); 4];
        let mut paper_total = [0.0f64; 8];
        for r in recs {
            let ledger = r.ledger(graph)?;
            if ledger.steps != steps {
                return Err(Error::Input {
                    at: format!("record {},{} of `{}`", r.seq, r.name, c.key),
                    problem: InputProblem::Steps {
                        stored: ledger.steps,
                        expected: steps,
                    },
                });
            }
            total += ledger.total();
            let pc = (!c.ann).then(|| paper_counts(graph, &ledger));
            let cops: Vec<_> = if c.ann {
                Vec::new()
            } else {
                Convention::ALL
                    .iter()
                    .map(|&k| convention_ops(graph, &ledger, k))
                    .collect()
            };
            for p in 0..n_layers {
                for t in 0..steps {
                    layer_counts[p][t] += ledger.layers[p].per_step[t];
                    if let Some(pc) = &pc {
                        for k in 0..8 {
                            layer_paper[p][t][k] += pc[p][t][k];
                            paper_total[k] += pc[p][t][k];
                        }
                    }
                    for (ki, ops) in cops.iter().enumerate() {
                        layer_conv[p][t][ki] += ops[p][t];
                        conv_total[ki] += ops[p][t];
                    }
                }
            }
        }
        let nf = frames as f64;
        let spikes: u64 = (1..n_layers)
            .filter(|&p| matches!(graph.pops[p].kind, crate::graph::PopKind::Lif(_)))
            .map(|p| {
                layer_counts[p]
                    .iter()
                    .map(|s| s.get(OpKind::SpikesOut))
                    .sum::<u64>()
            })
            .sum();
        let exact_mac = total.get(OpKind::Mac) as f64;
        let exact_ac = total.get(OpKind::SynapticAc) as f64;
        let conventions = per_convention(c.ann, |ki, k| {
            let first: f64 = (1..n_layers)
                .filter(|&p| {
                    graph.pops[p]
                        .incoming
                        .iter()
                        .any(|&j| graph.projs[j].src.is_input())
                })
                .map(|p| layer_conv[p].iter().map(|s| s[ki].mac).sum::<f64>())
                .sum();
            ConventionSummary {
                convention: k,
                label: k.label(),
                mac_per_frame: conv_total[ki].mac / nf,
                ac_per_frame: conv_total[ki].ac / nf,
                ac_ratio: conv_total[ki].ac / exact_ac,
                mac_ratio: conv_total[ki].mac / exact_mac,
                first_layer_mac_ratio: first / exact_mac,
            }
        });
        // The ANN's graph-only figures (same for every frame).
        let ann_fig = c.ann.then(|| {
            let e = estimate(
                graph,
                &crate::ledger::Ledger::new(graph, 1),
                &CostTable::horowitz_45nm(),
            );
            (e.ann_dense_mac, e.thop_ann_ops)
        });
        let energy = inputs
            .costs
            .iter()
            .map(|(name, table)| {
                let exact_breakdown = scale_items(table.breakdown(&total), 1.0 / nf);
                let exact_j = table.joules(&total) / nf;
                let paper_breakdown = scale_items(table.breakdown_f64(&paper_total), 1.0 / nf);
                let paper_j: f64 = if c.ann {
                    0.0
                } else {
                    table.joules_f64(&paper_total) / nf
                };
                let conventions = per_convention(c.ann, |ki, k| {
                    let v = mac_ac(conv_total[ki].mac, conv_total[ki].ac);
                    (k.key().to_string(), table.joules_f64(&v) / nf)
                });
                let (ann_dense_j, thop_j) = match ann_fig {
                    Some((dense, thop)) => (
                        Some(table.joules_f64(&mac_ac(dense as f64, 0.0))),
                        Some(table.joules_f64(&mac_ac(thop as f64, 0.0))),
                    ),
                    None => (None, None),
                };
                EnergyUnder {
                    table: name.clone(),
                    exact_j,
                    exact_breakdown,
                    paper_j,
                    paper_printed_j: 10.0 * paper_j,
                    paper_breakdown: if c.ann { Vec::new() } else { paper_breakdown },
                    conventions,
                    ann_dense_j,
                    thop_j,
                    thop_printed_j: thop_j.map(|j| 10.0 * j),
                }
            })
            .collect();
        let layers = graph
            .pops
            .iter()
            .enumerate()
            .map(|(p, pop)| LayerSummary {
                name: pop.name.clone(),
                neurons: pop.neurons() as u64,
                per_step: (0..steps)
                    .map(|t| {
                        let lc = &layer_counts[p][t];
                        LayerStep {
                            counts: kinds_map(lc),
                            firing_rate: lc.get(OpKind::SpikesOut) as f64
                                / (pop.neurons() as f64 * nf),
                            conventions: if c.ann {
                                BTreeMap::new()
                            } else {
                                Convention::ALL
                                    .iter()
                                    .enumerate()
                                    .map(|(ki, k)| (k.key(), layer_conv[p][t][ki]))
                                    .collect()
                            },
                            exact_j: inputs
                                .costs
                                .iter()
                                .map(|(n, tb)| (n.clone(), tb.breakdown(lc)))
                                .collect(),
                            paper_j: if c.ann {
                                BTreeMap::new()
                            } else {
                                inputs
                                    .costs
                                    .iter()
                                    .map(|(n, tb)| (n.clone(), tb.joules_f64(&layer_paper[p][t])))
                                    .collect()
                            },
                        }
                    })
                    .collect(),
            })
            .collect();
        configs.push(ConfigSummary {
            configuration: c.clone(),
            frames,
            ap,
            ap_by_condition,
            counts_total: kinds_map(&total),
            mac_per_frame: exact_mac / nf,
            ac_per_frame: exact_ac / nf,
            neuron_updates_per_frame: total.neuron_updates() as f64 / nf,
            spikes_per_frame: spikes as f64 / nf,
            energy,
            conventions,
            paper: paper::row_for(c.ann, c.steps, c.ratio).copied(),
            layers,
            deployment: deployment_means(recs),
        });
    }
    Ok(StudySummary {
        study_key: inputs.study_key.clone(),
        spec: inputs.spec.clone(),
        inputs: inputs.inputs.clone(),
        frames,
        frames_by_condition: conds.iter().map(|(k, v)| (k.clone(), v.len())).collect(),
        cost_tables: inputs.costs.clone(),
        configurations: configs,
        paper_rows: paper::PAPER_ROWS.to_vec(),
    })
}

fn ap(t: &ApTable, class: ObjClass, metric: Metric, iou: f64) -> String {
    t.get(class, metric, iou)
        .map_or("-".into(), |v| format!("{v:.2}"))
}

/// Engineering notation: 1.23G, 45.6M, 789k.
pub fn eng(v: f64) -> String {
    let a = v.abs();
    if a >= 1e9 {
        format!("{:.3}G", v / 1e9)
    } else if a >= 1e6 {
        format!("{:.3}M", v / 1e6)
    } else if a >= 1e3 {
        format!("{:.3}k", v / 1e3)
    } else {
        format!("{v:.1}")
    }
}

/// Joules with a readable unit.
pub fn joules(j: f64) -> String {
    let a = j.abs();
    if a >= 1.0 {
        format!("{j:.3} J")
    } else if a >= 1e-3 {
        format!("{:.3} mJ", j * 1e3)
    } else {
        format!("{:.2} µJ", j * 1e6)
    }
}

fn opt_j(j: Option<f64>) -> String {
    j.map_or("-".into(), joules)
}

/// `study.md`: the three tables, the tools' figures and the paper's rows.
pub fn markdown(s: &StudySummary) -> String {
    let mut m = String::new();
    let classes = [ObjClass::Sedan, ObjClass::BusOrTruck];
    let _ = writeln!(m, "# Study\n");
    let _ = writeln!(
        m,
        "{} frames of split `{}` of `{}`; model `{}`. AP in % by the revised K-Radar protocol (41 recall points); energies per frame. Rows labelled *paper* are the paper's printed figures (K-Radar, wide model), not ours.\n",
        s.frames,
        s.spec.split,
        s.spec.data.display(),
        s.spec.model.display()
    );
    // Table I.
    let _ = writeln!(m, "## Table I: detection (AP_3D / AP_BEV)\n");
    let _ = writeln!(
        m,
        "| configuration | IoU | Sedan AP_3D / AP_BEV | Bus or Truck AP_3D / AP_BEV |"
    );
    let _ = writeln!(m, "|---|---|---|---|");
    for c in &s.configurations {
        for iou in [0.3, 0.5, 0.7] {
            let mut row = format!("| {} | {iou} |", c.configuration.label);
            for cl in classes {
                let _ = write!(
                    row,
                    " {} / {} |",
                    ap(&c.ap, cl, Metric::ThreeD, iou),
                    ap(&c.ap, cl, Metric::Bev, iou)
                );
            }
            let _ = writeln!(m, "{row}");
        }
    }
    for r in paper::table_rows() {
        let _ = writeln!(
            m,
            "| *paper: {}* | 0.3 | {:.1} / {:.1} (one class as printed) | - |",
            r.label(),
            r.ap_3d,
            r.ap_bev
        );
    }
    if !s.frames_by_condition.is_empty() {
        let _ = writeln!(
            m,
            "\n### Table I by condition (Sedan AP_3D / AP_BEV at IoU 0.3)\n"
        );
        let names: Vec<&String> = s.frames_by_condition.keys().collect();
        let mut head = "| configuration |".to_string();
        let mut sep = "|---|".to_string();
        for n in &names {
            let _ = write!(head, " {n} ({} frames) |", s.frames_by_condition[*n]);
            sep.push_str("---|");
        }
        let _ = writeln!(m, "{head}\n{sep}");
        for c in &s.configurations {
            let mut row = format!("| {} |", c.configuration.label);
            for n in &names {
                let t = &c.ap_by_condition[*n];
                let _ = write!(
                    row,
                    " {} / {} |",
                    ap(t, ObjClass::Sedan, Metric::ThreeD, 0.3),
                    ap(t, ObjClass::Sedan, Metric::Bev, 0.3)
                );
            }
            let _ = writeln!(m, "{row}");
        }
    }
    // Table II.
    let _ = writeln!(m, "\n## Table II: energy per frame\n");
    let _ = writeln!(m, "Exact counts (means per frame). *paper conv.* is the paper's convention (first layer dense MAC, rate x dense AC, every neuron updated each step) priced by the same table; *printed* is its 10x, as the paper's tables print.\n");
    let mut head = "| configuration | MAC | AC | neuron updates | spikes |".to_string();
    let mut sep = "|---|---|---|---|---|".to_string();
    for (n, _) in &s.cost_tables {
        let _ = write!(head, " {n}: exact | {n}: paper conv. (printed x10) |");
        sep.push_str("---|---|");
    }
    let _ = writeln!(m, "{head}\n{sep}");
    for c in &s.configurations {
        let mut row = format!(
            "| {} | {} | {} | {} | {} |",
            c.configuration.label,
            eng(c.mac_per_frame),
            eng(c.ac_per_frame),
            eng(c.neuron_updates_per_frame),
            eng(c.spikes_per_frame)
        );
        for e in &c.energy {
            if c.configuration.ann {
                let _ = write!(
                    row,
                    " {} | dense {} / thop {} ({}) |",
                    joules(e.exact_j),
                    opt_j(e.ann_dense_j),
                    opt_j(e.thop_j),
                    opt_j(e.thop_printed_j)
                );
            } else {
                let _ = write!(
                    row,
                    " {} | {} ({}) |",
                    joules(e.exact_j),
                    joules(e.paper_j),
                    joules(e.paper_printed_j)
                );
            }
        }
        let _ = writeln!(m, "{row}");
    }
    for r in paper::table_rows() {
        let _ = writeln!(
            m,
            "| *paper: {}* | {} | {} | - | - | printed {} (45 nm) |",
            r.label(),
            eng(r.mac),
            r.ac.map_or("-".into(), eng),
            joules(r.energy_j)
        );
    }
    let _ = writeln!(
        m,
        "\n### Energy by op kind (exact, per frame; kinds a table does not price are left out)\n"
    );
    let _ = writeln!(
        m,
        "| configuration | table | op kind | ops | pJ/op | energy |"
    );
    let _ = writeln!(m, "|---|---|---|---|---|---|");
    for c in &s.configurations {
        for e in &c.energy {
            for it in e.exact_breakdown.iter().filter(|i| i.joules != 0.0) {
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {} | {} |",
                    c.configuration.label,
                    e.table,
                    it.kind,
                    eng(it.ops),
                    it.pj_per_op,
                    joules(it.joules)
                );
            }
        }
    }
    if let Some(hw) = &s.spec.deploy {
        let _ = writeln!(
            m,
            "\n### Deployed in fixed point on `{}` (means per frame)\n",
            hw.display()
        );
        let _ = writeln!(
            m,
            "| configuration | chip energy | host energy | chip + host | latency | identical spikes (mean over layers) | exact count, first table |"
        );
        let _ = writeln!(m, "|---|---|---|---|---|---|---|");
        for c in &s.configurations {
            if let Some(d) = &c.deployment {
                let _ = writeln!(
                    m,
                    "| {} | {} | {} | {} | {:.3e} s | {:.1}% | {} |",
                    c.configuration.label,
                    joules(d.chip_energy_j),
                    joules(d.host_energy_j),
                    joules(d.chip_energy_j + d.host_energy_j),
                    d.latency_s,
                    100.0 * d.identical_share,
                    c.energy.first().map_or("-".into(), |e| joules(e.exact_j))
                );
            }
        }
    }
    // The tools.
    let _ = writeln!(m, "\n### What the tools would report for the same frames\n");
    let first = s
        .cost_tables
        .first()
        .map_or("", |t| t.0.as_str())
        .to_string();
    let _ = writeln!(m, "MAC and AC per frame by each tool's documented rule, computed from the same runs; ratio to the exact count; energy of its MAC + AC under `{first}`.\n");
    let _ = writeln!(m, "| configuration | tool | MAC | x exact MAC | first-layer MAC x exact | AC | x exact AC | energy |");
    let _ = writeln!(m, "|---|---|---|---|---|---|---|---|");
    for c in s.configurations.iter().filter(|c| !c.configuration.ann) {
        let _ = writeln!(
            m,
            "| {} | exact | {} | 1.00 | 1.00 | {} | 1.00 | {} |",
            c.configuration.label,
            eng(c.mac_per_frame),
            eng(c.ac_per_frame),
            c.energy.first().map_or("-".into(), |e| joules(e.exact_j))
        );
        for t in &c.conventions {
            let j = c
                .energy
                .first()
                .and_then(|e| e.conventions.get(t.convention.key()).copied());
            let _ = writeln!(
                m,
                "| {} | {} | {} | {:.2} | {:.2} | {} | {:.2} | {} |",
                c.configuration.label,
                t.label,
                eng(t.mac_per_frame),
                t.mac_ratio,
                t.first_layer_mac_ratio,
                eng(t.ac_per_frame),
                t.ac_ratio,
                opt_j(j)
            );
        }
    }
    // Table III.
    let _ = writeln!(m, "\n## Table III: the T x r grid\n");
    let _ = writeln!(m, "| T | r | readout | Sedan AP_3D | Sedan AP_BEV | MAC | AC | exact ({first}) | paper conv. printed | paper: AP_3D / AP_BEV, MAC, AC, energy |");
    let _ = writeln!(m, "|---|---|---|---|---|---|---|---|---|---|");
    for c in s.configurations.iter().filter(|c| !c.configuration.ann) {
        let cf = &c.configuration;
        let e = c.energy.first();
        let p = c.paper.map_or("-".into(), |p| {
            format!(
                "{:.1} / {:.1}, {}, {}, {}",
                p.ap_3d,
                p.ap_bev,
                eng(p.mac),
                p.ac.map_or("-".into(), eng),
                joules(p.energy_j)
            )
        });
        let _ = writeln!(
            m,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {p} |",
            cf.steps,
            cf.ratio.map_or("-".into(), |r| r.to_string()),
            if cf.steps > 1 { cf.readout_name() } else { "-" },
            ap(&c.ap, ObjClass::Sedan, Metric::ThreeD, 0.3),
            ap(&c.ap, ObjClass::Sedan, Metric::Bev, 0.3),
            eng(c.mac_per_frame),
            eng(c.ac_per_frame),
            e.map_or("-".into(), |e| joules(e.exact_j)),
            e.map_or("-".into(), |e| joules(e.paper_printed_j)),
        );
    }
    m
}

/// `study.csv`: one row per configuration.
pub fn study_csv(s: &StudySummary) -> String {
    let mut out = String::new();
    let mut head = vec![
        "config", "label", "ann", "steps", "ratio", "readout", "frames",
    ]
    .into_iter()
    .map(String::from)
    .collect::<Vec<_>>();
    let classes = [ObjClass::Sedan, ObjClass::BusOrTruck];
    for cl in classes {
        for mt in [Metric::ThreeD, Metric::Bev] {
            for iou in [0.3, 0.5, 0.7] {
                head.push(format!(
                    "ap_{}_{}_{iou}",
                    cl.kradar_name().replace(' ', "_").to_lowercase(),
                    mt.label().to_lowercase()
                ));
            }
        }
    }
    for k in ["mac", "ac", "neuron_updates", "spikes"] {
        head.push(format!("{k}_per_frame"));
    }
    for cv in Convention::ALL {
        head.push(format!("{}_mac_per_frame", cv.key()));
        head.push(format!("{}_ac_per_frame", cv.key()));
    }
    for (n, _) in &s.cost_tables {
        head.push(format!("{n}_exact_j"));
        head.push(format!("{n}_paper_j"));
        head.push(format!("{n}_paper_printed_j"));
        for cv in Convention::ALL {
            head.push(format!("{n}_{}_j", cv.key()));
        }
        head.push(format!("{n}_ann_dense_j"));
        head.push(format!("{n}_thop_j"));
    }
    let deployed = s.spec.deploy.is_some();
    if deployed {
        for k in ["chip_j", "host_j", "latency_s", "identical_share"] {
            head.push(format!("deploy_{k}"));
        }
    }
    let _ = writeln!(out, "{}", head.join(","));
    for c in &s.configurations {
        let cf = &c.configuration;
        let mut row = vec![
            cf.key.clone(),
            format!("\"{}\"", cf.label),
            cf.ann.to_string(),
            cf.steps.to_string(),
            cf.ratio.map_or(String::new(), |r| r.to_string()),
            cf.readout_name().to_string(),
            c.frames.to_string(),
        ];
        for cl in classes {
            for mt in [Metric::ThreeD, Metric::Bev] {
                for iou in [0.3, 0.5, 0.7] {
                    row.push(cell(c.ap.get(cl, mt, iou)));
                }
            }
        }
        row.extend(
            [
                c.mac_per_frame,
                c.ac_per_frame,
                c.neuron_updates_per_frame,
                c.spikes_per_frame,
            ]
            .map(|v| v.to_string()),
        );
        for (i, _) in Convention::ALL.iter().enumerate() {
            match c.conventions.get(i) {
                Some(t) => {
                    row.push(t.mac_per_frame.to_string());
                    row.push(t.ac_per_frame.to_string());
                }
                None => {
                    row.push(String::new());
                    row.push(String::new());
                }
            }
        }
        for e in &c.energy {
            row.push(e.exact_j.to_string());
            row.push(if cf.ann {
                String::new()
            } else {
                e.paper_j.to_string()
            });
            row.push(if cf.ann {
                String::new()
            } else {
                e.paper_printed_j.to_string()
            });
            for cv in Convention::ALL {
                row.push(cell(e.conventions.get(cv.key())));
            }
            row.push(cell(e.ann_dense_j));
            row.push(cell(e.thop_j));
        }
        if deployed {
            match &c.deployment {
                Some(d) => row.extend(
                    [
                        d.chip_energy_j,
                        d.host_energy_j,
                        d.latency_s,
                        d.identical_share,
                    ]
                    .map(|v| v.to_string()),
                ),
                None => row.extend(std::iter::repeat_n(String::new(), 4)),
            }
        }
        let _ = writeln!(out, "{}", row.join(","));
    }
    out
}

/// `layers.csv`: one row per configuration, layer and step; figures per
/// frame.
pub fn layers_csv(s: &StudySummary) -> String {
    let mut out = String::new();
    let mut head: Vec<String> = [
        "config",
        "layer",
        "step",
        "neurons",
        "spikes_in",
        "spikes_out",
        "firing_rate",
        "exact_ac",
        "exact_mac",
    ]
    .into_iter()
    .map(String::from)
    .collect();
    for cv in Convention::ALL {
        head.push(format!("{}_ac", cv.key()));
        head.push(format!("{}_mac", cv.key()));
    }
    let kinds = [
        "mac",
        "synaptic_ac",
        "updates_with_input",
        "updates_without_input",
        "idle_neurons",
        "bias_adds",
        "spikes_out",
        "weight_reads",
        "membrane_accesses",
    ];
    for (n, _) in &s.cost_tables {
        for k in kinds {
            head.push(format!("{n}_{k}_j"));
        }
        head.push(format!("{n}_exact_j"));
        head.push(format!("{n}_paper_j"));
    }
    let _ = writeln!(out, "{}", head.join(","));
    for c in &s.configurations {
        let nf = c.frames as f64;
        for l in &c.layers {
            for (t, st) in l.per_step.iter().enumerate() {
                let g = |k: &str| st.counts.get(k).copied().unwrap_or(0) as f64 / nf;
                let mut row = vec![
                    c.configuration.key.clone(),
                    l.name.clone(),
                    (t + 1).to_string(),
                    l.neurons.to_string(),
                    g("spikes_in").to_string(),
                    g("spikes_out").to_string(),
                    st.firing_rate.to_string(),
                    g("synaptic_ac").to_string(),
                    g("mac").to_string(),
                ];
                for cv in Convention::ALL {
                    match st.conventions.get(cv.key()) {
                        Some(o) => {
                            row.push((o.ac / nf).to_string());
                            row.push((o.mac / nf).to_string());
                        }
                        None => {
                            row.push(String::new());
                            row.push(String::new());
                        }
                    }
                }
                for (n, _) in &s.cost_tables {
                    let items = &st.exact_j[n];
                    for k in kinds {
                        let j = items.iter().find(|i| i.kind == k).map_or(0.0, |i| i.joules);
                        row.push((j / nf).to_string());
                    }
                    let total: f64 = items.iter().map(|i| i.joules).sum();
                    row.push((total / nf).to_string());
                    row.push(
                        st.paper_j
                            .get(n)
                            .map_or(String::new(), |v| (v / nf).to_string()),
                    );
                }
                let _ = writeln!(out, "{}", row.join(","));
            }
        }
    }
    out
}

/// Writes `study.json`, `study.md`, `study.csv`, `layers.csv` and the plots.
pub fn write_outputs(
    inputs: &StudyInputs,
    records: &[Vec<FrameRecord>],
    out: &Path,
) -> Result<StudySummary> {
    let s = summarise(inputs, records)?;
    let json = serde_json::to_string_pretty(&s)
        .map_err(|e| Error::format(out.join("study.json"), e.to_string()))?;
    crate::io::write_atomic(&out.join("study.json"), json.as_bytes())?;
    crate::io::write_atomic(&out.join("study.md"), markdown(&s).as_bytes())?;
    crate::io::write_atomic(&out.join("study.csv"), study_csv(&s).as_bytes())?;
    crate::io::write_atomic(&out.join("layers.csv"), layers_csv(&s).as_bytes())?;
    crate::study::plots::write_plots(inputs, &s, out)?;
    Ok(s)
}

/// A CSV cell of an optional value: empty when absent.
fn cell<T: ToString>(v: Option<T>) -> String {
    v.map_or(String::new(), |v| v.to_string())
}
