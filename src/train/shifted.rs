//! Stride-1 "same" convolutions (3 x 3 x 3 with padding 1, 1 x 1 with
//! none) as GEMMs on shifted views of one padded copy of the input, with no
//! gathered (im2col) matrix.
//!
//! Shape contract: as `conv` (channels-last maps `x[site * c + ch]`,
//! weights `[kz][ky][kx][c_in][c_out]`, every pass *adds* into its output);
//! only for projections `applies` accepts, whose input and output grids are
//! equal. Every row of the maps is computed, live or not, so the caller uses
//! these passes for dense maps only.
//!
//! The input is copied once into a zero-bordered map of `(Z + Kz - 1) x
//! (Y + Ky - 1) x (X + Kx - 1)` sites. With output site `(z, y, x)` at row
//! `q = (z Yp + y) Xp + x` of that padded layout, its input through tap
//! `(kz, ky, kx)` is padded row `q + (kz Yp + ky) Xp + kx`; for one
//! `(kz, ky)` the `Kx` taps of a row are `Kx * c` consecutive values, so the
//! matrix of all rows is a view with row stride `c` into the padded copy
//! (its rows overlap). The output is `sum over (kz, ky)` of that view times
//! the `Kx * c_in x c_out` block of the tap row's weights: `Kz * Ky` GEMMs
//! (faer, sequential) in (kz, ky) order. The rows of the padded layout
//! outside the grid are computed and dropped (forward) or multiplied by
//! zero (weight gradient). The input gradient is the same forward pass of
//! the padded output gradient with the kernel flipped on every axis and
//! each tap's weights transposed. Sums run in a fixed order for given
//! shapes, so results do not depend on the thread count; the order differs
//! from the gathering path's, so the two agree to rounding (tested).

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

use crate::graph::Projection;

/// Whether `p` is a stride-1 convolution with the output grid of its input
/// (`2 pad + 1 = size` on every axis).
pub fn applies(p: &Projection) -> bool {
    let k = &p.kernel;
    !k.transposed
        && k.stride == [1, 1, 1]
        && (0..3).all(|a| 2 * k.pad[a] + 1 == k.size[a])
        && p.src_grid.dims() == p.dst_grid.dims()
}

/// The padded layout of one projection.
struct Layout {
    dims: [usize; 3],
    ksize: [usize; 3],
    /// Padded dimensions, `dims + ksize - 1`.
    pdims: [usize; 3],
    /// Rows of the padded layout from the first grid site to the last.
    rows: usize,
}

impl Layout {
    fn new(p: &Projection) -> Self {
        let dims = p.src_grid.dims();
        let ksize = p.kernel.size;
        let pdims = [0, 1, 2].map(|a| dims[a] + ksize[a] - 1);
        let rows = ((dims[0] - 1) * pdims[1] + dims[1] - 1) * pdims[2] + dims[2];
        Layout {
            dims,
            ksize,
            pdims,
            rows,
        }
    }

    /// Calls `f(grid row start, padded row start)` for every (z, y) row of
    /// the grid, `dims[2]` sites each; `shift` is the padding offset (the
    /// kernel half-width) or 0 (the output rows).
    fn for_rows(&self, shift: bool, mut f: impl FnMut(usize, usize)) {
        let [z0, y0, x0] = if shift {
            [0, 1, 2].map(|a| self.ksize[a] / 2)
        } else {
            [0; 3]
        };
        for z in 0..self.dims[0] {
            for y in 0..self.dims[1] {
                let site = (z * self.dims[1] + y) * self.dims[2];
                let q = ((z + z0) * self.pdims[1] + y + y0) * self.pdims[2] + x0;
                f(site, q);
            }
        }
    }

    /// `x` (`c` channels) in the zero-bordered padded layout.
    fn pad(&self, x: &[f32], c: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; self.pdims.iter().product::<usize>() * c];
        let n = self.dims[2] * c;
        self.for_rows(true, |s, q| {
            out[q * c..q * c + n].copy_from_slice(&x[s * c..s * c + n]);
        });
        out
    }

    /// The `rows x (Kx c)` view of `padded` for tap row `(kz, ky)`.
    fn view<'a>(&self, padded: &'a [f32], c: usize, kz: usize, ky: usize) -> MatRef<'a, f32> {
        let off = (kz * self.pdims[1] + ky) * self.pdims[2];
        let cols = self.ksize[2] * c;
        // The last value the view reads is the last of the padded map.
        let last = (off + self.rows - 1) * c + cols;
        assert!(last <= padded.len(), "a shifted view leaves the padded map");
        // SAFETY: every row `r < rows` reads `padded[(off + r) * c..][..cols]`,
        // inside the slice (asserted); the rows overlap, which a read-only
        // view allows.
        unsafe {
            MatRef::from_raw_parts(padded.as_ptr().add(off * c), self.rows, cols, c as isize, 1)
        }
    }

    /// `out (rows x co) = sum over (kz, ky) of view(kz, ky) * w[kz][ky]`.
    fn products(&self, padded: &[f32], c: usize, w: &[f32], co: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; self.rows * co];
        let block = self.ksize[2] * c * co;
        let mut first = true;
        for kz in 0..self.ksize[0] {
            for ky in 0..self.ksize[1] {
                let t = kz * self.ksize[1] + ky;
                let b = MatRef::from_row_major_slice(
                    &w[t * block..(t + 1) * block],
                    self.ksize[2] * c,
                    co,
                );
                let acc = if first { Accum::Replace } else { Accum::Add };
                first = false;
                matmul(
                    MatMut::from_row_major_slice_mut(&mut out, self.rows, co),
                    acc,
                    self.view(padded, c, kz, ky),
                    b,
                    1.0f32,
                    Par::Seq,
                );
            }
        }
        super::conv::clear_upper_state();
        out
    }

    /// `target += products` at the grid's sites marked in `keep` (all when
    /// `None`).
    fn add_rows(&self, out: &[f32], co: usize, keep: Option<&[bool]>, target: &mut [f32]) {
        let nx = self.dims[2];
        self.for_rows(false, |s, q| {
            for x in 0..nx {
                if keep.is_some_and(|k| !k[s + x]) {
                    continue;
                }
                let (t, o) = ((s + x) * co, (q + x) * co);
                for (t, v) in target[t..t + co].iter_mut().zip(&out[o..o + co]) {
                    *t += v;
                }
            }
        });
    }
}

/// `acc += conv(x)` (no bias).
pub fn forward_add(p: &Projection, x: &[f32], w: &[f32], acc: &mut [f32]) {
    let l = Layout::new(p);
    let out = l.products(&l.pad(x, p.c_in), p.c_in, w, p.c_out);
    l.add_rows(&out, p.c_out, None, acc);
}

/// `dx += dL/dx` at the input sites marked in `need` (the others are left
/// as they are), given `g = dL/d(out)`: the forward pass of `g` with every
/// axis of the kernel flipped and each tap's weights transposed.
pub fn input_grad_add(p: &Projection, g: &[f32], w: &[f32], need: &[bool], dx: &mut [f32]) {
    let (ci, co) = (p.c_in, p.c_out);
    let taps = w.len() / (ci * co);
    let mut wf = vec![0.0f32; w.len()];
    for k in 0..taps {
        let src = &w[(taps - 1 - k) * ci * co..(taps - k) * ci * co];
        let dst = &mut wf[k * ci * co..(k + 1) * ci * co];
        for c in 0..ci {
            for o in 0..co {
                dst[o * ci + c] = src[c * co + o];
            }
        }
    }
    let l = Layout::new(p);
    let out = l.products(&l.pad(g, co), co, &wf, ci);
    l.add_rows(&out, ci, Some(need), dx);
}

/// `dw += dL/dw` (`[k][c_in][c_out]`) given the input `x` and `g`:
/// per tap row `(kz, ky)`, `view(kz, ky)^T * g` with `g` in the padded
/// layout (zero outside the grid).
pub fn weight_grad_add(p: &Projection, x: &[f32], g: &[f32], dw: &mut [f32]) {
    let (ci, co) = (p.c_in, p.c_out);
    let l = Layout::new(p);
    let padded = l.pad(x, ci);
    let mut gq = vec![0.0f32; l.rows * co];
    let n = l.dims[2] * co;
    l.for_rows(false, |s, q| {
        gq[q * co..q * co + n].copy_from_slice(&g[s * co..s * co + n]);
    });
    let gm = MatRef::from_row_major_slice(&gq, l.rows, co);
    let block = l.ksize[2] * ci * co;
    for kz in 0..l.ksize[0] {
        for ky in 0..l.ksize[1] {
            let t = kz * l.ksize[1] + ky;
            matmul(
                MatMut::from_row_major_slice_mut(
                    &mut dw[t * block..(t + 1) * block],
                    l.ksize[2] * ci,
                    co,
                ),
                Accum::Add,
                l.view(&padded, ci, kz, ky).transpose(),
                gm,
                1.0f32,
                Par::Seq,
            );
        }
    }
    super::conv::clear_upper_state();
}
