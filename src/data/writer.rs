//! Writing a synthetic data set in K-Radar's layout.
//!
//! Contract (see [`crate::data::layout`]): frame `i` (0-based) goes to
//! sequence `i / frames_per_seq + 1` with radar index `i % frames_per_seq + 1`
//! (5 digits), label name `{rdr}_{rdr}.txt`; files written are
//! `{out}/{seq}/info_label/{name}` (v2.0 lines, new-style header, LiDAR frame
//! = radar frame minus [`SYNTH_CALIB`]), `{out}/{seq}/info_calib/calib_radar_lidar.txt`,
//! `{out}/rdr_sparse/{seq}/sprdr_{rdr}.npy`, and `{out}/train.txt`,
//! `{out}/test.txt`. Every file is written atomically; a frame whose points
//! and label files both exist is not generated again, so an interrupted run
//! resumes where it stopped. Frame `i` is in the test split when
//! `floor((i + 1) f) > floor(i f)` for test fraction `f`.
//!
//! Reuse is keyed by content: `{out}/synth.json` ([`SynthManifest`]) records
//! every setting that changes a frame (seed, density, weather, Doppler, test
//! fraction, frames per sequence, and a SHA-256 of the simulator's remaining
//! configuration). A run into a directory whose manifest differs, or that
//! holds frames but no manifest, is refused with [`Error::Mismatch`] naming
//! what differs; `--frames` may change (frames are independent of it). The
//! directory is locked for the run and temp files of killed runs removed.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::data::calib::{write_calib, Calib};
use crate::data::labels::{write_labels_v2_0, LabelHeader};
use crate::data::layout::{write_split, Layout, SplitEntry};
use crate::data::points::write_points;
use crate::data::synth::{generate_frame, in_box_fraction, SynthConfig};
use crate::data::weather::Weather;
use crate::error::{Error, Result, Setting};
use crate::io::OutputLock;

/// Most frames one data set may hold.
pub const MAX_FRAMES: u64 = 10_000_000;
/// Most frames per sequence: radar indices have 5 digits.
pub const MAX_FRAMES_PER_SEQ: u64 = 99_999;

/// `{out}/synth.json`: the settings a data set's frames were made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SynthManifest {
    pub seed: u64,
    pub density: f64,
    pub weather: String,
    pub doppler: bool,
    pub test_fraction: f64,
    pub frames_per_seq: u64,
    /// SHA-256 of the radar, scene and ROI configuration.
    pub generator_sha256: String,
}

impl SynthManifest {
    /// The manifest of a run.
    pub fn of(cfg: &SynthConfig, opts: &DatasetOptions) -> Self {
        let gen = format!("{:?} {:?} {:?}", cfg.radar, cfg.scene, cfg.roi);
        SynthManifest {
            seed: cfg.seed,
            density: cfg.density,
            weather: format!("{:?}", cfg.weather),
            doppler: cfg.doppler,
            test_fraction: opts.test_fraction,
            frames_per_seq: opts.frames_per_seq,
            generator_sha256: crate::io::sha256_hex(gen.as_bytes()),
        }
    }

    /// Every key with its value as the differences print it.
    fn keys(&self) -> [(&'static str, String); 7] {
        [
            ("seed", self.seed.to_string()),
            ("density", self.density.to_string()),
            ("weather", self.weather.clone()),
            ("doppler", self.doppler.to_string()),
            ("test_fraction", self.test_fraction.to_string()),
            ("frames_per_seq", self.frames_per_seq.to_string()),
            ("generator_sha256", self.generator_sha256.clone()),
        ]
    }

    /// Keys that differ from `stored`, as `key: stored -> now`.
    pub fn differences(&self, stored: &SynthManifest) -> Vec<String> {
        crate::io::differing(stored.keys(), self.keys())
    }
}

/// Checks `{out}/synth.json` against `now`, writing it for a new directory.
fn check_manifest(out: &Path, now: &SynthManifest) -> Result<()> {
    let p = out.join("synth.json");
    let hint = "use another output directory or delete it";
    match crate::io::read_manifest::<SynthManifest>(&p, "synth")? {
        Some(stored) => {
            let differs = now.differences(&stored);
            if !differs.is_empty() {
                return Err(Error::Mismatch {
                    path: out.to_path_buf(),
                    differs,
                    hint: hint.into(),
                });
            }
            Ok(())
        }
        None => {
            let layout = Layout::synth(out);
            if layout.sparse_dir.exists() || layout.split_path("train").exists() {
                return Err(Error::Mismatch {
                    path: out.to_path_buf(),
                    differs: vec![
                        "it holds frames but no synth.json, so their settings are unknown".into(),
                    ],
                    hint: hint.into(),
                });
            }
            let json =
                serde_json::to_vec_pretty(now).map_err(|e| Error::format(&p, e.to_string()))?;
            crate::io::write_atomic(&p, &json)
        }
    }
}

/// The radar-LiDAR offset written for every synthetic sequence (close to the
/// real K-Radar calibration): radar = LiDAR + (dx, dy), z + 0.7.
pub const SYNTH_CALIB: Calib = Calib {
    dx: -2.54,
    dy: 0.3,
    dz: crate::data::calib::Z_OFFSET,
};

/// Where and how much to write.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetOptions {
    pub out: PathBuf,
    pub frames: u64,
    /// Share of frames in `test.txt`, in [0, 1].
    pub test_fraction: f64,
    pub threads: usize,
    pub frames_per_seq: u64,
}

/// Per-frame figures of a written frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameStats {
    pub frame_index: u64,
    pub weather: Weather,
    pub points: usize,
    /// Share of points inside a labelled box.
    pub in_box: f64,
    pub labelled: usize,
}

/// What a run did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct DatasetSummary {
    /// Frames generated in this run, in index order.
    pub written: Vec<FrameStats>,
    /// Frames found complete and left alone.
    pub skipped: u64,
}

impl DatasetSummary {
    /// Mean points per written frame.
    pub fn mean_points(&self) -> f64 {
        mean(self.written.iter().map(|s| s.points as f64))
    }

    /// Mean in-box share over written frames of `weather` (all if `None`),
    /// with the frame count.
    pub fn mean_in_box(&self, weather: Option<Weather>) -> (f64, usize) {
        let v: Vec<f64> = self
            .written
            .iter()
            .filter(|s| weather.is_none_or(|w| s.weather == w))
            .map(|s| s.in_box)
            .collect();
        (mean(v.iter().copied()), v.len())
    }
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 {
        0.0
    } else {
        s / n as f64
    }
}

/// The sequence, radar index and label name of frame `i`.
pub fn frame_names(i: u64, frames_per_seq: u64) -> (String, String, String) {
    let fps = frames_per_seq.max(1);
    let seq = (i / fps + 1).to_string();
    let rdr = format!("{:05}", i % fps + 1);
    let name = format!("{rdr}_{rdr}.txt");
    (seq, rdr, name)
}

/// Whether frame `i` is in the test split.
pub fn is_test(i: u64, test_fraction: f64) -> bool {
    let f = test_fraction.clamp(0.0, 1.0);
    ((i + 1) as f64 * f).floor() > (i as f64 * f).floor()
}

fn write_one(cfg: &SynthConfig, layout: &Layout, i: u64, fps: u64) -> Result<Option<FrameStats>> {
    let (seq, rdr, name) = frame_names(i, fps);
    let label_path = layout.label_path(&seq, &name);
    let points_path = layout.points_path(&seq, &rdr);
    if label_path.is_file() && points_path.is_file() {
        return Ok(None);
    }
    let f = generate_frame(cfg, i);
    write_points(&points_path, &f.points)?;
    let header = LabelHeader {
        rdr_idx: rdr.clone(),
        other_idx: vec![rdr.clone(), rdr.clone(), rdr.clone(), rdr],
        timestamp: Some(1_643_184_000.0 + i as f64 * 0.1),
        old_style: false,
    };
    let lidar: Vec<_> = f
        .labelled
        .iter()
        .map(|b| SYNTH_CALIB.radar_to_lidar(b))
        .collect();
    // The label goes last: its presence marks the frame as complete.
    write_labels_v2_0(&label_path, &header, &lidar)?;
    Ok(Some(FrameStats {
        frame_index: i,
        weather: f.weather,
        points: f.points.len(),
        in_box: in_box_fraction(&f.points, &f.labelled),
        labelled: f.labelled.len(),
    }))
}

/// Writes (or completes) a data set; `progress` is called once per frame done.
pub fn write_dataset(
    cfg: &SynthConfig,
    opts: &DatasetOptions,
    progress: &(dyn Fn() + Sync),
) -> Result<DatasetSummary> {
    cfg.validate()?;
    if !(0.0..=1.0).contains(&opts.test_fraction) {
        return Err(Error::setting(
            Setting::TestFraction,
            opts.test_fraction,
            "must be in [0, 1]",
        ));
    }
    if !(1..=MAX_FRAMES).contains(&opts.frames) {
        return Err(Error::setting(
            Setting::Frames,
            opts.frames,
            format!("must be 1 to {MAX_FRAMES}"),
        ));
    }
    if !(1..=MAX_FRAMES_PER_SEQ).contains(&opts.frames_per_seq) {
        return Err(Error::setting(
            Setting::FramesPerSeq,
            opts.frames_per_seq,
            format!("must be 1 to {MAX_FRAMES_PER_SEQ}"),
        ));
    }
    let _lock = OutputLock::dir(&opts.out)?;
    // `{seq}/info_*/{file}` and `rdr_sparse/{seq}/{file}`: two levels.
    crate::io::remove_stale_temps(&opts.out, 2)?;
    check_manifest(&opts.out, &SynthManifest::of(cfg, opts))?;
    let layout = Layout::synth(&opts.out);
    let fps = opts.frames_per_seq;
    // Calibration files first (small; rewritten only when missing).
    let n_seq = opts.frames.div_ceil(fps);
    for s in 1..=n_seq {
        let p = layout.calib_path(&s.to_string());
        if !p.is_file() {
            write_calib(&p, &SYNTH_CALIB)?;
        }
    }
    let next = AtomicU64::new(0);
    let stop = AtomicBool::new(false);
    let skipped = AtomicU64::new(0);
    let results: Mutex<Vec<FrameStats>> = Mutex::new(Vec::new());
    let first_err: Mutex<Option<Error>> = Mutex::new(None);
    let threads = opts.threads.max(1).min(opts.frames.max(1) as usize);
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(|| {
                while !stop.load(Ordering::Relaxed) {
                    let i = next.fetch_add(1, Ordering::Relaxed);
                    if i >= opts.frames {
                        break;
                    }
                    match write_one(cfg, &layout, i, fps) {
                        Ok(Some(st)) => lock(&results).push(st),
                        Ok(None) => {
                            skipped.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => {
                            stop.store(true, Ordering::Relaxed);
                            lock(&first_err).get_or_insert(e);
                        }
                    }
                    progress();
                }
            });
        }
    });
    if let Some(e) = lock(&first_err).take() {
        return Err(e);
    }
    let (mut train, mut test) = (Vec::new(), Vec::new());
    for i in 0..opts.frames {
        let (seq, _, name) = frame_names(i, fps);
        let e = SplitEntry { seq, name };
        if is_test(i, opts.test_fraction) {
            test.push(e);
        } else {
            train.push(e);
        }
    }
    write_split(&layout.split_path("train"), &train)?;
    write_split(&layout.split_path("test"), &test)?;
    let mut written = std::mem::take(&mut *lock(&results));
    written.sort_by_key(|s| s.frame_index);
    Ok(DatasetSummary {
        written,
        skipped: skipped.into_inner(),
    })
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    match m.lock() {
        Ok(g) => g,
        Err(p) => p.into_inner(),
    }
}

/// The points path of frame `i` of a data set written to `out`.
pub fn points_path_of(out: &Path, i: u64, frames_per_seq: u64) -> PathBuf {
    let (seq, rdr, _) = frame_names(i, frames_per_seq);
    Layout::synth(out).points_path(&seq, &rdr)
}
