//! Biological top-down inference: the point subsets of the T time steps.
//!
//! Shape contract: step 1 keeps every ROI point; step t >= 2 keeps the points
//! whose power (column 3) is strictly above `quantile(pw, 1 - r^(t-1))` over
//! the frame's ROI points, i.e. the top `r^(t-1)` fraction (the authors'
//! code). The quantile is torch.quantile's default linear interpolation,
//! evaluated in f32 with torch's two-sided lerp.

use crate::data::points::Points;

/// torch.quantile(v, q) with `interpolation='linear'` on sorted values.
pub fn quantile_linear(sorted: &[f32], q: f64) -> f32 {
    let n = sorted.len();
    if n == 0 {
        return f32::NAN;
    }
    let pos = q.clamp(0.0, 1.0) * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil().min((n - 1) as f64) as usize;
    let w = (pos - lo as f64) as f32;
    let (a, b) = (sorted[lo], sorted[hi]);
    // torch.lerp: a + w (b - a) for w < 0.5, b - (b - a)(1 - w) otherwise.
    if w < 0.5 {
        a + w * (b - a)
    } else {
        b - (b - a) * (1.0 - w)
    }
}

/// The indices (into `points`, input order kept) each step sees.
pub fn bti_subsets(
    points: &Points,
    kept: &[usize],
    steps: usize,
    ratio: Option<f64>,
) -> Vec<Vec<usize>> {
    let Some(r) = ratio else {
        return vec![kept.to_vec(); steps];
    };
    let mut pw: Vec<f32> = kept.iter().map(|&i| points.row(i)[3]).collect();
    pw.sort_by(f32::total_cmp);
    (1..=steps)
        .map(|t| {
            if t == 1 {
                return kept.to_vec();
            }
            let th = quantile_linear(&pw, 1.0 - r.powi(t as i32 - 1));
            kept.iter()
                .copied()
                .filter(|&i| points.row(i)[3] > th)
                .collect()
        })
        .collect()
}
