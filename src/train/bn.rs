//! BatchNorm over a batch of channels-last maps (statistics over every
//! sample and every site, as PyTorch's BatchNorm on dense N x C x ... maps).
//!
//! Shape contract: `xs[b][site * c + ch]`. Training mode normalises with the
//! batch mean and biased variance and updates the running statistics with
//! momentum `m`: `running = (1 - m) * running + m * stat`, the variance
//! unbiased (`n / (n - 1)`), as `torch.nn.BatchNorm*d`. Eval mode uses the
//! running statistics, folded into the conv by the simulator's fold. Statistics are summed in f64, sample by sample in
//! batch order, so results do not depend on the thread count.

use crate::model::network::fold_bn;

/// Learnable parameters and running statistics of one BatchNorm.
#[derive(Debug, Clone, PartialEq)]
pub struct BnState {
    pub running_mean: Vec<f32>,
    pub running_var: Vec<f32>,
}

/// What the backward pass needs from a training-mode forward pass.
#[derive(Debug, Clone)]
pub struct BnCache {
    /// Normalised values, per sample, same layout as the input.
    pub xhat: Vec<Vec<f32>>,
    /// `1 / sqrt(var + eps)` per channel.
    pub inv_std: Vec<f32>,
}

/// Per-channel batch mean and biased variance (two passes, f64).
pub fn batch_stats(xs: &[&[f32]], c: usize) -> (Vec<f64>, Vec<f64>, usize) {
    let mut sum = vec![0.0f64; c];
    let mut n = 0usize;
    for x in xs {
        for row in x.chunks_exact(c) {
            for (s, v) in sum.iter_mut().zip(row) {
                *s += *v as f64;
            }
        }
        n += x.len() / c;
    }
    let nf = n.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
    let mut sq = vec![0.0f64; c];
    for x in xs {
        for row in x.chunks_exact(c) {
            for ((s, v), m) in sq.iter_mut().zip(row).zip(&mean) {
                let d = *v as f64 - m;
                *s += d * d;
            }
        }
    }
    let var = sq.iter().map(|s| s / nf).collect();
    (mean, var, n)
}

/// Training-mode forward: returns the outputs and the cache, and updates
/// `state`'s running statistics.
pub fn forward_train(
    xs: &[&[f32]],
    c: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
    momentum: f64,
    state: &mut BnState,
) -> (Vec<Vec<f32>>, BnCache) {
    let (mean, var, n) = batch_stats(xs, c);
    let inv_std: Vec<f32> = var
        .iter()
        .map(|v| (1.0 / (v + eps).sqrt()) as f32)
        .collect();
    let unbias = if n > 1 {
        n as f64 / (n - 1) as f64
    } else {
        1.0
    };
    for ch in 0..c {
        let rm = state.running_mean[ch] as f64;
        let rv = state.running_var[ch] as f64;
        state.running_mean[ch] = ((1.0 - momentum) * rm + momentum * mean[ch]) as f32;
        state.running_var[ch] = ((1.0 - momentum) * rv + momentum * var[ch] * unbias) as f32;
    }
    let meanf: Vec<f32> = mean.iter().map(|&m| m as f32).collect();
    let mut ys = Vec::with_capacity(xs.len());
    let mut xhats = Vec::with_capacity(xs.len());
    for x in xs {
        let mut xh = vec![0.0f32; x.len()];
        let mut y = vec![0.0f32; x.len()];
        for ((r, h), o) in x
            .chunks_exact(c)
            .zip(xh.chunks_exact_mut(c))
            .zip(y.chunks_exact_mut(c))
        {
            for ch in 0..c {
                let v = (r[ch] - meanf[ch]) * inv_std[ch];
                h[ch] = v;
                o[ch] = gamma[ch] * v + beta[ch];
            }
        }
        xhats.push(xh);
        ys.push(y);
    }
    (
        ys,
        BnCache {
            xhat: xhats,
            inv_std,
        },
    )
}

/// Eval mode: the BatchNorm with its running statistics folded into the
/// conv before it (`weight` in the delivery layout, `bias` `(c_out)`) by the
/// simulator's own rule, `model::network::fold_bn`.
pub fn fold_eval(
    weight: &[f32],
    bias: &[f32],
    gamma: &[f32],
    beta: &[f32],
    state: &BnState,
    eps: f64,
) -> (Vec<f32>, Vec<f32>) {
    let (mut w, mut b) = (weight.to_vec(), bias.to_vec());
    fold_bn(
        &mut w,
        &mut b,
        gamma,
        beta,
        &state.running_mean,
        &state.running_var,
        eps,
    );
    (w, b)
}

/// Training-mode backward. `gs[b]` is `dL/dy`; returns `dL/dx` per sample
/// and adds `dL/dgamma`, `dL/dbeta` to `dgamma`, `dbeta`:
/// `dx = gamma * inv_std * (g - mean(g) - xhat * mean(g * xhat))`.
pub fn backward_train(
    gs: &[&[f32]],
    cache: &BnCache,
    c: usize,
    gamma: &[f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) -> Vec<Vec<f32>> {
    let mut sg = vec![0.0f64; c];
    let mut sgx = vec![0.0f64; c];
    let mut n = 0usize;
    for (g, xh) in gs.iter().zip(&cache.xhat) {
        for (gr, hr) in g.chunks_exact(c).zip(xh.chunks_exact(c)) {
            for ch in 0..c {
                sg[ch] += gr[ch] as f64;
                sgx[ch] += gr[ch] as f64 * hr[ch] as f64;
            }
        }
        n += g.len() / c;
    }
    for ch in 0..c {
        dgamma[ch] += sgx[ch] as f32;
        dbeta[ch] += sg[ch] as f32;
    }
    let nf = n.max(1) as f64;
    let mg: Vec<f32> = sg.iter().map(|s| (s / nf) as f32).collect();
    let mgx: Vec<f32> = sgx.iter().map(|s| (s / nf) as f32).collect();
    let k: Vec<f32> = (0..c).map(|ch| gamma[ch] * cache.inv_std[ch]).collect();
    gs.iter()
        .zip(&cache.xhat)
        .map(|(g, xh)| {
            let mut dx = vec![0.0f32; g.len()];
            for ((d, gr), hr) in dx
                .chunks_exact_mut(c)
                .zip(g.chunks_exact(c))
                .zip(xh.chunks_exact(c))
            {
                for ch in 0..c {
                    d[ch] = k[ch] * (gr[ch] - mg[ch] - hr[ch] * mgx[ch]);
                }
            }
            dx
        })
        .collect()
}
