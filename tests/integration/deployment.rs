//! The Loihi deployment against the cross-check fixture made with Lava 0.10.0
//! (bit-accurate CPU models) and SANA-FE 2.2.9 (Loihi preset), and against
//! the float engine where the quantised weights are exact.

use std::path::Path;

use serde_json::Value;
use spikingrtnh::deploy::hw::Hardware;
use spikingrtnh::deploy::mapping::{CoreAddr, Mapping};
use spikingrtnh::deploy::quant::{self, QuantOptions, ScaleRule};
use spikingrtnh::deploy::sim::{self, Role, SimOptions, Source};
use spikingrtnh::deploy::timing;
use spikingrtnh::engine::pack;
use spikingrtnh::error::{Error, Setting};
use spikingrtnh::graph::{NodeId, PopId, PopKind, Population, Projection, SynapticGraph};
use spikingrtnh::model::topology::OpName;
use spikingrtnh::neuron::{InitMode, LifParams, ResetMode};
use spikingrtnh::ops::{Grid, Kernel};

fn fixture() -> Value {
    let text = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/loihi/crosscheck.json"),
    )
    .expect("fixture");
    serde_json::from_str(&text).expect("fixture json")
}

fn hw(name: &str) -> Hardware {
    Hardware::from_file(
        &Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("models/hw")
            .join(name),
    )
    .expect("hardware file")
}

fn matrix(v: &Value) -> Vec<Vec<i64>> {
    v.as_array()
        .expect("rows")
        .iter()
        .map(|r| {
            r.as_array()
                .expect("row")
                .iter()
                .map(|x| x.as_f64().expect("number") as i64)
                .collect()
        })
        .collect()
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .expect("list")
        .iter()
        .map(|x| x.as_f64().expect("number"))
        .collect()
}

fn lif() -> LifParams {
    LifParams {
        decay: 0.25,
        threshold: 0.5,
        reset: ResetMode::Zero,
        init: InitMode::Zero,
        init_high: 0.5,
        init_seed: 0,
    }
}

/// A chain of dense layers as 1x1x1-kernel projections on 1x1x1 grids, with
/// float weights `w[post][pre] * scale` (the first population is a source).
fn dense_chain(sizes: &[usize], weights: &[Vec<Vec<f32>>], biases: &[Vec<f32>]) -> SynapticGraph {
    let g1 = Grid::new(1, 1, 1);
    let kernel = Kernel {
        size: [1, 1, 1],
        stride: [1, 1, 1],
        pad: [0, 0, 0],
        transposed: false,
    };
    let mut pops: Vec<Population> = sizes
        .iter()
        .enumerate()
        .map(|(i, &n)| Population {
            name: format!("l{i}"),
            node: NodeId::new(i),
            grid: g1,
            channels: n,
            kind: if i == 0 {
                PopKind::Input
            } else {
                PopKind::Lif(lif())
            },
            bias: if i == 0 {
                vec![]
            } else {
                biases[i - 1].clone()
            },
            bn: false,
            incoming: vec![],
            outgoing: vec![],
        })
        .collect();
    let mut projs = Vec::new();
    for (l, w) in weights.iter().enumerate() {
        let (c_in, c_out) = (sizes[l], sizes[l + 1]);
        let mut weight = vec![0.0f32; c_in * c_out];
        for (co, row) in w.iter().enumerate() {
            for (ci, &v) in row.iter().enumerate() {
                weight[ci * c_out + co] = v;
            }
        }
        let t: Vec<_> = (0..3).map(|a| kernel.axis_tables(a, 1, 1)).collect();
        projs.push(Projection {
            name: format!("l{}", l + 1),
            op: OpName::Conv3d,
            src: PopId::new(l),
            dst: PopId::new(l + 1),
            c_in,
            c_out,
            kernel,
            src_grid: g1,
            dst_grid: g1,
            fwd: [t[0].0.clone(), t[1].0.clone(), t[2].0.clone()],
            inv: [t[0].1.clone(), t[1].1.clone(), t[2].1.clone()],
            direct: [vec![0], vec![0], vec![0]],
            k_order: [vec![0], vec![0], vec![0]],
            weight,
            delay: 0,
        });
        pops[l].outgoing.push(l);
        pops[l + 1].incoming.push(l);
    }
    SynapticGraph {
        name: "dense-chain".into(),
        id: 0,
        pops,
        projs,
    }
}

struct Crosscheck {
    graph: SynapticGraph,
    sources: Vec<Source>,
    steps: usize,
}

fn crosscheck_network(f: &Value) -> Crosscheck {
    let inp = &f["inputs"];
    let to_float = |m: Vec<Vec<i64>>| -> Vec<Vec<f32>> {
        m.into_iter()
            .map(|r| r.into_iter().map(|v| v as f32 / 256.0).collect())
            .collect()
    };
    let w1 = to_float(matrix(&inp["w1_raw_int8"]));
    let w2 = to_float(matrix(&inp["w2_raw_int8"]));
    let graph = dense_chain(&[32, 16, 8], &[w1, w2], &[vec![0.0; 16], vec![0.0; 8]]);
    let spikes = matrix(&inp["input_spikes[t][i]"]);
    let per_step: Vec<Vec<u64>> = spikes
        .iter()
        .map(|r| {
            r.iter()
                .enumerate()
                .filter(|(_, &s)| s == 1)
                .map(|(i, _)| pack(0, i))
                .collect()
        })
        .collect();
    Crosscheck {
        graph,
        steps: per_step.len(),
        sources: vec![Source {
            pop: 0,
            spikes: per_step,
        }],
    }
}

const ROLES: [Role; 3] = [Role::Source, Role::Chip, Role::Chip];

fn quantized(g: &SynapticGraph, hw: &Hardware) -> quant::Quantized {
    // Lava's float equivalent is sum(w) / 256: a mantissa scale of 2^8.
    let opts = QuantOptions {
        default: Some(ScaleRule::Manual(8)),
        per_layer: vec![],
        lava_truncation: true,
    };
    quant::quantize(g, hw, &[false, true, true], &opts).expect("quantise")
}

fn addr(tile: u32, core: u32) -> CoreAddr {
    CoreAddr {
        chip: 0,
        tile,
        core,
    }
}

#[test]
fn lava_spikes_and_potentials_exactly() {
    let f = fixture();
    let x = crosscheck_network(&f);
    let hw = hw("loihi1.toml");
    let q = quantized(&x.graph, &hw);
    let eff = [
        matrix(&f["inputs"]["w1_effective"]),
        matrix(&f["inputs"]["w2_effective"]),
    ];
    for (l, e) in eff.iter().enumerate() {
        let m = &q.projs[l].as_ref().expect("quantised").mantissa;
        let c_out = e.len();
        for (co, row) in e.iter().enumerate() {
            for (ci, &v) in row.iter().enumerate() {
                assert_eq!(
                    m[ci * c_out + co] as i64,
                    v,
                    "layer {} weight [{co}][{ci}]",
                    l + 1
                );
            }
        }
    }
    let n = f["inputs"]["neuron"].clone();
    let qp = q.pops[1].as_ref().expect("layer 1");
    assert_eq!(
        (qp.lif.du as i64, qp.lif.dv as i64, qp.lif.vth_mant),
        (
            n["du"].as_i64().unwrap(),
            n["dv"].as_i64().unwrap(),
            n["vth_mant"].as_i64().unwrap()
        )
    );
    let map = Mapping::manual(
        &x.graph,
        &hw,
        &[(0, addr(0, 0)), (1, addr(0, 0)), (2, addr(0, 0))],
        false,
    )
    .expect("map");
    for threads in [1, 2] {
        let opts = SimOptions {
            threads,
            chip_steps: Some(x.steps),
            record_spikes: true,
            record_potentials: true,
            ..SimOptions::default()
        };
        let r = sim::run(&x.graph, &hw, &q, &map, &ROLES, &x.sources, x.steps, opts).expect("run");
        let lava = &f["lava_bit_accurate"];
        for (pop, sk, vk) in [
            (
                1usize,
                "spikes_layer1[t][n]",
                "v_layer1[t][n] (int, units 2^-6 weight)",
            ),
            (
                2,
                "spikes_layer2[t][n]",
                "v_layer2[t][n] (int, units 2^-6 weight)",
            ),
        ] {
            let s = matrix(&lava[sk]);
            let v = matrix(&lava[vk]);
            for t in 0..x.steps {
                let got: Vec<i64> = {
                    let mut row = vec![0i64; s[t].len()];
                    for &k in &r.spikes.as_ref().unwrap()[pop][t] {
                        row[(k & 0xffff_ffff) as usize] = 1;
                    }
                    row
                };
                assert_eq!(got, s[t], "layer {pop} spikes at step {}", t + 1);
                let gv: Vec<i64> = r.potentials.as_ref().unwrap()[pop][t]
                    .iter()
                    .map(|&v| v as i64)
                    .collect();
                assert_eq!(gv, v[t], "layer {pop} potentials at step {}", t + 1);
            }
        }
    }
}

/// One site of two channels, no bias, fed at float steps 0 and 10: its
/// voltages by hand (du clears u, dv keeps a quarter, truncating), its one
/// spike, and its two returns to the shared (resting) trajectory, each after
/// the step whose voltages reach 0 again. The per-neuron reference agrees.
#[test]
fn a_quiet_site_is_released_and_tracked_again() {
    let g = dense_chain(
        &[2, 2],
        &[vec![
            vec![100.0 / 256.0, 200.0 / 256.0],
            vec![0.0, 50.0 / 256.0],
        ]],
        &[vec![0.0, 0.0]],
    );
    let hw = hw("loihi1.toml");
    let opts = QuantOptions {
        default: Some(ScaleRule::Manual(8)),
        per_layer: vec![],
        lava_truncation: true,
    };
    let q = quant::quantize(&g, &hw, &[false, true], &opts).expect("quantise");
    let map = Mapping::manual(&g, &hw, &[(0, addr(0, 0)), (1, addr(0, 0))], false).expect("map");
    let mut spikes = vec![Vec::new(); 11];
    spikes[0] = vec![pack(0, 0)];
    spikes[10] = vec![pack(0, 1)];
    let sources = [Source { pop: 0, spikes }];
    let roles = [Role::Source, Role::Chip];
    let run = |per_neuron| {
        let o = SimOptions {
            threads: 1,
            chip_steps: Some(20),
            record_spikes: true,
            record_potentials: true,
            per_neuron,
            ..SimOptions::default()
        };
        sim::run(&g, &hw, &q, &map, &roles, &sources, 11, o).expect("run")
    };
    let (got, want) = (run(false), run(true));
    // Weights 100 and 200 (x 2^6) into channel 0, 50 into channel 1.
    let v0 = [0, 6400, 1600, 400, 100, 25, 6, 1, 0, 0, 0, 0, 0];
    let v1 = [
        0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 3200, 800, 200, 50, 12, 3, 0, 0, 0,
    ];
    let pots = &got.potentials.as_ref().expect("recorded")[1];
    for (t, v) in pots.iter().enumerate() {
        let ch0 = v0.get(t).copied().unwrap_or(0);
        assert_eq!(v, &vec![ch0, v1[t]], "step {t}");
    }
    // 200 x 2^6 = 12800 > 128 << 6: channel 0 fires at chip step 11 (and resets).
    let sp = &got.spikes.as_ref().expect("recorded")[1];
    for (t, s) in sp.iter().enumerate() {
        let want_s = if t == 11 { vec![pack(0, 0)] } else { vec![] };
        assert_eq!(s, &want_s, "spikes at step {t}");
    }
    // Released after step 8 (both channels back at 0) and after step 17.
    assert_eq!(got.released_sites, 2);
    assert_eq!(got.spikes, want.spikes);
    assert_eq!(got.potentials, want.potentials);
    for (a, b) in got.steps.iter().zip(&want.steps) {
        assert_eq!(a.per_core, b.per_core);
    }
}

fn rel(a: f64, b: f64) -> f64 {
    if a == b {
        0.0
    } else {
        (a - b).abs() / b.abs().max(f64::MIN_POSITIVE)
    }
}

#[test]
fn sanafe_energy_latency_messages_and_hops() {
    let f = fixture();
    let x = crosscheck_network(&f);
    let hw = hw("loihi1-sanafe.toml");
    let q = quantized(&x.graph, &hw);
    let runs = &f["sanafe_loihi_yaml"]["runs"];
    let parse = |s: &str| -> CoreAddr {
        let (t, c) = s.split_once('.').expect("tile.core");
        addr(
            t.trim_start_matches("tile").parse().unwrap(),
            c.trim_start_matches("core").parse().unwrap(),
        )
    };
    let mut detailed_worst = 0.0f64;
    for name in [
        "single_core/simple",
        "spread/simple",
        "single_core/detailed",
        "spread/detailed",
    ] {
        let run = &runs[name];
        let m = &run["mapping"];
        let placed = [
            (0, parse(m["in"].as_str().unwrap())),
            (1, parse(m["hid"].as_str().unwrap())),
            (2, parse(m["out"].as_str().unwrap())),
        ];
        let map = Mapping::manual(&x.graph, &hw, &placed, false).expect("map");
        let opts = SimOptions {
            threads: 2,
            chip_steps: Some(x.steps),
            record_messages: true,
            detailed_latency: true,
            ..SimOptions::default()
        };
        let r = sim::run(&x.graph, &hw, &q, &map, &ROLES, &x.sources, x.steps, opts).expect("run");
        let ps = &run["per_step"];
        let (te, se, so, ne) = (
            floats(&ps["total_energy_J"]),
            floats(&ps["synapse_energy_J"]),
            floats(&ps["soma_energy_J"]),
            floats(&ps["network_energy_J"]),
        );
        let lat = floats(&ps["latency_s"]);
        let ints = |k: &str| {
            floats(&ps[k])
                .into_iter()
                .map(|v| v as u64)
                .collect::<Vec<_>>()
        };
        let (fired, updated, lookups, hops, msgs) = (
            ints("neurons_fired_incl_inputs"),
            ints("neurons_updated_incl_inputs"),
            ints("synapse_lookups"),
            ints("hops"),
            ints("messages"),
        );
        assert_eq!(r.steps.len(), x.steps);
        for (t, s) in r.steps.iter().enumerate() {
            let c = &s.total;
            let at = format!("{name} step {}", t + 1);
            assert_eq!(c.spikes + c.source_spikes, fired[t], "{at}: fired");
            assert_eq!(
                c.neuron_updates_active + c.source_spikes,
                updated[t],
                "{at}: updated"
            );
            assert_eq!(c.synaptic_ops, lookups[t], "{at}: synapse look-ups");
            assert_eq!(c.hops_ew + c.hops_ns, hops[t], "{at}: hops");
            assert_eq!(c.messages_out, msgs[t], "{at}: messages");
            let e = c.priced(&hw.energy).map(|v| v * 1e-12);
            let soma = e[0] + e[1] + e[2] + e[3];
            let syn = e[4];
            let net = e[5] + e[6] + e[7] + e[8] + e[9];
            assert!(rel(soma, so[t]) < 1e-9, "{at}: soma {soma} vs {}", so[t]);
            assert!(rel(syn, se[t]) < 1e-9, "{at}: synapse {syn} vs {}", se[t]);
            assert!(rel(net, ne[t]) < 1e-9, "{at}: network {net} vs {}", ne[t]);
            assert!(rel(soma + syn + net, te[t]) < 1e-9, "{at}: total energy");
            if name.ends_with("simple") {
                let (l, _) = timing::simple(&hw, &map, s);
                assert!(
                    rel(l, lat[t]) < 1e-12,
                    "{at}: simple latency {l} vs {}",
                    lat[t]
                );
            } else {
                let (l, core) = timing::detailed(&hw, &map, s);
                // The run's own, worked out as the step ended, is the same.
                assert_eq!(s.detailed, Some((l, core)), "{at}: detailed in the run");
                detailed_worst = detailed_worst.max(rel(l, lat[t]));
            }
        }
    }
    // The detailed model (integer picoseconds, FIFO links and synapse units) reproduces SANA-FE's.
    eprintln!("detailed latency vs SANA-FE detailed: max relative difference {detailed_worst:.3e}");
    assert!(
        detailed_worst < 1e-12,
        "detailed latency off by {detailed_worst}"
    );
}

mod exact {
    use super::*;
    use spikingrtnh::deploy::frame::{DeployConfig, Deployment};
    use spikingrtnh::deploy::timing::TimingModel;
    use spikingrtnh::input::{self, simple::blob_points};
    use spikingrtnh::ledger::OpKind;
    use spikingrtnh::model::init;
    use spikingrtnh::model::network::Network;
    use spikingrtnh::model::topology::Topology;

    const MICRO: &str = include_str!("../../models/spikingrtnh-micro.toml");

    /// The micro model with every weight and bias rounded to a non-zero
    /// multiple of 2^-5 in [-1, 1]: netx's scale 2^7 then holds them exactly
    /// (even mantissas), and v stays a multiple of 4 through three decays.
    pub fn exact_micro() -> (SynapticGraph, Vec<spikingrtnh::input::VoxelFrame>) {
        let topo = Topology::from_toml(MICRO, "spikingrtnh-micro.toml").expect("micro");
        let map = init::random_tensors(&topo, 7);
        let net = Network::new(topo.clone(), &map).expect("network");
        let mut g = SynapticGraph::compile(&net).expect("graph");
        let snap = |v: f32| {
            let r = (v * 32.0).round().clamp(-32.0, 32.0);
            (if r == 0.0 { 1.0 } else { r }) / 32.0
        };
        for p in &mut g.projs {
            p.weight.iter_mut().for_each(|w| *w = snap(*w * 4.0));
        }
        for p in &mut g.pops {
            p.bias
                .iter_mut()
                .for_each(|b| *b = ((*b * 32.0).round().clamp(-8.0, 8.0)) / 32.0);
        }
        let pts = blob_points(&topo.geometry, 400, 2, 3);
        let inputs = input::step_inputs(&topo.geometry, &pts, 3, None, "frame").expect("inputs");
        (g, inputs)
    }

    pub fn config(hw_file: &str, threads: usize) -> DeployConfig {
        let mut cfg = DeployConfig::new(hw(hw_file), TimingModel::Detailed, threads);
        cfg.quant = QuantOptions::default();
        cfg
    }

    /// The chip run driven by the sources' spikes from the graph's prefix
    /// (`source_spikes`, as `deploy` runs it beside the whole float run)
    /// reports what the run driven by the whole float run's spikes reports;
    /// a chip run driven by other spikes is refused by `finish`.
    #[test]
    fn chip_run_from_the_prefix_sources_equals_the_run_after_the_float_run() {
        let (g, inputs, cfg) = varied_micro();
        let dep = Deployment::new(&g, cfg).expect("deploy");
        let float = spikingrtnh::deploy::frame::float_run(&g, &inputs, 2).expect("float");
        let want = dep
            .run_after(&g, &inputs, float.clone())
            .expect("run after");
        let sources = dep.source_spikes(&g, &inputs, 2).expect("sources");
        assert!(!sources.is_empty());
        let from_float = dep.sources_of(&float);
        assert_eq!(sources.len(), from_float.len());
        for (s, f) in sources.iter().zip(&from_float) {
            assert_eq!((s.pop, &s.spikes), (f.pop, &f.spikes), "source {}", s.pop);
        }
        let chip = dep.chip_run(&g, inputs.len(), &sources).expect("chip run");
        let got = dep
            .finish(&g, &inputs, float.clone(), chip)
            .expect("finish");
        assert!(want.sim.spike_sets.is_some());
        assert_eq!(got.sim.spike_sets, want.sim.spike_sets);
        assert_eq!(got.sim.head, want.sim.head);
        assert_eq!(
            serde_json::to_string(&got.totals).unwrap(),
            serde_json::to_string(&want.totals).unwrap()
        );
        // As the command runs it (`deploy_frame`: the float run on its own
        // thread beside the setup and the chip run), the same report.
        let (_, _, framed) =
            spikingrtnh::deploy::frame::deploy_frame(&g, varied_micro().2, &inputs, 2)
                .expect("deploy_frame");
        assert_eq!(framed.sim.spike_sets, want.sim.spike_sets);
        assert_eq!(framed.sim.head, want.sim.head);
        assert_eq!(framed.float.head, float.head);
        assert_eq!(
            serde_json::to_string(&framed.totals).unwrap(),
            serde_json::to_string(&want.totals).unwrap()
        );
        // One source spike fewer: other spikes drove the chip.
        let mut other = sources.clone();
        let step = other[0]
            .spikes
            .iter()
            .position(|s| !s.is_empty())
            .expect("a spike");
        other[0].spikes[step].pop();
        let chip = dep.chip_run(&g, inputs.len(), &other).expect("chip run");
        let err = dep
            .finish(&g, &inputs, float, chip)
            .expect_err("other spikes");
        assert!(
            err.to_string().contains("other than the float run"),
            "{err}"
        );
    }

    #[test]
    fn counts_equal_the_float_engine_where_weights_are_exact() {
        let (g, inputs) = exact_micro();
        let dep = Deployment::new(&g, config("loihi1.toml", 1)).expect("deploy");
        for l in &dep.quant.layers {
            assert_eq!(
                (l.clipped, l.became_zero, l.max_abs_error),
                (0, 0, 0.0),
                "layer {} is not exact",
                l.layer
            );
        }
        let run = dep.run(&g, &inputs).expect("run");
        for s in &run.steps {
            let by_kind: f64 = s.energy_by_kind.values().sum();
            assert!((by_kind - s.energy_j).abs() <= 1e-12 * s.energy_j.abs().max(1e-30));
        }
        let total_float_spikes: u64 = run.fidelity.layers.iter().map(|l| l.float_spikes).sum();
        assert!(
            total_float_spikes > 100,
            "the frame must make the chip layers spike ({total_float_spikes})"
        );
        for l in &run.fidelity.layers {
            assert_eq!(
                l.identical_share, 1.0,
                "layer {}: {} float vs {} fixed spikes",
                l.layer, l.float_spikes, l.fixed_spikes
            );
        }
        // Synaptic ops into on-chip layers: the float ledger's ACs (all weights are non-zero).
        let float_ac: u64 = dep
            .roles
            .iter()
            .enumerate()
            .filter(|(_, r)| **r == Role::Chip)
            .map(|(p, _)| run.float.ledger.layers[p].total().get(OpKind::SynapticAc))
            .sum();
        let fixed_ops: u64 = run.steps.iter().map(|s| s.synaptic_ops).sum();
        assert_eq!(fixed_ops, float_ac);
        let host_ac: u64 = dep
            .roles
            .iter()
            .enumerate()
            .filter(|(_, r)| **r == Role::HostReadout)
            .map(|(p, _)| run.float.ledger.layers[p].total().get(OpKind::SynapticAc))
            .sum();
        assert_eq!(run.sim.host_acs, host_ac);
        assert!(
            run.fidelity.max_head_abs_diff < 1e-5,
            "head differs by {}",
            run.fidelity.max_head_abs_diff
        );
        // The same run on another thread count is identical.
        let dep2 = Deployment::new(&g, config("loihi1.toml", 3)).expect("deploy");
        let run2 = dep2.run(&g, &inputs).expect("run");
        assert!(run.sim.spike_sets.is_some());
        assert_eq!(run.sim.spike_sets, run2.sim.spike_sets);
        for (a, b) in run.sim.steps.iter().zip(&run2.sim.steps) {
            assert_eq!(a.per_core, b.per_core);
        }
        for (a, b) in run.steps.iter().zip(&run2.steps) {
            assert_eq!(a.latency_s.to_bits(), b.latency_s.to_bits());
        }
    }

    /// The micro model with seeded (not exact) weights, some channels with
    /// zero bias, some with a bias whose bias-only trajectory fires, and
    /// some zero weight rows, on cores small enough to split channels.
    fn varied_micro() -> (
        SynapticGraph,
        Vec<spikingrtnh::input::VoxelFrame>,
        DeployConfig,
    ) {
        let (mut g, inputs) = exact_micro();
        let topo = topo_ref();
        let tensors = init::random_tensors(&topo, 11);
        let net = Network::new(topo, &tensors).expect("network");
        let seeded = SynapticGraph::compile(&net).expect("graph");
        for (p, s) in g.projs.iter_mut().zip(&seeded.projs) {
            p.weight.clone_from(&s.weight);
            p.weight.iter_mut().for_each(|w| *w *= 3.0);
            let c = p.c_out;
            // A zero weight row: targets reached only through it get no current.
            p.weight[c..2 * c].iter_mut().for_each(|w| *w = 0.0);
        }
        for p in g
            .pops
            .iter_mut()
            .filter(|p| matches!(p.kind, PopKind::Lif(_)))
        {
            let n = p.bias.len();
            p.bias[0] = 0.0;
            p.bias[n - 1] = 0.45;
        }
        let mut cfg = config("loihi1.toml", 1);
        cfg.hw.core.neurons = 48;
        cfg.hw.mesh.chips_x = 4;
        (g, inputs, cfg)
    }

    /// `varied_micro` deployed, with its float run's source spikes.
    struct MicroChip {
        g: SynapticGraph,
        cfg: DeployConfig,
        dep: Deployment,
        sources: Vec<Source>,
        float_steps: usize,
    }

    impl MicroChip {
        fn new() -> Self {
            let (g, inputs, cfg) = varied_micro();
            let dep = Deployment::new(&g, cfg.clone()).expect("deploy");
            let run = dep.run(&g, &inputs).expect("run");
            let sources = dep.sources_of(&run.float);
            MicroChip {
                g,
                cfg,
                dep,
                sources,
                float_steps: inputs.len(),
            }
        }

        /// The chip run with options `o`.
        fn run(&self, o: SimOptions) -> spikingrtnh::error::Result<sim::SimResult> {
            let (d, steps) = (&self.dep, self.float_steps);
            let (q, m) = (&d.quant, &d.mapping);
            sim::run(
                &self.g,
                &self.cfg.hw,
                q,
                m,
                &d.roles,
                &self.sources,
                steps,
                o,
            )
        }
    }

    fn topo_ref() -> Topology {
        Topology::from_toml(MICRO, "spikingrtnh-micro.toml").expect("micro")
    }

    /// Every figure of the event-driven run `got` equals the reference's (`want`).
    fn assert_same_run(got: &sim::SimResult, want: &sim::SimResult, label: &str) {
        assert_eq!(got.spikes, want.spikes, "{label}: spikes");
        assert_eq!(got.spike_sets, want.spike_sets, "{label}: spike sets");
        // Each set holds exactly its chip step's list.
        let (sets, lists) = (got.spike_sets.as_ref(), got.spikes.as_ref());
        for (sp, lp) in sets.expect("sets").iter().zip(lists.expect("lists")) {
            for (s, l) in sp.iter().zip(lp) {
                assert_eq!(&s.to_packed(), l, "{label}: a set and its list");
            }
        }
        assert_eq!(got.potentials, want.potentials, "{label}: potentials");
        assert_eq!(got.steps.len(), want.steps.len());
        for (t, (a, b)) in got.steps.iter().zip(&want.steps).enumerate() {
            assert_eq!(a.per_core, b.per_core, "{label}, step {t}: per-core counts");
            assert_eq!(a.total, b.total);
            let (mut ma, mut mb) = (a.messages.clone(), b.messages.clone());
            ma.sort();
            mb.sort();
            assert_eq!(ma, mb, "{label}, step {t}: messages");
            assert_eq!(
                a.detailed, b.detailed,
                "{label}, step {t}: detailed latency"
            );
            assert!(
                a.detailed.is_some(),
                "{label}, step {t}: worked out in the run"
            );
        }
        assert_eq!(
            (got.current_wraps, got.voltage_saturations, got.host_acs),
            (want.current_wraps, want.voltage_saturations, want.host_acs),
            "{label}: wraps, saturations, host ACs"
        );
        assert_eq!(got.head, want.head, "{label}: head");
        assert_eq!(want.released_sites, 0, "the reference tracks every neuron");
    }

    fn sim_opts(threads: usize, per_neuron: bool, chip_steps: Option<usize>) -> SimOptions {
        SimOptions {
            threads,
            chip_steps,
            record_spikes: true,
            record_spike_sets: true,
            record_potentials: true,
            record_messages: true,
            detailed_latency: true,
            per_neuron,
            schedule: sim::Schedule::Auto,
        }
    }

    /// A run layer by layer (one population's state at a time) gives every
    /// spike, potential and count of the run step by step, for both state
    /// implementations, at 1 and 3 threads, and with more chip steps than
    /// the network's depth needs.
    #[test]
    fn a_run_layer_by_layer_equals_one_step_by_step() {
        let micro = MicroChip::new();
        let (g, dep) = (&micro.g, &micro.dep);
        let run_sim = |o: SimOptions| micro.run(o);
        for (per_neuron, threads, chip_steps) in [
            (true, 1, None),
            (false, 1, None),
            (false, 3, None),
            (false, 2, Some(12)),
        ] {
            let label = format!("per neuron {per_neuron}, {threads} threads, {chip_steps:?}");
            let steps = SimOptions {
                schedule: sim::Schedule::Steps,
                ..sim_opts(threads, per_neuron, chip_steps)
            };
            let layers = SimOptions {
                record_messages: false,
                detailed_latency: false,
                schedule: sim::Schedule::Layers,
                ..steps
            };
            assert!(layers.layer_by_layer(g, &dep.roles) && !steps.layer_by_layer(g, &dep.roles));
            let (want, got) = (
                run_sim(steps).expect("steps"),
                run_sim(layers).expect("layers"),
            );
            assert!(
                want.steps.iter().map(|s| s.total.spikes).sum::<u64>() > 1000,
                "{label}"
            );
            assert_eq!(got.spikes, want.spikes, "{label}: spikes");
            assert_eq!(got.spike_sets, want.spike_sets, "{label}: spike sets");
            assert_eq!(got.potentials, want.potentials, "{label}: potentials");
            assert_eq!(got.steps.len(), want.steps.len(), "{label}");
            for (t, (a, b)) in got.steps.iter().zip(&want.steps).enumerate() {
                assert_eq!(a.per_core, b.per_core, "{label}, step {t}: per-core counts");
                assert_eq!(a.total, b.total, "{label}, step {t}");
                assert!(a.messages.is_empty() && a.detailed.is_none(), "{label}");
            }
            let figures = |r: &sim::SimResult| {
                (
                    r.current_wraps,
                    r.voltage_saturations,
                    r.host_acs,
                    r.released_sites,
                )
            };
            assert_eq!(
                figures(&got),
                figures(&want),
                "{label}: overflows, host ACs, releases"
            );
            assert_eq!(got.head, want.head, "{label}: head");
        }
    }

    /// Layer by layer and without recorded potentials, a population's last
    /// steps without input or bias are worked out at once (its quiet tail):
    /// every spike, per-core count, release and head equals the run step
    /// by step, at 1, 2 and 3 threads, with more chip steps than the
    /// network's depth needs (longer tails), and with the messages and
    /// detailed latency (whose emission times start from the soma time
    /// that a tail leaves on a shared core).
    #[test]
    fn a_quiet_tail_worked_out_at_once_equals_the_run_step_by_step() {
        let micro = MicroChip::new();
        let run_sim = |o: SimOptions| micro.run(o);
        for (threads, chip_steps, timed) in [
            (1, None, false),
            (3, None, false),
            (2, Some(12), false),
            (2, None, true),
            (1, Some(12), true),
        ] {
            let label = format!("{threads} threads, {chip_steps:?}, detailed {timed}");
            let steps = SimOptions {
                schedule: sim::Schedule::Steps,
                ..sim_opts(threads, false, chip_steps)
            };
            let tail = SimOptions {
                record_potentials: false,
                record_messages: timed,
                detailed_latency: timed,
                schedule: sim::Schedule::Layers,
                ..steps
            };
            let (want, got) = (
                run_sim(steps).expect("steps"),
                run_sim(tail).expect("layers"),
            );
            assert_eq!(want.quiet_tail_steps, 0, "{label}");
            assert!(
                got.quiet_tail_steps >= 3,
                "{label}: {}",
                got.quiet_tail_steps
            );
            assert!(got.released_sites > 0, "{label}: releases");
            assert_eq!(got.spikes, want.spikes, "{label}: spikes");
            assert_eq!(got.spike_sets, want.spike_sets, "{label}: spike sets");
            for (t, (a, b)) in got.steps.iter().zip(&want.steps).enumerate() {
                assert_eq!(a.per_core, b.per_core, "{label}, step {t}: per-core counts");
                assert_eq!(a.total, b.total, "{label}, step {t}");
                if timed {
                    let (mut ma, mut mb) = (a.messages.clone(), b.messages.clone());
                    ma.sort();
                    mb.sort();
                    assert_eq!(ma, mb, "{label}, step {t}: messages");
                    assert_eq!(a.detailed, b.detailed, "{label}, step {t}: latency");
                }
            }
            let figures = |r: &sim::SimResult| {
                (
                    r.current_wraps,
                    r.voltage_saturations,
                    r.host_acs,
                    r.released_sites,
                    r.steps.len(),
                )
            };
            assert_eq!(figures(&got), figures(&want), "{label}: figures");
            assert_eq!(got.head, want.head, "{label}: head");
        }
    }

    #[test]
    fn event_driven_run_equals_the_per_neuron_reference() {
        let micro = MicroChip::new();
        let dep = &micro.dep;
        let run_sim = |o: SimOptions| micro.run(o);
        let want = run_sim(sim_opts(1, true, None)).expect("reference");
        let spikes: u64 = want.steps.iter().map(|s| s.total.spikes).sum();
        let inactive: u64 = want
            .steps
            .iter()
            .map(|s| s.total.neuron_updates_inactive)
            .sum();
        assert!(
            spikes > 1000 && inactive > 1000,
            "{spikes} spikes, {inactive} inactive updates"
        );
        assert!(
            dep.mapping.layers.iter().any(|l| l.channels_per_block < 8),
            "channel groups"
        );
        for threads in [1, 3] {
            let got = run_sim(sim_opts(threads, false, None)).expect("event-driven");
            assert_same_run(&got, &want, &format!("{threads} threads"));
        }
    }

    /// The fidelity, which compares the two runs' spike sets, counts what
    /// the two runs' spike lists give: per on-chip layer, the float spikes
    /// of each float step, the fixed-point spikes of chip step `t + depth`,
    /// and the spikes in both over those in either.
    #[test]
    fn fidelity_counts_the_spikes_both_runs_share() {
        use spikingrtnh::engine::{self, EngineKind, RunOptions};
        use std::collections::BTreeSet;
        let (g, inputs, cfg) = varied_micro();
        let dep = Deployment::new(&g, cfg.clone()).expect("deploy");
        let run = dep.run(&g, &inputs).expect("run");
        let lists = RunOptions {
            threads: 2,
            record_spikes: true,
            ..RunOptions::default()
        };
        let float = engine::run(&g, &inputs, EngineKind::Event, lists).expect("float");
        let fl = float.spikes.as_ref().expect("recorded");
        let sources = dep.sources_of(&run.float);
        let (q, m) = (&dep.quant, &dep.mapping);
        let o = SimOptions {
            threads: 2,
            record_spikes: true,
            ..SimOptions::default()
        };
        let chip =
            sim::run(&g, &cfg.hw, q, m, &dep.roles, &sources, inputs.len(), o).expect("chip");
        let fx = chip.spikes.as_ref().expect("recorded");
        let mut partial = 0;
        for l in &run.fidelity.layers {
            let p = g
                .pops
                .iter()
                .position(|x| x.name == l.layer)
                .expect("layer");
            let (mut both, mut union, mut nf, mut nx) = (0u64, 0u64, 0u64, 0u64);
            for t in 0..inputs.len() {
                let a: BTreeSet<u64> = fl.per_pop[p][t].iter().copied().collect();
                let b: BTreeSet<u64> = fx[p][t + chip.depth[p]].iter().copied().collect();
                both += a.intersection(&b).count() as u64;
                union += a.union(&b).count() as u64;
                (nf, nx) = (nf + a.len() as u64, nx + b.len() as u64);
            }
            assert_eq!((l.float_spikes, l.fixed_spikes), (nf, nx), "{}", l.layer);
            let share = if union == 0 {
                1.0
            } else {
                both as f64 / union as f64
            };
            assert_eq!(l.identical_share, share, "{}", l.layer);
            partial += usize::from(share > 0.0 && share < 1.0);
        }
        assert!(
            partial >= 2,
            "layers with some spikes not shared: {partial}"
        );
    }

    /// A deployment keeps the chip run's state for its next frame (reset
    /// when taken) and can allocate it ahead (`Prepared::warm`): a frame run
    /// after another frame, or on the warmed state, equals the same frame
    /// run by a fresh deployment, at 1 and 3 threads.
    #[test]
    fn a_reused_or_warmed_chip_state_runs_each_frame_as_a_fresh_one() {
        let (g, inputs_a, cfg) = varied_micro();
        let topo = topo_ref();
        let pts = blob_points(&topo.geometry, 600, 3, 9);
        let inputs_b = input::step_inputs(&topo.geometry, &pts, 3, None, "b").expect("inputs");
        for threads in [1, 3] {
            let mut cfg = cfg.clone();
            cfg.threads = threads;
            let fresh = Deployment::new(&g, cfg.clone()).expect("deploy");
            let want = fresh.run(&g, &inputs_b).expect("run");
            let reused = Deployment::new(&g, cfg.clone()).expect("deploy");
            let a = reused.run(&g, &inputs_a).expect("run a");
            assert!(want.sim.spike_sets.is_some());
            assert_ne!(
                a.sim.spike_sets, want.sim.spike_sets,
                "the two frames must differ"
            );
            // Then frame a cut off mid-run: its state is left with currents
            // not yet consumed, tracked sites and shared trajectories off rest.
            let sources = reused.sources_of(&a.float);
            let (q, m, r) = (&reused.quant, &reused.mapping, &reused.roles);
            let cut = sim_opts(threads, false, Some(3));
            let steps = inputs_a.len();
            sim::run_prepared(&g, &cfg.hw, q, m, r, &sources, steps, cut, &reused.prepared)
                .expect("cut run");
            let warmed = Deployment::new(&g, cfg).expect("deploy");
            warmed.warm(&g);
            for (label, dep) in [("reused", &reused), ("warmed", &warmed)] {
                let got = dep.run(&g, &inputs_b).expect("run b");
                assert_eq!(
                    got.sim.spike_sets, want.sim.spike_sets,
                    "{label}, {threads} threads"
                );
                for (x, y) in got.sim.steps.iter().zip(&want.sim.steps) {
                    assert_eq!(x.per_core, y.per_core, "{label}, {threads} threads");
                }
                assert_eq!(got.sim.head, want.sim.head, "{label}, {threads} threads");
            }
        }
    }

    /// Random networks (the varied micro model with random weight scales
    /// and biases) driven by random source spikes in bursts with silent
    /// gaps, run well past the last input: tracked sites go quiet, return to
    /// the shared trajectories and are reached again. The event-driven run
    /// still equals the per-neuron reference in every figure; every seed
    /// releases sites, and most release more often than there are sites (so
    /// some are released, re-tracked and released again).
    #[test]
    fn quiet_sites_released_and_reached_again_equal_the_reference() {
        use rand::{Rng, SeedableRng};
        let (g0, _, cfg) = varied_micro();
        let mut twice = 0;
        for seed in 0..6u64 {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut g = g0.clone();
            for p in &mut g.projs {
                let k: f32 = rng.gen_range(0.5..2.0);
                p.weight.iter_mut().for_each(|w| *w *= k);
            }
            for p in g
                .pops
                .iter_mut()
                .filter(|p| matches!(p.kind, PopKind::Lif(_)))
            {
                for b in &mut p.bias {
                    *b = match rng.gen_range(0..4) {
                        0 => 0.0,
                        1 => rng.gen_range(0.3..0.6),
                        _ => rng.gen_range(-0.3..0.3),
                    };
                }
            }
            let dep = Deployment::new(&g, cfg.clone()).expect("deploy");
            // Bursts of 1-3 steps separated by 4-10 silent steps.
            let float_steps = 24;
            let mut on = vec![false; float_steps];
            let mut t = rng.gen_range(0..2);
            while t < float_steps {
                let len = rng.gen_range(1..=3);
                on[t..(t + len).min(float_steps)].fill(true);
                t += len + rng.gen_range(4..=10);
            }
            let density: f64 = rng.gen_range(0.05..0.4);
            let sources: Vec<Source> = (0..g.pops.len())
                .filter(|&p| dep.roles[p] == Role::Source)
                .map(|p| {
                    let pop = &g.pops[p];
                    let spikes = (0..float_steps)
                        .map(|t| {
                            let mut v = Vec::new();
                            for s in 0..pop.grid.sites() {
                                for c in 0..pop.channels {
                                    if on[t] && rng.gen_bool(density) {
                                        v.push(pack(s, c));
                                    }
                                }
                            }
                            v
                        })
                        .collect();
                    Source { pop: p, spikes }
                })
                .collect();
            let chip_sites: u64 = (0..g.pops.len())
                .filter(|&p| dep.roles[p] == Role::Chip)
                .map(|p| g.pops[p].grid.sites() as u64)
                .sum();
            let run_sim = |o: SimOptions| {
                let (q, m) = (&dep.quant, &dep.mapping);
                sim::run(&g, &cfg.hw, q, m, &dep.roles, &sources, float_steps, o)
            };
            let steps = Some(float_steps + 16);
            let want = run_sim(sim_opts(1, true, steps)).expect("reference");
            let spikes: u64 = want.steps.iter().map(|s| s.total.spikes).sum();
            assert!(spikes > 100, "seed {seed}: {spikes} spikes");
            for threads in [1, 3] {
                let got = run_sim(sim_opts(threads, false, steps)).expect("event-driven");
                let label = format!("seed {seed}, {threads} threads");
                assert_same_run(&got, &want, &label);
                assert!(got.released_sites > 0, "{label}: no site released");
                eprintln!(
                    "{label}: {} releases of {chip_sites} sites",
                    got.released_sites
                );
                if threads == 1 && got.released_sites > chip_sites {
                    twice += 1;
                }
            }
        }
        assert!(
            twice >= 4,
            "only {twice} of 6 seeds released some site twice"
        );
    }

    #[test]
    fn placements_use_distinct_cores_and_min_hops_needs_fewer_hops() {
        use spikingrtnh::deploy::placement::Placement;
        let (g, inputs, mut cfg) = varied_micro();
        let mut hops = Vec::new();
        for rule in [
            Placement::LayerOrder,
            Placement::Spatial,
            Placement::MinHops,
        ] {
            cfg.placement = rule;
            let dep = Deployment::new(&g, cfg.clone()).expect("deploy");
            let m = &dep.mapping;
            let mut addrs: Vec<_> = m.block_core.iter().map(|&c| m.cores[c]).collect();
            let n = addrs.len();
            addrs.sort();
            addrs.dedup();
            assert_eq!(addrs.len(), n, "{rule:?}: one block per core");
            let cpc = cfg.hw.mesh.cores_per_chip();
            assert_eq!(
                m.chips,
                n.div_ceil(cpc),
                "{rule:?}: chips filled one by one"
            );
            let run = dep.run(&g, &inputs).expect("run");
            hops.push(run.steps.iter().map(|s| s.hops).sum::<u64>());
        }
        eprintln!(
            "hops: layer order {}, spatial {}, min-hops {}",
            hops[0], hops[1], hops[2]
        );
        assert!(hops[2] < hops[0].min(hops[1]), "{hops:?}");
    }

    #[test]
    fn bad_hardware_files_name_the_file_and_key() {
        let base = std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR")).join("models/hw/loihi1.toml"),
        )
        .unwrap();
        let at = Path::new("bad.toml");
        let cases = [
            (
                base.replace("neurons = 1024", "neurons = 0"),
                "core.neurons",
            ),
            (
                base.replace("synaptic_op = 23.6", "synaptic_op = -1.0"),
                "energy.synaptic_op",
            ),
            (
                base.replace("[mesh]", "[mesh]\nwarp_drive = 1"),
                "warp_drive",
            ),
            (
                base.replace(
                    "table = [[1, 113.0], [32, 465.0]]",
                    "table = [[1, 113.0], [1, 465.0]]",
                ),
                "barrier.table",
            ),
            (
                base.replace("current_bits = 24", "current_bits = 64"),
                "format.current_bits",
            ),
        ];
        for (text, key) in cases {
            let e = Hardware::from_str_at(&text, at).expect_err(key).to_string();
            assert!(e.contains("bad.toml") && e.contains(key), "{key}: {e}");
        }
    }

    #[test]
    fn networks_that_cannot_fit_and_weights_that_overflow_are_errors() {
        let (g, _) = exact_micro();
        let mut cfg = config("loihi1.toml", 1);
        cfg.hw.core.synapse_memory_bits = 64;
        let e = Deployment::new(&g, cfg).expect_err("cannot fit");
        assert!(
            matches!(&e, Error::DoesNotFit { limit, need, capacity: 64, .. }
                if *limit == "synapse_memory_bits" && *need > 64),
            "{e}"
        );
        assert!(e.to_string().contains("over by"), "{e}");
        let mut cfg = config("loihi1.toml", 1);
        cfg.hw.mesh.chips_x = 1;
        cfg.hw.mesh.chips_y = 1;
        cfg.hw.mesh.tiles_x = 1;
        cfg.hw.mesh.tiles_y = 1;
        let e = Deployment::new(&g, cfg).expect_err("too few chips");
        assert!(
            matches!(&e, Error::Setting { setting: Setting::Chips, value, .. } if value == "1"),
            "{e}"
        );
        // Weights so small that no weight exponent represents the threshold.
        let mut tiny = g.clone();
        let p = tiny.pop("conv1_0").unwrap();
        for &j in &tiny.pops[p].incoming.clone() {
            tiny.projs[j].weight.iter_mut().for_each(|w| *w *= 1e-9);
        }
        let e = Deployment::new(&tiny, config("loihi1.toml", 1))
            .expect_err("overflow")
            .to_string();
        assert!(e.contains("conv1_0") && e.contains("threshold"), "{e}");
        // A per-layer rule for a layer that is not on the chip.
        let mut cfg = config("loihi1.toml", 1);
        cfg.quant
            .per_layer
            .push(("conv_cls".into(), ScaleRule::MinError));
        let e = Deployment::new(&g, cfg).expect_err("host layer");
        assert!(
            matches!(&e, Error::Setting { setting: Setting::QuantLayers, value, .. } if value == "conv_cls"),
            "{e}"
        );
        // A bias too large for its mantissa at the largest exponent.
        let mut big = g.clone();
        big.pops[p].bias[0] = 1e6;
        let e = Deployment::new(&big, config("loihi1.toml", 1))
            .expect_err("bias")
            .to_string();
        assert!(e.contains("conv1_0") && e.contains("bias"), "{e}");
        // A weight that is not finite is named by its index and projection.
        for bad in [f32::NAN, f32::INFINITY] {
            let mut nan = g.clone();
            let j = nan.pops[p].incoming[0];
            nan.projs[j].weight[5] = bad;
            let e = Deployment::new(&nan, config("loihi1.toml", 1))
                .expect_err("not finite")
                .to_string();
            let want = format!("weight 5 of projection `{}` is {bad}", nan.projs[j].name);
            assert!(e.contains(&want), "{e}");
        }
    }
}
