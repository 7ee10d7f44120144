//! `GpuEnvs`: N ManiSkill envs in ONE batched ManiSkill env in this process (`--sim-backend
//! gpu`: `sim_backend = "physx_cuda"`, `num_envs = N`), behind `BatchEnv`. A vector step is
//! one Python call with all N actions as one float32 buffer and one batched `env.step` on
//! torch tensors (no per-env loop); an env whose episode ends is reset alone with its own seed
//! (`options = {"env_idx": [i]}`, see `BatchBridge` in `python/maniskill_bridge.py` for why
//! this makes an episode depend on its seed only).
//!
//! The same Python and Rust code runs on the CPU with `sim_backend = "physx_cpu"` and N = 1
//! (ManiSkill allows one CPU env per process), which is how it is tested without a GPU.
//! State observations only (no cameras); a Python error fails the whole batch step (one
//! process holds every env, so there is no single env to rebuild). Collection stays on the
//! CPU: the experts are per-env Python objects.

use super::env::{build_spec, maniskill_seed, split_obs, to_vec, zero_obs, Layout, CONTROL_MODE};
use super::python::{bridge, py_error, with_python};
use super::venv::{venv_from_env, VenvInfo};
use crate::batch_env::{BatchEnv, Stepped};
use crate::env::{Observation, StepInfo, StepResult};
use crate::error::{Result, SimError};
use crate::registry::EnvOptions;
use crosta_core::EnvSpec;
use pyo3::prelude::*;
use pyo3::types::PyBytes;

/// ManiSkill's GPU simulation backend.
pub const PHYSX_CUDA: &str = "physx_cuda";
/// ManiSkill's CPU simulation backend (one env per process).
pub const PHYSX_CPU: &str = "physx_cpu";

/// Whether the venv's torch sees a CUDA device.
pub fn cuda_available(venv: &VenvInfo) -> Result<bool> {
    with_python(|py| {
        bridge(py, venv)?
            .call_method0("cuda_available")
            .and_then(|v| v.extract())
            .map_err(|e| py_error(py, "asking torch for CUDA", &e))
    })
}

/// `num_envs` envs of one ManiSkill task simulated together in this process.
pub struct GpuEnvs {
    bridge: Py<PyAny>,
    spec: EnvSpec,
    n: usize,
    /// Why the last reset failed, returned by the next step.
    pending: Option<String>,
}

impl GpuEnvs {
    /// `n` envs of ManiSkill task `env_id` on `sim_backend` ([`PHYSX_CUDA`], or [`PHYSX_CPU`]
    /// with `n = 1`); a clear error without CUDA, with cameras, or with `n > 1` on the CPU.
    pub fn new(env_id: &str, opts: &EnvOptions, n: usize, sim_backend: &str) -> Result<Self> {
        if opts.camera {
            return Err(SimError::InvalidOption(
                "--sim-backend gpu: state observations only (cameras are not supported on the GPU backend)".into(),
            ));
        }
        if opts.max_episode_steps == Some(0) {
            return Err(SimError::InvalidOption(
                "max_episode_steps must be positive".into(),
            ));
        }
        if n == 0 || (sim_backend == PHYSX_CPU && n != 1) {
            return Err(SimError::InvalidOption(format!(
                "batched ManiSkill simulation on {sim_backend} takes {} envs, got {n}",
                if sim_backend == PHYSX_CPU {
                    "exactly 1"
                } else {
                    "at least 1"
                }
            )));
        }
        let venv = venv_from_env()?;
        if sim_backend == PHYSX_CUDA && !cuda_available(&venv)? {
            return Err(SimError::InvalidOption(
                "--sim-backend gpu needs a CUDA GPU, but torch.cuda.is_available() is false on this machine (use --sim-backend cpu)".into(),
            ));
        }
        with_python(|py| -> Result<GpuEnvs> {
            let ctx = format!("creating {n} batched ManiSkill envs `{env_id}` on {sim_backend}");
            let b = bridge(py, &venv)?
                .getattr("BatchBridge")
                .and_then(|cls| {
                    cls.call1((env_id, CONTROL_MODE, opts.max_episode_steps, n, sim_backend))
                })
                .map_err(|e| py_error(py, &ctx, &e))?;
            type Read = (f32, usize, usize, Layout, Layout);
            let read = || -> PyResult<Read> {
                Ok((
                    b.getattr("control_hz")?.extract()?,
                    b.getattr("max_episode_steps")?.extract()?,
                    b.getattr("action_dim")?.extract()?,
                    b.getattr("proprio_layout")?.extract()?,
                    b.getattr("extero_layout")?.extract()?,
                ))
            };
            let (hz, max_steps, action_dim, proprio, extero) =
                read().map_err(|e| py_error(py, &ctx, &e))?;
            let spec = build_spec(
                env_id,
                None,
                (hz, max_steps, action_dim),
                &proprio,
                &extero,
                vec![],
            )?;
            Ok(GpuEnvs {
                bridge: b.unbind(),
                spec,
                n,
                pending: None,
            })
        })
    }

    /// Rows `[k, S]` of a float32 array as observations.
    fn rows(&self, flat: Vec<f32>, what: &str) -> Result<Vec<Observation>> {
        let s = self.spec.proprio_dim + self.spec.extero_dim;
        if s == 0 || !flat.len().is_multiple_of(s) {
            return Err(SimError::External(format!(
                "batched ManiSkill {what}: {} values are not rows of {s}",
                flat.len()
            )));
        }
        flat.chunks_exact(s)
            .map(|row| split_obs(&self.spec, row.to_vec(), vec![]))
            .collect()
    }

    /// Resets every env `i` with `seeds[i]`.
    fn try_reset_all(&mut self, seeds: &[u64]) -> Result<Vec<Observation>> {
        let seeds: Vec<u64> = seeds.iter().map(|&s| maniskill_seed(s)).collect();
        let flat = with_python(|py| -> Result<Vec<f32>> {
            let out = self
                .bridge
                .bind(py)
                .call_method1("reset", (seeds,))
                .map_err(|e| py_error(py, "batched ManiSkill reset", &e))?;
            to_vec(py, &out)
        })?;
        let obs = self.rows(flat, "reset")?;
        if obs.len() != self.n {
            return Err(SimError::External(format!(
                "batched ManiSkill reset returned {} observations for {} envs",
                obs.len(),
                self.n
            )));
        }
        Ok(obs)
    }
}

/// What one batched step returns: observations, the reset rows, and per-env outcomes.
type StepOut = (
    Vec<f32>,
    Vec<f32>,
    Vec<f32>,
    Vec<bool>,
    Vec<bool>,
    Vec<bool>,
    Vec<i64>,
    Vec<bool>,
);

impl BatchEnv for GpuEnvs {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn len(&self) -> usize {
        self.n
    }

    /// Resets; a Python failure yields zero observations and is returned by the next step.
    fn reset_all(&mut self, seeds: &[u64]) -> Vec<Observation> {
        match self.try_reset_all(seeds) {
            Ok(obs) => {
                self.pending = None;
                obs
            }
            Err(e) => {
                self.pending = Some(e.to_string());
                vec![zero_obs(&self.spec); self.n]
            }
        }
    }

    fn step_all(
        &mut self,
        actions: &[f32],
        active: &[bool],
        next_seeds: &[u64],
    ) -> Result<Vec<Option<Stepped>>> {
        if let Some(msg) = self.pending.take() {
            return Err(SimError::External(format!(
                "the batched reset failed: {msg}"
            )));
        }
        let a = self.spec.action_dim;
        if actions.len() != self.n * a {
            return Err(SimError::ActionLength {
                expected: self.n * a,
                got: actions.len(),
            });
        }
        if let Some(index) = actions.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index });
        }
        // Inactive envs hold still (zero joint deltas); their results are dropped.
        let mut bytes = Vec::with_capacity(actions.len() * 4);
        for (i, chunk) in actions.chunks_exact(a).enumerate() {
            for &v in chunk {
                let v = if active[i] { v } else { 0.0 };
                bytes.extend_from_slice(&v.to_ne_bytes());
            }
        }
        let seeds: Vec<u64> = next_seeds.iter().map(|&s| maniskill_seed(s)).collect();
        let out: StepOut = with_python(|py| -> Result<StepOut> {
            let action = PyBytes::new(py, &bytes);
            let r = self
                .bridge
                .bind(py)
                .call_method1("step", (action, seeds))
                .map_err(|e| py_error(py, "batched ManiSkill step", &e))?;
            let item = |i| {
                r.get_item(i)
                    .map_err(|e| py_error(py, "reading the batched step", &e))
            };
            let list = |i| -> Result<Bound<'_, PyAny>> {
                item(i)?
                    .call_method0("tolist")
                    .map_err(|e| py_error(py, "reading the batched step", &e))
            };
            let ex = |e: PyErr| py_error(py, "reading the batched step", &e);
            Ok((
                to_vec(py, &item(0)?)?,
                to_vec(py, &item(1)?)?,
                list(2)?.extract().map_err(ex)?,
                list(3)?.extract().map_err(ex)?,
                list(4)?.extract().map_err(ex)?,
                list(5)?.extract().map_err(ex)?,
                list(6)?.extract().map_err(ex)?,
                list(7)?.extract().map_err(ex)?,
            ))
        })?;
        let (flat, reset_flat, reward, terminated, truncated, success, elapsed, holding) = out;
        let n = self.n;
        if [
            reward.len(),
            terminated.len(),
            truncated.len(),
            success.len(),
        ] != [n; 4]
            || elapsed.len() != n
            || holding.len() != n
        {
            return Err(SimError::External(format!(
                "batched ManiSkill step returned per-env arrays of the wrong length (expected {n})"
            )));
        }
        let obs = self.rows(flat, "step")?;
        let mut fresh = if reset_flat.is_empty() {
            vec![]
        } else {
            self.rows(reset_flat, "reset rows")?
        }
        .into_iter();
        let mut out = Vec::with_capacity(n);
        for (i, o) in obs.into_iter().enumerate() {
            let done = terminated[i] || truncated[i];
            // Every ended env was reset (active or not), in env order.
            let next = if done { fresh.next() } else { None };
            if done && next.is_none() {
                return Err(SimError::External(format!(
                    "batched ManiSkill step: env {i} ended but no reset observation came back"
                )));
            }
            if !active[i] {
                out.push(None);
                continue;
            }
            out.push(Some(Stepped {
                result: StepResult {
                    obs: o,
                    reward: reward[i],
                    terminated: terminated[i],
                    truncated: truncated[i],
                    success: success[i],
                    info: StepInfo {
                        elapsed_steps: elapsed[i].max(0) as usize,
                        holding: holding[i],
                        failures: vec![],
                    },
                },
                next,
                error: None,
            }));
        }
        Ok(out)
    }
}

impl Drop for GpuEnvs {
    fn drop(&mut self) {
        with_python(|py| {
            let _ = self.bridge.bind(py).call_method0("close");
        });
    }
}
