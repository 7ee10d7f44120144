//! The policy interface shared by the STA Transformer and the baselines: sequence mode
//! (training, on a [`Graph`]) and step mode (inference, batched over envs, per-env caches).
//!
//! Semantics (all archs): the action at episode step t depends only on the window
//! W(t) = max(0, t−k)..t of that episode, in both modes; `step` equals `forward_sequence` over
//! the window. Step state snapshots parameter-derived constants at `new_state`: make a new
//! state after changing parameters.

use crate::config::{Arch, ModelConfig};
use crate::error::{ModelError, Result};
use crate::normalize::Normalizer;
use crate::window_buf::ObsWindow;
use crosta_autograd::{Graph, ParamStore, Var};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use std::any::Any;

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

/// How a Transformer policy steps (tcn / lstm always recompute their window's core).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum StepMode {
    /// Re-run the sequence forward over W(t) each step: equals `forward_sequence` over the
    /// window exactly (the training semantics). Cost O(k+1) steps per step.
    #[default]
    Exact,
    /// Incremental KV / STA caches (new tokens only): equals `forward_sequence` over the whole
    /// episode (sliding-window attention per layer); identical to `Exact` while t ≤ k.
    Cached,
}

/// Per-episode inference state of `num_envs` environments (caches inside).
pub struct EpisodeState {
    /// Number of environments.
    pub num_envs: usize,
    /// Steps seen by each env since its episode start.
    pub steps: Vec<usize>,
    /// Opt-in: record STA state-transition weights at each step (sta / nohist only).
    pub record_attention: bool,
    mode: StepMode,
    bf16_weights: bool,
    int8_weights: bool,
    pub(crate) window: ObsWindow,
    /// Architecture-specific caches.
    pub(crate) inner: Box<dyn Any + Send>,
}

impl EpisodeState {
    /// A state around arch-specific caches; `history` sizes the observation window.
    pub(crate) fn new(num_envs: usize, history: usize, inner: Box<dyn Any + Send>) -> EpisodeState {
        EpisodeState {
            num_envs,
            steps: vec![0; num_envs],
            record_attention: false,
            mode: StepMode::Exact,
            bf16_weights: false,
            int8_weights: false,
            window: ObsWindow::new(num_envs, history + 1),
            inner,
        }
    }

    /// Selects the step mode (call before the first step).
    pub fn with_mode(mut self, mode: StepMode) -> EpisodeState {
        self.mode = mode;
        self
    }

    /// The step mode.
    pub fn mode(&self) -> StepMode {
        self.mode
    }

    /// Opt-in (call before the first step): Cached steps of the decoder policies (sta, nohist,
    /// xattn) read bf16-rounded copies of the linear weights: half the weight bytes per step.
    /// On CPUs with AMX-BF16 (and an OS that grants it; `CROSTA_NO_AMX=1` opts out) the
    /// linears' inputs are rounded to bf16 too and the products run on the tile unit
    /// (`crosta_core::ops::amx`); elsewhere activations stay f32. Biases, norms, embeddings,
    /// attention and all sums stay f32. Actions then differ from f32 by rounding only (each
    /// weight moves ≤ 2⁻⁸ relative; `transformer::tests` bounds the action difference at
    /// 5e-3·(1 + max |action|), measured 1.9e-3). Other archs and Exact mode ignore it.
    pub fn with_bf16_weights(mut self, on: bool) -> EpisodeState {
        self.bf16_weights = on;
        self
    }

    /// Whether Cached steps use bf16 weights ([`EpisodeState::with_bf16_weights`]).
    pub fn bf16_weights(&self) -> bool {
        self.bf16_weights
    }

    /// Opt-in (call before the first step): Cached steps of the decoder policies read int8
    /// copies of the linear weights with one f32 scale per output channel
    /// (`PackedLinear::to_int8`: each weight moves by at most max|row|/254; activations,
    /// biases and all sums stay f32): a quarter of the weight bytes per step. Actions differ
    /// from f32 by quantization only (`transformer::tests` bounds the difference at
    /// 1e-2·(1 + max |action|), measured 2.9e-3). Wins over [`Self::with_bf16_weights`] when
    /// both are set; other archs and Exact mode ignore it.
    pub fn with_int8_weights(mut self, on: bool) -> EpisodeState {
        self.int8_weights = on;
        self
    }

    /// Whether Cached steps use int8 weights ([`EpisodeState::with_int8_weights`]).
    pub fn int8_weights(&self) -> bool {
        self.int8_weights
    }

    /// The weight format of Cached steps: int8, bf16 or f32.
    pub fn weight_format(&self) -> crosta_core::ops::step_linear::WeightFormat {
        use crosta_core::ops::step_linear::WeightFormat;
        if self.int8_weights {
            WeightFormat::Int8
        } else if self.bf16_weights {
            WeightFormat::Bf16
        } else {
            WeightFormat::F32
        }
    }

    /// The caches as `T` (panics on a state made by another policy kind: a caller bug).
    pub(crate) fn inner_mut<T: 'static>(&mut self) -> &mut T {
        self.inner
            .downcast_mut::<T>()
            .expect("EpisodeState used with a policy of another architecture")
    }
}

/// STA state-transition weights of one env at its latest step: per layer `[H, |W|, N, N]`,
/// block w (oldest first) = S_τ S_tᵀ with S_τ = s_τ + E_{t−τ} (docs/sta.md §2), unscaled.
pub type AttentionMaps = Vec<Tensor>;

/// A manipulation policy: observations → one action value per joint (no tanh).
pub trait Policy: Send + Sync {
    /// The model configuration.
    fn config(&self) -> &ModelConfig;
    /// The environment spec it was built for.
    fn spec(&self) -> &EnvSpec;
    /// The parameters (PyTorch `state_dict` names).
    fn params(&self) -> &ParamStore;
    /// The parameters, mutable (optimizer, checkpoint load).
    fn params_mut(&mut self) -> &mut ParamStore;
    /// Actions `[B,T,A]` for every step of `batch`, each from its own causal window.
    fn forward_sequence(&self, g: &Graph, batch: &SeqBatch) -> Result<Var>;
    /// A fresh inference state for `num_envs` environments (all at episode start).
    fn new_state(&self, num_envs: usize) -> EpisodeState;
    /// Actions `[B,A]` for one new observation per env; updates the caches.
    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor>;
    /// STA weights of env `env` at its latest step when `state.record_attention` was set
    /// (None for other archs or when nothing was recorded).
    fn attention_maps(&self, _state: &EpisodeState, _env: usize) -> Option<AttentionMaps> {
        None
    }
    /// The per-feature normalization applied around the model (Some for a
    /// [`NormalizedPolicy`](crate::normalized_policy::NormalizedPolicy), whose inputs and
    /// outputs are nevertheless raw units).
    fn normalizer(&self) -> Option<&Normalizer> {
        None
    }
}

/// Builds a policy of `cfg.arch` for `spec`, parameters initialized from `seed`.
pub fn build_policy(cfg: &ModelConfig, spec: &EnvSpec, seed: u64) -> Result<Box<dyn Policy>> {
    let cfg = cfg.clone().normalized();
    cfg.validate("model config")?;
    validate_spec(spec)?;
    crate::limits::check_param_count(&cfg, spec).map_err(|detail| ModelError::Config {
        context: "model config".into(),
        field: "(all sizes)".into(),
        detail,
    })?;
    Ok(match cfg.arch {
        Arch::Sta | Arch::Nohist | Arch::Xattn => Box::new(crate::transformer::DecoderPolicy::new(
            cfg,
            spec.clone(),
            seed,
        )?),
        Arch::Sa => Box::new(crate::sa::SaPolicy::new(cfg, spec.clone(), seed)?),
        Arch::Tcn | Arch::Lstm => Box::new(crate::temporal::TemporalPolicy::new(
            cfg,
            spec.clone(),
            seed,
        )?),
    })
}

/// Checks `spec` (dimensions ≥ 1 where required, sizes within [`crate::limits`]).
pub fn validate_spec(spec: &EnvSpec) -> Result<()> {
    let bad = |field: &str, detail: String| {
        Err(ModelError::Config {
            context: format!("env spec '{}'", spec.task),
            field: field.into(),
            detail,
        })
    };
    if spec.proprio_dim == 0 {
        return bad("proprio_dim", "must be ≥ 1, found 0".into());
    }
    if spec.action_dim == 0 {
        return bad("action_dim", "must be ≥ 1, found 0".into());
    }
    crate::limits::check_spec(spec).or_else(|(f, d)| bad(&f, d))
}

fn input_err(field: &str, expected: impl Into<String>, found: impl Into<String>) -> ModelError {
    ModelError::PolicyInput {
        field: field.into(),
        expected: expected.into(),
        found: found.into(),
    }
}

/// Checks a [`SeqBatch`] against `spec`; returns (B, T).
pub(crate) fn check_seq(spec: &EnvSpec, b: &SeqBatch) -> Result<(usize, usize)> {
    let ps = b.proprio.shape();
    if ps.len() != 3 || ps[2] != spec.proprio_dim || ps[0] == 0 || ps[1] == 0 {
        return Err(input_err(
            "proprio",
            format!("[B,T,{}] with B, T ≥ 1", spec.proprio_dim),
            format!("{ps:?}"),
        ));
    }
    let (bb, t) = (ps[0], ps[1]);
    check_common(
        spec,
        &[bb, t],
        b.extero.as_ref(),
        &b.rgb,
        b.extero_present.len(),
    )?;
    Ok((bb, t))
}

/// Checks a [`StepObs`] against `spec` and `num_envs`.
pub(crate) fn check_step(spec: &EnvSpec, num_envs: usize, o: &StepObs) -> Result<()> {
    let ps = o.proprio.shape();
    if ps != [num_envs, spec.proprio_dim] {
        return Err(input_err(
            "proprio",
            format!("[{num_envs},{}]", spec.proprio_dim),
            format!("{ps:?}"),
        ));
    }
    check_common(
        spec,
        &[num_envs],
        o.extero.as_ref(),
        &o.rgb,
        o.extero_present.len(),
    )?;
    if o.episode_start.len() != num_envs {
        return Err(input_err(
            "episode_start",
            format!("{num_envs} flags"),
            format!("{}", o.episode_start.len()),
        ));
    }
    Ok(())
}

fn check_common(
    spec: &EnvSpec,
    lead: &[usize],
    extero: Option<&Tensor>,
    rgb: &[TensorU8],
    n_present: usize,
) -> Result<()> {
    let mut want = lead.to_vec();
    want.push(spec.extero_dim);
    match (spec.extero_dim, extero) {
        (0, None) => {}
        (0, Some(e)) => {
            return Err(input_err(
                "extero",
                "none (spec has extero_dim 0)",
                format!("{:?}", e.shape()),
            ))
        }
        (_, None) => return Err(input_err("extero", format!("{want:?}"), "none")),
        (_, Some(e)) if e.shape() != want.as_slice() => {
            return Err(input_err(
                "extero",
                format!("{want:?}"),
                format!("{:?}", e.shape()),
            ))
        }
        _ => {}
    }
    if rgb.len() != spec.cameras.len() {
        return Err(input_err(
            "rgb",
            format!("{} camera(s)", spec.cameras.len()),
            format!("{}", rgb.len()),
        ));
    }
    for (i, (img, cam)) in rgb.iter().zip(&spec.cameras).enumerate() {
        let mut w = lead.to_vec();
        w.extend_from_slice(&[cam.height, cam.width, 3]);
        if img.shape() != w.as_slice() {
            return Err(input_err(
                &format!("rgb[{i}] ('{}')", cam.name),
                format!("{w:?}"),
                format!("{:?}", img.shape()),
            ));
        }
    }
    let n: usize = lead.iter().product();
    if n_present != n {
        return Err(input_err(
            "extero_present",
            format!("{n} flags"),
            format!("{n_present}"),
        ));
    }
    Ok(())
}

/// A one-step observation as a `T = 1` sequence batch (same encoder path as training).
pub(crate) fn step_as_seq(o: &StepObs) -> SeqBatch {
    let b = o.proprio.dim(0);
    let add_t = |t: &Tensor| {
        let mut s = t.shape().to_vec();
        s.insert(1, 1);
        t.reshaped(&s)
    };
    SeqBatch {
        proprio: add_t(&o.proprio),
        extero: o.extero.as_ref().map(add_t),
        rgb: o
            .rgb
            .iter()
            .map(|im| {
                let mut s = im.shape().to_vec();
                s.insert(1, 1);
                im.reshaped(&s)
            })
            .collect(),
        extero_present: o.extero_present[..b].to_vec(),
    }
}

/// Applies `episode_start` flags: resets step counters, returns the envs to clear.
pub(crate) fn begin_step(state: &mut EpisodeState, o: &StepObs) -> Vec<usize> {
    let mut reset = Vec::new();
    for (e, &start) in o.episode_start.iter().enumerate() {
        if start {
            state.steps[e] = 0;
            state.window.reset(e);
            reset.push(e);
        }
    }
    if state.mode == StepMode::Exact {
        state.window.push(o);
    }
    reset
}

/// Ends a step: every env advanced by one.
pub(crate) fn end_step(state: &mut EpisodeState) {
    for s in &mut state.steps {
        *s += 1;
    }
}
