//! K-Radar label files (`{seq}/info_label/{name}.txt`).
//!
//! Format contract: fields separated by `", "` (any whitespace around commas
//! is accepted). Line 1 is the header, in one of two styles:
//! `* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)=RDR_LDR64_CAMF_LDR128_CAMR, timestamp=T`
//! or the older `* radar idx: R, lidar idx: L, camera idx: C, time: T, ...`.
//! Then one object a line, in the LiDAR frame, sizes as half-extents, yaw in
//! degrees:
//! - v1.0: `*, idx, prev_idx, class, x, y, z, yaw_deg, l/2, w/2, h/2` (11 fields)
//! - v1.1: `*, avail, idx, prev_idx, class, x, y, z, yaw_deg, l/2, w/2, h/2` (12)
//! - v2.0: `*, idx, class, x, y, z, yaw_deg, l/2, w/2, h/2` (10)
//! - v2.1: `*, avail, idx, class, x, y, z, yaw_deg, l/2, w/2, h/2` (11)
//!
//! v1.0 and v2.1 both have 11 fields; the second field tells them apart (an
//! integer index in v1.0, an availability tag such as `R` or `L1` in v2.1).
//! Parsed boxes have full extents and yaw in radians, still in the LiDAR
//! frame; [`crate::data::calib::Calib`] moves them to the radar frame. Blank
//! lines are ignored; anything else malformed is an [`Error::Line`].
//!
//! Visibility: [`Visibility`] selects the evaluated objects by their tag.
//! K-Radar evaluates every object (`onlyR: False` in all its configs);
//! [`LabelObject::radar_visible`] is the `onlyR: True` rule.

use std::fmt::Write as _;
use std::path::Path;

use crate::boxes::{Box3d, ObjClass};
use crate::error::{Error, Result};

/// The four object-line layouts of K-Radar label files.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LabelVersion {
    V1_0,
    V1_1,
    V2_0,
    V2_1,
}

/// The header line's frame indices.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelHeader {
    /// Radar frame index as written (zero-padded), e.g. `00064`; names
    /// `sprdr_{rdr_idx}.npy`.
    pub rdr_idx: String,
    /// The other sensor indices, as written (new style: LiDAR-64, front camera,
    /// LiDAR-128, rear camera; old style: LiDAR, camera).
    pub other_idx: Vec<String>,
    /// Timestamp in seconds, if the header has one.
    pub timestamp: Option<f64>,
    /// True for the older `* radar idx: ...` style.
    pub old_style: bool,
}

impl LabelHeader {
    /// The header line in its own style, as K-Radar writes it.
    pub fn to_line(&self) -> String {
        if self.old_style {
            let mut s = format!("* radar idx: {}", self.rdr_idx);
            if let Some(l) = self.other_idx.first() {
                let _ = write!(s, ", lidar idx: {l}");
            }
            if let Some(c) = self.other_idx.get(1) {
                let _ = write!(s, ", camera idx: {c}");
            }
            if let Some(t) = self.timestamp {
                let _ = write!(s, ", time: {t}");
            }
            s
        } else {
            let mut idx = vec![self.rdr_idx.clone()];
            idx.extend(self.other_idx.iter().cloned());
            let mut s = format!(
                "* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)={}",
                idx.join("_")
            );
            if let Some(t) = self.timestamp {
                let _ = write!(s, ", timestamp={t:.9}");
            }
            s
        }
    }
}

/// One object line.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelObject {
    /// The class name as written (K-Radar has classes beyond the two detected).
    pub class_name: String,
    /// The detected class, `None` for other K-Radar classes.
    pub class: Option<ObjClass>,
    /// Object index (track id) within the sequence.
    pub idx: i64,
    /// Previous-frame index (v1.x only).
    pub prev_idx: Option<i64>,
    /// Availability tag (v1.1, v2.1): `R` = seen by the radar, `L`/`L1` = LiDAR only.
    pub avail: Option<String>,
    /// Centre in the LiDAR frame, metres.
    pub x: f64,
    pub y: f64,
    pub z: f64,
    /// Full extents, metres (twice the file's half-extents).
    pub l: f64,
    pub w: f64,
    pub h: f64,
    /// Radians (the file stores degrees).
    pub yaw: f64,
}

impl LabelObject {
    /// The box in the LiDAR frame, if the class is one SpikingRTNH detects.
    pub fn bbox_lidar(&self) -> Option<Box3d> {
        self.class.map(|class| Box3d {
            class,
            x: self.x,
            y: self.y,
            z: self.z,
            l: self.l,
            w: self.w,
            h: self.h,
            yaw: self.yaw,
        })
    }

    /// Whether the radar sees the object: objects without an availability tag
    /// count as visible; tagged ones only if the tag is `R`.
    pub fn radar_visible(&self) -> bool {
        match &self.avail {
            None => true,
            Some(a) => a.trim() == "R",
        }
    }

    /// Whether the object is evaluated under a visibility rule.
    pub fn passes(&self, v: Visibility) -> bool {
        match v {
            Visibility::All => true,
            Visibility::RadarOnly => self.radar_visible(),
        }
    }
}

/// Which objects of a label file are evaluated, by their availability tag
/// (`R`, `L`, `L1` in v1.1 / v2.1 labels; v1.0 and v2.0 have none and count
/// as `R`, as K-Radar's loaders set it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Visibility {
    /// Every object, whatever its tag: K-Radar's `onlyR: False`, which every
    /// one of its configs sets.
    All,
    /// Only objects tagged `R` (or untagged): K-Radar's `onlyR: True`.
    RadarOnly,
}

/// A parsed label file.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelFile {
    pub header: LabelHeader,
    /// `None` when the file has no object line.
    pub version: Option<LabelVersion>,
    pub objects: Vec<LabelObject>,
}

fn line_err(path: &Path, line: usize, msg: impl Into<String>) -> Error {
    Error::Line {
        path: path.to_path_buf(),
        line,
        msg: msg.into(),
    }
}

fn split_fields(line: &str) -> Vec<&str> {
    line.split(',').map(str::trim).collect()
}

/// Parses the header line (`lineno` is 1-based, for errors).
pub fn parse_header(line: &str, path: &Path, lineno: usize) -> Result<LabelHeader> {
    let t = line.trim();
    let body = t
        .strip_prefix('*')
        .ok_or_else(|| line_err(path, lineno, "header line must start with `*`"))?
        .trim();
    if let Some(rest) = body.strip_prefix("idx(") {
        // New style: `idx(names)=A_B_C_D_E, timestamp=T`.
        let eq = rest
            .find(")=")
            .ok_or_else(|| line_err(path, lineno, "header `idx(...)` lacks `)=`"))?;
        let after = &rest[eq + 2..];
        let mut parts = after.split(',').map(str::trim);
        let idx = parts.next().unwrap_or("");
        let ids: Vec<&str> = idx.split('_').collect();
        if ids.is_empty()
            || ids
                .iter()
                .any(|s| s.is_empty() || s.parse::<u64>().is_err())
        {
            return Err(line_err(
                path,
                lineno,
                format!("header index `{idx}` is not `_`-separated numbers"),
            ));
        }
        let mut timestamp = None;
        for p in parts {
            if let Some(v) = p.strip_prefix("timestamp=") {
                timestamp = Some(
                    v.trim()
                        .parse::<f64>()
                        .ok()
                        .filter(|t| t.is_finite())
                        .ok_or_else(|| {
                            line_err(
                                path,
                                lineno,
                                format!("header timestamp `{v}` is not a finite number"),
                            )
                        })?,
                );
            }
        }
        return Ok(LabelHeader {
            rdr_idx: ids[0].to_string(),
            other_idx: ids[1..].iter().map(|s| s.to_string()).collect(),
            timestamp,
            old_style: false,
        });
    }
    if body.starts_with("radar idx") {
        // Old style: `radar idx: R, lidar idx: L, camera idx: C, time: T, ...`.
        let mut rdr = None;
        let mut others = Vec::new();
        let mut timestamp = None;
        for p in body.split(',').map(str::trim) {
            let Some((k, v)) = p.split_once(':') else {
                return Err(line_err(
                    path,
                    lineno,
                    format!("header field `{p}` lacks `:`"),
                ));
            };
            let (k, v) = (k.trim(), v.trim());
            match k {
                "radar idx" => {
                    if v.parse::<u64>().is_err() {
                        return Err(line_err(
                            path,
                            lineno,
                            format!("radar idx `{v}` is not a number"),
                        ));
                    }
                    rdr = Some(v.to_string());
                }
                "lidar idx" | "camera idx" => others.push(v.to_string()),
                "time" => {
                    timestamp = Some(v.parse::<f64>().ok().filter(|t| t.is_finite()).ok_or_else(
                        || {
                            line_err(
                                path,
                                lineno,
                                format!("header time `{v}` is not a finite number"),
                            )
                        },
                    )?)
                }
                _ => {}
            }
        }
        let rdr_idx = rdr.ok_or_else(|| line_err(path, lineno, "header lacks `radar idx`"))?;
        return Ok(LabelHeader {
            rdr_idx,
            other_idx: others,
            timestamp,
            old_style: true,
        });
    }
    Err(line_err(
        path,
        lineno,
        "header is neither `* idx(...)=...` nor `* radar idx: ...`",
    ))
}

/// Guesses an object line's version from its fields.
fn detect_version(fields: &[&str]) -> Option<LabelVersion> {
    match fields.len() {
        10 => Some(LabelVersion::V2_0),
        12 => Some(LabelVersion::V1_1),
        11 => {
            if fields[1].parse::<i64>().is_ok() {
                Some(LabelVersion::V1_0)
            } else {
                Some(LabelVersion::V2_1)
            }
        }
        _ => None,
    }
}

/// Parses one object line of a known version.
pub fn parse_object(
    line: &str,
    version: LabelVersion,
    path: &Path,
    lineno: usize,
) -> Result<LabelObject> {
    let f = split_fields(line);
    let want = match version {
        LabelVersion::V1_0 | LabelVersion::V2_1 => 11,
        LabelVersion::V1_1 => 12,
        LabelVersion::V2_0 => 10,
    };
    if f.len() != want {
        return Err(line_err(
            path,
            lineno,
            format!(
                "{version:?} object line needs {want} fields, got {}",
                f.len()
            ),
        ));
    }
    if f[0] != "*" {
        return Err(line_err(path, lineno, "object line must start with `*`"));
    }
    let int = |i: usize, what: &str| -> Result<i64> {
        f[i].parse::<i64>().map_err(|_| {
            line_err(
                path,
                lineno,
                format!("field {} ({what}) `{}` is not an integer", i + 1, f[i]),
            )
        })
    };
    let (avail, idx, prev_idx, class_at) = match version {
        LabelVersion::V1_0 => (None, int(1, "idx")?, Some(int(2, "prev_idx")?), 3),
        LabelVersion::V1_1 => (
            Some(f[1].to_string()),
            int(2, "idx")?,
            Some(int(3, "prev_idx")?),
            4,
        ),
        LabelVersion::V2_0 => (None, int(1, "idx")?, None, 2),
        LabelVersion::V2_1 => (Some(f[1].to_string()), int(2, "idx")?, None, 3),
    };
    let class_name = f[class_at].to_string();
    if class_name.is_empty() {
        return Err(line_err(path, lineno, "empty class name"));
    }
    let mut v = [0f64; 7];
    const NAMES: [&str; 7] = ["x", "y", "z", "yaw_deg", "l/2", "w/2", "h/2"];
    for (k, slot) in v.iter_mut().enumerate() {
        let i = class_at + 1 + k;
        let val = f[i].parse::<f64>().map_err(|_| {
            line_err(
                path,
                lineno,
                format!("field {} ({}) `{}` is not a number", i + 1, NAMES[k], f[i]),
            )
        })?;
        if !val.is_finite() {
            return Err(line_err(
                path,
                lineno,
                format!("field {} ({}) is not finite", i + 1, NAMES[k]),
            ));
        }
        *slot = val;
    }
    for (k, name) in [(4, "l/2"), (5, "w/2"), (6, "h/2")] {
        if v[k] < 0.0 {
            return Err(line_err(
                path,
                lineno,
                format!("{name} is negative ({})", v[k]),
            ));
        }
        // The box uses full extents: the doubled value must stay finite.
        if !(2.0 * v[k]).is_finite() {
            return Err(line_err(
                path,
                lineno,
                format!("{name} = {} is too large (twice it is not finite)", v[k]),
            ));
        }
    }
    Ok(LabelObject {
        class: ObjClass::from_kradar_name(&class_name),
        class_name,
        idx,
        prev_idx,
        avail,
        x: v[0],
        y: v[1],
        z: v[2],
        yaw: v[3].to_radians(),
        l: 2.0 * v[4],
        w: 2.0 * v[5],
        h: 2.0 * v[6],
    })
}

/// Parses a label file's text. `version` forces a layout; `None` detects it
/// from the first object line (every later line must then match it).
pub fn parse_labels(text: &str, path: &Path, version: Option<LabelVersion>) -> Result<LabelFile> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l))
        .filter(|(_, l)| !l.trim().is_empty());
    let (hl, hline) = lines
        .next()
        .ok_or_else(|| Error::format(path, "empty label file (no header line)"))?;
    let header = parse_header(hline, path, hl)?;
    let mut ver = version;
    let mut objects = Vec::new();
    for (ln, line) in lines {
        let v = match ver {
            Some(v) => v,
            None => {
                let fields = split_fields(line);
                let v = detect_version(&fields).ok_or_else(|| {
                    line_err(
                        path,
                        ln,
                        format!(
                            "object line has {} fields; K-Radar labels have 10, 11 or 12",
                            fields.len()
                        ),
                    )
                })?;
                ver = Some(v);
                v
            }
        };
        objects.push(parse_object(line, v, path, ln)?);
    }
    Ok(LabelFile {
        header,
        version: ver,
        objects,
    })
}

/// Reads and parses a label file (see [`parse_labels`]).
pub fn read_labels(path: &Path, version: Option<LabelVersion>) -> Result<LabelFile> {
    let text = crate::io::read_text(path)?;
    parse_labels(&text, path, version)
}

/// Formats boxes (LiDAR frame) as a v2.0 label file: the header line, then
/// `*, idx, class, x, y, z, yaw_deg, l/2, w/2, h/2` per box.
pub fn format_labels_v2_0(header: &LabelHeader, boxes: &[Box3d]) -> String {
    let mut s = header.to_line();
    s.push('\n');
    for (i, b) in boxes.iter().enumerate() {
        let _ = writeln!(
            s,
            "*, {i}, {}, {}, {}, {}, {}, {}, {}, {}",
            b.class.kradar_name(),
            b.x,
            b.y,
            b.z,
            b.yaw.to_degrees(),
            b.l / 2.0,
            b.w / 2.0,
            b.h / 2.0
        );
    }
    s
}

/// Writes boxes (LiDAR frame) as a v2.0 label file, atomically.
pub fn write_labels_v2_0(path: &Path, header: &LabelHeader, boxes: &[Box3d]) -> Result<()> {
    crate::io::write_atomic(path, format_labels_v2_0(header, boxes).as_bytes())
}
