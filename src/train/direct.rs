//! Register kernels of a weighted op for small channel counts, without the
//! gathered matrix of `conv`'s GEMM path:
//!
//! * `scatter_forward` / `scatter_weight_grad` push every non-zero input
//!   value through the projection's forward tables (the event engine's
//!   direction): `acc[o] += v * w[k][c]` and `dw[k][c] += v * g[o]`. Their
//!   work is proportional to the non-zero input values, which is what makes
//!   spike maps (a few percent of the values at full resolution) cheap.
//! * `gather_input_grad` computes `dx[s][c] = sum_(o, k) w[k][c] . g[o]`
//!   for each needed input site with one register accumulator per input
//!   channel (`acc[c][:] += w[k][c][:] * g[o][:]`, lanes summed at the end),
//!   so the gradient row is read once per tap and never copied.
//!
//! Shape contract: as `conv` (channels-last maps, weights `[k][c_in][c_out]`,
//! `active[s]` marking input rows with a non-zero value, `g_live[o]` rows of
//! `g` with one); every kernel *adds* into its output. Sums run over sites
//! in raster order and taps in table order, a fixed order for given data, so
//! results do not depend on the thread count. The summation order differs
//! from the GEMM path's, so the two agree to rounding, not bit for bit
//! (tested against each other and against finite differences).
//!
//! Channel counts are compile-time constants for the sizes the models use
//! (so a row is a few vector registers), with a slice loop for the others.
//! The kernels are AVX2 + FMA intrinsics picked at run time (the input
//! gradient also in an AVX-512 build, whose 32 registers hold the larger
//! accumulators), with portable loops for other CPUs. `conv::ConvPlan`
//! decides per call whether they or the GEMM path run.

use crate::graph::Projection;

/// Runs `$body` for every source site `$s` of projection `$p` marked in
/// `$marked`, raster order, with `$links` the site's forward links as
/// `(flat kernel index, destination site)`, in (z, y, x) table order. The
/// (z, y) part of the links is built once per source row of x, and no
/// division is done per site. (A macro rather than a callback, so that the
/// body is compiled inside the kernels built for the vector extensions.)
macro_rules! for_each_source {
    ($p:expr, $marked:expr, |$s:ident, $links:ident| $body:block) => {{
        let mut $links: Vec<(usize, usize)> = Vec::new();
        for_each_source!($p, $marked, |$s, zy, lx| {
            $links.clear();
            for &(kb, ob) in zy {
                for &(ox, kxx) in lx {
                    $links.push((kb + kxx as usize, ob + ox as usize));
                }
            }
            $body
        })
    }};
    // The same with the links left in two factors: `$zy` the (z, y) part
    // as (flat kernel base, destination row base) and `$lx` the x axis's
    // forward links, so that a body can walk the links without a list.
    ($p:expr, $marked:expr, |$s:ident, $zy:ident, $lx:ident| $body:block) => {{
        let p: &Projection = $p;
        let marked: &[bool] = $marked;
        let [sz, sy, sx] = p.src_grid.dims();
        let [_, dy, dx] = p.dst_grid.dims();
        let [_, ky, kx] = p.kernel.size;
        assert!(marked.len() >= sz * sy * sx);
        let mut zy: Vec<(usize, usize)> = Vec::new();
        for z in 0..sz {
            for y in 0..sy {
                let base = (z * sy + y) * sx;
                if !marked[base..base + sx].contains(&true) {
                    continue;
                }
                zy.clear();
                for &(oz, kz) in p.fwd[0].of(z) {
                    for &(oy, kyy) in p.fwd[1].of(y) {
                        zy.push((
                            (kz as usize * ky + kyy as usize) * kx,
                            (oz as usize * dy + oy as usize) * dx,
                        ));
                    }
                }
                for x in 0..sx {
                    let $s = base + x;
                    if !marked[$s] {
                        continue;
                    }
                    let $zy: &[(usize, usize)] = &zy;
                    let $lx = p.fwd[2].of(x);
                    $body
                }
            }
        }
    }};
}

/// `d[..] += v * s[..]` over `N` lanes (`N = 0`: the slices' length),
/// eight at a time with AVX2 + FMA when the CPU has them (`simd`).
#[inline(always)]
fn axpy<const N: usize>(d: &mut [f32], s: &[f32], v: f32, simd: bool) {
    let n = if N > 0 { N } else { d.len().min(s.len()) };
    let (d, s) = (&mut d[..n], &s[..n]);
    #[cfg(target_arch = "x86_64")]
    if simd {
        // SAFETY: `simd` is set only when the CPU has AVX2 and FMA; both
        // slices hold `n` values.
        unsafe { x86::axpy(d.as_mut_ptr(), s.as_ptr(), v, n) };
        return;
    }
    let _ = simd;
    for (a, b) in d.iter_mut().zip(s) {
        *a += v * b;
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// `d[..n] += v * s[..n]`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn axpy(d: *mut f32, s: *const f32, v: f32, n: usize) {
        let vv = _mm256_set1_ps(v);
        let mut i = 0;
        while i + 8 <= n {
            let p = d.add(i);
            _mm256_storeu_ps(
                p,
                _mm256_fmadd_ps(vv, _mm256_loadu_ps(s.add(i)), _mm256_loadu_ps(p)),
            );
            i += 8;
        }
        while i < n {
            *d.add(i) += v * *s.add(i);
            i += 1;
        }
    }

    /// `acc[..8 n8] += sum over (cc, v) of v * w[cc..cc + 8 n8]`, the row
    /// held in registers across the sum.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn row_fma(acc: *mut f32, w: *const f32, nz: &[(usize, f32)], n8: usize) {
        match n8 {
            1 => row_fma_n::<1>(acc, w, nz),
            2 => row_fma_n::<2>(acc, w, nz),
            4 => row_fma_n::<4>(acc, w, nz),
            _ => {
                for j in 0..n8 {
                    row_fma_n::<1>(acc.add(8 * j), w.add(8 * j), nz);
                }
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_fma_n<const N: usize>(acc: *mut f32, w: *const f32, nz: &[(usize, f32)]) {
        let mut a = [_mm256_setzero_ps(); N];
        for (j, v) in a.iter_mut().enumerate() {
            *v = _mm256_loadu_ps(acc.add(8 * j));
        }
        for &(cc, v) in nz {
            let vv = _mm256_set1_ps(v);
            for (j, r) in a.iter_mut().enumerate() {
                *r = _mm256_fmadd_ps(vv, _mm256_loadu_ps(w.add(cc + 8 * j)), *r);
            }
        }
        for (j, v) in a.iter().enumerate() {
            _mm256_storeu_ps(acc.add(8 * j), *v);
        }
    }

    /// Per input channel `c`, `acc[c][..] += w[c * 8 * N8..][..] * g[..]`
    /// (`N8` vectors of eight lanes).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dot_step<const CI: usize, const N8: usize>(
        acc: &mut [[__m256; N8]; CI],
        w: *const f32,
        g: *const f32,
    ) {
        let mut gv = [_mm256_setzero_ps(); N8];
        for (j, v) in gv.iter_mut().enumerate() {
            *v = _mm256_loadu_ps(g.add(8 * j));
        }
        for (c, a) in acc.iter_mut().enumerate() {
            for (j, v) in a.iter_mut().enumerate() {
                *v = _mm256_fmadd_ps(_mm256_loadu_ps(w.add((c * N8 + j) * 8)), gv[j], *v);
            }
        }
    }

    /// `out[c] += sum of the lanes of acc[c]`: the `N8` vectors of a
    /// channel added in order, then the lanes by the tree
    /// `((l0 + l4) + (l2 + l6)) + ((l1 + l5) + (l3 + l7))`. Eight channels
    /// at a time are summed together (`hsum8`, the same additions on
    /// transposed vectors), the rest one by one (`hsum1`).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dot_finish<const CI: usize, const N8: usize>(
        acc: &[[__m256; N8]; CI],
        out: &mut [f32],
    ) {
        let out = &mut out[..CI];
        let mut c = 0;
        while c + 8 <= CI {
            let mut v = [_mm256_setzero_ps(); 8];
            for (i, x) in v.iter_mut().enumerate() {
                *x = row_sum(&acc[c + i]);
            }
            let o = out[c..c + 8].as_mut_ptr();
            // SAFETY: `out[c..c + 8]` holds eight values.
            _mm256_storeu_ps(o, _mm256_add_ps(_mm256_loadu_ps(o), hsum8(v)));
            c += 8;
        }
        while c < CI {
            out[c] += hsum1(row_sum(&acc[c]));
            c += 1;
        }
    }

    /// `a[0] + a[1] + ...`, in order. (Functions rather than closures here,
    /// so that they are compiled with AVX2 too.)
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_sum<const N8: usize>(a: &[__m256; N8]) -> __m256 {
        let mut v = a[0];
        for x in &a[1..] {
            v = _mm256_add_ps(v, *x);
        }
        v
    }

    /// `[a's l0..l3 + l4..l7 | b's]`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn halves(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(
            _mm256_permute2f128_ps(a, b, 0x20),
            _mm256_permute2f128_ps(a, b, 0x31),
        )
    }

    /// Per 128-bit half: `[a0 + a2, a1 + a3, b0 + b2, b1 + b3]`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn pairs(a: __m256, b: __m256) -> __m256 {
        _mm256_add_ps(
            _mm256_shuffle_ps(a, b, 0b01_00_01_00),
            _mm256_shuffle_ps(a, b, 0b11_10_11_10),
        )
    }

    /// The lane sum of `v` by the tree of `dot_finish`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn hsum1(v: __m256) -> f32 {
        let h = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let h = _mm_add_ps(h, _mm_movehl_ps(h, h));
        let h = _mm_add_ss(h, _mm_shuffle_ps(h, h, 1));
        _mm_cvtss_f32(h)
    }

    /// Lane `c` = `hsum1(v[c])`, the same additions (IEEE addition is
    /// commutative, so only the pairing matters) on vectors that hold
    /// several channels' partial sums, about a third of the instructions
    /// of eight `hsum1`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn hsum8(v: [__m256; 8]) -> __m256 {
        // s = l0..l3 + l4..l7: [s of channel 0 | s of channel 1], ...
        let (p01, p23) = (halves(v[0], v[1]), halves(v[2], v[3]));
        let (p45, p67) = (halves(v[4], v[5]), halves(v[6], v[7]));
        // t0 = s0 + s2, t1 = s1 + s3: per 128-bit half [t0, t1 of channel
        // 0, t0, t1 of channel 2 | the same of 1 and 3].
        let (q0, q4) = (pairs(p01, p23), pairs(p45, p67));
        // t0 + t1: channels [0, 2, 4, 6 | 1, 3, 5, 7].
        let r = _mm256_add_ps(
            _mm256_shuffle_ps(q0, q4, 0b10_00_10_00),
            _mm256_shuffle_ps(q0, q4, 0b11_01_11_01),
        );
        let (lo, hi) = (_mm256_castps256_ps128(r), _mm256_extractf128_ps(r, 1));
        _mm256_set_m128(_mm_unpackhi_ps(lo, hi), _mm_unpacklo_ps(lo, hi))
    }
}

/// Per active source row: its non-zero values as `(c * c_out, v)` (the
/// offset of the weight row within a tap) and its links as
/// `(k * c_in * c_out, o * c_out)` (the offsets of the tap's weights and of
/// the destination row), checked against the slices once here so that the
/// kernels' inner loops index without further checks.
struct Pushes {
    nz: Vec<(usize, f32)>,
    links: Vec<(usize, usize)>,
}

impl Pushes {
    fn new() -> Self {
        Pushes {
            nz: Vec::new(),
            links: Vec::new(),
        }
    }

    /// Fills the lists for source `s` with the links in their two factors
    /// (`for_each_source`'s `zy` and `lx`), in table order; false when the
    /// row has no non-zero.
    #[inline(always)]
    fn load(
        &mut self,
        p: &Projection,
        x: &[f32],
        s: usize,
        zy: &[(usize, usize)],
        lx: &[(u32, u32)],
        dst_len: usize,
    ) -> bool {
        let (ci, co) = (p.c_in, p.c_out);
        self.nz.clear();
        for (c, &v) in x[s * ci..(s + 1) * ci].iter().enumerate() {
            if v != 0.0 {
                self.nz.push((c * co, v));
            }
        }
        if self.nz.is_empty() {
            return false;
        }
        self.links.clear();
        for &(kb, ob) in zy {
            for &(ox, kxx) in lx {
                let (k, o) = (kb + kxx as usize, ob + ox as usize);
                assert!((o + 1) * co <= dst_len, "a link leaves the destination map");
                self.links.push((k * ci * co, o * co));
            }
        }
        true
    }
}

#[inline(always)]
fn scatter_forward_body<const CO: usize>(
    p: &Projection,
    x: &[f32],
    active: &[bool],
    w: &[f32],
    _unused: &[bool],
    acc: &mut [f32],
    simd: bool,
) {
    let co = if CO > 0 { CO } else { p.c_out };
    let taps_len = p.kernel.size.iter().product::<usize>() * p.c_in * co;
    assert!(w.len() >= taps_len && x.len() >= active.len() * p.c_in);
    let mut q = Pushes::new();
    for_each_source!(p, active, |s, zy, lx| {
        if !q.load(p, x, s, zy, lx, acc.len()) {
            continue;
        }
        for &(kk, oo) in &q.links {
            let a = &mut acc[oo..oo + co];
            let wk = &w[kk..kk + p.c_in * co];
            #[cfg(target_arch = "x86_64")]
            if simd && co % 8 == 0 {
                // SAFETY: AVX2 + FMA are present (`simd`); `a` holds `co`
                // values and every `c * co` offset of `q.nz` leaves `co`
                // values in `wk`.
                unsafe { x86::row_fma(a.as_mut_ptr(), wk.as_ptr(), &q.nz, co / 8) };
                continue;
            }
            for &(cc, v) in &q.nz {
                axpy::<CO>(a, &wk[cc..cc + co], v, simd);
            }
        }
    });
}

#[inline(always)]
fn scatter_weight_body<const CO: usize>(
    p: &Projection,
    x: &[f32],
    active: &[bool],
    g: &[f32],
    g_live: &[bool],
    dw: &mut [f32],
    simd: bool,
) {
    let co = if CO > 0 { CO } else { p.c_out };
    let mut q = Pushes::new();
    for_each_source!(p, active, |s, zy, lx| {
        if !q.load(p, x, s, zy, lx, g.len()) {
            continue;
        }
        for &(kk, oo) in &q.links {
            if !g_live[oo / co] {
                continue;
            }
            let gr = &g[oo..oo + co];
            let dk = &mut dw[kk..kk + p.c_in * co];
            for &(cc, v) in &q.nz {
                axpy::<CO>(&mut dk[cc..cc + co], gr, v, simd);
            }
        }
    });
}

/// Instantiates `gather_input_body` for a set of target features.
macro_rules! gather_input_variant {
    ($name:ident, $features:literal, $doc:literal) => {
        #[doc = $doc]
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        unsafe fn $name<const CI: usize, const N8: usize>(
            p: &Projection,
            g: &[f32],
            g_live: &[bool],
            w: &[f32],
            need: &[bool],
            dx: &mut [f32],
        ) {
            gather_input_body::<CI, N8>(p, g, g_live, w, need, dx)
        }
    };
}

gather_input_variant!(
    gather_input_512,
    "avx2,fma,avx512f,avx512vl",
    "`gather_input_body` for AVX-512 (32 vector registers, so the \
     accumulators of the larger sizes do not spill)."
);
gather_input_variant!(
    gather_input_256,
    "avx2,fma",
    "`gather_input_body` for AVX2 + FMA."
);

/// `dx` rows of the needed sites, `CI` input channels, `8 * N8` output
/// channels; the caller guarantees AVX2 + FMA.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn gather_input_body<const CI: usize, const N8: usize>(
    p: &Projection,
    g: &[f32],
    g_live: &[bool],
    w: &[f32],
    need: &[bool],
    dx: &mut [f32],
) {
    use std::arch::x86_64::_mm256_setzero_ps;
    let co = 8 * N8;
    assert!(g.len() >= g_live.len() * co && w.len().is_multiple_of(CI * co));
    let taps = w.len() / (CI * co);
    for_each_source!(p, need, |s, zy, lx| {
        let mut acc = [[_mm256_setzero_ps(); N8]; CI];
        let mut any = false;
        // The links in table order, walked in their two factors rather
        // than copied into a list first (that copy was a fifth of this
        // kernel's time).
        for &(kb, ob) in zy {
            for &(ox, kxx) in lx {
                let (k, o) = (kb + kxx as usize, ob + ox as usize);
                if !g_live[o] {
                    continue;
                }
                assert!(k < taps);
                any = true;
                // SAFETY: `k < taps` and `o < g_live.len()` bound both reads
                // (asserted above).
                x86::dot_step::<CI, N8>(
                    &mut acc,
                    w.as_ptr().add(k * CI * co),
                    g.as_ptr().add(o * co),
                );
            }
        }
        if any {
            x86::dot_finish::<CI, N8>(&acc, &mut dx[s * CI..(s + 1) * CI]);
        }
    });
}

/// The portable version of `gather_input_x86`.
fn gather_input_portable(
    p: &Projection,
    g: &[f32],
    g_live: &[bool],
    w: &[f32],
    need: &[bool],
    dx: &mut [f32],
) {
    let (ci, co) = (p.c_in, p.c_out);
    for_each_source!(p, need, |s, ls| {
        for &(k, o) in &ls {
            if !g_live[o] {
                continue;
            }
            let gr = &g[o * co..(o + 1) * co];
            for c in 0..ci {
                let r = (k * ci + c) * co;
                dx[s * ci + c] += w[r..r + co].iter().zip(gr).map(|(a, b)| a * b).sum::<f32>();
            }
        }
    });
}

/// Instantiates a scatter body for AVX2 + FMA (picked at run time) and for
/// portable code.
macro_rules! scatter_entry {
    ($name:ident, $body:ident, $x86:ident, $doc:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        unsafe fn $x86<const CO: usize>(
            p: &Projection,
            x: &[f32],
            active: &[bool],
            m: &[f32],
            live: &[bool],
            out: &mut [f32],
        ) {
            $body::<CO>(p, x, active, m, live, out, true)
        }

        #[doc = $doc]
        pub fn $name(
            p: &Projection,
            x: &[f32],
            active: &[bool],
            m: &[f32],
            live: &[bool],
            out: &mut [f32],
        ) {
            fn run<const CO: usize>(
                p: &Projection,
                x: &[f32],
                active: &[bool],
                m: &[f32],
                live: &[bool],
                out: &mut [f32],
            ) {
                #[cfg(target_arch = "x86_64")]
                if simd() {
                    // SAFETY: the CPU has AVX2 and FMA.
                    return unsafe { $x86::<CO>(p, x, active, m, live, out) };
                }
                $body::<CO>(p, x, active, m, live, out, false)
            }
            match p.c_out {
                8 => run::<8>(p, x, active, m, live, out),
                16 => run::<16>(p, x, active, m, live, out),
                32 => run::<32>(p, x, active, m, live, out),
                64 => run::<64>(p, x, active, m, live, out),
                _ => run::<0>(p, x, active, m, live, out),
            }
        }
    };
}

scatter_entry!(
    scatter_forward_all,
    scatter_forward_body,
    scatter_forward_x86,
    "`acc += conv(x)` by pushing the non-zero values of `x` (`live` unused)."
);
scatter_entry!(
    scatter_weight_grad,
    scatter_weight_body,
    scatter_weight_x86,
    "`dw += dL/dw` by pushing the non-zero values of `x` against `g` \
     (`m`), whose non-zero rows `live` marks."
);

/// `acc += conv(x)` by pushing the non-zero values of `x`.
pub fn scatter_forward(p: &Projection, x: &[f32], active: &[bool], w: &[f32], acc: &mut [f32]) {
    scatter_forward_all(p, x, active, w, &[], acc)
}

/// Whether `gather_input_grad` has a kernel for `c_in x c_out`: the
/// accumulators (`c_in * c_out` values, 16 vectors of eight) must fit in
/// the AVX2 registers.
pub fn has_input_kernel(c_in: usize, c_out: usize) -> bool {
    matches!((c_in, c_out), (4, 8) | (8, 8) | (8, 16) | (16, 8))
}

/// `dx += dL/dx` at the input sites marked in `need`, `w` in the forward
/// layout `[k][c_in][c_out]`. Only for the sizes `has_input_kernel` accepts
/// (others: `false`, nothing done).
pub fn gather_input_grad(
    p: &Projection,
    g: &[f32],
    g_live: &[bool],
    w: &[f32],
    need: &[bool],
    dx: &mut [f32],
) -> bool {
    if !has_input_kernel(p.c_in, p.c_out) {
        return false;
    }
    #[cfg(target_arch = "x86_64")]
    if simd() {
        // SAFETY: the CPU has AVX2 and FMA.
        let wide =
            std::is_x86_feature_detected!("avx512f") && std::is_x86_feature_detected!("avx512vl");
        macro_rules! go {
            ($ci:literal, $n8:literal) => {
                if wide {
                    gather_input_512::<$ci, $n8>(p, g, g_live, w, need, dx)
                } else {
                    gather_input_256::<$ci, $n8>(p, g, g_live, w, need, dx)
                }
            };
        }
        unsafe {
            match (p.c_in, p.c_out) {
                (4, 8) => go!(4, 1),
                (8, 8) => go!(8, 1),
                (8, 16) => go!(8, 2),
                _ => go!(16, 1),
            }
        }
        return true;
    }
    gather_input_portable(p, g, g_live, w, need, dx);
    true
}

/// Whether the CPU has AVX2 and FMA (the vector kernels' extensions).
#[inline]
fn simd() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::x86;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::arch::x86_64::*;

    /// Random lanes with cancellations, signed zeros, subnormals and values
    /// far apart in magnitude, so that a changed pairing shows in the bits.
    fn lanes(r: &mut ChaCha8Rng) -> [f32; 8] {
        std::array::from_fn(|_| match r.gen_range(0..8) {
            0 => 0.0,
            1 => -0.0,
            2 => f32::from_bits(r.gen_range(1..0x0080_0000)),
            3 => r.gen_range(-1.0f32..1.0) * 1e30,
            4 => 1.0 + f32::EPSILON * r.gen_range(0..4) as f32,
            _ => r.gen_range(-4.0f32..4.0),
        })
    }

    #[test]
    fn transposed_lane_sums_equal_one_channel_at_a_time_bit_for_bit() {
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            return;
        }
        let mut r = ChaCha8Rng::seed_from_u64(11);
        for _ in 0..2000 {
            let l: [[f32; 8]; 8] = std::array::from_fn(|_| lanes(&mut r));
            let want: Vec<u32> = l
                .iter()
                .map(|v| {
                    (((v[0] + v[4]) + (v[2] + v[6])) + ((v[1] + v[5]) + (v[3] + v[7]))).to_bits()
                })
                .collect();
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            let (one, eight) = unsafe {
                let v: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(l[i].as_ptr()));
                let one: Vec<u32> = v.iter().map(|&x| x86::hsum1(x).to_bits()).collect();
                let mut e = [0.0f32; 8];
                _mm256_storeu_ps(e.as_mut_ptr(), x86::hsum8(v));
                (one, e.map(f32::to_bits).to_vec())
            };
            assert_eq!(one, want);
            assert_eq!(eight, want);
        }
    }

    #[test]
    fn dot_finish_adds_each_channels_sum_to_its_output() {
        if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
            return;
        }
        let mut r = ChaCha8Rng::seed_from_u64(12);
        for _ in 0..200 {
            let l: Vec<[f32; 8]> = (0..16 * 2).map(|_| lanes(&mut r)).collect();
            let base: Vec<f32> = (0..16).map(|_| lanes(&mut r)[0]).collect();
            let tree =
                |v: &[f32; 8]| ((v[0] + v[4]) + (v[2] + v[6])) + ((v[1] + v[5]) + (v[3] + v[7]));
            // SAFETY: the CPU has AVX2 and FMA (checked above).
            unsafe {
                let ld = |i: usize| _mm256_loadu_ps(l[i].as_ptr());
                // 16 channels of two vectors (8 x 16's layout, doubled) and 4 of one.
                let acc16: [[__m256; 2]; 16] = std::array::from_fn(|c| [ld(2 * c), ld(2 * c + 1)]);
                let mut out = base.clone();
                x86::dot_finish::<16, 2>(&acc16, &mut out);
                for c in 0..16 {
                    let s: [f32; 8] = std::array::from_fn(|j| l[2 * c][j] + l[2 * c + 1][j]);
                    assert_eq!(
                        out[c].to_bits(),
                        (base[c] + tree(&s)).to_bits(),
                        "channel {c}"
                    );
                }
                let acc4: [[__m256; 1]; 4] = std::array::from_fn(|c| [ld(c)]);
                let mut out = base[..4].to_vec();
                x86::dot_finish::<4, 1>(&acc4, &mut out);
                for c in 0..4 {
                    assert_eq!(out[c].to_bits(), (base[c] + tree(&l[c])).to_bits());
                }
            }
        }
    }
}
