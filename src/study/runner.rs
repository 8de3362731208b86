//! Running a study: the output lock, the manifest that refuses a different
//! study in the same directory, the shard's frames, and the per-frame
//! records written as each (frame, configuration) finishes.
//!
//! Contract:
//! * `ODIR/.study.lock` (create-new, holding the pid) keeps a second process
//!   out of `ODIR`; a lock whose process is gone is taken over.
//! * `ODIR/study-manifest.json` holds the study key, the settings, the input
//!   hashes and the shard. A rerun whose manifest differs is refused with
//!   the differing fields named; nothing is overwritten or reused.
//! * Each frame of the shard runs every configuration once (one network
//!   run per (T, r) and readout) and writes its `FrameRecord`; a record
//!   that already matches is reused, so a killed study loses at most the
//!   frames in flight. Frames run `jobs` at a time, one engine thread each;
//!   records do not depend on `jobs`.
//! * An unsharded study (n = 1) then writes its tables and plots from the
//!   records read back from disk, exactly as `merge` does from shards.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use crate::data::layout::{FrameRef, Layout};
use crate::data::points::read_points;
use crate::data::roi::Roi;
use crate::deploy::frame::{DeployConfig, Deployment};
use crate::detect::HeadDecoder;
use crate::engine::{EngineKind, RunOptions};
use crate::error::{Error, InputProblem, Result, Setting};
use crate::eval::split::{load_eval_split, GroundTruthRules};
use crate::ledger::energy::CostTable;
use crate::pipeline::{FrameOptions, Plan};
use crate::study::conditions::frame_conditions;
use crate::study::config::{file_sha256, key_of, Configuration, Shard, StudySpec};
use crate::study::record::{record_path, DeployFigures, FrameRecord};

/// What identifies a study's output directory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub study_key: String,
    pub spec: StudySpec,
    pub shard: Shard,
    /// Input label (`model`, `weights`, `ann_weights`, `costs[i]`,
    /// `split`) -> SHA-256 of its bytes.
    pub inputs: BTreeMap<String, String>,
    pub configurations: Vec<Configuration>,
    /// Frames of the whole split (all shards).
    pub frames: usize,
}

impl Manifest {
    /// The fields in which two manifests differ.
    pub fn differences(&self, other: &Manifest) -> Vec<String> {
        let mut d = Vec::new();
        let a = serde_json::to_value(self).unwrap_or_default();
        let b = serde_json::to_value(other).unwrap_or_default();
        diff_values("", &a, &b, &mut d);
        // The key and the configurations follow from the rest; name them
        // only when nothing else differs.
        let primary: Vec<String> = d
            .iter()
            .filter(|x| !x.starts_with("study_key") && !x.starts_with("configurations"))
            .cloned()
            .collect();
        if primary.is_empty() {
            d
        } else {
            primary
        }
    }
}

fn diff_values(at: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
            for k in keys {
                let p = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                match (x.get(k), y.get(k)) {
                    (Some(u), Some(v)) => diff_values(&p, u, v, out),
                    _ => out.push(p),
                }
            }
        }
        _ if a != b => {
            let (x, y) = (a.to_string(), b.to_string());
            if x.len() + y.len() <= 120 {
                out.push(format!("{at} ({x} vs {y})"));
            } else {
                out.push(at.to_string());
            }
        }
        _ => {}
    }
}

/// A held `ODIR/.study.lock`; released on drop.
#[derive(Debug)]
pub struct OutLock {
    path: PathBuf,
}

fn process_alive(pid: i32) -> bool {
    // kill(pid, 0) only checks; EPERM still means the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

impl OutLock {
    /// Takes the lock of `dir` (created if needed).
    pub fn acquire(dir: &Path) -> Result<OutLock> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let path = dir.join(".study.lock");
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    use std::io::Write;
                    writeln!(f, "{}", std::process::id()).map_err(|e| Error::io(&path, e))?;
                    return Ok(OutLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path)
                        .ok()
                        .and_then(|t| t.trim().parse::<i32>().ok());
                    match holder {
                        Some(pid) if pid > 0 && process_alive(pid) => {
                            return Err(Error::Locked {
                                path: dir.to_path_buf(),
                                lock: path,
                            });
                        }
                        // A stale lock (its process is gone): take it over.
                        _ => {
                            let _ = std::fs::remove_file(&path);
                        }
                    }
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::Locked {
            path: dir.to_path_buf(),
            lock: path,
        })
    }
}

impl Drop for OutLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// A study's loaded inputs.
pub struct StudyInputs {
    pub spec: StudySpec,
    pub layout: Layout,
    /// Every frame of the split (all shards), split order.
    pub frames: Vec<FrameRef>,
    pub conditions: Vec<Option<String>>,
    pub snn: Plan,
    pub ann: Option<Plan>,
    pub decoder: HeadDecoder,
    /// (name, table): the file stem, or `45nm-default` without `--costs`.
    pub costs: Vec<(String, CostTable)>,
    pub configurations: Vec<Configuration>,
    pub inputs: BTreeMap<String, String>,
    pub study_key: String,
    /// Per configuration: the key its records must carry.
    pub record_keys: Vec<String>,
    /// The SNN prepared for `spec.deploy`'s hardware.
    pub deployment: Option<Deployment>,
}

/// The deployment settings of a study: the hardware file with the `deploy`
/// command's defaults (`DeployConfig::new`, simple timing). One thread: the
/// study runs frames in parallel.
fn deploy_config(hw: &Path) -> Result<DeployConfig> {
    Ok(DeployConfig::new(
        crate::deploy::hw::Hardware::from_file(hw)?,
        crate::deploy::timing::TimingModel::Simple,
        1,
    ))
}

/// Whether configuration `c` is also run as a deployment.
pub fn deploys(c: &Configuration) -> bool {
    !c.ann && c.readout == crate::engine::Readout::Mean
}

impl StudyInputs {
    /// Loads models, weights, cost tables and the split, and hashes them.
    pub fn load(spec: &StudySpec) -> Result<StudyInputs> {
        spec.validate()?;
        let mut inputs = BTreeMap::new();
        inputs.insert("model".to_string(), file_sha256(&spec.model)?);
        inputs.insert("weights".to_string(), file_sha256(&spec.weights)?);
        if let Some(a) = &spec.ann_weights {
            inputs.insert("ann_weights".to_string(), file_sha256(a)?);
        }
        let mut costs = Vec::new();
        for (i, c) in spec.costs.iter().enumerate() {
            inputs.insert(format!("costs[{i}]"), file_sha256(c)?);
            let name = c
                .file_stem()
                .map_or_else(|| format!("costs{i}"), |s| s.to_string_lossy().to_string());
            costs.push((name, CostTable::from_file(c)?));
        }
        if costs.is_empty() {
            costs.push(("45nm-default".to_string(), CostTable::horowitz_45nm()));
        }
        let layout = match &spec.sparse_dir {
            Some(s) => Layout::new(&spec.data, s),
            None => Layout::synth(&spec.data),
        };
        inputs.insert(
            "split".to_string(),
            file_sha256(&layout.split_path(&spec.split))?,
        );
        // A deployment's results depend on the hardware file and on every
        // deployment setting (placement, quantisation, host split...), whose
        // defaults may change between releases: both key the records.
        let deploy_cfg = match &spec.deploy {
            Some(hw) => {
                let cfg = deploy_config(hw)?;
                let key = key_of(&[
                    ("hw", file_sha256(hw)?.as_bytes()),
                    ("settings", cfg.result_key().as_bytes()),
                ]);
                inputs.insert("deploy".to_string(), key);
                Some(cfg)
            }
            None => None,
        };
        let snn = Plan::load(&spec.model, &spec.weights, false)?;
        let ann = match &spec.ann_weights {
            Some(a) => Some(Plan::load(&spec.model, a, true)?),
            None => None,
        };
        let g = &snn.topology.geometry;
        let roi = Roi::of(g);
        let frames = load_eval_split(
            &layout,
            &spec.split,
            &roi,
            GroundTruthRules::of(spec.protocol),
        )?;
        if frames.is_empty() {
            return Err(Error::Input {
                at: layout.split_path(&spec.split).display().to_string(),
                problem: InputProblem::NoEvaluatedFrame,
            });
        }
        let conditions = frame_conditions(&layout, &frames, &spec.conditions)?;
        // Checked now, not after the whole run, when the heatmap is drawn.
        if let Some(l) = &spec.heatmap_layer {
            if snn.graph.pop(l).is_none() {
                return Err(Error::setting(
                    Setting::HeatmapLayer,
                    l,
                    format!("not a layer of {}", spec.model.display()),
                ));
            }
        }
        if let Some(id) = &spec.heatmap_frame {
            let id = id.trim_end_matches(".txt");
            if !frames
                .iter()
                .any(|f| format!("{},{}", f.seq, f.name.trim_end_matches(".txt")) == id)
            {
                return Err(Error::setting(
                    Setting::HeatmapFrame,
                    id,
                    format!("not an evaluated frame of split `{}`", spec.split),
                ));
            }
        }
        let decoder = snn.decoder()?;
        let configurations = spec.configurations();
        let spec_json = serde_json::to_vec(spec).map_err(|e| Error::Config(e.to_string()))?;
        let inputs_json = serde_json::to_vec(&inputs).map_err(|e| Error::Config(e.to_string()))?;
        let study_key = key_of(&[("spec", &spec_json), ("inputs", &inputs_json)]);
        let record_keys = configurations
            .iter()
            .map(|c| {
                let cj = serde_json::to_vec(c).unwrap_or_default();
                let w = if c.ann {
                    &inputs["ann_weights"]
                } else {
                    &inputs["weights"]
                };
                let hw = match inputs.get("deploy") {
                    Some(h) if deploys(c) => h.as_str(),
                    _ => "none",
                };
                key_of(&[
                    ("configuration", &cj),
                    ("model", inputs["model"].as_bytes()),
                    ("weights", w.as_bytes()),
                    ("engine", engine_of(c).as_bytes()),
                    ("deploy", hw.as_bytes()),
                ])
            })
            .collect();
        let deployment = match deploy_cfg {
            Some(cfg) => Some(Deployment::new(&snn.graph, cfg)?),
            None => None,
        };
        Ok(StudyInputs {
            deployment,
            spec: spec.clone(),
            layout,
            frames,
            conditions,
            snn,
            ann,
            decoder,
            costs,
            configurations,
            inputs,
            study_key,
            record_keys,
        })
    }

    /// The manifest of this study for one shard.
    pub fn manifest(&self, shard: Shard) -> Manifest {
        Manifest {
            study_key: self.study_key.clone(),
            spec: self.spec.clone(),
            shard,
            inputs: self.inputs.clone(),
            configurations: self.configurations.clone(),
            frames: self.frames.len(),
        }
    }

    /// The plan a configuration runs on.
    pub fn plan(&self, c: &Configuration) -> &Plan {
        match (&self.ann, c.ann) {
            (Some(a), true) => a,
            _ => &self.snn,
        }
    }

    /// The frame options of a configuration.
    pub fn frame_options(&self, c: &Configuration, threads: usize) -> FrameOptions {
        FrameOptions {
            steps: c.steps,
            ratio: c.ratio,
            engine: if c.ann {
                EngineKind::Dense
            } else {
                EngineKind::Event
            },
            run: RunOptions {
                threads,
                readout: c.readout,
                ..RunOptions::default()
            },
        }
    }
}

fn engine_of(c: &Configuration) -> &'static str {
    if c.ann {
        "dense"
    } else {
        "event"
    }
}

/// SHA-256 of a frame's inputs: its points file and label file bytes.
pub fn frame_input_sha(f: &FrameRef) -> Result<String> {
    let p = std::fs::read(&f.points_path).map_err(|e| Error::io(&f.points_path, e))?;
    let l = std::fs::read(&f.label_path).map_err(|e| Error::io(&f.label_path, e))?;
    Ok(key_of(&[("points", &p), ("label", &l)]))
}

/// Progress reports of a study (the library never prints).
pub trait StudyProgress: Sync {
    /// Called once: the configurations and the frames of this shard.
    fn start(&self, configurations: &[Configuration], frames: usize);
    /// Called when a configuration finished a frame.
    fn done(&self, configuration: usize, resumed: bool);
}

/// What `run_study` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct RunCounts {
    pub computed: usize,
    pub resumed: usize,
    pub frames: usize,
}

/// Checks `ODIR`'s manifest against this study's, or writes it.
pub fn check_or_write_manifest(out: &Path, m: &Manifest) -> Result<()> {
    let path = out.join("study-manifest.json");
    if let Some(old) = crate::io::read_manifest::<Manifest>(&path, "study")? {
        if &old != m {
            return Err(Error::Mismatch {
                path: out.to_path_buf(),
                differs: old.differences(m),
                hint: "it holds a different study, which is neither overwritten nor reused; \
                       use another output directory"
                    .into(),
            });
        }
        return Ok(());
    }
    let text = serde_json::to_string_pretty(m).map_err(|e| Error::format(&path, e.to_string()))?;
    crate::io::write_atomic(&path, text.as_bytes())
}

/// Runs (or resumes) one shard of a study into `out`; an unsharded study
/// also writes its tables and plots.
pub fn run_study(
    inputs: &StudyInputs,
    shard: Shard,
    out: &Path,
    jobs: usize,
    progress: &dyn StudyProgress,
) -> Result<RunCounts> {
    let _lock = OutLock::acquire(out)?;
    check_or_write_manifest(out, &inputs.manifest(shard))?;
    let mine: Vec<usize> = (0..inputs.frames.len()).filter(|&i| shard.has(i)).collect();
    progress.start(&inputs.configurations, mine.len());
    let jobs = jobs.max(1).min(mine.len().max(1));
    let threads = if jobs > 1 {
        1
    } else {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    };
    let computed = AtomicUsize::new(0);
    let resumed = AtomicUsize::new(0);
    crate::par::try_par_map(jobs, mine.len(), |n| {
        run_frame(inputs, out, mine[n], threads, &|c, was_resumed| {
            if was_resumed {
                resumed.fetch_add(1, Ordering::Relaxed);
            } else {
                computed.fetch_add(1, Ordering::Relaxed);
            }
            progress.done(c, was_resumed);
        })
    })?;
    if shard.n == 1 {
        let records = crate::study::merge::load_records(inputs, &[(out.to_path_buf(), shard)])?;
        crate::study::tables::write_outputs(inputs, &records, out)?;
    }
    Ok(RunCounts {
        computed: computed.into_inner(),
        resumed: resumed.into_inner(),
        frames: mine.len(),
    })
}

/// Runs every configuration of frame `i`, reusing matching records.
fn run_frame(
    inputs: &StudyInputs,
    out: &Path,
    i: usize,
    threads: usize,
    done: &dyn Fn(usize, bool),
) -> Result<()> {
    let f = &inputs.frames[i];
    let sha = frame_input_sha(f)?;
    let mut points = None;
    let at = format!("{},{}", f.seq, f.name);
    // Mean-readout SNN runs of this frame by (T, r): a last-readout
    // configuration is derived from its twin instead of run again
    // (`RunResult::last_step_readout`, exact).
    let mut mean_runs: Vec<((usize, Option<u64>), crate::engine::RunResult)> = Vec::new();
    let twin = |c: &Configuration| (c.steps, c.ratio.map(f64::to_bits));
    for (ci, c) in inputs.configurations.iter().enumerate() {
        let path = record_path(out, &c.key, &f.seq, &f.name);
        if let Some(r) = FrameRecord::read(&path) {
            if r.record_key == inputs.record_keys[ci]
                && r.input_sha256 == sha
                && r.seq == f.seq
                && r.name == f.name
            {
                done(ci, true);
                continue;
            }
        }
        if points.is_none() {
            points = Some(read_points(&f.points_path)?);
        }
        let pts = points.as_ref().expect("points were just read");
        let plan = inputs.plan(c);
        let opts = inputs.frame_options(c, threads);
        // A deployment's run includes the float run the record needs.
        let (run, deploy) = match &inputs.deployment {
            Some(dep) if deploys(c) => {
                let vin = plan.inputs(pts, &opts, &at)?;
                let fr = dep.run(&plan.graph, &vin)?;
                let shares: Vec<f64> = fr
                    .fidelity
                    .layers
                    .iter()
                    .map(|l| l.identical_share)
                    .collect();
                let figures = DeployFigures {
                    chip_energy_j: fr.totals.chip_energy_j,
                    host_energy_j: fr.totals.host_energy_j,
                    latency_s: fr.totals.latency_s,
                    identical_share: shares.iter().sum::<f64>() / shares.len().max(1) as f64,
                };
                (fr.float, Some(figures))
            }
            _ => {
                let derived = (!c.ann && c.readout == crate::engine::Readout::Last)
                    .then(|| mean_runs.iter().find(|(k, _)| *k == twin(c)))
                    .flatten()
                    .map(|(_, r)| r.last_step_readout(&plan.graph));
                match derived {
                    Some(r) => (r, None),
                    None => (plan.run_points(pts, &opts, &at)?, None),
                }
            }
        };
        if !c.ann && c.readout == crate::engine::Readout::Mean {
            mean_runs.push((twin(c), run.clone()));
        }
        let detections = inputs.decoder.decode(&run.head)?;
        let (layers, counts) = FrameRecord::counts_of(&run.ledger);
        let rec = FrameRecord {
            record_key: inputs.record_keys[ci].clone(),
            seq: f.seq.clone(),
            name: f.name.clone(),
            input_sha256: sha.clone(),
            voxels_per_step: run.voxels_per_step.clone(),
            detections,
            layers,
            counts,
            deploy,
        };
        let text = serde_json::to_string(&rec).map_err(|e| Error::format(&path, e.to_string()))?;
        crate::io::write_atomic(&path, text.as_bytes())?;
        done(ci, false);
    }
    Ok(())
}
