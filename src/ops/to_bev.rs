//! `toBEV`: a `Conv3d(c, c, (Z, 1, 1))` with stride 1 and no padding that
//! collapses the height axis of a stage's feature map.
//!
//! Shape contract: input C_in x Z x Y x X, output C_out x 1 x Y x X (then
//! read as a 2D map C_out x Y x X). PyTorch weight `(c_out, c_in, Z, 1, 1)`.

use super::{Grid, Kernel};

/// The kernel for an input grid: (Z, 1, 1) of the input, so a model file
/// gives no `kernel`.
pub fn kernel(given: Option<usize>, input: Grid) -> Result<Kernel, String> {
    if given.is_some() {
        return Err("to_bev takes no `kernel`: it is (Z, 1, 1) of its input".into());
    }
    Ok(Kernel {
        size: [input.z, 1, 1],
        stride: [1; 3],
        pad: [0; 3],
        transposed: false,
    })
}
