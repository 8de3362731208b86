//! Rotated non-maximum suppression by BEV IoU, as OpenPCDet's `nms_gpu` and
//! `class_agnostic_nms`.
//!
//! Shape contract: `boxes[i]` has score `scores[i]`; results are indices into
//! those slices, in descending score order (ties: lower index first, a
//! deterministic stand-in for `torch.topk`'s unspecified tie order).

use crate::boxes::Box3d;
use crate::detect::iou::bev_iou;

/// Settings of class-agnostic NMS.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NmsConfig {
    /// Candidates need `score >= score_threshold`.
    pub score_threshold: f64,
    /// A box is suppressed when its BEV IoU with a kept box is `> iou_threshold`.
    pub iou_threshold: f64,
    /// Candidates kept by score before NMS (`NMS_PRE_MAXSIZE`).
    pub pre_max: usize,
    /// Boxes kept after NMS (`NMS_POST_MAXSIZE`).
    pub post_max: usize,
}

/// Indices of `scores` sorted by descending score, NaN scores dropped.
fn order_by_score(scores: &[f64], candidates: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut order: Vec<usize> = candidates.filter(|&i| !scores[i].is_nan()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order
}

/// Greedy rotated NMS over the given candidate order (highest score first):
/// a candidate is kept unless its BEV IoU with an already kept box exceeds
/// `iou_threshold`. Stops once `post_max` boxes are kept.
pub fn nms_ordered(
    boxes: &[Box3d],
    order: &[usize],
    iou_threshold: f64,
    post_max: usize,
) -> Vec<usize> {
    let mut keep: Vec<usize> = Vec::new();
    for &i in order {
        if keep.len() >= post_max {
            break;
        }
        if keep
            .iter()
            .all(|&k| bev_iou(&boxes[k], &boxes[i]) <= iou_threshold)
        {
            keep.push(i);
        }
    }
    keep
}

/// Rotated NMS (`nms_gpu`): sort by score, keep the best `pre_max`, suppress,
/// keep at most `post_max`.
pub fn rotated_nms(
    boxes: &[Box3d],
    scores: &[f64],
    iou_threshold: f64,
    pre_max: usize,
    post_max: usize,
) -> Vec<usize> {
    let n = boxes.len().min(scores.len());
    let mut order = order_by_score(scores, 0..n);
    order.truncate(pre_max);
    nms_ordered(boxes, &order, iou_threshold, post_max)
}

/// `class_agnostic_nms`: threshold the scores, keep the top `pre_max`, run
/// rotated NMS, keep at most `post_max`. Returns indices into `boxes`.
pub fn class_agnostic_nms(boxes: &[Box3d], scores: &[f64], cfg: &NmsConfig) -> Vec<usize> {
    let n = boxes.len().min(scores.len());
    let mut order = order_by_score(scores, (0..n).filter(|&i| scores[i] >= cfg.score_threshold));
    order.truncate(cfg.pre_max);
    nms_ordered(boxes, &order, cfg.iou_threshold, cfg.post_max)
}
