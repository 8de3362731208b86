//! Property tests: arbitrary bytes, and valid files with random byte edits,
//! fed to every parser (npy points, safetensors checkpoint and its header
//! reader, TOML model, cost table, labels, calibration, split, prediction
//! rows) give a result or an error, never a panic; pure noise is an error.
//!
//! The default run is short (64 cases per parser). For a long hunt set
//! `SPIKINGRTNH_FUZZ_CASES`, e.g. `SPIKINGRTNH_FUZZ_CASES=100000 cargo test
//! --release --test integration fuzz_parsers`.

use std::path::Path;

use proptest::prelude::*;
use spikingrtnh::data::calib::parse_calib;
use spikingrtnh::data::labels::parse_labels;
use spikingrtnh::data::layout::parse_split;
use spikingrtnh::data::points::{parse_points, write_points, Points};
use spikingrtnh::eval::kitti_rows::parse_rows;
use spikingrtnh::ledger::energy::CostTable;
use spikingrtnh::model::topology::Topology;
use spikingrtnh::model::weights;

const TINY: &str = include_str!("../../models/spikingrtnh-tiny.toml");
const LOIHI: &str = include_str!("../../models/energy-loihi.toml");
const LABEL: &str = include_str!("../data/label_example_v1_0.txt");
const CALIB: &str = "calib\n0.0, -2.54, 0.3\n";
const SPLIT: &str = "1,00001_00001.txt\n1,00002_00002.txt\n2,00051_00051\n";
const ROWS: &str = "Sedan 0.00 0 0.00 0 0 50 50 1.90 2.10 4.20 10.0 2.0 -0.5 0.10 0.95\n";

fn cases() -> u32 {
    std::env::var("SPIKINGRTNH_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64)
}

fn tiny() -> Topology {
    Topology::from_toml(TINY, "tiny.toml").unwrap()
}

/// A small valid points file.
fn npy_bytes() -> Vec<u8> {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("p.npy");
    let pts = Points {
        cols: 4,
        data: (0..40).map(|i| i as f32 * 0.5).collect(),
    };
    write_points(&p, &pts).unwrap();
    std::fs::read(p).unwrap()
}

/// A valid checkpoint of a one-tensor-per-layer model is too large to
/// mutate quickly; a small safetensors file exercises the same reader.
fn safetensors_bytes() -> Vec<u8> {
    let data: Vec<u8> = (0..16u8).collect();
    let v =
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 2], &data).unwrap();
    safetensors::serialize(vec![("a.weight".to_string(), v)], None).unwrap()
}

/// A valid file with up to 8 random byte edits (overwrite, insert, delete)
/// and an optional truncation.
fn mutated(base: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let n = base.len().max(1);
    (
        prop::collection::vec((0..n, any::<u8>(), 0u8..3), 0..8),
        prop::option::of(0..n),
    )
        .prop_map(move |(edits, cut)| {
            let mut b = base.clone();
            for (at, byte, op) in edits {
                let at = at.min(b.len());
                match op {
                    0 if at < b.len() => b[at] = byte,
                    1 => b.insert(at, byte),
                    _ if at < b.len() => {
                        b.remove(at);
                    }
                    _ => {}
                }
            }
            if let Some(c) = cut {
                b.truncate(c);
            }
            b
        })
}

fn noise() -> impl Strategy<Value = Vec<u8>> {
    prop::collection::vec(any::<u8>(), 0..512)
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

/// Every text parser on one input; none may panic.
fn all_text_parsers(b: &[u8]) {
    let p = Path::new("fuzz.txt");
    let t = text(b);
    let _ = Topology::from_toml(&t, "fuzz.toml");
    let _ = CostTable::from_toml(&t, p);
    let _ = parse_labels(&t, p, None);
    let _ = parse_calib(&t, p);
    let _ = parse_split(&t, p);
    let _ = parse_rows(&t, p, 16);
    let _ = parse_rows(&t, p, 15);
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: cases(),
        failure_persistence: None,
        ..ProptestConfig::default()
    })]

    #[test]
    fn noise_is_an_error_for_binary_parsers(b in noise()) {
        let p = Path::new("fuzz.bin");
        prop_assert!(parse_points(&b, p).is_err());
        prop_assert!(weights::load_from_bytes(&b, p, &tiny()).is_err());
        all_text_parsers(&b);
    }

    #[test]
    fn mutated_points_never_panic(b in mutated(npy_bytes())) {
        if let Ok(pts) = parse_points(&b, Path::new("fuzz.npy")) {
            // Whatever parses is a well-formed cloud.
            prop_assert!(pts.cols == 4 || pts.cols == 5);
            prop_assert_eq!(pts.data.len() % pts.cols, 0);
            prop_assert!(pts.data.iter().all(|v| v.is_finite()));
        }
    }

    #[test]
    fn mutated_safetensors_never_panic(b in mutated(safetensors_bytes())) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("w.safetensors");
        std::fs::write(&p, &b).unwrap();
        // The bounded reader accepts only files whose size its header
        // explains, and then returns them whole (the tensor loader checks
        // the rest).
        if let Ok(read) = weights::read_bounded(&p, 1 << 20) {
            prop_assert_eq!(&read, &b);
        }
        let _ = weights::load_from_bytes(&b, &p, &tiny());
    }

    #[test]
    fn mutated_model_files_never_panic(b in mutated(TINY.as_bytes().to_vec())) {
        let _ = Topology::from_toml(&text(&b), "fuzz.toml");
    }

    #[test]
    fn mutated_cost_tables_never_panic(b in mutated(LOIHI.as_bytes().to_vec())) {
        if let Ok(c) = CostTable::from_toml(&text(&b), Path::new("fuzz.toml")) {
            prop_assert!(c.entries().iter().all(|(_, v)| v.is_finite() && *v >= 0.0));
        }
    }

    #[test]
    fn mutated_labels_calib_split_rows_never_panic(
        l in mutated(LABEL.as_bytes().to_vec()),
        c in mutated(CALIB.as_bytes().to_vec()),
        s in mutated(SPLIT.as_bytes().to_vec()),
        r in mutated(ROWS.as_bytes().to_vec()),
    ) {
        let p = Path::new("fuzz.txt");
        if let Ok(f) = parse_labels(&text(&l), p, None) {
            for o in &f.objects {
                prop_assert!(o.l.is_finite() && o.w.is_finite() && o.h.is_finite());
            }
        }
        let _ = parse_calib(&text(&c), p);
        if let Ok(entries) = parse_split(&text(&s), p) {
            let mut keys: Vec<_> = entries.iter().map(|e| (&e.seq, &e.name)).collect();
            keys.sort();
            let n = keys.len();
            keys.dedup();
            prop_assert_eq!(keys.len(), n, "a split never lists a frame twice");
        }
        let _ = parse_rows(&text(&r), p, 16);
        all_text_parsers(&r);
    }
}
