//! Runtime SIMD dispatch for the fixed-point run's integer loops.
//!
//! Contract: `dispatch(k)` runs `k.run()` compiled for the widest x86 vector
//! extension the CPU reports (AVX-512F, then AVX2), or for the baseline
//! target elsewhere. A kernel's body is plain lane-wise integer code marked
//! `#[inline(always)]`, so the compiler vectorises it inside each variant;
//! integer results do not depend on the variant, only the speed does.

/// A loop to compile once per vector extension.
pub(super) trait Kernel {
    type Output;
    /// The loop; implementations mark it `#[inline(always)]` so that it is
    /// compiled inside the dispatching variant.
    fn run(self) -> Self::Output;
}

/// Runs `k` in the widest variant this CPU supports.
pub(super) fn dispatch<K: Kernel>(k: K) -> K::Output {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU reported AVX-512F just above.
            return unsafe { avx512(k) };
        }
        if std::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU reported AVX2 just above.
            return unsafe { avx2(k) };
        }
    }
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn avx512<K: Kernel>(k: K) -> K::Output {
    k.run()
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn avx2<K: Kernel>(k: K) -> K::Output {
    k.run()
}
