//! Quantisation of the BatchNorm-folded float network to the hardware's
//! fixed point, one on-chip population (layer) at a time.
//!
//! Contract. For a population fed by projections with float weights `w`:
//!
//! * mantissa scale `2^p`: `m = round(w * 2^p)` to the nearest mantissa the
//!   hardware stores (a multiple of `2^(8 - weight_bits + 1)`, half away from
//!   zero), then Lava's clip to `[-256, 255]` and low-bit drop
//!   (`lif_fixed::truncate_weight`), a no-op on such mantissas. With
//!   `lava_truncation` it rounds to integers and the drop floors them, as
//!   Lava does with given integer weights.
//!   Rule `netx` takes lava-dl netx's choice, `p = floor(log2(min(127 / max,
//!   128 / |min|))) + 1` (the largest weight lands in the top bit, no
//!   clipping); `min_error` tries `p` from netx - 2 to netx + 3 and keeps the
//!   one with the smallest sum of squared errors, `min_abs_error` the one
//!   with the smallest sum of absolute errors (both may clip a few large
//!   weights to resolve the rest; squared errors weigh the clipped ones far
//!   more); `manual(p)` fixes it.
//! * weight exponent `e`: a stored synapse adds `m << (6 + e)` to the current
//!   (`>>` when `6 + e < 0`). Starting from `e = 0`, `e` is the value closest to 0
//!   that puts the threshold mantissa `vth = 2^(p + e - 1)` in `1 ..
//!   2^threshold_mantissa_bits - 1` and every bias in its format; the float
//!   threshold 0.5 then equals `vth << 6` exactly.
//! * bias: `b * 2^(p + 6 + e)` current units, stored as a signed
//!   `bias_mantissa_bits` mantissa times `2^x`, `x` the smallest exponent that
//!   fits (rounded half away from zero).
//! * decays: `du = 2^decay_bits - 1` (no current memory: SpikingRTNH's LIF
//!   has one state), `dv = round(2^decay_bits * (1 - decay))`, 3072 for 0.25.
//!
//! Errors name the layer: non-finite weights, a threshold or bias that no
//! exponent in the hardware's range can represent, a soft reset or random
//! initial potential (Loihi's LIF resets to 0 and starts at 0).

use serde::Serialize;

use super::hw::Hardware;
use super::lif_fixed::{truncate_weight, FixedLif};
use crate::error::{Error, Place, Result, Setting};
use crate::graph::{PopKind, SynapticGraph};
use crate::neuron::{InitMode, ResetMode};

/// How a layer's mantissa scale is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ScaleRule {
    Netx,
    MinError,
    MinAbsError,
    Manual(i32),
}

impl std::str::FromStr for ScaleRule {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "netx" => Ok(ScaleRule::Netx),
            "min-error" | "min_error" => Ok(ScaleRule::MinError),
            "min-abs-error" | "min_abs_error" => Ok(ScaleRule::MinAbsError),
            _ => s
                .strip_prefix("p=")
                .and_then(|v| v.parse().ok())
                .map(ScaleRule::Manual)
                .ok_or_else(|| {
                    format!("`{s}` is not netx, min-error, min-abs-error or p=<integer>")
                }),
        }
    }
}

/// The rule for every layer, with per-layer overrides.
#[derive(Debug, Clone, Default)]
pub struct QuantOptions {
    pub default: Option<ScaleRule>,
    pub per_layer: Vec<(String, ScaleRule)>,
    /// Round straight to the mantissas the hardware stores (the default,
    /// unbiased), instead of rounding to integers and letting Lava's low-bit
    /// drop floor them (`lava_truncation`, which biases every weight down by
    /// half a stored step on average; the cross-check fixture uses it).
    pub lava_truncation: bool,
}

impl QuantOptions {
    fn rule(&self, layer: &str) -> ScaleRule {
        self.per_layer
            .iter()
            .rev()
            .find(|(n, _)| n == layer)
            .map(|x| x.1)
            .or(self.default)
            .unwrap_or(ScaleRule::Netx)
    }
}

/// A quantised population.
#[derive(Debug, Clone, Serialize)]
pub struct QuantPop {
    pub lif: FixedLif,
    /// Effective bias per channel in current units (`mant << exp`).
    pub bias: Vec<i64>,
    pub scale_log2: i32,
    pub weight_exp: i32,
    /// Current units per float unit: `2^(p + 6 + e)`.
    pub current_per_unit: f64,
}

/// A quantised projection: its Lava mantissas (after truncation) in the
/// delivery layout, and the shift that makes a mantissa a stored weight in
/// current units (`weight`). The i32 weights are not kept: the run reads
/// narrower forms made from the mantissas, and the wide copy would be the
/// largest array of a deployment.
#[derive(Debug, Clone)]
pub struct QuantProj {
    pub mantissa: Vec<i16>,
    /// The weight exponent plus 6: `m << shift`, `>> -shift` when negative.
    pub shift: i32,
}

impl QuantProj {
    /// Mantissa `m`'s stored weight at `shift`, in current units.
    #[inline(always)]
    pub fn current(m: i16, shift: i32) -> i32 {
        let (left, right) = (shift.max(0) as u32, (-shift).max(0) as u32);
        ((m as i32) << left) >> right
    }

    /// Stored weight `i` in current units.
    #[inline]
    pub fn weight(&self, i: usize) -> i32 {
        Self::current(self.mantissa[i], self.shift)
    }

    /// The stored weights in current units, in order (lazily).
    pub fn weights(&self) -> impl Iterator<Item = i32> + Clone + '_ {
        let shift = self.shift;
        self.mantissa.iter().map(move |&m| Self::current(m, shift))
    }
}

/// The quantisation report of one layer.
#[derive(Debug, Clone, Serialize)]
pub struct LayerQuant {
    pub layer: String,
    pub rule: ScaleRule,
    pub scale_log2: i32,
    pub weight_exp: i32,
    pub vth_mant: i64,
    pub du: u32,
    pub dv: u32,
    pub weights: u64,
    pub clipped: u64,
    pub became_zero: u64,
    pub max_abs_error: f64,
    pub mean_abs_error: f64,
    /// Largest relative error of a bias (0 for exact biases).
    pub bias_max_rel_error: f64,
    /// Largest possible |input current| of one neuron (all inputs spiking);
    /// above the current range it can wrap (the run counts real wraps).
    pub worst_case_current: i64,
    pub current_may_wrap: bool,
}

/// The quantised network: per population and projection (None off chip).
#[derive(Debug, Clone)]
pub struct Quantized {
    pub pops: Vec<Option<QuantPop>>,
    pub projs: Vec<Option<QuantProj>>,
    pub layers: Vec<LayerQuant>,
}

/// `2^p` exactly: the exponent field for normal results, `exp2` beyond.
fn pow2(p: i32) -> f64 {
    if (-1022..=1023).contains(&p) {
        f64::from_bits(((p + 1023) as u64) << 52)
    } else {
        (p as f64).exp2()
    }
}

/// `x.round() as i64` (half away from zero, saturating, NaN to 0) without
/// a libm call per weight: below 2^52 the fraction `x - trunc(x)` is exact,
/// and from 2^52 on every f64 is an integer.
fn round_half_away(x: f64) -> i64 {
    if x.abs() < 4_503_599_627_370_496.0 {
        let t = x as i64;
        let f = x - t as f64;
        t + i64::from(f >= 0.5) - i64::from(f <= -0.5)
    } else {
        x as i64
    }
}

/// The per-weight rule: `w * scale` rounded half away from zero to the
/// stored grid (multiples of `step`, or integers with `lava_truncation`),
/// as the raw value before the clip and the mantissa after Lava's clip and
/// drop. The product saturates, so a huge weight is clipped.
fn mantissa(w: f32, scale: f64, step: i64, lava_truncation: bool, weight_bits: u32) -> (i64, i64) {
    let x = w as f64 * scale;
    let raw = if lava_truncation {
        round_half_away(x)
    } else {
        round_half_away(x / step as f64).saturating_mul(step)
    };
    (raw, truncate_weight(raw, weight_bits, true))
}

/// `mantissa` for a whole layer: `round(w * scale / step) * step` half
/// away from zero and Lava's clip and drop (`truncate_weight`).
#[derive(Debug, Clone, Copy)]
struct Rounding {
    scale: f64,
    /// `1 / scale`.
    unscale: f64,
    /// The stored grid (a power of two; 1 with `lava_truncation`).
    step: i32,
    weight_bits: u32,
}

/// What `Rounding::apply` saw.
#[derive(Debug, Default, PartialEq)]
struct RoundingStats {
    n: u64,
    clipped: u64,
    zero: u64,
    emax: f64,
    /// The absolute errors summed in weight order (of every projection in
    /// turn, as one pass would).
    esum: f64,
}

/// Weights per pass of `Rounding::apply`: its error buffer stays in L1.
const ROUNDING_CHUNK: usize = 1024;

impl Rounding {
    /// The mantissas of `w` into `mants` (as long as `w`), its clip, zero
    /// and error figures added to `st`. Lane-wise work in a
    /// loop the compiler vectorises; only the f64 error sum runs in weight
    /// order after it, so the sum is the same to the bit as one pass. Every
    /// value is clamped to 2^20 grid steps before the i32 conversion: a
    /// larger one is clipped whatever its exact value (to the same
    /// mantissa), and the clamp keeps `x * step` inside i32.
    fn apply(&self, w: &[f32], mants: &mut [i16], st: &mut RoundingStats) {
        super::simd::dispatch(Apply {
            r: *self,
            w,
            mants,
            st,
        })
    }
}

/// `Rounding::apply` compiled once per vector extension.
struct Apply<'a> {
    r: Rounding,
    w: &'a [f32],
    mants: &'a mut [i16],
    st: &'a mut RoundingStats,
}

impl super::simd::Kernel for Apply<'_> {
    type Output = ();

    #[inline(always)]
    fn run(self) {
        let Apply { r, w, mants, st } = self;
        let inv_step = 1.0 / r.step as f64; // exact: a power of two
        let lim = (1 << 20) as f64;
        let drop = (9i32 - r.weight_bits as i32).max(0) as u32;
        let mut err = [0.0f64; ROUNDING_CHUNK];
        for (w, m) in w
            .chunks(ROUNDING_CHUNK)
            .zip(mants.chunks_mut(ROUNDING_CHUNK))
        {
            let (mut clipped, mut zero) = (0u32, 0u32);
            for ((&w, m), e) in w.iter().zip(m.iter_mut()).zip(&mut err) {
                let x = (w as f64 * r.scale * inv_step).clamp(-lim, lim);
                let t = x as i32;
                let f = x - t as f64;
                let raw = (t + i32::from(f >= 0.5) - i32::from(f <= -0.5)) * r.step;
                let mm = (raw.clamp(-256, 255) >> drop) << drop;
                clipped += u32::from(!(-256..=255).contains(&raw));
                zero += u32::from(w != 0.0 && mm == 0);
                *e = (w as f64 - mm as f64 * r.unscale).abs();
                *m = mm as i16;
            }
            st.n += w.len() as u64;
            st.clipped += clipped as u64;
            st.zero += zero as u64;
            for &e in &err[..w.len()] {
                st.emax = st.emax.max(e);
                st.esum += e;
            }
        }
    }
}

/// Quantises the populations with `on_chip[p]`.
pub fn quantize(
    g: &SynapticGraph,
    hw: &Hardware,
    on_chip: &[bool],
    opts: &QuantOptions,
) -> Result<Quantized> {
    let f = &hw.format;
    for (name, _) in &opts.per_layer {
        match g.pop(name) {
            Some(p) if on_chip[p.index()] => {}
            Some(_) => {
                return Err(Error::setting(
                    Setting::QuantLayers,
                    name,
                    "the layer does not run on the chip",
                ))
            }
            None => {
                return Err(Error::setting(
                    Setting::QuantLayers,
                    name,
                    format!("no layer of that name in model `{}`", g.name),
                ))
            }
        }
    }
    let mut pops = vec![None; g.pops.len()];
    let mut projs = vec![None; g.projs.len()];
    let mut layers = Vec::new();
    for (pi, pop) in g.pops.iter().enumerate() {
        if !on_chip[pi] {
            continue;
        }
        let err = |msg: String| Error::model("", Place::Layer(pop.name.clone()), msg);
        let PopKind::Lif(lif) = pop.kind else {
            return Err(err("only LIF layers can run on the chip".into()));
        };
        if lif.reset != ResetMode::Zero {
            return Err(err(
                "Loihi's LIF resets to 0; the model's reset = \"subtract\" cannot be deployed"
                    .into(),
            ));
        }
        if lif.init != InitMode::Zero {
            return Err(err(
                "Loihi's LIF starts at v = 0; the model's init = \"uniform\" cannot be deployed"
                    .into(),
            ));
        }
        let incoming: Vec<usize> = pop.incoming.clone();
        let (mut wmax, mut wmin) = (0.0f64, 0.0f64);
        for &j in &incoming {
            let ws = &g.projs[j].weight;
            // One pass without an early exit (it vectorises); the position
            // of a bad weight is looked up only when there is one. The
            // extremes of finite f32 weights are exact in f64.
            let (mx, mn, bad) = ws.iter().fold((0.0f32, 0.0f32, false), |(a, b, bad), &w| {
                (a.max(w), b.min(w), bad | !w.is_finite())
            });
            if bad {
                let (i, w) = ws
                    .iter()
                    .enumerate()
                    .find(|(_, w)| !w.is_finite())
                    .expect("a weight that is not finite");
                return Err(err(format!(
                    "weight {i} of projection `{}` is {w}",
                    g.projs[j].name
                )));
            }
            wmax = wmax.max(mx as f64);
            wmin = wmin.min(mn as f64);
        }
        if let Some(b) = pop.bias.iter().find(|b| !b.is_finite()) {
            return Err(err(format!("bias {b} is not finite")));
        }
        let netx = {
            let s = [(127.0 / wmax), (128.0 / -wmin)]
                .into_iter()
                .filter(|v| v.is_finite() && *v > 0.0)
                .fold(f64::INFINITY, f64::min);
            if s.is_finite() {
                s.log2().floor() as i32 + 1
            } else {
                0 // all weights zero: any scale is exact
            }
        };
        let wb = hw.core.weight_bits;
        // The stored grid: Lava keeps multiples of 2^drop.
        let step = 1i64 << (8i64 - wb as i64 + 1).max(0);
        let mant = |w: f32, p: i32| mantissa(w, pow2(p), step, opts.lava_truncation, wb).1;
        // Sum over the layer's weights of |error|^power at mantissa scale 2^p.
        let error_sum = |p: i32, power: i32| -> f64 {
            incoming
                .iter()
                .flat_map(|&j| g.projs[j].weight.iter())
                .map(|&w| (w as f64 - mant(w, p) as f64 * pow2(-p)).abs().powi(power))
                .sum()
        };
        let rule = opts.rule(&pop.name);
        let best_of = |power: i32| {
            let mut best = (f64::INFINITY, netx);
            for p in netx - 2..=netx + 3 {
                let e = error_sum(p, power);
                if e < best.0 {
                    best = (e, p);
                }
            }
            best.1
        };
        let p = match rule {
            ScaleRule::Netx => netx,
            ScaleRule::Manual(p) => p,
            ScaleRule::MinError => best_of(2),
            ScaleRule::MinAbsError => best_of(1),
        };
        // Weight exponent: closest to 0 with threshold and biases representable.
        let vth_max = (1i64 << f.threshold_mantissa_bits) - 1;
        let bmant_max = (1i64 << (f.bias_mantissa_bits - 1)) - 1;
        let bias_fits = |e: i32| {
            let scale = ((p + 6 + e) as f64).exp2();
            pop.bias.iter().all(|&b| {
                (round_half_away(b as f64 * scale) >> f.bias_exponent_max).abs() <= bmant_max
            })
        };
        let vth_of = |e: i32| -> Option<i64> {
            let k = p + e - 1;
            (0..=62)
                .contains(&k)
                .then(|| 1i64 << k)
                .filter(|&v| v <= vth_max)
        };
        let mut cands: Vec<i32> = (f.weight_exponent_min..=f.weight_exponent_max).collect();
        cands.sort_by_key(|e| (e.abs(), -e));
        let e = cands
            .iter()
            .copied()
            .find(|&e| vth_of(e).is_some() && bias_fits(e))
            .ok_or_else(|| {
                let needed_lo = 1 - p;
                let needed_hi = f.threshold_mantissa_bits as i32 - p;
                err(format!(
                    "no weight exponent in {}..={} represents the threshold (needs {}..={} at mantissa scale 2^{p}) \
                     and every bias in a {}-bit mantissa at exponent <= {}; largest |bias| {:.4}",
                    f.weight_exponent_min,
                    f.weight_exponent_max,
                    needed_lo,
                    needed_hi,
                    f.bias_mantissa_bits,
                    f.bias_exponent_max,
                    pop.bias.iter().fold(0.0f32, |a, b| a.max(b.abs()))
                ))
            })?;
        let vth = vth_of(e).expect("checked");
        let unity = 1u32 << f.decay_bits;
        let du = unity - 1;
        let dv = ((unity as f64) * (1.0 - lif.decay as f64)).round() as u32;
        let scale = ((p + 6 + e) as f64).exp2();
        let mut bias_rel = 0.0f64;
        let bias: Vec<i64> = pop
            .bias
            .iter()
            .map(|&b| {
                let c = round_half_away(b as f64 * scale);
                let x = (0..=f.bias_exponent_max)
                    .find(|&x| (c >> x).abs() <= bmant_max)
                    .expect("bias_fits checked");
                let m = round_half_away(c as f64 / (x as f64).exp2());
                let eff = m << x;
                if b != 0.0 {
                    bias_rel =
                        bias_rel.max(((eff as f64 / scale) - b as f64).abs() / b.abs() as f64);
                }
                eff
            })
            .collect();
        let shift = 6 + e;
        let (scale_p, unscale_p) = (pow2(p), pow2(-p));
        let mut st = RoundingStats::default();
        let mut worst = 0i64;
        let rounding = Rounding {
            scale: scale_p,
            unscale: unscale_p,
            step: if opts.lava_truncation { 1 } else { step as i32 },
            weight_bits: wb,
        };
        for &j in &incoming {
            let pr = &g.projs[j];
            let mut mants = vec![0i16; pr.weight.len()];
            rounding.apply(&pr.weight, &mut mants, &mut st);
            // Worst case: every presynaptic input of one postsynaptic channel active.
            let mut per_co = vec![0i64; pr.c_out];
            for row in mants.chunks(pr.c_out.max(1)) {
                for (s, &m) in per_co.iter_mut().zip(row) {
                    *s += (QuantProj::current(m, shift) as i64).abs();
                }
            }
            worst += per_co.into_iter().max().unwrap_or(0);
            projs[j] = Some(QuantProj {
                mantissa: mants,
                shift,
            });
        }
        let lif_fixed = FixedLif::new(f, du, dv, vth);
        layers.push(LayerQuant {
            layer: pop.name.clone(),
            rule,
            scale_log2: p,
            weight_exp: e,
            vth_mant: vth,
            du,
            dv,
            weights: st.n,
            clipped: st.clipped,
            became_zero: st.zero,
            max_abs_error: st.emax,
            mean_abs_error: if st.n > 0 { st.esum / st.n as f64 } else { 0.0 },
            bias_max_rel_error: bias_rel,
            worst_case_current: worst,
            current_may_wrap: worst > (1i64 << (f.current_bits - 1)) - 1,
        });
        pops[pi] = Some(QuantPop {
            lif: lif_fixed,
            bias,
            scale_log2: p,
            weight_exp: e,
            current_per_unit: scale,
        });
    }
    Ok(Quantized {
        pops,
        projs,
        layers,
    })
}

#[cfg(test)]
mod tests {
    use super::{pow2, round_half_away};

    /// The fast rounding equals `f64::round` (then `as i64`) on halves,
    /// neighbours of halves, negatives, the 2^52 edge, huge values and
    /// non-finite ones.
    #[test]
    fn round_half_away_equals_round() {
        use rand::{Rng, SeedableRng};
        let mut xs = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            0.49999999999999994,
            -0.49999999999999994,
            4503599627370495.5,
            -4503599627370495.5,
            4503599627370496.0,
            9007199254740993.0,
            1e300,
            -1e300,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NAN,
            f64::MIN_POSITIVE,
        ];
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for _ in 0..100_000 {
            let k: i64 = rng.gen_range(-1 << 40..1 << 40);
            let half = k as f64 + 0.5;
            xs.extend([half, half.next_up(), half.next_down()]);
            xs.push(rng.gen_range(-1e6..1e6));
            xs.push(rng.gen_range(-300.0f64..300.0) * pow2(rng.gen_range(-60..60)));
        }
        for x in xs {
            assert_eq!(round_half_away(x), x.round() as i64, "{x:e}");
        }
    }

    /// The lane-wise rounding equals the per-weight rule (`round_half_away`
    /// on i64, `truncate_weight`) on weights at and beside the grid's
    /// halves, huge and tiny ones, for every weight width, and the current
    /// of a mantissa the per-weight shift, for every shift.
    #[test]
    fn rounding_equals_the_per_weight_rule() {
        use super::{mantissa, Rounding, RoundingStats};
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for case in 0..400 {
            let p = rng.gen_range(-4..16);
            let wb = rng.gen_range(1..=9u32);
            let lava = case % 2 == 0;
            let shift = rng.gen_range(-10..=22);
            let step = 1i64 << (8 - wb as i64 + 1).max(0);
            let mut w: Vec<f32> = vec![0.0, -0.0, f32::MAX, f32::MIN, 1e-30, -1e-30];
            for _ in 0..3000 {
                let k = rng.gen_range(-600i64..600);
                let half = ((k as f64 + 0.5) * step as f64 * pow2(-p)) as f32;
                w.extend([half, half.next_up(), half.next_down()]);
                w.push(rng.gen_range(-1.0f32..1.0) * pow2(rng.gen_range(-12..12)) as f32);
            }
            let r = Rounding {
                scale: pow2(p),
                unscale: pow2(-p),
                step: if lava { 1 } else { step as i32 },
                weight_bits: wb,
            };
            let mut m = vec![0i16; w.len()];
            let mut st = RoundingStats {
                esum: 0.25,
                ..RoundingStats::default()
            };
            r.apply(&w, &mut m, &mut st);
            let mut want = RoundingStats {
                esum: 0.25,
                ..RoundingStats::default()
            };
            for (i, &x) in w.iter().enumerate() {
                let (raw, mm) = mantissa(x, pow2(p), step, lava, wb);
                let cur = if shift >= 0 {
                    mm << shift
                } else {
                    mm >> -shift
                } as i32;
                assert_eq!(
                    (m[i] as i64, super::QuantProj::current(m[i], shift)),
                    (mm, cur),
                    "{x:e} p {p} wb {wb} lava {lava}"
                );
                let e = (x as f64 - mm as f64 * pow2(-p)).abs();
                want.n += 1;
                want.clipped += u64::from(!(-256..=255).contains(&raw));
                want.zero += u64::from(x != 0.0 && mm == 0);
                want.emax = want.emax.max(e);
                want.esum += e;
            }
            assert_eq!(st, want, "p {p} wb {wb} lava {lava}");
        }
    }

    #[test]
    fn pow2_is_exp2() {
        for p in -1100..=1100 {
            assert_eq!(pow2(p).to_bits(), (p as f64).exp2().to_bits(), "2^{p}");
        }
    }
}
