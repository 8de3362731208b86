//! `spikingrtnh deploy`: one frame on a Loihi-style chip (fixed point, core
//! mapping, network-on-chip, energy and latency), beside the float run.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context};

use spikingrtnh::data::points::read_points;
use spikingrtnh::deploy::frame::{deploy_frame, DeployConfig, Deployment};
use spikingrtnh::deploy::hw::Hardware;
use spikingrtnh::deploy::placement::Placement;
use spikingrtnh::deploy::quant::ScaleRule;
use spikingrtnh::deploy::report::{write_placement_png, DeployReport, Detections};
use spikingrtnh::deploy::sanafe;
use spikingrtnh::deploy::timing::TimingModel;
use spikingrtnh::detect::above_score;
use spikingrtnh::engine::{EngineKind, RunOptions};
use spikingrtnh::pipeline::{FrameOptions, MemoryUse, Plan};

/// The `--timing` choices (the library's `TimingModel` stays free of CLI words).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimingArg {
    /// SANA-FE's rule: the slowest core's time plus the barrier.
    Simple,
    /// Messages as timed events with link contention.
    Detailed,
}

impl From<TimingArg> for TimingModel {
    fn from(a: TimingArg) -> TimingModel {
        match a {
            TimingArg::Simple => TimingModel::Simple,
            TimingArg::Detailed => TimingModel::Detailed,
        }
    }
}

/// The `--place` choices (the library's `Placement` stays free of CLI words).
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlaceArg {
    /// The better of spatial and layer-order by static traffic x hops, then local search.
    MinHops,
    /// Blocks of all layers interleaved by grid position, cores along Hilbert curves.
    Spatial,
    /// Layer after layer onto consecutive cores (the greedy rule).
    LayerOrder,
}

/// Options shared by `deploy` and `eval --deploy`.
#[derive(clap::Args, Debug, Clone)]
pub struct DeployArgs {
    /// Exponent rule of every layer: netx, min-error, min-abs-error or p=<mantissa scale log2>.
    #[arg(long, default_value = "netx")]
    pub quant: String,
    /// Per-layer exponent rule, `NAME=RULE` (repeatable).
    #[arg(long = "quant-layer")]
    pub quant_layer: Vec<String>,
    /// Layers run on the host, comma-separated (default: those fed by the voxel grid).
    #[arg(long, value_delimiter = ',')]
    pub host_layers: Vec<String>,
    /// Store every synapse per presynaptic neuron (no population-axon weight sharing).
    #[arg(long)]
    pub no_sharing: bool,
    /// How blocks are placed on cores.
    #[arg(long, value_enum, default_value = "min-hops")]
    pub place: PlaceArg,
    /// Chips on the board (overrides the hardware file's mesh, arranged near-square).
    #[arg(long)]
    pub chips: Option<usize>,
    /// Host cost table (TOML `[energy]`); default: the 45 nm MAC/AC model.
    #[arg(long)]
    pub host_costs: Option<PathBuf>,
}

impl DeployArgs {
    /// The deployment settings for hardware file `hw`.
    pub fn config(
        &self,
        hw_path: &Path,
        timing: TimingModel,
        threads: usize,
    ) -> anyhow::Result<DeployConfig> {
        let mut hw = Hardware::from_file(hw_path)?;
        if let Some(n) = self.chips {
            if n == 0 {
                bail!("--chips must be at least 1");
            }
            let y = (n as f64).sqrt().floor().max(1.0) as usize;
            hw.mesh.chips_y = y;
            hw.mesh.chips_x = n.div_ceil(y);
        }
        let parse = |s: &str, flag: &str| -> anyhow::Result<ScaleRule> {
            s.parse::<ScaleRule>()
                .map_err(|e| anyhow::anyhow!("{flag}: {e}"))
        };
        let mut cfg = DeployConfig::new(hw, timing, threads);
        cfg.quant.default = Some(parse(&self.quant, "--quant")?);
        for q in &self.quant_layer {
            let Some((name, rule)) = q.split_once('=') else {
                bail!("--quant-layer `{q}`: expected NAME=RULE");
            };
            cfg.quant
                .per_layer
                .push((name.to_string(), parse(rule, "--quant-layer")?));
        }
        cfg.host_layers = self.host_layers.clone();
        cfg.sharing = !self.no_sharing;
        cfg.placement = match self.place {
            PlaceArg::MinHops => Placement::MinHops,
            PlaceArg::Spatial => Placement::Spatial,
            PlaceArg::LayerOrder => Placement::LayerOrder,
        };
        cfg.host_costs = super::run::load_costs(self.host_costs.as_deref())?;
        Ok(cfg)
    }
}

/// Arguments of `spikingrtnh deploy`.
#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub files: super::run::FrameFiles,
    /// Hardware file, e.g. models/hw/loihi1.toml.
    #[arg(long)]
    pub hw: PathBuf,
    /// Time steps T.
    #[arg(long, default_value_t = 1)]
    pub steps: usize,
    /// BTI density ratio r.
    #[arg(long)]
    pub ratio: Option<f64>,
    /// Latency model.
    #[arg(long, value_enum, default_value = "simple")]
    pub timing: TimingArg,
    /// Write the JSON report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Draw the mesh with per-core load (PNG).
    #[arg(long)]
    pub placement: Option<PathBuf>,
    /// Write SANA-FE 2.2.9 `arch.yaml` and `net.yaml` into this directory.
    #[arg(long)]
    pub export_sanafe: Option<PathBuf>,
    /// Worker threads (results do not depend on it); default: all cores.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Refuse a deployment whose memory estimate (the float run's and the
    /// chip run's state) is above this (e.g. 8G, 512M); default: the
    /// machine's physical memory.
    #[arg(long, value_parser = super::validate::parse_bytes)]
    pub max_memory: Option<u64>,
    #[command(flatten)]
    pub deploy: DeployArgs,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let threads = super::validate::threads("--threads", a.threads)?;
    let steps = super::validate::steps("--steps", a.steps)?;
    let points = read_points(&a.files.points)?;
    // The estimate is checked before the checkpoint is read or any state
    // allocated: the float run's and the chip run's state, one frame.
    let plan = Plan::load_within(
        &a.files.model,
        &a.files.weights,
        false,
        &MemoryUse {
            engine: EngineKind::Event,
            steps,
            points: points.len(),
            workers: 1,
            deploy: true,
        },
        super::run::memory_limit(a.max_memory),
    )?;
    let cfg = a.deploy.config(&a.hw, a.timing.into(), threads)?;
    let t0 = Instant::now();
    let opts = FrameOptions {
        steps,
        ratio: a.ratio,
        engine: EngineKind::Event,
        run: RunOptions {
            threads,
            ..RunOptions::default()
        },
    };
    let inputs = plan.inputs(&points, &opts, &a.files.points.display().to_string())?;
    let (dep, t_map, run) =
        deploy_frame(&plan.graph, cfg, &inputs, threads).with_context(|| {
            format!(
                "deploying {} on {}",
                a.files.model.display(),
                a.hw.display()
            )
        })?;
    let t_run = t0.elapsed().as_secs_f64();
    let decoder = plan.decoder()?;
    let thr = decoder.spec().eval_score_threshold;
    let dets = Detections {
        float: above_score(&decoder.decode(&run.float.head)?, thr).len(),
        fixed: above_score(&decoder.decode(&run.sim.head)?, thr).len(),
    };
    let report = DeployReport::new(&dep, &run, &a.hw, Some(dets));
    print!("{}", report.table());
    println!(
        "wall time: mapping {t_map:.2} s beside the float run, all with the fixed-point run {t_run:.2} s ({threads} threads)"
    );
    if let Some(p) = &a.report {
        report.write(p)?;
        println!("wrote {}", p.display());
    }
    if let Some(p) = &a.placement {
        write_placement_png(p, &dep, &run)?;
        println!("wrote {}", p.display());
    }
    if let Some(d) = &a.export_sanafe {
        sanafe::export(d, &plan.graph, &dep, &run)?;
        println!(
            "wrote {}/arch.yaml and {}/net.yaml",
            d.display(),
            d.display()
        );
    }
    // The process exits next, and the kernel takes back the chip state and
    // both runs (about 1.9 GB on the wide frame) at exit in one go; freeing
    // them here would unmap them range by range first. Nothing in them needs
    // a destructor (no file, lock or thread).
    std::mem::forget((run, dep));
    Ok(())
}

/// `eval --deploy HW`: every frame of a split through the float engine and
/// the fixed-point deployment, stored per frame under `out` and resumed
/// (`eval::deploy_runner`); prints the float AP table and the deployment
/// totals, and returns the fixed-point AP report with the output lock.
/// Frames run on `jobs` workers (one thread each when there are several);
/// their results are summed in frame order, so the report does not depend
/// on `jobs` or on what was resumed.
#[allow(clippy::too_many_arguments)]
pub fn eval_split(
    plan: &Plan,
    digests: &spikingrtnh::pipeline::InputDigests,
    (model, weights): (&Path, &Path),
    frames: &[spikingrtnh::data::layout::FrameRef],
    hw: &Path,
    args: &DeployArgs,
    (steps, ratio): (usize, Option<f64>),
    (jobs, out_dir): (usize, &Path),
    cfg: &spikingrtnh::eval::EvalConfig,
    setup: spikingrtnh::eval::report::EvalSetup,
) -> anyhow::Result<(
    spikingrtnh::eval::report::EvalReport,
    spikingrtnh::io::OutputLock,
)> {
    use spikingrtnh::eval::deploy_runner::{DeploySettings, DeploySplitRunner};
    use spikingrtnh::eval::report::{format_table, EvalReport};
    use spikingrtnh::eval::split::ground_truth;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let dcfg = args.config(hw, TimingModel::Simple, cores)?;
    let hw_bytes = spikingrtnh::io::read_regular(hw)?;
    let settings = DeploySettings {
        model: model.display().to_string(),
        model_sha256: digests.model_sha256.clone(),
        weights: weights.display().to_string(),
        weights_sha256: digests.weights_sha256.clone(),
        hardware: hw.display().to_string(),
        hardware_sha256: spikingrtnh::io::sha256_hex(&hw_bytes),
        deployment: dcfg.result_key(),
        steps,
        ratio,
    };
    // Held until the report is written: a second eval into `--out` refuses,
    // as does one with other settings (before the mapping).
    let lock = DeploySplitRunner::open(out_dir, &settings)?;
    let mut dep = Deployment::new(&plan.graph, dcfg)
        .with_context(|| format!("deploying on {}", hw.display()))?;
    // The mapping above used every core; each frame then runs on its
    // worker's thread alone (the results do not depend on it).
    let threads = if jobs > 1 { 1 } else { cores };
    dep.cfg.threads = threads;
    let decoder = plan.decoder()?;
    let runner = DeploySplitRunner {
        plan,
        decoder: &decoder,
        deployment: &dep,
        opts: FrameOptions {
            steps,
            ratio,
            engine: EngineKind::Event,
            run: RunOptions {
                threads,
                ..RunOptions::default()
            },
        },
        settings,
        out_dir: out_dir.to_path_buf(),
        jobs,
    };
    let per_frame = super::eval::with_frame_bar(frames.len(), |done| runner.run(frames, done))?;
    let (mut dt_float, mut dt_fixed) = (Vec::new(), Vec::new());
    let (mut chip_j, mut host_j, mut lat, mut same, mut n_same) = (0.0, 0.0, 0.0, 0.0, 0usize);
    for r in &per_frame {
        let (float, fixed) = r.eval_detections();
        dt_float.push(float);
        dt_fixed.push(fixed);
        chip_j += r.chip_energy_j;
        host_j += r.host_energy_j;
        lat += r.latency_s;
        for s in &r.identical_shares {
            same += s;
            n_same += 1;
        }
    }
    let gt = ground_truth(frames);
    let n = frames.len().max(1) as f64;
    println!("float engine (same frames):");
    print!(
        "{}",
        format_table(&spikingrtnh::eval::evaluate(&gt, &dt_float, cfg)?)
    );
    println!(
        "deployment on {}: {} chips, {} cores; per frame: chip {:.4e} J + host {:.4e} J, latency {:.4e} s; \
         mean identical spikes per layer {:.2}%",
        dep.cfg.hw.name,
        dep.mapping.chips,
        dep.mapping.cores.len(),
        chip_j / n,
        host_j / n,
        lat / n,
        100.0 * same / n_same.max(1) as f64
    );
    println!("fixed point:");
    let report = EvalReport {
        setup,
        table: spikingrtnh::eval::evaluate(&gt, &dt_fixed, cfg)?,
        energy: None,
    };
    Ok((report, lock))
}
