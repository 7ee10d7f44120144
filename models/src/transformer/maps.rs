//! STA state-transition maps of the decoder policies (`EpisodeState::record_attention`,
//! `Policy::attention_maps`): per layer `[H,|W|,N,N]`, block w = S_τ S_tᵀ (docs/sta.md §2),
//! from a ring of the s projections (Cached) or the captured sequence values (Exact).

use super::DecoderPolicy;
use crate::nn::{split_items, SharedMut};
use crosta_core::Tensor;

impl DecoderPolicy {
    /// Stores s `[B,H,N,ds]` of the current step into the ring (slot t mod (k+1)).
    pub(super) fn push_s(&self, ring: &mut [f32], s: &Tensor, steps: &[usize]) {
        let blk = self.cfg.n_heads * self.enc.n_tokens * self.cfg.head_dim();
        let cap = self.cfg.history + 1;
        let out = SharedMut::new(ring);
        split_items(steps.len(), steps.len() * blk, |e0, e1| {
            for (e, &t) in steps.iter().enumerate().take(e1).skip(e0) {
                let dst = (e * cap + t % cap) * blk;
                // SAFETY: env e's ring slots are written by the part that owns e only.
                unsafe { out.range(dst, dst + blk) }
                    .copy_from_slice(&s.data()[e * blk..(e + 1) * blk]);
            }
        });
    }

    /// Per env `[H,|W|,N,N]` from the ring of s (cached mode).
    pub(super) fn maps_of(&self, ring: &[f32], e: &Tensor, steps: &[usize]) -> Vec<Tensor> {
        let (h, n, dh) = (self.cfg.n_heads, self.enc.n_tokens, self.cfg.head_dim());
        let cap = self.cfg.history + 1;
        let blk = h * n * dh;
        steps
            .iter()
            .enumerate()
            .map(|(ei, &t)| {
                let nwin = t.min(self.cfg.history) + 1;
                self.transition_maps(e.data(), nwin, |w, hh, r, x| {
                    let tau = t + 1 - nwin + w;
                    ring[(ei * cap + tau % cap) * blk + (hh * n + r) * dh + x]
                })
            })
            .collect()
    }

    /// `[H,nwin,N,N]`: block w (oldest first) = S_w S_lastᵀ, S_w = s_w + E_{lag(nwin−1−w)}
    /// (docs/sta.md §2: S_τ = s_τ + E_{t−τ}; lags clamped by the history plan);
    /// `s_at(w, head, token, x)` reads s.
    pub(super) fn transition_maps(
        &self,
        e: &[f32],
        nwin: usize,
        s_at: impl Fn(usize, usize, usize, usize) -> f32,
    ) -> Tensor {
        let (h, n, dh) = (self.cfg.n_heads, self.enc.n_tokens, self.cfg.head_dim());
        let plan = self.cfg.history_plan();
        let (rows, max_lag) = (plan.lag_rows(), plan.max_lag());
        let big_s = |w: usize, hh: usize, r: usize, x: usize| {
            let lag = (nwin - 1 - w).min(max_lag);
            s_at(w, hh, r, x) + e[((hh * rows + lag) * n + r) * dh + x]
        };
        Tensor::from_fn(&[h, nwin, n, n], |i| {
            let (hh, w, r, cc) = (i / (nwin * n * n), (i / (n * n)) % nwin, (i / n) % n, i % n);
            (0..dh)
                .map(|x| big_s(w, hh, r, x) * big_s(nwin - 1, hh, cc, x))
                .sum()
        })
    }
}
