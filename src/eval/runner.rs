//! Mode B of `spikingrtnh eval`: run the simulator on every frame of a
//! split, decode the head, write per-frame predictions, resume interrupted
//! runs.
//!
//! Shape contract: frame `{seq},{name}` (name ends in `.txt`) writes
//! `{out}/pred/{seq}/{name}` (KITTI prediction rows of the detections with
//! score > the head's `eval_score_threshold`, the dummy row if none) and then
//! `{out}/pred/{seq}/{stem}.json` (a `FrameResult`: every post-NMS
//! detection, the op counts and joules). The JSON is written last, so its
//! presence marks a finished frame. Frames run in parallel (`jobs` workers,
//! one engine thread each) and the results, kept in split order, are
//! identical to a serial run.
//!
//! Reuse is keyed by content: `{out}/run.json` records the [`RunSettings`]
//! (SHA-256 of the model file and of the checkpoint, T, r, engine, ANN) of
//! the directory's results. [`SplitRunner::open`] locks `{out}` (a second
//! process refuses), deletes temp files a killed run left, and refuses a
//! rerun whose settings differ from `run.json`, naming every differing key.
//! A stored frame is reused only when its settings and the SHA-256 of its
//! points file match; its prediction rows are rewritten from its JSON, so
//! rows and JSON always agree. Energy is not part of the key: joules are
//! priced from the stored op counts under the current cost table.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::layout::FrameRef;
use crate::detect::{above_score, Detection, HeadDecoder};
use crate::engine::EngineKind;
use crate::error::{Error, Result};
use crate::eval::kitti_rows::write_predictions;
use crate::eval::report::{write_json, EnergySummary};
use crate::io::OutputLock;
use crate::ledger::energy::CostTable;
use crate::ledger::OpCounts;
use crate::pipeline::{FrameOptions, Plan};

/// The settings a stored frame result was made with; a resumed run reuses a
/// frame only when they match. The paths are kept for the reader; the
/// content keys are what is compared.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    pub model: String,
    pub model_sha256: String,
    pub weights: String,
    pub weights_sha256: String,
    pub steps: usize,
    pub ratio: Option<f64>,
    pub engine: String,
    pub ann: bool,
}

impl RunSettings {
    /// Every result-changing key with its value as the differences print
    /// it (a digest shortened, with its file).
    fn keys(&self) -> [(&'static str, String); 6] {
        let short = |h: &str, p: &str| format!("{} ({p})", &h[..h.len().min(12)]);
        [
            ("model_sha256", short(&self.model_sha256, &self.model)),
            ("weights_sha256", short(&self.weights_sha256, &self.weights)),
            ("steps", self.steps.to_string()),
            ("ratio", format!("{:?}", self.ratio)),
            ("engine", self.engine.clone()),
            ("ann", self.ann.to_string()),
        ]
    }

    /// Every result-changing key whose value differs from `stored`, as
    /// `key: stored -> now`.
    pub fn differences(&self, stored: &RunSettings) -> Vec<String> {
        crate::io::differing(stored.keys(), self.keys())
    }
}

/// `{out}/run.json`: the settings every result in the directory was made with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunManifest {
    pub settings: RunSettings,
}

/// One frame's stored result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameResult {
    pub seq: String,
    pub name: String,
    pub settings: RunSettings,
    /// SHA-256 of the points file the frame was run on.
    #[serde(default)]
    pub points_sha256: String,
    /// Every detection after NMS, by descending score.
    pub detections: Vec<Detection>,
    /// The threshold the evaluation applies (`score > threshold`).
    pub eval_score_threshold: f64,
    /// Op counts of the run, summed over layers and steps (a map by op key
    /// in JSON).
    pub ops: OpCounts,
    /// Joules of those ops under the cost table of the run that reported
    /// it (a reused frame is priced again from `ops`).
    pub joules: f64,
    /// The conventional estimate of the same run (rate x dense ops).
    pub estimate: FrameEstimate,
}

/// The conventional (paper / SpikingJelly-style) figures of one frame.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct FrameEstimate {
    pub mac: f64,
    pub ac: f64,
    pub joules: f64,
    /// 10x `joules`, as the paper's tables print.
    pub paper_table_joules: f64,
}

impl FrameResult {
    /// The detections the evaluation scores.
    pub fn eval_detections(&self) -> Vec<Detection> {
        above_score(&self.detections, self.eval_score_threshold)
    }

    /// The stored op counts as `OpCounts` (unknown keys are ignored).
    pub fn counts(&self) -> OpCounts {
        self.ops
    }

    /// Prices the stored counts under `costs` (joules and the estimate's).
    pub fn reprice(&mut self, costs: &CostTable) {
        self.joules = costs.joules(&self.counts());
        self.estimate.joules =
            (self.estimate.mac * costs.mac_pj + self.estimate.ac * costs.ac_pj) * 1e-12;
        self.estimate.paper_table_joules = 10.0 * self.estimate.joules;
    }
}

/// The engine's name as stored in `RunSettings`.
pub fn engine_name(e: EngineKind) -> &'static str {
    match e {
        EngineKind::Event => "event",
        EngineKind::Dense => "dense",
    }
}

/// A split run's fixed parts.
pub struct SplitRunner<'a> {
    pub plan: &'a Plan,
    pub decoder: &'a HeadDecoder,
    pub opts: FrameOptions,
    pub costs: CostTable,
    pub settings: RunSettings,
    /// Results go under `{out_dir}/pred`.
    pub out_dir: PathBuf,
    /// Frames run at once (at least 1).
    pub jobs: usize,
}

/// Whether a frame was computed or taken from an earlier run.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSource {
    Computed,
    Resumed,
}

fn stem(name: &str) -> &str {
    name.strip_suffix(".txt").unwrap_or(name)
}

impl SplitRunner<'_> {
    /// The prediction rows file of a frame.
    pub fn rows_path(&self, seq: &str, name: &str) -> PathBuf {
        self.out_dir.join("pred").join(seq).join(name)
    }

    /// The JSON result file of a frame.
    pub fn json_path(&self, seq: &str, name: &str) -> PathBuf {
        self.out_dir
            .join("pred")
            .join(seq)
            .join(format!("{}.json", stem(name)))
    }

    /// The run manifest of an output directory.
    pub fn manifest_path(out_dir: &Path) -> PathBuf {
        out_dir.join("run.json")
    }

    /// Locks the output directory, removes temp files of killed runs and
    /// checks (or writes) `run.json`; refuses with [`Error::Mismatch`] when
    /// the directory holds results of other settings. Keep the lock while
    /// the run lasts.
    pub fn open(&self) -> Result<OutputLock> {
        let m = RunManifest {
            settings: self.settings.clone(),
        };
        open_keyed(
            &self.out_dir,
            &Self::manifest_path(&self.out_dir),
            "run",
            &m,
            |s| self.settings.differences(&s.settings),
        )
    }

    fn load_done(&self, f: &FrameRef, points_sha256: &str) -> Option<FrameResult> {
        load_stored(&self.json_path(&f.seq, &f.name), |r: &FrameResult| {
            (&r.seq, &r.name, &r.settings, r.points_sha256.as_str())
                == (&f.seq, &f.name, &self.settings, points_sha256)
        })
    }

    /// Runs (or resumes) one frame and writes its files.
    pub fn frame(&self, f: &FrameRef) -> Result<(FrameResult, FrameSource)> {
        let rows = self.rows_path(&f.seq, &f.name);
        let bytes = crate::io::read_regular(&f.points_path)?;
        let points_sha256 = crate::io::sha256_hex(&bytes);
        if let Some(mut r) = self.load_done(f, &points_sha256) {
            // Rows follow the JSON (a killed or mixed run may have left
            // others), and the counts are priced under today's table.
            write_predictions(&rows, &r.eval_detections())?;
            r.reprice(&self.costs);
            return Ok((r, FrameSource::Resumed));
        }
        let points = crate::data::points::parse_points(&bytes, &f.points_path)?;
        let at = format!("{},{}", f.seq, f.name);
        let run = self.plan.run_points(&points, &self.opts, &at)?;
        let detections = self.decoder.decode(&run.head)?;
        let total = run.ledger.total();
        let ops = total;
        let r = FrameResult {
            seq: f.seq.clone(),
            name: f.name.clone(),
            settings: self.settings.clone(),
            points_sha256,
            detections,
            eval_score_threshold: self.decoder.spec().eval_score_threshold,
            ops,
            joules: self.costs.joules(&total),
            estimate: {
                let e =
                    crate::ledger::estimate::estimate(&self.plan.graph, &run.ledger, &self.costs);
                FrameEstimate {
                    mac: e.mac,
                    ac: e.ac,
                    joules: e.energy_j,
                    paper_table_joules: e.paper_table_energy_j,
                }
            },
        };
        write_predictions(&rows, &r.eval_detections())?;
        write_json(&self.json_path(&f.seq, &f.name), &r)?;
        Ok((r, FrameSource::Computed))
    }

    /// Runs every frame, `jobs` at a time; `on_done` is called once per
    /// finished frame. Results are in frame order. On an error the remaining
    /// frames are not started and the error of the earliest failed frame is
    /// returned.
    pub fn run(
        &self,
        frames: &[FrameRef],
        on_done: &(dyn Fn(FrameSource) + Sync),
    ) -> Result<Vec<FrameResult>> {
        run_frames(self.jobs, frames, |f| self.frame(f), on_done)
    }
}

/// Locks `out_dir`, deletes temp files a killed run left (up to two levels
/// below it: `{kind}/{seq}/{file}`), and checks the manifest at `path`
/// against `now` (`differences` of the stored one; refused with
/// [`Error::Mismatch`] when any), or writes `now` there when there is none.
pub(crate) fn open_keyed<M: Serialize + serde::de::DeserializeOwned>(
    out_dir: &Path,
    path: &Path,
    what: &str,
    now: &M,
    differences: impl Fn(&M) -> Vec<String>,
) -> Result<OutputLock> {
    let lock = OutputLock::dir(out_dir)?;
    crate::io::remove_stale_temps(out_dir, 2)?;
    match crate::io::read_manifest::<M>(path, what)? {
        Some(stored) => {
            let differs = differences(&stored);
            if !differs.is_empty() {
                return Err(Error::Mismatch {
                    path: out_dir.to_path_buf(),
                    differs,
                    hint: "use another output directory or delete it".into(),
                });
            }
        }
        None => write_json(path, now)?,
    }
    Ok(lock)
}

/// The stored frame result at `path` when it reads back and `matches` (what
/// it was made from equals the run's); else `None`, and the frame runs again.
pub(crate) fn load_stored<T: serde::de::DeserializeOwned>(
    path: &Path,
    matches: impl Fn(&T) -> bool,
) -> Option<T> {
    let text = std::fs::read_to_string(path).ok()?;
    let r: T = serde_json::from_str(&text).ok()?;
    matches(&r).then_some(r)
}

/// `frame` of every frame, `jobs` at a time, `on_done` once per finished
/// frame; results in frame order, the earliest failed frame's error first.
pub(crate) fn run_frames<R: Send>(
    jobs: usize,
    frames: &[FrameRef],
    frame: impl Fn(&FrameRef) -> Result<(R, FrameSource)> + Sync,
    on_done: &(dyn Fn(FrameSource) + Sync),
) -> Result<Vec<R>> {
    crate::par::try_par_map(jobs, frames.len(), |i| {
        let (r, src) = frame(&frames[i])?;
        on_done(src);
        Ok(r)
    })
}

/// Sums the op counts and joules of frame results.
pub fn energy_summary(results: &[FrameResult]) -> EnergySummary {
    let mut ops_total = OpCounts::default();
    let mut joules_total = 0.0;
    let mut est = FrameEstimate::default();
    for r in results {
        est.mac += r.estimate.mac;
        est.ac += r.estimate.ac;
        est.joules += r.estimate.joules;
        est.paper_table_joules += r.estimate.paper_table_joules;
        ops_total += r.ops;
        joules_total += r.joules;
    }
    let frames = results.len();
    EnergySummary {
        frames,
        ops_total,
        joules_total,
        joules_per_frame: if frames > 0 {
            joules_total / frames as f64
        } else {
            0.0
        },
        estimate_per_frame: {
            let n = frames.max(1) as f64;
            FrameEstimate {
                mac: est.mac / n,
                ac: est.ac / n,
                joules: est.joules / n,
                paper_table_joules: est.paper_table_joules / n,
            }
        },
    }
}

/// The directory the per-frame files of a run live in.
pub fn pred_dir(out_dir: &Path) -> PathBuf {
    out_dir.join("pred")
}
