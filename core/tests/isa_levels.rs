//! Every dispatch level this CPU supports (`crosta_core::cpu::available_levels`, set with
//! `cpu::set_cap`), each against a naive f64 oracle on random shapes: packed and skinny
//! GEMMs, the generic GEMM entry point, the step linears in f32, bf16 and int8, elementwise maps,
//! and STA / windowed attention in sequence and step mode.
//!
//! An integration test so the process-wide cap cannot leak into the unit tests (a separate
//! binary); the tests here take one lock, so they also never see each other's cap.

use crosta_core::attention::{
    sta_forward, sta_naive, window_attention_forward, window_attention_naive, History, StaCache,
    StaInputs, StaStepConfig, StaStrategy,
};
use crosta_core::cpu::{self, Isa};
use crosta_core::ops::activation::{gelu, gelu_f64};
use crosta_core::ops::matmul::gemm_slices;
use crosta_core::ops::packed::PackedMatrix;
use crosta_core::ops::step_linear::{Epilogue, PackedLinear};
use crosta_core::Tensor;
use std::sync::Mutex;

static CAP: Mutex<()> = Mutex::new(());

/// Runs `f` once per available level with the cap set to it; restores the default after.
fn each_level(mut f: impl FnMut(Isa)) {
    let _guard = CAP.lock().unwrap_or_else(|e| e.into_inner());
    for isa in cpu::available_levels() {
        assert_eq!(cpu::set_cap(Some(isa)), isa);
        assert_eq!(cpu::active(), isa);
        assert_eq!(cpu::isa_name(), isa.name());
        f(isa);
    }
    cpu::set_cap(None);
}

/// Deterministic uniform [-1, 1).
use crosta_core::testing::rand;

/// `x · wᵀ` in f64, `x` `[m, k]`, `w` `[n, k]`.
fn naive_xwt(x: &[f32], w: &[f32], m: usize, k: usize, n: usize) -> Vec<f64> {
    let mut out = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            out[i * n + j] = (0..k)
                .map(|p| x[i * k + p] as f64 * w[j * k + p] as f64)
                .sum();
        }
    }
    out
}

fn assert_close(got: &[f32], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &e)) in got.iter().zip(want).enumerate() {
        assert!(
            (g as f64 - e).abs() <= tol * (1.0 + e.abs()),
            "{what}: [{i}] {g} vs {e}"
        );
    }
}

const SHAPES: &[(usize, usize, usize)] = &[
    (1, 1, 1),
    (1, 17, 33),
    (3, 5, 7),
    (7, 300, 65),
    (16, 64, 40),
    (25, 257, 97),
    (150, 70, 31),
    (64, 512, 512),
    // Many rows at a 4 KiB-multiple row stride: step linears copy the input padded.
    (30, 1024, 48),
];

#[test]
fn gemms_match_oracle_at_every_level() {
    each_level(|isa| {
        for (t, &(m, k, n)) in SHAPES.iter().enumerate() {
            let x = rand(&[m, k], t as u64);
            let w = rand(&[n, k], 50 + t as u64);
            let want = naive_xwt(x.data(), w.data(), m, k, n);
            let tol = 1e-5 * (k as f64).sqrt().max(1.0);
            let mut out = vec![f32::NAN; m * n];
            PackedMatrix::pack(&w).matmul_into(x.data(), m, &mut out, false);
            assert_close(&out, &want, tol, &format!("{isa} packed {m}x{k}x{n}"));
            // The generic entry (resolves to the skinny, packed or faer backend by shape),
            // with w as [n, k] (tb) and as [k, n].
            let mut out = vec![f32::NAN; m * n];
            gemm_slices(&mut out, x.data(), w.data(), m, k, n, false, true, false);
            assert_close(&out, &want, tol, &format!("{isa} gemm tb {m}x{k}x{n}"));
            let wt = w.t();
            let mut out = vec![f32::NAN; m * n];
            gemm_slices(&mut out, x.data(), wt.data(), m, k, n, false, false, false);
            assert_close(&out, &want, tol, &format!("{isa} gemm {m}x{k}x{n}"));
        }
    });
}

#[test]
fn step_linears_match_oracle_at_every_level() {
    each_level(|isa| {
        for (t, &(m, k, n)) in SHAPES.iter().enumerate() {
            let x = rand(&[m, k], 200 + t as u64);
            let w = rand(&[n, k], 300 + t as u64).map(|v| 0.1 * v);
            let b = rand(&[n], 400 + t as u64);
            let f32_lin = PackedLinear::new(&w, Some(&b));
            let bf16_lin = f32_lin.to_bf16_panels();
            let int8_lin = f32_lin.to_int8();
            // The bf16 / int8 oracle: the f32 product of the weights the layer holds.
            let (wr, wq) = (bf16_lin.weight_rows(), int8_lin.weight_rows());
            for (lin, wv, name) in [
                (&f32_lin, w.data().to_vec(), "f32"),
                (&bf16_lin, wr, "bf16"),
                (&int8_lin, wq, "int8"),
            ] {
                // Every epilogue form: y (+)= act(x Wᵀ + b), strided output.
                for (act, accumulate) in [
                    (Epilogue::Gelu, true),
                    (Epilogue::Gelu, false),
                    (Epilogue::None, true),
                    (Epilogue::Relu, false),
                ] {
                    let mut want = naive_xwt(x.data(), &wv, m, k, n);
                    for (i, v) in want.iter_mut().enumerate() {
                        let z = *v + b.data()[i % n] as f64;
                        *v = match act {
                            Epilogue::Gelu => gelu_f64(z),
                            Epilogue::Relu => z.max(0.0),
                            Epilogue::None => z,
                        };
                    }
                    let ldy = n + 3;
                    let old: Vec<f32> = (0..m * ldy).map(|i| (i % 5) as f32 * 0.5).collect();
                    let mut y = old.clone();
                    lin.forward_into(x.data(), m, &mut y, ldy, act, accumulate);
                    let mut got = Vec::with_capacity(m * n);
                    for i in 0..m {
                        for j in 0..ldy {
                            let (g, o) = (y[i * ldy + j], old[i * ldy + j]);
                            if j >= n {
                                assert_eq!(g, o, "{isa} {name}: pad column ({i},{j}) written");
                            } else if accumulate {
                                got.push(g - o);
                            } else {
                                got.push(g);
                            }
                        }
                    }
                    let tol = 1e-5 * (k as f64).sqrt().max(1.0);
                    assert_close(
                        &got,
                        &want,
                        tol,
                        &format!("{isa} {name} {act:?} acc {accumulate} linear {m}x{k}x{n}"),
                    );
                }
            }
        }
    });
}

#[test]
fn elementwise_matches_oracle_at_every_level() {
    each_level(|isa| {
        for n in [1, 7, 16, 33, 1000, 70_000] {
            let x = rand(&[n], n as u64).map(|v| 4.0 * v);
            let got = gelu(&x);
            let want: Vec<f64> = x.data().iter().map(|&v| gelu_f64(v as f64)).collect();
            assert_close(got.data(), &want, 1e-5, &format!("{isa} gelu n {n}"));
        }
    });
}

#[test]
fn attention_matches_oracle_at_every_level() {
    each_level(|isa| {
        // (b, h, t, m, n, dk, ds, dv, k)
        for &(b, h, tl, m, n, dk, ds, dv, k) in &[
            (2, 2, 9, 3, 8, 16, 8, 3, 3),
            (1, 2, 6, 8, 16, 64, 16, 64, 4),
            (2, 1, 5, 8, 3, 3, 64, 16, 0),
        ] {
            let seed = (b * 1000 + tl * 10 + k) as u64;
            let q = rand(&[b, h, tl, m, dk], seed);
            let kk = rand(&[b, h, tl, n, dk], seed + 1);
            let s = rand(&[b, h, tl, n, ds], seed + 2);
            let v = rand(&[b, h, tl, n, dv], seed + 3);
            let e = rand(&[h, k + 1, n, ds], seed + 4);
            let (x, hist) = (StaInputs::new(&q, &kk, &s, &e, &v), History::exact(k));
            let want = sta_naive(x, &hist);
            let rel = |a: &Tensor, w: &Tensor| {
                let mx = w.data().iter().fold(1e-3f32, |m, x| m.max(x.abs()));
                a.max_abs_diff(w) / mx
            };
            let seq = sta_forward(x, &hist).0;
            assert!(rel(&seq, &want) < 1e-4, "{isa} sta sequence");
            for strategy in [
                StaStrategy::Recompute,
                StaStrategy::Paper,
                StaStrategy::Prefix,
            ] {
                let cfg = StaStepConfig {
                    batch: b,
                    heads: h,
                    m,
                    n,
                    dk,
                    ds,
                    dv,
                    history: hist,
                    strategy,
                };
                let mut cache = StaCache::new(cfg, &e);
                for t in 0..tl {
                    let at = |x: &Tensor| x.select(2, t);
                    let o = cache.step(&at(&q), &at(&kk), &at(&s), &at(&v));
                    let err = rel(&o, &want.select(2, t));
                    assert!(err < 1e-4, "{isa} sta step {strategy:?} t {t}: {err:e}");
                }
            }
            // Windowed attention over the same tokens (keys and values of width dk).
            let vk = rand(&[b, h, tl, n, dk], seed + 5);
            let (wo, _) = window_attention_forward(&q, &kk, &vk, k);
            let wn = window_attention_naive(&q, &kk, &vk, k);
            assert!(rel(&wo, &wn) < 1e-4, "{isa} window attention");
        }
    });
}

#[test]
fn attention_step_kernels_match_oracle_at_every_level() {
    use crosta_core::cpu::hooks::{attention_gemm_segs, attention_softmax_scaled};
    each_level(|isa| {
        // (m, n, p1, p2): the step's shapes (8 rows, 16 or 64 columns, lag windows) and
        // every column tail of the 8- and 16-lane tiles.
        for &(m, n, p1, p2) in &[
            (8, 64, 176, 16),
            (8, 16, 64, 0),
            (1, 1, 1, 0),
            (3, 17, 5, 7),
            (13, 33, 9, 1),
            (7, 9, 4, 2),
            (6, 8, 3, 3),
            (9, 300, 4, 2),
        ] {
            let (lda1, ldb1, ldo) = (p1 + 3, n + 5, n + 2);
            let seed = (m * 100 + n) as u64;
            let a1 = rand(&[m * lda1], seed);
            let b1 = rand(&[p1.max(1) * ldb1], seed + 1);
            let a2 = rand(&[m * p2.max(1)], seed + 2);
            let b2 = rand(&[p2.max(1) * n], seed + 3);
            let mut out = rand(&[m * ldo], seed + 4).data().to_vec();
            let mut want: Vec<f64> = out.iter().map(|&v| v as f64).collect();
            let (a1, b1, a2, b2) = (a1.data(), b1.data(), a2.data(), b2.data());
            for i in 0..m {
                for c in 0..n {
                    let s1: f64 = (0..p1)
                        .map(|l| a1[i * lda1 + l] as f64 * b1[l * ldb1 + c] as f64)
                        .sum();
                    let s2: f64 = (0..p2)
                        .map(|l| a2[i * p2 + l] as f64 * b2[l * n + c] as f64)
                        .sum();
                    want[i * ldo + c] += s1 + s2;
                }
            }
            attention_gemm_segs(
                &mut out,
                ldo,
                m,
                n,
                &[(a1, lda1, b1, ldb1, p1), (a2, p2, b2, n, p2)],
            );
            assert_close(&out, &want, 1e-5, &format!("{isa} gemm_segs {m}x{n}"));
        }
        for &(rows, cols) in &[(1, 1), (8, 16), (3, 7), (2, 37), (8, 256)] {
            let ld = cols + 1;
            let x0 = rand(&[rows * ld], (rows * cols) as u64).map(|v| 30.0 * v);
            let mut x = x0.data().to_vec();
            let mut want: Vec<f64> = x.iter().map(|&v| v as f64).collect();
            for r in 0..rows {
                let row = &mut want[r * ld..r * ld + cols];
                let mx = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = row.iter().map(|v| ((v - mx) * 0.7).exp()).collect();
                let s: f64 = e.iter().sum();
                for (o, v) in row.iter_mut().zip(e) {
                    *o = v / s;
                }
            }
            attention_softmax_scaled(&mut x, rows, cols, ld, 0.7);
            assert_close(&x, &want, 1e-5, &format!("{isa} softmax {rows}x{cols}"));
        }
    });
}
