//! Per-episode inference state ([`EpisodeState`]) and the step mode ([`StepMode`]): what a
//! policy keeps between steps (step counters, the observation window, the arch's caches) and
//! the history K it evaluates with ([`EpisodeState::with_history`]).

use crate::error::{ModelError, Result};
use crate::observation::StepObs;
use crate::window_buf::ObsWindow;
use std::any::Any;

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
    /// The history k the model was built with.
    trained_history: usize,
    /// The history K ≤ k this state evaluates with (k unless [`EpisodeState::with_history`]).
    history: usize,
    /// The arch keeps its own window of per-step features (tcn / lstm): no observation window,
    /// no replay; it reads [`EpisodeState::history`] itself.
    own_window: bool,
    /// Exact mode: each env's last ≤ K+1 observations. Cached mode with K < k: the same, replayed
    /// each step.
    pub(crate) window: ObsWindow,
    /// Architecture-specific caches.
    pub(crate) inner: Box<dyn Any + Send>,
}

impl EpisodeState {
    /// A state around arch-specific caches of a model with history `history` (k).
    pub(crate) fn new(num_envs: usize, history: usize, inner: Box<dyn Any + Send>) -> EpisodeState {
        EpisodeState {
            num_envs,
            steps: vec![0; num_envs],
            record_attention: false,
            mode: StepMode::Exact,
            bf16_weights: false,
            int8_weights: false,
            trained_history: history,
            history,
            own_window: false,
            window: ObsWindow::new(num_envs, history + 1),
            inner,
        }
    }

    /// Marks an arch that keeps its own window of per-step features (no observation window).
    pub(crate) fn with_own_window(mut self) -> EpisodeState {
        self.own_window = true;
        self.window = ObsWindow::new(self.num_envs, 0);
        self
    }

    /// Evaluate with history K ≤ k (call before the first step): the action at step t then
    /// depends exactly on the observations max(0, t−K)..=t, i.e. it equals the sequence
    /// forward over only those K+1 steps (same weights, lag embeddings E_0..E_K, normalizer of
    /// the trained k). Exact mode recomputes over that window; Cached mode replays it from
    /// cleared caches each step (K+1 cached steps); tcn / lstm recompute their core over the
    /// last K+1 features. K = k is the plain path; K > k is an error (the model never saw
    /// longer windows).
    pub fn with_history(mut self, k: usize) -> Result<EpisodeState> {
        if k > self.trained_history {
            return Err(ModelError::InvalidArgument {
                name: "history".into(),
                detail: format!(
                    "--history {k} exceeds the history the model was trained with ({})",
                    self.trained_history
                ),
            });
        }
        self.history = k;
        if !self.own_window {
            self.window = ObsWindow::new(self.num_envs, k + 1);
        }
        Ok(self)
    }

    /// The history K this state evaluates with (the model's k unless
    /// [`EpisodeState::with_history`] shortened it).
    pub fn history(&self) -> usize {
        self.history
    }

    /// True when each step replays the last K+1 observations (Cached mode, K < k).
    pub(crate) fn replays_history(&self) -> bool {
        !self.own_window && self.mode == StepMode::Cached && self.history < self.trained_history
    }

    /// Protocol start of one step: applies `episode_start` flags (step counters to 0, Exact
    /// window cleared) and, in Exact mode, appends `o` to the window; returns the envs whose
    /// caches the arch must clear.
    pub(crate) fn begin_step(&mut self, o: &StepObs) -> Vec<usize> {
        let exact = !self.own_window && self.mode == StepMode::Exact;
        let mut reset = Vec::new();
        for (e, &start) in o.episode_start.iter().enumerate() {
            if start {
                self.steps[e] = 0;
                if exact {
                    self.window.reset(e);
                }
                reset.push(e);
            }
        }
        if exact {
            self.window.push(o);
        }
        reset
    }

    /// Protocol end of one step: every env advanced by one.
    pub(crate) fn end_step(&mut self) {
        for s in &mut self.steps {
            *s += 1;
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
