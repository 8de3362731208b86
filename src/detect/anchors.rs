//! Anchor generation as OpenPCDet's `AnchorGenerator` with
//! `AnchorHeadSingle` (one anchor set per class, feature-map stride 1).
//!
//! Shape contract: for a BEV grid of `ny` rows x `nx` columns over the ROI
//! `[x_min, y_min, z_min, x_max, y_max, z_max]` (OpenPCDet
//! `POINT_CLOUD_RANGE` order), the anchors are stored in the order
//! (iy, ix, class, rotation), i.e. OpenPCDet's `torch.cat(anchors, dim=-3)`
//! followed by `view(-1, 7)`: anchor `((iy * nx + ix) * classes + k) *
//! rotations + r`. Centres: with `align_center` false, x = x_min + ix *
//! (x_max - x_min) / (nx - 1) (x_min to x_max inclusive), likewise y; with it
//! true, x = x_min + (ix + 0.5) * (x_max - x_min) / nx. z = bottom + h / 2.

use crate::boxes::Box3d;
use crate::error::{Error, Result};
use crate::model::head_spec::HeadSpec;

/// All anchors of a head over its BEV grid.
#[derive(Debug, Clone, PartialEq)]
pub struct AnchorGrid {
    /// BEV rows (Y).
    pub ny: usize,
    /// BEV columns (X).
    pub nx: usize,
    /// Classes (anchor sets).
    pub classes: usize,
    /// Rotations per class.
    pub rotations: usize,
    /// `ny * nx * classes * rotations` anchors, order (iy, ix, class, rot).
    pub anchors: Vec<Box3d>,
}

impl AnchorGrid {
    /// Anchors in one BEV cell.
    pub fn per_cell(&self) -> usize {
        self.classes * self.rotations
    }

    /// The flat index of anchor (iy, ix, class, rotation).
    pub fn index(&self, iy: usize, ix: usize, class: usize, rot: usize) -> usize {
        ((iy * self.nx + ix) * self.classes + class) * self.rotations + rot
    }

    /// The class index (anchor set) of flat anchor `i`.
    pub fn class_index(&self, i: usize) -> usize {
        (i / self.rotations) % self.classes
    }
}

/// The anchor-centre coordinates along one axis, as OpenPCDet's
/// `torch.arange(min + offset, max + 1e-5, stride)` yields them.
fn shifts(min: f64, max: f64, n: usize, align_center: bool) -> Vec<f64> {
    if align_center {
        let stride = (max - min) / n as f64;
        (0..n).map(|i| min + (i as f64 + 0.5) * stride).collect()
    } else if n == 1 {
        // OpenPCDet divides by n - 1 = 0 here; a single cell sits at min.
        vec![min]
    } else {
        let stride = (max - min) / (n - 1) as f64;
        (0..n).map(|i| min + i as f64 * stride).collect()
    }
}

/// Generates the anchors of `spec` over a `ny` x `nx` BEV grid covering `roi`.
pub fn generate_anchors(
    spec: &HeadSpec,
    ny: usize,
    nx: usize,
    roi: [f64; 6],
) -> Result<AnchorGrid> {
    spec.validate()?;
    if ny == 0 || nx == 0 {
        return Err(Error::Config(format!(
            "anchor grid {ny} x {nx} has no cells"
        )));
    }
    if roi.iter().any(|v| !v.is_finite()) || roi[3] <= roi[0] || roi[4] <= roi[1] {
        return Err(Error::Config(format!(
            "ROI {roi:?} must be finite with x_max > x_min and y_max > y_min"
        )));
    }
    let xs = shifts(roi[0], roi[3], nx, spec.align_center);
    let ys = shifts(roi[1], roi[4], ny, spec.align_center);
    let kinds = spec.obj_classes()?;
    let rotations = spec.rotations();
    let mut anchors = Vec::with_capacity(ny * nx * spec.anchors_per_cell());
    for &y in &ys {
        for &x in &xs {
            for (c, kind) in spec.classes.iter().zip(&kinds) {
                for &yaw in &c.rotations {
                    anchors.push(Box3d {
                        class: *kind,
                        x,
                        y,
                        z: c.bottom_height + c.size[2] / 2.0,
                        l: c.size[0],
                        w: c.size[1],
                        h: c.size[2],
                        yaw,
                    });
                }
            }
        }
    }
    Ok(AnchorGrid {
        ny,
        nx,
        classes: spec.classes.len(),
        rotations,
        anchors,
    })
}
