//! What a policy reads: [`SeqBatch`] (training windows, sequence mode) and [`StepObs`] (one
//! observation per environment, step mode).

use crosta_core::{Tensor, TensorU8};

/// A batch of causal windows for training: B sequences of T steps.
#[derive(Clone, Debug)]
pub struct SeqBatch {
    /// Proprioception `[B,T,P]`.
    pub proprio: Tensor,
    /// Exteroceptive state `[B,T,E]` (when the spec has `extero_dim > 0`).
    pub extero: Option<Tensor>,
    /// One image sequence `[B,T,H,W,3]` per camera of the spec, in spec order.
    pub rgb: Vec<TensorU8>,
    /// `[B·T]` row-major: false ⇒ the step's exteroceptive input is masked (temporal masking).
    pub extero_present: Vec<bool>,
}

/// One observation per environment for a step.
#[derive(Clone, Debug)]
pub struct StepObs {
    /// Proprioception `[B,P]`.
    pub proprio: Tensor,
    /// Exteroceptive state `[B,E]`.
    pub extero: Option<Tensor>,
    /// One image `[B,H,W,3]` per camera.
    pub rgb: Vec<TensorU8>,
    /// `[B]`: false ⇒ exteroceptive input of this step is masked.
    pub extero_present: Vec<bool>,
    /// `[B]`: true ⇒ that env's history is cleared before this step (a new episode).
    pub episode_start: Vec<bool>,
}
