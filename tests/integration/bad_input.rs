//! Bad inputs give clear errors naming the file, tensor or key at fault;
//! odd but valid inputs (f16/f64 checkpoints, empty frames) just work.

use std::ffi::OsString;
use std::path::Path;
use std::process::Command;

use safetensors::tensor::TensorView;
use safetensors::Dtype;
use spikingrtnh::data::points::{read_points, write_points, Points};
use spikingrtnh::engine::{self, EngineKind, RunOptions};
use spikingrtnh::error::{Error, InputProblem, Place, Setting};
use spikingrtnh::graph::SynapticGraph;
use spikingrtnh::input::{self, VoxelFrame};
use spikingrtnh::ledger::OpKind;
use spikingrtnh::model::init;
use spikingrtnh::model::network::Network;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::model::weights::{self, expected_tensors, Tensor, TensorMap};
use spikingrtnh::ops::Grid;

use crate::common::{assert_mentions, f32_bytes, npy_bytes, temp_file};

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

/// Parses a variant of the tiny model and returns where the error is: the
/// file, the place and the problem.
fn model_fault(text: &str, source: &str) -> (String, Place, String) {
    match Topology::from_toml(text, source) {
        Ok(_) => panic!("{source} must be rejected"),
        Err(Error::Model {
            file,
            place,
            problem,
        }) => (file, place, problem),
        Err(e) => panic!("{source}: not a model error: {e}"),
    }
}

fn layer(name: &str) -> Place {
    Place::Layer(name.to_string())
}

// ---- model files ----

#[test]
fn model_unknown_key_is_named() {
    let text = TINY.replace("name = \"conv1_0\"\n", "name = \"conv1_0\"\nstrides = 2\n");
    let (file, place, problem) = model_fault(&text, "unknown-key.toml");
    assert_eq!((file.as_str(), place), ("unknown-key.toml", Place::File));
    assert_mentions(&problem, &["strides"]);
    // The whole message, as users read it.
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
    let (file, place, problem) = model_fault(&text, "missing-input.toml");
    assert_eq!(
        (file.as_str(), place),
        ("missing-input.toml", layer("conv2_0"))
    );
    assert_mentions(&problem, &["conv1_9"]);
    // A forward reference is also not an earlier layer.
    let text = TINY.replace("input = \"conv0_0\"", "input = \"conv2_0\"");
    let (_, place, problem) = model_fault(&text, "fwd.toml");
    assert_eq!(place, layer("conv1_0"));
    assert_mentions(&problem, &["conv2_0"]);
}

#[test]
fn model_impossible_kernel_is_named() {
    // A 30-wide kernel without padding cannot apply to the 12-high grid.
    let text = TINY.replacen(
        "kernel = 3\nstride = 1\npadding = 1",
        "kernel = 30\nstride = 1\npadding = 0",
        1,
    );
    let (file, place, problem) = model_fault(&text, "big-kernel.toml");
    assert_eq!(
        (file.as_str(), place),
        ("big-kernel.toml", layer("conv0_0"))
    );
    assert_mentions(&problem, &["12x40x80"]);
    let text = TINY.replacen("stride = 1\npadding = 1", "stride = 0\npadding = 1", 1);
    let (file, place, _) = model_fault(&text, "stride0.toml");
    assert_eq!((file.as_str(), place), ("stride0.toml", layer("conv0_0")));
}

#[test]
fn model_concat_of_mismatched_grids_names_both() {
    // toBEV_1 is 1x20x40, convtrans2d_0 is 1x40x80.
    let text = TINY.replace(
        r#"inputs = ["convtrans2d_0", "convtrans2d_1", "convtrans2d_2"]"#,
        r#"inputs = ["convtrans2d_0", "toBEV_1"]"#,
    );
    let (file, place, problem) = model_fault(&text, "concat.toml");
    assert_eq!((file.as_str(), place), ("concat.toml", layer("concat")));
    assert_mentions(&problem, &["convtrans2d_0", "toBEV_1"]);
}

#[test]
fn model_head_channels_wrong_is_named() {
    let text = TINY.replace(
        "name = \"conv_box\"\nop = \"conv2d\"\ninput = \"concat\"\nout_channels = 28",
        "name = \"conv_box\"\nop = \"conv2d\"\ninput = \"concat\"\nout_channels = 27",
    );
    let (file, place, problem) = model_fault(&text, "head.toml");
    assert_eq!(
        (file.as_str(), place),
        ("head.toml", Place::key("head", "box"))
    );
    assert_mentions(&problem, &["conv_box", "27", "28"]);
    let msg = model_err(&text, "head.toml");
    assert_mentions(&msg, &["head.toml", "[head] box", "conv_box"]);
    let text = TINY.replace("cls = \"conv_cls\"", "cls = \"conv_klass\"");
    let (file, place, problem) = model_fault(&text, "head2.toml");
    assert_eq!(
        (file.as_str(), place),
        ("head2.toml", Place::key("head", "cls"))
    );
    assert_mentions(&problem, &["conv_klass"]);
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
    let (dir, p) = temp_file(
        "nan_frame.npy",
        npy_bytes(
            "<f4",
            false,
            "(2, 4)",
            &f32_bytes(&[1.0, 2.0, 0.5, 1.0, 3.0, f32::NAN, 0.5, 1.0]),
        ),
    );
    assert_mentions(&points_err(&p), &["nan_frame.npy", "row 1"]);
    // The writer refuses to produce such a file too.
    let bad = Points {
        cols: 4,
        data: vec![1.0, f32::INFINITY, 0.0, 1.0],
    };
    assert!(write_points(&dir.path().join("w.npy"), &bad).is_err());

    let p = dir.path().join("three_cols.npy");
    std::fs::write(&p, npy_bytes("<f4", false, "(2, 3)", &f32_bytes(&[1.0; 6]))).unwrap();
    assert_mentions(&points_err(&p), &["three_cols.npy", "columns"]);

    let p = dir.path().join("one_dim.npy");
    std::fs::write(&p, npy_bytes("<f4", false, "(8,)", &f32_bytes(&[1.0; 8]))).unwrap();
    assert_mentions(&points_err(&p), &["one_dim.npy"]);

    let p = dir.path().join("truncated.npy");
    let mut bytes = npy_bytes("<f4", false, "(10, 4)", &f32_bytes(&[1.0; 40]));
    bytes.truncate(bytes.len() - 13);
    std::fs::write(&p, bytes).unwrap();
    assert_mentions(&points_err(&p), &["truncated.npy", "truncated"]);

    let p = dir.path().join("header_only.npy");
    std::fs::write(&p, &b"\x93NUMPY\x01\x00\x40"[..]).unwrap();
    assert_mentions(&points_err(&p), &["header_only.npy"]);

    let p = dir.path().join("ints.npy");
    std::fs::write(&p, npy_bytes("<i4", false, "(1, 4)", &[0u8; 16])).unwrap();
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
    assert!(
        matches!(&e, Error::Input { at, problem: InputProblem::NonFinitePoint { point: 1 } }
        if at == "frame_0042"),
        "{e}"
    );
    assert_mentions(&e.to_string(), &["frame_0042", "point 1"]);
    let pts = Points {
        cols: 3,
        data: vec![1.0; 6],
    };
    let e = input::step_inputs(&t.geometry, &pts, 1, None, "frame_3col").unwrap_err();
    let need = t.geometry.input_dim;
    assert!(
        matches!(&e, Error::Input { problem: InputProblem::Columns { got: 3, need: n }, .. } if *n == need),
        "{e}"
    );
    assert_mentions(&e.to_string(), &["frame_3col", "columns"]);
}

#[test]
fn empty_frame_runs_with_zero_voxel_events() {
    let t = tiny();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("empty.npy");
    std::fs::write(&p, npy_bytes("<f4", false, "(0, 4)", &[])).unwrap();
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
    assert!(
        matches!(&e, Error::Setting { setting: Setting::Steps, value, .. } if value == "0"),
        "{e}"
    );
    for r in [1.5, 0.0, -0.2, f64::NAN] {
        let e = input::step_inputs(&t.geometry, &pts, 3, Some(r), "f").unwrap_err();
        assert!(
            matches!(&e, Error::Setting { setting: Setting::Ratio, value, .. } if *value == r.to_string()),
            "{e}"
        );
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

impl CliFiles {
    /// `cmd` on the model, checkpoint and good frame, then `extra`.
    fn frame_args(&self, cmd: &str, extra: &[&str]) -> Vec<OsString> {
        let mut v: Vec<OsString> = vec![
            cmd.into(),
            "--model".into(),
            self.model.clone().into(),
            "--weights".into(),
            self.weights.clone().into(),
            "--points".into(),
            self.good_points.clone().into(),
        ];
        v.extend(extra.iter().map(OsString::from));
        v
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

/// `deploy --threads 0` and `study --jobs 0` became one thread silently,
/// and neither capped the count, where every other command refuses both.
#[test]
fn zero_threads_is_refused_by_deploy_and_study() {
    let f = cli_files();
    let model = f.model.to_str().unwrap();
    let weights = f.weights.to_str().unwrap();
    let points = f.good_points.to_str().unwrap();
    let deploy = [
        "deploy",
        "--model",
        model,
        "--weights",
        weights,
        "--points",
        points,
        "--hw",
        "loihi1.toml",
        "--threads",
    ];
    let study = [
        "study",
        "--model",
        model,
        "--weights",
        weights,
        "--data",
        "data",
        "--out",
        "out",
        "--jobs",
    ];
    for (args, flag) in [(&deploy[..], "--threads"), (&study[..], "--jobs")] {
        for n in ["0", "100000"] {
            let mut v: Vec<OsString> = args.iter().map(OsString::from).collect();
            v.push(n.into());
            let (ok, err) = cli(&v);
            assert!(!ok, "{} {flag} {n} must fail", args[0]);
            assert_mentions(&err, &[flag]);
            assert!(!err.contains("panicked"), "no panic: {err}");
        }
    }
}

/// `deploy` loaded the checkpoint and allocated the chip state without a
/// memory estimate, where `run` and `eval` refuse a run above the limit
/// first; and it took `--steps` unchecked.
#[test]
fn deploy_checks_the_memory_estimate_and_the_steps() {
    let f = cli_files();
    let args = |extra: &[&str]| {
        f.frame_args(
            "deploy",
            &[&["--hw", "no-such-hw.toml"][..], extra].concat(),
        )
    };
    for (extra, needles) in [
        (
            &["--max-memory", "1K"][..],
            &["--max-memory", "chip run"][..],
        ),
        (&["--steps", "0"][..], &["--steps"][..]),
        (&["--steps", "1000000"][..], &["--steps"][..]),
    ] {
        let (ok, err) = cli(&args(extra));
        assert!(!ok, "{extra:?} must fail");
        assert_mentions(&err, needles);
        // Refused before the hardware file is read.
        assert!(!err.contains("no-such-hw.toml"), "{err}");
        assert!(!err.contains("panicked"), "no panic: {err}");
    }
}

// ---- issue 13: range checks, bounded reads, safe outputs, content-keyed reuse ----

mod issue13 {
    use super::*;
    use spikingrtnh::data::labels::parse_labels;
    use spikingrtnh::data::layout::parse_split;
    use spikingrtnh::error::Error;
    use spikingrtnh::eval::runner::{RunSettings, SplitRunner};
    use spikingrtnh::io::{self, OutputLock};
    use spikingrtnh::ledger::energy::CostTable;
    use spikingrtnh::pipeline::{check_memory, memory_estimate, FrameOptions, MemoryUse, Plan};
    use spikingrtnh::train::optim::AdamW;
    use spikingrtnh::train::state;

    #[test]
    fn out_of_range_model_values_are_named() {
        let cases: Vec<(String, &str, Place, &[&str])> = vec![
            (
                TINY.replace("roi_x = [0.0, 64.0]", "roi_x = [0.0, 64.0, 80.0]"),
                "roi3.toml",
                Place::key("geometry", "roi_x"),
                &["roi3.toml", "roi_x", "exactly 2"],
            ),
            (
                TINY.replacen("padding = 1", "padding = 9223372036854775807", 1),
                "pad.toml",
                layer("conv0_0"),
                &["pad.toml", "conv0_0", "padding"],
            ),
            (
                TINY.replace("bn_eps = 1e-5", "bn_eps = nan"),
                "eps-nan.toml",
                Place::key("", "bn_eps"),
                &["eps-nan.toml", "bn_eps"],
            ),
            (
                TINY.replace("bn_eps = 1e-5", "bn_eps = -1e-5"),
                "eps-neg.toml",
                Place::key("", "bn_eps"),
                &["bn_eps"],
            ),
            (
                TINY.replace("decay = 0.25", "decay = -1.0"),
                "decay-1.toml",
                Place::key("neuron", "decay"),
                &["[neuron] decay"],
            ),
            (
                TINY.replace("decay = 0.25", "decay = 2.0"),
                "decay2.toml",
                Place::key("neuron", "decay"),
                &["[neuron] decay"],
            ),
            (
                TINY.replace("threshold = 0.5\n", "threshold = 0.0\n"),
                "th0.toml",
                Place::key("neuron", "threshold"),
                &["[neuron] threshold"],
            ),
            (
                TINY.replace("nms_iou = 0.01", "nms_iou = 1.5"),
                "iou.toml",
                Place::key("head", "nms_iou"),
                &["iou.toml", "nms_iou"],
            ),
            (
                TINY.replace("score_threshold = 0.1", "score_threshold = -0.1"),
                "score.toml",
                Place::key("head", "score_threshold"),
                &["score_threshold"],
            ),
            (
                TINY.replace("nms_pre = 4096", "nms_pre = 0"),
                "pre.toml",
                Place::key("head", "nms_pre"),
                &["nms_pre"],
            ),
            (
                TINY.replace("nms_post = 500", "nms_post = 0"),
                "post.toml",
                Place::key("head", "nms_post"),
                &["nms_post"],
            ),
            (
                TINY.replacen("out_channels = 8", "out_channels = 9223372036854775807", 1),
                "chan-max.toml",
                layer("conv0_0"),
                &["conv0_0", "out_channels"],
            ),
            (
                TINY.replacen("out_channels = 8", "out_channels = 1099511627776", 1),
                "chan-2e40.toml",
                layer("conv0_0"),
                &["conv0_0", "out_channels"],
            ),
            (
                TINY.replace("voxel_size = 0.8", "voxel_size = 1e-6"),
                "tiny-voxel.toml",
                Place::key("geometry", "roi_z"),
                &["tiny-voxel.toml", "[geometry]", "voxels"],
            ),
            (
                TINY.replace("roi_x = [0.0, 64.0]", "roi_x = [0.0, 1e300]"),
                "huge-roi.toml",
                Place::key("geometry", "roi_x"),
                &["roi_x"],
            ),
            (
                TINY.replace("voxel_size = 0.8", "voxel_size = nan"),
                "voxel-nan.toml",
                Place::key("geometry", "voxel_size"),
                &["voxel_size"],
            ),
        ];
        for (text, name, place, needles) in cases {
            let (file, at, _) = model_fault(&text, name);
            assert_eq!((file.as_str(), at), (name, place));
            assert_mentions(&model_err(&text, name), needles);
        }
        // A 100000^3 grid: each axis is over the limit, nothing is allocated.
        let big = TINY
            .replace("roi_x = [0.0, 64.0]", "roi_x = [0.0, 100000.0]")
            .replace("roi_y = [-16.0, 16.0]", "roi_y = [0.0, 100000.0]")
            .replace("roi_z = [-2.0, 7.6]", "roi_z = [0.0, 100000.0]")
            .replace("voxel_size = 0.8", "voxel_size = 1.0");
        assert_mentions(&model_err(&big, "cube.toml"), &["cube.toml", "100000"]);
        let (_, place, _) = model_fault(&big, "cube.toml");
        assert_eq!(place, Place::key("geometry", "roi_z"));
    }

    #[test]
    fn memory_estimate_refuses_before_allocation_and_counts_steps() {
        // 192 x 640 x 1280 voxels (157M sites) with the tiny channels.
        let text = TINY.replace("voxel_size = 0.8", "voxel_size = 0.05");
        let t = Topology::from_toml(&text, "fine.toml").unwrap();
        let u = |steps, points, workers| MemoryUse {
            engine: EngineKind::Event,
            steps,
            points,
            workers,
            deploy: false,
        };
        let err = check_memory(&t, &u(1, 0, 1), 1 << 30).unwrap_err();
        assert!(matches!(err, Error::TooLarge { .. }), "{err}");
        assert_mentions(&err.to_string(), &["fine.toml", "GiB"]);
        // The library names the setting; the binary names its flag.
        assert!(!err.to_string().contains("--"), "{err}");
        assert!(err
            .display_with(|s| format!("--{}", s.name()))
            .contains("--max_memory"));
        // By hand: the per-step part is the ledger rows plus the voxels.
        let tiny = tiny();
        let one = memory_estimate(&tiny, &u(1, 1000, 1));
        let two = memory_estimate(&tiny, &u(2, 1000, 1));
        let rows = tiny.nodes.len() as u64 * 64;
        assert_eq!(two - one, rows + 1000 * (4 + 4 * 4));
        // A second worker adds one engine state: 8 bytes a neuron and 8 a
        // site for every layer.
        let state: u64 = tiny.nodes[1..]
            .iter()
            .map(|n| {
                let s = n.out_grid.sites() as u64;
                s * n.out_channels as u64 * 8 + s * 8
            })
            .sum();
        assert_eq!(memory_estimate(&tiny, &u(1, 1000, 2)) - one, state);
        // A worker of `eval --deploy` also holds a chip state: 8 bytes a
        // neuron and 3 a site more for every layer, and per step the two
        // runs' spike sets, a bit a neuron each.
        let chip: u64 = tiny.nodes[1..]
            .iter()
            .map(|n| {
                let s = n.out_grid.sites() as u64;
                let neurons = s * n.out_channels as u64;
                neurons * 8 + s * 3 + neurons.div_ceil(4)
            })
            .sum();
        let dep = |workers| MemoryUse {
            deploy: true,
            ..u(1, 1000, workers)
        };
        assert_eq!(memory_estimate(&tiny, &dep(1)) - one, chip);
        assert_eq!(
            memory_estimate(&tiny, &dep(2)) - memory_estimate(&tiny, &dep(1)),
            state + chip
        );
        let err = check_memory(&t, &dep(2), 1 << 30).unwrap_err();
        assert!(err.to_string().contains("each with a chip run"), "{err}");
        // Saturates instead of overflowing for absurd step counts.
        assert_eq!(memory_estimate(&tiny, &u(usize::MAX, 1 << 40, 1)), u64::MAX);
    }

    #[test]
    fn cost_tables_with_nan_inf_or_negative_prices_are_named() {
        let p = Path::new("costs.toml");
        for (v, key) in [
            ("nan", "ac_pj"),
            ("inf", "mac_pj"),
            ("-0.5", "idle_neuron_pj"),
        ] {
            let err = CostTable::from_toml(&format!("[energy]\n{key} = {v}\n"), p).unwrap_err();
            assert_mentions(&err.to_string(), &["costs.toml", key]);
        }
        for t in ["energy-45nm.toml", "energy-loihi.toml"] {
            let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join(t);
            CostTable::from_file(&path).unwrap();
        }
    }

    #[test]
    fn huge_label_extent_and_duplicate_split_lines_are_refused() {
        let hdr = "* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)=00012_00010_00030_00010_00029, timestamp=1.5";
        let p = Path::new("label.txt");
        let text = format!("{hdr}\n*, 0, Sedan, 10.0, 1.0, 0.0, 5.0, 2.0, 1e308, 0.8\n");
        let err = parse_labels(&text, p, None).unwrap_err();
        assert_mentions(&err.to_string(), &["label.txt:2", "w/2"]);
        let text = format!("{hdr}\n*, 0, Sedan, 10.0, 1.0, 0.0, 5.0, 2.0, 1e307, 0.8\n");
        assert!(parse_labels(&text, p, None).is_ok());
        let s = Path::new("test.txt");
        let err = parse_split("1,00001_00001.txt\n2,00002_00002\n1,00001_00001\n", s).unwrap_err();
        assert_mentions(&err.to_string(), &["test.txt:3", "listed again", "line 1"]);
    }

    #[test]
    fn checkpoint_reads_are_bounded_by_the_header_and_the_model() {
        let t = tiny();
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("w.safetensors");
        weights::save(&good, &t, &init::random_tensors(&t, 1)).unwrap();
        let bytes = std::fs::read(&good).unwrap();
        let err = weights::load(Path::new("/dev/zero"), &t).unwrap_err();
        assert_mentions(&err.to_string(), &["/dev/zero", "regular file"]);
        // Truncated, padded and a lying header length.
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() - 4]).unwrap();
        assert_mentions(
            &weights::load(&cut, &t).unwrap_err().to_string(),
            &["cut.safetensors", "truncated"],
        );
        let pad = dir.path().join("pad.safetensors");
        let mut padded = bytes.clone();
        padded.extend_from_slice(&[0; 16]);
        std::fs::write(&pad, &padded).unwrap();
        assert_mentions(
            &weights::load(&pad, &t).unwrap_err().to_string(),
            &["pad.safetensors", "padded"],
        );
        let lie = dir.path().join("lie.safetensors");
        let mut l = bytes.clone();
        l[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        std::fs::write(&lie, &l).unwrap();
        assert_mentions(
            &weights::load(&lie, &t).unwrap_err().to_string(),
            &["lie.safetensors", "header claims"],
        );
        // A checkpoint far larger than the model's tensors is refused
        // before its data is read.
        let small = Topology::from_toml(
            &TINY.replace("out_channels = 8", "out_channels = 2"),
            "s.toml",
        );
        if let Ok(small) = small {
            let err = weights::read_bounded(&good, weights::max_checkpoint_data(&small) / 100);
            assert!(err.is_err());
        }
        assert_eq!(
            weights::load(&good, &t).unwrap().len(),
            init::random_tensors(&t, 1).len()
        );
    }

    #[cfg(unix)]
    #[test]
    fn outputs_refuse_devices_and_fifos_and_write_through_symlinks() {
        let dir = tempfile::tempdir().unwrap();
        // A device, directly and through a symlink: refused, left alone.
        for p in [Path::new("/dev/null").to_path_buf(), {
            let l = dir.path().join("null-link");
            std::os::unix::fs::symlink("/dev/null", &l).unwrap();
            l
        }] {
            let err = io::write_atomic(&p, b"x").unwrap_err();
            assert!(matches!(err, Error::NotRegular { .. }), "{err}");
            assert_mentions(&err.to_string(), &["character device"]);
        }
        assert!(std::fs::symlink_metadata(dir.path().join("null-link"))
            .unwrap()
            .file_type()
            .is_symlink());
        // A FIFO: refused (opening it would block).
        let fifo = dir.path().join("fifo");
        let status = Command::new("mkfifo").arg(&fifo).status();
        if status.is_ok_and(|s| s.success()) {
            let err = io::write_atomic(&fifo, b"x").unwrap_err();
            assert_mentions(&err.to_string(), &["FIFO"]);
        }
        // A directory.
        assert!(io::write_atomic(dir.path(), b"x").is_err());
        // A symlink to a regular file: the target is replaced, the link kept.
        let target = dir.path().join("sub").join("real.json");
        std::fs::create_dir_all(target.parent().unwrap()).unwrap();
        std::fs::write(&target, b"old").unwrap();
        let link = dir.path().join("link.json");
        std::os::unix::fs::symlink("sub/real.json", &link).unwrap();
        io::write_atomic(&link, b"new").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        assert!(std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        // A dangling link creates its target.
        let dangling = dir.path().join("dangling.json");
        std::os::unix::fs::symlink("made.json", &dangling).unwrap();
        io::write_atomic(&dangling, b"made").unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("made.json")).unwrap(),
            b"made"
        );
    }

    #[test]
    fn a_locked_output_refuses_a_second_writer_and_stale_temps_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        let first = OutputLock::dir(&out).unwrap();
        let err = OutputLock::dir(&out).unwrap_err();
        assert!(matches!(err, Error::Locked { .. }), "{err}");
        assert_mentions(&err.to_string(), &["another process", "out"]);
        drop(first);
        let _again = OutputLock::dir(&out).unwrap();
        // A killed write leaves `.tmp-{name}.{rand}.tmp`; a live output is kept.
        std::fs::create_dir_all(out.join("pred/1")).unwrap();
        std::fs::write(out.join("pred/1/.tmp-00001.txt.AbC123.tmp"), b"half").unwrap();
        std::fs::write(out.join("pred/1/00001.txt"), b"done").unwrap();
        // Deeper than the given depth is left alone.
        std::fs::create_dir_all(out.join("a/b/c")).unwrap();
        std::fs::write(out.join("a/b/c/.tmp-x.txt.QwErTy.tmp"), b"").unwrap();
        assert_eq!(io::remove_stale_temps(&out, 2).unwrap(), 1);
        assert!(out.join("pred/1/00001.txt").exists());
        assert!(out.join("a/b/c/.tmp-x.txt.QwErTy.tmp").exists());
        // Per file: only the temps of that file.
        let ck = dir.path().join("w.safetensors");
        std::fs::write(dir.path().join(".tmp-w.safetensors.Zz9Yy8.tmp"), b"").unwrap();
        std::fs::write(
            dir.path()
                .join(".tmp-w.safetensors.adam.safetensors.Qq1Ww2.tmp"),
            b"",
        )
        .unwrap();
        assert_eq!(io::remove_stale_temps_of(&ck).unwrap(), 1);
        assert!(dir
            .path()
            .join(".tmp-w.safetensors.adam.safetensors.Qq1Ww2.tmp")
            .exists());
    }

    #[test]
    fn resume_refuses_a_checkpoint_and_optimiser_state_not_written_together() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("w.safetensors");
        let params = vec![vec![1.0f32, 2.0], vec![3.0]];
        let opt = AdamW::new(&params, 0.01);
        let names = vec!["a".to_string(), "b".to_string()];
        let side = state::sidecar_path(&ck);
        assert_eq!(state::checkpoint_of(&side).unwrap(), ck);
        std::fs::write(&ck, b"epoch 1 weights").unwrap();
        let prog = state::Progress { epoch: 1, seed: 3 };
        state::save(&side, &names, &opt, prog).unwrap();
        let mut back = AdamW::new(&params, 0.01);
        assert_eq!(state::load(&side, &names, &mut back).unwrap(), prog);
        // A checkpoint replaced by hand (no sidecar of either generation
        // records it).
        std::fs::write(&ck, b"epoch 2 weights").unwrap();
        let err = state::load(&side, &names, &mut back).unwrap_err();
        assert!(matches!(err, Error::Mismatch { .. }), "{err}");
        assert_mentions(
            &err.to_string(),
            &["w.safetensors", "checkpoint_sha256", "not written together"],
        );
    }

    /// A kill at any point of `state::commit` leaves a pair that resumes:
    /// the new one once the checkpoint is renamed, the previous one before.
    #[test]
    fn checkpoint_commit_killed_midway_resumes_from_the_last_whole_epoch() {
        let dir = tempfile::tempdir().unwrap();
        let ck = dir.path().join("w.safetensors");
        let params = vec![vec![1.0f32, 2.0], vec![3.0]];
        let names = vec!["a".to_string(), "b".to_string()];
        let mut opt = AdamW::new(&params, 0.01);
        let e1 = state::Progress { epoch: 1, seed: 3 };
        opt.t = 10;
        state::commit(&ck, b"epoch 1 weights", &names, &opt, e1).unwrap();
        let mut back = AdamW::new(&params, 0.01);
        assert_eq!(
            state::load(&state::sidecar_path(&ck), &names, &mut back).unwrap(),
            e1
        );
        assert_eq!(back.t, 10);
        // Epoch 2 committed, then the kill "undone" at the last step: the
        // old checkpoint is still in place beside the new sidecar.
        opt.t = 20;
        let e2 = state::Progress { epoch: 2, seed: 3 };
        state::commit(&ck, b"epoch 2 weights", &names, &opt, e2).unwrap();
        std::fs::write(&ck, b"epoch 1 weights").unwrap();
        let mut back = AdamW::new(&params, 0.01);
        assert_eq!(
            state::load(&state::sidecar_path(&ck), &names, &mut back).unwrap(),
            e1
        );
        assert_eq!(back.t, 10, "the previous generation's moments");
        // A kill between keeping the previous sidecar and writing the new one.
        std::fs::remove_file(state::sidecar_path(&ck)).unwrap();
        let mut back = AdamW::new(&params, 0.01);
        assert_eq!(
            state::load(&state::sidecar_path(&ck), &names, &mut back).unwrap(),
            e1
        );
        // The whole commit: the new pair.
        state::commit(&ck, b"epoch 2 weights", &names, &opt, e2).unwrap();
        let mut back = AdamW::new(&params, 0.01);
        assert_eq!(
            state::load(&state::sidecar_path(&ck), &names, &mut back).unwrap(),
            e2
        );
        assert_eq!(back.t, 20);
    }

    fn runner<'a>(
        plan: &'a Plan,
        decoder: &'a spikingrtnh::detect::HeadDecoder,
        out: &Path,
        weights_sha256: &str,
        costs: CostTable,
    ) -> SplitRunner<'a> {
        SplitRunner {
            plan,
            decoder,
            opts: FrameOptions::default(),
            costs,
            settings: RunSettings {
                model: "tiny.toml".into(),
                model_sha256: "m".repeat(64),
                weights: "w.safetensors".into(),
                weights_sha256: weights_sha256.into(),
                steps: 1,
                ratio: None,
                engine: "event".into(),
                ann: false,
            },
            out_dir: out.to_path_buf(),
            jobs: 1,
        }
    }

    /// `open` retried while it reports the lock held, for up to ten
    /// seconds: a process that another test thread forks in the meantime
    /// inherits the lock's descriptor until it execs, and holds the flock
    /// with it (this made the test fail once under a loaded CI).
    fn open_once_released<T>(
        open: impl Fn() -> spikingrtnh::error::Result<T>,
    ) -> spikingrtnh::error::Result<T> {
        let start = std::time::Instant::now();
        loop {
            match open() {
                Err(Error::Locked { .. }) if start.elapsed().as_secs() < 10 => {
                    std::thread::sleep(std::time::Duration::from_millis(20));
                }
                r => return r,
            }
        }
    }

    #[test]
    fn eval_output_is_keyed_by_content_and_priced_per_table() {
        use spikingrtnh::data::layout::{load_split, Layout};
        use spikingrtnh::data::roi::Roi;
        use spikingrtnh::data::synth::SynthConfig;
        use spikingrtnh::data::writer::{write_dataset, DatasetOptions};
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        write_dataset(
            &SynthConfig::with_seed(4),
            &DatasetOptions {
                out: data.clone(),
                frames: 4,
                test_fraction: 1.0,
                threads: 1,
                frames_per_seq: 50,
            },
            &|| {},
        )
        .unwrap();
        let t = tiny();
        let plan = Plan::from_tensors(t.clone(), &init::random_tensors(&t, 5)).unwrap();
        let decoder = plan.decoder().unwrap();
        let g = &plan.topology.geometry;
        let roi = Roi::of(g);
        let frames = load_split(&Layout::synth(&data), "test", &roi).unwrap();
        assert!(!frames.is_empty());
        let out = dir.path().join("out");
        let a = "a".repeat(64);
        let r = runner(&plan, &decoder, &out, &a, CostTable::default());
        let lock = r.open().unwrap();
        // A second process (here: a second lock) refuses while the first runs.
        assert!(matches!(
            runner(&plan, &decoder, &out, &a, CostTable::default()).open(),
            Err(Error::Locked { .. })
        ));
        let first = r.run(&frames, &|_| {}).unwrap();
        drop(lock);
        // Other weights into the same --out: refused, naming what differs.
        let err = open_once_released(|| {
            runner(&plan, &decoder, &out, &"b".repeat(64), CostTable::default()).open()
        })
        .unwrap_err();
        assert!(matches!(err, Error::Mismatch { .. }), "{err}");
        assert_mentions(
            &err.to_string(),
            &[
                "weights_sha256",
                "aaaaaaaaaaaa",
                "bbbbbbbbbbbb",
                "another output directory",
            ],
        );
        // Another cost table: the stored counts are priced again, equal to a
        // fresh run under that table.
        let loihi = CostTable::from_file(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("models/energy-loihi.toml"),
        )
        .unwrap();
        let again = runner(&plan, &decoder, &out, &a, loihi);
        let _l = open_once_released(|| again.open()).unwrap();
        // Rows that disagree with the JSON are repaired by the rerun.
        let rows = again.rows_path(&frames[0].seq, &frames[0].name);
        let good_rows = std::fs::read(&rows).unwrap();
        std::fs::write(&rows, b"Sedan 0 0 0 0 0 50 50 1 1 1 1 1 1 0 0.99\n").unwrap();
        let repriced = again.run(&frames, &|_| {}).unwrap();
        assert_eq!(std::fs::read(&rows).unwrap(), good_rows);
        let fresh_dir = dir.path().join("fresh");
        let fresh = runner(&plan, &decoder, &fresh_dir, &a, loihi)
            .run(&frames, &|_| {})
            .unwrap();
        for ((x, y), z) in repriced.iter().zip(&fresh).zip(&first) {
            assert_eq!(x.joules, y.joules);
            assert_eq!(x.ops, z.ops);
            assert_ne!(x.joules, z.joules, "Loihi prices neuron updates");
        }
        // A changed points file is recomputed, not reused.
        std::fs::copy(&frames[1].points_path, &frames[0].points_path).unwrap();
        let src = std::sync::Mutex::new(Vec::new());
        again
            .run(&frames, &|s| src.lock().unwrap().push(s))
            .unwrap();
        let n_computed = src
            .into_inner()
            .unwrap()
            .iter()
            .filter(|s| **s == spikingrtnh::eval::runner::FrameSource::Computed)
            .count();
        assert_eq!(n_computed, 1);
    }

    #[test]
    fn cli_refuses_absurd_flags_and_survives_a_closed_pipe() {
        let f = cli_files();
        let run = |extra: &[&str]| cli(&f.frame_args("run", extra));
        for (extra, needle) in [
            (&["--threads", "100000"][..], "--threads"),
            (&["--threads", "1099511627776"][..], "--threads"),
            (&["--steps", "1000000"][..], "--steps"),
            (&["--ratio", "nan"][..], "--ratio"),
            (&["--max-memory", "1K"][..], "--max-memory"),
        ] {
            let (ok, err) = run(extra);
            assert!(!ok, "{extra:?} must fail");
            assert_mentions(&err, &[needle]);
            assert!(!err.contains("panicked"), "{err}");
        }
        let (ok, err) = cli(&[
            "run".into(),
            "--model".into(),
            f.model.clone().into(),
            "--weights".into(),
            "/dev/zero".into(),
            "--points".into(),
            f.good_points.clone().into(),
        ]);
        assert!(!ok);
        assert_mentions(&err, &["/dev/zero"]);
        let dir = tempfile::tempdir().unwrap();
        let costs = dir.path().join("nan-costs.toml");
        std::fs::write(&costs, "[energy]\nmac_pj = nan\n").unwrap();
        let (ok, err) = run(&["--costs", costs.to_str().unwrap()]);
        assert!(!ok);
        assert_mentions(&err, &["nan-costs.toml", "mac_pj"]);
        // Training flags that would write a non-finite checkpoint.
        for (flag, v) in [
            ("--weight-decay", "nan"),
            ("--sharpness", "0"),
            ("--sharpness", "nan"),
            ("--lr", "0"),
        ] {
            let (ok, err) = cli(&[
                "train".into(),
                "--model".into(),
                f.model.clone().into(),
                "--data".into(),
                dir.path().into(),
                "--out".into(),
                dir.path().join("w.safetensors").into(),
                flag.into(),
                v.into(),
            ]);
            assert!(!ok);
            assert_mentions(&err, &[flag]);
        }
        // synth: zero frames per sequence, absurd frame counts, and another
        // seed into an existing data set.
        let data = dir.path().join("data");
        for (extra, needle) in [
            (
                &["--frames-per-seq", "0"][..],
                "--frames-per-seq 0: must be 1 to",
            ),
            (&["--frames", "18446744073709551615"][..], "--frames"),
        ] {
            let mut v: Vec<OsString> = vec![
                "synth".into(),
                "--out".into(),
                data.clone().into(),
                "--frames".into(),
                "2".into(),
            ];
            v.extend(extra.iter().map(OsString::from));
            let (ok, err) = cli(&v);
            assert!(!ok);
            assert_mentions(&err, &[needle]);
        }
        let synth = |seed: &str| {
            cli(&[
                "synth".into(),
                "--out".into(),
                data.clone().into(),
                "--frames".into(),
                "2".into(),
                "--seed".into(),
                seed.into(),
                "--threads".into(),
                "1".into(),
            ])
        };
        assert!(synth("1").0);
        assert!(synth("1").0, "the same settings resume");
        let (ok, err) = synth("2");
        assert!(!ok);
        assert_mentions(&err, &["seed: 1 -> 2"]);
        let (ok, err) = cli(&[
            "eval".into(),
            "--predictions".into(),
            dir.path().into(),
            "--data".into(),
            data.clone().into(),
            "--min-score".into(),
            "nan".into(),
        ]);
        assert!(!ok);
        assert_mentions(&err, &["--min-score"]);
        // A closed pipe: the binary ends quietly, without a panic message.
        let mut child = Command::new(env!("CARGO_BIN_EXE_spikingrtnh"))
            .args(["graph", "--model"])
            .arg(&f.model)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap();
        drop(child.stdout.take());
        let out = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!err.contains("panicked"), "{err}");
    }
}

/// The binary end to end: `eval` keys reuse by the bytes of the weights and
/// the model file (a file replaced in place is refused), prices a rerun
/// under another cost table, and `train --resume` refuses a checkpoint that
/// was not written with its optimiser state.
#[test]
fn cli_eval_and_train_reuse_is_keyed_by_file_content() {
    let f = cli_files();
    let dir = tempfile::tempdir().unwrap();
    let os = |p: &Path| p.as_os_str().to_owned();
    let data = dir.path().join("data");
    let (ok, err) = cli(&[
        "synth".into(),
        "--out".into(),
        os(&data),
        "--frames".into(),
        "3".into(),
        "--seed".into(),
        "2".into(),
        "--test-fraction".into(),
        "1".into(),
        "--threads".into(),
        "1".into(),
    ]);
    assert!(ok, "{err}");
    let out = dir.path().join("ev");
    let eval = |extra: &[&str]| {
        let mut v: Vec<OsString> = vec![
            "eval".into(),
            "--model".into(),
            os(&f.model),
            "--weights".into(),
            os(&f.weights),
            "--data".into(),
            os(&data),
            "--out".into(),
            os(&out),
            "--jobs".into(),
            "1".into(),
        ];
        v.extend(extra.iter().map(OsString::from));
        cli(&v)
    };
    let (ok, err) = eval(&[]);
    assert!(ok, "{err}");
    let joules = || -> f64 {
        let v: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("eval.json")).unwrap()).unwrap();
        v["energy"]["joules_total"].as_f64().unwrap()
    };
    let j45 = joules();
    let loihi = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/energy-loihi.toml");
    let (ok, err) = eval(&["--costs", loihi.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert!(joules() > j45, "Loihi also prices neuron updates");
    // The weights replaced in place (as train does every epoch).
    let t = tiny();
    weights::save(&f.weights, &t, &init::random_tensors(&t, 99)).unwrap();
    let (ok, err) = eval(&[]);
    assert!(!ok);
    assert_mentions(&err, &["weights_sha256", "another output directory"]);
    // Back to the first weights, then the model file edited.
    weights::save(&f.weights, &t, &init::random_tensors(&t, 2)).unwrap();
    assert!(eval(&[]).0);
    std::fs::write(&f.model, format!("{TINY}\n# edited\n")).unwrap();
    let (ok, err) = eval(&[]);
    assert!(!ok);
    assert_mentions(&err, &["model_sha256"]);
    std::fs::write(&f.model, TINY).unwrap();
    // train: one epoch, then the checkpoint replaced as a kill between the
    // two renames would leave it.
    let ck = dir.path().join("w.safetensors");
    let train = |epochs: &str, extra: &[&str]| {
        let mut v: Vec<OsString> = vec![
            "train".into(),
            "--model".into(),
            os(&f.model),
            "--data".into(),
            os(&data),
            "--split".into(),
            "test".into(),
            "--epochs".into(),
            epochs.into(),
            "--batch".into(),
            "3".into(),
            "--threads".into(),
            "1".into(),
            "--out".into(),
            os(&ck),
        ];
        v.extend(extra.iter().map(OsString::from));
        cli(&v)
    };
    let (ok, err) = train("1", &[]);
    assert!(ok, "{err}");
    let (ok, err) = train("2", &["--resume", ck.to_str().unwrap()]);
    assert!(ok, "a matching pair resumes: {err}");
    weights::save(&ck, &t, &init::random_tensors(&t, 5)).unwrap();
    let (ok, err) = train("3", &["--resume", ck.to_str().unwrap()]);
    assert!(!ok);
    assert_mentions(&err, &["w.safetensors", "not written together"]);
}
