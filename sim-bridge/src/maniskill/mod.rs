//! ManiSkill 3 tasks embedded through pyo3 (feature `maniskill`): venv discovery, the embedded
//! interpreter, `ManiSkillEnv` (state observations, optionally RGB cameras,
//! `pd_joint_delta_pos`, physx_cpu), the CPU-render runtime for cameras (`render`), and
//! privileged experts with perturbed demonstrations (`collect`).
//!
//! Python: the binary links whichever libpython pyo3 was built against and loads whatever the
//! dynamic linker finds at run time (there is no rpath); at start-up the bridge removes every
//! other site dir from `sys.path`, adds the venv's site-packages (with its `.pth` files) first,
//! and checks the loaded interpreter's `major.minor` against the venv's `pyvenv.cfg`. If the
//! venv has a private Vulkan driver (`<venv>/vulkan`, made by `tools/setup-maniskill.sh`),
//! `VK_ICD_FILENAMES` is pointed at it (unless already set) before SAPIEN starts.
//!
//! Layouts (stable, sorted keys): proprio = each agent's `qpos` (agents in sorted uid order,
//! e.g. `panda_wristcam-0` then `-1`); extero = every leaf of the `extra` dict in sorted key
//! order (e.g. StackCube: cubeA_pose, cubeA_to_cubeB_pos, cubeB_pose, tcp_pose,
//! tcp_to_cubeA_pos, tcp_to_cubeB_pos); a Dict action space is the concatenation of its boxes
//! in sorted key order; cameras (when on) are the task's sensors in sorted name order, each an
//! `rgb.<camera>` `[H, W, 3]` u8 image, with the same state layout (obs_mode
//! `rgb+state_dict`). Actions are clipped to [-1, 1]; the reward is ManiSkill's `sparse` one.
//!
//! Workers (`EnvOptions::workers`, docs/maniskill.md §10): `VecEnv::make` on a ManiSkill
//! task runs its envs in worker processes (`pool`, `worker`: the venv's python running
//! `python/maniskill_worker.py`, driven over pipes), so N envs simulate on up to N cores; with
//! `workers = Some(0)` they run in this process as below.
//!
//! Threads: the GIL is taken only inside bridge calls (Rust-side validation and splitting run
//! without it), and bridge calls are serialized process-wide, because ManiSkill's seeded
//! `reset` goes through torch's global RNG. Observations cross as one float32 numpy array,
//! copied once into a `Vec<f32>` through the buffer protocol; actions are written once into a
//! Python `bytes`.

pub mod collect;
pub mod collect_workers;
mod env;
pub mod gpu;
pub mod import;
mod pool;
mod python;
pub mod render;
mod venv;
mod worker;

#[cfg(test)]
mod tests;

pub use env::{maniskill_seed, python_errors_survived, Layout, ManiSkillEnv, CONTROL_MODE};
pub use pool::{make_worker_pool, WorkerPool};
pub use render::{allow_reexec as allow_cpu_render_reexec, CpuRender, RENDER_ACTIVE_VAR};
pub use venv::{inspect_venv, venv_dir, venv_from_env, VenvInfo, VENV_ENV_VAR};

use crate::batch_env::BatchEnv;
use crate::collect::ExpertEnv;
use crate::collect_dataset::CollectOptions;
use crate::env::Env;
use crate::error::{Result, SimError};
use crate::registry::{
    local_batch, BackendInfo, EnvOptions, SimBackend, Simulator, MANISKILL_INFO,
};

/// Task-id prefix the registry routes here: `maniskill:<ManiSkill env id>`.
pub const TASK_PREFIX: &str = crate::registry::MANISKILL_PREFIX;

/// The ManiSkill simulator as the registry knows it.
pub struct ManiSkill;

/// The ManiSkill env id of task id `id` (`maniskill:StackCube-v1` → `StackCube-v1`).
fn env_id_of(id: &str) -> Result<&str> {
    id.strip_prefix(TASK_PREFIX).ok_or_else(|| {
        SimError::InvalidOption(format!(
            "`{id}` is not a ManiSkill task id ({TASK_PREFIX}<id>)"
        ))
    })
}

impl Simulator for ManiSkill {
    fn info(&self) -> BackendInfo {
        MANISKILL_INFO
    }

    fn make_env(&self, id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>> {
        make_maniskill(env_id_of(id)?, opts)
    }

    /// GPU simulation (`gpu`), worker processes, or (`workers = Some(0)`) in this process.
    fn make_batch(&self, id: &str, opts: &EnvOptions, n: usize) -> Result<Box<dyn BatchEnv>> {
        if opts.sim_backend == SimBackend::Gpu {
            let envs = gpu::GpuEnvs::new(env_id_of(id)?, opts, n, gpu::PHYSX_CUDA)?;
            return Ok(Box::new(envs));
        }
        if let Some(pool) = make_worker_pool(id, opts, n)? {
            return Ok(Box::new(pool));
        }
        local_batch(&|| self.make_env(id, opts), n)
    }

    /// The step limit defaults to `collect::default_collect_steps` (room for recovery).
    fn collect_settings(
        &self,
        id: &str,
        opts: &CollectOptions,
    ) -> Result<(CollectOptions, &'static str)> {
        let env_id = env_id_of(id)?;
        let expert = collect::expert_id(env_id)?;
        let steps = opts
            .max_episode_steps
            .unwrap_or_else(|| collect::default_collect_steps(env_id));
        let stored = CollectOptions {
            max_episode_steps: Some(steps),
            ..opts.clone()
        };
        Ok((stored, expert))
    }

    /// `opts.threads` worker processes (one env each), or with 0 one env in this process.
    fn expert_envs(
        &self,
        id: &str,
        opts: &CollectOptions,
        count: usize,
    ) -> Result<Vec<Box<dyn ExpertEnv>>> {
        let env_id = env_id_of(id)?;
        if opts.threads == 0 {
            return (0..count)
                .map(|_| -> Result<Box<dyn ExpertEnv>> {
                    Ok(Box::new(collect::in_process(env_id, opts)?))
                })
                .collect();
        }
        let cfg = worker::WorkerConfig {
            venv: venv_from_env()?,
            env_id: env_id.to_string(),
            max_episode_steps: opts.max_episode_steps,
            image_size: opts.camera.then_some(opts.image_size),
        };
        Ok(collect_workers::RemoteExpertEnv::start_many(&cfg, count)?
            .into_iter()
            .map(|e| Box::new(e) as Box<dyn ExpertEnv>)
            .collect())
    }
}

/// The four paper tasks (any other ManiSkill id is tried as well).
pub const PAPER_TASKS: [&str; 4] = [
    "StackCube-v1",
    "PegInsertionSide-v1",
    "TwoRobotStackCube-v1",
    "UnitreeG1TransportBox-v1",
];

/// A ManiSkill env for registry options (with `opts.camera`: every camera of the task at
/// `opts.image_size`² pixels, see [`ManiSkillEnv::with_cameras`]), in recovery mode: a Python
/// error ends the episode as a failure and the env is recreated.
pub fn make_maniskill(env_id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>> {
    let mut env = if opts.camera {
        ManiSkillEnv::with_cameras(env_id, opts.max_episode_steps, opts.image_size)?
    } else {
        ManiSkillEnv::new(env_id, opts.max_episode_steps)?
    };
    env.set_recover(true);
    Ok(Box::new(env))
}
#[cfg(test)]
mod worker_tests;
