//! STA in step (inference) mode: a per-layer cache for B environments with ragged episode
//! starts; four cache strategies (recompute, paper, prefix, unbounded-history prefix).
//!
//! Unbounded history (`StaStrategy::Unbounded`): the window is the whole episode and lags ≥ R
//! (R = the configured `history`) share the embedding E_R. The cache keeps a running sum of
//! P_τ over the episode, the last R+1 score blocks A_τ, and a running sum Σ_{τ≤t−R−1} A_τ that
//! multiplies E_R — constant memory, O(R) lag work per step. While t ≤ R it equals windowed STA
//! with k = R exactly; the normalizer is 1/√(dk·ds·max(R,1)).

use super::kernels::{
    gemm_nn, gemm_nn_sum, gemm_nt, go_parallel, multiversion, simd, softmax_rows,
};
use super::sta::shifted;
use super::sta_scale;
use crate::Tensor;
use rayon::prelude::*;

/// Which cache a [`StaCache`] keeps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum StaStrategy {
    /// Keeps raw Q, K, s of the window and recomputes every block each step (naive baseline).
    Recompute,
    /// Paper form: keeps A_τ = Q_τK_τᵀ and s_τ; per step Σ_τ A_τ (S_τ S_tᵀ).
    Paper,
    /// Reassociated form: keeps P_τ, A_τ and a sliding-window sum of P.
    Prefix,
    /// Whole-episode window with lags ≥ R clamped to E_R (running sums, constant memory).
    Unbounded,
}

/// Shape and strategy of a [`StaCache`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StaStepConfig {
    /// Number of environments B.
    pub batch: usize,
    /// Heads H.
    pub heads: usize,
    /// Decoder tokens per step M.
    pub m: usize,
    /// State tokens per step N.
    pub n: usize,
    /// Query/key width.
    pub dk: usize,
    /// State projection width.
    pub ds: usize,
    /// Value width.
    pub dv: usize,
    /// History length k (for `Unbounded`: the lag clamp R).
    pub history: usize,
    /// The cache strategy.
    pub strategy: StaStrategy,
}

/// One (environment, head) cache plus scratch.
#[derive(Clone)]
struct HeadState {
    steps: usize,
    ring_a: Vec<f32>,
    ring_s: Vec<f32>,
    ring_p: Vec<f32>,
    ring_q: Vec<f32>,
    ring_k: Vec<f32>,
    psum: Vec<f64>,
    asum: Vec<f64>,
    // scratch
    st: Vec<f32>,
    sta: Vec<f32>,
    bb: Vec<f32>,
    z: Vec<f32>,
    c: Vec<f32>,
    a: Vec<f32>,
}

/// A per-layer STA step cache for `batch` environments (each with its own step counter).
pub struct StaCache {
    cfg: StaStepConfig,
    e: Vec<f32>,
    scale: f32,
    cap: usize,
    heads: Vec<HeadState>,
}

impl StaCache {
    /// A cache with lag embeddings `e` `[H, history+1, N, ds]`.
    pub fn new(cfg: StaStepConfig, e: &Tensor) -> StaCache {
        let StaStepConfig {
            heads,
            m,
            n,
            dk,
            ds,
            history,
            strategy,
            ..
        } = cfg;
        assert_eq!(
            e.shape(),
            &[heads, history + 1, n, ds],
            "StaCache::new: e shape {:?} vs expected [H={heads}, k+1={}, N={n}, ds={ds}]",
            e.shape(),
            history + 1
        );
        let cap = history + 1;
        let z = |on: bool, len: usize| {
            if on {
                vec![0.0f32; cap * len]
            } else {
                Vec::new()
            }
        };
        use StaStrategy::*;
        let hs = HeadState {
            steps: 0,
            ring_a: z(matches!(strategy, Paper | Prefix | Unbounded), m * n),
            ring_s: z(matches!(strategy, Paper | Recompute), n * ds),
            ring_p: z(strategy == Prefix, m * ds),
            ring_q: z(strategy == Recompute, m * dk),
            ring_k: z(strategy == Recompute, n * dk),
            psum: vec![0.0; m * ds],
            asum: if strategy == Unbounded {
                vec![0.0; m * n]
            } else {
                Vec::new()
            },
            st: vec![0.0; n * ds],
            sta: vec![0.0; n * ds],
            bb: vec![0.0; n * n],
            z: vec![0.0; m * n],
            c: vec![0.0; m * ds],
            a: vec![0.0; m * n],
        };
        StaCache {
            cfg,
            e: e.data().to_vec(),
            scale: sta_scale(dk, ds, history),
            cap,
            heads: vec![hs; cfg.batch * heads],
        }
    }

    /// The configuration.
    pub fn config(&self) -> &StaStepConfig {
        &self.cfg
    }

    /// Steps seen by environment `b` since its last reset.
    pub fn steps(&self, b: usize) -> usize {
        self.heads[b * self.cfg.heads].steps
    }

    /// Clears environment `b`'s history (a new episode starts there).
    pub fn reset_env(&mut self, b: usize) {
        assert!(
            b < self.cfg.batch,
            "StaCache::reset_env: env {b} out of range for batch {}",
            self.cfg.batch
        );
        let h = self.cfg.heads;
        for st in &mut self.heads[b * h..(b + 1) * h] {
            st.steps = 0;
            st.psum.fill(0.0);
            st.asum.fill(0.0);
        }
    }

    /// Clears every environment.
    pub fn reset(&mut self) {
        for b in 0..self.cfg.batch {
            self.reset_env(b);
        }
    }

    /// One step for all environments: q `[B,H,M,dk]`, k `[B,H,N,dk]`, s `[B,H,N,ds]`,
    /// v `[B,H,N,dv]` → out `[B,H,M,dv]` (the output of the new step).
    pub fn step(&mut self, q: &Tensor, k: &Tensor, s: &Tensor, v: &Tensor) -> Tensor {
        let c = self.cfg;
        let want = |x: &Tensor, r: usize, d: usize| x.shape() == [c.batch, c.heads, r, d];
        if !(want(q, c.m, c.dk) && want(k, c.n, c.dk) && want(s, c.n, c.ds) && want(v, c.n, c.dv)) {
            panic!(
                "StaCache::step: expected q [{b},{h},{m},{dk}], k [{b},{h},{n},{dk}], s [{b},{h},{n},{ds}], v [{b},{h},{n},{dv}]; got q {:?}, k {:?}, s {:?}, v {:?}",
                q.shape(), k.shape(), s.shape(), v.shape(),
                b = c.batch, h = c.heads, m = c.m, n = c.n, dk = c.dk, ds = c.ds, dv = c.dv
            );
        }
        let mut out = vec![0.0f32; c.batch * c.heads * c.m * c.dv];
        let (e, scale, cap) = (&self.e, self.scale, self.cap);
        let f = |i: usize, st: &mut HeadState, o: &mut [f32]| {
            let hh = i % c.heads;
            let el = cap * c.n * c.ds;
            simd(|| {
                step_head(
                    &c,
                    cap,
                    scale,
                    &e[hh * el..(hh + 1) * el],
                    st,
                    &q.data()[i * c.m * c.dk..(i + 1) * c.m * c.dk],
                    &k.data()[i * c.n * c.dk..(i + 1) * c.n * c.dk],
                    &s.data()[i * c.n * c.ds..(i + 1) * c.n * c.ds],
                    &v.data()[i * c.n * c.dv..(i + 1) * c.n * c.dv],
                    o,
                )
            })
        };
        let work = c.batch * c.heads * c.m * c.n * c.ds * (c.history.min(64) + 4);
        let chunk = (c.m * c.dv).max(1);
        if go_parallel(c.batch * c.heads, work) {
            self.heads
                .par_iter_mut()
                .zip(out.par_chunks_mut(chunk))
                .enumerate()
                .for_each(|(i, (st, o))| f(i, st, o));
        } else {
            self.heads
                .iter_mut()
                .zip(out.chunks_mut(chunk))
                .enumerate()
                .for_each(|(i, (st, o))| f(i, st, o));
        }
        Tensor::from_vec(out, &[c.batch, c.heads, c.m, c.dv])
    }
}

// One step of one (environment, head).
multiversion! {
#[allow(clippy::too_many_arguments)]
fn step_head(
    c: &StaStepConfig,
    cap: usize,
    scale: f32,
    e: &[f32],
    st: &mut HeadState,
    q: &[f32],
    k: &[f32],
    s: &[f32],
    v: &[f32],
    out: &mut [f32],
) {
    let StaStepConfig {
        m,
        n,
        dk,
        ds,
        history,
        strategy,
        ..
    } = *c;
    let (mn, mds, nds) = (m * n, m * ds, n * ds);
    let t = st.steps;
    let slot = t % cap;
    let nwin = t.min(history) + 1; // steps in the (ring) window, τ = t−nwin+1 ..= t
    let slot_of = |tau: usize| tau % cap;
    // S_t = s_t + E_0.
    shifted(&mut st.st, s, &e[..nds]);
    st.z.fill(0.0);
    match strategy {
        StaStrategy::Recompute | StaStrategy::Paper => {
            if strategy == StaStrategy::Recompute {
                st.ring_q[slot * m * dk..(slot + 1) * m * dk].copy_from_slice(q);
                st.ring_k[slot * n * dk..(slot + 1) * n * dk].copy_from_slice(k);
            } else {
                let a = &mut st.ring_a[slot * mn..(slot + 1) * mn];
                a.fill(0.0);
                gemm_nt(a, q, k, m, n, dk, 1.0);
            }
            st.ring_s[slot * nds..(slot + 1) * nds].copy_from_slice(s);
            for tau in t + 1 - nwin..=t {
                let sl = slot_of(tau);
                let a: &[f32] = if strategy == StaStrategy::Recompute {
                    st.a.fill(0.0);
                    gemm_nt(
                        &mut st.a,
                        &st.ring_q[sl * m * dk..(sl + 1) * m * dk],
                        &st.ring_k[sl * n * dk..(sl + 1) * n * dk],
                        m,
                        n,
                        dk,
                        1.0,
                    );
                    &st.a
                } else {
                    &st.ring_a[sl * mn..(sl + 1) * mn]
                };
                let j = t - tau;
                shifted(
                    &mut st.sta,
                    &st.ring_s[sl * nds..(sl + 1) * nds],
                    &e[j * nds..(j + 1) * nds],
                );
                st.bb.fill(0.0);
                gemm_nt(&mut st.bb, &st.sta, &st.st, n, n, ds, 1.0);
                gemm_nn(&mut st.z, a, &st.bb, m, n, n);
            }
            st.z.iter_mut().for_each(|x| *x *= scale);
        }
        StaStrategy::Prefix | StaStrategy::Unbounded => {
            if strategy == StaStrategy::Unbounded && t >= cap {
                // A_{t−R−1} leaves the ring: its lag is now ≥ R+1 > R, it joins the clamped sum.
                for (acc, &x) in st
                    .asum
                    .iter_mut()
                    .zip(&st.ring_a[slot * mn..(slot + 1) * mn])
                {
                    *acc += x as f64;
                }
            }
            {
                let a = &mut st.ring_a[slot * mn..(slot + 1) * mn];
                a.fill(0.0);
                gemm_nt(a, q, k, m, n, dk, 1.0);
            }
            // P_t = A_t s_t (= Q_t K_tᵀ s_t), into the f64 running (window) sum.
            st.c.fill(0.0);
            gemm_nn(
                &mut st.c,
                &st.ring_a[slot * mn..(slot + 1) * mn],
                s,
                m,
                n,
                ds,
            );
            if strategy == StaStrategy::Prefix {
                let p = &mut st.ring_p[slot * mds..(slot + 1) * mds];
                if t >= cap {
                    for (acc, &x) in st.psum.iter_mut().zip(p.iter()) {
                        *acc -= x as f64;
                    }
                }
                p.copy_from_slice(&st.c);
            }
            for (acc, &x) in st.psum.iter_mut().zip(&st.c) {
                *acc += x as f64;
            }
            // C_t = ΣP + Σ_j A_{t−j} E_j (+ Σ_{old} A · E_R for unbounded).
            for (o, &x) in st.c.iter_mut().zip(&st.psum) {
                *o = x as f32;
            }
            let ring_a = &st.ring_a;
            gemm_nn_sum(
                &mut st.c,
                nwin,
                |j| {
                    let sl = slot_of(t - j);
                    (&ring_a[sl * mn..(sl + 1) * mn], &e[j * nds..(j + 1) * nds])
                },
                m,
                n,
                ds,
            );
            if strategy == StaStrategy::Unbounded && t >= cap {
                for (o, &x) in st.a.iter_mut().zip(&st.asum) {
                    *o = x as f32;
                }
                gemm_nn(
                    &mut st.c,
                    &st.a,
                    &e[history * nds..(history + 1) * nds],
                    m,
                    n,
                    ds,
                );
            }
            gemm_nt(&mut st.z, &st.c, &st.st, m, n, ds, scale);
        }
    }
    softmax_rows(&mut st.z, n);
    gemm_nn(out, &st.z, v, m, n, c.dv);
    st.steps += 1;
}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::sta::{sta_forward, sta_naive_general};
    use crate::attention::testutil::{rand, rel_err};

    fn at_t(x: &Tensor, t: usize) -> Tensor {
        x.select(2, t)
    }

    /// Step mode equals the sequence output at every step, for every strategy, incl. after
    /// the window slides (T > k) and after a per-env reset with ragged episode starts.
    #[test]
    fn step_equals_sequence_with_ragged_reset() {
        // (b, h, t, m, n, dk, ds, dv, k)
        let cases = [
            (3, 2, 9, 3, 8, 16, 8, 3, 3),
            (2, 1, 5, 8, 16, 8, 16, 8, 0),
            (2, 2, 20, 8, 3, 3, 64, 16, 15),
            (2, 1, 4, 1, 1, 64, 1, 1, 1),
            (2, 1, 6, 16, 8, 8, 3, 8, 15),
        ];
        for (ci, &(b, h, tl, m, n, dk, ds, dv, k)) in cases.iter().enumerate() {
            let seed = 100 + ci as u64 * 10;
            let (q, kk, s, v) = (
                rand(&[b, h, tl, m, dk], seed),
                rand(&[b, h, tl, n, dk], seed + 1),
                rand(&[b, h, tl, n, ds], seed + 2),
                rand(&[b, h, tl, n, dv], seed + 3),
            );
            let e = rand(&[h, k + 1, n, ds], seed + 4);
            let seq = sta_forward(&q, &kk, &s, &e, &v, k);
            // env 1 restarts its episode at step r: its reference is the sequence from r.
            let r = tl / 2;
            let sub = |x: &Tensor| x.slice(2, r..tl);
            let seq_r = sta_forward(&sub(&q), &sub(&kk), &sub(&s), &e, &sub(&v), k);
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
                    history: k,
                    strategy,
                };
                let mut cache = StaCache::new(cfg, &e);
                for t in 0..tl {
                    if t == r {
                        cache.reset_env(1);
                    }
                    let o = cache.step(&at_t(&q, t), &at_t(&kk, t), &at_t(&s, t), &at_t(&v, t));
                    for bb in 0..b {
                        let got = o.select(0, bb);
                        let want = if bb == 1 && t >= r {
                            seq_r.select(0, 1).select(1, t - r)
                        } else {
                            seq.select(0, bb).select(1, t)
                        };
                        let err = rel_err(&got, &want);
                        assert!(
                            err <= 1e-5,
                            "case {ci} {strategy:?} env {bb} t {t}: rel err {err:e}"
                        );
                    }
                }
                assert_eq!(cache.steps(0), tl);
                assert_eq!(cache.steps(1), tl - r);
            }
        }
    }

    /// Unbounded mode equals the whole-episode oracle with clamped lags, and windowed STA with
    /// k = R while the episode is shorter than the clamp.
    #[test]
    fn unbounded_equals_clamped_oracle() {
        for (ci, &(b, h, tl, m, n, dk, ds, dv, r)) in [
            (2, 2, 12, 3, 8, 8, 16, 3, 3),
            (2, 1, 20, 8, 16, 16, 8, 8, 16),
            (1, 1, 5, 3, 3, 3, 3, 3, 0),
        ]
        .iter()
        .enumerate()
        {
            let seed = 300 + 10 * ci as u64;
            let (q, kk, s, v) = (
                rand(&[b, h, tl, m, dk], seed),
                rand(&[b, h, tl, n, dk], seed + 1),
                rand(&[b, h, tl, n, ds], seed + 2),
                rand(&[b, h, tl, n, dv], seed + 3),
            );
            let e = rand(&[h, r + 1, n, ds], seed + 4);
            let oracle = sta_naive_general(&q, &kk, &s, &e, &v, None, r, r);
            let windowed = sta_forward(&q, &kk, &s, &e, &v, r);
            let cfg = StaStepConfig {
                batch: b,
                heads: h,
                m,
                n,
                dk,
                ds,
                dv,
                history: r,
                strategy: StaStrategy::Unbounded,
            };
            let mut cache = StaCache::new(cfg, &e);
            for t in 0..tl {
                let o = cache.step(&at_t(&q, t), &at_t(&kk, t), &at_t(&s, t), &at_t(&v, t));
                let err = rel_err(&o, &oracle.select(2, t));
                assert!(err <= 1e-5, "case {ci} t {t}: unbounded vs oracle {err:e}");
                if t <= r {
                    let err = rel_err(&o, &windowed.select(2, t));
                    assert!(
                        err <= 1e-5,
                        "case {ci} t {t}: unbounded vs windowed {err:e}"
                    );
                }
            }
        }
    }
}
