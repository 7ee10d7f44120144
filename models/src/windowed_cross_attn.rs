//! The cross-attention layer of the `xattn` baseline (the policy itself is the decoder in
//! `transformer/` built with `Arch::Xattn`; this file is only its eq. 1 attention).
//!
//! Windowed cross-attention with a lag embedding on the state tokens (paper eq. 1): queries of
//! step t attend to the (k_τ + E^k_{t−τ}, v_τ + E^v_{t−τ}) of every state token of W(t).
//!
//! The lag embedding is added to the state tokens before the K/V projections, so
//! K_{τ|t} = Z_τ W_kᵀ + b_k + E_{t−τ} W_kᵀ: sequence mode splits the scores into a content
//! part (one matmul over all τ) and a lag part (one matmul over the k+1 lags, gathered into
//! τ order), masks τ ∉ W(t); step mode keeps a ring of projected K/V per env (exact same math).

use crosta_autograd::{Graph, Var};
use crosta_core::ops::matmul::gemm_slices;
use crosta_core::Tensor;

thread_local! {
    /// Per-thread scratch of a cached step: content and lag scores, ring- and lag-order
    /// probabilities (`4 · M · (k+1)·N` floats), and one row of window scores.
    static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// Additive mask for keys outside the window (exp underflows to exactly 0).
const MASKED: f32 = -1e9;

/// Sequence mode. q `[B,H,T,M,dh]`, kz/vz `[B,H,T,N,dh]` (projected state tokens, biases
/// included), ke/ve `[H,(k+1)·N,dh]` (projected lag embeddings, no bias) → `[B,H,T,M,dh]`.
pub(crate) fn xattn_seq(g: &Graph, q: Var, kz: Var, vz: Var, ke: Var, ve: Var, k: usize) -> Var {
    let qs = g.shape(q);
    let (b, h, t, m, dh) = (qs[0], qs[1], qs[2], qs[3], qs[4]);
    let n = g.shape(kz)[3];
    let l = k + 1;
    let scale = 1.0 / (dh as f32).sqrt();
    // Content scores q_t · kz_τ for all (t, τ): [B,H,T·M,T·N].
    let q2 = g.reshape(q, &[b, h, t * m, dh]);
    let content = g.matmul(q2, g.reshape(kz, &[b, h, t * n, dh]), false, true);
    // Lag scores q_t · ke_j: [H, B·T·M, (k+1)·N] → rows of N per (b,h,t,m,j).
    let qh = g.reshape(g.permute(q, &[1, 0, 2, 3, 4]), &[h, b * t * m, dh]);
    let lag = g.matmul(qh, ke, false, true);
    let lag = g.permute(g.reshape(lag, &[h, b, t, m, l * n]), &[1, 0, 2, 3, 4]);
    let rows = b * h * t * m;
    let lag = g.reshape(lag, &[rows * l, n]);
    let lag = g.cat(&[lag, g.constant(Tensor::zeros(&[1, n]))], 0);
    // Gather lag j = t − τ into τ order (zero row outside the window; masked below anyway).
    let mut idx = Vec::with_capacity(rows * t);
    for r in 0..rows {
        let tq = (r / m) % t;
        for tau in 0..t {
            idx.push(if tau <= tq && tq - tau <= k {
                r * l + (tq - tau)
            } else {
                rows * l
            });
        }
    }
    let lag = g.reshape(g.index_rows(lag, &idx), &[b, h, t * m, t * n]);
    let bias = Tensor::from_fn(&[t * m, t * n], |i| {
        let (tq, tau) = (i / (t * n) / m, (i % (t * n)) / n);
        if tau <= tq && tq - tau <= k {
            0.0
        } else {
            MASKED
        }
    });
    let score = g.add(g.scale(g.add(content, lag), scale), g.constant(bias));
    let p = g.softmax_last(score);
    // Content values Σ p v_τ, plus lag values Σ p ve_{t−τ} (p gathered back to lag order).
    let out_c = g.matmul(p, g.reshape(vz, &[b, h, t * n, dh]), false, false);
    let pr = g.reshape(p, &[rows * t, n]);
    let pr = g.cat(&[pr, g.constant(Tensor::zeros(&[1, n]))], 0);
    let mut idx = Vec::with_capacity(rows * l);
    for r in 0..rows {
        let tq = (r / m) % t;
        for j in 0..l {
            idx.push(if j <= tq { r * t + (tq - j) } else { rows * t });
        }
    }
    let pl = g.reshape(g.index_rows(pr, &idx), &[b, h, t, m, l * n]);
    let pl = g.reshape(g.permute(pl, &[1, 0, 2, 3, 4]), &[h, b * t * m, l * n]);
    let out_l = g.matmul(pl, ve, false, false);
    let out_l = g.permute(g.reshape(out_l, &[h, b, t, m, dh]), &[1, 0, 2, 3, 4]);
    g.add(g.reshape(out_c, &[b, h, t, m, dh]), out_l)
}

/// Step-mode cache of one layer: rings of projected K/V of the last k+1 steps per env.
pub(crate) struct XattnCache {
    b: usize,
    h: usize,
    n: usize,
    dh: usize,
    k: usize,
    kz: Vec<f32>,
    vz: Vec<f32>,
    steps: Vec<usize>,
    ke: Vec<f32>,
    ve: Vec<f32>,
}

impl XattnCache {
    /// A cache for `b` envs; ke/ve `[H,(k+1)·N,dh]` (snapshots of the projected lag embeddings).
    pub fn new(
        b: usize,
        h: usize,
        n: usize,
        dh: usize,
        k: usize,
        ke: &Tensor,
        ve: &Tensor,
    ) -> Self {
        let cap = k + 1;
        XattnCache {
            b,
            h,
            n,
            dh,
            k,
            kz: vec![0.0; b * h * cap * n * dh],
            vz: vec![0.0; b * h * cap * n * dh],
            steps: vec![0; b],
            ke: ke.data().to_vec(),
            ve: ve.data().to_vec(),
        }
    }

    /// Clears env `e`'s history.
    pub fn reset_env(&mut self, e: usize) {
        self.steps[e] = 0;
    }

    /// One step: q `[B,H,M,dh]`, kz/vz `[B,H,N,dh]` → `[B,H,M,dh]`. (env, head) pairs run
    /// in parallel (each owns its ring slice and output rows).
    pub fn step(&mut self, q: &Tensor, kz: &Tensor, vz: &Tensor) -> Tensor {
        use rayon::prelude::*;
        let (b, h, n, dh, k) = (self.b, self.h, self.n, self.dh, self.k);
        let m = q.dim(2);
        let cap = k + 1;
        let blk = n * dh;
        let scale = 1.0 / (dh as f32).sqrt();
        let mut out = vec![0.0f32; b * h * m * dh];
        let (ke, ve, steps) = (&self.ke, &self.ve, &self.steps);
        let f = |i: usize, kr: &mut [f32], vr: &mut [f32], o: &mut [f32]| {
            let (e, hh) = (i / h, i % h);
            let t = steps[e];
            let nwin = t.min(k) + 1;
            let slot = (t % cap) * blk;
            kr[slot..slot + blk].copy_from_slice(&kz.data()[i * blk..(i + 1) * blk]);
            vr[slot..slot + blk].copy_from_slice(&vz.data()[i * blk..(i + 1) * blk]);
            let eoff = hh * cap * blk;
            let capn = cap * n;
            let qd = &q.data()[i * m * dh..(i + 1) * m * dh];
            let (ek, ev) = (&ke[eoff..eoff + capn * dh], &ve[eoff..eoff + capn * dh]);
            SCRATCH.with(|sc| {
                let mut sc = sc.borrow_mut();
                sc.resize(4 * m * capn + nwin * n, 0.0);
                let (qk, rest) = sc.split_at_mut(m * capn);
                let (qe, rest) = rest.split_at_mut(m * capn);
                let (pr, rest) = rest.split_at_mut(m * capn);
                let (pl, row) = rest.split_at_mut(m * capn);
                // Scores split as in sequence mode: q·k_τ over the ring slots (content) plus
                // q·E^k_j over the lags, each one small GEMM; gathered per window position.
                gemm_slices(qk, qd, kr, m, dh, capn, false, true, false);
                gemm_slices(qe, qd, ek, m, dh, capn, false, true, false);
                pr.fill(0.0);
                pl.fill(0.0);
                for mm in 0..m {
                    for w in 0..nwin {
                        let tau = t + 1 - nwin + w;
                        let (s0, j0) = ((tau % cap) * n, (t - tau) * n);
                        for nn in 0..n {
                            row[w * n + nn] =
                                (qk[mm * capn + s0 + nn] + qe[mm * capn + j0 + nn]) * scale;
                        }
                    }
                    let mx = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    row.iter_mut()
                        .for_each(|s| *s = crosta_core::ops::fastmath::exp_f32(*s - mx));
                    let z: f32 = row.iter().sum();
                    // Probabilities scattered to ring-slot order (for v_τ) and lag order (E^v_j).
                    for w in 0..nwin {
                        let tau = t + 1 - nwin + w;
                        let (s0, j0) = ((tau % cap) * n, (t - tau) * n);
                        for nn in 0..n {
                            let p = row[w * n + nn] / z;
                            pr[mm * capn + s0 + nn] = p;
                            pl[mm * capn + j0 + nn] = p;
                        }
                    }
                }
                // out = P_ring · V_ring + P_lag · E^v.
                gemm_slices(o, pr, vr, m, capn, dh, false, false, false);
                gemm_slices(o, pl, ev, m, capn, dh, false, false, true);
            });
        };
        let chunk = (m * dh).max(1);
        let ring = (cap * blk).max(1);
        if b * h > 1 && !crosta_core::threads::in_worker() {
            self.kz
                .par_chunks_mut(ring)
                .zip(self.vz.par_chunks_mut(ring))
                .zip(out.par_chunks_mut(chunk))
                .enumerate()
                .for_each(|(i, ((kr, vr), o))| f(i, kr, vr, o));
        } else {
            self.kz
                .chunks_mut(ring)
                .zip(self.vz.chunks_mut(ring))
                .zip(out.chunks_mut(chunk))
                .enumerate()
                .for_each(|(i, ((kr, vr), o))| f(i, kr, vr, o));
        }
        for s in &mut self.steps {
            *s += 1;
        }
        Tensor::from_vec(out, &[b, h, m, dh])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crosta_core::rng::{normal_tensor, Rng};

    /// Sequence mode equals the step cache at every position (window sliding, k = 2).
    #[test]
    fn seq_equals_step() {
        let (b, h, t, m, n, dh, k) = (2, 2, 6, 3, 4, 5, 2);
        let mut rng = Rng::new(3);
        let q = normal_tensor(&mut rng, &[b, h, t, m, dh], 0.0, 1.0);
        let kz = normal_tensor(&mut rng, &[b, h, t, n, dh], 0.0, 1.0);
        let vz = normal_tensor(&mut rng, &[b, h, t, n, dh], 0.0, 1.0);
        let ke = normal_tensor(&mut rng, &[h, (k + 1) * n, dh], 0.0, 1.0);
        let ve = normal_tensor(&mut rng, &[h, (k + 1) * n, dh], 0.0, 1.0);
        let g = Graph::new();
        let vars: Vec<Var> = [&q, &kz, &vz, &ke, &ve]
            .iter()
            .map(|x| g.variable((*x).clone()))
            .collect();
        let out = g.value(xattn_seq(
            &g, vars[0], vars[1], vars[2], vars[3], vars[4], k,
        ));
        let mut cache = XattnCache::new(b, h, n, dh, k, &ke, &ve);
        for tt in 0..t {
            let s = cache.step(&q.select(2, tt), &kz.select(2, tt), &vz.select(2, tt));
            let want = out.select(2, tt);
            assert!(
                s.max_abs_diff(&want) < 1e-5,
                "t {tt}: {}",
                s.max_abs_diff(&want)
            );
        }
    }

    #[test]
    fn gradcheck_small() {
        let (b, h, t, m, n, dh, k) = (1, 1, 3, 2, 2, 2, 1);
        let mut rng = Rng::new(5);
        let xs = [
            normal_tensor(&mut rng, &[b, h, t, m, dh], 0.0, 1.0),
            normal_tensor(&mut rng, &[b, h, t, n, dh], 0.0, 1.0),
            normal_tensor(&mut rng, &[b, h, t, n, dh], 0.0, 1.0),
            normal_tensor(&mut rng, &[h, (k + 1) * n, dh], 0.0, 1.0),
            normal_tensor(&mut rng, &[h, (k + 1) * n, dh], 0.0, 1.0),
        ];
        crosta_autograd::assert_gradcheck(&xs, |g, v| {
            xattn_seq(g, v[0], v[1], v[2], v[3], v[4], k)
        });
    }
}
