//! Oriented 3D boxes in the radar frame, shared by the data set readers, the
//! detection decoder and the evaluator.
//!
//! Shape contract: centre (x, y, z) in metres, full extents (l, w, h) in
//! metres (K-Radar label files store half-extents; readers double them), yaw in
//! radians about +z, counter-clockwise from +x.

use serde::{Deserialize, Serialize};

/// The two classes SpikingRTNH detects.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub enum ObjClass {
    /// K-Radar `Sedan`.
    Sedan,
    /// K-Radar `Bus or Truck` (JSON also accepts K-Radar's spelling).
    #[serde(alias = "Bus or Truck")]
    BusOrTruck,
}

impl ObjClass {
    /// The class name as K-Radar label files spell it.
    pub fn kradar_name(self) -> &'static str {
        match self {
            ObjClass::Sedan => "Sedan",
            ObjClass::BusOrTruck => "Bus or Truck",
        }
    }

    /// Parses a K-Radar class name; other K-Radar classes give `None`.
    pub fn from_kradar_name(s: &str) -> Option<Self> {
        match s.trim() {
            "Sedan" => Some(ObjClass::Sedan),
            "Bus or Truck" => Some(ObjClass::BusOrTruck),
            _ => None,
        }
    }

    /// The KITTI-style keyword of the evaluation rows (`sed`, `bus`).
    pub fn kitti_keyword(self) -> &'static str {
        match self {
            ObjClass::Sedan => "sed",
            ObjClass::BusOrTruck => "bus",
        }
    }
}

/// An oriented 3D box.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Box3d {
    pub class: ObjClass,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub l: f64,
    pub w: f64,
    pub h: f64,
    /// Radians.
    pub yaw: f64,
}
