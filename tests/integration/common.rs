//! Helpers several test modules share: hand-built `.npy` files, box
//! comparison, a one-file temp directory, and the detection head of the
//! small hand-written model files.

use std::path::PathBuf;

use spikingrtnh::boxes::Box3d;

/// A version-1.0 `.npy` file built by hand: `descr`, order, shape and raw
/// bytes.
pub fn npy_bytes(descr: &str, fortran: bool, shape: &str, raw: &[u8]) -> Vec<u8> {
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

pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Asserts two boxes have the same class and every coordinate, extent and
/// yaw within `tol`.
pub fn assert_boxes_close(a: &Box3d, b: &Box3d, tol: f64) {
    assert_eq!(a.class, b.class);
    for (u, v) in [
        (a.x, b.x),
        (a.y, b.y),
        (a.z, b.z),
        (a.l, b.l),
        (a.w, b.w),
        (a.h, b.h),
        (a.yaw, b.yaw),
    ] {
        assert!((u - v).abs() <= tol, "{u} vs {v}: {a:?} vs {b:?}");
    }
}

/// A temp directory holding one file `name` with `contents`; the directory
/// lives as long as the returned guard.
pub fn temp_file(name: &str, contents: impl AsRef<[u8]>) -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    std::fs::write(&path, contents).unwrap();
    (dir, path)
}

/// The top of a small hand-written model file: its name, a grid of
/// `extent` (x, y, z) one-metre voxels from the origin, and the default LIF
/// neuron with `reset`.
pub fn small_model(name: &str, extent: [u32; 3], reset: &str) -> String {
    let [x, y, z] = extent;
    format!(
        r#"
name = "{name}"
[geometry]
roi_x = [0.0, {x}.0]
roi_y = [0.0, {y}.0]
roi_z = [0.0, {z}.0]
voxel_size = 1.0
[neuron]
activation = "lif"
decay = 0.25
threshold = 0.5
reset = "{reset}"
init = "zero"
"#
    )
}

/// The three 1x1 readout layers of a one-class, one-rotation head reading
/// `input`, and the `[head]` section naming them (one Sedan anchor).
pub fn one_class_head(input: &str) -> String {
    let mut s = String::new();
    for (name, channels) in [("cls", 1), ("box", 7), ("dir", 2)] {
        s.push_str(&format!(
            "\n[[layer]]\nname = \"{name}\"\nop = \"conv2d\"\ninput = \"{input}\"\n\
             out_channels = {channels}\nkernel = 1\nweight = \"{name}\"\nactivation = \"none\"\n"
        ));
    }
    s + &sedan_head("[0.0]")
}

/// The `[head]` section naming layers `cls`, `box` and `dir`, with one Sedan
/// class at `rotations` (a TOML list).
pub fn sedan_head(rotations: &str) -> String {
    format!(
        r#"
[head]
cls = "cls"
box = "box"
dir = "dir"
[[head.class]]
name = "Sedan"
size = [4.2, 2.1, 2.0]
rotations = {rotations}
bottom_height = -1.08
matched_threshold = 0.5
unmatched_threshold = 0.2
"#
    )
}

/// Asserts that an error message mentions every one of `parts`.
pub fn assert_mentions(msg: &str, parts: &[&str]) {
    for p in parts {
        assert!(
            msg.contains(p),
            "error message {msg:?} should mention {p:?}"
        );
    }
}
