//! `spikingrtnh eval`: score a split by an evaluation protocol
//! (`--protocol kradar-revised|kradar-legacy|exact`).
//!
//! Mode A (`--predictions PDIR`) scores KITTI-style prediction rows made
//! elsewhere (`PDIR/{seq}/{name}.txt`, or mode B's output directory). Its
//! region is `--roi`, else the `--model` file's, else the wide one. Mode B
//! (`--model M --weights W`) runs the simulator on every frame first, writing
//! `ODIR/pred/...`, resuming frames already done; its region is the model's.
//! Both print the AP table and, with `--out`, write `ODIR/eval.json` with the
//! whole configuration.

use std::path::PathBuf;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};

use spikingrtnh::data::layout::{FrameRef, Layout};
use spikingrtnh::data::roi::Roi;
use spikingrtnh::engine::RunOptions;
use spikingrtnh::eval::report::{format_energy, format_table, write_json, EvalReport, EvalSetup};
use spikingrtnh::eval::runner::{
    energy_summary, engine_name, FrameSource, RunSettings, SplitRunner,
};
use spikingrtnh::eval::split::{ground_truth, read_split_predictions};
use spikingrtnh::eval::split::{load_eval_split, resolve_prediction_dir, GroundTruthRules};
use spikingrtnh::eval::{evaluate, EvalConfig, Matching, Protocol, RecallPoints};
use spikingrtnh::pipeline::{FrameOptions, MemoryUse, Plan};

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum RecallArg {
    /// Revised K-Radar: 41 points, recall 0 included, / 41.
    K41,
    /// KITTI R40.
    R40,
    /// KITTI R11.
    R11,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum MatchingArg {
    /// KITTI's compute_statistics_jit.
    Kitti,
    /// Detections by score, each to its highest-IoU unmatched ground truth.
    ScoreGreedy,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum ProtocolArg {
    /// K-Radar's get_official_eval_result_revised (the paper's tables).
    KradarRevised,
    /// K-Radar's older get_official_eval_result (11 points, z_center 1.0).
    KradarLegacy,
    /// True geometry, unrounded ground truth (differs from published numbers).
    Exact,
}

impl From<ProtocolArg> for Protocol {
    fn from(p: ProtocolArg) -> Protocol {
        match p {
            ProtocolArg::KradarRevised => Protocol::KRadarRevised,
            ProtocolArg::KradarLegacy => Protocol::KRadarLegacy,
            ProtocolArg::Exact => Protocol::Exact,
        }
    }
}

/// Arguments of `spikingrtnh eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Mode A: directory of prediction rows `{seq}/{name}.txt` (or mode B's
    /// output directory).
    #[arg(long, conflicts_with = "weights")]
    pub predictions: Option<PathBuf>,
    /// Model file (TOML). Mode B runs it; in mode A its ROI is evaluated.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Mode B: safetensors checkpoint.
    #[arg(long, requires = "model")]
    pub weights: Option<PathBuf>,
    /// K-Radar-layout data set root (labels, calibration, split files).
    #[arg(long)]
    pub data: PathBuf,
    /// Radar points directory (`{seq}/sprdr_*.npy`); default `{data}/rdr_sparse`.
    #[arg(long)]
    pub sparse_dir: Option<PathBuf>,
    /// Split file name under `--data` (without `.txt`).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Output directory: `eval.json`, and in mode B `pred/{seq}/...`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Evaluation protocol: IoU convention, rounding, filters and averaging.
    #[arg(long, value_enum, default_value = "kradar-revised")]
    pub protocol: ProtocolArg,
    /// Override the protocol's recall sampling (the result is then no
    /// K-Radar protocol).
    #[arg(long, value_enum)]
    pub recall: Option<RecallArg>,
    /// Override the protocol's matching rule (KITTI's).
    #[arg(long, value_enum)]
    pub matching: Option<MatchingArg>,
    /// Mode A: evaluated region `x_min,y_min,z_min,x_max,y_max,z_max`
    /// (metres, radar frame); default the `--model` file's, else the wide ROI.
    #[arg(long, conflicts_with = "weights")]
    pub roi: Option<String>,
    /// Mode A: keep only predictions with score above this.
    #[arg(long)]
    pub min_score: Option<f64>,
    /// Mode B: time steps T.
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// Mode B: BTI density ratio r (omit to repeat the full input).
    #[arg(long)]
    pub ratio: Option<f64>,
    /// Mode B: engine (default: event; dense for the ANN, which only the
    /// dense engine runs).
    #[arg(long, value_enum)]
    pub engine: Option<super::run::EngineArg>,
    /// Mode B: replace every LIF neuron by a ReLU (the ANN).
    #[arg(long)]
    pub ann: bool,
    /// Mode B: frames run in parallel (default: available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Mode B: energy cost table (TOML `[energy]`); default 45 nm MAC/AC.
    #[arg(long)]
    pub costs: Option<PathBuf>,
    /// Mode B: refuse a run whose memory estimate is above this (e.g. 8G);
    /// default: the machine's physical memory.
    #[arg(long, value_parser = super::validate::parse_bytes)]
    pub max_memory: Option<u64>,
    /// Mode B: score the fixed-point deployment on this hardware file (e.g.
    /// models/hw/loihi1.toml) beside the float run; no per-frame files.
    #[arg(long, conflicts_with = "ann")]
    pub deploy: Option<PathBuf>,
    #[command(flatten)]
    pub deploy_opts: super::deploy::DeployArgs,
}

fn protocol(a: &Args) -> Protocol {
    a.protocol.into()
}

fn eval_config(a: &Args) -> EvalConfig {
    let mut c = protocol(a).config();
    if let Some(r) = a.recall {
        c.recall = match r {
            RecallArg::K41 => RecallPoints::K41,
            RecallArg::R40 => RecallPoints::R40,
            RecallArg::R11 => RecallPoints::R11,
        };
    }
    if let Some(m) = a.matching {
        c.matching = match m {
            MatchingArg::Kitti => Matching::Kitti,
            MatchingArg::ScoreGreedy => Matching::ScoreGreedy,
        };
    }
    c
}

/// Parses `--roi x_min,y_min,z_min,x_max,y_max,z_max`.
fn parse_roi(text: &str) -> anyhow::Result<Roi> {
    let v: Vec<f64> = text
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| anyhow::anyhow!("--roi `{text}`: expected six comma-separated numbers x_min,y_min,z_min,x_max,y_max,z_max"))?;
    if v.len() != 6 || v.iter().any(|x| !x.is_finite()) {
        bail!("--roi `{text}`: expected six finite comma-separated numbers x_min,y_min,z_min,x_max,y_max,z_max");
    }
    if !(v[0] < v[3] && v[1] < v[4] && v[2] < v[5]) {
        bail!("--roi `{text}`: every minimum must be below its maximum");
    }
    Ok(Roi {
        x: [v[0], v[3]],
        y: [v[1], v[4]],
        z: [v[2], v[5]],
        voxel: Roi::WIDE.voxel,
    })
}

fn setup(a: &Args, cfg: &EvalConfig, roi: &Roi, roi_source: &str) -> EvalSetup {
    EvalSetup {
        protocol: cfg.protocol.name().to_string(),
        pure_protocol: cfg.is_pure_protocol(),
        ground_truth: GroundTruthRules::of(cfg.protocol),
        roi: [roi.x[0], roi.y[0], roi.z[0], roi.x[1], roi.y[1], roi.z[1]],
        roi_source: roi_source.to_string(),
        data: a.data.display().to_string(),
        split: a.split.clone(),
        mode: if a.predictions.is_some() { "A" } else { "B" }.to_string(),
        predictions: a.predictions.as_ref().map(|p| p.display().to_string()),
        min_score: a.min_score,
        run: None,
        model: None,
        deploy: None,
    }
}

fn layout(a: &Args) -> Layout {
    match &a.sparse_dir {
        Some(s) => Layout::new(&a.data, s),
        None => Layout::synth(&a.data),
    }
}

/// The frames of `--split` with their ground truth under the protocol's rules.
fn split_frames(
    a: &Args,
    cfg: &EvalConfig,
    layout: &Layout,
    roi: &Roi,
) -> anyhow::Result<Vec<FrameRef>> {
    load_eval_split(layout, &a.split, roi, GroundTruthRules::of(cfg.protocol))
        .with_context(|| format!("reading split `{}` of {}", a.split, a.data.display()))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    if let Some(m) = args.min_score {
        super::validate::in_range("--min-score", m, f64::MIN, f64::MAX)?;
    }
    let cfg = eval_config(&args);
    let layout = layout(&args);
    // Mode B's lock on `--out`, held until eval.json is written.
    let mut _lock = None;
    let report = if let Some(pdir) = &args.predictions {
        // Mode A: the region is --roi, else the model file's, else the wide one.
        let (roi, source) = match (&args.roi, &args.model) {
            (Some(r), _) => (parse_roi(r)?, "--roi"),
            (None, Some(m)) => {
                let t = spikingrtnh::model::topology::Topology::from_file(m)?;
                (Roi::of(&t.geometry), "model")
            }
            (None, None) => (Roi::WIDE, "wide"),
        };
        let frames = split_frames(&args, &cfg, &layout, &roi)?;
        let gt = ground_truth(&frames);
        let dt = read_split_predictions(&resolve_prediction_dir(pdir), &frames, args.min_score)?;
        let mut setup = setup(&args, &cfg, &roi, source);
        setup.model = args.model.as_ref().map(|m| m.display().to_string());
        EvalReport {
            setup,
            table: evaluate(&gt, &dt, &cfg)?,
            energy: None,
        }
    } else if let (Some(model), Some(weights)) = (&args.model, &args.weights) {
        let (report, lock) = run_model(&args, &cfg, &layout, model, weights)?;
        _lock = Some(lock);
        report
    } else {
        bail!("give either --predictions PDIR (mode A) or --model M --weights W (mode B)");
    };
    print!("{}", format_table(&report.table));
    if let Some(e) = &report.energy {
        print!("{}", format_energy(e));
    }
    if let Some(out) = &args.out {
        let p = out.join("eval.json");
        write_json(&p, &report)?;
        println!("wrote {}", p.display());
    }
    Ok(())
}

fn run_model(
    args: &Args,
    cfg: &EvalConfig,
    layout: &Layout,
    model: &std::path::Path,
    weights: &std::path::Path,
) -> anyhow::Result<(EvalReport, spikingrtnh::io::OutputLock)> {
    let steps = super::validate::steps("--steps", args.steps)?;
    let ratio = super::validate::ratio("--ratio", args.ratio)?;
    let Some(out_dir) = args.out.clone() else {
        bail!("mode B needs --out ODIR for its per-frame predictions");
    };
    let jobs = super::validate::threads("--jobs", args.jobs)?;
    let costs = super::run::load_costs(args.costs.as_deref())?;
    let engine_kind = super::run::pick_engine(args.engine, args.ann);
    let (plan, digests) = Plan::load_hashed(
        model,
        weights,
        args.ann,
        &MemoryUse {
            engine: engine_kind,
            steps,
            points: 0,
            workers: jobs,
            deploy: args.deploy.is_some(),
        },
        super::run::memory_limit(args.max_memory),
    )?;
    let roi = Roi::of(&plan.topology.geometry);
    let decoder = plan.decoder()?;
    let frames = split_frames(args, cfg, layout, &roi)?;
    if let Some(hw) = &args.deploy {
        let mut setup = setup(args, cfg, &roi, "model");
        setup.deploy = Some(hw.display().to_string());
        return super::deploy::eval_split(
            &plan,
            &digests,
            (model, weights),
            &frames,
            hw,
            &args.deploy_opts,
            (steps, ratio),
            (jobs, &out_dir),
            cfg,
            setup,
        );
    }
    let runner = SplitRunner {
        plan: &plan,
        decoder: &decoder,
        opts: FrameOptions {
            steps,
            ratio,
            engine: engine_kind,
            run: RunOptions {
                // Parallelism is over frames; one engine thread per frame.
                threads: if jobs > 1 {
                    1
                } else {
                    RunOptions::default().threads
                },
                ..RunOptions::default()
            },
        },
        costs,
        settings: RunSettings {
            model: model.display().to_string(),
            model_sha256: digests.model_sha256,
            weights: weights.display().to_string(),
            weights_sha256: digests.weights_sha256,
            steps,
            ratio,
            engine: engine_name(engine_kind).to_string(),
            ann: args.ann,
        },
        out_dir,
        jobs,
    };
    // Held until the report is written: a second eval into `--out` refuses.
    let lock = runner.open()?;
    let results = with_frame_bar(frames.len(), |done| runner.run(&frames, done))?;
    let gt = ground_truth(&frames);
    let dt: Vec<_> = results.iter().map(|r| r.eval_detections()).collect();
    let mut setup = setup(args, cfg, &roi, "model");
    setup.run = Some(runner.settings.clone());
    Ok((
        EvalReport {
            setup,
            table: evaluate(&gt, &dt, cfg)?,
            energy: Some(energy_summary(&results)),
        },
        lock,
    ))
}

/// Runs `work` with a progress bar over `n` frames: `work` calls the given
/// function once per finished frame, which counts the resumed ones.
pub(super) fn with_frame_bar<T>(
    n: usize,
    work: impl FnOnce(&(dyn Fn(FrameSource) + Sync)) -> T,
) -> T {
    let bar = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{bar:40} {pos}/{len} frames {elapsed_precise} eta {eta} {msg}",
    ) {
        bar.set_style(style);
    }
    let resumed = std::sync::atomic::AtomicUsize::new(0);
    let out = work(&|src| {
        if src == FrameSource::Resumed {
            let n = resumed.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            bar.set_message(format!("({n} resumed)"));
        }
        bar.inc(1);
    });
    bar.finish();
    out
}
