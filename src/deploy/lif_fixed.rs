//! Lava's bit-accurate Loihi LIF neuron (`PyLifModelBitAcc`) and the weight
//! truncation of its bit-accurate Dense (`PyDenseModelBitAcc`).
//!
//! Contract, per step, all integers:
//!
//! ```text
//! decay(x, d) = sign(x) * ((|x| * (2^decay_bits - d)) >> decay_bits)   (truncates toward zero)
//! u = wrap_current(decay(u, du + 1) + a_in)        du = 2^decay_bits - 1 clears u
//! v = saturate_voltage(decay(v, dv) + u + bias)    bias = bias_mant << bias_exp
//! spike = v > vth << threshold_shift;  if spike { v = 0 }   (hard reset, u kept)
//! ```
//!
//! `a_in` is already in current units: the sum of the stored weights of the
//! synapses that received a spike, each stored weight `m << (6 + weight_exp)`
//! (see `quant`). Lava adds one to du (its `ds_offset`) and nothing to dv.
//! The current wraps in `current_bits` two's complement; the voltage
//! saturates at `+-(2^(voltage_bits - 1) - 1)`.
//!
//! The event-driven state keeps two i32 per neuron in a *folded* form
//! (`step_folded`): `x`, the pending current `decay(u, du + 1)` to which
//! each delivery adds its weights (wrapping, as `a_in` wraps), and the
//! *tagged* voltage `2 v + [u != 0]` (`tag`), whose low bit keeps what the
//! update count needs of u. The folded step equals the step above bit for
//! bit, flags included: `a_in` is only ever added to `decay(u)`, integer
//! addition wraps and is associative, and the current's wrap flag loses
//! nothing, since an i32 overflow of `decay(u) + a_in` leaves the sum
//! outside every current of at most 31 bits (`lanes_equal_the_scalar_step`).
//!
//! `Lanes` is the folded step over a site's channels in i32 lanes (for
//! SIMD), valid when every intermediate fits in 32 bits; `FixedLif::lanes`
//! says when. It writes per-lane flags (`SPIKED`, `WRAPPED`, `SATURATED`,
//! `NONZERO`) that `step_flags` also writes from the scalar step, which
//! stays the reference.

use super::hw::Formats;

/// The fixed-point parameters of one population (one profile).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct FixedLif {
    pub du: u32,
    pub dv: u32,
    pub vth_mant: i64,
    pub threshold_shift: u32,
    pub decay_bits: u32,
    pub current_bits: u32,
    pub voltage_bits: u32,
}

/// One neuron's state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct State {
    pub u: i32,
    pub v: i32,
}

/// The tagged voltage `2 v + [u != 0]` of the folded state (exact for
/// voltages of at most 31 bits).
#[inline(always)]
pub fn tag(v: i32, u_nonzero: bool) -> i32 {
    (v << 1) | u_nonzero as i32
}

/// The voltage of a tagged voltage.
#[inline(always)]
pub fn untag(e: i32) -> i32 {
    e >> 1
}

/// What one update saw (for the counters and overflow reports).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Outcome {
    pub spiked: bool,
    pub wrapped: bool,
    pub saturated: bool,
}

impl FixedLif {
    pub fn new(f: &Formats, du: u32, dv: u32, vth_mant: i64) -> Self {
        FixedLif {
            du,
            dv,
            vth_mant,
            threshold_shift: f.threshold_shift,
            decay_bits: f.decay_bits,
            current_bits: f.current_bits,
            voltage_bits: f.voltage_bits,
        }
    }

    /// The compare value `vth << threshold_shift`.
    #[inline(always)]
    pub fn threshold(&self) -> i64 {
        self.vth_mant << self.threshold_shift
    }

    /// `sign(x) * ((|x| * (2^bits - d)) >> bits)`, with `d` clamped to 2^bits.
    #[inline(always)]
    pub fn decay(&self, x: i64, d: u32) -> i64 {
        let unity = 1i64 << self.decay_bits;
        let keep = (unity - (d as i64).min(unity)).max(0);
        let m = (x.abs() * keep) >> self.decay_bits;
        if x < 0 {
            -m
        } else {
            m
        }
    }

    /// Two's-complement wrap to `current_bits`.
    #[inline(always)]
    pub fn wrap(&self, x: i64) -> (i64, bool) {
        // Sign-extend the low `current_bits` bits: x mod 2^bits in [-2^(bits-1), 2^(bits-1)).
        let sh = 64 - self.current_bits;
        let w = (x << sh) >> sh;
        (w, w != x)
    }

    /// One step of one neuron with input `a_in` and effective bias `bias`.
    #[inline(always)]
    pub fn step(&self, s: &mut State, a_in: i64, bias: i64) -> Outcome {
        let (u, wrapped) = self.wrap(self.decay(s.u as i64, self.du + 1) + a_in);
        let lim = (1i64 << (self.voltage_bits - 1)) - 1;
        let raw = self.decay(s.v as i64, self.dv) + u + bias;
        let v = raw.clamp(-lim, lim);
        let spiked = v > self.threshold();
        s.u = u as i32;
        s.v = if spiked { 0 } else { v as i32 };
        Outcome {
            spiked,
            wrapped,
            saturated: v != raw,
        }
    }
}

/// Lane flag: the step's v exceeded the threshold.
pub const SPIKED: u8 = 1;
/// Lane flag: the current wrapped.
pub const WRAPPED: u8 = 2;
/// Lane flag: the voltage saturated.
pub const SATURATED: u8 = 4;
/// Lane flag: v, u, the input current or the bias was non-zero before the
/// step (the neuron counts as updated; a neuron without it is unchanged by
/// the step unless the threshold is negative, so callers mask `SPIKED` with
/// their final activity).
pub const NONZERO: u8 = 8;

/// The flags of one lane.
#[inline(always)]
fn lane_flags(spiked: bool, wrapped: bool, saturated: bool, nonzero: bool) -> u8 {
    (spiked as u8 * SPIKED)
        | (wrapped as u8 * WRAPPED)
        | (saturated as u8 * SATURATED)
        | (nonzero as u8 * NONZERO)
}

/// The step of `FixedLif` in i32 lanes.
#[derive(Debug, Clone, Copy)]
pub struct Lanes {
    du_keep: i32,
    dv_keep: i32,
    decay_bits: u32,
    wrap_shift: u32,
    lim: i32,
    threshold: i32,
}

impl FixedLif {
    /// The i32 form of `step` for biases of magnitude at most `max_bias`,
    /// when it is exact: decay products split in two stay below 2^31 with
    /// at most 15 decay bits, and `decay(v) + u + bias` stays below 2^31
    /// with current and voltage of at most 29 bits and biases below 2^29.
    pub fn lanes(&self, max_bias: i64) -> Option<Lanes> {
        if self.decay_bits > 15
            || !(1..=29).contains(&self.current_bits)
            || !(2..=29).contains(&self.voltage_bits)
            || max_bias >= 1 << 29
        {
            return None;
        }
        let unity = 1i64 << self.decay_bits;
        let keep = |d: i64| (unity - d.min(unity)).max(0) as i32;
        let thr = (self.vth_mant as i128) << self.threshold_shift;
        Some(Lanes {
            du_keep: keep(self.du as i64 + 1),
            dv_keep: keep(self.dv as i64),
            decay_bits: self.decay_bits,
            wrap_shift: 32 - self.current_bits,
            lim: (1i32 << (self.voltage_bits - 1)) - 1,
            // Every reachable v is within +-lim, so a threshold beyond i32 compares the same clamped.
            threshold: thr.clamp(i32::MIN as i128, i32::MAX as i128) as i32,
        })
    }

    /// The pending current `decay(u, du + 1)` that the next step's input
    /// is added to (the folded state's `x` after a step that left `u`).
    #[inline(always)]
    pub fn carry(&self, u: i32) -> i32 {
        self.decay(u as i64, self.du + 1) as i32
    }

    /// `step` on every lane of the folded state (`x` the pending current
    /// with its input added, `e` the tagged voltage), writing the lane
    /// flags: the scalar path for formats or biases that `lanes` refuses,
    /// bit for bit `step_flags` (the module's contract).
    pub fn step_folded(&self, x: &mut [i32], e: &mut [i32], bias: &[i64], flags: &mut [u8]) {
        let lim = (1i64 << (self.voltage_bits - 1)) - 1;
        for i in 0..x.len() {
            let (x0, e0) = (x[i], e[i]);
            let v0 = untag(e0);
            let (w, wrapped) = self.wrap(x0 as i64);
            let raw = self.decay(v0 as i64, self.dv) + w + bias[i];
            let v = raw.clamp(-lim, lim);
            let spiked = v > self.threshold();
            e[i] = tag(if spiked { 0 } else { v as i32 }, w != 0);
            x[i] = self.carry(w as i32);
            let nz = (e0 & 1) != 0 || x0 != 0 || v0 != 0 || bias[i] != 0;
            flags[i] = lane_flags(spiked, wrapped, v != raw, nz);
        }
    }

    /// `step` on every lane, writing the lane flags: the reference of the
    /// folded steps. `a` is taken (left zero).
    #[cfg(test)]
    pub fn step_flags(
        &self,
        u: &mut [i32],
        v: &mut [i32],
        a: &mut [i32],
        bias: &[i64],
        flags: &mut [u8],
    ) {
        for i in 0..u.len() {
            let ai = std::mem::take(&mut a[i]);
            let mut s = State { u: u[i], v: v[i] };
            let nz = s.u != 0 || s.v != 0 || ai != 0 || bias[i] != 0;
            let o = self.step(&mut s, ai as i64, bias[i]);
            (u[i], v[i]) = (s.u, s.v);
            flags[i] = lane_flags(o.spiked, o.wrapped, o.saturated, nz);
        }
    }
}

/// How a decay scales `|x|` (`Lanes::decay`): the general product, or a
/// shift when the kept fraction is a power of two (SpikingRTNH's du clears
/// u, keep 0, and its dv keeps a quarter), so that the lane loops are
/// compiled once per form with the form's few instructions.
trait Keep: Copy {
    fn scale(self, a: i32, bits: u32) -> i32;
}

/// `(|x| * keep) >> bits` without a 64-bit product: `|x| = h * 2^bits +
/// l` gives `h * keep + ((l * keep) >> bits)` exactly.
#[derive(Clone, Copy)]
struct Mul(i32);

impl Keep for Mul {
    #[inline(always)]
    fn scale(self, a: i32, bits: u32) -> i32 {
        let mask = (1i32 << bits) - 1;
        (a >> bits) * self.0 + (((a & mask) * self.0) >> bits)
    }
}

/// `keep = 2^(bits - s)` (or 0, as `s = 31`): then `(|x| * keep) >> bits`
/// is `|x| >> s` exactly, every reachable |x| being below 2^31.
#[derive(Clone, Copy)]
struct Shr(u32);

impl Keep for Shr {
    #[inline(always)]
    fn scale(self, a: i32, _bits: u32) -> i32 {
        a >> self.0
    }
}

/// The shift `s` with `keep = 2^(bits - s)`, 31 for `keep = 0`, if any.
fn keep_shift(keep: i32, bits: u32) -> Option<u32> {
    match keep {
        0 => Some(31),
        k if k > 0 && (k as u32).is_power_of_two() => Some(bits - k.trailing_zeros()),
        _ => None,
    }
}

impl Lanes {
    /// `sign(x) * ((|x| * keep) >> bits)`, `keep` in the form `k`.
    #[inline(always)]
    fn decay<K: Keep>(&self, x: i32, k: K) -> i32 {
        let m = k.scale(x.abs(), self.decay_bits);
        // The sign without a branch (a branch keeps the loop scalar): s is 0 or -1.
        let s = x >> 31;
        (m ^ s) - s
    }

    /// One step of every lane of the folded state (`x` the pending current
    /// with its input added, `e` the tagged voltage), as
    /// `FixedLif::step_folded`, bit for bit. Returns whether some lane's new
    /// u is non-zero.
    #[inline(always)]
    pub fn step(&self, x: &mut [i32], e: &mut [i32], bias: &[i32], flags: &mut [u8]) -> bool {
        let b = self.decay_bits;
        let (ku, kv) = (self.du_keep, self.dv_keep);
        match (keep_shift(ku, b), keep_shift(kv, b)) {
            (Some(su), Some(sv)) => self.step_in(Shr(su), Shr(sv), x, e, bias, flags),
            (Some(su), None) => self.step_in(Shr(su), Mul(kv), x, e, bias, flags),
            (None, Some(sv)) => self.step_in(Mul(ku), Shr(sv), x, e, bias, flags),
            (None, None) => self.step_in(Mul(ku), Mul(kv), x, e, bias, flags),
        }
    }

    /// `step` with the decays of u and v in the forms `ku` and `kv`.
    #[inline(always)]
    fn step_in<U: Keep, V: Keep>(
        &self,
        ku: U,
        kv: V,
        x: &mut [i32],
        e: &mut [i32],
        bias: &[i32],
        flags: &mut [u8],
    ) -> bool {
        let n = x.len();
        let (e, bias, flags) = (&mut e[..n], &bias[..n], &mut flags[..n]);
        let mut any_u = 0i32;
        for i in 0..n {
            let (x0, e0, b) = (x[i], e[i], bias[i]);
            let v0 = untag(e0);
            // This step's u: the pending current after the wrap.
            let w = (x0 << self.wrap_shift) >> self.wrap_shift;
            let raw = self.decay(v0, kv) + w + b;
            let vc = raw.clamp(-self.lim, self.lim);
            let spiked = vc > self.threshold;
            any_u |= (w != 0) as i32;
            e[i] = tag(if spiked { 0 } else { vc }, w != 0);
            x[i] = self.decay(w, ku);
            flags[i] = lane_flags(spiked, w != x0, vc != raw, ((e0 & 1) | x0 | v0 | b) != 0);
        }
        any_u != 0
    }

    /// Whether `decay_only` is exact: with a negative threshold a decaying
    /// voltage can cross it, and then the full step is needed.
    pub fn decays_quietly(&self) -> bool {
        self.threshold >= 0
    }

    /// `step` of lanes whose u, pending current and bias are all zero,
    /// when `decays_quietly`, fused with what the update reads of it (bit
    /// for bit: the voltages equal the step's, u and the pending current
    /// stay zero). Every stored v is at most the threshold (a voltage above
    /// it spiked and was reset), and a decay only moves v toward zero, so no
    /// lane spikes, wraps or saturates: v decays, and a lane counts as
    /// updated when its v was non-zero. Only the tagged voltages `e` (every
    /// tag zero) are read and written; no flags are. Per group of `size`
    /// lanes, the updated lanes go to `active`; the result is whether the
    /// new voltages equal `sv` (the shared trajectories').
    #[inline(always)]
    pub fn decay_only(&self, e: &mut [i32], sv: &[i32], size: usize, active: &mut [u32]) -> bool {
        match keep_shift(self.dv_keep, self.decay_bits) {
            Some(s) => self.decay_only_in(Shr(s), e, sv, size, active),
            None => self.decay_only_in(Mul(self.dv_keep), e, sv, size, active),
        }
    }

    /// `decay_only` with the decay of v in the form `kv`.
    #[inline(always)]
    fn decay_only_in<V: Keep>(
        &self,
        kv: V,
        e: &mut [i32],
        sv: &[i32],
        size: usize,
        active: &mut [u32],
    ) -> bool {
        let sv = &sv[..e.len()];
        debug_assert!(active.len() >= e.len().div_ceil(size));
        let mut diff = 0i32;
        for ((eg, sg), a) in e.chunks_mut(size).zip(sv.chunks(size)).zip(active) {
            let mut n = 0u32;
            for (e, &s) in eg.iter_mut().zip(sg) {
                let e0 = *e;
                debug_assert!(e0 & 1 == 0 && untag(e0) <= self.threshold && untag(e0) >= -self.lim);
                n += u32::from(e0 != 0);
                let e1 = tag(self.decay(untag(e0), kv), false);
                *e = e1;
                diff |= e1 ^ s;
            }
            *a = n;
        }
        diff == 0
    }
}

/// Lava's bit-accurate Dense weight handling: clip a mantissa to the
/// 8-bit-plus-sign range `[-256, 255]` (mixed sign) or `[0, 255]`, then drop
/// `8 - weight_bits + mixed_sign` low bits by an arithmetic shift (rounds
/// toward minus infinity: odd weights become the even one below).
pub fn truncate_weight(m: i64, weight_bits: u32, mixed_sign: bool) -> i64 {
    let c = if mixed_sign {
        m.clamp(-256, 255)
    } else {
        m.clamp(0, 255)
    };
    let drop = (8i64 - weight_bits as i64 + mixed_sign as i64).max(0) as u32;
    (c >> drop) << drop
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lif() -> FixedLif {
        FixedLif {
            du: 4095,
            dv: 3072,
            vth_mant: 128,
            threshold_shift: 6,
            decay_bits: 12,
            current_bits: 24,
            voltage_bits: 24,
        }
    }

    #[test]
    fn decay_truncates_toward_zero() {
        let l = lif();
        assert_eq!(l.decay(7, 3072), 1); // 7 * 1024 / 4096 = 1.75
        assert_eq!(l.decay(-7, 3072), -1);
        assert_eq!(l.decay(123, 4096), 0);
        assert_eq!(l.decay(123, 0), 123);
    }

    #[test]
    fn current_wraps_voltage_saturates() {
        let l = lif();
        assert_eq!(l.wrap((1 << 23) + 5), (-(1 << 23) + 5, true));
        assert_eq!(l.wrap(-(1 << 23) - 1), ((1 << 23) - 1, true));
        let mut s = State::default();
        // a_in of 2^23 - 1 fits the current; v saturates at 2^23 - 1 and spikes.
        let o = l.step(&mut s, (1 << 23) - 1, 1 << 22);
        assert!(o.spiked && o.saturated && !o.wrapped);
        assert_eq!(s.v, 0);
        let o = l.step(&mut s, -(1 << 23) + 1, -(1 << 22));
        assert!(!o.spiked && o.saturated);
        assert_eq!(s.v, -(1 << 23) + 1);
    }

    #[test]
    fn spike_is_strictly_above_threshold() {
        let l = lif();
        let mut s = State::default();
        assert!(!l.step(&mut s, 128 << 6, 0).spiked);
        assert_eq!(s.v, 128 << 6);
        // decay keeps a quarter (2048) plus 6144 = 8192: still not above.
        assert!(!l.step(&mut s, 6144, 0).spiked);
        assert!(l.step(&mut s, 6145, 0).spiked);
        assert_eq!(s.v, 0);
    }

    #[test]
    fn weight_truncation_is_lavas() {
        assert_eq!(truncate_weight(-87, 8, true), -88);
        assert_eq!(truncate_weight(109, 8, true), 108);
        assert_eq!(truncate_weight(-126, 8, true), -126);
        assert_eq!(truncate_weight(300, 8, true), 254);
        assert_eq!(truncate_weight(-300, 8, true), -256);
        assert_eq!(truncate_weight(7, 6, true), 0);
        assert_eq!(truncate_weight(-3, 8, false), 0);
    }

    /// The folded state of (u, v) with input `a`: (x, e).
    fn fold(l: &FixedLif, u: &[i32], v: &[i32], a: &[i32]) -> (Vec<i32>, Vec<i32>) {
        let x = u
            .iter()
            .zip(a)
            .map(|(&u, &a)| l.carry(u).wrapping_add(a))
            .collect();
        let e = u.iter().zip(v).map(|(&u, &v)| tag(v, u != 0)).collect();
        (x, e)
    }

    /// The folded steps, the i32 lanes and the scalar `step_folded`, equal
    /// the scalar step lane for lane (state, flags), over random states at
    /// the edges of the formats (inputs over the whole i32 range, so the
    /// current's sum overflows i32), several decays and thresholds (a
    /// negative one included), the lanes through the SIMD dispatch; and
    /// `step_folded` also at 31-bit formats with biases beyond the lanes.
    #[test]
    fn lanes_equal_the_scalar_step() {
        use rand::{Rng, SeedableRng};
        struct Both<'a>(
            &'a Lanes,
            &'a mut [i32],
            &'a mut [i32],
            &'a [i32],
            &'a mut [u8],
        );
        impl crate::deploy::simd::Kernel for Both<'_> {
            type Output = bool;
            #[inline(always)]
            fn run(self) -> bool {
                self.0.step(self.1, self.2, self.3, self.4)
            }
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let edge = |r: &mut rand_chacha::ChaCha8Rng, m: i64| match r.gen_range(0..4) {
            0 => 0,
            1 => m,
            2 => -m,
            _ => r.gen_range(-m..=m),
        };
        for (du, dv, vth, bits) in [
            (4095, 3072, 128, 24),
            (1000, 0, 3, 24),
            (0, 4095, -2, 24),
            (4096, 17, 1 << 20, 24),
            (0, 100, 1 << 22, 31),
            (2048, 3072, -5, 31),
        ] {
            let l = FixedLif {
                du,
                dv,
                vth_mant: vth,
                current_bits: bits,
                voltage_bits: bits,
                ..lif()
            };
            let max_bias = if bits == 24 { 1i64 << 28 } else { 1 << 40 };
            let lanes = l.lanes(max_bias);
            assert_eq!(lanes.is_some(), bits == 24);
            for _ in 0..200 {
                let n = rng.gen_range(1..80);
                let lim = (1i64 << (bits - 1)) - 1;
                let u: Vec<i32> = (0..n).map(|_| edge(&mut rng, lim + 1) as i32).collect();
                let v: Vec<i32> = (0..n).map(|_| edge(&mut rng, lim) as i32).collect();
                let a: Vec<i32> = (0..n)
                    .map(|_| edge(&mut rng, i32::MAX as i64) as i32)
                    .collect();
                let b: Vec<i64> = (0..n).map(|_| edge(&mut rng, max_bias)).collect();
                let (mut u1, mut v1, mut a1, mut f1) =
                    (u.clone(), v.clone(), a.clone(), vec![0u8; n]);
                l.step_flags(&mut u1, &mut v1, &mut a1, &b, &mut f1);
                assert!(a1.iter().all(|&x| x == 0));
                let want = fold(&l, &u1, &v1, &vec![0; n]);
                let (mut x2, mut e2) = fold(&l, &u, &v, &a);
                let mut f2 = vec![0u8; n];
                l.step_folded(&mut x2, &mut e2, &b, &mut f2);
                let at = format!("du {du} dv {dv} vth {vth} bits {bits}");
                assert_eq!((&x2, &e2, &f2), (&want.0, &want.1, &f1), "scalar, {at}");
                if let Some(k) = lanes {
                    let b32: Vec<i32> = b.iter().map(|&x| x as i32).collect();
                    let (mut x3, mut e3) = fold(&l, &u, &v, &a);
                    let mut f3 = vec![0u8; n];
                    let any_u =
                        crate::deploy::simd::dispatch(Both(&k, &mut x3, &mut e3, &b32, &mut f3));
                    assert_eq!((&x3, &e3, &f3), (&want.0, &want.1, &f1), "lanes, {at}");
                    assert_eq!(any_u, u1.iter().any(|&x| x != 0), "{at}");
                }
            }
        }
        assert!(lif().lanes(1 << 29).is_none());
    }

    /// `decay_only` equals the full lane step with u, pending current and bias zero
    /// (its voltages, its per-group updated lanes, and whether they match
    /// the shared voltages), on every stored voltage (from -lim up to the threshold, edges
    /// included), for several decays and non-negative thresholds; a
    /// negative threshold does not allow it.
    #[test]
    fn decay_only_equals_the_step_without_current() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for (dv, vth) in [(3072, 128), (0, 3), (4095, 0), (17, 1 << 16), (2048, 1)] {
            let l = FixedLif {
                dv,
                vth_mant: vth,
                ..lif()
            };
            let k = l.lanes(0).expect("24-bit formats fit i32 lanes");
            assert!(k.decays_quietly());
            let (lim, thr) = ((1i32 << 23) - 1, (vth << 6) as i32);
            for _ in 0..200 {
                let n = rng.gen_range(1..80);
                let v: Vec<i32> = (0..n)
                    .map(|_| match rng.gen_range(0..5) {
                        0 => 0,
                        1 => thr,
                        2 => -lim,
                        3 => rng.gen_range(-8..=8.min(thr)),
                        _ => rng.gen_range(-lim..=thr),
                    })
                    .collect();
                let zeros = vec![0i32; n];
                let e: Vec<i32> = v.iter().map(|&v| tag(v, false)).collect();
                let (mut x1, mut e1, mut f1) = (zeros.clone(), e.clone(), vec![0u8; n]);
                assert!(!k.step(&mut x1, &mut e1, &zeros, &mut f1));
                assert!(f1.iter().all(|&f| f & !NONZERO == 0), "dv {dv} vth {vth}");
                let size = rng.gen_range(1..=n);
                let want: Vec<u32> = f1
                    .chunks(size)
                    .map(|g| g.iter().filter(|&&f| f & NONZERO != 0).count() as u32)
                    .collect();
                // The shared voltages: the step's own, or off by one in one lane.
                let mut sv = e1.clone();
                let off = rng.gen_bool(0.5).then(|| rng.gen_range(0..n));
                if let Some(i) = off {
                    sv[i] = sv[i].wrapping_add(2);
                }
                let (mut e2, mut a2) = (e.clone(), vec![u32::MAX; n]);
                let same = k.decay_only(&mut e2, &sv, size, &mut a2);
                assert_eq!(e1, e2, "dv {dv} vth {vth}");
                assert_eq!(
                    &a2[..want.len()],
                    &want[..],
                    "dv {dv} vth {vth} size {size}"
                );
                assert_eq!(same, off.is_none(), "dv {dv} vth {vth}");
                assert!(x1.iter().all(|&x| x == 0));
            }
        }
        let negative = FixedLif {
            vth_mant: -2,
            ..lif()
        };
        assert!(!negative.lanes(0).expect("fits").decays_quietly());
        assert!(FixedLif {
            decay_bits: 16,
            ..lif()
        }
        .lanes(0)
        .is_none());
    }
}
