//! Differential tests: the event engine against the dense reference on
//! random small topologies, random weights (with bias-driven firing) and
//! random frames. Both engines promise the same spikes, bit-identical head
//! outputs and the same synaptic counts, on any thread count.

use proptest::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use spikingrtnh::data::points::Points;
use spikingrtnh::engine::{self, EngineKind, Readout, RunOptions, RunResult};
use spikingrtnh::graph::{PopId, SynapticGraph};
use spikingrtnh::input::{self, VoxelFrame};
use spikingrtnh::ledger::energy::CostTable;
use spikingrtnh::ledger::OpKind;
use spikingrtnh::model::init;
use spikingrtnh::model::network::Network;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::model::weights::TensorMap;

/// One random case: a topology, its weights and a frame.
#[derive(Debug, Clone)]
struct Case {
    /// Input grid Z, Y, X (voxel size 1 m).
    grid: [usize; 3],
    input_dim: usize,
    /// (channels, kernel, stride, padding) of the two conv3d layers.
    c0: (usize, usize, usize, usize),
    c1: (usize, usize, usize, usize),
    bev_ch: usize,
    /// (channels, kernel, stride, padding) of the transposed conv.
    ct: (usize, usize, usize, usize),
    /// (channels, kernel) of the conv2d beside it (stride 1, same grid).
    c2d: (usize, usize),
    /// 0: concat [ct, c2d]; 1: [c2d, ct]; 2: [bev, ct] when the grids match;
    /// 3: [ct, ct] (one source feeding two slices).
    concat: u8,
    rotations: usize,
    head_kernel: usize,
    reset_subtract: bool,
    init_uniform: bool,
    init_high: f32,
    init_seed: u64,
    decay: f32,
    threshold: f32,
    steps: usize,
    ratio: Option<f64>,
    weight_seed: u64,
    points: usize,
    point_seed: u64,
}

fn conv_out(n: usize, k: usize, s: usize, p: usize) -> usize {
    (n + 2 * p - k) / s + 1
}

/// Clamps a conv so that it applies to an axis of length `n` (n + 2p >= k).
fn fit_conv(n: usize, k: usize, p: usize) -> usize {
    k.min(n + 2 * p).max(1)
}

/// Grids the generator expects, and the fixed-up layer parameters.
struct Plan {
    toml: String,
}

/// One `[[layer]]` table of `op` reading `input`, with the given integer
/// settings and the weight `w.<name>`; with `bn`, BatchNorm `bn.<name>` and
/// the model's neuron, else a readout with no activation.
fn layer_toml(name: &str, op: &str, input: &str, ints: &[(&str, usize)], bn: bool) -> String {
    let mut s = format!("[[layer]]\nname = \"{name}\"\nop = \"{op}\"\ninput = \"{input}\"\n");
    for (key, v) in ints {
        s.push_str(&format!("{key} = {v}\n"));
    }
    s.push_str(&format!("weight = \"w.{name}\"\n"));
    s.push_str(&if bn {
        format!("bn = \"bn.{name}\"\n\n")
    } else {
        "activation = \"none\"\n\n".to_string()
    });
    s
}

fn build_toml(c: &Case) -> Plan {
    let [z, y, x] = c.grid;
    let (ch0, k0, s0, p0) = c.c0;
    // A conv3d kernel is cubic: fit it to the smallest axis.
    let k0 = fit_conv(z.min(y).min(x), k0, p0);
    let g0 = [
        conv_out(z, k0, s0, p0),
        conv_out(y, k0, s0, p0),
        conv_out(x, k0, s0, p0),
    ];
    let (ch1, k1, s1, p1) = c.c1;
    let k1 = fit_conv(g0[0].min(g0[1]).min(g0[2]), k1, p1);
    let g1 = [
        conv_out(g0[0], k1, s1, p1),
        conv_out(g0[1], k1, s1, p1),
        conv_out(g0[2], k1, s1, p1),
    ];
    let (cht, kt, st, mut pt) = c.ct;
    // Transposed: out = (n - 1) s + k - 2p must be positive on both axes.
    let tout = |n: usize, p: usize| ((n - 1) * st + kt) as i64 - 2 * p as i64;
    if tout(g1[1], pt) <= 0 || tout(g1[2], pt) <= 0 {
        pt = 0;
    }
    let gt = [tout(g1[1], pt) as usize, tout(g1[2], pt) as usize];
    let (chc, kc) = c.c2d;
    let kc = if kc >= 2 { 3 } else { 1 };
    let pc = (kc - 1) / 2;
    let same = gt == [g1[1], g1[2]];
    let concat = match c.concat {
        0 => r#"["ct", "c2d"]"#,
        1 => r#"["c2d", "ct"]"#,
        3 => r#"["ct", "ct"]"#,
        _ if same => r#"["bev", "ct"]"#,
        _ => r#"["ct", "c2d"]"#,
    };
    let per_cell = c.rotations;
    let hk = c.head_kernel;
    let hp = (hk - 1) / 2;
    let rotations = if c.rotations == 1 {
        "[0.0]"
    } else {
        "[0.0, 1.57]"
    };
    let reset = if c.reset_subtract { "subtract" } else { "zero" };
    let init = if c.init_uniform { "uniform" } else { "zero" };
    let conv = |ch: usize, k: usize, s: usize, p: usize| {
        [
            ("out_channels", ch),
            ("kernel", k),
            ("stride", s),
            ("padding", p),
        ]
    };
    let mut layers = [
        layer_toml("c0", "conv3d", "voxels", &conv(ch0, k0, s0, p0), true),
        layer_toml("c1", "conv3d", "c0", &conv(ch1, k1, s1, p1), true),
        layer_toml("bev", "to_bev", "c1", &[("out_channels", c.bev_ch)], true),
        layer_toml(
            "ct",
            "conv_transpose2d",
            "bev",
            &conv(cht, kt, st, pt),
            true,
        ),
        layer_toml(
            "c2d",
            "conv2d",
            "ct",
            &[("out_channels", chc), ("kernel", kc), ("padding", pc)],
            true,
        ),
        format!("[[layer]]\nname = \"cat\"\nop = \"concat\"\ninputs = {concat}\n"),
    ]
    .concat();
    // The three readouts (no BN, no activation): per anchor 1 score, 7 box
    // values and 2 direction logits.
    for (name, per_anchor) in [("cls", 1), ("box", 7), ("dir", 2)] {
        let fields = [
            ("out_channels", per_cell * per_anchor),
            ("kernel", hk),
            ("padding", hp),
        ];
        layers.push_str(&layer_toml(name, "conv2d", "cat", &fields, false));
    }
    let toml = format!(
        r#"name = "random-case"
bn_eps = 1e-5

[geometry]
roi_x = [0.0, {x}.0]
roi_y = [0.0, {y}.0]
roi_z = [0.0, {z}.0]
voxel_size = 1.0
input_dim = {input_dim}

[neuron]
activation = "lif"
decay = {decay:?}
threshold = {threshold:?}
reset = "{reset}"
init = "{init}"
init_high = {init_high:?}
init_seed = {init_seed}

{layers}
{head}"#,
        head = crate::common::sedan_head(rotations),
        input_dim = c.input_dim,
        decay = c.decay,
        threshold = c.threshold,
        init_high = c.init_high,
        init_seed = c.init_seed,
    );
    Plan { toml }
}

/// Random tensors, then BatchNorm statistics perturbed so that some channels
/// have a large positive folded bias: never-stimulated neurons then fire on
/// the shared background trajectory.
fn tensors(t: &Topology, seed: u64) -> TensorMap {
    let mut map = init::random_tensors(t, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xabcd);
    for l in &t.nodes[1..] {
        let Some(bn) = &l.bn else { continue };
        let c = l.out_channels;
        for (part, lo, hi) in [
            ("weight", 0.5f32, 2.0f32),
            ("bias", -0.6, 0.9),
            ("running_mean", -0.2, 0.2),
            ("running_var", 0.05, 1.0),
        ] {
            let v = &mut map
                .get_mut(&format!("{bn}.{part}"))
                .expect("bn tensor")
                .data;
            for x in v.iter_mut().take(c) {
                *x = rng.gen_range(lo..hi);
            }
        }
    }
    // Readout biases (no BN): random too, so the head sums are not trivial.
    for name in ["w.box.bias", "w.dir.bias"] {
        for x in &mut map.get_mut(name).expect("readout bias").data {
            *x = rng.gen_range(-1.0f32..1.0);
        }
    }
    map
}

fn frame(c: &Case, geom: &spikingrtnh::model::topology::Geometry) -> Points {
    let mut rng = ChaCha8Rng::seed_from_u64(c.point_seed);
    let [z, y, x] = c.grid;
    let mut data = Vec::new();
    for _ in 0..c.points {
        data.push(rng.gen_range(0.01..x as f32 - 0.01));
        data.push(rng.gen_range(0.01..y as f32 - 0.01));
        data.push(rng.gen_range(0.01..z as f32 - 0.01));
        data.push(rng.gen_range(0.0..3.0f32));
        if geom.input_dim == 5 {
            data.push(rng.gen_range(-2.0..2.0f32));
        }
    }
    Points {
        cols: geom.input_dim,
        data,
    }
}

struct Built {
    graph: SynapticGraph,
    inputs: Vec<VoxelFrame>,
}

impl Built {
    /// The same inputs through another graph.
    fn with_graph(&self, graph: SynapticGraph) -> Built {
        Built {
            graph,
            inputs: self.inputs.clone(),
        }
    }
}

fn build(c: &Case) -> Built {
    let plan = build_toml(c);
    let topo = Topology::from_toml(&plan.toml, "random-case.toml")
        .unwrap_or_else(|e| panic!("generated model does not parse: {e}\n{}", plan.toml));
    let map = tensors(&topo, c.weight_seed);
    let pts = frame(c, &topo.geometry);
    let inputs = input::step_inputs(&topo.geometry, &pts, c.steps, c.ratio, "random frame")
        .expect("valid frame");
    let net = Network::new(topo, &map).expect("weights bind");
    let graph = SynapticGraph::compile(&net).expect("graph compiles");
    Built { graph, inputs }
}

fn run(b: &Built, kind: EngineKind, threads: usize) -> RunResult {
    engine::run(
        &b.graph,
        &b.inputs,
        kind,
        RunOptions {
            threads,
            record_spikes: true,
            record_spike_sets: true,
            ..RunOptions::default()
        },
    )
    .expect("run")
}

fn head_bits(r: &RunResult) -> Vec<(String, Vec<u32>)> {
    r.head
        .maps
        .iter()
        .map(|m| (m.name.clone(), m.data.iter().map(|v| v.to_bits()).collect()))
        .collect()
}

/// Every shipped cost table (`models/energy-*.toml`).
fn cost_tables() -> Vec<(String, CostTable)> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("models");
    let mut out: Vec<(String, CostTable)> = std::fs::read_dir(&dir)
        .expect("models directory")
        .filter_map(|e| {
            let path = e.ok()?.path();
            let name = path.file_name()?.to_str()?.to_string();
            (name.starts_with("energy-") && name.ends_with(".toml")).then(|| {
                let table = CostTable::from_file(&path).expect("shipped cost table loads");
                (name, table)
            })
        })
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    assert!(out.len() >= 2, "expected the shipped cost tables");
    out
}

/// Event vs dense: spikes, head bits, EVERY ledger field per layer and per
/// step, the energy under every shipped cost table (bit for bit), and the
/// update identity (with + without input + idle = the layer's neurons).
fn check_event_vs_dense(ev: &RunResult, de: &RunResult) -> Result<(), TestCaseError> {
    prop_assert_eq!(
        ev.spikes.as_ref(),
        de.spikes.as_ref(),
        "spike records differ"
    );
    prop_assert_eq!(&ev.spike_sets, &de.spike_sets, "spike sets differ");
    // Each set holds exactly its step's list.
    if let (Some(sets), Some(rec)) = (&ev.spike_sets, &ev.spikes) {
        for (p, (sp, lp)) in sets.iter().zip(&rec.per_pop).enumerate() {
            for (t, (s, l)) in sp.iter().zip(lp).enumerate() {
                prop_assert_eq!(&s.to_packed(), l, "population {} step {}", p, t);
                prop_assert_eq!(s.len(), l.len() as u64);
            }
        }
    }
    prop_assert_eq!(head_bits(ev), head_bits(de), "head outputs differ in bits");
    prop_assert_eq!(&ev.voxels_per_step, &de.voxels_per_step);
    prop_assert_eq!(ev.ledger.layers.len(), de.ledger.layers.len());
    for (le, ld) in ev.ledger.layers.iter().zip(&de.ledger.layers) {
        prop_assert_eq!(&le.name, &ld.name);
        prop_assert_eq!(le.neurons, ld.neurons);
        for (t, (ce, cd)) in le.per_step.iter().zip(&ld.per_step).enumerate() {
            for k in OpKind::ALL {
                prop_assert_eq!(
                    ce.get(k),
                    cd.get(k),
                    "layer {} step {} {:?}",
                    le.name,
                    t + 1,
                    k
                );
            }
            let computed = ce.neuron_updates() + ce.get(OpKind::IdleNeurons);
            if le.name != "voxels" && computed > 0 {
                prop_assert_eq!(
                    computed,
                    le.neurons,
                    "layer {} step {} update identity",
                    le.name,
                    t + 1
                );
            }
        }
    }
    for (name, table) in cost_tables() {
        for t in 0..ev.ledger.layers[0].per_step.len() {
            let (je, jd) = (
                table.joules(&ev.ledger.step_total(t)),
                table.joules(&de.ledger.step_total(t)),
            );
            prop_assert_eq!(
                je.to_bits(),
                jd.to_bits(),
                "{} step {}: {} J vs {} J",
                name,
                t + 1,
                je,
                jd
            );
        }
    }
    Ok(())
}

fn check_same(a: &RunResult, b: &RunResult, what: &str) -> Result<(), TestCaseError> {
    prop_assert_eq!(
        a.spikes.as_ref(),
        b.spikes.as_ref(),
        "{}: spikes differ",
        what
    );
    prop_assert_eq!(head_bits(a), head_bits(b), "{}: head bits differ", what);
    prop_assert_eq!(&a.ledger, &b.ledger, "{}: ledgers differ", what);
    Ok(())
}

fn run_case(c: &Case) -> Result<(), TestCaseError> {
    let b = build(c);
    let dense = run(&b, EngineKind::Dense, 1);
    let ev1 = run(&b, EngineKind::Event, 1);
    check_event_vs_dense(&ev1, &dense)?;
    for threads in [2, 3] {
        let ev = run(&b, EngineKind::Event, threads);
        check_same(&ev1, &ev, &format!("event threads 1 vs {threads}"))?;
    }
    check_same(&ev1, &run(&b, EngineKind::Event, 1), "event run twice")?;
    check_same(
        &dense,
        &run(&b, EngineKind::Dense, 2),
        "dense threads 1 vs 2",
    )?;
    // Recording spikes must not change what is computed.
    let quiet = engine::run(
        &b.graph,
        &b.inputs,
        EngineKind::Event,
        RunOptions::default(),
    )
    .expect("run");
    prop_assert!(quiet.spikes.is_none());
    prop_assert_eq!(head_bits(&quiet), head_bits(&ev1));
    prop_assert_eq!(&quiet.ledger, &ev1.ledger);
    Ok(())
}

/// Mostly 1-6 channels; sometimes 15-20 so the 16-lane kernel blocks run.
fn conv_params(max_ch: usize) -> impl Strategy<Value = (usize, usize, usize, usize)> {
    (
        prop_oneof![3 => 1..=max_ch, 1 => 15usize..=20],
        1usize..=3,
        1usize..=2,
        0usize..=1,
    )
}

prop_compose! {
    fn case()(
        grid in (1usize..4, 2usize..10, 2usize..10),
        input_dim in prop_oneof![3 => Just(4usize), 1 => Just(5usize)],
        c0 in conv_params(6),
        c1 in conv_params(6),
        bev_ch in 1usize..=6,
        ct in conv_params(6),
        c2d in (1usize..=6, 1usize..=3),
        concat in 0u8..4,
        rotations in 1usize..=2,
        head_kernel in prop_oneof![Just(1usize), Just(3usize)],
        reset_subtract in any::<bool>(),
        init_uniform in any::<bool>(),
        init_high in prop_oneof![Just(0.5f32), Just(0.9f32)],
        init_seed in 0u64..1000,
        lif in prop_oneof![Just((0.25f32, 0.5f32)), Just((0.5f32, 0.3f32))],
        steps in 1usize..=3,
        ratio in prop_oneof![Just(None), Just(Some(0.8f64)), Just(Some(0.5f64))],
        weight_seed in any::<u64>(),
        points in 0usize..60,
        point_seed in any::<u64>(),
    ) -> Case {
        Case {
            grid: [grid.0, grid.1, grid.2],
            input_dim,
            c0,
            c1,
            bev_ch,
            ct,
            c2d,
            concat,
            rotations,
            head_kernel,
            reset_subtract,
            init_uniform,
            init_high,
            init_seed,
            decay: lif.0,
            threshold: lif.1,
            steps,
            ratio,
            weight_seed,
            points,
            point_seed,
        }
    }
}

proptest! {
    // 48 cases by default; PROPTEST_CASES=n for a longer hunt.
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(48),
        ..ProptestConfig::default()
    })]

    #[test]
    fn event_engine_equals_dense_reference(c in case()) {
        run_case(&c)?;
    }
}

/// A fixed case with a bias-only channel that fires from step 1: the shared
/// background trajectory must emit real spikes with real fan-out.
fn background_case(reset_subtract: bool, init_uniform: bool) -> Case {
    Case {
        grid: [2, 9, 9],
        input_dim: 4,
        c0: (3, 3, 1, 1),
        c1: (4, 3, 2, 1),
        bev_ch: 3,
        ct: (3, 3, 2, 1),
        c2d: (2, 3),
        concat: 1,
        rotations: 2,
        head_kernel: 1,
        reset_subtract,
        init_uniform,
        init_high: 0.5,
        init_seed: 7,
        decay: 0.25,
        threshold: 0.5,
        steps: 3,
        ratio: Some(0.8),
        weight_seed: 11,
        points: 2,
        point_seed: 5,
    }
}

#[test]
fn background_trajectory_fires_and_matches_dense() {
    for reset in [false, true] {
        for uniform in [false, true] {
            let c = background_case(reset, uniform);
            let plan = build_toml(&c);
            let topo = Topology::from_toml(&plan.toml, "bg.toml").unwrap();
            let mut map = tensors(&topo, c.weight_seed);
            // Channel 0 of c0: folded bias = beta = 0.7 (mean = conv bias, gamma
            // / sqrt(var + eps) = 1): never-stimulated neurons fire at step 1.
            let b0 = map["w.c0.bias"].data[0];
            map.get_mut("bn.c0.running_mean").unwrap().data[0] = b0;
            map.get_mut("bn.c0.running_var").unwrap().data[0] = 1.0 - 1e-5;
            map.get_mut("bn.c0.weight").unwrap().data[0] = 1.0;
            map.get_mut("bn.c0.bias").unwrap().data[0] = 0.7;
            let pts = frame(&c, &topo.geometry);
            let inputs = input::step_inputs(&topo.geometry, &pts, c.steps, c.ratio, "bg").unwrap();
            let net = Network::new(topo, &map).unwrap();
            let graph = SynapticGraph::compile(&net).unwrap();
            let b = Built { graph, inputs };
            let ev = run(&b, EngineKind::Event, 2);
            let de = run(&b, EngineKind::Dense, 1);
            check_event_vs_dense(&ev, &de).unwrap();
            // Every never-stimulated site of c0 fires on channel 0 at step 1
            // (folded bias 0.7 > 0.5 whatever u0 in [0, 0.5) is).
            let p = b.graph.pop("c0").unwrap();
            let pop = &b.graph.pops[p];
            let counts = ev.ledger.layers[p].per_step[0];
            let stimulated = counts.get(OpKind::UpdatesWithInput) / pop.channels as u64;
            let unstimulated = pop.grid.sites() as u64 - stimulated;
            assert!(
                unstimulated > 0,
                "the case must leave some c0 sites without input"
            );
            if !uniform {
                assert_eq!(
                    counts.get(OpKind::IdleNeurons),
                    unstimulated * pop.channels as u64
                );
            }
            let rec = ev.spikes.as_ref().unwrap();
            let ch0 = rec.per_pop[p.index()][0]
                .iter()
                .filter(|&&s| engine::unpack(s).1 == 0)
                .count() as u64;
            assert!(ch0 >= unstimulated, "reset {reset} uniform {uniform}: {ch0} channel-0 spikes < {unstimulated} idle sites");
            // The background spikes reach c1: it receives more than the stimulated sites emit.
            let c1 = b.graph.pop("c1").unwrap();
            assert!(ev.ledger.layers[c1].per_step[0].get(OpKind::SpikesIn) >= ch0);
        }
    }
}

/// Regression guard for the thread split: a grid with more rows than
/// 4 x threads, so several chunks per worker and partial z-ranges.
#[test]
fn many_rows_thread_split_is_exact() {
    let mut c = background_case(false, false);
    c.grid = [3, 9, 9];
    c.c0 = (2, 3, 1, 1);
    c.c1 = (3, 1, 1, 1);
    c.points = 50;
    let b = build(&c);
    let ev1 = run(&b, EngineKind::Event, 1);
    let de = run(&b, EngineKind::Dense, 3);
    check_event_vs_dense(&ev1, &de).unwrap();
    for th in [2, 3, 5] {
        check_same(&ev1, &run(&b, EngineKind::Event, th), "threads").unwrap();
    }
}

const TINY: &str = include_str!("../../models/spikingrtnh-tiny.toml");

/// Seeded weights for `topo`, calibrated on a fixed frame of blobs.
fn calibrated(topo: &Topology, seed: u64, threads: usize) -> TensorMap {
    let calib = input::simple::blob_points(&topo.geometry, 3000, 3, 1);
    let cal = input::step_inputs(&topo.geometry, &calib, 1, None, "calib")
        .unwrap()
        .remove(0);
    let mut map = init::random_tensors(topo, seed);
    init::calibrate(topo, &mut map, &cal, threads).unwrap();
    map
}

/// The real (tiny) model with calibrated weights: large enough (38,400 sites)
/// for the event engine's parallel LIF update and many delivery chunks.
#[test]
fn tiny_model_event_equals_dense_on_any_thread_count() {
    let base = Topology::from_toml(TINY, "spikingrtnh-tiny.toml").unwrap();
    let mut map = calibrated(&base, 8, 2);
    // Some bias-driven channels (folded bias = beta when mean = conv bias).
    for (n, t) in map.iter_mut() {
        if n.ends_with(".bn1.bias") {
            t.data[0] = 0.7;
        }
    }
    let pts = input::simple::blob_points(&base.geometry, 2500, 4, 2);
    for (reset, init) in [("zero", "uniform"), ("subtract", "zero")] {
        let text = TINY
            .replace("reset = \"zero\"", &format!("reset = \"{reset}\""))
            .replace("init = \"zero\"", &format!("init = \"{init}\""));
        let topo = Topology::from_toml(&text, "tiny-variant.toml").unwrap();
        assert_eq!(format!("{:?}", topo.lif.reset).to_lowercase(), reset);
        let inputs = input::step_inputs(&topo.geometry, &pts, 2, Some(0.8), "frame").unwrap();
        let graph = SynapticGraph::compile(&Network::new(topo, &map).unwrap()).unwrap();
        let b = Built { graph, inputs };
        let de = run(&b, EngineKind::Dense, 2);
        let ev = run(&b, EngineKind::Event, 1);
        check_event_vs_dense(&ev, &de).unwrap();
        let spikes = ev.ledger.total().get(OpKind::SpikesOut);
        assert!(
            spikes > 10_000,
            "{reset}/{init}: too few spikes ({spikes}) to test anything"
        );
        for th in [2, 3] {
            check_same(
                &ev,
                &run(&b, EngineKind::Event, th),
                &format!("{reset}/{init} threads {th}"),
            )
            .unwrap();
        }
    }
}

/// The event engine reuses its state between runs of one graph on a thread.
/// A run after other frames (more steps, other voxels, more tracked sites)
/// must equal a run on a fresh thread, for both initialisations.
#[test]
fn state_reused_after_other_frames_gives_fresh_results() {
    for init in ["zero", "uniform"] {
        let text = TINY.replace("init = \"zero\"", &format!("init = \"{init}\""));
        let topo = Topology::from_toml(&text, "tiny-variant.toml").unwrap();
        let map = calibrated(&topo, 5, 1);
        let graph = SynapticGraph::compile(&Network::new(topo.clone(), &map).unwrap()).unwrap();
        let frame = |seed: u64, n: usize, steps: usize| {
            let pts = input::simple::blob_points(&topo.geometry, n, 4, seed);
            input::step_inputs(&topo.geometry, &pts, steps, Some(0.8), "frame").unwrap()
        };
        let big = Built {
            graph: graph.clone(),
            inputs: frame(3, 4000, 3),
        };
        let small = Built {
            graph: graph.clone(),
            inputs: frame(4, 800, 2),
        };
        let fresh = std::thread::scope(|s| {
            s.spawn(|| run(&small, EngineKind::Event, 2))
                .join()
                .unwrap()
        });
        let _ = run(&big, EngineKind::Event, 2);
        let reused = run(&small, EngineKind::Event, 2);
        check_same(&fresh, &reused, &format!("{init}: reused state")).unwrap();
        let de = run(&small, EngineKind::Dense, 2);
        check_event_vs_dense(&reused, &de).unwrap();
    }
}

fn run_readout(b: &Built, kind: EngineKind, readout: Readout) -> RunResult {
    engine::run(
        &b.graph,
        &b.inputs,
        kind,
        RunOptions {
            threads: 2,
            record_spikes: true,
            readout,
            ..RunOptions::default()
        },
    )
    .expect("run")
}

/// `Readout::Last` evaluates the head at the last step only: the upstream
/// spikes and counts are those of the mean readout, the readout layers do no
/// work before the last step, both engines agree bit for bit, and the head
/// equals T * mean_T - (T - 1) * mean_(T-1) up to f32 rounding.
#[test]
fn last_step_readout_skips_earlier_head_work_and_matches_dense() {
    for (reset, uniform) in [(false, false), (true, true)] {
        let mut c = background_case(reset, uniform);
        c.points = 12;
        let b = build(&c);
        let steps = c.steps;
        let mean = run_readout(&b, EngineKind::Event, Readout::Mean);
        let ev = run_readout(&b, EngineKind::Event, Readout::Last);
        let de = run_readout(&b, EngineKind::Dense, Readout::Last);
        assert_eq!(ev.spikes, de.spikes);
        assert_eq!(ev.spikes, mean.spikes, "the readout must not change spikes");
        assert_eq!(head_bits(&ev), head_bits(&de), "event vs dense head bits");
        // The last-step readout derived from a mean-readout run is the Last
        // run, bit for bit and count for count, on both engines.
        for (kind, last) in [(EngineKind::Event, &ev), (EngineKind::Dense, &de)] {
            let derived = run_readout(&b, kind, Readout::Mean).last_step_readout(&b.graph);
            assert_eq!(
                head_bits(&derived),
                head_bits(last),
                "{kind:?} derived head"
            );
            assert_eq!(&derived.ledger, &last.ledger, "{kind:?} derived ledger");
            assert_eq!(derived.spikes, last.spikes);
        }
        let readouts = b.graph.readouts();
        for (p, (l_last, l_mean)) in ev.ledger.layers.iter().zip(&mean.ledger.layers).enumerate() {
            if !readouts.contains(&PopId::new(p)) {
                assert_eq!(l_last, l_mean, "layer {} counts changed", l_last.name);
                continue;
            }
            for t in 0..steps - 1 {
                assert_eq!(
                    l_last.per_step[t],
                    Default::default(),
                    "readout {} did work at step {}",
                    l_last.name,
                    t + 1
                );
            }
            assert_eq!(l_last.per_step[steps - 1], l_mean.per_step[steps - 1]);
            assert_eq!(
                l_last.per_step[steps - 1],
                de.ledger.layers[p].per_step[steps - 1],
                "dense readout counts at the last step"
            );
        }
        // The mean over the first T - 1 steps: the same frame, one step fewer.
        let shorter = Built {
            graph: b.graph.clone(),
            inputs: b.inputs[..steps - 1].to_vec(),
        };
        let mean_short = run_readout(&shorter, EngineKind::Event, Readout::Mean);
        let mut checked = 0;
        for ((m_last, m_t), m_s) in ev
            .head
            .maps
            .iter()
            .zip(&mean.head.maps)
            .zip(&mean_short.head.maps)
        {
            for ((&l, &a), &s) in m_last.data.iter().zip(&m_t.data).zip(&m_s.data) {
                let want = steps as f32 * a - (steps - 1) as f32 * s;
                assert!(
                    (l - want).abs() <= 1e-4 * (1.0 + l.abs()),
                    "{}: last {l} vs {want}",
                    m_last.name
                );
                checked += 1;
            }
        }
        assert!(checked > 0);
        // At T = 1 both readouts are the same head, bit for bit.
        let one = Built {
            graph: b.graph.clone(),
            inputs: b.inputs[..1].to_vec(),
        };
        assert_eq!(
            head_bits(&run_readout(&one, EngineKind::Event, Readout::Last)),
            head_bits(&run_readout(&one, EngineKind::Event, Readout::Mean))
        );
    }
}

/// Synaptic delays: with one step per projection (Lava's layers), a
/// layer's batch of step t arrives at step t + 1 downstream, so the
/// scheduler holds batches of several steps at once; with mixed
/// per-projection delays, both engines still agree bit for bit, on any
/// thread count.
#[test]
fn synaptic_delays_shift_arrivals_and_event_equals_dense() {
    use spikingrtnh::graph::Delays;
    for (reset, uniform) in [(false, false), (true, true), (false, true)] {
        let mut c = background_case(reset, uniform);
        c.points = 30;
        c.steps = 3;
        let b0 = build(&c);
        let mut graph = b0.graph.clone();
        graph.set_delays(Delays::PerLayer);
        assert_eq!(graph.max_delay(), 1);
        let b = b0.with_graph(graph);
        let ev = run(&b, EngineKind::Event, 1);
        let de = run(&b, EngineKind::Dense, 2);
        check_event_vs_dense(&ev, &de).unwrap();
        for th in [2, 3] {
            check_same(&ev, &run(&b, EngineKind::Event, th), "delays threads").unwrap();
        }
        // c1 has one projection (from c0): its input at step t + 1 is c0's
        // output of step t, and nothing arrives at step 1.
        let (p0, p1) = (b.graph.pop("c0").unwrap(), b.graph.pop("c1").unwrap());
        let l = &ev.ledger.layers;
        assert_eq!(l[p1].per_step[0].get(OpKind::SpikesIn), 0);
        for t in 0..c.steps - 1 {
            assert_eq!(
                l[p1].per_step[t + 1].get(OpKind::SpikesIn),
                l[p0].per_step[t].get(OpKind::SpikesOut)
            );
        }
        assert!(l[p0].per_step[0].get(OpKind::SpikesOut) > 0, "c0 must fire");
        // The voxels too arrive one step late: c0 does no synaptic work at step 1.
        assert_eq!(l[p0].per_step[0].get(OpKind::Mac), 0);
        assert!(l[p0].per_step[1].get(OpKind::Mac) > 0);
        // Mixed delays per projection (0, 1 or 2), including concat slices.
        let mut graph = b0.graph.clone();
        for (j, p) in graph.projs.iter_mut().enumerate() {
            p.delay = (j * 7 + 3) % 3;
        }
        let b = b0.with_graph(graph);
        let ev = run(&b, EngineKind::Event, 2);
        let de = run(&b, EngineKind::Dense, 1);
        check_event_vs_dense(&ev, &de).unwrap();
        check_same(&ev, &run(&b, EngineKind::Event, 1), "mixed delays threads").unwrap();
        // Readout::Last with delays: both engines agree too.
        let ev = run_readout(&b, EngineKind::Event, Readout::Last);
        let de = run_readout(&b, EngineKind::Dense, Readout::Last);
        check_event_vs_dense(&ev, &de).unwrap();
    }
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(16),
        ..ProptestConfig::default()
    })]

    /// Random cases with random per-projection delays.
    #[test]
    fn event_equals_dense_with_random_delays(c in case(), seed in any::<u64>()) {
        let b0 = build(&c);
        let mut graph = b0.graph.clone();
        for (j, p) in graph.projs.iter_mut().enumerate() {
            p.delay = (spikingrtnh::neuron::splitmix64(seed ^ j as u64) % 3) as usize;
        }
        let b = Built { graph, inputs: b0.inputs };
        let de = run(&b, EngineKind::Dense, 1);
        let ev = run(&b, EngineKind::Event, 1);
        check_event_vs_dense(&ev, &de)?;
        check_same(&ev, &run(&b, EngineKind::Event, 2), "random delays threads")?;
    }
}

/// A prefix of the graph (the first populations, as a deployment's host
/// sources are computed before the whole float run ends) spikes exactly as
/// those populations do in the whole graph's run, at 1 and 2 threads; the
/// prefix is a graph of its own (a new id) and out-of-range prefixes are
/// refused.
#[test]
fn graph_prefix_spikes_equal_the_whole_graphs() {
    let topo = Topology::from_toml(TINY, "spikingrtnh-tiny.toml").unwrap();
    let map = calibrated(&topo, 6, 2);
    let pts = input::simple::blob_points(&topo.geometry, 2500, 4, 3);
    let inputs = input::step_inputs(&topo.geometry, &pts, 3, Some(0.8), "frame").unwrap();
    let graph = SynapticGraph::compile(&Network::new(topo, &map).unwrap()).unwrap();
    let opts = |threads| RunOptions {
        threads,
        record_spikes: true,
        ..RunOptions::default()
    };
    let whole = engine::run(&graph, &inputs, EngineKind::Event, opts(2)).unwrap();
    let all = whole.spikes.as_ref().unwrap();
    assert!(graph.prefix(0).is_none() && graph.prefix(graph.pops.len() + 1).is_none());
    for n in [2, 4] {
        let part = graph.prefix(n).unwrap();
        assert_eq!(part.pops.len(), n);
        assert_ne!(part.id, graph.id);
        for threads in [1, 2] {
            let r = engine::run(&part, &inputs, EngineKind::Event, opts(threads)).unwrap();
            let got = r.spikes.as_ref().unwrap();
            let spikes: usize = got.per_pop[n - 1].iter().map(Vec::len).sum();
            assert!(spikes > 1000, "prefix {n}: {spikes} spikes");
            for p in 0..n {
                assert_eq!(got.per_pop[p], all.per_pop[p], "prefix {n}, population {p}");
            }
        }
    }
}
