//! Channel-count dispatch for the element-wise passes over channels-last
//! maps (BatchNorm statistics and normalisation, the activation and its
//! derivative, live-row marks, bias sums).
//!
//! Contract: `channel_pass!` defines a function whose first argument is the
//! channel count `c`; it runs a body `body::<C>(c, ...)` with `C == c` a
//! compile-time constant for the counts the models use (4 to 256; `C == 0`
//! for any other, the body then reads `c`), compiled for AVX-512 (F, VL)
//! with AVX2 and FMA when the CPU has them, else for the baseline target.
//! A fixed row length lets the compiler keep a row's per-channel sums in
//! vector registers and unroll the per-channel loops, which it cannot do
//! for a length read at run time; the build's baseline (SSE2) would
//! otherwise hold two f64 or four f32 lanes per instruction. CPUs with AVX2
//! and FMA but no AVX-512 (AMD Zen 2 and 3, many Intel client parts) get a
//! third variant compiled for AVX2 and FMA. The bodies are
//! plain loops with no re-association, so every value is computed by the
//! same additions in the same order on every path: the results are
//! identical bit for bit, whichever variant runs.

/// The row length a body compiled for `C` uses: `C`, or `c` when `C == 0`.
#[inline(always)]
pub const fn width<const C: usize>(c: usize) -> usize {
    if C > 0 {
        C
    } else {
        c
    }
}

/// Whether the CPU has the extensions of the wide variant.
#[inline]
pub fn wide() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Whether the CPU has the extensions of the AVX2 variant.
#[inline]
pub fn avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// `$vis fn $name(c: usize, args...) -> R`, running `$body::<C>(c, args...)`
/// (which must be `#[inline(always)]`) with the channel count as a constant
/// and the widest vector extensions present (module header).
macro_rules! channel_pass {
    ($(#[$meta:meta])* $vis:vis fn $name:ident
        $(<$($g:ident: $bound:path),*>)?
        ($c:ident $(, $a:ident: $t:ty)* $(,)?) -> $r:ty = $body:ident) => {
        $(#[$meta])*
        $vis fn $name $(<$($g: $bound),*>)? ($c: usize $(, $a: $t)*) -> $r {
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
            unsafe fn wide_variant<const C: usize $($(, $g: $bound)*)?>(
                $c: usize $(, $a: $t)*
            ) -> $r {
                $body::<C $($(, $g)*)?>($c $(, $a)*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            unsafe fn avx2_variant<const C: usize $($(, $g: $bound)*)?>(
                $c: usize $(, $a: $t)*
            ) -> $r {
                $body::<C $($(, $g)*)?>($c $(, $a)*)
            }
            macro_rules! go {
                ($n:literal) => {{
                    #[cfg(target_arch = "x86_64")]
                    if $crate::train::lanes::wide() {
                        // SAFETY: the CPU has every extension enabled above.
                        return unsafe { wide_variant::<$n $($(, $g)*)?>($c $(, $a)*) };
                    }
                    #[cfg(target_arch = "x86_64")]
                    if $crate::train::lanes::avx2() {
                        // SAFETY: the CPU has every extension enabled above.
                        return unsafe { avx2_variant::<$n $($(, $g)*)?>($c $(, $a)*) };
                    }
                    $body::<$n $($(, $g)*)?>($c $(, $a)*)
                }};
            }
            match $c {
                4 => go!(4),
                8 => go!(8),
                16 => go!(16),
                32 => go!(32),
                64 => go!(64),
                128 => go!(128),
                256 => go!(256),
                _ => go!(0),
            }
        }
    };
}

pub(crate) use channel_pass;

/// `row += v` for every `c`-wide row of `x` (a bias added to a map).
#[inline(always)]
fn add_to_rows_body<const C: usize>(c: usize, x: &mut [f32], v: &[f32]) {
    let c = width::<C>(c);
    let v = &v[..c];
    for row in x.chunks_exact_mut(c) {
        for ch in 0..c {
            row[ch] += v[ch];
        }
    }
}

channel_pass!(
    /// `add_to_rows_body` for `c` channels.
    pub fn add_to_rows(c, x: &mut [f32], v: &[f32]) -> () = add_to_rows_body
);

/// The per-channel f32 sum of the `c`-wide rows of `x`, rows in order (a
/// bias gradient).
#[inline(always)]
fn column_sums_body<const C: usize>(c: usize, x: &[f32]) -> Vec<f32> {
    let c = width::<C>(c);
    let mut s = vec![0.0f32; c];
    let sc = &mut s[..c];
    for row in x.chunks_exact(c) {
        for ch in 0..c {
            sc[ch] += row[ch];
        }
    }
    s
}

channel_pass!(
    /// `column_sums_body` for `c` channels.
    pub fn column_sums(c, x: &[f32]) -> Vec<f32> = column_sums_body
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_passes_equal_their_run_time_width_bodies_and_plain_sums() {
        for c in [4, 8, 16, 32, 64, 128, 256, 3] {
            let x: Vec<f32> = (0..c * 37)
                .map(|i| ((i * 7919) % 23) as f32 * 0.37 - 4.0)
                .collect();
            let v: Vec<f32> = (0..c).map(|i| i as f32 * 0.25 - 1.0).collect();
            let (mut a, mut b) = (x.clone(), x.clone());
            add_to_rows(c, &mut a, &v);
            add_to_rows_body::<0>(c, &mut b, &v);
            assert_eq!(a, b);
            assert_eq!(a[c + 1], x[c + 1] + v[1]);
            let s = column_sums(c, &x);
            assert_eq!(s, column_sums_body::<0>(c, &x));
            let mut want = 0.0f32;
            for r in 0..37 {
                want += x[r * c + c - 1];
            }
            assert_eq!(s[c - 1].to_bits(), want.to_bits());
        }
    }
}
