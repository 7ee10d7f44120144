//! [`NormalizedPolicy`]: any policy behind a [`Normalizer`]. Inputs are normalized before the
//! inner policy sees them and its actions are mapped back to raw units, in both modes
//! (`forward_sequence` on the graph with the statistics as constants, `step` on tensors), so
//! sequence mode = step mode still holds and every caller (trainer, eval, rollouts, benches)
//! works in raw units. Parameters, states and attention maps are the inner policy's.

use crate::config::ModelConfig;
use crate::episode::EpisodeState;
use crate::error::{ModelError, Result};
use crate::input_check::{check_seq, check_step};
use crate::normalize::Normalizer;
use crate::observation::{SeqBatch, StepObs};
use crate::policy::{AttentionMaps, Policy};
use crosta_autograd::{Graph, ParamStore, Var};
use crosta_core::{EnvSpec, Tensor};

/// A policy whose inputs and outputs are normalized per feature.
pub struct NormalizedPolicy {
    inner: Box<dyn Policy>,
    norm: Normalizer,
}

impl NormalizedPolicy {
    /// Wraps `inner`; `norm` must fit its spec (lengths, finite, std > 0) and `inner` must not
    /// carry a normalizer already.
    pub fn new(inner: Box<dyn Policy>, norm: Normalizer) -> Result<NormalizedPolicy> {
        let bad = |detail: String| ModelError::InvalidArgument {
            name: "normalizer".into(),
            detail,
        };
        if inner.normalizer().is_some() {
            return Err(bad("the policy is normalized already".into()));
        }
        norm.check(inner.spec()).map_err(bad)?;
        Ok(NormalizedPolicy { inner, norm })
    }

    /// The wrapped policy (normalized units in and out).
    pub fn inner(&self) -> &dyn Policy {
        &*self.inner
    }

    /// The wrapped policy and the normalizer, consuming the wrapper.
    pub fn into_parts(self) -> (Box<dyn Policy>, Normalizer) {
        (self.inner, self.norm)
    }

    /// The normalized exteroceptive input (`check_*` guarantees: given ⇔ the spec has
    /// `extero_dim > 0` ⇔ the normalizer has an extero part).
    fn extero(&self, x: Option<&Tensor>) -> Option<Tensor> {
        match (x, &self.norm.extero) {
            (Some(x), Some(a)) => Some(a.normalize(x)),
            _ => None,
        }
    }
}

impl Policy for NormalizedPolicy {
    fn config(&self) -> &ModelConfig {
        self.inner.config()
    }

    fn spec(&self) -> &EnvSpec {
        self.inner.spec()
    }

    fn params(&self) -> &ParamStore {
        self.inner.params()
    }

    fn params_mut(&mut self) -> &mut ParamStore {
        self.inner.params_mut()
    }

    fn forward_sequence(&self, g: &Graph, batch: &SeqBatch) -> Result<Var> {
        check_seq(self.spec(), batch)?;
        let normalized = SeqBatch {
            proprio: self.norm.proprio.normalize(&batch.proprio),
            extero: self.extero(batch.extero.as_ref()),
            rgb: batch.rgb.clone(),
            extero_present: batch.extero_present.clone(),
        };
        let z = self.inner.forward_sequence(g, &normalized)?;
        Ok(self.norm.action.denormalize_var(g, z))
    }

    fn new_state(&self, num_envs: usize) -> EpisodeState {
        self.inner.new_state(num_envs)
    }

    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
        check_step(self.spec(), state.num_envs, obs)?;
        let normalized = StepObs {
            proprio: self.norm.proprio.normalize(&obs.proprio),
            extero: self.extero(obs.extero.as_ref()),
            rgb: obs.rgb.clone(),
            extero_present: obs.extero_present.clone(),
            episode_start: obs.episode_start.clone(),
        };
        let z = self.inner.step(state, &normalized)?;
        Ok(self.norm.action.denormalize(&z))
    }

    fn attention_maps(&self, state: &EpisodeState, env: usize) -> Option<AttentionMaps> {
        self.inner.attention_maps(state, env)
    }

    fn normalizer(&self) -> Option<&Normalizer> {
        Some(&self.norm)
    }
}
