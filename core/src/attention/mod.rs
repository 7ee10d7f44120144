//! Fused attention kernels: State Transition Attention (STA, paper eq. 2) and windowed
//! cross-/self-attention (paper eq. 1), in sequence (training) and step (inference) mode.
//!
//! Layout (every tensor row-major, one contiguous block per batch element × head):
//! Q `[B,H,T,M,dk]`, K `[B,H,T,N,dk]`, s `[B,H,T,N,ds]`, V `[B,H,T,N,dv]`, lag embeddings
//! E `[H,k+1,N,ds]` indexed by lag j = t − τ, output `[B,H,T,M,dv]`. The history window is
//! W(t) = { max(0, t−k) ≤ τ ≤ t } (docs/sta.md §1).
//!
//! STA normalizer: 1/√(dk·ds·k) with the configured k; k = 0 (only τ = t) uses 1/√(dk·ds),
//! i.e. the normalizer is 1/√(dk·ds·max(k, 1)) — see [`sta_scale`].
//!
//! Implementations (all proven equal in tests):
//! - [`sta::sta_naive`]: the formula recomputed from scratch in f64 (the oracle);
//! - [`sta::sta_paper`]: paper form, Σ_τ A_τ (S_τ S_tᵀ) with A_τ = Q_τ K_τᵀ;
//! - [`sta::sta_forward`] / [`sta::sta_backward`]: the reassociated prefix form
//!   C_t = Σ_{τ∈W(t)} P_τ + Σ_j A_{t−j} E_j, score_t = C_t S_tᵀ (the default);
//! - [`sta_step::StaCache`]: step mode with `Recompute`, `Paper`, `Prefix` and `Unbounded` caches;
//! - [`window`]: windowed attention over all tokens of W(t) (cross- or self-attention), sequence
//!   forward/backward with online softmax, and a KV-cache step mode.
//!
//! Lag clamp (k > 16, [`default_lag_clamp`] = R 16): lags ≥ R share E_R, kept as a sliding sum
//! of A, so step cost is flat in k; E then has [`lag_rows`] = R+1 rows. Sequence mode
//! (`sta_*_clamped`) and step mode (`StaCache::with_lag_clamp`) implement the same formula, the
//! oracle is `sta_naive_general(.., Some(k), R, k)`; k ≤ R is the paper's formula exactly.
//! Step-mode GEMMs, exp and softmax use the AVX-512 microkernels of `fast`.

pub(crate) mod fast;
pub mod heads;
pub(crate) mod kernels;
pub mod sta;
pub mod sta_step;
pub mod window;

pub use heads::{from_heads, to_heads};
pub use sta::{
    sta_backward, sta_backward_clamped, sta_forward, sta_forward_clamped, sta_forward_train,
    sta_forward_train_clamped, sta_naive, sta_naive_general, sta_paper, StaDims, StaGrads,
    StaSaved,
};
pub use sta_step::{
    default_lag_clamp, lag_rows, StaCache, StaStepConfig, StaStrategy, DEFAULT_LAG_CLAMP,
};
pub use window::{
    window_attention_backward, window_attention_forward, window_attention_naive, KvCache,
};

/// The STA score normalizer 1/√(dk·ds·max(k,1)) (k = 0: no history, 1/√(dk·ds)).
pub fn sta_scale(dk: usize, ds: usize, k: usize) -> f32 {
    1.0 / ((dk * ds * k.max(1)) as f64).sqrt() as f32
}

#[cfg(test)]
pub(crate) mod testutil {
    use crate::Tensor;

    /// Deterministic uniform [-1, 1) tensor (local LCG; independent of `crate::rng`).
    pub fn rand(shape: &[usize], seed: u64) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(12345);
        Tensor::from_fn(shape, |_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
    }

    /// max |a − b| / max(max |b|, 1e-3).
    pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
        assert_eq!(a.shape(), b.shape());
        let mx = b
            .data()
            .iter()
            .fold(0.0f32, |m, x| m.max(x.abs()))
            .max(1e-3);
        a.max_abs_diff(b) / mx
    }
}
