//! Windowed scaled-dot-product attention: queries of step t attend to all tokens of the steps
//! in W(t) — cross-attention (paper eq. 1, keys = state tokens) or causal self-attention.
//!
//! q `[B,H,T,M,dk]`, k `[B,H,T,N,dk]`, v `[B,H,T,N,dv]` → `[B,H,T,M,dv]`; softmax over the
//! |W(t)|·N keys with scale 1/√dk. Keys/values are used as given: any time (lag) embedding is
//! added by the caller before projection. Self-attention is the case N = M with k, v computed
//! from the decoder tokens (the current step's M tokens included, no intra-step mask).
//! The forward pass is an online softmax over one N-key block per step (only an M×N tile of
//! scores exists at a time) and keeps the row log-sum-exp for the backward pass.

use super::fast::{self, gemm_segs, softmax_scaled, Seg};
use super::kernels::{axpy, dot, go_parallel, simd};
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

/// Online-softmax attention of the rows of `q` `[M,dk]` over `nblocks` key/value blocks
/// (`block(i)` gives keys `[N,dk]` and values `[N,dv]`); writes out `[M,dv]` and lse `[M]`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn attend<'a>(
    q: &[f32],
    m: usize,
    n: usize,
    dk: usize,
    dv: usize,
    scale: f32,
    nblocks: usize,
    block: impl Fn(usize) -> (&'a [f32], &'a [f32]),
    out: &mut [f32],
    lse: &mut [f32],
    sc: &mut [f32],
) {
    for i in 0..m {
        let qi = &q[i * dk..(i + 1) * dk];
        let acc = &mut out[i * dv..(i + 1) * dv];
        acc.fill(0.0);
        let (mut mx, mut l) = (f32::NEG_INFINITY, 0.0f32);
        for bi in 0..nblocks {
            let (kb, vb) = block(bi);
            let mut bm = f32::NEG_INFINITY;
            for j in 0..n {
                sc[j] = scale * dot(qi, &kb[j * dk..(j + 1) * dk]);
                bm = bm.max(sc[j]);
            }
            if bm > mx {
                let f = exp_f32(mx - bm);
                l *= f;
                acc.iter_mut().for_each(|x| *x *= f);
                mx = bm;
            }
            // Exponentials in their own pass so they vectorize.
            for x in sc[..n].iter_mut() {
                *x = exp_f32(*x - mx);
            }
            for j in 0..n {
                l += sc[j];
                axpy(acc, sc[j], &vb[j * dv..(j + 1) * dv]);
            }
        }
        let inv = 1.0 / l;
        acc.iter_mut().for_each(|x| *x *= inv);
        lse[i] = mx + l.ln();
    }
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
    let f = |i: usize, o: &mut [f32], ls: &mut [f32]| {
        let qb = &q.data()[i * tl * m * dk..];
        let kb = &k.data()[i * tl * n * dk..(i + 1) * tl * n * dk];
        let vb = &v.data()[i * tl * n * dv..(i + 1) * tl * n * dv];
        let mut sc = vec![0.0f32; n];
        for t in 0..tl {
            let lo = t.saturating_sub(history);
            attend(
                &qb[t * m * dk..(t + 1) * m * dk],
                m,
                n,
                dk,
                dv,
                scale,
                t + 1 - lo,
                |bi| {
                    let tau = lo + bi;
                    (
                        &kb[tau * n * dk..(tau + 1) * n * dk],
                        &vb[tau * n * dv..(tau + 1) * n * dv],
                    )
                },
                &mut o[t * m * dv..(t + 1) * m * dv],
                &mut ls[t * m..(t + 1) * m],
                &mut sc,
            );
        }
    };
    let (co, cl) = ((tl * m * dv).max(1), (tl * m).max(1));
    let work = b * h * tl * (history.min(tl) + 1) * m * n * (dk + dv);
    if go_parallel(b * h, work) {
        out.par_chunks_mut(co)
            .zip(lse.par_chunks_mut(cl))
            .enumerate()
            .for_each(|(i, (o, l))| simd(|| f(i, o, l)));
    } else {
        out.chunks_mut(co)
            .zip(lse.chunks_mut(cl))
            .enumerate()
            .for_each(|(i, (o, l))| simd(|| f(i, o, l)));
    }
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
    let f = |i: usize, gq: &mut [f32], gk: &mut [f32], gv: &mut [f32]| {
        let qb = &q.data()[i * tl * m * dk..(i + 1) * tl * m * dk];
        let kb = &k.data()[i * tl * n * dk..(i + 1) * tl * n * dk];
        let vb = &v.data()[i * tl * n * dv..(i + 1) * tl * n * dv];
        let ob = &out.data()[i * tl * m * dv..(i + 1) * tl * m * dv];
        let gob = &dout.data()[i * tl * m * dv..(i + 1) * tl * m * dv];
        let lb = &lse.data()[i * tl * m..(i + 1) * tl * m];
        let mut probs = vec![0.0f32; tl * n];
        for t in 0..tl {
            for r in 0..m {
                let row = t * m + r;
                let qi = &qb[row * dk..(row + 1) * dk];
                let doi = &gob[row * dv..(row + 1) * dv];
                // D = rowsum(dO ∘ O) = Σ_j p_j (dO · v_j).
                let dd = dot(doi, &ob[row * dv..(row + 1) * dv]);
                let l = lb[row];
                let dqi = &mut gq[row * dk..(row + 1) * dk];
                // Probabilities of the whole window first (the exponentials vectorize).
                let key0 = t.saturating_sub(history) * n;
                let nkeys = (t + 1) * n - key0;
                for (x, key) in probs[..nkeys].iter_mut().zip(key0..) {
                    *x = scale * dot(qi, &kb[key * dk..(key + 1) * dk]) - l;
                }
                for x in probs[..nkeys].iter_mut() {
                    *x = exp_f32(*x);
                }
                for tau in t.saturating_sub(history)..=t {
                    for j in 0..n {
                        let key = tau * n + j;
                        let kj = &kb[key * dk..(key + 1) * dk];
                        let p = probs[key - key0];
                        axpy(&mut gv[key * dv..(key + 1) * dv], p, doi);
                        let dp = dot(doi, &vb[key * dv..(key + 1) * dv]);
                        let dsc = p * (dp - dd) * scale;
                        axpy(dqi, dsc, kj);
                        axpy(&mut gk[key * dk..(key + 1) * dk], dsc, qi);
                    }
                }
            }
        }
    };
    let (cq, ck, cv) = (
        (tl * m * dk).max(1),
        (tl * n * dk).max(1),
        (tl * n * dv).max(1),
    );
    let work = 2 * b * h * tl * (history.min(tl) + 1) * m * n * (dk + dv);
    if go_parallel(b * h, work) {
        dq.par_chunks_mut(cq)
            .zip(dkk.par_chunks_mut(ck))
            .zip(dvv.par_chunks_mut(cv))
            .enumerate()
            .for_each(|(i, ((a, bb), c))| simd(|| f(i, a, bb, c)));
    } else {
        dq.chunks_mut(cq)
            .zip(dkk.chunks_mut(ck))
            .zip(dvv.chunks_mut(cv))
            .enumerate()
            .for_each(|(i, ((a, bb), c))| simd(|| f(i, a, bb, c)));
    }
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
    scratch: Vec<f32>,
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
            scratch: Vec::new(),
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
            fast::gemm(o, sc, &vr[..cols * dv], m, cols, dv);
        };
        let (ck, cv, co) = (
            (cap * nk * dk).max(1),
            (cap * nk * dv).max(1),
            (m * dv).max(1),
        );
        let work = b * h * (history + 1) * m * nk * (dk + dv);
        if b >= 2 && go_parallel(b * h, work) {
            self.kt_ring
                .par_chunks_mut(ck)
                .zip(self.v_ring.par_chunks_mut(cv))
                .zip(out.par_chunks_mut(co))
                .enumerate()
                .for_each_init(Vec::new, |sc, (i, ((kr, vr), o))| f(i, kr, vr, o, sc));
        } else {
            let mut sc = std::mem::take(&mut self.scratch);
            self.kt_ring
                .chunks_mut(ck)
                .zip(self.v_ring.chunks_mut(cv))
                .zip(out.chunks_mut(co))
                .enumerate()
                .for_each(|(i, ((kr, vr), o))| f(i, kr, vr, o, &mut sc));
            self.scratch = sc;
        }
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

    const CASES: [(usize, usize, usize, usize, usize, usize, usize, usize); 6] = [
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
