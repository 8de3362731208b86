//! BatchNorm over a batch of channels-last maps (statistics over every
//! sample and every site, as PyTorch's BatchNorm on dense N x C x ... maps).
//!
//! Shape contract: `xs[b][site * c + ch]`. Training mode normalises with the
//! batch mean and biased variance and updates the running statistics with
//! momentum `m`: `running = (1 - m) * running + m * stat`, the variance
//! unbiased (`n / (n - 1)`), as `torch.nn.BatchNorm*d`. Eval mode uses the
//! running statistics, folded into the conv by the simulator's fold.
//! Statistics are summed in f64 per sample (samples in parallel on up to
//! `threads` workers) and the per-sample sums added in batch order, so
//! results do not depend on the thread count.

use super::lanes;
use crate::model::network::fold_bn;
use crate::par::{par_map, par_map_mut};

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

/// Per-channel sums, in f64, of the values of one sample (`mean: None`) or
/// of their squared deviations from `mean`.
#[inline(always)]
fn channel_sums_body<const C: usize>(c: usize, x: &[f32], mean: Option<&[f64]>) -> Vec<f64> {
    let c = lanes::width::<C>(c);
    let mut s = vec![0.0f64; c];
    match mean {
        None => {
            for row in x.chunks_exact(c) {
                for ch in 0..c {
                    s[ch] += row[ch] as f64;
                }
            }
        }
        Some(m) => {
            let m = &m[..c];
            for row in x.chunks_exact(c) {
                for ch in 0..c {
                    let d = row[ch] as f64 - m[ch];
                    s[ch] += d * d;
                }
            }
        }
    }
    s
}

lanes::channel_pass!(
    /// `channel_sums_body` for `c` channels.
    fn channel_sums(c, x: &[f32], mean: Option<&[f64]>) -> Vec<f64> = channel_sums_body
);

/// Per-channel sums over every sample (`threads` workers), added in batch
/// order.
fn sum_rows(xs: &[&[f32]], c: usize, threads: usize, mean: Option<&[f64]>) -> Vec<f64> {
    let parts = par_map(threads, xs.len(), |b| channel_sums(c, xs[b], mean));
    let mut total = vec![0.0f64; c];
    for p in parts {
        for (t, v) in total.iter_mut().zip(p) {
            *t += v;
        }
    }
    total
}

/// Per-channel batch mean and biased variance (two passes, f64).
pub fn batch_stats(xs: &[&[f32]], c: usize, threads: usize) -> (Vec<f64>, Vec<f64>, usize) {
    let n: usize = xs.iter().map(|x| x.len() / c).sum();
    let nf = n.max(1) as f64;
    let sum = sum_rows(xs, c, threads, None);
    let mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
    let sq = sum_rows(xs, c, threads, Some(&mean));
    let var = sq.iter().map(|s| s / nf).collect();
    (mean, var, n)
}

/// The per-channel constants of one normalisation.
struct Affine<'a> {
    mean: &'a [f32],
    inv_std: &'a [f32],
    gamma: &'a [f32],
    beta: &'a [f32],
}

/// One sample's normalised values, `f` of the BatchNorm output, and the
/// rows of that holding a non-zero value.
#[inline(always)]
fn normalise_body<const C: usize, F: Fn(f32) -> f32>(
    c: usize,
    x: &[f32],
    a: &Affine,
    f: &F,
) -> (Vec<f32>, Vec<bool>, Vec<f32>) {
    let c = lanes::width::<C>(c);
    let (mean, inv_std, gamma, beta) = (&a.mean[..c], &a.inv_std[..c], &a.gamma[..c], &a.beta[..c]);
    let n = x.len();
    assert!(c > 0 && n.is_multiple_of(c), "a map of whole rows");
    // Both outputs are written in full below, so they are not zeroed first
    // (that memset was 2 % of a training step).
    let (mut xh, mut y) = (Vec::<f32>::with_capacity(n), Vec::<f32>::with_capacity(n));
    let mut active = vec![false; n / c];
    for (((r, h), o), live) in x
        .chunks_exact(c)
        .zip(xh.spare_capacity_mut()[..n].chunks_exact_mut(c))
        .zip(y.spare_capacity_mut()[..n].chunks_exact_mut(c))
        .zip(active.iter_mut())
    {
        let mut any = false;
        for ch in 0..c {
            let v = (r[ch] - mean[ch]) * inv_std[ch];
            h[ch].write(v);
            let out = f(gamma[ch] * v + beta[ch]);
            o[ch].write(out);
            any |= out != 0.0;
        }
        *live = any;
    }
    // SAFETY: the loop wrote all `n` values of both (`n` is a multiple of
    // `c`, so the exact chunks cover it).
    unsafe {
        xh.set_len(n);
        y.set_len(n);
    }
    (y, active, xh)
}

lanes::channel_pass!(
    /// `normalise_body` for `c` channels.
    fn normalise<F: Fn(f32) -> f32>(c, x: &[f32], a: &Affine, f: &F) -> (Vec<f32>, Vec<bool>, Vec<f32>) = normalise_body
);

/// Training-mode forward followed by the activation `f` (the identity for
/// the BatchNorm output itself), in one pass over each sample: returns
/// `f(y)` per sample, which of its rows hold a non-zero value, and the
/// cache, and updates `state`'s running statistics. The BatchNorm output
/// `y` is not kept; the backward pass recomputes it from the cache
/// (`act::map_affine`).
#[allow(clippy::too_many_arguments)]
pub fn forward_train(
    xs: &[&[f32]],
    c: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f64,
    momentum: f64,
    state: &mut BnState,
    threads: usize,
    f: &(impl Fn(f32) -> f32 + Sync),
) -> (Vec<Vec<f32>>, Vec<Vec<bool>>, BnCache) {
    let (mean, var, n) = batch_stats(xs, c, threads);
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
    let (mut ys, mut active, mut xhats) = (
        Vec::with_capacity(xs.len()),
        Vec::with_capacity(xs.len()),
        Vec::with_capacity(xs.len()),
    );
    let aff = Affine {
        mean: &meanf,
        inv_std: &inv_std,
        gamma,
        beta,
    };
    for (y, a, xh) in par_map(threads, xs.len(), |b| normalise(c, xs[b], &aff, f)) {
        ys.push(y);
        active.push(a);
        xhats.push(xh);
    }
    (
        ys,
        active,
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

/// Training-mode backward, in place: `gs[b]` times `scale[b]` (the
/// activation's derivative, when given) is `dL/dy`, and is overwritten by
/// `dL/dx`; `dL/dgamma`, `dL/dbeta` are added to `dgamma`, `dbeta`:
/// `dx = gamma * inv_std * (g - mean(g) - xhat * mean(g * xhat))`. The
/// product, the sums and the result take two passes over each sample and
/// no new map.
#[allow(clippy::too_many_arguments)]
pub fn backward_train(
    gs: &mut [Vec<f32>],
    scale: Option<&[Vec<f32>]>,
    cache: &BnCache,
    c: usize,
    gamma: &[f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
    threads: usize,
) {
    let n: usize = gs.iter().map(|g| g.len() / c).sum();
    let parts = par_map_mut(threads, gs, |b, g| {
        backward_sums(c, g, scale.map(|s| s[b].as_slice()), &cache.xhat[b])
    });
    let (mut sg, mut sgx) = (vec![0.0f64; c], vec![0.0f64; c]);
    for (a, b) in parts {
        for ch in 0..c {
            sg[ch] += a[ch];
            sgx[ch] += b[ch];
        }
    }
    for ch in 0..c {
        dgamma[ch] += sgx[ch] as f32;
        dbeta[ch] += sg[ch] as f32;
    }
    let nf = n.max(1) as f64;
    let mg: Vec<f32> = sg.iter().map(|s| (s / nf) as f32).collect();
    let mgx: Vec<f32> = sgx.iter().map(|s| (s / nf) as f32).collect();
    let k: Vec<f32> = (0..c).map(|ch| gamma[ch] * cache.inv_std[ch]).collect();
    par_map_mut(threads, gs, |b, g| {
        backward_apply(c, g, &cache.xhat[b], [&k, &mg, &mgx])
    });
}

/// `g *= scale` (when given) and, per channel, the f64 sums of `g` and of
/// `g * xhat` over one sample.
#[inline(always)]
fn backward_sums_body<const C: usize>(
    c: usize,
    g: &mut [f32],
    scale: Option<&[f32]>,
    xhat: &[f32],
) -> (Vec<f64>, Vec<f64>) {
    let c = lanes::width::<C>(c);
    if let Some(s) = scale {
        for (v, d) in g.iter_mut().zip(s) {
            *v *= d;
        }
    }
    let (mut sg, mut sgx) = (vec![0.0f64; c], vec![0.0f64; c]);
    let (sg_c, sgx_c) = (&mut sg[..c], &mut sgx[..c]);
    for (gr, hr) in g.chunks_exact(c).zip(xhat.chunks_exact(c)) {
        for ch in 0..c {
            sg_c[ch] += gr[ch] as f64;
            sgx_c[ch] += gr[ch] as f64 * hr[ch] as f64;
        }
    }
    (sg, sgx)
}

lanes::channel_pass!(
    /// `backward_sums_body` for `c` channels.
    fn backward_sums(c, g: &mut [f32], scale: Option<&[f32]>, xhat: &[f32]) -> (Vec<f64>, Vec<f64>) = backward_sums_body
);

/// `g = k * (g - mg - xhat * mgx)` per channel over one sample (`kc` holds
/// `k`, `mg`, `mgx`).
#[inline(always)]
fn backward_apply_body<const C: usize>(c: usize, g: &mut [f32], xhat: &[f32], kc: [&[f32]; 3]) {
    let c = lanes::width::<C>(c);
    let (k, mg, mgx) = (&kc[0][..c], &kc[1][..c], &kc[2][..c]);
    for (gr, hr) in g.chunks_exact_mut(c).zip(xhat.chunks_exact(c)) {
        for ch in 0..c {
            gr[ch] = k[ch] * (gr[ch] - mg[ch] - hr[ch] * mgx[ch]);
        }
    }
}

lanes::channel_pass!(
    /// `backward_apply_body` for `c` channels.
    fn backward_apply(c, g: &mut [f32], xhat: &[f32], kc: [&[f32]; 3]) -> () = backward_apply_body
);

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A map of `rows` rows of `c` channels, a third of its values zero.
    fn map(rows: usize, c: usize, seed: u64) -> Vec<f32> {
        let mut r = ChaCha8Rng::seed_from_u64(seed);
        (0..rows * c)
            .map(|_| {
                if r.gen_range(0..3) == 0 {
                    0.0
                } else {
                    r.gen_range(-2.0f32..2.0)
                }
            })
            .collect()
    }

    /// Every dispatched variant (constant width, AVX-512 where present)
    /// gives the bits of the body run with the width read at run time.
    #[test]
    fn each_pass_equals_its_run_time_width_body_bit_for_bit() {
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let bits64 = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        for (c, seed) in [(4, 1), (8, 2), (16, 3), (32, 4), (64, 5), (12, 6)] {
            let x = map(301, c, seed);
            let mean: Vec<f64> = (0..c).map(|ch| ch as f64 * 0.1 - 0.2).collect();
            assert_eq!(
                bits64(&channel_sums(c, &x, None)),
                bits64(&channel_sums_body::<0>(c, &x, None))
            );
            assert_eq!(
                bits64(&channel_sums(c, &x, Some(&mean))),
                bits64(&channel_sums_body::<0>(c, &x, Some(&mean)))
            );
            let p = map(4, c, seed + 10);
            let (m, s, g, b) = (&p[..c], &p[c..2 * c], &p[2 * c..3 * c], &p[3 * c..]);
            let a = Affine {
                mean: m,
                inv_std: s,
                gamma: g,
                beta: b,
            };
            let step = |v: f32| if v > 0.5 { 1.0 } else { 0.0 };
            let (y1, l1, h1) = normalise(c, &x, &a, &step);
            let (y0, l0, h0) = normalise_body::<0, _>(c, &x, &a, &step);
            assert_eq!((bits(&y1), l1, bits(&h1)), (bits(&y0), l0, bits(&h0)));
            let scale = map(301, c, seed + 20);
            let (mut g1, mut g0) = (x.clone(), x.clone());
            let s1 = backward_sums(c, &mut g1, Some(&scale), &h1);
            let s0 = backward_sums_body::<0>(c, &mut g0, Some(&scale), &h1);
            assert_eq!(
                (bits64(&s1.0), bits64(&s1.1)),
                (bits64(&s0.0), bits64(&s0.1))
            );
            backward_apply(c, &mut g1, &h1, [g, m, s]);
            backward_apply_body::<0>(c, &mut g0, &h1, [g, m, s]);
            assert_eq!(bits(&g1), bits(&g0));
        }
    }
}
