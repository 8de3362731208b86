//! The 4D radar measurement in the sensor's own domain.
//!
//! Contract: a polar power cube over range x azimuth x elevation bins
//! (default 256 x 107 x 37: 0.46 m from 0 to about 118 m, 1 degree from -53
//! to +53, 1 degree from -18 to +18), stored range-major
//! (`(k * n_az + a) * n_el + e`), in raw power units (K-Radar divides by 1e13
//! later), plus optionally the power-weighted Doppler sum (m/s x power), from
//! which preprocessing takes a mean Doppler per cell, as the Doppler axis is
//! averaged out.
//!
//! Model: each scatterer adds `K * rcs * G(az, el) / r^4 * L(r)` (radar
//! equation; `G` the two-way element gain cos^2 az cos^2 el, `L` the two-way
//! weather attenuation) spread by a separable point-spread function: in
//! range, azimuth and elevation each a sinc^2 mainlobe (first null at the
//! resolution) with sidelobes scaled to a given peak sidelobe level and held
//! above a far-sidelobe floor. A scatterer's contribution is added only where
//! it matters: a block around the peak, and the sidelobe lines along its
//! range (all range bins at its angle), its range ring (all azimuths) and its
//! elevation line; contributions below a small fraction of the noise floor
//! are skipped. Then thermal noise and precipitation volume clutter are added
//! as exponentially distributed (speckle) power per bin. Scatterers add in
//! power (incoherently).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::data::scene::Scene;
use crate::data::weather::WeatherParams;

/// Sensor and point-spread parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RadarConfig {
    pub range_bins: usize,
    /// Metres per range bin.
    pub range_step: f64,
    pub az_bins: usize,
    /// First azimuth bin centre, degrees.
    pub az_min_deg: f64,
    pub az_step_deg: f64,
    pub el_bins: usize,
    pub el_min_deg: f64,
    pub el_step_deg: f64,
    /// Distance from peak to first null, metres / degrees.
    pub range_res: f64,
    pub az_res_deg: f64,
    pub el_res_deg: f64,
    /// Peak sidelobe levels, dB below the mainlobe.
    pub range_sll_db: f64,
    pub az_sll_db: f64,
    pub el_sll_db: f64,
    /// Far-sidelobe floors, dB below the mainlobe.
    pub range_floor_db: f64,
    pub az_floor_db: f64,
    pub el_floor_db: f64,
    /// Mean thermal noise power per bin, raw units.
    pub noise_power: f64,
    /// Signal-to-noise ratio of a 1 m^2 scatterer at 10 m on boresight, dB.
    pub snr_1m2_at_10m_db: f64,
    /// Contributions below this fraction of the noise floor are not added.
    pub skip_fraction: f64,
    /// Half-width of the full block around each peak, in bins.
    pub block_half: [usize; 3],
    /// Noise Doppler is uniform in +- this, m/s.
    pub doppler_max: f64,
}

impl Default for RadarConfig {
    fn default() -> Self {
        RadarConfig {
            range_bins: 256,
            range_step: 0.46,
            az_bins: 107,
            az_min_deg: -53.0,
            az_step_deg: 1.0,
            el_bins: 37,
            el_min_deg: -18.0,
            el_step_deg: 1.0,
            range_res: 0.5,
            az_res_deg: 2.0,
            el_res_deg: 4.0,
            range_sll_db: -25.0,
            az_sll_db: -15.0,
            el_sll_db: -13.0,
            range_floor_db: -50.0,
            az_floor_db: -45.0,
            el_floor_db: -40.0,
            noise_power: 5e11,
            snr_1m2_at_10m_db: 40.0,
            skip_fraction: 0.03,
            block_half: [8, 8, 6],
            doppler_max: 13.0,
        }
    }
}

/// The polar cube (see the module docs for the layout).
#[derive(Debug, Clone, PartialEq)]
pub struct PolarCube {
    /// Range bins actually filled (the rest is beyond what is resampled).
    pub range_bins: usize,
    pub az_bins: usize,
    pub el_bins: usize,
    pub power: Vec<f32>,
    /// Power-weighted Doppler sum, when Doppler is simulated.
    pub doppler_sum: Option<Vec<f32>>,
}

const SINC2_FIRST_SIDELOBE: f64 = 0.04719;

/// One axis' pattern: sinc^2 mainlobe, sidelobes scaled to `sll`, floor `floor`.
#[derive(Clone, Copy)]
struct Pattern {
    res: f64,
    side_scale: f64,
    floor: f64,
    peak_side: f64,
}

impl Pattern {
    fn new(res: f64, sll_db: f64, floor_db: f64) -> Self {
        let sll = 10f64.powf(sll_db / 10.0);
        Pattern {
            res,
            side_scale: sll / SINC2_FIRST_SIDELOBE,
            floor: 10f64.powf(floor_db / 10.0),
            peak_side: sll,
        }
    }

    fn eval(&self, d: f64) -> f64 {
        let u = d / self.res;
        if u.abs() < 1e-9 {
            return 1.0;
        }
        let x = std::f64::consts::PI * u;
        let s = (x.sin() / x).powi(2);
        if u.abs() < 1.0 {
            s.max(self.floor)
        } else {
            (s * self.side_scale).max(self.floor)
        }
    }
}

/// Simulates the polar cube of `scene` for range bins `0..range_bins_used`;
/// `rng` draws the noise power, `doppler_rng` the noise Doppler.
// The loop indices address the cube as well as the 1-D patterns.
#[allow(clippy::needless_range_loop)]
pub fn measure(
    cfg: &RadarConfig,
    scene: &Scene,
    weather: &WeatherParams,
    doppler: bool,
    range_bins_used: usize,
    rng: &mut ChaCha8Rng,
    doppler_rng: &mut ChaCha8Rng,
) -> PolarCube {
    let (nr, na, ne) = (
        range_bins_used.min(cfg.range_bins),
        cfg.az_bins,
        cfg.el_bins,
    );
    let n = nr * na * ne;
    let mut power = vec![0f32; n];
    let mut dsum = if doppler { Some(vec![0f32; n]) } else { None };

    let noise = cfg.noise_power * 10f64.powf(weather.noise_db / 10.0);
    // K such that a 1 m^2 scatterer at 10 m on boresight has the configured SNR.
    let k_gain = cfg.noise_power * 10f64.powf(cfg.snr_1m2_at_10m_db / 10.0) * 1e4;
    let skip = cfg.skip_fraction * noise;
    let pr = Pattern::new(cfg.range_res, cfg.range_sll_db, cfg.range_floor_db);
    let pa = Pattern::new(cfg.az_res_deg, cfg.az_sll_db, cfg.az_floor_db);
    let pe = Pattern::new(cfg.el_res_deg, cfg.el_sll_db, cfg.el_floor_db);
    let core = [
        (cfg.range_res / cfg.range_step).ceil() as i64,
        (cfg.az_res_deg / cfg.az_step_deg).ceil() as i64,
        (cfg.el_res_deg / cfg.el_step_deg).ceil() as i64,
    ];
    let max_range = cfg.range_step * cfg.range_bins as f64;
    let mut wr = vec![0f32; nr];
    let mut wa = vec![0f32; na];
    let mut we = vec![0f32; ne];

    for s in &scene.scatterers {
        let [x, y, z] = s.pos;
        let rho = x.hypot(y);
        let r = rho.hypot(z);
        if r < 0.5 || r > max_range || x <= 0.0 {
            continue;
        }
        let az = y.atan2(x);
        let el = z.atan2(rho);
        let gain = (az.cos() * el.cos()).powi(2);
        let loss = 10f64.powf(-2.0 * weather.atten_db_per_km * r / 1000.0 / 10.0);
        let amp = k_gain * s.rcs * gain * loss / r.powi(4);
        if amp < skip {
            continue;
        }
        let vr = ((s.vel[0] * x + s.vel[1] * y) / r) as f32;
        let (azd, eld) = (az.to_degrees(), el.to_degrees());
        // Fractional bin positions of the peak.
        let kc = r / cfg.range_step;
        let ac = (azd - cfg.az_min_deg) / cfg.az_step_deg;
        let ec = (eld - cfg.el_min_deg) / cfg.el_step_deg;
        let (ki, ai, ei) = (kc.round() as i64, ac.round() as i64, ec.round() as i64);
        for (k, w) in wr.iter_mut().enumerate() {
            *w = pr.eval(k as f64 * cfg.range_step - r) as f32;
        }
        for (a, w) in wa.iter_mut().enumerate() {
            *w = pa.eval(cfg.az_min_deg + a as f64 * cfg.az_step_deg - azd) as f32;
        }
        for (e, w) in we.iter_mut().enumerate() {
            *w = pe.eval(cfg.el_min_deg + e as f64 * cfg.el_step_deg - eld) as f32;
        }
        let strong = amp * pr.peak_side.max(pa.peak_side).max(pe.peak_side) > skip;
        let half = if strong {
            [
                cfg.block_half[0] as i64,
                cfg.block_half[1] as i64,
                cfg.block_half[2] as i64,
            ]
        } else {
            core
        };
        let clip = |c: i64, h: i64, len: usize| -> (usize, usize) {
            let lo = (c - h).max(0);
            let hi = (c + h + 1).min(len as i64);
            if lo >= hi {
                (0, 0)
            } else {
                (lo as usize, hi as usize)
            }
        };
        let block = [
            clip(ki, half[0], nr),
            clip(ai, half[1], na),
            clip(ei, half[2], ne),
        ];
        let corer = [
            clip(ki, core[0], nr),
            clip(ai, core[1], na),
            clip(ei, core[2], ne),
        ];
        let ampf = amp as f32;
        let mut add = |k: usize, a: usize, e: usize, w: f32| {
            let v = ampf * w;
            let i = (k * na + a) * ne + e;
            power[i] += v;
            if let Some(d) = dsum.as_mut() {
                d[i] += v * vr;
            }
        };
        // Block around the peak.
        for k in block[0].0..block[0].1 {
            for a in block[1].0..block[1].1 {
                let wka = wr[k] * wa[a];
                for e in block[2].0..block[2].1 {
                    add(k, a, e, wka * we[e]);
                }
            }
        }
        if !strong {
            continue;
        }
        let outside = |i: usize, b: (usize, usize)| i < b.0 || i >= b.1;
        // Range sidelobes along the scatterer's line of sight.
        if amp * pr.peak_side > skip {
            for k in (0..nr).filter(|&k| outside(k, block[0])) {
                if amp * wr[k] as f64 <= skip {
                    continue;
                }
                for a in corer[1].0..corer[1].1 {
                    for e in corer[2].0..corer[2].1 {
                        add(k, a, e, wr[k] * wa[a] * we[e]);
                    }
                }
            }
        }
        // Azimuth sidelobes along the range ring.
        if amp * pa.peak_side > skip {
            for k in corer[0].0..corer[0].1 {
                for a in (0..na).filter(|&a| outside(a, block[1])) {
                    let wka = wr[k] * wa[a];
                    if amp * (wka as f64) <= skip {
                        continue;
                    }
                    for e in corer[2].0..corer[2].1 {
                        add(k, a, e, wka * we[e]);
                    }
                }
            }
        }
        // Elevation sidelobes.
        if amp * pe.peak_side > skip {
            for k in corer[0].0..corer[0].1 {
                for a in corer[1].0..corer[1].1 {
                    let wka = wr[k] * wa[a];
                    for e in (0..ne).filter(|&e| outside(e, block[2])) {
                        add(k, a, e, wka * we[e]);
                    }
                }
            }
        }
    }

    // Thermal noise and precipitation backscatter: exponential power (speckle).
    let vol = weather
        .volume_db_at_10m
        .map(|db| noise * 10f64.powf(db / 10.0))
        .unwrap_or(0.0);
    for k in 0..nr {
        let r = (k as f64 * cfg.range_step).max(2.0);
        let mean = (noise + vol * (10.0 / r).powi(2)) as f32;
        let row = &mut power[k * na * ne..(k + 1) * na * ne];
        match dsum.as_mut() {
            None => {
                for p in row.iter_mut() {
                    let u: f32 = rng.gen();
                    *p += -mean * (1.0 - u).ln();
                }
            }
            Some(d) => {
                let drow = &mut d[k * na * ne..(k + 1) * na * ne];
                for (p, dv) in row.iter_mut().zip(drow.iter_mut()) {
                    let u: f32 = rng.gen();
                    let v = -mean * (1.0 - u).ln();
                    *p += v;
                    // A separate generator keeps the power identical with or without Doppler.
                    let dop: f32 = doppler_rng.gen_range(-1.0..1.0) * cfg.doppler_max as f32;
                    *dv += v * dop;
                }
            }
        }
    }
    PolarCube {
        range_bins: nr,
        az_bins: na,
        el_bins: ne,
        power,
        doppler_sum: dsum,
    }
}
