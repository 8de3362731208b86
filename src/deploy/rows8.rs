//! The accumulation's weight rows added one presynaptic channel at a time
//! with AVX2 and no VNNI: 32-byte loads of byte rows summed as i16 lanes
//! (`vpaddw`), beside their odd bytes (`vpsraw` by 8), over a site's
//! spiking channels, then split into even and odd lanes and widened into
//! the i32 currents.
//!
//! Contract: `Rows8::new` keeps a projection's stored weights as signed
//! 8-bit mantissas with one shift (as `dot4::Quads` does, from
//! `fixed_delivery::narrow`'s mantissas), laid out per kernel offset as
//! `[c_in][c_pad]`, `c_pad` being `c_out` rounded up to 32 (the padding
//! weights are zero). Within each 32-byte chunk of a row, byte `2j` holds
//! lane `j` plus 128 (as an unsigned byte) and byte `2j + 1` lane `16 + j`.
//! Beside them is one tally row per channel of `dot4`'s kind (`[1, zeros
//! of group 0, zeros of group 1, ...]`, each entry at most 127, padded to
//! 16 lanes; `dot4::Tally`, summed by sign extension). `add` reads the
//! site's spiking channels straight from the `SpikeList` (no regrouping),
//! sums their rows in i16 lanes, and at most every 255 channels widens the
//! sums to i32, shifts them once and adds them to the currents; the tally
//! rides along in the same way into the block's i32 tally. An odd byte or
//! tally entry has a magnitude of at most 128, so the sums of 255 stay
//! inside [-32640, 32385], and those of 255 even bytes (0..=255 each)
//! inside an unsigned i16 lane: no sum is lost before a flush. Integer
//! addition wraps and is associative, so the currents equal the rows added
//! one by one (`fixed_delivery`'s i16/i32 path, the fallback and the
//! reference of the unit test below). `available` says whether the CPU has
//! AVX2; without it the run takes the fallback.
//!
//! Why the even and odd bytes: sign-extending 16 bytes (`vpmovsxbw`, the
//! layout this replaced) took two loads, two extensions and two adds per
//! 32 lanes, where the chunks take one load, one shift and two adds; the
//! chip run got 3-4% faster.
//!
//! Why not two channels per `vpmaddubsw` (an earlier layout): at the
//! wide model's spike density only about 1.15 spikes share a channel pair,
//! so the pairs read nearly a row's bytes per spike, twice these rows'.

use super::dot4::Groups;

/// Rows summed in i16 lanes before they are widened into i32: an odd byte
/// or tally entry has a magnitude of at most 128, and 255 * 128 = 32640 <=
/// i16::MAX; an even byte (offset by 128) is at most 255, and 255 * 255 =
/// 65025 < 2^16 as an unsigned lane.
const FLUSH: usize = 255;

/// Output lanes per 32-byte load: 16 in the even bytes, 16 in the odd ones.
const CHUNK: usize = 32;

/// Lanes in each half of a chunk (its even bytes, and its odd bytes).
const HALF: usize = CHUNK / 2;

/// What an even byte holds above its weight, so that it is unsigned: `new`
/// stores `m ^ 0x80` (that is `m + 128` as a byte), `add` takes `128` per
/// row off the even sums.
const EVEN_OFFSET: i32 = 128;

/// A projection's weights as byte mantissas, one row per input channel.
pub(super) struct Rows8 {
    /// `[kernel offset][c_in][c_pad]`.
    w: Vec<i8>,
    /// `[kernel offset][c_in][lanes]`: the tally rows.
    t: Vec<i8>,
    pub shift: u32,
    c_in: usize,
    c_pad: usize,
    /// Tally lanes: 1 + channel groups, padded to 16.
    pub lanes: usize,
}

/// One kernel offset of a `Rows8`: its weight and tally rows.
#[derive(Clone, Copy)]
pub(super) struct Offset<'a> {
    w: &'a [i8],
    t: &'a [i8],
    /// Output lanes per row in `w` (`c_pad`).
    c_pad: usize,
}

impl Rows8 {
    /// From `m` (`[kernel offset][c_in][c_out]` mantissas whose current is
    /// `m << shift`), with the zero weights tallied per group `gr`; `None`
    /// when some mantissa does not fit a signed byte or some row has more
    /// than 127 zero weights in one group.
    pub fn new(m: &[i16], shift: u32, c_in: usize, c_out: usize, gr: Groups) -> Option<Rows8> {
        let c_pad = c_out.next_multiple_of(CHUNK);
        let (mut w, t, lanes) = super::dot4::interleave(m, c_in, c_out, c_pad, 1, gr)?;
        // Within each 32-byte chunk, byte 2j holds lane j offset by 128
        // (an unsigned byte) and byte 2j + 1 lane 16 + j (signed), so that
        // an i16 lane of the chunk is `hi * 256 + (lo + 128)`. In place:
        // a copy would fault in as many fresh pages again.
        for out in w.chunks_exact_mut(CHUNK) {
            let row: [i8; CHUNK] = (*out).try_into().expect("a chunk");
            for j in 0..HALF {
                out[2 * j] = (row[j] as u8 ^ EVEN_OFFSET as u8) as i8;
                out[2 * j + 1] = row[HALF + j];
            }
        }
        Some(Rows8 {
            w,
            t,
            shift,
            c_in,
            c_pad,
            lanes,
        })
    }

    /// The weights and tally rows of kernel offset `k`.
    #[inline(always)]
    pub fn offset(&self, k: usize) -> Offset<'_> {
        let (n, nt) = (self.c_in * self.c_pad, self.c_in * self.lanes);
        Offset {
            w: &self.w[k * n..(k + 1) * n],
            t: &self.t[k * nt..(k + 1) * nt],
            c_pad: self.c_pad,
        }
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

/// Adds the rows of the spiking channels `chans` (strictly ascending) from
/// `off` (one kernel offset of a `Rows8` with at least `acc.len()` output
/// channels), shifted by `shift`, to `acc`, and their tally rows to the
/// block's tally `tally`.
///
/// # Safety
/// The CPU must have AVX2 (`available`). The channels' bounds are checked
/// here (a panic, not a wild read, if a caller breaks them): the last
/// channel, the largest, must have its rows inside `off`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
pub(super) unsafe fn add(
    acc: &mut [i32],
    tally: &mut [i32],
    off: Offset<'_>,
    chans: &[u32],
    shift: u32,
) {
    use std::arch::x86_64::*;
    let c = acc.len();
    let cp = off.c_pad;
    let lanes = tally.len();
    // The channels ascend, so the last one bounds them all: one compare per
    // call keeps the raw-pointer loads below in bounds.
    assert!(c <= cp && lanes.is_multiple_of(16));
    if let Some(&g) = chans.last() {
        let g = g as usize + 1;
        assert!(g * cp <= off.w.len() && g * lanes <= off.t.len());
    }
    let sh = _mm_cvtsi32_si128(shift as i32);
    let (a, w, tk, tp) = (
        acc.as_mut_ptr(),
        off.w.as_ptr(),
        off.t.as_ptr(),
        tally.as_mut_ptr(),
    );

    /// Shifts the 16 i32 sums `halves` of lanes `lo..lo + 16` (of which
    /// the first `n` exist) by `sh` and adds them to `a`.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn flush(a: *mut i32, lo: usize, n: usize, halves: [__m256i; 2], sh: __m128i) {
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

    /// The 16 i16 lanes of `r` widened to i32, signed or unsigned.
    #[inline]
    #[target_feature(enable = "avx2")]
    fn widen<const SIGNED: bool>(r: __m256i) -> [__m256i; 2] {
        let (l, h) = (_mm256_castsi256_si128(r), _mm256_extracti128_si256::<1>(r));
        if SIGNED {
            [_mm256_cvtepi16_epi32(l), _mm256_cvtepi16_epi32(h)]
        } else {
            [_mm256_cvtepu16_epi32(l), _mm256_cvtepu16_epi32(h)]
        }
    }

    /// One pass over the channels for the `32 Q` lanes from `lo` (of which
    /// `c - lo` exist when fewer), and, with `TALLY`, the tally's first 16
    /// lanes in the same pass.
    ///
    /// Each 32-byte load is added as 16 i16 lanes to `s` (`hi * 256 + lo +
    /// 128` per lane) and, shifted right by 8, to `h` (`hi`, the odd
    /// bytes). After `n <= 255` rows `h` holds the odd bytes' sums, and
    /// `s - 256 h` (mod 2^16) the even bytes' sums plus `128 n`: at most
    /// 255 * 255 < 2^16, so it is exact as an unsigned lane. One load, one
    /// shift and two adds per 32 lanes, where sign-extending 16 bytes at a
    /// time took two loads, two extensions and two adds.
    #[inline]
    #[target_feature(enable = "avx2")]
    unsafe fn pass<const Q: usize, const TALLY: bool>(
        (a, tp): (*mut i32, *mut i32),
        (w, tk): (*const i8, *const i8),
        (c, cp, lanes): (usize, usize, usize),
        lo: usize,
        chans: &[u32],
        sh: __m128i,
    ) {
        for chunk in chans.chunks(FLUSH) {
            let mut s = [_mm256_setzero_si256(); Q];
            let mut h = [_mm256_setzero_si256(); Q];
            let mut t = _mm256_setzero_si256();
            for &g in chunk {
                // SAFETY (all loads): the bounds asserted in `add`: channel
                // g's row for lanes lo .. lo + 32 Q lies inside the padded
                // weights, its first 16 tally lanes inside the tally rows.
                let p = unsafe { w.add(g as usize * cp + lo) };
                for j in 0..Q {
                    let x = unsafe { _mm256_loadu_si256(p.add(CHUNK * j).cast()) };
                    s[j] = _mm256_add_epi16(s[j], x);
                    h[j] = _mm256_add_epi16(h[j], _mm256_srai_epi16::<8>(x));
                }
                if TALLY {
                    let x = _mm256_cvtepi8_epi16(unsafe {
                        _mm_loadu_si128(tk.add(g as usize * lanes).cast())
                    });
                    t = _mm256_add_epi16(t, x);
                }
            }
            let bias = _mm256_set1_epi32(EVEN_OFFSET * chunk.len() as i32);
            for j in 0..Q {
                let at = lo + CHUNK * j;
                if at < c {
                    let even = _mm256_sub_epi16(s[j], _mm256_slli_epi16::<8>(h[j]));
                    let [e0, e1] = widen::<false>(even);
                    let even = [_mm256_sub_epi32(e0, bias), _mm256_sub_epi32(e1, bias)];
                    // SAFETY: lanes at .. min(at + 16, c) lie inside acc.
                    unsafe { flush(a, at, (c - at).min(16), even, sh) };
                }
                if at + 16 < c {
                    // SAFETY: lanes at + 16 .. min(at + 32, c) lie inside acc.
                    unsafe { flush(a, at + 16, (c - at - 16).min(16), widen::<true>(h[j]), sh) };
                }
            }
            if TALLY {
                // SAFETY: the tally has at least 16 lanes (a multiple of 16).
                unsafe { flush(tp, 0, 16, widen::<true>(t), _mm_setzero_si128()) };
            }
        }
    }

    // A tally of one register rides along the first pass.
    let fused = lanes == 16;
    let mut first = true;
    let mut lo = 0;
    // Four chunks (128 lanes) per pass over the channels, then two, then one.
    while lo < c {
        let left = cp - lo;
        let ptrs = ((a, tp), (w, tk));
        let dims = (c, cp, lanes);
        // SAFETY: lo + 32 Q <= cp in every branch, and the bounds asserted above.
        unsafe {
            match (left >= 128, left >= 64, fused && first) {
                (true, _, true) => pass::<4, true>(ptrs.0, ptrs.1, dims, lo, chans, sh),
                (true, _, false) => pass::<4, false>(ptrs.0, ptrs.1, dims, lo, chans, sh),
                (false, true, true) => pass::<2, true>(ptrs.0, ptrs.1, dims, lo, chans, sh),
                (false, true, false) => pass::<2, false>(ptrs.0, ptrs.1, dims, lo, chans, sh),
                (false, false, true) => pass::<1, true>(ptrs.0, ptrs.1, dims, lo, chans, sh),
                (false, false, false) => pass::<1, false>(ptrs.0, ptrs.1, dims, lo, chans, sh),
            }
        }
        lo += match (left >= 128, left >= 64) {
            (true, _) => 128,
            (false, true) => 64,
            _ => CHUNK,
        };
        first = false;
    }
    if fused {
        return;
    }
    // The tally: whole registers (its lanes are a multiple of 16).
    for lo in (0..lanes).step_by(16) {
        for chunk in chans.chunks(FLUSH) {
            let mut r = _mm256_setzero_si256();
            for &g in chunk {
                // SAFETY: lanes lo .. lo + 16 lie inside channel g's tally row.
                let x = _mm256_cvtepi8_epi16(unsafe {
                    _mm_loadu_si128(tk.add(g as usize * lanes + lo).cast())
                });
                r = _mm256_add_epi16(r, x);
            }
            // SAFETY: lanes lo .. lo + 16 lie inside tally.
            unsafe { flush(tp, lo, 16, widen::<true>(r), _mm_setzero_si128()) };
        }
    }
}

/// Without x86 there is no AVX2; `available` is false and this is never called.
#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn add(_: &mut [i32], _: &mut [i32], _: Offset<'_>, _: &[u32], _: u32) {
    unreachable!("rows8::add without x86")
}

#[cfg(test)]
mod tests {
    use super::super::byte_rows_check::{check_against_rows, check_refusals, CASES};
    use super::*;

    /// Random byte mantissas (some zero, some at -128 and 127) and spike
    /// sets: the i16 sums equal the rows added one by one, and the tally's
    /// ops the stored synapses counted one by one, for output channel
    /// counts with a partial 16-lane tail, every pass width, a partial last
    /// group, tallies of one and of several registers, more than 255
    /// spiking channels (a flush inside one site), and currents near the
    /// i32 limits (wrapping).
    #[test]
    fn rows8_equal_rows_added_one_by_one() {
        if !available() {
            return;
        }
        // The shared cases, every pass width, more than 255 channels, and
        // one lane in a chunk's odd half (49 = 32 + 16 + 1).
        let cases = [&CASES[..], &[(256, 256, 64), (300, 200, 8), (7, 49, 7)]].concat();
        let build = |m: &[i16], c_in, c_out, gr| {
            let p = Rows8::new(m, 7, c_in, c_out, gr).expect("byte mantissas");
            assert_eq!(p.shift, 7);
            p
        };
        check_against_rows(12, &cases, 24, build, |p, k, sp, got| {
            let chans: &[u32] = if sp.sites.is_empty() { &[] } else { &sp.chans };
            let mut tally = vec![0i32; p.lanes];
            // SAFETY: available() was checked above.
            unsafe { add(got, &mut tally, p.offset(k), chans, p.shift) };
            tally
        });
        check_refusals(|m, shift, c_in, c_out, gr| {
            Rows8::new(m, shift, c_in, c_out, gr).map(|p| p.shift)
        });
    }

    /// The worst case of the flush bound: 300 channels all spiking with
    /// every weight -128, and with every weight 127, sum exactly (a flush
    /// after 257 or more rows of -128 would wrap an i16 lane).
    #[test]
    fn rows8_at_the_flush_bound() {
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
            let p = Rows8::new(&m, 0, c_in, c_out, gr).expect("byte mantissas");
            let chans: Vec<u32> = (0..c_in as u32).collect();
            let mut got = vec![0i32; c_out];
            let mut tally = vec![0i32; p.lanes];
            // SAFETY: available() was checked above.
            unsafe { add(&mut got, &mut tally, p.offset(0), &chans, 0) };
            assert_eq!(got, vec![x as i32 * c_in as i32; c_out]);
            assert_eq!(tally[0], c_in as i32);
            assert!(tally[1..].iter().all(|&t| t == 0));
        }
    }
}
