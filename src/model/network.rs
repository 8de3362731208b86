//! Stage 2 of the pipeline: a topology with its weights bound and every
//! BatchNorm folded into the conv before it.
//!
//! Shape contract: for each weighted layer, `weight` in the delivery layout
//! `[kz][ky][kx][c_in][c_out]` and `bias` `(c_out)`, with
//! `scale = gamma / sqrt(running_var + eps)`,
//! `weight' = weight * scale[c_out]`, `bias' = (bias - running_mean) * scale + beta`
//! (computed in f64, stored as f32).

use super::topology::{OpName, Topology};
use super::weights::TensorMap;
use crate::error::{Error, Result};
use crate::ops;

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
            msg: "missing".into(),
        })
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
                    msg: format!("has {} values; layer `{}` needs {expect}", wt.len(), l.name),
                });
            }
            let mut weight = match l.op {
                OpName::Conv3d | OpName::ToBev => ops::to_delivery_layout(
                    wt,
                    ci,
                    co,
                    k.size,
                    ops::conv3d::torch_index(ci, k.size),
                ),
                OpName::ConvTranspose2d => ops::to_delivery_layout(
                    wt,
                    ci,
                    co,
                    k.size,
                    ops::conv_transpose2d::torch_index(co, k.size),
                ),
                OpName::Conv2d => ops::to_delivery_layout(
                    wt,
                    ci,
                    co,
                    k.size,
                    ops::conv2d::torch_index(ci, k.size),
                ),
                OpName::Concat => unreachable!("concat has no kernel"),
            };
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
                        msg: format!("channel {c} is negative ({})", var[c]),
                    });
                }
                let scale: Vec<f64> = (0..co)
                    .map(|c| gamma[c] as f64 / (var[c] as f64 + topology.bn_eps).sqrt())
                    .collect();
                for row in weight.chunks_exact_mut(co) {
                    for (v, s) in row.iter_mut().zip(&scale) {
                        *v = (*v as f64 * s) as f32;
                    }
                }
                for c in 0..co {
                    bias[c] = ((b[c] as f64 - mean[c] as f64) * scale[c] + beta[c] as f64) as f32;
                }
            }
            layers.push(Some(BoundLayer { weight, bias }));
        }
        Ok(Network { topology, layers })
    }
}
