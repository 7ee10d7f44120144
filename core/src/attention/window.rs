//! Windowed scaled-dot-product attention: queries of step t attend to all tokens of the steps
//! in W(t) — cross-attention (paper eq. 1, keys = state tokens) or causal self-attention.
//!
//! q `[B,H,T,M,dk]`, k `[B,H,T,N,dk]`, v `[B,H,T,N,dv]` → `[B,H,T,M,dv]`; softmax over the
//! |W(t)|·N keys with scale 1/√dk. Keys/values are used as given: any time (lag) embedding is
//! added by the caller before projection. Self-attention is the case N = M with k, v computed
//! from the decoder tokens (the current step's M tokens included, no intra-step mask).
//! Sequence mode runs per (batch, head) over blocks of k+1 query steps: the block's scores
//! against its whole key range are one small GEMM, masked to each row's window by a softmax
//! over the window's columns only; the forward keeps the row log-sum-exp, and the backward
//! recomputes P from it and is five GEMMs per block (see `window_attention_backward`).

use super::per_head::{for_each_head, spread, Spread};
use super::step_simd::{self, gemm_segs, softmax_scaled, Seg};
use super::tiny_loops::{dot, simd};
use crate::ops::fastmath::exp_f32;
use crate::Tensor;
use rayon::prelude::*;

struct Dims {
    b: usize,
    h: usize,
    t: usize,
    m: usize,
    n: usize,
    dk: usize,
    dv: usize,
}

fn read(op: &str, q: &Tensor, k: &Tensor, v: &Tensor) -> Dims {
    let ok = q.rank() == 5
        && k.rank() == 5
        && v.rank() == 5
        && k.shape()[..3] == q.shape()[..3]
        && v.shape()[..4] == k.shape()[..4]
        && k.dim(4) == q.dim(4);
    if !ok {
        panic!(
            "{op}: expected q [B,H,T,M,dk], k [B,H,T,N,dk], v [B,H,T,N,dv]; got q {:?}, k {:?}, v {:?}",
            q.shape(),
            k.shape(),
            v.shape()
        );
    }
    let s = q.shape();
    Dims {
        b: s[0],
        h: s[1],
        t: s[2],
        m: s[3],
        n: k.dim(3),
        dk: s[4],
        dv: v.dim(4),
    }
}

/// Query steps per block of the blocked kernels: all of a window's keys fit one block's key
/// range, which spans at most `history + block` steps.
fn query_block(tl: usize, history: usize) -> usize {
    (history + 1).min(tl).max(1)
}

/// Key steps `[lo(t), t]` of query step `t` as columns `[c0, c1)` of a block whose keys start
/// at step `kl`.
#[inline(always)]
fn window_cols(t: usize, history: usize, kl: usize, n: usize) -> (usize, usize) {
    ((t.saturating_sub(history) - kl) * n, (t + 1 - kl) * n)
}

/// Scratch of the (batch, head) passes of one thread: scores, their gradient, a transpose and
/// K/Vᵀ (sized for the largest query block; every use writes before it reads).
struct Scratch {
    sc: Vec<f32>,
    dp: Vec<f32>,
    tr: Vec<f32>,
    kt: Vec<f32>,
}

impl Scratch {
    fn new(tl: usize, history: usize, m: usize, n: usize, dk: usize, dv: usize) -> Scratch {
        let tb = query_block(tl, history);
        let (rows, keys) = (tb * m, (tb + history.min(tl)) * n);
        Scratch {
            sc: vec![0.0; rows * keys],
            dp: vec![0.0; rows * keys],
            tr: vec![0.0; rows * keys],
            kt: vec![0.0; dk.max(dv) * keys],
        }
    }
}

/// Scores of one query block: `sc[rows×nk] = q_blk · k_blkᵀ` (unscaled).
#[inline(always)]
fn block_scores(
    sc: &mut [f32],
    kt: &mut [f32],
    q_blk: &[f32],
    k_blk: &[f32],
    rows: usize,
    nk: usize,
    dk: usize,
) {
    step_simd::transpose(&mut kt[..dk * nk], k_blk, nk, dk);
    let sc = &mut sc[..rows * nk];
    sc.fill(0.0);
    step_simd::gemm(sc, q_blk, &kt[..dk * nk], rows, dk, nk);
}

/// Windowed attention forward (history `k`): returns out `[B,H,T,M,dv]` and lse `[B,H,T,M]`.
pub fn window_attention_forward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    history: usize,
) -> (Tensor, Tensor) {
    let d = read("window_attention_forward", q, k, v);
    let Dims {
        b,
        h,
        t: tl,
        m,
        n,
        dk,
        dv,
    } = d;
    let scale = 1.0 / (dk as f32).sqrt();
    let mut out = vec![0.0f32; b * h * tl * m * dv];
    let mut lse = vec![0.0f32; b * h * tl * m];
    // Per (batch, head), blocks of query steps: S = Q Kᵀ as one GEMM over the block's key range,
    // a softmax over each row's window columns (zeros outside), then O = P V as one GEMM.
    let tb = query_block(tl, history);
    let scratch = || Scratch::new(tl, history, m, n, dk, dv);
    let f = |w: &mut Scratch, i: usize, o: &mut [f32], ls: &mut [f32]| {
        let qb = &q.data()[i * tl * m * dk..(i + 1) * tl * m * dk];
        let kb = &k.data()[i * tl * n * dk..(i + 1) * tl * n * dk];
        let vb = &v.data()[i * tl * n * dv..(i + 1) * tl * n * dv];
        for t0 in (0..tl).step_by(tb) {
            let t1 = (t0 + tb).min(tl);
            let kl = t0.saturating_sub(history);
            let (rows, nk) = ((t1 - t0) * m, (t1 - kl) * n);
            let q_blk = &qb[t0 * m * dk..t1 * m * dk];
            block_scores(
                &mut w.sc,
                &mut w.kt,
                q_blk,
                &kb[kl * n * dk..t1 * n * dk],
                rows,
                nk,
                dk,
            );
            for t in t0..t1 {
                let (c0, c1) = window_cols(t, history, kl, n);
                for r in 0..m {
                    let row_i = (t - t0) * m + r;
                    let row = &mut w.sc[row_i * nk..(row_i + 1) * nk];
                    let seg = &mut row[c0..c1];
                    let mx = seg.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    for x in seg.iter_mut() {
                        *x = exp_f32(scale * (*x - mx));
                    }
                    let l: f32 = seg.iter().sum();
                    let inv = 1.0 / l;
                    seg.iter_mut().for_each(|x| *x *= inv);
                    ls[t * m + r] = scale * mx + l.ln();
                    row[..c0].fill(0.0);
                    row[c1..].fill(0.0);
                }
            }
            let ob = &mut o[t0 * m * dv..t1 * m * dv];
            ob.fill(0.0);
            step_simd::gemm(
                ob,
                &w.sc[..rows * nk],
                &vb[kl * n * dv..t1 * n * dv],
                rows,
                nk,
                dv,
            );
        }
    };
    let (co, cl) = ((tl * m * dv).max(1), (tl * m).max(1));
    let work = b * h * tl * (history.min(tl) + 1) * m * n * (dk + dv);
    for_each_head(
        out.par_chunks_mut(co)
            .zip(lse.par_chunks_mut(cl))
            .enumerate(),
        spread(b * h, work),
        scratch,
        |w, (i, (o, l))| simd(|| f(w, i, o, l)),
    );
    (
        Tensor::from_vec(out, &[b, h, tl, m, dv]),
        Tensor::from_vec(lse, &[b, h, tl, m]),
    )
}

/// Backward of [`window_attention_forward`]: (dq, dk, dv) given out, lse and dL/dout.
#[allow(clippy::too_many_arguments)]
pub fn window_attention_backward(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    history: usize,
    out: &Tensor,
    lse: &Tensor,
    dout: &Tensor,
) -> (Tensor, Tensor, Tensor) {
    let d = read("window_attention_backward", q, k, v);
    let Dims {
        b,
        h,
        t: tl,
        m,
        n,
        dk,
        dv,
    } = d;
    assert!(
        out.shape() == [b, h, tl, m, dv]
            && dout.shape() == out.shape()
            && lse.shape() == [b, h, tl, m],
        "window_attention_backward: out {:?}, dout {:?}, lse {:?} do not fit q {:?}, v {:?}",
        out.shape(),
        dout.shape(),
        lse.shape(),
        q.shape(),
        v.shape()
    );
    let scale = 1.0 / (dk as f32).sqrt();
    let mut dq = vec![0.0f32; q.numel()];
    let mut dkk = vec![0.0f32; k.numel()];
    let mut dvv = vec![0.0f32; v.numel()];
    // Per (batch, head) and query block, with P recomputed from the saved row log-sum-exp:
    // dP = dO Vᵀ, dS = P ∘ (dP − rowsum(dO ∘ O)) / √dk, dQ = dS K, dK += dSᵀ Q, dV += Pᵀ dO.
    let tb = query_block(tl, history);
    let scratch = || Scratch::new(tl, history, m, n, dk, dv);
    let f = |w: &mut Scratch, i: usize, gq: &mut [f32], gk: &mut [f32], gv: &mut [f32]| {
        let qb = &q.data()[i * tl * m * dk..(i + 1) * tl * m * dk];
        let kb = &k.data()[i * tl * n * dk..(i + 1) * tl * n * dk];
        let vb = &v.data()[i * tl * n * dv..(i + 1) * tl * n * dv];
        let ob = &out.data()[i * tl * m * dv..(i + 1) * tl * m * dv];
        let gob = &dout.data()[i * tl * m * dv..(i + 1) * tl * m * dv];
        let lb = &lse.data()[i * tl * m..(i + 1) * tl * m];
        for t0 in (0..tl).step_by(tb) {
            let t1 = (t0 + tb).min(tl);
            let kl = t0.saturating_sub(history);
            let (rows, nk) = ((t1 - t0) * m, (t1 - kl) * n);
            let q_blk = &qb[t0 * m * dk..t1 * m * dk];
            let k_blk = &kb[kl * n * dk..t1 * n * dk];
            let do_blk = &gob[t0 * m * dv..t1 * m * dv];
            block_scores(&mut w.sc, &mut w.kt, q_blk, k_blk, rows, nk, dk);
            // dP = dO · Vᵀ.
            step_simd::transpose(&mut w.kt[..dv * nk], &vb[kl * n * dv..t1 * n * dv], nk, dv);
            let dp = &mut w.dp[..rows * nk];
            dp.fill(0.0);
            step_simd::gemm(dp, do_blk, &w.kt[..dv * nk], rows, dv, nk);
            for t in t0..t1 {
                let (c0, c1) = window_cols(t, history, kl, n);
                for r in 0..m {
                    let row_i = (t - t0) * m + r;
                    let gi = t * m + r;
                    let dd = dot(&gob[gi * dv..(gi + 1) * dv], &ob[gi * dv..(gi + 1) * dv]);
                    let l = lb[gi];
                    let p_row = &mut w.sc[row_i * nk..(row_i + 1) * nk];
                    let dp_row = &mut dp[row_i * nk..(row_i + 1) * nk];
                    for (x, g) in p_row[c0..c1].iter_mut().zip(&mut dp_row[c0..c1]) {
                        *x = exp_f32(scale * *x - l);
                        *g = *x * (*g - dd) * scale;
                    }
                    p_row[..c0].fill(0.0);
                    p_row[c1..].fill(0.0);
                    dp_row[..c0].fill(0.0);
                    dp_row[c1..].fill(0.0);
                }
            }
            step_simd::gemm(&mut gq[t0 * m * dk..t1 * m * dk], dp, k_blk, rows, nk, dk);
            step_simd::transpose(&mut w.tr[..nk * rows], dp, rows, nk);
            step_simd::gemm(
                &mut gk[kl * n * dk..t1 * n * dk],
                &w.tr[..nk * rows],
                q_blk,
                nk,
                rows,
                dk,
            );
            step_simd::transpose(&mut w.tr[..nk * rows], &w.sc[..rows * nk], rows, nk);
            step_simd::gemm(
                &mut gv[kl * n * dv..t1 * n * dv],
                &w.tr[..nk * rows],
                do_blk,
                nk,
                rows,
                dv,
            );
        }
    };
    let (cq, ck, cv) = (
        (tl * m * dk).max(1),
        (tl * n * dk).max(1),
        (tl * n * dv).max(1),
    );
    let work = 2 * b * h * tl * (history.min(tl) + 1) * m * n * (dk + dv);
    for_each_head(
        dq.par_chunks_mut(cq)
            .zip(dkk.par_chunks_mut(ck))
            .zip(dvv.par_chunks_mut(cv))
            .enumerate(),
        spread(b * h, work),
        scratch,
        |w, (i, ((a, bb), c))| simd(|| f(w, i, a, bb, c)),
    );
    (
        Tensor::from_vec(dq, q.shape()),
        Tensor::from_vec(dkk, k.shape()),
        Tensor::from_vec(dvv, v.shape()),
    )
}

/// The naive oracle of windowed attention (f64, scores of the whole window materialized).
pub fn window_attention_naive(q: &Tensor, k: &Tensor, v: &Tensor, history: usize) -> Tensor {
    let Dims {
        b,
        h,
        t: tl,
        m,
        n,
        dk,
        dv,
    } = read("window_attention_naive", q, k, v);
    let scale = 1.0 / (dk as f64).sqrt();
    let (qd, kd, vd) = (q.data(), k.data(), v.data());
    let mut out = vec![0.0f32; b * h * tl * m * dv];
    for bh in 0..b * h {
        for t in 0..tl {
            let lo = t.saturating_sub(history);
            for i in 0..m {
                let qi = &qd[((bh * tl + t) * m + i) * dk..][..dk];
                let keys: Vec<usize> = (lo * n..(t + 1) * n).collect();
                let sc: Vec<f64> = keys
                    .iter()
                    .map(|&key| {
                        let kj = &kd[(bh * tl * n + key) * dk..][..dk];
                        qi.iter()
                            .zip(kj)
                            .map(|(&a, &b)| a as f64 * b as f64)
                            .sum::<f64>()
                            * scale
                    })
                    .collect();
                let mx = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let w: Vec<f64> = sc.iter().map(|x| (x - mx).exp()).collect();
                let z: f64 = w.iter().sum();
                for c in 0..dv {
                    let acc: f64 = keys
                        .iter()
                        .zip(&w)
                        .map(|(&key, &wj)| wj * vd[(bh * tl * n + key) * dv + c] as f64)
                        .sum();
                    out[((bh * tl + t) * m + i) * dv + c] = (acc / z) as f32;
                }
            }
        }
    }
    Tensor::from_vec(out, &[b, h, tl, m, dv])
}

/// A KV cache for windowed attention in step mode: a ring buffer of the last k+1 steps of
/// keys and values per (environment, head), with a step counter per environment.
///
/// Layout per (environment, head): keys transposed `[dk][(k+1)·keys]` and values
/// `[(k+1)·keys][dv]`, so a step is two contiguous AVX-512 GEMMs, Q·K_winᵀ and softmax·V_win,
/// over the filled ring slots (a softmax over the whole window is order-free); no per-step
/// allocation besides the returned tensor.
pub struct KvCache {
    batch: usize,
    heads: usize,
    keys: usize,
    dk: usize,
    dv: usize,
    history: usize,
    kt_ring: Vec<f32>,
    v_ring: Vec<f32>,
    steps: Vec<usize>,
}

impl KvCache {
    /// A cache for `batch` envs, `heads` heads, `keys` tokens per step (N for cross-attention,
    /// M for self-attention), widths dk/dv, history k.
    pub fn new(
        batch: usize,
        heads: usize,
        keys: usize,
        dk: usize,
        dv: usize,
        history: usize,
    ) -> KvCache {
        let cap = history + 1;
        KvCache {
            batch,
            heads,
            keys,
            dk,
            dv,
            history,
            kt_ring: vec![0.0; batch * heads * cap * keys * dk],
            v_ring: vec![0.0; batch * heads * cap * keys * dv],
            steps: vec![0; batch],
        }
    }

    /// Steps seen by env `b` since its last reset.
    pub fn steps(&self, b: usize) -> usize {
        self.steps[b]
    }

    /// Clears env `b`'s history.
    pub fn reset_env(&mut self, b: usize) {
        assert!(
            b < self.batch,
            "KvCache::reset_env: env {b} out of range for batch {}",
            self.batch
        );
        self.steps[b] = 0;
    }

    /// One step: q `[B,H,M,dk]`, k `[B,H,keys,dk]`, v `[B,H,keys,dv]` → out `[B,H,M,dv]`.
    pub fn step(&mut self, q: &Tensor, k: &Tensor, v: &Tensor) -> Tensor {
        let (b, h, nk, dk, dv) = (self.batch, self.heads, self.keys, self.dk, self.dv);
        let ok = q.rank() == 4
            && q.shape()[..2] == [b, h]
            && q.dim(3) == dk
            && k.shape() == [b, h, nk, dk]
            && v.shape() == [b, h, nk, dv];
        if !ok {
            panic!(
                "KvCache::step: expected q [{b},{h},M,{dk}], k [{b},{h},{nk},{dk}], v [{b},{h},{nk},{dv}]; got q {:?}, k {:?}, v {:?}",
                q.shape(),
                k.shape(),
                v.shape()
            );
        }
        let m = q.dim(2);
        let cap = self.history + 1;
        let scale = 1.0 / (dk as f32).sqrt();
        let mut out = vec![0.0f32; b * h * m * dv];
        let steps = &self.steps;
        let history = self.history;
        let width = cap * nk;
        let f = |i: usize, kt: &mut [f32], vr: &mut [f32], o: &mut [f32], sc: &mut Vec<f32>| {
            let t = steps[i / h];
            let slot = t % cap;
            let kn = &k.data()[i * nk * dk..(i + 1) * nk * dk];
            for l in 0..dk {
                let row = &mut kt[l * width + slot * nk..l * width + (slot + 1) * nk];
                for (j, x) in row.iter_mut().enumerate() {
                    *x = kn[j * dk + l];
                }
            }
            vr[slot * nk * dv..(slot + 1) * nk * dv]
                .copy_from_slice(&v.data()[i * nk * dv..(i + 1) * nk * dv]);
            // Filled slots are 0..nwin: slot = t mod (k+1) and a reset restarts at slot 0.
            let cols = (t.min(history) + 1) * nk;
            sc.clear();
            sc.resize(m * cols, 0.0);
            gemm_segs(
                sc,
                cols,
                m,
                cols,
                &[Seg {
                    a: &q.data()[i * m * dk..(i + 1) * m * dk],
                    lda: dk,
                    b: kt,
                    ldb: width,
                    p: dk,
                }],
            );
            softmax_scaled(sc, m, cols, cols, scale);
            step_simd::gemm(o, sc, &vr[..cols * dv], m, cols, dv);
        };
        let (ck, cv, co) = (
            (cap * nk * dk).max(1),
            (cap * nk * dv).max(1),
            (m * dv).max(1),
        );
        let work = b * h * (history + 1) * m * nk * (dk + dv);
        // One environment's heads are too small to split well: threads only from B ≥ 2.
        let how = if b >= 2 {
            spread(b * h, work)
        } else {
            Spread::Serial
        };
        for_each_head(
            self.kt_ring
                .par_chunks_mut(ck)
                .zip(self.v_ring.par_chunks_mut(cv))
                .zip(out.par_chunks_mut(co))
                .enumerate(),
            how,
            || Vec::with_capacity(m * width),
            |sc, (i, ((kr, vr), o))| f(i, kr, vr, o, sc),
        );
        for s in &mut self.steps {
            *s += 1;
        }
        Tensor::from_vec(out, &[b, h, m, dv])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::testutil::{rand, rel_err};

    /// (b, h, t, m, n, dk, dv, k).
    type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

    const CASES: [Case; 6] = [
        // (b, h, t, m, n, dk, dv, k)
        (2, 2, 5, 3, 8, 16, 3, 0),
        (2, 1, 6, 8, 16, 8, 16, 1),
        (3, 2, 7, 1, 3, 64, 8, 3),
        (2, 1, 2, 8, 8, 3, 64, 3),
        (2, 2, 20, 8, 16, 16, 8, 15),
        (2, 1, 9, 16, 1, 1, 3, 15),
    ];

    #[test]
    fn forward_matches_naive() {
        for (ci, &(b, h, t, m, n, dk, dv, k)) in CASES.iter().enumerate() {
            let s = 500 + 10 * ci as u64;
            let (q, kk, v) = (
                rand(&[b, h, t, m, dk], s),
                rand(&[b, h, t, n, dk], s + 1),
                rand(&[b, h, t, n, dv], s + 2),
            );
            let (o, _) = window_attention_forward(&q, &kk, &v, k);
            let err = rel_err(&o, &window_attention_naive(&q, &kk, &v, k));
            assert!(err <= 1e-5, "case {ci}: {err:e}");
        }
    }

    /// Step mode with a KV cache equals the sequence output at every step, for cross-attention
    /// (keys = N state tokens) and self-attention (keys = the M decoder tokens), with a reset.
    #[test]
    fn kv_cache_step_equals_sequence() {
        for (ci, &(b, h, tl, m, n, dk, dv, k)) in CASES.iter().enumerate() {
            for selfattn in [false, true] {
                let n = if selfattn { m } else { n };
                let s = 700 + 10 * ci as u64;
                let (q, kk, v) = (
                    rand(&[b, h, tl, m, dk], s),
                    rand(&[b, h, tl, n, dk], s + 1),
                    rand(&[b, h, tl, n, dv], s + 2),
                );
                let (seq, _) = window_attention_forward(&q, &kk, &v, k);
                let r = tl / 2;
                let sub = |x: &Tensor| x.slice(2, r..tl);
                let (seq_r, _) = window_attention_forward(&sub(&q), &sub(&kk), &sub(&v), k);
                let mut cache = KvCache::new(b, h, n, dk, dv, k);
                for t in 0..tl {
                    if t == r {
                        cache.reset_env(1);
                    }
                    let o = cache.step(&q.select(2, t), &kk.select(2, t), &v.select(2, t));
                    for bb in 0..b {
                        let want = if bb == 1 && t >= r {
                            seq_r.select(0, 1).select(1, t - r)
                        } else {
                            seq.select(0, bb).select(1, t)
                        };
                        let err = rel_err(&o.select(0, bb), &want);
                        assert!(
                            err <= 1e-5,
                            "case {ci} self {selfattn} env {bb} t {t}: {err:e}"
                        );
                    }
                }
            }
        }
    }

    /// The textbook per-row backward in f64 (the oracle of the blocked GEMM backward).
    fn backward_naive(
        q: &Tensor,
        kk: &Tensor,
        v: &Tensor,
        history: usize,
        dout: &Tensor,
    ) -> [Vec<f64>; 3] {
        let Dims {
            b,
            h,
            t: tl,
            m,
            n,
            dk,
            dv,
        } = read("backward_naive", q, kk, v);
        let scale = 1.0 / (dk as f64).sqrt();
        let (qd, kd, vd, gd) = (q.data(), kk.data(), v.data(), dout.data());
        let (mut dq, mut dkk, mut dvv) = (
            vec![0.0f64; q.numel()],
            vec![0.0f64; kk.numel()],
            vec![0.0f64; v.numel()],
        );
        for bh in 0..b * h {
            for t in 0..tl {
                let keys: Vec<usize> = (t.saturating_sub(history) * n..(t + 1) * n)
                    .map(|j| bh * tl * n + j)
                    .collect();
                for i in 0..m {
                    let row = (bh * tl + t) * m + i;
                    let qi = &qd[row * dk..(row + 1) * dk];
                    let gi = &gd[row * dv..(row + 1) * dv];
                    let dotf = |a: &[f32], b: &[f32]| -> f64 {
                        a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum()
                    };
                    let sc: Vec<f64> = keys
                        .iter()
                        .map(|&j| scale * dotf(qi, &kd[j * dk..(j + 1) * dk]))
                        .collect();
                    let mx = sc.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = sc.iter().map(|x| (x - mx).exp()).sum();
                    let p: Vec<f64> = sc.iter().map(|x| (x - mx).exp() / z).collect();
                    let dp: Vec<f64> = keys
                        .iter()
                        .map(|&j| dotf(gi, &vd[j * dv..(j + 1) * dv]))
                        .collect();
                    let dd: f64 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
                    for (c, &j) in keys.iter().enumerate() {
                        let ds = p[c] * (dp[c] - dd) * scale;
                        for e in 0..dv {
                            dvv[j * dv + e] += p[c] * gi[e] as f64;
                        }
                        for e in 0..dk {
                            dq[row * dk + e] += ds * kd[j * dk + e] as f64;
                            dkk[j * dk + e] += ds * qi[e] as f64;
                        }
                    }
                }
            }
        }
        [dq, dkk, dvv]
    }

    /// The blocked backward equals the per-row f64 backward on random shapes: several blocks
    /// (history < T − 1), k = 0, windows not yet full, single tokens.
    #[test]
    fn backward_matches_naive() {
        for (ci, &(b, h, t, m, n, dk, dv, k)) in CASES.iter().enumerate() {
            let s = 900 + 10 * ci as u64;
            let (q, kk, v, w) = (
                rand(&[b, h, t, m, dk], s),
                rand(&[b, h, t, n, dk], s + 1),
                rand(&[b, h, t, n, dv], s + 2),
                rand(&[b, h, t, m, dv], s + 3),
            );
            let (o, lse) = window_attention_forward(&q, &kk, &v, k);
            let (dq, dk_, dv_) = window_attention_backward(&q, &kk, &v, k, &o, &lse, &w);
            let want = backward_naive(&q, &kk, &v, k, &w);
            for (name, got, want) in [
                ("dq", &dq, &want[0]),
                ("dk", &dk_, &want[1]),
                ("dv", &dv_, &want[2]),
            ] {
                let scale = want.iter().fold(1e-6f64, |a, x| a.max(x.abs()));
                let err = got
                    .data()
                    .iter()
                    .zip(want.iter())
                    .fold(0.0f64, |a, (&g, &w)| a.max((g as f64 - w).abs()));
                assert!(
                    err <= 2e-5 * scale,
                    "case {ci} {name}: max err {err:e} (scale {scale:e})"
                );
            }
        }
    }

    /// Backward equals central differences of the f64-accumulating naive forward.
    #[test]
    fn backward_matches_finite_differences() {
        for &(b, h, t, m, n, dk, dv, k) in &[
            (2, 1, 4, 2, 3, 3, 2, 1),
            (1, 2, 3, 3, 2, 2, 3, 0),
            (1, 1, 3, 2, 2, 4, 2, 5),
        ] {
            let q = rand(&[b, h, t, m, dk], 1);
            let kk = rand(&[b, h, t, n, dk], 2);
            let v = rand(&[b, h, t, n, dv], 3);
            let w = rand(&[b, h, t, m, dv], 4);
            let (o, lse) = window_attention_forward(&q, &kk, &v, k);
            let (dq, dk_, dv_) = window_attention_backward(&q, &kk, &v, k, &o, &lse, &w);
            let loss = |q: &Tensor, kk: &Tensor, v: &Tensor| -> f64 {
                window_attention_naive(q, kk, v, k)
                    .data()
                    .iter()
                    .zip(w.data())
                    .map(|(&a, &b)| a as f64 * b as f64)
                    .sum()
            };
            let mut xs = [q, kk, v];
            let an = [dq, dk_, dv_];
            for i in 0..3 {
                for j in 0..xs[i].numel() {
                    let orig = xs[i].data()[j];
                    let eps = 1e-2f32;
                    xs[i].data_mut()[j] = orig + eps;
                    let lp = loss(&xs[0], &xs[1], &xs[2]);
                    xs[i].data_mut()[j] = orig - eps;
                    let lm = loss(&xs[0], &xs[1], &xs[2]);
                    xs[i].data_mut()[j] = orig;
                    let num = (lp - lm) / (2.0 * eps as f64);
                    let a = an[i].data()[j] as f64;
                    assert!(
                        (a - num).abs() <= 1e-3 + 1e-2 * num.abs(),
                        "input {i} elem {j}: {a} vs {num}"
                    );
                }
            }
        }
    }
}
