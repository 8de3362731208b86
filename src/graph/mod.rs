//! Stage 3 of the pipeline: the static synaptic graph.
//!
//! A network compiles, once, into populations (one neuron per channel per
//! grid site) and projections (one per weighted layer and input; a concat is
//! compiled away into one projection per concatenated input, each holding its
//! slice of the consumer's weights). A projection keeps its weights in the
//! delivery layout and, per axis, the forward table (presynaptic coordinate ->
//! postsynaptic coordinates and kernel index) the event engine pushes spikes
//! through, and the inverse table the dense engine gathers with. Connectivity
//! is separable per axis, so the tables are a few kilobytes even for the
//! 24 x 80 x 180 grid; padding never appears in them.

pub mod id;

use serde::Serialize;

pub use id::{NodeId, PopId};

use crate::error::{Error, Place, Result};
use crate::model::network::Network;
use crate::model::topology::OpName;
use crate::neuron::{Activation, LifParams};
use crate::ops::{AxisTable, Grid, Kernel};

/// What a population's neurons do with their input current.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub enum PopKind {
    /// The voxel grid: real-valued features, no neurons.
    Input,
    /// LIF neurons emitting binary spikes.
    Lif(LifParams),
    /// ReLU units emitting real values (the ANN).
    Relu,
    /// Real-valued readout averaged over time steps (detection head).
    Readout,
}

/// A population of neurons on a grid.
#[derive(Debug, Clone)]
pub struct Population {
    pub name: String,
    /// The topology node this population compiles.
    pub node: NodeId,
    pub grid: Grid,
    pub channels: usize,
    pub kind: PopKind,
    /// Folded bias per channel (empty for the input).
    pub bias: Vec<f32>,
    /// A BatchNorm was folded into this layer (thop counts it separately).
    pub bn: bool,
    /// Projections into this population, sorted by source population: the
    /// order in which both engines accumulate.
    pub incoming: Vec<usize>,
    pub outgoing: Vec<usize>,
}

impl Population {
    pub fn neurons(&self) -> usize {
        self.grid.sites() * self.channels
    }
}

/// The synapses from one population into another.
#[derive(Debug, Clone)]
pub struct Projection {
    /// Name of the layer whose weights it holds (and, for a concat slice,
    /// the source): e.g. `conv_cls<-convtrans2d_1`.
    pub name: String,
    pub op: OpName,
    pub src: PopId,
    pub dst: PopId,
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: Kernel,
    pub src_grid: Grid,
    pub dst_grid: Grid,
    /// Per axis (z, y, x): presynaptic coordinate -> (postsynaptic, k).
    pub fwd: [AxisTable; 3],
    /// Per axis: postsynaptic coordinate -> (presynaptic, k), ascending.
    pub inv: [AxisTable; 3],
    /// Per axis: `direct[a][i * K_a + k]` is the postsynaptic coordinate that
    /// presynaptic coordinate `i` reaches through kernel index `k`, or
    /// `u32::MAX` (out of range).
    pub direct: [Vec<u32>; 3],
    /// Per axis: kernel indices in the order that visits, for one
    /// postsynaptic coordinate, presynaptic coordinates in ascending order
    /// (ascending for a convolution, descending for a transposed one).
    pub k_order: [Vec<u32>; 3],
    /// `[kz][ky][kx][c_in][c_out]`.
    pub weight: Vec<f32>,
    /// Synaptic delay in time steps: a batch emitted at step t arrives at
    /// step t + delay. 0 for the float model (`SynapticGraph::set_delays`).
    pub delay: usize,
}

impl Projection {
    /// The weight row of presynaptic channel `ci` at kernel offset `k`.
    #[inline(always)]
    pub fn row(&self, k: usize, ci: usize) -> &[f32] {
        let start = (k * self.c_in + ci) * self.c_out;
        &self.weight[start..start + self.c_out]
    }

    /// Flat kernel index of per-axis kernel indices.
    #[inline(always)]
    pub fn k_index(&self, kz: u32, ky: u32, kx: u32) -> usize {
        let [_, sy, sx] = self.kernel.size;
        (kz as usize * sy + ky as usize) * sx + kx as usize
    }

    /// In-range synapses (padding excluded), counted by enumerating the tables.
    pub fn synapses(&self) -> u64 {
        self.fwd.iter().map(|t| t.links() as u64).product::<u64>() * (self.c_in * self.c_out) as u64
    }

    /// Largest number of synapses out of one presynaptic neuron.
    pub fn max_fan_out(&self) -> u64 {
        self.fwd
            .iter()
            .map(|t| t.max_links() as u64)
            .product::<u64>()
            * self.c_out as u64
    }

    /// Largest number of synapses into one postsynaptic neuron.
    pub fn max_fan_in(&self) -> u64 {
        self.inv
            .iter()
            .map(|t| t.max_links() as u64)
            .product::<u64>()
            * self.c_in as u64
    }

    /// Bytes of weights and tables.
    pub fn bytes(&self) -> usize {
        self.weight.len() * 4
            + self
                .fwd
                .iter()
                .chain(&self.inv)
                .map(AxisTable::bytes)
                .sum::<usize>()
    }
}

/// A delay setting for every projection (single projections can be set
/// through `Projection::delay`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Delays {
    /// Every delay 0: the float model (the default).
    #[default]
    None,
    /// One step per projection, as Lava's layers deliver.
    PerLayer,
    /// `d` steps on every projection.
    Uniform(usize),
}

/// The compiled network.
#[derive(Debug, Clone)]
pub struct SynapticGraph {
    pub name: String,
    /// Unique per compilation (clones share it): engines key reusable state by it.
    pub id: u64,
    /// Population 0 is the voxel input; the rest follow the model's layer
    /// order, which is a topological order.
    pub pops: Vec<Population>,
    pub projs: Vec<Projection>,
}

/// A fresh graph id (`SynapticGraph::id`).
fn next_id() -> u64 {
    static NEXT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl SynapticGraph {
    /// Compiles a network.
    pub fn compile(net: &Network) -> Result<Self> {
        let t = &net.topology;
        let mut pops: Vec<Population> = Vec::new();
        let mut pop_of_node: Vec<Option<PopId>> = vec![None; t.nodes.len()];
        for (i, n) in t.nodes.iter().enumerate() {
            if i > 0 && n.op == OpName::Concat {
                continue;
            }
            let kind = if i == 0 {
                PopKind::Input
            } else {
                match n.activation {
                    None => PopKind::Readout,
                    Some(Activation::Lif) => PopKind::Lif(t.lif),
                    Some(Activation::Relu) => PopKind::Relu,
                }
            };
            let bias = net.layers[i]
                .as_ref()
                .map(|b| b.bias.clone())
                .unwrap_or_default();
            pop_of_node[i] = Some(PopId::new(pops.len()));
            pops.push(Population {
                name: n.name.clone(),
                node: NodeId::new(i),
                grid: n.out_grid,
                channels: n.out_channels,
                kind,
                bias,
                bn: n.bn.is_some(),
                incoming: vec![],
                outgoing: vec![],
            });
        }
        let mut projs = Vec::new();
        for (i, n) in t.nodes.iter().enumerate().skip(1) {
            let (Some(kernel), Some(bound)) = (n.kernel, &net.layers[i]) else {
                continue;
            };
            let dst = pop_of_node[i].expect("weighted layers are populations");
            let src_node = n.inputs[0];
            // A concat feeds the consumer through one projection per input.
            let sources: Vec<(NodeId, usize, usize)> = if t.nodes[src_node].op == OpName::Concat {
                let mut off = 0;
                t.nodes[src_node]
                    .inputs
                    .iter()
                    .map(|&s| {
                        let c = t.nodes[s].out_channels;
                        off += c;
                        (s, off - c, c)
                    })
                    .collect()
            } else {
                vec![(src_node, 0, n.in_channels)]
            };
            for (s, off, c_in) in sources {
                let src = pop_of_node[s.index()].ok_or_else(|| {
                    Error::model(
                        &t.source,
                        Place::Layer(n.name.clone()),
                        format!("input `{}` is not a population", t.nodes[s].name),
                    )
                })?;
                let sg = pops[src].grid;
                let dg = pops[dst].grid;
                let tables: Vec<(AxisTable, AxisTable)> = (0..3)
                    .map(|a| kernel.axis_tables(a, sg.dims()[a], dg.dims()[a]))
                    .collect();
                let [(fz, iz), (fy, iy), (fx, ix)]: [(AxisTable, AxisTable); 3] =
                    tables.try_into().expect("three axes");
                // Slice this source's input channels out of the consumer's weights.
                let c_all = n.in_channels;
                let c_out = n.out_channels;
                let mut weight = Vec::with_capacity(kernel.volume() * c_in * c_out);
                for k in 0..kernel.volume() {
                    let base = (k * c_all + off) * c_out;
                    weight.extend_from_slice(&bound.weight[base..base + c_in * c_out]);
                }
                let name = if off > 0 || c_in != c_all {
                    format!("{}<-{}", n.name, t.nodes[s].name)
                } else {
                    n.name.clone()
                };
                let dims = sg.dims();
                let direct = [0, 1, 2].map(|a| {
                    let k = kernel.size[a];
                    let t = [&fz, &fy, &fx][a];
                    let mut d = vec![u32::MAX; dims[a] * k];
                    for i in 0..dims[a] {
                        for &(o, kk) in t.of(i) {
                            d[i * k + kk as usize] = o;
                        }
                    }
                    d
                });
                let k_order = [0, 1, 2].map(|a| {
                    let k = kernel.size[a] as u32;
                    if kernel.transposed {
                        (0..k).rev().collect()
                    } else {
                        (0..k).collect()
                    }
                });
                projs.push(Projection {
                    name,
                    op: n.op,
                    direct,
                    k_order,
                    src,
                    dst,
                    c_in,
                    c_out,
                    kernel,
                    src_grid: sg,
                    dst_grid: dg,
                    fwd: [fz, fy, fx],
                    inv: [iz, iy, ix],
                    weight,
                    delay: 0,
                });
            }
        }
        for (j, p) in projs.iter().enumerate() {
            pops[p.dst].incoming.push(j);
            pops[p.src].outgoing.push(j);
        }
        for p in &mut pops {
            p.incoming.sort_by_key(|&j| projs[j].src);
        }
        Ok(SynapticGraph {
            name: t.name.clone(),
            id: next_id(),
            pops,
            projs,
        })
    }

    /// The first `n` populations and the projections among them, as a graph
    /// of its own (a new `id`). Populations are in topological order, so
    /// each kept population keeps every input: its spikes equal those of
    /// the whole graph's run on the same inputs. `None` when `n` is 0 or
    /// more than the populations.
    pub fn prefix(&self, n: usize) -> Option<SynapticGraph> {
        if n == 0 || n > self.pops.len() {
            return None;
        }
        // Projections keep their order, so the kept ones are renumbered
        // by their rank among the kept.
        let kept: Vec<usize> = (0..self.projs.len())
            .filter(|&j| self.projs[j].dst.index() < n)
            .collect();
        let mut new_index = vec![usize::MAX; self.projs.len()];
        for (i, &j) in kept.iter().enumerate() {
            new_index[j] = i;
        }
        let pops = self.pops[..n]
            .iter()
            .map(|p| {
                let keep = |list: &[usize]| -> Vec<usize> {
                    list.iter()
                        .filter(|&&j| new_index[j] != usize::MAX)
                        .map(|&j| new_index[j])
                        .collect()
                };
                Population {
                    incoming: keep(&p.incoming),
                    outgoing: keep(&p.outgoing),
                    ..p.clone()
                }
            })
            .collect();
        Some(SynapticGraph {
            name: self.name.clone(),
            id: next_id(),
            pops,
            projs: kept.iter().map(|&j| self.projs[j].clone()).collect(),
        })
    }

    /// Sets every projection's synaptic delay. `Delays::PerLayer` gives each
    /// projection one step, as Lava delivers a layer's output one step later.
    pub fn set_delays(&mut self, delays: Delays) {
        for p in &mut self.projs {
            p.delay = match delays {
                Delays::None => 0,
                Delays::PerLayer => 1,
                Delays::Uniform(d) => d,
            };
        }
    }

    /// The largest synaptic delay.
    pub fn max_delay(&self) -> usize {
        self.projs.iter().map(|p| p.delay).max().unwrap_or(0)
    }

    /// The population called `name` (a name from the user: a setting or a
    /// model file; between index spaces use `pop_of` and `node_of`).
    pub fn pop(&self, name: &str) -> Option<PopId> {
        self.pops
            .iter()
            .position(|p| p.name == name)
            .map(PopId::new)
    }

    /// The population that topology node `node` compiles to: `None` for a
    /// concat (compiled away) or a node of another topology.
    pub fn pop_of(&self, node: NodeId) -> Option<PopId> {
        // Populations are in node order (`compile` skips only concats).
        self.pops
            .binary_search_by_key(&node, |p| p.node)
            .ok()
            .map(PopId::new)
    }

    /// The topology node of population `pop`.
    pub fn node_of(&self, pop: PopId) -> NodeId {
        self.pops[pop].node
    }

    /// Every population's id, in order.
    pub fn pop_ids(&self) -> impl Iterator<Item = PopId> {
        (0..self.pops.len()).map(PopId::new)
    }

    /// Populations whose output is a readout map, in order.
    pub fn readouts(&self) -> Vec<PopId> {
        self.pop_ids()
            .filter(|&p| self.pops[p].kind == PopKind::Readout)
            .collect()
    }

    /// Bytes of weights and tables.
    pub fn bytes(&self) -> usize {
        self.projs.iter().map(Projection::bytes).sum::<usize>()
            + self.pops.iter().map(|p| p.bias.len() * 4).sum::<usize>()
    }
}

/// A printable summary: populations, projections with synapses, fan-in and
/// fan-out, and memory.
pub fn describe(g: &SynapticGraph, t: &crate::model::topology::Topology) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "model {} ({} parameters incl. BatchNorm statistics)",
        g.name,
        t.parameter_count()
    );
    let _ = writeln!(s, "\npopulations");
    let _ = writeln!(
        s,
        "{:<16} {:<10} {:>12} {:>5} {:>12}",
        "name", "kind", "grid", "ch", "neurons"
    );
    let mut neurons = 0;
    for p in &g.pops {
        let kind = match p.kind {
            PopKind::Input => "input",
            PopKind::Lif(_) => "lif",
            PopKind::Relu => "relu",
            PopKind::Readout => "readout",
        };
        neurons += if p.kind == PopKind::Input {
            0
        } else {
            p.neurons()
        };
        let _ = writeln!(
            s,
            "{:<16} {:<10} {:>12} {:>5} {:>12}",
            p.name,
            kind,
            p.grid.to_string(),
            p.channels,
            p.neurons()
        );
    }
    let _ = writeln!(
        s,
        "{:<16} {:<10} {:>12} {:>5} {:>12}",
        "total", "", "", "", neurons
    );
    let _ = writeln!(s, "\nprojections");
    let _ = writeln!(
        s,
        "{:<28} {:<16} {:>9} {:>15} {:>11} {:>11} {:>11}",
        "name", "source", "kernel", "synapses", "max fan-in", "max fan-out", "bytes"
    );
    let mut syn = 0u64;
    for p in &g.projs {
        syn += p.synapses();
        let k = p.kernel.size;
        let _ = writeln!(
            s,
            "{:<28} {:<16} {:>9} {:>15} {:>11} {:>11} {:>11}",
            p.name,
            g.pops[p.src].name,
            format!("{}x{}x{}", k[0], k[1], k[2]),
            p.synapses(),
            p.max_fan_in(),
            p.max_fan_out(),
            p.bytes()
        );
    }
    let _ = writeln!(s, "{:<28} {:<16} {:>9} {:>15}", "total", "", "", syn);
    // Event-engine state if every site were tracked and had input in one
    // step: a membrane per neuron, a step accumulator per neuron of the
    // largest population, 8 bytes per site. A frame holds the part its
    // spikes reach.
    let (mut state, mut acc) = (0usize, 0usize);
    for p in &g.pops {
        if p.kind != PopKind::Input {
            state += p.neurons() * 4 + p.grid.sites() * 8;
            acc = acc.max(p.neurons() * 4);
        }
    }
    let _ = writeln!(
        s,
        "\nmemory: weights and tables {:.1} MiB; event-engine state at most {:.1} MiB (every site tracked)",
        g.bytes() as f64 / 1048576.0,
        (state + acc) as f64 / 1048576.0
    );
    s
}

impl SynapticGraph {
    /// The head output of the readout populations: `sums` holds, per readout
    /// population (in `readouts()` order), its values summed over `steps`
    /// time steps; each map is their mean (the authors' code averages). The
    /// engines and the trainer (steps = 1) read out through this one rule.
    pub fn head_output(
        &self,
        sums: &[(PopId, Vec<f32>)],
        steps: usize,
    ) -> crate::output::HeadOutput {
        let mut maps = Vec::new();
        let (mut y, mut x) = (0, 0);
        let t = steps as f32;
        for (p, sum) in sums {
            let pop = &self.pops[*p];
            debug_assert_eq!(pop.kind, PopKind::Readout);
            y = pop.grid.y;
            x = pop.grid.x;
            maps.push(crate::output::ReadoutMap {
                name: pop.name.clone(),
                channels: pop.channels,
                data: sum.iter().map(|v| v / t).collect(),
            });
        }
        crate::output::HeadOutput { y, x, maps }
    }
}
