//! `VecEnv`: many environments stepped together with one batched policy call per step;
//! each auto-resets on done with the next seed of its own sequence (`base + k·B + i`). The
//! stepping itself is a [`BatchEnv`] backend chosen by the task's registered simulator
//! (in-process envs, ManiSkill worker processes, ManiSkill GPU simulation).

use crate::batch_env::{BatchEnv, LocalEnvs};
use crate::env::{Env, FailureKind, Frames, Observation, WorldView};
use crate::error::{Result, SimError};
use crate::registry::{make_batch, EnvOptions};
use crosta_core::EnvSpec;

/// Observations of the whole batch, row-major `[B, dim]`.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchObs {
    /// Batch size B.
    pub batch: usize,
    /// Proprio length P.
    pub proprio_dim: usize,
    /// Extero length E.
    pub extero_dim: usize,
    /// `[B, P]`.
    pub proprio: Vec<f32>,
    /// `[B, E]`.
    pub extero: Vec<f32>,
    /// `[B, H, W, 3]` per camera.
    pub rgb: Vec<Frames>,
    /// True where this observation starts a new episode (reset a policy's history there).
    pub episode_start: Vec<bool>,
}

/// A policy acting on a whole batch: returns `[B, A]` actions.
pub trait BatchPolicy {
    /// Actions for every environment of the batch.
    fn act(&mut self, obs: &BatchObs) -> Vec<f32>;
}

impl<F: FnMut(&BatchObs) -> Vec<f32>> BatchPolicy for F {
    fn act(&mut self, obs: &BatchObs) -> Vec<f32> {
        self(obs)
    }
}

/// Summary of one finished episode.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeStats {
    /// Index of the environment in the batch.
    pub env: usize,
    /// Reset seed.
    pub seed: u64,
    /// Steps taken.
    pub len: usize,
    /// Sum of rewards.
    pub ret: f32,
    /// Whether it ended in success.
    pub success: bool,
    /// Whether the gripper held the object at any step.
    pub grasped: bool,
    /// Failure events the env reported, in order.
    pub failures: Vec<FailureKind>,
    /// Set when the simulator raised or its worker died (the episode counts as failed): the
    /// last lines of the Python traceback or of the dead worker's stderr.
    pub error: Option<String>,
}

/// Result of stepping the batch once.
#[derive(Clone, Debug)]
pub struct BatchStep {
    /// Next observations (a fresh episode's first observation where one ended).
    pub obs: BatchObs,
    /// `[B]` rewards.
    pub reward: Vec<f32>,
    /// `[B]` terminated flags.
    pub terminated: Vec<bool>,
    /// `[B]` truncated flags.
    pub truncated: Vec<bool>,
    /// `[B]` success flags.
    pub success: Vec<bool>,
    /// Episodes that ended in this step.
    pub finished: Vec<EpisodeStats>,
}

/// Result of [`VecEnv::evaluate`].
#[derive(Clone, Debug)]
pub struct EvalStats {
    /// Finished episodes, ordered by seed.
    pub episodes: Vec<EpisodeStats>,
}

impl EvalStats {
    /// Fraction of successful episodes (0 when none ran).
    pub fn success_rate(&self) -> f64 {
        if self.episodes.is_empty() {
            return 0.0;
        }
        self.episodes.iter().filter(|e| e.success).count() as f64 / self.episodes.len() as f64
    }
}

/// A batch of environments with the same spec.
pub struct VecEnv {
    envs: Box<dyn BatchEnv>,
    spec: EnvSpec,
    base_seed: u64,
    episode: Vec<u64>,
    obs: Vec<Observation>,
    start: Vec<bool>,
    len: Vec<usize>,
    ret: Vec<f32>,
    grasped: Vec<bool>,
    failures: Vec<Vec<FailureKind>>,
}

impl VecEnv {
    /// A runner over in-process `envs` (at least one, all with compatible specs).
    pub fn new(envs: Vec<Box<dyn Env>>, base_seed: u64) -> Result<Self> {
        Ok(Self::from_batch(Box::new(LocalEnvs::new(envs)?), base_seed))
    }

    /// A runner over any backend; resets every env.
    pub fn from_batch(envs: Box<dyn BatchEnv>, base_seed: u64) -> Self {
        let spec = envs.spec().clone();
        let n = envs.len();
        let mut v = VecEnv {
            envs,
            spec,
            base_seed,
            episode: vec![0; n],
            obs: vec![],
            start: vec![true; n],
            len: vec![0; n],
            ret: vec![0.0; n],
            grasped: vec![false; n],
            failures: vec![Vec::new(); n],
        };
        v.reset();
        v
    }

    /// `n` environments of task `id` on the batch backend its simulator registers
    /// (`registry::make_batch`: e.g. ManiSkill worker processes unless `opts.workers` is
    /// `Some(0)`, ManiSkill's GPU simulation with `opts.sim_backend` gpu; else in-process).
    pub fn make(id: &str, opts: &EnvOptions, n: usize, base_seed: u64) -> Result<Self> {
        Ok(Self::from_batch(make_batch(id, opts, n)?, base_seed))
    }

    /// Seed sequences start at `base_seed` from the next `reset` (or `evaluate`) on.
    pub fn set_base_seed(&mut self, base_seed: u64) {
        self.base_seed = base_seed;
    }

    /// Batch size.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// Always false (a `VecEnv` holds at least one environment).
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// The common spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Seed of episode `k` of environment `i`.
    pub fn seed_for(&self, i: usize, k: u64) -> u64 {
        self.base_seed
            .wrapping_add(k * self.envs.len() as u64 + i as u64)
    }

    /// Privileged views of every environment (for batched experts).
    pub fn world_views(&self) -> Vec<Option<WorldView>> {
        self.envs.world_views()
    }

    /// Restart every environment at episode 0 of its seed sequence.
    pub fn reset(&mut self) -> BatchObs {
        let n = self.envs.len();
        let seeds: Vec<u64> = (0..n).map(|i| self.seed_for(i, 0)).collect();
        self.obs = self.envs.reset_all(&seeds);
        self.episode = vec![0; n];
        self.start = vec![true; n];
        self.len = vec![0; n];
        self.ret = vec![0.0; n];
        self.grasped = vec![false; n];
        self.failures = vec![Vec::new(); n];
        self.batch_obs()
    }

    fn batch_obs(&self) -> BatchObs {
        let mut rgb: Vec<Frames> = self.spec.cameras.iter().map(Frames::for_camera).collect();
        let mut proprio = Vec::with_capacity(self.obs.len() * self.spec.proprio_dim);
        let mut extero = Vec::with_capacity(self.obs.len() * self.spec.extero_dim);
        for o in &self.obs {
            proprio.extend_from_slice(&o.proprio);
            extero.extend_from_slice(&o.extero);
            for (f, (_, img)) in rgb.iter_mut().zip(o.rgb.iter()) {
                f.data.extend_from_slice(img.data());
            }
        }
        BatchObs {
            batch: self.obs.len(),
            proprio_dim: self.spec.proprio_dim,
            extero_dim: self.spec.extero_dim,
            proprio,
            extero,
            rgb,
            episode_start: self.start.clone(),
        }
    }

    /// Step every environment with `actions` `[B, A]`; finished ones auto-reset.
    pub fn step(&mut self, actions: &[f32]) -> Result<BatchStep> {
        self.step_masked(actions, None)
    }

    fn step_masked(&mut self, actions: &[f32], active: Option<&[bool]>) -> Result<BatchStep> {
        let (n, a) = (self.envs.len(), self.spec.action_dim);
        if actions.len() != n * a {
            return Err(SimError::BatchSize {
                expected: n * a,
                got: actions.len(),
            });
        }
        let mut out = BatchStep {
            obs: BatchObs {
                batch: 0,
                proprio_dim: 0,
                extero_dim: 0,
                proprio: vec![],
                extero: vec![],
                rgb: vec![],
                episode_start: vec![],
            },
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            success: vec![false; n],
            finished: vec![],
        };
        let all = vec![true; n];
        let active = active.unwrap_or(&all);
        let next_seeds: Vec<u64> = (0..n)
            .map(|i| self.seed_for(i, self.episode[i] + 1))
            .collect();
        let stepped = self.envs.step_all(actions, active, &next_seeds)?;
        for (i, st) in stepped.into_iter().enumerate() {
            let Some(st) = st else {
                self.start[i] = false;
                continue;
            };
            let r = st.result;
            self.len[i] += 1;
            self.ret[i] += r.reward;
            self.grasped[i] |= r.info.holding;
            self.failures[i].extend_from_slice(&r.info.failures);
            out.reward[i] = r.reward;
            out.terminated[i] = r.terminated;
            out.truncated[i] = r.truncated;
            out.success[i] = r.success;
            match st.next {
                Some(next) => {
                    out.finished.push(EpisodeStats {
                        env: i,
                        seed: self.seed_for(i, self.episode[i]),
                        len: self.len[i],
                        ret: self.ret[i],
                        success: r.success,
                        grasped: std::mem::take(&mut self.grasped[i]),
                        failures: std::mem::take(&mut self.failures[i]),
                        error: st.error,
                    });
                    self.episode[i] += 1;
                    self.obs[i] = next;
                    self.start[i] = true;
                    self.len[i] = 0;
                    self.ret[i] = 0.0;
                }
                None => {
                    self.obs[i] = r.obs;
                    self.start[i] = false;
                }
            }
        }
        out.obs = self.batch_obs();
        Ok(out)
    }

    /// Reset, then run `policy` (one call per step for the whole batch) until exactly the
    /// episodes with seeds `base_seed .. base_seed + episodes` are done.
    pub fn evaluate(&mut self, policy: &mut dyn BatchPolicy, episodes: usize) -> Result<EvalStats> {
        let n = self.envs.len() as u64;
        let quota: Vec<u64> = (0..n).map(|i| (episodes as u64 + n - 1 - i) / n).collect();
        let mut obs = self.reset();
        let mut done = vec![0u64; n as usize];
        let mut stats = Vec::with_capacity(episodes);
        while stats.len() < episodes {
            let active: Vec<bool> = (0..n as usize).map(|i| done[i] < quota[i]).collect();
            let actions = policy.act(&obs);
            let r = self.step_masked(&actions, Some(&active))?;
            for f in r.finished {
                done[f.env] += 1;
                stats.push(f);
            }
            obs = r.obs;
        }
        stats.sort_by_key(|e| e.seed);
        Ok(EvalStats { episodes: stats })
    }
}
