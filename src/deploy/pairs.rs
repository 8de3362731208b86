//! The accumulation's weight rows added two presynaptic channels at a time
//! with AVX2 and no VNNI (`vpmaddubsw`: unsigned bytes times signed bytes,
//! each adjacent pair of products summed into one i16 lane).
//!
//! Contract: `Pairs::new` keeps a projection's stored weights as signed
//! 8-bit mantissas with one shift (as `dot4::Quads` does, from
//! `fixed_delivery::narrow`'s mantissas), laid out per kernel offset as
//! `[channel pair][c_pad][2]`: the two channels of a pair interleaved per
//! output channel, `c_pad` being `c_out` rounded up to 16 (the padding and
//! the missing channel of a last odd pair are zero). `SitePairs` lists, per
//! spiking site, its spiking channels as (pair, two 0/1 bytes), skipping
//! pairs without a spike. `add` multiplies the spike bytes with every
//! pair's interleaved row (`vpmaddubsw`), sums the pair sums in i16 lanes
//! (`vpaddw`), and at most every 127 pairs widens them to i32, shifts them
//! once and adds them to the currents. Each pair sum is in [-256, 254] (two
//! products of a 0/1 byte and a byte in [-128, 127]), so 127 of them stay
//! inside [-32512, 32258] and the i16 lanes can neither saturate nor wrap
//! before a flush. The synaptic-op tally rides along in the same way,
//! with `dot4`'s tally rows (`[1, zeros of group 0, zeros of group 1,
//! ...]` per channel, each entry at most 127) interleaved in pairs and its
//! i16 sums widened into the block's i32 tally (`dot4::Tally`). Integer
//! addition wraps and is associative, so the currents equal the rows added
//! one by one (`fixed_delivery`'s i16/i32 path, the fallback and the
//! reference of the unit test below). `available` says whether the CPU has
//! AVX2; without it the run takes the fallback.

use super::dot4::{group_channels, interleave, Groups};
use super::sim::SpikeList;

/// Pairs summed in i16 lanes before they are widened into i32: each pair
/// sum has a magnitude of at most 256, and 127 * 256 = 32512 <= i16::MAX.
const FLUSH: usize = 127;

/// A projection's weights as byte mantissas, two input channels interleaved.
pub(super) struct Pairs {
    /// `[kernel offset][pair][c_pad][2]`.
    w: Vec<i8>,
    /// `[kernel offset][pair][tally lanes][2]`: the tally rows.
    t: Vec<i8>,
    pub shift: u32,
    pairs: usize,
    c_pad: usize,
    /// Tally lanes: 1 + channel groups, padded to 16.
    pub lanes: usize,
}

/// One kernel offset of a `Pairs`: its weight and tally rows.
#[derive(Clone, Copy)]
pub(super) struct Offset<'a> {
    w: &'a [i8],
    t: &'a [i8],
    /// Output lanes per pair in `w` (`c_pad`).
    c_pad: usize,
}

impl Pairs {
    /// From `m` (`[kernel offset][c_in][c_out]` mantissas whose current is
    /// `m << shift`), with the zero weights tallied per group `gr`; `None`
    /// when some mantissa does not fit a signed byte or some row has more
    /// than 127 zero weights in one group.
    pub fn new(m: &[i16], shift: u32, c_in: usize, c_out: usize, gr: Groups) -> Option<Pairs> {
        let pairs = c_in.div_ceil(2);
        let c_pad = c_out.next_multiple_of(16);
        let (w, t, lanes) = interleave(m, c_in, c_out, c_pad, 2, gr)?;
        Some(Pairs {
            w,
            t,
            shift,
            pairs,
            c_pad,
            lanes,
        })
    }

    /// The weights and tally rows of kernel offset `k`.
    #[inline(always)]
    pub fn offset(&self, k: usize) -> Offset<'_> {
        let (n, nt) = (self.pairs * self.c_pad * 2, self.pairs * self.lanes * 2);
        Offset {
            w: &self.w[k * n..(k + 1) * n],
            t: &self.t[k * nt..(k + 1) * nt],
            c_pad: self.c_pad,
        }
    }
}

/// The spiking channels of every spiking site of a `SpikeList`, as (pair,
/// spike bytes): byte `i` of the low 16 bits is 1 when channel
/// `2 pair + i` spiked. Each site's pairs ascend strictly (checked when
/// they are built), so a site's last pair is its largest.
#[derive(Debug, Clone)]
pub(super) struct SitePairs {
    ptr: Vec<u32>,
    p: Vec<(u32, u32)>,
}

/// The pairs of one spiking site, strictly ascending (`SitePairs::of`).
#[derive(Clone, Copy)]
pub(super) struct Site<'a>(&'a [(u32, u32)]);

impl Site<'_> {
    /// A site without spikes.
    #[cfg(test)]
    pub fn empty() -> Site<'static> {
        Site(&[])
    }
}

impl SitePairs {
    pub fn new(sp: &SpikeList, threads: usize) -> SitePairs {
        let (ptr, p) = group_channels(sp, 2, threads);
        SitePairs { ptr, p }
    }

    /// The pairs of the `t`-th spiking site.
    #[inline(always)]
    pub fn of(&self, t: usize) -> Site<'_> {
        Site(&self.p[self.ptr[t] as usize..self.ptr[t + 1] as usize])
    }
}

/// Whether this CPU runs `add`.
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Adds the rows of `site`'s pairs from `off` (one kernel offset of a
/// `Pairs` with at least `acc.len()` output channels), shifted by `shift`,
/// to `acc`, and their tally rows to the block's tally `tally`.
///
/// # Safety
/// The CPU must have AVX2 (`available`). The pairs' bounds are checked
/// here (a panic, not a wild read, if a caller breaks them): the site's
/// last pair, its largest, must have its weight and tally rows inside
/// `off`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn add(
    acc: &mut [i32],
    tally: &mut [i32],
    off: Offset<'_>,
    site: Site<'_>,
    shift: u32,
) {
    use std::arch::x86_64::*;
    let pairs = site.0;
    let c = acc.len();
    let cp = off.c_pad;
    let lanes = tally.len();
    // The pairs ascend, so the last one bounds them all: one compare per
    // call keeps the raw-pointer loads below in bounds in release builds
    // (a compare per pair cost a tenth of this function's time).
    assert!(c <= cp && lanes.is_multiple_of(16));
    if let Some(&(g, _)) = pairs.last() {
        let g = g as usize + 1;
        assert!(g * cp * 2 <= off.w.len() && g * lanes * 2 <= off.t.len());
    }
    let sh = _mm_cvtsi32_si128(shift as i32);
    let (a, w, tk, tp) = (
        acc.as_mut_ptr(),
        off.w.as_ptr(),
        off.t.as_ptr(),
        tally.as_mut_ptr(),
    );

    /// Widens the 16 i16 sums `r` of lanes `lo..lo + 16` (of which the
    /// first `n` exist), shifts them by `sh` and adds them to `a`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn flush(a: *mut i32, lo: usize, n: usize, r: __m256i, sh: __m128i) {
        let halves = [
            _mm256_cvtepi16_epi32(_mm256_castsi256_si128(r)),
            _mm256_cvtepi16_epi32(_mm256_extracti128_si256::<1>(r)),
        ];
        for (h, x) in halves.into_iter().enumerate() {
            let x = _mm256_sll_epi32(x, sh);
            let at = lo + 8 * h;
            if at + 8 <= lo + n {
                // SAFETY: lanes at .. at + 8 lie inside the caller's slice.
                unsafe {
                    let q = a.add(at);
                    let sum = _mm256_add_epi32(_mm256_loadu_si256(q.cast()), x);
                    _mm256_storeu_si256(q.cast(), sum);
                }
            } else {
                // The partial tail: only the first n lanes exist.
                let mut tmp = [0i32; 8];
                // SAFETY: tmp holds 8 i32.
                unsafe { _mm256_storeu_si256(tmp.as_mut_ptr().cast(), x) };
                for (i, &v) in tmp.iter().enumerate().take((lo + n).saturating_sub(at)) {
                    // SAFETY: at + i < lo + n, inside the caller's slice.
                    unsafe {
                        let q = a.add(at + i);
                        *q = (*q).wrapping_add(v);
                    }
                }
            }
        }
    }

    /// One pass over the pairs for the `16 R` lanes from `lo` (of which
    /// `c - lo` exist when fewer), and, with `TALLY`, the tally's first 16
    /// lanes in the same pass.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn pass<const R: usize, const TALLY: bool>(
        (a, tp): (*mut i32, *mut i32),
        (w, tk): (*const i8, *const i8),
        (c, cp, lanes): (usize, usize, usize),
        lo: usize,
        pairs: &[(u32, u32)],
        sh: __m128i,
    ) {
        for chunk in pairs.chunks(FLUSH) {
            let mut r = [_mm256_setzero_si256(); R];
            let mut t = _mm256_setzero_si256();
            for &(g, bits) in chunk {
                let s = _mm256_set1_epi16(bits as i16);
                // SAFETY (all loads): the bounds asserted in `add`: pair g's
                // rows for lanes lo .. lo + 16 R lie inside the padded
                // weights, its first 16 tally lanes inside the tally rows.
                let p = unsafe { w.add((g as usize * cp + lo) * 2) };
                for (j, r) in r.iter_mut().enumerate() {
                    let x = unsafe { _mm256_loadu_si256(p.add(32 * j).cast()) };
                    *r = _mm256_add_epi16(*r, _mm256_maddubs_epi16(s, x));
                }
                if TALLY {
                    let x = unsafe { _mm256_loadu_si256(tk.add(g as usize * lanes * 2).cast()) };
                    t = _mm256_add_epi16(t, _mm256_maddubs_epi16(s, x));
                }
            }
            for (j, &r) in r.iter().enumerate() {
                let at = lo + 16 * j;
                if at < c {
                    // SAFETY: lanes at .. min(at + 16, c) lie inside acc.
                    unsafe { flush(a, at, (c - at).min(16), r, sh) };
                }
            }
            if TALLY {
                // SAFETY: the tally has at least 16 lanes (a multiple of 16).
                unsafe { flush(tp, 0, 16, t, _mm_setzero_si128()) };
            }
        }
    }

    // A tally of one register rides along the first pass.
    let fused = lanes == 16;
    let mut first = true;
    let mut lo = 0;
    // Eight registers (128 lanes) per pass over the pairs, then four, then one.
    while lo < c {
        let left = cp - lo;
        let ptrs = ((a, tp), (w, tk));
        let dims = (c, cp, lanes);
        // SAFETY: lo + 16 R <= cp in every branch, and the bounds asserted above.
        unsafe {
            match (left >= 128, left >= 64, fused && first) {
                (true, _, true) => pass::<8, true>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
                (true, _, false) => pass::<8, false>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
                (false, true, true) => pass::<4, true>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
                (false, true, false) => pass::<4, false>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
                (false, false, true) => pass::<1, true>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
                (false, false, false) => pass::<1, false>(ptrs.0, ptrs.1, dims, lo, pairs, sh),
            }
        }
        lo += match (left >= 128, left >= 64) {
            (true, _) => 128,
            (false, true) => 64,
            _ => 16,
        };
        first = false;
    }
    if fused {
        return;
    }
    // The tally: whole registers (its lanes are a multiple of 16).
    for lo in (0..lanes).step_by(16) {
        for chunk in pairs.chunks(FLUSH) {
            let mut r = _mm256_setzero_si256();
            for &(g, bits) in chunk {
                // SAFETY: lanes lo .. lo + 16 lie inside pair g's tally row.
                let x = unsafe { _mm256_loadu_si256(tk.add((g as usize * lanes + lo) * 2).cast()) };
                r = _mm256_add_epi16(r, _mm256_maddubs_epi16(_mm256_set1_epi16(bits as i16), x));
            }
            // SAFETY: lanes lo .. lo + 16 lie inside tally.
            unsafe { flush(tp, lo, 16, r, _mm_setzero_si128()) };
        }
    }
}

/// Without x86 there is no AVX2; `available` is false and this is never called.
#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn add(_: &mut [i32], _: &mut [i32], _: Offset<'_>, _: Site<'_>, _: u32) {
    unreachable!("pairs::add without x86")
}

#[cfg(test)]
mod tests {
    use super::super::byte_rows_check::{check_against_rows, check_refusals};
    use super::*;

    /// Random byte mantissas (some zero, some at -128 and 127) and spike
    /// sets: the pair sums equal the rows added one by one, and the tally's
    /// ops the stored synapses counted one by one, for channel counts with
    /// and without a partial pair, a partial 16-lane tail, every pass width,
    /// a partial last group, tallies of one and of several registers, more
    /// than 127 pairs (a flush inside one site), and currents near the i32
    /// limits (wrapping).
    #[test]
    fn pairs_equal_rows_added_one_by_one() {
        if !available() {
            return;
        }
        // Input channels, output channels and group sizes of the cases.
        let cases = [
            (1, 1, 1),
            (3, 5, 2),
            (8, 16, 16),
            (13, 64, 5),
            (64, 80, 32),
            (130, 128, 4),
            (256, 256, 64),
            (300, 200, 8),
        ];
        let build = |m: &[i16], c_in, c_out, gr| {
            let p = Pairs::new(m, 7, c_in, c_out, gr).expect("byte mantissas");
            assert_eq!(p.shift, 7);
            p
        };
        check_against_rows(12, &cases, 24, build, |p, k, sp, got| {
            let sites = SitePairs::new(sp, 1);
            let of = if sp.sites.is_empty() {
                Site::empty()
            } else {
                sites.of(0)
            };
            let mut tally = vec![0i32; p.lanes];
            // SAFETY: available() was checked above.
            unsafe { add(got, &mut tally, p.offset(k), of, p.shift) };
            tally
        });
        check_refusals(|m, shift, c_in, c_out, gr| {
            Pairs::new(m, shift, c_in, c_out, gr).map(|p| p.shift)
        });
    }

    /// The worst case of the flush bound: 300 channels all spiking with
    /// every weight -128 (each pair sum -256), and with every weight 127,
    /// sum exactly, with no i16 saturation inside a site.
    #[test]
    fn pairs_at_the_flush_bound() {
        if !available() {
            return;
        }
        let (c_in, c_out) = (300, 48);
        let gr = Groups {
            groups: 3,
            size: 16,
        };
        for x in [-128i16, 127] {
            let m = vec![x; c_in * c_out];
            let p = Pairs::new(&m, 0, c_in, c_out, gr).expect("byte mantissas");
            let sp = SpikeList::new((0..c_in).map(|ci| crate::engine::pack(0, ci)).collect());
            let sites = SitePairs::new(&sp, 1);
            let mut got = vec![0i32; c_out];
            let mut tally = vec![0i32; p.lanes];
            // SAFETY: available() was checked above.
            unsafe { add(&mut got, &mut tally, p.offset(0), sites.of(0), 0) };
            assert_eq!(got, vec![x as i32 * c_in as i32; c_out]);
            assert_eq!(tally[0], c_in as i32);
            assert!(tally[1..].iter().all(|&t| t == 0));
        }
    }
}
