//! Stage 2 of the pipeline: a topology with its weights bound and every
//! BatchNorm folded into the conv before it. This file owns two rules that
//! training shares: the PyTorch <-> delivery weight layouts of each op
//! (`to_delivery`, `to_torch`) and the BatchNorm fold (`bn_scale`,
//! `fold_bn`).
//!
//! Shape contract: for each weighted layer, `weight` in the delivery layout
//! `[kz][ky][kx][c_in][c_out]` and `bias` `(c_out)`, with
//! `scale = gamma / sqrt(running_var + eps)`,
//! `weight' = weight * scale[c_out]`, `bias' = (bias - running_mean) * scale + beta`
//! (computed in f64, stored as f32).

use super::topology::{OpName, Topology};
use super::weights::TensorMap;
use crate::error::{Error, Result, TensorProblem};

/// Folded parameters of one weighted layer (indexed like `Topology::nodes`).
#[derive(Debug, Clone, PartialEq)]
pub struct BoundLayer {
    pub weight: Vec<f32>,
    pub bias: Vec<f32>,
}

/// A topology with folded weights.
#[derive(Debug, Clone)]
pub struct Network {
    pub topology: Topology,
    /// `None` for the input and for concat nodes.
    pub layers: Vec<Option<BoundLayer>>,
}

fn get<'a>(map: &'a TensorMap, name: &str) -> Result<&'a [f32]> {
    map.get(name)
        .map(|t| t.data.as_slice())
        .ok_or_else(|| Error::Tensor {
            name: name.to_string(),
            problem: TensorProblem::Absent,
        })
}

/// A PyTorch weight tensor of `op` in the delivery layout.
pub fn to_delivery(
    op: OpName,
    torch: &[f32],
    c_in: usize,
    c_out: usize,
    k: [usize; 3],
) -> Vec<f32> {
    op.weight_layout(c_in, c_out, k).to_delivery(torch)
}

/// The inverse of `to_delivery`: delivery layout back to PyTorch's.
pub fn to_torch(
    op: OpName,
    delivery: &[f32],
    c_in: usize,
    c_out: usize,
    k: [usize; 3],
) -> Vec<f32> {
    op.weight_layout(c_in, c_out, k).to_torch(delivery)
}

/// Per channel, `gamma / sqrt(var + eps)` in f64: the factor BatchNorm
/// (evaluation mode) multiplies a channel by.
pub fn bn_scale(gamma: &[f32], var: &[f32], eps: f64) -> Vec<f64> {
    gamma
        .iter()
        .zip(var)
        .map(|(&g, &v)| g as f64 / (v as f64 + eps).sqrt())
        .collect()
}

/// Folds an evaluation-mode BatchNorm into the conv before it, in place:
/// `weight` in the delivery layout (`c_out` fastest), `bias` `(c_out)`.
pub fn fold_bn(
    weight: &mut [f32],
    bias: &mut [f32],
    gamma: &[f32],
    beta: &[f32],
    mean: &[f32],
    var: &[f32],
    eps: f64,
) {
    let co = bias.len();
    let scale = bn_scale(gamma, var, eps);
    for row in weight.chunks_exact_mut(co) {
        for (v, s) in row.iter_mut().zip(&scale) {
            *v = (*v as f64 * s) as f32;
        }
    }
    for c in 0..co {
        bias[c] = ((bias[c] as f64 - mean[c] as f64) * scale[c] + beta[c] as f64) as f32;
    }
}

impl Network {
    /// Binds checkpoint tensors (already checked by `weights::load`, or made
    /// by `init`) to the topology and folds BatchNorm.
    pub fn new(topology: Topology, map: &TensorMap) -> Result<Self> {
        let mut layers = Vec::with_capacity(topology.nodes.len());
        for l in &topology.nodes {
            let (Some(k), Some(w)) = (l.kernel, &l.weight) else {
                layers.push(None);
                continue;
            };
            let (ci, co) = (l.in_channels, l.out_channels);
            let wt = get(map, &format!("{w}.weight"))?;
            let expect = ci * co * k.volume();
            if wt.len() != expect {
                return Err(Error::Tensor {
                    name: format!("{w}.weight"),
                    problem: TensorProblem::Length {
                        layer: l.name.clone(),
                        expected: expect,
                        got: wt.len(),
                    },
                });
            }
            let mut weight = to_delivery(l.op, wt, ci, co, k.size);
            let b = get(map, &format!("{w}.bias"))?;
            let mut bias: Vec<f32> = b.to_vec();
            if let Some(bn) = &l.bn {
                let gamma = get(map, &format!("{bn}.weight"))?;
                let beta = get(map, &format!("{bn}.bias"))?;
                let mean = get(map, &format!("{bn}.running_mean"))?;
                let var = get(map, &format!("{bn}.running_var"))?;
                if let Some(c) = (0..co).find(|&c| var[c] < 0.0) {
                    return Err(Error::Tensor {
                        name: format!("{bn}.running_var"),
                        problem: TensorProblem::NegativeVariance {
                            channel: c,
                            value: var[c],
                        },
                    });
                }
                fold_bn(
                    &mut weight,
                    &mut bias,
                    gamma,
                    beta,
                    mean,
                    var,
                    topology.bn_eps,
                );
            }
            layers.push(Some(BoundLayer { weight, bias }));
        }
        Ok(Network { topology, layers })
    }
}
