//! `Conv2d(c_in, c_out, k)` on a 2D map (grid with Z = 1); the detection head
//! uses it with k = 1 and no activation (readout layers).
//!
//! Shape contract: input C_in x Y x X, output C_out x Y' x X' with
//! `Y' = floor((Y + 2p - k) / s) + 1`. PyTorch weight `(c_out, c_in, k, k)`.

use super::Kernel;

/// The kernel of a square 2D convolution.
pub fn kernel(k: usize, stride: usize, pad: usize) -> Kernel {
    Kernel::planar(k, stride, pad, false)
}

/// PyTorch weight shape.
pub fn torch_weight_shape(c_in: usize, c_out: usize, k: [usize; 3]) -> Vec<usize> {
    vec![c_out, c_in, k[1], k[2]]
}

/// Flat offset of weight `(co, ci, 0, ky, kx)` in the PyTorch tensor.
pub fn torch_index(
    c_in: usize,
    k: [usize; 3],
) -> impl Fn(usize, usize, usize, usize, usize) -> usize {
    move |co, ci, _z, y, x| ((co * c_in + ci) * k[1] + y) * k[2] + x
}
