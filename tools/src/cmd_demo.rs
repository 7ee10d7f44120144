//! `crosta demo`: the main job — the experiment `experiments/demo.toml` (or
//! `experiments/demo-quick.toml` with `--quick`), embedded into the binary, run by the
//! experiment runner into `runs/demo`: collect recovery-rich demonstrations on the embedded
//! tasks, train STA and its rivals over several seeds, evaluate them, write the report.

use crate::experiment::{run_experiment, RunOptions, Spec, SpecAdjust};
use anyhow::{Context, Result};
use std::path::PathBuf;

/// The demo spec.
const DEMO_SPEC: &str = include_str!("../../experiments/demo.toml");
/// The `--quick` spec (a few minutes on 2 cores, still collect → train → evaluate).
const QUICK_SPEC: &str = include_str!("../../experiments/demo-quick.toml");

/// Flags of `crosta demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Small budget (experiments/demo-quick.toml) that still collects, trains and evaluates.
    #[arg(long)]
    pub quick: bool,
    /// Output directory (resumable: an interrupted demo continues where it stopped).
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Tasks (comma-separated), instead of the spec's.
    #[arg(long, value_delimiter = ',')]
    pub tasks: Option<Vec<String>>,
    /// Architectures (comma-separated), instead of the spec's: sta, xattn, nohist, sa, tcn, lstm.
    #[arg(long, value_delimiter = ',')]
    pub archs: Option<Vec<String>>,
    /// Added to every seed of the spec (collection, training, validation, evaluation).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Cells trained side by side (default: the spec's).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Start from scratch: delete the output directory first.
    #[arg(long)]
    pub fresh: bool,
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let (text, origin) = if args.quick {
        (QUICK_SPEC, "experiments/demo-quick.toml (embedded)")
    } else {
        (DEMO_SPEC, "experiments/demo.toml (embedded)")
    };
    let adjust = SpecAdjust {
        tasks: args.tasks.clone(),
        archs: args.archs.clone(),
        seed_offset: args.seed,
    };
    let spec = Spec::parse(text, origin, &adjust)?;
    if args.jobs == Some(0) {
        anyhow::bail!("--jobs: expected at least 1");
    }
    if args.fresh && args.out.exists() {
        std::fs::remove_dir_all(&args.out)
            .with_context(|| format!("removing {}", args.out.display()))?;
    }
    let opts = RunOptions {
        out: args.out.clone(),
        jobs: args.jobs,
        ..RunOptions::default()
    };
    run_experiment(&spec, &opts)?;
    let report = std::fs::read_to_string(args.out.join("report.md"))
        .with_context(|| format!("reading {}/report.md", args.out.display()))?;
    println!("\n{report}");
    Ok(())
}
