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
    /// (the surrogate runs on every neuron of every step).
    pub fn grad_fn(&self, threshold: f32) -> impl Fn(f32) -> f32 {
        let (kind, sharp, v_th) = match *self {
            Surrogate::ClampTanh { temp, v_th } => (0u8, temp, v_th),
            Surrogate::Tanh { beta } => (1u8, beta, threshold),
        };
        let norm = if kind == 0 {
            sharp / (2.0 * (sharp / 2.0).tanh() * v_th)
        } else {
            0.5 * sharp
        };
        move |u: f32| {
            if kind == 0 {
                let x = u / v_th;
                if !(0.0..=1.0).contains(&x) {
                    return 0.0;
                }
                norm * sech2(sharp * (x - 0.5))
            } else {
                norm * sech2(sharp * (u - v_th))
            }
        }
    }
}

/// `1 - tanh(y)^2 = 4 e^{2y} / (e^{2y} + 1)^2`, one `exp` instead of a
/// `tanh` (the surrogate runs on every neuron of every step).
#[inline]
fn sech2(y: f32) -> f32 {
    let e = (2.0 * y.clamp(-20.0, 20.0)).exp();
    4.0 * e / ((e + 1.0) * (e + 1.0))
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
