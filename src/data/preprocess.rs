//! K-Radar's preprocessing of a radar cube into a sparse point cloud.
//!
//! Contract: the polar cube is resampled (trilinear in range, azimuth and
//! elevation bins) at the centres of the ROI's 0.4 m Cartesian cells
//! (180 x 80 x 24 for the wide ROI); cells outside the field of view or the
//! simulated range get power 0. Power is divided by [`POWER_NORM`] (1e13).
//! The (1 - q) quantile of all cells' power is taken (linear interpolation, as
//! `torch.quantile`), and the cells strictly above it are kept, each as its
//! cell centre and power: N x 4 `[x, y, z, pw]` f32, or N x 5 with the cell's
//! power-weighted mean Doppler (m/s). Points come in z-major, then y, then x
//! cell order.

use std::sync::{Arc, Mutex, OnceLock};

use crate::data::points::Points;
use crate::data::radar::{PolarCube, RadarConfig};
use crate::data::roi::Roi;

/// K-Radar's power normalisation constant.
pub const POWER_NORM: f64 = 1e13;

/// Per Cartesian cell: the polar bin below it and the fractional offsets.
#[derive(Debug, Clone, Copy, PartialEq)]
struct CellMap {
    /// `(k * n_az + a) * n_el + e` of the lower corner, `u32::MAX` outside.
    base: u32,
    frac: [f32; 3],
}

/// The Cartesian grid and its mapping into the polar cube.
#[derive(Debug, Clone, PartialEq)]
pub struct Resampler {
    pub roi: Roi,
    /// Cells per axis (X, Y, Z).
    pub grid: [usize; 3],
    /// Range bins needed to cover the grid.
    pub range_bins_used: usize,
    az_bins: usize,
    el_bins: usize,
    cells: Vec<CellMap>,
}

impl Resampler {
    /// Builds the mapping for a radar and an ROI.
    pub fn new(radar: &RadarConfig, roi: &Roi) -> Self {
        let grid = roi.grid();
        let [nx, ny, nz] = grid;
        let (na, ne) = (radar.az_bins, radar.el_bins);
        let v = roi.voxel;
        let far = (roi.x[1].powi(2)
            + roi.y[0].abs().max(roi.y[1].abs()).powi(2)
            + roi.z[0].abs().max(roi.z[1].abs()).powi(2))
        .sqrt();
        let range_bins_used = ((far / radar.range_step).ceil() as usize + 2).min(radar.range_bins);
        let mut cells = Vec::with_capacity(nx * ny * nz);
        for iz in 0..nz {
            let z = roi.z[0] + (iz as f64 + 0.5) * v;
            for iy in 0..ny {
                let y = roi.y[0] + (iy as f64 + 0.5) * v;
                for ix in 0..nx {
                    let x = roi.x[0] + (ix as f64 + 0.5) * v;
                    let rho = x.hypot(y);
                    let r = rho.hypot(z);
                    let fk = r / radar.range_step;
                    let fa = (y.atan2(x).to_degrees() - radar.az_min_deg) / radar.az_step_deg;
                    let fe = (z.atan2(rho).to_degrees() - radar.el_min_deg) / radar.el_step_deg;
                    let inside = |f: f64, n: usize| f >= 0.0 && f <= (n - 1) as f64;
                    let map = if inside(fk, range_bins_used) && inside(fa, na) && inside(fe, ne) {
                        // The lower corner, kept one below the last bin so +1 stays inside.
                        let k0 = (fk.floor() as usize).min(range_bins_used - 2);
                        let a0 = (fa.floor() as usize).min(na - 2);
                        let e0 = (fe.floor() as usize).min(ne - 2);
                        CellMap {
                            base: ((k0 * na + a0) * ne + e0) as u32,
                            frac: [
                                (fk - k0 as f64) as f32,
                                (fa - a0 as f64) as f32,
                                (fe - e0 as f64) as f32,
                            ],
                        }
                    } else {
                        CellMap {
                            base: u32::MAX,
                            frac: [0.0; 3],
                        }
                    };
                    cells.push(map);
                }
            }
        }
        Resampler {
            roi: *roi,
            grid,
            range_bins_used,
            az_bins: na,
            el_bins: ne,
            cells,
        }
    }

    /// A shared resampler for this radar and ROI, built once per process.
    pub fn shared(radar: &RadarConfig, roi: &Roi) -> Arc<Resampler> {
        type Cache = Mutex<Vec<(RadarConfig, Roi, Arc<Resampler>)>>;
        static CACHE: OnceLock<Cache> = OnceLock::new();
        let cache = CACHE.get_or_init(|| Mutex::new(Vec::new()));
        let mut g = match cache.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        if let Some((_, _, r)) = g.iter().find(|(c, o, _)| c == radar && o == roi) {
            return r.clone();
        }
        let r = Arc::new(Resampler::new(radar, roi));
        g.push((*radar, *roi, r.clone()));
        r
    }

    /// Number of Cartesian cells.
    pub fn len(&self) -> usize {
        self.cells.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cells.is_empty()
    }

    /// The centre of cell `i` (z-major, then y, then x).
    pub fn cell_centre(&self, i: usize) -> [f32; 3] {
        let [nx, ny, _] = self.grid;
        let (ix, iy, iz) = (i % nx, (i / nx) % ny, i / (nx * ny));
        let v = self.roi.voxel;
        [
            (self.roi.x[0] + (ix as f64 + 0.5) * v) as f32,
            (self.roi.y[0] + (iy as f64 + 0.5) * v) as f32,
            (self.roi.z[0] + (iz as f64 + 0.5) * v) as f32,
        ]
    }

    fn interp(&self, c: &CellMap, v: &[f32]) -> f32 {
        let (na, ne) = (self.az_bins, self.el_bins);
        let b = c.base as usize;
        let [fk, fa, fe] = c.frac;
        let at = |dk: usize, da: usize, de: usize| v[b + (dk * na + da) * ne + de];
        let lerp = |p: f32, q: f32, t: f32| p + (q - p) * t;
        let e00 = lerp(at(0, 0, 0), at(0, 0, 1), fe);
        let e01 = lerp(at(0, 1, 0), at(0, 1, 1), fe);
        let e10 = lerp(at(1, 0, 0), at(1, 0, 1), fe);
        let e11 = lerp(at(1, 1, 0), at(1, 1, 1), fe);
        lerp(lerp(e00, e01, fa), lerp(e10, e11, fa), fk)
    }

    /// Resamples a polar cube: normalised power per cell (0 outside the field
    /// of view) and, if the cube has Doppler, the mean Doppler per cell.
    pub fn resample(&self, cube: &PolarCube) -> (Vec<f32>, Option<Vec<f32>>) {
        let norm = (1.0 / POWER_NORM) as f32;
        let mut pw = vec![0f32; self.cells.len()];
        let mut dop = cube
            .doppler_sum
            .as_ref()
            .map(|_| vec![0f32; self.cells.len()]);
        debug_assert_eq!(cube.range_bins, self.range_bins_used);
        for (i, c) in self.cells.iter().enumerate() {
            if c.base == u32::MAX {
                continue;
            }
            let p = self.interp(c, &cube.power);
            pw[i] = p * norm;
            if let (Some(d), Some(ds)) = (dop.as_mut(), cube.doppler_sum.as_ref()) {
                let s = self.interp(c, ds);
                d[i] = if p > 0.0 { s / p } else { 0.0 };
            }
        }
        (pw, dop)
    }
}

/// The `p` quantile (0..=1) of `values` with linear interpolation between
/// order statistics, as `torch.quantile` / `numpy.quantile`.
pub fn quantile(values: &[f32], p: f64) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mut v = values.to_vec();
    let pos = p.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let frac = (pos - lo as f64) as f32;
    let (_, &mut a, rest) = v.select_nth_unstable_by(lo, |x, y| x.total_cmp(y));
    let b = if frac > 0.0 {
        rest.iter().copied().fold(f32::INFINITY, f32::min)
    } else {
        a
    };
    a + (b - a) * frac
}

/// Keeps the cells above the (1 - q) quantile of `pw` as points (see the
/// module docs). Returns the points and the threshold.
pub fn sparsify(
    resampler: &Resampler,
    pw: &[f32],
    doppler: Option<&[f32]>,
    q: f64,
) -> (Points, f32) {
    let thr = quantile(pw, 1.0 - q);
    let cols = if doppler.is_some() { 5 } else { 4 };
    let mut data = Vec::with_capacity(((q * pw.len() as f64) as usize + 8) * cols);
    for (i, &p) in pw.iter().enumerate() {
        if p > thr {
            let [x, y, z] = resampler.cell_centre(i);
            data.extend_from_slice(&[x, y, z, p]);
            if let Some(d) = doppler {
                data.push(d[i]);
            }
        }
    }
    (Points { cols, data }, thr)
}
