//! Ground truth and predictions of a split, frame by frame, under an
//! evaluation protocol.
//!
//! Shape contract: [`load_eval_split`] reads `{root}/{split}.txt` and returns,
//! in split order, the frames that keep at least one object (K-Radar's
//! `remove_0_obj`), each with its radar-frame boxes chosen by the protocol's
//! [`GroundTruthRules`]: detected classes only, the visibility rule, the
//! object filter (on unrounded centres, after the calibration), then, for the
//! K-Radar protocols, every number rounded to 2 decimals as
//! `dict_datum_to_kitti` writes its rows. The predictions of frame
//! `{seq},{name}` are read from `{pdir}/{seq}/{name}` (KITTI prediction rows;
//! `name` ends in `.txt`). A missing prediction file is an error: the
//! K-Radar tools, and mode B, write a dummy row for a frame without
//! detections.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::boxes::Box3d;
use crate::data::calib::Calib;
use crate::data::labels::Visibility;
use crate::data::layout::{load_frame_with, load_split_with, FrameRef, Layout, SplitEntry};
use crate::data::roi::{ObjectFilter, Roi};
use crate::detect::Detection;
use crate::error::Result;
use crate::eval::ap::Protocol;
use crate::eval::kitti_rows::read_predictions;

/// How ground-truth boxes are chosen and written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct GroundTruthRules {
    pub visibility: Visibility,
    pub filter: ObjectFilter,
    /// Round every box number to 2 decimals (numpy's `np.round(v, 2)`).
    pub round_2dp: bool,
}

impl GroundTruthRules {
    /// The rules of a protocol.
    pub fn of(p: Protocol) -> Self {
        GroundTruthRules {
            visibility: p.visibility(),
            filter: p.object_filter(),
            round_2dp: p.rounds_ground_truth(),
        }
    }
}

/// numpy's `np.round(v, 2)`: `rint(v * 100) / 100` (ties to even).
pub fn round_2dp(v: f64) -> f64 {
    (v * 100.0).round_ties_even() / 100.0
}

/// A box with every number rounded as K-Radar's ground-truth rows are.
pub fn round_box(b: &Box3d) -> Box3d {
    Box3d {
        class: b.class,
        x: round_2dp(b.x),
        y: round_2dp(b.y),
        z: round_2dp(b.z),
        l: round_2dp(b.l),
        w: round_2dp(b.w),
        h: round_2dp(b.h),
        yaw: round_2dp(b.yaw),
    }
}

/// One frame's ground truth under `rules`: the data layer's selection,
/// then K-Radar's rounding when the rules ask for it.
pub fn load_eval_frame(
    layout: &Layout,
    entry: &SplitEntry,
    roi: &Roi,
    rules: GroundTruthRules,
    calib: &Calib,
) -> Result<FrameRef> {
    let mut f = load_frame_with(layout, entry, roi, rules.visibility, rules.filter, calib)?;
    apply_rounding(&mut f, rules);
    Ok(f)
}

/// The frames of a split with at least one evaluated object, in split order.
pub fn load_eval_split(
    layout: &Layout,
    split: &str,
    roi: &Roi,
    rules: GroundTruthRules,
) -> Result<Vec<FrameRef>> {
    let mut frames = load_split_with(layout, split, roi, rules.visibility, rules.filter)?;
    for f in &mut frames {
        apply_rounding(f, rules);
    }
    Ok(frames)
}

/// Rounding comes after the selection: K-Radar filters the unrounded boxes.
fn apply_rounding(f: &mut FrameRef, rules: GroundTruthRules) {
    if rules.round_2dp {
        for b in &mut f.boxes {
            *b = round_box(b);
        }
    }
}

/// The prediction file of a frame under `pdir`.
pub fn prediction_path(pdir: &Path, seq: &str, name: &str) -> PathBuf {
    pdir.join(seq).join(name)
}

/// The rows directory of a `--predictions` argument: mode B's output
/// directory `ODIR` holds its rows under `ODIR/pred`, so `ODIR` is accepted
/// as well as `ODIR/pred`.
pub fn resolve_prediction_dir(pdir: &Path) -> PathBuf {
    let inner = pdir.join("pred");
    if inner.is_dir() && pdir.join("eval.json").is_file() {
        inner
    } else {
        pdir.to_path_buf()
    }
}

/// The ground truth of the frames, in order.
pub fn ground_truth(frames: &[FrameRef]) -> Vec<Vec<Box3d>> {
    frames.iter().map(|f| f.boxes.clone()).collect()
}

/// Reads the predictions of every frame; with `min_score`, keeps only
/// detections with a score strictly above it.
pub fn read_split_predictions(
    pdir: &Path,
    frames: &[FrameRef],
    min_score: Option<f64>,
) -> Result<Vec<Vec<Detection>>> {
    frames
        .iter()
        .map(|f| {
            let mut d = read_predictions(&prediction_path(pdir, &f.seq, &f.name))?;
            if let Some(t) = min_score {
                d.retain(|x| x.score > t);
            }
            Ok(d)
        })
        .collect()
}
