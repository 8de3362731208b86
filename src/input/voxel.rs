//! ROI crop and voxelisation, as spconv's `PointToVoxel` with one point per
//! voxel.
//!
//! Shape contract: a point is kept only when strictly inside the ROI on
//! every axis; its voxel is `floor((c - min) / voxel_size)` per axis,
//! computed in f32 as spconv does; the first point (in input order) of a
//! voxel wins and later ones are dropped. Features are the point's first
//! `input_dim` columns.

use crate::data::points::Points;
use crate::model::topology::Geometry;
use crate::ops::Grid;

/// Occupied voxels of one time step, site ascending.
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelFrame {
    pub grid: Grid,
    pub channels: usize,
    pub sites: Vec<u32>,
    /// `sites.len() * channels` values.
    pub feats: Vec<f32>,
}

impl VoxelFrame {
    pub fn len(&self) -> usize {
        self.sites.len()
    }
    pub fn is_empty(&self) -> bool {
        self.sites.is_empty()
    }
}

/// Indices of the points strictly inside the ROI, in input order.
pub fn roi_indices(geom: &Geometry, points: &Points) -> Vec<usize> {
    let [rx, ry, rz] = geom.roi;
    let inside = |v: f32, r: [f64; 2]| (v as f64) > r[0] && (v as f64) < r[1];
    (0..points.len())
        .filter(|&i| {
            let p = points.row(i);
            inside(p[0], rx) && inside(p[1], ry) && inside(p[2], rz)
        })
        .collect()
}

/// Voxelises the points `idx` (in that order).
pub fn voxelize(geom: &Geometry, points: &Points, idx: &[usize]) -> VoxelFrame {
    let g = geom.grid;
    let vs = geom.voxel_size as f32;
    let mins = [
        geom.roi[0][0] as f32,
        geom.roi[1][0] as f32,
        geom.roi[2][0] as f32,
    ];
    let c = geom.input_dim;
    let mut taken: hashbrown::HashMap<u32, usize> = hashbrown::HashMap::with_capacity(idx.len());
    for &i in idx {
        let p = points.row(i);
        let ix = ((p[0] - mins[0]) / vs).floor();
        let iy = ((p[1] - mins[1]) / vs).floor();
        let iz = ((p[2] - mins[2]) / vs).floor();
        // Rounding can put a point just inside the ROI's far edge one voxel
        // past the grid; spconv drops such points, and so do we.
        if ix < 0.0
            || iy < 0.0
            || iz < 0.0
            || ix >= g.x as f32
            || iy >= g.y as f32
            || iz >= g.z as f32
        {
            continue;
        }
        let site = g.site(iz as usize, iy as usize, ix as usize) as u32;
        taken.entry(site).or_insert(i);
    }
    let mut occupied: Vec<(u32, usize)> = taken.into_iter().collect();
    occupied.sort_unstable();
    let mut sites = Vec::with_capacity(occupied.len());
    let mut feats = Vec::with_capacity(occupied.len() * c);
    for (s, i) in occupied {
        sites.push(s);
        feats.extend_from_slice(&points.row(i)[..c]);
    }
    VoxelFrame {
        grid: g,
        channels: c,
        sites,
        feats,
    }
}
