//! `crosta dataset …`: inspect demonstration datasets (`crosta dataset stats DIR [--json]`).
//! Errors come from `crosta_models` and name the file and what is wrong with it.

use crosta_models::data::{Dataset, DatasetStats};
use std::path::PathBuf;

/// `crosta dataset …` subcommands.
#[derive(clap::Subcommand)]
pub enum DatasetCmd {
    /// Summary statistics of a dataset directory: a table, or one JSON object with --json.
    Stats {
        /// The dataset directory (the one holding manifest.json).
        dir: PathBuf,
        /// Print the statistics as JSON (keys: episodes, steps, expert_success_rate,
        /// perturbed_step_fraction, recovery_episode_fraction, mean_episode_len).
        #[arg(long)]
        json: bool,
    },
}

/// Runs one `crosta dataset` subcommand.
pub fn run(cmd: &DatasetCmd) -> anyhow::Result<()> {
    match cmd {
        DatasetCmd::Stats { dir, json } => {
            let ds = Dataset::open(dir)?;
            let stats = DatasetStats::of(&ds);
            if *json {
                println!("{}", serde_json::to_string_pretty(&stats.to_json())?);
            } else {
                let m = ds.manifest();
                println!("{:<27}{}", "dataset", dir.display());
                println!(
                    "{:<27}{} ({}, {})",
                    "task", m.task, m.backend, m.control_mode
                );
                println!(
                    "{:<27}{} ({})",
                    "shards",
                    m.shards.len(),
                    if m.finished {
                        "finished"
                    } else {
                        "collection in progress or interrupted"
                    }
                );
                println!("{stats}");
            }
            Ok(())
        }
    }
}
