//! `PolicyRunner`: adapts a `crosta_models::Policy` to `VecEnv`'s batch policy — `BatchObs` →
//! `StepObs`, one `policy.step` per env step for the whole batch, actions clamped to [−1, 1].
//!
//! It keeps the policy's `EpisodeState` (histories reset by the batch's `episode_start` flags),
//! applies a masking schedule to `extero_present`, times the policy, and can evaluate with a
//! shorter history K than the model was trained with (see [`PolicyRunner::with_history`]).

use crate::env::Frames;
use crate::error::SimError;
use crate::masking::MaskSchedule;
use crate::vec_env::{BatchObs, BatchPolicy};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use crosta_models::{EpisodeState, ModelError, Policy, StepMode, StepObs};
use std::collections::VecDeque;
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

/// One env's observation at one step (for the shortened-history replay).
#[derive(Clone, Debug)]
struct Row {
    proprio: Vec<f32>,
    extero: Vec<f32>,
    rgb: Vec<Vec<u8>>,
    present: bool,
}

/// The last K+1 observations of every env, replayed from a cleared state each step.
#[derive(Clone, Debug)]
struct HistoryReplay {
    k: usize,
    rings: Vec<VecDeque<Row>>,
}

impl HistoryReplay {
    fn push(&mut self, obs: &StepObs) {
        let b = self.rings.len();
        let p = obs.proprio.dim(1);
        for (e, ring) in self.rings.iter_mut().enumerate() {
            if obs.episode_start[e] {
                ring.clear();
            }
            let extero = match &obs.extero {
                Some(x) => {
                    let n = x.dim(1);
                    x.data()[e * n..(e + 1) * n].to_vec()
                }
                None => vec![],
            };
            let rgb = obs
                .rgb
                .iter()
                .map(|im| {
                    let n = im.numel() / b;
                    im.data()[e * n..(e + 1) * n].to_vec()
                })
                .collect();
            ring.push_back(Row {
                proprio: obs.proprio.data()[e * p..(e + 1) * p].to_vec(),
                extero,
                rgb,
                present: obs.extero_present[e],
            });
            if ring.len() > self.k + 1 {
                ring.pop_front();
            }
        }
    }

    /// Step `j` of a replay of `len` steps: env e's rows are right-aligned (shorter rings are
    /// padded at the front with their first row, flagged as episode starts until the real one).
    fn replay_step(&self, template: &StepObs, j: usize, len: usize) -> StepObs {
        let b = self.rings.len();
        let mut proprio = Vec::with_capacity(template.proprio.numel());
        let mut extero = Vec::new();
        let mut rgb: Vec<Vec<u8>> = template
            .rgb
            .iter()
            .map(|im| Vec::with_capacity(im.numel()))
            .collect();
        let mut present = Vec::with_capacity(b);
        let mut start = Vec::with_capacity(b);
        for ring in &self.rings {
            let pad = len - ring.len();
            let row = &ring[j.saturating_sub(pad)];
            proprio.extend_from_slice(&row.proprio);
            extero.extend_from_slice(&row.extero);
            for (dst, src) in rgb.iter_mut().zip(&row.rgb) {
                dst.extend_from_slice(src);
            }
            present.push(row.present);
            start.push(j <= pad);
        }
        StepObs {
            proprio: Tensor::from_vec(proprio, template.proprio.shape()),
            extero: template
                .extero
                .as_ref()
                .map(|x| Tensor::from_vec(extero, x.shape())),
            rgb: rgb
                .into_iter()
                .zip(&template.rgb)
                .map(|(d, im)| TensorU8::from_vec(d, im.shape()))
                .collect(),
            extero_present: present,
            episode_start: start,
        }
    }
}

/// Drives a [`Policy`] over a batch of environments.
pub struct PolicyRunner<'p> {
    policy: &'p dyn Policy,
    num_envs: usize,
    state: EpisodeState,
    mask: MaskSchedule,
    history: Option<HistoryReplay>,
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
            history: None,
            policy_secs: 0.0,
            steps: 0,
            error: None,
        })
    }

    /// Evaluate with history K instead of the trained k (K < k): each step replays each env's
    /// last ≤ K+1 observations from a cleared state, so the action at t depends exactly on
    /// max(0, t−K)..t (the `Policy` window semantics with k = K). The replay steps in
    /// `Cached` mode, identical to `Exact` for windows this short. K = k is the plain path;
    /// K > k is an error (the model never saw longer windows).
    pub fn with_history(mut self, k: usize) -> BridgeResult<Self> {
        let trained = self.policy.config().history;
        if k > trained {
            return Err(invalid(format!(
                "--history {k} exceeds the history the model was trained with ({trained})"
            )));
        }
        if k < trained {
            self.state = self
                .policy
                .new_state(self.num_envs)
                .with_mode(StepMode::Cached)
                .with_bf16_weights(self.state.bf16_weights())
                .with_int8_weights(self.state.int8_weights());
            self.history = Some(HistoryReplay {
                k,
                rings: vec![VecDeque::new(); self.num_envs],
            });
        }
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
        let y = match &mut self.history {
            None => self.policy.step(&mut self.state, &step)?,
            Some(h) => {
                h.push(&step);
                let len = h.rings.iter().map(VecDeque::len).max().unwrap_or(1);
                let mut y = None;
                for j in 0..len {
                    let o = h.replay_step(&step, j, len);
                    y = Some(self.policy.step(&mut self.state, &o)?);
                }
                y.expect("replay has at least one step")
            }
        };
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
    fn history_replay_sees_exactly_the_last_k_plus_one_steps() {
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
                "t {t}: replay differs from reference"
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
