//! The region of interest: the point crop and the object filters.
//!
//! Contract: the wide SpikingRTNH ROI, radar frame, x [0, 72], y [-16, 16],
//! z [-2, 7.6] metres, gridded into 0.4 m cells, 180 x 80 x 24 (X x Y x Z).
//! Two rules, kept apart on purpose:
//! - the *point crop* of the input ([`Roi::contains`]) is strict on every
//!   axis (`min < c < max`), as the authors' voxeliser (`filter_roi`) is;
//! - the *object filter* of the evaluation ([`ObjectFilter::KRadar`],
//!   [`Roi::keep_object`]) keeps an object exactly on a bound, as K-Radar's
//!   label loader does (it drops an object only if `x < x_min or x > x_max`,
//!   ..., or its azimuth `atan2(y, x) * 180 / pi` is below -53 or above 53).
//!
//! [`Roi::keep_for_eval`] is the project's older strict object rule; the
//! synthetic labeller and training still use it.

use crate::boxes::Box3d;
use crate::model::topology::Geometry;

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

    /// A model's region and voxel size (its `[geometry]` table).
    pub fn of(g: &Geometry) -> Roi {
        Roi {
            x: g.roi[0],
            y: g.roi[1],
            z: g.roi[2],
            voxel: g.voxel_size,
        }
    }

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

    /// The project's strict object rule: centre strictly inside and
    /// |azimuth| <= 53 degrees (synthetic labels and training use it).
    pub fn keep_for_eval(&self, b: &Box3d) -> bool {
        self.contains(b.x, b.y, b.z) && b.y.atan2(b.x).abs() <= AZIMUTH_FOV_DEG.to_radians()
    }

    /// K-Radar's object filter (`get_label` with `consider_roi`, after the
    /// calibration): bounds inclusive, azimuth in degrees within [-53, 53].
    pub fn keep_object_kradar(&self, b: &Box3d) -> bool {
        let az = b.y.atan2(b.x) * (180.0 / std::f64::consts::PI);
        if !(-AZIMUTH_FOV_DEG..=AZIMUTH_FOV_DEG).contains(&az) {
            return false;
        }
        !(b.x < self.x[0]
            || b.x > self.x[1]
            || b.y < self.y[0]
            || b.y > self.y[1]
            || b.z < self.z[0]
            || b.z > self.z[1])
    }

    /// Whether an object's centre passes `filter`.
    pub fn keep_object(&self, b: &Box3d, filter: ObjectFilter) -> bool {
        match filter {
            ObjectFilter::KRadar => self.keep_object_kradar(b),
            ObjectFilter::Strict => self.keep_for_eval(b),
        }
    }
}

/// Which objects of a frame the evaluation keeps, by their centre.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ObjectFilter {
    /// K-Radar's: inclusive bounds, azimuth within +-53 degrees inclusive.
    KRadar,
    /// The project's older rule: strictly inside, |azimuth| <= 53 degrees.
    Strict,
}

/// Whether the point lies inside the oriented box (boundary included).
pub fn box_contains(b: &Box3d, x: f64, y: f64, z: f64) -> bool {
    let (dx, dy) = (x - b.x, y - b.y);
    let (s, c) = b.yaw.sin_cos();
    let u = c * dx + s * dy;
    let v = -s * dx + c * dy;
    u.abs() <= b.l / 2.0 && v.abs() <= b.w / 2.0 && (z - b.z).abs() <= b.h / 2.0
}
