//! Placement: which physical core each block of the partition gets.
//!
//! Contract. Blocks fill cores one per core, chip by chip (a network needs
//! `ceil(blocks / cores per chip)` chips whatever the rule), its
//! per tile in order. Two rules:
//!
//! * `LayerOrder`: layer after layer, block after block, onto consecutive
//!   cores, tile `i` of a chip then `i + 1`, chip `c` then `c + 1` (the
//!   greedy rule: each layer sits next to the one it feeds, but a block and
//!   the blocks it feeds are a whole layer's cores apart);
//! * `Spatial`: blocks of every layer are interleaved by where
//!   their sites are in the network's grid, so that a block lands near the
//!   blocks that hold the same region of the next layers, and the cores are
//!   taken along Hilbert curves (over the board's chips, and over each
//!   chip's tiles), which keep consecutive cores a few hops apart. A block's
//!   position is its centre site's (y, z, x) as fractions of its grid
//!   (rows first: SpikingRTNH's grids are long in y and x and short in z,
//!   so the neighbours of a site in z stay within a few blocks), then the
//!   layer and the channel group. It is a constructive heuristic for fewer
//!   hops (the run counts them), not an optimal placement.
//!
//! * `MinHops` (the default): the better of the two by a static cost, the
//!   traffic between blocks (per pair, the presynaptic neurons of one with a
//!   synapse in the other: the messages if each fired once) times their tile
//!   distance in hops, then a local search that swaps pairs of blocks while
//!   a swap lowers that cost (`local_search`).
//!
//! All are deterministic.

use serde::Serialize;

use super::hw::Mesh;
use super::mapping::{CoreAddr, PopMap};
use crate::graph::SynapticGraph;

/// How blocks are placed on cores.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Placement {
    LayerOrder,
    Spatial,
    /// The better of the two by the static traffic cost, then local search.
    MinHops,
}

/// Position of `(x, y)` along the Hilbert curve of a `2^order` square.
fn hilbert_index(order: u32, mut x: u64, mut y: u64) -> u64 {
    let n = 1u64 << order;
    let mut d = 0u64;
    let mut s = n / 2;
    while s > 0 {
        let rx = u64::from(x & s != 0);
        let ry = u64::from(y & s != 0);
        d += s * s * ((3 * rx) ^ ry);
        // Rotate the quadrant so that the curve stays continuous.
        if ry == 0 {
            if rx == 1 {
                x = n - 1 - x;
                y = n - 1 - y;
            }
            std::mem::swap(&mut x, &mut y);
        }
        s /= 2;
    }
    d
}

/// The cells of a `w` x `h` grid, as `x * h + y`, in Hilbert-curve order.
fn hilbert_order(w: usize, h: usize) -> Vec<usize> {
    let order = usize::BITS - (w.max(h).max(1) - 1).leading_zeros();
    let mut cells: Vec<(u64, usize)> = (0..w)
        .flat_map(|x| (0..h).map(move |y| (x, y)))
        .map(|(x, y)| (hilbert_index(order, x as u64, y as u64), x * h + y))
        .collect();
    cells.sort_unstable();
    cells.into_iter().map(|c| c.1).collect()
}

/// The first `n` cores in the rule's order.
fn core_slots(mesh: &Mesh, rule: Placement, n: usize) -> Vec<CoreAddr> {
    let (cpt, tpc) = (mesh.cores_per_tile, mesh.tiles_per_chip());
    let (chips, tiles): (Vec<usize>, Vec<usize>) = match rule {
        Placement::LayerOrder | Placement::MinHops => {
            ((0..mesh.chips()).collect(), (0..tpc).collect())
        }
        // Chip c sits at (c / chips_y, c % chips_y) and tile i at (i / tiles_y, i % tiles_y).
        Placement::Spatial => (
            hilbert_order(mesh.chips_x, mesh.chips_y),
            hilbert_order(mesh.tiles_x, mesh.tiles_y),
        ),
    };
    chips
        .iter()
        .flat_map(|&c| {
            tiles.iter().flat_map(move |&t| {
                (0..cpt).map(move |k| CoreAddr {
                    chip: c as u32,
                    tile: t as u32,
                    core: k as u32,
                })
            })
        })
        .take(n)
        .collect()
}

/// Sets every population's `first_block` (layer order) and returns the core
/// of every block; the board must have a core for each.
pub fn place(
    g: &SynapticGraph,
    mesh: &Mesh,
    pops: &mut [Option<PopMap>],
    rule: Placement,
    threads: usize,
) -> Vec<CoreAddr> {
    let mut n = 0;
    for m in pops.iter_mut().flatten() {
        m.first_block = n;
        n += m.blocks();
    }
    match rule {
        Placement::LayerOrder => core_slots(mesh, rule, n),
        Placement::Spatial => spatial(g, mesh, pops, n),
        Placement::MinHops => {
            let adj = traffic(g, pops, n, threads);
            let a = core_slots(mesh, Placement::LayerOrder, n);
            let b = spatial(g, mesh, pops, n);
            let start = if cost(mesh, &adj, &b) < cost(mesh, &adj, &a) {
                b
            } else {
                a
            };
            local_search(mesh, &adj, start)
        }
    }
}

/// The spatial rule's placement of the `n` blocks.
fn spatial(g: &SynapticGraph, mesh: &Mesh, pops: &[Option<PopMap>], n: usize) -> Vec<CoreAddr> {
    let slots = core_slots(mesh, Placement::Spatial, n);
    // (y, z, x fractions of the centre site, population, block) per block.
    let mut keys: Vec<([f64; 3], usize, usize)> = Vec::with_capacity(n);
    for (p, m) in pops.iter().enumerate() {
        let Some(m) = m else { continue };
        let grid = g.pops[p].grid;
        for b in 0..m.blocks() {
            let s0 = (b / m.channel_groups) * m.sites_per_block;
            let s1 = (s0 + m.sites_per_block).min(grid.sites());
            let [z, y, x] = grid.coords((s0 + s1 - 1) / 2);
            let f = |i: usize, len: usize| (i as f64 + 0.5) / len as f64;
            keys.push(([f(y, grid.y), f(z, grid.z), f(x, grid.x)], p, b));
        }
    }
    keys.sort_by(|a, b| {
        (a.0[0], a.0[1], a.0[2])
            .partial_cmp(&(b.0[0], b.0[1], b.0[2]))
            .expect("finite")
            .then((a.1, a.2).cmp(&(b.1, b.2)))
    });
    let mut addrs = vec![slots[0]; n];
    for (slot, &(_, p, b)) in slots.iter().zip(&keys) {
        addrs[pops[p].as_ref().expect("mapped").first_block + b] = *slot;
    }
    addrs
}

/// Static traffic between blocks, both directions: `adj[a]` lists `(b, w)`,
/// `w` the presynaptic neurons of `a` with a synapse in `b` (the messages
/// from `a` to `b` if each of its neurons fired once). The source site
/// blocks of a projection are counted on `threads` threads; every list is
/// sorted and merged below, so the order they are found in does not matter.
fn traffic(
    g: &SynapticGraph,
    pops: &[Option<PopMap>],
    n: usize,
    threads: usize,
) -> Vec<Vec<(u32, u64)>> {
    let mut adj: Vec<Vec<(u32, u64)>> = vec![Vec::new(); n];
    for (p, m) in pops.iter().enumerate() {
        let Some(m) = m else { continue };
        for &j in &g.pops[p].outgoing {
            let pr = &g.projs[j];
            let Some(dm) = pops[pr.dst.index()].as_ref() else {
                continue;
            };
            let runs = super::fixed_delivery::x_runs(pr);
            let sites = pr.src_grid.sites();
            // Ranges of whole source site blocks: each flushes its own.
            let bounds = super::sim::aligned_bounds(sites, m.sites_per_block, threads);
            let ranges: Vec<(usize, usize)> = bounds.windows(2).map(|w| (w[0], w[1])).collect();
            let edges = crate::par::map_parts(threads, ranges, |(lo, hi)| {
                let mut edges: Vec<(u32, u32, u64)> = Vec::new();
                let mut dests: Vec<usize> = Vec::new();
                // Per destination site block: the source block's sites that
                // reach it; `hit` lists the blocks with a non-zero count.
                let mut acc = vec![0u64; dm.site_blocks];
                let mut hit: Vec<usize> = Vec::new();
                for s in lo..hi {
                    let spb = dm.sites_per_block;
                    super::fixed_delivery::target_site_blocks(pr, &runs, s, spb, &mut dests);
                    for &sb in &dests {
                        if acc[sb] == 0 {
                            hit.push(sb);
                        }
                        acc[sb] += 1;
                    }
                    // Flush at the end of each site block of the source.
                    if s + 1 == sites || (s + 1) % m.sites_per_block == 0 {
                        let sb_src = s / m.sites_per_block;
                        for gs in 0..m.channel_groups {
                            let c0 = gs * m.channels_per_block;
                            let nch =
                                ((c0 + m.channels_per_block).min(g.pops[p].channels) - c0) as u64;
                            let a = m.first_block + sb_src * m.channel_groups + gs;
                            for &sb in &hit {
                                let k = acc[sb];
                                for gd in 0..dm.channel_groups {
                                    let b = dm.first_block + sb * dm.channel_groups + gd;
                                    edges.push((a as u32, b as u32, k * nch));
                                }
                            }
                        }
                        for sb in hit.drain(..) {
                            acc[sb] = 0;
                        }
                    }
                }
                edges
            });
            for (a, b, w) in edges.into_iter().flatten() {
                adj[a as usize].push((b, w));
                adj[b as usize].push((a, w));
            }
        }
    }
    // One entry per neighbour: the sum over projections and directions.
    for l in &mut adj {
        l.sort_unstable();
        let mut out: Vec<(u32, u64)> = Vec::with_capacity(l.len());
        for &(b, w) in l.iter() {
            match out.last_mut() {
                Some(e) if e.0 == b => e.1 += w,
                _ => out.push((b, w)),
            }
        }
        *l = out;
    }
    adj
}

/// Global tile coordinates of a core.
fn xy(mesh: &Mesh, a: CoreAddr) -> (i64, i64) {
    super::noc::tile_xy(mesh, a)
}

/// Static cost: traffic times tile distance (hops), each pair once.
fn cost(mesh: &Mesh, adj: &[Vec<(u32, u64)>], addrs: &[CoreAddr]) -> u64 {
    let pos: Vec<(i64, i64)> = addrs.iter().map(|&a| xy(mesh, a)).collect();
    let mut c = 0u64;
    for (a, l) in adj.iter().enumerate() {
        for &(b, w) in l {
            let (p, q) = (pos[a], pos[b as usize]);
            c += w * (p.0.abs_diff(q.0) + p.1.abs_diff(q.1));
        }
    }
    c / 2
}

/// Passes of the local search at most.
const PASSES: usize = 6;

/// Improves `addrs` by swapping blocks: each block in turn tries the cores
/// of the tile at the weighted median of its neighbours' tiles and of the
/// four tiles around it, and takes the swap that lowers the static cost
/// most. Repeats until a pass improves nothing (or `PASSES`); the set of
/// cores in use does not change, so neither do the chips and tiles.
fn local_search(mesh: &Mesh, adj: &[Vec<(u32, u64)>], mut addrs: Vec<CoreAddr>) -> Vec<CoreAddr> {
    let n = addrs.len();
    let mut pos: Vec<(i64, i64)> = addrs.iter().map(|&a| xy(mesh, a)).collect();
    // Blocks by tile.
    let mut at: std::collections::HashMap<(i64, i64), Vec<usize>> = Default::default();
    for (b, &p) in pos.iter().enumerate() {
        at.entry(p).or_default().push(b);
    }
    let dist = |p: (i64, i64), q: (i64, i64)| p.0.abs_diff(q.0) + p.1.abs_diff(q.1);
    // Change of cost when block `a` moves from its tile to `to`, ignoring its link to `skip`.
    let gain = |pos: &[(i64, i64)], a: usize, to: (i64, i64), skip: usize| -> i64 {
        adj[a]
            .iter()
            .filter(|&&(b, _)| b as usize != skip)
            .map(|&(b, w)| {
                let q = pos[b as usize];
                w as i64 * (dist(to, q) as i64 - dist(pos[a], q) as i64)
            })
            .sum()
    };
    let median = |v: &mut Vec<(i64, u64)>| -> i64 {
        v.sort_unstable();
        let half = v.iter().map(|x| x.1).sum::<u64>().div_ceil(2);
        let mut run = 0;
        for &(c, w) in v.iter() {
            run += w;
            if run >= half {
                return c;
            }
        }
        0
    };
    let (mut xs, mut ys) = (Vec::new(), Vec::new());
    for _ in 0..PASSES {
        let mut moved = 0usize;
        for a in 0..n {
            if adj[a].is_empty() {
                continue;
            }
            xs.clear();
            ys.clear();
            for &(b, w) in &adj[a] {
                xs.push((pos[b as usize].0, w));
                ys.push((pos[b as usize].1, w));
            }
            let t = (median(&mut xs), median(&mut ys));
            let mut best = (0i64, usize::MAX);
            for (dx, dy) in [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)] {
                let tile = (t.0 + dx, t.1 + dy);
                let Some(cands) = at.get(&tile) else {
                    continue;
                };
                if tile == pos[a] {
                    continue;
                }
                // a's move to this tile over all its links, once per tile:
                // a candidate's own link to a then adds back what the move
                // would have taken from it (the candidate stands on the tile).
                let ga = gain(&pos, a, tile, usize::MAX);
                for &b in cands {
                    let own = adj[a]
                        .binary_search_by_key(&(b as u32), |e| e.0)
                        .map_or(0, |i| adj[a][i].1 as i64 * dist(pos[a], tile) as i64);
                    let d = ga + own + gain(&pos, b, pos[a], a);
                    if d < best.0 || (d == best.0 && d < 0 && b < best.1) {
                        best = (d, b);
                    }
                }
            }
            if best.1 != usize::MAX {
                let b = best.1;
                let (pa, pb) = (pos[a], pos[b]);
                for (p, from, to) in [(pa, a, b), (pb, b, a)] {
                    let v = at.get_mut(&p).expect("tile");
                    let i = v.iter().position(|&x| x == from).expect("block");
                    v[i] = to;
                }
                pos.swap(a, b);
                addrs.swap(a, b);
                moved += 1;
            }
        }
        if moved == 0 {
            break;
        }
    }
    addrs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hilbert_order_visits_every_cell_once_by_unit_steps() {
        for (w, h) in [(8, 4), (4, 4), (32, 36), (3, 5), (1, 1)] {
            let o = hilbert_order(w, h);
            let mut seen = o.clone();
            seen.sort_unstable();
            assert_eq!(seen, (0..w * h).collect::<Vec<_>>(), "{w} x {h}");
            if w == h && w.is_power_of_two() {
                for p in o.windows(2) {
                    let (a, b) = ((p[0] / h, p[0] % h), (p[1] / h, p[1] % h));
                    assert_eq!(a.0.abs_diff(b.0) + a.1.abs_diff(b.1), 1, "{w} x {h}");
                }
            }
        }
    }
}
