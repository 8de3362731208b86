//! The radar-LiDAR calibration file (`{seq}/info_calib/calib_radar_lidar.txt`).
//!
//! Format contract: line 1 is free text; line 2 holds comma-separated floats
//! of which the 2nd and 3rd are dx and dy (metres). A label box (LiDAR frame)
//! moves to the radar frame by adding (dx, dy) and the fixed z offset 0.7 m;
//! yaw and extents are unchanged.

use std::path::Path;

use crate::boxes::Box3d;
use crate::error::{Error, Result};

/// K-Radar's fixed LiDAR-to-radar height offset (`z_offset`), metres.
pub const Z_OFFSET: f64 = 0.7;

/// The translation from the LiDAR frame to the radar frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calib {
    pub dx: f64,
    pub dy: f64,
    pub dz: f64,
}

impl Calib {
    /// A calibration with K-Radar's z offset.
    pub fn new(dx: f64, dy: f64) -> Self {
        Calib {
            dx,
            dy,
            dz: Z_OFFSET,
        }
    }

    /// The identity (labels already in the radar frame).
    pub fn identity() -> Self {
        Calib {
            dx: 0.0,
            dy: 0.0,
            dz: 0.0,
        }
    }

    /// LiDAR frame -> radar frame.
    pub fn lidar_to_radar(&self, b: &Box3d) -> Box3d {
        Box3d {
            x: b.x + self.dx,
            y: b.y + self.dy,
            z: b.z + self.dz,
            ..*b
        }
    }

    /// Radar frame -> LiDAR frame.
    pub fn radar_to_lidar(&self, b: &Box3d) -> Box3d {
        Box3d {
            x: b.x - self.dx,
            y: b.y - self.dy,
            z: b.z - self.dz,
            ..*b
        }
    }
}

/// Parses the calibration file's text.
pub fn parse_calib(text: &str, path: &Path) -> Result<Calib> {
    let line = text
        .lines()
        .nth(1)
        .ok_or_else(|| Error::format(path, "calibration file has no line 2"))?;
    let vals = line
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<std::result::Result<Vec<f64>, _>>()
        .map_err(|_| Error::Line {
            path: path.to_path_buf(),
            line: 2,
            msg: format!("`{}` is not comma-separated numbers", line.trim()),
        })?;
    if vals.len() < 3 {
        return Err(Error::Line {
            path: path.to_path_buf(),
            line: 2,
            msg: format!("need at least 3 values, got {}", vals.len()),
        });
    }
    if !vals[1].is_finite() || !vals[2].is_finite() {
        return Err(Error::Line {
            path: path.to_path_buf(),
            line: 2,
            msg: "dx, dy must be finite".into(),
        });
    }
    Ok(Calib::new(vals[1], vals[2]))
}

/// Reads a calibration file.
pub fn read_calib(path: &Path) -> Result<Calib> {
    let text = crate::io::read_text(path)?;
    parse_calib(&text, path)
}

/// Writes a calibration file (frame offset 0, then dx, dy), atomically.
pub fn write_calib(path: &Path, calib: &Calib) -> Result<()> {
    let text = format!(
        "* frame difference, dx, dy (radar = lidar + (dx, dy), z + {Z_OFFSET})\n0, {}, {}\n",
        calib.dx, calib.dy
    );
    crate::io::write_atomic(path, text.as_bytes())
}
