//! `ManiSkillEnv`: one ManiSkill 3 env (physx_cpu, state_dict observations, optionally RGB
//! cameras) behind the `Env` trait; the GIL is held only inside Python calls, observations
//! cross in one copy (state as one float32 array, all cameras' images as one uint8 array).

use super::python::{bridge, py_error, with_python};
use super::venv::{venv_from_env, VenvInfo};
use crate::env::{Env, Observation, StepInfo, StepResult};
use crate::error::{Result, SimError};
use crosta_core::{CameraSpec, EnvSpec, TensorU8};
use pyo3::buffer::PyBuffer;
use pyo3::prelude::*;
use pyo3::types::PyBytes;
use std::sync::atomic::{AtomicUsize, Ordering};

/// The control mode the paper's tasks use.
pub const CONTROL_MODE: &str = "pd_joint_delta_pos";

/// Named slices of a flat vector: `(path in the state dict, length)`, in order.
pub type Layout = Vec<(String, usize)>;

/// A ManiSkill 3 environment embedded through pyo3 (see the module docs for the layouts).
pub struct ManiSkillEnv {
    venv: VenvInfo,
    env_id: String,
    max_steps_override: Option<usize>,
    /// Camera image side (cameras on) or None (state observations only).
    image_size: Option<usize>,
    bridge: Py<PyAny>,
    spec: EnvSpec,
    proprio_layout: Layout,
    extero_layout: Layout,
    done: bool,
    /// An error from an infallible `reset`, returned by the next `step`.
    pending: Option<String>,
    /// End the episode (and recreate the env) on a Python error instead of returning it.
    recover: bool,
}

/// The seed ManiSkill gets for our reset seed: ManiSkill seeds numpy's legacy RNG, which takes
/// 32-bit seeds only. Seeds below 2^31 (collections: `--seed S` + episode index) pass
/// unchanged, so they match ManiSkill's own seeds (trajectory files, its scripts); larger ones
/// (evaluation seeds start at 2^40) are hashed into [2^31, 2^32), so they stay distinct from
/// every collection seed.
pub fn maniskill_seed(seed: u64) -> u64 {
    const HALF: u64 = 1 << 31;
    if seed < HALF {
        seed
    } else {
        HALF + crate::rng::SplitMix64::new(seed).next_u64() % HALF
    }
}

/// Python errors survived by envs in recovery mode, process-wide.
static ERRORS_SURVIVED: AtomicUsize = AtomicUsize::new(0);

/// How many Python errors envs in recovery mode ([`ManiSkillEnv::set_recover`]) turned into
/// failed episodes in this process.
pub fn python_errors_survived() -> usize {
    ERRORS_SURVIVED.load(Ordering::Relaxed)
}

/// Counts one Python error (or dead worker) turned into a failed episode.
pub(super) fn count_survived() {
    ERRORS_SURVIVED.fetch_add(1, Ordering::Relaxed);
}

/// Everything the Python side reports about a freshly made env.
struct Made {
    bridge: Py<PyAny>,
    spec: EnvSpec,
    proprio_layout: Layout,
    extero_layout: Layout,
}

impl ManiSkillEnv {
    /// Creates ManiSkill env `env_id` (e.g. `StackCube-v1`) with the venv from the environment
    /// (`CROSTA_VENV`, else `$HOME/.cache/crosta/maniskill-venv`).
    pub fn new(env_id: &str, max_episode_steps: Option<usize>) -> Result<Self> {
        let venv = venv_from_env()?;
        Self::with_venv(venv, env_id, max_episode_steps)
    }

    /// Creates `env_id` using an already located venv.
    pub fn with_venv(
        venv: VenvInfo,
        env_id: &str,
        max_episode_steps: Option<usize>,
    ) -> Result<Self> {
        Self::with_options(venv, env_id, max_episode_steps, None)
    }

    /// Creates `env_id` with every camera of the task rendered at `image_size`² pixels
    /// (`rgb.<camera>` in observations, cameras in sorted name order, e.g. StackCube-v1:
    /// `base_camera`, `hand_camera`). On CPU this needs the runtime of
    /// `tools/setup-maniskill.sh --cpu-render` (see `render`: the process may re-execute itself).
    pub fn with_cameras(
        env_id: &str,
        max_episode_steps: Option<usize>,
        image_size: usize,
    ) -> Result<Self> {
        let venv = venv_from_env()?;
        Self::with_options(venv, env_id, max_episode_steps, Some(image_size))
    }

    /// Creates `env_id` using an already located venv, with cameras when `image_size` is given.
    pub fn with_options(
        venv: VenvInfo,
        env_id: &str,
        max_episode_steps: Option<usize>,
        image_size: Option<usize>,
    ) -> Result<Self> {
        if max_episode_steps == Some(0) {
            return Err(SimError::InvalidOption(
                "max_episode_steps must be positive".into(),
            ));
        }
        if let Some(px) = image_size {
            if !(16..=512).contains(&px) {
                return Err(SimError::InvalidOption(format!(
                    "ManiSkill camera image size must be 16..=512 pixels, got {px}"
                )));
            }
            super::render::ensure_camera_rendering(&venv.root)?;
        }
        let made = make(&venv, env_id, max_episode_steps, image_size)?;
        Ok(ManiSkillEnv {
            venv,
            env_id: env_id.to_string(),
            max_steps_override: max_episode_steps,
            image_size,
            bridge: made.bridge,
            spec: made.spec,
            proprio_layout: made.proprio_layout,
            extero_layout: made.extero_layout,
            done: true,
            pending: None,
            recover: false,
        })
    }

    /// Recovery mode (the registry's envs have it on): a Python exception in `step` (or in the
    /// `reset` before it) is printed to stderr with its traceback, counted
    /// ([`python_errors_survived`]), the Python env is recreated and the step returns a
    /// terminated, unsuccessful episode, so a rollout records the failure and continues.
    pub fn set_recover(&mut self, on: bool) {
        self.recover = on;
    }

    /// Rebuilds the Python env (after an exception left it in an unknown state); call `reset` next.
    pub fn recreate(&mut self) -> Result<()> {
        let made = make(
            &self.venv,
            &self.env_id,
            self.max_steps_override,
            self.image_size,
        )?;
        let old = std::mem::replace(&mut self.bridge, made.bridge);
        with_python(|py| {
            // Best effort: the old env may be what failed.
            let _ = old.bind(py).call_method0("close");
        });
        self.spec = made.spec;
        self.proprio_layout = made.proprio_layout;
        self.extero_layout = made.extero_layout;
        self.done = true;
        self.pending = None;
        Ok(())
    }

    /// The Python `Bridge` object (experts attach to its env).
    pub(crate) fn py_bridge(&self) -> &Py<PyAny> {
        &self.bridge
    }

    /// The venv this env was made from.
    pub(crate) fn venv(&self) -> &VenvInfo {
        &self.venv
    }

    /// The ManiSkill env id.
    pub fn env_id(&self) -> &str {
        &self.env_id
    }

    /// Proprio layout: each agent's `qpos`, agents in sorted uid order.
    pub fn proprio_layout(&self) -> &Layout {
        &self.proprio_layout
    }

    /// Extero layout: the `extra` state dict's leaves in sorted key order.
    pub fn extero_layout(&self) -> &Layout {
        &self.extero_layout
    }

    /// `reset` that reports Python errors instead of deferring them to the next `step`.
    pub fn try_reset(&mut self, seed: u64) -> Result<Observation> {
        self.pending = None;
        let seed = maniskill_seed(seed);
        let (flat, images) = with_python(|py| -> Result<_> {
            let out = self
                .bridge
                .bind(py)
                .call_method1("reset", (seed,))
                .map_err(|e| py_error(py, "ManiSkill reset", &e))?;
            let item = |i| {
                out.get_item(i)
                    .map_err(|e| py_error(py, "reading ManiSkill reset result", &e))
            };
            Ok((to_vec(py, &item(0)?)?, images_vec(py, &item(1)?)?))
        })?;
        let obs = self.split(flat, images)?;
        self.done = false;
        Ok(obs)
    }

    /// Steps with raw float32 bytes, no validation (tests inject malformed actions with it).
    #[cfg(test)]
    pub(crate) fn step_bytes(&mut self, bytes: &[u8]) -> Result<StepResult> {
        self.step_with(bytes.len(), |buf| buf.copy_from_slice(bytes))
    }

    /// Steps with an action of `len` bytes written by `fill` straight into a Python `bytes`.
    fn step_with(&mut self, len: usize, fill: impl FnOnce(&mut [u8])) -> Result<StepResult> {
        let (flat, images, reward, terminated, truncated, success, elapsed, holding) =
            with_python(|py| -> Result<_> {
                let action = PyBytes::new_with(py, len, |buf| {
                    fill(buf);
                    Ok(())
                })
                .map_err(|e| py_error(py, "allocating the action", &e))?;
                let out = self
                    .bridge
                    .bind(py)
                    .call_method1("step", (action,))
                    .map_err(|e| py_error(py, "ManiSkill step", &e))?;
                let parsed = (|| -> PyResult<_> {
                    let obs = out.get_item(0)?;
                    let images = out.get_item(7)?;
                    let rest: (f32, bool, bool, bool, usize, bool) = (
                        out.get_item(1)?.extract()?,
                        out.get_item(2)?.extract()?,
                        out.get_item(3)?.extract()?,
                        out.get_item(4)?.extract()?,
                        out.get_item(5)?.extract()?,
                        out.get_item(6)?.extract()?,
                    );
                    Ok((obs, images, rest))
                })()
                .map_err(|e| py_error(py, "reading ManiSkill step result", &e))?;
                let flat = to_vec(py, &parsed.0)?;
                let images = images_vec(py, &parsed.1)?;
                let (r, te, tr, s, el, h) = parsed.2;
                Ok((flat, images, r, te, tr, s, el, h))
            })?;
        let obs = self.split(flat, images)?;
        self.done = terminated || truncated;
        Ok(StepResult {
            obs,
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

    fn split(&self, flat: Vec<f32>, images: Vec<u8>) -> Result<Observation> {
        split_obs(&self.spec, flat, images)
    }

    fn zero_obs(&self) -> Observation {
        zero_obs(&self.spec)
    }
}

/// Splits `[proprio..., extero...]` by the spec's dimensions and the concatenated camera
/// images by the spec's cameras.
pub(super) fn split_obs(
    spec: &EnvSpec,
    mut flat: Vec<f32>,
    images: Vec<u8>,
) -> Result<Observation> {
    let (p, e) = (spec.proprio_dim, spec.extero_dim);
    if flat.len() != p + e {
        return Err(SimError::External(format!(
            "ManiSkill observation has {} values, expected {p} proprio + {e} extero",
            flat.len()
        )));
    }
    let cams = &spec.cameras;
    let want = image_bytes(spec);
    if images.len() != want {
        return Err(SimError::External(format!(
            "ManiSkill camera images have {} bytes, expected {want} for cameras {:?}",
            images.len(),
            cams.iter().map(|c| c.name.as_str()).collect::<Vec<_>>()
        )));
    }
    let mut rgb = Vec::with_capacity(cams.len());
    let mut at = 0;
    for c in cams {
        let n = c.height * c.width * 3;
        let img = TensorU8::new(images[at..at + n].to_vec(), &[c.height, c.width, 3])
            .map_err(|err| SimError::External(format!("camera {}: {err}", c.name)))?;
        rgb.push((c.name.clone(), img));
        at += n;
    }
    let extero = flat.split_off(p);
    Ok(Observation {
        proprio: flat,
        extero,
        rgb,
    })
}

/// Bytes of one observation's camera images (every camera, `[H, W, 3]` each).
pub(super) fn image_bytes(spec: &EnvSpec) -> usize {
    spec.cameras.iter().map(|c| c.height * c.width * 3).sum()
}

/// The all-zero observation (after a Python error), images included.
pub(super) fn zero_obs(spec: &EnvSpec) -> Observation {
    Observation {
        proprio: vec![0.0; spec.proprio_dim],
        extero: vec![0.0; spec.extero_dim],
        rgb: spec
            .cameras
            .iter()
            .map(|c| {
                (
                    c.name.clone(),
                    TensorU8::from_vec(vec![0; c.height * c.width * 3], &[c.height, c.width, 3]),
                )
            })
            .collect(),
    }
}

impl Env for ManiSkillEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Resets; a Python failure yields a zero observation and is returned by the next `step`.
    fn reset(&mut self, seed: u64) -> Observation {
        match self.try_reset(seed) {
            Ok(obs) => obs,
            Err(e) => {
                self.done = false;
                self.pending = Some(e.to_string());
                self.zero_obs()
            }
        }
    }

    fn step(&mut self, action: &[f32]) -> Result<StepResult> {
        let r = self.step_checked(action);
        match r {
            Err(SimError::External(msg)) if self.recover => {
                eprintln!(
                    "\nManiSkill {}: a Python error ended the episode (recreating the env): {msg}",
                    self.env_id
                );
                count_survived();
                self.recreate()?;
                Ok(StepResult {
                    obs: self.zero_obs(),
                    reward: 0.0,
                    terminated: true,
                    truncated: false,
                    success: false,
                    info: StepInfo::default(),
                })
            }
            r => r,
        }
    }
}

impl ManiSkillEnv {
    /// `step` without recovery: validation, then the Python call.
    fn step_checked(&mut self, action: &[f32]) -> Result<StepResult> {
        if let Some(msg) = self.pending.take() {
            return Err(SimError::External(format!("reset failed earlier: {msg}")));
        }
        let a_dim = self.spec.action_dim;
        if action.len() != a_dim {
            return Err(SimError::ActionLength {
                expected: a_dim,
                got: action.len(),
            });
        }
        if let Some(index) = action.iter().position(|v| !v.is_finite()) {
            return Err(SimError::NonFiniteAction { index });
        }
        if self.done {
            return Err(SimError::EpisodeOver);
        }
        self.step_with(std::mem::size_of_val(action), |buf| {
            for (chunk, v) in buf.chunks_exact_mut(4).zip(action) {
                chunk.copy_from_slice(&v.to_ne_bytes());
            }
        })
    }
}

impl Drop for ManiSkillEnv {
    fn drop(&mut self) {
        with_python(|py| {
            let _ = self.bridge.bind(py).call_method0("close");
        });
    }
}

/// Copies a contiguous float32 numpy array into a `Vec` (the one copy).
pub(super) fn to_vec(py: Python<'_>, obj: &Bound<'_, PyAny>) -> Result<Vec<f32>> {
    PyBuffer::<f32>::get(obj)
        .and_then(|b| b.to_vec(py))
        .map_err(|e| py_error(py, "reading a ManiSkill observation buffer", &e))
}

/// Copies the cameras' uint8 images array (or `None`: no cameras) into a `Vec`.
fn images_vec(py: Python<'_>, obj: &Bound<'_, PyAny>) -> Result<Vec<u8>> {
    if obj.is_none() {
        return Ok(vec![]);
    }
    PyBuffer::<u8>::get(obj)
        .and_then(|b| b.to_vec(py))
        .map_err(|e| py_error(py, "reading ManiSkill camera images", &e))
}

/// Builds the Python env and reads its spec and layouts.
fn make(
    venv: &VenvInfo,
    env_id: &str,
    max_episode_steps: Option<usize>,
    image_size: Option<usize>,
) -> Result<Made> {
    with_python(|py| -> Result<Made> {
        let module = bridge(py, venv)?;
        let ctx = format!("creating ManiSkill env `{env_id}`");
        let b = module
            .getattr("Bridge")
            .and_then(|cls| cls.call1((env_id, CONTROL_MODE, max_episode_steps, image_size)))
            .map_err(|e| py_error(py, &ctx, &e))?;
        type Read = (
            f32,
            usize,
            usize,
            Layout,
            Layout,
            Vec<(String, usize, usize)>,
        );
        let read = || -> PyResult<Read> {
            Ok((
                b.getattr("control_hz")?.extract()?,
                b.getattr("max_episode_steps")?.extract()?,
                b.getattr("action_dim")?.extract()?,
                b.getattr("proprio_layout")?.extract()?,
                b.getattr("extero_layout")?.extract()?,
                b.getattr("cameras")?.extract()?,
            ))
        };
        let (control_hz, max_steps, action_dim, proprio_layout, extero_layout, cameras) =
            read().map_err(|e| py_error(py, &ctx, &e))?;
        let spec = build_spec(
            env_id,
            image_size,
            (control_hz, max_steps, action_dim),
            &proprio_layout,
            &extero_layout,
            cameras,
        )?;
        Ok(Made {
            bridge: b.unbind(),
            spec,
            proprio_layout,
            extero_layout,
        })
    })
}

/// The spec of ManiSkill env `env_id` from what its Python side reports: `(control_hz,
/// max_episode_steps, action_dim)`, the layouts and the cameras as (name, height, width).
pub(super) fn build_spec(
    env_id: &str,
    image_size: Option<usize>,
    (control_hz, max_steps, action_dim): (f32, usize, usize),
    proprio_layout: &Layout,
    extero_layout: &Layout,
    cameras: Vec<(String, usize, usize)>,
) -> Result<EnvSpec> {
    if image_size.is_some() && cameras.is_empty() {
        return Err(SimError::InvalidOption(format!(
            "ManiSkill env `{env_id}` has no cameras (sensor_data is empty)"
        )));
    }
    Ok(EnvSpec {
        task: format!("maniskill:{env_id}"),
        backend: "maniskill".into(),
        control_mode: CONTROL_MODE.into(),
        proprio_dim: proprio_layout.iter().map(|(_, n)| n).sum(),
        extero_dim: extero_layout.iter().map(|(_, n)| n).sum(),
        cameras: cameras
            .into_iter()
            .map(|(name, height, width)| CameraSpec {
                name,
                height,
                width,
            })
            .collect(),
        action_dim,
        control_hz,
        max_episode_steps: max_steps,
    })
}
