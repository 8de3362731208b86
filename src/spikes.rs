//! `--dump-spikes DIR`: every spike of a run as int32 `.npy` files, so that
//! anyone can recount the ledger.
//!
//! Format: one file per spiking population and step,
//! `DIR/{layer}_t{step}.npy` (step counted from 1), int32 of shape N x 4
//! `[z, y, x, channel]` for 3D populations and N x 3 `[y, x, channel]` for 2D
//! ones (Z = 1), rows in the canonical (site, channel) order. A layer that
//! emitted no spike in a step gets a 0-row file. `DIR/index.json` lists the
//! files with each population's grid and channel count.

use std::path::Path;

use npyz::WriterBuilder;
use serde::Serialize;

use crate::engine::{unpack, SpikeRecord};
use crate::error::{Error, Result};
use crate::graph::{PopKind, SynapticGraph};

#[derive(Serialize)]
struct IndexEntry {
    layer: String,
    step: usize,
    file: String,
    grid: [usize; 3],
    channels: usize,
    spikes: usize,
    columns: Vec<&'static str>,
}

/// Writes the spike files and the index (each file atomically).
pub fn dump(dir: &Path, graph: &SynapticGraph, rec: &SpikeRecord) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut index = Vec::new();
    for (p, pop) in graph.pops.iter().enumerate() {
        if !matches!(pop.kind, PopKind::Lif(_)) {
            continue;
        }
        let two_d = pop.grid.z == 1;
        let cols = if two_d { 3 } else { 4 };
        for (t, spikes) in rec.per_pop[p].iter().enumerate() {
            let mut data: Vec<i32> = Vec::with_capacity(spikes.len() * cols);
            for &s in spikes {
                let (site, ch) = unpack(s);
                let [z, y, x] = pop.grid.coords(site);
                if !two_d {
                    data.push(z as i32);
                }
                data.extend([y as i32, x as i32, ch as i32]);
            }
            let file = format!("{}_t{}.npy", pop.name, t + 1);
            let path = dir.join(&file);
            let mut bytes = Vec::new();
            {
                let mut w = npyz::WriteOptions::<i32>::new()
                    .default_dtype()
                    .shape(&[spikes.len() as u64, cols as u64])
                    .writer(&mut bytes)
                    .begin_nd()
                    .map_err(|e| Error::io(&path, e))?;
                w.extend(data.iter().copied())
                    .map_err(|e| Error::io(&path, e))?;
                w.finish().map_err(|e| Error::io(&path, e))?;
            }
            crate::io::write_atomic(&path, &bytes)?;
            index.push(IndexEntry {
                layer: pop.name.clone(),
                step: t + 1,
                file,
                grid: pop.grid.dims(),
                channels: pop.channels,
                spikes: spikes.len(),
                columns: if two_d {
                    vec!["y", "x", "channel"]
                } else {
                    vec!["z", "y", "x", "channel"]
                },
            });
        }
    }
    let json = serde_json::to_vec_pretty(&index)
        .map_err(|e| Error::format(dir.join("index.json"), e.to_string()))?;
    crate::io::write_atomic(&dir.join("index.json"), &json)
}

/// Reads one dump file back as (site, channel) packed spikes of `grid`.
pub fn read_dump(path: &Path, grid: crate::ops::Grid) -> Result<Vec<u64>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| Error::format(path, e.to_string()))?;
    let shape = npy.shape().to_vec();
    if shape.len() != 2 || !(shape[1] == 3 || shape[1] == 4) {
        return Err(Error::format(
            path,
            format!("expected N x 3 or N x 4, got {shape:?}"),
        ));
    }
    let cols = shape[1] as usize;
    let data: Vec<i32> = npy
        .into_vec()
        .map_err(|e| Error::format(path, e.to_string()))?;
    Ok(data
        .chunks_exact(cols)
        .map(|r| {
            let (z, y, x, c) = if cols == 4 {
                (r[0], r[1], r[2], r[3])
            } else {
                (0, r[0], r[1], r[2])
            };
            crate::engine::pack(grid.site(z as usize, y as usize, x as usize), c as usize)
        })
        .collect())
}
