//! STA in step (inference) mode: a per-layer cache for B environments with ragged episode
//! starts; four cache strategies (recompute, paper, prefix, unbounded-history prefix).
//!
//! Unbounded history (`StaStrategy::Unbounded`): the window is the whole episode and lags ≥ R
//! (R = the configured `history`) share the embedding E_R. The cache keeps a running sum of
//! P_τ over the episode, the last R score blocks A_τ, and a running sum Σ_{τ≤t−R} A_τ that
//! multiplies E_R — constant memory, O(R) lag work per step. While t ≤ R it equals windowed STA
//! with k = R exactly; the normalizer is 1/√(dk·ds·max(R,1)).
//!
//! Lag clamp for long windows (a [`History`] with `LagPlan::Clamped(R)`; the default plan
//! [`History::with_default_lags`] clamps at R = 16 when k > 16): lags ≥ R share E_R, and
//! Σ_{j=R..k} A_{t−j} is a sliding-window sum (add A_{t−R}, subtract A_{t−k−1}), so a Prefix
//! step costs O(R·M·N·ds) for any k. E then needs only R+1 rows ([`History::lag_rows`]).
//! k ≤ R is the paper's formula exactly. The sequence kernels read the same [`History`]
//! (`sta::sta_forward`), so training and inference agree.

use super::history::{shifted, History};
use super::per_head::{for_each_head, spread, Spread};
use super::step_simd::{gemm, gemm_segs, softmax_scaled, transpose, Seg};
use super::tiny_loops::{gemm_nn, gemm_nt, multiversion, simd, softmax_rows};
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
    /// History k and lag plan (for `Unbounded`: k is the lag clamp R, the plan is ignored).
    pub history: History,
    /// The cache strategy.
    pub strategy: StaStrategy,
}

/// How a cache maps lags to embeddings (fixed at construction).
#[derive(Clone, Copy, Debug)]
struct Plan {
    /// Lags 0..rc get their own embedding (the "recent" ring holds that many A blocks).
    rc: usize,
    /// Lags ≥ rc exist in the window and share E_rc through a running sum of A.
    shared: bool,
    /// Window length k for the sliding sums (None: whole episode, `Unbounded`).
    window: Option<usize>,
    /// Index clamp for the Paper/Recompute strategies: lag j uses E_min(j, clamp).
    clamp: usize,
}

/// One (environment, head) cache plus scratch.
#[derive(Clone)]
struct HeadState {
    steps: usize,
    // Recompute / Paper: rings of k+1 blocks in slot order.
    ring_a: Vec<f32>,
    ring_s: Vec<f32>,
    ring_q: Vec<f32>,
    ring_k: Vec<f32>,
    // Prefix / Unbounded: A of the rc most recent steps laid out [M][rc][N] (one GEMM
    // operand), A and P of the whole window for the sliding sums, and the f64 sums.
    recent: Vec<f32>,
    long_a: Vec<f32>,
    ring_p: Vec<f32>,
    psum: Vec<f64>,
    asum: Vec<f64>,
    // scratch
    st: Vec<f32>,
    sta: Vec<f32>,
    bb: Vec<f32>,
    z: Vec<f32>,
    c: Vec<f32>,
    a: Vec<f32>,
    af: Vec<f32>,
    kt: Vec<f32>,
    stt: Vec<f32>,
}

/// A per-layer STA step cache for `batch` environments (each with its own step counter).
pub struct StaCache {
    cfg: StaStepConfig,
    plan: Plan,
    /// E rows 0..=min(R,k) per head, `[H, rows, N·ds]`.
    e: Vec<f32>,
    rows: usize,
    /// Per head: E_{rc−1}, …, E_0 twice (`[H, 2·rc, N·ds]`): the lag-term B operand for ring
    /// slot order is one contiguous window of it (docs/sta.md §5: the (k+1)N × ds matrix).
    erev: Vec<f32>,
    scale: f32,
    cap: usize,
    heads: Vec<HeadState>,
}

impl StaCache {
    /// A cache with lag embeddings `e` `[H, L, N, ds]`, L ≥ `cfg.history.lag_rows()` (k+1 for
    /// `Unbounded`); only the first rows are read. With a clamped plan lags ≥ R share E_R
    /// (the sum Σ_{j≥R} A_{t−j} is a sliding-window sum, so a step costs O(R) regardless of k).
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
        use StaStrategy::*;
        let k = history.k;
        let rows = if strategy == Unbounded {
            k + 1
        } else {
            history.lag_rows()
        };
        assert!(
            e.rank() == 4
                && e.dim(0) == heads
                && e.dim(1) >= rows
                && e.dim(2) == n
                && e.dim(3) == ds,
            "StaCache: e shape {:?} vs expected [H={heads}, ≥{rows} lag rows, N={n}, ds={ds}] ({history:?}, {strategy:?})",
            e.shape()
        );
        let plan = match strategy {
            Unbounded => Plan {
                rc: k,
                shared: true,
                window: None,
                clamp: k,
            },
            _ => Plan {
                rc: history.own_lags(),
                shared: history.shares_lags(),
                window: Some(k),
                clamp: history.max_lag(),
            },
        };
        let nds = n * ds;
        let lags_in = e.dim(1);
        let mut ev = Vec::with_capacity(heads * rows * nds);
        for h in 0..heads {
            ev.extend_from_slice(&e.data()[h * lags_in * nds..(h * lags_in + rows) * nds]);
        }
        let rc = plan.rc;
        let mut erev = Vec::with_capacity(heads * 2 * rc * nds);
        if matches!(strategy, Prefix | Unbounded) {
            for h in 0..heads {
                for r in 0..2 * rc {
                    let j = rc - 1 - r % rc;
                    erev.extend_from_slice(&ev[(h * rows + j) * nds..(h * rows + j + 1) * nds]);
                }
            }
        }
        let cap = k + 1;
        let z = |on: bool, len: usize| {
            if on {
                vec![0.0f32; len]
            } else {
                Vec::new()
            }
        };
        let fast = matches!(strategy, Prefix | Unbounded);
        let hs = HeadState {
            steps: 0,
            ring_a: z(strategy == Paper, cap * m * n),
            ring_s: z(matches!(strategy, Paper | Recompute), cap * nds),
            ring_q: z(strategy == Recompute, cap * m * dk),
            ring_k: z(strategy == Recompute, cap * n * dk),
            recent: z(fast, m * rc * n),
            long_a: z(fast && plan.shared && plan.window.is_some(), cap * m * n),
            ring_p: z(strategy == Prefix, cap * m * ds),
            psum: vec![0.0; m * ds],
            asum: if plan.shared {
                vec![0.0; m * n]
            } else {
                Vec::new()
            },
            st: vec![0.0; nds],
            sta: vec![0.0; nds],
            bb: vec![0.0; n * n],
            z: vec![0.0; m * n],
            c: vec![0.0; m * ds],
            a: vec![0.0; m * n],
            af: vec![0.0; m * n],
            kt: z(fast, dk * n),
            stt: z(fast, nds),
        };
        StaCache {
            cfg,
            plan,
            e: ev,
            rows,
            erev,
            scale: history.scale(dk, ds),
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
        let mut out = vec![0.0f32; c.batch * c.heads * c.m * c.dv];
        self.step_into(q, k, s, v, &mut out);
        Tensor::from_vec(out, &[c.batch, c.heads, c.m, c.dv])
    }

    /// [`StaCache::step`] writing into `out` (`B·H·M·dv` floats, overwritten): no allocation.
    pub fn step_into(&mut self, q: &Tensor, k: &Tensor, s: &Tensor, v: &Tensor, out: &mut [f32]) {
        let c = self.cfg;
        let want = |x: &Tensor, r: usize, d: usize| x.shape() == [c.batch, c.heads, r, d];
        if !(want(q, c.m, c.dk) && want(k, c.n, c.dk) && want(s, c.n, c.ds) && want(v, c.n, c.dv)) {
            panic!(
                "StaCache::step: expected q [{b},{h},{m},{dk}], k [{b},{h},{n},{dk}], s [{b},{h},{n},{ds}], v [{b},{h},{n},{dv}]; got q {:?}, k {:?}, s {:?}, v {:?}",
                q.shape(), k.shape(), s.shape(), v.shape(),
                b = c.batch, h = c.heads, m = c.m, n = c.n, dk = c.dk, ds = c.ds, dv = c.dv
            );
        }
        assert_eq!(
            out.len(),
            c.batch * c.heads * c.m * c.dv,
            "StaCache::step_into: out length"
        );
        let (e, erev, scale, cap, plan, rows) = (
            &self.e, &self.erev, self.scale, self.cap, self.plan, self.rows,
        );
        let work = c.batch * c.heads * c.m * c.n * c.ds * (plan.rc + 6);
        let chunk = (c.m * c.dv).max(1);
        // Heads of one environment are too small to split well: threads only from B ≥ 2.
        let how = if c.batch >= PAR_MIN_BATCH {
            spread(c.batch * c.heads, work)
        } else {
            Spread::Serial
        };
        let nds = c.n * c.ds;
        for_each_head(
            self.heads
                .par_iter_mut()
                .zip(out.par_chunks_mut(chunk))
                .enumerate(),
            how,
            || (),
            |_, (i, (st, o))| {
                let hh = i % c.heads;
                let x = HeadIn {
                    q: &q.data()[i * c.m * c.dk..(i + 1) * c.m * c.dk],
                    k: &k.data()[i * c.n * c.dk..(i + 1) * c.n * c.dk],
                    s: &s.data()[i * c.n * c.ds..(i + 1) * c.n * c.ds],
                    v: &v.data()[i * c.n * c.dv..(i + 1) * c.n * c.dv],
                };
                let e_h = &e[hh * rows * nds..(hh + 1) * rows * nds];
                match c.strategy {
                    StaStrategy::Prefix | StaStrategy::Unbounded => {
                        let er = &erev[hh * 2 * plan.rc * nds..(hh + 1) * 2 * plan.rc * nds];
                        simd(|| fast_step_head(&c, &plan, cap, scale, e_h, er, st, &x, o))
                    }
                    _ => simd(|| step_head(&c, &plan, cap, scale, e_h, st, &x, o)),
                }
            },
        );
    }
}

/// Smallest batch for which a step uses rayon (B = 1 runs its heads on one thread).
const PAR_MIN_BATCH: usize = 2;

/// The new step's inputs for one (environment, head).
struct HeadIn<'a> {
    q: &'a [f32],
    k: &'a [f32],
    s: &'a [f32],
    v: &'a [f32],
}

/// Prefix / Unbounded step of one (environment, head) with the AVX-512 kernels (docs/sta.md §5):
/// C_t = Σ_{τ∈W(t)} P_τ + Σ_{j<rc} A_{t−j} E_j [+ (Σ_{lags ≥ rc} A_τ) E_rc],
/// score_t = scale · C_t S_tᵀ, out = softmax(score_t) V_t.
#[allow(clippy::too_many_arguments)]
fn fast_step_head(
    c: &StaStepConfig,
    plan: &Plan,
    cap: usize,
    scale: f32,
    e: &[f32],
    erev: &[f32],
    st: &mut HeadState,
    x: &HeadIn,
    out: &mut [f32],
) {
    let StaStepConfig {
        m, n, dk, ds, dv, ..
    } = *c;
    let (mn, mds, nds) = (m * n, m * ds, n * ds);
    let rc = plan.rc;
    let t = st.steps;
    // A_t = Q_t K_tᵀ.
    transpose(&mut st.kt, x.k, n, dk);
    st.a.fill(0.0);
    gemm(&mut st.a, x.q, &st.kt, m, dk, n);
    let slot = if rc > 0 { t % rc } else { 0 };
    if plan.shared {
        // Σ over lags ≥ rc: A_{t−rc} joins (it leaves the recent ring now) …
        if rc == 0 {
            for (acc, &v) in st.asum.iter_mut().zip(&st.a) {
                *acc += v as f64;
            }
        } else if t >= rc {
            for i in 0..m {
                let r = &st.recent[(i * rc + slot) * n..(i * rc + slot + 1) * n];
                for (acc, &v) in st.asum[i * n..(i + 1) * n].iter_mut().zip(r) {
                    *acc += v as f64;
                }
            }
        }
        // … and A_{t−k−1} leaves the window (sliding sum; f64 so add/subtract does not drift).
        if plan.window.is_some() {
            let ls = t % cap;
            let old = &mut st.long_a[ls * mn..(ls + 1) * mn];
            if t >= cap {
                for (acc, &v) in st.asum.iter_mut().zip(old.iter()) {
                    *acc -= v as f64;
                }
            }
            old.copy_from_slice(&st.a);
        }
    }
    for i in 0..m.min(st.recent.len()) {
        st.recent[(i * rc + slot) * n..(i * rc + slot + 1) * n]
            .copy_from_slice(&st.a[i * n..(i + 1) * n]);
    }
    // P_t = A_t s_t into the sliding (or running) f64 sum ΣP.
    st.c.fill(0.0);
    gemm(&mut st.c, &st.a, x.s, m, n, ds);
    if plan.window.is_some() {
        let ps = t % cap;
        let p = &mut st.ring_p[ps * mds..(ps + 1) * mds];
        if t >= cap {
            for (acc, &v) in st.psum.iter_mut().zip(p.iter()) {
                *acc -= v as f64;
            }
        }
        p.copy_from_slice(&st.c);
    }
    for (acc, &v) in st.psum.iter_mut().zip(&st.c) {
        *acc += v as f64;
    }
    for (o, &v) in st.c.iter_mut().zip(&st.psum) {
        *o = v as f32;
    }
    // Lag term: one [M, nrec·N] × [nrec·N, ds] GEMM over the recent ring in slot order (ring
    // slot σ has lag (slot − σ) mod rc, which is block rc−1−slot+σ of erev), plus the shared one.
    let nrec = (t + 1).min(rc);
    let shared_on = plan.shared && t >= rc;
    if shared_on {
        for (o, &v) in st.af.iter_mut().zip(&st.asum) {
            *o = v as f32;
        }
    }
    let mut segs = [Seg {
        a: &st.recent,
        lda: rc * n,
        b: if rc > 0 {
            &erev[(rc - 1 - slot) * nds..]
        } else {
            &[]
        },
        ldb: ds,
        p: nrec * n,
    }; 2];
    let mut nseg = 1;
    if shared_on {
        segs[1] = Seg {
            a: &st.af,
            lda: n,
            b: &e[rc * nds..(rc + 1) * nds],
            ldb: ds,
            p: n,
        };
        nseg = 2;
    }
    gemm_segs(&mut st.c, ds, m, ds, &segs[..nseg]);
    // score_t = scale · C_t S_tᵀ with S_t = s_t + E_0.
    shifted(&mut st.st, x.s, &e[..nds]);
    transpose(&mut st.stt, &st.st, n, ds);
    st.z.fill(0.0);
    gemm(&mut st.z, &st.c, &st.stt, m, ds, n);
    softmax_scaled(&mut st.z, m, n, n, scale);
    out.fill(0.0);
    gemm(out, &st.z, x.v, m, n, dv);
    st.steps += 1;
}

// One Recompute / Paper step of one (environment, head): Σ_τ A_τ (S_τ S_tᵀ).
multiversion! {
#[allow(clippy::too_many_arguments)]
fn step_head(
    c: &StaStepConfig,
    plan: &Plan,
    cap: usize,
    scale: f32,
    e: &[f32],
    st: &mut HeadState,
    x: &HeadIn,
    out: &mut [f32],
) {
    let StaStepConfig {
        m,
        n,
        dk,
        ds,
        history: History { k: history, .. },
        strategy,
        ..
    } = *c;
    let (mn, nds) = (m * n, n * ds);
    let (q, k, s, v) = (x.q, x.k, x.s, x.v);
    let t = st.steps;
    let slot = t % cap;
    let nwin = t.min(history) + 1; // steps in the (ring) window, τ = t−nwin+1 ..= t
    let slot_of = |tau: usize| tau % cap;
    // S_t = s_t + E_0.
    shifted(&mut st.st, s, &e[..nds]);
    st.z.fill(0.0);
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
        // Lag j = t − τ, clamped: lags ≥ R share E_R.
        let j = (t - tau).min(plan.clamp);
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
    softmax_rows(&mut st.z, n);
    gemm_nn(out, &st.z, v, m, n, c.dv);
    st.steps += 1;
}
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::attention::sta::{sta_forward, sta_naive_general, StaInputs};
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
            let hist = History::exact(k);
            let seq = sta_forward(StaInputs::new(&q, &kk, &s, &e, &v), &hist).0;
            // env 1 restarts its episode at step r: its reference is the sequence from r.
            let r = tl / 2;
            let sub = |x: &Tensor| x.slice(2, r..tl);
            let (qr, kr, sr, vr) = (sub(&q), sub(&kk), sub(&s), sub(&v));
            let seq_r = sta_forward(StaInputs::new(&qr, &kr, &sr, &e, &vr), &hist).0;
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

    /// Clamped step (lags ≥ R share E_R) equals the clamped sequence forward and the clamped
    /// oracle for k ∈ {20, 40}, R = 16, past the window and across a ragged reset, for every
    /// strategy; E with the minimal R+1 rows and with k+1 rows both work.
    #[test]
    fn clamped_step_equals_sequence_and_oracle() {
        // (b, h, t, m, n, dk, ds, dv, k, r, full E)
        for (ci, &(b, h, tl, m, n, dk, ds, dv, k, r, full)) in [
            (2, 2, 30, 3, 4, 5, 16, 3, 20, 16, false),
            (2, 1, 48, 8, 3, 4, 3, 2, 40, 16, true),
            (2, 1, 9, 2, 3, 2, 2, 2, 5, 0, false),
        ]
        .iter()
        .enumerate()
        {
            let seed = 900 + 10 * ci as u64;
            let (q, kk, s, v) = (
                rand(&[b, h, tl, m, dk], seed),
                rand(&[b, h, tl, n, dk], seed + 1),
                rand(&[b, h, tl, n, ds], seed + 2),
                rand(&[b, h, tl, n, dv], seed + 3),
            );
            let hist = History::clamped(k, r);
            let rows = if full { k + 1 } else { hist.lag_rows() };
            let e = rand(&[h, rows, n, ds], seed + 4);
            let oracle = sta_naive_general(StaInputs::new(&q, &kk, &s, &e, &v), Some(k), r, k);
            let seq = sta_forward(StaInputs::new(&q, &kk, &s, &e, &v), &hist).0;
            assert!(rel_err(&seq, &oracle) <= 1e-5, "case {ci}: seq vs oracle");
            let rr = tl / 3;
            let sub = |x: &Tensor| x.slice(2, rr..tl);
            let (qr, kr, sr, vr) = (sub(&q), sub(&kk), sub(&s), sub(&v));
            let seq_r = sta_forward(StaInputs::new(&qr, &kr, &sr, &e, &vr), &hist).0;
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
                    if t == rr {
                        cache.reset_env(1);
                    }
                    let o = cache.step(&at_t(&q, t), &at_t(&kk, t), &at_t(&s, t), &at_t(&v, t));
                    for bb in 0..b {
                        let got = o.select(0, bb);
                        let want = if bb == 1 && t >= rr {
                            seq_r.select(0, 1).select(1, t - rr)
                        } else {
                            oracle.select(0, bb).select(1, t)
                        };
                        let err = rel_err(&got, &want);
                        assert!(
                            err <= 1e-5,
                            "case {ci} {strategy:?} env {bb} t {t}: {err:e}"
                        );
                    }
                }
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
            let x = StaInputs::new(&q, &kk, &s, &e, &v);
            let oracle = sta_naive_general(x, None, r, r);
            let windowed = sta_forward(x, &History::exact(r)).0;
            let cfg = StaStepConfig {
                batch: b,
                heads: h,
                m,
                n,
                dk,
                ds,
                dv,
                history: History::exact(r),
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
