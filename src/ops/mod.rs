//! Geometry shared by every weighted op: grids, kernels and the per-axis
//! connection tables that the synaptic graph is compiled into.
//!
//! Every op is expressed as a (possibly transposed) 3D convolution over a
//! `Grid` of Z x Y x X sites; 2D ops use Z = 1. Weights are kept in the
//! delivery layout `[kz][ky][kx][c_in][c_out]`, so that one presynaptic spike
//! at one kernel offset adds one contiguous row of `c_out` weights.

pub mod concat;
pub mod conv2d;
pub mod conv3d;
pub mod conv_transpose2d;
pub mod to_bev;

use serde::{Deserialize, Serialize};

/// The op of a layer. Every rule that depends on the op kind (its kernel from
/// the model file's numbers, its output shape, its PyTorch weight layout and
/// its thop cost) is answered here, by dispatching to the op's own file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum OpName {
    /// The voxel grid (node 0 of a topology); never written in a model file.
    #[serde(skip)]
    Input,
    Conv3d,
    ToBev,
    ConvTranspose2d,
    Conv2d,
    Concat,
}

/// A weighted op's numbers as a model file gives them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct KernelSpec {
    pub kernel: Option<usize>,
    pub stride: usize,
    pub padding: usize,
}

/// The flat PyTorch offset of weight `(co, ci, kz, ky, kx)`.
pub type TorchIndex = Box<dyn Fn(usize, usize, usize, usize, usize) -> usize>;

impl OpName {
    /// True for the ops that hold a kernel (not the input, not concat).
    pub fn is_weighted(self) -> bool {
        !matches!(self, OpName::Input | OpName::Concat)
    }

    /// The kernel of a weighted op on the grid of its input `input`,
    /// validated against the op's shape contract; the error says what is
    /// wrong (the caller adds the file and layer).
    pub fn kernel(self, spec: KernelSpec, in_grid: Grid, input: &str) -> Result<Kernel, String> {
        let k = spec.kernel.unwrap_or(0);
        let (s, p) = (spec.stride, spec.padding);
        let kernel = match self {
            OpName::Conv3d => conv3d::kernel(k, s, p),
            OpName::ToBev => to_bev::kernel(spec.kernel, in_grid)?,
            OpName::ConvTranspose2d => conv_transpose2d::kernel(k, s, p),
            OpName::Conv2d => conv2d::kernel(k, s, p),
            OpName::Input | OpName::Concat => {
                return Err(format!("{self:?} has no kernel"));
            }
        };
        if matches!(self, OpName::ConvTranspose2d | OpName::Conv2d) && in_grid.z != 1 {
            return Err(format!(
                "a 2D op needs a 2D input (Z = 1), but `{input}` is {in_grid}"
            ));
        }
        if self != OpName::ToBev && k == 0 {
            return Err("needs a positive `kernel`".into());
        }
        Ok(kernel)
    }

    /// The PyTorch weight shape of a weighted op.
    pub fn torch_weight_shape(self, c_in: usize, c_out: usize, size: [usize; 3]) -> Vec<usize> {
        match self {
            OpName::Conv3d | OpName::ToBev => conv3d::torch_weight_shape(c_in, c_out, size),
            OpName::ConvTranspose2d => conv_transpose2d::torch_weight_shape(c_in, c_out, size),
            OpName::Conv2d => conv2d::torch_weight_shape(c_in, c_out, size),
            OpName::Input | OpName::Concat => Vec::new(),
        }
    }

    /// The PyTorch and delivery layouts of a weighted op's weight tensor.
    pub fn weight_layout(self, c_in: usize, c_out: usize, size: [usize; 3]) -> WeightLayout {
        WeightLayout {
            c_in,
            c_out,
            kernel: size,
            index: self.torch_index(c_in, c_out, size),
        }
    }

    /// The flat PyTorch offset function of a weighted op's weight tensor.
    pub fn torch_index(self, c_in: usize, c_out: usize, size: [usize; 3]) -> TorchIndex {
        match self {
            OpName::Conv3d | OpName::ToBev => Box::new(conv3d::torch_index(c_in, size)),
            OpName::ConvTranspose2d => Box::new(conv_transpose2d::torch_index(c_out, size)),
            OpName::Conv2d => Box::new(conv2d::torch_index(c_in, size)),
            // No tensor: every index is out of range.
            OpName::Input | OpName::Concat => Box::new(|_, _, _, _, _| usize::MAX),
        }
    }
}

/// The thop library's cost of one weighted op, one step: output elements x
/// c_in x kernel volume, padding included. For a ConvTranspose2d this counts
/// every output pixel with the whole kernel, stride^2 more than the
/// multiplies it does, which is how the paper's figures were made.
pub fn thop_ops(out_elements: u64, c_in: usize, k: &Kernel) -> u64 {
    out_elements * (c_in * k.volume()) as u64
}

/// A Z x Y x X grid of sites; site index `(z * Y + y) * X + x` (raster order).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub struct Grid {
    pub z: usize,
    pub y: usize,
    pub x: usize,
}

impl Grid {
    pub fn new(z: usize, y: usize, x: usize) -> Self {
        Grid { z, y, x }
    }
    pub fn sites(&self) -> usize {
        self.z * self.y * self.x
    }
    pub fn dims(&self) -> [usize; 3] {
        [self.z, self.y, self.x]
    }
    /// The (z, y, x) coordinates of a site index.
    #[inline]
    pub fn coords(&self, site: usize) -> [usize; 3] {
        let x = site % self.x;
        let r = site / self.x;
        [r / self.y, r % self.y, x]
    }
    #[inline]
    pub fn site(&self, z: usize, y: usize, x: usize) -> usize {
        (z * self.y + y) * self.x + x
    }
}

impl std::fmt::Display for Grid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}x{}x{}", self.z, self.y, self.x)
    }
}

/// Kernel geometry of a (transposed) convolution, per axis (z, y, x).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Kernel {
    pub size: [usize; 3],
    pub stride: [usize; 3],
    pub pad: [usize; 3],
    /// ConvTranspose semantics: output `o = i * stride - pad + k`.
    /// Otherwise convolution: input `i = o * stride - pad + k`.
    pub transposed: bool,
}

impl Kernel {
    /// A square `k x k` kernel on a 2D map (Z = 1): no extent, stride or
    /// padding along z.
    pub fn planar(k: usize, stride: usize, pad: usize, transposed: bool) -> Kernel {
        Kernel {
            size: [1, k, k],
            stride: [1, stride, stride],
            pad: [0, pad, pad],
            transposed,
        }
    }

    /// Kernel offsets in one position: `kz * ky * kx`.
    pub fn volume(&self) -> usize {
        self.size.iter().product()
    }

    /// Output length along `axis` for an input of length `n`, PyTorch rules.
    pub fn out_len(&self, axis: usize, n: usize) -> Option<usize> {
        let (k, s, p) = (self.size[axis], self.stride[axis], self.pad[axis]);
        if s == 0 || k == 0 || n == 0 {
            return None;
        }
        if self.transposed {
            ((n - 1) * s + k).checked_sub(2 * p).filter(|&o| o > 0)
        } else {
            (n + 2 * p).checked_sub(k).map(|v| v / s + 1)
        }
    }

    /// Output grid for an input grid, or `None` when the geometry is impossible.
    pub fn out_grid(&self, g: Grid) -> Option<Grid> {
        Some(Grid::new(
            self.out_len(0, g.z)?,
            self.out_len(1, g.y)?,
            self.out_len(2, g.x)?,
        ))
    }

    /// Every in-range (input, output, kernel index) triple along one axis,
    /// padding excluded.
    fn axis_links(&self, axis: usize, n_in: usize, n_out: usize) -> Vec<(u32, u32, u32)> {
        let (k, s, p) = (
            self.size[axis] as i64,
            self.stride[axis] as i64,
            self.pad[axis] as i64,
        );
        let mut links = Vec::new();
        for o in 0..n_out as i64 {
            for kk in 0..k {
                let i = if self.transposed {
                    // o = i * s - p + kk
                    let num = o + p - kk;
                    if num < 0 || num % s != 0 {
                        continue;
                    }
                    num / s
                } else {
                    o * s - p + kk
                };
                if i >= 0 && i < n_in as i64 {
                    links.push((i as u32, o as u32, kk as u32));
                }
            }
        }
        links
    }

    /// The forward (presynaptic -> postsynaptic) and inverse tables of one axis.
    pub fn axis_tables(&self, axis: usize, n_in: usize, n_out: usize) -> (AxisTable, AxisTable) {
        let links = self.axis_links(axis, n_in, n_out);
        let fwd = AxisTable::build(n_in, links.iter().map(|&(i, o, k)| (i, o, k)));
        let inv = AxisTable::build(n_out, links.iter().map(|&(i, o, k)| (o, i, k)));
        (fwd, inv)
    }
}

/// For each coordinate `a` along one axis, the list of `(b, kernel index)`
/// it connects to, sorted by `b` ascending. Forward tables map a presynaptic
/// coordinate to postsynaptic ones; inverse tables the other way round.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct AxisTable {
    start: Vec<u32>,
    entries: Vec<(u32, u32)>,
}

impl AxisTable {
    fn build(n: usize, links: impl Iterator<Item = (u32, u32, u32)>) -> Self {
        let mut rows: Vec<Vec<(u32, u32)>> = vec![Vec::new(); n];
        for (a, b, k) in links {
            rows[a as usize].push((b, k));
        }
        let mut start = Vec::with_capacity(n + 1);
        let mut entries = Vec::new();
        start.push(0);
        for mut r in rows {
            r.sort_unstable();
            entries.extend(r);
            start.push(entries.len() as u32);
        }
        AxisTable { start, entries }
    }

    /// Connections of coordinate `a`, sorted by the other coordinate.
    #[inline]
    pub fn of(&self, a: usize) -> &[(u32, u32)] {
        &self.entries[self.start[a] as usize..self.start[a + 1] as usize]
    }

    /// Number of coordinates the table covers.
    pub fn len(&self) -> usize {
        self.start.len() - 1
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Total links along this axis.
    pub fn links(&self) -> usize {
        self.entries.len()
    }

    /// Largest number of links of one coordinate.
    pub fn max_links(&self) -> usize {
        (0..self.len()).map(|a| self.of(a).len()).max().unwrap_or(0)
    }

    /// Bytes held by the table.
    pub fn bytes(&self) -> usize {
        self.start.len() * 4 + self.entries.len() * 8
    }
}

/// How a weighted op's tensor is laid out in PyTorch and in delivery order
/// `[kz][ky][kx][c_in][c_out]`: the two are permutations of each other.
pub struct WeightLayout {
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: [usize; 3],
    /// `index(co, ci, kz, ky, kx)`: the flat PyTorch offset of one weight.
    pub index: TorchIndex,
}

impl WeightLayout {
    /// Calls `f(delivery, torch)` with every weight's two flat offsets.
    fn for_each_weight(&self, mut f: impl FnMut(usize, usize)) {
        let [kz, ky, kx] = self.kernel;
        let (c_in, c_out) = (self.c_in, self.c_out);
        for z in 0..kz {
            for y in 0..ky {
                for x in 0..kx {
                    let k = (z * ky + y) * kx + x;
                    for ci in 0..c_in {
                        for co in 0..c_out {
                            f((k * c_in + ci) * c_out + co, (self.index)(co, ci, z, y, x));
                        }
                    }
                }
            }
        }
    }

    /// A PyTorch weight tensor reordered into the delivery layout.
    pub fn to_delivery(&self, torch: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; self.kernel.iter().product::<usize>() * self.c_in * self.c_out];
        self.for_each_weight(|d, t| out[d] = torch[t]);
        out
    }

    /// The inverse of [`WeightLayout::to_delivery`].
    pub fn to_torch(&self, delivery: &[f32]) -> Vec<f32> {
        let mut out = vec![0.0f32; delivery.len()];
        self.for_each_weight(|d, t| out[t] = delivery[d]);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Both layouts by hand for a 2-input, 3-output 1 x 2 x 2 kernel:
    /// PyTorch `[co][ci][z][y][x]`, delivery `[z][y][x][ci][co]`.
    #[test]
    fn layouts_round_trip_and_match_a_hand_index() {
        let (c_in, c_out, k) = (2, 3, [1, 2, 2]);
        let torch_index = move |co: usize, ci: usize, z: usize, y: usize, x: usize| {
            (((co * c_in + ci) * k[0] + z) * k[1] + y) * k[2] + x
        };
        let layout = WeightLayout {
            c_in,
            c_out,
            kernel: k,
            index: Box::new(torch_index),
        };
        let torch: Vec<f32> = (0..24).map(|v| v as f32).collect();
        let d = layout.to_delivery(&torch);
        // Delivery offset of (y 1, x 0, ci 1, co 2): ((1 * 2 + 0) * 2 + 1) * 3 + 2.
        assert_eq!(
            d[((2 * c_in) + 1) * c_out + 2],
            torch[torch_index(2, 1, 0, 1, 0)]
        );
        assert_eq!(layout.to_torch(&d), torch);
    }
}
