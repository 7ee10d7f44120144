//! Matrix products: `matmul` (optionally transposed operands, batched, broadcast of a 2-D right
//! operand) and `linear` (x · Wᵀ + b with PyTorch's `[out, in]` weight layout).

use crate::cpu::vector_isa;
use crate::ops::packed::{pack_and_gemm, skinny_gemm, Isa, PAR_MIN_FLOPS};
use crate::threads::{in_worker, num_threads, par_for};
use crate::Tensor;
use faer::linalg::matmul::matmul as faer_matmul;
use faer::{Accum, MatMut, MatRef};

/// Work (in flops) below which a single product runs on one thread.
const PAR_THRESHOLD: usize = 1 << 22;

/// Rows up to which the unpacked SIMD kernels beat the blocked GEMMs (measured on the
/// policy shapes; see `crosta bench matmul`).
pub const SKINNY_ROWS: usize = 32;

/// Output size (m·n) from which a transposed-lhs product goes to the packed kernel (see
/// `resolve`); below it (128×128, 32×128, 64×64) faer was as fast or faster.
const TRANSPOSED_PACK_MIN_OUTPUT: usize = 1 << 16;

/// Which implementation [`gemm_slices_with`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Pick by shape and layout (what [`gemm_slices`] does).
    Auto,
    /// faer's blocked GEMM.
    Faer,
    /// The `gemm` crate (strided operands, no transposition copies).
    Gemm,
    /// crosta's unpacked SIMD kernels (`ops::packed`), meant for few rows.
    Kernel,
    /// Pack B into panels for this call, then crosta's blocked panel kernel.
    Packed,
}

impl Backend {
    /// The concrete backend `Auto` resolves to for this problem.
    pub fn resolve(self, m: usize, k: usize, n: usize, ta: bool, _tb: bool) -> Backend {
        match self {
            Backend::Auto if !ta && m <= SKINNY_ROWS && vector_isa() != Isa::Scalar => {
                Backend::Kernel
            }
            // Split over threads, per-thread packing of B scales better than faer's split
            // (256×512×2048 at 2 threads: 227 vs 207 GFLOP/s best-of-40); alone, faer wins.
            Backend::Auto
                if !ta
                    && 2 * m * k * n >= PAR_MIN_FLOPS
                    && !in_worker()
                    && num_threads() > 1
                    && vector_isa() != Isa::Scalar =>
            {
                Backend::Packed
            }
            // A transposed lhs (the weight gradient dYᵀ·X of every linear) through faer ran at
            // 64–112 GFLOP/s on one core at the paper config's shapes; packing its blocks for
            // the panel kernel gave 106–140 (`transposed_lhs_timings`, best-of-15).
            Backend::Auto
                if ta
                    && m * n >= TRANSPOSED_PACK_MIN_OUTPUT
                    && k >= 64
                    && vector_isa() == Isa::Avx512 =>
            {
                Backend::Packed
            }
            Backend::Auto => Backend::Faer,
            Backend::Kernel if ta => Backend::Faer,
            Backend::Packed if ta && vector_isa() != Isa::Avx512 => Backend::Faer,
            b => b,
        }
    }
}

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
    gemm_slices_with(Backend::Auto, dst, a, b, m, k, n, ta, tb, accumulate);
}

/// [`gemm_slices`] with an explicit [`Backend`] (benches and tests; `Kernel` falls back to
/// faer when `ta`). Threads only outside rayon workers and above a size threshold.
#[allow(clippy::too_many_arguments)]
pub fn gemm_slices_with(
    backend: Backend,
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
    check_operands(a, b, m, k, n);
    // SAFETY: dst holds m·n initialized floats.
    unsafe { gemm_raw(backend, dst.as_mut_ptr(), a, b, m, k, n, ta, tb, accumulate) }
}

/// Panics unless `a` holds `m·k` and `b` `k·n` floats (either may be stored transposed).
fn check_operands(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) {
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
}

/// A new row-major `m×n` buffer holding `op(a) · op(b)`, written by the product without a
/// zero fill first (the zeroing is a pass over the output that the product then overwrites).
#[allow(clippy::too_many_arguments)]
pub fn gemm_new(
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
) -> Vec<f32> {
    check_operands(a, b, m, k, n);
    let mut out = Vec::with_capacity(m * n);
    // SAFETY: without accumulation every backend writes each of the m·n elements before
    // reading it (`gemm_raw`), so all of them are initialized before the length is set.
    unsafe {
        gemm_raw(
            Backend::Auto,
            out.as_mut_ptr(),
            a,
            b,
            m,
            k,
            n,
            ta,
            tb,
            false,
        );
        out.set_len(m * n);
    }
    out
}

/// The product of [`gemm_slices_with`] into `m·n` floats at `dst`. Without `accumulate`,
/// `dst` may be uninitialized: faer (`Accum::Replace`) and the packed kernels then only
/// write it, and the other backends zero it first.
///
/// # Safety
/// `dst` is valid for writes of `m·n` floats, and initialized when `accumulate`; `a` and `b`
/// hold `m·k` and `k·n` floats.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_raw(
    backend: Backend,
    dst: *mut f32,
    a: &[f32],
    b: &[f32],
    m: usize,
    k: usize,
    n: usize,
    ta: bool,
    tb: bool,
    accumulate: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    let resolved = backend.resolve(m, k, n, ta, tb);
    if k == 0 || matches!(resolved, Backend::Kernel | Backend::Gemm) {
        // Empty depth gives zeros; these two backends get an initialized output.
        if !accumulate {
            std::ptr::write_bytes(dst, 0, m * n);
        }
        if k == 0 {
            return;
        }
    }
    let flops = 2 * m * k * n;
    match resolved {
        Backend::Kernel => {
            let isa = vector_isa();
            let parallel = !in_worker() && num_threads() > 1;
            let dst = std::slice::from_raw_parts_mut(dst, m * n);
            skinny_gemm(isa, dst, a, b, m, k, n, tb, accumulate, parallel);
        }
        Backend::Packed => {
            let parallel = !in_worker() && num_threads() > 1;
            pack_and_gemm(dst, a, b, m, k, n, ta, tb, accumulate, parallel);
        }
        Backend::Gemm => {
            // Element (i, p) of op(a) sits at i·rs + p·cs; likewise op(b)'s (p, j).
            let (a_cs, a_rs) = if ta { (m, 1) } else { (1, k) };
            let (b_cs, b_rs) = if tb { (k, 1) } else { (1, n) };
            let par = if flops < PAR_THRESHOLD || in_worker() || num_threads() <= 1 {
                gemm::Parallelism::None
            } else {
                gemm::Parallelism::Rayon(0)
            };
            // SAFETY: the slices hold exactly the strided extents asserted above.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    dst,
                    1,
                    n as isize,
                    accumulate,
                    a.as_ptr(),
                    a_cs as isize,
                    a_rs as isize,
                    b.as_ptr(),
                    b_cs as isize,
                    b_rs as isize,
                    1.0f32,
                    1.0f32,
                    false,
                    false,
                    false,
                    par,
                );
            }
        }
        _ => {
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
            // SAFETY: dst spans m×n row-major floats (the caller's contract).
            let dst_mat = MatMut::from_raw_parts_mut(dst, m, n, n as isize, 1);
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
                par_for(flops, PAR_THRESHOLD),
            );
        }
    }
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
    if b_shared && !ta {
        // One big product: fold the batch into the rows.
        let out = gemm_new(a.data(), b.data(), batch * m, k, n, false, tb);
        return Tensor::from_vec(out, &out_shape);
    }
    let (sa, sb, so) = (m * k, if b_shared { 0 } else { k * n }, m * n);
    let mut out: Vec<f32> = Vec::with_capacity(batch * so);
    for i in 0..batch {
        let bs = if b_shared {
            b.data()
        } else {
            &b.data()[i * sb..(i + 1) * sb]
        };
        // SAFETY: batch i writes (without accumulating) its own so-float range of the
        // capacity, so all batch·so floats are written before the length is set.
        unsafe {
            let dst = out.as_mut_ptr().add(i * so);
            gemm_raw(
                Backend::Auto,
                dst,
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
    }
    // SAFETY: see the loop.
    unsafe { out.set_len(batch * so) };
    Tensor::from_vec(out, &out_shape)
}

/// `rows` copies of `row`, back to back. The filled prefix doubles with each copy, so a
/// narrow row (128 floats in the small config) costs a few long copies rather than one
/// `memcpy` call per row.
fn repeat_rows(row: &[f32], rows: usize) -> Vec<f32> {
    let total = row.len() * rows;
    let mut data = Vec::with_capacity(total);
    if rows > 0 {
        data.extend_from_slice(row);
    }
    while data.len() < total {
        let take = data.len().min(total - data.len());
        data.extend_from_within(..take);
    }
    data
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
    // With a bias, start from the bias rows and accumulate the product onto them: one pass
    // over the output instead of a zero fill, the product and a bias pass.
    let Some(b) = bias else {
        return Tensor::from_vec(
            gemm_new(x.data(), w.data(), rows, in_f, out_f, false, true),
            &shape,
        );
    };
    assert_eq!(
        b.shape(),
        &[out_f],
        "linear: bias {:?} should be [{out_f}]",
        b.shape()
    );
    // Start from the bias rows and accumulate the product onto them: one pass over the
    // output instead of the product and then a bias pass.
    let mut out = Tensor::from_vec(repeat_rows(b.data(), rows), &shape);
    gemm_slices(
        out.data_mut(),
        x.data(),
        w.data(),
        rows,
        in_f,
        out_f,
        false,
        true,
        true,
    );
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random tensor in [-1, 1).
    use crate::testing::rand;

    #[test]
    fn every_backend_matches_naive() {
        let shapes = [
            (1, 1, 1),
            (1, 33, 17),
            (7, 13, 29),
            (8, 64, 96),
            (16, 37, 33),
            (33, 20, 70),
            (70, 129, 31),
            (150, 300, 45),
            // Above PAR_MIN_FLOPS: the threaded splits (per-thread packing) run.
            (20, 300, 400),
            (90, 200, 170),
            // Several row and depth blocks with ragged ends (the transposed-lhs packing).
            (300, 530, 70),
        ];
        let backends = [
            Backend::Auto,
            Backend::Faer,
            Backend::Gemm,
            Backend::Kernel,
            Backend::Packed,
        ];
        for (t, &(m, k, n)) in shapes.iter().enumerate() {
            for &(ta, tb) in &[(false, false), (false, true), (true, false), (true, true)] {
                let a = rand(&(if ta { [k, m] } else { [m, k] }), t as u64);
                let b = rand(&(if tb { [n, k] } else { [k, n] }), 50 + t as u64);
                let want = matmul_naive(&a, &b, ta, tb);
                let c0 = rand(&[m, n], 99);
                for be in backends {
                    let mut out = vec![f32::NAN; m * n];
                    gemm_slices_with(be, &mut out, a.data(), b.data(), m, k, n, ta, tb, false);
                    let got = Tensor::from_vec(out, &[m, n]);
                    let tol = 1e-4 * (k as f32).sqrt().max(1.0);
                    assert!(
                        got.max_abs_diff(&want) < tol,
                        "{be:?} {m}x{k}x{n} ta={ta} tb={tb}"
                    );
                    let mut out = c0.data().to_vec();
                    gemm_slices_with(be, &mut out, a.data(), b.data(), m, k, n, ta, tb, true);
                    let want2 = Tensor::from_fn(&[m, n], |i| want.data()[i] + c0.data()[i]);
                    let got = Tensor::from_vec(out, &[m, n]);
                    assert!(got.max_abs_diff(&want2) < tol, "{be:?} acc {m}x{k}x{n}");
                }
            }
        }
    }

    #[test]
    fn gemm_new_matches_naive_over_stale_memory() {
        // Every Auto route (dot kernel, packed with a transposed lhs, faer) and an empty depth.
        for (t, &(m, k, n)) in [
            (5, 17, 9),
            (40, 0, 7),
            (64, 96, 300),
            (300, 530, 70),
            (700, 64, 128),
        ]
        .iter()
        .enumerate()
        {
            for &(ta, tb) in &[(false, false), (false, true), (true, false), (true, true)] {
                let a = rand(&(if ta { [k, m] } else { [m, k] }), t as u64);
                let b = rand(&(if tb { [n, k] } else { [k, n] }), 7 + t as u64);
                // A freed NaN buffer of the output's size: the allocator tends to hand it
                // back, so an element the product skipped would show.
                drop(std::hint::black_box(vec![f32::NAN; m * n]));
                let got = Tensor::from_vec(gemm_new(a.data(), b.data(), m, k, n, ta, tb), &[m, n]);
                let want = matmul_naive(&a, &b, ta, tb);
                let tol = 1e-4 * (k as f32).sqrt().max(1.0);
                assert!(got.max_abs_diff(&want) < tol, "{m}x{k}x{n} ta={ta} tb={tb}");
            }
        }
    }

    #[test]
    fn repeat_rows_tiles_the_row() {
        for rows in [0, 1, 2, 3, 7, 64, 100] {
            let row = [1.0, 2.0, 3.0];
            let got = repeat_rows(&row, rows);
            let want: Vec<f32> = (0..rows).flat_map(|_| row).collect();
            assert_eq!(got, want, "{rows} rows");
        }
        assert!(repeat_rows(&[], 5).is_empty());
    }

    #[test]
    fn batched_matmul_and_linear_match_naive() {
        let a = rand(&[3, 5, 7], 1);
        let b = rand(&[3, 7, 4], 2);
        let got = matmul(&a, &b, false, false);
        for i in 0..3 {
            let want = matmul_naive(&a.select(0, i), &b.select(0, i), false, false);
            assert!(got.select(0, i).max_abs_diff(&want) < 1e-5);
        }
        let x = rand(&[2, 9, 40], 3);
        let w = rand(&[21, 40], 4);
        let bias = rand(&[21], 5);
        let y = linear(&x, &w, Some(&bias));
        let want = matmul_naive(&x.reshaped(&[18, 40]), &w, false, true);
        let want = Tensor::from_fn(&[18, 21], |i| want.data()[i] + bias.data()[i % 21]);
        assert!(y.reshaped(&[18, 21]).max_abs_diff(&want) < 1e-4);
    }

    /// Best-of-many GFLOP/s per backend, interleaved, on the bench shapes (no assertions; a
    /// noisy shared machine makes medians of single runs unreliable for choosing backends):
    /// `cargo test --release -p crosta-core backend_timings -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn backend_timings() {
        use std::time::Instant;
        let backends = [
            ("faer", Backend::Faer),
            ("gemm", Backend::Gemm),
            ("kernel", Backend::Kernel),
            ("pack", Backend::Packed),
        ];
        for &(m, k, n) in &[
            (16, 512, 512),
            (64, 512, 2048),
            (128, 512, 2048),
            (256, 512, 2048),
            (512, 512, 512),
            (16 * 24, 512, 1536),
            // Paper-config training shapes per chunk (2048 state-token rows, 512 decoder rows).
            (2048, 512, 512),
            (512, 2048, 512),
            // Small-config training shapes (512 tokens per chunk, width 128, FFN 512).
            (512, 128, 128),
            (512, 128, 512),
            (512, 512, 128),
        ] {
            for tb in [false, true] {
                let a = rand(&[m, k], 1);
                let b = rand(&(if tb { [n, k] } else { [k, n] }), 2);
                let mut out = vec![0.0f32; m * n];
                let mut best = [f64::MAX; 4];
                let reps = (2e8 / (2 * m * k * n) as f64).ceil() as usize;
                for _ in 0..40 {
                    for (i, &(_, be)) in backends.iter().enumerate() {
                        let t0 = Instant::now();
                        for _ in 0..reps {
                            gemm_slices_with(
                                be,
                                &mut out,
                                a.data(),
                                b.data(),
                                m,
                                k,
                                n,
                                false,
                                tb,
                                false,
                            );
                        }
                        best[i] = best[i].min(t0.elapsed().as_secs_f64() / reps as f64);
                    }
                }
                let line: Vec<String> = backends
                    .iter()
                    .zip(best)
                    .map(|(&(name, _), t)| {
                        format!("{name} {:.1}", 2.0 * (m * k * n) as f64 / t / 1e9)
                    })
                    .collect();
                eprintln!(
                    "{m}x{k}x{n} tb={tb} threads {}: {}",
                    num_threads(),
                    line.join("  ")
                );
            }
        }
    }

    /// Timings behind the transposed-lhs rule in [`Backend::resolve`] (one thread, the
    /// data-parallel trainer's case): faer reading `op(a) = aᵀ` against the packed kernel on
    /// packed A blocks, on the weight-gradient shapes `[out, rows, in]` of the paper and small
    /// configs.
    /// `RAYON_NUM_THREADS=1 cargo test --release -p crosta-core transposed_lhs_timings -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn transposed_lhs_timings() {
        use std::time::Instant;
        for &(m, k, n) in &[
            (512, 2048, 512),
            (2048, 512, 512),
            (512, 512, 512),
            (512, 512, 2048),
            (128, 512, 128),
            (512, 512, 128),
            (128, 512, 512),
            (32, 512, 128),
            (64, 64, 64),
        ] {
            let a = rand(&[k, m], 1);
            let b = rand(&[k, n], 2);
            let mut out = vec![0.0f32; m * n];
            let mut best = [f64::MAX; 2];
            for _ in 0..15 {
                for (i, be) in [Backend::Faer, Backend::Packed].into_iter().enumerate() {
                    let t0 = Instant::now();
                    gemm_slices_with(
                        be,
                        &mut out,
                        a.data(),
                        b.data(),
                        m,
                        k,
                        n,
                        true,
                        false,
                        false,
                    );
                    best[i] = best[i].min(t0.elapsed().as_secs_f64());
                }
            }
            let gf = |t: f64| 2.0 * (m * k * n) as f64 / t / 1e9;
            eprintln!(
                "{m}x{k}x{n} ta: faer {:.1}  packed {:.1} GFLOP/s (auto: {:?})",
                gf(best[0]),
                gf(best[1]),
                Backend::Auto.resolve(m, k, n, true, false)
            );
        }
    }
}
