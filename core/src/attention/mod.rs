//! Fused attention kernels: State Transition Attention (STA, paper eq. 2) and windowed
//! cross-/self-attention (paper eq. 1), in sequence (training) and step (inference) mode.
//!
//! Layout (every tensor row-major, one contiguous block per batch element × head):
//! Q `[B,H,T,M,dk]`, K `[B,H,T,N,dk]`, s `[B,H,T,N,ds]`, V `[B,H,T,N,dv]`, lag embeddings
//! E `[H,k+1,N,ds]` indexed by lag j = t − τ, output `[B,H,T,M,dv]`. The history window is
//! W(t) = { max(0, t−k) ≤ τ ≤ t } (docs/sta.md §1).
//!
//! STA normalizer: 1/√(dk·ds·k) with the configured k; k = 0 (only τ = t) uses 1/√(dk·ds),
//! i.e. the normalizer is 1/√(dk·ds·max(k, 1)) — see [`sta_scale`] / [`History::scale`].
//!
//! Implementations (all proven equal in tests):
//! - [`sta::sta_naive`]: the formula recomputed from scratch in f64 (the oracle);
//! - [`sta::sta_paper`]: paper form, Σ_τ A_τ (S_τ S_tᵀ) with A_τ = Q_τ K_τᵀ;
//! - [`sta::sta_forward`] / [`sta::sta_backward`]: the reassociated prefix form
//!   C_t = Σ_{τ∈W(t)} P_τ + Σ_j A_{t−j} E_j, score_t = C_t S_tᵀ (the default; one entry
//!   point per direction, inputs as [`StaInputs`], window and lag plan as [`History`]);
//! - [`sta_step::StaCache`]: step mode with `Recompute`, `Paper`, `Prefix` and `Unbounded` caches;
//! - [`window`]: windowed attention over all tokens of W(t) (cross- or self-attention), sequence
//!   forward/backward with online softmax, and a KV-cache step mode.
//!
//! History ([`History`] = k and a [`LagPlan`]): the one description of the window and of how
//! lags map to embeddings, read by sequence mode and step mode alike. Lag clamp
//! (`LagPlan::Clamped(R)`; [`History::with_default_lags`] uses R = 16 when k > 16): lags ≥ R
//! share E_R, kept as a sliding sum of A, so step cost is flat in k; E then has
//! [`History::lag_rows`] = R+1 rows. The oracle is [`sta_naive`] with the same history; k ≤ R
//! is the paper's formula exactly.
//! Step-mode GEMMs, exp and softmax use the AVX-512 / AVX2 microkernels of `step_simd`; the
//! small loops (dot, axpy, softmax rows) live in `tiny_loops`.

pub mod heads;
pub mod history;
pub(crate) mod per_head;
pub mod sta;
pub mod sta_step;
pub(crate) mod step_simd;
pub(crate) mod tiny_loops;
pub mod window;

pub use heads::{from_heads, to_heads};
pub use history::{sta_scale, History, LagPlan, DEFAULT_LAG_CLAMP};
pub use sta::{
    sta_backward, sta_forward, sta_naive, sta_naive_general, sta_paper, StaDims, StaGrads,
    StaInputs, StaSaved,
};
pub use sta_step::{StaCache, StaStepConfig, StaStrategy};
pub use window::{
    window_attention_backward, window_attention_forward, window_attention_naive, KvCache,
};

#[cfg(test)]
pub(crate) use crate::testing as testutil;
