//! Radar points files and the synthetic radar frame generator: file-format
//! round trips and errors, and properties of the simulated measurement that
//! SpikingRTNH relies on.

use std::path::Path;

use spikingrtnh::data::points::{read_points, write_points, Points};
use spikingrtnh::error::Error;

/// Builds a version-1.0 `.npy` file by hand: `descr`, order, shape and raw bytes.
fn npy_bytes(descr: &str, fortran: bool, shape: &str, raw: &[u8]) -> Vec<u8> {
    let mut dict = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    // Pad so that magic (6) + version (2) + length (2) + dict + '\n' is a multiple of 64.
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

fn f64_bytes(v: &[f64]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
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
    std::fs::write(&path, b"this is not numpy").unwrap();
    expect_format(&path, "not a readable .npy");
    std::fs::write(
        &path,
        npy_bytes("<f4", false, "(2, 3)", &f32_bytes(&[0.0; 6])),
    )
    .unwrap();
    expect_format(&path, "columns");
    std::fs::write(
        &path,
        npy_bytes("<f4", false, "(8,)", &f32_bytes(&[0.0; 8])),
    )
    .unwrap();
    expect_format(&path, "2-D");
    std::fs::write(&path, npy_bytes("<i4", false, "(1, 4)", &[0u8; 16])).unwrap();
    expect_format(&path, "dtype");
    // Three rows promised, one and a half given.
    std::fs::write(
        &path,
        npy_bytes("<f4", false, "(3, 4)", &f32_bytes(&[1.0; 6])),
    )
    .unwrap();
    expect_format(&path, "truncated");
    // NaN in row 1.
    let mut v = vec![1.0f32; 8];
    v[6] = f32::NAN;
    std::fs::write(&path, npy_bytes("<f4", false, "(2, 4)", &f32_bytes(&v))).unwrap();
    expect_format(&path, "row 1");
    // Infinity in an f8 file.
    let mut v = vec![1.0f64; 8];
    v[1] = f64::INFINITY;
    std::fs::write(&path, npy_bytes("<f8", false, "(2, 4)", &f64_bytes(&v))).unwrap();
    expect_format(&path, "row 0");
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
