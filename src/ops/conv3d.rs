//! `Conv3d(c_in, c_out, k, stride, padding)` with zero padding, PyTorch
//! semantics.
//!
//! Shape contract: input C_in x Z x Y x X, output C_out x Z' x Y' x X' with
//! `Z' = floor((Z + 2p - k) / s) + 1` per axis. PyTorch weight
//! `(c_out, c_in, k, k, k)`, bias `(c_out)`.

use super::Kernel;

/// The kernel of a cubic 3D convolution.
pub fn kernel(k: usize, stride: usize, pad: usize) -> Kernel {
    Kernel {
        size: [k; 3],
        stride: [stride; 3],
        pad: [pad; 3],
        transposed: false,
    }
}

/// PyTorch weight shape.
pub fn torch_weight_shape(c_in: usize, c_out: usize, k: [usize; 3]) -> Vec<usize> {
    vec![c_out, c_in, k[0], k[1], k[2]]
}

/// Flat offset of weight `(co, ci, kz, ky, kx)` in the PyTorch tensor.
pub fn torch_index(
    c_in: usize,
    k: [usize; 3],
) -> impl Fn(usize, usize, usize, usize, usize) -> usize {
    move |co, ci, z, y, x| (((co * c_in + ci) * k[0] + z) * k[1] + y) * k[2] + x
}
