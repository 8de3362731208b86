//! AdamW (`torch.optim.AdamW` semantics) and learning-rate schedules.
//!
//! Shape contract: `m`, `v` are shaped like the parameter list. One step,
//! per element: `p -= lr * wd * p; m = b1 m + (1 - b1) g;
//! v = b2 v + (1 - b2) g^2; p -= lr * (m / (1 - b1^t)) / (sqrt(v / (1 - b2^t)) + eps)`.

/// Optimiser state.
#[derive(Debug, Clone, PartialEq)]
pub struct AdamW {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    /// Steps taken.
    pub t: u64,
    pub m: Vec<Vec<f32>>,
    pub v: Vec<Vec<f32>>,
}

impl AdamW {
    pub fn new(shapes: &[Vec<f32>], weight_decay: f64) -> Self {
        AdamW {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay,
            t: 0,
            m: shapes.iter().map(|p| vec![0.0; p.len()]).collect(),
            v: shapes.iter().map(|p| vec![0.0; p.len()]).collect(),
        }
    }

    /// One update with learning rate `lr`.
    pub fn step(&mut self, params: &mut [Vec<f32>], grads: &[Vec<f32>], lr: f64) {
        self.t += 1;
        let bc1 = 1.0 - self.beta1.powi(self.t as i32);
        let bc2 = 1.0 - self.beta2.powi(self.t as i32);
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let decay = (1.0 - lr * self.weight_decay) as f32;
        let step = (lr / bc1) as f32;
        let sbc2 = bc2.sqrt() as f32;
        let eps = self.eps as f32;
        for (((p, g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(&mut self.m)
            .zip(&mut self.v)
        {
            for i in 0..p.len() {
                let gi = g[i];
                m[i] = b1 * m[i] + (1.0 - b1) * gi;
                v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                p[i] = p[i] * decay - step * m[i] / (v[i].sqrt() / sbc2 + eps);
            }
        }
    }
}

/// How the learning rate moves over the run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Schedule {
    Constant,
    /// Cosine from `lr` down to 0 over the run.
    Cosine,
    /// OpenPCDet's one-cycle: cosine warm-up from lr / 10 to lr over the
    /// first 40 % of steps, then cosine down to lr / 10 / 1e4.
    OneCycle,
}

/// The learning rate at step `s` (0-based) of `total` steps.
pub fn learning_rate(schedule: Schedule, lr: f64, s: u64, total: u64) -> f64 {
    let total = total.max(1) as f64;
    let f = (s as f64 / total).clamp(0.0, 1.0);
    let cos = |a: f64, b: f64, x: f64| b + (a - b) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos());
    match schedule {
        Schedule::Constant => lr,
        Schedule::Cosine => cos(lr, 0.0, f),
        Schedule::OneCycle => {
            let start = lr / 10.0;
            let end = start / 1e4;
            let pct = 0.4;
            if f < pct {
                cos(start, lr, f / pct)
            } else {
                cos(lr, end, (f - pct) / (1.0 - pct))
            }
        }
    }
}
