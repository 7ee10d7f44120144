//! `crosta dataset …`: inspect demonstration datasets (`crosta dataset stats DIR [--json]`) and
//! import ManiSkill trajectory files (`crosta dataset import-maniskill FILE.h5 --out DIR`, with
//! the `maniskill` feature).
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
    /// Convert a ManiSkill trajectory file (FILE.h5 + FILE.json, pd_joint_delta_pos actions)
    /// into a dataset directory (needs a build with --features maniskill).
    ImportManiskill {
        /// The .h5 file (its JSON sidecar must sit next to it).
        file: PathBuf,
        /// Dataset directory to create.
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Episodes per shard file.
        #[arg(long, default_value_t = 50, value_name = "N")]
        episodes_per_shard: usize,
    },
}

/// Runs one `crosta dataset` subcommand.
pub fn run(cmd: &DatasetCmd) -> anyhow::Result<()> {
    match cmd {
        DatasetCmd::ImportManiskill {
            file,
            out,
            episodes_per_shard,
        } => import_maniskill(file, out, *episodes_per_shard),
        DatasetCmd::Stats { dir, json } => {
            let ds = Dataset::open(dir)?;
            ds.check_all_finite()?;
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

#[cfg(feature = "maniskill")]
fn import_maniskill(
    file: &std::path::Path,
    out: &std::path::Path,
    episodes_per_shard: usize,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let stats = crosta_sim::maniskill::import::import_h5(file, out, episodes_per_shard)
        .with_context(|| format!("importing {} into {}", file.display(), out.display()))?;
    println!("{:<27}{}", "dataset", out.display());
    println!("{stats}");
    Ok(())
}

#[cfg(not(feature = "maniskill"))]
fn import_maniskill(
    _file: &std::path::Path,
    _out: &std::path::Path,
    _episodes_per_shard: usize,
) -> anyhow::Result<()> {
    anyhow::bail!(
        "import-maniskill needs ManiSkill support: rebuild with `cargo build --release -p crosta-tools --features maniskill`"
    )
}
