//! AVX-512F panel microkernel, generic over how a weight row is loaded: f32, bf16 (widened
//! to f32 in registers: `(u32)bits << 16`) or int8 (converted, per-output-column scale at the
//! store) — the AVX-512 twin of [`super::avx2`]. One `R × 32` kernel (R ≤ 12: 24
//! accumulators, two weight vectors and a broadcast in the 32 zmm registers) serves all three
//! formats.
//!
//! Layout: `b[p·ldb + j]` is the weight of depth `p`, column `j` (a packed panel slice has
//! `ldb = NR = 32`); `a[i·lda + p]` the activation of row `i`. Products accumulate in f32.
#![allow(clippy::too_many_arguments)]

use std::arch::x86_64::*;

/// Reads 16 consecutive weights of one panel row as f32 lanes.
pub(crate) trait WeightLoad16: Copy {
    /// The stored element type.
    type Elem: Copy;
    /// Weights `p[0..16]`, all readable.
    ///
    /// # Safety
    /// AVX-512F is available; `p` is valid for 16 elements.
    unsafe fn load16(self, p: *const Self::Elem) -> __m512;
    /// Weights `p[0..n]` (`n < 16`), zero in the other lanes.
    ///
    /// # Safety
    /// AVX-512F is available; `p` is valid for `n` elements.
    #[inline(always)]
    unsafe fn load_partial(self, p: *const Self::Elem, n: usize) -> __m512 {
        let mut tmp = [std::mem::zeroed::<Self::Elem>(); 16];
        std::ptr::copy_nonoverlapping(p, tmp.as_mut_ptr(), n.min(16));
        self.load16(tmp.as_ptr())
    }
    /// Per-column factors for columns `j..j+16` of the kernel's 32, applied to the sums
    /// before they are stored (`None`: 1).
    ///
    /// # Safety
    /// AVX-512F is available; the scales (if any) cover the kernel's columns.
    #[inline(always)]
    unsafe fn scale16(self, _j: usize) -> Option<__m512> {
        None
    }
}

/// Plain f32 weights.
#[derive(Clone, Copy)]
pub(crate) struct F32;

impl WeightLoad16 for F32 {
    type Elem = f32;
    #[inline(always)]
    unsafe fn load16(self, p: *const f32) -> __m512 {
        _mm512_loadu_ps(p)
    }
    #[inline(always)]
    unsafe fn load_partial(self, p: *const f32, n: usize) -> __m512 {
        _mm512_maskz_loadu_ps(mask16(n), p)
    }
}

/// bf16 weights (the high half of an f32), widened in registers.
#[derive(Clone, Copy)]
pub(crate) struct Bf16;

impl WeightLoad16 for Bf16 {
    type Elem = u16;
    #[inline(always)]
    unsafe fn load16(self, p: *const u16) -> __m512 {
        let h = _mm256_loadu_si256(p as *const __m256i);
        _mm512_castsi512_ps(_mm512_slli_epi32::<16>(_mm512_cvtepu16_epi32(h)))
    }
}

/// int8 weights with one f32 scale per output column (`scales[j]` for the kernel's column
/// `j`, 32 readable): `w = q · scale`.
#[derive(Clone, Copy)]
pub(crate) struct I8 {
    /// Scale of the kernel's first column; 32 readable.
    pub scales: *const f32,
}

impl WeightLoad16 for I8 {
    type Elem = i8;
    #[inline(always)]
    unsafe fn load16(self, p: *const i8) -> __m512 {
        let q = _mm_loadu_si128(p as *const __m128i);
        _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(q))
    }
    #[inline(always)]
    unsafe fn scale16(self, j: usize) -> Option<__m512> {
        Some(_mm512_loadu_ps(self.scales.add(j)))
    }
}

/// Mask of the low `n` of 16 lanes.
#[inline(always)]
fn mask16(n: usize) -> u16 {
    if n >= 16 {
        u16::MAX
    } else {
        ((1u32 << n) - 1) as u16
    }
}

/// Weight rows fetched ahead (packed panels: 16 rows of 32 weights).
const PF_ROWS: usize = 16;

/// Row-block height for `m` rows with at most `mr` per block, balanced (16 rows → 8 + 8).
#[inline]
fn row_block(m: usize, mr: usize) -> usize {
    let blocks = m.div_ceil(mr);
    m.div_ceil(blocks.max(1))
}

/// `c[..m, ..ncols] (+)= a[..m, ..k] · b[..k, ..ncols]` for `ncols ≤ 32` (one packed panel's
/// width), as balanced row blocks of ≤ 12; `readable` columns of each `b` row may be read
/// (`≥ ncols`; 32 for packed panels). The first row block prefetches the weight rows ahead
/// (`prefetch`: the panel streams from memory, as at small batch); the later ones read them
/// from cache.
///
/// # Safety
/// AVX-512F is available; the pointers cover the described ranges (`w`'s scales, if any,
/// 32 readable).
pub(crate) unsafe fn panel<W: WeightLoad16>(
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
    prefetch: bool,
) {
    let rb = row_block(m, 12);
    let mut i = 0;
    while i < m {
        let r = rb.min(m - i);
        let (ap, cp) = (a.add(i * lda), c.add(i * ldc));
        let pf = prefetch && i == 0 && readable >= 32;
        macro_rules! go {
            ($($n:literal)*) => {
                match (r, pf) {
                    $(($n, false) => mk::<$n, W, false>(w, ap, lda, k, b, ldb, readable, ncols, cp, ldc, acc),
                      ($n, true) => mk::<$n, W, true>(w, ap, lda, k, b, ldb, readable, ncols, cp, ldc, acc),)*
                    _ => unreachable!("row blocks have 1..=12 rows"),
                }
            };
        }
        go!(1 2 3 4 5 6 7 8 9 10 11 12);
        i += r;
    }
}

/// `R × 32` block: per depth step two weight vectors (widened by `W`) and `R` broadcasts of
/// `a`, `2R` FMAs (with `PF`, the bytes `PF_ROWS` weight rows ahead are prefetched); sums
/// scaled by `W`'s column factors, then stored (added to `c` with `acc`) under the `ncols`
/// mask.
#[target_feature(enable = "avx512f")]
unsafe fn mk<const R: usize, W: WeightLoad16, const PF: bool>(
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
    let mut c0 = [_mm512_setzero_ps(); R];
    let mut c1 = [_mm512_setzero_ps(); R];
    if readable >= 32 {
        // One cache line holds 64 bytes: an f32 row is two lines, a bf16 row one, an int8
        // row half of one.
        let row_bytes = 32 * std::mem::size_of::<W::Elem>();
        for p in 0..k {
            let bp = b.add(p * ldb);
            if PF {
                let ahead = bp.wrapping_add(PF_ROWS * ldb) as *const i8;
                _mm_prefetch::<_MM_HINT_T0>(ahead);
                if row_bytes > 64 {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(64));
                }
            }
            let (b0, b1) = (w.load16(bp), w.load16(bp.add(16)));
            for i in 0..R {
                let av = _mm512_set1_ps(*a.add(i * lda + p));
                c0[i] = _mm512_fmadd_ps(av, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(av, b1, c1[i]);
            }
        }
    } else {
        let (r0, r1) = (readable.min(16), readable.saturating_sub(16));
        for p in 0..k {
            let bp = b.add(p * ldb);
            let b0 = if r0 == 16 {
                w.load16(bp)
            } else {
                w.load_partial(bp, r0)
            };
            let b1 = w.load_partial(bp.add(16), r1);
            for i in 0..R {
                let av = _mm512_set1_ps(*a.add(i * lda + p));
                c0[i] = _mm512_fmadd_ps(av, b0, c0[i]);
                c1[i] = _mm512_fmadd_ps(av, b1, c1[i]);
            }
        }
    }
    if let (Some(s0), Some(s1)) = (w.scale16(0), w.scale16(16)) {
        for i in 0..R {
            c0[i] = _mm512_mul_ps(c0[i], s0);
            c1[i] = _mm512_mul_ps(c1[i], s1);
        }
    }
    let (s0, s1) = (mask16(ncols), mask16(ncols.saturating_sub(16)));
    for i in 0..R {
        let cp = c.add(i * ldc);
        let (mut v0, mut v1) = (c0[i], c1[i]);
        if acc {
            v0 = _mm512_add_ps(v0, _mm512_maskz_loadu_ps(s0, cp));
            v1 = _mm512_add_ps(v1, _mm512_maskz_loadu_ps(s1, cp.add(16)));
        }
        _mm512_mask_storeu_ps(cp, s0, v0);
        _mm512_mask_storeu_ps(cp.add(16), s1, v1);
    }
}
