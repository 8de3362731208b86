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

use super::act::{self, Surrogate};
use super::bn::{self, BnCache, BnState};
use super::conv::{active_rows, from_delivery_layout, ConvGeom};
use super::par::par_map;
use crate::error::{Error, Result};
use crate::input::VoxelFrame;
use crate::model::topology::{OpName, Topology};
use crate::model::weights::{Tensor, TensorMap};
use crate::neuron::{Activation, InitMode};
use crate::ops;
use crate::output::{HeadOutput, ReadoutMap};

/// BatchNorm momentum (PyTorch's default).
pub const BN_MOMENTUM: f64 = 0.1;

/// Batch statistics (training) or running statistics (evaluation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Train,
    Eval,
}

#[derive(Debug, Clone)]
struct Slot {
    geom: ConvGeom,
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
    slots: Vec<Option<Slot>>,
}

/// Cached values of one node for every sample of a batch.
#[derive(Debug, Clone, Default)]
pub struct NodeCache {
    /// The node's output (activation, or readout value).
    pub out: Vec<Vec<f32>>,
    /// Pre-activation values (BatchNorm output) of activation layers.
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
        msg: "missing from the checkpoint".into(),
    })
}

fn torch_index(
    op: OpName,
    ci: usize,
    co: usize,
    k: [usize; 3],
) -> Box<dyn Fn(usize, usize, usize, usize, usize) -> usize> {
    match op {
        OpName::ConvTranspose2d => Box::new(ops::conv_transpose2d::torch_index(co, k)),
        OpName::Conv2d => Box::new(ops::conv2d::torch_index(ci, k)),
        _ => Box::new(ops::conv3d::torch_index(ci, k)),
    }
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
            return Err(Error::Config(format!(
                "model {}: training runs T = 1 from u0 = 0; set [neuron] init = \"zero\"",
                topology.name
            )));
        }
        let mut params = Vec::new();
        let mut names = Vec::new();
        let mut slots = Vec::new();
        let mut bn_state = Vec::new();
        for l in &topology.nodes {
            let (Some(k), Some(w)) = (l.kernel, &l.weight) else {
                slots.push(None);
                bn_state.push(None);
                continue;
            };
            let (ci, co) = (l.in_channels, l.out_channels);
            let geom = ConvGeom::new(&k, ci, co, l.in_grid, l.out_grid);
            let wt = get(map, &format!("{w}.weight"))?;
            if wt.data.len() != geom.weight_len() {
                return Err(Error::Tensor {
                    name: format!("{w}.weight"),
                    msg: format!(
                        "has {} values; layer `{}` needs {}",
                        wt.data.len(),
                        l.name,
                        geom.weight_len()
                    ),
                });
            }
            let delivery = ops::to_delivery_layout(
                &wt.data,
                ci,
                co,
                k.size,
                torch_index(l.op, ci, co, k.size),
            );
            let vec_of = |name: String| -> Result<Vec<f32>> {
                let t = get(map, &name)?;
                if t.data.len() != co {
                    return Err(Error::Tensor {
                        name,
                        msg: format!("has {} values; layer `{}` needs {co}", t.data.len(), l.name),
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
            slots.push(Some(Slot {
                geom,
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
            let torch = from_delivery_layout(
                &self.params[slot.weight],
                ci,
                co,
                k.size,
                torch_index(l.op, ci, co, k.size),
            );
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

    /// Zero gradients shaped like `params`.
    pub fn zero_grads(&self) -> Vec<Vec<f32>> {
        self.params.iter().map(|p| vec![0.0; p.len()]).collect()
    }

    fn threshold(&self) -> f32 {
        self.topology.lif.threshold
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
                    msg: format!(
                        "voxel input is {} x {}; the model needs {} x {}",
                        f.channels, f.grid, c0, g0
                    ),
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
        let thr = self.threshold();
        let eps = self.topology.bn_eps;
        for li in 1..self.topology.nodes.len() {
            let l = self.topology.nodes[li].clone();
            if l.op == OpName::Concat {
                let mut cache = NodeCache::default();
                let chans: Vec<usize> = l
                    .inputs
                    .iter()
                    .map(|&j| self.topology.nodes[j].out_channels)
                    .collect();
                let sites = l.out_grid.sites();
                for b in 0..batch {
                    let mut out = Vec::with_capacity(sites * l.out_channels);
                    for s in 0..sites {
                        for (&j, &c) in l.inputs.iter().zip(&chans) {
                            out.extend_from_slice(&nodes[j].out[b][s * c..(s + 1) * c]);
                        }
                    }
                    cache.active.push(active_rows(&out, l.out_channels));
                    cache.out.push(out);
                }
                nodes.push(cache);
                continue;
            }
            let slot = self.slots[li].as_ref().expect("weighted layer has a slot");
            let src = &nodes[l.inputs[0]];
            let (w, bias) = (&self.params[slot.weight], &self.params[slot.bias]);
            let pre: Vec<Vec<f32>> = par_map(self.threads, batch, |b| {
                slot.geom.forward(&src.out[b], &src.active[b], w, bias)
            });
            let c = l.out_channels;
            let mut cache = NodeCache::default();
            let x = match (slot.bn, self.bn_state[li].as_mut()) {
                (Some((gi, bi)), Some(state)) => {
                    let (gamma, beta) = (&self.params[gi], &self.params[bi]);
                    match mode {
                        Mode::Train => {
                            let refs: Vec<&[f32]> = pre.iter().map(|v| v.as_slice()).collect();
                            let (ys, bc) =
                                bn::forward_train(&refs, c, gamma, beta, eps, BN_MOMENTUM, state);
                            cache.bn = Some(bc);
                            ys
                        }
                        Mode::Eval => pre
                            .iter()
                            .map(|p| bn::forward_eval(p, c, gamma, beta, eps, state))
                            .collect(),
                    }
                }
                _ => pre,
            };
            match l.activation {
                Some(a) => {
                    for xb in &x {
                        let out: Vec<f32> = xb.iter().map(|&v| act::forward(a, v, thr)).collect();
                        cache.active.push(active_rows(&out, c));
                        cache.out.push(out);
                    }
                    cache.x = x;
                }
                None => {
                    for xb in x {
                        cache.active.push(active_rows(&xb, c));
                        cache.out.push(xb);
                    }
                }
            }
            nodes.push(cache);
        }
        Ok(Forward { mode, batch, nodes })
    }

    /// The readout maps of sample `b`, as the simulator reports them.
    pub fn head_output(&self, fwd: &Forward, b: usize) -> HeadOutput {
        let mut maps = Vec::new();
        let (mut y, mut x) = (0, 0);
        for (li, l) in self.topology.nodes.iter().enumerate() {
            if !l.is_readout() {
                continue;
            }
            y = l.out_grid.y;
            x = l.out_grid.x;
            maps.push(ReadoutMap {
                name: l.name.clone(),
                channels: l.out_channels,
                data: fwd.nodes[li].out[b].clone(),
            });
        }
        HeadOutput { y, x, maps }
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
            let l = &self.topology.nodes[li];
            if l.op == OpName::Concat {
                let chans: Vec<usize> = l
                    .inputs
                    .iter()
                    .map(|&j| self.topology.nodes[j].out_channels)
                    .collect();
                for (k, &j) in l.inputs.iter().enumerate() {
                    let off: usize = chans[..k].iter().sum();
                    let c = chans[k];
                    let parts: Vec<Vec<f32>> = g
                        .iter()
                        .map(|gb| {
                            gb.chunks_exact(l.out_channels)
                                .flat_map(|r| r[off..off + c].iter().copied())
                                .collect()
                        })
                        .collect();
                    accumulate(&mut dout[j], parts);
                }
                continue;
            }
            let slot = self.slots[li].as_ref().expect("weighted layer has a slot");
            let cache = &fwd.nodes[li];
            let c = l.out_channels;
            // Through the activation (surrogate for LIF).
            let gx: Vec<Vec<f32>> = match l.activation {
                Some(_) => {
                    let dv = derivs[li]
                        .take()
                        .unwrap_or_else(|| self.derivative(fwd, li));
                    g.iter()
                        .zip(&dv)
                        .map(|(gb, db)| gb.iter().zip(db).map(|(&d, &v)| d * v).collect())
                        .collect()
                }
                None => g,
            };
            // Through BatchNorm.
            let gpre: Vec<Vec<f32>> = match (slot.bn, &cache.bn) {
                (Some((gi, bi)), Some(bc)) => {
                    let refs: Vec<&[f32]> = gx.iter().map(|v| v.as_slice()).collect();
                    let (mut dg, mut db) = (vec![0.0f32; c], vec![0.0f32; c]);
                    let r = bn::backward_train(&refs, bc, c, &self.params[gi], &mut dg, &mut db);
                    grads[gi] = dg;
                    grads[bi] = db;
                    r
                }
                _ => gx,
            };
            // Through the conv: weight gradients per sample, summed in order.
            let j = l.inputs[0];
            let src = &fwd.nodes[j];
            let need_input = j != 0;
            let need: Option<Vec<Vec<bool>>> = need_input.then(|| {
                let lj = &self.topology.nodes[j];
                if lj.activation.is_some() {
                    let dv = derivs[j].get_or_insert_with(|| self.derivative(fwd, j));
                    let m: Vec<Vec<bool>> = dv
                        .iter()
                        .map(|db| active_rows(db, lj.out_channels))
                        .collect();
                    m
                } else {
                    vec![vec![true; lj.out_grid.sites()]; batch]
                }
            });
            let w = &self.params[slot.weight];
            let geom = &slot.geom;
            let wlen = w.len();
            let wt = if need_input {
                geom.transpose_weight(w)
            } else {
                Vec::new()
            };
            let per: Vec<SampleGrads> = par_map(self.threads, batch, |b| {
                let mut dw = vec![0.0f32; wlen];
                let mut db = vec![0.0f32; c];
                geom.backward_weight(&src.out[b], &src.active[b], &gpre[b], &mut dw, &mut db);
                let dx = need.as_ref().map(|nd| {
                    let mut dx = vec![0.0f32; src.out[b].len()];
                    geom.backward_input(&gpre[b], &wt, &nd[b], &mut dx);
                    dx
                });
                (dw, db, dx)
            });
            let mut dxs = Vec::with_capacity(batch);
            for (dw, db, dx) in per {
                add(&mut grads[slot.weight], &dw);
                add(&mut grads[slot.bias], &db);
                if let Some(d) = dx {
                    dxs.push(d);
                }
            }
            if need_input {
                accumulate(&mut dout[j], dxs);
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
        let thr = self.threshold();
        let sur = self.surrogate;
        par_map(self.threads, fwd.batch, |b| {
            fwd.nodes[j].x[b]
                .iter()
                .map(|&v| act::grad(a, v, thr, &sur))
                .collect()
        })
    }
}

/// One sample's (weight, bias, input) gradients of a layer.
type SampleGrads = (Vec<f32>, Vec<f32>, Option<Vec<f32>>);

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
