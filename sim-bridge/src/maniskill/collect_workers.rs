//! ManiSkill demonstrations collected in worker processes: `RemoteExpertEnv` is an env and its
//! Python expert living in a worker (one env per worker), an [`ExpertEnv`] driven step by step
//! by the one episode loop of every backend (`collect::collect_episode_on`: the perturbation
//! windows are planned here, in Rust); the one collector (`collect_dataset`) runs W of them
//! in parallel (episode i from seed `seed + i`, appended at position i).
//!
//! Faults: when an episode fails (Python raised, or the worker died: killed, crashed) the
//! worker is restarted and the episode retried once from its seed; a second failure stops the
//! collection with an error naming the episode and the traceback's (or the dead worker's
//! stderr's) last lines. Episodes before it are written, so `--resume` continues there.

use super::collect::{flags_from_python, window_args, ExpertEnv, ExpertFlags};
use super::env::{image_bytes, maniskill_seed, split_obs};
use super::worker::{CallError, Worker, WorkerConfig};
use crate::env::{Observation, StepInfo, StepResult};
use crate::error::{Result, SimError};
use crate::perturb::PerturbWindow;
use crosta_core::EnvSpec;
use serde_json::json;

/// An env and its expert in a worker process.
pub struct RemoteExpertEnv {
    cfg: WorkerConfig,
    worker: Worker,
    /// The flags of the expert's last action (what the perturbation triggers see).
    flags: ExpertFlags,
}

fn external(e: CallError) -> SimError {
    SimError::External(e.to_string())
}

impl RemoteExpertEnv {
    /// Starts `count` workers in parallel, each with one env and its expert.
    pub fn start_many(cfg: &WorkerConfig, count: usize) -> Result<Vec<RemoteExpertEnv>> {
        let mut workers = Vec::with_capacity(count);
        for _ in 0..count {
            let mut w = Worker::spawn(cfg)?;
            w.send_make(cfg, 1).map_err(external)?;
            workers.push(w);
        }
        workers
            .into_iter()
            .map(|mut worker| {
                worker.finish_make(cfg)?;
                worker
                    .call(&json!({"cmd": "expert_make", "env": 0}), &[])
                    .map_err(|e| {
                        SimError::External(format!("creating the ManiSkill expert: {e}"))
                    })?;
                Ok(RemoteExpertEnv {
                    cfg: cfg.clone(),
                    worker,
                    flags: ExpertFlags::default(),
                })
            })
            .collect()
    }

    /// Replaces the worker by a fresh one (after an episode failed in it).
    pub fn restart(&mut self) -> Result<()> {
        let mut fresh = super::worker::retry_start(|| Self::start_many(&self.cfg, 1))?;
        *self = fresh.pop().expect("one started");
        Ok(())
    }

    /// The worker's process id.
    pub fn pid(&self) -> u32 {
        self.worker.pid()
    }

    fn observation(&self, blob: Vec<u8>) -> Result<Observation> {
        let spec = self.worker.spec();
        let state = spec.proprio_dim + spec.extero_dim;
        if blob.len() != state * 4 + image_bytes(spec) {
            return Err(SimError::External(format!(
                "a ManiSkill worker sent {} bytes for one observation, expected {}",
                blob.len(),
                state * 4 + image_bytes(spec)
            )));
        }
        let (states, images) = blob.split_at(state * 4);
        let flat = states
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        split_obs(spec, flat, images.to_vec())
    }
}

impl ExpertEnv for RemoteExpertEnv {
    fn spec(&self) -> &EnvSpec {
        self.worker.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        // A fresh scene per episode: PhysX carries contact state across resets, so without it
        // an episode would depend on which episodes its worker ran before (docs §10).
        let header = json!({"cmd": "reset", "envs": [0], "seeds": [maniskill_seed(seed)],
                            "fresh_scene": true});
        let (_, blob) = self.worker.call(&header, &[]).map_err(external)?;
        self.flags = ExpertFlags::default();
        self.observation(blob)
    }

    fn trigger_flags(&mut self) -> Result<ExpertFlags> {
        Ok(self.flags)
    }

    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        let (dx, dy, dtheta, target) = window_args(window);
        let header = json!({"cmd": "expert_act", "env": 0, "dx": dx, "dy": dy,
                            "dtheta": dtheta, "target": target});
        let (h, blob) = self.worker.call(&header, &[]).map_err(external)?;
        let flags: (bool, bool, bool, i64) = serde_json::from_value(h["flags"].clone())
            .map_err(|e| SimError::External(format!("bad expert flags from a worker: {e}")))?;
        let action = blob
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        self.flags = flags_from_python(flags);
        Ok((action, self.flags))
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        let blob: Vec<u8> = action.iter().flat_map(|v| v.to_le_bytes()).collect();
        let (h, out) = self
            .worker
            .call(&json!({"cmd": "step", "envs": [0]}), &blob)
            .map_err(external)?;
        type Row = (f32, bool, bool, bool, usize, bool, bool, Option<String>);
        let rows: Vec<Row> = serde_json::from_value(h["results"].clone())
            .map_err(|e| SimError::External(format!("bad step result from a worker: {e}")))?;
        let Some((reward, terminated, truncated, success, elapsed, holding, _, error)) =
            rows.into_iter().next()
        else {
            return Err(SimError::External("a worker sent no step result".into()));
        };
        if let Some(e) = error {
            return Err(SimError::External(format!(
                "ManiSkill step: Python raised:\n{e}"
            )));
        }
        Ok(StepResult {
            obs: self.observation(out)?,
            reward,
            terminated,
            truncated,
            success,
            info: StepInfo {
                elapsed_steps: elapsed,
                holding,
                failures: vec![],
            },
        })
    }

    fn rebuild(&mut self) -> Result<bool> {
        self.restart()?;
        Ok(true)
    }

    fn describe(&self) -> String {
        format!("its worker (pid {})", self.pid())
    }
}
