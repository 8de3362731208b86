//! The synaptic accumulation kernel shared by both engines: a gather (pull)
//! into one postsynaptic site.
//!
//! Shape contract: `acc` is one postsynaptic site's `c` accumulators. Each
//! `Source` is one presynaptic site seen through one kernel offset: `w` is
//! that offset's weight block `[c_in][c]`, `chans` the presynaptic channels
//! to add (ascending), `vals` their values for real-valued input (`None`:
//! binary spikes, the row is added as is). For every lane the kernel does
//! `acc[l] += (vals[i] *) w[chans[i]][l]` source by source, channel by
//! channel, in the order given: the canonical order when the caller lists
//! presynaptic sites in raster order.
//!
//! Why a gather: the accumulators of one lane block (up to 256 lanes on
//! AVX-512, 128 on AVX2: the register file) are loaded once, stay in
//! registers over every source, and are stored once, so the inner loop is
//! one weight load and one add per lane group. Each lane sees the same
//! sequence of IEEE f32 operations whatever the vector width or block
//! size, so the result does not depend on the CPU.

/// One presynaptic site's contribution, through one kernel offset.
#[derive(Debug, Clone, Copy)]
pub struct Source<'a> {
    pub w: &'a [f32],
    pub chans: &'a [u32],
    pub vals: Option<&'a [f32]>,
}

/// Adds every source to `acc` (`c` lanes), in order.
pub type GatherFn = fn(&mut [f32], usize, &[Source<'_>]);

/// How many channels ahead a lane block of at least [`PREFETCH_LANES`]
/// lanes asks for its weight rows.
const PREFETCH_AHEAD: usize = 2;

/// The narrowest lane block that prefetches its weight rows.
const PREFETCH_LANES: usize = 128;

/// The smallest weight block (floats) whose rows are prefetched: above
/// 32 KiB a block no longer stays in L1 beside the accumulators.
const PREFETCH_BLOCK: usize = 8 * 1024;

/// Asks the cache for lanes `[at, at + B)` of `w`, one request per 64-byte
/// line. Why: a 128- or 256-lane block reads `B / 16` lines per channel from
/// rows scattered over a weight block of 64-256 KiB, beyond L1, so the adds
/// wait on L2; asking two channels ahead hides most of that wait (on the
/// kernel alone 15-25% more adds per second at 256 lanes, 5-15% at 128,
/// nothing at 64). Blocks that stay in L1 (at most 32 KiB: 64 x 128, or a
/// few input channels) lost 8-12% to the extra requests, so they are not
/// prefetched. A prefetch changes no value.
#[inline(always)]
fn prefetch<const B: usize>(w: &[f32], at: usize) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        let base = w[at..at + B].as_ptr();
        for line in (0..B).step_by(16) {
            // SAFETY: `base + line` lies inside `w` (bounds checked above),
            // and a prefetch reads nothing into the program.
            #[allow(unused_unsafe)]
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(base.add(line).cast::<i8>())
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (w, at);
}

/// Asks the cache for the `B` floats from `p`, one request per 64-byte
/// line, without a bounds check (the AVX2 build's [`prefetch`]).
#[inline(always)]
fn prefetch_at<const B: usize>(p: *const f32) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        for line in (0..B).step_by(16) {
            // SAFETY: a prefetch reads nothing into the program and does
            // not fault on any address; `wrapping_add` makes no claim that
            // the address is inside an allocation.
            #[allow(unused_unsafe)]
            unsafe {
                _mm_prefetch::<_MM_HINT_T0>(p.wrapping_add(line).cast::<i8>())
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

/// Prefetches, for a wide lane block, the weight row [`PREFETCH_AHEAD`]
/// channels after channel `i` of `s`.
#[inline(always)]
fn ahead<const B: usize>(s: &Source<'_>, i: usize, c: usize, lo: usize) {
    if B >= PREFETCH_LANES && s.w.len() > PREFETCH_BLOCK {
        if let Some(&ch) = s.chans.get(i + PREFETCH_AHEAD) {
            prefetch::<B>(s.w, ch as usize * c + lo);
        }
    }
}

/// Adds the sources to lanes `[lo, lo + B)` keeping them in registers.
#[inline(always)]
fn block<const B: usize>(acc: &mut [f32], c: usize, lo: usize, srcs: &[Source<'_>]) {
    let mut r = [0f32; B];
    r.copy_from_slice(&acc[lo..lo + B]);
    for s in srcs {
        match s.vals {
            None => {
                for (i, &ch) in s.chans.iter().enumerate() {
                    ahead::<B>(s, i, c, lo);
                    let at = ch as usize * c + lo;
                    let row: &[f32; B] = s.w[at..at + B].try_into().expect("B lanes");
                    for l in 0..B {
                        r[l] += row[l];
                    }
                }
            }
            Some(v) => {
                for (i, (&ch, &f)) in s.chans.iter().zip(v).enumerate() {
                    ahead::<B>(s, i, c, lo);
                    let at = ch as usize * c + lo;
                    let row: &[f32; B] = s.w[at..at + B].try_into().expect("B lanes");
                    for l in 0..B {
                        r[l] += f * row[l];
                    }
                }
            }
        }
    }
    acc[lo..lo + B].copy_from_slice(&r);
}

/// Lane blocks of `B` lanes from `*lo` while they fit in `c`.
#[inline(always)]
fn blocks<const B: usize>(acc: &mut [f32], c: usize, lo: &mut usize, srcs: &[Source<'_>]) {
    while *lo + B <= c {
        block::<B>(acc, c, *lo, srcs);
        *lo += B;
    }
}

#[inline(always)]
fn body(acc: &mut [f32], c: usize, srcs: &[Source<'_>]) {
    // Each lane is one dependent add chain (the canonical order), so the
    // widest block that fits the registers gives the most independent
    // chains: 256 lanes are 16 AVX-512 registers.
    let mut lo = 0;
    blocks::<256>(acc, c, &mut lo, srcs);
    blocks::<128>(acc, c, &mut lo, srcs);
    blocks::<64>(acc, c, &mut lo, srcs);
    blocks::<16>(acc, c, &mut lo, srcs);
    blocks::<4>(acc, c, &mut lo, srcs);
    blocks::<1>(acc, c, &mut lo, srcs);
}

fn portable(acc: &mut [f32], c: usize, srcs: &[Source<'_>]) {
    body(acc, c, srcs)
}

/// Adds binary sources only (every `vals` is `None`) to lanes
/// `[lo, lo + B)`, keeping them in registers: the AVX2 build's block.
///
/// Why a separate block: with the real-valued loop in the same function the
/// register allocator keeps room for its broadcast and product, and at 128
/// lanes (16 ymm registers, all of them) it then spills an accumulator
/// in the binary loop too. Why one compare per channel: `ch < rows` bounds
/// the whole row, where slicing `w[at..at + B]` compared twice and
/// recomputed the address.
#[inline(always)]
fn block_binary<const B: usize>(acc: &mut [f32], c: usize, lo: usize, srcs: &[Source<'_>]) {
    assert!(lo + B <= c && c > 0, "lane block inside the row");
    let mut r = [0f32; B];
    r.copy_from_slice(&acc[lo..lo + B]);
    for s in srcs {
        let w = s.w;
        let rows = w.len() / c;
        let base = w.as_ptr();
        let far = B >= PREFETCH_LANES && w.len() > PREFETCH_BLOCK;
        for (i, &ch) in s.chans.iter().enumerate() {
            if far {
                if let Some(&next) = s.chans.get(i + PREFETCH_AHEAD) {
                    // No bounds check: a prefetch of any address is only
                    // a hint and never faults.
                    prefetch_at::<B>(base.wrapping_add(next as usize * c + lo));
                }
            }
            let ch = ch as usize;
            // A message without arguments, so the loop stores nothing.
            assert!(ch < rows, "a channel outside the weight block");
            // SAFETY: `ch < rows` and `lo + B <= c`, so the row's lanes
            // `ch * c + lo .. ch * c + lo + B` end at most at `rows * c`,
            // inside `w`; `[f32; B]` has the alignment of `f32`.
            let row = unsafe { &*base.add(ch * c + lo).cast::<[f32; B]>() };
            for l in 0..B {
                r[l] += row[l];
            }
        }
    }
    acc[lo..lo + B].copy_from_slice(&r);
}

/// [`block_binary`]'s lane blocks of `B` lanes from `*lo` while they fit.
#[inline(always)]
fn blocks_binary<const B: usize>(acc: &mut [f32], c: usize, lo: &mut usize, srcs: &[Source<'_>]) {
    while *lo + B <= c {
        block_binary::<B>(acc, c, *lo, srcs);
        *lo += B;
    }
}

/// The AVX2 build: blocks of at most 128 lanes (16 ymm registers; a
/// 256-lane block spilled half of its 32 accumulators to the stack on every
/// channel), and binary sources through [`block_binary`].
#[inline(always)]
fn body_avx2(acc: &mut [f32], c: usize, srcs: &[Source<'_>]) {
    let mut lo = 0;
    if srcs.iter().all(|s| s.vals.is_none()) {
        blocks_binary::<128>(acc, c, &mut lo, srcs);
        blocks_binary::<64>(acc, c, &mut lo, srcs);
        blocks_binary::<16>(acc, c, &mut lo, srcs);
        blocks_binary::<4>(acc, c, &mut lo, srcs);
        blocks_binary::<1>(acc, c, &mut lo, srcs);
    } else {
        blocks::<128>(acc, c, &mut lo, srcs);
        blocks::<64>(acc, c, &mut lo, srcs);
        blocks::<16>(acc, c, &mut lo, srcs);
        blocks::<4>(acc, c, &mut lo, srcs);
        blocks::<1>(acc, c, &mut lo, srcs);
    }
}

isa_variant!(avx2, "avx2", body_avx2, (acc: &mut [f32], c: usize, srcs: &[Source<'_>]));
isa_variant!(avx512, "avx512f", body, (acc: &mut [f32], c: usize, srcs: &[Source<'_>]));

/// The widest variant this CPU runs.
pub fn select() -> GatherFn {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return avx512;
        }
        if std::is_x86_feature_detected!("avx2") {
            return avx2;
        }
    }
    portable
}

/// Every variant this CPU runs, portable first (for tests and benches
/// that compare them).
pub fn variants() -> Vec<(&'static str, GatherFn)> {
    let mut v: Vec<(&'static str, GatherFn)> = vec![("portable", portable)];
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") {
            v.push(("avx2", avx2));
        }
        if std::is_x86_feature_detected!("avx512f") {
            v.push(("avx512", avx512));
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A plain reference: lane by lane, source by source, channel by channel.
    fn reference(acc: &mut [f32], c: usize, srcs: &[Source<'_>]) {
        for (l, a) in acc.iter_mut().enumerate() {
            for s in srcs {
                for (i, &ch) in s.chans.iter().enumerate() {
                    let w = s.w[ch as usize * c + l];
                    *a += match s.vals {
                        None => w,
                        Some(v) => v[i] * w,
                    };
                }
            }
        }
    }

    #[test]
    fn a_channel_outside_the_weight_block_panics_in_every_variant() {
        // The AVX2 build reads rows through a pointer after one compare per
        // channel; that compare must catch what slicing would.
        let w = vec![1f32; 3 * 64];
        for (name, f) in variants() {
            let got = std::panic::catch_unwind(|| {
                let mut acc = vec![0f32; 64];
                let srcs = [Source {
                    w: &w,
                    chans: &[0, 3],
                    vals: None,
                }];
                f(&mut acc, 64, &srcs);
            });
            assert!(got.is_err(), "{name}: channel 3 of 3 was read");
        }
    }

    #[test]
    fn every_variant_equals_the_reference_bit_for_bit() {
        let mut seed = 1u64;
        let mut rnd = || {
            seed = crate::neuron::splitmix64(seed);
            (seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        for c in [1usize, 3, 4, 15, 16, 17, 64, 70, 131, 200, 256, 320] {
            // Wide blocks large enough to take the prefetching path too.
            let c_in = if c >= 128 { 70 } else { 5 };
            let last = c_in as u32 - 1;
            let w1: Vec<f32> = (0..c_in * c).map(|_| rnd()).collect();
            let w2: Vec<f32> = (0..c_in * c).map(|_| rnd()).collect();
            let vals: Vec<f32> = (0..3).map(|_| rnd() * 4.0).collect();
            let srcs = [
                Source {
                    w: &w1,
                    chans: &[0, 2, last],
                    vals: None,
                },
                Source {
                    w: &w2,
                    chans: &[1, 3, last],
                    vals: Some(&vals),
                },
                Source {
                    w: &w1,
                    chans: &[],
                    vals: None,
                },
            ];
            let init: Vec<f32> = (0..c).map(|_| rnd()).collect();
            let mut want = init.clone();
            reference(&mut want, c, &srcs);
            for (name, f) in variants() {
                let mut got = init.clone();
                f(&mut got, c, &srcs);
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(&got), bits(&want), "{name}, c = {c}");
                // Binary sources only: the AVX2 build's other block.
                let mut got = init.clone();
                f(&mut got, c, &[srcs[0], srcs[2], srcs[0]]);
                let mut want_bin = init.clone();
                reference(&mut want_bin, c, &[srcs[0], srcs[2], srcs[0]]);
                assert_eq!(bits(&got), bits(&want_bin), "{name} binary, c = {c}");
            }
        }
    }
}
