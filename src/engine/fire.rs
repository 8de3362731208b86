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
//! while AVX-512 compares 16 lanes into a mask register in one instruction
//! and AVX2 compares 8 and moves their signs into a general register.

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

isa_variant!(avx2, "avx2", body, (p: &LifParams, u: &mut [f32], x: Input<'_>, out: &mut Vec<u32>));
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
