//! Tight loops over contiguous row-major slices for the tiny per-head matrices of attention
//! (M = 8, N = 16, d = 64): dot products with chunked accumulators, axpy-style products, softmax.

/// Dot product of two equal-length slices: explicit AVX-512 where the CPU has it, else 16
/// independent accumulators. (LLVM kept those 16 accumulators as 2-lane pieces with 64-bit
/// loads even inside AVX-512 code: the STA backward's lag-term dots ran at a fraction of
/// the vector width.)
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let n = a.len().min(b.len());
    #[cfg(target_arch = "x86_64")]
    if n >= 16 && has_avx512() {
        // SAFETY: AVX-512F detected; both slices hold at least n floats.
        return unsafe { dot_avx512(a.as_ptr(), b.as_ptr(), n) };
    }
    let mut acc = [0.0f32; 16];
    let ca = a[..n].chunks_exact(16);
    let cb = b[..n].chunks_exact(16);
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut tail = 0.0f32;
    for (x, y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    let mut s = [0.0f32; 4];
    for i in 0..4 {
        s[i] = (acc[i] + acc[i + 4]) + (acc[i + 8] + acc[i + 12]);
    }
    (s[0] + s[1]) + (s[2] + s[3]) + tail
}

/// `Σ a[i]·b[i]` for i < n: two 16-lane FMA accumulators, a masked tail, one reduction.
///
/// # Safety
/// AVX-512F is available; `a` and `b` are valid for reads of `n` floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn dot_avx512(a: *const f32, b: *const f32, n: usize) -> f32 {
    use std::arch::x86_64::*;
    let (mut acc0, mut acc1) = (_mm512_setzero_ps(), _mm512_setzero_ps());
    let mut i = 0;
    while i + 32 <= n {
        acc0 = _mm512_fmadd_ps(_mm512_loadu_ps(a.add(i)), _mm512_loadu_ps(b.add(i)), acc0);
        acc1 = _mm512_fmadd_ps(
            _mm512_loadu_ps(a.add(i + 16)),
            _mm512_loadu_ps(b.add(i + 16)),
            acc1,
        );
        i += 32;
    }
    if i + 16 <= n {
        acc0 = _mm512_fmadd_ps(_mm512_loadu_ps(a.add(i)), _mm512_loadu_ps(b.add(i)), acc0);
        i += 16;
    }
    if i < n {
        let m: __mmask16 = ((1u32 << (n - i)) - 1) as __mmask16;
        let x = _mm512_maskz_loadu_ps(m, a.add(i));
        let y = _mm512_maskz_loadu_ps(m, b.add(i));
        acc1 = _mm512_fmadd_ps(x, y, acc1);
    }
    _mm512_reduce_add_ps(_mm512_add_ps(acc0, acc1))
}

/// `y += a · x`.
#[inline(always)]
pub(crate) fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
    debug_assert_eq!(y.len(), x.len());
    for (yi, &xi) in y.iter_mut().zip(x) {
        *yi += a * xi;
    }
}

/// `y += x`.
#[inline(always)]
pub(crate) fn add_into(y: &mut [f32], x: &[f32]) {
    for (yi, &xi) in y.iter_mut().zip(x) {
        *yi += xi;
    }
}

/// `out[m×n] += alpha · a[m×p] · b[n×p]ᵀ` (rows of both operands are contiguous: dot products).
#[inline(always)]
pub(crate) fn gemm_nt(
    out: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    n: usize,
    p: usize,
    alpha: f32,
) {
    for i in 0..m {
        let ar = &a[i * p..(i + 1) * p];
        let or = &mut out[i * n..(i + 1) * n];
        for (j, o) in or.iter_mut().enumerate() {
            *o += alpha * dot(ar, &b[j * p..(j + 1) * p]);
        }
    }
}

/// `out[m×n] += a[m×p] · b[p×n]` (one output row accumulates p scaled rows of `b`).
#[inline(always)]
pub(crate) fn gemm_nn(out: &mut [f32], a: &[f32], b: &[f32], m: usize, p: usize, n: usize) {
    for i in 0..m {
        let or = &mut out[i * n..(i + 1) * n];
        let ar = &a[i * p..(i + 1) * p];
        for (l, &al) in ar.iter().enumerate() {
            axpy(or, al, &b[l * n..(l + 1) * n]);
        }
    }
}

/// `out[m×n] += Σ_{j<count} a_j[m×p] · b_j[p×n]` with `pair(j) = (a_j, b_j)`: tiles of 2 rows ×
/// 32 columns stay in registers across all j and p (the STA lag term Σ_j A_{t−j} E_j is one call).
#[inline(always)]
pub(crate) fn gemm_nn_sum<'a>(
    out: &mut [f32],
    count: usize,
    pair: impl Fn(usize) -> (&'a [f32], &'a [f32]),
    m: usize,
    p: usize,
    n: usize,
) {
    let nb = n / 32 * 32;
    let mut i = 0;
    while i + 2 <= m {
        for c0 in (0..nb).step_by(32) {
            let mut acc = [[0.0f32; 32]; 2];
            for j in 0..count {
                let (a, b) = pair(j);
                let (a0, a1) = (&a[i * p..(i + 1) * p], &a[(i + 1) * p..(i + 2) * p]);
                for l in 0..p {
                    let br: &[f32; 32] = b[l * n + c0..l * n + c0 + 32].try_into().unwrap();
                    let (x0, x1) = (a0[l], a1[l]);
                    for u in 0..32 {
                        acc[0][u] += x0 * br[u];
                        acc[1][u] += x1 * br[u];
                    }
                }
            }
            for r in 0..2 {
                let o = &mut out[(i + r) * n + c0..(i + r) * n + c0 + 32];
                for u in 0..32 {
                    o[u] += acc[r][u];
                }
            }
        }
        i += 2;
    }
    // Leftover rows and columns: plain axpy loops.
    for j in 0..count {
        let (a, b) = pair(j);
        for r in 0..m {
            let c0 = if r < i { nb } else { 0 };
            if c0 == n {
                continue;
            }
            for l in 0..p {
                axpy(
                    &mut out[r * n + c0..(r + 1) * n],
                    a[r * p + l],
                    &b[l * n + c0..(l + 1) * n],
                );
            }
        }
    }
}

/// `out[m×n] += a[p×m]ᵀ · b[p×n]`.
#[inline(always)]
pub(crate) fn gemm_tn(out: &mut [f32], a: &[f32], b: &[f32], p: usize, m: usize, n: usize) {
    for l in 0..p {
        let br = &b[l * n..(l + 1) * n];
        let ar = &a[l * m..(l + 1) * m];
        for (i, &ai) in ar.iter().enumerate() {
            axpy(&mut out[i * n..(i + 1) * n], ai, br);
        }
    }
}

/// Row-wise softmax of `x` `[rows, cols]` in place.
#[inline(always)]
pub(crate) fn softmax_rows(x: &mut [f32], cols: usize) {
    for row in x.chunks_mut(cols) {
        let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        for v in row.iter_mut() {
            *v = crate::ops::fastmath::exp_f32(*v - mx);
        }
        let sum: f32 = row.iter().sum();
        let inv = 1.0 / sum;
        for v in row.iter_mut() {
            *v *= inv;
        }
    }
}

/// Softmax backward in place: `g ← p ∘ (g − rowsum(g ∘ p))` for `p`, `g` `[rows, cols]`.
#[inline(always)]
pub(crate) fn softmax_rows_backward(p: &[f32], g: &mut [f32], cols: usize) {
    for (pr, gr) in p.chunks(cols).zip(g.chunks_mut(cols)) {
        let r = dot(pr, gr);
        for (gv, &pv) in gr.iter_mut().zip(pr) {
            *gv = pv * (*gv - r);
        }
    }
}

pub(crate) use crate::cpu::simd::{has_avx512, multiversion, simd};

#[cfg(test)]
mod tests {
    use super::*;

    use crate::testing::rand_vec as data;

    #[test]
    fn dot_matches_f64_at_every_tail_length() {
        // Below 16 (portable loop), one and two vectors, masked tails, long rows.
        for n in (0..70).chain([128, 959, 960, 1000]) {
            let (a, b) = (data(n, 11), data(n, 12));
            let want: f64 = a.iter().zip(&b).map(|(&x, &y)| x as f64 * y as f64).sum();
            let got = dot(&a, &b) as f64;
            assert!(
                (got - want).abs() < 1e-5 * (1.0 + n as f64).sqrt(),
                "n {n}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn small_gemms_match_naive() {
        for &(m, n, p) in &[
            (1, 1, 1),
            (3, 8, 17),
            (8, 16, 64),
            (5, 3, 33),
            (3, 70, 5),
            (8, 64, 16),
        ] {
            let a = data(m * p, 1);
            let b = data(n * p, 2);
            let mut o = vec![0.0; m * n];
            gemm_nt(&mut o, &a, &b, m, n, p, 0.5);
            for i in 0..m {
                for j in 0..n {
                    let r: f32 = (0..p).map(|l| a[i * p + l] * b[j * p + l]).sum::<f32>() * 0.5;
                    assert!((o[i * n + j] - r).abs() < 1e-4);
                }
            }
            let b2 = data(p * n, 3);
            let mut o2 = vec![0.0; m * n];
            gemm_nn(&mut o2, &a, &b2, m, p, n);
            let b3 = data(p * n, 5);
            let mut o4 = o2.clone();
            gemm_nn_sum(
                &mut o4,
                2,
                |j| (&a[..], if j == 0 { &b2[..] } else { &b3[..] }),
                m,
                p,
                n,
            );
            for i in 0..m {
                for j in 0..n {
                    let r: f32 = (0..p)
                        .map(|l| a[i * p + l] * (2.0 * b2[l * n + j] + b3[l * n + j]))
                        .sum();
                    assert!((o4[i * n + j] - r).abs() < 1e-4);
                }
            }
            let at = data(p * m, 4);
            let mut o3 = vec![0.0; m * n];
            gemm_tn(&mut o3, &at, &b2, p, m, n);
            for i in 0..m {
                for j in 0..n {
                    let r: f32 = (0..p).map(|l| a[i * p + l] * b2[l * n + j]).sum();
                    assert!((o2[i * n + j] - r).abs() < 1e-4);
                    let r3: f32 = (0..p).map(|l| at[l * m + i] * b2[l * n + j]).sum();
                    assert!((o3[i * n + j] - r3).abs() < 1e-4);
                }
            }
        }
    }
}
