//! The `[head]` section of a model file: which readout layers hold the class,
//! box and direction maps, the anchors of each class and the post-processing
//! of AnchorHeadSingle (OpenPCDet conventions, see REFERENCE.md).
//!
//! Shape contract: the anchors of one BEV cell are ordered (class, rotation),
//! so a cell holds `classes.len() * rotations` anchors; the class map has
//! `anchors_per_cell * classes.len()` channels, the box map
//! `anchors_per_cell * 7` and the direction map `anchors_per_cell * dir_bins`.

use serde::{Deserialize, Serialize};

/// Anchor and target-assignment settings of one class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorClass {
    /// K-Radar class name (`Sedan`, `Bus or Truck`).
    pub name: String,
    /// Anchor size (l, w, h) in metres.
    pub size: [f64; 3],
    /// Anchor yaw angles in radians.
    pub rotations: Vec<f64>,
    /// Anchor bottom height in metres; the anchor centre is bottom + h / 2.
    pub bottom_height: f64,
    /// IoU at or above which an anchor is a positive (target assigner).
    pub matched_threshold: f64,
    /// IoU below which an anchor is a negative.
    pub unmatched_threshold: f64,
}

fn default_score_threshold() -> f64 {
    0.1
}
fn default_nms_iou() -> f64 {
    0.01
}
fn default_nms_pre() -> usize {
    4096
}
fn default_nms_post() -> usize {
    500
}
fn default_eval_score() -> f64 {
    0.3
}
fn default_dir_offset() -> f64 {
    0.78539
}
fn default_dir_bins() -> usize {
    2
}

/// The detection head of a model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadSpec {
    /// Name of the readout layer with the class logits.
    pub cls: String,
    /// Name of the readout layer with the 7 box residuals per anchor.
    #[serde(rename = "box")]
    pub box_: String,
    /// Name of the readout layer with the direction-bin logits.
    pub dir: String,
    /// Anchor cell centres aligned to cell centres (OpenPCDet `align_center`).
    #[serde(default)]
    pub align_center: bool,
    #[serde(default = "default_score_threshold")]
    pub score_threshold: f64,
    #[serde(default = "default_nms_iou")]
    pub nms_iou: f64,
    #[serde(default = "default_nms_pre")]
    pub nms_pre: usize,
    #[serde(default = "default_nms_post")]
    pub nms_post: usize,
    /// Score above which a detection is kept for evaluation.
    #[serde(default = "default_eval_score")]
    pub eval_score_threshold: f64,
    #[serde(default = "default_dir_offset")]
    pub dir_offset: f64,
    #[serde(default)]
    pub dir_limit_offset: f64,
    #[serde(default = "default_dir_bins")]
    pub dir_bins: usize,
    /// One entry per class, in class-index order.
    #[serde(rename = "class")]
    pub classes: Vec<AnchorClass>,
}

impl HeadSpec {
    /// Rotations per class (every class must have the same count).
    pub fn rotations(&self) -> usize {
        self.classes.first().map_or(0, |c| c.rotations.len())
    }

    /// Anchors in one BEV cell.
    pub fn anchors_per_cell(&self) -> usize {
        self.classes.len() * self.rotations()
    }
}
