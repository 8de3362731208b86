//! The accumulation's weight rows added four presynaptic channels at a
//! time with AVX-512 VNNI (`vpdpbusd`: unsigned bytes times signed bytes,
//! four products summed into each i32 lane).
//!
//! Contract: `Quads::new` keeps a projection's stored weights as signed
//! 8-bit mantissas with one shift (the quantised weights are `m << (6 +
//! exp)`; with 8-bit weights `m` is even, so `m / 2` fits a byte), laid out
//! per kernel offset as `[channel quad][c_out][4]`, the four channels of a
//! quad interleaved per output channel (missing channels of the last quad
//! are zero). `SiteQuads` lists, per spiking site, its spiking channels as
//! (quad, four 0/1 bytes), skipping quads without a spike. `add` adds, for
//! every such quad, the spike bytes dotted with the four weight rows, summed
//! in i32 lanes, shifted once and added to the currents. Integer addition
//! wraps and is associative, so the currents equal the rows added one by
//! one (`fixed_delivery`'s i16/i32 path, the fallback and the reference of
//! the unit test below). `available` says whether the CPU has the
//! instructions; without them the run takes the fallback.

use super::sim::SpikeList;

/// A projection's weights as byte mantissas, four input channels interleaved.
pub(super) struct Quads {
    /// `[kernel offset][quad][c_out][4]`.
    w: Vec<i8>,
    pub shift: u32,
    quads: usize,
    c_out: usize,
}

impl Quads {
    /// From `m` (`[kernel offset][c_in][c_out]` mantissas whose current is
    /// `m << shift`); `None` when some mantissa does not fit a signed byte,
    /// after moving every common factor of two into the shift.
    pub fn new(m: &[i16], shift: u32, c_in: usize, c_out: usize) -> Option<Quads> {
        let tz = m
            .iter()
            .filter(|&&x| x != 0)
            .map(|x| x.trailing_zeros())
            .min()
            .unwrap_or(0);
        let quads = c_in.div_ceil(4);
        let offsets = m.len() / (c_in * c_out);
        let mut w = vec![0i8; offsets * quads * c_out * 4];
        for k in 0..offsets {
            for ci in 0..c_in {
                for co in 0..c_out {
                    let x = m[(k * c_in + ci) * c_out + co] >> tz;
                    w[((k * quads + ci / 4) * c_out + co) * 4 + ci % 4] = i8::try_from(x).ok()?;
                }
            }
        }
        Some(Quads {
            w,
            shift: shift + tz,
            quads,
            c_out,
        })
    }

    /// The weights of kernel offset `k`.
    #[inline(always)]
    pub fn offset(&self, k: usize) -> &[i8] {
        let n = self.quads * self.c_out * 4;
        &self.w[k * n..(k + 1) * n]
    }
}

/// The spiking channels of every spiking site of a `SpikeList`, as (quad,
/// spike bytes): byte `i` of the word is 1 when channel `4 quad + i` spiked.
pub(super) struct SiteQuads {
    ptr: Vec<u32>,
    q: Vec<(u32, u32)>,
}

impl SiteQuads {
    pub fn new(sp: &SpikeList) -> SiteQuads {
        let mut ptr = Vec::with_capacity(sp.sites.len() + 1);
        let mut q: Vec<(u32, u32)> = Vec::with_capacity(sp.chans.len());
        ptr.push(0);
        for i in 0..sp.sites.len() {
            let start = q.len();
            for &ci in &sp.chans[sp.ptr[i] as usize..sp.ptr[i + 1] as usize] {
                let bit = 1u32 << (8 * (ci % 4));
                match q[start..].last_mut() {
                    Some(e) if e.0 == ci / 4 => e.1 |= bit,
                    _ => q.push((ci / 4, bit)),
                }
            }
            ptr.push(q.len() as u32);
        }
        SiteQuads { ptr, q }
    }

    /// The quads of the `t`-th spiking site.
    #[inline(always)]
    pub fn of(&self, t: usize) -> &[(u32, u32)] {
        &self.q[self.ptr[t] as usize..self.ptr[t + 1] as usize]
    }

    /// Quads with at least one spike, over all sites.
    pub fn len(&self) -> usize {
        self.q.len()
    }
}

/// Whether this CPU runs `add`.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vnni")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Adds the rows of `quads` from `wk` (one kernel offset of a `Quads` with
/// `acc.len()` output channels), shifted by `shift`, to `acc`.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512 VNNI (`available`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
pub(super) unsafe fn add(acc: &mut [i32], wk: &[i8], quads: &[(u32, u32)], shift: u32) {
    use std::arch::x86_64::*;
    let c = acc.len();
    debug_assert!(quads.iter().all(|q| (q.0 as usize + 1) * c * 4 <= wk.len()));
    let sh = _mm_cvtsi32_si128(shift as i32);
    let (a, w) = (acc.as_mut_ptr(), wk.as_ptr());
    let mut lo = 0;
    // Four registers (64 lanes) per pass over the quads, then one at a time.
    while lo + 64 <= c {
        let mut r = [_mm512_setzero_si512(); 4];
        for &(g, bits) in quads {
            let s = _mm512_set1_epi32(bits as i32);
            // SAFETY: quad g's rows for lanes lo..lo + 64 lie inside wk.
            let p = unsafe { w.add((g as usize * c + lo) * 4) };
            for (j, r) in r.iter_mut().enumerate() {
                let x = unsafe { _mm512_loadu_si512(p.add(64 * j).cast()) };
                *r = _mm512_dpbusd_epi32(*r, s, x);
            }
        }
        for (j, r) in r.iter().enumerate() {
            // SAFETY: lanes lo + 16 j .. lo + 16 (j + 1) lie inside acc.
            unsafe {
                let q = a.add(lo + 16 * j);
                let sum = _mm512_add_epi32(_mm512_loadu_si512(q.cast()), _mm512_sll_epi32(*r, sh));
                _mm512_storeu_si512(q.cast(), sum);
            }
        }
        lo += 64;
    }
    while lo < c {
        let n = (c - lo).min(16);
        let m: __mmask16 = if n == 16 { !0 } else { (1u16 << n) - 1 };
        let mut r = _mm512_setzero_si512();
        for &(g, bits) in quads {
            let s = _mm512_set1_epi32(bits as i32);
            // SAFETY: the masked lanes of quad g's rows lie inside wk.
            let x = unsafe { _mm512_maskz_loadu_epi32(m, w.add((g as usize * c + lo) * 4).cast()) };
            r = _mm512_dpbusd_epi32(r, s, x);
        }
        // SAFETY: the masked lanes lo .. lo + n lie inside acc.
        unsafe {
            let q = a.add(lo);
            let sum = _mm512_add_epi32(_mm512_maskz_loadu_epi32(m, q), _mm512_sll_epi32(r, sh));
            _mm512_mask_storeu_epi32(q, m, sum);
        }
        lo += n;
    }
}

/// Without x86 there is no VNNI; `available` is false and this is never called.
#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn add(_: &mut [i32], _: &[i8], _: &[(u32, u32)], _: u32) {
    unreachable!("dot4::add without x86")
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Random byte mantissas and spike sets: the VNNI sum equals the rows
    /// added one by one, for channel counts with and without a partial
    /// quad or a partial 16-lane tail, and currents near the i32 limits
    /// (wrapping).
    #[test]
    fn quads_equal_rows_added_one_by_one() {
        if !available() {
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        for &(c_in, c_out) in &[(1, 1), (3, 5), (8, 16), (13, 64), (64, 80), (130, 128)] {
            let m: Vec<i16> = (0..2 * c_in * c_out)
                .map(|_| 2 * rng.gen_range(-128i16..128))
                .collect();
            let q = Quads::new(&m, 7, c_in, c_out).expect("even mantissas fit bytes");
            assert_eq!(q.shift, 8);
            for trial in 0..20 {
                let k = trial % 2;
                let chans: Vec<u32> = (0..c_in as u32).filter(|_| rng.gen_range(0..3) == 0).collect();
                let sp = SpikeList::new(chans.iter().map(|&ci| crate::engine::pack(5, ci as usize)).collect());
                let quads = SiteQuads::new(&sp);
                let mut want: Vec<i32> = (0..c_out)
                    .map(|i| if i % 2 == 0 { i32::MAX - 3 } else { i32::MIN + 2 } - i as i32)
                    .collect();
                let mut got = want.clone();
                for &ci in &chans {
                    for (co, a) in want.iter_mut().enumerate() {
                        let x = m[(k * c_in + ci as usize) * c_out + co] as i32;
                        *a = a.wrapping_add(x << 7);
                    }
                }
                let of = if sp.sites.is_empty() { &[][..] } else { quads.of(0) };
                // SAFETY: available() was checked above.
                unsafe { add(&mut got, q.offset(k), of, q.shift) };
                assert_eq!(got, want, "c_in {c_in}, c_out {c_out}, spikes {chans:?}");
            }
        }
        // A mantissa that needs 9 bits is refused.
        assert!(Quads::new(&[255, 2], 0, 1, 2).is_none());
        assert_eq!(Quads::new(&[-256, 2], 0, 1, 2).map(|q| q.shift), Some(1));
    }
}
