//! The files a cell leaves in its directory and how they are read back: `cell.json` (its
//! resolved settings), `run/` (the trainer's run directory), `train.json` (written when
//! training finished) and `eval/<variant>.json` (one per finished evaluation variant).

use super::write_atomic;
use anyhow::{Context, Result};
use crosta_models::data::DatasetStats;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;

/// Resolved settings of the cell.
pub const CELL_FILE: &str = "cell.json";
/// The trainer's run directory inside the cell directory.
pub const RUN_DIR: &str = "run";
/// Written once training is finished.
pub const TRAIN_FILE: &str = "train.json";
/// Directory of the per-variant evaluation records.
pub const EVAL_DIR: &str = "eval";

/// What training a cell produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainRecord {
    /// Optimizer steps done.
    pub steps: usize,
    /// Loss of the last step.
    pub final_loss: f64,
    /// Best validation success rate (None without `[validation]`).
    pub best_val_success: Option<f64>,
    /// Step of the best validation (the evaluated checkpoint's step).
    pub best_val_step: Option<usize>,
    /// Training seconds over every session (validation rollouts included).
    pub train_seconds: f64,
    /// Threads of the job that trained it last.
    pub threads: usize,
    /// Statistics of the dataset it trained on.
    pub dataset: DatasetStats,
}

/// The numbers of one finished evaluation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalResult {
    /// Mean of the per-seed success rates.
    pub success_rate: f64,
    /// Successful episodes over all evaluation seeds.
    pub successes: usize,
    /// Episodes over all evaluation seeds.
    pub episodes: usize,
    /// Success rate per evaluation seed.
    pub per_seed: Vec<(u64, f64)>,
    /// Fraction of episodes in which the object was grasped.
    pub grasp_rate: f64,
    /// Failure events by kind.
    pub failure_counts: BTreeMap<String, usize>,
    /// Mean episode length.
    pub mean_episode_len: f64,
    /// History used at inference.
    pub history: usize,
    /// Policy time per batch step (µs).
    pub policy_us_per_step: f64,
    /// Environment time per batch step (µs).
    pub env_us_per_step: f64,
    /// Wall seconds of the evaluation.
    pub wall_seconds: f64,
}

/// One evaluation variant of a cell: its settings and its result, or why it was skipped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalRecord {
    /// Variant name (`full`, `masked`, `history=K`).
    pub variant: String,
    /// Everything that determines the result (compared on resume).
    pub settings: Value,
    /// Why the variant does not apply to this cell (e.g. K above the trained k).
    pub skipped: Option<String>,
    /// The result (None when skipped).
    pub result: Option<EvalResult>,
    /// Threads of the job that evaluated it.
    pub threads: usize,
}

/// Reads a JSON file; None when it is missing or unreadable (then the step is redone).
pub fn read_json<T: DeserializeOwned>(path: &Path) -> Option<T> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

/// Writes pretty JSON atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let text = serde_json::to_string_pretty(value)?;
    write_atomic(path, text.as_bytes())
}

/// A value as it reads back from JSON (floats may move by an ulp through text).
pub fn as_stored(v: &Value) -> Value {
    serde_json::from_str(&v.to_string()).expect("JSON reparses")
}

/// Dotted paths where `a` and `b` differ (at most `max`), for "settings changed" messages.
pub fn changed_keys(a: &Value, b: &Value, max: usize) -> Vec<String> {
    fn walk(a: &Value, b: &Value, path: &str, out: &mut Vec<String>) {
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let p = if path.is_empty() {
                        k.clone()
                    } else {
                        format!("{path}.{k}")
                    };
                    walk(
                        x.get(k).unwrap_or(&Value::Null),
                        y.get(k).unwrap_or(&Value::Null),
                        &p,
                        out,
                    );
                }
            }
            _ if a != b => out.push(path.to_string()),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk(a, b, "", &mut out);
    out.truncate(max);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn changed_keys_lists_dotted_paths() {
        let a = json!({"train": {"steps": 10, "lr": 1.0}, "arch": "sta"});
        let b = json!({"train": {"steps": 20, "lr": 1.0}, "arch": "sta", "x": 1});
        assert_eq!(changed_keys(&a, &b, 5), vec!["train.steps", "x"]);
        assert!(changed_keys(&a, &a, 5).is_empty());
    }

    #[test]
    fn json_files_round_trip_and_missing_is_none() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a/b.json");
        write_json(&p, &json!({"k": 1.5})).unwrap();
        assert_eq!(read_json::<Value>(&p), Some(json!({"k": 1.5})));
        assert_eq!(read_json::<Value>(&dir.path().join("none.json")), None);
        std::fs::write(&p, "{truncated").unwrap();
        assert_eq!(read_json::<Value>(&p), None);
    }
}
