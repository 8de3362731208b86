//! The three losses of OpenPCDet's `AnchorHeadTemplate`, with their
//! gradients with respect to the head maps.
//!
//! Shape contract: per sample, `cls[a * K + k]`, `box_[a * 7 + j]`,
//! `dir[a * B + b]` for flat anchor `a` (the `HeadOutput` layout), targets
//! from `assign`. With `P` the sample's positives and `N = max(P, 1)`:
//! * classification: sigmoid focal loss (alpha, gamma) against one-hot
//!   targets of the cared anchors (label >= 0), each weighted 1 / N
//!   (background and positives alike; ignored anchors 0);
//! * box: weighted smooth-L1 (beta) of `pred - target` on the 7 codes of
//!   positives, weight 1 / N, the angle replaced by the sin-difference
//!   `sin(p) cos(t) - cos(p) sin(t) = sin(p - t)`;
//! * direction: cross-entropy of the direction bins of positives, weight
//!   1 / N, target bin `floor(limit_period(yaw_gt - dir_offset, 0, 2 pi) /
//!   (2 pi / B))` with `yaw_gt = t_6 + yaw_anchor`.
//!
//! Each is summed over the batch and divided by the batch size, then scaled
//! by its weight (1, 2, 0.2 in the SpikingRTNH config); the loss is their sum.

use super::assign::Targets;
use crate::detect::anchors::AnchorGrid;
use crate::detect::coder::CODE_SIZE;
use crate::detect::iou::limit_period;
use crate::par::par_map;

/// Loss settings (OpenPCDet / SpikingRTNH defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LossConfig {
    pub alpha: f64,
    pub gamma: f64,
    pub beta: f64,
    pub cls_weight: f64,
    pub loc_weight: f64,
    pub dir_weight: f64,
    pub dir_offset: f64,
    pub dir_bins: usize,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            alpha: 0.25,
            gamma: 2.0,
            beta: 1.0 / 9.0,
            cls_weight: 1.0,
            loc_weight: 2.0,
            dir_weight: 0.2,
            // The authors' config value (DIR_OFFSET), kept as written.
            #[allow(clippy::approx_constant)]
            dir_offset: 0.78539,
            dir_bins: 2,
        }
    }
}

/// Loss values of a batch (already divided by the batch size and weighted).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LossParts {
    pub cls: f64,
    pub loc: f64,
    pub dir: f64,
    pub positives: usize,
}

impl LossParts {
    pub fn total(&self) -> f64 {
        self.cls + self.loc + self.dir
    }
}

/// One sample's head maps.
pub struct HeadMaps<'a> {
    pub cls: &'a [f32],
    pub box_: &'a [f32],
    pub dir: &'a [f32],
}

/// Gradients of the loss with respect to one sample's head maps.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadGrads {
    pub cls: Vec<f32>,
    pub box_: Vec<f32>,
    pub dir: Vec<f32>,
}

/// Sigmoid focal loss of one logit and its derivative.
pub fn focal(x: f64, t: f64, alpha: f64, gamma: f64) -> (f64, f64) {
    let p = 1.0 / (1.0 + (-x).exp());
    let aw = t * alpha + (1.0 - t) * (1.0 - alpha);
    let pt = t * (1.0 - p) + (1.0 - t) * p;
    let bce = x.max(0.0) - x * t + (-x.abs()).exp().ln_1p();
    let fw = aw * pt.powf(gamma);
    let dpt = (1.0 - 2.0 * t) * p * (1.0 - p);
    let dfw = if gamma == 0.0 {
        0.0
    } else {
        aw * gamma * pt.powf(gamma - 1.0) * dpt
    };
    (fw * bce, dfw * bce + fw * (p - t))
}

/// Smooth-L1 of a difference and its derivative.
pub fn smooth_l1(d: f64, beta: f64) -> (f64, f64) {
    let n = d.abs();
    if n < beta {
        (0.5 * n * n / beta, d / beta)
    } else {
        (n - 0.5 * beta, d.signum())
    }
}

/// The direction bin of a positive anchor's target.
pub fn dir_target(code6: f64, anchor_yaw: f64, offset: f64, bins: usize) -> usize {
    let period = 2.0 * std::f64::consts::PI;
    let rot = limit_period(code6 + anchor_yaw - offset, 0.0, period);
    ((rot / (period / bins as f64)).floor().max(0.0) as usize).min(bins - 1)
}

/// The losses of a batch and their gradients, samples on up to `threads`
/// workers; the per-sample sums are added in sample order, so the result
/// does not depend on the thread count.
pub fn head_loss(
    maps: &[HeadMaps],
    targets: &[Targets],
    anchors: &AnchorGrid,
    cfg: &LossConfig,
    threads: usize,
) -> (LossParts, Vec<HeadGrads>) {
    let bs = maps.len().max(1) as f64;
    let per = par_map(threads, maps.len().min(targets.len()), |b| {
        sample_loss(&maps[b], &targets[b], anchors, cfg, bs)
    });
    let mut parts = LossParts::default();
    let mut grads = Vec::with_capacity(per.len());
    for (p, g) in per {
        parts.cls += p.cls;
        parts.loc += p.loc;
        parts.dir += p.dir;
        parts.positives += p.positives;
        grads.push(g);
    }
    (parts, grads)
}

/// One sample's share of the batch losses (divided by the batch size `bs`)
/// and its gradients.
fn sample_loss(
    m: &HeadMaps,
    t: &Targets,
    anchors: &AnchorGrid,
    cfg: &LossConfig,
    bs: f64,
) -> (LossParts, HeadGrads) {
    let k = anchors.classes;
    let bins = cfg.dir_bins;
    let mut parts = LossParts::default();
    let na = t.labels.len();
    let pos = t.positives();
    parts.positives = pos;
    let norm = pos.max(1) as f64;
    let mut g = HeadGrads {
        cls: vec![0.0; m.cls.len()],
        box_: vec![0.0; m.box_.len()],
        dir: vec![0.0; m.dir.len()],
    };
    let wc = cfg.cls_weight / (norm * bs);
    let wl = cfg.loc_weight / (norm * bs);
    let wd = cfg.dir_weight / (norm * bs);
    for a in 0..na {
        let lab = t.labels[a];
        if lab < 0 {
            continue;
        }
        for c in 0..k {
            let tgt = if lab == c as i32 + 1 { 1.0 } else { 0.0 };
            let (l, d) = focal(m.cls[a * k + c] as f64, tgt, cfg.alpha, cfg.gamma);
            parts.cls += wc * l;
            g.cls[a * k + c] = (wc * d) as f32;
        }
        if lab == 0 {
            continue;
        }
        let tb = &t.boxes[a];
        for j in 0..CODE_SIZE {
            let p = m.box_[a * CODE_SIZE + j] as f64;
            let (diff, dd) = if j == 6 {
                ((p - tb[6]).sin(), (p - tb[6]).cos())
            } else {
                (p - tb[j], 1.0)
            };
            let (l, d) = smooth_l1(diff, cfg.beta);
            parts.loc += wl * l;
            g.box_[a * CODE_SIZE + j] = (wl * d * dd) as f32;
        }
        let bin = dir_target(tb[6], anchors.anchors[a].yaw, cfg.dir_offset, bins);
        let logits = &m.dir[a * bins..(a + 1) * bins];
        let mx = logits
            .iter()
            .fold(f64::NEG_INFINITY, |acc, &v| acc.max(v as f64));
        let z: f64 = logits.iter().map(|&v| (v as f64 - mx).exp()).sum();
        let lse = mx + z.ln();
        parts.dir += wd * (lse - logits[bin] as f64);
        for (b, &lg) in logits.iter().enumerate() {
            let sm = (lg as f64 - lse).exp();
            let tgt = if b == bin { 1.0 } else { 0.0 };
            g.dir[a * bins + b] = (wd * (sm - tgt)) as f32;
        }
    }
    (parts, g)
}
