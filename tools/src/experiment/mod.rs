//! `crosta experiment run|status|report SPEC`: one resumable runner for every study (the
//! paper's main table and ablations, and `crosta demo`), driven by a spec file
//! (`experiments/*.toml`, see [`spec`]). A cell is task × demo setting × train variant × arch ×
//! training seed; each is collected for (shared per task × demo), trained with periodic
//! validation, evaluated under every eval variant, and summarised over seeds in the report.
//!
//! Output directory (default `runs/experiments/<name>`): `data/` (datasets), `cells/` (one
//! directory per cell, see [`records`]), `sessions.json`, `results.json`, `report.md` and the
//! figures.

mod cell;
mod cell_run;
mod data;
mod figures;
pub(crate) mod machine;
mod progress;
mod records;
mod report;
mod restore;
mod results;
mod reuse;
mod runner;
mod spec;
mod state;
mod stats;
mod status;

pub use results::Results;
pub use runner::{run_experiment, RunOptions};
pub use spec::{Spec, SpecAdjust};

use anyhow::{Context, Result};
use cell_run::StopRules;
use std::path::{Path, PathBuf};

/// `crosta experiment …` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum ExperimentCmd {
    /// Collect, train, validate and evaluate every cell of SPEC (resumable), then write the
    /// report.
    Run(RunArgs),
    /// Table of cells (done / partial / pending), time spent and an estimate of what is left.
    Status(SpecArgs),
    /// (Re)write report.md, results.json and the figures from the finished cells.
    Report(SpecArgs),
    /// Write the done cells of a committed results.json into the output directory (records
    /// only, no checkpoints), so `run` on a new machine goes on where the study stood.
    Restore(RestoreArgs),
}

/// Options of `crosta experiment restore`.
#[derive(clap::Args, Debug)]
pub struct RestoreArgs {
    #[command(flatten)]
    pub target: SpecArgs,
    /// The results.json to restore from (e.g. experiments/results/<name>/results.json).
    #[arg(long, value_name = "FILE")]
    pub from: PathBuf,
}

/// SPEC and the output directory.
#[derive(clap::Args, Debug)]
pub struct SpecArgs {
    /// The experiment spec (TOML).
    pub spec: PathBuf,
    /// Output directory (default runs/experiments/<name>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
}

/// Options of `crosta experiment run`.
#[derive(clap::Args, Debug)]
pub struct RunArgs {
    #[command(flatten)]
    pub target: SpecArgs,
    /// Cells trained side by side, threads split between them (default: the spec's [run] jobs).
    #[arg(long, value_name = "J")]
    pub jobs: Option<usize>,
    /// Run only the cells of these architectures (comma-separated).
    #[arg(long, value_delimiter = ',', value_name = "ARCH,..")]
    pub only_archs: Option<Vec<String>>,
    /// Run only the cells of these tasks (comma-separated, as the spec writes them); only
    /// their datasets are collected.
    #[arg(long, value_delimiter = ',', value_name = "TASK,..")]
    pub only_tasks: Option<Vec<String>>,
    /// Copy finished cells and datasets with equal settings from these other experiments'
    /// output directories instead of training or collecting again (comma-separated; adds to
    /// the spec's `[run] reuse`).
    #[arg(long, value_delimiter = ',', value_name = "DIR,..")]
    pub reuse: Vec<PathBuf>,
    /// Run at most N cells in this invocation.
    #[arg(long, value_name = "N")]
    pub max_cells: Option<usize>,
    /// Test hook: stop each cell's training at step N (as an interruption would).
    #[arg(long, hide = true, value_name = "N")]
    pub stop_after_steps: Option<usize>,
    /// Test hook: stop a cell after N evaluation variants.
    #[arg(long, hide = true, value_name = "N")]
    pub stop_after_evals: Option<usize>,
}

/// `runs/experiments/<name>`.
pub fn default_out(spec: &Spec) -> PathBuf {
    Path::new("runs").join("experiments").join(&spec.name)
}

/// Writes `bytes` to `path` atomically (`crosta_models::atomic_file`), naming the file on error.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    crosta_models::atomic_file::write_atomic(path, bytes)
        .with_context(|| format!("writing {}", path.display()))
}

/// Rewrites `results.json`, the figures and `report.md` in `out` from the cells on disk.
pub fn write_report(spec: &Spec, out: &Path) -> Result<Results> {
    let results = results::gather(spec, out);
    let (figs, mut notes) = figures::figure_data(spec, &results);
    let drawn = match figures::draw(out, &figs) {
        Ok(files) => files,
        Err(e) => {
            notes.push(format!("figures could not be drawn: {e:#}"));
            Vec::new()
        }
    };
    records::write_json(&out.join(results::RESULTS_FILE), &results)?;
    let mut text = report::render(&results);
    if !drawn.is_empty() || !notes.is_empty() {
        text.push_str("\n## Figures\n\n");
        for f in &drawn {
            text.push_str(&format!("![{f}]({f})\n\n"));
        }
        for n in &notes {
            text.push_str(&format!("- {n}\n"));
        }
    }
    write_atomic(&out.join("report.md"), text.as_bytes())?;
    Ok(results)
}

/// Runs `crosta experiment …`.
pub fn run(cmd: &ExperimentCmd) -> Result<()> {
    match cmd {
        ExperimentCmd::Run(a) => {
            let spec = Spec::load(&a.target.spec)?;
            let opts = RunOptions {
                out: a.target.out.clone().unwrap_or_else(|| default_out(&spec)),
                jobs: a.jobs,
                only_archs: a.only_archs.clone(),
                only_tasks: a.only_tasks.clone(),
                reuse: a.reuse.clone(),
                max_cells: a.max_cells,
                stop: StopRules {
                    after_steps: a.stop_after_steps,
                    after_evals: a.stop_after_evals,
                },
            };
            if opts.jobs == Some(0) {
                anyhow::bail!("--jobs: expected at least 1");
            }
            run_experiment(&spec, &opts)?;
            Ok(())
        }
        ExperimentCmd::Status(a) => {
            let spec = Spec::load(&a.spec)?;
            let out = a.out.clone().unwrap_or_else(|| default_out(&spec));
            print!("{}", status::render(&spec, &out));
            Ok(())
        }
        ExperimentCmd::Restore(a) => {
            let spec = Spec::load(&a.target.spec)?;
            let out = a.target.out.clone().unwrap_or_else(|| default_out(&spec));
            let r = restore::restore(&spec, &out, &a.from)?;
            for id in &r.restored {
                eprintln!("restored {id}");
            }
            for id in &r.already_done {
                eprintln!("already done in {}: {id}", out.display());
            }
            for (id, why) in &r.refused {
                eprintln!("not restored: {id}: {why}");
            }
            eprintln!(
                "{} cells restored from {} into {} ({} already done, {} refused)",
                r.restored.len(),
                a.from.display(),
                out.display(),
                r.already_done.len(),
                r.refused.len()
            );
            Ok(())
        }
        ExperimentCmd::Report(a) => {
            let spec = Spec::load(&a.spec)?;
            let out = a.out.clone().unwrap_or_else(|| default_out(&spec));
            if !out.is_dir() {
                anyhow::bail!(
                    "--out: {} does not exist (run the experiment first)",
                    out.display()
                );
            }
            let r = write_report(&spec, &out)?;
            eprintln!(
                "{}/{} cells done{}; wrote {}/report.md and results.json",
                r.cells_done,
                r.cells_total,
                if r.complete { "" } else { " (PARTIAL)" },
                out.display()
            );
            Ok(())
        }
    }
}
