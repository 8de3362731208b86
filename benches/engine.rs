//! Criterion benches of the engines.
//!
//! * `event/wide/T1` and `event/wide/T3-bti0.8`: the event engine on a
//!   full-size wide frame (24 x 80 x 180 grid, a synthetic radar frame at 3%
//!   density: about 10k occupied voxels; seeded calibrated weights), all cores.
//! * `event/tiny/*` and `dense/tiny/T1`: the tiny model, event vs dense.
//! * `kernel/c{64,128,256}`: the accumulation kernel alone, one thread, on
//!   one kernel offset's weight block (`c` x `c`) and 180 postsynaptic
//!   sites with a quarter of their presynaptic channels spiking, one call
//!   per site (as the push delivery makes them).
//!
//! * `deploy/wide/T3-bti0.9/*`: on the same wide frame at T = 3 and r =
//!   0.9, `float` is the float event engine as `deploy` runs it (spike sets
//!   recorded for the fidelity), `frame` the whole deployment of the frame
//!   on Loihi 2 as the `deploy` command runs it (quantisation, mapping and
//!   the fixed-point chip run beside the float run, then the figures:
//!   `deploy::frame::deploy_frame`). Their ratio is the issue's "deploy at
//!   most 2x the float engine" without the process start and the
//!   checkpoint read, which both commands share. `setup` (quantisation,
//!   mapping, placement) and `chip` (the chip run alone, driven by the
//!   sources' spikes) time the frame's chip side in parts.
//!
//! Each bench's throughput is its synaptic events (ACs, counted by one run
//! before timing), so criterion prints synaptic events per second; the
//! share of the compute limit (ACs / (threads x f32 adds per cycle x clock),
//! with two vector adds a cycle: 32 f32 adds with AVX-512, 16 with AVX2, 8
//! otherwise) is printed beside it.
//!
//! Run: `cargo bench --bench engine` (medians are in target/criterion).

use std::time::Duration;

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use spikingrtnh::data::synth::{generate_frame, SynthConfig};
use spikingrtnh::engine::kernel::{self, Source};
use spikingrtnh::engine::{self, EngineKind, RunOptions};
use spikingrtnh::input;
use spikingrtnh::ledger::OpKind;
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

/// Clock of the first core in Hz (Linux), for the compute limit.
fn clock_hz() -> Option<f64> {
    let info = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    let line = info.lines().find(|l| l.starts_with("cpu MHz"))?;
    line.split(':')
        .nth(1)?
        .trim()
        .parse::<f64>()
        .ok()
        .map(|m| m * 1e6)
}

/// F32 adds per cycle and core at two vector adds a cycle, for the widest
/// vectors the engine's kernel uses on this CPU.
fn adds_per_cycle() -> f64 {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return 32.0;
        }
        if std::is_x86_feature_detected!("avx2") {
            return 16.0;
        }
    }
    8.0
}

/// Counts the ACs of one run, sets them as the group's throughput and
/// prints the compute limit they imply.
fn events(
    g: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    name: &str,
    run: impl Fn() -> engine::RunResult,
    threads: usize,
) {
    let ac = run().ledger.total().get(OpKind::SynapticAc);
    g.throughput(Throughput::Elements(ac.max(1)));
    if let Some(hz) = clock_hz() {
        let per = adds_per_cycle();
        let limit = ac as f64 / (threads as f64 * per * hz);
        eprintln!("{name}: {ac} synaptic ACs; compute limit {limit:.4} s on {threads} threads at {per} f32 adds per cycle (share = limit / time)");
    }
}

/// The kernel alone, one call per postsynaptic site.
fn kernels(c: &mut Criterion) {
    let mut g = c.benchmark_group("kernel");
    g.sample_size(20)
        .measurement_time(Duration::from_secs(3))
        .warm_up_time(Duration::from_millis(500));
    let gather = kernel::select();
    let mut seed = 11u64;
    let mut next = move || {
        seed = spikingrtnh::neuron::splitmix64(seed);
        seed
    };
    for ch in [64usize, 128, 256] {
        let sites = 180;
        let w: Vec<f32> = (0..ch * ch)
            .map(|_| (next() >> 40) as f32 / (1u64 << 24) as f32 - 0.5)
            .collect();
        let lists: Vec<Vec<u32>> = (0..sites)
            .map(|_| (0..ch as u32).filter(|_| next() % 4 == 0).collect())
            .collect();
        let ac: u64 = lists.iter().map(|l| (l.len() * ch) as u64).sum();
        g.throughput(Throughput::Elements(ac));
        let mut acc = vec![0f32; sites * ch];
        g.bench_function(format!("c{ch}"), |b| {
            b.iter(|| {
                for (r, l) in lists.iter().enumerate() {
                    let src = Source {
                        w: &w,
                        chans: l,
                        vals: None,
                    };
                    gather(&mut acc[r * ch..(r + 1) * ch], ch, &[src]);
                }
            })
        });
        std::hint::black_box(&acc);
    }
    g.finish();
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
        let run = || engine::run(&tiny.graph, &inputs, EngineKind::Event, opts).expect("run");
        events(&mut g, &format!("tiny/event/{label}"), run, threads);
        g.bench_function(format!("event/{label}"), |b| b.iter(run));
    }
    let inputs =
        input::step_inputs(&tiny.topology.geometry, &tiny_pts, 1, None, "bench").expect("inputs");
    let run = || engine::run(&tiny.graph, &inputs, EngineKind::Dense, opts).expect("run");
    events(&mut g, "tiny/dense/T1", run, threads);
    g.bench_function("dense/T1", |b| b.iter(run));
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
    for (label, steps, ratio) in [
        ("T1", 1, None),
        ("T3-bti0.8", 3, Some(0.8)),
        ("T3-bti0.9", 3, Some(0.9)),
    ] {
        let inputs = input::step_inputs(&wide.topology.geometry, &wide_pts, steps, ratio, "bench")
            .expect("inputs");
        let run = || engine::run(&wide.graph, &inputs, EngineKind::Event, opts).expect("run");
        events(&mut g, &format!("wide/event/{label}"), run, threads);
        g.bench_function(format!("event/{label}"), |b| b.iter(run));
    }
    g.finish();
}

/// The deployment of one wide frame beside the float run it is compared with.
fn deploy(c: &mut Criterion) {
    use spikingrtnh::deploy::frame::{deploy_frame, float_run, DeployConfig, Deployment};
    use spikingrtnh::deploy::hw::Hardware;
    use spikingrtnh::deploy::timing::TimingModel;
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let (wide, pts) = plan(
        include_str!("../models/spikingrtnh-wide.toml"),
        "wide",
        0.03,
    );
    let hw = Hardware::from_str_at(
        include_str!("../models/hw/loihi2.toml"),
        std::path::Path::new("models/hw/loihi2.toml"),
    )
    .expect("hardware file parses");
    let inputs =
        input::step_inputs(&wide.topology.geometry, &pts, 3, Some(0.9), "bench").expect("inputs");
    let g = &wide.graph;
    let mut grp = c.benchmark_group("deploy/wide/T3-bti0.9");
    grp.sample_size(10)
        .measurement_time(Duration::from_secs(40))
        .warm_up_time(Duration::from_secs(1));
    grp.bench_function("float", |b| {
        b.iter(|| float_run(g, &inputs, threads).expect("float run"))
    });
    let cfg = || DeployConfig::new(hw.clone(), TimingModel::Simple, threads);
    grp.bench_function("frame", |b| {
        b.iter(|| deploy_frame(g, cfg(), &inputs, threads).expect("deployment"))
    });
    // The frame's two chip-side parts alone, for comparing changes to them
    // without the float run's noise: the setup, and the chip run driven by
    // the sources' spikes (its state warmed and pooled, as `deploy` has it).
    grp.bench_function("setup", |b| {
        b.iter(|| Deployment::new(g, cfg()).expect("deployment"))
    });
    let dep = Deployment::new(g, cfg()).expect("deployment");
    dep.warm(g);
    let src = dep.source_spikes(g, &inputs, threads).expect("sources");
    grp.bench_function("chip", |b| {
        b.iter(|| dep.chip_run(g, inputs.len(), &src).expect("chip run"))
    });
    grp.finish();
}

criterion_group!(benches, kernels, bench, deploy);
criterion_main!(benches);
