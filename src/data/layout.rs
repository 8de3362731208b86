//! The K-Radar directory layout and split files.
//!
//! Layout contract:
//! - `{root}/{seq}/info_label/{name}` label files (`name` ends in `.txt`);
//! - `{root}/{seq}/info_calib/calib_radar_lidar.txt`;
//! - `{sparse_dir}/{seq}/sprdr_{rdr_idx}.npy` points (`rdr_idx` from the
//!   label header), where `sparse_dir` is `{root}/rdr_sparse` for the data
//!   `spikingrtnh synth` writes;
//! - split files (`train.txt`, `test.txt`): one `seq,name` line per frame.
//!
//! [`load_split`] turns a split into frames with radar-frame boxes kept by the
//! evaluation filter (ROI, +-53 degrees azimuth, detected classes, radar
//! visible); frames left without an object are skipped, as K-Radar does.

use std::path::{Path, PathBuf};

use crate::boxes::Box3d;
use crate::data::calib::{read_calib, Calib};
use crate::data::labels::{read_labels, LabelHeader, Visibility};
use crate::data::roi::{ObjectFilter, Roi};
use crate::error::{Error, Result};

/// Where a data set's files live.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Holds `{seq}/info_label` and `{seq}/info_calib`.
    pub root: PathBuf,
    /// Holds `{seq}/sprdr_*.npy`.
    pub sparse_dir: PathBuf,
}

/// One line of a split file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SplitEntry {
    pub seq: String,
    /// The label file name, with `.txt`.
    pub name: String,
}

/// A frame ready for evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRef {
    pub seq: String,
    pub name: String,
    pub header: LabelHeader,
    pub label_path: PathBuf,
    pub points_path: PathBuf,
    /// Radar-frame boxes that pass the evaluation filter.
    pub boxes: Vec<Box3d>,
}

impl Layout {
    /// The layout `spikingrtnh synth` writes: points under `{root}/rdr_sparse`.
    pub fn synth(root: impl Into<PathBuf>) -> Self {
        let root = root.into();
        Layout {
            sparse_dir: root.join("rdr_sparse"),
            root,
        }
    }

    /// A layout with a separate points directory (real K-Radar).
    pub fn new(root: impl Into<PathBuf>, sparse_dir: impl Into<PathBuf>) -> Self {
        Layout {
            root: root.into(),
            sparse_dir: sparse_dir.into(),
        }
    }

    pub fn label_path(&self, seq: &str, name: &str) -> PathBuf {
        self.root.join(seq).join("info_label").join(name)
    }

    pub fn calib_path(&self, seq: &str) -> PathBuf {
        self.root
            .join(seq)
            .join("info_calib")
            .join("calib_radar_lidar.txt")
    }

    pub fn points_path(&self, seq: &str, rdr_idx: &str) -> PathBuf {
        self.sparse_dir
            .join(seq)
            .join(format!("sprdr_{rdr_idx}.npy"))
    }

    pub fn split_path(&self, split: &str) -> PathBuf {
        self.root.join(format!("{split}.txt"))
    }
}

/// Parses a split file's text: `seq,name` per line, blank lines ignored. A
/// name without `.txt` gets it appended. A frame listed twice is an error
/// naming both lines (it would be scored twice).
pub fn parse_split(text: &str, path: &Path) -> Result<Vec<SplitEntry>> {
    let mut out = Vec::new();
    let mut seen: std::collections::HashMap<(String, String), usize> = Default::default();
    for (i, line) in text.lines().enumerate() {
        let t = line.trim();
        if t.is_empty() {
            continue;
        }
        let bad = |msg: String| Error::Line {
            path: path.to_path_buf(),
            line: i + 1,
            msg,
        };
        let (seq, name) = t
            .split_once(',')
            .ok_or_else(|| bad(format!("`{t}` is not `seq,name`")))?;
        let (seq, name) = (seq.trim(), name.trim());
        if seq.is_empty() || !seq.chars().all(|c| c.is_ascii_digit()) {
            return Err(bad(format!("sequence `{seq}` is not a number")));
        }
        if name.is_empty() || name.contains(',') || name.contains('/') || name.contains('\\') {
            return Err(bad(format!("bad frame name `{name}`")));
        }
        let name = if name.ends_with(".txt") {
            name.to_string()
        } else {
            format!("{name}.txt")
        };
        if let Some(first) = seen.insert((seq.to_string(), name.clone()), i + 1) {
            return Err(bad(format!(
                "frame `{seq},{name}` is listed again (first on line {first})"
            )));
        }
        out.push(SplitEntry {
            seq: seq.to_string(),
            name,
        });
    }
    Ok(out)
}

/// Reads a split file.
pub fn read_split(path: &Path) -> Result<Vec<SplitEntry>> {
    let text = crate::io::read_text(path)?;
    parse_split(&text, path)
}

/// Writes a split file atomically.
pub fn write_split(path: &Path, entries: &[SplitEntry]) -> Result<()> {
    let mut s = String::new();
    for e in entries {
        s.push_str(&e.seq);
        s.push(',');
        s.push_str(&e.name);
        s.push('\n');
    }
    crate::io::write_atomic(path, s.as_bytes())
}

/// One frame of a split with the objects that pass `visibility` and whose
/// centres pass `filter` (radar frame). The one frame-selection rule: the
/// project's older rule (radar-visible, strictly inside; [`load_frame`]) and
/// every evaluation protocol's (`eval::split`) are parameters of it.
pub fn load_frame_with(
    layout: &Layout,
    entry: &SplitEntry,
    roi: &Roi,
    visibility: Visibility,
    filter: ObjectFilter,
    calib: &Calib,
) -> Result<FrameRef> {
    let label_path = layout.label_path(&entry.seq, &entry.name);
    let labels = read_labels(&label_path, None)?;
    let boxes = labels
        .objects
        .iter()
        .filter(|o| o.passes(visibility))
        .filter_map(|o| o.bbox_lidar())
        .map(|b| calib.lidar_to_radar(&b))
        .filter(|b| roi.keep_object(b, filter))
        .collect();
    Ok(FrameRef {
        seq: entry.seq.clone(),
        name: entry.name.clone(),
        points_path: layout.points_path(&entry.seq, &labels.header.rdr_idx),
        header: labels.header,
        label_path,
        boxes,
    })
}

/// The frames of a split that keep at least one object under `visibility`
/// and `filter`, in split order; each sequence's calibration is read once.
pub fn load_split_with(
    layout: &Layout,
    split: &str,
    roi: &Roi,
    visibility: Visibility,
    filter: ObjectFilter,
) -> Result<Vec<FrameRef>> {
    let entries = read_split(&layout.split_path(split))?;
    let mut out = Vec::with_capacity(entries.len());
    let mut calibs: std::collections::HashMap<String, Calib> = Default::default();
    for e in &entries {
        let calib = match calibs.get(&e.seq) {
            Some(c) => *c,
            None => {
                let c = read_calib(&layout.calib_path(&e.seq))?;
                calibs.insert(e.seq.clone(), c);
                c
            }
        };
        let f = load_frame_with(layout, e, roi, visibility, filter, &calib)?;
        if !f.boxes.is_empty() {
            out.push(f);
        }
    }
    Ok(out)
}

/// One frame under the project's older rule (radar-visible objects strictly
/// inside the ROI and the +-53 degree field of view), which training uses;
/// `calib` is read from the layout when not given.
pub fn load_frame(
    layout: &Layout,
    entry: &SplitEntry,
    roi: &Roi,
    calib: Option<&Calib>,
) -> Result<FrameRef> {
    let calib = match calib {
        Some(c) => *c,
        None => read_calib(&layout.calib_path(&entry.seq))?,
    };
    load_frame_with(
        layout,
        entry,
        roi,
        Visibility::RadarOnly,
        ObjectFilter::Strict,
        &calib,
    )
}

/// Reads a split (`{root}/{split}.txt`) and returns its frames that keep at
/// least one object under the rule of [`load_frame`], in split order.
pub fn load_split(layout: &Layout, split: &str, roi: &Roi) -> Result<Vec<FrameRef>> {
    load_split_with(
        layout,
        split,
        roi,
        Visibility::RadarOnly,
        ObjectFilter::Strict,
    )
}

/// The calibration file of the sequence a label file belongs to, if the label
/// sits in K-Radar's layout (`{seq}/info_label/{name}` next to
/// `{seq}/info_calib/calib_radar_lidar.txt`) and that file exists.
pub fn sibling_calib(label_path: &Path) -> Option<PathBuf> {
    let dir = label_path.parent()?;
    if dir.file_name()? != "info_label" {
        return None;
    }
    let p = dir
        .parent()?
        .join("info_calib")
        .join("calib_radar_lidar.txt");
    p.is_file().then_some(p)
}
