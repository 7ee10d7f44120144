//! Expert demonstrations on ManiSkill tasks: the Python privileged experts
//! (`python/maniskill_expert.py`, closed-loop IK experts — see its docstring for why — and one
//! file per further task, e.g. `python/maniskill_expert_two_robot.py`), the
//! paper's perturbation scheme planned on the Rust side, and collection into our dataset format
//! through the same writer / resume logic as the embedded tasks.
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
//! i, so the dataset does not depend on W. With `camera` every camera of the task is recorded (`rgb.<camera>`, see `ManiSkillEnv::with_cameras`).

use super::env::{to_vec, ManiSkillEnv};
use super::python::{expert_module, py_error, with_python};
use crate::collect::Episode;
use crate::collect_dataset::{episode_to_record, open_writer, CollectOptions};
use crate::env::{Env, FailureKind, Frames, Observation, StepResult};
use crate::error::{Result, SimError};
use crate::perturb::{PerturbConfig, PerturbTarget, PerturbTrigger, PerturbWindow};
use crate::policy_runner::BridgeResult;
use crate::rng::SplitMix64;
use crosta_core::EnvSpec;
use crosta_models::data::{Dataset, DatasetStats};
use pyo3::prelude::*;
use std::path::Path;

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

/// What the expert reports with each action.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExpertFlags {
    /// The gripper holds the object.
    pub holding: bool,
    /// The tcp is near the object (and not holding it).
    pub near_object: bool,
    /// The held object is near its goal.
    pub near_goal: bool,
    /// A failure the expert detected this step.
    pub failure: Option<FailureKind>,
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
            Ok((action, ExpertFlags::from_python(parsed.1)))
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

impl ExpertFlags {
    /// Flags from the Python expert's `(holding, near_object, near_goal, failure code)`.
    pub(super) fn from_python(
        (holding, near_object, near_goal, code): (bool, bool, bool, i64),
    ) -> Self {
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
}

/// An env with its privileged expert, as the collection loop drives it: in this process
/// ([`InProcess`]) or in a worker process (`collect_workers::RemoteExpertEnv`).
pub trait ExpertEnv {
    /// The env's spec.
    fn spec(&self) -> &EnvSpec;
    /// Resets the env with `seed` and the expert after it.
    fn reset(&mut self, seed: u64) -> Result<Observation>;
    /// The expert's action for the current state, seen through `window`.
    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)>;
    /// Steps the env (no auto-reset).
    fn step(&mut self, action: &[f32]) -> Result<StepResult>;
}

/// An in-process env and its expert.
pub struct InProcess<'a> {
    /// The env.
    pub env: &'a mut ManiSkillEnv,
    /// Its expert.
    pub expert: &'a mut ManiSkillExpert,
}

impl ExpertEnv for InProcess<'_> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.env.try_reset(seed)?;
        self.expert.reset()?;
        Ok(obs)
    }

    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        self.expert.act(window)
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        self.env.step(action)
    }
}

/// Plans an episode's perturbation windows from a seed; trigger times come from expert flags.
#[derive(Clone, Debug)]
pub struct MsPerturber {
    windows: Vec<PerturbWindow>,
    trigger: PerturbTrigger,
    delay: usize,
    gaps: Vec<usize>,
}

impl MsPerturber {
    /// The windows of episode `seed` (start `usize::MAX` until its trigger fires).
    pub fn new(cfg: &PerturbConfig, seed: u64) -> Self {
        let mut rng = SplitMix64::stream(seed, 7);
        let mut trigger = cfg.trigger;
        if trigger == PerturbTrigger::Mixed {
            trigger = if rng.chance(0.5) {
                PerturbTrigger::NearObject
            } else {
                PerturbTrigger::NearGoal
            };
        }
        let delay = rng.int(cfg.delay_range.0, cfg.delay_range.1);
        let start0 = rng.int(cfg.start_range.0, cfg.start_range.1);
        let (mut windows, mut gaps) = (vec![], vec![]);
        if cfg.windows > 0 && rng.chance(cfg.prob) {
            for i in 0..cfg.windows {
                let len = rng.int(cfg.len_range.0, cfg.len_range.1);
                let mag = rng.range(cfg.pos_offset.0, cfg.pos_offset.1);
                let dir = rng.range(0.0, std::f32::consts::TAU);
                let ang = rng.range(cfg.angle_offset.0, cfg.angle_offset.1);
                let sign = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let start = if i == 0 && trigger == PerturbTrigger::Time {
                    start0
                } else {
                    usize::MAX
                };
                windows.push(PerturbWindow {
                    start,
                    len,
                    target: cfg.target,
                    dx: mag * dir.cos(),
                    dy: mag * dir.sin(),
                    dtheta: sign * ang,
                });
                gaps.push(rng.int(5, 30));
            }
        }
        MsPerturber {
            windows,
            trigger,
            delay,
            gaps,
        }
    }

    /// The window open at step `t` given the flags of the previous expert step (resolving
    /// triggers and `Auto` targets), if any.
    pub fn window_at(&mut self, t: usize, flags: &ExpertFlags) -> Option<PerturbWindow> {
        if let Some(first) = self.windows.first_mut() {
            if first.start == usize::MAX {
                let fired = match self.trigger {
                    PerturbTrigger::NearObject => flags.near_object,
                    PerturbTrigger::NearGoal => flags.near_goal,
                    _ => false,
                };
                if fired {
                    first.start = t + self.delay;
                }
            }
        }
        for i in 1..self.windows.len() {
            let prev = self.windows[i - 1];
            if prev.start != usize::MAX && self.windows[i].start == usize::MAX {
                self.windows[i].start = prev.start + prev.len + self.gaps[i - 1];
            }
        }
        let w = self.windows.iter_mut().find(|w| w.contains(t))?;
        if w.target == PerturbTarget::Auto {
            w.target = if flags.holding {
                PerturbTarget::Goal
            } else {
                PerturbTarget::Object
            };
        }
        Some(*w)
    }

    /// The planned windows.
    pub fn windows(&self) -> &[PerturbWindow] {
        &self.windows
    }
}

/// One expert episode from `seed` with perturbed views per `cfg`.
pub fn collect_episode(
    env: &mut ManiSkillEnv,
    expert: &mut ManiSkillExpert,
    cfg: &PerturbConfig,
    seed: u64,
) -> Result<Episode> {
    collect_episode_on(&mut InProcess { env, expert }, cfg, seed)
}

/// One expert episode from `seed` on any [`ExpertEnv`] (in this process or in a worker).
pub fn collect_episode_on(
    env: &mut dyn ExpertEnv,
    cfg: &PerturbConfig,
    seed: u64,
) -> Result<Episode> {
    cfg.validate()?;
    let spec = env.spec().clone();
    let mut obs = env.reset(seed)?;
    let mut perturber = MsPerturber::new(cfg, seed);
    let mut ep = Episode {
        task: spec.task.clone(),
        seed,
        len: 0,
        proprio_dim: spec.proprio_dim,
        extero_dim: spec.extero_dim,
        action_dim: spec.action_dim,
        proprio: vec![],
        extero: vec![],
        rgb: spec.cameras.iter().map(Frames::for_camera).collect(),
        actions: vec![],
        clean: vec![],
        success: false,
        windows: vec![],
        failures: vec![],
        had_failure_then_recovery: false,
    };
    let mut flags = ExpertFlags::default();
    loop {
        let window = perturber.window_at(ep.len, &flags);
        let (action, f) = env.act(window.as_ref())?;
        if action.len() != spec.action_dim {
            return Err(SimError::External(format!(
                "the ManiSkill expert returned {} action values, expected {}",
                action.len(),
                spec.action_dim
            )));
        }
        flags = f;
        if let Some(kind) = f.failure {
            ep.failures.push((ep.len, kind));
        }
        ep.proprio.extend_from_slice(&obs.proprio);
        ep.extero.extend_from_slice(&obs.extero);
        for (frames, (_, img)) in ep.rgb.iter_mut().zip(obs.rgb.iter()) {
            frames.data.extend_from_slice(img.data());
        }
        ep.actions.extend_from_slice(&action);
        ep.clean.push(window.is_none());
        let r = env.step(&action)?;
        ep.len += 1;
        if r.done() {
            ep.success = r.success;
            break;
        }
        obs = r.obs;
    }
    ep.windows = perturber
        .windows()
        .iter()
        .filter(|w| w.start < ep.len)
        .map(|w| PerturbWindow {
            len: w.len.min(ep.len - w.start),
            ..*w
        })
        .collect();
    ep.had_failure_then_recovery = ep.success && !ep.failures.is_empty();
    Ok(ep)
}

/// `collect_to_dataset` for ManiSkill task `env_id` (without the `maniskill:` prefix), step
/// limit `opts.max_episode_steps` or [`default_collect_steps`]: in `opts.threads` worker
/// processes (`collect_workers`), or with `threads = 0` on one in-process env. A Python
/// exception (or a dead worker) in an episode recreates the env (restarts the worker) and
/// retries that episode once; a second failure is returned as the error, naming the episode
/// (episodes before it are kept: the collection resumes there).
pub fn collect_to_dataset(
    env_id: &str,
    opts: &CollectOptions,
    out_dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> BridgeResult<DatasetStats> {
    expert_id(env_id)?;
    opts.perturb.validate()?;
    let steps = opts
        .max_episode_steps
        .unwrap_or_else(|| default_collect_steps(env_id));
    if opts.threads > 0 {
        return super::collect_workers::collect_with_workers(
            env_id, opts, steps, out_dir, progress,
        );
    }
    let mut env = if opts.camera {
        ManiSkillEnv::with_cameras(env_id, Some(steps), opts.image_size)?
    } else {
        ManiSkillEnv::new(env_id, Some(steps))?
    };
    let expert = ManiSkillExpert::new(&env)?;
    collect_into(&mut env, expert, opts, out_dir, progress)
}

/// The collection loop of [`collect_to_dataset`] on a given env (tests inject failures into it).
pub(crate) fn collect_into(
    env: &mut ManiSkillEnv,
    mut expert: ManiSkillExpert,
    opts: &CollectOptions,
    out_dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> BridgeResult<DatasetStats> {
    let env_id = env.env_id().to_string();
    let expert_name = expert_id(&env_id)?;
    let steps = env.spec().max_episode_steps;
    let full_id = format!("{}{env_id}", super::TASK_PREFIX);
    let opts_stored = CollectOptions {
        max_episode_steps: Some(steps),
        ..opts.clone()
    };
    let mut writer = open_writer(&full_id, expert_name, env.spec(), &opts_stored, out_dir)?;
    let start = writer.next_episode();
    progress(start.min(opts.episodes), opts.episodes);
    for i in start..opts.episodes {
        let seed = opts.seed.wrapping_add(i as u64);
        let ep = match collect_episode(env, &mut expert, &opts.perturb, seed) {
            Ok(ep) => ep,
            Err(first) => {
                eprintln!("\nepisode {i} (seed {seed}) failed, recreating the env: {first}");
                env.recreate()?;
                expert = ManiSkillExpert::new(env)?;
                collect_episode(env, &mut expert, &opts.perturb, seed)?
            }
        };
        writer.append(episode_to_record(&ep, expert_name))?;
        progress(i + 1, opts.episodes);
    }
    writer.finish()?;
    Ok(DatasetStats::of(&Dataset::open(out_dir)?))
}
