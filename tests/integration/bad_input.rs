//! Bad inputs give clear errors naming the file, tensor or key at fault;
//! odd but valid inputs (f16/f64 checkpoints, empty frames) just work.

use std::ffi::OsString;
use std::path::Path;
use std::process::Command;

use safetensors::tensor::TensorView;
use safetensors::Dtype;
use spikingrtnh::data::points::{read_points, write_points, Points};
use spikingrtnh::engine::{self, EngineKind, RunOptions};
use spikingrtnh::graph::SynapticGraph;
use spikingrtnh::input::{self, VoxelFrame};
use spikingrtnh::ledger::OpKind;
use spikingrtnh::model::init;
use spikingrtnh::model::network::Network;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::model::weights::{self, expected_tensors, Tensor, TensorMap};
use spikingrtnh::ops::Grid;

const TINY: &str = include_str!("../../models/spikingrtnh-tiny.toml");

fn tiny() -> Topology {
    Topology::from_toml(TINY, "spikingrtnh-tiny.toml").unwrap()
}

/// Parses a variant of the tiny model and returns the error text.
fn model_err(text: &str, source: &str) -> String {
    match Topology::from_toml(text, source) {
        Ok(_) => panic!("{source} must be rejected"),
        Err(e) => e.to_string(),
    }
}

fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(
            msg.contains(p),
            "error message {msg:?} should mention {p:?}"
        );
    }
}

// ---- model files ----

#[test]
fn model_unknown_key_is_named() {
    let text = TINY.replace("name = \"conv1_0\"\n", "name = \"conv1_0\"\nstrides = 2\n");
    let msg = model_err(&text, "unknown-key.toml");
    assert_mentions(&msg, &["unknown-key.toml", "strides"]);
    let text = TINY.replace("[neuron]\n", "[neuron]\nleak = 0.3\n");
    assert_mentions(
        &model_err(&text, "bad-neuron.toml"),
        &["bad-neuron.toml", "leak"],
    );
}

#[test]
fn model_missing_input_layer_is_named() {
    let text = TINY.replace("input = \"conv1_0\"", "input = \"conv1_9\"");
    let msg = model_err(&text, "missing-input.toml");
    assert_mentions(&msg, &["missing-input.toml", "conv2_0", "conv1_9"]);
    // A forward reference is also not an earlier layer.
    let text = TINY.replace("input = \"conv0_0\"", "input = \"conv2_0\"");
    assert_mentions(&model_err(&text, "fwd.toml"), &["conv1_0", "conv2_0"]);
}

#[test]
fn model_impossible_kernel_is_named() {
    // A 30-wide kernel without padding cannot apply to the 12-high grid.
    let text = TINY.replacen(
        "kernel = 3\nstride = 1\npadding = 1",
        "kernel = 30\nstride = 1\npadding = 0",
        1,
    );
    let msg = model_err(&text, "big-kernel.toml");
    assert_mentions(&msg, &["big-kernel.toml", "conv0_0", "12x40x80"]);
    let text = TINY.replacen("stride = 1\npadding = 1", "stride = 0\npadding = 1", 1);
    assert_mentions(
        &model_err(&text, "stride0.toml"),
        &["stride0.toml", "conv0_0"],
    );
}

#[test]
fn model_concat_of_mismatched_grids_names_both() {
    // toBEV_1 is 1x20x40, convtrans2d_0 is 1x40x80.
    let text = TINY.replace(
        r#"inputs = ["convtrans2d_0", "convtrans2d_1", "convtrans2d_2"]"#,
        r#"inputs = ["convtrans2d_0", "toBEV_1"]"#,
    );
    let msg = model_err(&text, "concat.toml");
    assert_mentions(&msg, &["concat.toml", "concat", "convtrans2d_0", "toBEV_1"]);
}

#[test]
fn model_head_channels_wrong_is_named() {
    let text = TINY.replace(
        "name = \"conv_box\"\nop = \"conv2d\"\ninput = \"concat\"\nout_channels = 28",
        "name = \"conv_box\"\nop = \"conv2d\"\ninput = \"concat\"\nout_channels = 27",
    );
    let msg = model_err(&text, "head.toml");
    assert_mentions(&msg, &["head.toml", "[head]", "conv_box", "27", "28"]);
    let text = TINY.replace("cls = \"conv_cls\"", "cls = \"conv_klass\"");
    assert_mentions(
        &model_err(&text, "head2.toml"),
        &["head2.toml", "conv_klass"],
    );
}

#[test]
fn model_file_that_does_not_exist_is_named() {
    let e = Topology::from_file(Path::new("/nonexistent/dir/model-x.toml")).unwrap_err();
    assert_mentions(&e.to_string(), &["model-x.toml"]);
}

// ---- checkpoints ----

fn save_raw(path: &Path, tensors: &[(String, Vec<usize>, Dtype, Vec<u8>)]) {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, s, d, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    std::fs::write(path, safetensors::serialize(views, None).unwrap()).unwrap();
}

/// The map as raw tensors of one dtype, with or without num_batches_tracked.
fn raw(
    t: &Topology,
    map: &TensorMap,
    dtype: Dtype,
    nbt: bool,
) -> Vec<(String, Vec<usize>, Dtype, Vec<u8>)> {
    let mut out: Vec<_> = map
        .iter()
        .map(|(n, ten)| {
            let bytes: Vec<u8> = match dtype {
                Dtype::F32 => ten.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                Dtype::F64 => ten
                    .data
                    .iter()
                    .flat_map(|&v| (v as f64).to_le_bytes())
                    .collect(),
                Dtype::F16 => ten
                    .data
                    .iter()
                    .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
                    .collect(),
                _ => unreachable!(),
            };
            (n.clone(), ten.shape.clone(), dtype, bytes)
        })
        .collect();
    if nbt {
        for e in expected_tensors(t).into_iter().filter(|e| e.optional) {
            out.push((e.name, vec![], Dtype::I64, 7i64.to_le_bytes().to_vec()));
        }
    }
    out
}

fn load_err(path: &Path, t: &Topology) -> String {
    match weights::load(path, t) {
        Ok(_) => panic!("{} must be rejected", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn checkpoint_missing_extra_and_misshaped_tensors_are_named() {
    let t = tiny();
    let map = init::random_tensors(&t, 3);
    let dir = tempfile::tempdir().unwrap();

    let mut missing = map.clone();
    missing.remove("backbone.bn1_1.bn1.running_var");
    let p = dir.path().join("missing.safetensors");
    weights::save(&p, &t, &missing).unwrap();
    assert_mentions(
        &load_err(&p, &t),
        &[
            "backbone.bn1_1.bn1.running_var",
            "missing.safetensors",
            "[16]",
        ],
    );

    let mut extra = map.clone();
    extra.insert(
        "backbone.conv9_9.conv.weight".into(),
        Tensor::new(vec![2], vec![0.0, 1.0]),
    );
    let p = dir.path().join("extra.safetensors");
    weights::save(&p, &t, &extra).unwrap();
    assert_mentions(
        &load_err(&p, &t),
        &["backbone.conv9_9.conv.weight", "extra.safetensors"],
    );

    let mut shaped = map.clone();
    let w = shaped.get_mut("backbone.conv0_0.conv.weight").unwrap();
    // Same number of values, wrong shape: still an error.
    w.shape = vec![8, 4, 9, 3, 1];
    let p = dir.path().join("shape.safetensors");
    weights::save(&p, &t, &shaped).unwrap();
    assert_mentions(
        &load_err(&p, &t),
        &[
            "backbone.conv0_0.conv.weight",
            "shape.safetensors",
            "[8, 4, 3, 3, 3]",
            "[8, 4, 9, 3, 1]",
        ],
    );

    let p = dir.path().join("garbage.safetensors");
    std::fs::write(&p, b"not a checkpoint at all").unwrap();
    assert_mentions(&load_err(&p, &t), &["garbage.safetensors"]);
    let e = weights::load(&dir.path().join("absent.safetensors"), &t).unwrap_err();
    assert_mentions(&e.to_string(), &["absent.safetensors"]);

    // A map missing a tensor is also refused when bound directly.
    let e = Network::new(t.clone(), &missing).unwrap_err();
    assert_mentions(&e.to_string(), &["backbone.bn1_1.bn1.running_var"]);
}

#[test]
fn checkpoint_non_finite_value_is_named() {
    let t = tiny();
    let mut map = init::random_tensors(&t, 3);
    map.get_mut("backbone.conv1_2.conv.bias").unwrap().data[5] = f32::NAN;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nan.safetensors");
    save_raw(&p, &raw(&t, &map, Dtype::F32, true));
    assert_mentions(
        &load_err(&p, &t),
        &["backbone.conv1_2.conv.bias", "nan.safetensors"],
    );
}

fn folded(t: &Topology, map: &TensorMap) -> Vec<Option<(Vec<u32>, Vec<u32>)>> {
    let net = Network::new(t.clone(), map).unwrap();
    net.layers
        .iter()
        .map(|l| {
            l.as_ref().map(|b| {
                (
                    b.weight.iter().map(|v| v.to_bits()).collect(),
                    b.bias.iter().map(|v| v.to_bits()).collect(),
                )
            })
        })
        .collect()
}

#[test]
fn f16_f64_checkpoints_and_num_batches_tracked_load_like_f32() {
    let t = tiny();
    let mut map = init::random_tensors(&t, 5);
    // Non-trivial BatchNorm statistics so that folding matters.
    for (n, ten) in map.iter_mut() {
        if n.ends_with("running_var") {
            ten.data
                .iter_mut()
                .enumerate()
                .for_each(|(i, v)| *v = 0.5 + 0.01 * i as f32);
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let reference = folded(&t, &map);

    for (name, nbt) in [
        ("f32-nbt.safetensors", true),
        ("f32-no-nbt.safetensors", false),
    ] {
        let p = dir.path().join(name);
        save_raw(&p, &raw(&t, &map, Dtype::F32, nbt));
        let loaded = weights::load(&p, &t).unwrap();
        assert_eq!(loaded, map, "{name}");
        assert_eq!(folded(&t, &loaded), reference, "{name}");
    }
    let p = dir.path().join("saved.safetensors");
    weights::save(&p, &t, &map).unwrap();
    assert_eq!(weights::load(&p, &t).unwrap(), map);

    // f64: every f32 value round-trips exactly.
    let p = dir.path().join("f64.safetensors");
    save_raw(&p, &raw(&t, &map, Dtype::F64, true));
    assert_eq!(
        folded(&t, &weights::load(&p, &t).unwrap()),
        reference,
        "f64"
    );

    // f16: equals the f32 checkpoint rounded to f16.
    let mut rounded = map.clone();
    for ten in rounded.values_mut() {
        ten.data
            .iter_mut()
            .for_each(|v| *v = half::f16::from_f32(*v).to_f32());
    }
    let p = dir.path().join("f16.safetensors");
    save_raw(&p, &raw(&t, &map, Dtype::F16, false));
    let loaded = weights::load(&p, &t).unwrap();
    assert_eq!(loaded, rounded, "f16 values");
    assert_eq!(folded(&t, &loaded), folded(&t, &rounded), "f16 network");
}

// ---- points files and frames ----

/// A version-1.0 `.npy` file built by hand.
fn npy_bytes(descr: &str, shape: &str, raw: &[u8]) -> Vec<u8> {
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    while (10 + dict.len() + 1) % 64 != 0 {
        dict.push(' ');
    }
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((dict.len() as u16).to_le_bytes());
    out.extend(dict.as_bytes());
    out.extend(raw);
    out
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn points_err(path: &Path) -> String {
    match read_points(path) {
        Ok(p) => panic!(
            "{} must be rejected, read {} points",
            path.display(),
            p.len()
        ),
        Err(e) => e.to_string(),
    }
}

#[test]
fn points_with_nan_wrong_columns_or_truncated_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("nan_frame.npy");
    std::fs::write(
        &p,
        npy_bytes(
            "<f4",
            "(2, 4)",
            &f32_bytes(&[1.0, 2.0, 0.5, 1.0, 3.0, f32::NAN, 0.5, 1.0]),
        ),
    )
    .unwrap();
    assert_mentions(&points_err(&p), &["nan_frame.npy", "row 1"]);
    // The writer refuses to produce such a file too.
    let bad = Points {
        cols: 4,
        data: vec![1.0, f32::INFINITY, 0.0, 1.0],
    };
    assert!(write_points(&dir.path().join("w.npy"), &bad).is_err());

    let p = dir.path().join("three_cols.npy");
    std::fs::write(&p, npy_bytes("<f4", "(2, 3)", &f32_bytes(&[1.0; 6]))).unwrap();
    assert_mentions(&points_err(&p), &["three_cols.npy", "columns"]);

    let p = dir.path().join("one_dim.npy");
    std::fs::write(&p, npy_bytes("<f4", "(8,)", &f32_bytes(&[1.0; 8]))).unwrap();
    assert_mentions(&points_err(&p), &["one_dim.npy"]);

    let p = dir.path().join("truncated.npy");
    let mut bytes = npy_bytes("<f4", "(10, 4)", &f32_bytes(&[1.0; 40]));
    bytes.truncate(bytes.len() - 13);
    std::fs::write(&p, bytes).unwrap();
    assert_mentions(&points_err(&p), &["truncated.npy", "truncated"]);

    let p = dir.path().join("header_only.npy");
    std::fs::write(&p, &b"\x93NUMPY\x01\x00\x40"[..]).unwrap();
    assert_mentions(&points_err(&p), &["header_only.npy"]);

    let p = dir.path().join("ints.npy");
    std::fs::write(&p, npy_bytes("<i4", "(1, 4)", &[0u8; 16])).unwrap();
    assert_mentions(&points_err(&p), &["ints.npy", "dtype"]);
}

#[test]
fn non_finite_points_in_memory_name_the_frame() {
    let t = tiny();
    let pts = Points {
        cols: 4,
        data: vec![10.0, 0.0, 1.0, 1.0, 10.0, f32::NAN, 1.0, 1.0],
    };
    let e = input::step_inputs(&t.geometry, &pts, 1, None, "frame_0042").unwrap_err();
    assert_mentions(&e.to_string(), &["frame_0042", "point 1"]);
    let pts = Points {
        cols: 3,
        data: vec![1.0; 6],
    };
    let e = input::step_inputs(&t.geometry, &pts, 1, None, "frame_3col").unwrap_err();
    assert_mentions(&e.to_string(), &["frame_3col", "columns"]);
}

#[test]
fn empty_frame_runs_with_zero_voxel_events() {
    let t = tiny();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty.npy");
    std::fs::write(&p, npy_bytes("<f4", "(0, 4)", &[])).unwrap();
    let pts = read_points(&p).unwrap();
    assert!(pts.is_empty());
    let mut map = init::random_tensors(&t, 1);
    let cal = input::step_inputs(
        &t.geometry,
        &input::simple::blob_points(&t.geometry, 2000, 2, 3),
        1,
        None,
        "calib",
    )
    .unwrap()
    .remove(0);
    init::calibrate(&t, &mut map, &cal, 1).unwrap();
    let inputs = input::step_inputs(&t.geometry, &pts, 2, Some(0.8), "empty.npy").unwrap();
    assert_eq!(inputs.len(), 2);
    assert!(inputs.iter().all(VoxelFrame::is_empty));
    let net = Network::new(t, &map).unwrap();
    let graph = SynapticGraph::compile(&net).unwrap();
    for kind in [EngineKind::Event, EngineKind::Dense] {
        let opts = RunOptions {
            threads: 2,
            record_spikes: true,
            ..RunOptions::default()
        };
        let r = engine::run(&graph, &inputs, kind, opts).unwrap();
        assert_eq!(r.voxels_per_step, vec![0, 0]);
        let c0 = graph.pop("conv0_0").unwrap();
        let l = r.ledger.layers[c0].total();
        assert_eq!(l.get(OpKind::SpikesIn), 0, "{kind:?}");
        assert_eq!(l.get(OpKind::Mac), 0, "{kind:?}");
        assert_eq!(r.ledger.total().get(OpKind::Mac), 0);
        // The calibrated rule's beta < 0 keeps unstimulated neurons silent.
        assert_eq!(r.ledger.total().get(OpKind::SpikesOut), 0, "{kind:?}");
        assert!(r
            .head
            .maps
            .iter()
            .all(|m| m.data.iter().all(|v| v.is_finite())));
    }
}

#[test]
fn steps_zero_and_ratio_out_of_range_are_errors() {
    let t = tiny();
    let pts = input::simple::blob_points(&t.geometry, 50, 1, 1);
    let e = input::step_inputs(&t.geometry, &pts, 0, None, "f").unwrap_err();
    assert_mentions(&e.to_string(), &["--steps"]);
    for r in [1.5, 0.0, -0.2, f64::NAN] {
        let e = input::step_inputs(&t.geometry, &pts, 3, Some(r), "f").unwrap_err();
        assert_mentions(&e.to_string(), &["--ratio"]);
    }
    assert!(input::step_inputs(&t.geometry, &pts, 3, Some(1.0), "f").is_ok());
    // The engine refuses zero steps and a voxel grid of the wrong shape.
    let map = init::random_tensors(&t, 1);
    let graph = SynapticGraph::compile(&Network::new(t, &map).unwrap()).unwrap();
    assert!(engine::run(&graph, &[], EngineKind::Event, RunOptions::default()).is_err());
    let wrong = VoxelFrame {
        grid: Grid::new(1, 2, 3),
        channels: 4,
        sites: vec![],
        feats: vec![],
    };
    let e = engine::run(&graph, &[wrong], EngineKind::Dense, RunOptions::default()).unwrap_err();
    assert_mentions(&e.to_string(), &["step 1", "1x2x3"]);
}

// ---- the CLI binary ----

struct CliFiles {
    _dir: tempfile::TempDir,
    model: std::path::PathBuf,
    weights: std::path::PathBuf,
    good_points: std::path::PathBuf,
    bad_points: std::path::PathBuf,
}

fn cli_files() -> CliFiles {
    let dir = tempfile::tempdir().unwrap();
    let model = dir.path().join("tiny.toml");
    std::fs::write(&model, TINY).unwrap();
    let t = tiny();
    let weights = dir.path().join("tiny.safetensors");
    weights::save(&weights, &t, &init::random_tensors(&t, 2)).unwrap();
    let good_points = dir.path().join("good_frame.npy");
    write_points(
        &good_points,
        &input::simple::blob_points(&t.geometry, 100, 1, 4),
    )
    .unwrap();
    let bad_points = dir.path().join("malformed_frame.npy");
    std::fs::write(
        &bad_points,
        b"\x93NUMPY\x01\x00garbage that is not a header",
    )
    .unwrap();
    CliFiles {
        _dir: dir,
        model,
        weights,
        good_points,
        bad_points,
    }
}

fn cli(args: &[OsString]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_spikingrtnh"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn cli_rejects_bad_points_steps_and_ratio_without_panicking() {
    let f = cli_files();
    let base = |model: &Path, points: &Path| -> Vec<OsString> {
        let mut v: Vec<OsString> = vec![
            "run".into(),
            "--model".into(),
            model.into(),
            "--weights".into(),
        ];
        v.extend([
            f.weights.clone().into(),
            "--points".into(),
            points.into(),
            "--threads".into(),
            "1".into(),
        ]);
        v
    };

    let (ok, err) = cli(&base(&f.model, &f.bad_points));
    assert!(!ok, "a malformed points file must fail");
    assert_mentions(&err, &["malformed_frame.npy"]);
    assert!(!err.contains("panicked"), "no panic: {err}");

    for (extra, needle) in [
        (["--steps", "0"], "--steps"),
        (["--ratio", "1.5"], "--ratio"),
    ] {
        let mut args = base(&f.model, &f.good_points);
        args.extend(extra.iter().map(OsString::from));
        let (ok, err) = cli(&args);
        assert!(!ok, "{extra:?} must fail");
        assert_mentions(&err, &[needle]);
        assert!(!err.contains("panicked"), "no panic: {err}");
    }

    // A checkpoint of another model: a tensor is named, no panic.
    let wide = f.model.with_file_name("wide.toml");
    std::fs::write(&wide, include_str!("../../models/spikingrtnh-wide.toml")).unwrap();
    let (ok, err) = cli(&base(&wide, &f.good_points));
    assert!(!ok);
    assert!(err.contains("tensor `backbone."), "{err}");
    assert!(!err.contains("panicked"), "no panic: {err}");
}
