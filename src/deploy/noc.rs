//! Network-on-chip routing: X-then-Y dimension-order routing over the
//! board's global tile mesh.
//!
//! Contract: tile `i` of a chip sits at `(i / tiles_y, i % tiles_y)` and chip
//! `c` at `(c / chips_y, c % chips_y)`; a tile's global coordinates are
//! `(chip_x * tiles_x + x, chip_y * tiles_y + y)`. A message first moves
//! along x (east-west hops), then along y (north-south hops); every step
//! between neighbouring tiles is one hop, and a step that crosses a chip
//! boundary is also one chip-to-chip crossing. Cores in the same tile
//! exchange messages with zero hops.

use super::hw::Mesh;
use super::mapping::CoreAddr;

/// Hops of one message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Hops {
    pub ew: u32,
    pub ns: u32,
    pub chip: u32,
}

/// One directed link between neighbouring tiles, by the global coordinates
/// of its start and its direction (0 east, 1 west, 2 north, 3 south).
pub type Link = (u32, u32, u8);

/// Global (x, y) of a core's tile.
pub fn tile_xy(m: &Mesh, a: CoreAddr) -> (i64, i64) {
    let (cx, cy) = (a.chip as usize / m.chips_y, a.chip as usize % m.chips_y);
    let (x, y) = (a.tile as usize / m.tiles_y, a.tile as usize % m.tiles_y);
    ((cx * m.tiles_x + x) as i64, (cy * m.tiles_y + y) as i64)
}

/// Hops from `a` to `b`.
pub fn route(m: &Mesh, a: CoreAddr, b: CoreAddr) -> Hops {
    let (ax, ay) = tile_xy(m, a);
    let (bx, by) = tile_xy(m, b);
    let chip_x = |x: i64| x / m.tiles_x as i64;
    let chip_y = |y: i64| y / m.tiles_y as i64;
    Hops {
        ew: ax.abs_diff(bx) as u32,
        ns: ay.abs_diff(by) as u32,
        chip: (chip_x(ax).abs_diff(chip_x(bx)) + chip_y(ay).abs_diff(chip_y(by))) as u32,
    }
}

/// The links of the X-then-Y path between two global tile positions,
/// one at a time without storing them: `hop(h)` is `path`'s link `h`.
#[derive(Debug, Clone, Copy)]
pub struct Route {
    from: [i64; 2],
    to: [i64; 2],
    tiles: [i64; 2],
}

impl Route {
    pub fn new(m: &Mesh, a: CoreAddr, b: CoreAddr) -> Route {
        Route {
            from: tile_xy(m, a).into(),
            to: tile_xy(m, b).into(),
            tiles: [m.tiles_x as i64, m.tiles_y as i64],
        }
    }

    /// Links on the path.
    pub fn len(&self) -> usize {
        (self.from[0].abs_diff(self.to[0]) + self.from[1].abs_diff(self.to[1])) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.from == self.to
    }

    /// Link `h` (< `len`) and whether it crosses a chip boundary.
    pub fn hop(&self, h: usize) -> (Link, bool) {
        let dx = self.from[0].abs_diff(self.to[0]) as usize;
        let (axis, k) = if h < dx { (0, h) } else { (1, h - dx) };
        let mut at = self.from;
        if axis == 1 {
            // The x leg is done.
            at[0] = self.to[0];
        }
        let back = self.to[axis] < at[axis];
        let sign = if back { -1 } else { 1 };
        at[axis] += sign * k as i64;
        let next = at[axis] + sign;
        let dir = 2 * axis as u8 + back as u8;
        let crosses = at[axis] / self.tiles[axis] != next / self.tiles[axis];
        ((at[0] as u32, at[1] as u32, dir), crosses)
    }
}

/// The links of the X-then-Y path from `a` to `b`, in order, each with
/// whether it crosses a chip boundary: the stored form that `Route` is
/// tested against.
#[cfg(test)]
pub fn path(m: &Mesh, a: CoreAddr, b: CoreAddr, out: &mut Vec<(Link, bool)>) {
    out.clear();
    let mut at = <[i64; 2]>::from(tile_xy(m, a));
    let to = <[i64; 2]>::from(tile_xy(m, b));
    let tiles = [m.tiles_x as i64, m.tiles_y as i64];
    // Axis 0 (x: directions 0 east, 1 west) first, then axis 1 (y: 2 north, 3 south).
    for axis in 0..2 {
        while at[axis] != to[axis] {
            let back = to[axis] < at[axis];
            let next = if back { at[axis] - 1 } else { at[axis] + 1 };
            let dir = 2 * axis as u8 + back as u8;
            let crosses = at[axis] / tiles[axis] != next / tiles[axis];
            out.push(((at[0] as u32, at[1] as u32, dir), crosses));
            at[axis] = next;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mesh() -> Mesh {
        Mesh {
            tiles_x: 8,
            tiles_y: 4,
            cores_per_tile: 4,
            chips_x: 2,
            chips_y: 2,
        }
    }

    fn at(chip: u32, tile: u32) -> CoreAddr {
        CoreAddr {
            chip,
            tile,
            core: 0,
        }
    }

    /// `Route::hop` is `path`'s link by link, and `len` its length, for
    /// every pair of tiles of a board of 2 x 2 chips.
    #[test]
    fn route_hops_equal_the_stored_path() {
        let m = mesh();
        let mut p = Vec::new();
        for a in 0..4 * 32 {
            for b in 0..4 * 32 {
                let (a, b) = (at(a / 32, a % 32), at(b / 32, b % 32));
                path(&m, a, b, &mut p);
                let r = Route::new(&m, a, b);
                assert_eq!(r.len(), p.len());
                assert_eq!(r.is_empty(), p.is_empty());
                for (h, &x) in p.iter().enumerate() {
                    assert_eq!(r.hop(h), x, "{a:?} -> {b:?}, hop {h}");
                }
            }
        }
    }

    #[test]
    fn hops_by_hand() {
        let m = mesh();
        // Tile 5 is at (1, 1): one hop east, one north.
        assert_eq!(
            route(&m, at(0, 0), at(0, 5)),
            Hops {
                ew: 1,
                ns: 1,
                chip: 0
            }
        );
        assert_eq!(route(&m, at(0, 0), at(0, 0)), Hops::default());
        // Chip 2 sits at chip (1, 0): tile 0 there is global (8, 0).
        assert_eq!(
            route(&m, at(0, 31), at(2, 0)),
            Hops {
                ew: 1,
                ns: 3,
                chip: 1
            }
        );
        // Chip 3 at (1, 1): global (8, 4); from (0, 0) 8 east, 4 north, 2 crossings.
        assert_eq!(
            route(&m, at(0, 0), at(3, 0)),
            Hops {
                ew: 8,
                ns: 4,
                chip: 2
            }
        );
        let mut p = Vec::new();
        path(&m, at(0, 0), at(3, 0), &mut p);
        assert_eq!(p.len(), 12);
        assert_eq!(p.iter().filter(|l| l.1).count(), 2);
        assert_eq!(p[0].0, (0, 0, 0));
        assert_eq!(p[11].0, (8, 3, 2));
    }
}
