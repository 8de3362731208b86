//! Activations at T = 1 and their training derivatives.
//!
//! Shape contract: element-wise on the BatchNorm output `x` (the membrane
//! input). LIF at T = 1 is the simulator's `LifParams::step` from u0 = 0:
//! `u = x`, `s = (u > threshold)`; the reset does not matter for a single
//! step. The backward pass replaces the
//! step's derivative by a surrogate:
//!
//! * `ClampTanh` (authors' code): derivative of
//!   `(tanh(temp * (clamp(u / v_th, 0, 1) - 0.5)) + tanh(temp / 2)) / (2 tanh(temp / 2))`
//!   with `v_th = 1.0` (so it peaks at u = 0.5, the forward threshold) and is
//!   zero outside `0 <= u <= 1` (torch's clamp passes the gradient on the
//!   closed interval).
//! * `Tanh` (paper): derivative of `0.5 tanh(beta (u - v_th)) + 0.5`, with
//!   `v_th` the model's forward threshold.
//!
//! ReLU: `max(x, 0)`, derivative 1 for `x > 0`.

use super::lanes;
use crate::neuron::{Activation, LifParams};

/// The surrogate derivative of the spike function.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Surrogate {
    /// The authors' code: temp 5, v_th 1.0.
    ClampTanh { temp: f32, v_th: f32 },
    /// The paper: beta 5, centred on the forward threshold.
    Tanh { beta: f32 },
}

impl Default for Surrogate {
    fn default() -> Self {
        Surrogate::ClampTanh {
            temp: 5.0,
            v_th: 1.0,
        }
    }
}

impl Surrogate {
    /// The smooth function whose derivative is used (for tests and docs).
    pub fn value(&self, u: f64, threshold: f64) -> f64 {
        match *self {
            Surrogate::ClampTanh { temp, v_th } => {
                let t = temp as f64;
                let x = (u / v_th as f64).clamp(0.0, 1.0);
                ((t * (x - 0.5)).tanh() + (t / 2.0).tanh()) / (2.0 * (t / 2.0).tanh())
            }
            Surrogate::Tanh { beta } => 0.5 * (beta as f64 * (u - threshold)).tanh() + 0.5,
        }
    }

    /// `d value / d u`.
    #[inline]
    pub fn grad(&self, u: f32, threshold: f32) -> f32 {
        self.grad_fn(threshold)(u)
    }

    /// `d value / d u` as a function of `u`, its constants computed once
    /// and its body branch-free, so that a loop over a map vectorises (the
    /// surrogate runs on every neuron of every step).
    pub fn grad_fn(&self, threshold: f32) -> impl Fn(f32) -> f32 {
        // Both are `norm * sech2(sharp * (u / v_th - centre))`; clamp-tanh is
        // zero outside 0 <= u / v_th <= 1.
        let (sharp, v_th, centre, norm, clamp) = match *self {
            Surrogate::ClampTanh { temp, v_th } => (
                temp,
                v_th,
                0.5,
                temp / (2.0 * (temp / 2.0).tanh() * v_th),
                true,
            ),
            Surrogate::Tanh { beta } => (beta, 1.0, threshold, 0.5 * beta, false),
        };
        move |u: f32| {
            let x = u / v_th;
            let v = norm * sech2(sharp * (x - centre));
            if clamp && !(0.0..=1.0).contains(&x) {
                0.0
            } else {
                v
            }
        }
    }
}

/// `1 - tanh(y)^2 = 4 e^{2y} / (e^{2y} + 1)^2`, one `exp` instead of a
/// `tanh`.
#[inline(always)]
fn sech2(y: f32) -> f32 {
    let e = exp(2.0 * y.clamp(-20.0, 20.0));
    4.0 * e / ((e + 1.0) * (e + 1.0))
}

/// `e^x` for |x| <= 40 to about 2e-7 relative, inline and branch-free
/// (libm's `expf` is a call per element and does not vectorise): `x = n ln2
/// + r` with |r| <= ln2 / 2, `e^r` by its Taylor series to r^7 (truncation
/// below 1e-8), `2^n` through the exponent bits.
#[inline(always)]
fn exp(x: f32) -> f32 {
    // ln 2 in two parts (Cephes), the first exact in a few bits, so that
    // `n * LN2_HI` is exact.
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest by the 1.5 * 2^23 trick (|x log2 e| < 2^22):
    // `f32::round` is a libm call on baseline x86-64.
    const MAGIC: f32 = 12_582_912.0;
    let shifted = x * std::f32::consts::LOG2_E + MAGIC;
    let n = shifted - MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let mut p = 1.0 / 5040.0;
    for c in [
        1.0 / 720.0,
        1.0 / 120.0,
        1.0 / 24.0,
        1.0 / 6.0,
        0.5,
        1.0,
        1.0,
    ] {
        p = p * r + c;
    }
    // The low mantissa bits of `shifted` hold n: 2^n without a float-to-int
    // conversion.
    let biased = shifted.to_bits().wrapping_sub(0x4B40_0000 - 127);
    p * f32::from_bits(biased << 23)
}

/// `f(xs[i])` for every value, compiled for the widest vector extensions
/// present (`lanes`), so that an inlined, branch-free `f` vectorises.
pub fn map<F: Fn(f32) -> f32>(xs: &[f32], f: &F) -> Vec<f32> {
    map_pass(0, xs, f)
}

lanes::channel_pass!(
    /// `map_body` (flat: the channel count plays no part).
    fn map_pass<F: Fn(f32) -> f32>(c, xs: &[f32], f: &F) -> Vec<f32> = map_body
);

#[inline(always)]
fn map_body<const C: usize, F: Fn(f32) -> f32>(_c: usize, xs: &[f32], f: &F) -> Vec<f32> {
    let mut out = vec![0.0f32; xs.len()];
    for (o, &x) in out.iter_mut().zip(xs) {
        *o = f(x);
    }
    out
}

/// `f(gamma[ch] * xhat + beta[ch])` for every value of a channels-last map
/// of `gamma.len()` channels: the activation of a BatchNorm output
/// recomputed from its normalised input (the same expression, so the same
/// value as the forward pass's), with the channel count a constant
/// (`lanes`).
pub fn map_affine<F: Fn(f32) -> f32>(xhat: &[f32], gamma: &[f32], beta: &[f32], f: &F) -> Vec<f32> {
    map_affine_pass(gamma.len(), xhat, gamma, beta, f)
}

lanes::channel_pass!(
    /// `map_affine_body` for `c` channels.
    fn map_affine_pass<F: Fn(f32) -> f32>(c, xhat: &[f32], gamma: &[f32], beta: &[f32], f: &F) -> Vec<f32> = map_affine_body
);

#[inline(always)]
fn map_affine_body<const C: usize, F: Fn(f32) -> f32>(
    c: usize,
    xhat: &[f32],
    gamma: &[f32],
    beta: &[f32],
    f: &F,
) -> Vec<f32> {
    // Plain loops (not an iterator adaptor's `fold`, which is compiled as a
    // function of its own, without the caller's vector extensions); the
    // output is written in full, so it is not zeroed first.
    let c = lanes::width::<C>(c);
    let n = xhat.len();
    assert!(c > 0 && n.is_multiple_of(c), "a map of whole rows");
    let (gamma, beta) = (&gamma[..c], &beta[..c]);
    let mut out = Vec::<f32>::with_capacity(n);
    for (o, h) in out.spare_capacity_mut()[..n]
        .chunks_exact_mut(c)
        .zip(xhat.chunks_exact(c))
    {
        for ch in 0..c {
            o[ch].write(f(gamma[ch] * h[ch] + beta[ch]));
        }
    }
    // SAFETY: the loop wrote all `n` values (`n` is a multiple of `c`).
    unsafe { out.set_len(n) };
    out
}

/// One element's forward value: for LIF, the simulator's rule
/// (`LifParams::step`) applied once from u0 = 0.
#[inline]
pub fn forward(act: Activation, x: f32, lif: &LifParams) -> f32 {
    match act {
        Activation::Lif => {
            let mut u = 0.0;
            if lif.step(&mut u, x) {
                1.0
            } else {
                0.0
            }
        }
        Activation::Relu => x.max(0.0),
    }
}

/// The training derivative `d out / d x` of `act` as a function of `x`.
pub fn grad_fn(act: Activation, threshold: f32, s: Surrogate) -> impl Fn(f32) -> f32 {
    let sur = s.grad_fn(threshold);
    move |x: f32| match act {
        Activation::Lif => sur(x),
        Activation::Relu => {
            if x > 0.0 {
                1.0
            } else {
                0.0
            }
        }
    }
}

/// One element's training derivative `d out / d x`.
#[inline]
pub fn grad(act: Activation, x: f32, threshold: f32, s: &Surrogate) -> f32 {
    grad_fn(act, threshold, *s)(x)
}
