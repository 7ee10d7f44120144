//! Matrix products: `matmul` (optionally transposed operands, batched, broadcast of a 2-D right
//! operand) and `linear` (x · Wᵀ + b with PyTorch's `[out, in]` weight layout).

use crate::threads::par_for;
use crate::Tensor;
use faer::linalg::matmul::matmul as faer_matmul;
use faer::{Accum, MatMut, MatRef};

/// Work (in flops) below which a single product runs on one thread.
const PAR_THRESHOLD: usize = 1 << 22;

/// `dst = op(a) · op(b)` (or `dst += …` when `accumulate`) on row-major slices, where
/// `op(a)` is `m×k` (`a` stored `k×m` if `ta`) and `op(b)` is `k×n` (`b` stored `n×k` if `tb`).
#[allow(clippy::too_many_arguments)]
pub fn gemm_slices(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    accumulate: bool,
) {
    assert_eq!(
        dst.len(),
        m * n,
        "gemm: dst has {} elements, expected {m}×{n}",
        dst.len()
    );
    assert_eq!(
        a.len(),
        m * k,
        "gemm: lhs has {} elements, expected {m}×{k}",
        a.len()
    );
    assert_eq!(
        b.len(),
        k * n,
        "gemm: rhs has {} elements, expected {k}×{n}",
        b.len()
    );
    let a_ref = if ta {
        MatRef::from_row_major_slice(a, k, m).transpose()
    } else {
        MatRef::from_row_major_slice(a, m, k)
    };
    let b_ref = if tb {
        MatRef::from_row_major_slice(b, n, k).transpose()
    } else {
        MatRef::from_row_major_slice(b, k, n)
    };
    let dst_mat = MatMut::from_row_major_slice_mut(dst, m, n);
    let acc = if accumulate {
        Accum::Add
    } else {
        Accum::Replace
    };
    faer_matmul(
        dst_mat,
        acc,
        a_ref,
        b_ref,
        1.0f32,
        par_for(2 * m * k * n, PAR_THRESHOLD),
    );
}

/// Batched product of the last two axes. `a` is `[..., m, k]` (`[..., k, m]` if `ta`), `b` is
/// `[..., k, n]` (`[..., n, k]` if `tb`) with the same leading dims, or 2-D (shared by every batch).
/// Returns `[..., m, n]`.
pub fn matmul(a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Tensor {
    let (ra, rb) = (a.rank(), b.rank());
    assert!(
        ra >= 2 && rb >= 2,
        "matmul: operands need rank ≥ 2, got {:?} and {:?}",
        a.shape(),
        b.shape()
    );
    let (a0, a1) = (a.shape()[ra - 2], a.shape()[ra - 1]);
    let (b0, b1) = (b.shape()[rb - 2], b.shape()[rb - 1]);
    let (m, k) = if ta { (a1, a0) } else { (a0, a1) };
    let (kb, n) = if tb { (b1, b0) } else { (b0, b1) };
    assert_eq!(
        k,
        kb,
        "matmul: inner dims differ: {:?}{} · {:?}{}",
        a.shape(),
        if ta { "ᵀ" } else { "" },
        b.shape(),
        if tb { "ᵀ" } else { "" }
    );
    let batch_a = &a.shape()[..ra - 2];
    let b_shared = rb == 2;
    if !b_shared {
        assert_eq!(
            batch_a,
            &b.shape()[..rb - 2],
            "matmul: batch dims differ: {:?} vs {:?}",
            a.shape(),
            b.shape()
        );
    }
    let batch: usize = batch_a.iter().product();
    let mut out_shape = batch_a.to_vec();
    out_shape.extend_from_slice(&[m, n]);
    let mut out = Tensor::zeros(&out_shape);
    if b_shared && !ta {
        // One big product: fold the batch into the rows.
        gemm_slices(
            out.data_mut(),
            a.data(),
            b.data(),
            batch * m,
            k,
            n,
            false,
            tb,
            false,
        );
        return out;
    }
    let (sa, sb, so) = (m * k, if b_shared { 0 } else { k * n }, m * n);
    for i in 0..batch {
        let bs = if b_shared {
            &b.data()[..]
        } else {
            &b.data()[i * sb..(i + 1) * sb]
        };
        gemm_slices(
            &mut out.data_mut()[i * so..(i + 1) * so],
            &a.data()[i * sa..(i + 1) * sa],
            bs,
            m,
            k,
            n,
            ta,
            tb,
            false,
        );
    }
    out
}

/// `x · Wᵀ + b` for `x` `[..., in]`, `w` `[out, in]` (PyTorch layout), `b` `[out]`.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>) -> Tensor {
    assert_eq!(
        w.rank(),
        2,
        "linear: weight must be [out, in], got {:?}",
        w.shape()
    );
    let (out_f, in_f) = (w.shape()[0], w.shape()[1]);
    assert_eq!(
        x.shape().last().copied(),
        Some(in_f),
        "linear: input {:?} does not end in {in_f}",
        x.shape()
    );
    let rows = x.numel() / in_f.max(1);
    let mut shape = x.shape().to_vec();
    *shape.last_mut().unwrap() = out_f;
    let mut out = Tensor::zeros(&shape);
    gemm_slices(
        out.data_mut(),
        x.data(),
        w.data(),
        rows,
        in_f,
        out_f,
        false,
        true,
        false,
    );
    if let Some(b) = bias {
        assert_eq!(
            b.shape(),
            &[out_f],
            "linear: bias {:?} should be [{out_f}]",
            b.shape()
        );
        for row in out.data_mut().chunks_mut(out_f) {
            for (o, &bv) in row.iter_mut().zip(b.data()) {
                *o += bv;
            }
        }
    }
    out
}

/// Naive triple loop (the oracle for the tests): `op(a)·op(b)` on 2-D tensors.
pub fn matmul_naive(a: &Tensor, b: &Tensor, ta: bool, tb: bool) -> Tensor {
    let at = if ta { a.t() } else { a.clone() };
    let bt = if tb { b.t() } else { b.clone() };
    let (m, k, n) = (at.dim(0), at.dim(1), bt.dim(1));
    let mut out = Tensor::zeros(&[m, n]);
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0f64;
            for p in 0..k {
                s += at.data()[i * k + p] as f64 * bt.data()[p * n + j] as f64;
            }
            out.data_mut()[i * n + j] = s as f32;
        }
    }
    out
}
