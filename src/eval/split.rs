//! Ground truth and predictions of a split, frame by frame (mode A of
//! `spikingrtnh eval`).
//!
//! Shape contract: frames come from `data::layout::load_split` (split order,
//! frames without an evaluated object skipped); the predictions of frame
//! `{seq},{name}` are read from `{pdir}/{seq}/{name}` (KITTI prediction
//! rows; `name` ends in `.txt`). A missing prediction file is an error: the
//! K-Radar tools write a dummy row for a frame without detections.

use std::path::{Path, PathBuf};

use crate::boxes::Box3d;
use crate::data::layout::FrameRef;
use crate::detect::Detection;
use crate::error::Result;
use crate::eval::kitti_rows::read_predictions;

/// The prediction file of a frame under `pdir`.
pub fn prediction_path(pdir: &Path, seq: &str, name: &str) -> PathBuf {
    pdir.join(seq).join(name)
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
