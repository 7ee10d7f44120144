//! STA in sequence (training) mode: the f64 naive oracle, the paper form, and the fused
//! reassociated (prefix) form with its backward pass — no [T,T,N,N] tensor is ever built.

use super::history::{shifted, History};
use super::per_head::{for_each_head, spread, spread_in_few_jobs, sum_heads};
use super::tiny_loops::{
    add_into, axpy, dot, gemm_nn, gemm_nn_sum, gemm_nt, gemm_tn, multiversion, simd, softmax_rows,
    softmax_rows_backward,
};
use crate::tensor::zeroed_vec;
use crate::Tensor;
use rayon::prelude::*;

/// Dimensions of one STA call, read from the input shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StaDims {
    /// Batch size B.
    pub b: usize,
    /// Heads H.
    pub h: usize,
    /// Sequence length T.
    pub t: usize,
    /// Decoder tokens per step M.
    pub m: usize,
    /// State tokens per step N.
    pub n: usize,
    /// Query/key width dk.
    pub dk: usize,
    /// State projection width ds.
    pub ds: usize,
    /// Value width dv.
    pub dv: usize,
    /// Number of lag embeddings in E (its axis 1).
    pub lags: usize,
}

impl StaDims {
    /// Reads and checks the shapes of q `[B,H,T,M,dk]`, k `[B,H,T,N,dk]`, s `[B,H,T,N,ds]`,
    /// e `[H,L,N,ds]` (L ≥ `min_lags`), v `[B,H,T,N,dv]`; panics naming `op` on mismatch.
    pub fn read(
        op: &str,
        q: &Tensor,
        k: &Tensor,
        s: &Tensor,
        e: &Tensor,
        v: &Tensor,
        min_lags: usize,
    ) -> StaDims {
        let bad = || -> ! {
            panic!(
                "{op}: expected q [B,H,T,M,dk], k [B,H,T,N,dk], s [B,H,T,N,ds], e [H,≥{min_lags},N,ds], v [B,H,T,N,dv]; got q {:?}, k {:?}, s {:?}, e {:?}, v {:?}",
                q.shape(), k.shape(), s.shape(), e.shape(), v.shape()
            )
        };
        if q.rank() != 5 || k.rank() != 5 || s.rank() != 5 || v.rank() != 5 || e.rank() != 4 {
            bad();
        }
        let qs = q.shape();
        let d = StaDims {
            b: qs[0],
            h: qs[1],
            t: qs[2],
            m: qs[3],
            n: k.dim(3),
            dk: qs[4],
            ds: s.dim(4),
            dv: v.dim(4),
            lags: e.dim(1),
        };
        let lead = |x: &Tensor| x.shape()[..3] == qs[..3];
        if !lead(k)
            || !lead(s)
            || !lead(v)
            || k.dim(4) != d.dk
            || s.dim(3) != d.n
            || v.dim(3) != d.n
            || e.dim(0) != d.h
            || e.dim(2) != d.n
            || e.dim(3) != d.ds
            || d.lags < min_lags
        {
            bad();
        }
        d
    }
}

/// What the forward pass keeps for [`sta_backward`]: C_t `[B,H,T,M,ds]` and the softmax
/// probabilities `[B,H,T,M,N]`.
#[derive(Clone, Debug)]
pub struct StaSaved {
    /// The reassociated context C_t per step.
    pub c: Vec<f32>,
    /// softmax_rows(score_t) per step.
    pub prob: Vec<f32>,
}

/// Gradients of STA with respect to its five inputs (shapes as the inputs).
#[derive(Clone, Debug)]
pub struct StaGrads {
    /// dL/dQ.
    pub dq: Tensor,
    /// dL/dK.
    pub dk: Tensor,
    /// dL/ds.
    pub ds: Tensor,
    /// dL/dE.
    pub de: Tensor,
    /// dL/dV.
    pub dv: Tensor,
}

// ---------------------------------------------------------------------------------------------
// Naive oracle (f64)
// ---------------------------------------------------------------------------------------------

/// The STA formula from scratch in f64 over raw slices (one call covers all B·H):
/// score_t = Σ_{τ∈W(t)} (Q_τK_τᵀ)(S_τS_tᵀ)·scale with S_τ = s_τ + E_{min(t−τ, lag_clamp)}.
/// `window = None` means the whole episode (τ = 0..t). `norm_k` picks the normalizer.
#[allow(clippy::too_many_arguments)]
pub fn sta_naive_f64(
    d: &StaDims,
    q: &[f64],
    k: &[f64],
    s: &[f64],
    e: &[f64],
    v: &[f64],
    window: Option<usize>,
    lag_clamp: usize,
    norm_k: usize,
) -> Vec<f64> {
    let StaDims {
        b,
        h,
        t: tl,
        m,
        n,
        dk,
        ds,
        dv,
        lags,
    } = *d;
    assert!(
        lag_clamp < lags,
        "sta_naive: lag clamp {lag_clamp} needs {} lag embeddings, E has {lags}",
        lag_clamp + 1
    );
    let scale = 1.0 / ((dk * ds * norm_k.max(1)) as f64).sqrt();
    let mut out = vec![0.0f64; b * h * tl * m * dv];
    for bh in 0..b * h {
        let hh = bh % h;
        let e_h = &e[hh * lags * n * ds..];
        let qo = bh * tl * m * dk;
        let ko = bh * tl * n * dk;
        let so = bh * tl * n * ds;
        let vo = bh * tl * n * dv;
        for t in 0..tl {
            let lo = window.map_or(0, |w| t.saturating_sub(w));
            let mut score = vec![0.0f64; m * n];
            let st = |nn: usize, c: usize| s[so + (t * n + nn) * ds + c] + e_h[nn * ds + c];
            for tau in lo..=t {
                let j = (t - tau).min(lag_clamp);
                for i in 0..m {
                    for a in 0..n {
                        let mut qk = 0.0;
                        for l in 0..dk {
                            qk += q[qo + (tau * m + i) * dk + l] * k[ko + (tau * n + a) * dk + l];
                        }
                        for c2 in 0..n {
                            let mut ss = 0.0;
                            for c in 0..ds {
                                let s_tau =
                                    s[so + (tau * n + a) * ds + c] + e_h[(j * n + a) * ds + c];
                                ss += s_tau * st(c2, c);
                            }
                            score[i * n + c2] += qk * ss;
                        }
                    }
                }
            }
            for i in 0..m {
                let row = &mut score[i * n..(i + 1) * n];
                let mx = row.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let mut sum = 0.0;
                for x in row.iter_mut() {
                    *x = ((*x - mx) * scale).exp();
                    sum += *x;
                }
                for a in 0..n {
                    let p = row[a] / sum;
                    for c in 0..dv {
                        out[((bh * tl + t) * m + i) * dv + c] += p * v[vo + (t * n + a) * dv + c];
                    }
                }
            }
        }
    }
    out
}

fn to64(t: &Tensor) -> Vec<f64> {
    t.data().iter().map(|&x| x as f64).collect()
}

/// The naive oracle for windowed STA with `history` (its window, lag plan and normalizer),
/// f64 inside.
pub fn sta_naive(x: StaInputs, history: &History) -> Tensor {
    sta_naive_general(x, Some(history.k), history.max_lag(), history.k)
}

/// The general naive oracle: `window` (None = unbounded), lag embeddings clamped at
/// `lag_clamp` (lags ≥ R share E_R), normalizer 1/√(dk·ds·max(norm_k,1)).
pub fn sta_naive_general(
    x: StaInputs,
    window: Option<usize>,
    lag_clamp: usize,
    norm_k: usize,
) -> Tensor {
    let StaInputs { q, keys, s, e, v } = x;
    let d = StaDims::read("sta_naive", q, keys, s, e, v, lag_clamp + 1);
    let out = sta_naive_f64(
        &d,
        &to64(q),
        &to64(keys),
        &to64(s),
        &to64(e),
        &to64(v),
        window,
        lag_clamp,
        norm_k,
    );
    Tensor::from_vec(
        out.into_iter().map(|x| x as f32).collect(),
        &[d.b, d.h, d.t, d.m, d.dv],
    )
}

// ---------------------------------------------------------------------------------------------
// Per-(batch, head) kernels
// ---------------------------------------------------------------------------------------------

/// Slices of one (batch, head) pair.
struct Bh<'a> {
    q: &'a [f32],
    k: &'a [f32],
    s: &'a [f32],
    e: &'a [f32],
    v: &'a [f32],
}

fn bh_slices<'a>(
    d: &StaDims,
    i: usize,
    q: &'a Tensor,
    k: &'a Tensor,
    s: &'a Tensor,
    e: &'a Tensor,
    v: &'a Tensor,
) -> Bh<'a> {
    let StaDims {
        h,
        t,
        m,
        n,
        dk,
        ds,
        dv,
        lags,
        ..
    } = *d;
    let hh = i % h;
    Bh {
        q: &q.data()[i * t * m * dk..(i + 1) * t * m * dk],
        k: &k.data()[i * t * n * dk..(i + 1) * t * n * dk],
        s: &s.data()[i * t * n * ds..(i + 1) * t * n * ds],
        e: &e.data()[hh * lags * n * ds..(hh + 1) * lags * n * ds],
        v: &v.data()[i * t * n * dv..(i + 1) * t * n * dv],
    }
}

/// A_τ = Q_τ K_τᵀ for every τ, `[T, M, N]`.
#[inline(always)]
fn scores_a(d: &StaDims, x: &Bh) -> Vec<f32> {
    let StaDims { t, m, n, dk, .. } = *d;
    let mut a = vec![0.0f32; t * m * n];
    for tau in 0..t {
        gemm_nt(
            &mut a[tau * m * n..(tau + 1) * m * n],
            &x.q[tau * m * dk..(tau + 1) * m * dk],
            &x.k[tau * n * dk..(tau + 1) * n * dk],
            m,
            n,
            dk,
            1.0,
        );
    }
    a
}

// Paper form for one (b,h): score_t = Σ_τ A_τ (S_τ S_tᵀ).
multiversion! {
fn paper_bh(d: &StaDims, hist: usize, scale: f32, x: &Bh, out: &mut [f32]) {
    let StaDims {
        t: tl,
        m,
        n,
        ds,
        dv,
        ..
    } = *d;
    let a = scores_a(d, x);
    let (mut st, mut sta, mut bb, mut z) = (
        vec![0.0; n * ds],
        vec![0.0; n * ds],
        vec![0.0; n * n],
        vec![0.0; m * n],
    );
    for t in 0..tl {
        shifted(&mut st, &x.s[t * n * ds..(t + 1) * n * ds], &x.e[..n * ds]);
        z.fill(0.0);
        for tau in t.saturating_sub(hist)..=t {
            let j = t - tau;
            shifted(
                &mut sta,
                &x.s[tau * n * ds..(tau + 1) * n * ds],
                &x.e[j * n * ds..(j + 1) * n * ds],
            );
            bb.fill(0.0);
            gemm_nt(&mut bb, &sta, &st, n, n, ds, 1.0);
            gemm_nn(&mut z, &a[tau * m * n..(tau + 1) * m * n], &bb, m, n, n);
        }
        z.iter_mut().for_each(|v| *v *= scale);
        softmax_rows(&mut z, n);
        gemm_nn(
            &mut out[t * m * dv..(t + 1) * m * dv],
            &z,
            &x.v[t * n * dv..(t + 1) * n * dv],
            m,
            n,
            dv,
        );
    }
}
}

// Prefix form for one (b,h); fills out `[T,M,dv]`, c `[T,M,ds]`, prob `[T,M,N]` (all zeroed).
multiversion! {
#[allow(clippy::too_many_arguments)]
fn prefix_fwd_bh(
    d: &StaDims,
    hist: usize,
    rc: usize,
    scale: f32,
    x: &Bh,
    out: &mut [f32],
    c: &mut [f32],
    prob: &mut [f32],
) {
    let StaDims {
        t: tl,
        m,
        n,
        ds,
        dv,
        ..
    } = *d;
    let (mn, mds, nds) = (m * n, m * ds, n * ds);
    let a = scores_a(d, x);
    // P_τ = Q_τ (K_τᵀ s_τ) computed as A_τ s_τ (M·N·ds flops instead of (M+N)·dk·ds).
    let mut p = vec![0.0f32; tl * mds];
    for tau in 0..tl {
        gemm_nn(
            &mut p[tau * mds..(tau + 1) * mds],
            &a[tau * mn..(tau + 1) * mn],
            &x.s[tau * nds..(tau + 1) * nds],
            m,
            n,
            ds,
        );
    }
    // Sliding-window sum of P kept in f64 so add/subtract does not drift.
    let mut psum = vec![0.0f64; mds];
    let mut st = vec![0.0f32; nds];
    // Lag clamp: lags ≥ rc share E_rc; asum = Σ_{τ=t−hist}^{t−rc} A_τ (sliding, f64).
    let shared = rc <= hist;
    let (mut asum, mut af) = (vec![0.0f64; mn], vec![0.0f32; mn]);
    for t in 0..tl {
        if shared {
            if t >= rc {
                let new = t - rc;
                for (acc, &v) in asum.iter_mut().zip(&a[new * mn..(new + 1) * mn]) {
                    *acc += v as f64;
                }
            }
            if t > hist {
                let old = t - hist - 1;
                for (acc, &v) in asum.iter_mut().zip(&a[old * mn..(old + 1) * mn]) {
                    *acc -= v as f64;
                }
            }
        }
        for (acc, &v) in psum.iter_mut().zip(&p[t * mds..(t + 1) * mds]) {
            *acc += v as f64;
        }
        if t > hist {
            let old = t - hist - 1;
            for (acc, &v) in psum.iter_mut().zip(&p[old * mds..(old + 1) * mds]) {
                *acc -= v as f64;
            }
        }
        let ct = &mut c[t * mds..(t + 1) * mds];
        for (o, &v) in ct.iter_mut().zip(&psum) {
            *o = v as f32;
        }
        // Lag term Σ_{j<rc} A_{t−j} E_j (+ asum · E_rc when clamped).
        if shared && t >= rc {
            for (o, &v) in af.iter_mut().zip(&asum) {
                *o = v as f32;
            }
            gemm_nn(ct, &af, &x.e[rc * nds..(rc + 1) * nds], m, n, ds);
        }
        let a_ = &a;
        gemm_nn_sum(
            ct,
            (t + 1).min(rc),
            |j| {
                (
                    &a_[(t - j) * mn..(t - j + 1) * mn],
                    &x.e[j * nds..(j + 1) * nds],
                )
            },
            m,
            n,
            ds,
        );
        shifted(&mut st, &x.s[t * nds..(t + 1) * nds], &x.e[..nds]);
        let z = &mut prob[t * mn..(t + 1) * mn];
        gemm_nt(z, ct, &st, m, n, ds, scale);
        softmax_rows(z, n);
        gemm_nn(
            &mut out[t * m * dv..(t + 1) * m * dv],
            z,
            &x.v[t * n * dv..(t + 1) * n * dv],
            m,
            n,
            dv,
        );
    }
}
}

/// Output slices of one (b,h) for the backward pass.
struct BhGrads<'a> {
    dq: &'a mut [f32],
    dk: &'a mut [f32],
    ds: &'a mut [f32],
    dv: &'a mut [f32],
}

// Backward of the prefix form for one (b,h); `de` is this head's `[L,N,ds]` accumulator.
multiversion! {
#[allow(clippy::too_many_arguments)]
fn prefix_bwd_bh(
    d: &StaDims,
    hist: usize,
    rc: usize,
    scale: f32,
    x: &Bh,
    c: &[f32],
    prob: &[f32],
    dout: &[f32],
    g: BhGrads,
    de: &mut [f32],
) {
    let StaDims {
        t: tl,
        m,
        n,
        dk,
        ds,
        dv,
        ..
    } = *d;
    let (mn, mds, nds) = (m * n, m * ds, n * ds);
    let a = scores_a(d, x);
    let mut dc = vec![0.0f32; tl * mds];
    let (mut st, mut dz, mut dst) = (vec![0.0f32; nds], vec![0.0f32; mn], vec![0.0f32; nds]);
    for t in 0..tl {
        let dot_ = &dout[t * m * dv..(t + 1) * m * dv];
        let pt = &prob[t * mn..(t + 1) * mn];
        let vt = &x.v[t * n * dv..(t + 1) * n * dv];
        // out_t = Π_t V_t: dV_t = Π_tᵀ dO_t, dΠ_t = dO_t V_tᵀ.
        gemm_tn(&mut g.dv[t * n * dv..(t + 1) * n * dv], pt, dot_, m, n, dv);
        dz.fill(0.0);
        gemm_nt(&mut dz, dot_, vt, m, n, dv, scale);
        softmax_rows_backward(pt, &mut dz, n);
        // score = scale · C_t S_tᵀ: dC_t = dZ S_t, dS_t = dZᵀ C_t (scale folded into dZ).
        shifted(&mut st, &x.s[t * nds..(t + 1) * nds], &x.e[..nds]);
        gemm_nn(&mut dc[t * mds..(t + 1) * mds], &dz, &st, m, n, ds);
        dst.fill(0.0);
        gemm_tn(&mut dst, &dz, &c[t * mds..(t + 1) * mds], m, n, ds);
        add_into(&mut g.ds[t * nds..(t + 1) * nds], &dst);
        add_into(&mut de[..nds], &dst);
    }
    // dC as [M, T·ds]; dE of the unclamped lags accumulates as [N, lags·ds].
    let rcu = rc.min(tl);
    let mut dcp = vec![0.0f32; tl * mds];
    for t in 0..tl {
        for mm in 0..m {
            dcp[mm * tl * ds + t * ds..][..ds].copy_from_slice(&dc[t * mds + mm * ds..][..ds]);
        }
    }
    // E as [N, lags·ds] (columns indexed like the dC rows): dA entries are dot products
    // along it, and dE accumulates in the same layout.
    let lw = rcu * ds;
    let mut ent = vec![0.0f32; n * lw];
    for j in 0..rcu {
        for nn in 0..n {
            ent[nn * lw + j * ds..][..ds].copy_from_slice(&x.e[j * nds + nn * ds..][..ds]);
        }
    }
    let mut dep = vec![0.0f32; n * rcu * ds];
    // dP_τ = Σ_{t=τ}^{min(T−1, τ+k)} dC_t (suffix sliding sum, f64).
    let mut dpsum = vec![0.0f64; mds];
    let (mut dp, mut da) = (vec![0.0f32; mds], vec![0.0f32; mn]);
    // Clamp: dCsum_τ = Σ_{t=τ+rc}^{min(T−1, τ+hist)} dC_t feeds A_τ through E_rc.
    let shared = rc <= hist;
    let (mut dcsum, mut dcs) = (vec![0.0f64; mds], vec![0.0f32; mds]);
    for tau in (0..tl).rev() {
        if shared {
            if tau + rc < tl {
                let new = tau + rc;
                for (acc, &v) in dcsum.iter_mut().zip(&dc[new * mds..(new + 1) * mds]) {
                    *acc += v as f64;
                }
            }
            if tau + hist + 1 < tl {
                let old = tau + hist + 1;
                for (acc, &v) in dcsum.iter_mut().zip(&dc[old * mds..(old + 1) * mds]) {
                    *acc -= v as f64;
                }
            }
        }
        for (acc, &v) in dpsum.iter_mut().zip(&dc[tau * mds..(tau + 1) * mds]) {
            *acc += v as f64;
        }
        if tau + hist + 1 < tl {
            let old = tau + hist + 1;
            for (acc, &v) in dpsum.iter_mut().zip(&dc[old * mds..(old + 1) * mds]) {
                *acc -= v as f64;
            }
        }
        for (o, &v) in dp.iter_mut().zip(&dpsum) {
            *o = v as f32;
        }
        let a_tau = &a[tau * mn..(tau + 1) * mn];
        let s_tau = &x.s[tau * nds..(tau + 1) * nds];
        // P_τ = A_τ s_τ: dA_τ += dP_τ s_τᵀ, ds_τ += A_τᵀ dP_τ.
        da.fill(0.0);
        gemm_nt(&mut da, &dp, s_tau, m, n, ds, 1.0);
        gemm_tn(&mut g.ds[tau * nds..(tau + 1) * nds], a_tau, &dp, m, n, ds);
        // Lag term A_τ E_j feeds C_{τ+j}: dA_τ += Σ_j dC_{τ+j} E_jᵀ, dE_j += A_τᵀ dC_{τ+j}.
        // In the [M, T·ds] / [N, lags·ds] layouts the sum over j is one long dot per entry.
        let w = rcu.min(tl - tau) * ds;
        for mm in 0..m {
            let dcr = &dcp[mm * tl * ds + tau * ds..][..w];
            for nn in 0..n {
                da[mm * n + nn] += dot(dcr, &ent[nn * lw..][..w]);
            }
            for nn in 0..n {
                axpy(&mut dep[nn * rcu * ds..][..w], a_tau[mm * n + nn], dcr);
            }
        }
        if shared && tau + rc < tl {
            for (o, &v) in dcs.iter_mut().zip(&dcsum) {
                *o = v as f32;
            }
            let er = &x.e[rc * nds..(rc + 1) * nds];
            gemm_nt(&mut da, &dcs, er, m, n, ds, 1.0);
            gemm_tn(&mut de[rc * nds..(rc + 1) * nds], a_tau, &dcs, m, n, ds);
        }
        // A_τ = Q_τ K_τᵀ: dQ_τ = dA_τ K_τ, dK_τ = dA_τᵀ Q_τ.
        gemm_nn(
            &mut g.dq[tau * m * dk..(tau + 1) * m * dk],
            &da,
            &x.k[tau * n * dk..(tau + 1) * n * dk],
            m,
            n,
            dk,
        );
        gemm_tn(
            &mut g.dk[tau * n * dk..(tau + 1) * n * dk],
            &da,
            &x.q[tau * m * dk..(tau + 1) * m * dk],
            m,
            n,
            dk,
        );
    }
    for j in 0..rcu {
        for nn in 0..n {
            add_into(&mut de[j * nds + nn * ds..][..ds], &dep[nn * rcu * ds + j * ds..][..ds]);
        }
    }
}
}

// ---------------------------------------------------------------------------------------------
// Public sequence-mode entry points
// ---------------------------------------------------------------------------------------------

fn flops(d: &StaDims, hist: usize) -> usize {
    d.b * d.h * d.t * (hist.min(d.t) + 2) * d.m * d.n * (d.ds + d.dk)
}

/// Paper-form STA over a sequence (exact lags, history `k`, E `[H,≥k+1,N,ds]`):
/// Σ_τ (Q_τK_τᵀ)(S_τS_tᵀ).
pub fn sta_paper(x: StaInputs, k: usize) -> Tensor {
    let history = History::exact(k);
    let d = x.dims("sta_paper", &history);
    let scale = history.scale(d.dk, d.ds);
    let mut out = vec![0.0f32; d.b * d.h * d.t * d.m * d.dv];
    let chunk = (d.t * d.m * d.dv).max(1);
    for_each_head(
        out.par_chunks_mut(chunk).enumerate(),
        spread(d.b * d.h, flops(&d, k) * 2),
        || (),
        |_, (i, o)| simd(|| paper_bh(&d, k, scale, &x.bh(&d, i), o)),
    );
    Tensor::from_vec(out, &[d.b, d.h, d.t, d.m, d.dv])
}

/// The five inputs of one STA call: q `[B,H,T,M,dk]`, keys `[B,H,T,N,dk]`, s `[B,H,T,N,ds]`,
/// lag embeddings e `[H,L,N,ds]` (L ≥ [`History::lag_rows`]), v `[B,H,T,N,dv]`.
#[derive(Clone, Copy, Debug)]
pub struct StaInputs<'a> {
    /// Queries Q.
    pub q: &'a Tensor,
    /// Keys K.
    pub keys: &'a Tensor,
    /// State projections s.
    pub s: &'a Tensor,
    /// Lag embeddings E.
    pub e: &'a Tensor,
    /// Values V.
    pub v: &'a Tensor,
}

impl<'a> StaInputs<'a> {
    /// The inputs in paper order (q, keys, s, e, v).
    pub fn new(
        q: &'a Tensor,
        keys: &'a Tensor,
        s: &'a Tensor,
        e: &'a Tensor,
        v: &'a Tensor,
    ) -> StaInputs<'a> {
        StaInputs { q, keys, s, e, v }
    }

    fn dims(&self, op: &str, history: &History) -> StaDims {
        StaDims::read(
            op,
            self.q,
            self.keys,
            self.s,
            self.e,
            self.v,
            history.lag_rows(),
        )
    }

    fn bh(&self, d: &StaDims, i: usize) -> Bh<'a> {
        bh_slices(d, i, self.q, self.keys, self.s, self.e, self.v)
    }
}

/// Reassociated (prefix-form) STA forward over a sequence — the default implementation —
/// returning the output `[B,H,T,M,dv]` and what [`sta_backward`] needs. `history` sets the
/// window and the lag plan (oracle: [`sta_naive`] with the same history).
pub fn sta_forward(x: StaInputs, history: &History) -> (Tensor, StaSaved) {
    let d = x.dims("sta_forward", history);
    let (hist, rc) = (history.k, history.own_lags());
    let scale = history.scale(d.dk, d.ds);
    let bh = d.b * d.h;
    let mut out = vec![0.0f32; bh * d.t * d.m * d.dv];
    let mut c = vec![0.0f32; bh * d.t * d.m * d.ds];
    let mut prob = vec![0.0f32; bh * d.t * d.m * d.n];
    let (co, cc, cp) = (
        (d.t * d.m * d.dv).max(1),
        (d.t * d.m * d.ds).max(1),
        (d.t * d.m * d.n).max(1),
    );
    for_each_head(
        out.par_chunks_mut(co)
            .zip(c.par_chunks_mut(cc))
            .zip(prob.par_chunks_mut(cp))
            .enumerate(),
        spread(bh, flops(&d, hist)),
        || (),
        |_, (i, ((o, cb), pb))| {
            simd(|| prefix_fwd_bh(&d, hist, rc, scale, &x.bh(&d, i), o, cb, pb))
        },
    );
    (
        Tensor::from_vec(out, &[d.b, d.h, d.t, d.m, d.dv]),
        StaSaved { c, prob },
    )
}

/// Backward of [`sta_forward`] (same inputs and history): gradients for q, keys, s, e, v
/// given dL/dout `[B,H,T,M,dv]`; dE rows past [`History::max_lag`] are 0.
pub fn sta_backward(x: StaInputs, history: &History, saved: &StaSaved, dout: &Tensor) -> StaGrads {
    let StaInputs {
        q,
        keys: k,
        s,
        e,
        v,
    } = x;
    let (hist, rc) = (history.k, history.own_lags());
    let d = x.dims("sta_backward", history);
    assert_eq!(
        dout.shape(),
        &[d.b, d.h, d.t, d.m, d.dv],
        "sta_backward: dout shape {:?} vs q {:?}",
        dout.shape(),
        q.shape()
    );
    let scale = history.scale(d.dk, d.ds);
    let bh = d.b * d.h;
    let mut dq = zeroed_vec(q.numel());
    let mut dk = zeroed_vec(k.numel());
    let mut ds = zeroed_vec(s.numel());
    let mut dv = zeroed_vec(v.numel());
    let head_e = d.lags * d.n * d.ds;
    let (cq, ck, cs, cv) = (
        (d.t * d.m * d.dk).max(1),
        (d.t * d.n * d.dk).max(1),
        (d.t * d.n * d.ds).max(1),
        (d.t * d.n * d.dv).max(1),
    );
    let (cc, cp, co) = (d.t * d.m * d.ds, d.t * d.m * d.n, d.t * d.m * d.dv);
    // Each job accumulates dE of all heads (E is shared across the batch); the jobs' dE sum.
    let de = sum_heads(
        dq.par_chunks_mut(cq)
            .zip(dk.par_chunks_mut(ck))
            .zip(ds.par_chunks_mut(cs))
            .zip(dv.par_chunks_mut(cv))
            .enumerate(),
        spread_in_few_jobs(bh, 2 * flops(&d, hist)),
        d.h * head_e,
        |de, (i, (((dq, dk), ds), dv))| {
            let hh = i % d.h;
            simd(|| {
                prefix_bwd_bh(
                    &d,
                    hist,
                    rc,
                    scale,
                    &x.bh(&d, i),
                    &saved.c[i * cc..(i + 1) * cc],
                    &saved.prob[i * cp..(i + 1) * cp],
                    &dout.data()[i * co..(i + 1) * co],
                    BhGrads { dq, dk, ds, dv },
                    &mut de[hh * head_e..(hh + 1) * head_e],
                )
            })
        },
    );
    StaGrads {
        dq: Tensor::from_vec(dq, q.shape()),
        dk: Tensor::from_vec(dk, k.shape()),
        ds: Tensor::from_vec(ds, s.shape()),
        de: Tensor::from_vec(de, e.shape()),
        dv: Tensor::from_vec(dv, v.shape()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::testutil::{rand, rel_err};

    /// The five tensors of [`inputs`] as [`StaInputs`].
    fn at(x: &[Tensor; 5]) -> StaInputs<'_> {
        StaInputs::new(&x[0], &x[1], &x[2], &x[3], &x[4])
    }

    #[allow(clippy::too_many_arguments)]
    pub(crate) fn inputs(
        b: usize,
        h: usize,
        t: usize,
        m: usize,
        n: usize,
        dk: usize,
        ds: usize,
        dv: usize,
        lags: usize,
        seed: u64,
    ) -> [Tensor; 5] {
        [
            rand(&[b, h, t, m, dk], seed),
            rand(&[b, h, t, n, dk], seed + 1),
            rand(&[b, h, t, n, ds], seed + 2),
            rand(&[h, lags, n, ds], seed + 3),
            rand(&[b, h, t, n, dv], seed + 4),
        ]
    }

    /// Sampled shape combinations from {1,3,8,16,64}, each k, T > k and T ≤ k, B > 1.
    /// (b, h, t, m, n, dk, ds, k).
    type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

    fn cases() -> Vec<Case> {
        // (b, h, t, m, n, dk, ds, k)
        vec![
            (2, 2, 5, 3, 8, 16, 3, 0),
            (1, 1, 3, 1, 1, 1, 1, 1),
            (2, 1, 6, 8, 16, 8, 16, 1),
            (3, 2, 7, 3, 3, 64, 8, 3),
            (2, 1, 2, 8, 3, 3, 64, 3),
            (2, 2, 20, 8, 16, 16, 8, 15),
            (2, 1, 9, 16, 8, 8, 3, 15),
            (1, 1, 17, 1, 16, 64, 64, 15),
        ]
    }

    #[test]
    fn naive_paper_prefix_agree() {
        for (ci, &(b, h, t, m, n, dk, ds, k)) in cases().iter().enumerate() {
            let dv = [3, 8, 16][ci % 3];
            let xs = inputs(b, h, t, m, n, dk, ds, dv, k + 1, 10 * ci as u64);
            let oracle = sta_naive(at(&xs), &History::exact(k));
            let paper = sta_paper(at(&xs), k);
            let prefix = sta_forward(at(&xs), &History::exact(k)).0;
            let (rp, rx) = (rel_err(&paper, &oracle), rel_err(&prefix, &oracle));
            assert!(
                rp <= 1e-5 && rx <= 1e-5,
                "case {ci} {:?}: paper {rp:e} prefix {rx:e}",
                (b, h, t, m, n, dk, ds, k)
            );
        }
    }

    /// Clamped prefix form (lags ≥ R share E_R, sliding sum) equals the clamped oracle for
    /// k ∈ {20, 40} with R = 16 (and small R), T below and above k; E with extra rows is accepted.
    #[test]
    fn clamped_prefix_equals_clamped_oracle() {
        // (b, h, t, m, n, dk, ds, dv, k, r, extra E rows)
        for (ci, &(b, h, t, m, n, dk, ds, dv, k, r, extra)) in [
            (2, 1, 30, 3, 4, 5, 3, 2, 20, 16, 0),
            (1, 2, 45, 2, 3, 3, 4, 3, 40, 16, 5),
            (2, 1, 12, 3, 2, 4, 3, 2, 20, 16, 0),
            (1, 1, 9, 2, 3, 2, 2, 2, 5, 2, 0),
            (1, 1, 6, 2, 3, 2, 2, 2, 4, 0, 1),
        ]
        .iter()
        .enumerate()
        {
            let rows = r.min(k) + 1 + extra;
            let xs = inputs(b, h, t, m, n, dk, ds, dv, rows, 40 + ci as u64);
            let oracle = sta_naive_general(at(&xs), Some(k), r, k);
            let got = sta_forward(at(&xs), &History::clamped(k, r)).0;
            let err = rel_err(&got, &oracle);
            assert!(err <= 1e-5, "case {ci}: clamped vs oracle {err:e}");
        }
        // k ≤ 16: the default plan is exact; the clamped oracle agrees with the exact one.
        let xs = inputs(1, 2, 20, 3, 4, 4, 4, 3, 16, 5);
        let got = sta_forward(at(&xs), &History::with_default_lags(15)).0;
        assert!(rel_err(&got, &sta_naive(at(&xs), &History::exact(15))) <= 1e-5);
        let clamped = History::clamped(15, 4);
        let got = sta_forward(at(&xs), &clamped).0;
        assert!(rel_err(&got, &sta_naive(at(&xs), &clamped)) <= 1e-5);
    }

    /// The clamped backward equals central differences of the clamped f64 oracle.
    #[test]
    fn clamped_backward_matches_oracle_finite_differences() {
        for &(b, h, t, m, n, dk, ds, dv, k, r) in &[
            (1, 2, 7, 2, 3, 2, 2, 2, 4, 2),
            (2, 1, 5, 2, 2, 3, 2, 2, 3, 0),
        ] {
            let xs = inputs(b, h, t, m, n, dk, ds, dv, r + 1, 17);
            let w = rand(&[b, h, t, m, dv], 78);
            let history = History::clamped(k, r);
            let (_, saved) = sta_forward(at(&xs), &history);
            let g = sta_backward(at(&xs), &history, &saved, &w);
            let an = [&g.dq, &g.dk, &g.ds, &g.de, &g.dv];
            let d = StaDims::read("t", &xs[0], &xs[1], &xs[2], &xs[3], &xs[4], r + 1);
            let mut x64: Vec<Vec<f64>> = xs.iter().map(to64).collect();
            let w64 = to64(&w);
            let loss = |x: &[Vec<f64>]| -> f64 {
                let o = sta_naive_f64(&d, &x[0], &x[1], &x[2], &x[3], &x[4], Some(k), r, k);
                o.iter().zip(&w64).map(|(a, b)| a * b).sum()
            };
            assert_matches_central_differences(&an, &mut x64, loss, &format!("k {k}, R {r}"));
        }
    }

    /// Every element of the analytic gradients `an` equals the central difference (step 1e-5)
    /// of `loss` over the f64 inputs `x64`.
    fn assert_matches_central_differences(
        an: &[&Tensor],
        x64: &mut [Vec<f64>],
        loss: impl Fn(&[Vec<f64>]) -> f64,
        case: &str,
    ) {
        for inp in 0..x64.len() {
            for j in 0..x64[inp].len() {
                let orig = x64[inp][j];
                x64[inp][j] = orig + 1e-5;
                let lp = loss(x64);
                x64[inp][j] = orig - 1e-5;
                let lm = loss(x64);
                x64[inp][j] = orig;
                let num = (lp - lm) / 2e-5;
                let a = an[inp].data()[j] as f64;
                assert!(
                    (a - num).abs() <= 1e-4 + 1e-3 * num.abs(),
                    "input {inp} elem {j}: analytic {a} numeric {num} ({case})"
                );
            }
        }
    }

    #[test]
    fn unbounded_oracle_equals_windowed_when_window_covers_episode() {
        let xs = inputs(2, 1, 6, 3, 8, 8, 8, 8, 7, 99);
        let a = sta_naive(at(&xs), &History::exact(6));
        let b = sta_naive_general(at(&xs), None, 6, 6);
        assert!(rel_err(&a, &b) < 1e-6);
    }

    #[test]
    #[should_panic(expected = "sta_forward")]
    fn shape_mismatch_panics_with_op_name() {
        let xs = inputs(1, 1, 3, 2, 3, 4, 4, 4, 2, 1);
        sta_forward(at(&xs), &History::exact(3));
    }

    /// The fused backward equals central differences of the f64 naive oracle.
    #[test]
    fn backward_matches_oracle_finite_differences() {
        for &(b, h, t, m, n, dk, ds, dv, k) in &[
            (2, 2, 5, 2, 3, 3, 2, 2, 2),
            (1, 1, 3, 3, 2, 2, 3, 2, 0),
            (2, 1, 3, 2, 3, 2, 2, 3, 4),
        ] {
            let xs = inputs(b, h, t, m, n, dk, ds, dv, k + 1, 7);
            let w = rand(&[b, h, t, m, dv], 77);
            let history = History::exact(k);
            let (_, saved) = sta_forward(at(&xs), &history);
            let g = sta_backward(at(&xs), &history, &saved, &w);
            let an = [&g.dq, &g.dk, &g.ds, &g.de, &g.dv];
            let d = StaDims::read("t", &xs[0], &xs[1], &xs[2], &xs[3], &xs[4], k + 1);
            let mut x64: Vec<Vec<f64>> = xs.iter().map(to64).collect();
            let w64 = to64(&w);
            let loss = |x: &[Vec<f64>]| -> f64 {
                let o = sta_naive_f64(&d, &x[0], &x[1], &x[2], &x[3], &x[4], Some(k), k, k);
                o.iter().zip(&w64).map(|(a, b)| a * b).sum()
            };
            assert_matches_central_differences(&an, &mut x64, loss, &format!("k {k}"));
        }
    }
}
