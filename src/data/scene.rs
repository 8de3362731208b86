//! Synthetic road scenes: objects as extended targets, road clutter and
//! multipath ghosts, as point scatterers in the radar frame.
//!
//! Contract: the radar sits at the origin (x forward, y left, z up), about
//! 1 m above a gently sloping road. Objects are `Sedan` and `Bus or Truck`
//! boxes (full extents, yaw radians) with sizes drawn around the statistics of
//! the real K-Radar label examples, in lanes 3.5 m apart, oncoming on the left
//! half, plus parked objects beyond the guard rails; some lie beyond the ROI
//! or outside the field of view. Each object carries scatterers on its
//! radar-facing sides (corners, wheels, body panels, underbody); a scatterer
//! hidden behind a nearer object is attenuated by 20 dB. Clutter is
//! ground scatterers, guard-rail posts and roadside poles; ghosts are mirror
//! images of object scatterers in the guard rail and the road. Every
//! scatterer has a radar cross-section (m^2, linear) and a velocity relative
//! to the radar (m/s), from which the radar model takes the Doppler.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use crate::boxes::{Box3d, ObjClass};
use crate::data::weather::Weather;

/// What produced a scatterer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The object with this index in [`Scene::objects`].
    Object(usize),
    Ground,
    Rail,
    Pole,
    /// A multipath image of the given object's scatterer.
    Ghost(usize),
}

/// A point scatterer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scatterer {
    pub pos: [f64; 3],
    /// Radar cross-section, m^2 (linear).
    pub rcs: f64,
    /// Velocity relative to the radar, m/s (x, y).
    pub vel: [f64; 2],
    pub source: Source,
}

/// An object of the scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneObject {
    /// Radar frame.
    pub bbox: Box3d,
    /// Velocity relative to the radar, m/s.
    pub vel: [f64; 2],
    /// Share of its scatterers with a clear line of sight.
    pub visible_fraction: f64,
}

/// Scene-generation parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneConfig {
    /// Objects per frame, drawn uniformly in this inclusive range.
    pub objects: [usize; 2],
    /// Share of objects that are `Bus or Truck`.
    pub bus_share: f64,
    /// Ground-clutter scatterers per frame in clear weather.
    pub ground_scatterers: usize,
    /// Median ground scatterer RCS, m^2.
    pub ground_rcs: f64,
    /// Median guard-rail post RCS, m^2.
    pub rail_rcs: f64,
    /// Median RCS of one object scatterer, m^2 (Sedan; buses have 2x).
    pub object_rcs: f64,
    /// Power reflection coefficient of guard rails for ghosts.
    pub rail_reflection: f64,
    /// Power reflection coefficient of the road for ghosts.
    pub ground_reflection: f64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            objects: [3, 12],
            bus_share: 0.2,
            ground_scatterers: 500,
            ground_rcs: 0.003,
            rail_rcs: 0.15,
            object_rcs: 1.0,
            rail_reflection: 0.1,
            ground_reflection: 0.05,
        }
    }
}

/// A generated scene.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub objects: Vec<SceneObject>,
    pub scatterers: Vec<Scatterer>,
    /// Road height z = ground[0] + ground[1] * x (radar frame).
    pub ground: [f64; 2],
    /// Guard rails' lateral positions (y, metres).
    pub rails: Vec<f64>,
    /// Ego speed along +x, m/s.
    pub ego_speed: f64,
}

fn normal(rng: &mut ChaCha8Rng, mean: f64, sd: f64) -> f64 {
    Normal::new(mean, sd).map(|d| d.sample(rng)).unwrap_or(mean)
}

fn lognormal(rng: &mut ChaCha8Rng, median: f64, sigma: f64) -> f64 {
    median * normal(rng, 0.0, sigma).exp()
}

/// BEV corners of a box, counter-clockwise from front-left... (front = +l/2).
fn corners(b: &Box3d) -> [[f64; 2]; 4] {
    let (s, c) = b.yaw.sin_cos();
    let (hl, hw) = (b.l / 2.0, b.w / 2.0);
    let local = [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]];
    local.map(|[u, v]| [b.x + c * u - s * v, b.y + s * u + c * v])
}

/// Whether the segment from the origin to `p` passes through the box `b`
/// before reaching `p` (BEV clip, then the ray's height at entry).
fn blocks(b: &Box3d, p: [f64; 3]) -> bool {
    let (s, c) = b.yaw.sin_cos();
    // Segment from the origin to p in the box frame.
    let to_local = |x: f64, y: f64| {
        let (dx, dy) = (x - b.x, y - b.y);
        [c * dx + s * dy, -s * dx + c * dy]
    };
    let a = to_local(0.0, 0.0);
    let e = to_local(p[0], p[1]);
    let d = [e[0] - a[0], e[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (k, half) in [(0usize, b.l / 2.0), (1, b.w / 2.0)] {
        if d[k].abs() < 1e-12 {
            if a[k].abs() > half {
                return false;
            }
        } else {
            let ta = (-half - a[k]) / d[k];
            let tb = (half - a[k]) / d[k];
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    if t0 > t1 || t0 > 0.97 {
        return false;
    }
    // Line of sight from the radar (z = 0) to p crosses the box's height span.
    let (z0, z1) = (p[2] * t0, p[2] * t1.min(1.0));
    let (lo, hi) = (b.z - b.h / 2.0, b.z + b.h / 2.0);
    z0.min(z1) < hi && z0.max(z1) > lo
}

/// Scatterers on the radar-facing surfaces of an object, in the radar frame.
fn object_scatterers(b: &Box3d, rcs_median: f64, rng: &mut ChaCha8Rng) -> Vec<([f64; 3], f64)> {
    let cs = corners(b);
    let bottom = b.z - b.h / 2.0;
    let mut out = Vec::new();
    let mut facing_corner = [false; 4];
    // Sides i: from corner i to corner i+1; outward normal points away from the centre.
    for i in 0..4 {
        let (p, q) = (cs[i], cs[(i + 1) % 4]);
        let mid = [(p[0] + q[0]) / 2.0, (p[1] + q[1]) / 2.0];
        let n = [mid[0] - b.x, mid[1] - b.y];
        if n[0] * mid[0] + n[1] * mid[1] >= 0.0 {
            continue; // faces away from the radar
        }
        facing_corner[i] = true;
        facing_corner[(i + 1) % 4] = true;
        let len = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt();
        let k = (len / 1.0).round().max(2.0) as usize;
        for _ in 0..k {
            let t = rng.gen_range(0.08..0.92);
            // Slightly inside the surface, so the scattering centre is on the body.
            let inset = 0.1 / len.max(0.1);
            let x = p[0] + (q[0] - p[0]) * t - n[0] * inset;
            let y = p[1] + (q[1] - p[1]) * t - n[1] * inset;
            let z = bottom + b.h * rng.gen_range(0.2..0.75);
            out.push(([x, y, z], lognormal(rng, rcs_median, 0.8)));
        }
        // Wheels: strong, low, near both ends of the long sides.
        if len > b.w + 0.5 {
            for t in [0.18, 0.82] {
                let x = p[0] + (q[0] - p[0]) * t - n[0] * 0.15 / len;
                let y = p[1] + (q[1] - p[1]) * t - n[1] * 0.15 / len;
                out.push(([x, y, bottom + 0.35], lognormal(rng, 1.5 * rcs_median, 0.6)));
            }
        }
    }
    // Corners between faces act as dihedrals: the strongest returns.
    for (i, c) in cs.iter().enumerate() {
        if facing_corner[i] {
            let x = c[0] + (b.x - c[0]) * 0.06;
            let y = c[1] + (b.y - c[1]) * 0.06;
            let z = bottom + b.h * rng.gen_range(0.25..0.55);
            out.push(([x, y, z], lognormal(rng, 3.0 * rcs_median, 0.6)));
        }
    }
    // Underbody and axles, seen under the bumper.
    for _ in 0..2 {
        let u = rng.gen_range(-0.35..0.35) * b.l;
        let v = rng.gen_range(-0.3..0.3) * b.w;
        let (s, c) = b.yaw.sin_cos();
        out.push((
            [b.x + c * u - s * v, b.y + s * u + c * v, bottom + 0.25],
            lognormal(rng, 0.5 * rcs_median, 0.6),
        ));
    }
    out
}

/// Draws an object size (l, w, h) around the real label examples.
fn draw_size(class: ObjClass, rng: &mut ChaCha8Rng) -> [f64; 3] {
    match class {
        // Sedans in the examples: l/2 2.1-2.9, w/2 1.12-1.32, h/2 0.95-1.21.
        ObjClass::Sedan => [
            normal(rng, 4.9, 0.35).clamp(4.0, 6.0),
            normal(rng, 2.35, 0.1).clamp(2.0, 2.7),
            normal(rng, 2.15, 0.12).clamp(1.8, 2.5),
        ],
        // Buses and trucks: l/2 5.3-9.6, w/2 1.70-2.04, h/2 2.2-2.5.
        ObjClass::BusOrTruck => [
            rng.gen_range(10.0..19.5),
            normal(rng, 3.8, 0.2).clamp(3.3, 4.2),
            normal(rng, 4.7, 0.25).clamp(4.2, 5.2),
        ],
    }
}

fn overlaps(a: &Box3d, others: &[SceneObject]) -> bool {
    // Conservative circle test on the BEV footprints plus a 1 m gap.
    others.iter().any(|o| {
        let b = &o.bbox;
        let ra = (a.l.hypot(a.w)) / 2.0;
        let rb = (b.l.hypot(b.w)) / 2.0;
        let d = (a.x - b.x).hypot(a.y - b.y);
        // Same lane: compare along x with the lengths; else use the circles.
        if (a.y - b.y).abs() < 2.0 {
            (a.x - b.x).abs() < (a.l + b.l) / 2.0 + 1.0
        } else {
            d < (ra + rb) * 0.75 && (a.y - b.y).abs() < (a.w + b.w) / 2.0 + 0.3
        }
    })
}

/// Builds a scene. `obj_rng` draws the road and objects, `clutter_rng` the
/// clutter, so that weather (which changes only clutter) keeps the objects.
pub fn build_scene(
    cfg: &SceneConfig,
    weather: Weather,
    obj_rng: &mut ChaCha8Rng,
    clutter_rng: &mut ChaCha8Rng,
) -> Scene {
    let rng = obj_rng;
    let ground = [normal(rng, -1.0, 0.06), normal(rng, 0.012, 0.004)];
    let ground_z = |x: f64| ground[0] + ground[1] * x;
    let ego_speed = if rng.gen_bool(0.2) {
        0.0
    } else {
        rng.gen_range(5.0..25.0)
    };
    let mut rails = Vec::new();
    for side in [1.0, -1.0] {
        if rng.gen_bool(0.7) {
            rails.push(side * rng.gen_range(9.0..11.5));
        }
    }
    let n_obj = rng.gen_range(cfg.objects[0]..=cfg.objects[1].max(cfg.objects[0]));
    let mut objects: Vec<SceneObject> = Vec::new();
    let mut tries = 0;
    while objects.len() < n_obj && tries < 200 {
        tries += 1;
        let class = if rng.gen_bool(cfg.bus_share.clamp(0.0, 1.0)) {
            ObjClass::BusOrTruck
        } else {
            ObjClass::Sedan
        };
        let [l, w, h] = draw_size(class, rng);
        let kind = rng.gen_range(0.0..1.0);
        let (x, y, yaw, speed);
        if kind < 0.8 {
            // In a lane: k = -2..=2, lane centres 3.5 m apart; the left lanes oncoming.
            let lane = rng.gen_range(-2i32..=2);
            y = 3.5 * lane as f64 + normal(rng, 0.0, 0.3);
            x = rng.gen_range(if lane == 0 { 5.0 } else { 2.0 }..95.0);
            let oncoming = lane >= 1;
            let jitter = normal(rng, 0.0, 2.0f64.to_radians());
            yaw = if oncoming {
                std::f64::consts::PI + jitter
            } else {
                jitter
            };
            speed = if oncoming {
                rng.gen_range(8.0..25.0)
            } else {
                (ego_speed + normal(rng, 0.0, 3.0)).max(0.0)
            };
        } else if kind < 0.95 {
            // Parked beyond the guard rails, some outside the ROI's y range.
            let side = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
            y = side * rng.gen_range(12.5..26.0);
            x = rng.gen_range(3.0..80.0);
            yaw = if rng.gen_bool(0.7) {
                if side > 0.0 {
                    std::f64::consts::PI
                } else {
                    0.0
                }
            } else {
                std::f64::consts::FRAC_PI_2
            } + normal(rng, 0.0, 3.0f64.to_radians());
            speed = 0.0;
        } else {
            // Crossing or turning.
            x = rng.gen_range(10.0..70.0);
            y = rng.gen_range(-8.0..8.0);
            yaw = rng.gen_range(-std::f64::consts::PI..std::f64::consts::PI);
            speed = rng.gen_range(0.0..8.0);
        }
        let z = ground_z(x) + h / 2.0;
        let bbox = Box3d {
            class,
            x,
            y,
            z,
            l,
            w,
            h,
            yaw,
        };
        if overlaps(&bbox, &objects) {
            continue;
        }
        let vel = [speed * yaw.cos() - ego_speed, speed * yaw.sin()];
        objects.push(SceneObject {
            bbox,
            vel,
            visible_fraction: 1.0,
        });
    }

    let mut scatterers = Vec::new();
    for (i, o) in objects.iter().enumerate() {
        let median = match o.bbox.class {
            ObjClass::Sedan => cfg.object_rcs,
            ObjClass::BusOrTruck => 2.0 * cfg.object_rcs,
        };
        for (pos, rcs) in object_scatterers(&o.bbox, median, rng) {
            scatterers.push(Scatterer {
                pos,
                rcs,
                vel: o.vel,
                source: Source::Object(i),
            });
        }
    }
    // Occlusion: a scatterer behind another object is attenuated by 20 dB
    // (diffraction and gaps let a little through).
    let mut seen = vec![0usize; objects.len()];
    let mut total = vec![0usize; objects.len()];
    for s in scatterers.iter_mut() {
        let Source::Object(i) = s.source else {
            continue;
        };
        total[i] += 1;
        let hidden = objects
            .iter()
            .enumerate()
            .any(|(j, o)| j != i && blocks(&o.bbox, s.pos));
        if hidden {
            s.rcs *= 0.01;
        } else {
            seen[i] += 1;
        }
    }
    for (i, o) in objects.iter_mut().enumerate() {
        o.visible_fraction = if total[i] == 0 {
            0.0
        } else {
            seen[i] as f64 / total[i] as f64
        };
    }

    let crng = clutter_rng;
    let wp = weather.params();
    let static_vel = [-ego_speed, 0.0];
    // Ground: rough road surface and verges, uniform over the area.
    let n_ground = (cfg.ground_scatterers as f64 * wp.ground_count).round() as usize;
    for _ in 0..n_ground {
        let x = crng.gen_range(1.0..100.0);
        let y = crng.gen_range(-25.0..25.0);
        scatterers.push(Scatterer {
            pos: [x, y, ground_z(x) + crng.gen_range(0.0..0.15)],
            rcs: lognormal(crng, cfg.ground_rcs * wp.ground_rcs, 1.2),
            vel: static_vel,
            source: Source::Ground,
        });
    }
    // Guard rails: a post every 2 m, with the rail's beam between posts.
    for &yr in &rails {
        let mut x = crng.gen_range(0.0..2.0);
        while x < 110.0 {
            scatterers.push(Scatterer {
                pos: [x, yr, ground_z(x) + 0.55],
                rcs: lognormal(crng, cfg.rail_rcs, 0.7),
                vel: static_vel,
                source: Source::Rail,
            });
            x += 2.0;
        }
    }
    // Roadside poles and signs, tall and strong.
    let n_poles = crng.gen_range(2..8);
    for _ in 0..n_poles {
        let side = if crng.gen_bool(0.5) { 1.0 } else { -1.0 };
        let x = crng.gen_range(5.0..100.0);
        let y = side * crng.gen_range(11.0..20.0);
        for k in 0..3 {
            scatterers.push(Scatterer {
                pos: [x, y, ground_z(x) + 1.0 + 1.5 * k as f64],
                rcs: lognormal(crng, 0.5, 0.8),
                vel: static_vel,
                source: Source::Pole,
            });
        }
    }
    // Multipath: the stronger object scatterers mirrored in a guard rail on
    // their side and in the road.
    let n = scatterers.len();
    for k in 0..n {
        let s = scatterers[k];
        let Source::Object(i) = s.source else {
            continue;
        };
        if s.rcs < cfg.object_rcs {
            continue;
        }
        for &yr in &rails {
            if yr.signum() == s.pos[1].signum() || s.pos[1].abs() < 1.0 {
                if (yr - s.pos[1]).abs() < 0.5 || yr.abs() < s.pos[1].abs() {
                    continue;
                }
                scatterers.push(Scatterer {
                    pos: [s.pos[0], 2.0 * yr - s.pos[1], s.pos[2]],
                    rcs: s.rcs * cfg.rail_reflection,
                    vel: [s.vel[0], -s.vel[1]],
                    source: Source::Ghost(i),
                });
            }
        }
        let g = ground_z(s.pos[0]);
        scatterers.push(Scatterer {
            pos: [s.pos[0], s.pos[1], 2.0 * g - s.pos[2]],
            rcs: s.rcs * cfg.ground_reflection,
            vel: s.vel,
            source: Source::Ghost(i),
        });
    }
    Scene {
        objects,
        scatterers,
        ground,
        rails,
        ego_speed,
    }
}
