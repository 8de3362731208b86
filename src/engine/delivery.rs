//! Delivery phase: one batch through one projection into one chunk of the
//! destination, as a pull.
//!
//! 1. Targets: every presynaptic site with events that can reach the
//!    chunk's rows (`src_site_ranges`) marks the postsynaptic sites it
//!    reaches through the forward tables; each target is listed once.
//! 2. Gather: for each target, its presynaptic neighbourhood is walked
//!    through the inverse tables (presynaptic z, then y, then x ascending,
//!    i.e. raster order), the spiking channels of every neighbour are listed
//!    with the weight block of its kernel offset, and `kernel` adds them all
//!    to the target's accumulators in one register-resident pass.
//!
//! Order: within the batch, every accumulator receives its inputs by
//! presynaptic site (raster order), then channel, the same order as the
//! dense engine's gather; batches arrive in scheduler order. The count is one
//! synaptic op per (spiking presynaptic channel, in-range synapse, output
//! channel), padding excluded.

use super::kernel::{GatherFn, Source};
use super::state::{Batch, Chunk};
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

/// Lists (local sites of) the chunk's postsynaptic sites that the batch
/// reaches through `p`, ascending.
fn targets(p: &Projection, batch: &Batch, ch: &mut Chunk) -> Vec<u32> {
    let epoch = ch.next_epoch();
    let (ny, nx) = (p.dst_grid.y, p.dst_grid.x);
    let [sz, sy, sx] = p.kernel.size;
    let (gy, gx) = (p.src_grid.y, p.src_grid.x);
    let mut out = Vec::new();
    for (lo, hi) in src_site_ranges(p, ch.r0, ch.r1) {
        for s in lo..hi {
            if batch.site(s).0.is_empty() {
                continue;
            }
            let (ix, r) = (s % gx, s / gx);
            let (iz, iy) = (r / gy, r % gy);
            for kz in 0..sz {
                let oz = p.direct[0][iz * sz + kz];
                if oz == u32::MAX {
                    continue;
                }
                for ky in 0..sy {
                    let oy = p.direct[1][iy * sy + ky];
                    if oy == u32::MAX {
                        continue;
                    }
                    let row = oz as usize * ny + oy as usize;
                    if row < ch.r0 || row >= ch.r1 {
                        continue;
                    }
                    for kx in 0..sx {
                        let ox = p.direct[2][ix * sx + kx];
                        if ox == u32::MAX {
                            continue;
                        }
                        let l = row * nx + ox as usize - ch.site0;
                        if ch.mark[l] != epoch {
                            ch.mark[l] = epoch;
                            out.push(l as u32);
                        }
                    }
                }
            }
        }
    }
    out.sort_unstable();
    out
}

/// Delivers `batch` through `p` into chunk `ch` at step stamp `cur`;
/// returns the synaptic ops done.
pub fn deliver(p: &Projection, batch: &Batch, ch: &mut Chunk, cur: u32, kern: GatherFn) -> u64 {
    if batch.events == 0 {
        return 0;
    }
    let c = p.c_out;
    let block = p.c_in * c;
    let sg = p.src_grid;
    let nx = p.dst_grid.x;
    let mut srcs: Vec<Source<'_>> = Vec::with_capacity(p.kernel.volume());
    let mut ops = 0u64;
    for l in targets(p, batch, ch) {
        let l = l as usize;
        let s = ch.site0 + l;
        let (ox, r) = (s % nx, s / nx);
        let (oz, oy) = (r / p.dst_grid.y, r % p.dst_grid.y);
        srcs.clear();
        let mut n = 0usize;
        for &(iz, kz) in p.inv[0].of(oz) {
            for &(iy, ky) in p.inv[1].of(oy) {
                let row_site = sg.site(iz as usize, iy as usize, 0);
                for &(ix, kx) in p.inv[2].of(ox) {
                    let (chans, vals) = batch.site(row_site + ix as usize);
                    if chans.is_empty() {
                        continue;
                    }
                    let k = p.k_index(kz, ky, kx);
                    srcs.push(Source {
                        w: &p.weight[k * block..(k + 1) * block],
                        chans,
                        vals,
                    });
                    n += chans.len();
                }
            }
        }
        let slot = ch.slot(l);
        kern(&mut ch.acc[slot * c..(slot + 1) * c], c, &srcs);
        if ch.stamp[slot] != cur {
            ch.stamp[slot] = cur;
            ch.dirty.push(l as u32);
        }
        ops += (n * c) as u64;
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
            src: 0,
            dst: 1,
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
