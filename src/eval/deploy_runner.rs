//! `eval --deploy`: every frame of a split through the float engine and the
//! fixed-point deployment, with per-frame results stored and resumed as in
//! mode B (`runner`).
//!
//! Shape contract: frame `{seq},{name}` writes `{out}/deploy/{seq}/{stem}.json`
//! (a [`DeployFrameResult`]: both runs' post-NMS detections, the frame's
//! chip and host energy, latency and identical-spike shares per layer). The
//! file is written whole (temp file, then rename), so its presence marks a
//! finished frame. Frames run on `jobs` workers; the results come back in
//! split order and are identical to a serial run.
//!
//! Reuse is keyed by content: `{out}/deploy.json` records the
//! [`DeploySettings`] (SHA-256 of the model, the checkpoint and the hardware
//! file, every deployment setting, T, r). [`DeploySplitRunner::open`] locks
//! `{out}`, deletes temp files a killed run left, and refuses a rerun whose
//! settings differ, naming every differing key. A stored frame is reused
//! only when its settings and the SHA-256 of its points file match.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::layout::FrameRef;
use crate::deploy::frame::Deployment;
use crate::detect::{above_score, Detection, HeadDecoder};
use crate::error::Result;
use crate::eval::report::write_json;
use crate::eval::runner::{load_stored, open_keyed, run_frames, FrameSource};
use crate::io::OutputLock;
use crate::pipeline::{FrameOptions, Plan};

/// What a stored deployment frame was made with (paths for the reader, the
/// digests and settings for the comparison).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeploySettings {
    pub model: String,
    pub model_sha256: String,
    pub weights: String,
    pub weights_sha256: String,
    pub hardware: String,
    pub hardware_sha256: String,
    /// `DeployConfig::result_key`: every deployment setting but the threads.
    pub deployment: String,
    pub steps: usize,
    pub ratio: Option<f64>,
}

impl DeploySettings {
    fn keys(&self) -> [(&'static str, String); 6] {
        let short = |h: &str, p: &str| format!("{} ({p})", &h[..h.len().min(12)]);
        [
            ("model_sha256", short(&self.model_sha256, &self.model)),
            ("weights_sha256", short(&self.weights_sha256, &self.weights)),
            (
                "hardware_sha256",
                short(&self.hardware_sha256, &self.hardware),
            ),
            ("deployment", self.deployment.clone()),
            ("steps", self.steps.to_string()),
            ("ratio", format!("{:?}", self.ratio)),
        ]
    }

    /// Every result-changing key whose value differs from `stored`.
    pub fn differences(&self, stored: &DeploySettings) -> Vec<String> {
        crate::io::differing(stored.keys(), self.keys())
    }
}

/// `{out}/deploy.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeployManifest {
    pub settings: DeploySettings,
}

/// One frame's stored result.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeployFrameResult {
    pub seq: String,
    pub name: String,
    pub settings: DeploySettings,
    pub points_sha256: String,
    /// Every post-NMS detection of the float run and of the fixed-point run.
    pub float: Vec<Detection>,
    pub fixed: Vec<Detection>,
    /// The threshold the evaluation applies (`score > threshold`).
    pub eval_score_threshold: f64,
    pub chip_energy_j: f64,
    pub host_energy_j: f64,
    pub latency_s: f64,
    /// Per layer compared: the share of identical spikes.
    pub identical_shares: Vec<f64>,
}

impl DeployFrameResult {
    /// The float and fixed-point detections the evaluation scores.
    pub fn eval_detections(&self) -> (Vec<Detection>, Vec<Detection>) {
        let t = self.eval_score_threshold;
        (above_score(&self.float, t), above_score(&self.fixed, t))
    }
}

/// Runs (or resumes) the frames of a split on one deployment.
pub struct DeploySplitRunner<'a> {
    pub plan: &'a Plan,
    pub decoder: &'a HeadDecoder,
    pub deployment: &'a Deployment,
    pub opts: FrameOptions,
    pub settings: DeploySettings,
    pub out_dir: PathBuf,
    /// Frames run at once (at least 1).
    pub jobs: usize,
}

impl DeploySplitRunner<'_> {
    /// The stored result of a frame.
    pub fn json_path(&self, seq: &str, name: &str) -> PathBuf {
        let stem = name.strip_suffix(".txt").unwrap_or(name);
        self.out_dir
            .join("deploy")
            .join(seq)
            .join(format!("{stem}.json"))
    }

    /// The manifest of an output directory.
    pub fn manifest_path(out_dir: &Path) -> PathBuf {
        out_dir.join("deploy.json")
    }

    /// Locks `out_dir`, removes temp files of killed runs and checks (or
    /// writes) `deploy.json`; refuses with [`crate::error::Error::Mismatch`] when the
    /// directory holds results of other settings. It needs no deployment,
    /// so a refusal comes before the mapping. Keep the lock while the run
    /// lasts.
    pub fn open(out_dir: &Path, settings: &DeploySettings) -> Result<OutputLock> {
        let m = DeployManifest {
            settings: settings.clone(),
        };
        let path = Self::manifest_path(out_dir);
        open_keyed(out_dir, &path, "deployment", &m, |s| {
            settings.differences(&s.settings)
        })
    }

    fn load_done(&self, f: &FrameRef, points_sha256: &str) -> Option<DeployFrameResult> {
        load_stored(&self.json_path(&f.seq, &f.name), |r: &DeployFrameResult| {
            (&r.seq, &r.name, &r.settings, r.points_sha256.as_str())
                == (&f.seq, &f.name, &self.settings, points_sha256)
        })
    }

    /// Runs (or resumes) one frame and writes its result.
    pub fn frame(&self, f: &FrameRef) -> Result<(DeployFrameResult, FrameSource)> {
        let bytes = crate::io::read_regular(&f.points_path)?;
        let points_sha256 = crate::io::sha256_hex(&bytes);
        if let Some(r) = self.load_done(f, &points_sha256) {
            return Ok((r, FrameSource::Resumed));
        }
        let points = crate::data::points::parse_points(&bytes, &f.points_path)?;
        let at = format!("{},{}", f.seq, f.name);
        let inputs = self.plan.inputs(&points, &self.opts, &at)?;
        let run = self.deployment.run(&self.plan.graph, &inputs)?;
        let r = DeployFrameResult {
            seq: f.seq.clone(),
            name: f.name.clone(),
            settings: self.settings.clone(),
            points_sha256,
            float: self.decoder.decode(&run.float.head)?,
            fixed: self.decoder.decode(&run.sim.head)?,
            eval_score_threshold: self.decoder.spec().eval_score_threshold,
            chip_energy_j: run.totals.chip_energy_j,
            host_energy_j: run.totals.host_energy_j,
            latency_s: run.totals.latency_s,
            identical_shares: run
                .fidelity
                .layers
                .iter()
                .map(|l| l.identical_share)
                .collect(),
        };
        write_json(&self.json_path(&f.seq, &f.name), &r)?;
        Ok((r, FrameSource::Computed))
    }

    /// Runs every frame, `jobs` at a time; `on_done` is called once per
    /// finished frame. Results are in frame order; on an error the remaining
    /// frames are not started and the earliest failed frame's error returns.
    pub fn run(
        &self,
        frames: &[FrameRef],
        on_done: &(dyn Fn(FrameSource) + Sync),
    ) -> Result<Vec<DeployFrameResult>> {
        run_frames(self.jobs, frames, |f| self.frame(f), on_done)
    }
}
