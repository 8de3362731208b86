//! `spikingrtnh demo`: needs nothing. A seeded synthetic frame and seeded,
//! calibrated weights for the embedded wide model, run through the event
//! engine, and the per-layer table.

use std::time::Instant;

use spikingrtnh::data::points::Points;
use spikingrtnh::input;
use spikingrtnh::model::{init, topology::Topology};
use spikingrtnh::pipeline::Plan;
use spikingrtnh::report::Report;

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
    /// Use the tiny model instead of the wide one.
    #[arg(long)]
    pub tiny: bool,
    #[command(flatten)]
    pub frame: FrameArgs,
    /// Write the JSON report here.
    #[arg(long)]
    pub report: Option<std::path::PathBuf>,
}

/// A seeded synthetic frame for a model (about 10k occupied voxels on the
/// wide grid).
pub fn synthetic_frame(topo: &Topology, seed: u64) -> Points {
    input::simple::blob_points(&topo.geometry, 11_000, 8, seed)
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let (text, name) = if a.tiny { (TINY, "models/spikingrtnh-tiny.toml") } else { (WIDE, "models/spikingrtnh-wide.toml") };
    let topo = Topology::from_toml(text, &format!("{name} (embedded)"))?;
    let points = synthetic_frame(&topo, a.seed);
    let threads = a.frame.threads();
    let t0 = Instant::now();
    let calib = input::step_inputs(&topo.geometry, &points, 1, None, "demo frame")?.remove(0);
    let mut map = init::random_tensors(&topo, a.seed);
    init::calibrate(&topo, &mut map, &calib, threads)?;
    let plan = Plan::from_tensors(topo, &map)?;
    println!(
        "demo: seeded frame ({} points) and seeded weights (seed {}), calibrated in {:.2} s",
        points.len(),
        a.seed,
        t0.elapsed().as_secs_f64()
    );
    let opts = a.frame.options(false);
    let costs = a.frame.costs()?;
    let start = Instant::now();
    let res = plan.run_points(&points, &opts, "demo frame")?;
    let wall = start.elapsed().as_secs_f64();
    let mut report = Report::new(&plan.graph, &res, &costs, opts.engine, opts.ratio, threads, wall);
    report.detections = plan.decoder()?.decode(&res.head)?;
    print!("{}", report.table());
    super::run::finish(&plan, &res, &report, a.report.as_deref(), None)
}
