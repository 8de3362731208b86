//! The region of interest and the evaluation filter.
//!
//! Contract: the wide SpikingRTNH ROI, radar frame, x [0, 72], y [-16, 16],
//! z [-2, 7.6] metres, gridded into 0.4 m cells, 180 x 80 x 24 (X x Y x Z).
//! A point is inside when strictly inside on every axis. An object is kept for
//! evaluation when its centre is inside and its azimuth atan2(y, x) is within
//! +-53 degrees.

use crate::boxes::Box3d;

/// An axis-aligned region and its voxel size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Roi {
    pub x: [f64; 2],
    pub y: [f64; 2],
    pub z: [f64; 2],
    pub voxel: f64,
}

/// The radar's azimuth field of view, half-width in degrees.
pub const AZIMUTH_FOV_DEG: f64 = 53.0;

impl Roi {
    /// The wide ROI SpikingRTNH uses.
    pub const WIDE: Roi = Roi {
        x: [0.0, 72.0],
        y: [-16.0, 16.0],
        z: [-2.0, 7.6],
        voxel: 0.4,
    };

    /// Grid size (X, Y, Z) = round(range / voxel).
    pub fn grid(&self) -> [usize; 3] {
        let n = |r: [f64; 2]| ((r[1] - r[0]) / self.voxel).round() as usize;
        [n(self.x), n(self.y), n(self.z)]
    }

    /// Strictly inside on every axis.
    pub fn contains(&self, x: f64, y: f64, z: f64) -> bool {
        self.x[0] < x
            && x < self.x[1]
            && self.y[0] < y
            && y < self.y[1]
            && self.z[0] < z
            && z < self.z[1]
    }

    /// The evaluation filter: centre inside and |azimuth| <= 53 degrees.
    pub fn keep_for_eval(&self, b: &Box3d) -> bool {
        self.contains(b.x, b.y, b.z) && b.y.atan2(b.x).abs() <= AZIMUTH_FOV_DEG.to_radians()
    }
}

/// Whether the point lies inside the oriented box (boundary included).
pub fn box_contains(b: &Box3d, x: f64, y: f64, z: f64) -> bool {
    let (dx, dy) = (x - b.x, y - b.y);
    let (s, c) = b.yaw.sin_cos();
    let u = c * dx + s * dy;
    let v = -s * dx + c * dy;
    u.abs() <= b.l / 2.0 && v.abs() <= b.w / 2.0 && (z - b.z).abs() <= b.h / 2.0
}
