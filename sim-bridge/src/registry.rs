//! The task registry: `make_env` / `make_expert` by id and `list_tasks` with descriptions.
//! Embedded ids use the `planar-` prefix.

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
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            camera: false,
            image_size: 64,
            max_episode_steps: None,
            workers: None,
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

/// An environment by id.
pub fn make_env(id: &str, opts: &EnvOptions) -> Result<Box<dyn Env>> {
    #[cfg(feature = "maniskill")]
    if let Some(ms) = id.strip_prefix(crate::maniskill::TASK_PREFIX) {
        return crate::maniskill::make_maniskill(ms, opts);
    }
    Ok(Box::new(make_planar(id, opts)?))
}

/// The privileged expert for task `id`.
pub fn make_expert(id: &str) -> Result<Box<dyn Expert>> {
    Ok(match task_kind(id)? {
        TaskKind::Peg => Box::new(PegExpert::new()),
        TaskKind::Recall => Box::new(RecallExpert::new()),
    })
}
