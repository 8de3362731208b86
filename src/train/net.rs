//! The trainable network: a `Topology` with unfolded parameters (conv
//! weights and biases, BatchNorm gamma / beta and running statistics), a
//! batched forward pass at T = 1 in training or eval mode, and its backward
//! pass.
//!
//! Shape contract: every node's map is one sample, channels-last,
//! `[site * c + ch]`; the readout maps therefore have exactly the
//! `output::HeadOutput` layout. Learnable tensors are `params[i]`, named
//! `param_names[i]` (the checkpoint's `{weight}.weight`, `{weight}.bias`,
//! `{bn}.weight`, `{bn}.bias`); conv weights are held in the delivery layout
//! `[kz][ky][kx][c_in][c_out]` and converted to PyTorch's only in
//! `to_tensors`. Gradients come back in the same shapes as `params`.
//!
//! The wiring is the simulator's: the network is compiled once into a
//! `SynapticGraph`, and every layer sums its incoming `Projection`s in the
//! graph's order (a concat is compiled away into one projection per input,
//! each reading its slice of the consumer's weights), then adds its bias
//! last, as both engines do. In eval mode BatchNorm is folded into the conv
//! by `model::network::fold_bn`, the simulator's own fold, so the eval-mode
//! forward computes the engines' currents up to the order of f32 additions.

use super::act::{self, Surrogate};
use super::bn::{self, BnCache, BnState};
use super::conv::{active_rows, ConvPlan};
use super::lanes;
use crate::error::{Error, InputProblem, Place, Result, TensorProblem};
use crate::graph::{NodeId, PopId, SynapticGraph};
use crate::input::VoxelFrame;
use crate::model::network::{to_delivery, to_torch, Network};
use crate::model::topology::{OpName, Topology};
use crate::model::weights::{Tensor, TensorMap};
use crate::neuron::{Activation, InitMode};
use crate::ops;
use crate::output::HeadOutput;
use crate::par::{par_map, par_map_mut};

/// BatchNorm momentum (PyTorch's default).
pub const BN_MOMENTUM: f64 = 0.1;

/// Batch statistics (training) or running statistics (evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train,
    Eval,
}

/// One incoming projection of a weighted layer.
#[derive(Debug, Clone)]
struct Link {
    /// Index into `SynapticGraph::projs`.
    proj: usize,
    /// Topology node the projection reads.
    src: usize,
    /// First input channel of the layer's weights that it reads.
    offset: usize,
    plan: ConvPlan,
}

#[derive(Debug, Clone)]
struct Slot {
    /// Incoming projections in the graph's accumulation order.
    links: Vec<Link>,
    weight: usize,
    bias: usize,
    /// (gamma, beta) parameter indices.
    bn: Option<(usize, usize)>,
}

/// A network being trained.
#[derive(Debug, Clone)]
pub struct TrainNet {
    pub topology: Topology,
    pub surrogate: Surrogate,
    pub threads: usize,
    pub params: Vec<Vec<f32>>,
    pub param_names: Vec<String>,
    /// Per node, the running statistics of its BatchNorm.
    pub bn_state: Vec<Option<BnState>>,
    /// The compiled wiring (its weights are those of the initial tensors and
    /// are not used: training reads `params`).
    graph: SynapticGraph,
    slots: Vec<Option<Slot>>,
}

/// Cached values of one node for every sample of a batch (empty for a
/// concat, which the graph compiles away).
#[derive(Debug, Clone, Default)]
pub struct NodeCache {
    /// The node's output (activation, or readout value).
    pub out: Vec<Vec<f32>>,
    /// Pre-activation values of activation layers without a training-mode
    /// BatchNorm (with one, they are `gamma * xhat + beta` of `bn`, not
    /// kept).
    pub x: Vec<Vec<f32>>,
    /// Rows of `out` holding a non-zero value.
    pub active: Vec<Vec<bool>>,
    pub bn: Option<BnCache>,
}

/// The result of a forward pass.
#[derive(Debug, Clone)]
pub struct Forward {
    pub mode: Mode,
    pub batch: usize,
    pub nodes: Vec<NodeCache>,
}

fn get<'a>(map: &'a TensorMap, name: &str) -> Result<&'a Tensor> {
    map.get(name).ok_or_else(|| Error::Tensor {
        name: name.to_string(),
        problem: TensorProblem::Absent,
    })
}

/// The incoming projections of node `li`, with the source node and channel
/// offset of each (`ops::concat::offsets` for a concat input).
fn links_of(t: &Topology, g: &SynapticGraph, li: usize, pop: PopId) -> Result<Vec<Link>> {
    let l = &t.nodes[li];
    let input = &t.nodes[l.inputs[0]];
    let concat: Option<(Vec<NodeId>, Vec<usize>)> = (input.op == OpName::Concat).then(|| {
        let chans: Vec<usize> = input
            .inputs
            .iter()
            .map(|&j| t.nodes[j].out_channels)
            .collect();
        (input.inputs.clone(), ops::concat::offsets(&chans).0)
    });
    let mut used = vec![false; input.inputs.len()];
    let mut links = Vec::new();
    for &j in &g.pops[pop].incoming {
        let p = &g.projs[j];
        let name = &g.pops[p.src].name;
        let src = g.node_of(p.src);
        let offset = match &concat {
            Some((inputs, offs)) => {
                let k = (0..inputs.len())
                    .find(|&k| inputs[k] == src && !used[k])
                    .ok_or_else(|| {
                        Error::model(
                            &t.source,
                            Place::Layer(l.name.clone()),
                            format!("projection from `{name}` is not one of its concat inputs"),
                        )
                    })?;
                used[k] = true;
                offs[k]
            }
            None => 0,
        };
        links.push(Link {
            proj: j,
            src: src.index(),
            offset,
            plan: ConvPlan::new(p),
        });
    }
    Ok(links)
}

impl TrainNet {
    /// Binds checkpoint tensors (PyTorch layouts) to a topology. Training
    /// runs T = 1 from u0 = 0, so a model with a random initial membrane is
    /// refused.
    pub fn from_tensors(
        topology: Topology,
        map: &TensorMap,
        surrogate: Surrogate,
        threads: usize,
    ) -> Result<Self> {
        if topology.activation == Activation::Lif && topology.lif.init != InitMode::Zero {
            return Err(Error::model(
                &topology.source,
                Place::key("neuron", "init"),
                "training runs T = 1 from u0 = 0; set init = \"zero\"",
            ));
        }
        let mut params = Vec::new();
        let mut names = Vec::new();
        let mut bn_state = Vec::new();
        let mut unbound = Vec::new();
        for l in &topology.nodes {
            let (Some(k), Some(w)) = (l.kernel, &l.weight) else {
                unbound.push(None);
                bn_state.push(None);
                continue;
            };
            let (ci, co) = (l.in_channels, l.out_channels);
            let wt = get(map, &format!("{w}.weight"))?;
            let want = ci * co * k.volume();
            if wt.data.len() != want {
                return Err(Error::Tensor {
                    name: format!("{w}.weight"),
                    problem: TensorProblem::Length {
                        layer: l.name.clone(),
                        expected: want,
                        got: wt.data.len(),
                    },
                });
            }
            let delivery = to_delivery(l.op, &wt.data, ci, co, k.size);
            let vec_of = |name: String| -> Result<Vec<f32>> {
                let t = get(map, &name)?;
                if t.data.len() != co {
                    return Err(Error::Tensor {
                        name,
                        problem: TensorProblem::Length {
                            layer: l.name.clone(),
                            expected: co,
                            got: t.data.len(),
                        },
                    });
                }
                Ok(t.data.clone())
            };
            let wi = params.len();
            params.push(delivery);
            names.push(format!("{w}.weight"));
            params.push(vec_of(format!("{w}.bias"))?);
            names.push(format!("{w}.bias"));
            let bn = match &l.bn {
                Some(b) => {
                    let gi = params.len();
                    params.push(vec_of(format!("{b}.weight"))?);
                    names.push(format!("{b}.weight"));
                    params.push(vec_of(format!("{b}.bias"))?);
                    names.push(format!("{b}.bias"));
                    bn_state.push(Some(BnState {
                        running_mean: vec_of(format!("{b}.running_mean"))?,
                        running_var: vec_of(format!("{b}.running_var"))?,
                    }));
                    Some((gi, gi + 1))
                }
                None => {
                    bn_state.push(None);
                    None
                }
            };
            unbound.push(Some((wi, bn)));
        }
        let graph = SynapticGraph::compile(&Network::new(topology.clone(), map)?)?;
        let mut slots = Vec::with_capacity(unbound.len());
        for (li, u) in unbound.into_iter().enumerate() {
            let Some((wi, bn)) = u else {
                slots.push(None);
                continue;
            };
            let name = &topology.nodes[li].name;
            let pop = graph.pop_of(NodeId::new(li)).ok_or_else(|| {
                Error::model(
                    &topology.source,
                    Place::Layer(name.clone()),
                    "has no population in the compiled graph",
                )
            })?;
            slots.push(Some(Slot {
                links: links_of(&topology, &graph, li, pop)?,
                weight: wi,
                bias: wi + 1,
                bn,
            }));
        }
        Ok(TrainNet {
            topology,
            surrogate,
            threads: threads.max(1),
            params,
            param_names: names,
            bn_state,
            graph,
            slots,
        })
    }

    /// The checkpoint tensors, PyTorch layouts (what `weights::save` writes).
    pub fn to_tensors(&self) -> TensorMap {
        let mut map = TensorMap::new();
        let exp = crate::model::weights::expected_tensors(&self.topology);
        let shape_of = |name: &str| exp.iter().find(|e| e.name == name).map(|e| e.shape.clone());
        for (li, l) in self.topology.nodes.iter().enumerate() {
            let (Some(slot), Some(k)) = (&self.slots[li], l.kernel) else {
                continue;
            };
            let (ci, co) = (l.in_channels, l.out_channels);
            let wname = &self.param_names[slot.weight];
            let torch = to_torch(l.op, &self.params[slot.weight], ci, co, k.size);
            let shape = shape_of(wname).unwrap_or_else(|| vec![torch.len()]);
            map.insert(wname.clone(), Tensor::new(shape, torch));
            map.insert(
                self.param_names[slot.bias].clone(),
                Tensor::new(vec![co], self.params[slot.bias].clone()),
            );
            if let (Some((g, b)), Some(bn), Some(st)) = (slot.bn, &l.bn, &self.bn_state[li]) {
                map.insert(
                    self.param_names[g].clone(),
                    Tensor::new(vec![co], self.params[g].clone()),
                );
                map.insert(
                    self.param_names[b].clone(),
                    Tensor::new(vec![co], self.params[b].clone()),
                );
                map.insert(
                    format!("{bn}.running_mean"),
                    Tensor::new(vec![co], st.running_mean.clone()),
                );
                map.insert(
                    format!("{bn}.running_var"),
                    Tensor::new(vec![co], st.running_var.clone()),
                );
            }
        }
        map
    }

    /// Runs every projection with `method` (`conv::Method`).
    pub fn set_method(&mut self, method: super::conv::Method) {
        for slot in self.slots.iter_mut().flatten() {
            for link in &mut slot.links {
                link.plan.method = method;
            }
        }
    }

    /// Zero gradients shaped like `params`.
    pub fn zero_grads(&self) -> Vec<Vec<f32>> {
        self.params.iter().map(|p| vec![0.0; p.len()]).collect()
    }

    /// The weights projection `link` of node `li` reads: its slice of the
    /// layer's `[k][c_in][c_out]` weights (borrowed when it reads them all).
    fn link_weight<'w>(&self, li: usize, link: &Link, w: &'w [f32]) -> std::borrow::Cow<'w, [f32]> {
        let l = &self.topology.nodes[li];
        let (c_all, co, ci) = (l.in_channels, l.out_channels, link.plan.c_in);
        if link.offset == 0 && ci == c_all {
            return std::borrow::Cow::Borrowed(w);
        }
        let kvol = w.len() / (c_all * co);
        let mut s = Vec::with_capacity(kvol * ci * co);
        for k in 0..kvol {
            let base = (k * c_all + link.offset) * co;
            s.extend_from_slice(&w[base..base + ci * co]);
        }
        std::borrow::Cow::Owned(s)
    }

    /// Runs a batch of voxel inputs (one per sample) through the network.
    /// In training mode the BatchNorm running statistics are updated.
    pub fn forward(&mut self, inputs: &[&VoxelFrame], mode: Mode) -> Result<Forward> {
        let g0 = self.topology.nodes[0].out_grid;
        let c0 = self.topology.nodes[0].out_channels;
        for (b, f) in inputs.iter().enumerate() {
            if f.grid != g0 || f.channels != c0 {
                return Err(Error::Input {
                    at: format!("batch sample {b}"),
                    problem: InputProblem::VoxelShape {
                        got_channels: f.channels,
                        got_grid: f.grid,
                        need_channels: c0,
                        need_grid: g0,
                    },
                });
            }
        }
        let batch = inputs.len();
        let mut nodes: Vec<NodeCache> = Vec::with_capacity(self.topology.nodes.len());
        let mut input = NodeCache::default();
        for f in inputs {
            let mut x = vec![0.0f32; g0.sites() * c0];
            let mut act = vec![false; g0.sites()];
            for (i, &s) in f.sites.iter().enumerate() {
                let s = s as usize;
                x[s * c0..(s + 1) * c0].copy_from_slice(&f.feats[i * c0..(i + 1) * c0]);
                act[s] = f.feats[i * c0..(i + 1) * c0].iter().any(|&v| v != 0.0);
            }
            input.out.push(x);
            input.active.push(act);
        }
        nodes.push(input);
        let lif = self.topology.lif;
        let eps = self.topology.bn_eps;
        for li in 1..self.topology.nodes.len() {
            let Some(slot) = self.slots[li].as_ref() else {
                // A concat: its consumers read its inputs through their projections.
                nodes.push(NodeCache::default());
                continue;
            };
            let l = &self.topology.nodes[li];
            let c = l.out_channels;
            let (mut w, mut bias) = (
                std::borrow::Cow::Borrowed(self.params[slot.weight].as_slice()),
                std::borrow::Cow::Borrowed(self.params[slot.bias].as_slice()),
            );
            let bn_train = match (slot.bn, self.bn_state[li].as_ref(), mode) {
                (Some((gi, bi)), Some(st), Mode::Eval) => {
                    let (fw, fb) =
                        bn::fold_eval(&w, &bias, &self.params[gi], &self.params[bi], st, eps);
                    (w, bias) = (fw.into(), fb.into());
                    false
                }
                (Some(_), Some(_), Mode::Train) => true,
                _ => false,
            };
            let wl: Vec<_> = slot
                .links
                .iter()
                .map(|k| self.link_weight(li, k, &w))
                .collect();
            let sites = l.out_grid.sites();
            let activation = if bn_train { None } else { l.activation };
            let graph = &self.graph;
            let per: Vec<(Vec<f32>, Option<Vec<f32>>)> = par_map(self.threads, batch, |b| {
                let mut acc = vec![0.0f32; sites * c];
                for (link, wk) in slot.links.iter().zip(&wl) {
                    let src = &nodes[link.src];
                    link.plan.forward_add(
                        &graph.projs[link.proj],
                        &src.out[b],
                        &src.active[b],
                        wk,
                        &mut acc,
                    );
                }
                // The bias last, as the engines add it.
                lanes::add_to_rows(c, &mut acc, &bias);
                match activation {
                    Some(a) => {
                        let out = acc.iter().map(|&v| act::forward(a, v, &lif)).collect();
                        (out, Some(acc))
                    }
                    None => (acc, None),
                }
            });
            drop(wl);
            let mut cache = NodeCache::default();
            if bn_train {
                let (gi, bi) = slot.bn.expect("bn layer");
                let state = self.bn_state[li].as_mut().expect("bn layer");
                let refs: Vec<&[f32]> = per.iter().map(|(v, _)| v.as_slice()).collect();
                let (gamma, beta) = (&self.params[gi], &self.params[bi]);
                // The activation applied in the normalising pass; its
                // input is recomputed from the cache when the backward pass
                // needs it.
                let a = l.activation;
                let (outs, active, bc) = bn::forward_train(
                    &refs,
                    c,
                    gamma,
                    beta,
                    eps,
                    BN_MOMENTUM,
                    state,
                    self.threads,
                    &|v| a.map_or(v, |a| act::forward(a, v, &lif)),
                );
                drop(per);
                cache.bn = Some(bc);
                cache.out = outs;
                cache.active = active;
            } else {
                for (o, x) in per {
                    cache.out.push(o);
                    if let Some(x) = x {
                        cache.x.push(x);
                    }
                }
                cache.active = par_map(self.threads, batch, |b| active_rows(&cache.out[b], c));
            }
            nodes.push(cache);
        }
        Ok(Forward { mode, batch, nodes })
    }

    /// The readout maps of sample `b`, through the simulator's readout rule
    /// (`SynapticGraph::head_output`, one time step).
    pub fn head_output(&self, fwd: &Forward, b: usize) -> HeadOutput {
        let sums: Vec<(PopId, Vec<f32>)> = self
            .graph
            .readouts()
            .into_iter()
            .map(|p| (p, fwd.nodes[self.graph.node_of(p).index()].out[b].clone()))
            .collect();
        self.graph.head_output(&sums, 1)
    }

    /// Back-propagates `readout_grads` (per readout node index, per sample,
    /// `dL/d(map)`) through a training-mode forward pass; returns gradients
    /// shaped like `params`.
    pub fn backward(
        &self,
        fwd: &Forward,
        readout_grads: Vec<(usize, Vec<Vec<f32>>)>,
    ) -> Result<Vec<Vec<f32>>> {
        if fwd.mode != Mode::Train {
            return Err(Error::Config(
                "backward needs a training-mode forward pass".into(),
            ));
        }
        let n = self.topology.nodes.len();
        let batch = fwd.batch;
        let mut dout: Vec<Option<Vec<Vec<f32>>>> = vec![None; n];
        for (li, g) in readout_grads {
            dout[li] = Some(g);
        }
        let mut grads = self.zero_grads();
        // Activation derivatives, computed once per node (needed both for the
        // node's own backward and to mask its producer's input gradient).
        let mut derivs: Vec<Option<Vec<Vec<f32>>>> = vec![None; n];
        for li in (1..n).rev() {
            let Some(g) = dout[li].take() else { continue };
            let Some(slot) = self.slots[li].as_ref() else {
                continue;
            };
            let l = &self.topology.nodes[li];
            let cache = &fwd.nodes[li];
            let c = l.out_channels;
            // Through the activation (surrogate for LIF) and BatchNorm.
            let mut g = g;
            let dv = l.activation.map(|_| {
                derivs[li]
                    .take()
                    .unwrap_or_else(|| self.derivative(fwd, li))
            });
            let gpre: Vec<Vec<f32>> = match (slot.bn, &cache.bn) {
                (Some((gi, bi)), Some(bc)) => {
                    let (mut dg, mut db) = (vec![0.0f32; c], vec![0.0f32; c]);
                    bn::backward_train(
                        &mut g,
                        dv.as_deref(),
                        bc,
                        c,
                        &self.params[gi],
                        &mut dg,
                        &mut db,
                        self.threads,
                    );
                    grads[gi] = dg;
                    grads[bi] = db;
                    g
                }
                _ => {
                    if let Some(dv) = &dv {
                        par_map_mut(self.threads, &mut g, |b, gb| {
                            for (v, d) in gb.iter_mut().zip(&dv[b]) {
                                *v *= d;
                            }
                        });
                    }
                    g
                }
            };
            drop(dv);
            // Input-gradient masks of the sources: where a source's
            // activation derivative is zero its gradient reaches nothing.
            for link in &slot.links {
                let j = link.src;
                if j != 0 && self.topology.nodes[j].activation.is_some() && derivs[j].is_none() {
                    derivs[j] = Some(self.derivative(fwd, j));
                }
            }
            let needs: Vec<Option<Vec<Vec<bool>>>> = slot
                .links
                .iter()
                .map(|link| {
                    let j = link.src;
                    (j != 0).then(|| {
                        let lj = &self.topology.nodes[j];
                        match &derivs[j] {
                            Some(dv) => par_map(self.threads, batch, |b| {
                                active_rows(&dv[b], lj.out_channels)
                            }),
                            None => vec![vec![true; lj.out_grid.sites()]; batch],
                        }
                    })
                })
                .collect();
            let w = &self.params[slot.weight];
            let wl: Vec<_> = slot
                .links
                .iter()
                .map(|k| self.link_weight(li, k, w))
                .collect();
            let wts: Vec<Option<Vec<f32>>> = slot
                .links
                .iter()
                .zip(&wl)
                .map(|(k, wk)| (k.src != 0).then(|| k.plan.transpose_weight(wk)))
                .collect();
            let graph = &self.graph;
            let per: Vec<SampleGrads> = par_map(self.threads, batch, |b| {
                let gb = &gpre[b];
                let live = active_rows(gb, c);
                let db = lanes::column_sums(c, gb);
                let mut parts = Vec::with_capacity(slot.links.len());
                for (k, link) in slot.links.iter().enumerate() {
                    let p = &graph.projs[link.proj];
                    let src = &fwd.nodes[link.src];
                    let mut dw = vec![0.0f32; link.plan.weight_len()];
                    link.plan.backward_weight_add(
                        p,
                        &src.out[b],
                        &src.active[b],
                        gb,
                        &live,
                        &mut dw,
                    );
                    let dx = match (&needs[k], &wts[k]) {
                        (Some(nd), Some(wt)) => {
                            let mut dx = vec![0.0f32; src.out[b].len()];
                            link.plan
                                .backward_input_add(p, gb, &live, &wl[k], wt, &nd[b], &mut dx);
                            Some(dx)
                        }
                        _ => None,
                    };
                    parts.push((dw, dx));
                }
                (db, parts)
            });
            // Reduced in sample order, so the thread count does not matter.
            let (c_all, kvol) = (l.in_channels, w.len() / (l.in_channels * c));
            let mut dxs: Vec<Vec<Vec<f32>>> = vec![Vec::with_capacity(batch); slot.links.len()];
            for (db, parts) in per {
                add(&mut grads[slot.bias], &db);
                for (k, (link, (dw, dx))) in slot.links.iter().zip(parts).enumerate() {
                    let ci = link.plan.c_in;
                    let full = &mut grads[slot.weight];
                    for t in 0..kvol {
                        let base = (t * c_all + link.offset) * c;
                        add(
                            &mut full[base..base + ci * c],
                            &dw[t * ci * c..(t + 1) * ci * c],
                        );
                    }
                    if let Some(d) = dx {
                        dxs[k].push(d);
                    }
                }
            }
            for (link, d) in slot.links.iter().zip(dxs) {
                if link.src != 0 {
                    accumulate(&mut dout[link.src], d);
                }
            }
        }
        Ok(grads)
    }

    /// Per sample, `d out / d x` of node `j`'s activation (the surrogate
    /// for LIF); where it is zero the node's output gradient reaches nothing.
    fn derivative(&self, fwd: &Forward, j: usize) -> Vec<Vec<f32>> {
        let a = self.topology.nodes[j]
            .activation
            .unwrap_or(Activation::Relu);
        let thr = self.topology.lif.threshold;
        match a {
            Activation::Lif => self.derivative_with(fwd, j, &self.surrogate.grad_fn(thr)),
            Activation::Relu => self.derivative_with(fwd, j, &act::grad_fn(a, thr, self.surrogate)),
        }
    }

    /// `f` of node `j`'s activation input, per sample.
    fn derivative_with(
        &self,
        fwd: &Forward,
        j: usize,
        f: &(impl Fn(f32) -> f32 + Sync),
    ) -> Vec<Vec<f32>> {
        let node = &fwd.nodes[j];
        match (&node.bn, self.slots[j].as_ref().and_then(|s| s.bn)) {
            // A training-mode BatchNorm output, recomputed as the forward
            // pass computed it.
            (Some(bc), Some((gi, bi))) => {
                let (gamma, beta) = (&self.params[gi], &self.params[bi]);
                par_map(self.threads, fwd.batch, |b| {
                    act::map_affine(&bc.xhat[b], gamma, beta, f)
                })
            }
            _ => par_map(self.threads, fwd.batch, |b| act::map(&node.x[b], f)),
        }
    }
}

/// One sample's bias gradient and, per incoming projection, its weight
/// gradient and input gradient.
type SampleGrads = (Vec<f32>, Vec<(Vec<f32>, Option<Vec<f32>>)>);

fn add(acc: &mut [f32], v: &[f32]) {
    for (a, b) in acc.iter_mut().zip(v) {
        *a += b;
    }
}

fn accumulate(slot: &mut Option<Vec<Vec<f32>>>, g: Vec<Vec<f32>>) {
    match slot {
        Some(acc) => {
            for (a, b) in acc.iter_mut().zip(&g) {
                add(a, b);
            }
        }
        None => *slot = Some(g),
    }
}
