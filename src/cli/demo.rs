//! `spikingrtnh demo`: needs nothing. A seeded synthetic radar frame (the
//! `data::synth` simulator), seeded calibrated weights for the embedded wide
//! model, one run through the event engine, and the per-layer table.

use std::time::Instant;

use spikingrtnh::data::points::Points;
use spikingrtnh::data::synth::{generate_frame, SynthConfig};
use spikingrtnh::input;
use spikingrtnh::model::{init, topology::Topology};
use spikingrtnh::pipeline::Plan;

use super::run::FrameArgs;

/// The wide model file, embedded so the demo needs no files.
pub const WIDE: &str = include_str!("../../models/spikingrtnh-wide.toml");
/// The tiny model file, embedded.
pub const TINY: &str = include_str!("../../models/spikingrtnh-tiny.toml");

/// Arguments of `spikingrtnh demo`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Seed of the frame and of the weights.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Kept share of the radar cube (0.01 = K-Radar's 1%, the paper's data;
    /// 0.03 gives about 10k occupied voxels).
    #[arg(long, default_value_t = 0.01)]
    pub density: f64,
    /// Use the tiny model instead of the wide one.
    #[arg(long)]
    pub tiny: bool,
    #[command(flatten)]
    pub frame: FrameArgs,
    /// Write the JSON report here.
    #[arg(long)]
    pub report: Option<std::path::PathBuf>,
}

/// A seeded synthetic radar frame (clear weather) at `density`.
pub fn synthetic_frame(seed: u64, density: f64) -> anyhow::Result<(Points, usize)> {
    super::validate::in_range("--density", density, f64::MIN_POSITIVE, 1.0)?;
    let cfg = SynthConfig {
        density,
        ..SynthConfig::with_seed(seed)
    };
    cfg.validate()?;
    let f = generate_frame(&cfg, 0);
    Ok((f.points, f.boxes.len()))
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let (text, name) = if a.tiny {
        (TINY, "models/spikingrtnh-tiny.toml")
    } else {
        (WIDE, "models/spikingrtnh-wide.toml")
    };
    let topo = Topology::from_toml(text, &format!("{name} (embedded)"))?;
    let opts = a.frame.options(false, false)?;
    a.frame.costs()?;
    let (points, objects) = synthetic_frame(a.seed, a.density)?;
    spikingrtnh::pipeline::check_memory(
        &topo,
        &a.frame.memory_use(&opts, points.len()),
        super::run::memory_limit(a.frame.max_memory),
    )?;
    let threads = opts.run.threads;
    let t0 = Instant::now();
    let calib = input::step_inputs(&topo.geometry, &points, 1, None, "demo frame")?.remove(0);
    let mut map = init::random_tensors(&topo, a.seed);
    init::calibrate(&topo, &mut map, &calib, threads)?;
    let plan = Plan::from_tensors(topo, &map)?;
    println!(
        "demo: synthetic radar frame ({} points at density {}, {} objects) and seeded weights (seed {}), calibrated in {:.2} s",
        points.len(),
        a.density,
        objects,
        a.seed,
        t0.elapsed().as_secs_f64()
    );
    let (res, report) = super::run::run_and_report(&plan, &points, &a.frame, &opts, "demo frame")?;
    super::run::finish(&plan, &res, &report, a.report.as_deref(), None)
}
