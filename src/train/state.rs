//! The optimiser sidecar of a checkpoint, for exact resumption:
//! `{checkpoint}.adam.safetensors` holds `m.{param}` and `v.{param}` (f32,
//! the delivery layout of `TrainNet::params`) and metadata `t` (optimiser
//! steps), `epoch` (epochs finished), `seed` and `checkpoint_sha256`.
//!
//! The pair is committed as one unit: the trainer writes the checkpoint
//! first and the sidecar last, and the sidecar records the SHA-256 of the
//! checkpoint beside it (or `none` when there is none). [`load`] refuses a
//! sidecar whose record does not match the checkpoint on disk, so a kill
//! between the two renames, or a checkpoint replaced by hand, cannot resume
//! from mismatched state.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors};

use super::optim::AdamW;
use crate::error::{Error, Result};

/// Where the sidecar of `checkpoint` lives.
pub fn sidecar_path(checkpoint: &Path) -> PathBuf {
    let mut s = checkpoint.as_os_str().to_owned();
    s.push(".adam.safetensors");
    PathBuf::from(s)
}

/// The checkpoint a sidecar belongs to (the inverse of [`sidecar_path`]).
pub fn checkpoint_of(sidecar: &Path) -> Option<PathBuf> {
    let s = sidecar.to_str()?;
    s.strip_suffix(".adam.safetensors").map(PathBuf::from)
}

/// The record of the checkpoint beside `sidecar`: its SHA-256, or `none`.
fn checkpoint_record(sidecar: &Path) -> Result<String> {
    let Some(ck) = checkpoint_of(sidecar) else {
        return Ok("none".to_string());
    };
    match std::fs::metadata(&ck) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok("none".to_string()),
        Err(e) => Err(Error::io(&ck, e)),
        Ok(_) => Ok(crate::io::sha256_hex(&crate::io::read_regular(&ck)?)),
    }
}

/// Progress stored beside the optimiser moments.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Progress {
    pub epoch: usize,
    pub seed: u64,
}

/// Writes the sidecar atomically.
pub fn save(path: &Path, names: &[String], opt: &AdamW, progress: Progress) -> Result<()> {
    let mut owned: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for (i, n) in names.iter().enumerate() {
        for (tag, t) in [("m", &opt.m[i]), ("v", &opt.v[i])] {
            let bytes: Vec<u8> = t.iter().flat_map(|v| v.to_le_bytes()).collect();
            owned.push((format!("{tag}.{n}"), vec![t.len()], bytes));
        }
    }
    let views = owned
        .iter()
        .map(|(n, s, b)| {
            safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| Error::format(path, format!("cannot serialise {n}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let meta: HashMap<String, String> = [
        ("t".to_string(), opt.t.to_string()),
        ("epoch".to_string(), progress.epoch.to_string()),
        ("seed".to_string(), progress.seed.to_string()),
        ("checkpoint_sha256".to_string(), checkpoint_record(path)?),
    ]
    .into_iter()
    .collect();
    let bytes = safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::format(path, format!("cannot serialise: {e}")))?;
    crate::io::write_atomic(path, &bytes)
}

/// Reads a sidecar into `opt` (shapes must match the parameters), after
/// checking that it was written together with the checkpoint beside it.
pub fn load(path: &Path, names: &[String], opt: &mut AdamW) -> Result<Progress> {
    let max: u64 = opt.m.iter().map(|m| m.len() as u64 * 8).sum();
    let bytes = crate::model::weights::read_bounded(path, max)?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::format(path, format!("not a safetensors file: {e}")))?;
    let meta = header.metadata().clone().unwrap_or_default();
    let num = |k: &str| -> Result<u64> {
        meta.get(k)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| Error::format(path, format!("metadata `{k}` missing or not a number")))
    };
    let recorded = meta.get("checkpoint_sha256").ok_or_else(|| {
        Error::format(
            path,
            "metadata `checkpoint_sha256` missing: this optimiser state cannot be matched to its checkpoint",
        )
    })?;
    let actual = checkpoint_record(path)?;
    if *recorded != actual {
        let ck = checkpoint_of(path).unwrap_or_default();
        return Err(Error::Mismatch {
            path: ck,
            differs: vec![format!(
                "checkpoint_sha256: {recorded} recorded in {} -> {actual} on disk (the checkpoint and its optimiser state were not written together: a run stopped between the two writes, or the checkpoint was replaced)",
                path.display()
            )],
            hint: "resume from a checkpoint whose optimiser state matches, or train without --resume".into(),
        });
    }
    opt.t = num("t")?;
    let progress = Progress {
        epoch: num("epoch")? as usize,
        seed: num("seed")?,
    };
    for (i, n) in names.iter().enumerate() {
        for tag in ["m", "v"] {
            let name = format!("{tag}.{n}");
            let view = st.tensor(&name).map_err(|_| Error::Tensor {
                name: name.clone(),
                msg: format!("missing from {}", path.display()),
            })?;
            let want = opt.m[i].len();
            if view.dtype() != Dtype::F32 || view.data().len() != want * 4 {
                return Err(Error::Tensor {
                    name,
                    msg: format!("in {} must be f32 with {want} values", path.display()),
                });
            }
            let vals: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect();
            if tag == "m" {
                opt.m[i] = vals;
            } else {
                opt.v[i] = vals;
            }
        }
    }
    Ok(progress)
}
