//! K-Radar evaluation: AP by hand for the 41-point, R40 and R11 rules, the
//! KITTI threshold sampling, matching, and the KITTI-style rows (on the exact
//! geometry); then every rule of the K-Radar protocols by hand and against
//! K-Radar's own code (`protocols`).

use spikingrtnh::boxes::{Box3d, ObjClass};
use spikingrtnh::detect::Detection;
use spikingrtnh::eval::ap::{get_thresholds, pr_curve};
use spikingrtnh::eval::kitti_rows::{
    gt_row, pred_row, read_ground_truth, read_predictions, write_ground_truth, write_predictions,
    DUMMY_ROW,
};
use spikingrtnh::eval::{
    evaluate, EvalConfig, IouConvention, Matching, Metric, Protocol, RecallPoints,
};
use spikingrtnh::Error;

use crate::common::temp_file;

fn car(x: f64, y: f64) -> Box3d {
    Box3d {
        class: ObjClass::Sedan,
        x,
        y,
        z: 0.0,
        l: 4.0,
        w: 2.0,
        h: 2.0,
        yaw: 0.0,
    }
}

fn det(b: Box3d, score: f64) -> Detection {
    Detection { bbox: b, score }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

/// The exact protocol: true geometry, so hand-computed IoUs hold.
fn exact() -> EvalConfig {
    Protocol::Exact.config()
}

fn cfg(recall: RecallPoints) -> EvalConfig {
    EvalConfig { recall, ..exact() }
}

#[test]
fn perfect_predictions_give_100() {
    // KITTI samples 41 score thresholds, so a perfect score needs at least
    // 41 ground-truth objects; 50 frames with one car each.
    let gt: Vec<Vec<Box3d>> = (0..50)
        .map(|i| vec![car(10.0 + i as f64 * 0.1, 0.0)])
        .collect();
    let dt: Vec<Vec<Detection>> = gt
        .iter()
        .enumerate()
        .map(|(i, g)| vec![det(g[0], 0.9 - i as f64 * 0.001)])
        .collect();
    for points in [RecallPoints::K41, RecallPoints::R40, RecallPoints::R11] {
        let t = evaluate(&gt, &dt, &cfg(points)).unwrap();
        for m in [Metric::Bev, Metric::ThreeD] {
            for iou in [0.3, 0.5, 0.7] {
                let ap = t.get(ObjClass::Sedan, m, iou).unwrap();
                assert!(close(ap, 100.0), "{points:?} {m:?} {iou}: {ap}");
            }
        }
        // No Bus or Truck ground truth: AP undefined.
        assert_eq!(t.get(ObjClass::BusOrTruck, Metric::Bev, 0.3), None);
    }
}

#[test]
fn no_predictions_give_0() {
    let gt: Vec<Vec<Box3d>> = (0..5).map(|_| vec![car(10.0, 0.0)]).collect();
    let dt: Vec<Vec<Detection>> = vec![Vec::new(); 5];
    let t = evaluate(&gt, &dt, &exact()).unwrap();
    assert_eq!(t.get(ObjClass::Sedan, Metric::ThreeD, 0.3), Some(0.0));
    // Predictions of the wrong class or far away count for nothing too.
    let mut wrong = car(10.0, 0.0);
    wrong.class = ObjClass::BusOrTruck;
    let dt: Vec<Vec<Detection>> = (0..5)
        .map(|_| vec![det(wrong, 0.9), det(car(40.0, 5.0), 0.8)])
        .collect();
    let t = evaluate(&gt, &dt, &exact()).unwrap();
    assert_eq!(t.get(ObjClass::Sedan, Metric::Bev, 0.3), Some(0.0));
}

/// 80 frames with one car each. Cars 0..40 are found with scores above 40
/// false positives; cars 40..80 are found with scores below them.
fn half_then_fps() -> (Vec<Vec<Box3d>>, Vec<Vec<Detection>>) {
    let mut gt = Vec::new();
    let mut dt = Vec::new();
    for i in 0..80 {
        let g = car(10.0, 0.0);
        let s = if i < 40 {
            0.99 - i as f64 * 0.001
        } else {
            0.50 - (i - 40) as f64 * 0.001
        };
        gt.push(vec![g]);
        let mut d = vec![det(g, s)];
        if i < 40 {
            // The false positives score 0.90 .. 0.861, far from every car.
            d.push(det(car(50.0, 10.0), 0.90 - i as f64 * 0.001));
        }
        dt.push(d);
    }
    (gt, dt)
}

#[test]
fn hand_example_41_point_r40_r11() {
    // get_thresholds with 80 ground truths picks the TP scores at ranks 1, 2,
    // 4, 6, ..., 80 (recall 1/80, then j/40 for j = 1..40): 41 thresholds.
    // At threshold j <= 20 there are 2j TPs (1 at j = 0) and no FP:
    // precision 1. At j >= 21 all 40 FPs are above it: 2j / (2j + 40), which
    // grows with j, so the interpolated precision (max over later samples)
    // is 80 / 120 = 2/3 for j = 21..40.
    // 41 points: (21 * 1 + 20 * 2/3) / 41; R40: (20 + 20 * 2/3) / 40;
    // R11 (j = 0, 4, ..., 40): (6 + 5 * 2/3) / 11.
    let (gt, dt) = half_then_fps();
    let k41 = (21.0 + 20.0 * 2.0 / 3.0) / 41.0 * 100.0;
    let r40 = (20.0 + 20.0 * 2.0 / 3.0) / 40.0 * 100.0;
    let r11 = (6.0 + 5.0 * 2.0 / 3.0) / 11.0 * 100.0;
    for (points, want) in [
        (RecallPoints::K41, k41),
        (RecallPoints::R40, r40),
        (RecallPoints::R11, r11),
    ] {
        for matching in [Matching::Kitti, Matching::ScoreGreedy] {
            let c = EvalConfig {
                recall: points,
                matching,
                ..exact()
            };
            let t = evaluate(&gt, &dt, &c).unwrap();
            let ap = t.get(ObjClass::Sedan, Metric::Bev, 0.5).unwrap();
            assert!(close(ap, want), "{points:?} {matching:?}: {ap} vs {want}");
        }
    }
    let pr = pr_curve(
        &gt,
        &dt,
        ObjClass::Sedan,
        Metric::ThreeD,
        0.7,
        Matching::Kitti,
        IouConvention::Exact,
    )
    .unwrap();
    assert_eq!(pr.thresholds.len(), 41);
    assert_eq!(pr.thresholds[0], 0.99);
    assert!(close(pr.thresholds[1], 0.989));
    assert!(close(pr.thresholds[20], 0.99 - 0.039));
    assert!(close(pr.thresholds[21], 0.50 - 0.001));
    assert!(close(pr.recall[40], 1.0));
    assert_eq!((pr.num_gt, pr.num_det), (80, 120));
}

#[test]
fn few_ground_truths_sample_few_thresholds() {
    // Two cars, a TP at 0.9, an FP at 0.8, a TP at 0.7. get_thresholds keeps
    // 0.9 and 0.7 only: precisions 1 and 2/3, the other 39 samples are 0, as
    // in KITTI's code. 41 points: (1 + 2/3) / 41; R40: (2/3) / 40; R11: 1 / 11.
    let gt = vec![vec![car(10.0, 0.0), car(20.0, 5.0)]];
    let dt = vec![vec![
        det(car(10.0, 0.0), 0.9),
        det(car(30.0, -5.0), 0.8),
        det(car(20.0, 5.0), 0.7),
    ]];
    let want = [
        (RecallPoints::K41, (1.0 + 2.0 / 3.0) / 41.0 * 100.0),
        (RecallPoints::R40, (2.0 / 3.0) / 40.0 * 100.0),
        (RecallPoints::R11, 1.0 / 11.0 * 100.0),
    ];
    for (points, w) in want {
        let t = evaluate(&gt, &dt, &cfg(points)).unwrap();
        let ap = t.get(ObjClass::Sedan, Metric::ThreeD, 0.3).unwrap();
        assert!(close(ap, w), "{points:?}: {ap} vs {w}");
    }
}

#[test]
fn get_thresholds_by_hand() {
    // 4 ground truths, TP scores 0.9, 0.8, 0.6 (40 samples of recall):
    // i=0 always taken (recall 1/4), i=1 taken since r - cur = 0.75 - 0.025
    // is not below cur - l = 0.025 - 0.5, i=2 is the last: taken.
    assert_eq!(get_thresholds(&[0.6, 0.9, 0.8], 4, 41), vec![0.9, 0.8, 0.6]);
    // 11 sample points with 100 TPs of 100: one threshold near every 0.1 of
    // recall (ranks 1, 10, 20, ..., 100).
    let scores: Vec<f64> = (0..100).map(|i| 1.0 - i as f64 / 1000.0).collect();
    let t = get_thresholds(&scores, 100, 11);
    assert_eq!(t.len(), 11);
    assert_eq!(t[0], 1.0);
    assert!(close(t[1], 1.0 - 9.0 / 1000.0));
    assert!(close(t[10], 1.0 - 99.0 / 1000.0));
}

#[test]
fn iou_threshold_is_strict_and_per_metric() {
    // A prediction shifted 2 m along a 4 m car: BEV IoU 4 / 12 = 1/3, so it
    // matches at 0.3 but not 0.5. Raised by 1 m (height 2, overlap 1 m): 3D
    // IoU is 4 / (16 + 16 - 4) = 1/7, no match at 0.3 in 3D.
    let gt: Vec<Vec<Box3d>> = (0..41).map(|_| vec![car(10.0, 0.0)]).collect();
    let mut p = car(12.0, 0.0);
    p.z = 1.0;
    let dt: Vec<Vec<Detection>> = (0..41).map(|_| vec![det(p, 0.8)]).collect();
    let t = evaluate(&gt, &dt, &exact()).unwrap();
    assert!(close(
        t.get(ObjClass::Sedan, Metric::Bev, 0.3).unwrap(),
        100.0
    ));
    assert_eq!(t.get(ObjClass::Sedan, Metric::Bev, 0.5), Some(0.0));
    assert_eq!(t.get(ObjClass::Sedan, Metric::ThreeD, 0.3), Some(0.0));
}

#[test]
fn evaluate_rejects_mismatched_frames_and_bad_scores() {
    let gt = vec![vec![car(10.0, 0.0)]];
    assert!(evaluate(&gt, &[], &exact()).is_err());
    let dt = vec![vec![det(car(10.0, 0.0), f64::NAN)]];
    assert!(evaluate(&gt, &dt, &exact()).is_err());
}

#[test]
fn rows_have_the_kradar_layout() {
    let b = Box3d {
        class: ObjClass::BusOrTruck,
        x: 30.5,
        y: -2.25,
        z: 0.75,
        l: 10.0,
        w: 3.0,
        h: 3.5,
        yaw: 0.125,
    };
    assert_eq!(
        gt_row(&b),
        "bus 0.00 0 0 50 50 150 150 3.5 3 10 -2.25 0.75 30.5 0.125"
    );
    assert_eq!(
        pred_row(&det(b, 0.5)),
        "bus -1 -1 0 50 50 150 150 3.5 3 10 -2.25 0.75 30.5 0.125 0.5"
    );
    assert_eq!(DUMMY_ROW.split(' ').count(), 16);
}

#[test]
fn rows_round_trip_through_files_and_dummy() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("3").join("00012.txt");
    let dets = vec![
        det(car(11.123456789, -3.3), 0.31),
        det(
            Box3d {
                class: ObjClass::BusOrTruck,
                yaw: -1.2345678901234,
                ..car(40.0, 7.0)
            },
            0.987654321,
        ),
    ];
    write_predictions(&p, &dets).unwrap();
    assert_eq!(read_predictions(&p).unwrap(), dets);
    write_predictions(&p, &[]).unwrap();
    assert_eq!(
        std::fs::read_to_string(&p).unwrap(),
        format!("{DUMMY_ROW}\n")
    );
    assert!(read_predictions(&p).unwrap().is_empty());
    let g = dir.path().join("gt.txt");
    let boxes = vec![car(5.0, 1.0), car(7.5, -1.0)];
    write_ground_truth(&g, &boxes).unwrap();
    assert_eq!(read_ground_truth(&g).unwrap(), boxes);
    // No temporary files are left behind.
    assert_eq!(std::fs::read_dir(p.parent().unwrap()).unwrap().count(), 1);
}

#[test]
fn row_errors_name_file_and_line() {
    let (dir, p) = temp_file(
        "bad.txt",
        "sed -1 -1 0 50 50 150 150 2 2 4 0 0 10 0 0.9\n\nsed -1 -1 0 50 50 150 150 2 x 4 0 0 10 0 0.9\n",
    );
    match read_predictions(&p) {
        Err(Error::Line { path, line, msg }) => {
            assert_eq!(path, p);
            assert_eq!(line, 3);
            assert!(msg.contains("`x`"), "{msg}");
        }
        other => panic!("expected a line error, got {other:?}"),
    }
    // A ground-truth file needs 15 fields; a score column is an error.
    std::fs::write(&p, "sed -1 -1 0 50 50 150 150 2 2 4 0 0 10 0 0.9\n").unwrap();
    assert!(matches!(
        read_ground_truth(&p),
        Err(Error::Line { line: 1, .. })
    ));
    // Unknown keywords are skipped; negative sizes are errors.
    std::fs::write(&p, "ped -1 -1 0 50 50 150 150 2 2 4 0 0 10 0 0.9\n").unwrap();
    assert!(read_predictions(&p).unwrap().is_empty());
    std::fs::write(&p, "sed -1 -1 0 50 50 150 150 -2 2 4 0 0 10 0 0.9\n").unwrap();
    assert!(read_predictions(&p).is_err());
    assert!(matches!(
        read_predictions(&dir.path().join("missing.txt")),
        Err(Error::Io { .. })
    ));
}

mod split_runs {
    use super::exact;
    use super::{car, det};
    use spikingrtnh::boxes::Box3d;
    use spikingrtnh::data::calib::{write_calib, Calib};
    use spikingrtnh::data::labels::{write_labels_v2_0, LabelHeader};
    use spikingrtnh::data::layout::{load_split, write_split, Layout, SplitEntry};
    use spikingrtnh::data::points::{write_points, Points};
    use spikingrtnh::data::roi::Roi;
    use spikingrtnh::detect::HeadDecoder;
    use spikingrtnh::eval::kitti_rows::write_predictions;
    use spikingrtnh::eval::runner::{energy_summary, FrameSource, RunSettings, SplitRunner};
    use spikingrtnh::eval::split::{ground_truth, read_split_predictions};
    use spikingrtnh::eval::{evaluate, Metric};
    use spikingrtnh::ledger::energy::CostTable;
    use spikingrtnh::model::init::random_tensors;
    use spikingrtnh::model::topology::Topology;
    use spikingrtnh::pipeline::{FrameOptions, Plan};
    use std::path::Path;
    use std::sync::atomic::{AtomicUsize, Ordering};

    /// Three frames of sequence 1, labels in the LiDAR frame with the
    /// identity-xy calibration (radar z = label z + 0.7).
    fn write_dataset(root: &Path) -> Vec<Vec<Box3d>> {
        let layout = Layout::synth(root);
        write_calib(&layout.calib_path("1"), &Calib::new(0.0, 0.0)).unwrap();
        let mut entries = Vec::new();
        let mut all = Vec::new();
        for f in 0..3usize {
            let boxes = vec![car(10.0 + 5.0 * f as f64, 1.0), car(30.0, -4.0 + f as f64)];
            let name = format!("{:05}.txt", f + 1);
            let header = LabelHeader {
                rdr_idx: format!("{:05}", f + 1),
                other_idx: vec!["1".into(), "1".into(), "1".into(), "1".into()],
                timestamp: None,
                old_style: false,
            };
            write_labels_v2_0(&layout.label_path("1", &name), &header, &boxes).unwrap();
            // A few points on each car, power 1.
            let mut data = Vec::new();
            for b in &boxes {
                for k in 0..5 {
                    data.extend_from_slice(&[
                        (b.x + 0.3 * k as f64) as f32,
                        b.y as f32,
                        (b.z + 0.7) as f32,
                        1.0,
                    ]);
                }
            }
            write_points(
                &layout.points_path("1", &header.rdr_idx),
                &Points { cols: 4, data },
            )
            .unwrap();
            entries.push(SplitEntry {
                seq: "1".into(),
                name,
            });
            all.push(boxes.iter().map(|b| Box3d { z: b.z + 0.7, ..*b }).collect());
        }
        write_split(&layout.split_path("test"), &entries).unwrap();
        all
    }

    #[test]
    fn mode_a_reads_predictions_per_frame() {
        let dir = tempfile::tempdir().unwrap();
        let radar_boxes = write_dataset(dir.path());
        let frames = load_split(&Layout::synth(dir.path()), "test", &Roi::WIDE).unwrap();
        assert_eq!(ground_truth(&frames), radar_boxes);
        let pdir = dir.path().join("preds");
        // Frame 1 perfect, frame 2 only its first car, frame 3 nothing.
        for (i, f) in frames.iter().enumerate() {
            let d: Vec<_> = radar_boxes[i]
                .iter()
                .take(2 - i.min(2))
                .map(|b| det(*b, 0.9))
                .collect();
            write_predictions(&pdir.join(&f.seq).join(&f.name), &d).unwrap();
        }
        let dt = read_split_predictions(&pdir, &frames, None).unwrap();
        assert_eq!(dt.iter().map(Vec::len).collect::<Vec<_>>(), vec![2, 1, 0]);
        // min_score is strict.
        let none = read_split_predictions(&pdir, &frames, Some(0.9)).unwrap();
        assert!(none.iter().all(Vec::is_empty));
        let t = evaluate(&ground_truth(&frames), &dt, &exact()).unwrap();
        let e = t
            .entries
            .iter()
            .find(|e| e.metric == Metric::Bev && e.iou == 0.7)
            .unwrap();
        assert_eq!((e.num_gt, e.num_det), (6, 3));
        // A missing prediction file is an error naming it.
        std::fs::remove_file(pdir.join("1").join("00002.txt")).unwrap();
        let err = read_split_predictions(&pdir, &frames, None).unwrap_err();
        assert!(err.to_string().contains("00002.txt"), "{err}");
    }

    #[test]
    fn mode_b_parallel_equals_serial_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        write_dataset(dir.path());
        let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/spikingrtnh-tiny.toml");
        let topo = Topology::from_file(&model).unwrap();
        let tensors = random_tensors(&topo, 3);
        let plan = Plan::from_tensors(topo, &tensors).unwrap();
        let g = plan.topology.geometry.clone();
        let (ny, nx) = plan.topology.head_grid().unwrap();
        let roi6 = spikingrtnh::train::data::roi6(&g);
        // Random weights score about sigmoid(-log 99) = 0.01: lower the
        // thresholds so that detections exist.
        let mut spec = plan.topology.head.clone();
        spec.score_threshold = 0.0;
        spec.eval_score_threshold = 0.0;
        spec.nms_post = 20;
        let decoder = HeadDecoder::new(&spec, ny, nx, roi6).unwrap();
        assert_eq!(decoder.anchors().anchors.len(), ny * nx * 4);
        let roi = Roi::of(&g);
        let frames = load_split(&Layout::synth(dir.path()), "test", &roi).unwrap();
        assert_eq!(frames.len(), 3);
        let runner = |out: &Path, jobs: usize| SplitRunner {
            plan: &plan,
            decoder: &decoder,
            opts: FrameOptions::default(),
            costs: CostTable::default(),
            settings: RunSettings {
                model: "tiny".into(),
                model_sha256: "tiny-model".into(),
                weights: "random-3".into(),
                weights_sha256: "random-3-weights".into(),
                steps: 1,
                ratio: None,
                engine: "event".into(),
                ann: false,
            },
            out_dir: out.to_path_buf(),
            jobs,
        };
        let (out1, out2) = (dir.path().join("o1"), dir.path().join("o2"));
        let done = AtomicUsize::new(0);
        let serial = runner(&out1, 1)
            .run(&frames, &|_| {
                done.fetch_add(1, Ordering::Relaxed);
            })
            .unwrap();
        assert_eq!(done.load(Ordering::Relaxed), 3);
        let parallel = runner(&out2, 3).run(&frames, &|_| {}).unwrap();
        assert_eq!(serial, parallel);
        assert!(serial
            .iter()
            .all(|r| !r.detections.is_empty() && r.detections.len() <= 20));
        assert!(serial.iter().all(|r| r.joules > 0.0));
        for f in &frames {
            let a = std::fs::read(out1.join("pred").join(&f.seq).join(&f.name)).unwrap();
            let b = std::fs::read(out2.join("pred").join(&f.seq).join(&f.name)).unwrap();
            assert_eq!(a, b);
        }
        // The rows files are what mode A reads back.
        let back = read_split_predictions(&out1.join("pred"), &frames, None).unwrap();
        let want: Vec<_> = serial.iter().map(|r| r.eval_detections()).collect();
        assert_eq!(back, want);
        // A rerun resumes every frame, even with a rows file deleted.
        std::fs::remove_file(out1.join("pred").join("1").join("00002.txt")).unwrap();
        let resumed = AtomicUsize::new(0);
        let again = runner(&out1, 2)
            .run(&frames, &|s| {
                if s == FrameSource::Resumed {
                    resumed.fetch_add(1, Ordering::Relaxed);
                }
            })
            .unwrap();
        assert_eq!(resumed.load(Ordering::Relaxed), 3);
        assert_eq!(again, serial);
        // The rewritten rows file equals the one written by the first run.
        assert_eq!(
            std::fs::read(out1.join("pred").join("1").join("00002.txt")).unwrap(),
            std::fs::read(out2.join("pred").join("1").join("00002.txt")).unwrap()
        );
        // Other settings do not reuse the stored frames.
        let mut other = runner(&out1, 1);
        other.settings.steps = 2;
        other.opts.steps = 2;
        let recomputed = AtomicUsize::new(0);
        other
            .run(&frames, &|s| {
                if s == FrameSource::Computed {
                    recomputed.fetch_add(1, Ordering::Relaxed);
                }
            })
            .unwrap();
        assert_eq!(recomputed.load(Ordering::Relaxed), 3);
        let e = energy_summary(&serial);
        assert_eq!(e.frames, 3);
        assert!((e.joules_total - serial.iter().map(|r| r.joules).sum::<f64>()).abs() < 1e-15);
    }
}

/// The K-Radar protocols rule by rule, by hand and against K-Radar's own
/// code. The fixtures under `tests/data/kradar_eval/` were made by
/// `tools/kradar_eval/make_fixtures.sh`, which runs K-Radar's
/// `get_official_eval_result_revised` / `get_official_eval_result` (on numba's
/// CUDA simulator) on the same rows.
mod protocols {
    use super::{car, det, exact};
    use serde_json::Value;
    use spikingrtnh::boxes::{Box3d, ObjClass};
    use spikingrtnh::data::labels::Visibility;
    use spikingrtnh::data::layout::Layout;
    use spikingrtnh::data::roi::{ObjectFilter, Roi};
    use spikingrtnh::detect::iou::{bev_iou, iou_3d, kitti_3d_iou, kitti_bev_iou};
    use spikingrtnh::detect::Detection;
    use spikingrtnh::eval::kitti_rows::read_ground_truth;
    use spikingrtnh::eval::split::{
        ground_truth, load_eval_split, read_split_predictions, round_2dp, GroundTruthRules,
    };
    use spikingrtnh::eval::{evaluate, ApTable, IouConvention, Metric, Protocol};
    use std::path::{Path, PathBuf};

    fn fixtures() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/kradar_eval")
    }

    fn json(p: &Path) -> Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    }

    fn box7(v: &Value) -> Box3d {
        let f: Vec<f64> = v
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        Box3d {
            class: ObjClass::Sedan,
            x: f[0],
            y: f[1],
            z: f[2],
            l: f[3],
            w: f[4],
            h: f[5],
            yaw: f[6],
        }
    }

    fn near(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn each_protocol_fixes_its_rules_together() {
        use spikingrtnh::eval::RecallPoints;
        let rows = [
            (
                Protocol::KRadarRevised,
                IouConvention::KRadarRevised,
                RecallPoints::K41,
                true,
            ),
            (
                Protocol::KRadarLegacy,
                IouConvention::KRadarLegacy,
                RecallPoints::R11,
                true,
            ),
            (
                Protocol::Exact,
                IouConvention::Exact,
                RecallPoints::K41,
                false,
            ),
        ];
        for (p, conv, recall, kradar) in rows {
            let c = p.config();
            assert_eq!((c.protocol, c.convention, c.recall), (p, conv, recall));
            assert_eq!(c.empty_class_zero, kradar);
            assert!(c.is_pure_protocol());
            let g = GroundTruthRules::of(p);
            assert_eq!(g.round_2dp, kradar);
            assert_eq!(g.visibility, Visibility::All);
            assert_eq!(g.filter, ObjectFilter::KRadar);
        }
        // The default is K-Radar's revised protocol.
        assert_eq!(
            spikingrtnh::eval::EvalConfig::default(),
            Protocol::KRadarRevised.config()
        );
    }

    #[test]
    fn kradar_iou_equals_kradar_code_bit_for_bit() {
        let cases = json(&fixtures().join("iou_cases.json"));
        let cases = cases["cases"].as_array().unwrap();
        assert_eq!(cases.len(), 200);
        for (i, c) in cases.iter().enumerate() {
            let (gt, dt) = (box7(&c["gt"]), box7(&c["dt"]));
            let want = |k: &str| c[k].as_f64().unwrap();
            assert_eq!(kitti_bev_iou(&gt, &dt), want("bev"), "case {i} BEV");
            assert_eq!(
                kitti_3d_iou(&gt, &dt, 0.5),
                want("3d_revised"),
                "case {i} 3D"
            );
            assert_eq!(
                kitti_3d_iou(&gt, &dt, 1.0),
                want("3d_legacy"),
                "case {i} 3D legacy"
            );
        }
    }

    #[test]
    fn identical_boxes_hit_the_upstream_tolerance_bug() {
        // Every fourth case is a detection bit-identical to its ground truth.
        // K-Radar's f32 point-in-box test (tolerance 1e-6, below the f32
        // rounding of corners near 50 m) gives 0 or 1/3 for many of them;
        // the exact geometry gives 1. The compatibility IoU reproduces it.
        let cases = json(&fixtures().join("iou_cases.json"));
        let (mut zero, mut third, mut one) = (0, 0, 0);
        for c in cases["cases"].as_array().unwrap().iter().step_by(4) {
            let (gt, dt) = (box7(&c["gt"]), box7(&c["dt"]));
            assert_eq!(gt, dt);
            assert!(near(bev_iou(&gt, &dt), 1.0, 1e-9));
            let k = kitti_bev_iou(&gt, &dt);
            assert_eq!(k, c["bev"].as_f64().unwrap());
            if k == 0.0 {
                zero += 1;
            } else if near(k, 1.0 / 3.0, 1e-5) {
                third += 1;
            } else if near(k, 1.0, 1e-5) {
                one += 1;
            }
        }
        assert_eq!(zero + third + one, 50);
        assert!(zero > 0 && third > 0 && one > 0, "{zero} {third} {one}");
    }

    #[test]
    fn offset_box_scored_under_each_protocol() {
        // A 4 x 2 x 2 m car, the detection 0.5 m further along x.
        let gt = car(10.0, 0.0);
        let dt = car(10.5, 0.0);
        // Exact: 3.5 x 2 = 7 of 16 + 16 - 7 = 9 in BEV; same in 3D.
        assert!(near(bev_iou(&gt, &dt), 7.0 / 9.0, 1e-12));
        assert!(near(iou_3d(&gt, &dt), 7.0 / 9.0, 1e-12));
        // K-Radar's rows turn the footprint by 90 degrees: the 2 m side runs
        // along x, 1.5 x 4 = 6 of 10.
        for conv in [IouConvention::KRadarRevised, IouConvention::KRadarLegacy] {
            assert!(near(conv.iou(Metric::Bev, &gt, &dt), 0.6, 1e-7));
            assert!(near(conv.iou(Metric::ThreeD, &gt, &dt), 0.6, 1e-7));
        }
        // Vertical extent: a 1 m tall detection at z = 0.5 over the 2 m car
        // at z = 0. z_center 0.5: [0, 1] in [-1, 1], 8 / 16 = 1/2 (exact
        // too); z_center 1.0 ([z - h, z]): [-0.5, 0.5] vs [-2, 0], 4 / 20.
        let low = Box3d {
            z: 0.5,
            h: 1.0,
            ..gt
        };
        assert!(near(iou_3d(&gt, &low), 0.5, 1e-12));
        assert!(near(
            IouConvention::KRadarRevised.iou(Metric::ThreeD, &gt, &low),
            0.5,
            1e-7
        ));
        assert!(near(
            IouConvention::KRadarLegacy.iou(Metric::ThreeD, &gt, &low),
            0.2,
            1e-7
        ));
        // As AP: 41 frames with the offset detection. At IoU 0.7 exact
        // finds every car (7/9), the K-Radar protocols none (0.6); at 0.5
        // all find them: 100 (41 points) and 100 (11 points, legacy).
        let gts: Vec<Vec<Box3d>> = (0..41).map(|_| vec![gt]).collect();
        let dts: Vec<Vec<Detection>> = (0..41).map(|_| vec![det(dt, 0.9)]).collect();
        let ap = |p: Protocol, m: Metric, iou: f64| {
            evaluate(&gts, &dts, &p.config())
                .unwrap()
                .get(ObjClass::Sedan, m, iou)
                .unwrap()
        };
        for m in [Metric::Bev, Metric::ThreeD] {
            assert!(near(ap(Protocol::Exact, m, 0.7), 100.0, 1e-9));
            assert_eq!(ap(Protocol::KRadarRevised, m, 0.7), 0.0);
            assert_eq!(ap(Protocol::KRadarLegacy, m, 0.7), 0.0);
            assert!(near(ap(Protocol::KRadarRevised, m, 0.5), 100.0, 1e-9));
            assert!(near(ap(Protocol::KRadarLegacy, m, 0.5), 100.0, 1e-9));
        }
    }

    #[test]
    fn ground_truth_rounds_like_numpy() {
        // np.round(v, 2) = rint(v * 100) / 100, ties to even, on the
        // rounded product: 2.675 * 100 is exactly 267.5 in f64, so numpy gives
        // 2.68 where Python's decimal-exact round() gives 2.67. 0.125 is a
        // tie. (Values checked against numpy 2.4.)
        assert_eq!(round_2dp(2.675), 2.68);
        assert_eq!(round_2dp(0.285), 0.28);
        assert_eq!(round_2dp(0.125), 0.12);
        assert_eq!(round_2dp(0.375), 0.38);
        assert_eq!(round_2dp(-1.005), -1.0);
        assert_eq!(round_2dp(20.123456), 20.12);
        assert_eq!(round_2dp(11.115), 11.12);
        assert_eq!(round_2dp(std::f64::consts::FRAC_PI_2), 1.57);
    }

    fn rules_data() -> Layout {
        Layout::synth(fixtures().join("rules/data"))
    }

    fn kradar_rows(dir: &Path, frames: &[spikingrtnh::data::layout::FrameRef]) -> Vec<Vec<Box3d>> {
        frames
            .iter()
            .map(|f| read_ground_truth(&dir.join(&f.seq).join(&f.name)).unwrap())
            .collect()
    }

    #[test]
    fn ground_truth_equals_kradar_rows_with_tags_bounds_and_rounding() {
        let rules = GroundTruthRules::of(Protocol::KRadarRevised);
        let frames = load_eval_split(&rules_data(), "test", &Roi::WIDE, rules).unwrap();
        // 18 frames, of which the 3 copies of the azimuth/pedestrian frame
        // have no evaluated object.
        assert_eq!(frames.len(), 15);
        let want = kradar_rows(&fixtures().join("rules/gt_rows"), &frames);
        assert_eq!(ground_truth(&frames), want);
        // Frame 1 keeps the L1-tagged sedan; frame 2 keeps the sedan on
        // x = 72 and the L-tagged bus on y = 16, and drops x = 72.25.
        assert_eq!(frames[0].boxes.len(), 2);
        assert_eq!(frames[1].boxes.len(), 2);
        assert_eq!(frames[1].boxes[0].x, 72.0);
        assert_eq!(frames[1].boxes[1].y, 16.0);
        // The rounding shows: 20.123456 + 2 m of calibration -> 20.12.
        assert_eq!(frames[0].boxes[0].x, 20.12);
        // Unrounded under exact.
        let ex = load_eval_split(
            &rules_data(),
            "test",
            &Roi::WIDE,
            GroundTruthRules::of(Protocol::Exact),
        )
        .unwrap();
        assert!(near(ex[0].boxes[0].x, 20.123456, 1e-9));
        assert_ne!(ex[0].boxes[0].x, 20.12);
    }

    #[test]
    fn l1_tagged_object_is_evaluated_only_without_only_r() {
        let all = GroundTruthRules::of(Protocol::KRadarRevised);
        assert_eq!(all.visibility, Visibility::All);
        let only_r = GroundTruthRules {
            visibility: Visibility::RadarOnly,
            ..all
        };
        let a = load_eval_split(&rules_data(), "test", &Roi::WIDE, all).unwrap();
        let r = load_eval_split(&rules_data(), "test", &Roi::WIDE, only_r).unwrap();
        // Frame 1: the L1 sedan goes; frame 2: the L bus goes; frame 5 (a
        // lone L1 bus) is left without objects and skipped.
        assert_eq!(a[0].boxes.len(), 2);
        assert_eq!(r[0].boxes.len(), 1);
        assert_eq!(r[1].boxes.len(), 1);
        assert_eq!(a.len(), 15);
        assert_eq!(r.len(), 12);
    }

    #[test]
    fn object_on_the_roi_bound_is_kept_point_on_the_bound_is_cropped() {
        let roi = Roi::WIDE;
        let on = |x: f64, y: f64, z: f64| Box3d {
            x,
            y,
            z,
            ..car(0.0, 0.0)
        };
        for b in [
            on(72.0, 0.0, 0.0),
            on(40.0, 16.0, 0.0),
            on(40.0, -16.0, 7.6),
        ] {
            assert!(roi.keep_object(&b, ObjectFilter::KRadar), "{b:?}");
            assert!(!roi.keep_object(&b, ObjectFilter::Strict), "{b:?}");
            // The input crop stays strict.
            assert!(!roi.contains(b.x, b.y, b.z));
        }
        assert!(!roi.keep_object(&on(72.25, 0.0, 0.0), ObjectFilter::KRadar));
        // Azimuth: 52.9 degrees kept, 53.1 dropped, by both rules.
        for (deg, keep) in [
            (52.9f64, true),
            (53.1, false),
            (-52.9, true),
            (-53.1, false),
        ] {
            let (s, c) = deg.to_radians().sin_cos();
            let b = on(10.0 * c, 10.0 * s, 0.0);
            assert_eq!(roi.keep_object(&b, ObjectFilter::KRadar), keep, "{deg}");
            assert_eq!(roi.keep_object(&b, ObjectFilter::Strict), keep, "{deg}");
        }
    }

    #[test]
    fn empty_class_scores_zero_under_kradar_and_none_under_exact() {
        let gt: Vec<Vec<Box3d>> = (0..3).map(|_| vec![car(10.0, 0.0)]).collect();
        let mut bus = car(20.0, 3.0);
        bus.class = ObjClass::BusOrTruck;
        let dt: Vec<Vec<Detection>> = (0..3).map(|_| vec![det(bus, 0.8)]).collect();
        for p in [Protocol::KRadarRevised, Protocol::KRadarLegacy] {
            let t = evaluate(&gt, &dt, &p.config()).unwrap();
            assert_eq!(t.get(ObjClass::BusOrTruck, Metric::Bev, 0.3), Some(0.0));
            assert_eq!(t.get(ObjClass::BusOrTruck, Metric::ThreeD, 0.7), Some(0.0));
        }
        let t = evaluate(&gt, &dt, &exact()).unwrap();
        assert_eq!(t.get(ObjClass::BusOrTruck, Metric::Bev, 0.3), None);
    }

    /// Compares a table with K-Radar's AP values; returns the largest gap.
    fn compare(t: &ApTable, want: &Value, what: &str) -> f64 {
        let mut worst: f64 = 0.0;
        for (kw, class) in [("sed", ObjClass::Sedan), ("bus", ObjClass::BusOrTruck)] {
            let w = &want[kw];
            let ious: Vec<f64> = w["iou"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap())
                .collect();
            for (key, m) in [("bev", Metric::Bev), ("3d", Metric::ThreeD)] {
                for (k, &iou) in ious.iter().enumerate() {
                    let kr = w[key][k].as_f64().unwrap();
                    let ours = t.get(class, m, iou).unwrap();
                    let gap = (ours - kr).abs();
                    assert!(
                        gap <= 0.01,
                        "{what} {kw} {key} @{iou}: ours {ours}, K-Radar {kr}"
                    );
                    worst = worst.max(gap);
                }
            }
        }
        worst
    }

    #[test]
    fn rule_cases_equal_kradar_code() {
        let want = json(&fixtures().join("rules/kradar.json"));
        for (p, key) in [
            (Protocol::KRadarRevised, "kradar-revised"),
            (Protocol::KRadarLegacy, "kradar-legacy"),
        ] {
            let frames =
                load_eval_split(&rules_data(), "test", &Roi::WIDE, GroundTruthRules::of(p))
                    .unwrap();
            assert_eq!(frames.len() as u64, want["frames"].as_u64().unwrap());
            let dt = read_split_predictions(&fixtures().join("rules/pred"), &frames, None).unwrap();
            let t = evaluate(&ground_truth(&frames), &dt, &p.config()).unwrap();
            compare(&t, &want[key], key);
        }
    }

    #[test]
    fn synthetic_predictions_of_the_tiny_models_equal_kradar_code() {
        // The tiny model's ROI (x to 64 m), 100 test frames, the shipped SNN
        // and ANN's mode-B rows; K-Radar's numbers in kradar-{snn,ann}.json.
        let tiny = Roi {
            x: [0.0, 64.0],
            ..Roi::WIDE
        };
        let data = Layout::synth(fixtures().join("synth/data"));
        for net in ["snn", "ann"] {
            let want = json(&fixtures().join(format!("synth/kradar-{net}.json")));
            for (p, key) in [
                (Protocol::KRadarRevised, "kradar-revised"),
                (Protocol::KRadarLegacy, "kradar-legacy"),
            ] {
                let frames =
                    load_eval_split(&data, "test", &tiny, GroundTruthRules::of(p)).unwrap();
                assert_eq!(frames.len() as u64, want["frames"].as_u64().unwrap());
                let gt = ground_truth(&frames);
                assert_eq!(gt, kradar_rows(&fixtures().join("synth/gt_rows"), &frames));
                let pdir = fixtures().join(format!("synth/pred-{net}"));
                let dt = read_split_predictions(&pdir, &frames, None).unwrap();
                let t = evaluate(&gt, &dt, &p.config()).unwrap();
                let worst = compare(&t, &want[key], &format!("{net} {key}"));
                // Measured: equal to the last bit on these rows.
                assert!(worst < 1e-9, "{net} {key}: largest gap {worst}");
            }
        }
    }
}

/// Mode B's output directory read back by mode A gives the same table.
mod round_trip {
    use std::path::Path;
    use std::process::Command;

    fn bin() -> Command {
        Command::new(env!("CARGO_BIN_EXE_spikingrtnh"))
    }

    fn ok(c: &mut Command) -> String {
        let o = c.output().unwrap();
        assert!(
            o.status.success(),
            "{:?}: {}",
            c,
            String::from_utf8_lossy(&o.stderr)
        );
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn table(p: &Path) -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
        v["table"].clone()
    }

    /// `eval --deploy` runs frames on several workers and stores each
    /// frame's result: its AP tables, its deployment totals (summed in frame
    /// order) and its report are those of one worker, a rerun resumes what
    /// is stored (one frame deleted, the rest reused) with the same report,
    /// and a rerun with another hardware file into the same directory is
    /// refused, naming it.
    #[test]
    fn deploy_eval_does_not_depend_on_jobs_and_resumes() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        ok(bin()
            .args([
                "synth",
                "--frames",
                "5",
                "--seed",
                "8",
                "--test-fraction",
                "1",
            ])
            .arg("--out")
            .arg(&data));
        let eval = |jobs: &str, out: &Path, hw: &str| {
            let mut c = bin();
            c.arg("eval")
                .arg("--model")
                .arg(root.join("models/spikingrtnh-tiny.toml"))
                .arg("--weights")
                .arg(root.join("models/spikingrtnh-tiny-snn.safetensors"))
                .arg("--data")
                .arg(&data)
                .arg("--deploy")
                .arg(root.join("models/hw").join(hw))
                .args(["--jobs", jobs, "--out"])
                .arg(out);
            c
        };
        let run = |jobs: &str, out: &Path| {
            let text = ok(&mut eval(jobs, out, "loihi1.toml"));
            let kept: Vec<String> = text
                .lines()
                .filter(|l| !l.starts_with("wrote "))
                .map(String::from)
                .collect();
            (kept, table(&out.join("eval.json")))
        };
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let (one, three) = (run("1", &a), run("3", &b));
        assert!(
            one.0.iter().any(|l| l.starts_with("deployment on loihi1")),
            "{:?}",
            one.0
        );
        assert_eq!(one, three);
        let stored: Vec<_> = walk(&a.join("deploy"));
        assert_eq!(stored.len(), 5, "{stored:?}");
        let mtime = |p: &Path| std::fs::metadata(p).unwrap().modified().unwrap();
        let before: Vec<_> = stored.iter().map(|p| mtime(p)).collect();
        std::fs::remove_file(&stored[2]).unwrap();
        assert_eq!(run("2", &a), one);
        assert_eq!(walk(&a.join("deploy")), stored);
        // The four kept frames were reused, not run again.
        for (i, p) in stored.iter().enumerate() {
            assert_eq!(mtime(p) == before[i], i != 2, "{}", p.display());
        }
        let o = eval("1", &a, "loihi2.toml").output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(
            !o.status.success() && err.contains("hardware_sha256"),
            "{err}"
        );
    }

    /// Every file below `d`, sorted.
    fn walk(d: &Path) -> Vec<std::path::PathBuf> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                out.extend(walk(&p));
            } else {
                out.push(p);
            }
        }
        out.sort();
        out
    }

    #[test]
    fn mode_b_output_round_trips_through_mode_a() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR"));
        let dir = tempfile::tempdir().unwrap();
        let data = dir.path().join("data");
        let out_b = dir.path().join("b");
        let model = root.join("models/spikingrtnh-tiny.toml");
        ok(bin()
            .args([
                "synth",
                "--frames",
                "6",
                "--seed",
                "5",
                "--test-fraction",
                "1",
            ])
            .arg("--out")
            .arg(&data));
        let b = ok(bin()
            .arg("eval")
            .arg("--model")
            .arg(&model)
            .arg("--weights")
            .arg(root.join("models/spikingrtnh-tiny-snn.safetensors"))
            .arg("--data")
            .arg(&data)
            .args(["--jobs", "1", "--out"])
            .arg(&out_b));
        assert!(b.contains("protocol kradar-revised"), "{b}");
        for (pdir, out) in [(out_b.clone(), "a1"), (out_b.join("pred"), "a2")] {
            let out_a = dir.path().join(out);
            ok(bin()
                .arg("eval")
                .arg("--predictions")
                .arg(&pdir)
                .arg("--model")
                .arg(&model)
                .arg("--data")
                .arg(&data)
                .arg("--out")
                .arg(&out_a));
            assert_eq!(
                table(&out_a.join("eval.json")),
                table(&out_b.join("eval.json"))
            );
            let v: serde_json::Value =
                serde_json::from_str(&std::fs::read_to_string(out_a.join("eval.json")).unwrap())
                    .unwrap();
            assert_eq!(v["setup"]["roi_source"], "model");
            assert_eq!(v["setup"]["roi"][3], 64.0);
        }
        // eval.json of mode B records the whole run.
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out_b.join("eval.json")).unwrap())
                .unwrap();
        let s = &v["setup"];
        assert_eq!(s["protocol"], "kradar-revised");
        assert_eq!(s["mode"], "B");
        assert_eq!(s["run"]["steps"], 1);
        assert_eq!(s["run"]["engine"], "event");
        assert!(s["run"]["weights"]
            .as_str()
            .unwrap()
            .ends_with("tiny-snn.safetensors"));
        assert_eq!(s["ground_truth"]["round_2dp"], true);
        // --roi is checked and named in the error.
        let o = bin()
            .arg("eval")
            .arg("--predictions")
            .arg(&out_b)
            .arg("--data")
            .arg(&data)
            .args(["--roi", "0,-16,-2,64,16"])
            .output()
            .unwrap();
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains("--roi"));
    }
}

/// Ground truth and predictions of different lengths, or a NaN score, are
/// refused with typed problems before any matching.
#[test]
fn mismatched_frames_and_nan_scores_are_typed_input_errors() {
    use spikingrtnh::error::InputProblem;
    let gt = vec![vec![car(10.0, 0.0)], vec![]];
    let err = evaluate(&gt, &[vec![]], &exact()).unwrap_err();
    assert!(
        matches!(&err, Error::Input { at, problem: InputProblem::FrameCounts { gt: 2, pred: 1 } }
            if at == "evaluation"),
        "{err}"
    );
    assert_eq!(
        err.to_string(),
        "input evaluation: 2 ground-truth frames but 1 prediction frames"
    );
    let dt = vec![vec![], vec![det(car(10.0, 0.0), f64::NAN)]];
    let err = evaluate(&gt, &dt, &exact()).unwrap_err();
    assert!(
        matches!(&err, Error::Input { at, problem: InputProblem::NonFiniteScore { score } }
            if at == "evaluation frame 1" && score.is_nan()),
        "{err}"
    );
}
