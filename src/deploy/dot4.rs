//! The accumulation's weight rows added four presynaptic channels at a
//! time with AVX-512 VNNI (`vpdpbusd`: unsigned bytes times signed bytes,
//! four products summed into each i32 lane).
//!
//! Contract: `Quads::new` keeps a projection's stored weights as signed
//! 8-bit mantissas with one shift (the quantised weights are `m << (6 +
//! exp)`; with 8-bit weights `m` is even, and `fixed_delivery::narrow`
//! moves every common factor of two into the shift, so its mantissas fit a
//! byte), laid out per kernel offset as `[channel quad][c_out][4]`: the
//! four channels of a quad interleaved per output channel (missing channels
//! of the last quad are zero). `SiteQuads` lists, per spiking site, its
//! spiking channels as (quad, four 0/1 bytes), skipping quads without a
//! spike. `add` adds, for every such quad, the spike bytes dotted with the
//! four weight rows, summed in i32 lanes, shifted once and added to the
//! currents. The same instructions keep the synaptic-op tally of the
//! target's block: beside the weights, each channel has the tally row `[1,
//! zeros of group 0, zeros of group 1, ...]` (its stored zero weights per
//! destination channel group), so the tally sums the spikes that reached
//! the block and their zero weights per group; a group's synaptic ops are
//! its size times the first minus the second (`Tally::ops`). Integer
//! addition wraps and is associative, so the currents equal the rows added
//! one by one (`fixed_delivery`'s i16/i32 path, the fallback and the
//! reference of the unit test below). `available` says whether the CPU has
//! the instructions; without them the run takes the fallback.

use super::sim::SpikeList;

/// A projection's weights as byte mantissas, four input channels interleaved.
pub(super) struct Quads {
    /// `[kernel offset][quad][c_out][4]`.
    w: Vec<i8>,
    /// `[kernel offset][quad][tally lanes][4]`: the tally rows.
    t: Vec<i8>,
    pub shift: u32,
    quads: usize,
    c_out: usize,
    /// Tally lanes: 1 + channel groups, padded to 16.
    pub lanes: usize,
}

/// How the destination's channels form groups (one group per core).
#[derive(Clone, Copy)]
pub(super) struct Groups {
    pub groups: usize,
    pub size: usize,
}

impl Quads {
    /// From `m` (`[kernel offset][c_in][c_out]` mantissas whose current is
    /// `m << shift`, as `fixed_delivery::narrow` gives them: every common
    /// factor of two is already in the shift), with the zero weights
    /// tallied per group `gr`; `None` when some mantissa does not fit a
    /// signed byte or some row has more than 127 zero weights in one group.
    pub fn new(m: &[i16], shift: u32, c_in: usize, c_out: usize, gr: Groups) -> Option<Quads> {
        let quads = c_in.div_ceil(4);
        let (w, t, lanes) = interleave(m, c_in, c_out, c_out, 4, gr)?;
        Some(Quads {
            w,
            t,
            shift,
            quads,
            c_out,
            lanes,
        })
    }

    /// The weights and tally rows of kernel offset `k`.
    #[inline(always)]
    pub fn offset(&self, k: usize) -> (&[i8], &[i8]) {
        let (n, nt) = (self.quads * self.c_out * 4, self.quads * self.lanes * 4);
        (&self.w[k * n..(k + 1) * n], &self.t[k * nt..(k + 1) * nt])
    }
}

/// Byte mantissas interleaved `width` input channels at a time, shared by
/// the VNNI quads (`width` 4) and the AVX2 byte rows (`rows8`, `width` 1,
/// one row per channel padded to `stride` outputs): weight `w[(g *
/// stride + co) * width + i]` is channel `width g + i`'s mantissa for output
/// `co` (outputs `c_out..stride` stay zero), and each group `g` has a tally
/// row of `lanes` lanes of `width` bytes: 1 per channel, then its zero
/// weights per destination group of `gr`. `None` when a mantissa does not
/// fit a signed byte or a row has more than 127 zero weights in one group.
pub(super) fn interleave(
    m: &[i16],
    c_in: usize,
    c_out: usize,
    stride: usize,
    width: usize,
    gr: Groups,
) -> Option<(Vec<i8>, Vec<i8>, usize)> {
    let per = c_in.div_ceil(width);
    let lanes = (1 + gr.groups).next_multiple_of(16);
    let offsets = m.len() / (c_in * c_out);
    let mut w = vec![0i8; offsets * per * stride * width];
    let mut t = vec![0i8; offsets * per * lanes * width];
    for k in 0..offsets {
        for ci in 0..c_in {
            let (g, i) = (k * per + ci / width, ci % width);
            t[g * lanes * width + i] = 1;
            for co in 0..c_out {
                let x = m[(k * c_in + ci) * c_out + co];
                w[(g * stride + co) * width + i] = i8::try_from(x).ok()?;
                if x == 0 {
                    let z = &mut t[(g * lanes + 1 + co / gr.size) * width + i];
                    *z = z.checked_add(1)?;
                }
            }
        }
    }
    Some((w, t, lanes))
}

/// A block's tally (`lanes` i32): spikes reached, zero weights per group.
pub(super) struct Tally;

impl Tally {
    /// The synaptic ops of group `grp` (of `gr`, `c_out` channels) from a
    /// block's tally `t`.
    #[inline(always)]
    pub fn ops(t: &[i32], grp: usize, gr: Groups, c_out: usize) -> u64 {
        let size = gr.size.min(c_out - grp * gr.size) as u64;
        size * t[0] as u32 as u64 - t[1 + grp] as u32 as u64
    }
}

/// The spiking channels of every spiking site of a `SpikeList`, as (quad,
/// spike bytes): byte `i` of the word is 1 when channel `4 quad + i` spiked.
#[derive(Debug, Clone)]
pub(super) struct SiteQuads {
    ptr: Vec<u32>,
    q: Vec<(u32, u32)>,
}

impl SiteQuads {
    pub fn new(sp: &SpikeList, threads: usize) -> SiteQuads {
        let (ptr, q) = group_channels(sp, 4, threads);
        SiteQuads { ptr, q }
    }

    /// The quads of the `t`-th spiking site.
    #[inline(always)]
    pub fn of(&self, t: usize) -> &[(u32, u32)] {
        &self.q[self.ptr[t] as usize..self.ptr[t + 1] as usize]
    }
}

/// Every spiking site's channels of `sp` grouped `width` at a time (the
/// quads' `width` is 4): `(group, spike bytes)` with byte `i` 1 when channel
/// `width group + i` spiked, strictly ascending within a site, and the
/// offsets of each site's groups.
pub(super) fn group_channels(
    sp: &SpikeList,
    width: u32,
    threads: usize,
) -> (Vec<u32>, Vec<(u32, u32)>) {
    // Ranges of whole sites on the threads, concatenated in order.
    let n = sp.sites.len();
    let threads = super::sim::list_threads(sp.chans.len(), threads)
        .min(n)
        .max(1);
    let bounds: Vec<usize> = (0..=threads).map(|i| n * i / threads).collect();
    let parts = crate::par::map_parts(threads, bounds.windows(2).collect(), |w| {
        let mut ptr = Vec::with_capacity(w[1] - w[0]);
        let chans = (sp.ptr[w[1]] - sp.ptr[w[0]]) as usize;
        let mut g: Vec<(u32, u32)> = Vec::with_capacity(chans);
        for i in w[0]..w[1] {
            ptr.push(g.len() as u32);
            let start = g.len();
            for &ci in &sp.chans[sp.ptr[i] as usize..sp.ptr[i + 1] as usize] {
                let bit = 1u32 << (8 * (ci % width));
                match g[start..].last_mut() {
                    Some(e) if e.0 == ci / width => e.1 |= bit,
                    // A list's channels ascend within a site, so its groups
                    // do too; anything else is a broken list.
                    Some(e) => {
                        assert!(e.0 < ci / width, "spiking channels not ascending");
                        g.push((ci / width, bit));
                    }
                    None => g.push((ci / width, bit)),
                }
            }
        }
        (ptr, g)
    });
    super::sim::concat_csr(parts)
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
/// `acc.len()` output channels), shifted by `shift`, to `acc`, and their
/// tally rows `tk` to the block's tally `tally`.
///
/// # Safety
/// The CPU must have AVX-512F and AVX-512 VNNI (`available`). The quads'
/// bounds are checked here (a panic, not a wild read, if a caller breaks
/// them): each quad's weight and tally rows must lie inside `wk` and `tk`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vnni")]
pub(super) unsafe fn add(
    acc: &mut [i32],
    tally: &mut [i32],
    (wk, tk): (&[i8], &[i8]),
    quads: &[(u32, u32)],
    shift: u32,
) {
    use std::arch::x86_64::*;
    let c = acc.len();
    let lanes = tally.len();
    // One compare per quad against several 64-byte loads: cheap enough to
    // keep in release builds, so the raw-pointer loads below stay in bounds.
    assert!(quads
        .iter()
        .all(|q| (q.0 as usize + 1) * c * 4 <= wk.len()
            && (q.0 as usize + 1) * lanes * 4 <= tk.len()));
    let sh = _mm_cvtsi32_si128(shift as i32);
    let (a, w, tp) = (acc.as_mut_ptr(), wk.as_ptr(), tally.as_mut_ptr());

    /// One pass over the quads for the 64 lanes from `lo`, and, with
    /// `TALLY`, the tally's 16 lanes in the same pass.
    #[inline]
    #[target_feature(enable = "avx512f,avx512vnni")]
    unsafe fn pass64<const TALLY: bool>(
        (a, tp): (*mut i32, *mut i32),
        (w, tk): (*const i8, *const i8),
        c: usize,
        lo: usize,
        quads: &[(u32, u32)],
        sh: __m128i,
    ) {
        let mut r = [_mm512_setzero_si512(); 4];
        // SAFETY (all blocks): the bounds asserted in `add`: quad
        // g's rows for lanes lo..lo + 64 lie inside the weights, its first
        // 16 tally lanes inside the tally rows, lanes lo..lo + 64 inside acc.
        let mut t = if TALLY {
            unsafe { _mm512_loadu_si512(tp.cast()) }
        } else {
            _mm512_setzero_si512()
        };
        for &(g, bits) in quads {
            let s = _mm512_set1_epi32(bits as i32);
            let p = unsafe { w.add((g as usize * c + lo) * 4) };
            for (j, r) in r.iter_mut().enumerate() {
                let x = unsafe { _mm512_loadu_si512(p.add(64 * j).cast()) };
                *r = _mm512_dpbusd_epi32(*r, s, x);
            }
            if TALLY {
                let x = unsafe { _mm512_loadu_si512(tk.add(g as usize * 64).cast()) };
                t = _mm512_dpbusd_epi32(t, s, x);
            }
        }
        for (j, r) in r.iter().enumerate() {
            unsafe {
                let q = a.add(lo + 16 * j);
                let sum = _mm512_add_epi32(_mm512_loadu_si512(q.cast()), _mm512_sll_epi32(*r, sh));
                _mm512_storeu_si512(q.cast(), sum);
            }
        }
        if TALLY {
            unsafe { _mm512_storeu_si512(tp.cast(), t) };
        }
    }

    // A tally of one register rides along the first 64-lane pass.
    let fused = lanes == 16 && c >= 64;
    let mut lo = 0;
    // Four registers (64 lanes) per pass over the quads, then one at a time.
    while lo + 64 <= c {
        // SAFETY: lo + 64 <= c, and the bounds asserted above.
        unsafe {
            if fused && lo == 0 {
                pass64::<true>((a, tp), (w, tk.as_ptr()), c, lo, quads, sh);
            } else {
                pass64::<false>((a, tp), (w, tk.as_ptr()), c, lo, quads, sh);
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
    if fused {
        return;
    }
    // The tally: whole registers (its lanes are a multiple of 16).
    for lo in (0..lanes).step_by(16) {
        // SAFETY: lanes lo .. lo + 16 lie inside tally, and inside every
        // quad's tally row of tk.
        unsafe {
            let q = tp.add(lo);
            let mut r = _mm512_loadu_si512(q.cast());
            for &(g, bits) in quads {
                let x = _mm512_loadu_si512(tk.as_ptr().add((g as usize * lanes + lo) * 4).cast());
                r = _mm512_dpbusd_epi32(r, _mm512_set1_epi32(bits as i32), x);
            }
            _mm512_storeu_si512(q.cast(), r);
        }
    }
}

/// Without x86 there is no VNNI; `available` is false and this is never called.
#[cfg(not(target_arch = "x86_64"))]
pub(super) unsafe fn add(
    _: &mut [i32],
    _: &mut [i32],
    _: (&[i8], &[i8]),
    _: &[(u32, u32)],
    _: u32,
) {
    unreachable!("dot4::add without x86")
}

#[cfg(test)]
mod tests {
    use super::super::byte_rows_check::{check_against_rows, check_refusals, CASES};
    use super::*;

    /// Random byte mantissas (some zero, some at -128 and 127) and spike
    /// sets (every channel, none, a third): the VNNI sum equals
    /// the rows added one by one, and the tally's ops the stored synapses
    /// counted one by one (`stored_per_group`), for channel counts with and
    /// without a partial quad, a partial 16-lane tail or a partial last
    /// group, and currents near the i32 limits (wrapping).
    #[test]
    fn quads_equal_rows_added_one_by_one() {
        if !available() {
            return;
        }
        let build = |m: &[i16], c_in, c_out, gr| {
            let q = Quads::new(m, 7, c_in, c_out, gr).expect("byte mantissas");
            assert_eq!(q.shift, 7);
            q
        };
        check_against_rows(11, &CASES, 20, build, |q, k, sp, got| {
            let quads = SiteQuads::new(sp, 1);
            let of = if sp.sites.is_empty() {
                &[][..]
            } else {
                quads.of(0)
            };
            let mut tally = vec![0i32; q.lanes];
            // SAFETY: available() was checked above.
            unsafe { add(got, &mut tally, q.offset(k), of, q.shift) };
            tally
        });
        check_refusals(|m, shift, c_in, c_out, gr| {
            Quads::new(m, shift, c_in, c_out, gr).map(|q| q.shift)
        });
    }
}
