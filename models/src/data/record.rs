//! One episode as collectors hand it to the writer (and as the reader returns it), plus its
//! metadata, and the validation of both against an [`EnvSpec`].

use crate::error::{ModelError, Result};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Per-episode metadata, stored as JSON in the shard's safetensors metadata.
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Environment seed of the episode.
    pub seed: u64,
    /// Whether the expert solved the task.
    pub success: bool,
    /// Perturbation windows `(start_step, len)`: steps during which the expert's view was
    /// perturbed (their `clean` flags are normally 0).
    pub perturbations: Vec<(usize, usize)>,
    /// Which expert produced the episode (free-form id).
    pub expert_id: String,
    /// Whether the expert recovered from a perturbation-induced failure.
    pub had_recovery: bool,
}

impl EpisodeMeta {
    /// Number of distinct steps in `0..len` covered by any perturbation window.
    pub fn perturbed_steps(&self, len: usize) -> usize {
        let mut hit = vec![false; len];
        for &(s, n) in &self.perturbations {
            for h in hit.iter_mut().take(s.saturating_add(n).min(len)).skip(s) {
                *h = true;
            }
        }
        hit.iter().filter(|&&h| h).count()
    }
}

/// One whole episode of T steps.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeRecord {
    /// Proprioception `[T, P]`.
    pub proprio: Tensor,
    /// Exteroceptive state `[T, E]`; `Some` exactly when the spec's `extero_dim > 0`.
    pub extero: Option<Tensor>,
    /// Images per camera name, `[T, H, W, 3]`; exactly the spec's cameras.
    pub rgb: BTreeMap<String, TensorU8>,
    /// Actions `[T, A]`.
    pub action: Tensor,
    /// Loss flags per step, 1 = clean (use in the loss), 0 = perturbed.
    pub clean: Vec<u8>,
    /// Episode metadata.
    pub meta: EpisodeMeta,
}

/// An episode read back from a dataset (same layout as the record that was written).
pub type Episode = EpisodeRecord;

fn bad(
    episode: usize,
    field: &str,
    expected: impl Into<String>,
    found: impl Into<String>,
) -> ModelError {
    ModelError::InvalidEpisode {
        episode,
        field: field.to_string(),
        expected: expected.into(),
        found: found.into(),
    }
}

fn check_shape(episode: usize, field: &str, expected: &[usize], found: &[usize]) -> Result<()> {
    if expected != found {
        return Err(bad(
            episode,
            field,
            format!("shape {expected:?}"),
            format!("shape {found:?}"),
        ));
    }
    Ok(())
}

fn check_finite(episode: usize, field: &str, t: &Tensor) -> Result<()> {
    let cols = t.shape().get(1).copied().unwrap_or(1).max(1);
    if let Some(i) = t.data().iter().position(|x| !x.is_finite()) {
        return Err(bad(
            episode,
            field,
            "finite values",
            format!("{} at step {}, column {}", t.data()[i], i / cols, i % cols),
        ));
    }
    Ok(())
}

impl EpisodeRecord {
    /// Number of steps T (rows of `proprio`).
    pub fn len(&self) -> usize {
        self.proprio.shape().first().copied().unwrap_or(0)
    }

    /// True when the episode has no steps.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks every field against `spec` (shapes, cameras, finite values, 0/1 clean flags,
    /// perturbation windows inside the episode); `episode` is the global index for messages.
    pub fn validate(&self, spec: &EnvSpec, episode: usize) -> Result<()> {
        let ps = self.proprio.shape();
        if ps.len() != 2 || ps[0] == 0 {
            return Err(bad(
                episode,
                "proprio",
                format!("shape [T, {}] with T >= 1", spec.proprio_dim),
                format!("shape {ps:?}"),
            ));
        }
        let t = ps[0];
        check_shape(episode, "proprio", &[t, spec.proprio_dim], ps)?;
        check_finite(episode, "proprio", &self.proprio)?;
        match (&self.extero, spec.extero_dim) {
            (None, 0) => {}
            (Some(x), 0) => {
                return Err(bad(
                    episode,
                    "extero",
                    "none (the spec has extero_dim 0)",
                    format!("shape {:?}", x.shape()),
                ))
            }
            (None, e) => return Err(bad(episode, "extero", format!("shape [{t}, {e}]"), "none")),
            (Some(x), e) => {
                check_shape(episode, "extero", &[t, e], x.shape())?;
                check_finite(episode, "extero", x)?;
            }
        }
        for cam in &spec.cameras {
            let field = format!("rgb.{}", cam.name);
            let want = [t, cam.height, cam.width, 3];
            match self.rgb.get(&cam.name) {
                None => return Err(bad(episode, &field, format!("shape {want:?}"), "none")),
                Some(img) => check_shape(episode, &field, &want, img.shape())?,
            }
        }
        for name in self.rgb.keys() {
            if !spec.cameras.iter().any(|c| &c.name == name) {
                let known: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
                return Err(bad(
                    episode,
                    &format!("rgb.{name}"),
                    format!("one of the spec's cameras {known:?}"),
                    format!("unknown camera '{name}'"),
                ));
            }
        }
        check_shape(
            episode,
            "action",
            &[t, spec.action_dim],
            self.action.shape(),
        )?;
        check_finite(episode, "action", &self.action)?;
        if self.clean.len() != t {
            return Err(bad(
                episode,
                "clean",
                format!("{t} flags"),
                format!("{} flags", self.clean.len()),
            ));
        }
        if let Some(i) = self.clean.iter().position(|&c| c > 1) {
            return Err(bad(
                episode,
                "clean",
                "flags 0 or 1",
                format!("{} at step {i}", self.clean[i]),
            ));
        }
        for &(s, n) in &self.meta.perturbations {
            if n == 0 || s.checked_add(n).is_none_or(|end| end > t) {
                return Err(bad(
                    episode,
                    "meta.perturbations",
                    format!("windows (start, len) with len >= 1 inside 0..{t}"),
                    format!("({s}, {n})"),
                ));
            }
        }
        Ok(())
    }
}
