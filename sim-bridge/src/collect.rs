//! Demonstration collection: the one episode loop of every backend. An [`ExpertEnv`] is an
//! env with its privileged expert (embedded: [`ScriptedExpertEnv`]; ManiSkill: the Python
//! expert in this process or in a worker process); [`collect_episode_on`] runs it from a seed
//! with the perturbation windows of [`Perturber`] and records a plain `Episode` —
//! observations, actions, per-step clean labels, windows and failures.

use crate::env::{Env, FailureKind, Frames, Observation, StepResult};
use crate::error::{Result, SimError};
use crate::expert::Expert;
use crate::perturb::{offset_view, ExpertFlags, PerturbConfig, PerturbWindow, Perturber};
use crosta_core::EnvSpec;
use serde::{Deserialize, Serialize};

/// One recorded episode; per-step arrays are flat row-major `[T, dim]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    /// Task id.
    pub task: String,
    /// Reset seed.
    pub seed: u64,
    /// Number of steps T (observation t is paired with action t).
    pub len: usize,
    /// Proprio length P.
    pub proprio_dim: usize,
    /// Extero length E.
    pub extero_dim: usize,
    /// Action length A.
    pub action_dim: usize,
    /// `[T, P]` observations before each action.
    pub proprio: Vec<f32>,
    /// `[T, E]`.
    pub extero: Vec<f32>,
    /// `[T, H, W, 3]` per camera.
    pub rgb: Vec<Frames>,
    /// `[T, A]` expert actions.
    pub actions: Vec<f32>,
    /// Per step: false while the expert's view was perturbed.
    pub clean: Vec<bool>,
    /// Whether the episode ended in success.
    pub success: bool,
    /// Perturbation windows that opened during the episode (clipped to its length).
    pub windows: Vec<PerturbWindow>,
    /// Failure events with the step they happened in.
    pub failures: Vec<(usize, FailureKind)>,
    /// At least one failure happened and the episode still succeeded.
    pub had_failure_then_recovery: bool,
}

/// An env and its privileged expert, as the collection loop drives them.
pub trait ExpertEnv: Send {
    /// The env's spec.
    fn spec(&self) -> &EnvSpec;
    /// Resets the env with `seed` and the expert after it.
    fn reset(&mut self, seed: u64) -> Result<Observation>;
    /// What the perturbation triggers see at the current step: the privileged view's state
    /// (embedded) or the flags the expert reported with its last action (ManiSkill).
    fn trigger_flags(&mut self) -> Result<ExpertFlags>;
    /// The expert's action for the current state, seen through `window` (offset) when one is
    /// open, with the flags it reports (a failure it detected).
    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)>;
    /// Steps the env (no auto-reset).
    fn step(&mut self, action: &[f32]) -> Result<StepResult>;
    /// Rebuilds the env (and expert) after an episode failed in it; returns whether redoing
    /// the episode can help (false: the failure is deterministic, as on the embedded tasks).
    fn rebuild(&mut self) -> Result<bool> {
        Ok(false)
    }
    /// What [`ExpertEnv::rebuild`] rebuilds, for messages (`the env`, `its worker (pid 7)`).
    fn describe(&self) -> String {
        "the env".into()
    }
}

/// An embedded env and its scripted expert; the perturbation offsets the privileged view the
/// expert acts on.
pub struct ScriptedExpertEnv<'a> {
    /// The env.
    pub env: &'a mut dyn Env,
    /// Its expert.
    pub expert: &'a mut dyn Expert,
}

impl ExpertEnv for ScriptedExpertEnv<'_> {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        let obs = self.env.reset(seed);
        self.expert.reset(seed);
        Ok(obs)
    }

    fn trigger_flags(&mut self) -> Result<ExpertFlags> {
        let view = self
            .env
            .world_view()
            .ok_or_else(|| SimError::NoWorldView(self.env.spec().task.clone()))?;
        Ok(ExpertFlags::of_view(&view))
    }

    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        let mut view = self
            .env
            .world_view()
            .ok_or_else(|| SimError::NoWorldView(self.env.spec().task.clone()))?;
        if let Some(w) = window {
            offset_view(&mut view, w);
        }
        Ok((self.expert.act(&view), ExpertFlags::default()))
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        self.env.step(action)
    }
}

/// A [`ScriptedExpertEnv`] that owns its env and expert (what the collector's threads hold).
pub struct OwnedScriptedExpertEnv {
    /// The env.
    pub env: Box<dyn Env>,
    /// Its expert.
    pub expert: Box<dyn Expert>,
}

impl OwnedScriptedExpertEnv {
    fn borrowed(&mut self) -> ScriptedExpertEnv<'_> {
        ScriptedExpertEnv {
            env: self.env.as_mut(),
            expert: self.expert.as_mut(),
        }
    }
}

impl ExpertEnv for OwnedScriptedExpertEnv {
    fn spec(&self) -> &EnvSpec {
        self.env.spec()
    }

    fn reset(&mut self, seed: u64) -> Result<Observation> {
        self.borrowed().reset(seed)
    }

    fn trigger_flags(&mut self) -> Result<ExpertFlags> {
        self.borrowed().trigger_flags()
    }

    fn act(&mut self, window: Option<&PerturbWindow>) -> Result<(Vec<f32>, ExpertFlags)> {
        self.borrowed().act(window)
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        self.env.step(action)
    }
}

/// Run `expert` on the embedded `env` from `seed` until the episode ends, perturbing its view
/// per `cfg` ([`collect_episode_on`] on a [`ScriptedExpertEnv`]).
pub fn collect_episode(
    env: &mut dyn Env,
    expert: &mut dyn Expert,
    cfg: &PerturbConfig,
    seed: u64,
) -> Result<Episode> {
    collect_episode_on(&mut ScriptedExpertEnv { env, expert }, cfg, seed)
}

/// One expert episode from `seed` on any [`ExpertEnv`]: at step t the perturber opens the
/// window of t from the env's trigger flags, the expert acts through it (step labelled
/// `clean = 0` while one is open), failures come from the expert's flags and the step info.
pub fn collect_episode_on(
    env: &mut dyn ExpertEnv,
    cfg: &PerturbConfig,
    seed: u64,
) -> Result<Episode> {
    cfg.validate()?;
    let spec = env.spec().clone();
    let mut obs = env.reset(seed)?;
    let mut perturber = Perturber::new(cfg, seed);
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
    loop {
        let flags = env.trigger_flags()?;
        let window = perturber.window_at(ep.len, &flags);
        let (action, reported) = env.act(window.as_ref())?;
        if action.len() != spec.action_dim {
            return Err(SimError::External(format!(
                "the expert of {} returned {} action values, expected {}",
                spec.task,
                action.len(),
                spec.action_dim
            )));
        }
        if let Some(kind) = reported.failure {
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
        ep.failures
            .extend(r.info.failures.iter().map(|&f| (ep.len, f)));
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

/// Runs episode `i` (seed `seed`) on `env`; if it fails and rebuilding `env` can help, rebuilds
/// it and redoes the episode once (a second failure is the error, naming the episode).
pub fn collect_with_retry(
    env: &mut dyn ExpertEnv,
    cfg: &PerturbConfig,
    i: usize,
    seed: u64,
) -> Result<Episode> {
    match collect_episode_on(env, cfg, seed) {
        Ok(ep) => Ok(ep),
        Err(first) => {
            let what = env.describe();
            if !env.rebuild()? {
                return Err(first);
            }
            eprintln!("\nepisode {i} (seed {seed}) failed, rebuilt {what} and retrying: {first}");
            collect_episode_on(env, cfg, seed).map_err(|e| {
                SimError::External(format!(
                    "episode {i} (seed {seed}) failed twice (the collection resumes at it with --resume): {e}"
                ))
            })
        }
    }
}
