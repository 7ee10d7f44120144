//! `manifest.json`: what a dataset holds (spec, collection settings, shard list) and its
//! atomic rewrite; validated for self-consistency on load.

use crate::error::{io_err, pstr, ModelError, Result};
use crosta_core::EnvSpec;
use serde::{Deserialize, Serialize};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

/// File name of the manifest inside a dataset directory.
pub const MANIFEST_FILE: &str = "manifest.json";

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
        let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| ModelError::Manifest {
            path: pstr(&path),
            detail: e.to_string(),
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
        let (mut eps, mut steps) = (0usize, 0usize);
        for (k, s) in self.shards.iter().enumerate() {
            if s.file.is_empty() || s.file.contains(['/', '\\']) || s.file.starts_with('.') {
                return Err(err(format!(
                    "shard {k}: file '{}' is not a plain file name",
                    s.file
                )));
            }
            if self.shards[..k].iter().any(|o| o.file == s.file) {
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
            eps += s.episode_count;
            steps += s.step_count;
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
        static COUNTER: AtomicUsize = AtomicUsize::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let tmp = dir.join(format!("{MANIFEST_FILE}.tmp-{}-{n}", std::process::id()));
        let res = (|| -> std::io::Result<()> {
            let mut f = File::create(&tmp)?;
            f.write_all(text.as_bytes())?;
            f.sync_all()?;
            drop(f);
            std::fs::rename(&tmp, &path)
        })();
        if let Err(e) = res {
            let _ = std::fs::remove_file(&tmp);
            return Err(io_err(&path, e));
        }
        if let Ok(d) = File::open(dir) {
            let _ = d.sync_all();
        }
        Ok(())
    }
}
