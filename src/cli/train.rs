//! `spikingrtnh train`: train SpikingRTNH (or, with `--ann`, RTNH) at T = 1
//! on a K-Radar-layout data set; writes `--out` (safetensors, the names the
//! simulator loads) after every epoch, its optimiser sidecar
//! `{out}.adam.safetensors` and the loss log `{stem}.loss.csv`.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};

use spikingrtnh::data::layout::{load_split, Layout};
use spikingrtnh::data::roi::Roi;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::model::weights;
use spikingrtnh::neuron::Activation;
use spikingrtnh::train::trainer::{self, initial_tensors, loss_log_path};
use spikingrtnh::train::{state, Schedule, Surrogate, TrainConfig, Trainer};

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum ScheduleArg {
    Constant,
    Cosine,
    OneCycle,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum SurrogateArg {
    /// The authors' code: clamp-tanh, temp 5, V_th 1.0.
    ClampTanh,
    /// The paper: 0.5 tanh(beta (u - V_th)) + 0.5, beta 5.
    Tanh,
}

/// Arguments of `spikingrtnh train`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model file (TOML).
    #[arg(long)]
    pub model: PathBuf,
    /// K-Radar-layout data set root (labels, calibration, split files).
    #[arg(long)]
    pub data: PathBuf,
    /// Radar points directory; default `{data}/rdr_sparse`.
    #[arg(long)]
    pub sparse_dir: Option<PathBuf>,
    /// Split file name under `--data` (without `.txt`).
    #[arg(long, default_value = "train")]
    pub split: String,
    /// Train the ANN (every LIF neuron replaced by a ReLU).
    #[arg(long)]
    pub ann: bool,
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    #[arg(long, value_enum, default_value = "constant")]
    pub schedule: ScheduleArg,
    #[arg(long, value_enum, default_value = "clamp-tanh")]
    pub surrogate: SurrogateArg,
    /// Surrogate sharpness (temp or beta).
    #[arg(long, default_value_t = 5.0)]
    pub sharpness: f32,
    /// Disable the random y-flip augmentation.
    #[arg(long)]
    pub no_flip: bool,
    /// Worker threads (default: available cores). Results do not depend on it.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Continue from this checkpoint (and its `.adam.safetensors` sidecar when present).
    #[arg(long)]
    pub resume: Option<PathBuf>,
    /// Checkpoint to write (safetensors), after every epoch.
    #[arg(long)]
    pub out: PathBuf,
}

/// Keeps freed memory in the process: a step allocates and frees the same
/// per-layer maps (up to a few MB each) every batch, and glibc would
/// otherwise return each to the kernel and take page faults on the next
/// step's first touch (7 % of a profile of the tiny model's training).
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; called before any
    // worker thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 1 << 30);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

pub fn run(args: Args) -> anyhow::Result<()> {
    keep_freed_memory();
    let mut topo = Topology::from_file(&args.model)?;
    if args.ann {
        topo = topo.with_activation(Activation::Relu);
    }
    if args.epochs == 0 {
        bail!("--epochs must be at least 1");
    }
    if args.batch == 0 {
        bail!("--batch must be at least 1");
    }
    use super::validate::{non_negative, positive};
    positive("--lr", args.lr)?;
    non_negative("--weight-decay", args.weight_decay)?;
    positive("--sharpness", f64::from(args.sharpness))?;
    let threads = super::validate::threads("--threads", args.threads)?;
    // One trainer per checkpoint: a second process refuses. Under the lock,
    // temp files of a killed run are stale.
    let _lock = spikingrtnh::io::OutputLock::file(&args.out)?;
    for p in [
        args.out.clone(),
        state::sidecar_path(&args.out),
        loss_log_path(&args.out),
    ] {
        spikingrtnh::io::remove_stale_temps_of(&p)?;
    }
    let cfg = TrainConfig {
        epochs: args.epochs,
        batch: args.batch,
        lr: args.lr,
        weight_decay: args.weight_decay,
        schedule: match args.schedule {
            ScheduleArg::Constant => Schedule::Constant,
            ScheduleArg::Cosine => Schedule::Cosine,
            ScheduleArg::OneCycle => Schedule::OneCycle,
        },
        flip: !args.no_flip,
        seed: args.seed,
        threads,
        surrogate: match args.surrogate {
            SurrogateArg::ClampTanh => Surrogate::ClampTanh {
                temp: args.sharpness,
                v_th: 1.0,
            },
            SurrogateArg::Tanh => Surrogate::Tanh {
                beta: args.sharpness,
            },
        },
        ..TrainConfig::default()
    };
    let layout = match &args.sparse_dir {
        Some(s) => Layout::new(&args.data, s),
        None => Layout::synth(&args.data),
    };
    let frames = load_split(&layout, &args.split, &Roi::of(&topo.geometry))
        .with_context(|| format!("reading split `{}` of {}", args.split, args.data.display()))?;
    let (tensors, start_epoch, sidecar) = match &args.resume {
        Some(p) => {
            let map = weights::load(p, &topo)
                .with_context(|| format!("loading --resume {}", p.display()))?;
            let sc = state::sidecar_path(p);
            let any = sc.exists() || state::previous_sidecar_path(p).exists();
            (map, 0, any.then_some(sc))
        }
        None => (initial_tensors(&topo, args.seed), 0, None),
    };
    let mut tr = Trainer::new(topo, &tensors, cfg)?;
    let mut start = start_epoch;
    if let Some(sc) = sidecar {
        let prog = state::load(&sc, &tr.net.param_names, &mut tr.opt)
            .with_context(|| format!("reading optimiser state {}", sc.display()))?;
        if prog.seed != args.seed {
            eprintln!(
                "note: resuming a run made with --seed {} under --seed {}",
                prog.seed, args.seed
            );
        }
        start = prog.epoch;
        if start >= args.epochs {
            println!(
                "{} already holds {start} epochs (>= --epochs {})",
                sc.display(),
                args.epochs
            );
            return Ok(());
        }
    }
    let per_epoch = frames.len().div_ceil(args.batch.max(1));
    let total = (per_epoch * (args.epochs - start)) as u64;
    println!(
        "training {} ({}) on {} frames, {} epochs from epoch {}, batch {}, {} threads",
        tr.net.topology.name,
        if args.ann { "ANN" } else { "SNN" },
        frames.len(),
        args.epochs,
        start + 1,
        args.batch,
        threads
    );
    let bar = ProgressBar::new(total);
    if let Ok(style) =
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps {elapsed_precise} eta {eta} {msg}")
    {
        bar.set_style(style);
    }
    let begin = std::time::Instant::now();
    let mut frames_done = 0usize;
    let mut ema: Option<f64> = None;
    let tty = std::io::stderr().is_terminal();
    let mut last_line = std::time::Instant::now();
    trainer::run(&mut tr, &frames, &args.out, start, &mut |rep, fps| {
        frames_done += rep.frames;
        let l = rep.loss.total();
        let e = ema.map_or(l, |m| 0.95 * m + 0.05 * l);
        ema = Some(e);
        bar.set_message(format!(
            "epoch {} loss {:.4} (avg {:.4}) {:.2} frames/s",
            rep.epoch + 1,
            l,
            e,
            fps
        ));
        bar.inc(1);
        // Without a terminal the bar is hidden: print a line now and then.
        if !tty && last_line.elapsed().as_secs_f64() >= 30.0 {
            last_line = std::time::Instant::now();
            eprintln!(
                "step {}/{} epoch {} loss {:.4} (avg {:.4}) lr {:.3e} {:.2} frames/s",
                bar.position(),
                total,
                rep.epoch + 1,
                l,
                e,
                rep.lr,
                frames_done as f64 / begin.elapsed().as_secs_f64().max(1e-9)
            );
        }
    })
    .with_context(|| format!("training into {}", args.out.display()))?;
    bar.finish();
    let secs = begin.elapsed().as_secs_f64();
    println!(
        "wrote {} ({} frames in {:.1} s, {:.2} frames/s); loss log {}",
        args.out.display(),
        frames_done,
        secs,
        frames_done as f64 / secs.max(1e-9),
        loss_log_path(&args.out).display()
    );
    Ok(())
}
