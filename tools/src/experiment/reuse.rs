//! Sharing finished work between experiments. The studies overlap: the masking study's
//! unmasked cells, the teaser's recovery-rich cells and the history study's k = 15 cells are
//! paper-main's StackCube cells under other names. So a cell whose training settings equal
//! those of a finished cell in another experiment's output directory (`[run] reuse` in the
//! spec, `--reuse DIR` on the command line) starts from a copy of it — its checkpoints, its
//! training record and every evaluation whose settings match — and only the missing
//! evaluations run. A demonstration setting equal to another experiment's finished dataset
//! starts from a copy of that dataset.
//!
//! Names do not count (the demonstration setting's and the train variant's); everything that
//! determines the result does (`Cell::settings`: data, model, trainer, validation, seed). A
//! copied cell says where it came from in `reused.json`. Copies, not links: a dataset that is
//! later extended, or a cell re-run, never changes the other experiment's files.

use super::cell::{task_dir_name, Cell};
use super::records::{read_json, write_json, TrainRecord, CELL_FILE, TRAIN_FILE};
use super::spec::Spec;
use anyhow::{Context, Result};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Written in a cell directory whose training was copied from another experiment.
pub const REUSED_FILE: &str = "reused.json";

/// The output directories `spec` may copy from: the spec's `[run] reuse` names (siblings of
/// `out`) and the `--reuse` directories, without `out` itself and without missing ones.
pub fn sources(spec: &Spec, out: &Path, extra: &[PathBuf]) -> Vec<PathBuf> {
    let parent = out.parent().unwrap_or(Path::new("."));
    let me = std::fs::canonicalize(out).ok();
    let mut all: Vec<PathBuf> = spec.run.reuse.iter().map(|n| parent.join(n)).collect();
    all.extend(extra.iter().cloned());
    let mut seen = Vec::new();
    all.retain(|d| {
        let c = std::fs::canonicalize(d).ok();
        let keep = c.is_some() && c != me && !seen.contains(&c);
        seen.push(c);
        keep
    });
    all
}

/// What determines a cell's training: its stored settings without the names.
pub fn training_key(settings: &Value) -> Value {
    let mut v = settings.clone();
    if let Some(o) = v.as_object_mut() {
        o.remove("train_variant");
        if let Some(d) = o.get_mut("demo").and_then(Value::as_object_mut) {
            d.remove("name");
        }
    }
    v
}

fn subdirs(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    v.sort();
    v
}

/// A cell directory in `sources` that finished training exactly as `cell` would.
pub fn find_trained(spec: &Spec, cell: &Cell, sources: &[PathBuf]) -> Option<PathBuf> {
    let want = training_key(&cell.settings(spec));
    let leaf = format!("{}-s{}", cell.arch.name(), cell.seed);
    for src in sources {
        let task_dir = src.join("cells").join(task_dir_name(&cell.task));
        for demo in subdirs(&task_dir) {
            for variant in subdirs(&demo) {
                let d = variant.join(&leaf);
                // A restored cell has records but no checkpoints: nothing to copy.
                let trained = read_json::<TrainRecord>(&d.join(TRAIN_FILE)).is_some()
                    && !super::restore::is_restored(&d);
                let same = read_json::<Value>(&d.join(CELL_FILE))
                    .is_some_and(|s| training_key(&s) == want);
                if trained && same {
                    return Some(d);
                }
            }
        }
    }
    None
}

/// Copies the directory tree `src` to `dst` (files only; temp files of interrupted writes
/// are left behind).
fn copy_tree(src: &Path, dst: &Path) -> Result<()> {
    std::fs::create_dir_all(dst).with_context(|| format!("creating {}", dst.display()))?;
    for entry in std::fs::read_dir(src).with_context(|| format!("reading {}", src.display()))? {
        let entry = entry.with_context(|| format!("reading {}", src.display()))?;
        let (from, to) = (entry.path(), dst.join(entry.file_name()));
        let name = entry.file_name().to_string_lossy().into_owned();
        if from.is_dir() {
            copy_tree(&from, &to)?;
        } else if !name.contains(".tmp-") {
            std::fs::copy(&from, &to)
                .with_context(|| format!("copying {} to {}", from.display(), to.display()))?;
        }
    }
    Ok(())
}

/// Replaces `dst` by a copy of `src`, through a temporary sibling and a rename, so an
/// interrupted copy leaves no half-filled `dst`.
fn copy_into_place(src: &Path, dst: &Path, finish: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = dst.with_extension(format!("copy-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).with_context(|| format!("removing {}", tmp.display()))?;
    }
    copy_tree(src, &tmp)?;
    finish(&tmp)?;
    if dst.exists() {
        std::fs::remove_dir_all(dst).with_context(|| format!("removing {}", dst.display()))?;
    }
    if let Some(p) = dst.parent() {
        std::fs::create_dir_all(p).with_context(|| format!("creating {}", p.display()))?;
    }
    std::fs::rename(&tmp, dst)
        .with_context(|| format!("renaming {} to {}", tmp.display(), dst.display()))
}

/// Makes `dir` a copy of the trained cell `src` holding `settings` (this experiment's own
/// `cell.json`) and a `reused.json` naming `src`.
pub fn import_trained(src: &Path, dir: &Path, settings: &Value) -> Result<()> {
    copy_into_place(src, dir, |tmp| {
        write_json(&tmp.join(CELL_FILE), settings)?;
        write_json(
            &tmp.join(REUSED_FILE),
            &json!({ "from": src.display().to_string() }),
        )
    })
}

/// A finished dataset in `sources` collected with `identity` and exactly `episodes` episodes
/// (its `collected/` directory), found through the `demo.json` stamps.
pub fn find_dataset(
    task: &str,
    identity: &Value,
    episodes: usize,
    sources: &[PathBuf],
    finished_with: impl Fn(&Path, usize) -> bool,
) -> Option<PathBuf> {
    for src in sources {
        for setting in subdirs(&src.join("data").join(task_dir_name(task))) {
            let stamp = read_json::<Value>(&setting.join("demo.json"));
            let same = stamp.is_some_and(|s| {
                s["identity"] == *identity && s["episodes"].as_u64() == Some(episodes as u64)
            });
            let collected = setting.join("collected");
            if same && finished_with(&collected, episodes) {
                return Some(collected);
            }
        }
    }
    None
}

/// Makes `dst` a copy of the dataset directory `src`.
pub fn import_dataset(src: &Path, dst: &Path) -> Result<()> {
    copy_into_place(src, dst, |_| Ok(()))
}
