//! A simple seeded point generator for smoke runs and benchmarks when no
//! radar frame is at hand: a few car-sized blobs of strong returns plus weak
//! scattered clutter, as N x 4 `[x, y, z, pw]` inside the model's ROI.
//! (`data::synth` is the realistic radar simulator.)

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::data::points::Points;
use crate::model::topology::Geometry;

/// `n` points: 70% clutter spread over the ROI, 30% on `objects` blobs.
pub fn blob_points(geom: &Geometry, n: usize, objects: usize, seed: u64) -> Points {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let [rx, ry, rz] = geom.roi;
    let span = |r: [f64; 2], rng: &mut ChaCha8Rng| rng.gen_range(r[0] + 1e-3..r[1] - 1e-3) as f32;
    let centres: Vec<[f32; 3]> = (0..objects.max(1))
        .map(|_| {
            [
                rng.gen_range(rx[0] + 3.0..rx[1] - 3.0) as f32,
                rng.gen_range(ry[0] + 2.0..ry[1] - 2.0) as f32,
                rng.gen_range(rz[0] + 0.5..rz[0] + 2.5) as f32,
            ]
        })
        .collect();
    let mut data = Vec::with_capacity(n * 4);
    for i in 0..n {
        if i % 10 < 7 {
            data.extend([
                span(rx, &mut rng),
                span(ry, &mut rng),
                span(rz, &mut rng),
                rng.gen_range(0.5..2.0),
            ]);
        } else {
            let c = centres[rng.gen_range(0..centres.len())];
            let p = [
                c[0] + rng.gen_range(-2.2f32..2.2),
                c[1] + rng.gen_range(-1.0f32..1.0),
                c[2] + rng.gen_range(-0.8f32..0.8),
            ];
            let inside = |v: f32, r: [f64; 2]| (v as f64) > r[0] && (v as f64) < r[1];
            if inside(p[0], rx) && inside(p[1], ry) && inside(p[2], rz) {
                data.extend([p[0], p[1], p[2], rng.gen_range(2.0..20.0)]);
            } else {
                data.extend([
                    span(rx, &mut rng),
                    span(ry, &mut rng),
                    span(rz, &mut rng),
                    rng.gen_range(0.5..2.0),
                ]);
            }
        }
    }
    Points { cols: 4, data }
}
