//! `BatchEnv`: how a `VecEnv`'s environments are stepped — the one vectorized interface every
//! backend implements. `LocalEnvs` steps in-process `Env`s one after another (embedded planar
//! tasks, in-process ManiSkill); `maniskill::WorkerPool` steps ManiSkill envs in worker
//! processes in parallel. A step carries each env's next reset seed, so an env whose episode
//! ends is reset in the same round trip (one message per worker per vector step).

use crate::env::{Env, Observation, StepResult, WorldView};
use crate::error::{Result, SimError};
use crosta_core::EnvSpec;
use std::ops::Range;

/// Worker processes for `n` envs: `requested` when given (capped at `n`), else one per core
/// up to `n` (more processes than cores only add memory and switching).
pub fn worker_count(requested: Option<usize>, n: usize) -> usize {
    let cores = std::thread::available_parallelism().map_or(1, |c| c.get());
    requested.unwrap_or(cores).clamp(1, n.max(1))
}

/// One env's outcome of a batch step.
#[derive(Clone, Debug)]
pub struct Stepped {
    /// The step (terminated and unsuccessful when `error` is set).
    pub result: StepResult,
    /// The first observation of the next episode when this one ended.
    pub next: Option<Observation>,
    /// Why the episode failed when the simulator raised or its worker died (the last lines of
    /// the Python traceback or of the worker's stderr); the env was rebuilt.
    pub error: Option<String>,
}

/// A batch of environments with one spec, stepped together.
pub trait BatchEnv: Send {
    /// The common spec.
    fn spec(&self) -> &EnvSpec;
    /// Number of environments.
    fn len(&self) -> usize;
    /// Always false (a batch holds at least one environment).
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Resets every env `i` with `seeds[i]`.
    fn reset_all(&mut self, seeds: &[u64]) -> Vec<Observation>;
    /// Steps env `i` with `actions[i·A..(i+1)·A]` where `active[i]`; an env whose episode ends
    /// is reset with `next_seeds[i]`. `None` for inactive envs.
    fn step_all(
        &mut self,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<Vec<Option<Stepped>>>;
    /// The envs in groups that simulate concurrently (the worker pool: two per worker): contiguous
    /// ranges covering `0..len` in order. Default: one group. With several, `VecEnv`'s
    /// evaluation steps each group on its own ([`BatchEnv::start_group`] /
    /// [`BatchEnv::finish_group`]) so that the policy runs for one group while the others
    /// simulate.
    fn groups(&self) -> Vec<Range<usize>> {
        std::iter::once(0..self.len()).collect()
    }

    /// Processes besides this one that simulate these envs (worker processes; 0 in-process).
    /// A pipelined evaluation steps its policy on one thread when they leave it no spare core.
    fn sim_processes(&self) -> usize {
        0
    }

    /// Starts a step of group `g`'s envs without waiting for it: `actions`, `active`,
    /// `next_seeds` as in [`BatchEnv::step_all`] but for the group's envs only (at least one
    /// active). Only backends with several groups implement it.
    fn start_group(
        &mut self,
        g: usize,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<()> {
        let _ = (actions, active, next_seeds);
        Err(SimError::InvalidOption(format!(
            "this backend steps its envs as one batch, not group {g} apart"
        )))
    }

    /// Waits for the step [`BatchEnv::start_group`] started: one entry per env of the group.
    fn finish_group(&mut self, g: usize) -> Result<Vec<Option<Stepped>>> {
        Err(SimError::InvalidOption(format!(
            "this backend steps its envs as one batch, not group {g} apart"
        )))
    }

    /// Privileged views (for batched experts); `None` where a backend has none.
    fn world_views(&self) -> Vec<Option<WorldView>> {
        vec![None; self.len()]
    }
}

/// In-process environments stepped one after another.
pub struct LocalEnvs {
    envs: Vec<Box<dyn Env>>,
    spec: EnvSpec,
}

impl LocalEnvs {
    /// A batch of `envs` (at least one, all with compatible specs).
    pub fn new(envs: Vec<Box<dyn Env>>) -> Result<Self> {
        let Some(first) = envs.first() else {
            return Err(SimError::InvalidOption(
                "VecEnv needs at least one environment".into(),
            ));
        };
        let spec = first.spec().clone();
        for e in &envs[1..] {
            let d = spec.incompatibilities(e.spec());
            if !d.is_empty() {
                return Err(SimError::InvalidOption(format!(
                    "VecEnv specs differ: {}",
                    d.join("; ")
                )));
            }
        }
        Ok(LocalEnvs { envs, spec })
    }
}

impl BatchEnv for LocalEnvs {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn len(&self) -> usize {
        self.envs.len()
    }

    fn reset_all(&mut self, seeds: &[u64]) -> Vec<Observation> {
        self.envs
            .iter_mut()
            .zip(seeds)
            .map(|(e, &s)| e.reset(s))
            .collect()
    }

    fn step_all(
        &mut self,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<Vec<Option<Stepped>>> {
        let a = self.spec.action_dim;
        let mut out = Vec::with_capacity(self.envs.len());
        for (i, env) in self.envs.iter_mut().enumerate() {
            if !active[i] {
                out.push(None);
                continue;
            }
            let result = env.step(&actions[i * a..(i + 1) * a])?;
            let next = result.done().then(|| env.reset(next_seeds[i]));
            out.push(Some(Stepped {
                result,
                next,
                error: None,
            }));
        }
        Ok(out)
    }

    fn world_views(&self) -> Vec<Option<WorldView>> {
        self.envs.iter().map(|e| e.world_view()).collect()
    }
}
