//! Delivery phase: one batch through one projection into one chunk of the
//! destination, as a push per presynaptic row, postsynaptic row by
//! postsynaptic row.
//!
//! The spiking sites of every presynaptic row that can reach the chunk are
//! listed once (`Tiles`). Then, for each postsynaptic row of the chunk, for
//! each presynaptic row reaching it (ascending), for every kernel x offset
//! (so one offset's weight block serves the whole presynaptic row) each
//! spiking site adds its channels' weight rows to the one postsynaptic site
//! it reaches, through `kernel`. A postsynaptic site gets its accumulator
//! row at its first input of the step. Why postsynaptic rows outermost: the
//! accumulators being summed at any time are one row's (`x * c` floats),
//! not the whole chunk's (up to 1.4 MB at 64 channels on the wide model).
//!
//! A pull version (gather per postsynaptic site over its neighbourhood, one
//! register-resident pass per site, then tiled by kernel offset) was built
//! and measured first: on the wide frame its kernel ran at about half the
//! adds per CPU-second of this push, bound by weight-row misses and by
//! looking up every (mostly silent) neighbour, so the push stayed.
//!
//! Order: within the batch, every accumulator receives its inputs by
//! presynaptic site (raster order), then channel, the same order as the
//! dense engine's gather; batches arrive in scheduler order. The count is one
//! synaptic op per (spiking presynaptic channel, in-range synapse, output
//! channel), padding excluded.

use super::kernel::{GatherFn, Source};
use super::state::{Batch, Chunk, Scratch};
use crate::graph::Projection;

/// Half-open presynaptic site ranges, ascending and disjoint, that cover
/// every presynaptic site able to reach postsynaptic rows `[r0, r1)`
/// (row = z * Y + y). Within one postsynaptic plane the ranges are cut per
/// presynaptic plane, so a toBEV chunk (one output plane fed by every input
/// plane) does not scan the other chunks' rows.
pub fn src_site_ranges(p: &Projection, r0: usize, r1: usize) -> Vec<(usize, usize)> {
    let ny = p.dst_grid.y;
    let (oz0, oz1) = (r0 / ny, (r1 - 1) / ny);
    let minmax = |t: &crate::ops::AxisTable, a: usize, b: usize| {
        let mut lo = usize::MAX;
        let mut hi = 0;
        for o in a..=b {
            for &(i, _) in t.of(o) {
                lo = lo.min(i as usize);
                hi = hi.max(i as usize);
            }
        }
        (lo != usize::MAX).then_some((lo, hi))
    };
    let Some((zlo, zhi)) = minmax(&p.inv[0], oz0, oz1) else {
        return Vec::new();
    };
    let (sy, sx) = (p.src_grid.y, p.src_grid.x);
    if oz0 != oz1 {
        return vec![(zlo * sy * sx, (zhi * sy + sy) * sx)];
    }
    let Some((ylo, yhi)) = minmax(&p.inv[1], r0 % ny, (r1 - 1) % ny) else {
        return Vec::new();
    };
    (zlo..=zhi)
        .map(|z| ((z * sy + ylo) * sx, (z * sy + yhi) * sx + sx))
        .collect()
}

/// One spiking site of a presynaptic row: (x, channels, values).
type RowSite<'a> = (usize, &'a [u32], Option<&'a [f32]>);

/// The spiking sites of the presynaptic rows able to reach one chunk,
/// listed once per delivery: every postsynaptic row of the chunk reads up
/// to `kz x ky` of them.
struct Tiles<'a> {
    /// First presynaptic row covered.
    row0: usize,
    /// Per covered row, its range in `sites`.
    span: Vec<(u32, u32)>,
    sites: Vec<RowSite<'a>>,
}

impl<'a> Tiles<'a> {
    fn new(p: &Projection, batch: &'a Batch, r0: usize, r1: usize) -> Self {
        let gx = p.src_grid.x;
        let ranges = src_site_ranges(p, r0, r1);
        let row0 = ranges.first().map_or(0, |&(lo, _)| lo / gx);
        let row1 = ranges.last().map_or(0, |&(_, hi)| hi.div_ceil(gx));
        let mut t = Tiles {
            row0,
            span: vec![(0, 0); row1 - row0],
            sites: Vec::new(),
        };
        for (lo, hi) in ranges {
            let mut row_start = lo - lo % gx;
            while row_start < hi {
                let first = t.sites.len() as u32;
                for s in row_start.max(lo)..(row_start + gx).min(hi) {
                    let (chans, vals) = batch.site(s);
                    if !chans.is_empty() {
                        t.sites.push((s - row_start, chans, vals));
                    }
                }
                t.span[row_start / gx - row0] = (first, t.sites.len() as u32);
                row_start += gx;
            }
        }
        t
    }

    /// The spiking sites of presynaptic row `row` (none if not covered).
    fn row(&self, row: usize) -> &[RowSite<'a>] {
        match row.checked_sub(self.row0).and_then(|i| self.span.get(i)) {
            Some(&(a, b)) => &self.sites[a as usize..b as usize],
            None => &[],
        }
    }
}

/// Delivers `batch` through `p` into chunk `ch` (its accumulators in
/// `scratch`); returns the synaptic ops done.
///
/// Postsynaptic rows are the outer loop, so the accumulators being summed
/// are those of one row (`x * c` floats, in L1 or close to it) rather than
/// of the whole chunk. For each postsynaptic row, its presynaptic rows
/// (z, y) come in ascending order through the inverse tables; for each, the
/// kernel x offset is the next loop (so one offset's weight block serves
/// the whole presynaptic row) and the row's spiking sites the inner one.
/// For one postsynaptic site a presynaptic row reaches it once per x
/// offset, and `k_order` visits those offsets in ascending presynaptic x:
/// every accumulator sums its inputs in raster order of the presynaptic
/// sites.
pub fn deliver(
    p: &Projection,
    batch: &Batch,
    ch: &mut Chunk,
    scratch: &mut Scratch,
    kern: GatherFn,
) -> u64 {
    if batch.events == 0 {
        return 0;
    }
    let c = p.c_out;
    let block = p.c_in * c;
    let (ny, nx) = (p.dst_grid.y, p.dst_grid.x);
    let sx = p.kernel.size[2];
    let gy = p.src_grid.y;
    let tiles = Tiles::new(p, batch, ch.r0, ch.r1);
    let mut ops = 0u64;
    for row in ch.r0..ch.r1 {
        let (oz, oy) = (row / ny, row % ny);
        let row_local = row * nx - ch.site0;
        for &(iz, kz) in p.inv[0].of(oz) {
            for &(iy, ky) in p.inv[1].of(oy) {
                let tile = tiles.row(iz as usize * gy + iy as usize);
                if tile.is_empty() {
                    continue;
                }
                for &kx in &p.k_order[2] {
                    let k = p.k_index(kz, ky, kx);
                    let w = &p.weight[k * block..(k + 1) * block];
                    for &(ix, chans, vals) in tile {
                        let ox = p.direct[2][ix * sx + kx as usize];
                        if ox == u32::MAX {
                            continue;
                        }
                        let l = row_local + ox as usize;
                        let r = ch.input_row(l, scratch);
                        kern(
                            &mut scratch.acc[r * c..(r + 1) * c],
                            c,
                            &[Source { w, chans, vals }],
                        );
                        ops += (chans.len() * c) as u64;
                    }
                }
            }
        }
    }
    ops
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::{Grid, Kernel};

    /// A projection with only the geometry filled in.
    fn proj(kernel: Kernel, src: Grid, dst: Grid) -> Projection {
        let tables: Vec<_> = (0..3)
            .map(|a| kernel.axis_tables(a, src.dims()[a], dst.dims()[a]))
            .collect();
        let fwd = [0, 1, 2].map(|a| tables[a].0.clone());
        let inv = [0, 1, 2].map(|a| tables[a].1.clone());
        let direct = [0, 1, 2].map(|a| {
            let k = kernel.size[a];
            let mut d = vec![u32::MAX; src.dims()[a] * k];
            for i in 0..src.dims()[a] {
                for &(o, kk) in fwd[a].of(i) {
                    d[i * k + kk as usize] = o;
                }
            }
            d
        });
        Projection {
            name: "p".into(),
            op: crate::model::topology::OpName::Conv3d,
            src: crate::graph::PopId::INPUT,
            dst: crate::graph::PopId::new(1),
            c_in: 1,
            c_out: 1,
            kernel,
            src_grid: src,
            dst_grid: dst,
            fwd,
            inv,
            direct,
            k_order: [vec![], vec![], vec![]],
            weight: vec![1.0; kernel.volume()],
            delay: 0,
        }
    }

    fn conv(k: usize, s: usize, p: usize) -> Kernel {
        Kernel {
            size: [k; 3],
            stride: [s; 3],
            pad: [p; 3],
            transposed: false,
        }
    }

    /// Brute force: every presynaptic site that reaches a row in [r0, r1).
    fn reaching(p: &Projection, r0: usize, r1: usize) -> Vec<usize> {
        let ny = p.dst_grid.y;
        (0..p.src_grid.sites())
            .filter(|&s| {
                let [iz, iy, _] = p.src_grid.coords(s);
                p.fwd[0].of(iz).iter().any(|&(oz, _)| {
                    p.fwd[1].of(iy).iter().any(|&(oy, _)| {
                        let row = oz as usize * ny + oy as usize;
                        row >= r0 && row < r1
                    })
                })
            })
            .collect()
    }

    #[test]
    fn site_ranges_cover_every_reaching_site_and_are_disjoint() {
        let cases = [
            (conv(3, 1, 1), Grid::new(4, 6, 5)),
            (conv(3, 2, 1), Grid::new(5, 7, 4)),
            (conv(1, 1, 0), Grid::new(3, 3, 3)),
            (
                Kernel {
                    size: [4, 1, 1],
                    stride: [1, 1, 1],
                    pad: [0, 0, 0],
                    transposed: false,
                },
                Grid::new(4, 5, 6),
            ),
        ];
        for (k, src) in cases {
            let dst = k.out_grid(src).unwrap();
            let p = proj(k, src, dst);
            let rows = dst.z * dst.y;
            for r0 in 0..rows {
                for r1 in r0 + 1..=rows {
                    let ranges = src_site_ranges(&p, r0, r1);
                    for w in ranges.windows(2) {
                        assert!(w[0].1 <= w[1].0, "ranges overlap or are unsorted");
                    }
                    for s in reaching(&p, r0, r1) {
                        assert!(
                            ranges.iter().any(|&(a, b)| (a..b).contains(&s)),
                            "site {s} reaches rows {r0}..{r1} but is not covered"
                        );
                    }
                }
            }
        }
    }
}
