//! The registry of simulator backends and tasks. Every simulator is registered once, in
//! [`SIMULATORS`], as a [`Simulator`]: which task ids it serves (an id prefix), what it can do
//! ([`BackendInfo`]: experts, worker processes, GPU simulation, step-limit rules), and how to
//! make its envs, its batched envs (`BatchEnv`) and its expert envs for collection. Callers
//! ask [`backend_of`] / [`simulator_of`] instead of checking prefixes, so the vectorized
//! runner, the collector, the dataset writer and the evaluator are the same for all of them.
//! A new simulator is one file implementing [`Simulator`] plus one line in [`SIMULATORS`].
//!
//! Embedded ids use the `planar-` prefix (the embedded simulator also takes ids without a
//! registered prefix, so its error lists the known tasks).

use crate::batch_env::{BatchEnv, LocalEnvs};
use crate::collect::{ExpertEnv, OwnedScriptedExpertEnv};
use crate::collect_dataset::CollectOptions;
use crate::env::Env;
use crate::error::{Result, SimError};
use crate::expert::{Expert, PegExpert, RecallExpert};
use crate::planar::PlanarEnv;
use crate::tasks::TaskKind;
use serde::{Deserialize, Serialize};

/// Options for building an environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvOptions {
    /// Render the top-down RGB camera into each observation.
    pub camera: bool,
    /// Square image side in pixels (16..=512).
    pub image_size: usize,
    /// Override of the task's step limit.
    pub max_episode_steps: Option<usize>,
    /// ManiSkill tasks in a `VecEnv`: worker processes (`Some(0)`: in this process, one env
    /// after another; None: one per core, up to the env count). Ignored by embedded tasks.
    #[serde(default)]
    pub workers: Option<usize>,
    /// Where the physics runs (`SimBackend::Gpu`: ManiSkill's batched GPU simulation).
    #[serde(default)]
    pub sim_backend: SimBackend,
}

/// Where a backend's physics runs: `cpu` (the default; workers or in-process) or `gpu`
/// (one process, all envs batched on the GPU; ManiSkill `physx_cuda`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SimBackend {
    /// CPU physics.
    #[default]
    Cpu,
    /// Batched GPU physics.
    Gpu,
}

impl SimBackend {
    /// Parses `cpu` / `gpu` (flag `--sim-backend`).
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(SimBackend::Cpu),
            "gpu" => Ok(SimBackend::Gpu),
            other => Err(SimError::InvalidOption(format!(
                "--sim-backend: expected cpu or gpu, found `{other}`"
            ))),
        }
    }

    /// `cpu` or `gpu`.
    pub fn name(self) -> &'static str {
        match self {
            SimBackend::Cpu => "cpu",
            SimBackend::Gpu => "gpu",
        }
    }
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            camera: false,
            image_size: 64,
            max_episode_steps: None,
            workers: None,
            sim_backend: SimBackend::Cpu,
        }
    }
}

/// A registered task.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct TaskInfo {
    /// Task id.
    pub id: &'static str,
    /// `precision` or `history`.
    pub kind: &'static str,
    /// One-line description.
    pub description: &'static str,
}

/// All registered tasks.
pub fn list_tasks() -> Vec<TaskInfo> {
    TaskKind::ALL
        .iter()
        .map(|t| TaskInfo {
            id: t.id(),
            kind: t.kind(),
            description: t.description(),
        })
        .collect()
}

/// The planar task with id `id`.
pub fn task_kind(id: &str) -> Result<TaskKind> {
    TaskKind::ALL
        .iter()
        .copied()
        .find(|t| t.id() == id)
        .ok_or_else(|| SimError::UnknownTask {
            id: id.to_string(),
            known: TaskKind::ALL
                .iter()
                .map(|t| t.id())
                .collect::<Vec<_>>()
                .join(", "),
        })
}

/// A concrete planar environment (for tests and tools that need `PlanarEnv` itself).
pub fn make_planar(id: &str, opts: &EnvOptions) -> Result<PlanarEnv> {
    let task = task_kind(id)?;
    if !(16..=512).contains(&opts.image_size) {
        return Err(SimError::InvalidOption(format!(
            "image_size {} outside 16..=512",
            opts.image_size
        )));
    }
    let max = opts.max_episode_steps.unwrap_or(task.max_episode_steps());
    if max == 0 {
        return Err(SimError::InvalidOption(
            "max_episode_steps must be positive".into(),
        ));
    }
    Ok(PlanarEnv::new(task, opts.camera, opts.image_size, max))
}

/// Task-id prefix of the ManiSkill simulator (`maniskill:<ManiSkill env id>`), known to the
/// registry whether or not it is built in.
pub const MANISKILL_PREFIX: &str = "maniskill:";

/// What the ManiSkill simulator can do (`available`: this binary has the feature).
pub const MANISKILL_INFO: BackendInfo = BackendInfo {
    backend: Backend::ManiSkill,
    name: "maniskill",
    prefix: MANISKILL_PREFIX,
    available: cfg!(feature = "maniskill"),
    feature: Some("maniskill"),
    has_experts: true,
    supports_workers: true,
    supports_gpu: true,
    eval_uses_collection_step_limit: true,
    slow_steps: true,
};

/// Which family of simulators a backend is (for settings that differ by family, such as
/// the collection defaults of a 3-D arm).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Backend {
    /// The embedded pure-Rust planar tasks.
    Embedded,
    /// ManiSkill 3 through Python (feature `maniskill`).
    ManiSkill,
}

/// What a registered simulator is and can do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct BackendInfo {
    /// The family.
    pub backend: Backend,
    /// Short name (`embedded`, `maniskill`).
    pub name: &'static str,
    /// Task-id prefix it serves (`""` for the embedded tasks, `maniskill:`).
    pub prefix: &'static str,
    /// Built into this binary (false: the cargo feature it needs is off).
    pub available: bool,
    /// Cargo feature it needs, if any.
    pub feature: Option<&'static str>,
    /// Has privileged experts (can `collect`).
    pub has_experts: bool,
    /// Runs its envs in worker processes (`EnvOptions::workers`, `--workers`).
    pub supports_workers: bool,
    /// Has batched GPU simulation (`--sim-backend gpu`).
    pub supports_gpu: bool,
    /// Its registered step limits are too short to recover, so evaluation defaults to the
    /// limit the policy's demonstrations were collected with (`eval::episode_step_limit`).
    pub eval_uses_collection_step_limit: bool,
    /// A step costs milliseconds, not microseconds (benchmarks scale their defaults).
    pub slow_steps: bool,
}

/// One registered simulator: its envs, batches and expert envs by task id.
pub trait Simulator: Sync {
    /// What it is and can do.
    fn info(&self) -> BackendInfo;
    /// One env of task `id`.
    fn make_env(&self, id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>>;
    /// `n` envs of task `id` stepped together (default: `n` in-process envs, one after
    /// another).
    fn make_batch(&self, id: &str, opts: &EnvOptions, n: usize) -> Result<Box<dyn BatchEnv>> {
        local_batch(&|| self.make_env(id, opts), n)
    }
    /// The collection settings as stored in the dataset (defaults such as the step limit
    /// filled in) and the expert's id (an error when the task has no expert).
    fn collect_settings(
        &self,
        id: &str,
        opts: &CollectOptions,
    ) -> Result<(CollectOptions, &'static str)>;
    /// `count` expert envs for collection with the settings of [`Simulator::collect_settings`];
    /// `opts.threads` tells how (threads, or worker processes with 0 = in this process).
    fn expert_envs(
        &self,
        id: &str,
        opts: &CollectOptions,
        count: usize,
    ) -> Result<Vec<Box<dyn ExpertEnv>>>;
}

/// `n` in-process envs from `make`, stepped one after another.
pub fn local_batch(make: &dyn Fn() -> Result<Box<dyn Env>>, n: usize) -> Result<Box<dyn BatchEnv>> {
    let envs = (0..n).map(|_| make()).collect::<Result<Vec<_>>>()?;
    Ok(Box::new(LocalEnvs::new(envs)?))
}

/// Every simulator, one line each (ids matched by prefix, first match wins; the embedded one
/// last, it takes every other id).
pub fn simulators() -> [&'static dyn Simulator; 2] {
    [maniskill_simulator(), &Embedded]
}

#[cfg(feature = "maniskill")]
fn maniskill_simulator() -> &'static dyn Simulator {
    &crate::maniskill::ManiSkill
}

#[cfg(not(feature = "maniskill"))]
fn maniskill_simulator() -> &'static dyn Simulator {
    &Unavailable(MANISKILL_INFO)
}

/// The simulator serving task `id`.
pub fn simulator_of(id: &str) -> &'static dyn Simulator {
    simulators()
        .into_iter()
        .find(|s| id.starts_with(s.info().prefix))
        .unwrap_or(&Embedded)
}

/// What the simulator of task `id` is and can do.
pub fn backend_of(id: &str) -> BackendInfo {
    simulator_of(id).info()
}

/// An environment by id.
pub fn make_env(id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>> {
    simulator_of(id).make_env(id, opts)
}

/// `n` environments of task `id` stepped together by their simulator's batch backend.
pub fn make_batch(id: &str, opts: &EnvOptions, n: usize) -> Result<Box<dyn BatchEnv>> {
    let sim = simulator_of(id);
    if opts.sim_backend == SimBackend::Gpu && !sim.info().supports_gpu {
        return Err(SimError::InvalidOption(format!(
            "--sim-backend gpu: the {} simulator of `{id}` has no GPU simulation (ManiSkill tasks do)",
            sim.info().name
        )));
    }
    sim.make_batch(id, opts, n)
}

/// The privileged expert for task `id`.
pub fn make_expert(id: &str) -> Result<Box<dyn Expert>> {
    Ok(match task_kind(id)? {
        TaskKind::Peg => Box::new(PegExpert::new()),
        TaskKind::Recall => Box::new(RecallExpert::new()),
    })
}

/// The embedded planar tasks.
struct Embedded;

impl Simulator for Embedded {
    fn info(&self) -> BackendInfo {
        BackendInfo {
            backend: Backend::Embedded,
            name: "embedded",
            prefix: "",
            available: true,
            feature: None,
            has_experts: true,
            supports_workers: false,
            supports_gpu: false,
            eval_uses_collection_step_limit: false,
            slow_steps: false,
        }
    }

    fn make_env(&self, id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>> {
        Ok(Box::new(make_planar(id, opts)?))
    }

    fn collect_settings(
        &self,
        id: &str,
        opts: &CollectOptions,
    ) -> Result<(CollectOptions, &'static str)> {
        let kind = task_kind(id)?;
        Ok((opts.clone(), crate::collect_dataset::expert_id(kind)))
    }

    fn expert_envs(
        &self,
        id: &str,
        opts: &CollectOptions,
        count: usize,
    ) -> Result<Vec<Box<dyn ExpertEnv>>> {
        let env_opts = EnvOptions {
            camera: opts.camera,
            image_size: opts.image_size,
            max_episode_steps: opts.max_episode_steps,
            ..EnvOptions::default()
        };
        (0..count)
            .map(|_| -> Result<Box<dyn ExpertEnv>> {
                Ok(Box::new(OwnedScriptedExpertEnv {
                    env: self.make_env(id, &env_opts)?,
                    expert: make_expert(id)?,
                }))
            })
            .collect()
    }
}

/// A registered simulator this binary was built without: every use is an error naming the
/// cargo feature.
#[cfg(not(feature = "maniskill"))]
struct Unavailable(BackendInfo);

#[cfg(not(feature = "maniskill"))]
impl Unavailable {
    fn error(&self, id: &str) -> SimError {
        SimError::InvalidOption(format!(
            "task `{id}` needs crosta built with --features {}",
            self.0.feature.unwrap_or("?")
        ))
    }
}

#[cfg(not(feature = "maniskill"))]
impl Simulator for Unavailable {
    fn info(&self) -> BackendInfo {
        self.0
    }

    fn make_env(&self, id: &str, _: &EnvOptions) -> Result<Box<dyn Env>> {
        Err(self.error(id))
    }

    fn collect_settings(
        &self,
        id: &str,
        _: &CollectOptions,
    ) -> Result<(CollectOptions, &'static str)> {
        Err(self.error(id))
    }

    fn expert_envs(
        &self,
        id: &str,
        _: &CollectOptions,
        _: usize,
    ) -> Result<Vec<Box<dyn ExpertEnv>>> {
        Err(self.error(id))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_id_has_one_backend() {
        assert_eq!(backend_of("planar-peg").backend, Backend::Embedded);
        assert_eq!(backend_of("planar-nope").name, "embedded");
        let ms = backend_of("maniskill:StackCube-v1");
        assert_eq!(ms.backend, Backend::ManiSkill);
        assert_eq!(ms.available, cfg!(feature = "maniskill"));
        assert!(ms.supports_workers && ms.supports_gpu && ms.eval_uses_collection_step_limit);
        let e = backend_of("planar-peg");
        assert!(e.has_experts && !e.supports_workers && !e.supports_gpu);
        // Prefixes are distinct, so a task id never matches two simulators.
        let prefixes: Vec<_> = simulators().iter().map(|s| s.info().prefix).collect();
        for (i, a) in prefixes.iter().enumerate() {
            for b in &prefixes[i + 1..] {
                assert!(a.is_empty() || b.is_empty() || !a.starts_with(b) && !b.starts_with(a));
            }
        }
    }

    #[test]
    fn gpu_simulation_on_an_embedded_task_is_a_clear_error() {
        let opts = EnvOptions {
            sim_backend: SimBackend::Gpu,
            ..EnvOptions::default()
        };
        let e = make_batch("planar-peg", &opts, 2)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("--sim-backend gpu") && e.contains("planar-peg"),
            "{e}"
        );
        assert!(SimBackend::parse("tpu").is_err());
        assert_eq!(SimBackend::parse("gpu").unwrap(), SimBackend::Gpu);
    }

    #[cfg(not(feature = "maniskill"))]
    #[test]
    fn a_task_of_a_simulator_not_built_in_names_the_feature() {
        let e = make_env("maniskill:StackCube-v1", &EnvOptions::default())
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--features maniskill"), "{e}");
    }
}
