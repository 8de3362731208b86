//! `spikingrtnh init-weights`: seeded random weights with calibrated
//! BatchNorm statistics (the rule is in `model::init`).

use std::path::PathBuf;

use spikingrtnh::data::points::read_points;
use spikingrtnh::input;
use spikingrtnh::model::{init, topology::Topology, weights};

/// Arguments of `spikingrtnh init-weights`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model file (TOML).
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output checkpoint (safetensors).
    #[arg(long)]
    pub out: PathBuf,
    /// Density of the default calibration frame.
    #[arg(long, default_value_t = 0.01)]
    pub density: f64,
    /// Calibration frame (.npy); default: a seeded synthetic radar frame.
    #[arg(long)]
    pub points: Option<PathBuf>,
    #[arg(long)]
    pub threads: Option<usize>,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let topo = Topology::from_file(&a.model)?;
    let threads = super::validate::threads("--threads", a.threads)?;
    spikingrtnh::pipeline::check_memory(
        &topo,
        &spikingrtnh::pipeline::MemoryUse {
            engine: spikingrtnh::engine::EngineKind::Event,
            steps: 1,
            points: 0,
            workers: 1,
            deploy: false,
        },
        spikingrtnh::pipeline::default_memory_limit(),
    )?;
    let points = match &a.points {
        Some(p) => read_points(p)?,
        None => crate::cli::demo::synthetic_frame(a.seed, a.density)?.0,
    };
    let frame =
        input::step_inputs(&topo.geometry, &points, 1, None, "calibration frame")?.remove(0);
    let mut map = init::random_tensors(&topo, a.seed);
    init::calibrate(&topo, &mut map, &frame, threads)?;
    weights::save(&a.out, &topo, &map)?;
    println!(
        "wrote {} ({} tensors, seed {}, BatchNorm calibrated on {} voxels)",
        a.out.display(),
        map.len(),
        a.seed,
        frame.len()
    );
    Ok(())
}
