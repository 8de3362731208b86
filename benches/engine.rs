//! Criterion benches of the engines.
//!
//! * `event/wide/T1` and `event/wide/T3-bti0.8`: the event engine on a
//!   full-size wide frame (24 x 80 x 180 grid, a synthetic radar frame at 3%
//!   density: about 10k occupied voxels; seeded calibrated weights), all cores.
//! * `event/tiny/*` and `dense/tiny/T1`: the tiny model, event vs dense.
//!
//! Run: `cargo bench --bench engine` (medians are in target/criterion).

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion};
use spikingrtnh::data::synth::{generate_frame, SynthConfig};
use spikingrtnh::engine::{self, EngineKind, RunOptions};
use spikingrtnh::input;
use spikingrtnh::model::{init, topology::Topology};
use spikingrtnh::pipeline::Plan;

fn plan(text: &str, name: &str, density: f64) -> (Plan, spikingrtnh::data::points::Points) {
    let topo = Topology::from_toml(text, name).expect("model file parses");
    let cfg = SynthConfig {
        density,
        ..SynthConfig::with_seed(7)
    };
    let points = generate_frame(&cfg, 0).points;
    let calib =
        input::step_inputs(&topo.geometry, &points, 1, None, "bench").expect("frame")[0].clone();
    let mut map = init::random_tensors(&topo, 7);
    init::calibrate(&topo, &mut map, &calib, 2).expect("calibration");
    (Plan::from_tensors(topo, &map).expect("plan"), points)
}

fn bench(c: &mut Criterion) {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let opts = RunOptions {
        threads,
        record_spikes: false,
        ..RunOptions::default()
    };
    let (tiny, tiny_pts) = plan(
        include_str!("../models/spikingrtnh-tiny.toml"),
        "tiny",
        0.01,
    );
    let mut g = c.benchmark_group("tiny");
    for (label, steps, ratio) in [("T1", 1, None), ("T3-bti0.8", 3, Some(0.8))] {
        let inputs = input::step_inputs(&tiny.topology.geometry, &tiny_pts, steps, ratio, "bench")
            .expect("inputs");
        g.bench_function(format!("event/{label}"), |b| {
            b.iter(|| engine::run(&tiny.graph, &inputs, EngineKind::Event, opts).expect("run"))
        });
    }
    let inputs =
        input::step_inputs(&tiny.topology.geometry, &tiny_pts, 1, None, "bench").expect("inputs");
    g.bench_function("dense/T1", |b| {
        b.iter(|| engine::run(&tiny.graph, &inputs, EngineKind::Dense, opts).expect("run"))
    });
    g.finish();

    let (wide, wide_pts) = plan(
        include_str!("../models/spikingrtnh-wide.toml"),
        "wide",
        0.03,
    );
    let mut g = c.benchmark_group("wide");
    g.sample_size(10)
        .measurement_time(Duration::from_secs(30))
        .warm_up_time(Duration::from_secs(1));
    for (label, steps, ratio) in [("T1", 1, None), ("T3-bti0.8", 3, Some(0.8))] {
        let inputs = input::step_inputs(&wide.topology.geometry, &wide_pts, steps, ratio, "bench")
            .expect("inputs");
        g.bench_function(format!("event/{label}"), |b| {
            b.iter(|| engine::run(&wide.graph, &inputs, EngineKind::Event, opts).expect("run"))
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
