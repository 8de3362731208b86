//! The LIF step of one site's neurons, in registers.
//!
//! Contract: for every neuron `k` of `u` (one site's `c` membranes) the
//! current is `acc[k] + bias[k]`, or `acc[k] * scale[k] + bias[k]` when a
//! calibration rescales the summed input, and the neuron steps through
//! `LifParams::step_reset`, the rule `LifParams::step` runs (a multiply,
//! then an add, a compare, the reset). The channels that fire are appended to `out`
//! in ascending order. Every variant gives the same membranes and spikes,
//! bit for bit (tested against `LifParams::step` neuron by neuron).
//!
//! Why blocks of 64: the steps of a block are computed into a bit mask
//! first, a loop without a data-dependent branch, and only the spikes are
//! then walked; at firing rates of 10-30% a branch per neuron mispredicts
//! often. Why a variant per instruction set: compiled for the baseline
//! x86-64 (SSE2) the mask is built two lanes at a time through shuffles,
//! while AVX-512 compares 16 lanes into a mask register in one instruction;
//! the AVX2 build is written in intrinsics, 8 lanes and one `vmovmskps` at
//! a time (see `avx2_body`).

use crate::neuron::{LifParams, ResetMode};

/// The input of one site: `c` summed inputs, and the current's bias and
/// (under calibration) scale per channel.
#[derive(Debug, Clone, Copy)]
pub struct Input<'a> {
    pub acc: &'a [f32],
    pub bias: &'a [f32],
    pub scale: Option<&'a [f32]>,
}

/// Steps one site's membranes `u` (`c` long, as every slice of `Input`).
pub type FireFn = fn(&LifParams, &mut [f32], Input<'_>, &mut Vec<u32>);

/// One block of at most 64 neurons: their membranes step, and bit `j` of
/// the result is whether neuron `j` fired. Written lane-uniformly (no
/// branch on a value), so it vectorises.
#[inline(always)]
fn block(p: &LifParams, reset: ResetMode, u: &mut [f32], x: Input<'_>) -> u64 {
    let mut mask = 0u64;
    let mut lane = |j: usize, v: &mut f32, x: f32| {
        mask |= (p.step_reset(reset, v, x) as u64) << j;
    };
    let ab = x.acc.iter().zip(x.bias);
    match x.scale {
        None => {
            for (j, (v, (&a, &b))) in u.iter_mut().zip(ab).enumerate() {
                lane(j, v, a + b);
            }
        }
        Some(sc) => {
            for (j, ((v, (&a, &b)), &s)) in u.iter_mut().zip(ab).zip(sc).enumerate() {
                lane(j, v, a * s + b);
            }
        }
    }
    mask
}

#[inline(always)]
fn body(p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>) {
    let c = u.len();
    let mut base = 0;
    while base < c {
        let end = (base + 64).min(c);
        let r = base..end;
        let xb = Input {
            acc: &x.acc[r.clone()],
            bias: &x.bias[r.clone()],
            scale: x.scale.map(|s| &s[r.clone()]),
        };
        // The reset is matched outside the lane loop, so each loop body is
        // straight-line code.
        let mut mask = match p.reset {
            ResetMode::Zero => block(p, ResetMode::Zero, &mut u[r], xb),
            ResetMode::Subtract => block(p, ResetMode::Subtract, &mut u[r], xb),
        };
        while mask != 0 {
            out.push(base as u32 + mask.trailing_zeros());
            mask &= mask - 1;
        }
        base = end;
    }
}

fn portable(p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>) {
    body(p, u, x, out)
}

/// The AVX2 build: 8 neurons at a time in explicit intrinsics, the spike
/// mask taken by `vmovmskps`. Why not `body` compiled for AVX2 (as for
/// AVX-512): LLVM then built the 64-bit mask by widening every compare
/// lane to 64 bits and shifting it into place, about twice the
/// instructions of the step itself (4.3% of a 1-thread wide-frame profile).
/// The operations are those of `LifParams::step_reset`, lane by lane: two
/// separate multiplies and adds (no FMA), an ordered `>` (false on NaN),
/// the reset selected by the compare.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn avx2_body(p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>) {
    use std::arch::x86_64::*;
    let c = u.len();
    assert!(
        x.acc.len() == c && x.bias.len() == c && x.scale.is_none_or(|s| s.len() == c),
        "one site's slices have c entries"
    );
    let decay = _mm256_set1_ps(p.decay);
    let th = _mm256_set1_ps(p.threshold);
    let subtract = p.reset == ResetMode::Subtract;
    let load = |v: &[f32], at: usize| {
        // SAFETY: every caller passes `at + 8 <= c`, and every slice read
        // here has `c` entries (asserted above).
        unsafe { _mm256_loadu_ps(v.as_ptr().add(at)) }
    };
    // As in `body`: the masks of a block of 64 are built first, with no
    // branch on a value, and only then are the spikes walked. Walking each
    // group of 8 at once put a mispredicted branch between the groups'
    // loads, and the LIF step took 7.0% of a 1-thread wide-frame profile
    // instead of 4.3%.
    let mut base = 0;
    while base < c {
        let end = (base + 64).min(c);
        let mut mask = 0u64;
        let mut at = base;
        while at + 8 <= end {
            let a = load(x.acc, at);
            let cur = match x.scale {
                None => _mm256_add_ps(a, load(x.bias, at)),
                Some(sc) => _mm256_add_ps(_mm256_mul_ps(a, load(sc, at)), load(x.bias, at)),
            };
            let v = _mm256_add_ps(_mm256_mul_ps(decay, load(u, at)), cur);
            let fired = _mm256_cmp_ps::<_CMP_GT_OQ>(v, th);
            let after = if subtract {
                _mm256_sub_ps(v, th)
            } else {
                _mm256_setzero_ps()
            };
            // SAFETY: `at + 8 <= c = u.len()`.
            unsafe { _mm256_storeu_ps(u.as_mut_ptr().add(at), _mm256_blendv_ps(v, after, fired)) };
            mask |= (_mm256_movemask_ps(fired) as u32 as u64) << (at - base);
            at += 8;
        }
        // The last `c % 8` neurons through the portable block.
        if at < end {
            let r = at..end;
            let tail = Input {
                acc: &x.acc[r.clone()],
                bias: &x.bias[r.clone()],
                scale: x.scale.map(|s| &s[r.clone()]),
            };
            let m = match p.reset {
                ResetMode::Zero => block(p, ResetMode::Zero, &mut u[r], tail),
                ResetMode::Subtract => block(p, ResetMode::Subtract, &mut u[r], tail),
            };
            mask |= m << (at - base);
        }
        while mask != 0 {
            out.push(base as u32 + mask.trailing_zeros());
            mask &= mask - 1;
        }
        base = end;
    }
}

#[cfg(target_arch = "x86_64")]
fn avx2(p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>) {
    // SAFETY: selected only after `is_x86_feature_detected!("avx2")`.
    unsafe { avx2_body(p, u, x, out) }
}

isa_variant!(avx512, "avx512f", body, (p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>));

/// The widest variant this CPU runs.
pub fn select() -> FireFn {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return avx512;
        }
        if std::is_x86_feature_detected!("avx2") {
            return avx2;
        }
    }
    portable
}

/// Every variant this CPU runs, portable first (for tests).
pub fn variants() -> Vec<(&'static str, FireFn)> {
    let mut v: Vec<(&'static str, FireFn)> = vec![("portable", portable)];
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            v.push(("avx2", avx2));
        }
        if std::is_x86_feature_detected!("avx512f") {
            v.push(("avx512", avx512));
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::neuron::InitMode;

    #[test]
    fn every_variant_steps_edge_values_like_lif_params() {
        // At the threshold, just around it, signed zeros, infinities, NaN,
        // subnormals: the compare and the reset must treat them as `step`.
        let th = 0.5f32;
        let edge = [
            th,
            f32::from_bits(th.to_bits() + 1),
            f32::from_bits(th.to_bits() - 1),
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE / 4.0,
            -1.0,
            2.0,
        ];
        let n = edge.len();
        // Every (u0, acc) pair, in an order that fills whole 8-lane groups.
        let u0: Vec<f32> = (0..n * n).map(|i| edge[i / n]).collect();
        let acc: Vec<f32> = (0..n * n).map(|i| edge[i % n]).collect();
        let bias = vec![0.0f32; n * n];
        let scale = vec![1.5f32; n * n];
        for reset in [ResetMode::Zero, ResetMode::Subtract] {
            let p = LifParams {
                decay: 0.25,
                threshold: th,
                reset,
                init: InitMode::Zero,
                init_high: 0.5,
                init_seed: 0,
            };
            for sc in [None, Some(&scale[..])] {
                let mut want_u = u0.clone();
                let mut want = Vec::new();
                for k in 0..n * n {
                    let x = sc.map_or(acc[k] + bias[k], |s| acc[k] * s[k] + bias[k]);
                    if p.step(&mut want_u[k], x) {
                        want.push(k as u32);
                    }
                }
                for (name, f) in variants() {
                    let mut got_u = u0.clone();
                    let mut got = Vec::new();
                    let x = Input {
                        acc: &acc,
                        bias: &bias,
                        scale: sc,
                    };
                    f(&p, &mut got_u, x, &mut got);
                    assert_eq!(got, want, "{name}, {reset:?}");
                    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&got_u), bits(&want_u), "{name}, {reset:?}");
                }
            }
        }
    }

    #[test]
    fn every_variant_steps_like_lif_params_bit_for_bit() {
        // Values in [-0.3, 0.7) from a counter hash, so some neurons fire.
        let mut n = 0u64;
        let mut vals = |len: usize, scale: f32| -> Vec<f32> {
            (0..len)
                .map(|_| {
                    n += 1;
                    let unit = (crate::neuron::splitmix64(n) >> 40) as f32 / (1u64 << 24) as f32;
                    (unit - 0.3) * scale
                })
                .collect()
        };
        for reset in [ResetMode::Zero, ResetMode::Subtract] {
            let p = LifParams {
                decay: 0.25,
                threshold: 0.5,
                reset,
                init: InitMode::Zero,
                init_high: 0.5,
                init_seed: 0,
            };
            for c in [1usize, 5, 16, 17, 63, 64, 65, 130, 256] {
                let u0 = vals(c, 1.0);
                let acc = vals(c, 2.0);
                let bias = vals(c, 1.0);
                let scale = vals(c, 3.0);
                for sc in [None, Some(&scale[..])] {
                    let mut want_u = u0.clone();
                    let mut want = Vec::new();
                    for k in 0..c {
                        let x = match sc {
                            None => acc[k] + bias[k],
                            Some(s) => acc[k] * s[k] + bias[k],
                        };
                        if p.step(&mut want_u[k], x) {
                            want.push(k as u32);
                        }
                    }
                    assert!(
                        !want.is_empty() && want.len() < c || c < 16,
                        "c = {c}: a mixed case"
                    );
                    for (name, f) in variants() {
                        let mut got_u = u0.clone();
                        let mut got = vec![7u32];
                        let x = Input {
                            acc: &acc,
                            bias: &bias,
                            scale: sc,
                        };
                        f(&p, &mut got_u, x, &mut got);
                        assert_eq!(got[0], 7, "appends to what is there");
                        assert_eq!(got[1..], want[..], "{name}, c = {c}, {reset:?}");
                        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                        assert_eq!(bits(&got_u), bits(&want_u), "{name}, c = {c}, {reset:?}");
                    }
                }
            }
        }
    }
}
