//! The study workflow: the tools' counting rules on a small network computed
//! by hand, the energy breakdown, one process against merged shards (byte
//! for byte), resume without recomputation, refusal of a different study,
//! the output lock, and the synthetic weather rows.

use std::path::{Path, PathBuf};

use spikingrtnh::data::layout::{load_split, Layout};
use spikingrtnh::data::roi::Roi;
use spikingrtnh::data::synth::SynthConfig;
use spikingrtnh::data::weather::WeatherChoice;
use spikingrtnh::data::writer::{write_dataset, DatasetOptions};
use spikingrtnh::engine::{self, unpack, EngineKind, Readout, RunOptions};
use spikingrtnh::error::{Error, InputProblem, Setting};
use spikingrtnh::eval::Protocol;
use spikingrtnh::graph::SynapticGraph;
use spikingrtnh::input::VoxelFrame;
use spikingrtnh::ledger::energy::CostTable;
use spikingrtnh::ledger::estimate::{convention_ops, estimate, paper_counts, Convention};
use spikingrtnh::ledger::{OpCounts, OpKind};
use spikingrtnh::model::init::random_tensors;
use spikingrtnh::model::network::Network;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::ops::Grid;
use spikingrtnh::study::conditions::frame_conditions;
use spikingrtnh::study::config::{ConditionSource, Configuration, Shard, StudySpec};
use spikingrtnh::study::runner::{run_study, StudyInputs, StudyProgress};

use crate::common::{assert_mentions, one_class_head, small_model};

// ---- The tools' rules on a hand-sized network ----

/// Input 2 x 2 x 4 (z, y, x), 4 features. a: conv3d 4 -> 2, k 3, p 1, BN,
/// LIF. b: to_bev over z (kernel 2 x 1 x 1) 2 -> 2, LIF. c: ConvTranspose2d
/// 2 -> 2, k 3, s 1, p 1, LIF, on the 2 x 4 BEV grid. Heads: 1x1 convs of c
/// to 1 + 7 + 2 channels.
const NET: &str = r#"
[[layer]]
name = "a"
op = "conv3d"
input = "voxels"
out_channels = 2
kernel = 3
padding = 1
weight = "a"
bn = "bna"

[[layer]]
name = "b"
op = "to_bev"
input = "a"
out_channels = 2
weight = "b"

[[layer]]
name = "c"
op = "conv_transpose2d"
input = "b"
out_channels = 2
kernel = 3
stride = 1
padding = 1
weight = "c"

"#;

fn tools_run(steps: usize) -> (SynapticGraph, engine::RunResult) {
    let text = format!(
        "{}{NET}{}",
        small_model("tools", [4, 2, 2], "zero"),
        one_class_head("c")
    );
    let topo = Topology::from_toml(&text, "tools.toml").unwrap();
    let mut map = random_tensors(&topo, 7);
    // Biases that make some neurons fire and others not.
    for (name, v) in [
        ("a.bias", vec![0.45, 0.2]),
        ("b.bias", vec![0.3, 0.55]),
        ("c.bias", vec![0.5, 0.1]),
    ] {
        map.insert(
            name.into(),
            spikingrtnh::model::weights::Tensor::new(vec![2], v),
        );
    }
    let net = Network::new(topo, &map).unwrap();
    let graph = SynapticGraph::compile(&net).unwrap();
    let grid = Grid::new(2, 2, 4);
    let frame = |sites: Vec<u32>| VoxelFrame {
        grid,
        channels: 4,
        feats: sites
            .iter()
            .flat_map(|&s| [0.5 + s as f32, 0.25, 0.75, 1.5])
            .collect(),
        sites,
    };
    let inputs: Vec<VoxelFrame> = (0..steps)
        .map(|t| {
            frame(if t == 0 {
                vec![0, 5, 10, 15]
            } else {
                vec![5, 10]
            })
        })
        .collect();
    let opts = RunOptions {
        threads: 1,
        record_spikes: true,
        readout: Readout::Mean,
        ..RunOptions::default()
    };
    let run = engine::run(&graph, &inputs, EngineKind::Event, opts).unwrap();
    (graph, run)
}

fn layer(graph: &SynapticGraph, name: &str) -> usize {
    graph.pop(name).unwrap().index()
}

#[test]
fn tools_rules_match_hand_counts_on_a_small_network() {
    let steps = 2;
    let (graph, run) = tools_run(steps);
    let led = &run.ledger;
    let (a, b, c) = (layer(&graph, "a"), layer(&graph, "b"), layer(&graph, "c"));
    let heads = [
        layer(&graph, "cls"),
        layer(&graph, "box"),
        layer(&graph, "dir"),
    ];
    let sp = |p: usize, t: usize| led.layers[p].per_step[t].get(OpKind::SpikesOut) as f64;
    let get = |p: usize, t: usize, k: OpKind| led.layers[p].per_step[t].get(k) as f64;
    let spikes: f64 = (0..steps).map(|t| sp(a, t) + sp(b, t) + sp(c, t)).sum();
    assert!(spikes > 0.0, "the test network must spike");
    // Ones-kernel counts by hand. b (kernel over the whole z, no padding):
    // a spike of a reaches one BEV site x 2 channels. Heads (1x1): a spike
    // of c reaches one site x (1 + 7 + 2) channels. c (3x3, s 1, p 1 on
    // 2 x 4): a spike of b at (y, x) reaches ny(y) x nx(x) sites x 2.
    let rec = run.spikes.as_ref().unwrap();
    for t in 0..steps {
        assert_eq!(get(b, t, OpKind::SynapticAc), 2.0 * sp(a, t));
        let heads_ac: f64 = heads.iter().map(|&h| get(h, t, OpKind::SynapticAc)).sum();
        assert_eq!(heads_ac, 10.0 * sp(c, t));
        let mut want_c = 0.0;
        for &s in &rec.per_pop[b][t] {
            let (site, _) = unpack(s);
            let (y, x) = (site / 4, site % 4);
            let ny = [y as i64 - 1, y as i64, y as i64 + 1]
                .iter()
                .filter(|v| (0..2).contains(*v))
                .count();
            let nx = [x as i64 - 1, x as i64, x as i64 + 1]
                .iter()
                .filter(|v| (0..4).contains(*v))
                .count();
            want_c += (ny * nx * 2) as f64;
        }
        assert_eq!(get(c, t, OpKind::SynapticAc), want_c);
    }
    let exact_ac: f64 = (0..graph.pops.len())
        .map(|p| {
            (0..steps)
                .map(|t| get(p, t, OpKind::SynapticAc))
                .sum::<f64>()
        })
        .sum();
    let exact_mac: f64 = (0..steps).map(|t| get(a, t, OpKind::Mac)).sum();
    // Exact first-layer MACs: 4 features x in-range synapses x 2 channels of
    // each voxel. Voxel sites 0, 5, 10, 15 of the 2 x 2 x 4 grid: every
    // voxel reaches 2 (z) x 2 (y) x nx(x) sites; x = 0, 1, 2, 3 -> nx 2,3,3,2.
    assert_eq!(
        exact_mac,
        4.0 * 2.0 * (4.0 * (2.0 + 3.0 + 3.0 + 2.0) + 4.0 * (3.0 + 3.0))
    );
    let total = |conv: Convention| {
        let o = convention_ops(&graph, led, conv);
        o.iter()
            .flatten()
            .fold((0.0, 0.0), |(m, a), x| (m + x.mac, a + x.ac))
    };
    // SpikingJelly: first layer dense, 16 sites x 2 x 4 x 27 per step; ACs
    // the ones-kernel counts = exact.
    let (sj_mac, sj_ac) = total(Convention::SpikingJelly);
    assert_eq!(sj_mac, steps as f64 * 16.0 * 2.0 * 4.0 * 27.0);
    assert_eq!(sj_ac, exact_ac);
    // NeuroBench: the non-zero-input MACs (= exact), ACs without the
    // ConvTranspose2d layer c.
    let (nb_mac, nb_ac) = total(Convention::NeuroBench);
    assert_eq!(nb_mac, exact_mac);
    let c_ac: f64 = (0..steps).map(|t| get(c, t, OpKind::SynapticAc)).sum();
    assert_eq!(nb_ac, exact_ac - c_ac);
    // syops per step: a: MAC 3456 dense + 32 bias + 64 BN + 32 LIF, AC 32
    // (LIF); b: AC rate_a x (64 + 16) + 16, MAC 16; c: AC rate_b x
    // (16 x 2 x 9 + 16) + 16, MAC 16; heads: AC rate_c x (dense + bias) =
    // rate_c x ((16 + 8) + (112 + 56) + (32 + 16)).
    let (sy_mac, sy_ac) = total(Convention::Syops);
    let mut want_ac = 0.0;
    for t in 0..steps {
        want_ac += 32.0;
        want_ac += sp(a, t) / 32.0 * 80.0 + 16.0;
        want_ac += sp(b, t) / 16.0 * 304.0 + 16.0;
        want_ac += sp(c, t) / 16.0 * 240.0;
    }
    assert!(
        (sy_ac - want_ac).abs() < 1e-9 * want_ac,
        "{sy_ac} vs {want_ac}"
    );
    assert_eq!(
        sy_mac,
        steps as f64 * (3456.0 + 32.0 + 64.0 + 32.0 + 16.0 + 16.0)
    );
    // The paper's rule: first layer 3456 + thop BN 4 x 32 per step, ACs
    // rate x dense without bias: b 64, c 288, heads 160.
    let (pp_mac, pp_ac) = total(Convention::Paper);
    assert_eq!(pp_mac, steps as f64 * (3456.0 + 128.0));
    let want: f64 = (0..steps)
        .map(|t| sp(a, t) / 32.0 * 64.0 + sp(b, t) / 16.0 * 288.0 + sp(c, t) / 16.0 * 160.0)
        .sum();
    assert!((pp_ac - want).abs() < 1e-9 * want.max(1.0));
    // ... and equals the older estimate's figures.
    let e = estimate(&graph, led, &CostTable::horowitz_45nm());
    assert!((e.mac - pp_mac).abs() < 1e-6 && (e.ac - pp_ac).abs() < 1e-6 * pp_ac.max(1.0));
}

#[test]
fn paper_estimate_prices_every_op_kind_and_matches_the_45nm_figure() {
    let (graph, run) = tools_run(3);
    let pc = paper_counts(&graph, &run.ledger);
    let mut sum = [0.0f64; 8];
    for l in &pc {
        for s in l {
            for k in 0..8 {
                sum[k] += s[k];
            }
        }
    }
    let e = estimate(&graph, &run.ledger, &CostTable::horowitz_45nm());
    let j = CostTable::horowitz_45nm().joules_f64(&sum);
    assert!((j - e.energy_j).abs() <= 1e-12 * e.energy_j.max(1e-30));
    // Every non-input neuron updated every step in the paper's estimate.
    let neurons: u64 = graph.pops.iter().skip(1).map(|p| p.neurons() as u64).sum();
    assert_eq!(sum[OpKind::UpdatesWithInput as usize], 3.0 * neurons as f64);
    // A table pricing neuron updates sees them in both figures.
    let loihi = CostTable {
        update_with_input_pj: 81.0,
        ..CostTable::horowitz_45nm()
    };
    assert!(loihi.joules_f64(&sum) > j);
}

#[test]
fn energy_breakdown_sums_to_the_total_and_names_every_priced_kind() {
    let mut c = OpCounts::default();
    for (i, k) in OpKind::ALL.iter().enumerate() {
        c.add(*k, 1000 + 37 * i as u64);
    }
    let t = CostTable {
        mac_pj: 23.6,
        ac_pj: 23.6,
        update_with_input_pj: 81.0,
        update_without_input_pj: 80.0,
        idle_neuron_pj: 52.0,
        bias_add_pj: 0.1,
        spike_out_pj: 1.7,
        weight_read_pj: 5.0,
        membrane_access_pj: 2.0,
    };
    let b = t.breakdown(&c);
    let sum: f64 = b.iter().map(|i| i.joules).sum();
    assert!((sum - t.joules(&c)).abs() <= 1e-12 * sum);
    let w = b.iter().find(|i| i.kind == "weight_reads").unwrap();
    assert_eq!(
        w.ops,
        (c.get(OpKind::Mac) + c.get(OpKind::SynapticAc)) as f64
    );
    assert_eq!(b.len(), 9);
}

// ---- The study end to end on the tiny model ----

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// A small mixed-weather synthetic data set: 14 frames, half in test.
fn dataset(dir: &Path) -> spikingrtnh::data::writer::DatasetSummary {
    let cfg = SynthConfig {
        weather: WeatherChoice::Mixed,
        ..SynthConfig::with_seed(11)
    };
    let opts = DatasetOptions {
        out: dir.to_path_buf(),
        frames: 14,
        test_fraction: 0.5,
        threads: 2,
        frames_per_seq: 5,
    };
    write_dataset(&cfg, &opts, &|| {}).unwrap()
}

/// A fresh temporary directory with the data set written into `data/`.
fn temp_dataset() -> (
    tempfile::TempDir,
    std::path::PathBuf,
    spikingrtnh::data::writer::DatasetSummary,
) {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    let summary = dataset(&data);
    (root, data, summary)
}

fn spec(data: &Path) -> StudySpec {
    StudySpec {
        model: repo("models/spikingrtnh-tiny.toml"),
        weights: repo("models/spikingrtnh-tiny-snn.safetensors"),
        ann_weights: Some(repo("models/spikingrtnh-tiny-ann.safetensors")),
        data: data.to_path_buf(),
        sparse_dir: None,
        split: "test".into(),
        steps: vec![1, 2],
        ratios: vec![0.8],
        readouts: vec![Readout::Mean, Readout::Last],
        costs: vec![
            repo("models/energy-45nm.toml"),
            repo("models/energy-loihi.toml"),
        ],
        conditions: ConditionSource::Synth {
            seed: 11,
            frames_per_seq: 5,
        },
        heatmap_layer: None,
        heatmap_frame: None,
        protocol: Protocol::KRadarRevised,
        deploy: None,
    }
}

#[derive(Default)]
struct Count {
    computed: std::sync::atomic::AtomicUsize,
    resumed: std::sync::atomic::AtomicUsize,
}

impl StudyProgress for Count {
    fn start(&self, _: &[Configuration], _: usize) {}
    fn done(&self, _: usize, resumed: bool) {
        let c = if resumed {
            &self.resumed
        } else {
            &self.computed
        };
        c.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }
}

#[test]
fn study_shards_merge_resume_and_refusal() {
    let (root, data, summary) = temp_dataset();
    let spec = spec(&data);
    let inputs = StudyInputs::load(&spec).unwrap();
    let nf = inputs.frames.len();
    let nc = inputs.configurations.len();
    assert!(nf >= 3, "the test split needs frames with objects");
    // ANN, T=1, T=2 r=0.8 under mean and last.
    assert_eq!(nc, 4);

    // One process, 2 workers.
    let one = root.path().join("one");
    let p = Count::default();
    let c = run_study(&inputs, Shard::ALL, &one, 2, &p).unwrap();
    assert_eq!((c.computed, c.resumed), (nf * nc, 0));
    for f in [
        "study.json",
        "study.md",
        "study.csv",
        "layers.csv",
        "ap_energy.png",
        "layers_energy.png",
        "firing_rate.png",
        "spike_heatmap.png",
    ] {
        assert!(one.join(f).is_file(), "{f} missing");
    }

    // Two shards (1 worker each) merged.
    let s1 = root.path().join("s1");
    let s2 = root.path().join("s2");
    let c1 = run_study(&inputs, Shard { k: 1, n: 2 }, &s1, 1, &Count::default()).unwrap();
    let c2 = run_study(&inputs, Shard { k: 2, n: 2 }, &s2, 1, &Count::default()).unwrap();
    assert_eq!(c1.frames + c2.frames, nf);
    assert!(!s1.join("study.json").exists(), "a shard writes no tables");
    let merged = root.path().join("merged");
    spikingrtnh::study::merge::merge(&[s2.clone(), s1.clone()], &merged).unwrap();
    for f in ["study.json", "study.csv", "layers.csv", "study.md"] {
        let a = std::fs::read(one.join(f)).unwrap();
        let b = std::fs::read(merged.join(f)).unwrap();
        assert!(a == b, "{f} differs between one process and merged shards");
    }
    // Merging an incomplete set is refused.
    let e = spikingrtnh::study::merge::merge(std::slice::from_ref(&s1), &root.path().join("m2"))
        .unwrap_err();
    assert!(
        matches!(&e, Error::Setting { setting: Setting::Merge, value, .. } if value == "2/2"),
        "{e}"
    );

    // The integer counts in study.json are the sums of the records.
    let v: serde_json::Value =
        serde_json::from_slice(&std::fs::read(one.join("study.json")).unwrap()).unwrap();
    let t1 = &v["configurations"][1];
    assert_eq!(t1["configuration"]["key"], "snn-t1");
    let mut ac = 0u64;
    for f in &inputs.frames {
        let r = spikingrtnh::study::record::FrameRecord::read(
            &spikingrtnh::study::record::record_path(&one, "snn-t1", &f.seq, &f.name),
        )
        .unwrap();
        ac += r
            .counts
            .iter()
            .flatten()
            .map(|k| k[OpKind::SynapticAc as usize])
            .sum::<u64>();
    }
    assert_eq!(t1["counts_total"]["synaptic_ac"].as_u64().unwrap(), ac);
    // Readout last does less head work than mean at T = 2.
    let mean = &v["configurations"][2];
    let last = &v["configurations"][3];
    assert_eq!(last["configuration"]["readout"], "last");
    assert!(
        last["counts_total"]["synaptic_ac"].as_u64() < mean["counts_total"]["synaptic_ac"].as_u64()
    );

    // Resume: nothing recomputed; a deleted record is redone alone.
    let again = run_study(&inputs, Shard::ALL, &one, 2, &Count::default()).unwrap();
    assert_eq!((again.computed, again.resumed), (0, nf * nc));
    let f0 = &inputs.frames[0];
    std::fs::remove_file(spikingrtnh::study::record::record_path(
        &one,
        "snn-t2-r0.8-last",
        &f0.seq,
        &f0.name,
    ))
    .unwrap();
    let again = run_study(&inputs, Shard::ALL, &one, 1, &Count::default()).unwrap();
    assert_eq!((again.computed, again.resumed), (1, nf * nc - 1));
    assert_eq!(
        std::fs::read(one.join("study.json")).unwrap(),
        std::fs::read(merged.join("study.json")).unwrap()
    );

    // Different settings into the same directory are refused, naming them.
    let mut other = spec.clone();
    other.ratios = vec![0.9];
    let oi = StudyInputs::load(&other).unwrap();
    let differing = |e: Error| match e {
        Error::Mismatch { path, differs, .. } => {
            assert_eq!(path, one);
            differs
        }
        e => panic!("not a mismatch: {e}"),
    };
    let e = run_study(&oi, Shard::ALL, &one, 1, &Count::default()).unwrap_err();
    let d = differing(e);
    assert!(d.iter().any(|d| d.contains("ratios")), "{d:?}");
    // A different shard too.
    let e = run_study(&inputs, Shard { k: 1, n: 2 }, &one, 1, &Count::default()).unwrap_err();
    let d = differing(e);
    assert!(d.iter().any(|d| d.contains("shard")), "{d:?}");

    // A live lock keeps a second process out; a stale one is taken over.
    std::fs::write(one.join(".study.lock"), format!("{}\n", std::process::id())).unwrap();
    let e = run_study(&inputs, Shard::ALL, &one, 1, &Count::default()).unwrap_err();
    assert!(
        matches!(&e, Error::Locked { lock, .. } if *lock == one.join(".study.lock")),
        "{e}"
    );
    std::fs::write(one.join(".study.lock"), "999999999\n").unwrap();
    run_study(&inputs, Shard::ALL, &one, 1, &Count::default()).unwrap();
    assert!(!one.join(".study.lock").exists());

    // The synthetic weather rows are the weather each frame was drawn with.
    let layout = Layout::synth(&data);
    let frames = load_split(
        &layout,
        "test",
        &Roi {
            x: [0.0, 64.0],
            y: [-16.0, 16.0],
            z: [-2.0, 7.6],
            voxel: 0.8,
        },
    )
    .unwrap();
    let conds = frame_conditions(
        &layout,
        &frames,
        &ConditionSource::Synth {
            seed: 11,
            frames_per_seq: 5,
        },
    )
    .unwrap();
    for (f, c) in frames.iter().zip(&conds) {
        let seq: u64 = f.seq.parse().unwrap();
        let rdr: u64 = f.header.rdr_idx.parse().unwrap();
        let i = (seq - 1) * 5 + rdr - 1;
        let w = summary
            .written
            .iter()
            .find(|s| s.frame_index == i)
            .unwrap()
            .weather;
        assert_eq!(c.as_deref(), Some(w.name()));
    }
    // A shard with one frame record deleted: the merge names that frame.
    let frames_dir = s1.join("frames");
    let record = walkdir_first_json(&frames_dir);
    std::fs::remove_file(&record).unwrap();
    let e = spikingrtnh::study::merge::merge(&[s2, s1], &root.path().join("m3")).unwrap_err();
    assert!(
        matches!(&e, Error::Input { problem: InputProblem::RecordMissing { seq, name, .. }, .. }
            if record.ends_with(format!("{seq}/{}.json", name.trim_end_matches(".txt")))),
        "{e}"
    );
    assert!(e.to_string().contains("rerun that shard"), "{e}");
}

#[test]
fn shard_and_sweep_arguments_are_checked() {
    for bad in ["0/2", "3/2", "1-2", "a/2", "1/0"] {
        let e = Shard::parse(bad).unwrap_err();
        assert!(
            matches!(&e, Error::Setting { setting: Setting::Shard, value, .. } if value == bad),
            "{e}"
        );
    }
    let s = Shard::parse("2/3").unwrap();
    assert!(s.has(1) && s.has(4) && !s.has(0));
    let root = tempfile::tempdir().unwrap();
    let mut sp = spec(root.path());
    sp.ratios = vec![1.5];
    let setting = |sp: &StudySpec| match sp.validate() {
        Err(Error::Setting { setting, .. }) => setting,
        r => panic!("not a setting error: {r:?}"),
    };
    assert_eq!(setting(&sp), Setting::Ratios);
    sp.ratios = vec![0.8];
    sp.steps = vec![0];
    assert_eq!(setting(&sp), Setting::Steps);
    sp.steps = vec![1];
    sp.readouts = vec![];
    assert_eq!(setting(&sp), Setting::Readout);
}

#[test]
fn bad_study_inputs_name_the_flag_or_file() {
    let root = tempfile::tempdir().unwrap();
    let data = root.path().join("data");
    // Missing data set: the split file is named.
    let e = match StudyInputs::load(&spec(&data)) {
        Err(e) => e.to_string(),
        Ok(_) => panic!("a missing split must be an error"),
    };
    assert!(e.contains("test.txt"), "{e}");
    dataset(&data);
    // The error of loading the spec with one edit.
    let load_err = |edit: &dyn Fn(&mut StudySpec)| {
        let mut s = spec(&data);
        edit(&mut s);
        StudyInputs::load(&s).err().unwrap()
    };
    let e = load_err(&|s| s.heatmap_layer = Some("no_such_layer".into()));
    assert!(
        matches!(&e, Error::Setting { setting: Setting::HeatmapLayer, value, .. } if value == "no_such_layer"),
        "{e}"
    );
    let e = load_err(&|s| s.heatmap_frame = Some("9,99999_99999".into()));
    assert!(
        matches!(&e, Error::Setting { setting: Setting::HeatmapFrame, value, .. } if value == "9,99999_99999"),
        "{e}"
    );
    let missing = root.path().join("missing.toml");
    let e = load_err(&|s| s.costs = vec![missing.clone()]).to_string();
    assert!(e.contains("missing.toml"), "{e}");
    // A directory that is not a study's is refused, not overwritten.
    let out = root.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("study-manifest.json"), "not json").unwrap();
    let inputs = StudyInputs::load(&spec(&data)).unwrap();
    let e = run_study(&inputs, Shard::ALL, &out, 1, &Count::default())
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &["study-manifest.json", "not a study manifest"]);
}

#[test]
fn conditions_come_from_kradar_descriptions_or_a_file() {
    let (root, data, _) = temp_dataset();
    let layout = Layout::synth(&data);
    let roi = Roi {
        x: [0.0, 64.0],
        y: [-16.0, 16.0],
        z: [-2.0, 7.6],
        voxel: 0.8,
    };
    let frames = load_split(&layout, "test", &roi).unwrap();
    // K-Radar's description.txt: road type, time, weather; sequence 2 has none.
    std::fs::write(
        data.join("1").join("description.txt"),
        "city,day,heavysnow\n",
    )
    .unwrap();
    std::fs::write(
        data.join("3").join("description.txt"),
        "highway,night,normal",
    )
    .unwrap();
    let c = frame_conditions(&layout, &frames, &ConditionSource::Auto).unwrap();
    for (f, c) in frames.iter().zip(&c) {
        let want = match f.seq.as_str() {
            "1" => Some("heavysnow"),
            "3" => Some("normal"),
            _ => None,
        };
        assert_eq!(c.as_deref(), want, "frame {},{}", f.seq, f.name);
    }
    // A conditions file; a malformed line names the file and line.
    let f0 = &frames[0];
    let path = root.path().join("cond.txt");
    std::fs::write(
        &path,
        format!("# seq,name,condition\n{},{},fog\n", f0.seq, f0.name),
    )
    .unwrap();
    let c = frame_conditions(&layout, &frames, &ConditionSource::File(path.clone())).unwrap();
    assert_eq!(c[0].as_deref(), Some("fog"));
    assert!(c[1..].iter().all(Option::is_none));
    std::fs::write(&path, "1,00001_00001.txt\n").unwrap();
    let e = frame_conditions(&layout, &frames, &ConditionSource::File(path))
        .unwrap_err()
        .to_string();
    assert_mentions(&e, &["cond.txt:1", "seq,name,condition"]);
}

/// `--deploy`: each SNN configuration with the mean readout also runs as a
/// fixed-point deployment; its record holds exactly what a direct
/// `Deployment::run` of the frame gives, the tables show it, and a study
/// without deployment cannot be reused for one.
#[test]
fn study_deploy_records_the_fixed_point_run_of_every_frame() {
    use spikingrtnh::study::record::{record_path, FrameRecord};
    let (root, data, _) = temp_dataset();
    let mut plain = spec(&data);
    plain.ann_weights = None;
    plain.steps = vec![1];
    plain.readouts = vec![Readout::Mean];
    plain.costs = vec![];
    let plain_out = root.path().join("plain");
    let inputs = StudyInputs::load(&plain).unwrap();
    run_study(&inputs, Shard::ALL, &plain_out, 1, &Count::default()).unwrap();

    let mut dep = plain.clone();
    dep.deploy = Some(repo("models/hw/loihi2.toml"));
    let inputs = StudyInputs::load(&dep).unwrap();
    assert_eq!(inputs.configurations.len(), 1);
    // Into the directory of the study without deployment: refused.
    let err = run_study(&inputs, Shard::ALL, &plain_out, 1, &Count::default()).unwrap_err();
    assert!(err.to_string().contains("deploy"), "{err}");
    let out = root.path().join("dep");
    run_study(&inputs, Shard::ALL, &out, 1, &Count::default()).unwrap();
    let c = &inputs.configurations[0];
    let d = inputs.deployment.as_ref().unwrap();
    let plan = inputs.plan(c);
    for f in &inputs.frames {
        let rec = FrameRecord::read(&record_path(&out, &c.key, &f.seq, &f.name)).unwrap();
        let got = rec.deploy.expect("a deployed record");
        let pts = spikingrtnh::data::points::read_points(&f.points_path).unwrap();
        let vin = plan
            .inputs(&pts, &inputs.frame_options(c, 1), "frame")
            .unwrap();
        let want = d.run(&plan.graph, &vin).unwrap();
        assert_eq!(got.chip_energy_j, want.totals.chip_energy_j);
        assert_eq!(got.host_energy_j, want.totals.host_energy_j);
        assert_eq!(got.latency_s, want.totals.latency_s);
        assert!(got.chip_energy_j > 0.0 && got.latency_s > 0.0);
        // The float counts of the record are the plain study's.
        let plain_rec =
            FrameRecord::read(&record_path(&plain_out, &c.key, &f.seq, &f.name)).unwrap();
        assert_eq!(rec.counts, plain_rec.counts);
        assert_eq!(rec.detections, plain_rec.detections);
    }
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(md.contains("Deployed in fixed point on"), "{md}");
    let csv = std::fs::read_to_string(out.join("study.csv")).unwrap();
    assert!(csv
        .lines()
        .next()
        .unwrap()
        .ends_with("deploy_identical_share"));
    let plain_csv = std::fs::read_to_string(plain_out.join("study.csv")).unwrap();
    assert!(!plain_csv.contains("deploy_"));
}

/// The first `.json` file below `dir` (depth-first, sorted), for tests that
/// damage one study record.
fn walkdir_first_json(dir: &Path) -> PathBuf {
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    entries.sort();
    for p in entries {
        if p.is_dir() {
            return walkdir_first_json(&p);
        }
        if p.extension().is_some_and(|x| x == "json") {
            return p;
        }
    }
    panic!("no record under {}", dir.display());
}
