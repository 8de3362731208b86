//! Forward and backward passes of every weighted op (conv3d of any stride,
//! the (Z,1,1) toBEV conv, ConvTranspose2d, 1x1 conv2d) over one synaptic
//! `Projection`: the simulator's own per-axis connection tables, so training
//! and simulation share one definition of who connects to whom.
//!
//! Shape contract: feature maps are one sample, channels-last,
//! `x[site * c + ch]` with `site` in raster order. Weights are the
//! projection's slice in the delivery layout `[kz][ky][kx][c_in][c_out]`
//! (flat kernel index `k = (kz * Ky + ky) * Kx + kx`). `forward_add` *adds*
//! the synaptic sums into `acc` (the caller adds the bias afterwards, as the
//! engines do); the backward functions add into their outputs. `active[site]`
//! marks input rows holding a non-zero value; rows not marked are skipped,
//! which is exact (they add nothing).
//!
//! Every pass is a gather followed by a GEMM (faer, sequential): a block of
//! destination sites is gathered into a row-major matrix, one row per site,
//! one column block of `c` channels per kernel tap, and multiplied by the
//! taps' weights stacked into a `taps * c_in x c_out` matrix (`backward_input`
//! gathers output-gradient rows over the forward table and multiplies by the
//! transposed weights). Destination sites are grouped into *classes* that
//! use the same kernel taps: one class for a plain convolution's forward
//! pass, `stride` classes per axis for a transposed convolution (and for a
//! strided convolution's input gradient), so no column is spent on taps a
//! site can never use. A site whose gathered row is all zero is skipped.
//! The blocking depends only on the data, never on the thread count, so
//! results are identical on every run. `Method` picks, per call, this path,
//! the register kernels of `train::direct` or the shifted-view GEMMs of
//! `train::shifted`.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use super::{direct, shifted};
use crate::graph::Projection;
use crate::ops::AxisTable;

/// Which kernels a `ConvPlan` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Per call, the kernels that measured faster for the projection's
    /// shape and the data's density (`ConvPlan::scatter_wins`); the input
    /// gradient takes the register kernel whenever one exists for the
    /// channel counts.
    Auto,
    /// Gather + GEMM for every pass.
    Gemm,
    /// The register kernels of `train::direct` wherever one exists.
    Direct,
    /// The shifted-view GEMMs of `train::shifted` wherever they apply
    /// (stride-1 "same" convolutions), gather + GEMM elsewhere.
    Shifted,
}

/// Target size of one gathered block, in f32 values (256 KiB: L2-resident).
const BLOCK_VALUES: usize = 65536;

/// The coordinates of one axis grouped by the kernel taps they use.
#[derive(Debug, Clone)]
struct AxisClasses {
    /// Per class, its kernel indices (ascending).
    taps: Vec<Vec<u32>>,
    /// Per class, `pos[k]`: the column of tap `k` in the class, or `u32::MAX`.
    pos: Vec<Vec<u32>>,
    /// Class of every coordinate.
    of: Vec<usize>,
}

impl AxisClasses {
    /// Groups the coordinates of `table` by their tap lists; a list contained
    /// in a longer one joins that one's class (its missing taps gather zeros,
    /// as padding does), so a convolution has one class and a stride-s
    /// transposed convolution s.
    fn new(table: &AxisTable, k: usize) -> Self {
        let lists: Vec<Vec<u32>> = (0..table.len())
            .map(|a| {
                let mut l: Vec<u32> = table.of(a).iter().map(|&(_, kk)| kk).collect();
                l.sort_unstable();
                l.dedup();
                l
            })
            .collect();
        let subset = |a: &[u32], b: &[u32]| a.iter().all(|x| b.contains(x));
        let mut maximal: Vec<Vec<u32>> = Vec::new();
        for l in &lists {
            let dominated = lists.iter().any(|m| m.len() > l.len() && subset(l, m));
            if !dominated && !maximal.contains(l) {
                maximal.push(l.clone());
            }
        }
        let of = lists
            .iter()
            .map(|l| {
                maximal
                    .iter()
                    .position(|m| subset(l, m))
                    .expect("every list is contained in a maximal one")
            })
            .collect();
        let pos = maximal
            .iter()
            .map(|m| {
                let mut p = vec![u32::MAX; k];
                for (j, &kk) in m.iter().enumerate() {
                    p[kk as usize] = j as u32;
                }
                p
            })
            .collect();
        AxisClasses {
            taps: maximal,
            pos,
            of,
        }
    }
}

/// Destination sites sharing one tap list per axis.
#[derive(Debug, Clone)]
struct Class {
    /// Class index per axis.
    axis: [usize; 3],
    /// Flat kernel index of every column block, in (kz, ky, kx) nested order.
    taps: Vec<usize>,
    /// Destination sites, raster order.
    sites: Vec<u32>,
}

/// How one direction of a projection is gathered: over the inverse tables
/// (destination = output sites; forward and weight gradient) or the forward
/// tables (destination = input sites; input gradient).
#[derive(Debug, Clone)]
struct GatherPlan {
    axes: [AxisClasses; 3],
    classes: Vec<Class>,
}

impl GatherPlan {
    fn new(
        tables: &[AxisTable; 3],
        ksize: [usize; 3],
        kx_index: impl Fn(u32, u32, u32) -> usize,
    ) -> Self {
        let axes = [0, 1, 2].map(|a| AxisClasses::new(&tables[a], ksize[a]));
        let n = [tables[0].len(), tables[1].len(), tables[2].len()];
        let ny = axes[1].taps.len();
        let nx = axes[2].taps.len();
        let mut classes: Vec<Class> = Vec::new();
        for cz in 0..axes[0].taps.len() {
            for cy in 0..ny {
                for cx in 0..nx {
                    let mut taps = Vec::new();
                    for &kz in &axes[0].taps[cz] {
                        for &ky in &axes[1].taps[cy] {
                            for &kx in &axes[2].taps[cx] {
                                taps.push(kx_index(kz, ky, kx));
                            }
                        }
                    }
                    classes.push(Class {
                        axis: [cz, cy, cx],
                        taps,
                        sites: Vec::new(),
                    });
                }
            }
        }
        for z in 0..n[0] {
            for y in 0..n[1] {
                for x in 0..n[2] {
                    let c = (axes[0].of[z] * ny + axes[1].of[y]) * nx + axes[2].of[x];
                    classes[c].sites.push(((z * n[1] + y) * n[2] + x) as u32);
                }
            }
        }
        classes.retain(|c| !c.sites.is_empty());
        GatherPlan { axes, classes }
    }

    /// Gathers destination `site`'s row (`row.len() == taps * c`) from the
    /// source rows `src[s * c..]` reached through `tables`; returns false,
    /// leaving the row as it was, when no live source row is reached. A row
    /// not marked live is all zeros, so it is copied like any other.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    fn gather(
        &self,
        class: &Class,
        tables: &[AxisTable; 3],
        dst_dims: [usize; 3],
        src_dims: [usize; 3],
        site: usize,
        src: &[f32],
        live: &[bool],
        c: usize,
        row: &mut [f32],
    ) -> bool {
        match c {
            4 => self.gather_c::<4>(class, tables, dst_dims, src_dims, site, src, live, c, row),
            8 => self.gather_c::<8>(class, tables, dst_dims, src_dims, site, src, live, c, row),
            16 => self.gather_c::<16>(class, tables, dst_dims, src_dims, site, src, live, c, row),
            32 => self.gather_c::<32>(class, tables, dst_dims, src_dims, site, src, live, c, row),
            64 => self.gather_c::<64>(class, tables, dst_dims, src_dims, site, src, live, c, row),
            _ => self.gather_c::<0>(class, tables, dst_dims, src_dims, site, src, live, c, row),
        }
    }

    /// `gather` with the channel count fixed at compile time (`C > 0`), so
    /// row copies are inline moves rather than `memcpy` calls.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn gather_c<const C: usize>(
        &self,
        class: &Class,
        tables: &[AxisTable; 3],
        dst_dims: [usize; 3],
        src_dims: [usize; 3],
        site: usize,
        src: &[f32],
        live: &[bool],
        c: usize,
        row: &mut [f32],
    ) -> bool {
        let c = if C > 0 { C } else { c };
        let x = site % dst_dims[2];
        let r = site / dst_dims[2];
        let (z, y) = (r / dst_dims[1], r % dst_dims[1]);
        let (lz, ly, lx) = (tables[0].of(z), tables[1].of(y), tables[2].of(x));
        let base = |sz: u32, sy: u32| (sz as usize * src_dims[1] + sy as usize) * src_dims[2];
        let any = lz.iter().any(|&(sz, _)| {
            ly.iter().any(|&(sy, _)| {
                let b = base(sz, sy);
                lx.iter().any(|&(sx, _)| live[b + sx as usize])
            })
        });
        if !any {
            return false;
        }
        let [pz, py, px] = [0, 1, 2].map(|a| &self.axes[a].pos[class.axis[a]]);
        let nty = self.axes[1].taps[class.axis[1]].len();
        let ntx = self.axes[2].taps[class.axis[2]].len();
        if lz.len() * ly.len() * lx.len() < class.taps.len() {
            // Taps out of range (padding) read zeros.
            row.fill(0.0);
        }
        for &(sz, kz) in lz {
            let jz = pz[kz as usize] as usize;
            for &(sy, ky) in ly {
                let jy = py[ky as usize] as usize;
                let b = base(sz, sy);
                for &(sx, kx) in lx {
                    let s = b + sx as usize;
                    let j = (jz * nty + jy) * ntx + px[kx as usize] as usize;
                    let (d, v) = (&mut row[j * c..(j + 1) * c], &src[s * c..(s + 1) * c]);
                    if C > 0 {
                        let d: &mut [f32; C] = d.try_into().expect("C lanes");
                        let v: &[f32; C] = v.try_into().expect("C lanes");
                        *d = *v;
                    } else {
                        d.copy_from_slice(v);
                    }
                }
            }
        }
        true
    }
}

/// One projection's gather plans (built once; the tables stay in the
/// `Projection`).
#[derive(Debug, Clone)]
pub struct ConvPlan {
    pub c_in: usize,
    pub c_out: usize,
    pub method: Method,
    ksize: [usize; 3],
    /// Whether `train::shifted` applies.
    shifted: bool,
    /// Forward links per source site, averaged.
    fanout: f64,
    inv: GatherPlan,
    fwd: GatherPlan,
}

/// `c = a * b` (`Replace`) or `c += a * b` (`Add`), row-major slices.
#[allow(clippy::too_many_arguments)]
fn gemm(
    c: &mut [f32],
    acc: Accum,
    a: &[f32],
    m: usize,
    k: usize,
    b: &[f32],
    n: usize,
    a_transposed: bool,
) {
    let bm = MatRef::from_row_major_slice(b, k, n);
    let cm = MatMut::from_row_major_slice_mut(c, m, n);
    if a_transposed {
        // `a` is stored k x m.
        let am = MatRef::from_row_major_slice(a, k, m).transpose();
        matmul(cm, acc, am, bm, 1.0f32, Par::Seq);
    } else {
        let am = MatRef::from_row_major_slice(a, m, k);
        matmul(cm, acc, am, bm, 1.0f32, Par::Seq);
    }
    clear_upper_state();
}

/// faer's assembly micro-kernels return with the upper halves of the vector
/// registers dirty; until a `vzeroupper`, every SSE instruction afterwards
/// (libm's `expf` in the surrogate, for one) pays a transition penalty,
/// which was measured to make `expf` about 30x slower.
#[inline]
pub(super) fn clear_upper_state() {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU supports AVX.
        unsafe { zero_upper() }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn zero_upper() {
    std::arch::x86_64::_mm256_zeroupper()
}

impl ConvPlan {
    pub fn new(p: &Projection) -> Self {
        let k = |kz: u32, ky: u32, kx: u32| p.k_index(kz, ky, kx);
        let per = |t: &[AxisTable; 3]| {
            t.iter()
                .map(|a| a.links() as f64 / a.len().max(1) as f64)
                .product::<f64>()
        };
        ConvPlan {
            c_in: p.c_in,
            c_out: p.c_out,
            method: Method::Auto,
            ksize: p.kernel.size,
            shifted: shifted::applies(p),
            fanout: per(&p.fwd),
            inv: GatherPlan::new(&p.inv, p.kernel.size, k),
            fwd: GatherPlan::new(&p.fwd, p.kernel.size, k),
        }
    }

    /// The same plan running `method`.
    pub fn with_method(mut self, method: Method) -> Self {
        self.method = method;
        self
    }

    /// Whether pushing the non-zero values of `x` (`train::direct`) beats
    /// gathering and multiplying, by the rule measured on the tiny model
    /// (docs/training.md): pushing pays when a source reaches many taps
    /// (at least 8: the 3 x 3 x 3 convolutions of stride 1) and at most 35 %
    /// of the source rows are live (the full-resolution spike maps); with
    /// fewer taps per source or denser maps the per-source bookkeeping
    /// costs more than the GEMM. Rows wider than 32 channels keep the GEMM,
    /// which was measured to pay off on the wide model.
    fn scatter_wins(&self, active: &[bool]) -> bool {
        match self.method {
            Method::Gemm | Method::Shifted => false,
            Method::Direct => true,
            Method::Auto => {
                if self.fanout < 8.0 || self.c_out > 32 {
                    return false;
                }
                let live = active.iter().filter(|&&a| a).count();
                100 * live <= 35 * active.len()
            }
        }
    }

    /// Whether the shifted-view GEMMs (`train::shifted`) run for maps whose
    /// live rows are `lives`: in `Auto` where they apply and every map has
    /// at least half its rows live (they compute every row; the gathering
    /// path skips the dead ones).
    fn shifted_wins(&self, lives: &[&[bool]]) -> bool {
        match self.method {
            Method::Gemm | Method::Direct => false,
            Method::Shifted => self.shifted,
            Method::Auto => {
                self.shifted
                    && lives
                        .iter()
                        .all(|l| 2 * l.iter().filter(|&&a| a).count() >= l.len())
            }
        }
    }

    /// Values of the projection's weights, `[k][c_in][c_out]`.
    pub fn weight_len(&self) -> usize {
        self.ksize.iter().product::<usize>() * self.c_in * self.c_out
    }

    /// Stacks the blocks `w[k]` (each `rows x cols`) of `taps` into one
    /// matrix; borrows `w` when the taps are all of them in order.
    fn stack<'w>(w: &'w [f32], taps: &[usize], block: usize, buf: &'w mut Vec<f32>) -> &'w [f32] {
        if taps.len() * block == w.len() && taps.iter().enumerate().all(|(i, &t)| i == t) {
            return w;
        }
        buf.clear();
        for &t in taps {
            buf.extend_from_slice(&w[t * block..(t + 1) * block]);
        }
        buf
    }

    /// Rows of one gathered block of `cols` columns for a class of `sites`
    /// destination sites: never more than the class has, so a small layer
    /// does not allocate (and zero) a full block. The cap changes no
    /// product: a class that fits in one block is one GEMM either way.
    fn block_rows(cols: usize, sites: usize) -> usize {
        (BLOCK_VALUES / cols.max(1))
            .clamp(16, 1024)
            .min(sites.max(1))
    }

    /// `acc += conv(x)` over the projection (no bias).
    pub fn forward_add(
        &self,
        p: &Projection,
        x: &[f32],
        active: &[bool],
        w: &[f32],
        acc: &mut [f32],
    ) {
        if self.shifted_wins(&[active]) {
            return shifted::forward_add(p, x, w, acc);
        }
        if self.scatter_wins(active) {
            return direct::scatter_forward(p, x, active, w, acc);
        }
        let (ci, co) = (self.c_in, self.c_out);
        let dd = p.dst_grid.dims();
        let sd = p.src_grid.dims();
        let reach = reached(&p.fwd, sd, dd, active);
        let mut wbuf = Vec::new();
        for class in &self.inv.classes {
            let kdim = class.taps.len() * ci;
            let wm = Self::stack(w, &class.taps, ci * co, &mut wbuf);
            let mut block = RowBlock::new(Self::block_rows(kdim, class.sites.len()), kdim, co);
            for &o in &class.sites {
                if reach.as_ref().is_some_and(|h| !h[o as usize]) {
                    continue;
                }
                let row = block.next_row();
                if self
                    .inv
                    .gather(class, &p.inv, dd, sd, o as usize, x, active, ci, row)
                {
                    block.push(o, wm, acc);
                }
            }
            block.flush(wm, acc);
        }
    }

    /// `dw += dL/dw` of one sample (`[k][c_in][c_out]`), given the input `x`
    /// and `g = dL/d(out)`; `g_live[o]` marks non-zero rows of `g`.
    pub fn backward_weight_add(
        &self,
        p: &Projection,
        x: &[f32],
        active: &[bool],
        g: &[f32],
        g_live: &[bool],
        dw: &mut [f32],
    ) {
        if self.shifted_wins(&[active, g_live]) {
            return shifted::weight_grad_add(p, x, g, dw);
        }
        if self.scatter_wins(active) {
            return direct::scatter_weight_grad(p, x, active, g, g_live, dw);
        }
        let (ci, co) = (self.c_in, self.c_out);
        let dd = p.dst_grid.dims();
        let sd = p.src_grid.dims();
        let reach = reached(&p.fwd, sd, dd, active);
        for class in &self.inv.classes {
            let kdim = class.taps.len() * ci;
            let rows = Self::block_rows(kdim, class.sites.len());
            let mut cols = vec![0.0f32; rows * kdim];
            let mut grows = vec![0.0f32; rows * co];
            let mut dwc = vec![0.0f32; kdim * co];
            let mut m = 0;
            let mut any = false;
            for &o in &class.sites {
                let o = o as usize;
                if !g_live[o] || reach.as_ref().is_some_and(|h| !h[o]) {
                    continue;
                }
                let row = &mut cols[m * kdim..(m + 1) * kdim];
                if self
                    .inv
                    .gather(class, &p.inv, dd, sd, o, x, active, ci, row)
                {
                    grows[m * co..(m + 1) * co].copy_from_slice(&g[o * co..(o + 1) * co]);
                    m += 1;
                    if m == rows {
                        // dW (kdim x co) += cols^T (kdim x m) * grows (m x co).
                        gemm_at(&mut dwc, &cols[..m * kdim], m, kdim, &grows[..m * co], co);
                        m = 0;
                        any = true;
                    }
                }
            }
            if m > 0 {
                gemm_at(&mut dwc, &cols[..m * kdim], m, kdim, &grows[..m * co], co);
                any = true;
            }
            if !any {
                continue;
            }
            let block = ci * co;
            for (j, &t) in class.taps.iter().enumerate() {
                for (d, v) in dw[t * block..(t + 1) * block]
                    .iter_mut()
                    .zip(&dwc[j * block..(j + 1) * block])
                {
                    *d += v;
                }
            }
        }
    }

    /// The weights transposed to `[k][c_out][c_in]`, the layout
    /// `backward_input_add` reads.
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

    /// `dx += dL/dx` at the input sites marked in `need` (the others are left
    /// untouched: their gradient is not used downstream). `w` is the
    /// forward weights, `wt` `transpose_weight(w)` (read by the GEMM path);
    /// `g_live[o]` marks non-zero rows of `g`.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_input_add(
        &self,
        p: &Projection,
        g: &[f32],
        g_live: &[bool],
        w: &[f32],
        wt: &[f32],
        need: &[bool],
        dx: &mut [f32],
    ) {
        if self.method == Method::Shifted && self.shifted {
            return shifted::input_grad_add(p, g, w, need, dx);
        }
        if self.method != Method::Gemm && direct::gather_input_grad(p, g, g_live, w, need, dx) {
            return;
        }
        if self.shifted_wins(&[g_live, need]) {
            return shifted::input_grad_add(p, g, w, need, dx);
        }
        let (ci, co) = (self.c_in, self.c_out);
        let sd = p.src_grid.dims();
        let dd = p.dst_grid.dims();
        let mut wbuf = Vec::new();
        for class in &self.fwd.classes {
            let kdim = class.taps.len() * co;
            let wm = Self::stack(wt, &class.taps, ci * co, &mut wbuf);
            let mut block = RowBlock::new(Self::block_rows(kdim, class.sites.len()), kdim, ci);
            for &s in &class.sites {
                if !need[s as usize] {
                    continue;
                }
                let row = block.next_row();
                if self
                    .fwd
                    .gather(class, &p.fwd, sd, dd, s as usize, g, g_live, co, row)
                {
                    block.push(s, wm, dx);
                }
            }
            block.flush(wm, dx);
        }
    }
}

/// Rows gathered for one GEMM against a class's stacked weights `wm`
/// (`kdim x n`): each product row is added into `target` at its site's
/// `n`-wide row, in gathering order.
struct RowBlock {
    rows: usize,
    kdim: usize,
    n: usize,
    cols: Vec<f32>,
    out: Vec<f32>,
    sites: Vec<u32>,
}

impl RowBlock {
    fn new(rows: usize, kdim: usize, n: usize) -> Self {
        RowBlock {
            rows,
            kdim,
            n,
            cols: vec![0.0; rows * kdim],
            out: vec![0.0; rows * n],
            sites: Vec::with_capacity(rows),
        }
    }

    /// The next free row, to gather into; it counts only once pushed.
    fn next_row(&mut self) -> &mut [f32] {
        let i = self.sites.len();
        &mut self.cols[i * self.kdim..(i + 1) * self.kdim]
    }

    /// Keeps the row just gathered for `site`; a full block is multiplied.
    fn push(&mut self, site: u32, wm: &[f32], target: &mut [f32]) {
        self.sites.push(site);
        if self.sites.len() == self.rows {
            self.flush(wm, target);
        }
    }

    /// Multiplies the kept rows and adds the products into `target`.
    fn flush(&mut self, wm: &[f32], target: &mut [f32]) {
        let (m, n, kdim) = (self.sites.len(), self.n, self.kdim);
        if m == 0 {
            return;
        }
        gemm(
            &mut self.out[..m * n],
            Accum::Replace,
            &self.cols[..m * kdim],
            m,
            kdim,
            wm,
            n,
            false,
        );
        for (i, &site) in self.sites.iter().enumerate() {
            let site = site as usize;
            for (t, v) in target[site * n..(site + 1) * n]
                .iter_mut()
                .zip(&self.out[i * n..(i + 1) * n])
            {
                *t += v;
            }
        }
        self.sites.clear();
    }
}

/// `c += a^T * b` with `a` stored `m x k` row-major, `b` `m x n`.
fn gemm_at(c: &mut [f32], a: &[f32], m: usize, k: usize, b: &[f32], n: usize) {
    gemm(c, Accum::Add, a, k, m, b, n, true)
}

/// Destination sites reached from at least one live source row through
/// `tables` (source -> destination); `None` when many sources are live (then
/// every destination is a candidate and the per-row check decides).
fn reached(
    tables: &[AxisTable; 3],
    src_dims: [usize; 3],
    dst_dims: [usize; 3],
    live: &[bool],
) -> Option<Vec<bool>> {
    let n_live = live.iter().filter(|&&l| l).count();
    if 4 * n_live > live.len() {
        return None;
    }
    let mut hit = vec![false; dst_dims.iter().product()];
    for (s, _) in live.iter().enumerate().filter(|(_, &l)| l) {
        let x = s % src_dims[2];
        let r = s / src_dims[2];
        let (z, y) = (r / src_dims[1], r % src_dims[1]);
        for &(oz, _) in tables[0].of(z) {
            for &(oy, _) in tables[1].of(y) {
                let b = (oz as usize * dst_dims[1] + oy as usize) * dst_dims[2];
                for &(ox, _) in tables[2].of(x) {
                    hit[b + ox as usize] = true;
                }
            }
        }
    }
    Some(hit)
}

/// Rows of `x` (`c` channels) holding a non-zero value.
pub fn active_rows(x: &[f32], c: usize) -> Vec<bool> {
    active_rows_pass(c, x)
}

super::lanes::channel_pass!(
    /// `active_rows_body` for `c` channels.
    fn active_rows_pass(c, x: &[f32]) -> Vec<bool> = active_rows_body
);

#[inline(always)]
fn active_rows_body<const C: usize>(c: usize, x: &[f32]) -> Vec<bool> {
    let c = super::lanes::width::<C>(c);
    // Without the early exit of `any`, so the row's test vectorises.
    let mut out = vec![false; x.len() / c.max(1)];
    for (o, r) in out.iter_mut().zip(x.chunks_exact(c.max(1))) {
        *o = r.iter().fold(false, |a, &v| a | (v != 0.0));
    }
    out
}
