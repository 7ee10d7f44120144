//! Restoring finished cells from a committed `results.json` into a fresh output directory.
//!
//! A study outlives the machine it ran on: its output directory (datasets, checkpoints) is
//! machine-local, while `results.json` is committed. `crosta experiment restore SPEC --from
//! results.json` writes, for every cell that file lists as done, the records the runner and the
//! report read (`cell.json`, `train.json`, `eval/<variant>.json`, plus `restored.json` naming
//! the source) and merges its session log, so `run` skips those cells and `report` counts them.
//! No checkpoint comes back: a restored cell cannot be re-evaluated under a new variant or
//! reused by another experiment (it must be retrained for that, and the runner says so).
//!
//! A cell is restored only when the settings that produced it equal the ones the current spec
//! gives it: `results.json` files written since this module exist carry each cell's settings;
//! older ones are checked through the parts of their stored spec that enter a cell's settings
//! (its demonstration setting, model, train keys, train variant, validation and evaluation).

use super::cell::Cell;
use super::records::{changed_keys, write_json, CELL_FILE, EVAL_DIR, TRAIN_FILE};
use super::results::{read_sessions, Results, SESSIONS_FILE};
use super::spec::Spec;
use super::state::{cell_state, eval_settings, Status};
use anyhow::{Context, Result};
use serde_json::{json, Value};
use std::path::Path;

/// Written in a cell directory restored from a results file.
pub const RESTORED_FILE: &str = "restored.json";

/// What `restore` did, cell by cell.
#[derive(Debug, Default)]
pub struct RestoreSummary {
    /// Cells written.
    pub restored: Vec<String>,
    /// Cells already done in the output directory (left as they are).
    pub already_done: Vec<String>,
    /// Done cells of the file that were not restored, with the reason.
    pub refused: Vec<(String, String)>,
}

/// The parts of a resolved spec (as JSON) that enter `cell`'s settings.
fn cell_inputs(spec_json: &Value, cell: &Cell) -> Value {
    let find = |list: &str, name: &str| {
        spec_json[list]
            .as_array()
            .and_then(|a| a.iter().find(|d| d["name"] == name).cloned())
            .unwrap_or(Value::Null)
    };
    let eval = &spec_json["eval"];
    json!({
        "demo": find("demos", &cell.demo),
        "variant": find("train_variants", &cell.variant),
        "model": spec_json["model"],
        "train": spec_json["train"],
        "per_task": spec_json["per_task"].get(&cell.task).cloned().unwrap_or(Value::Null),
        "validation": spec_json["validation"],
        "eval": {
            "num_envs": eval["num_envs"],
            "step_mode": eval["step_mode"],
            "max_steps": eval["max_steps"],
        },
    })
}

/// Restores the done cells of `from` (a `results.json`) that `spec` still has, with equal
/// settings, into `out`; cells already done in `out` are left alone.
pub fn restore(spec: &Spec, out: &Path, from: &Path) -> Result<RestoreSummary> {
    let text =
        std::fs::read_to_string(from).with_context(|| format!("reading {}", from.display()))?;
    let old: Results = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a crosta experiment results.json", from.display()))?;
    if old.experiment != spec.name {
        anyhow::bail!(
            "{}: results of experiment `{}`, but {} is `{}`",
            from.display(),
            old.experiment,
            spec.origin,
            spec.name
        );
    }
    let now_json = spec.to_json();
    let mut summary = RestoreSummary::default();
    for r in old.cells.iter().filter(|c| c.status == Status::Done) {
        let Some(cell) = spec.cells.iter().find(|c| c.id() == r.id) else {
            summary
                .refused
                .push((r.id.clone(), "the spec has no such cell".into()));
            continue;
        };
        let Some(train) = &r.train else {
            summary
                .refused
                .push((r.id.clone(), "no training record".into()));
            continue;
        };
        let changed = match &r.settings {
            Some(s) => changed_keys(s, &cell.settings(spec), 3),
            None => changed_keys(
                &cell_inputs(&old.spec, cell),
                &cell_inputs(&now_json, cell),
                3,
            ),
        };
        if !changed.is_empty() {
            summary.refused.push((
                r.id.clone(),
                format!("settings changed since: {}", changed.join(", ")),
            ));
            continue;
        }
        if cell_state(spec, out, cell).is_done() {
            summary.already_done.push(r.id.clone());
            continue;
        }
        let dir = cell.dir(out);
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
        }
        write_json(&dir.join(CELL_FILE), &cell.settings(spec))?;
        write_json(&dir.join(TRAIN_FILE), train)?;
        for v in &spec.eval_variants {
            // Only records whose settings the current spec still asks for count.
            if let Some(e) = r.evals.get(&v.name()) {
                if e.settings == eval_settings(spec, cell, *v) {
                    let path = dir.join(EVAL_DIR).join(format!("{}.json", v.file_stem()));
                    write_json(&path, e)?;
                }
            }
        }
        write_json(
            &dir.join(RESTORED_FILE),
            &json!({ "from": from.display().to_string(), "git_commit_of_file": old.machine.git_commit }),
        )?;
        summary.restored.push(r.id.clone());
    }
    // The session log: the file's sessions first, then any of `out`'s own it lacks.
    let mut sessions = old.sessions.clone();
    for s in read_sessions(out) {
        if !sessions.iter().any(|x| x.id == s.id) {
            sessions.push(s);
        }
    }
    write_json(&out.join(SESSIONS_FILE), &sessions)?;
    Ok(summary)
}

/// True when `dir` is a restored cell (records only, no checkpoints).
pub fn is_restored(dir: &Path) -> bool {
    dir.join(RESTORED_FILE).exists()
}
