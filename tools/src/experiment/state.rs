//! A cell's state on disk, as `run`, `status` and `report` see it: pending, stale (settings
//! changed), training at step s, evaluating k of m variants, or done, with its records.

use super::cell::Cell;
use super::records::{
    read_json, EvalRecord, TrainRecord, CELL_FILE, EVAL_DIR, RUN_DIR, TRAIN_FILE,
};
use super::spec::{EvalVariant, Spec};
use crosta_core::io::SafeFile;
use crosta_models::train::{read_metrics, LAST_CKPT, METRICS_FILE};
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;

/// Where a cell stands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "state")]
pub enum Status {
    /// Nothing done yet.
    Pending,
    /// Its directory holds a run with other settings: it will be re-run from scratch.
    Stale,
    /// Training interrupted; it resumes at `step` (its last checkpoint) of `steps`.
    Training {
        /// Step of the last checkpoint (0 before the first).
        step: usize,
        /// Steps the cell trains.
        steps: usize,
        /// Training wall seconds logged so far.
        seconds: f64,
    },
    /// Trained; `done` of `total` evaluation variants finished.
    Evaluating {
        /// Variants finished.
        done: usize,
        /// Variants in all.
        total: usize,
    },
    /// Trained and evaluated under every variant.
    Done,
}

/// A cell's state and whatever records it has.
#[derive(Clone, Debug)]
pub struct CellState {
    /// Status.
    pub status: Status,
    /// Training record (once trained).
    pub train: Option<TrainRecord>,
    /// Finished evaluation records with current settings, by variant name.
    pub evals: BTreeMap<String, EvalRecord>,
}

impl CellState {
    /// True when trained and evaluated under every variant.
    pub fn is_done(&self) -> bool {
        self.status == Status::Done
    }

    /// Fraction of the cell's work done (training 85%, evaluation 15%), for progress.
    pub fn fraction(&self) -> f64 {
        match &self.status {
            Status::Pending | Status::Stale => 0.0,
            Status::Training { step, steps, .. } => {
                TRAIN_SHARE * *step as f64 / (*steps).max(1) as f64
            }
            Status::Evaluating { done, total } => {
                TRAIN_SHARE + (1.0 - TRAIN_SHARE) * *done as f64 / (*total).max(1) as f64
            }
            Status::Done => 1.0,
        }
    }

    /// Core-seconds spent so far: training and evaluation wall time × the job's threads (an
    /// unfinished training counts its wall seconds only; its job's threads are not recorded).
    pub fn core_seconds(&self) -> f64 {
        let train = match (&self.train, &self.status) {
            (Some(t), _) => t.train_seconds * t.threads as f64,
            (None, Status::Training { seconds, .. }) => *seconds,
            _ => 0.0,
        };
        let eval: f64 = self
            .evals
            .values()
            .filter_map(|e| e.result.as_ref().map(|r| r.wall_seconds * e.threads as f64))
            .sum();
        train + eval
    }
}

/// Share of a cell's progress that is training.
pub const TRAIN_SHARE: f64 = 0.85;

/// The settings an evaluation variant of `cell` runs with (stored in its record).
pub fn eval_settings(spec: &Spec, cell: &Cell, v: EvalVariant) -> Value {
    super::records::as_stored(&json!({
        "variant": v.name(),
        "episodes": spec.eval.episodes,
        "seeds": spec.eval.seeds,
        "num_envs": spec.eval.num_envs,
        "step_mode": spec.eval.step_mode,
        "bf16": spec.eval.bf16,
        "max_steps": spec.eval.max_steps,
        "trained_history": cell.model.history,
    }))
}

/// Reads the state of `cell` under `out`.
pub fn cell_state(spec: &Spec, out: &Path, cell: &Cell) -> CellState {
    let dir = cell.dir(out);
    let mut state = CellState {
        status: Status::Pending,
        train: None,
        evals: BTreeMap::new(),
    };
    if !dir.exists() {
        return state;
    }
    match read_json::<Value>(&dir.join(CELL_FILE)) {
        Some(stored) if stored == cell.settings(spec) => {}
        _ => {
            state.status = Status::Stale;
            return state;
        }
    }
    state.train = read_json::<TrainRecord>(&dir.join(TRAIN_FILE));
    if state.train.is_none() {
        let run = dir.join(RUN_DIR);
        // Training resumes from the last checkpoint's step; the log may be a little ahead.
        let ckpt_step = SafeFile::open(run.join(LAST_CKPT)).ok().and_then(|f| {
            f.metadata()
                .get("step")
                .and_then(|s| s.parse::<usize>().ok())
        });
        let logged = read_metrics(&run.join(METRICS_FILE))
            .ok()
            .and_then(|m| m.last().cloned());
        if ckpt_step.is_some() || logged.is_some() {
            state.status = Status::Training {
                step: ckpt_step.unwrap_or(0),
                steps: cell.train.steps,
                seconds: logged.map_or(0.0, |r| r.elapsed_s),
            };
        }
        return state;
    }
    for v in &spec.eval_variants {
        let path = dir.join(EVAL_DIR).join(format!("{}.json", v.file_stem()));
        if let Some(r) = read_json::<EvalRecord>(&path) {
            if r.settings == eval_settings(spec, cell, *v) {
                state.evals.insert(v.name(), r);
            }
        }
    }
    let total = spec.eval_variants.len();
    state.status = if state.evals.len() == total {
        Status::Done
    } else {
        Status::Evaluating {
            done: state.evals.len(),
            total,
        }
    };
    state
}
