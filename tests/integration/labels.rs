//! Label, calibration and split readers, on the real K-Radar examples and on
//! hand-written lines of every label version.

use std::path::{Path, PathBuf};

use spikingrtnh::boxes::{Box3d, ObjClass};
use spikingrtnh::data::calib::{parse_calib, read_calib, write_calib, Calib};
use spikingrtnh::data::labels::{
    parse_labels, read_labels, write_labels_v2_0, LabelHeader, LabelVersion,
};
use spikingrtnh::data::layout::{load_split, parse_split, write_split, Layout, SplitEntry};
use spikingrtnh::data::roi::Roi;
use spikingrtnh::error::Error;

use crate::common::{assert_boxes_close, temp_file};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-9
}

fn check_new_header_example(path: &Path) {
    let f = read_labels(path, None).unwrap();
    assert_eq!(f.version, Some(LabelVersion::V1_0));
    assert_eq!(f.header.rdr_idx, "00064");
    assert_eq!(f.header.other_idx, vec!["00031", "00091", "00031", "00089"]);
    assert!(!f.header.old_style);
    assert_eq!(
        f.header.timestamp,
        Some("1643184735.987141257".parse::<f64>().unwrap())
    );
    assert_eq!(f.objects.len(), 10);
    let o = &f.objects[0];
    assert_eq!(o.class, Some(ObjClass::Sedan));
    assert_eq!(o.idx, 0);
    assert_eq!(o.prev_idx, Some(0));
    assert!(close(o.x, 6.813800000000006));
    assert!(close(o.y, -6.687499999999999));
    assert!(close(o.z, -0.5));
    assert!(close(o.yaw, 0.5104000000000002f64.to_radians()));
    // Half-extents are doubled.
    assert!(close(o.l, 2.0 * 2.4281));
    assert!(close(o.w, 2.0 * 1.1495999999999997));
    assert!(close(o.h, 2.0 * 1.11));
    let bus = &f.objects[5];
    assert_eq!(bus.class, Some(ObjClass::BusOrTruck));
    assert_eq!(bus.class_name, "Bus or Truck");
    assert!(close(bus.yaw, 180.3983f64.to_radians()));
    assert!(close(bus.l, 2.0 * 9.58629999999999));
    let n_bus = f
        .objects
        .iter()
        .filter(|o| o.class == Some(ObjClass::BusOrTruck))
        .count();
    assert_eq!(n_bus, 2);
}

fn check_old_header_example(path: &Path) {
    let f = read_labels(path, None).unwrap();
    assert_eq!(f.version, Some(LabelVersion::V1_0));
    assert!(f.header.old_style);
    assert_eq!(f.header.rdr_idx, "00857");
    assert_eq!(f.header.other_idx, vec!["00834", "02499"]);
    assert!(close(f.header.timestamp.unwrap(), 1643184534.6934597));
    assert_eq!(f.objects.len(), 6);
    assert_eq!(f.objects[0].prev_idx, Some(-1));
    assert!(close(f.objects[3].yaw, 177f64.to_radians()));
    assert_eq!(f.objects[5].class, Some(ObjClass::BusOrTruck));
    assert!(close(f.objects[5].h, 4.4));
}

#[test]
fn real_example_new_header_fixture() {
    check_new_header_example(&fixture("label_example_v1_0.txt"));
}

#[test]
fn real_example_old_header_fixture() {
    check_old_header_example(&fixture("label_example_v1_0_old_header.txt"));
}

const HDR: &str = "* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)=00012_00010_00030_00010_00029, timestamp=1.5";

#[test]
fn all_four_versions_parse_to_the_same_box() {
    let p = Path::new("mem.txt");
    let lines = [
        (
            LabelVersion::V1_0,
            "*, 3, 2, Sedan, 10.5, -2.25, 0.1, 90, 2.0, 1.0, 0.75",
        ),
        (
            LabelVersion::V1_1,
            "*, R, 3, 2, Sedan, 10.5, -2.25, 0.1, 90, 2.0, 1.0, 0.75",
        ),
        (
            LabelVersion::V2_0,
            "*, 3, Sedan, 10.5, -2.25, 0.1, 90, 2.0, 1.0, 0.75",
        ),
        (
            LabelVersion::V2_1,
            "*, R, 3, Sedan, 10.5, -2.25, 0.1, 90, 2.0, 1.0, 0.75",
        ),
    ];
    for (v, line) in lines {
        let text = format!("{HDR}\n{line}\n");
        let f = parse_labels(&text, p, None).unwrap();
        assert_eq!(f.version, Some(v), "{line}");
        let b = f.objects[0].bbox_lidar().unwrap();
        assert_eq!(f.objects[0].idx, 3);
        assert_eq!(
            b,
            Box3d {
                class: ObjClass::Sedan,
                x: 10.5,
                y: -2.25,
                z: 0.1,
                l: 4.0,
                w: 2.0,
                h: 1.5,
                yaw: std::f64::consts::FRAC_PI_2
            }
        );
        // Forcing the right version gives the same result.
        assert_eq!(parse_labels(&text, p, Some(v)).unwrap(), f);
    }
}

#[test]
fn v2_1_availability_and_other_classes() {
    let text = format!(
        "{HDR}\n*, R, 0, Sedan, 10, 0, 0, 0, 2, 1, 1\n*, L1, 1, Sedan, 12, 0, 0, 0, 2, 1, 1\n*, R, 2, Pedestrian, 5, 1, 0, 0, 0.3, 0.3, 0.9\n"
    );
    let f = parse_labels(&text, Path::new("m.txt"), None).unwrap();
    assert_eq!(f.version, Some(LabelVersion::V2_1));
    assert!(f.objects[0].radar_visible());
    assert!(!f.objects[1].radar_visible());
    assert_eq!(f.objects[2].class, None);
    assert!(f.objects[2].bbox_lidar().is_none());
}

#[test]
fn malformed_line_names_file_and_line() {
    // Line 4 has a bad number; line 2 is blank (ignored but still counted).
    let (dir, path) = temp_file(
        "00001_00001.txt",
        format!("{HDR}\n\n*, 0, Sedan, 1, 2, 0, 0, 2, 1, 1\n*, 1, Sedan, 1, abc, 0, 0, 2, 1, 1\n"),
    );
    match read_labels(&path, None) {
        Err(Error::Line { path: p, line, msg }) => {
            assert_eq!(p, path);
            assert_eq!(line, 4);
            assert!(msg.contains("abc"), "{msg}");
        }
        other => panic!("expected a line error, got {other:?}"),
    }
    let err = read_labels(&path, None).unwrap_err().to_string();
    assert!(err.contains("00001_00001.txt:4:"), "{err}");

    // Each file and the line its error names (`None`: a whole-file error).
    let cases = [
        // Wrong field count, inconsistent with the first line's version.
        (
            format!(
                "{HDR}\n*, 0, Sedan, 1, 2, 0, 0, 2, 1, 1\n*, 0, 0, Sedan, 1, 2, 0, 0, 2, 1, 1\n"
            ),
            Some(3),
        ),
        // Bad header.
        (
            "idx=3\n*, 0, Sedan, 1, 2, 0, 0, 2, 1, 1\n".to_string(),
            Some(1),
        ),
        // Empty file, negative size, non-finite value.
        (String::new(), None),
        (
            format!("{HDR}\n*, 0, Sedan, 1, 2, 0, 0, -2, 1, 1\n"),
            Some(2),
        ),
        (
            format!("{HDR}\n*, 0, Sedan, 1, inf, 0, 0, 2, 1, 1\n"),
            Some(2),
        ),
    ];
    for (text, want) in cases {
        std::fs::write(&path, &text).unwrap();
        match (read_labels(&path, None), want) {
            (Err(Error::Line { line, .. }), Some(n)) => assert_eq!(line, n, "{text}"),
            (Err(Error::Format { .. }), None) => {}
            (other, _) => panic!("{text:?}: expected {want:?}, got {other:?}"),
        }
    }
    // Missing file.
    assert!(matches!(
        read_labels(&dir.path().join("nope.txt"), None),
        Err(Error::Io { .. })
    ));
}

#[test]
fn labels_round_trip_v2_0() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("a/b/00007_00007.txt");
    let header = LabelHeader {
        rdr_idx: "00007".into(),
        other_idx: vec![
            "00007".into(),
            "00021".into(),
            "00007".into(),
            "00020".into(),
        ],
        timestamp: Some(1643184735.5),
        old_style: false,
    };
    let boxes = vec![
        Box3d {
            class: ObjClass::Sedan,
            x: 12.345678901234,
            y: -3.3,
            z: -0.45,
            l: 4.71,
            w: 1.93,
            h: 1.61,
            yaw: 0.0123,
        },
        Box3d {
            class: ObjClass::BusOrTruck,
            x: 40.0,
            y: 7.1,
            z: 0.6,
            l: 12.2,
            w: 2.9,
            h: 3.6,
            yaw: -3.1,
        },
    ];
    write_labels_v2_0(&path, &header, &boxes).unwrap();
    let f = read_labels(&path, None).unwrap();
    assert_eq!(f.version, Some(LabelVersion::V2_0));
    assert_eq!(f.header, header);
    let back: Vec<Box3d> = f.objects.iter().filter_map(|o| o.bbox_lidar()).collect();
    assert_eq!(back.len(), 2);
    for (a, b) in back.iter().zip(&boxes) {
        assert_boxes_close(a, b, 1e-9);
    }
}

#[test]
fn calibration_offset_moves_labels_to_radar_frame() {
    let c = parse_calib("* header\n1, -2.54, 0.3, 0.7\n", Path::new("c.txt")).unwrap();
    assert_eq!(c, Calib::new(-2.54, 0.3));
    let lab = Box3d {
        class: ObjClass::Sedan,
        x: 10.0,
        y: 1.0,
        z: -0.5,
        l: 4.0,
        w: 2.0,
        h: 1.5,
        yaw: 0.2,
    };
    let r = c.lidar_to_radar(&lab);
    assert!(close(r.x, 7.46) && close(r.y, 1.3) && close(r.z, 0.2));
    assert_eq!(r.yaw, lab.yaw);
    let back = c.radar_to_lidar(&r);
    assert!(close(back.x, lab.x) && close(back.y, lab.y) && close(back.z, lab.z));

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("calib_radar_lidar.txt");
    write_calib(&p, &c).unwrap();
    assert_eq!(read_calib(&p).unwrap(), c);
    std::fs::write(&p, "* header\n1, x, 0.3\n").unwrap();
    assert!(matches!(read_calib(&p), Err(Error::Line { line: 2, .. })));
    std::fs::write(&p, "* only one line\n").unwrap();
    assert!(matches!(read_calib(&p), Err(Error::Format { .. })));
}

#[test]
fn split_parsing_and_errors() {
    let p = Path::new("train.txt");
    let e = parse_split("1,00064_00031.txt\n\n12,00002_00002\n", p).unwrap();
    assert_eq!(
        e,
        vec![
            SplitEntry {
                seq: "1".into(),
                name: "00064_00031.txt".into()
            },
            SplitEntry {
                seq: "12".into(),
                name: "00002_00002.txt".into()
            }
        ]
    );
    assert!(matches!(
        parse_split("1,a.txt\nno comma\n", p),
        Err(Error::Line { line: 2, .. })
    ));
    assert!(matches!(
        parse_split("x,a.txt\n", p),
        Err(Error::Line { line: 1, .. })
    ));
}

#[test]
fn load_split_applies_calibration_roi_azimuth_and_skips_empty_frames() {
    let dir = tempfile::tempdir().unwrap();
    let layout = Layout::synth(dir.path());
    write_calib(&layout.calib_path("3"), &Calib::new(-2.0, 0.5)).unwrap();
    let hdr = |i: &str| {
        format!(
            "* idx(tesseract_os2-64_cam-front_os1-128_cam-lrr)={i}_{i}_{i}_{i}_{i}, timestamp=1.0"
        )
    };
    // Frame 1: one object in the ROI (kept), one beyond x = 72 m, one at 60
    // degrees azimuth, one LiDAR-only (v2.1 tag L), one pedestrian.
    std::fs::create_dir_all(dir.path().join("3/info_label")).unwrap();
    std::fs::write(
        layout.label_path("3", "00001_00001.txt"),
        format!(
            "{}\n*, R, 0, Sedan, 22, 1.5, -0.3, 0, 2, 1, 1\n*, R, 1, Sedan, 80, 0, 0, 0, 2, 1, 1\n*, R, 2, Sedan, 7, 12, 0, 0, 2, 1, 1\n*, L, 3, Sedan, 30, 0, 0, 0, 2, 1, 1\n*, R, 4, Pedestrian, 10, 0, 0, 0, 0.3, 0.3, 0.9\n",
            hdr("00001")
        ),
    )
    .unwrap();
    // Frame 2: only an object outside the field of view -> skipped.
    std::fs::write(
        layout.label_path("3", "00002_00002.txt"),
        format!("{}\n*, R, 0, Sedan, 5, 12, 0, 0, 2, 1, 1\n", hdr("00002")),
    )
    .unwrap();
    write_split(
        &layout.split_path("test"),
        &[
            SplitEntry {
                seq: "3".into(),
                name: "00001_00001.txt".into(),
            },
            SplitEntry {
                seq: "3".into(),
                name: "00002_00002.txt".into(),
            },
        ],
    )
    .unwrap();
    let frames = load_split(&layout, "test", &Roi::WIDE).unwrap();
    assert_eq!(frames.len(), 1);
    let f = &frames[0];
    assert_eq!(
        f.points_path,
        dir.path().join("rdr_sparse/3/sprdr_00001.npy")
    );
    assert_eq!(f.boxes.len(), 1);
    let b = f.boxes[0];
    assert!(close(b.x, 20.0) && close(b.y, 2.0) && close(b.z, 0.4));
    assert!(close(b.l, 4.0));
}
