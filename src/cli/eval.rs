//! `spikingrtnh eval`: score a split by the K-Radar protocol.
//!
//! Mode A (`--predictions PDIR`) scores KITTI-style prediction rows made
//! elsewhere (`PDIR/{seq}/{name}.txt`). Mode B (`--model M --weights W`) runs
//! the simulator on every frame first, writing `ODIR/pred/...`, resuming
//! frames already done. Both print the AP table and, with `--out`, write
//! `ODIR/eval.json`.

use std::path::PathBuf;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};

use spikingrtnh::data::layout::{load_split, Layout};
use spikingrtnh::data::roi::Roi;
use spikingrtnh::engine::{EngineKind, RunOptions};
use spikingrtnh::eval::report::{format_energy, format_table, write_json, EvalReport};
use spikingrtnh::eval::runner::{
    energy_summary, engine_name, FrameSource, RunSettings, SplitRunner,
};
use spikingrtnh::eval::split::{ground_truth, read_split_predictions};
use spikingrtnh::eval::{evaluate, EvalConfig, IouConvention, Matching, RecallPoints};
use spikingrtnh::pipeline::{FrameOptions, Plan};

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
pub enum IouArg {
    /// True radar-frame geometry.
    Exact,
    /// As KITTI's code reads K-Radar rows (l/w swapped, z as bottom).
    KradarRows,
}

/// Arguments of `spikingrtnh eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Mode A: directory of prediction rows `{seq}/{name}.txt`.
    #[arg(long, conflicts_with_all = ["model", "weights"])]
    pub predictions: Option<PathBuf>,
    /// Mode B: model file (TOML).
    #[arg(long, requires = "weights")]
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
    /// Recall sampling of the AP.
    #[arg(long, value_enum, default_value = "k41")]
    pub recall: RecallArg,
    /// Matching rule.
    #[arg(long, value_enum, default_value = "kitti")]
    pub matching: MatchingArg,
    /// IoU geometry.
    #[arg(long, value_enum, default_value = "exact")]
    pub iou: IouArg,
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
    pub engine: Option<EngineKind>,
    /// Mode B: replace every LIF neuron by a ReLU (the ANN).
    #[arg(long)]
    pub ann: bool,
    /// Mode B: frames run in parallel (default: available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Mode B: energy cost table (TOML `[energy]`); default 45 nm MAC/AC.
    #[arg(long)]
    pub costs: Option<PathBuf>,
    /// Mode B: score the fixed-point deployment on this hardware file (e.g.
    /// models/hw/loihi1.toml) beside the float run; no per-frame files.
    #[arg(long, conflicts_with = "ann")]
    pub deploy: Option<PathBuf>,
    #[command(flatten)]
    pub deploy_opts: super::deploy::DeployArgs,
}

fn eval_config(a: &Args) -> EvalConfig {
    EvalConfig {
        recall: match a.recall {
            RecallArg::K41 => RecallPoints::K41,
            RecallArg::R40 => RecallPoints::R40,
            RecallArg::R11 => RecallPoints::R11,
        },
        matching: match a.matching {
            MatchingArg::Kitti => Matching::Kitti,
            MatchingArg::ScoreGreedy => Matching::ScoreGreedy,
        },
        convention: match a.iou {
            IouArg::Exact => IouConvention::Exact,
            IouArg::KradarRows => IouConvention::KRadarRows,
        },
        ..EvalConfig::default()
    }
}

fn layout(a: &Args) -> Layout {
    match &a.sparse_dir {
        Some(s) => Layout::new(&a.data, s),
        None => Layout::synth(&a.data),
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let cfg = eval_config(&args);
    let layout = layout(&args);
    let report = if let Some(pdir) = &args.predictions {
        // Mode A: ground truth filtered by the wide ROI and azimuth.
        let frames = load_split(&layout, &args.split, &Roi::WIDE).with_context(|| {
            format!("reading split `{}` of {}", args.split, args.data.display())
        })?;
        let gt = ground_truth(&frames);
        let dt = read_split_predictions(pdir, &frames, args.min_score)?;
        EvalReport {
            table: evaluate(&gt, &dt, &cfg)?,
            energy: None,
        }
    } else if let (Some(model), Some(weights)) = (&args.model, &args.weights) {
        run_model(&args, &cfg, &layout, model, weights)?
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
) -> anyhow::Result<EvalReport> {
    if args.steps == 0 {
        bail!("--steps must be at least 1");
    }
    let Some(out_dir) = args.out.clone() else {
        bail!("mode B needs --out ODIR for its per-frame predictions");
    };
    let plan = Plan::load(model, weights, args.ann)?;
    let g = &plan.topology.geometry;
    let roi = Roi {
        x: g.roi[0],
        y: g.roi[1],
        z: g.roi[2],
        voxel: g.voxel_size,
    };
    let decoder = plan.decoder()?;
    let engine_kind = super::run::pick_engine(args.engine, args.ann);
    let frames = load_split(layout, &args.split, &roi)
        .with_context(|| format!("reading split `{}` of {}", args.split, args.data.display()))?;
    if let Some(hw) = &args.deploy {
        return super::deploy::eval_split(
            &plan,
            &frames,
            hw,
            &args.deploy_opts,
            args.steps,
            args.ratio,
            cfg,
        );
    }
    let jobs = args
        .jobs
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()))
        .max(1);
    let costs = super::run::load_costs(args.costs.as_deref())?;
    let runner = SplitRunner {
        plan: &plan,
        decoder: &decoder,
        opts: FrameOptions {
            steps: args.steps,
            ratio: args.ratio,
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
            weights: weights.display().to_string(),
            steps: args.steps,
            ratio: args.ratio,
            engine: engine_name(engine_kind).to_string(),
            ann: args.ann,
        },
        out_dir,
        jobs,
    };
    let bar = ProgressBar::new(frames.len() as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{bar:40} {pos}/{len} frames {elapsed_precise} eta {eta} {msg}",
    ) {
        bar.set_style(style);
    }
    let resumed = std::sync::atomic::AtomicUsize::new(0);
    let results = runner.run(&frames, &|src| {
        if src == FrameSource::Resumed {
            let n = resumed.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            bar.set_message(format!("({n} resumed)"));
        }
        bar.inc(1);
    })?;
    bar.finish();
    let gt = ground_truth(&frames);
    let dt: Vec<_> = results.iter().map(|r| r.eval_detections()).collect();
    Ok(EvalReport {
        table: evaluate(&gt, &dt, cfg)?,
        energy: Some(energy_summary(&results)),
    })
}
