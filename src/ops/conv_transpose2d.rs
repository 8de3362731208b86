//! `ConvTranspose2d(c_in, c_out, k, stride, padding)`, PyTorch semantics, on a
//! 2D map (a grid with Z = 1).
//!
//! Shape contract: input C_in x Y x X, output C_out x Y' x X' with
//! `Y' = (Y - 1) * s - 2p + k`. PyTorch stores the weight in x out:
//! `(c_in, c_out, k, k)`; output pixel `o = i * s - p + k_index`.

use super::Kernel;

/// The kernel of a square transposed 2D convolution.
pub fn kernel(k: usize, stride: usize, pad: usize) -> Kernel {
    Kernel::planar(k, stride, pad, true)
}

/// PyTorch weight shape (note: in x out).
pub fn torch_weight_shape(c_in: usize, c_out: usize, k: [usize; 3]) -> Vec<usize> {
    vec![c_in, c_out, k[1], k[2]]
}

/// Flat offset of weight `(co, ci, 0, ky, kx)` in the PyTorch tensor.
pub fn torch_index(
    c_out: usize,
    k: [usize; 3],
) -> impl Fn(usize, usize, usize, usize, usize) -> usize {
    move |co, ci, _z, y, x| ((ci * c_out + co) * k[1] + y) * k[2] + x
}
