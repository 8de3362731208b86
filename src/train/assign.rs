//! OpenPCDet's `AxisAlignedTargetAssigner` (per class, nearest-BEV IoU, no
//! height matching, no sampling: `POS_FRACTION = -1`).
//!
//! Shape contract: targets follow the anchor order of `AnchorGrid`
//! ((iy, ix, class, rotation)). `labels[a]` is -1 (ignored), 0 (background)
//! or `class + 1`; `boxes[a]` is the `ResidualCoder` code of the anchor's
//! best ground truth for positives (zeros elsewhere). Per class `k`, with
//! only that class's anchors and ground truths: an anchor whose best IoU is
//! `>= matched` is positive, `< unmatched` background, otherwise ignored;
//! every anchor that reaches some ground truth's best IoU (ties included, a
//! ground truth with no overlap at all excluded) is forced positive with its
//! own best ground truth, as `assign_targets_single` does.

use crate::boxes::{Box3d, ObjClass};
use crate::detect::anchors::AnchorGrid;
use crate::detect::coder::{encode, CODE_SIZE};
use crate::detect::iou::aligned_bev_box;
use crate::error::Result;
use crate::model::head_spec::HeadSpec;

/// Targets of one sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Targets {
    pub labels: Vec<i32>,
    pub boxes: Vec<[f64; CODE_SIZE]>,
}

impl Targets {
    pub fn positives(&self) -> usize {
        self.labels.iter().filter(|&&l| l > 0).count()
    }
}

/// A head's anchors with their axis-aligned BEV boxes, ready to assign.
#[derive(Debug, Clone)]
pub struct Assigner {
    pub anchors: AnchorGrid,
    aligned: Vec<[f64; 4]>,
    classes: Vec<ObjClass>,
    matched: Vec<f64>,
    unmatched: Vec<f64>,
}

impl Assigner {
    pub fn new(spec: &HeadSpec, anchors: AnchorGrid) -> Result<Self> {
        let aligned = anchors.anchors.iter().map(aligned_bev_box).collect();
        Ok(Assigner {
            aligned,
            classes: spec.obj_classes()?,
            matched: spec.classes.iter().map(|c| c.matched_threshold).collect(),
            unmatched: spec.classes.iter().map(|c| c.unmatched_threshold).collect(),
            anchors,
        })
    }

    /// Assigns the ground truths of one frame.
    pub fn assign(&self, gts: &[Box3d]) -> Targets {
        let n = self.anchors.anchors.len();
        let mut labels = vec![-1i32; n];
        let mut boxes = vec![[0.0f64; CODE_SIZE]; n];
        for (k, kind) in self.classes.iter().enumerate() {
            let idx: Vec<usize> = (0..n)
                .filter(|&i| self.anchors.class_index(i) == k)
                .collect();
            let g: Vec<&Box3d> = gts.iter().filter(|b| b.class == *kind).collect();
            if g.is_empty() || idx.is_empty() {
                for &i in &idx {
                    labels[i] = 0;
                }
                continue;
            }
            let ga: Vec<[f64; 4]> = g.iter().map(|b| aligned_bev_box(b)).collect();
            let ng = g.len();
            // overlaps[a * ng + j]
            let mut ov = vec![0.0f64; idx.len() * ng];
            for (a, &i) in idx.iter().enumerate() {
                for j in 0..ng {
                    ov[a * ng + j] = crate::detect::iou::aligned_iou(&self.aligned[i], &ga[j]);
                }
            }
            let mut a_arg = vec![0usize; idx.len()];
            let mut a_max = vec![0.0f64; idx.len()];
            for a in 0..idx.len() {
                let row = &ov[a * ng..(a + 1) * ng];
                let mut best = 0;
                for j in 1..ng {
                    if row[j] > row[best] {
                        best = j;
                    }
                }
                a_arg[a] = best;
                a_max[a] = row[best];
            }
            let mut g_max = vec![0.0f64; ng];
            for a in 0..idx.len() {
                for j in 0..ng {
                    g_max[j] = g_max[j].max(ov[a * ng + j]);
                }
            }
            for v in g_max.iter_mut() {
                if *v == 0.0 {
                    *v = -1.0; // a ground truth overlapping nothing forces nothing
                }
            }
            let label = (k + 1) as i32;
            let forced: Vec<usize> = (0..idx.len())
                .filter(|&a| (0..ng).any(|j| ov[a * ng + j] == g_max[j]))
                .collect();
            for a in 0..idx.len() {
                if a_max[a] >= self.matched[k] {
                    labels[idx[a]] = label;
                } else if a_max[a] < self.unmatched[k] {
                    labels[idx[a]] = 0;
                }
            }
            for &a in &forced {
                labels[idx[a]] = label;
            }
            for a in 0..idx.len() {
                if labels[idx[a]] > 0 {
                    boxes[idx[a]] = encode(g[a_arg[a]], &self.anchors.anchors[idx[a]]);
                }
            }
        }
        Targets { labels, boxes }
    }
}
