//! Demonstration datasets of an experiment: one per task × demonstration setting, collected
//! once and shared by every cell (resumable through `collect_to_dataset`), plus the filtered
//! copy that successful-only settings train on.
//!
//! Layout: `data/<task>/<demo>/demo.json` (the settings it was collected with),
//! `data/<task>/<demo>/collected/` (the dataset) and, for `success_only`,
//! `data/<task>/<demo>/successful/` (the episodes in which the expert succeeded).

use super::cell::task_dir_name;
use super::reuse;
use super::spec::{DemoSpec, MANISKILL_PREFIX};
use super::write_atomic;
use crate::cmd_collect::{EMBEDDED_PERTURB_PROB, MANISKILL_PERTURB_PROB, MANISKILL_PERTURB_STEPS};
use anyhow::{bail, Context, Result};
use crosta_models::data::{Dataset, DatasetStats, DatasetWriter, Manifest};
use crosta_sim::collect_dataset::{collect_to_dataset, CollectOptions};
use crosta_sim::PerturbConfig;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Episodes per shard file of experiment datasets.
const EPISODES_PER_SHARD: usize = 50;

/// Collection options of `demo` on `task`: the backend's perturbation defaults (as `crosta
/// collect` uses them) unless the spec sets `perturb_prob`; none for `success_only`.
pub fn collect_options(task: &str, demo: &DemoSpec, threads: usize) -> CollectOptions {
    let maniskill = task.starts_with(MANISKILL_PREFIX);
    let default_prob = if maniskill {
        MANISKILL_PERTURB_PROB
    } else {
        EMBEDDED_PERTURB_PROB
    };
    let mut perturb = PerturbConfig {
        prob: if demo.success_only {
            0.0
        } else {
            demo.perturb_prob.unwrap_or(default_prob)
        },
        ..PerturbConfig::default()
    };
    if maniskill {
        perturb.len_range = MANISKILL_PERTURB_STEPS;
    }
    CollectOptions {
        episodes: demo.episodes,
        seed: demo.seed,
        perturb,
        episodes_per_shard: EPISODES_PER_SHARD,
        resume: true,
        threads: threads.max(1),
        ..CollectOptions::default()
    }
}

fn setting_dir(out: &Path, task: &str, demo: &str) -> PathBuf {
    out.join("data").join(task_dir_name(task)).join(demo)
}

/// The dataset cells of (`task`, `demo`) train on.
pub fn train_data_dir(out: &Path, task: &str, demo: &DemoSpec) -> PathBuf {
    let d = setting_dir(out, task, &demo.name);
    if demo.success_only {
        d.join("successful")
    } else {
        d.join("collected")
    }
}

/// What identifies a collection (the episode count aside: a larger count extends it).
fn identity(task: &str, demo: &DemoSpec) -> Value {
    let o = collect_options(task, demo, 1);
    let v = json!({
        "task": task,
        "seed": o.seed,
        "perturb": o.perturb,
        "success_only": demo.success_only,
    });
    serde_json::from_str(&v.to_string()).expect("identity parses")
}

fn finished_with(dir: &Path, episodes: usize) -> bool {
    Manifest::load(dir)
        .map(|m| m.finished && m.episode_count == episodes)
        .unwrap_or(false)
}

/// Makes sure the dataset of (`task`, `demo`) is complete: collects it (or continues an
/// interrupted collection), re-collects from scratch when its settings changed (saying so
/// through `log`; a finished equal dataset in `sources` is copied instead), filters successful episodes for `success_only`. Returns the statistics of
/// the dataset cells train on.
pub fn ensure_dataset(
    out: &Path,
    task: &str,
    demo: &DemoSpec,
    threads: usize,
    sources: &[PathBuf],
    log: &mut dyn FnMut(String),
    progress: &mut dyn FnMut(usize, usize),
) -> Result<DatasetStats> {
    let root = setting_dir(out, task, &demo.name);
    let stamp = root.join("demo.json");
    let collected = root.join("collected");
    let want = identity(task, demo);
    if root.exists() {
        let stored: Option<Value> = std::fs::read_to_string(&stamp)
            .ok()
            .and_then(|t| serde_json::from_str(&t).ok());
        let same = stored.as_ref().is_some_and(|s| {
            s["identity"] == want
                && s["episodes"]
                    .as_u64()
                    .is_some_and(|n| n as usize <= demo.episodes)
        });
        if !same {
            log(format!(
                "data {task}/{}: demonstration settings changed; collecting anew",
                demo.name
            ));
            std::fs::remove_dir_all(&root)
                .with_context(|| format!("removing {}", root.display()))?;
        }
    }
    std::fs::create_dir_all(&root).with_context(|| format!("creating {}", root.display()))?;
    let stamp_text = serde_json::to_string_pretty(&json!({
        "identity": want,
        "episodes": demo.episodes,
    }))?;
    write_atomic(&stamp, stamp_text.as_bytes())?;
    if !finished_with(&collected, demo.episodes) {
        if let Some(src) = reuse::find_dataset(task, &want, demo.episodes, sources, finished_with) {
            reuse::import_dataset(&src, &collected)?;
            log(format!(
                "data {task}/{}: copied from {}",
                demo.name,
                src.display()
            ));
        }
    }
    if !finished_with(&collected, demo.episodes) {
        let opts = collect_options(task, demo, threads);
        collect_to_dataset(task, &opts, &collected, progress)
            .with_context(|| format!("collecting {task} into {}", collected.display()))?;
    }
    let train_dir = train_data_dir(out, task, demo);
    if demo.success_only {
        filter_successful(&collected, &train_dir, demo.episodes)?;
    }
    let ds =
        Dataset::open(&train_dir).with_context(|| format!("opening {}", train_dir.display()))?;
    Ok(DatasetStats::of(&ds))
}

/// Writes the episodes of `src` in which the expert succeeded into `dst` (unless a finished
/// copy of the same `episodes` is already there).
fn filter_successful(src: &Path, dst: &Path, episodes: usize) -> Result<()> {
    if let Ok(m) = Manifest::load(dst) {
        if m.finished && m.collection["source_episodes"].as_u64() == Some(episodes as u64) {
            return Ok(());
        }
    }
    if dst.exists() {
        std::fs::remove_dir_all(dst).with_context(|| format!("removing {}", dst.display()))?;
    }
    let ds = Dataset::open(src).with_context(|| format!("opening {}", src.display()))?;
    let settings = json!({
        "filter": "episodes in which the expert succeeded",
        "source": src.display().to_string(),
        "source_episodes": ds.len(),
        "source_collection": ds.manifest().collection,
    });
    let mut w = DatasetWriter::create(dst, ds.spec(), settings, EPISODES_PER_SHARD)?;
    let mut kept = 0;
    for i in 0..ds.len() {
        if ds.episode_meta(i)?.success {
            w.append(ds.episode(i)?)?;
            kept += 1;
        }
    }
    if kept == 0 {
        bail!(
            "{}: the expert succeeded in none of its {} episodes; no successful-only data to train on",
            src.display(),
            ds.len()
        );
    }
    w.finish()?;
    Ok(())
}
