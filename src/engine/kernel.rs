//! The synaptic accumulation kernel shared by both engines.
//!
//! Shape contract: `acc` is one postsynaptic site's `c` accumulators;
//! `w` is the weight block of one kernel offset, `[c_in][c]`; for each listed
//! presynaptic channel `ch` (in the order given) it adds row `w[ch]`, times
//! `vals[i]` when values are given. Each lane sees the same sequence of IEEE
//! f32 operations whatever the vector width, so the result does not depend on
//! the CPU: the wide variants only keep 16 accumulators in registers across
//! the channels of one presynaptic site.

/// `acc[l] += vals[i] * w[ch_i][l]` (or `+= w[ch_i][l]`) for every listed channel, in order.
pub type AccumulateFn = fn(&mut [f32], &[f32], usize, &[u32], Option<&[f32]>);

/// Adds the rows to lanes `[lo, lo + B)` keeping them in registers.
#[inline(always)]
fn block<const B: usize>(
    acc: &mut [f32],
    w: &[f32],
    c: usize,
    lo: usize,
    chans: &[u32],
    vals: Option<&[f32]>,
) {
    let mut r = [0f32; B];
    r.copy_from_slice(&acc[lo..lo + B]);
    match vals {
        None => {
            for &ch in chans {
                let row: &[f32; B] = w[ch as usize * c + lo..ch as usize * c + lo + B]
                    .try_into()
                    .expect("B lanes");
                for l in 0..B {
                    r[l] += row[l];
                }
            }
        }
        Some(v) => {
            for (i, &ch) in chans.iter().enumerate() {
                let f = v[i];
                let row: &[f32; B] = w[ch as usize * c + lo..ch as usize * c + lo + B]
                    .try_into()
                    .expect("B lanes");
                for l in 0..B {
                    r[l] += f * row[l];
                }
            }
        }
    }
    acc[lo..lo + B].copy_from_slice(&r);
}

#[inline(always)]
fn body(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    // 64 lanes at a time give four independent add chains per row.
    let mut lo = 0;
    while lo + 64 <= c {
        block::<64>(acc, w, c, lo, chans, vals);
        lo += 64;
    }
    while lo + 16 <= c {
        block::<16>(acc, w, c, lo, chans, vals);
        lo += 16;
    }
    while lo + 4 <= c {
        block::<4>(acc, w, c, lo, chans, vals);
        lo += 4;
    }
    while lo < c {
        block::<1>(acc, w, c, lo, chans, vals);
        lo += 1;
    }
}

fn portable(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    body(acc, w, c, chans, vals)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn avx2_inner(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    body(acc, w, c, chans, vals)
}

#[cfg(target_arch = "x86_64")]
fn avx2(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    // SAFETY: selected only after `is_x86_feature_detected!("avx2")`.
    unsafe { avx2_inner(acc, w, c, chans, vals) }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn avx512_inner(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    body(acc, w, c, chans, vals)
}

#[cfg(target_arch = "x86_64")]
fn avx512(acc: &mut [f32], w: &[f32], c: usize, chans: &[u32], vals: Option<&[f32]>) {
    // SAFETY: selected only after `is_x86_feature_detected!("avx512f")`.
    unsafe { avx512_inner(acc, w, c, chans, vals) }
}

/// The widest variant this CPU runs.
pub fn select() -> AccumulateFn {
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

/// The portable variant (for tests that compare variants).
pub fn portable_fn() -> AccumulateFn {
    portable
}
