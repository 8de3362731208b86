//! `spikingrtnh study`: the paper's tables over a sweep, in one command;
//! `spikingrtnh study --merge DIR... --out M` combines shards.
//!
//! Prints one progress bar per configuration (frames/s, ETA), then the
//! tables (`study.md`); writes `timings.json` (wall and CPU time, kept out
//! of `study.json` so that one process and merged shards give the same
//! `study.json`).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};

use spikingrtnh::engine::Readout;
use spikingrtnh::study::config::{ConditionSource, Configuration, Shard, StudySpec};
use spikingrtnh::study::runner::{run_study, StudyInputs, StudyProgress};

/// Arguments of `spikingrtnh study`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model file (TOML).
    #[arg(long, required_unless_present = "merge")]
    pub model: Option<PathBuf>,
    /// SNN checkpoint (safetensors).
    #[arg(long, required_unless_present = "merge")]
    pub weights: Option<PathBuf>,
    /// ANN checkpoint: adds the ANN (ReLU) row.
    #[arg(long)]
    pub ann_weights: Option<PathBuf>,
    /// K-Radar-layout data set root.
    #[arg(long, required_unless_present = "merge")]
    pub data: Option<PathBuf>,
    /// Hardware file (e.g. models/hw/loihi2.toml): every SNN configuration
    /// with the mean readout also runs as a fixed-point deployment on it, and
    /// Table II gains its chip and host energy and latency per frame.
    #[arg(long)]
    pub deploy: Option<PathBuf>,
    /// Evaluation protocol of every AP: K-Radar's revised one (the paper's
    /// tables), its legacy one, or the true geometry (see docs/evaluation.md).
    #[arg(long, value_enum, default_value = "kradar-revised")]
    pub protocol: super::eval::ProtocolArg,
    /// Radar points directory; default `{data}/rdr_sparse`.
    #[arg(long)]
    pub sparse_dir: Option<PathBuf>,
    /// Split file name under `--data` (without `.txt`).
    #[arg(long, default_value = "test")]
    pub split: String,
    /// Time steps T of the sweep, comma-separated (T = 1 is always run).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    pub steps: Vec<usize>,
    /// BTI ratios r, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.7,0.8,0.9,1.0")]
    pub ratios: Vec<f64>,
    /// Cost tables, comma-separated; default: the 45 nm model alone.
    #[arg(long, value_delimiter = ',')]
    pub costs: Vec<PathBuf>,
    /// Head readouts of the BTI rows, comma-separated: mean (authors' code), last (paper's text).
    #[arg(long, value_delimiter = ',', default_value = "mean,last")]
    pub readout: Vec<ReadoutChoice>,
    /// Run the k-th of n disjoint slices of the frames (`k/n`).
    #[arg(long)]
    pub shard: Option<String>,
    /// Per-frame conditions file (`seq,name,condition` lines).
    #[arg(long, conflicts_with = "synth_seed")]
    pub conditions: Option<PathBuf>,
    /// The synthetic data's seed (`synth --weather mixed --seed S`): per-frame weather rows.
    #[arg(long)]
    pub synth_seed: Option<u64>,
    /// Frames per sequence the synthetic data was written with.
    #[arg(long, default_value_t = 50)]
    pub synth_frames_per_seq: u64,
    /// Layer of the spike heatmap (default: the first BEV spiking layer).
    #[arg(long)]
    pub heatmap_layer: Option<String>,
    /// Frame of the spike heatmap, `seq,name` (default: the first frame).
    #[arg(long)]
    pub heatmap_frame: Option<String>,
    /// Frames run in parallel (default: available cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Merge these shard output directories into `--out`.
    #[arg(long, num_args = 1..)]
    pub merge: Vec<PathBuf>,
    /// Output directory.
    #[arg(long)]
    pub out: PathBuf,
}

/// The `--readout` words.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReadoutChoice {
    Mean,
    Last,
}

struct Bars {
    multi: MultiProgress,
    bars: std::sync::Mutex<Vec<ProgressBar>>,
}

impl StudyProgress for Bars {
    fn start(&self, configurations: &[Configuration], frames: usize) {
        let style =
            ProgressStyle::with_template("{prefix:>28} {bar:30} {pos}/{len} {per_sec} eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar());
        let mut b = self.bars.lock().unwrap_or_else(|p| p.into_inner());
        for c in configurations {
            let bar = self.multi.add(ProgressBar::new(frames as u64));
            bar.set_style(style.clone());
            bar.set_prefix(c.key.clone());
            b.push(bar);
        }
    }
    fn done(&self, configuration: usize, _resumed: bool) {
        let b = self.bars.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(bar) = b.get(configuration) {
            bar.inc(1);
        }
    }
}

fn cpu_seconds() -> f64 {
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: getrusage fills the struct it is given.
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return f64::NAN;
    }
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn load_average() -> Option<String> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let start = Instant::now();
    // Checked first, as every command checks its thread count: a bad value
    // fails before any input is read.
    let jobs = super::validate::threads("--jobs", args.jobs)?;
    if !args.merge.is_empty() {
        let n = spikingrtnh::study::merge::merge(&args.merge, &args.out)
            .with_context(|| format!("merging into {}", args.out.display()))?;
        println!(
            "merged {} shard directories ({n} frames) into {}",
            args.merge.len(),
            args.out.display()
        );
        print_tables(&args.out)?;
        return write_timings(&args.out, start, None);
    }
    let (Some(model), Some(weights), Some(data)) =
        (args.model.clone(), args.weights.clone(), args.data.clone())
    else {
        bail!("give --model, --weights and --data (or --merge DIR...)");
    };
    let conditions = match (&args.conditions, args.synth_seed) {
        (Some(f), _) => ConditionSource::File(f.clone()),
        (None, Some(seed)) => ConditionSource::Synth {
            seed,
            frames_per_seq: args.synth_frames_per_seq,
        },
        (None, None) => ConditionSource::Auto,
    };
    let mut readouts = Vec::new();
    for r in &args.readout {
        let r = match r {
            ReadoutChoice::Mean => Readout::Mean,
            ReadoutChoice::Last => Readout::Last,
        };
        if !readouts.contains(&r) {
            readouts.push(r);
        }
    }
    let spec = StudySpec {
        model,
        weights,
        ann_weights: args.ann_weights.clone(),
        data,
        sparse_dir: args.sparse_dir.clone(),
        split: args.split.clone(),
        steps: args.steps.clone(),
        ratios: args.ratios.clone(),
        readouts,
        costs: args.costs.clone(),
        conditions,
        heatmap_layer: args.heatmap_layer.clone(),
        heatmap_frame: args.heatmap_frame.clone(),
        protocol: args.protocol.into(),
        deploy: args.deploy.clone(),
    };
    let shard = match &args.shard {
        Some(s) => Shard::parse(s)?,
        None => Shard::ALL,
    };
    let inputs = StudyInputs::load(&spec).context("loading the study's inputs")?;
    let bars = Bars {
        multi: MultiProgress::new(),
        bars: std::sync::Mutex::new(Vec::new()),
    };
    let counts = run_study(&inputs, shard, &args.out, jobs, &bars)
        .with_context(|| format!("study into {}", args.out.display()))?;
    for b in bars.bars.lock().unwrap_or_else(|p| p.into_inner()).iter() {
        b.finish();
    }
    println!(
        "{} frames x {} configurations: {} runs computed, {} resumed",
        counts.frames,
        inputs.configurations.len(),
        counts.computed,
        counts.resumed
    );
    if shard.n == 1 {
        print_tables(&args.out)?;
    } else {
        println!("shard {shard} written to {}; combine all shards with `spikingrtnh study --merge DIR... --out M`", args.out.display());
    }
    write_timings(&args.out, start, Some(counts.computed))
}

fn print_tables(out: &std::path::Path) -> anyhow::Result<()> {
    let p = out.join("study.md");
    let text = std::fs::read_to_string(&p).with_context(|| format!("reading {}", p.display()))?;
    print!("{text}");
    println!(
        "wrote {}/{{study.md, study.csv, layers.csv, study.json, *.png}}",
        out.display()
    );
    Ok(())
}

fn write_timings(
    out: &std::path::Path,
    start: Instant,
    computed: Option<usize>,
) -> anyhow::Result<()> {
    let wall = start.elapsed().as_secs_f64();
    let cpu = cpu_seconds();
    let v = serde_json::json!({
        "wall_s": wall,
        "cpu_s": cpu,
        "runs_computed": computed,
        "load_average_at_end": load_average(),
    });
    spikingrtnh::io::write_atomic(
        &out.join("timings.json"),
        serde_json::to_string_pretty(&v)?.as_bytes(),
    )?;
    println!(
        "wall {wall:.1} s, CPU (user+sys) {cpu:.1} s; load average {}",
        load_average().unwrap_or_default()
    );
    Ok(())
}
