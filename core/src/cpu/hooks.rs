//! Entry points into crate-private kernels for the per-level oracle tests
//! (`core/tests/isa_levels.rs`), which run in their own process so they can move the
//! process-wide ISA cap. Not an API: hidden from the docs, shapes asserted as in the kernels.

use crate::attention::step_simd::{self, Seg};

/// One inner-dimension segment: `(a, lda, b, ldb, p)`.
pub type SegSpec<'a> = (&'a [f32], usize, &'a [f32], usize, usize);

/// `out[i·ldo + c] += Σ_seg Σ_l a[i·lda + l] · b[l·ldb + c]` for `i < m`, `c < n`, each
/// segment given as `(a, lda, b, ldb, p)`: the attention step GEMM (`step_simd::gemm_segs`).
pub fn attention_gemm_segs(out: &mut [f32], ldo: usize, m: usize, n: usize, segs: &[SegSpec]) {
    let segs: Vec<Seg> = segs
        .iter()
        .map(|&(a, lda, b, ldb, p)| Seg { a, lda, b, ldb, p })
        .collect();
    step_simd::gemm_segs(out, ldo, m, n, &segs);
}

/// Row-wise softmax of `scale · x` in place (`step_simd::softmax_scaled`).
pub fn attention_softmax_scaled(x: &mut [f32], rows: usize, cols: usize, ld: usize, scale: f32) {
    step_simd::softmax_scaled(x, rows, cols, ld, scale);
}
