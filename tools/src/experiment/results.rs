//! `results.json`: every cell with every variant's numbers, per-group summaries over training
//! seeds (mean, std, 95% interval, STA vs each rival), the resolved spec, the machine and the
//! wall time of every session. Built from the cell directories alone, so it can be rewritten
//! at any time (after each finished cell, at the end of a run, by `experiment report`).

use super::cell::Cell;
use super::machine::MachineInfo;
use super::records::{read_json, write_json, EvalRecord, TrainRecord};
use super::spec::Spec;
use super::state::{cell_state, Status};
use super::stats::{Summary, Verdict};
use anyhow::Result;
use crosta_models::config::Arch;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// File of the session log in the output directory.
pub const SESSIONS_FILE: &str = "sessions.json";
/// The results file.
pub const RESULTS_FILE: &str = "results.json";

/// One invocation of `experiment run`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Session {
    /// Unique id: start time in ms since the Unix epoch and the process id.
    pub id: String,
    /// Seconds since the Unix epoch at its start.
    pub started_unix: u64,
    /// Its wall seconds (so far, while it runs).
    pub wall_seconds: f64,
    /// Concurrent jobs.
    pub jobs: usize,
    /// Threads per job.
    pub threads_per_job: usize,
    /// Cells it finished.
    pub cells_finished: usize,
    /// The commit it ran.
    pub git_commit: String,
    /// CPU model and ISA path it ran on (`model (isa)`); absent in sessions recorded before
    /// sessions recorded it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu: Option<String>,
}

/// Every session recorded in `out` (empty when none).
pub fn read_sessions(out: &Path) -> Vec<Session> {
    read_json(&out.join(SESSIONS_FILE)).unwrap_or_default()
}

/// Records (or updates, by id) `s` in `out`'s session log.
pub fn record_session(out: &Path, s: &Session) -> Result<()> {
    let mut all = read_sessions(out);
    match all.iter_mut().find(|x| x.id == s.id) {
        Some(x) => *x = s.clone(),
        None => all.push(s.clone()),
    }
    write_json(&out.join(SESSIONS_FILE), &all)
}

/// One cell in `results.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CellResult {
    /// `task/demo/variant/arch/s<seed>`.
    pub id: String,
    /// Task id.
    pub task: String,
    /// Demonstration setting.
    pub demo: String,
    /// Train variant.
    pub train_variant: String,
    /// Architecture.
    pub arch: String,
    /// Training seed.
    pub seed: u64,
    /// Where it stands.
    pub status: Status,
    /// Training record (once trained).
    pub train: Option<TrainRecord>,
    /// Evaluation records by variant.
    pub evals: BTreeMap<String, EvalRecord>,
    /// The cell's resolved settings (`cell.json`), so `experiment restore` can check them;
    /// absent in files written before it existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub settings: Option<serde_json::Value>,
}

/// Success over training seeds of one (task, demo, train variant, arch, eval variant).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Group {
    /// Task id.
    pub task: String,
    /// Demonstration setting.
    pub demo: String,
    /// Train variant.
    pub train_variant: String,
    /// Architecture.
    pub arch: String,
    /// Evaluation variant.
    pub eval_variant: String,
    /// Seeds of the spec.
    pub seeds_total: usize,
    /// Seeds with a result (skipped variants do not count).
    pub seeds_done: Vec<u64>,
    /// Why the variant was skipped (set when every finished seed skipped it).
    pub skipped: Option<String>,
    /// Mean, std, interval (None without any result).
    pub summary: Option<Summary>,
    /// STA compared with this arch (None for sta itself or without both summaries).
    pub sta_versus: Option<Verdict>,
}

/// The whole `results.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Results {
    /// Experiment name.
    pub experiment: String,
    /// Spec description.
    pub description: String,
    /// Where the spec came from.
    pub spec_file: String,
    /// The resolved spec.
    pub spec: serde_json::Value,
    /// Commit, CPU, ISA, threads of the process writing this file.
    pub machine: MachineInfo,
    /// Every `experiment run` session on this output directory.
    pub sessions: Vec<Session>,
    /// Sum of the sessions' wall seconds.
    pub total_wall_seconds: f64,
    /// True when every cell is done.
    pub complete: bool,
    /// Cells of the spec.
    pub cells_total: usize,
    /// Cells done.
    pub cells_done: usize,
    /// Ids of the cells not done.
    pub missing_cells: Vec<String>,
    /// Every cell.
    pub cells: Vec<CellResult>,
    /// Summaries per group.
    pub groups: Vec<Group>,
}

fn cell_result(spec: &Spec, out: &Path, c: &Cell) -> CellResult {
    let st = cell_state(spec, out, c);
    CellResult {
        id: c.id(),
        task: c.task.clone(),
        demo: c.demo.clone(),
        train_variant: c.variant.clone(),
        arch: c.arch.name().to_string(),
        seed: c.seed,
        status: st.status,
        train: st.train,
        evals: st.evals,
        settings: Some(c.settings(spec)),
    }
}

/// Groups over training seeds, in spec order, with STA's verdict against every rival.
pub(super) fn groups(spec: &Spec, cells: &[CellResult]) -> Vec<Group> {
    let mut out = Vec::new();
    for task in &spec.tasks {
        for demo in &spec.demos {
            for v in &spec.train_variants {
                for ev in &spec.eval_variants {
                    let mut row: Vec<Group> = Vec::new();
                    for arch in &spec.archs {
                        let ev_name = ev.name();
                        let mine: Vec<&CellResult> = cells
                            .iter()
                            .filter(|c| {
                                c.task == *task
                                    && c.demo == demo.name
                                    && c.train_variant == v.name
                                    && c.arch == arch.name()
                            })
                            .collect();
                        let records: Vec<(u64, &EvalRecord)> = mine
                            .iter()
                            .filter_map(|c| c.evals.get(&ev_name).map(|r| (c.seed, r)))
                            .collect();
                        let results: Vec<(u64, &super::records::EvalResult)> = records
                            .iter()
                            .filter_map(|(s, r)| r.result.as_ref().map(|x| (*s, x)))
                            .collect();
                        let rates: Vec<f64> = results.iter().map(|(_, r)| r.success_rate).collect();
                        let pooled = results
                            .iter()
                            .fold((0, 0), |(k, n), (_, r)| (k + r.successes, n + r.episodes));
                        let skipped = (results.is_empty() && !records.is_empty())
                            .then(|| records[0].1.skipped.clone())
                            .flatten();
                        row.push(Group {
                            task: task.clone(),
                            demo: demo.name.clone(),
                            train_variant: v.name.clone(),
                            arch: arch.name().to_string(),
                            eval_variant: ev_name,
                            seeds_total: spec.train_seeds.len(),
                            seeds_done: results.iter().map(|(s, _)| *s).collect(),
                            skipped,
                            summary: Summary::of(&rates, pooled),
                            sta_versus: None,
                        });
                    }
                    let sta = row
                        .iter()
                        .find(|g| g.arch == Arch::Sta.name())
                        .and_then(|g| g.summary.clone());
                    for g in &mut row {
                        if g.arch != Arch::Sta.name() {
                            g.sta_versus = match (&sta, &g.summary) {
                                (Some(a), Some(b)) => Some(a.versus(b)),
                                _ => None,
                            };
                        }
                    }
                    out.extend(row);
                }
            }
        }
    }
    out
}

/// Collects the results of every cell of `spec` in `out`.
pub fn gather(spec: &Spec, out: &Path) -> Results {
    let cells: Vec<CellResult> = spec
        .cells
        .iter()
        .map(|c| cell_result(spec, out, c))
        .collect();
    let missing_cells: Vec<String> = cells
        .iter()
        .filter(|c| c.status != Status::Done)
        .map(|c| c.id.clone())
        .collect();
    let sessions = read_sessions(out);
    Results {
        experiment: spec.name.clone(),
        description: spec.description.clone(),
        spec_file: spec.origin.clone(),
        spec: spec.to_json(),
        machine: MachineInfo::probe(),
        total_wall_seconds: sessions.iter().map(|s| s.wall_seconds).sum(),
        sessions,
        complete: missing_cells.is_empty(),
        cells_total: cells.len(),
        cells_done: cells.len() - missing_cells.len(),
        missing_cells,
        groups: groups(spec, &cells),
        cells,
    }
}
