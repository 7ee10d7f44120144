//! Importing ManiSkill's own trajectory files (`FILE.h5` + `FILE.json`, as written by its
//! `RecordEpisode` wrapper, the motion-planning scripts and `replay_trajectory`) into our
//! dataset format.
//!
//! Observations are not read from the file (its obs_mode may be anything, or "none"): each
//! episode is reset with its recorded seed and the env is set to every recorded env state, and
//! our bridge observes it, so proprio / extero follow the layouts of `ManiSkillEnv` exactly.
//! Actions must be `pd_joint_delta_pos` (convert other files first with
//! `python -m mani_skill.trajectory.replay_trajectory --traj-path FILE.h5 -c pd_joint_delta_pos
//! -o state --sim-backend physx_cpu --save-traj`). All steps are clean (no perturbation).

use super::env::{to_vec, ManiSkillEnv, CONTROL_MODE};
use super::python::{bridge, py_error, with_python};
use super::venv::venv_from_env;
use crate::env::Env;
use crate::error::{Result, SimError};
use crate::policy_runner::BridgeResult;
use crosta_core::Tensor;
use crosta_models::data::{Dataset, DatasetStats, DatasetWriter, EpisodeMeta, EpisodeRecord};
use pyo3::prelude::*;
use std::path::Path;

/// What the JSON sidecar says about a trajectory file.
#[derive(Clone, Debug, PartialEq)]
pub struct H5Info {
    /// ManiSkill env id.
    pub env_id: String,
    /// Control mode of the recorded actions.
    pub control_mode: String,
    /// Step limit the file was recorded with (0 if not recorded).
    pub max_episode_steps: usize,
    /// Number of episodes.
    pub episodes: usize,
}

/// Reads `file`'s JSON sidecar.
pub fn h5_info(file: &Path) -> Result<H5Info> {
    let venv = venv_from_env()?;
    let path = file.display().to_string();
    with_python(|py| {
        let m = bridge(py, &venv)?;
        let ctx = format!("reading {path}");
        let (env_id, control_mode, max_episode_steps, episodes): (String, String, usize, usize) = m
            .call_method1("h5_info", (path.clone(),))
            .and_then(|v| v.extract())
            .map_err(|e| py_error(py, &ctx, &e))?;
        Ok(H5Info {
            env_id,
            control_mode,
            max_episode_steps,
            episodes,
        })
    })
}

/// Converts the trajectory file `file` into a new dataset at `out_dir`; returns its stats.
pub fn import_h5(
    file: &Path,
    out_dir: &Path,
    episodes_per_shard: usize,
) -> BridgeResult<DatasetStats> {
    if !file.is_file() {
        return Err(SimError::InvalidOption(format!("{}: no such file", file.display())).into());
    }
    let info = h5_info(file)?;
    if info.control_mode != CONTROL_MODE {
        return Err(SimError::InvalidOption(format!(
            "{} holds {} actions, expected {CONTROL_MODE}; convert it first with `python -m \
             mani_skill.trajectory.replay_trajectory --traj-path {} -c {CONTROL_MODE} -o state \
             --sim-backend physx_cpu --save-traj`",
            file.display(),
            info.control_mode,
            file.display()
        ))
        .into());
    }
    let max_steps = (info.max_episode_steps > 0).then_some(info.max_episode_steps);
    let env = ManiSkillEnv::new(&info.env_id, max_steps)?;
    let spec = env.spec().clone();
    let settings = serde_json::json!({
        "env": spec.task,
        "expert": "maniskill-h5",
        "source": file.display().to_string(),
    });
    let mut writer = DatasetWriter::create(out_dir, &spec, settings, episodes_per_shard.max(1))?;
    let (p, e) = (spec.proprio_dim, spec.extero_dim);
    let path = file.display().to_string();
    for i in 0..info.episodes {
        let (seed, success, obs, actions) = with_python(|py| -> Result<_> {
            let m = bridge(py, env.venv())?;
            let ctx = format!("importing episode {i} of {path}");
            let out = m
                .call_method1(
                    "import_episode",
                    (env.py_bridge().bind(py), path.clone(), i),
                )
                .map_err(|err| py_error(py, &ctx, &err))?;
            let head: (u64, bool) = (|| {
                Ok::<_, pyo3::PyErr>((out.get_item(0)?.extract()?, out.get_item(1)?.extract()?))
            })()
            .map_err(|err| py_error(py, &ctx, &err))?;
            let obs = to_vec(
                py,
                &out.get_item(2).map_err(|err| py_error(py, &ctx, &err))?,
            )?;
            let act = to_vec(
                py,
                &out.get_item(3).map_err(|err| py_error(py, &ctx, &err))?,
            )?;
            Ok((head.0, head.1, obs, act))
        })?;
        let a = spec.action_dim;
        let t = actions.len() / a;
        if t == 0 || obs.len() != t * (p + e) {
            return Err(SimError::External(format!(
                "{path} episode {i}: {} observation values for {t} steps, expected {} per step",
                obs.len(),
                p + e
            ))
            .into());
        }
        let (mut proprio, mut extero) = (Vec::with_capacity(t * p), Vec::with_capacity(t * e));
        for row in obs.chunks_exact(p + e) {
            proprio.extend_from_slice(&row[..p]);
            extero.extend_from_slice(&row[p..]);
        }
        writer.append(EpisodeRecord {
            proprio: Tensor::from_vec(proprio, &[t, p]),
            extero: (e > 0).then(|| Tensor::from_vec(extero, &[t, e])),
            rgb: Default::default(),
            action: Tensor::from_vec(actions, &[t, a]),
            clean: vec![1; t],
            meta: EpisodeMeta {
                seed,
                success,
                perturbations: vec![],
                expert_id: "maniskill-h5".into(),
                had_recovery: false,
            },
        })?;
    }
    writer.finish()?;
    Ok(DatasetStats::of(&Dataset::open(out_dir)?))
}
