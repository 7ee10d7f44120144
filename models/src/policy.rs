//! The policy interface shared by the STA Transformer and the baselines: sequence mode
//! (training, on a [`Graph`]) and step mode (inference, batched over envs, per-env caches).
//!
//! Semantics (all archs): the action at episode step t depends only on the window
//! W(t) = max(0, t−k)..t of that episode, in both modes; `step` equals `forward_sequence` over
//! the window. Step state snapshots parameter-derived constants at `new_state`: make a new
//! state after changing parameters.
//!
//! [`Policy::step`] runs the step protocol once for every arch (input checks, episode resets,
//! the observation window, the shorter-history replay, step counters); an arch implements only
//! [`Policy::step_envs`], one step of its own network.

use crate::config::ModelConfig;
use crate::episode::EpisodeState;
use crate::error::Result;
use crate::input_check::check_step;
use crate::normalize::Normalizer;
use crate::observation::{SeqBatch, StepObs};
use crosta_autograd::{Graph, ParamStore, Var};
use crosta_core::{EnvSpec, Tensor};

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
    /// Actions `[B,A]` for one new observation per env; updates the caches. The archs run
    /// the shared step protocol ([`run_step`]).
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

/// One step of an arch's network for every env, driven by [`run_step`] (the archs' side of
/// the step protocol).
pub(crate) trait StepEnvs {
    /// Actions `[B,A]` for `obs` (validated): `reset` lists the envs whose episode starts now
    /// (their counters are 0 already; the arch clears its caches of them), `state.steps`
    /// counts the earlier steps of each episode, and in Exact mode `state.window` already
    /// holds `obs`.
    fn step_envs(&self, state: &mut EpisodeState, obs: &StepObs, reset: &[usize])
        -> Result<Tensor>;
}

/// The step protocol, the same for every arch: checks `obs` against `spec`, then one
/// [`StepEnvs::step_envs`] between `begin_step` and `end_step` — or, when the state evaluates
/// a shorter history K in Cached mode, a replay of each env's last ≤ K+1 observations from
/// cleared caches (shorter windows right-aligned; see `ObsWindow::replay_step`).
pub(crate) fn run_step(
    net: &impl StepEnvs,
    spec: &EnvSpec,
    state: &mut EpisodeState,
    obs: &StepObs,
) -> Result<Tensor> {
    check_step(spec, state.num_envs, obs)?;
    if !state.replays_history() {
        return one_step(net, state, obs);
    }
    state.window.push_episode(obs);
    let len = state.window.longest();
    let mut y = None;
    for j in 0..len {
        let o = state.window.replay_step(obs, j, len);
        y = Some(one_step(net, state, &o)?);
    }
    Ok(y.expect("the replay has at least the newest step"))
}

fn one_step(net: &impl StepEnvs, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
    let reset = state.begin_step(obs);
    let y = net.step_envs(state, obs, &reset)?;
    state.end_step();
    Ok(y)
}
