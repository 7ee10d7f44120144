//! The dataset reader: opens a directory, validates the manifest against every shard
//! (memory-mapped), and hands out episodes, metadata and zero-copy image bytes.

use super::manifest::{Manifest, FORMAT_VERSION};
use super::record::{Episode, EpisodeMeta};
use super::{meta_key, tensor_name};
use crate::error::{pstr, ModelError, Result};
use crosta_core::io::SafeFile;
use crosta_core::EnvSpec;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Where one episode lives.
#[derive(Debug)]
struct EpisodeLoc {
    shard: usize,
    len: usize,
    meta: EpisodeMeta,
}

/// An opened, validated dataset. Shards stay memory-mapped; `Dataset` is `Send + Sync`.
#[derive(Debug)]
pub struct Dataset {
    dir: PathBuf,
    manifest: Manifest,
    shards: Vec<SafeFile>,
    episodes: Vec<EpisodeLoc>,
}

/// The tensors of one episode as (field, dtype, shape) for a spec and length `t`.
fn expected_fields(spec: &EnvSpec, t: usize) -> Vec<(String, &'static str, Vec<usize>)> {
    let mut v = vec![("proprio".to_string(), "F32", vec![t, spec.proprio_dim])];
    if spec.extero_dim > 0 {
        v.push(("extero".to_string(), "F32", vec![t, spec.extero_dim]));
    }
    for c in &spec.cameras {
        v.push((
            format!("rgb.{}", c.name),
            "U8",
            vec![t, c.height, c.width, 3],
        ));
    }
    v.push(("action".to_string(), "F32", vec![t, spec.action_dim]));
    v.push(("clean".to_string(), "U8", vec![t]));
    v
}

fn shard_mismatch(path: &Path, detail: String) -> ModelError {
    ModelError::ShardMismatch {
        path: pstr(path),
        detail,
    }
}

/// The shard's metadata entry `key`, required.
fn meta_entry<'m>(path: &Path, meta: &'m BTreeMap<String, String>, key: &str) -> Result<&'m str> {
    meta.get(key)
        .map(String::as_str)
        .ok_or_else(|| shard_mismatch(path, format!("metadata entry '{key}' is missing")))
}

fn meta_usize(path: &Path, meta: &BTreeMap<String, String>, key: &str) -> Result<usize> {
    let v = meta_entry(path, meta, key)?;
    v.parse().map_err(|_| {
        shard_mismatch(
            path,
            format!("metadata entry '{key}' is '{v}', expected an integer"),
        )
    })
}

/// Checks one tensor's presence, dtype and shape.
fn check_tensor(file: &SafeFile, name: &str, dtype: &str, shape: &[usize]) -> Result<()> {
    let path = pstr(file.path());
    if !file.contains(name) {
        return Err(ModelError::MissingTensor {
            path,
            name: name.to_string(),
        });
    }
    let found = file.dtype(name)?;
    if found != dtype {
        return Err(ModelError::TensorDtype {
            path,
            name: name.to_string(),
            expected: dtype.to_string(),
            found,
        });
    }
    let found = file.shape(name)?;
    if found != shape {
        return Err(ModelError::TensorShape {
            path,
            name: name.to_string(),
            expected: shape.to_vec(),
            found,
        });
    }
    Ok(())
}

impl Dataset {
    /// Opens `dir` and validates everything except the f32 payloads: manifest consistency,
    /// every listed shard present and well-formed, its spec and episode range equal to the
    /// manifest's, every tensor's dtype and shape, clean flags 0/1, per-episode metadata.
    pub fn open(dir: impl AsRef<Path>) -> Result<Dataset> {
        let dir = dir.as_ref().to_path_buf();
        let manifest = Manifest::load(&dir)?;
        let mpath = pstr(&Manifest::path_in(&dir));
        let spec = &manifest.spec;
        // Grown as shards validate: no capacity from the manifest's (untrusted) counts.
        let mut shards = Vec::new();
        let mut episodes = Vec::new();
        for (k, entry) in manifest.shards.iter().enumerate() {
            let path = dir.join(&entry.file);
            if !path.is_file() {
                return Err(ModelError::MissingShard {
                    path: pstr(&path),
                    manifest: mpath.clone(),
                });
            }
            let file = SafeFile::open(&path)?;
            let meta = file.metadata();
            let version = meta_usize(&path, &meta, "format_version")?;
            if version != FORMAT_VERSION as usize {
                return Err(shard_mismatch(
                    &path,
                    format!("format_version is {version}, expected {FORMAT_VERSION}"),
                ));
            }
            let shard_spec: EnvSpec = serde_json::from_str(meta_entry(&path, &meta, "spec")?)
                .map_err(|e| shard_mismatch(&path, format!("metadata entry 'spec': {e}")))?;
            let diff = spec.incompatibilities(&shard_spec);
            if !diff.is_empty() {
                return Err(ModelError::SpecMismatch {
                    context: format!("{} vs {mpath}", pstr(&path)),
                    differences: diff,
                });
            }
            let first = meta_usize(&path, &meta, "first_episode")?;
            let count = meta_usize(&path, &meta, "episode_count")?;
            if first != entry.first_episode || count != entry.episode_count {
                return Err(shard_mismatch(
                    &path,
                    format!(
                        "holds episodes {first}..{}, but {mpath} lists {}..{} for it",
                        first.saturating_add(count),
                        entry.first_episode,
                        entry.first_episode.saturating_add(entry.episode_count)
                    ),
                ));
            }
            let mut expected_names = BTreeSet::new();
            let mut steps = 0usize;
            for ep in first..first + count {
                let pname = tensor_name(ep, "proprio");
                if !file.contains(&pname) {
                    return Err(ModelError::MissingTensor {
                        path: pstr(&path),
                        name: pname,
                    });
                }
                let t = file.shape(&pname)?.first().copied().unwrap_or(0);
                for (field, dtype, shape) in expected_fields(spec, t) {
                    let name = tensor_name(ep, &field);
                    check_tensor(&file, &name, dtype, &shape)?;
                    expected_names.insert(name);
                }
                let cname = tensor_name(ep, "clean");
                let (flags, _) = file.u8_view(&cname)?;
                if let Some(i) = flags.iter().position(|&c| c > 1) {
                    return Err(shard_mismatch(
                        &path,
                        format!(
                            "tensor '{cname}': step {i} has flag {}, expected 0 or 1",
                            flags[i]
                        ),
                    ));
                }
                let key = meta_key(ep);
                let ep_meta: EpisodeMeta = serde_json::from_str(meta_entry(&path, &meta, &key)?)
                    .map_err(|e| shard_mismatch(&path, format!("metadata entry '{key}': {e}")))?;
                if t == 0 {
                    return Err(shard_mismatch(&path, format!("episode {ep} has no steps")));
                }
                steps += t;
                episodes.push(EpisodeLoc {
                    shard: k,
                    len: t,
                    meta: ep_meta,
                });
            }
            if let Some(extra) = file
                .names()
                .into_iter()
                .find(|n| !expected_names.contains(n))
            {
                return Err(shard_mismatch(
                    &path,
                    format!(
                        "unexpected tensor '{extra}' (not part of episodes {first}..{})",
                        first + count
                    ),
                ));
            }
            if steps != entry.step_count {
                return Err(shard_mismatch(
                    &path,
                    format!(
                        "holds {steps} steps, but {mpath} lists {}",
                        entry.step_count
                    ),
                ));
            }
            shards.push(file);
        }
        Ok(Dataset {
            dir,
            manifest,
            shards,
            episodes,
        })
    }

    /// The dataset directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The parsed manifest.
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The environment spec the data was recorded with.
    pub fn spec(&self) -> &EnvSpec {
        &self.manifest.spec
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.episodes.len()
    }

    /// True when the dataset holds no episodes.
    pub fn is_empty(&self) -> bool {
        self.episodes.is_empty()
    }

    /// Total steps over all episodes.
    pub fn total_steps(&self) -> usize {
        self.manifest.step_count
    }

    /// Lengths of all episodes, in order.
    pub fn episode_lens(&self) -> Vec<usize> {
        self.episodes.iter().map(|e| e.len).collect()
    }

    fn loc(&self, i: usize) -> Result<&EpisodeLoc> {
        self.episodes.get(i).ok_or_else(|| ModelError::OutOfRange {
            what: format!("episode of dataset {}", pstr(&self.dir)),
            index: i,
            len: self.episodes.len(),
        })
    }

    /// Number of steps of episode `i`.
    pub fn episode_len(&self, i: usize) -> Result<usize> {
        Ok(self.loc(i)?.len)
    }

    /// Metadata of episode `i`.
    pub fn episode_meta(&self, i: usize) -> Result<&EpisodeMeta> {
        Ok(&self.loc(i)?.meta)
    }

    /// Episode `i`, copied out of the mapped shard.
    pub fn episode(&self, i: usize) -> Result<Episode> {
        let loc = self.loc(i)?;
        let file = &self.shards[loc.shard];
        let spec = self.spec();
        let extero = if spec.extero_dim > 0 {
            Some(file.f32(&tensor_name(i, "extero"))?)
        } else {
            None
        };
        let mut rgb = BTreeMap::new();
        for c in &spec.cameras {
            rgb.insert(
                c.name.clone(),
                file.u8(&tensor_name(i, &format!("rgb.{}", c.name)))?,
            );
        }
        Ok(Episode {
            proprio: file.f32(&tensor_name(i, "proprio"))?,
            extero,
            rgb,
            action: file.f32(&tensor_name(i, "action"))?,
            clean: file.u8(&tensor_name(i, "clean"))?.into_data(),
            meta: loc.meta.clone(),
        })
    }

    /// Checks that the f32 payloads of episode `i` (`ep`, as read by [`Dataset::episode`])
    /// are finite; the error names the shard file, the tensor and the step.
    pub fn check_finite(&self, i: usize, ep: &Episode) -> Result<()> {
        let loc = self.loc(i)?;
        let fields = [
            ("proprio", Some(&ep.proprio)),
            ("extero", ep.extero.as_ref()),
            ("action", Some(&ep.action)),
        ];
        for (field, t) in fields {
            let Some(t) = t else { continue };
            if let Some(k) = t.data().iter().position(|x| !x.is_finite()) {
                let width = t.shape().get(1).copied().unwrap_or(1).max(1);
                return Err(shard_mismatch(
                    self.shards[loc.shard].path(),
                    format!(
                        "tensor '{}' holds {} at step {} (dataset {}): datasets must hold finite numbers",
                        tensor_name(i, field),
                        t.data()[k],
                        k / width,
                        pstr(&self.dir)
                    ),
                ));
            }
        }
        Ok(())
    }

    /// Reads every episode and checks its f32 payloads ([`Dataset::check_finite`]).
    pub fn check_all_finite(&self) -> Result<()> {
        for i in 0..self.len() {
            self.check_finite(i, &self.episode(i)?)?;
        }
        Ok(())
    }

    /// The `[T, H, W, 3]` bytes of camera `camera` of episode `i`, borrowed from the map.
    pub fn rgb_bytes(&self, i: usize, camera: &str) -> Result<&[u8]> {
        let loc = self.loc(i)?;
        Ok(self.shards[loc.shard]
            .u8_view(&tensor_name(i, &format!("rgb.{camera}")))?
            .0)
    }

    /// The clean flags of episode `i`, borrowed from the map.
    pub fn clean_flags(&self, i: usize) -> Result<&[u8]> {
        let loc = self.loc(i)?;
        Ok(self.shards[loc.shard].u8_view(&tensor_name(i, "clean"))?.0)
    }

    /// Ok when data of this dataset can be used with `spec`; otherwise lists every difference.
    pub fn check_compatible(&self, spec: &EnvSpec) -> Result<()> {
        let differences = self.spec().incompatibilities(spec);
        if differences.is_empty() {
            Ok(())
        } else {
            Err(ModelError::SpecMismatch {
                context: format!("dataset {} (first) vs given spec (second)", pstr(&self.dir)),
                differences,
            })
        }
    }
}
