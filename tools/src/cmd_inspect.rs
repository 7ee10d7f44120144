//! `crosta inspect`: parameter counts per module of one architecture (or all six) at a model
//! configuration for an environment's observation spec, next to the paper's reported sizes.

use crate::bench_train::task_spec;
use anyhow::{Context, Result};
use crosta_models::config::{Arch, ModelConfig};
use crosta_models::{build_policy, param_report};

/// Options of `crosta inspect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Model configuration: `small`, `paper`, or a TOML file of overrides.
    #[arg(long, default_value = "paper")]
    config: String,
    /// Architecture (sta, xattn, nohist, sa, tcn, lstm) or `all`.
    #[arg(long, default_value = "all")]
    arch: String,
    /// Environment whose observation spec sizes the encoder: a task id (e.g. planar-recall) or
    /// `paper-state` (proprio 9, extero 30, action 8, the paper's state-observation setting).
    #[arg(long, default_value = "paper-state")]
    env: String,
    /// Also write the counts as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    json: Option<std::path::PathBuf>,
}

/// Parameter counts the paper reports (its Table of model sizes), by our arch name.
fn paper_count(arch: Arch) -> Option<f64> {
    match arch {
        Arch::Tcn => Some(9.7e6),
        Arch::Lstm => Some(10.4e6),
        Arch::Xattn => Some(21.2e6),
        Arch::Sa => Some(17.0e6),
        Arch::Sta => Some(23.3e6),
        Arch::Nohist => None,
    }
}

/// Runs `crosta inspect`.
pub fn run(a: &Args) -> Result<()> {
    let archs: Vec<Arch> = if a.arch == "all" {
        Arch::ALL.to_vec()
    } else {
        vec![Arch::parse(&a.arch).map_err(|e| anyhow::anyhow!("--arch: {e}"))?]
    };
    let spec = task_spec(&a.env)?;
    // The paper's sizes are for its own configuration only.
    let paper = |arch| (a.config == "paper").then(|| paper_count(arch)).flatten();
    let mut rows = Vec::new();
    for arch in archs {
        let cfg = ModelConfig::from_preset_or_file(&a.config, arch)
            .with_context(|| format!("--config {}", a.config))?;
        let policy =
            build_policy(&cfg, &spec, 0).with_context(|| format!("building {}", arch.name()))?;
        let report = param_report(&*policy);
        let total = report.last().map(|r| r.1).unwrap_or(0);
        println!(
            "{} ({} config, env {}): {:.2}M parameters{}",
            arch.name(),
            a.config,
            spec.task,
            total as f64 / 1e6,
            paper(arch)
                .map(|p| format!(" (paper: {:.1}M)", p / 1e6))
                .unwrap_or_default()
        );
        for (module, n) in &report[..report.len().saturating_sub(1)] {
            println!("  {module:<12} {n:>11}  ({:.2}M)", *n as f64 / 1e6);
        }
        rows.push(serde_json::json!({
            "arch": arch.name(),
            "config": a.config,
            "env": spec.task,
            "total": total,
            "paper_total": paper(arch),
            "modules": report[..report.len().saturating_sub(1)]
                .iter()
                .map(|(m, n)| serde_json::json!({"module": m, "params": n}))
                .collect::<Vec<_>>(),
        }));
    }
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&rows)? + "\n";
        crosta_models::atomic_file::write_atomic(path, text.as_bytes())
            .with_context(|| format!("--json: writing {}", path.display()))?;
    }
    Ok(())
}
