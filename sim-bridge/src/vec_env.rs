//! `VecEnv`: many environments stepped together with one batched policy call per step;
//! each auto-resets on done with the next seed of its own sequence (`base + k·B + i`). The
//! stepping itself is a [`BatchEnv`] backend chosen by the task's registered simulator
//! (in-process envs, ManiSkill worker processes, ManiSkill GPU simulation).

use crate::batch_env::{BatchEnv, LocalEnvs, Stepped};
use crate::env::{Env, FailureKind, Frames, Observation, WorldView};
use crate::error::{Result, SimError};
use crate::registry::{make_batch, EnvOptions};
use crosta_core::EnvSpec;
use serde::{Deserialize, Serialize};
use std::ops::Range;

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

    /// True when the policy can step fixed blocks of rows apart ([`BatchPolicy::act_rows`])
    /// and gives every row the same actions, bit for bit, as when the batch is stepped whole
    /// (rows independent, each block's state kept apart). Then [`VecEnv::evaluate_with`]
    /// steps each worker process's envs as soon as that worker answers, while the others
    /// still simulate. Default false: the whole batch, one call per step.
    fn steps_rows_alike(&self) -> bool {
        false
    }

    /// Actions `[R, A]` for rows `rows` of the batch alone (`obs` holds just those R rows);
    /// called only when [`BatchPolicy::steps_rows_alike`], always with the same blocks.
    fn act_rows(&mut self, rows: Range<usize>, obs: &BatchObs) -> Vec<f32> {
        let _ = rows;
        self.act(obs)
    }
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

/// One env's step, as [`BatchStep`] reports it.
struct StepFlags {
    reward: f32,
    terminated: bool,
    truncated: bool,
    success: bool,
}

/// Which env slot runs which episode in [`VecEnv::evaluate_with`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Schedule {
    /// Episode j runs on slot j mod B (slot i runs `base + k·B + i`, k = 0, 1, …, a fixed
    /// quota each). The default, and every result recorded before `Dynamic` existed.
    #[default]
    Fixed,
    /// The next episode goes to a slot that is free: slot i starts on episode i and, whenever
    /// it starts an episode, claims the lowest unclaimed episode as its following one (slots
    /// starting in the same step claim in slot order). A slot that runs short episodes runs
    /// more of them, so the batch stays full until the end. Deterministic for a given B (and
    /// the same for any worker count), but not the same episodes-on-slots as `Fixed`: a
    /// ManiSkill episode depends on what its env simulated before (docs/maniskill.md §10), so
    /// its outcomes differ from `Fixed`'s; opt-in (`crosta eval --schedule dynamic`).
    Dynamic,
}

impl Schedule {
    /// `fixed` / `dynamic`.
    pub fn name(self) -> &'static str {
        match self {
            Schedule::Fixed => "fixed",
            Schedule::Dynamic => "dynamic",
        }
    }

    /// Parses `fixed` / `dynamic`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "fixed" => Ok(Schedule::Fixed),
            "dynamic" => Ok(Schedule::Dynamic),
            _ => Err(SimError::InvalidOption(format!(
                "schedule '{s}': expected 'fixed' or 'dynamic'"
            ))),
        }
    }

    /// True for the default (`Fixed`; serde's `skip_serializing_if`).
    pub fn is_fixed(&self) -> bool {
        *self == Schedule::Fixed
    }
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
    /// Reset seed of each env's current episode.
    seed: Vec<u64>,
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
            seed: vec![0; n],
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
        self.seed = seeds;
        self.episode = vec![0; n];
        self.start = vec![true; n];
        self.len = vec![0; n];
        self.ret = vec![0.0; n];
        self.grasped = vec![false; n];
        self.failures = vec![Vec::new(); n];
        self.batch_obs()
    }

    fn batch_obs(&self) -> BatchObs {
        self.batch_obs_rows(0..self.obs.len())
    }

    /// The observations of envs `rows` as a batch of `rows.len()`.
    fn batch_obs_rows(&self, rows: Range<usize>) -> BatchObs {
        let mut rgb: Vec<Frames> = self.spec.cameras.iter().map(Frames::for_camera).collect();
        let mut proprio = Vec::with_capacity(rows.len() * self.spec.proprio_dim);
        let mut extero = Vec::with_capacity(rows.len() * self.spec.extero_dim);
        for o in &self.obs[rows.clone()] {
            proprio.extend_from_slice(&o.proprio);
            extero.extend_from_slice(&o.extero);
            for (f, (_, img)) in rgb.iter_mut().zip(o.rgb.iter()) {
                f.data.extend_from_slice(img.data());
            }
        }
        BatchObs {
            batch: rows.len(),
            proprio_dim: self.spec.proprio_dim,
            extero_dim: self.spec.extero_dim,
            proprio,
            extero,
            rgb,
            episode_start: self.start[rows].to_vec(),
        }
    }

    /// Step every environment with `actions` `[B, A]`; finished ones auto-reset.
    pub fn step(&mut self, actions: &[f32]) -> Result<BatchStep> {
        self.step_masked(actions, None)
    }

    fn step_masked(&mut self, actions: &[f32], active: Option<&[bool]>) -> Result<BatchStep> {
        let next_seeds: Vec<u64> = (0..self.envs.len())
            .map(|i| self.seed_for(i, self.episode[i] + 1))
            .collect();
        self.step_seeded(actions, active, &next_seeds)
    }

    /// Steps the envs where `active` (all when None); an env whose episode ends is reset with
    /// `next_seeds[i]`.
    fn step_seeded(
        &mut self,
        actions: &[f32],
        active: Option<&[bool]>,
        next_seeds: &[u64],
    ) -> Result<BatchStep> {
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
        let stepped = self.envs.step_all(actions, active, next_seeds)?;
        for (i, st) in stepped.into_iter().enumerate() {
            let Some((r, ended)) = self.absorb(i, st, next_seeds[i]) else {
                continue;
            };
            out.reward[i] = r.reward;
            out.terminated[i] = r.terminated;
            out.truncated[i] = r.truncated;
            out.success[i] = r.success;
            out.finished.extend(ended);
        }
        out.obs = self.batch_obs();
        Ok(out)
    }

    /// Books env `i`'s outcome of a step (`None`: it was not stepped; an ended episode's env
    /// starts its next one, seeded `next_seed`): its reward and flags and, when its episode
    /// ended, the episode.
    fn absorb(
        &mut self,
        i: usize,
        st: Option<Stepped>,
        next_seed: u64,
    ) -> Option<(StepFlags, Option<EpisodeStats>)> {
        let Some(st) = st else {
            self.start[i] = false;
            return None;
        };
        let r = st.result;
        self.len[i] += 1;
        self.ret[i] += r.reward;
        self.grasped[i] |= r.info.holding;
        self.failures[i].extend_from_slice(&r.info.failures);
        let flags = StepFlags {
            reward: r.reward,
            terminated: r.terminated,
            truncated: r.truncated,
            success: r.success,
        };
        let ended = match st.next {
            Some(next) => {
                let e = EpisodeStats {
                    env: i,
                    seed: self.seed[i],
                    len: self.len[i],
                    ret: self.ret[i],
                    success: r.success,
                    grasped: std::mem::take(&mut self.grasped[i]),
                    failures: std::mem::take(&mut self.failures[i]),
                    error: st.error,
                };
                self.episode[i] += 1;
                self.seed[i] = next_seed;
                self.obs[i] = next;
                self.start[i] = true;
                self.len[i] = 0;
                self.ret[i] = 0.0;
                Some(e)
            }
            None => {
                self.obs[i] = r.obs;
                self.start[i] = false;
                None
            }
        };
        Some((flags, ended))
    }

    /// Reset, then run `policy` (one call per step for the whole batch) until exactly the
    /// episodes with seeds `base_seed .. base_seed + episodes` are done ([`Schedule::Fixed`]).
    pub fn evaluate(&mut self, policy: &mut dyn BatchPolicy, episodes: usize) -> Result<EvalStats> {
        self.evaluate_with(policy, episodes, Schedule::Fixed)
    }

    /// [`VecEnv::evaluate`] with the episodes placed on env slots by `schedule`.
    pub fn evaluate_with(
        &mut self,
        policy: &mut dyn BatchPolicy,
        episodes: usize,
        schedule: Schedule,
    ) -> Result<EvalStats> {
        match schedule {
            Schedule::Fixed => self.evaluate_fixed(policy, episodes),
            Schedule::Dynamic => self.evaluate_dynamic(policy, episodes),
        }
    }

    fn evaluate_fixed(
        &mut self,
        policy: &mut dyn BatchPolicy,
        episodes: usize,
    ) -> Result<EvalStats> {
        let n = self.envs.len() as u64;
        let mut rule = FixedRule {
            quota: (0..n).map(|i| (episodes as u64 + n - 1 - i) / n).collect(),
            done: vec![0; n as usize],
        };
        self.run_episodes(policy, episodes, &mut rule)
    }

    fn evaluate_dynamic(
        &mut self,
        policy: &mut dyn BatchPolicy,
        episodes: usize,
    ) -> Result<EvalStats> {
        let n = self.envs.len();
        let mut rule = DynamicRule {
            total: episodes as u64,
            unclaimed: 0,
            current: vec![],
            claimed: vec![],
        };
        // Slot i starts on episode i (the reset gave it seed base + i), then claims one more.
        rule.current = (0..n).map(|_| rule.claim()).collect();
        rule.claimed = (0..n)
            .map(|i| rule.current[i].and_then(|_| rule.claim()))
            .collect();
        self.run_episodes(policy, episodes, &mut rule)
    }

    /// Reset, then step until `episodes` episodes are done, `rule` deciding which envs step
    /// and with which seeds they restart. With one group of envs (in-process envs, one worker)
    /// or a policy that steps only whole batches: one policy call and one `step_all` per
    /// step. With several groups (worker processes) and a policy whose rows step alike
    /// ([`BatchPolicy::steps_rows_alike`]), **pipelined**: each group's envs are stepped by the
    /// policy as soon as that group's step returns and sent on while the other groups still
    /// simulate, so the policy step leaves the workers' critical path. The groups are served
    /// round robin in order, so episodes end, and the rule sees them, in the same order as in
    /// the unpipelined loop (step by step, slot order within a step): the same episodes, with
    /// the same seeds, on the same slots, bit for bit.
    fn run_episodes(
        &mut self,
        policy: &mut dyn BatchPolicy,
        episodes: usize,
        rule: &mut dyn SlotRule,
    ) -> Result<EvalStats> {
        let n = self.envs.len();
        self.reset();
        let groups = self.envs.groups();
        let mut stats = Vec::with_capacity(episodes);
        if groups.len() < 2 || !policy.steps_rows_alike() {
            let mut obs = self.batch_obs();
            while stats.len() < episodes {
                let active: Vec<bool> = (0..n).map(|i| rule.active(i)).collect();
                let next_seeds: Vec<u64> = (0..n).map(|i| rule.next_seed(self, i)).collect();
                let actions = policy.act(&obs);
                let r = self.step_seeded(&actions, Some(&active), &next_seeds)?;
                // `finished` is in slot order.
                for f in r.finished {
                    rule.finished(&f);
                    stats.push(f);
                }
                obs = r.obs;
            }
        } else {
            let a = self.spec.action_dim;
            // With the worker processes on every core, the policy's fork-join only waits for
            // descheduled helpers: it steps on this thread alone (`threads::serial`).
            let serial = self.envs.sim_processes() + 1 >= crosta_core::threads::num_threads();
            // Starts group g's next step: its seeds, or None when none of its envs is active.
            let mut start = |v: &mut Self, g: usize, rule: &dyn SlotRule| -> Result<_> {
                let rows = groups[g].clone();
                let active: Vec<bool> = rows.clone().map(|i| rule.active(i)).collect();
                if !active.contains(&true) {
                    return Ok(None);
                }
                let seeds: Vec<u64> = rows.clone().map(|i| rule.next_seed(v, i)).collect();
                let obs = v.batch_obs_rows(rows.clone());
                let actions = if serial {
                    crosta_core::threads::serial(|| policy.act_rows(rows.clone(), &obs))
                } else {
                    policy.act_rows(rows.clone(), &obs)
                };
                if actions.len() != rows.len() * a {
                    return Err(SimError::BatchSize {
                        expected: rows.len() * a,
                        got: actions.len(),
                    });
                }
                v.envs.start_group(g, &actions, &active, &seeds)?;
                Ok(Some(seeds))
            };
            // The next seeds each group's step in flight was sent with.
            let mut in_flight: Vec<Option<Vec<u64>>> = vec![];
            for g in 0..groups.len() {
                in_flight.push(start(self, g, rule)?);
            }
            // Rounds: every group in flight, in order.
            while in_flight.iter().any(|f| f.is_some()) {
                for g in 0..groups.len() {
                    let Some(seeds) = in_flight[g].take() else {
                        continue;
                    };
                    let stepped: Vec<Option<Stepped>> = self.envs.finish_group(g)?;
                    for (j, st) in stepped.into_iter().enumerate() {
                        let i = groups[g].start + j;
                        if let Some((_, Some(f))) = self.absorb(i, st, seeds[j]) {
                            rule.finished(&f);
                            stats.push(f);
                        }
                    }
                    in_flight[g] = start(self, g, rule)?;
                }
            }
        }
        stats.sort_by_key(|e| e.seed);
        Ok(EvalStats { episodes: stats })
    }
}

/// Which envs of an evaluation step, and which seed each restarts with when its episode
/// ends ([`Schedule`]).
trait SlotRule {
    /// Whether slot i still runs an episode.
    fn active(&self, i: usize) -> bool;
    /// The seed slot i restarts with when its current episode ends.
    fn next_seed(&self, v: &VecEnv, i: usize) -> u64;
    /// Books an ended episode (called in the order episodes end: step by step, slot order).
    fn finished(&mut self, f: &EpisodeStats);
}

/// [`Schedule::Fixed`]: slot i runs its quota of episodes `base + k·B + i`.
struct FixedRule {
    quota: Vec<u64>,
    done: Vec<u64>,
}

impl SlotRule for FixedRule {
    fn active(&self, i: usize) -> bool {
        self.done[i] < self.quota[i]
    }
    fn next_seed(&self, v: &VecEnv, i: usize) -> u64 {
        v.seed_for(i, v.episode[i] + 1)
    }
    fn finished(&mut self, f: &EpisodeStats) {
        self.done[f.env] += 1;
    }
}

/// [`Schedule::Dynamic`]: `current[i]` / `claimed[i]` are the episode indices slot i runs
/// now and next (None: none left for it).
struct DynamicRule {
    total: u64,
    unclaimed: u64,
    current: Vec<Option<u64>>,
    claimed: Vec<Option<u64>>,
}

impl DynamicRule {
    fn claim(&mut self) -> Option<u64> {
        (self.unclaimed < self.total).then(|| {
            self.unclaimed += 1;
            self.unclaimed - 1
        })
    }
}

impl SlotRule for DynamicRule {
    fn active(&self, i: usize) -> bool {
        self.current[i].is_some()
    }
    /// A slot with nothing claimed is reset with a seed past the range (unused; the fixed
    /// schedule does the same), so its env's history stays deterministic.
    fn next_seed(&self, v: &VecEnv, i: usize) -> u64 {
        let k = self.claimed[i].unwrap_or(self.total + i as u64);
        v.base_seed.wrapping_add(k)
    }
    fn finished(&mut self, f: &EpisodeStats) {
        let i = f.env;
        self.current[i] = self.claimed[i].take();
        if self.current[i].is_some() {
            self.claimed[i] = self.claim();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::StepResult;
    use crate::registry::make_env;

    /// planar-peg whose episode with seed s ends after `1 + s % 7` steps: uneven lengths.
    struct Short {
        inner: Box<dyn Env>,
        left: usize,
    }

    impl Env for Short {
        fn spec(&self) -> &EnvSpec {
            self.inner.spec()
        }
        fn reset(&mut self, seed: u64) -> Observation {
            self.left = 1 + (seed % 7) as usize;
            self.inner.reset(seed)
        }
        fn step(&mut self, action: &[f32]) -> Result<StepResult> {
            let mut r = self.inner.step(action)?;
            self.left -= 1;
            r.terminated = self.left == 0;
            r.truncated = false;
            Ok(r)
        }
    }

    fn short_envs(n: usize, base: u64) -> VecEnv {
        let envs = (0..n)
            .map(|_| {
                Box::new(Short {
                    inner: make_env("planar-peg", &EnvOptions::default()).unwrap(),
                    left: 0,
                }) as Box<dyn Env>
            })
            .collect();
        VecEnv::new(envs, base).unwrap()
    }

    /// The dynamic rule written out directly: (episode → slot) and the batch steps taken.
    fn dynamic_oracle(lens: &[usize], n: usize) -> (Vec<usize>, usize) {
        let e = lens.len();
        let mut slot_of = vec![usize::MAX; e];
        let mut next = 0;
        let take = |next: &mut usize| {
            if *next < e {
                *next += 1;
                Some(*next - 1)
            } else {
                None
            }
        };
        let mut cur: Vec<Option<usize>> = (0..n).map(|_| take(&mut next)).collect();
        let mut claimed: Vec<Option<usize>> = cur
            .iter()
            .map(|c| c.and_then(|_| take(&mut next)))
            .collect();
        let mut left: Vec<usize> = cur.iter().map(|c| c.map_or(0, |j| lens[j])).collect();
        let mut steps = 0;
        while cur.iter().any(|c| c.is_some()) {
            steps += 1;
            for i in 0..n {
                let Some(j) = cur[i] else { continue };
                left[i] -= 1;
                if left[i] == 0 {
                    slot_of[j] = i;
                    cur[i] = claimed[i].take();
                    if let Some(k) = cur[i] {
                        left[i] = lens[k];
                        claimed[i] = take(&mut next);
                    }
                }
            }
        }
        (slot_of, steps)
    }

    #[test]
    fn dynamic_schedule_runs_every_seed_once_on_the_slot_the_rule_gives() {
        let (n, base) = (4, 1000u64);
        for episodes in [1usize, 3, 4, 5, 17, 40] {
            let lens: Vec<usize> = (0..episodes as u64)
                .map(|j| 1 + ((base + j) % 7) as usize)
                .collect();
            let (slot_of, oracle_steps) = dynamic_oracle(&lens, n);
            let mut calls = 0;
            let mut policy = |o: &BatchObs| {
                calls += 1;
                vec![0.1; o.batch * 4]
            };
            let mut v = short_envs(n, base);
            let stats = v
                .evaluate_with(&mut policy, episodes, Schedule::Dynamic)
                .unwrap();
            let seeds: Vec<u64> = stats.episodes.iter().map(|e| e.seed).collect();
            assert_eq!(seeds, (base..base + episodes as u64).collect::<Vec<_>>());
            for (j, e) in stats.episodes.iter().enumerate() {
                assert_eq!(e.len, lens[j], "episode {j}");
                assert_eq!(e.env, slot_of[j], "episode {j} ran on another slot");
            }
            assert_eq!(calls, oracle_steps, "{episodes} episodes");
            // The fixed schedule runs the same seeds, episode j on slot j mod n.
            let mut policy = |o: &BatchObs| vec![0.1; o.batch * 4];
            let fixed = short_envs(n, base).evaluate(&mut policy, episodes).unwrap();
            let fixed_seeds: Vec<u64> = fixed.episodes.iter().map(|e| e.seed).collect();
            assert_eq!(fixed_seeds, seeds);
            assert!(fixed
                .episodes
                .iter()
                .all(|e| e.env as u64 == (e.seed - base) % n as u64));
        }
        // Every 4th episode long: the fixed schedule puts them all on slot 0 (10 × 7 steps);
        // the dynamic one spreads them. (Not a theorem for every pattern: the one-ahead claim
        // can lose a few steps to the fixed quota, e.g. 44 vs 42 on lengths 1 + s mod 7.)
        let lens: Vec<usize> = (0..40).map(|j| if j % 4 == 0 { 7 } else { 1 }).collect();
        let fixed_steps = (0..n)
            .map(|i| lens.iter().skip(i).step_by(n).sum::<usize>())
            .max()
            .unwrap();
        assert!(dynamic_oracle(&lens, n).1 < fixed_steps);
    }

    #[test]
    fn schedules_parse_and_name() {
        for s in [Schedule::Fixed, Schedule::Dynamic] {
            assert_eq!(Schedule::parse(s.name()).unwrap(), s);
        }
        let e = Schedule::parse("greedy").unwrap_err().to_string();
        assert!(e.contains("'fixed' or 'dynamic'"), "{e}");
        assert!(Schedule::default().is_fixed());
    }
}
