//! The crash-safe dataset writer: buffers validated episodes into shards, writes each shard
//! atomically and then the manifest, and resumes an interrupted collection.

use super::manifest::{Manifest, ShardEntry, FORMAT_VERSION, MANIFEST_FILE};
use super::reader::Dataset;
use super::record::EpisodeRecord;
use super::{is_temp_name, meta_key, parse_shard_name, shard_file_name, tensor_name};
use crate::error::{io_err, pstr, ModelError, Result};
use crosta_core::io::{SafeWriter, TensorEntry};
use crosta_core::{EnvSpec, TensorU8};
use std::path::{Path, PathBuf};

/// Writes a dataset directory shard by shard.
///
/// Crash safety: a shard is written with `SafeWriter::write_atomic`, then the manifest is
/// rewritten atomically to list it. An interrupted collection therefore leaves a valid
/// manifest listing only complete shards (plus, at worst, a temp file or an unlisted shard,
/// both removed by [`DatasetWriter::resume`]). Episodes buffered for an unwritten shard are
/// lost on a crash or when the writer is dropped without [`DatasetWriter::finish`].
#[derive(Debug)]
pub struct DatasetWriter {
    dir: PathBuf,
    manifest: Manifest,
    pending: Vec<EpisodeRecord>,
}

impl DatasetWriter {
    /// Starts a new dataset in `dir` (created if needed; must not already hold a manifest)
    /// and writes an empty manifest right away.
    pub fn create(
        dir: impl AsRef<Path>,
        spec: &EnvSpec,
        collection: serde_json::Value,
        episodes_per_shard: usize,
    ) -> Result<DatasetWriter> {
        let dir = dir.as_ref().to_path_buf();
        if episodes_per_shard == 0 {
            return Err(ModelError::InvalidArgument {
                name: "episodes_per_shard".into(),
                detail: "expected >= 1, found 0".into(),
            });
        }
        std::fs::create_dir_all(&dir).map_err(|e| io_err(&dir, e))?;
        if Manifest::path_in(&dir).exists() {
            return Err(ModelError::AlreadyExists { path: pstr(&dir) });
        }
        let manifest = Manifest::new(spec, collection, episodes_per_shard);
        manifest.save_atomic(&dir)?;
        Ok(DatasetWriter {
            dir,
            manifest,
            pending: Vec::new(),
        })
    }

    /// Continues an interrupted (or finished) collection in `dir`: removes leftover temp
    /// files and shard files the manifest does not list, validates the listed shards, and
    /// appends after the last complete shard (see [`DatasetWriter::next_episode`]).
    pub fn resume(dir: impl AsRef<Path>) -> Result<DatasetWriter> {
        let dir = dir.as_ref().to_path_buf();
        let manifest = Manifest::load(&dir)?;
        let listed: Vec<&str> = manifest.shards.iter().map(|s| s.file.as_str()).collect();
        let entries = std::fs::read_dir(&dir).map_err(|e| io_err(&dir, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| io_err(&dir, e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            let stale = is_temp_name(&name)
                || (parse_shard_name(&name).is_some() && !listed.contains(&name.as_str()));
            if stale && entry.path().is_file() {
                std::fs::remove_file(entry.path()).map_err(|e| io_err(&entry.path(), e))?;
            }
        }
        // Validate what is kept (missing or corrupt listed shards are errors, not repaired).
        Dataset::open(&dir)?;
        let mut manifest = manifest;
        if manifest.finished {
            manifest.finished = false;
            manifest.save_atomic(&dir)?;
        }
        Ok(DatasetWriter {
            dir,
            manifest,
            pending: Vec::new(),
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The spec episodes are validated against.
    pub fn spec(&self) -> &EnvSpec {
        &self.manifest.spec
    }

    /// Episodes stored in complete shards (what survives a crash now).
    pub fn episodes_written(&self) -> usize {
        self.manifest.episode_count
    }

    /// Global index the next appended episode gets (written plus buffered episodes); after
    /// `resume` a collector continues its seed schedule from here.
    pub fn next_episode(&self) -> usize {
        self.manifest.episode_count + self.pending.len()
    }

    /// Validates `ep` against the spec and buffers it; writes a shard when one is full.
    pub fn append(&mut self, ep: EpisodeRecord) -> Result<()> {
        ep.validate(&self.manifest.spec, self.next_episode())?;
        self.pending.push(ep);
        if self.pending.len() >= self.manifest.episodes_per_shard {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes the buffered episodes as one shard, then the manifest. No-op when empty.
    /// On error the buffered episodes are kept, so the call can be retried.
    pub fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let first = self.manifest.episode_count;
        let count = self.pending.len();
        let file = shard_file_name(self.manifest.shards.len());
        let path = self.dir.join(&file);
        let spec_json =
            serde_json::to_string(&self.manifest.spec).map_err(|e| ModelError::Manifest {
                path: pstr(&self.dir.join(MANIFEST_FILE)),
                detail: format!("cannot encode spec: {e}"),
            })?;
        let cleans: Vec<TensorU8> = self
            .pending
            .iter()
            .map(|ep| TensorU8::from_vec(ep.clean.clone(), &[ep.clean.len()]))
            .collect();
        let mut w = SafeWriter::new()
            .meta("format_version", FORMAT_VERSION.to_string())
            .meta("first_episode", first.to_string())
            .meta("episode_count", count.to_string())
            .meta("spec", spec_json);
        let mut steps = 0;
        for (j, (ep, clean)) in self.pending.iter().zip(&cleans).enumerate() {
            let i = first + j;
            steps += ep.len();
            w.add(tensor_name(i, "proprio"), TensorEntry::F32(&ep.proprio));
            if let Some(x) = &ep.extero {
                w.add(tensor_name(i, "extero"), TensorEntry::F32(x));
            }
            for (cam, img) in &ep.rgb {
                w.add(tensor_name(i, &format!("rgb.{cam}")), TensorEntry::U8(img));
            }
            w.add(tensor_name(i, "action"), TensorEntry::F32(&ep.action));
            w.add(tensor_name(i, "clean"), TensorEntry::U8(clean));
            let meta = serde_json::to_string(&ep.meta).map_err(|e| ModelError::InvalidEpisode {
                episode: i,
                field: "meta".into(),
                expected: "JSON-encodable metadata".into(),
                found: e.to_string(),
            })?;
            w = w.meta(meta_key(i), meta);
        }
        w.write_atomic(&path)?;
        let mut next = self.manifest.clone();
        next.shards.push(ShardEntry {
            file,
            first_episode: first,
            episode_count: count,
            step_count: steps,
        });
        next.episode_count += count;
        next.step_count += steps;
        next.save_atomic(&self.dir)?;
        self.manifest = next;
        self.pending.clear();
        Ok(())
    }

    /// Writes any buffered episodes as a last (possibly short) shard, marks the manifest
    /// finished and returns it.
    pub fn finish(mut self) -> Result<Manifest> {
        self.flush()?;
        self.manifest.finished = true;
        self.manifest.save_atomic(&self.dir)?;
        Ok(self.manifest)
    }
}
