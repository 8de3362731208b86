//! Training samples: a frame's radar points voxelised for the model (T = 1,
//! all points) with its radar-frame ground-truth boxes, optionally flipped
//! about the x axis (OpenPCDet `random_flip_along_x`: y -> -y, yaw -> -yaw
//! for points and boxes).
//!
//! Shape contract: boxes are those `data::layout::load_split` keeps with the
//! model's own ROI (radar visible, centre inside, azimuth +-53 degrees),
//! yaw wrapped to [-pi, pi) as OpenPCDet's data pipeline does.

use crate::boxes::Box3d;
use crate::data::layout::FrameRef;
use crate::data::points::{read_points, Points};
use crate::detect::iou::limit_period;
use crate::error::Result;
use crate::input::{step_inputs, VoxelFrame};
use crate::model::topology::Geometry;

/// One training example.
#[derive(Debug, Clone)]
pub struct Sample {
    pub voxels: VoxelFrame,
    pub boxes: Vec<Box3d>,
}

/// The model's ROI in OpenPCDet order `[x0, y0, z0, x1, y1, z1]`.
pub fn roi6(g: &Geometry) -> [f64; 6] {
    [
        g.roi[0][0],
        g.roi[1][0],
        g.roi[2][0],
        g.roi[0][1],
        g.roi[1][1],
        g.roi[2][1],
    ]
}

/// Mirrors points and boxes across the x axis.
pub fn flip_y(points: &mut Points, boxes: &mut [Box3d]) {
    let c = points.cols;
    for row in points.data.chunks_exact_mut(c) {
        row[1] = -row[1];
    }
    for b in boxes {
        b.y = -b.y;
        b.yaw = -b.yaw;
    }
}

/// Builds a sample from points and boxes.
pub fn make_sample(
    geom: &Geometry,
    mut points: Points,
    mut boxes: Vec<Box3d>,
    flip: bool,
    at: &str,
) -> Result<Sample> {
    if flip {
        flip_y(&mut points, &mut boxes);
    }
    for b in &mut boxes {
        b.yaw = limit_period(b.yaw, 0.5, 2.0 * std::f64::consts::PI);
    }
    let mut steps = step_inputs(geom, &points, 1, None, at)?;
    Ok(Sample {
        voxels: steps.remove(0),
        boxes,
    })
}

/// Reads a frame's points and builds its sample.
pub fn load_sample(geom: &Geometry, frame: &FrameRef, flip: bool) -> Result<Sample> {
    let points = read_points(&frame.points_path)?;
    let at = format!("{},{}", frame.seq, frame.name);
    make_sample(geom, points, frame.boxes.clone(), flip, &at)
}
