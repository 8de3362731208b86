//! `spikingrtnh run`: one frame through the simulator, with the per-layer
//! table, an optional JSON report and an optional spike dump.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use spikingrtnh::data::points::read_points;
use spikingrtnh::engine::{EngineKind, Readout, RunOptions};
use spikingrtnh::ledger::energy::CostTable;
use spikingrtnh::pipeline::{FrameOptions, MemoryUse, Plan};
use spikingrtnh::report::Report;

/// The `--engine` choices (the library's `EngineKind` stays free of CLI words).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum EngineArg {
    Event,
    Dense,
}

impl From<EngineArg> for EngineKind {
    fn from(a: EngineArg) -> EngineKind {
        match a {
            EngineArg::Event => EngineKind::Event,
            EngineArg::Dense => EngineKind::Dense,
        }
    }
}

/// The engine to use: the one asked for, else the event engine for a
/// spiking network and the dense one for the ANN (which only it runs).
pub fn pick_engine(asked: Option<EngineArg>, ann: bool) -> EngineKind {
    asked.map(EngineKind::from).unwrap_or(if ann {
        EngineKind::Dense
    } else {
        EngineKind::Event
    })
}

/// The cost table at `path`, or the paper's 45 nm model.
pub fn load_costs(path: Option<&std::path::Path>) -> anyhow::Result<CostTable> {
    Ok(match path {
        Some(p) => CostTable::from_file(p)?,
        None => CostTable::horowitz_45nm(),
    })
}

/// Options shared by every command that runs frames.
#[derive(clap::Args, Debug, Clone)]
pub struct FrameArgs {
    /// Time steps T.
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// BTI density ratio r: step t keeps the top r^(t-1) of the points by power.
    #[arg(long)]
    pub ratio: Option<f64>,
    /// Engine: the event-driven simulator or the dense reference (default:
    /// event; dense for the ANN, which only the dense engine runs).
    #[arg(long, value_enum)]
    pub engine: Option<EngineArg>,
    /// Worker threads (results do not depend on it); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Energy cost table (TOML, `[energy]` in pJ per op); default: the paper's 45 nm model.
    #[arg(long)]
    pub costs: Option<PathBuf>,
    /// Head readout: the mean over the T steps (the authors' code) or the last
    /// step only (the paper's text; the head then does no work before it).
    #[arg(long, value_enum, default_value_t = ReadoutArg::Mean)]
    pub readout: ReadoutArg,
    /// Refuse a run whose memory estimate is above this (e.g. 8G, 512M);
    /// default: the machine's physical memory.
    #[arg(long, value_parser = super::validate::parse_bytes)]
    pub max_memory: Option<u64>,
}

/// The `--readout` choices (the library's `Readout` stays free of CLI words).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadoutArg {
    Mean,
    Last,
}

impl From<ReadoutArg> for Readout {
    fn from(a: ReadoutArg) -> Readout {
        match a {
            ReadoutArg::Mean => Readout::Mean,
            ReadoutArg::Last => Readout::Last,
        }
    }
}

/// The `--max-memory` limit, or the default.
pub fn memory_limit(v: Option<u64>) -> u64 {
    v.unwrap_or_else(spikingrtnh::pipeline::default_memory_limit)
}

impl FrameArgs {
    pub fn threads(&self) -> anyhow::Result<usize> {
        super::validate::threads("--threads", self.threads)
    }

    /// The engine to use for a spiking (`ann = false`) or ReLU network.
    pub fn engine(&self, ann: bool) -> EngineKind {
        pick_engine(self.engine, ann)
    }

    /// The validated options (steps, ratio, threads).
    pub fn options(&self, record_spikes: bool, ann: bool) -> anyhow::Result<FrameOptions> {
        Ok(FrameOptions {
            steps: super::validate::steps("--steps", self.steps)?,
            ratio: super::validate::ratio("--ratio", self.ratio)?,
            engine: self.engine(ann),
            run: RunOptions {
                threads: self.threads()?,
                record_spikes,
                readout: self.readout.into(),
                ..RunOptions::default()
            },
        })
    }

    /// What the memory estimate of a run of `points` points covers.
    pub fn memory_use(&self, opts: &FrameOptions, points: usize) -> MemoryUse {
        MemoryUse {
            engine: opts.engine,
            steps: opts.steps,
            points,
            workers: 1,
            deploy: false,
        }
    }

    pub fn costs(&self) -> anyhow::Result<CostTable> {
        load_costs(self.costs.as_deref())
    }
}

/// The files one frame needs: model, checkpoint and radar points (`run`
/// and `deploy`).
#[derive(clap::Args, Debug)]
pub struct FrameFiles {
    /// Model file (TOML), e.g. models/spikingrtnh-wide.toml.
    #[arg(long)]
    pub model: PathBuf,
    /// Checkpoint (safetensors, the authors' tensor names).
    #[arg(long)]
    pub weights: PathBuf,
    /// Radar points (.npy, N x 4 or N x 5).
    #[arg(long)]
    pub points: PathBuf,
}

/// Arguments of `spikingrtnh run`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub files: FrameFiles,
    /// Run the ANN (ReLU) variant of the model (on the dense engine).
    #[arg(long)]
    pub ann: bool,
    #[command(flatten)]
    pub frame: FrameArgs,
    /// Write the JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Write every spike as int32 .npy files into this directory.
    #[arg(long)]
    pub dump_spikes: Option<PathBuf>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let opts = a.frame.options(a.dump_spikes.is_some(), a.ann)?;
    // Costs first: a bad table fails before the frame is run.
    a.frame.costs()?;
    let points = read_points(&a.files.points)?;
    let plan = Plan::load_within(
        &a.files.model,
        &a.files.weights,
        a.ann,
        &a.frame.memory_use(&opts, points.len()),
        memory_limit(a.frame.max_memory),
    )?;
    let (res, report) = run_and_report(
        &plan,
        &points,
        &a.frame,
        &opts,
        &a.files.points.display().to_string(),
    )?;
    finish(
        &plan,
        &res,
        &report,
        a.report.as_deref(),
        a.dump_spikes.as_deref(),
    )
}

/// Runs one frame, decodes its detections and prints the table.
pub fn run_and_report(
    plan: &Plan,
    points: &spikingrtnh::data::points::Points,
    frame: &FrameArgs,
    opts: &spikingrtnh::pipeline::FrameOptions,
    at: &str,
) -> anyhow::Result<(spikingrtnh::engine::RunResult, Report)> {
    let costs = frame.costs()?;
    let start = Instant::now();
    let res = plan.run_points(points, opts, at)?;
    let wall = start.elapsed().as_secs_f64();
    let mut report = Report::new(
        &plan.graph,
        &res,
        &costs,
        opts.engine,
        opts.ratio,
        opts.run.threads,
        wall,
    );
    report.detections = plan.decoder()?.decode(&res.head)?;
    print!("{}", report.table());
    Ok((res, report))
}

/// Writes the JSON report and the spike dump when asked.
pub fn finish(
    plan: &Plan,
    res: &spikingrtnh::engine::RunResult,
    report: &Report,
    report_path: Option<&std::path::Path>,
    dump: Option<&std::path::Path>,
) -> anyhow::Result<()> {
    if let Some(p) = report_path {
        let json = serde_json::to_vec_pretty(report)?;
        spikingrtnh::io::write_atomic(p, &json)
            .with_context(|| format!("writing report {}", p.display()))?;
        println!("report written to {}", p.display());
    }
    if let (Some(dir), Some(rec)) = (dump, &res.spikes) {
        // Two runs dumping into one directory would mix their files.
        let _lock = spikingrtnh::io::OutputLock::dir(dir)?;
        spikingrtnh::io::remove_stale_temps(dir, 0)?;
        spikingrtnh::spikes::dump(dir, &plan.graph, rec)?;
        println!("spikes written to {}", dir.display());
    }
    Ok(())
}
