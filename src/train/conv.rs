//! Forward and backward passes of every weighted op (conv3d of any stride,
//! the (Z,1,1) toBEV conv, ConvTranspose2d, 1x1 conv2d), all expressed, as
//! in `ops`, as a (possibly transposed) 3D convolution over a `Grid`.
//!
//! Shape contract: feature maps are one sample, channels-last,
//! `x[site * c + ch]` with `site` in raster order. Weights are in the
//! delivery layout `[kz][ky][kx][c_in][c_out]` (flat kernel index
//! `k = (kz * Ky + ky) * Kx + kx`), biases `(c_out)`. `active[site]` marks
//! input rows holding a non-zero value; rows not marked are skipped, which
//! is exact (they add nothing), and makes spike and empty-voxel inputs cheap.

use crate::ops::{AxisTable, Grid, Kernel};

/// The connection tables of one op between its input and output grids.
#[derive(Debug, Clone)]
pub struct ConvGeom {
    pub c_in: usize,
    pub c_out: usize,
    pub in_grid: Grid,
    pub out_grid: Grid,
    pub ksize: [usize; 3],
    fwd: [AxisTable; 3],
    inv: [AxisTable; 3],
}

impl ConvGeom {
    /// Builds the per-axis link tables (padding excluded).
    pub fn new(kernel: &Kernel, c_in: usize, c_out: usize, in_grid: Grid, out_grid: Grid) -> Self {
        let i = in_grid.dims();
        let o = out_grid.dims();
        let (f0, i0) = kernel.axis_tables(0, i[0], o[0]);
        let (f1, i1) = kernel.axis_tables(1, i[1], o[1]);
        let (f2, i2) = kernel.axis_tables(2, i[2], o[2]);
        ConvGeom {
            c_in,
            c_out,
            in_grid,
            out_grid,
            ksize: kernel.size,
            fwd: [f0, f1, f2],
            inv: [i0, i1, i2],
        }
    }

    /// Weights in the delivery layout.
    pub fn weight_len(&self) -> usize {
        self.ksize.iter().product::<usize>() * self.c_in * self.c_out
    }

    #[inline]
    fn k(&self, kz: u32, ky: u32, kx: u32) -> usize {
        (kz as usize * self.ksize[1] + ky as usize) * self.ksize[2] + kx as usize
    }

    /// `out = conv(x) + bias` (gathered per output site, inputs in ascending
    /// site and channel order).
    pub fn forward(&self, x: &[f32], active: &[bool], w: &[f32], bias: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; self.out_grid.sites() * self.c_out];
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the enabled features.
            unsafe { self.forward_avx2(x, active, w, bias, &mut out) };
            return out;
        }
        self.forward_dispatch(x, active, w, bias, &mut out);
        out
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn forward_avx2(
        &self,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        self.forward_dispatch(x, active, w, bias, out)
    }

    #[inline(always)]
    fn forward_dispatch(
        &self,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        // Sparse inputs (spikes, voxels) are cheaper pushed from the few
        // active sites; dense ones are gathered with the row in registers.
        let n_active = active.iter().filter(|&&a| a).count();
        let scatter = 2 * n_active < active.len();
        macro_rules! fixed {
            ($($co:literal);*) => {
                match self.c_out {
                    $($co if scatter => self.forward_scatter::<$co>(x, active, w, bias, out),)*
                    $($co => self.forward_fixed::<$co>(x, active, w, bias, out),)*
                    _ => self.forward_generic(x, active, w, bias, out),
                }
            };
        }
        fixed!(3; 4; 5; 6; 8; 16; 28; 32; 64)
    }

    /// Pushes every active input site's contributions to its outputs.
    #[inline(always)]
    fn forward_scatter<const CO: usize>(
        &self,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        let ci = self.c_in;
        for row in out.chunks_exact_mut(CO) {
            row.copy_from_slice(bias);
        }
        for (s, &on) in active.iter().enumerate() {
            if !on {
                continue;
            }
            let row = &x[s * ci..(s + 1) * ci];
            let [iz, iy, ix] = self.in_grid.coords(s);
            for &(oz, kz) in self.fwd[0].of(iz) {
                for &(oy, ky) in self.fwd[1].of(iy) {
                    for &(ox, kx) in self.fwd[2].of(ix) {
                        let o = self.out_grid.site(oz as usize, oy as usize, ox as usize);
                        let k = self.k(kz, ky, kx);
                        let wk = &w[k * ci * CO..(k + 1) * ci * CO];
                        let acc: &mut [f32; CO] = (&mut out[o * CO..(o + 1) * CO])
                            .try_into()
                            .expect("CO lanes");
                        for (c, &v) in row.iter().enumerate() {
                            if v != 0.0 {
                                let wr: &[f32; CO] =
                                    wk[c * CO..(c + 1) * CO].try_into().expect("CO lanes");
                                for l in 0..CO {
                                    acc[l] += v * wr[l];
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// The output row stays in registers over all links of a site.
    #[inline(always)]
    fn forward_fixed<const CO: usize>(
        &self,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        let ci = self.c_in;
        for (o, accs) in out.chunks_exact_mut(CO).enumerate() {
            let mut acc = [0.0f32; CO];
            acc.copy_from_slice(bias);
            let [oz, oy, ox] = self.out_grid.coords(o);
            for &(iz, kz) in self.inv[0].of(oz) {
                for &(iy, ky) in self.inv[1].of(oy) {
                    for &(ix, kx) in self.inv[2].of(ox) {
                        let s = self.in_grid.site(iz as usize, iy as usize, ix as usize);
                        if !active[s] {
                            continue;
                        }
                        let k = self.k(kz, ky, kx);
                        let row = &x[s * ci..(s + 1) * ci];
                        let wk = &w[k * ci * CO..(k + 1) * ci * CO];
                        for (c, &v) in row.iter().enumerate() {
                            if v != 0.0 {
                                let wr: &[f32; CO] =
                                    wk[c * CO..(c + 1) * CO].try_into().expect("CO lanes");
                                for l in 0..CO {
                                    acc[l] += v * wr[l];
                                }
                            }
                        }
                    }
                }
            }
            accs.copy_from_slice(&acc);
        }
    }

    fn forward_generic(
        &self,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        bias: &[f32],
        out: &mut [f32],
    ) {
        let (ci, co) = (self.c_in, self.c_out);
        for (o, acc) in out.chunks_exact_mut(co).enumerate() {
            acc.copy_from_slice(bias);
            let [oz, oy, ox] = self.out_grid.coords(o);
            for &(iz, kz) in self.inv[0].of(oz) {
                for &(iy, ky) in self.inv[1].of(oy) {
                    for &(ix, kx) in self.inv[2].of(ox) {
                        let s = self.in_grid.site(iz as usize, iy as usize, ix as usize);
                        if !active[s] {
                            continue;
                        }
                        let k = self.k(kz, ky, kx);
                        let row = &x[s * ci..(s + 1) * ci];
                        let wk = &w[k * ci * co..(k + 1) * ci * co];
                        for (c, &v) in row.iter().enumerate() {
                            if v != 0.0 {
                                axpy(acc, v, &wk[c * co..(c + 1) * co]);
                            }
                        }
                    }
                }
            }
        }
    }

    /// Adds `dL/dw` and `dL/dbias` of one sample to `dw`, `db`, given
    /// `g = dL/dout`.
    pub fn backward_weight(
        &self,
        x: &[f32],
        active: &[bool],
        g: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { self.backward_weight_avx2(x, active, g, dw, db) };
        }
        self.backward_weight_body(x, active, g, dw, db)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_weight_avx2(
        &self,
        x: &[f32],
        active: &[bool],
        g: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        self.backward_weight_body(x, active, g, dw, db)
    }

    #[inline(always)]
    fn backward_weight_body(
        &self,
        x: &[f32],
        active: &[bool],
        g: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
    ) {
        macro_rules! fixed {
            ($($co:literal);*) => {
                match self.c_out {
                    $($co => self.backward_weight_fixed::<$co>(x, active, g, dw),)*
                    _ => self.backward_weight_generic(x, active, g, dw),
                }
            };
        }
        fixed!(3; 4; 5; 6; 8; 16; 28; 32; 64);
        for go in g.chunks_exact(self.c_out) {
            for (d, v) in db.iter_mut().zip(go) {
                *d += v;
            }
        }
    }

    /// Walks the active input sites only; the output-gradient row of a link
    /// is read once for all of the site's non-zero channels.
    #[inline(always)]
    fn backward_weight_fixed<const CO: usize>(
        &self,
        x: &[f32],
        active: &[bool],
        g: &[f32],
        dw: &mut [f32],
    ) {
        let ci = self.c_in;
        for (s, &on) in active.iter().enumerate() {
            if !on {
                continue;
            }
            let row = &x[s * ci..(s + 1) * ci];
            let [iz, iy, ix] = self.in_grid.coords(s);
            for &(oz, kz) in self.fwd[0].of(iz) {
                for &(oy, ky) in self.fwd[1].of(iy) {
                    for &(ox, kx) in self.fwd[2].of(ix) {
                        let o = self.out_grid.site(oz as usize, oy as usize, ox as usize);
                        let go: &[f32; CO] = g[o * CO..(o + 1) * CO].try_into().expect("CO lanes");
                        let k = self.k(kz, ky, kx);
                        let dwk = &mut dw[k * ci * CO..(k + 1) * ci * CO];
                        for (c, &v) in row.iter().enumerate() {
                            if v != 0.0 {
                                let d: &mut [f32; CO] = (&mut dwk[c * CO..(c + 1) * CO])
                                    .try_into()
                                    .expect("CO lanes");
                                for l in 0..CO {
                                    d[l] += v * go[l];
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    fn backward_weight_generic(&self, x: &[f32], active: &[bool], g: &[f32], dw: &mut [f32]) {
        let (ci, co) = (self.c_in, self.c_out);
        for (s, &on) in active.iter().enumerate() {
            if !on {
                continue;
            }
            let row = &x[s * ci..(s + 1) * ci];
            let [iz, iy, ix] = self.in_grid.coords(s);
            for &(oz, kz) in self.fwd[0].of(iz) {
                for &(oy, ky) in self.fwd[1].of(iy) {
                    for &(ox, kx) in self.fwd[2].of(ix) {
                        let o = self.out_grid.site(oz as usize, oy as usize, ox as usize);
                        let go = &g[o * co..(o + 1) * co];
                        let k = self.k(kz, ky, kx);
                        let dwk = &mut dw[k * ci * co..(k + 1) * ci * co];
                        for (c, &v) in row.iter().enumerate() {
                            if v != 0.0 {
                                axpy(&mut dwk[c * co..(c + 1) * co], v, go);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The weights transposed to `[k][c_out][c_in]`, the layout
    /// `backward_input` reads.
    pub fn transpose_weight(&self, w: &[f32]) -> Vec<f32> {
        let (ci, co) = (self.c_in, self.c_out);
        let mut t = vec![0.0f32; w.len()];
        for k in 0..w.len() / (ci * co) {
            for c in 0..ci {
                for o in 0..co {
                    t[(k * co + o) * ci + c] = w[(k * ci + c) * co + o];
                }
            }
        }
        t
    }

    /// Adds `dL/dx` to `dx` at the input sites marked in `need` (the others
    /// are left untouched: their gradient is not used downstream). `wt` is
    /// `transpose_weight(w)`.
    pub fn backward_input(&self, g: &[f32], wt: &[f32], need: &[bool], dx: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the enabled features.
            return unsafe { self.backward_input_avx2(g, wt, need, dx) };
        }
        self.backward_input_dispatch(g, wt, need, dx)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn backward_input_avx2(&self, g: &[f32], wt: &[f32], need: &[bool], dx: &mut [f32]) {
        self.backward_input_dispatch(g, wt, need, dx)
    }

    #[inline(always)]
    fn backward_input_dispatch(&self, g: &[f32], wt: &[f32], need: &[bool], dx: &mut [f32]) {
        macro_rules! fixed {
            ($($ci:literal);*) => {
                match self.c_in {
                    $($ci => self.backward_input_fixed::<$ci>(g, wt, need, dx),)*
                    _ => self.backward_input_generic(g, wt, need, dx),
                }
            };
        }
        fixed!(2; 3; 4; 6; 8; 16; 32; 64)
    }

    /// The input-gradient row stays in registers over all links of a site.
    #[inline(always)]
    fn backward_input_fixed<const CI: usize>(
        &self,
        g: &[f32],
        wt: &[f32],
        need: &[bool],
        dx: &mut [f32],
    ) {
        let co = self.c_out;
        for (s, ds) in dx.chunks_exact_mut(CI).enumerate() {
            if !need[s] {
                continue;
            }
            let mut d = [0.0f32; CI];
            d.copy_from_slice(ds);
            let [iz, iy, ix] = self.in_grid.coords(s);
            for &(oz, kz) in self.fwd[0].of(iz) {
                for &(oy, ky) in self.fwd[1].of(iy) {
                    for &(ox, kx) in self.fwd[2].of(ix) {
                        let o = self.out_grid.site(oz as usize, oy as usize, ox as usize);
                        let go = &g[o * co..(o + 1) * co];
                        let k = self.k(kz, ky, kx);
                        let wk = &wt[k * CI * co..(k + 1) * CI * co];
                        for (oc, &gv) in go.iter().enumerate() {
                            let wr: &[f32; CI] =
                                wk[oc * CI..(oc + 1) * CI].try_into().expect("CI lanes");
                            for l in 0..CI {
                                d[l] += gv * wr[l];
                            }
                        }
                    }
                }
            }
            ds.copy_from_slice(&d);
        }
    }

    fn backward_input_generic(&self, g: &[f32], wt: &[f32], need: &[bool], dx: &mut [f32]) {
        let (ci, co) = (self.c_in, self.c_out);
        for (s, d) in dx.chunks_exact_mut(ci).enumerate() {
            if !need[s] {
                continue;
            }
            let [iz, iy, ix] = self.in_grid.coords(s);
            for &(oz, kz) in self.fwd[0].of(iz) {
                for &(oy, ky) in self.fwd[1].of(iy) {
                    for &(ox, kx) in self.fwd[2].of(ix) {
                        let o = self.out_grid.site(oz as usize, oy as usize, ox as usize);
                        let go = &g[o * co..(o + 1) * co];
                        let k = self.k(kz, ky, kx);
                        let wk = &wt[k * ci * co..(k + 1) * ci * co];
                        for (oc, &gv) in go.iter().enumerate() {
                            if gv != 0.0 {
                                axpy(d, gv, &wk[oc * ci..(oc + 1) * ci]);
                            }
                        }
                    }
                }
            }
        }
    }
}

#[inline(always)]
fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    for (y, x) in y.iter_mut().zip(x) {
        *y += a * x;
    }
}

/// Rows of `x` (`c` channels) holding a non-zero value.
pub fn active_rows(x: &[f32], c: usize) -> Vec<bool> {
    x.chunks_exact(c)
        .map(|r| r.iter().any(|&v| v != 0.0))
        .collect()
}

/// Inverse of `ops::to_delivery_layout`: delivery layout back to PyTorch.
pub fn from_delivery_layout(
    delivery: &[f32],
    c_in: usize,
    c_out: usize,
    kernel: [usize; 3],
    index: impl Fn(usize, usize, usize, usize, usize) -> usize,
) -> Vec<f32> {
    let [kz, ky, kx] = kernel;
    let mut out = vec![0.0f32; delivery.len()];
    for z in 0..kz {
        for y in 0..ky {
            for x in 0..kx {
                let k = (z * ky + y) * kx + x;
                for ci in 0..c_in {
                    for co in 0..c_out {
                        out[index(co, ci, z, y, x)] = delivery[(k * c_in + ci) * c_out + co];
                    }
                }
            }
        }
    }
    out
}
