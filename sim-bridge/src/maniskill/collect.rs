//! Expert demonstrations on ManiSkill tasks: the Python privileged experts
//! (`python/maniskill_expert.py`, closed-loop IK experts — see its docstring for why — and one
//! file per further task, e.g. `python/maniskill_expert_two_robot.py`), the
//! paper's perturbation scheme planned on the Rust side (`perturb::Perturber`, the one sampler
//! of every backend), and [`InProcess`], the in-process [`ExpertEnv`] the one collector
//! (`collect_dataset::collect_to_dataset`) drives (`collect_workers::RemoteExpertEnv` is the
//! one in a worker process).
//!
//! Perturbation (same `PerturbConfig` as the embedded tasks): with probability `prob` an
//! episode gets `windows` windows of `len_range` steps; the first opens at a step drawn from
//! `start_range` (trigger `Time`) or `delay_range` steps after the expert reports the gripper
//! near the object (`NearObject`, about to grasp; per-task definitions in the Python module's
//! docstring) or the held object near its goal (`NearGoal`); `Mixed` picks one of the two with
//! equal chance (the default). Inside a window the expert sees the
//! object (not held) or the goal (held) — `Auto`, resolved when the window opens — shifted by a
//! horizontal offset of `pos_offset` metres in a uniform direction and turned by `angle_offset`
//! radians about the vertical; those steps are labelled `clean = 0`. After the window it sees
//! the truth again. Failures the expert detects (missed grasp, collision, drop, wrong target)
//! are recorded per step; `had_recovery` = some failure happened and the episode succeeded.
//!
//! In this process ManiSkill calls are serialized, so in-process collection (`threads = 0`)
//! runs on one env, one thread; with `threads = W ≥ 1` episodes are spread over W worker
//! processes (`collect_workers`), episode i always from seed `seed + i` and written at position
//! i, so the dataset does not depend on W. A Python exception (or a dead worker) in an episode
//! rebuilds the env (restarts the worker) and redoes that episode once; a second failure is
//! the error, naming the episode (episodes before it are kept: the collection resumes there). With `camera` every camera of the task is recorded (`rgb.<camera>`, see `ManiSkillEnv::with_cameras`).

use super::env::{to_vec, ManiSkillEnv};
use super::python::{expert_module, py_error, with_python};
pub use crate::collect::{collect_episode_on, ExpertEnv};
use crate::collect_dataset::CollectOptions;
use crate::env::{Env, FailureKind, Observation, StepResult};
use crate::error::{Result, SimError};
pub use crate::perturb::ExpertFlags;
use crate::perturb::{PerturbTarget, PerturbWindow};
use crosta_core::EnvSpec;
use pyo3::prelude::*;
use std::ops::DerefMut;

/// Tasks with a privileged expert.
pub const EXPERT_TASKS: [&str; 4] = [
    "StackCube-v1",
    "PegInsertionSide-v1",
    "TwoRobotStackCube-v1",
    "UnitreeG1TransportBox-v1",
];

/// Expert id stored in every episode's metadata.
pub fn expert_id(env_id: &str) -> Result<&'static str> {
    match env_id {
        "StackCube-v1" => Ok("maniskill-ik-stackcube-v1"),
        "PegInsertionSide-v1" => Ok("maniskill-ik-peginsertionside-v1"),
        "TwoRobotStackCube-v1" => Ok("maniskill-ik-tworobotstackcube-v1"),
        "UnitreeG1TransportBox-v1" => Ok("maniskill-ik-unitreeg1transportbox-v1"),
        other => Err(SimError::InvalidOption(format!(
            "no expert for ManiSkill task `{other}` (experts exist for {})",
            EXPERT_TASKS.join(", ")
        ))),
    }
}

/// Step limit used for collection when none is given: the registered limits (StackCube 50,
/// PegInsertionSide 100, TwoRobotStackCube 100) leave no room for a failure and its recovery
/// (the expert needs about 60–70 steps for a clean StackCube episode, 50–90 for
/// PegInsertionSide, 105–130 for TwoRobotStackCube, whose arms take turns, 90–130 for
/// UnitreeG1TransportBox).
pub fn default_collect_steps(env_id: &str) -> usize {
    match env_id {
        "StackCube-v1" => 200,
        "TwoRobotStackCube-v1" => 300,
        _ => 250,
    }
}

/// A Python privileged expert attached to one `ManiSkillEnv`.
pub struct ManiSkillExpert {
    obj: Py<PyAny>,
}

impl ManiSkillExpert {
    /// The expert for `env`'s task (an error names the tasks that have one).
    pub fn new(env: &ManiSkillEnv) -> Result<Self> {
        expert_id(env.env_id())?;
        let obj = with_python(|py| -> Result<Py<PyAny>> {
            let m = expert_module(py, env.venv())?;
            m.call_method1("make_expert", (env.py_bridge().bind(py),))
                .map(|o| o.unbind())
                .map_err(|e| py_error(py, "creating the ManiSkill expert", &e))
        })?;
        Ok(ManiSkillExpert { obj })
    }

    /// Forget the previous episode; call after every env reset.
    pub fn reset(&mut self) -> Result<()> {
        with_python(|py| {
            self.obj
                .bind(py)
                .call_method0("reset")
                .map(|_| ())
                .map_err(|e| py_error(py, "resetting the ManiSkill expert", &e))
        })
    }

    /// The action for the current state, seen through `window` (offset) when one is open.
    pub fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        let (dx, dy, dth, target) = window_args(window);
        with_python(|py| -> Result<_> {
            let out = self
                .obj
                .bind(py)
                .call_method1("act", (dx, dy, dth, target))
                .map_err(|e| py_error(py, "ManiSkill expert", &e))?;
            let parsed = (|| -> PyResult<_> {
                let a = out.get_item(0)?;
                let f: (bool, bool, bool, i64) = out.get_item(1)?.extract()?;
                Ok((a, f))
            })()
            .map_err(|e| py_error(py, "reading the expert's action", &e))?;
            let action = to_vec(py, &parsed.0)?;
            Ok((action, flags_from_python(parsed.1)))
        })
    }
}

/// What the Python expert's `act` takes for a window: `(dx, dy, dtheta, target)`.
pub(super) fn window_args(window: Option<&PerturbWindow>) -> (f32, f32, f32, &'static str) {
    match window {
        Some(w) => (
            w.dx,
            w.dy,
            w.dtheta,
            match w.target {
                PerturbTarget::Object => "object",
                PerturbTarget::Goal => "goal",
                PerturbTarget::Both => "both",
                PerturbTarget::Auto => "object",
            },
        ),
        None => (0.0, 0.0, 0.0, "none"),
    }
}

/// Flags from the Python expert's `(holding, near_object, near_goal, failure code)`.
pub(super) fn flags_from_python(
    (holding, near_object, near_goal, code): (bool, bool, bool, i64),
) -> ExpertFlags {
    let failure = match code {
        1 => Some(FailureKind::MissedGrasp),
        2 => Some(FailureKind::Collision),
        3 => Some(FailureKind::Dropped),
        4 => Some(FailureKind::WrongTarget),
        _ => None,
    };
    ExpertFlags {
        holding,
        near_object,
        near_goal,
        failure,
    }
}

/// An env in this process and its expert (`E`: an owned `Box<ManiSkillEnv>` or a borrowed
/// `&mut ManiSkillEnv`); the perturbation triggers see the flags of the expert's last action.
pub struct InProcess<E> {
    env: E,
    expert: ManiSkillExpert,
    flags: ExpertFlags,
}

impl<E: DerefMut<Target = ManiSkillEnv>> InProcess<E> {
    /// `env` with its expert.
    pub fn new(env: E) -> Result<Self> {
        let expert = ManiSkillExpert::new(&env)?;
        Ok(InProcess {
            env,
            expert,
            flags: ExpertFlags::default(),
        })
    }
}

impl<E: DerefMut<Target = ManiSkillEnv> + Send> ExpertEnv for InProcess<E> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.env.try_reset(seed)?;
        self.expert.reset()?;
        self.flags = ExpertFlags::default();
        Ok(obs)
    }

    fn trigger_flags(&mut self) -> Result<ExpertFlags> {
        Ok(self.flags)
    }

    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        let (action, flags) = self.expert.act(window)?;
        self.flags = flags;
        Ok((action, flags))
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        self.env.step(action)
    }

    fn rebuild(&mut self) -> Result<bool> {
        self.env.recreate()?;
        self.expert = ManiSkillExpert::new(&self.env)?;
        Ok(true)
    }
}

/// The in-process expert env for stored collection settings `opts` (step limit resolved).
pub(crate) fn in_process(
    env_id: &str,
    opts: &CollectOptions,
) -> Result<InProcess<Box<ManiSkillEnv>>> {
    let steps = opts.max_episode_steps;
    let env = if opts.camera {
        ManiSkillEnv::with_cameras(env_id, steps, opts.image_size)?
    } else {
        ManiSkillEnv::new(env_id, steps)?
    };
    InProcess::new(Box::new(env))
}
