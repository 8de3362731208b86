//! The shipped model files against docs/model.md (parameter count, layer
//! grids, tensor shapes), and the input stage by hand: BTI quantile, ROI
//! crop, first-point-wins voxelisation and BTI step subsets.

use spikingrtnh::data::points::Points;
use spikingrtnh::graph::{NodeId, PopId};
use spikingrtnh::input::{self, bti_subsets, quantile_linear, roi_indices, voxelize};
use spikingrtnh::model::init;
use spikingrtnh::model::network::Network;
use spikingrtnh::model::topology::{OpName, Topology};
use spikingrtnh::model::weights::expected_tensors;

const WIDE: &str = include_str!("../../models/spikingrtnh-wide.toml");
const TINY: &str = include_str!("../../models/spikingrtnh-tiny.toml");

fn wide() -> Topology {
    Topology::from_toml(WIDE, "spikingrtnh-wide.toml").unwrap()
}

/// docs/model.md's layer table, counted by hand: (c_in, c_out, kernel volume,
/// has BN) per weighted layer.
fn reference_layers() -> Vec<(&'static str, usize, usize, usize, bool)> {
    vec![
        ("conv0_0", 4, 64, 27, true),
        ("conv1_0", 64, 64, 27, true),
        ("conv2_0", 64, 64, 27, true),
        ("conv0_1", 64, 128, 27, true),
        ("conv1_1", 128, 128, 27, true),
        ("conv2_1", 128, 128, 27, true),
        ("conv0_2", 128, 256, 27, true),
        ("conv1_2", 256, 256, 27, true),
        ("conv2_2", 256, 256, 27, true),
        ("toBEV_0", 64, 64, 24, true),
        ("toBEV_1", 128, 128, 12, true),
        ("toBEV_2", 256, 256, 6, true),
        ("convtrans2d_0", 64, 256, 9, true),
        ("convtrans2d_1", 128, 256, 36, true),
        ("convtrans2d_2", 256, 256, 144, true),
        ("conv_cls", 768, 8, 1, false),
        ("conv_box", 768, 28, 1, false),
        ("conv_dir_cls", 768, 8, 1, false),
    ]
}

#[test]
fn wide_model_has_the_reference_parameter_count() {
    let t = wide();
    let by_hand: usize = reference_layers()
        .iter()
        .map(|&(_, ci, co, k, bn)| ci * co * k + co + if bn { 4 * co + 1 } else { 0 })
        .sum();
    assert_eq!(by_hand, 17_256_763, "the table itself");
    assert_eq!(t.parameter_count(), 17_256_763);
    // The checkpoint's tensors hold the same number of values (a scalar
    // num_batches_tracked counts 1).
    let from_tensors: usize = expected_tensors(&t)
        .iter()
        .map(|e| e.shape.iter().product::<usize>())
        .sum();
    assert_eq!(from_tensors, 17_256_763);
    for (name, ci, co, _, bn) in reference_layers() {
        let l = &t.nodes[t.node(name).unwrap_or_else(|| panic!("layer {name}"))];
        assert_eq!(
            (l.in_channels, l.out_channels, l.bn.is_some()),
            (ci, co, bn),
            "{name}"
        );
    }
}

#[test]
fn wide_model_tensor_names_and_shapes_match_the_checkpoint() {
    let exp = expected_tensors(&wide());
    let shape = |n: &str| {
        exp.iter()
            .find(|e| e.name == n)
            .unwrap_or_else(|| panic!("{n} not expected"))
            .shape
            .clone()
    };
    assert_eq!(shape("backbone.conv0_0.conv.weight"), vec![64, 4, 3, 3, 3]);
    assert_eq!(shape("backbone.conv0_0.conv.bias"), vec![64]);
    assert_eq!(shape("backbone.bn2_2.bn1.running_var"), vec![256]);
    assert_eq!(
        shape("backbone.toBEV_0.conv.weight"),
        vec![64, 64, 24, 1, 1]
    );
    assert_eq!(
        shape("backbone.toBEV_2.conv.weight"),
        vec![256, 256, 6, 1, 1]
    );
    // ConvTranspose2d stores in x out.
    assert_eq!(
        shape("backbone.convtrans2d1.conv.weight"),
        vec![128, 256, 6, 6]
    );
    assert_eq!(shape("backbone.bnt2.bn1.weight"), vec![256]);
    assert_eq!(shape("backbone.bnBEV_1.bn1.bias"), vec![128]);
    assert_eq!(shape("backbone.conv_box.conv.weight"), vec![28, 768, 1, 1]);
    assert_eq!(shape("backbone.conv_dir_cls.conv.bias"), vec![8]);
    let nbt = exp
        .iter()
        .filter(|e| e.name.ends_with("num_batches_tracked"))
        .count();
    assert_eq!(nbt, 15, "one BatchNorm per activation site");
    assert!(exp
        .iter()
        .filter(|e| e.optional)
        .all(|e| e.name.ends_with("num_batches_tracked")));
}

#[test]
fn wide_model_layer_grids_match_the_reference() {
    let t = wide();
    assert_eq!(t.geometry.grid.dims(), [24, 80, 180]);
    let g = |n: &str| t.nodes[t.node(n).unwrap()].out_grid.dims();
    // Stage s of every branch b (`conv{b}_{s}`) and its BEV map `toBEV_{s}`.
    for (s, [z, y, x]) in [[24, 80, 180], [12, 40, 90], [6, 20, 45]]
        .into_iter()
        .enumerate()
    {
        for b in 0..3 {
            let n = format!("conv{b}_{s}");
            assert_eq!(g(&n), [z, y, x], "{n}");
        }
        assert_eq!(g(&format!("toBEV_{s}")), [1, y, x], "toBEV_{s}");
    }
    for n in ["convtrans2d_0", "convtrans2d_1", "convtrans2d_2", "concat"] {
        assert_eq!(g(n), [1, 80, 180], "{n}");
    }
    assert_eq!(t.nodes[t.node("concat").unwrap()].out_channels, 768);
    assert_eq!(t.head_grid().unwrap(), (80, 180));
    let sites = t.nodes.iter().filter(|n| n.activation.is_some()).count();
    assert_eq!(sites, 15, "15 activation sites");
    // Stage i+1 reads conv2_i; toBEV_i reads conv2_i too.
    let input = |n: &str| t.nodes[t.nodes[t.node(n).unwrap()].inputs[0]].name.clone();
    assert_eq!(input("conv0_1"), "conv2_0");
    assert_eq!(input("conv0_2"), "conv2_1");
    assert_eq!(input("toBEV_1"), "conv2_1");
    assert_eq!(input("convtrans2d_2"), "toBEV_2");
}

/// Synapses along one axis, counted by plain enumeration.
fn links(k: usize, s: usize, p: usize, transposed: bool, n_in: usize, n_out: usize) -> u64 {
    let mut n = 0;
    for i in 0..n_in as i64 {
        for kk in 0..k as i64 {
            let o = if transposed {
                i * s as i64 - p as i64 + kk
            } else {
                // i = o s - p + kk  =>  o = (i + p - kk) / s when divisible.
                let num = i + p as i64 - kk;
                if num < 0 || num % s as i64 != 0 {
                    continue;
                }
                num / s as i64
            };
            if o >= 0 && o < n_out as i64 {
                n += 1;
            }
        }
    }
    n
}

#[test]
fn wide_model_compiles_with_the_expected_synapses() {
    let t = wide();
    let map = init::random_tensors(&t, 0);
    let net = Network::new(t, &map).unwrap();
    let g = spikingrtnh::graph::SynapticGraph::compile(&net).unwrap();
    // Input + 15 LIF + 3 readouts; 15 projections + 3 readouts x 3 concat slices.
    assert_eq!(g.pops.len(), 19);
    assert_eq!(g.projs.len(), 24);
    let proj = |n: &str| {
        g.projs
            .iter()
            .find(|p| p.name == n)
            .unwrap_or_else(|| panic!("projection {n}"))
    };
    let c00 = links(3, 1, 1, false, 24, 24)
        * links(3, 1, 1, false, 80, 80)
        * links(3, 1, 1, false, 180, 180);
    assert_eq!(proj("conv0_0").synapses(), c00 * 4 * 64);
    let c01 = links(3, 2, 1, false, 24, 12)
        * links(3, 2, 1, false, 80, 40)
        * links(3, 2, 1, false, 180, 90);
    assert_eq!(proj("conv0_1").synapses(), c01 * 64 * 128);
    let ct2 = links(12, 4, 4, true, 20, 80) * links(12, 4, 4, true, 45, 180);
    assert_eq!(proj("convtrans2d_2").synapses(), ct2 * 256 * 256);
    assert_eq!(proj("toBEV_1").synapses(), 12 * 40 * 90 * 128 * 128);
    assert_eq!(
        proj("conv_box<-convtrans2d_1").synapses(),
        80 * 180 * 256 * 28
    );
    assert!(g.projs.iter().all(|p| p.op != OpName::Concat));
    // The two index spaces: 20 nodes (input, 15 LIF layers, the concat, 3
    // readouts) and 19 populations; the readouts come after the concat, so
    // their node and population indices differ by one.
    let t = &net.topology;
    assert_eq!(t.nodes.len(), 20);
    for p in g.pop_ids() {
        let n = g.node_of(p);
        assert_eq!(t.nodes[n].name, g.pops[p].name);
        assert_eq!(g.pop_of(n), Some(p));
    }
    let concat = t.node("concat").unwrap();
    assert_eq!(g.pop_of(concat), None);
    let cls = t.node("conv_cls").unwrap();
    assert_eq!(g.pop_of(cls).unwrap().index(), cls.index() - 1);
    assert_eq!(g.pop_of(NodeId::new(t.nodes.len())), None);
    assert_eq!(g.pop_of(NodeId::INPUT), Some(PopId::INPUT));
}

#[test]
fn tiny_model_parses_and_is_smaller() {
    let t = Topology::from_toml(TINY, "tiny").unwrap();
    assert_eq!(t.geometry.grid.dims(), [12, 40, 80]);
    assert!(t.parameter_count() < wide().parameter_count() / 10);
    assert_eq!(t.head_grid().unwrap(), (40, 80));
}

// ---- BTI quantile: torch.quantile(..., interpolation='linear') ----

#[test]
fn quantile_matches_torch_linear_interpolation() {
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-6 * b.abs().max(1.0);
    // torch.quantile(torch.tensor([1., 2., 3., 4.]), 0.5) == 2.5
    assert_eq!(quantile_linear(&[1.0, 2.0, 3.0, 4.0], 0.5), 2.5);
    // torch.quantile([1, 2, 3, 4, 5], 0.2) == 1.8 (pos 0.8)
    assert!(close(quantile_linear(&[1.0, 2.0, 3.0, 4.0, 5.0], 0.2), 1.8));
    let v = [0.1f32, 0.5, 0.9, 2.0, 3.0];
    // q = 1 - 0.8 (step 2 of r = 0.8): pos 0.8 -> 0.1 + 0.8 * 0.4 = 0.42
    assert!(close(quantile_linear(&v, 1.0 - 0.8), 0.42));
    // q = 1 - 0.8^2 = 0.36: pos 1.44 -> 0.5 + 0.44 * 0.4 = 0.676
    assert!(close(quantile_linear(&v, 1.0 - 0.8f64.powi(2)), 0.676));
    assert_eq!(quantile_linear(&v, 0.0), 0.1);
    assert_eq!(quantile_linear(&v, 1.0), 3.0);
    assert_eq!(quantile_linear(&v, 0.75), 2.0, "pos 3 exactly");
    assert_eq!(
        quantile_linear(&[1.0, 1.0, 5.0, 5.0], 0.5),
        3.0,
        "pos 1.5 between 1 and 5"
    );
    assert_eq!(
        quantile_linear(&[1.0, 1.0, 1.0, 5.0], 0.5),
        1.0,
        "pos 1.5 inside a tie"
    );
    assert_eq!(quantile_linear(&[7.0], 0.3), 7.0);
    assert!(quantile_linear(&[], 0.5).is_nan());
}

// ---- ROI crop and voxelisation (tiny geometry: 0.8 m voxels) ----

fn pts(rows: &[[f32; 4]]) -> Points {
    Points {
        cols: 4,
        data: rows.iter().flatten().copied().collect(),
    }
}

#[test]
fn voxelisation_keeps_the_first_point_of_a_voxel() {
    let t = Topology::from_toml(TINY, "tiny").unwrap();
    let geom = &t.geometry;
    // Both in voxel (iz, iy, ix) = (2, 20, 1): floor(2.1 / 0.8), floor(16.1 / 0.8), floor(1.0 / 0.8).
    let a = [1.0, 0.1, 0.1, 5.0];
    let b = [1.3, 0.5, 0.3, 9.0];
    let c = [10.0, -3.0, 1.0, 2.0]; // another voxel
    let site = ((2 * 40 + 20) * 80 + 1) as u32;
    for (rows, first) in [([a, b, c], a), ([b, a, c], b), ([a, c, b], a)] {
        let p = pts(&rows);
        let kept = roi_indices(geom, &p);
        assert_eq!(kept, vec![0, 1, 2]);
        let f = voxelize(geom, &p, &kept);
        assert_eq!(f.len(), 2, "two voxels");
        assert!(f.sites.windows(2).all(|w| w[0] < w[1]), "site ascending");
        let i = f
            .sites
            .iter()
            .position(|&s| s == site)
            .expect("the shared voxel");
        assert_eq!(
            &f.feats[i * 4..i * 4 + 4],
            &first,
            "first point in input order wins"
        );
    }
}

#[test]
fn points_on_the_roi_boundary_are_dropped() {
    let t = Topology::from_toml(TINY, "tiny").unwrap();
    let geom = &t.geometry;
    let rows = [
        [0.0, 0.0, 0.0, 1.0],    // x = min
        [64.0, 0.0, 0.0, 1.0],   // x = max
        [10.0, -16.0, 0.0, 1.0], // y = min
        [10.0, 16.0, 0.0, 1.0],  // y = max
        [10.0, 0.0, -2.0, 1.0],  // z = min
        [10.0, 0.0, 8.0, 1.0],   // z beyond max
        [-1.0, 0.0, 0.0, 1.0],   // outside
        [0.01, -15.99, -1.99, 1.0],
        [63.99, 15.99, 7.5, 1.0],
    ];
    let p = pts(&rows);
    assert_eq!(roi_indices(geom, &p), vec![7, 8]);
    let f = input::step_inputs(geom, &p, 1, None, "boundary")
        .unwrap()
        .remove(0);
    // The two corner points land in the first and last voxel of the grid.
    assert_eq!(f.sites, vec![0, (12 * 40 * 80 - 1) as u32]);
    // z = 7.6 is not exact in f32: whatever the ROI test says, it must not
    // reach a voxel past the grid.
    let edge = pts(&[[10.0, 0.0, 7.6, 1.0], [10.0, 0.0, 7.599999, 1.0]]);
    let f = input::step_inputs(geom, &edge, 1, None, "edge")
        .unwrap()
        .remove(0);
    assert!(f.sites.iter().all(|&s| (s as usize) < 12 * 40 * 80));
}

// ---- BTI step subsets ----

#[test]
fn bti_subsets_for_three_steps_at_r_0_8() {
    let t = Topology::from_toml(TINY, "tiny").unwrap();
    let geom = &t.geometry;
    // Ten points in distinct voxels, pw = 1..10, shuffled input order.
    let order = [3usize, 9, 0, 7, 5, 1, 8, 2, 6, 4];
    let rows: Vec<[f32; 4]> = order
        .iter()
        .map(|&k| [2.0 + 4.0 * k as f32, 0.5, 0.5, (k + 1) as f32])
        .collect();
    let p = pts(&rows);
    let kept = roi_indices(geom, &p);
    assert_eq!(kept.len(), 10);
    let s = bti_subsets(&p, &kept, 3, Some(0.8));
    // Step 2: q = 0.2, pos 1.8 -> threshold 2.8 -> pw 3..10 (8 points).
    // Step 3: q = 0.36, pos 3.24 -> threshold 4.24 -> pw 5..10 (6 points).
    assert_eq!(s.iter().map(Vec::len).collect::<Vec<_>>(), vec![10, 8, 6]);
    assert_eq!(s[0], kept, "step 1 sees every point");
    let pw = |idx: &Vec<usize>| idx.iter().map(|&i| p.row(i)[3]).collect::<Vec<_>>();
    assert!(pw(&s[1]).iter().all(|&v| v > 2.8));
    assert!(pw(&s[2]).iter().all(|&v| v > 4.24));
    assert!(s[1].windows(2).all(|w| w[0] < w[1]), "input order kept");
    let frames = input::step_inputs(geom, &p, 3, Some(0.8), "bti").unwrap();
    assert_eq!(
        frames.iter().map(|f| f.len()).collect::<Vec<_>>(),
        vec![10, 8, 6]
    );
    // Without a ratio every step repeats the full input.
    let frames = input::step_inputs(geom, &p, 3, None, "no-bti").unwrap();
    assert!(frames.iter().all(|f| *f == frames[0]) && frames[0].len() == 10);
}

#[test]
fn bti_threshold_is_strict() {
    let t = Topology::from_toml(TINY, "tiny").unwrap();
    // pw 1..5, r = 0.75: step 2 q = 0.25, pos 1.0 -> threshold exactly 2.0,
    // and pw = 2 is not above it. Step 3 q = 0.4375, pos 1.75 -> 2.75.
    let rows: Vec<[f32; 4]> = (0..5)
        .map(|k| [2.0 + 4.0 * k as f32, 0.5, 0.5, (k + 1) as f32])
        .collect();
    let p = pts(&rows);
    let kept = roi_indices(&t.geometry, &p);
    let s = bti_subsets(&p, &kept, 3, Some(0.75));
    assert_eq!(s, vec![vec![0, 1, 2, 3, 4], vec![2, 3, 4], vec![2, 3, 4]]);
    // r = 1 keeps everything (quantile 0 = min, strict: the minimum drops).
    let s = bti_subsets(&p, &kept, 2, Some(1.0));
    assert_eq!(s[1], vec![1, 2, 3, 4]);
}

/// Every way a checkpoint or tensor map can be wrong is told by its typed
/// problem, with the numbers, and the text stays the one users saw before.
#[test]
fn weight_errors_carry_typed_problems() {
    use spikingrtnh::error::{Error, TensorProblem};
    use spikingrtnh::model::weights::{load_from_bytes, to_bytes, Tensor};
    let t = Topology::from_toml(TINY, "spikingrtnh-tiny.toml").unwrap();
    let file = std::path::Path::new("ckpt.safetensors");
    let good = init::random_tensors(&t, 3);
    // Only the outcome, not the map: a failing assert then prints little.
    let load = |map: &spikingrtnh::model::weights::TensorMap| {
        load_from_bytes(&to_bytes(file, &t, map).unwrap(), file, &t).map(|m| m.len())
    };
    assert_eq!(load(&good).unwrap(), good.len());
    let conv = t.nodes.iter().find(|l| l.bn.is_some()).unwrap();
    let name = format!("{}.weight", conv.weight.as_ref().unwrap());
    let shape = good[&name].shape.clone();

    let mut map = good.clone();
    map.remove(&name);
    let err = load(&map).unwrap_err();
    match &err {
        Error::Tensor {
            name: n,
            problem: TensorProblem::Missing {
                expected, model, ..
            },
        } => assert!(n == &name && expected == &shape && model == &t.name),
        e => panic!("want Missing, got {e}"),
    }
    let want = format!(
        "tensor `{name}`: missing from ckpt.safetensors; model {} expects shape {shape:?}",
        t.name
    );
    assert_eq!(err.to_string(), want);

    let mut map = good.clone();
    map.insert("extra.weight".into(), Tensor::new(vec![1], vec![0.0]));
    assert!(matches!(load(&map).unwrap_err(),
        Error::Tensor { name, problem: TensorProblem::Unexpected { .. } } if name == "extra.weight"));

    let mut map = good.clone();
    let n = good[&name].data.len();
    map.insert(name.clone(), Tensor::new(vec![n], good[&name].data.clone()));
    match load(&map).unwrap_err() {
        Error::Tensor {
            problem: TensorProblem::Shape { expected, got, .. },
            ..
        } => assert_eq!((expected, got), (shape.clone(), vec![n])),
        e => panic!("want Shape, got {e}"),
    }

    let mut map = good.clone();
    map.get_mut(&name).unwrap().data[n - 1] = f32::NAN;
    assert!(matches!(load(&map).unwrap_err(),
        Error::Tensor { problem: TensorProblem::NonFinite { index, .. }, .. } if index == n - 1));

    // The network binds the map: a short weight and a negative variance.
    let w = name.clone();
    let mut map = good.clone();
    map.get_mut(&w).unwrap().data.pop();
    match Network::new(t.clone(), &map).map(|_| ()).unwrap_err() {
        Error::Tensor {
            name,
            problem:
                TensorProblem::Length {
                    layer,
                    expected,
                    got,
                },
        } => assert_eq!(
            (name, layer, got + 1),
            (w.clone(), conv.name.clone(), expected)
        ),
        e => panic!("want Length, got {e}"),
    }
    let var = format!("{}.running_var", conv.bn.as_ref().unwrap());
    let mut map = good.clone();
    map.get_mut(&var).unwrap().data[1] = -0.5;
    let err = Network::new(t.clone(), &map).map(|_| ()).unwrap_err();
    assert!(matches!(&err,
        Error::Tensor { problem: TensorProblem::NegativeVariance { channel: 1, value }, .. } if *value == -0.5));
    assert_eq!(
        err.to_string(),
        format!("tensor `{var}`: channel 1 is negative (-0.5)")
    );
    let mut map = good;
    map.remove(&var);
    assert!(matches!(Network::new(t, &map).map(|_| ()).unwrap_err(),
        Error::Tensor { name, problem: TensorProblem::Absent } if name == var));
}
