//! Demonstration collection: run an expert (with perturbed views) on an environment and record
//! a plain `Episode` — observations, actions, per-step clean labels, windows and failures.

use crate::env::{Env, FailureKind, Frames};
use crate::error::{Result, SimError};
use crate::expert::Expert;
use crate::perturb::{PerturbConfig, PerturbWindow, Perturber};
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

/// Run `expert` on `env` from `seed` until the episode ends, perturbing its view per `cfg`.
pub fn collect_episode(
    env: &mut dyn Env,
    expert: &mut dyn Expert,
    cfg: &PerturbConfig,
    seed: u64,
) -> Result<Episode> {
    cfg.validate()?;
    let spec = env.spec().clone();
    let mut obs = env.reset(seed);
    expert.reset(seed);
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
        let mut view = env
            .world_view()
            .ok_or_else(|| SimError::NoWorldView(spec.task.clone()))?;
        let perturbed = perturber.apply(&mut view);
        let action = expert.act(&view);
        ep.proprio.extend_from_slice(&obs.proprio);
        ep.extero.extend_from_slice(&obs.extero);
        for (frames, (_, img)) in ep.rgb.iter_mut().zip(obs.rgb.iter()) {
            frames.data.extend_from_slice(img.data());
        }
        ep.actions.extend_from_slice(&action);
        ep.clean.push(!perturbed);
        let r = env.step(&action)?;
        for f in &r.info.failures {
            ep.failures.push((ep.len, *f));
        }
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
