//! `WorkerPool`: N ManiSkill envs spread over W worker processes (contiguous blocks, worker w
//! holds envs `w·N/W .. (w+1)·N/W`), behind `BatchEnv`. A vector step sends one message to
//! every worker (its envs' actions as one float32 buffer) before reading any reply, so the
//! workers simulate in parallel; each reply carries its envs' observations as one buffer.
//!
//! Each worker's block is stepped as two **halves** (one when it holds a single env), each a
//! group of the pipelined evaluation (`BatchEnv::groups`): a worker gets the step of its second
//! half queued behind the first, so while crosta's policy steps the first half's envs, the
//! worker simulates the second half, and the first half's next step is queued before the
//! second is done. The worker is never idle waiting for the policy (with one group per worker
//! it was, for the policy's share of every step: the step's critical path was simulation plus
//! policy). Replies come back in the order the halves were sent; `finish_group` checks that.
//!
//! Faults: an exception in one env's step fails that env's episode (the worker rebuilds the
//! env, the traceback's last lines travel with the episode); a worker that dies or fails a
//! whole command is restarted and every env it held reports its episode as failed with how the
//! worker ended and its last stderr lines. Only a worker that cannot be restarted is an error.
//! A worker that does not answer within its deadline (`worker::request_timeout`) is killed
//! and handled like one that died.
//!
//! `CROSTA_WORKER_PROFILE=1` prints where the pool's time went when it is dropped (start,
//! resets, per step: the slowest worker's Python time vs the rest, idle workers).

use super::env::{count_survived, image_bytes, maniskill_seed, split_obs, zero_obs};
use super::venv::venv_from_env;
use super::worker::{CallError, Worker, WorkerConfig};
use crate::batch_env::{worker_count, BatchEnv, Stepped};
use crate::env::{Observation, StepInfo, StepResult};
use crate::error::{Result, SimError};
use crate::registry::EnvOptions;
use crosta_core::EnvSpec;
use serde_json::json;
use std::collections::VecDeque;
use std::ops::Range;
use std::time::{Duration, Instant};

/// A pool for ManiSkill task `id` (`maniskill:<env id>`) unless `opts.workers` is `Some(0)`
/// (in-process) or `id` is not a ManiSkill task.
pub fn make_worker_pool(id: &str, opts: &EnvOptions, n: usize) -> Result<Option<WorkerPool>> {
    let Some(env_id) = id.strip_prefix(super::TASK_PREFIX) else {
        return Ok(None);
    };
    if opts.workers == Some(0) {
        return Ok(None);
    }
    if opts.max_episode_steps == Some(0) {
        return Err(SimError::InvalidOption(
            "max_episode_steps must be positive".into(),
        ));
    }
    if opts.camera && !(16..=512).contains(&opts.image_size) {
        return Err(SimError::InvalidOption(format!(
            "ManiSkill camera image size must be 16..=512 pixels, got {}",
            opts.image_size
        )));
    }
    let cfg = WorkerConfig {
        venv: venv_from_env()?,
        env_id: env_id.to_string(),
        max_episode_steps: opts.max_episode_steps,
        image_size: opts.camera.then_some(opts.image_size),
    };
    WorkerPool::new(cfg, n, worker_count(opts.workers, n)).map(Some)
}

/// ManiSkill envs in worker processes.
pub struct WorkerPool {
    cfg: WorkerConfig,
    workers: Vec<Worker>,
    /// `(first env, env count)` of each worker.
    blocks: Vec<(usize, usize)>,
    /// The halves the workers' blocks are stepped in, in env order.
    parts: Vec<Part>,
    /// Per worker, the parts whose steps it was sent and has not answered, oldest first.
    queued: Vec<VecDeque<usize>>,
    /// Per part, the next seeds its last step was sent with (a restarted worker resets the part's
    /// envs with them).
    last_seeds: Vec<Vec<u64>>,
    /// Per part whose worker died while the part was not the one being read: why, and its envs'
    /// first observations on the restarted worker; its next step reports each env failed.
    lost: Vec<Option<(String, Vec<Observation>)>>,
    spec: EnvSpec,
    /// Why the last reset failed, returned by the next step.
    pending: Option<String>,
    /// Request deadline override for every worker (restarted ones included).
    timeout: Option<Duration>,
    /// Time accounting (`CROSTA_WORKER_PROFILE`).
    profile: Option<Profile>,
    /// Each part's step sent and not yet read.
    in_flight: Vec<Option<InFlight>>,
}

/// A half of a worker's block: `count` envs from env `first` (of the pool), which are the
/// worker's envs `offset..offset + count`.
#[derive(Clone, Copy, Debug)]
struct Part {
    worker: usize,
    first: usize,
    offset: usize,
    count: usize,
}

/// Splits each worker's `(first, count)` block in two halves (one part for a single env).
fn halves(blocks: &[(usize, usize)]) -> Vec<Part> {
    let mut parts = vec![];
    for (worker, &(first, count)) in blocks.iter().enumerate() {
        let cut = count.div_ceil(2);
        for (offset, n) in [(0, cut), (cut, count - cut)] {
            if n > 0 {
                parts.push(Part {
                    worker,
                    first: first + offset,
                    offset,
                    count: n,
                });
            }
        }
    }
    parts
}

/// Where a pool's time went (printed when the pool is dropped).
#[derive(Debug, Default)]
struct Profile {
    start_s: f64,
    resets: usize,
    reset_s: f64,
    steps: usize,
    step_s: f64,
    /// Per step, the busiest worker's Python time (its step plus its in-step resets), wall
    /// and CPU.
    slowest_busy_s: f64,
    slowest_cpu_s: f64,
    /// Per worker: CPU seconds to start; Python wall and CPU time in steps, of it in-step
    /// resets, active env steps, steps idle.
    startup_cpu_s: Vec<f64>,
    busy_s: Vec<f64>,
    cpu_s: Vec<f64>,
    in_step_reset_s: Vec<f64>,
    env_steps: Vec<usize>,
    idle_steps: Vec<usize>,
    /// Pipelined evaluation (`finish_group`): steps of each worker and the time this process
    /// waited for each worker's replies.
    group_steps: Vec<usize>,
    wait_s: Vec<f64>,
}

impl Profile {
    fn report(&self, n: usize) -> String {
        let w = self.busy_s.len();
        let ms = |s: f64| 1e3 * s / self.steps.max(1) as f64;
        let list = |v: &[f64]| {
            v.iter()
                .map(|x| format!("{x:.2}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        format!(
            "worker pool profile ({n} envs, {w} workers): start {:.2} s (CPU s per worker [{}]); \
             reset_all {}× {:.2} s; step_all {}× {:.2} ms mean, of which the slowest worker's \
             Python {:.2} ms (CPU {:.2} ms), the rest (pipes, parsing, waiting for the OS) \
             {:.2} ms; per worker: Python s in steps [{}] (CPU [{}]), of it in-step resets [{}], \
             active env steps {:?}, idle steps {:?}; pipelined group steps {:?}, waiting for \
             each worker [{}] s",
            self.start_s,
            list(&self.startup_cpu_s),
            self.resets,
            self.reset_s,
            self.steps,
            ms(self.step_s),
            ms(self.slowest_busy_s),
            ms(self.slowest_cpu_s),
            ms(self.step_s - self.slowest_busy_s),
            list(&self.busy_s),
            list(&self.cpu_s),
            list(&self.in_step_reset_s),
            self.env_steps,
            self.idle_steps,
            self.group_steps,
            list(&self.wait_s),
        )
    }
}

impl Drop for WorkerPool {
    fn drop(&mut self) {
        if let Some(p) = &self.profile {
            eprintln!("{}", p.report(self.len()));
        }
    }
}

/// A time a worker reports with its reply (`busy_s`, `cpu_s`, `reset_s`; 0 when absent).
fn busy_s(h: &serde_json::Value, key: &str) -> f64 {
    h.get(key).and_then(|v| v.as_f64()).unwrap_or(0.0)
}

impl WorkerPool {
    /// `n` envs in `w` workers (started in parallel).
    pub fn new(cfg: WorkerConfig, n: usize, w: usize) -> Result<Self> {
        let t0 = Instant::now();
        if n == 0 || w == 0 {
            return Err(SimError::InvalidOption(
                "a worker pool needs at least one env and one worker".into(),
            ));
        }
        let w = w.min(n);
        let blocks: Vec<(usize, usize)> = (0..w)
            .map(|k| (k * n / w, (k + 1) * n / w - k * n / w))
            .collect();
        let mut workers = Vec::with_capacity(w);
        for &(_, count) in &blocks {
            let mut worker = Worker::spawn(&cfg)?;
            worker
                .send_make(&cfg, count)
                .map_err(|e| SimError::External(format!("starting a ManiSkill worker: {e}")))?;
            workers.push(worker);
        }
        for worker in &mut workers {
            worker.finish_make(&cfg)?;
        }
        let spec = workers[0].spec().clone();
        let profile = std::env::var_os("CROSTA_WORKER_PROFILE")
            .is_some_and(|v| v != "0")
            .then(|| Profile {
                start_s: t0.elapsed().as_secs_f64(),
                startup_cpu_s: workers.iter().map(|w| w.startup_cpu_s()).collect(),
                busy_s: vec![0.0; w],
                cpu_s: vec![0.0; w],
                in_step_reset_s: vec![0.0; w],
                env_steps: vec![0; w],
                idle_steps: vec![0; w],
                group_steps: vec![0; w],
                wait_s: vec![0.0; w],
                ..Profile::default()
            });
        let parts = halves(&blocks);
        Ok(WorkerPool {
            cfg,
            workers,
            queued: vec![VecDeque::new(); w],
            last_seeds: parts.iter().map(|p| vec![0; p.count]).collect(),
            lost: parts.iter().map(|_| None).collect(),
            in_flight: parts.iter().map(|_| None).collect(),
            parts,
            blocks,
            spec,
            pending: None,
            timeout: None,
            profile,
        })
    }

    /// Overrides every worker's request deadline (`worker::request_timeout`), restarted
    /// workers included.
    pub fn set_request_timeout(&mut self, timeout: Duration) {
        self.timeout = Some(timeout);
        for w in &mut self.workers {
            w.set_timeout(timeout);
        }
    }

    /// Process ids of the workers (tests kill one).
    pub fn worker_pids(&self) -> Vec<u32> {
        self.workers.iter().map(|w| w.pid()).collect()
    }

    /// Number of worker processes.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// Replaces worker `k` by a fresh one (after it died or failed a whole command).
    fn restart(&mut self, k: usize, why: &str) -> Result<()> {
        eprintln!("\n{why}\nrestarting ManiSkill worker {k}");
        let (cfg, count) = (&self.cfg, self.blocks[k].1);
        self.workers[k] =
            super::worker::retry_start(|| Worker::start(cfg, count)).map_err(|e| {
                SimError::External(format!("restarting a ManiSkill worker after: {why}: {e}"))
            })?;
        if let Some(t) = self.timeout {
            self.workers[k].set_timeout(t);
        }
        self.queued[k].clear();
        Ok(())
    }

    /// Splits a reply blob into `count` observations.
    fn observations(&self, blob: &[u8], count: usize) -> Result<Vec<Observation>> {
        let state = self.spec.proprio_dim + self.spec.extero_dim;
        let img = image_bytes(&self.spec);
        if blob.len() != count * (state * 4 + img) {
            return Err(SimError::External(format!(
                "a ManiSkill worker sent {} bytes for {count} observations, expected {}",
                blob.len(),
                count * (state * 4 + img)
            )));
        }
        let (states, images) = blob.split_at(count * state * 4);
        (0..count)
            .map(|j| {
                let flat = states[j * state * 4..(j + 1) * state * 4]
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
                    .collect();
                split_obs(&self.spec, flat, images[j * img..(j + 1) * img].to_vec())
            })
            .collect()
    }

    /// Sends worker `k` the reset of its envs with `seeds` (one per env of its block).
    fn send_reset(&mut self, k: usize, seeds: &[u64]) -> std::result::Result<(), CallError> {
        let envs: Vec<usize> = (0..seeds.len()).collect();
        let seeds: Vec<u64> = seeds.iter().map(|&s| maniskill_seed(s)).collect();
        self.workers[k].send(&json!({"cmd": "reset", "envs": envs, "seeds": seeds}), &[])
    }

    /// Reads worker `k`'s reset reply: its envs' first observations.
    fn finish_reset(&mut self, k: usize) -> std::result::Result<Vec<Observation>, CallError> {
        let (_, blob) = self.workers[k].recv()?;
        self.observations(&blob, self.blocks[k].1)
            .map_err(|e| CallError::Died(e.to_string()))
    }

    /// Resets worker `k`, restarting it once if that fails.
    fn reset_or_restart(&mut self, k: usize, seeds: &[u64]) -> Result<Vec<Observation>> {
        let sent = self.send_reset(k, seeds);
        self.finish_reset_or_restart(k, seeds, sent)
    }

    /// Reads the reset reply of worker `k` (whose send gave `sent`); if that fails, restarts the
    /// worker and resets it once more.
    fn finish_reset_or_restart(
        &mut self,
        k: usize,
        seeds: &[u64],
        sent: std::result::Result<(), CallError>,
    ) -> Result<Vec<Observation>> {
        match sent.and_then(|_| self.finish_reset(k)) {
            Ok(obs) => Ok(obs),
            Err(e) => {
                self.restart(k, e.message())?;
                self.send_reset(k, seeds)
                    .and_then(|_| self.finish_reset(k))
                    .map_err(|e| SimError::External(format!("ManiSkill reset: {e}")))
            }
        }
    }
}

/// A terminated, failed step (the env raised or its worker died).
fn failed_step(spec: &EnvSpec) -> StepResult {
    StepResult {
        obs: zero_obs(spec),
        reward: 0.0,
        terminated: true,
        truncated: false,
        success: false,
        info: StepInfo::default(),
    }
}

impl BatchEnv for WorkerPool {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn len(&self) -> usize {
        self.blocks.iter().map(|b| b.1).sum()
    }

    fn reset_all(&mut self, seeds: &[u64]) -> Vec<Observation> {
        self.drain();
        let t0 = Instant::now();
        self.pending = None;
        for (g, part) in self.parts.iter().enumerate() {
            self.lost[g] = None;
            self.last_seeds[g] = seeds[part.first..part.first + part.count].to_vec();
        }
        let mut out = Vec::with_capacity(seeds.len());
        // Send to every worker first, then read: the workers reset in parallel.
        let sent: Vec<_> = (0..self.workers.len())
            .map(|k| {
                let (first, count) = self.blocks[k];
                self.send_reset(k, &seeds[first..first + count])
            })
            .collect();
        for (k, sent) in sent.into_iter().enumerate() {
            let (first, count) = self.blocks[k];
            match self.finish_reset_or_restart(k, &seeds[first..first + count], sent) {
                Ok(obs) => out.extend(obs),
                Err(e) => {
                    self.pending = Some(e.to_string());
                    out.extend((0..count).map(|_| zero_obs(&self.spec)));
                }
            }
        }
        if let Some(p) = &mut self.profile {
            p.resets += 1;
            p.reset_s += t0.elapsed().as_secs_f64();
        }
        out
    }

    fn step_all(
        &mut self,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<Vec<Option<Stepped>>> {
        if let Some(e) = self.pending.take() {
            return Err(SimError::External(format!("reset failed earlier: {e}")));
        }
        self.drain();
        let t0 = Instant::now();
        let a = self.spec.action_dim;
        if let Some(index) = actions.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index: index % a });
        }
        // Send every part to its worker first, then read: the workers simulate in parallel.
        let mut stepping = vec![false; self.parts.len()];
        for (g, stepping) in stepping.iter_mut().enumerate() {
            let Part { first, count, .. } = self.parts[g];
            let r = first..first + count;
            if active[r.clone()].contains(&true) {
                self.send_step(
                    g,
                    &actions[first * a..(first + count) * a],
                    &active[r.clone()],
                    &next_seeds[r],
                );
                *stepping = true;
            }
        }
        if let Some(p) = &mut self.profile {
            for k in 0..self.workers.len() {
                if !(0..self.parts.len()).any(|g| stepping[g] && self.parts[g].worker == k) {
                    p.idle_steps[k] += 1;
                }
            }
        }
        let mut out: Vec<Option<Stepped>> = (0..active.len()).map(|_| None).collect();
        // A worker's Python time: the sum over its parts.
        let mut busy_cpu = vec![(0.0f64, 0.0f64); self.workers.len()];
        for g in (0..self.parts.len()).filter(|&g| stepping[g]) {
            let Part { worker, first, .. } = self.parts[g];
            let (stepped, busy, cpu) = self.finish_step(g)?;
            busy_cpu[worker].0 += busy;
            busy_cpu[worker].1 += cpu;
            for (j, st) in stepped.into_iter().enumerate() {
                out[first + j] = st;
            }
        }
        let slowest = busy_cpu.iter().map(|b| b.0).fold(0.0, f64::max);
        let slowest_cpu = busy_cpu.iter().map(|b| b.1).fold(0.0, f64::max);
        if let Some(p) = &mut self.profile {
            p.steps += 1;
            p.step_s += t0.elapsed().as_secs_f64();
            p.slowest_busy_s += slowest;
            p.slowest_cpu_s += slowest_cpu;
        }
        Ok(out)
    }

    fn sim_processes(&self) -> usize {
        self.workers.len()
    }

    fn groups(&self) -> Vec<Range<usize>> {
        self.parts
            .iter()
            .map(|p| p.first..p.first + p.count)
            .collect()
    }

    fn start_group(
        &mut self,
        g: usize,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<()> {
        if let Some(e) = self.pending.take() {
            return Err(SimError::External(format!("reset failed earlier: {e}")));
        }
        let count = self.parts.get(g).map_or(0, |p| p.count);
        let a = self.spec.action_dim;
        if count == 0
            || actions.len() != count * a
            || active.len() != count
            || next_seeds.len() != count
            || self.in_flight[g].is_some()
        {
            return Err(SimError::InvalidOption(format!(
                "group {g} step: {} actions, {} flags, {} seeds for {count} envs{}",
                actions.len(),
                active.len(),
                next_seeds.len(),
                if self.in_flight.get(g).is_some_and(|f| f.is_some()) {
                    " (a step is already in flight)"
                } else {
                    ""
                }
            )));
        }
        if let Some(index) = actions.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index: index % a });
        }
        self.send_step(g, actions, active, next_seeds);
        Ok(())
    }

    fn finish_group(&mut self, g: usize) -> Result<Vec<Option<Stepped>>> {
        if self.in_flight.get(g).is_none_or(|f| f.is_none()) {
            return Err(SimError::InvalidOption(format!(
                "group {g}: no step in flight"
            )));
        }
        let t0 = Instant::now();
        let (stepped, _, _) = self.finish_step(g)?;
        let k = self.parts[g].worker;
        if let Some(p) = &mut self.profile {
            p.group_steps[k] += 1;
            p.wait_s[k] += t0.elapsed().as_secs_f64();
        }
        Ok(stepped)
    }
}

/// A part's step sent to its worker: the part's envs it steps (indices within the part), and
/// whether the sending worked.
struct InFlight {
    envs: Vec<usize>,
    sent: std::result::Result<(), CallError>,
}

impl WorkerPool {
    /// Reads and drops the replies of group steps still in flight (a pipelined evaluation
    /// that stopped at an error), so the next request starts on a clean protocol.
    fn drain(&mut self) {
        // Each worker's replies in the order its parts were sent, then the parts not sent.
        for k in 0..self.workers.len() {
            while let Some(&g) = self.queued[k].front() {
                let _ = self.finish_step(g);
            }
        }
        for g in 0..self.parts.len() {
            if self.in_flight[g].is_some() {
                let _ = self.finish_step(g);
            }
        }
    }

    /// Sends part `g`'s worker the step of the part's active envs (`actions`, `active`,
    /// `next_seeds` for the part's envs); a send failure is kept for [`Self::finish_step`]. A
    /// lost part (its worker was restarted) is not sent: its step reports the loss.
    fn send_step(&mut self, g: usize, actions: &[f32], active: &[bool], next_seeds: &[u64]) {
        let a = self.spec.action_dim;
        let Part { worker, offset, .. } = self.parts[g];
        let envs: Vec<usize> = (0..active.len()).filter(|&j| active[j]).collect();
        self.last_seeds[g] = next_seeds.to_vec();
        if self.lost[g].is_some() {
            self.in_flight[g] = Some(InFlight { envs, sent: Ok(()) });
            return;
        }
        let seeds: Vec<u64> = envs
            .iter()
            .map(|&j| maniskill_seed(next_seeds[j]))
            .collect();
        let mut blob = Vec::with_capacity(envs.len() * a * 4);
        for &j in &envs {
            for v in &actions[j * a..(j + 1) * a] {
                blob.extend_from_slice(&v.to_le_bytes());
            }
        }
        let worker_envs: Vec<usize> = envs.iter().map(|&j| offset + j).collect();
        let header = json!({"cmd": "step", "envs": worker_envs, "next_seeds": seeds});
        let sent = self.workers[worker].send(&header, &blob);
        if sent.is_ok() {
            self.queued[worker].push_back(g);
        }
        self.in_flight[g] = Some(InFlight { envs, sent });
    }

    /// Reads the reply to part `g`'s step in flight: one entry per env of the part (None
    /// where not stepped), with the worker's Python wall and CPU seconds. A worker that died
    /// or failed is restarted and every env it held reports its episode as failed (the
    /// other part's envs at that part's next step).
    fn finish_step(&mut self, g: usize) -> Result<(Vec<Option<Stepped>>, f64, f64)> {
        let InFlight { envs, sent } = self.in_flight[g].take().expect("a step in flight");
        let Part {
            worker: k, count, ..
        } = self.parts[g];
        let mut out: Vec<Option<Stepped>> = (0..count).map(|_| None).collect();
        if let Some((why, next)) = self.lost[g].take() {
            for (j, next) in next.into_iter().enumerate() {
                if envs.contains(&j) {
                    count_survived();
                    out[j] = Some(Stepped {
                        result: failed_step(&self.spec),
                        next: Some(next),
                        error: Some(why.clone()),
                    });
                }
            }
            return Ok((out, 0.0, 0.0));
        }
        if sent.is_ok() && self.queued[k].front() != Some(&g) {
            return Err(SimError::External(format!(
                "internal: env group {g}'s reply read out of order (worker {k} owes {:?})",
                self.queued[k]
            )));
        }
        let reply = sent.and_then(|()| {
            self.queued[k].pop_front();
            let r = self.workers[k].recv()?;
            Ok((envs, r))
        });
        let (mut busy, mut cpu) = (0.0, 0.0);
        if let (Some(p), Ok((envs, (h, _)))) = (&mut self.profile, &reply) {
            busy = busy_s(h, "busy_s");
            cpu = busy_s(h, "cpu_s");
            p.busy_s[k] += busy;
            p.cpu_s[k] += cpu;
            p.in_step_reset_s[k] += busy_s(h, "reset_s");
            p.env_steps[k] += envs.len();
        }
        let parsed = reply.and_then(|(envs, (h, blob))| {
            self.parse_step(&h, &blob, envs.len())
                .map(|st| (envs, st))
                .map_err(|e| CallError::Died(e.to_string()))
        });
        match parsed {
            Ok((envs, stepped)) => {
                for (j, st) in envs.into_iter().zip(stepped) {
                    if st.error.is_some() {
                        count_survived();
                    }
                    out[j] = Some(st);
                }
            }
            Err(e) => {
                // Every env of the worker lost its episode: report each as failed and start
                // their next episodes on a fresh worker (every part with the seeds of its last
                // step; the other part's envs report at that part's next step).
                let why = e.message().to_string();
                self.restart(k, &why)?;
                let mine: Vec<usize> = (0..self.parts.len())
                    .filter(|&h| self.parts[h].worker == k)
                    .collect();
                let seeds: Vec<u64> = mine
                    .iter()
                    .flat_map(|&h| self.last_seeds[h].clone())
                    .collect();
                let mut obs = self.reset_or_restart(k, &seeds)?.into_iter();
                for h in mine {
                    let next: Vec<Observation> = obs.by_ref().take(self.parts[h].count).collect();
                    if h != g {
                        self.lost[h] = Some((why.clone(), next));
                        continue;
                    }
                    for (j, next) in next.into_iter().enumerate() {
                        count_survived();
                        out[j] = Some(Stepped {
                            result: failed_step(&self.spec),
                            next: Some(next),
                            error: Some(why.clone()),
                        });
                    }
                }
            }
        }
        Ok((out, busy, cpu))
    }
}

impl WorkerPool {
    /// The `step` reply of `count` envs: per env its step, then (when it ended) the next
    /// episode's first observation.
    fn parse_step(&self, h: &serde_json::Value, blob: &[u8], count: usize) -> Result<Vec<Stepped>> {
        type Row = (f32, bool, bool, bool, usize, bool, bool, Option<String>);
        let rows: Vec<Row> = serde_json::from_value(h["results"].clone()).map_err(|e| {
            SimError::External(format!("a ManiSkill worker sent bad step results: {e}"))
        })?;
        if rows.len() != count {
            return Err(SimError::External(format!(
                "a ManiSkill worker sent {} step results for {count} envs",
                rows.len()
            )));
        }
        let n_obs = rows.iter().map(|r| 1 + r.6 as usize).sum();
        let mut obs = self.observations(blob, n_obs)?.into_iter();
        let mut out = Vec::with_capacity(count);
        for (reward, terminated, truncated, success, elapsed, holding, reset, error) in rows {
            let o = obs.next().expect("counted");
            let next = reset.then(|| obs.next().expect("counted"));
            out.push(Stepped {
                result: StepResult {
                    obs: o,
                    reward,
                    terminated,
                    truncated,
                    success,
                    info: StepInfo {
                        elapsed_steps: elapsed,
                        holding,
                        failures: vec![],
                    },
                },
                next,
                error,
            });
        }
        Ok(out)
    }
}
