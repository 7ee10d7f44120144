//! `manifest.json`: what a dataset holds (spec, collection settings, shard list) and its
//! atomic rewrite; validated for self-consistency on load.

use crate::error::{io_err, pstr, ModelError, Result};
use crosta_core::EnvSpec;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// File name of the manifest inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";

/// Largest `manifest.json` read (a million shard entries are ~150 MB).
pub const MAX_MANIFEST_BYTES: u64 = 512 << 20;

/// Dataset format version written by this code; readers reject other versions.
pub const FORMAT_VERSION: u32 = 1;

/// One shard: a safetensors file holding episodes `first_episode..first_episode+episode_count`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ShardEntry {
    /// File name inside the dataset directory (no directories).
    pub file: String,
    /// Global index of the shard's first episode.
    pub first_episode: usize,
    /// Number of episodes in the shard.
    pub episode_count: usize,
    /// Total steps of the shard's episodes.
    pub step_count: usize,
}

/// The contents of `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// Format version ([`FORMAT_VERSION`]).
    pub format_version: u32,
    /// Task id (same as `spec.task`).
    pub task: String,
    /// Backend (same as `spec.backend`).
    pub backend: String,
    /// Control mode (same as `spec.control_mode`).
    pub control_mode: String,
    /// The full environment spec the episodes were recorded with.
    pub spec: EnvSpec,
    /// Collection settings (expert, perturbation schedule, seeds, …), free-form JSON.
    pub collection: serde_json::Value,
    /// Episodes per shard the writer was created with (the last shard may hold fewer).
    pub episodes_per_shard: usize,
    /// Episodes in all listed shards.
    pub episode_count: usize,
    /// Steps in all listed shards.
    pub step_count: usize,
    /// True once `DatasetWriter::finish` ran (false while a collection is in progress).
    pub finished: bool,
    /// The complete shards, in episode order.
    pub shards: Vec<ShardEntry>,
}

impl Manifest {
    /// An empty manifest for `spec`.
    pub fn new(
        spec: &EnvSpec,
        collection: serde_json::Value,
        episodes_per_shard: usize,
    ) -> Manifest {
        Manifest {
            format_version: FORMAT_VERSION,
            task: spec.task.clone(),
            backend: spec.backend.clone(),
            control_mode: spec.control_mode.clone(),
            spec: spec.clone(),
            collection,
            episodes_per_shard,
            episode_count: 0,
            step_count: 0,
            finished: false,
            shards: Vec::new(),
        }
    }

    /// The manifest path of dataset directory `dir`.
    pub fn path_in(dir: &Path) -> PathBuf {
        dir.join(MANIFEST_FILE)
    }

    /// Reads and validates `<dir>/manifest.json` (see [`Manifest::validate`]).
    pub fn load(dir: &Path) -> Result<Manifest> {
        let path = Manifest::path_in(dir);
        let size = std::fs::metadata(&path)
            .map_err(|e| io_err(&path, e))?
            .len();
        if size > MAX_MANIFEST_BYTES {
            return Err(ModelError::Manifest {
                path: pstr(&path),
                detail: format!(
                    "file is {size} bytes, above the limit of {MAX_MANIFEST_BYTES} bytes"
                ),
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
        let m: Manifest =
            crate::json_object::parse(&text).map_err(|detail| ModelError::Manifest {
                path: pstr(&path),
                detail,
            })?;
        m.validate(&path)?;
        Ok(m)
    }

    /// Checks internal consistency: version, spec fields, contiguous shard ranges, totals.
    pub fn validate(&self, path: &Path) -> Result<()> {
        let err = |detail: String| ModelError::Manifest {
            path: pstr(path),
            detail,
        };
        if self.format_version != FORMAT_VERSION {
            return Err(err(format!(
                "format_version {} is not supported (expected {FORMAT_VERSION})",
                self.format_version
            )));
        }
        for (field, top, inner) in [
            ("task", &self.task, &self.spec.task),
            ("backend", &self.backend, &self.spec.backend),
            ("control_mode", &self.control_mode, &self.spec.control_mode),
        ] {
            if top != inner {
                return Err(err(format!(
                    "{field} is '{top}' but spec.{field} is '{inner}'"
                )));
            }
        }
        if self.episodes_per_shard == 0 {
            return Err(err("episodes_per_shard is 0, expected >= 1".into()));
        }
        use crate::limits::{check, MAX_DATASET_STEPS, MAX_EPISODES, MAX_SHARDS};
        for (field, v, max) in [
            ("episodes_per_shard", self.episodes_per_shard, MAX_EPISODES),
            ("episode_count", self.episode_count, MAX_EPISODES),
            ("step_count", self.step_count, MAX_DATASET_STEPS),
            ("shards (entries)", self.shards.len(), MAX_SHARDS),
        ] {
            check(field, v, max).map_err(err)?;
        }
        crate::factory::validate_spec(&self.spec).map_err(|e| err(format!("spec: {e}")))?;
        let mut files = std::collections::HashSet::new();
        let (mut eps, mut steps) = (0usize, 0usize);
        for (k, s) in self.shards.iter().enumerate() {
            if s.file.is_empty() || s.file.contains(['/', '\\']) || s.file.starts_with('.') {
                return Err(err(format!(
                    "shard {k}: file '{}' is not a plain file name",
                    s.file
                )));
            }
            if !files.insert(s.file.as_str()) {
                return Err(err(format!("shard file '{}' is listed twice", s.file)));
            }
            if s.first_episode != eps {
                return Err(err(format!(
                    "shard {k} ({}): first_episode is {}, expected {eps} (shards must be contiguous)",
                    s.file, s.first_episode
                )));
            }
            if s.episode_count == 0 {
                return Err(err(format!("shard {k} ({}): holds no episodes", s.file)));
            }
            // Checked sums: the totals are compared below, but a hostile entry must not wrap.
            eps = eps.saturating_add(s.episode_count);
            steps = steps.saturating_add(s.step_count);
            if eps > MAX_EPISODES || steps > MAX_DATASET_STEPS {
                return Err(err(format!(
                    "shard {k} ({}): the shards up to here hold {eps} episodes / {steps} steps, above the limits {MAX_EPISODES} / {MAX_DATASET_STEPS} (crosta_models::limits)",
                    s.file
                )));
            }
        }
        if eps != self.episode_count {
            return Err(err(format!(
                "episode_count is {}, but the shards hold {eps} episodes",
                self.episode_count
            )));
        }
        if steps != self.step_count {
            return Err(err(format!(
                "step_count is {}, but the shards hold {steps} steps",
                self.step_count
            )));
        }
        Ok(())
    }

    /// Writes `<dir>/manifest.json` atomically (temp file, fsync, rename, fsync directory).
    pub fn save_atomic(&self, dir: &Path) -> Result<()> {
        let path = Manifest::path_in(dir);
        let mut text = serde_json::to_string_pretty(self).map_err(|e| ModelError::Manifest {
            path: pstr(&path),
            detail: format!("cannot encode: {e}"),
        })?;
        text.push('\n');
        crate::atomic_file::write_atomic(&path, text.as_bytes()).map_err(|e| io_err(&path, e))
    }
}
