//! Radar points files and the synthetic radar frame generator: file-format
//! round trips and errors, and properties of the simulated measurement that
//! SpikingRTNH relies on.

use std::path::Path;

use spikingrtnh::data::points::{read_points, write_points, Points};
use spikingrtnh::error::Error;

use crate::common::{assert_boxes_close, f32_bytes, npy_bytes};

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn points_round_trip_4_and_5_columns() {
    let dir = tempfile::tempdir().unwrap();
    for cols in [4usize, 5] {
        let data: Vec<f32> = (0..cols * 7).map(|i| i as f32 * 0.25 - 3.0).collect();
        let p = Points { cols, data };
        let path = dir.path().join(format!("deep/sprdr_{cols}.npy"));
        write_points(&path, &p).unwrap();
        let q = read_points(&path).unwrap();
        assert_eq!(q, p);
        assert_eq!(q.len(), 7);
        assert_eq!(q.row(2), &p.data[2 * cols..3 * cols]);
    }
    // An empty cloud is a valid file.
    let path = dir.path().join("empty.npy");
    write_points(&path, &Points::empty(4)).unwrap();
    assert!(read_points(&path).unwrap().is_empty());
    // No temporary file is left behind.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty());
}

#[test]
fn points_f64_and_fortran_order() {
    let dir = tempfile::tempdir().unwrap();
    // Rows (1,2,3,4) and (5,6,7,8) stored column by column as f8.
    let fortran = [1.0, 5.0, 2.0, 6.0, 3.0, 7.0, 4.0, 8.0];
    let path = dir.path().join("f.npy");
    std::fs::write(
        &path,
        npy_bytes("<f8", true, "(2, 4)", &f64_bytes(&fortran)),
    )
    .unwrap();
    let p = read_points(&path).unwrap();
    assert_eq!(p.cols, 4);
    assert_eq!(p.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
    // C-order f4, 5 columns.
    let c: Vec<f32> = (0..10).map(|i| i as f32).collect();
    std::fs::write(&path, npy_bytes("<f4", false, "(2, 5)", &f32_bytes(&c))).unwrap();
    let p = read_points(&path).unwrap();
    assert_eq!(p.cols, 5);
    assert_eq!(p.row(1), &[5.0, 6.0, 7.0, 8.0, 9.0]);
}

fn expect_format(path: &Path, needle: &str) {
    match read_points(path) {
        Err(Error::Format { path: p, msg }) => {
            assert_eq!(p, path);
            assert!(msg.contains(needle), "message `{msg}` lacks `{needle}`");
        }
        other => panic!("expected a format error containing `{needle}`, got {other:?}"),
    }
}

#[test]
fn bad_points_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.npy");
    // NaN in row 1 of an f4 file; infinity in row 0 of an f8 file.
    let mut nan = vec![1.0f32; 8];
    nan[6] = f32::NAN;
    let mut inf = vec![1.0f64; 8];
    inf[1] = f64::INFINITY;
    // Each file's bytes and a word its error must name.
    let cases: [(Vec<u8>, &str); 8] = [
        (b"this is not numpy".to_vec(), "not a readable .npy"),
        (
            npy_bytes("<f4", false, "(2, 3)", &f32_bytes(&[0.0; 6])),
            "columns",
        ),
        (
            npy_bytes("<f4", false, "(8,)", &f32_bytes(&[0.0; 8])),
            "2-D",
        ),
        (npy_bytes("<i4", false, "(1, 4)", &[0u8; 16]), "dtype"),
        // Three rows promised, one and a half given.
        (
            npy_bytes("<f4", false, "(3, 4)", &f32_bytes(&[1.0; 6])),
            "truncated",
        ),
        // A header promising far more rows than any memory holds.
        (
            npy_bytes("<f4", false, "(1000000000000, 4)", &f32_bytes(&[1.0; 8])),
            "truncated",
        ),
        (npy_bytes("<f4", false, "(2, 4)", &f32_bytes(&nan)), "row 1"),
        (npy_bytes("<f8", false, "(2, 4)", &f64_bytes(&inf)), "row 0"),
    ];
    for (bytes, needle) in cases {
        std::fs::write(&path, bytes).unwrap();
        expect_format(&path, needle);
    }
    assert!(matches!(
        read_points(&dir.path().join("missing.npy")),
        Err(Error::Io { .. })
    ));
    // Writing refuses non-finite values too.
    let p = Points {
        cols: 4,
        data: vec![0.0, 0.0, f32::NAN, 1.0],
    };
    assert!(write_points(&dir.path().join("w.npy"), &p).is_err());
}

// ---------------------------------------------------------------------------
// The synthetic generator.

use spikingrtnh::boxes::Box3d;
use spikingrtnh::data::layout::{load_split, Layout};
use spikingrtnh::data::preprocess::quantile;
use spikingrtnh::data::roi::Roi;
use spikingrtnh::data::synth::{
    frame_from_cube, generate_cube, generate_frame, generate_frames, in_box_fraction,
    points_in_box, SynthConfig,
};
use spikingrtnh::data::weather::{Weather, WeatherChoice};
use spikingrtnh::data::writer::{write_dataset, DatasetOptions};

const CELLS: usize = 180 * 80 * 24;

fn cfg(seed: u64, weather: Weather) -> SynthConfig {
    SynthConfig {
        seed,
        weather: WeatherChoice::Fixed(weather),
        ..Default::default()
    }
}

#[test]
fn quantile_interpolates_like_torch() {
    assert_eq!(quantile(&[4.0, 1.0, 3.0, 2.0], 0.5), 2.5);
    assert_eq!(quantile(&[4.0, 1.0, 3.0, 2.0], 0.0), 1.0);
    assert_eq!(quantile(&[4.0, 1.0, 3.0, 2.0], 1.0), 4.0);
    assert!((quantile(&[0.0, 10.0], 0.99) - 9.9).abs() < 1e-5);
}

#[test]
fn frame_shape_matches_sprdr_files() {
    let c = SynthConfig {
        doppler: true,
        ..cfg(11, Weather::Clear)
    };
    let f = generate_frame(&c, 0);
    assert_eq!(f.points.cols, 5);
    // The cells strictly above the 99th percentile: 1% of the cube.
    let want = CELLS as f64 * 0.01;
    assert!(
        (f.points.len() as f64 - want).abs() <= 2.0,
        "{}",
        f.points.len()
    );
    let roi = Roi::WIDE;
    let mut doppler_nonzero = 0;
    for r in f.points.rows() {
        assert!(roi.contains(r[0] as f64, r[1] as f64, r[2] as f64), "{r:?}");
        // Cell centres of the 0.4 m grid.
        for (v, lo) in [(r[0], 0.0f32), (r[1], -16.0), (r[2], -2.0)] {
            let k = (v - lo) / 0.4 - 0.5;
            assert!((k - k.round()).abs() < 1e-3, "{v} is not a cell centre");
        }
        assert!(r[3] > f.threshold && r[3].is_finite());
        if r[4] != 0.0 {
            doppler_nonzero += 1;
        }
    }
    assert!(doppler_nonzero > f.points.len() / 2);
    // Without Doppler: 4 columns, same cells and powers.
    let g = generate_frame(&cfg(11, Weather::Clear), 0);
    assert_eq!(g.points.cols, 4);
    assert_eq!(g.points.len(), f.points.len());
    assert_eq!(g.points.row(7), &f.points.row(7)[..4]);
}

#[test]
fn deterministic_density_independent_and_parallel_equals_serial() {
    let c = cfg(5, Weather::Clear);
    let a = generate_frame(&c, 3);
    assert_eq!(a, generate_frame(&c, 3));
    assert_ne!(a.points, generate_frame(&cfg(6, Weather::Clear), 3).points);
    assert_ne!(a.points, generate_frame(&c, 4).points);
    // Another density: the same scene, and the 1% cells are a subset of the 10% cells.
    let dense = generate_frame(&SynthConfig { density: 0.1, ..c }, 3);
    assert_eq!(dense.objects, a.objects);
    assert_eq!(dense.boxes, a.boxes);
    assert!(dense.points.len() > 9 * a.points.len());
    let dense_set: std::collections::HashSet<[u32; 4]> = dense
        .points
        .rows()
        .map(|r| {
            [
                r[0].to_bits(),
                r[1].to_bits(),
                r[2].to_bits(),
                r[3].to_bits(),
            ]
        })
        .collect();
    assert!(a.points.rows().all(|r| dense_set.contains(&[
        r[0].to_bits(),
        r[1].to_bits(),
        r[2].to_bits(),
        r[3].to_bits()
    ])));
    // Weather changes the measurement but not the objects.
    let rain = generate_frame(&cfg(5, Weather::Rain), 3);
    assert_eq!(rain.objects.len(), a.objects.len());
    for (p, q) in rain.objects.iter().zip(&a.objects) {
        assert_eq!(p.bbox, q.bbox);
    }
    assert_ne!(rain.points, a.points);
    // Threads do not change results.
    let idx = [0u64, 1, 2, 7];
    let serial: Vec<_> = idx.iter().map(|&i| generate_frame(&c, i)).collect();
    assert_eq!(generate_frames(&c, &idx, 3), serial);
}

/// Mean in-box share over frames `0..n` at each density, from one cube per frame.
fn in_box_by_density(c: &SynthConfig, n: u64, qs: &[f64]) -> Vec<f64> {
    let mut acc = vec![0.0; qs.len()];
    for i in 0..n {
        let cube = generate_cube(c, i);
        for (k, &q) in qs.iter().enumerate() {
            let f = frame_from_cube(c, &cube, q);
            acc[k] += in_box_fraction(&f.points, &f.labelled) / n as f64;
        }
    }
    acc
}

#[test]
fn in_box_share_rises_as_density_falls() {
    let c = cfg(21, Weather::Clear);
    let v = in_box_by_density(&c, 4, &[0.1, 0.01, 0.001]);
    assert!(v[0] < v[1] && v[1] < v[2], "{v:?}");
    // Dense clouds are mostly sidelobes, clutter and noise; the sparsest
    // keep mostly object returns.
    assert!(v[0] < 0.15, "{v:?}");
    assert!(v[2] > 0.3, "{v:?}");
    assert!(v[2] > 3.0 * v[0], "{v:?}");
}

#[test]
fn visible_objects_within_50m_have_points_at_1_percent() {
    let c = cfg(31, Weather::Clear);
    let mut checked = 0;
    for i in 0..5 {
        let f = generate_frame(&c, i);
        for o in &f.objects {
            let b: Box3d = o.bbox;
            let inside_fov = b.y.atan2(b.x).abs() < 50f64.to_radians();
            if o.visible_fraction >= 0.5
                && b.x.hypot(b.y) < 50.0
                && inside_fov
                && c.roi.contains(b.x, b.y, b.z)
            {
                checked += 1;
                assert!(
                    points_in_box(&f.points, &b) > 0,
                    "frame {i}: visible object without points: {b:?}"
                );
            }
        }
    }
    assert!(checked >= 10, "only {checked} objects checked");
}

#[test]
fn weather_raises_the_clutter_share() {
    let clutter = |w: Weather| 1.0 - in_box_by_density(&cfg(41, w), 3, &[0.01])[0];
    let clear = clutter(Weather::Clear);
    for w in [Weather::Rain, Weather::Sleet, Weather::Snow] {
        let c = clutter(w);
        assert!(c > clear, "{w:?}: clutter share {c:.3} vs clear {clear:.3}");
    }
}

#[test]
fn mixed_weather_draws_several_conditions() {
    let c = SynthConfig {
        weather: WeatherChoice::Mixed,
        ..cfg(2, Weather::Clear)
    };
    let ws: std::collections::HashSet<Weather> =
        (0..16).map(|i| generate_cube(&c, i).weather).collect();
    assert!(ws.len() >= 2, "{ws:?}");
    assert!(ws.contains(&Weather::Clear), "{ws:?}");
    for bad in [0.0, -0.1, 1.5, f64::NAN] {
        assert!(SynthConfig { density: bad, ..c }.validate().is_err());
    }
}

#[test]
fn written_data_set_reads_back_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let c = cfg(9, Weather::Clear);
    let opts = DatasetOptions {
        out: dir.path().to_path_buf(),
        frames: 5,
        test_fraction: 0.4,
        threads: 2,
        frames_per_seq: 3,
    };
    let calls = std::sync::atomic::AtomicUsize::new(0);
    let s = write_dataset(&c, &opts, &|| {
        calls.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(s.written.len(), 5);
    assert_eq!(calls.into_inner(), 5);
    let layout = Layout::synth(dir.path());
    let train = std::fs::read_to_string(layout.split_path("train")).unwrap();
    let test = std::fs::read_to_string(layout.split_path("test")).unwrap();
    assert_eq!(train.lines().count(), 3);
    assert_eq!(test, "1,00003_00003.txt\n2,00002_00002.txt\n");
    let mut frames = load_split(&layout, "train", &Roi::WIDE).unwrap();
    frames.extend(load_split(&layout, "test", &Roi::WIDE).unwrap());
    assert!(!frames.is_empty());
    for f in &frames {
        let seq: u64 = f.seq.parse().unwrap();
        let rdr: u64 = f.header.rdr_idx.parse().unwrap();
        let g = generate_frame(&c, (seq - 1) * 3 + rdr - 1);
        assert_eq!(read_points(&f.points_path).unwrap(), g.points);
        // Labels went through the LiDAR frame and back.
        assert_eq!(f.boxes.len(), g.boxes.len());
        for (a, b) in f.boxes.iter().zip(&g.boxes) {
            assert_boxes_close(a, b, 1e-9);
        }
    }
    // Resume: nothing to do; a lost frame is regenerated identically.
    let label = layout.label_path("2", "00001_00001.txt");
    let pts = layout.points_path("2", "00001");
    let before = std::fs::read(&pts).unwrap();
    let s2 = write_dataset(&c, &opts, &|| {}).unwrap();
    assert_eq!((s2.written.len(), s2.skipped), (0, 5));
    std::fs::remove_file(&label).unwrap();
    let s3 = write_dataset(&c, &opts, &|| {}).unwrap();
    assert_eq!((s3.written.len(), s3.skipped), (1, 4));
    assert_eq!(s3.written[0].frame_index, 3);
    assert_eq!(std::fs::read(&pts).unwrap(), before);
    assert!(label.is_file());
    // No temporary files anywhere.
    fn walk(p: &Path, out: &mut Vec<String>) {
        for e in std::fs::read_dir(p).unwrap().flatten() {
            if e.path().is_dir() {
                walk(&e.path(), out);
            } else {
                out.push(e.file_name().to_string_lossy().into_owned());
            }
        }
    }
    let mut names = Vec::new();
    walk(dir.path(), &mut names);
    assert!(names.iter().all(|n| !n.starts_with(".tmp")), "{names:?}");
}

#[test]
fn bev_picture_is_written_atomically_with_the_expected_size() {
    use spikingrtnh::viz::{bev_size, parse_detections, write_bev_png, BevOptions};
    let dir = tempfile::tempdir().unwrap();
    let f = generate_frame(&cfg(3, Weather::Clear), 0);
    let dets = parse_detections(
        r#"{"detections":[{"class":"Sedan","x":20.0,"y":1.0,"z":0.0,"l":4.2,"w":2.1,"h":2.0,"yaw":0.3,"score":0.8},
            {"class":"Bus or Truck","x":40.0,"y":-5.0,"z":1.0,"l":9.5,"w":3.2,"h":3.7,"yaw":0.0,"score":0.2}]}"#,
        Path::new("d.json"),
    )
    .unwrap();
    assert_eq!(dets.len(), 2);
    assert_eq!(dets[1].bbox.class, spikingrtnh::boxes::ObjClass::BusOrTruck);
    assert!((dets[0].bbox.yaw - 0.3).abs() < 1e-12 && dets[0].score == 0.8);
    // A bare array is accepted too; unknown classes and bad JSON are errors.
    let bare =
        r#"[{"class":"BusOrTruck","x":1,"y":2,"z":0,"l":9,"w":3,"h":3,"yaw":0,"score":0.5}]"#;
    assert_eq!(
        parse_detections(bare, Path::new("b.json")).unwrap().len(),
        1
    );
    let unknown = bare.replace("BusOrTruck", "Tram");
    assert!(matches!(
        parse_detections(&unknown, Path::new("u.json")),
        Err(Error::Format { .. })
    ));
    assert!(parse_detections("{\"detections\": 3}", Path::new("x.json")).is_err());

    let out = dir.path().join("pics/bev.png");
    let opts = BevOptions::default();
    write_bev_png(&out, &f.points, &f.boxes, &dets, &opts).unwrap();
    let png = std::fs::read(&out).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let w = u32::from_be_bytes(png[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(png[20..24].try_into().unwrap());
    assert_eq!((w, h), bev_size(&opts));
    let names: Vec<_> = std::fs::read_dir(dir.path().join("pics"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}
