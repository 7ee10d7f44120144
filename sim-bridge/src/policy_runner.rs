//! `PolicyRunner`: adapts a `crosta_models::Policy` to `VecEnv`'s batch policy — `BatchObs` →
//! `StepObs`, one `policy.step` per env step for the whole batch, actions clamped to [−1, 1].
//!
//! It keeps the policy's `EpisodeState` (histories reset by the batch's `episode_start` flags),
//! applies a masking schedule to `extero_present`, times the policy, and can evaluate with a
//! shorter history K than the model was trained with (see [`PolicyRunner::with_history`]:
//! the model's state does it, `EpisodeState::with_history`).

use crate::env::Frames;
use crate::error::SimError;
use crate::masking::MaskSchedule;
use crate::vec_env::{BatchObs, BatchPolicy};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use crosta_models::{EpisodeState, ModelError, Policy, StepMode, StepObs};
use std::time::Instant;

/// Errors of running policies in environments: from the simulator or from the model side.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// An environment, registry or option error.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A policy, checkpoint or dataset error.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Result with [`BridgeError`].
pub type BridgeResult<T> = std::result::Result<T, BridgeError>;

fn invalid(msg: String) -> BridgeError {
    BridgeError::Sim(SimError::InvalidOption(msg))
}

/// Assembles the policy input for one step: proprio `[B,P]`, extero `[B,E]` (only when
/// `spec.extero_dim > 0`), one `[B,H,W,3]` image per camera of `spec`, `present` and the
/// batch's `episode_start` flags.
pub fn step_obs_from_batch(
    spec: &EnvSpec,
    obs: &BatchObs,
    present: &[bool],
) -> BridgeResult<StepObs> {
    let b = obs.batch;
    let check = |what: &str, want: usize, got: usize| {
        if want != got {
            Err(invalid(format!(
                "batch observation {what}: expected {want} values for batch {b}, found {got}"
            )))
        } else {
            Ok(())
        }
    };
    check("proprio", b * spec.proprio_dim, obs.proprio.len())?;
    check("extero", b * spec.extero_dim, obs.extero.len())?;
    check("episode_start", b, obs.episode_start.len())?;
    check("extero_present", b, present.len())?;
    check("cameras", spec.cameras.len(), obs.rgb.len())?;
    let mut rgb = Vec::with_capacity(spec.cameras.len());
    for cam in &spec.cameras {
        let f: &Frames = obs.rgb.iter().find(|f| f.name == cam.name).ok_or_else(|| {
            invalid(format!(
                "batch observation has no images of camera '{}'",
                cam.name
            ))
        })?;
        check(
            &format!("rgb.{}", cam.name),
            b * cam.height * cam.width * 3,
            f.data.len(),
        )?;
        rgb.push(TensorU8::from_vec(
            f.data.clone(),
            &[b, cam.height, cam.width, 3],
        ));
    }
    Ok(StepObs {
        proprio: Tensor::from_vec(obs.proprio.clone(), &[b, spec.proprio_dim]),
        extero: (spec.extero_dim > 0)
            .then(|| Tensor::from_vec(obs.extero.clone(), &[b, spec.extero_dim])),
        rgb,
        extero_present: present.to_vec(),
        episode_start: obs.episode_start.clone(),
    })
}

/// Drives a [`Policy`] over a batch of environments.
pub struct PolicyRunner<'p> {
    policy: &'p dyn Policy,
    num_envs: usize,
    state: EpisodeState,
    mask: MaskSchedule,
    policy_secs: f64,
    steps: usize,
    error: Option<BridgeError>,
}

impl<'p> PolicyRunner<'p> {
    /// A runner for `num_envs` environments stepping the policy in `mode`, with `mask`
    /// deciding `extero_present` (use [`MaskSchedule::none`] for standard inference).
    pub fn new(
        policy: &'p dyn Policy,
        num_envs: usize,
        mode: StepMode,
        mask: MaskSchedule,
    ) -> BridgeResult<Self> {
        if num_envs == 0 {
            return Err(invalid("num_envs must be at least 1".into()));
        }
        Ok(PolicyRunner {
            policy,
            num_envs,
            state: policy.new_state(num_envs).with_mode(mode),
            mask,
            policy_secs: 0.0,
            steps: 0,
            error: None,
        })
    }

    /// Evaluate with history K instead of the trained k (K ≤ k): the model's own
    /// [`EpisodeState::with_history`], so the action at t depends exactly on max(0, t−K)..t
    /// (the `Policy` window semantics with k = K). K > k is an error (the model never saw
    /// longer windows). K < k steps in `Cached` mode (the model replays the K+1 steps through
    /// its caches: identical to `Exact` for windows this short, and cheaper per step). Call
    /// before the first action.
    pub fn with_history(mut self, k: usize) -> BridgeResult<Self> {
        let st = std::mem::replace(&mut self.state, self.policy.new_state(self.num_envs));
        let mut st = st.with_history(k)?;
        if k < self.policy.config().history {
            st = st.with_mode(StepMode::Cached);
        }
        self.state = st;
        Ok(self)
    }

    /// Opt-in bf16 Cached steps (`EpisodeState::with_bf16_weights`; on AMX CPUs activations
    /// are rounded to bf16 too). Call before the first action.
    pub fn with_bf16_weights(mut self, on: bool) -> Self {
        let st = std::mem::replace(&mut self.state, self.policy.new_state(self.num_envs));
        self.state = st.with_bf16_weights(on);
        self
    }

    /// Opt-in int8 Cached steps (`EpisodeState::with_int8_weights`). Call before the first
    /// action.
    pub fn with_int8_weights(mut self, on: bool) -> Self {
        let st = std::mem::replace(&mut self.state, self.policy.new_state(self.num_envs));
        self.state = st.with_int8_weights(on);
        self
    }

    /// Actions `[B, A]` in [−1, 1] for the batch observation `obs`.
    pub fn act(&mut self, obs: &BatchObs) -> BridgeResult<Vec<f32>> {
        let t0 = Instant::now();
        let spec = self.policy.spec();
        if obs.batch != self.num_envs {
            return Err(invalid(format!(
                "batch of {} observations, the runner was made for {} envs",
                obs.batch, self.num_envs
            )));
        }
        let present = self.mask.next(&obs.episode_start);
        let step = step_obs_from_batch(spec, obs, &present)?;
        let y = self.policy.step(&mut self.state, &step)?;
        let a = spec.action_dim;
        if y.shape() != [self.num_envs, a] {
            return Err(invalid(format!(
                "policy returned actions of shape {:?}, expected [{}, {a}]",
                y.shape(),
                self.num_envs
            )));
        }
        if let Some(i) = y.data().iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "policy returned a non-finite action for env {} (joint {})",
                i / a,
                i % a
            )));
        }
        let out = y.data().iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        self.policy_secs += t0.elapsed().as_secs_f64();
        self.steps += 1;
        Ok(out)
    }

    /// Batch steps taken so far.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Seconds spent in the policy (input assembly, `step`, clamping) so far.
    pub fn policy_seconds(&self) -> f64 {
        self.policy_secs
    }

    /// The first error met while used as a [`BatchPolicy`] (it then returns zero actions).
    pub fn take_error(&mut self) -> Option<BridgeError> {
        self.error.take()
    }
}

impl BatchPolicy for PolicyRunner<'_> {
    /// Like [`PolicyRunner::act`]; after an error, zero actions (see `take_error`).
    fn act(&mut self, obs: &BatchObs) -> Vec<f32> {
        let zeros = || vec![0.0; obs.batch * self.policy.spec().action_dim];
        if self.error.is_some() {
            return zeros();
        }
        match PolicyRunner::act(self, obs) {
            Ok(a) => a,
            Err(e) => {
                self.error = Some(e);
                zeros()
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registry::EnvOptions;
    use crate::vec_env::VecEnv;
    use crosta_models::{build_policy, Arch, ModelConfig};

    pub(crate) fn tiny_config(arch: Arch) -> ModelConfig {
        ModelConfig {
            d_model: 16,
            n_layers: 1,
            n_heads: 2,
            history: 3,
            n_extero_tokens: 2,
            cnn_channels: 4,
            rnn_hidden: 16,
            ..ModelConfig::small(arch)
        }
    }

    #[test]
    fn step_obs_shapes_state_and_camera() {
        let opts = EnvOptions {
            camera: true,
            image_size: 16,
            ..Default::default()
        };
        let mut v = VecEnv::make("planar-peg", &opts, 3, 0).unwrap();
        let spec = v.spec().clone();
        let obs = v.reset();
        let o = step_obs_from_batch(&spec, &obs, &[true, false, true]).unwrap();
        assert_eq!(o.proprio.shape(), [3, spec.proprio_dim]);
        assert_eq!(o.extero.as_ref().unwrap().shape(), [3, spec.extero_dim]);
        assert_eq!(o.rgb.len(), 1);
        assert_eq!(o.rgb[0].shape(), [3, 16, 16, 3]);
        assert_eq!(o.extero_present, vec![true, false, true]);
        assert_eq!(o.episode_start, vec![true; 3]);
        assert_eq!(
            &o.proprio.data()[spec.proprio_dim..],
            &obs.proprio[spec.proprio_dim..]
        );
        // Wrong flag count or a missing camera is an error, not a panic.
        assert!(step_obs_from_batch(&spec, &obs, &[true]).is_err());
        let mut no_cam = obs.clone();
        no_cam.rgb.clear();
        assert!(step_obs_from_batch(&spec, &no_cam, &[true; 3]).is_err());
    }

    #[test]
    fn runner_clamps_and_times() {
        let mut v = VecEnv::make("planar-peg", &EnvOptions::default(), 2, 0).unwrap();
        let p = build_policy(&tiny_config(Arch::Sta), v.spec(), 1).unwrap();
        let mut r =
            PolicyRunner::new(p.as_ref(), 2, StepMode::Exact, MaskSchedule::paper(2, 0)).unwrap();
        let mut obs = v.reset();
        for _ in 0..5 {
            let a = r.act(&obs).unwrap();
            assert_eq!(a.len(), 2 * v.spec().action_dim);
            assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
            obs = v.step(&a).unwrap().obs;
        }
        assert_eq!(r.steps(), 5);
        assert!(r.policy_seconds() > 0.0);
        let mut wrong =
            PolicyRunner::new(p.as_ref(), 3, StepMode::Exact, MaskSchedule::none(3)).unwrap();
        assert!(wrong.act(&obs).is_err());
        assert!(
            PolicyRunner::new(p.as_ref(), 1, StepMode::Exact, MaskSchedule::none(1))
                .unwrap()
                .with_history(4)
                .is_err()
        );
    }

    #[test]
    fn shorter_history_sees_exactly_the_last_k_plus_one_steps() {
        let (k, n) = (1usize, 2usize);
        let mut v = VecEnv::make("planar-peg", &EnvOptions::default(), n, 5).unwrap();
        let p = build_policy(&tiny_config(Arch::Sta), v.spec(), 3).unwrap();
        let mut short = PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n))
            .unwrap()
            .with_history(k)
            .unwrap();
        let mut full =
            PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n)).unwrap();
        let mut seen: Vec<BatchObs> = vec![];
        let mut obs = v.reset();
        let mut differs = false;
        for t in 0..6usize {
            seen.push(obs.clone());
            let xs = short.act(&obs).unwrap();
            let xf = full.act(&obs).unwrap();
            // Reference: a fresh state fed only the observations max(0, t−k)..=t.
            let mut fresh =
                PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n)).unwrap();
            let mut xr = vec![];
            for (j, o) in seen[t.saturating_sub(k)..].iter().enumerate() {
                let mut o = o.clone();
                o.episode_start = vec![j == 0; n];
                xr = fresh.act(&o).unwrap();
            }
            let diff = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()))
            };
            assert!(
                diff(&xs, &xr) < 1e-5,
                "t {t}: shorter history differs from reference"
            );
            if t <= k {
                assert!(diff(&xs, &xf) < 1e-5, "t {t}: window not truncated yet");
            } else {
                differs |= diff(&xs, &xf) > 1e-6;
            }
            obs = v.step(&xs).unwrap().obs;
        }
        assert!(differs, "a shorter history never changed an action");
    }
}
