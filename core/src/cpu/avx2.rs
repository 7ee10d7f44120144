//! AVX2 + FMA panel microkernel, generic over how a weight row is loaded: f32, bf16 (widened
//! to f32 in registers: `(u32)bits << 16`) or int8 (converted, per-output-column scale at the
//! store). One `R × 16` kernel (R ≤ 6: 12 accumulators, two weight vectors and a broadcast in
//! the 16 ymm registers) serves all three, so the three panel formats share one tuned loop.
//!
//! Layout: `b[p·ldb + j]` is the weight of depth `p`, column `j` (a packed panel slice has
//! `ldb = NR`); `a[i·lda + p]` the activation of row `i`. Products accumulate in f32.
#![allow(clippy::too_many_arguments)]

use std::arch::x86_64::*;

/// Reads 8 consecutive weights of one panel row as f32 lanes.
pub(crate) trait WeightLoad: Copy {
    /// The stored element type.
    type Elem: Copy;
    /// Weights `p[0..8]`, all readable.
    ///
    /// # Safety
    /// AVX2 is available; `p` is valid for 8 elements.
    unsafe fn load8(self, p: *const Self::Elem) -> __m256;
    /// Weights `p[0..n]` (`n < 8`), zero in the other lanes.
    ///
    /// # Safety
    /// AVX2 is available; `p` is valid for `n` elements.
    #[inline(always)]
    unsafe fn load_partial(self, p: *const Self::Elem, n: usize) -> __m256 {
        let mut tmp = [std::mem::zeroed::<Self::Elem>(); 8];
        std::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), n.min(8));
        self.load8(tmp.as_ptr())
    }
    /// Per-column factors for columns `j..j+8` of the kernel's 16, applied to the sums
    /// before they are stored (`None`: 1).
    ///
    /// # Safety
    /// AVX2 is available; the scales (if any) cover the kernel's columns.
    #[inline(always)]
    unsafe fn scale8(self, _j: usize) -> Option<__m256> {
        None
    }
    /// This loader for the columns from `j` on (moves per-column state).
    #[inline(always)]
    fn at_column(self, _j: usize) -> Self {
        self
    }
}

/// Plain f32 weights.
#[derive(Clone, Copy)]
pub(crate) struct F32;

impl WeightLoad for F32 {
    type Elem = f32;
    #[inline(always)]
    unsafe fn load8(self, p: *const f32) -> __m256 {
        _mm256_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_partial(self, p: *const f32, n: usize) -> __m256 {
        _mm256_maskload_ps(p, mask8(n))
    }
}

/// bf16 weights (the high half of an f32), widened in registers.
#[derive(Clone, Copy)]
pub(crate) struct Bf16;

impl WeightLoad for Bf16 {
    type Elem = u16;
    #[inline(always)]
    unsafe fn load8(self, p: *const u16) -> __m256 {
        let h = _mm_loadu_si128(p as *const __m128i);
        _mm256_castsi256_ps(_mm256_slli_epi32::<16>(_mm256_cvtepu16_epi32(h)))
    }
}

/// int8 weights with one f32 scale per output column (`scales[j]` for the kernel's column
/// `j`): `w = q · scale`.
#[derive(Clone, Copy)]
pub(crate) struct I8 {
    /// Scale of the kernel's first column; 16 readable.
    pub scales: *const f32,
}

impl WeightLoad for I8 {
    type Elem = i8;
    #[inline(always)]
    unsafe fn load8(self, p: *const i8) -> __m256 {
        let q = _mm_loadl_epi64(p as *const __m128i);
        _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q))
    }
    #[inline(always)]
    unsafe fn scale8(self, j: usize) -> Option<__m256> {
        Some(_mm256_loadu_ps(self.scales.add(j)))
    }
    #[inline(always)]
    fn at_column(self, j: usize) -> Self {
        I8 {
            scales: self.scales.wrapping_add(j),
        }
    }
}

/// Lane mask (all-ones lanes first) selecting the low `n` of 8 lanes.
#[inline(always)]
unsafe fn mask8(n: usize) -> __m256i {
    const M: [i32; 16] = [-1, -1, -1, -1, -1, -1, -1, -1, 0, 0, 0, 0, 0, 0, 0, 0];
    _mm256_loadu_si256(M.as_ptr().add(8 - n.min(8)) as *const __m256i)
}

/// Weight rows fetched ahead by the first pass over a panel slice.
const PF_ROWS: usize = 16;

/// Row-block height for `m` rows with at most `mr` per block, balanced (8 rows → 4 + 4).
#[inline]
fn row_block(m: usize, mr: usize) -> usize {
    let blocks = m.div_ceil(mr);
    m.div_ceil(blocks.max(1))
}

/// `c[..m, ..ncols] (+)= a[..m, ..k] · b[..k, ..ncols]` for `ncols ≤ 32` (one packed panel's
/// width), as 16-column halves × balanced row blocks of ≤ 6; `readable` columns of each
/// `b` row may be read (`≥ ncols`; 32 for packed panels).
///
/// # Safety
/// AVX2 + FMA are available; the pointers cover the described ranges (`w`'s scales, if any,
/// `ncols` rounded up to 16).
pub(crate) unsafe fn panel<W: WeightLoad>(
    w: W,
    a: *const f32,
    lda: usize,
    m: usize,
    k: usize,
    b: *const W::Elem,
    ldb: usize,
    readable: usize,
    ncols: usize,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    let rb = row_block(m, 6);
    let mut j = 0;
    while j < ncols {
        let cols = (ncols - j).min(16);
        let wj = w.at_column(j);
        let mut i = 0;
        while i < m {
            let r = rb.min(m - i);
            let (ap, bp, cp) = (a.add(i * lda), b.add(j), c.add(i * ldc + j));
            let rd = readable.saturating_sub(j).min(16);
            // The first pass over a slice (left half, first rows) fetches both halves of each
            // weight row ahead: the right half's pass then reads from cache, and the weights of
            // a small-batch step stream from memory in order.
            let pf = j == 0 && i == 0 && readable >= 32;
            macro_rules! go {
                ($($n:literal)*) => {
                    match (r, pf) {
                        $(($n, false) => mk::<$n, W, false>(wj, ap, lda, k, bp, ldb, rd, cols, cp, ldc, acc),
                          ($n, true) => mk::<$n, W, true>(wj, ap, lda, k, bp, ldb, rd, cols, cp, ldc, acc),)*
                        _ => unreachable!("row blocks have 1..=6 rows"),
                    }
                };
            }
            go!(1 2 3 4 5 6);
            i += r;
        }
        j += 16;
    }
}

/// `R × 16` block: per depth step two weight vectors (widened by `W`) and `R` broadcasts of
/// `a`, `2R` FMAs (with `PF`, the 128 bytes `PF_ROWS` weight rows ahead are prefetched);
/// sums scaled by `W`'s column factors, then stored (added to `c` with `acc`) under the
/// `ncols` mask.
#[target_feature(enable = "avx2,fma")]
unsafe fn mk<const R: usize, W: WeightLoad, const PF: bool>(
    w: W,
    a: *const f32,
    lda: usize,
    k: usize,
    b: *const W::Elem,
    ldb: usize,
    readable: usize,
    ncols: usize,
    c: *mut f32,
    ldc: usize,
    acc: bool,
) {
    let mut c0 = [_mm256_setzero_ps(); R];
    let mut c1 = [_mm256_setzero_ps(); R];
    if readable >= 16 {
        for p in 0..k {
            let bp = b.add(p * ldb);
            if PF {
                let ahead = bp.wrapping_add(PF_ROWS * ldb) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(ahead);
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
            }
            let (b0, b1) = (w.load8(bp), w.load8(bp.add(8)));
            for i in 0..R {
                let av = _mm256_set1_ps(*a.add(i * lda + p));
                c0[i] = _mm256_fmadd_ps(av, b0, c0[i]);
                c1[i] = _mm256_fmadd_ps(av, b1, c1[i]);
            }
        }
    } else {
        let (r0, r1) = (readable.min(8), readable.saturating_sub(8));
        for p in 0..k {
            let bp = b.add(p * ldb);
            let b0 = if r0 == 8 {
                w.load8(bp)
            } else {
                w.load_partial(bp, r0)
            };
            let b1 = w.load_partial(bp.add(8), r1);
            for i in 0..R {
                let av = _mm256_set1_ps(*a.add(i * lda + p));
                c0[i] = _mm256_fmadd_ps(av, b0, c0[i]);
                c1[i] = _mm256_fmadd_ps(av, b1, c1[i]);
            }
        }
    }
    if let (Some(s0), Some(s1)) = (w.scale8(0), w.scale8(8)) {
        for i in 0..R {
            c0[i] = _mm256_mul_ps(c0[i], s0);
            c1[i] = _mm256_mul_ps(c1[i], s1);
        }
    }
    if ncols >= 16 {
        // Whole tile: plain loads and stores (masked stores are microcoded on AMD cores).
        for i in 0..R {
            let cp = c.add(i * ldc);
            let (mut v0, mut v1) = (c0[i], c1[i]);
            if acc {
                v0 = _mm256_add_ps(v0, _mm256_loadu_ps(cp));
                v1 = _mm256_add_ps(v1, _mm256_loadu_ps(cp.add(8)));
            }
            _mm256_storeu_ps(cp, v0);
            _mm256_storeu_ps(cp.add(8), v1);
        }
        return;
    }
    let (s0, s1) = (mask8(ncols), mask8(ncols.saturating_sub(8)));
    for i in 0..R {
        let cp = c.add(i * ldc);
        let (mut v0, mut v1) = (c0[i], c1[i]);
        if acc {
            v0 = _mm256_add_ps(v0, _mm256_maskload_ps(cp, s0));
            v1 = _mm256_add_ps(v1, _mm256_maskload_ps(cp.add(8), s1));
        }
        _mm256_maskstore_ps(cp, s0, v0);
        _mm256_maskstore_ps(cp.add(8), s1, v1);
    }
}
