//! SIMD microkernels for the tiny per-head products of attention step mode (M ≈ 8 rows):
//! register-tiled FMA GEMM over a segmented inner dimension (AVX-512: 8×32 tiles; AVX2 + FMA:
//! up to 6×16 tiles), vectorized exp / softmax.
//!
//! The lag term of STA (docs/sta.md §5, paper eq. 2), Σ_j A_{t−j} E_j, is one
//! `[M, (k+1)N] × [(k+1)N, ds]` product here: the caller lays the A ring out as `[M][slot][N]`
//! and passes a contiguous window of the (reversed, doubled) lag embeddings as the B operand.
//! Every entry point dispatches on the active level (`crate::cpu::vector_isa`, so the
//! `CROSTA_ISA` cap applies) and has a scalar fallback.

use crate::cpu::Isa;

/// One segment of the inner dimension: `out += a[m×p] (row stride lda) · b[p×n] (row stride ldb)`.
#[derive(Clone, Copy)]
pub(crate) struct Seg<'a> {
    /// Left operand, row-major with stride `lda`.
    pub a: &'a [f32],
    /// Row stride of `a`.
    pub lda: usize,
    /// Right operand, row-major with stride `ldb`.
    pub b: &'a [f32],
    /// Row stride of `b`.
    pub ldb: usize,
    /// Inner length of this segment.
    pub p: usize,
}

/// `out[i*ldo + c] += Σ_seg Σ_l seg.a[i*lda + l] · seg.b[l*ldb + c]` for i < m, c < n.
pub(crate) fn gemm_segs(out: &mut [f32], ldo: usize, m: usize, n: usize, segs: &[Seg]) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(out.len() >= (m - 1) * ldo + n, "gemm_segs: out too short");
    for s in segs {
        if s.p == 0 {
            continue;
        }
        assert!(
            s.a.len() >= (m - 1) * s.lda + s.p && s.b.len() >= (s.p - 1) * s.ldb + n,
            "gemm_segs: operand too short"
        );
    }
    #[cfg(target_arch = "x86_64")]
    match crate::cpu::vector_isa() {
        // SAFETY: the level is available on this CPU; all accesses are within the lengths
        // asserted above.
        Isa::Avx512 => return unsafe { avx::gemm_segs(out, ldo, m, n, segs) },
        Isa::Avx2 => return unsafe { avx2::gemm_segs(out, ldo, m, n, segs) },
        _ => {}
    }
    for s in segs {
        for i in 0..m {
            for l in 0..s.p {
                let x = s.a[i * s.lda + l];
                let br = &s.b[l * s.ldb..l * s.ldb + n];
                for (o, &y) in out[i * ldo..i * ldo + n].iter_mut().zip(br) {
                    *o += x * y;
                }
            }
        }
    }
}

/// `out[m×n] += a[m×p] · b[p×n]` (all contiguous).
#[inline]
pub(crate) fn gemm(out: &mut [f32], a: &[f32], b: &[f32], m: usize, p: usize, n: usize) {
    gemm_segs(
        out,
        n,
        m,
        n,
        &[Seg {
            a,
            lda: p,
            b,
            ldb: n,
            p,
        }],
    );
}

/// `dst[c×r] = src[r×c]ᵀ`.
#[inline]
pub(crate) fn transpose(dst: &mut [f32], src: &[f32], r: usize, c: usize) {
    for i in 0..r {
        for j in 0..c {
            dst[j * r + i] = src[i * c + j];
        }
    }
}

/// Row-wise softmax of `scale · x` for `x` `[rows, cols]` with row stride `ld`, in place.
pub(crate) fn softmax_scaled(x: &mut [f32], rows: usize, cols: usize, ld: usize, scale: f32) {
    assert!(rows == 0 || x.len() >= (rows - 1) * ld + cols);
    #[cfg(target_arch = "x86_64")]
    match crate::cpu::vector_isa() {
        // SAFETY: the level is available on this CPU; bounds asserted above.
        Isa::Avx512 => return unsafe { avx::softmax_scaled(x, rows, cols, ld, scale) },
        Isa::Avx2 => return unsafe { avx2::softmax_scaled(x, rows, cols, ld, scale) },
        _ => {}
    }
    for r in 0..rows {
        let row = &mut x[r * ld..r * ld + cols];
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for v in row.iter_mut() {
            *v = crate::ops::fastmath::exp_f32((*v - mx) * scale);
        }
        let sum: f32 = row.iter().sum();
        let inv = 1.0 / sum;
        row.iter_mut().for_each(|v| *v *= inv);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx {
    #![allow(clippy::needless_range_loop, clippy::excessive_precision)]
    use super::Seg;
    use std::arch::x86_64::*;

    #[inline(always)]
    fn mask(w: usize) -> __mmask16 {
        if w >= 16 {
            0xFFFF
        } else {
            ((1u32 << w) - 1) as __mmask16
        }
    }

    /// One MR × (16·NV) output tile at (row0, col0); `mk` masks the valid columns.
    #[inline(always)]
    unsafe fn tile<const MR: usize, const NV: usize>(
        out: *mut f32,
        ldo: usize,
        row0: usize,
        col0: usize,
        mk: [__mmask16; 2],
        segs: &[Seg],
    ) {
        let mut acc = [[_mm512_setzero_ps(); NV]; MR];
        for s in segs {
            let a = s.a.as_ptr().add(row0 * s.lda);
            let b = s.b.as_ptr().add(col0);
            let (lda, ldb) = (s.lda, s.ldb);
            for l in 0..s.p {
                let br = b.add(l * ldb);
                let mut bv = [_mm512_setzero_ps(); NV];
                for v in 0..NV {
                    bv[v] = _mm512_maskz_loadu_ps(mk[v], br.add(16 * v));
                }
                for r in 0..MR {
                    let av = _mm512_set1_ps(*a.add(r * lda + l));
                    for v in 0..NV {
                        acc[r][v] = _mm512_fmadd_ps(av, bv[v], acc[r][v]);
                    }
                }
            }
        }
        for r in 0..MR {
            let o = out.add((row0 + r) * ldo + col0);
            for v in 0..NV {
                let p = o.add(16 * v);
                let cur = _mm512_maskz_loadu_ps(mk[v], p);
                _mm512_mask_storeu_ps(p, mk[v], _mm512_add_ps(cur, acc[r][v]));
            }
        }
    }

    #[inline(always)]
    unsafe fn rows<const NV: usize>(
        out: *mut f32,
        ldo: usize,
        m: usize,
        col0: usize,
        mk: [__mmask16; 2],
        segs: &[Seg],
    ) {
        let mut r = 0;
        while r + 8 <= m {
            tile::<8, NV>(out, ldo, r, col0, mk, segs);
            r += 8;
        }
        match m - r {
            0 => {}
            1 => tile::<1, NV>(out, ldo, r, col0, mk, segs),
            2 => tile::<2, NV>(out, ldo, r, col0, mk, segs),
            3 => tile::<3, NV>(out, ldo, r, col0, mk, segs),
            4 => tile::<4, NV>(out, ldo, r, col0, mk, segs),
            5 => tile::<5, NV>(out, ldo, r, col0, mk, segs),
            6 => tile::<6, NV>(out, ldo, r, col0, mk, segs),
            _ => tile::<7, NV>(out, ldo, r, col0, mk, segs),
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn gemm_segs(out: &mut [f32], ldo: usize, m: usize, n: usize, segs: &[Seg]) {
        let o = out.as_mut_ptr();
        let mut c = 0;
        while c < n {
            let w = (n - c).min(32);
            if w > 16 {
                rows::<2>(o, ldo, m, c, [0xFFFF, mask(w - 16)], segs);
            } else {
                rows::<1>(o, ldo, m, c, [mask(w), 0], segs);
            }
            c += 32;
        }
    }

    /// exp(x) for x ≤ ~88 (Cephes expf polynomial, ≈ 1–2 ulp); x < −80 gives exactly 0 so
    /// softmax never produces denormals (which would slow every later FMA).
    #[inline(always)]
    pub(super) unsafe fn exp_ps(x: __m512) -> __m512 {
        let tiny = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(x, _mm512_set1_ps(-80.0));
        let x = _mm512_max_ps(x, _mm512_set1_ps(-87.0));
        let x = _mm512_min_ps(x, _mm512_set1_ps(88.0));
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E)),
        );
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_359_4), x);
        let r = _mm512_fnmadd_ps(n, _mm512_set1_ps(-2.121_944_4e-4), r);
        let mut y = _mm512_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            1.666_666_5e-1,
            5.000_000_1e-1,
        ] {
            y = _mm512_fmadd_ps(y, r, _mm512_set1_ps(c));
        }
        let r2 = _mm512_mul_ps(r, r);
        y = _mm512_fmadd_ps(y, r2, _mm512_add_ps(r, _mm512_set1_ps(1.0)));
        _mm512_maskz_mov_ps(!tiny, _mm512_scalef_ps(y, n))
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn softmax_scaled(
        x: &mut [f32],
        rows: usize,
        cols: usize,
        ld: usize,
        scale: f32,
    ) {
        let sc = _mm512_set1_ps(scale);
        for r in 0..rows {
            let p = x.as_mut_ptr().add(r * ld);
            let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
            let mut c = 0;
            while c < cols {
                let mk = mask(cols - c);
                let v = _mm512_mask_loadu_ps(_mm512_set1_ps(f32::NEG_INFINITY), mk, p.add(c));
                mx = _mm512_max_ps(mx, v);
                c += 16;
            }
            let mxv = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
            let mut sum = _mm512_setzero_ps();
            c = 0;
            while c < cols {
                let mk = mask(cols - c);
                let v = _mm512_maskz_loadu_ps(mk, p.add(c));
                let e = exp_ps(_mm512_mul_ps(_mm512_sub_ps(v, mxv), sc));
                let e = _mm512_maskz_mov_ps(mk, e);
                sum = _mm512_add_ps(sum, e);
                _mm512_mask_storeu_ps(p.add(c), mk, e);
                c += 16;
            }
            let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
            c = 0;
            while c < cols {
                let mk = mask(cols - c);
                let v = _mm512_maskz_loadu_ps(mk, p.add(c));
                _mm512_mask_storeu_ps(p.add(c), mk, _mm512_mul_ps(v, inv));
                c += 16;
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    //! The AVX2 + FMA versions of [`super::avx`]: 8-lane vectors, 16 ymm registers, so tiles
    //! of up to 6 rows × 16 columns (12 accumulators, two B vectors and a broadcast).
    #![allow(clippy::needless_range_loop, clippy::excessive_precision)]
    use super::Seg;
    use std::arch::x86_64::*;

    /// Lane mask (all-ones lanes first) selecting the low `n` of 8 lanes.
    #[inline(always)]
    unsafe fn mask8(n: usize) -> __m256i {
        const M: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
        _mm256_loadu_si256(M.as_ptr().add(8 - n.min(8)) as *const __m256i)
    }

    /// Loads 8 floats, or the low lanes under `mk` when not `FULL`.
    #[inline(always)]
    unsafe fn load<const FULL: bool>(p: *const f32, mk: __m256i) -> __m256 {
        if FULL {
            _mm256_loadu_ps(p)
        } else {
            _mm256_maskload_ps(p, mk)
        }
    }

    /// One MR × (8·NV) output tile at (row0, col0); `mk` masks the valid columns of each
    /// vector (all lanes when `FULL`).
    #[inline(always)]
    unsafe fn tile<const MR: usize, const NV: usize, const FULL: bool>(
        out: *mut f32,
        ldo: usize,
        row0: usize,
        col0: usize,
        mk: [__m256i; 2],
        segs: &[Seg],
    ) {
        let mut acc = [[_mm256_setzero_ps(); NV]; MR];
        for s in segs {
            let a = s.a.as_ptr().add(row0 * s.lda);
            let b = s.b.as_ptr().add(col0);
            let (lda, ldb) = (s.lda, s.ldb);
            for l in 0..s.p {
                let br = b.add(l * ldb);
                let mut bv = [_mm256_setzero_ps(); NV];
                for v in 0..NV {
                    bv[v] = load::<FULL>(br.add(8 * v), mk[v]);
                }
                for r in 0..MR {
                    let av = _mm256_set1_ps(*a.add(r * lda + l));
                    for v in 0..NV {
                        acc[r][v] = _mm256_fmadd_ps(av, bv[v], acc[r][v]);
                    }
                }
            }
        }
        for r in 0..MR {
            let o = out.add((row0 + r) * ldo + col0);
            for v in 0..NV {
                let p = o.add(8 * v);
                let sum = _mm256_add_ps(load::<FULL>(p, mk[v]), acc[r][v]);
                if FULL {
                    _mm256_storeu_ps(p, sum);
                } else {
                    _mm256_maskstore_ps(p, mk[v], sum);
                }
            }
        }
    }

    /// Every row of one column block, in balanced row tiles of at most 6 (8 rows → 4 + 4).
    #[inline(always)]
    unsafe fn rows<const NV: usize, const FULL: bool>(
        out: *mut f32,
        ldo: usize,
        m: usize,
        col0: usize,
        mk: [__m256i; 2],
        segs: &[Seg],
    ) {
        let rb = m.div_ceil(m.div_ceil(6));
        let mut r = 0;
        while r < m {
            let h = rb.min(m - r);
            match h {
                1 => tile::<1, NV, FULL>(out, ldo, r, col0, mk, segs),
                2 => tile::<2, NV, FULL>(out, ldo, r, col0, mk, segs),
                3 => tile::<3, NV, FULL>(out, ldo, r, col0, mk, segs),
                4 => tile::<4, NV, FULL>(out, ldo, r, col0, mk, segs),
                5 => tile::<5, NV, FULL>(out, ldo, r, col0, mk, segs),
                _ => tile::<6, NV, FULL>(out, ldo, r, col0, mk, segs),
            }
            r += h;
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn gemm_segs(out: &mut [f32], ldo: usize, m: usize, n: usize, segs: &[Seg]) {
        let o = out.as_mut_ptr();
        let mut c = 0;
        while c < n {
            let w = (n - c).min(16);
            let mk = [mask8(w), mask8(w.saturating_sub(8))];
            match w {
                16 => rows::<2, true>(o, ldo, m, c, mk, segs),
                9..=15 => rows::<2, false>(o, ldo, m, c, mk, segs),
                8 => rows::<1, true>(o, ldo, m, c, mk, segs),
                _ => rows::<1, false>(o, ldo, m, c, mk, segs),
            }
            c += 16;
        }
    }

    /// e^x, lane for lane the same algorithm as `ops::fastmath::exp_f32` (Cephes range
    /// reduction, degree-6 polynomial; clamped to [−87, 88], so no denormals come out).
    #[inline(always)]
    unsafe fn exp_ps(x: __m256) -> __m256 {
        const MAGIC: f32 = 12_582_912.0;
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(-87.0)),
            _mm256_set1_ps(88.0),
        );
        let magic = _mm256_set1_ps(MAGIC);
        let shifted = _mm256_fmadd_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E), magic);
        let n = _mm256_sub_ps(shifted, magic);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut y = _mm256_set1_ps(1.987_569_1e-4);
        for c in [
            1.398_199_9e-3,
            8.333_452e-3,
            4.166_579_6e-2,
            1.666_666_5e-1,
            5.000_000_1e-1,
        ] {
            y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
        }
        let y = _mm256_fmadd_ps(
            y,
            _mm256_mul_ps(r, r),
            _mm256_add_ps(r, _mm256_set1_ps(1.0)),
        );
        // 2^n from the integer left in the low mantissa bits of `shifted`.
        let ni = _mm256_sub_epi32(_mm256_castps_si256(shifted), _mm256_castps_si256(magic));
        let pow2 = _mm256_slli_epi32::<23>(_mm256_add_epi32(ni, _mm256_set1_epi32(127)));
        _mm256_mul_ps(y, _mm256_castsi256_ps(pow2))
    }

    /// Sum of the 8 lanes.
    #[inline(always)]
    unsafe fn hsum(v: __m256) -> f32 {
        let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let d = _mm_add_ps(q, _mm_movehl_ps(q, q));
        _mm_cvtss_f32(_mm_add_ss(d, _mm_shuffle_ps::<1>(d, d)))
    }

    /// Maximum of the 8 lanes.
    #[inline(always)]
    unsafe fn hmax(v: __m256) -> f32 {
        let q = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let d = _mm_max_ps(q, _mm_movehl_ps(q, q));
        _mm_cvtss_f32(_mm_max_ss(d, _mm_shuffle_ps::<1>(d, d)))
    }

    /// Loads the `c`-th 8-lane chunk of a `cols`-wide row (masked past the end: `fill` there).
    #[inline(always)]
    unsafe fn chunk(p: *const f32, c: usize, cols: usize, fill: __m256) -> __m256 {
        if c + 8 <= cols {
            _mm256_loadu_ps(p.add(c))
        } else {
            let mk = mask8(cols - c);
            _mm256_blendv_ps(
                fill,
                _mm256_maskload_ps(p.add(c), mk),
                _mm256_castsi256_ps(mk),
            )
        }
    }

    /// Stores the `c`-th chunk (masked past the end).
    #[inline(always)]
    unsafe fn put(p: *mut f32, c: usize, cols: usize, v: __m256) {
        if c + 8 <= cols {
            _mm256_storeu_ps(p.add(c), v)
        } else {
            _mm256_maskstore_ps(p.add(c), mask8(cols - c), v)
        }
    }

    /// Rows up to this wide keep their exponentials in registers (one store per value; a
    /// masked store read back soon after stalls on store forwarding).
    const HELD: usize = 64;

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn softmax_scaled(
        x: &mut [f32],
        rows: usize,
        cols: usize,
        ld: usize,
        scale: f32,
    ) {
        let sc = _mm256_set1_ps(scale);
        let ninf = _mm256_set1_ps(f32::NEG_INFINITY);
        let zero = _mm256_setzero_ps();
        for r in 0..rows {
            let p = x.as_mut_ptr().add(r * ld);
            let mut mx = ninf;
            for c in (0..cols).step_by(8) {
                mx = _mm256_max_ps(mx, chunk(p, c, cols, ninf));
            }
            let mxv = _mm256_set1_ps(hmax(mx));
            // exp((v − max)·scale), zero past the end of the row.
            let ex = |c: usize| {
                let e = exp_ps(_mm256_mul_ps(
                    _mm256_sub_ps(chunk(p, c, cols, mxv), mxv),
                    sc,
                ));
                if c + 8 <= cols {
                    e
                } else {
                    _mm256_and_ps(e, _mm256_castsi256_ps(mask8(cols - c)))
                }
            };
            let mut sum = zero;
            if cols <= HELD {
                let mut held = [zero; HELD / 8];
                for (i, c) in (0..cols).step_by(8).enumerate() {
                    held[i] = ex(c);
                    sum = _mm256_add_ps(sum, held[i]);
                }
                let inv = _mm256_set1_ps(1.0 / hsum(sum));
                for (i, c) in (0..cols).step_by(8).enumerate() {
                    put(p, c, cols, _mm256_mul_ps(held[i], inv));
                }
            } else {
                for c in (0..cols).step_by(8) {
                    let e = ex(c);
                    sum = _mm256_add_ps(sum, e);
                    put(p, c, cols, e);
                }
                let inv = _mm256_set1_ps(1.0 / hsum(sum));
                for c in (0..cols).step_by(8) {
                    put(p, c, cols, _mm256_mul_ps(chunk(p, c, cols, zero), inv));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::testing::rand_vec as data;

    #[test]
    fn gemm_segs_matches_naive() {
        for &(m, n, p1, p2) in &[
            (8, 64, 16, 16),
            (1, 1, 1, 0),
            (3, 17, 5, 7),
            (13, 33, 9, 1),
            (8, 16, 64, 3),
            (9, 300, 4, 2),
        ] {
            let (lda1, ldb1, ldo) = (p1 + 3, n + 5, n + 2);
            let a1 = data(m * lda1, 1);
            let b1 = data(p1.max(1) * ldb1, 2);
            let a2 = data(m * p2.max(1), 3);
            let b2 = data(p2.max(1) * n, 4);
            let mut out = data(m * ldo, 5);
            let mut want = out.clone();
            for i in 0..m {
                for c in 0..n {
                    let mut acc = 0.0f64;
                    for l in 0..p1 {
                        acc += (a1[i * lda1 + l] * b1[l * ldb1 + c]) as f64;
                    }
                    for l in 0..p2 {
                        acc += (a2[i * p2 + l] * b2[l * n + c]) as f64;
                    }
                    want[i * ldo + c] += acc as f32;
                }
            }
            let segs = [
                Seg {
                    a: &a1,
                    lda: lda1,
                    b: &b1,
                    ldb: ldb1,
                    p: p1,
                },
                Seg {
                    a: &a2,
                    lda: p2,
                    b: &b2,
                    ldb: n,
                    p: p2,
                },
            ];
            gemm_segs(&mut out, ldo, m, n, &segs);
            for (x, y) in out.iter().zip(&want) {
                assert!((x - y).abs() < 1e-4, "{:?}: {x} vs {y}", (m, n, p1, p2));
            }
        }
    }

    #[test]
    fn softmax_matches_scalar() {
        for &(rows, cols) in &[(1, 1), (3, 16), (8, 256), (2, 37)] {
            let ld = cols + 1;
            let mut x: Vec<f32> = data(rows * ld, 9).iter().map(|v| v * 30.0).collect();
            let mut want = x.clone();
            for r in 0..rows {
                let row = &mut want[r * ld..r * ld + cols];
                let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f64> = row
                    .iter()
                    .map(|v| (((v - mx) * 0.7) as f64).exp())
                    .collect();
                let s: f64 = e.iter().sum();
                for (o, v) in row.iter_mut().zip(e) {
                    *o = (v / s) as f32;
                }
            }
            softmax_scaled(&mut x, rows, cols, ld, 0.7);
            for (a, b) in x.iter().zip(&want) {
                assert!((a - b).abs() <= 1e-6 + 1e-5 * b.abs(), "{a} vs {b}");
            }
        }
    }
}
