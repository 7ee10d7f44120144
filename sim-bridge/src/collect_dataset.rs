//! Expert demonstrations straight into a `crosta_models` dataset directory: episode i is
//! collected from env seed `seed + i`, converted to an `EpisodeRecord` and appended in order.
//!
//! One collector for every simulator (`registry::Simulator::expert_envs` makes its expert
//! envs): collection runs on `threads` worker threads, each driving its own expert env (on
//! ManiSkill, an env in a worker process; `threads = 0` there: one env in this process);
//! results are reordered so the dataset is identical for any thread count. Resumable: with `resume` set,
//! an interrupted run in `out_dir` continues at `DatasetWriter::next_episode` (only episodes of
//! complete shards survive an interruption), after checking the collection settings match.

use crate::collect::{collect_with_retry, Episode, ExpertEnv};
use crate::perturb::PerturbConfig;
use crate::policy_runner::{BridgeError, BridgeResult};
use crate::registry::simulator_of;
use crate::tasks::TaskKind;
use crosta_core::{Tensor, TensorU8};
use crosta_models::data::{
    Dataset, DatasetStats, DatasetWriter, EpisodeMeta, EpisodeRecord, Manifest,
};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::{mpsc, Mutex};

/// Collection settings.
#[derive(Clone, Debug, PartialEq)]
pub struct CollectOptions {
    /// Total episodes the dataset should hold.
    pub episodes: usize,
    /// Base seed: episode i uses env (and expert, perturbation) seed `seed + i`.
    pub seed: u64,
    /// Perturbation of the expert's view.
    pub perturb: PerturbConfig,
    /// Record camera images.
    pub camera: bool,
    /// Square image side (pixels).
    pub image_size: usize,
    /// Episodes per shard file.
    pub episodes_per_shard: usize,
    /// Continue an existing (interrupted or finished) collection in the directory.
    pub resume: bool,
    /// Worker threads (1 = collect on the calling thread).
    pub threads: usize,
    /// Override of the task's step limit (ManiSkill tasks default to a longer limit than the
    /// registered one, see `crate::maniskill::collect`; embedded tasks use it as given).
    pub max_episode_steps: Option<usize>,
}

impl Default for CollectOptions {
    fn default() -> Self {
        CollectOptions {
            episodes: 100,
            seed: 0,
            perturb: PerturbConfig::default(),
            camera: false,
            image_size: 64,
            episodes_per_shard: 50,
            resume: false,
            threads: 2,
            max_episode_steps: None,
        }
    }
}

/// Id of the scripted expert of a task (stored in every episode's metadata).
pub fn expert_id(kind: TaskKind) -> &'static str {
    match kind {
        TaskKind::Peg => "scripted-peg-v1",
        TaskKind::Recall => "scripted-recall-v1",
    }
}

/// The manifest's `collection` object for these settings (everything that determines the
/// episodes; the episode count is not part of it, so a resumed run may extend a dataset).
pub fn collection_settings(env_id: &str, expert: &str, o: &CollectOptions) -> serde_json::Value {
    let mut v = serde_json::json!({
        "env": env_id,
        "expert": expert,
        "seed": o.seed,
        "seed_schedule": "episode i uses env seed `seed + i`",
        "perturb": o.perturb,
        "camera": o.camera,
        "image_size": o.image_size,
    });
    // Only when set, so datasets collected before the option existed still resume.
    if let Some(m) = o.max_episode_steps {
        v["max_episode_steps"] = m.into();
    }
    v
}

/// Converts a collected episode (clean bools → u8, windows → (start, len)).
pub fn episode_to_record(ep: &Episode, expert: &str) -> EpisodeRecord {
    let t = ep.len;
    EpisodeRecord {
        proprio: Tensor::from_vec(ep.proprio.clone(), &[t, ep.proprio_dim]),
        extero: (ep.extero_dim > 0)
            .then(|| Tensor::from_vec(ep.extero.clone(), &[t, ep.extero_dim])),
        rgb: ep
            .rgb
            .iter()
            .map(|f| {
                (
                    f.name.clone(),
                    TensorU8::from_vec(f.data.clone(), &[t, f.height, f.width, 3]),
                )
            })
            .collect(),
        action: Tensor::from_vec(ep.actions.clone(), &[t, ep.action_dim]),
        clean: ep.clean.iter().map(|&c| c as u8).collect(),
        meta: EpisodeMeta {
            seed: ep.seed,
            success: ep.success,
            perturbations: ep
                .windows
                .iter()
                .filter(|w| w.len > 0)
                .map(|w| (w.start, w.len))
                .collect(),
            expert_id: expert.to_string(),
            had_recovery: ep.had_failure_then_recovery,
        },
    }
}

fn invalid(msg: String) -> BridgeError {
    BridgeError::Sim(crate::error::SimError::InvalidOption(msg))
}

/// Collects `opts.episodes` expert episodes of `env_id` into the dataset `out_dir`, calling
/// `progress(done, total)` after every appended episode; returns the finished dataset's stats.
/// One collector for every simulator: the registry says how its expert envs are made.
pub fn collect_to_dataset(
    env_id: &str,
    opts: &CollectOptions,
    out_dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
) -> BridgeResult<DatasetStats> {
    let sim = simulator_of(env_id);
    opts.perturb.validate()?;
    let (stored, expert) = sim.collect_settings(env_id, opts)?;
    // One expert env tells the spec the writer checks; the others start once episodes remain.
    let first = sim.expert_envs(env_id, &stored, 1)?;
    collect_with(env_id, &stored, expert, first, out_dir, progress, &|n| {
        Ok(sim.expert_envs(env_id, &stored, n)?.into_iter().collect())
    })
}

/// The collection loop of [`collect_to_dataset`] from already-made expert envs (`envs`, at
/// least one; tests inject failures into them), `more(n)` making `n` further ones: episode i
/// from seed `seed + i` on whichever env is free, a failed episode redone once on a rebuilt
/// env where that can help, records appended in index order.
pub(crate) fn collect_with<'a>(
    env_id: &str,
    opts: &CollectOptions,
    expert: &str,
    mut envs: Vec<Box<dyn ExpertEnv + 'a>>,
    out_dir: &Path,
    progress: &mut dyn FnMut(usize, usize),
    more: &dyn Fn(usize) -> crate::error::Result<Vec<Box<dyn ExpertEnv + 'a>>>,
) -> BridgeResult<DatasetStats> {
    let spec = envs
        .first()
        .ok_or_else(|| invalid("a collection needs at least one env".into()))?
        .spec()
        .clone();
    let mut writer = open_writer(env_id, expert, &spec, opts, out_dir)?;
    let start = writer.next_episode();
    progress(start.min(opts.episodes), opts.episodes);
    let workers = opts
        .threads
        .clamp(1, opts.episodes.saturating_sub(start).max(1));
    if start < opts.episodes && workers > envs.len() {
        envs.extend(more(workers - envs.len())?);
    }
    let started: Mutex<Vec<Option<Box<dyn ExpertEnv + 'a>>>> =
        Mutex::new(envs.into_iter().map(Some).collect());
    let make = |w: usize| -> BridgeResult<EpisodeCollector<'_>> {
        let mut env = started.lock().unwrap_or_else(|p| p.into_inner())[w]
            .take()
            .expect("one env per collector");
        Ok(Box::new(move |i: usize| {
            let seed = opts.seed.wrapping_add(i as u64);
            let ep = collect_with_retry(env.as_mut(), &opts.perturb, i, seed)?;
            Ok(episode_to_record(&ep, expert))
        }))
    };
    collect_parallel(start, opts.episodes, workers, &make, &mut |i, rec| {
        writer.append(rec)?;
        progress(i + 1, opts.episodes);
        Ok(())
    })?;
    writer.finish()?;
    Ok(DatasetStats::of(&Dataset::open(out_dir)?))
}

/// The dataset writer for a collection: a new dataset, or the interrupted one in `out_dir`
/// when `opts.resume` is set (after checking its settings and spec match this run's).
pub(crate) fn open_writer(
    env_id: &str,
    expert: &str,
    spec: &crosta_core::EnvSpec,
    opts: &CollectOptions,
    out_dir: &Path,
) -> BridgeResult<DatasetWriter> {
    if opts.episodes_per_shard == 0 {
        return Err(invalid("episodes_per_shard must be at least 1".into()));
    }
    let settings = collection_settings(env_id, expert, opts);
    let has_manifest = Manifest::path_in(out_dir).exists();
    if has_manifest && !opts.resume {
        return Err(invalid(format!(
            "{} already holds a dataset; resume it (crosta collect --resume) or choose another directory",
            out_dir.display()
        )));
    }
    Ok(if opts.resume && has_manifest {
        let m = Manifest::load(out_dir)?;
        // Compare as stored: JSON text parsing may move floats by an ulp.
        let text = serde_json::to_string(&settings).expect("settings serialize");
        let stored: serde_json::Value = serde_json::from_str(&text).expect("settings parse");
        if m.collection != stored {
            return Err(invalid(format!(
                "cannot resume {}: it was collected with settings {} but this run asks for {}",
                out_dir.display(),
                m.collection,
                settings
            )));
        }
        let w = DatasetWriter::resume(out_dir)?;
        let diff = w.spec().incompatibilities(spec);
        if !diff.is_empty() {
            return Err(invalid(format!(
                "cannot resume {}: spec differs: {}",
                out_dir.display(),
                diff.join("; ")
            )));
        }
        w
    } else {
        DatasetWriter::create(out_dir, spec, settings, opts.episodes_per_shard)?
    })
}

/// One collection worker: episode i (seed `seed + i`) as a record.
pub(crate) type EpisodeCollector<'a> = Box<dyn FnMut(usize) -> BridgeResult<EpisodeRecord> + 'a>;

/// The one collection loop of every backend: `workers` collectors, each made by `make(w)` on a
/// thread of its own, take episode indices `start..end` as they become free; `append(i, record)`
/// sees the records in index order, so the dataset does not depend on `workers`. The first
/// error (by index) stops the collection after the episodes before it were appended.
pub(crate) fn collect_parallel<'a>(
    start: usize,
    end: usize,
    workers: usize,
    make: &(dyn Fn(usize) -> BridgeResult<EpisodeCollector<'a>> + Sync),
    append: &mut dyn FnMut(usize, EpisodeRecord) -> BridgeResult<()>,
) -> BridgeResult<()> {
    use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
    if start >= end {
        return Ok(());
    }
    let next_index = AtomicUsize::new(start);
    let stop = AtomicBool::new(false);
    std::thread::scope(|scope| {
        let (tx, rx) = mpsc::channel::<(usize, BridgeResult<EpisodeRecord>)>();
        for w in 0..workers.max(1) {
            let (tx, next_index, stop) = (tx.clone(), &next_index, &stop);
            scope.spawn(move || {
                let mut collect = match make(w) {
                    Ok(c) => c,
                    Err(e) => {
                        let i = next_index.fetch_add(1, Ordering::SeqCst);
                        let _ = tx.send((i.min(end - 1), Err(e)));
                        return;
                    }
                };
                while !stop.load(Ordering::SeqCst) {
                    let i = next_index.fetch_add(1, Ordering::SeqCst);
                    if i >= end {
                        return;
                    }
                    let r = collect(i);
                    let failed = r.is_err();
                    // A closed channel means the collector stopped (error or interruption).
                    if tx.send((i, r)).is_err() || failed {
                        return;
                    }
                }
            });
        }
        drop(tx);
        let mut ready: BTreeMap<usize, EpisodeRecord> = BTreeMap::new();
        let mut first_error: Option<(usize, BridgeError)> = None;
        let mut next = start;
        while next < end {
            let Ok((i, r)) = rx.recv() else {
                break;
            };
            match r {
                Ok(rec) => {
                    ready.insert(i, rec);
                }
                Err(e) => {
                    stop.store(true, Ordering::SeqCst);
                    if first_error.as_ref().is_none_or(|(j, _)| i < *j) {
                        first_error = Some((i, e));
                    }
                }
            }
            while let Some(rec) = ready.remove(&next) {
                if let Err(e) = append(next, rec) {
                    stop.store(true, Ordering::SeqCst);
                    return Err(e);
                }
                next += 1;
            }
        }
        match first_error {
            Some((_, e)) => Err(e),
            None if next < end => Err(invalid("a collection worker stopped unexpectedly".into())),
            None => Ok(()),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(episodes: usize, threads: usize) -> CollectOptions {
        CollectOptions {
            episodes,
            seed: 11,
            perturb: PerturbConfig {
                prob: 0.5,
                ..PerturbConfig::default()
            },
            camera: true,
            image_size: 16,
            episodes_per_shard: 2,
            resume: false,
            threads,
            max_episode_steps: None,
        }
    }

    fn episodes(dir: &Path) -> Vec<EpisodeRecord> {
        let ds = Dataset::open(dir).unwrap();
        (0..ds.len()).map(|i| ds.episode(i).unwrap()).collect()
    }

    #[test]
    fn collects_resumes_and_is_thread_count_independent() {
        let tmp = tempfile::tempdir().unwrap();
        let straight = tmp.path().join("straight");
        let mut calls = vec![];
        let stats = collect_to_dataset("planar-peg", &opts(4, 2), &straight, &mut |d, t| {
            calls.push((d, t))
        })
        .unwrap();
        assert_eq!(calls.first(), Some(&(0, 4)));
        assert_eq!(calls.last(), Some(&(4, 4)));
        assert_eq!(stats.episodes, 4);
        assert!(stats.steps > 4 && stats.mean_episode_len > 1.0);
        assert!((0.0..=1.0).contains(&stats.expert_success_rate));
        let eps = episodes(&straight);
        assert_eq!(eps.len(), 4);
        let perturbed = eps
            .iter()
            .filter(|e| !e.meta.perturbations.is_empty())
            .count();
        assert!(
            (1..=3).contains(&perturbed),
            "perturbed episodes {perturbed}"
        );
        assert!(stats.perturbed_step_fraction > 0.0);
        for (i, e) in eps.iter().enumerate() {
            assert_eq!(e.meta.seed, 11 + i as u64);
            assert_eq!(e.meta.expert_id, "scripted-peg-v1");
            assert_eq!(e.rgb["top"].shape()[1..], [16, 16, 3]);
            // Clean flags are 0 exactly inside the perturbation windows.
            for (t, &c) in e.clean.iter().enumerate() {
                let inside = e
                    .meta
                    .perturbations
                    .iter()
                    .any(|&(s, n)| t >= s && t < s + n);
                assert_eq!(c == 0, inside, "episode {i} step {t}");
            }
        }

        // One thread gives the same dataset.
        let single = tmp.path().join("single");
        collect_to_dataset("planar-peg", &opts(4, 1), &single, &mut |_, _| {}).unwrap();
        assert_eq!(episodes(&single), eps);

        // Interrupted during episode 3 (2 per shard: episodes 0, 1 are on disk), then resumed.
        let resumed = tmp.path().join("resumed");
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            collect_to_dataset("planar-peg", &opts(4, 2), &resumed, &mut |d, _| {
                if d == 3 {
                    panic!("simulated interruption");
                }
            })
        }));
        assert!(r.is_err());
        assert_eq!(Dataset::open(&resumed).unwrap().len(), 2);
        let again = CollectOptions {
            resume: true,
            ..opts(4, 2)
        };
        let mut first = None;
        collect_to_dataset("planar-peg", &again, &resumed, &mut |d, _| {
            first.get_or_insert(d);
        })
        .unwrap();
        assert_eq!(first, Some(2));
        assert_eq!(episodes(&resumed), eps);
        assert!(Dataset::open(&resumed).unwrap().manifest().finished);

        // Resuming with other settings, or creating over an existing dataset, is an error.
        let other = CollectOptions {
            seed: 12,
            ..again.clone()
        };
        let e = collect_to_dataset("planar-peg", &other, &resumed, &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("cannot resume"), "{e}");
        assert!(collect_to_dataset("planar-peg", &opts(4, 2), &resumed, &mut |_, _| {}).is_err());
    }

    #[test]
    fn unknown_env_and_bad_options_are_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let e =
            collect_to_dataset("planar-nope", &opts(1, 1), tmp.path(), &mut |_, _| {}).unwrap_err();
        assert!(e.to_string().contains("planar-nope"), "{e}");
        let bad = CollectOptions {
            perturb: PerturbConfig {
                prob: 2.0,
                ..PerturbConfig::default()
            },
            ..opts(1, 1)
        };
        assert!(collect_to_dataset("planar-peg", &bad, tmp.path(), &mut |_, _| {}).is_err());
        let bad = CollectOptions {
            image_size: 4,
            ..opts(1, 1)
        };
        assert!(collect_to_dataset("planar-peg", &bad, tmp.path(), &mut |_, _| {}).is_err());
    }
}
