//! `crosta bench train`: training-step time (forward + masked MSE + backward + clipping +
//! AdamW) per architecture and config, crosta vs the PyTorch twin (`tools/torch_twin.py
//! bench-train`) on the same checkpoint and the same batch, in the same run.
//!
//! Every row runs in its own child process so that its peak RSS (`VmHWM`, reported by the
//! child itself) belongs to that row alone: crosta rows re-invoke this binary as the hidden
//! `crosta bench train-one …`, torch rows run one `torch_twin.py bench-train` per row. The
//! crosta child builds the policy (seed 0), writes it and the batch to a temporary directory,
//! then times [`train_step`] — the trainer's own step: data-parallel chunks, masked MSE on
//! clean rows, clipping at 1.0, AdamW lr 8e-5 / weight decay 0.01 (the trainer defaults).
//! The torch child loads both files, so both sides train the same weights on the same inputs.
//!
//! Batch: B = 16 windows × L = 16 steps of the task's state observations (default
//! `planar-recall`, the embedded history task; `--task paper-state` = P 9, E 30, A 8 as in
//! `bench policy`). Random inputs; every 8th row is "perturbed" (left out of the loss); for
//! `sta` (whose trainer masks by default) each window gets the trainer's temporal mask.
//! Timing: warm-up steps, then the median over ≥ `min_reps` steps until `--budget` seconds.
//!
//! Torch children run with PyTorch's own OpenMP defaults; `OMP_WAIT_POLICY` set in the
//! environment passes through. Measured on this 2-core machine (sta, same run): the default
//! (unset) behaves like `ACTIVE` (small 70.8 / 66.9 ms, paper 1307 / 1309 ms); `PASSIVE` made
//! torch 1.4–3× slower (small 207 ms, paper 1809 ms) — an unfair baseline, so it is not the
//! default (until session 5 it was).

use crate::pyenv::{find_python, has_torch};
use anyhow::{bail, Context, Result};
use crosta_autograd::AdamW;
use crosta_core::io::SafeWriter;
use crosta_core::{EnvSpec, TensorU8};
use crosta_models::train::{synthetic_batch, temporal_mask, train_step, TrainConfig};
use crosta_models::{build_policy, save_policy, Arch, ModelConfig};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

/// Windows per batch (paper default).
const BATCH: usize = 16;
/// Steps per window (L = k + 1 = 16).
const WINDOW: usize = 16;
/// Every this many rows one is left out of the loss (a "perturbed" step).
const UNCLEAN_EVERY: usize = 8;
/// Seed of the batch and of the temporal masks.
const BATCH_SEED: u64 = 7;
/// The OpenMP variable that sets how torch's idle threads wait (see the module doc).
const OMP_WAIT: &str = "OMP_WAIT_POLICY";

/// Options of `crosta bench train`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Write the JSON rows to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Architectures (comma-separated; default all six: sta,xattn,nohist,sa,tcn,lstm).
    #[arg(long, value_delimiter = ',')]
    pub archs: Vec<String>,
    /// Model presets (comma-separated: small, paper).
    #[arg(long, value_delimiter = ',', default_value = "small,paper")]
    pub configs: Vec<String>,
    /// Threads on both sides: crosta's rayon pool and data-parallel chunks,
    /// torch.set_num_threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Seconds of timed steps per row (at least the minimum reps are always taken).
    #[arg(long, default_value_t = 3.0)]
    pub budget: f64,
    /// Minimum timed steps per row [default: 5 for small, 3 for paper].
    #[arg(long)]
    pub min_reps: Option<usize>,
    /// Warm-up steps per row before timing [default: 2 for small, 1 for paper].
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Task whose observation spec is used (a registry id), or `paper-state` (P 9, E 30, A 8).
    #[arg(long, default_value = "planar-recall")]
    pub task: String,
    /// Skip the PyTorch rows.
    #[arg(long)]
    pub no_torch: bool,
    /// Repeat the whole measurement this many times (each round runs every crosta row next
    /// to its torch row). Reported: per row the median over rounds, and per arch/config the
    /// median and range of the rounds' own crosta/torch ratios (the machine's speed drifts
    /// between rounds, a pair within one round shares its phase).
    #[arg(long, default_value_t = 1)]
    pub rounds: usize,
    /// Virtualenv with PyTorch (default: $CROSTA_VENV, then ~/.cache/crosta/maniskill-venv).
    #[arg(long)]
    pub venv: Option<PathBuf>,
}

/// Options of the hidden `crosta bench train-one` (one crosta row, run as a child process).
#[derive(clap::Args, Debug, Clone)]
pub struct OneArgs {
    /// Architecture.
    #[arg(long)]
    pub arch: String,
    /// Model preset (small, paper).
    #[arg(long)]
    pub config: String,
    /// Task id or `paper-state`.
    #[arg(long, default_value = "planar-recall")]
    pub task: String,
    /// Data-parallel chunks (the rayon pool size comes from RAYON_NUM_THREADS).
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Seconds of timed steps.
    #[arg(long, default_value_t = 3.0)]
    pub budget: f64,
    /// Minimum timed steps.
    #[arg(long, default_value_t = 3)]
    pub min_reps: usize,
    /// Warm-up steps.
    #[arg(long, default_value_t = 1)]
    pub warmup: usize,
    /// Write the initial policy checkpoint here (for the torch row).
    #[arg(long)]
    pub save_ckpt: Option<PathBuf>,
    /// Write the batch here (for the torch row): proprio, extero, extero_present, targets,
    /// row_mask.
    #[arg(long)]
    pub save_batch: Option<PathBuf>,
}

/// One JSON row.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct Row {
    /// Architecture name.
    pub arch: String,
    /// Config label (`paper`, `small`).
    pub config: String,
    /// `crosta` or `torch`.
    #[serde(rename = "impl")]
    pub imp: String,
    /// Median wall-clock milliseconds of one training step.
    pub median_ms: f64,
    /// Peak resident set size of the row's process in MiB (null where unknown).
    pub peak_rss_mb: Option<f64>,
    /// Where it ran (CPU model, crosta's kernel path).
    #[serde(flatten)]
    pub on: crate::experiment::machine::RunOn,
}

/// The observation spec of `task`: a registry id, or `paper-state`.
pub(crate) fn task_spec(task: &str) -> Result<EnvSpec> {
    if task == "paper-state" {
        return Ok(EnvSpec::paper_state("paper-state"));
    }
    let env = crosta_sim::make_env(task, &crosta_sim::EnvOptions::default())
        .with_context(|| format!("--task {task}"))?;
    Ok(env.spec().clone())
}

/// Peak RSS of this process in MiB (`VmHWM` of /proc/self/status; None where unavailable).
fn peak_rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Median of `v` (sorted in place); 0 for an empty slice.
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// Entry point of the hidden `bench train-one`: times one crosta row, prints it as JSON.
pub fn run_one(a: OneArgs) -> Result<()> {
    let arch = Arch::parse(&a.arch)?;
    let cfg = ModelConfig::preset(&a.config, arch)?;
    let spec = task_spec(&a.task)?;
    let mut policy = build_policy(&cfg, &spec, 0)?;
    let mut batch = synthetic_batch(&spec, BATCH, WINDOW, BATCH_SEED);
    for (i, m) in batch.row_mask.iter_mut().enumerate() {
        if i % UNCLEAN_EVERY == UNCLEAN_EVERY - 1 {
            *m = 0.0;
        }
    }
    let tc = TrainConfig::default();
    if tc.masking_for(arch) {
        for w in 0..BATCH {
            if let Some((s, k)) = temporal_mask(BATCH_SEED, w as u64, WINDOW, tc.mask_prob) {
                for p in &mut batch.seq.extero_present[w * WINDOW + s..w * WINDOW + s + k] {
                    *p = false;
                }
            }
        }
    }
    if let Some(path) = &a.save_ckpt {
        save_policy(path, policy.as_ref(), &BTreeMap::new())
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if let Some(path) = &a.save_batch {
        let present = TensorU8::from_vec(
            batch.seq.extero_present.iter().map(|&p| p as u8).collect(),
            &[BATCH, WINDOW],
        );
        let mask = crosta_core::Tensor::from_vec(batch.row_mask.clone(), &[BATCH, WINDOW]);
        let mut w = SafeWriter::new()
            .f32("proprio", &batch.seq.proprio)
            .f32("targets", &batch.targets)
            .f32("row_mask", &mask)
            .u8("extero_present", &present);
        if let Some(e) = &batch.seq.extero {
            w = w.f32("extero", e);
        }
        w.write_atomic(path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    let mut opt = AdamW::new(tc.lr).with_weight_decay(tc.weight_decay);
    let threads = a.threads.max(1);
    let mut step = 0usize;
    let mut first_loss = None;
    let mut one = || -> Result<()> {
        step += 1;
        let st = train_step(
            policy.as_mut(),
            &mut opt,
            &batch,
            threads,
            tc.clip,
            tc.lr,
            step,
        )?;
        // Reported on stderr to cross-check the torch twin's loss on the same batch.
        first_loss.get_or_insert(st.loss);
        Ok(())
    };
    for _ in 0..a.warmup {
        one()?;
    }
    let mut ts = Vec::new();
    let start = Instant::now();
    while ts.len() < a.min_reps.max(1)
        || (start.elapsed().as_secs_f64() < a.budget && ts.len() < 500)
    {
        let t0 = Instant::now();
        one()?;
        ts.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    if let Some(l) = first_loss {
        eprintln!("first step loss {l}");
    }
    let row = Row {
        on: crate::experiment::machine::RunOn::here(),
        arch: arch.name().into(),
        config: a.config.clone(),
        imp: "crosta".into(),
        median_ms: median(&mut ts),
        peak_rss_mb: peak_rss_mb(),
    };
    println!("{}", serde_json::to_string(&row)?);
    Ok(())
}

fn twin_script() -> Option<PathBuf> {
    let mut c: Vec<PathBuf> = Vec::new();
    if let Ok(p) = std::env::var("CROSTA_TORCH_TWIN") {
        c.push(p.into());
    }
    c.push("tools/torch_twin.py".into());
    c.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("torch_twin.py"));
    c.into_iter().find(|p| p.exists())
}

/// Runs `cmd`, returns the last stdout line that parses as a [`Row`]; errors carry the
/// child's last stderr line.
fn child_row(mut cmd: Command, what: &str) -> Result<Row> {
    let out = cmd
        .output()
        .with_context(|| format!("cannot start {what}"))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "{what} failed ({}): {}",
            out.status,
            err.lines()
                .rev()
                .find(|l| !l.trim().is_empty())
                .unwrap_or("")
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .with_context(|| format!("{what} printed no JSON row"))?;
    serde_json::from_str(line).with_context(|| format!("{what}: bad JSON row {line}"))
}

fn fmt_ms(r: Option<&Row>) -> String {
    r.map_or("-".into(), |r| format!("{:.1}", r.median_ms))
}

fn fmt_mb(r: Option<&Row>) -> String {
    r.and_then(|r| r.peak_rss_mb)
        .map_or("-".into(), |m| format!("{m:.0}"))
}

/// The rounds' rows combined: per (arch, config, impl) the median over rounds of the median
/// step time, and the largest peak RSS.
fn combine_rounds(rounds: &[Vec<Row>]) -> Vec<Row> {
    let mut out: Vec<Row> = Vec::new();
    for r in rounds.iter().flatten() {
        if out
            .iter()
            .any(|o| o.arch == r.arch && o.config == r.config && o.imp == r.imp)
        {
            continue;
        }
        let same: Vec<&Row> = rounds
            .iter()
            .flatten()
            .filter(|o| o.arch == r.arch && o.config == r.config && o.imp == r.imp)
            .collect();
        let mut ms: Vec<f64> = same.iter().map(|o| o.median_ms).collect();
        let rss = same
            .iter()
            .filter_map(|o| o.peak_rss_mb)
            .fold(None, |m: Option<f64>, x| Some(m.map_or(x, |m| m.max(x))));
        out.push(Row {
            on: crate::experiment::machine::RunOn::here(),
            median_ms: median(&mut ms),
            peak_rss_mb: rss,
            ..r.clone()
        });
    }
    out
}

/// crosta / torch time of (arch, config) in each round that has both rows.
fn round_ratios(rounds: &[Vec<Row>], arch: &str, config: &str) -> Vec<f64> {
    rounds
        .iter()
        .filter_map(|rows| {
            let find = |imp: &str| {
                rows.iter()
                    .find(|r| r.config == config && r.arch == arch && r.imp == imp)
            };
            match (find("crosta"), find("torch")) {
                (Some(c), Some(t)) if t.median_ms > 0.0 => Some(c.median_ms / t.median_ms),
                _ => None,
            }
        })
        .collect()
}

fn print_table(rounds: &[Vec<Row>]) {
    let rows = combine_rounds(rounds);
    let several = rounds.len() > 1;
    println!(
        "{:<7} {:<6} {:>12} {:>12} {:>8} {:>10} {:>10}{}",
        "arch",
        "config",
        "crosta ms",
        "torch ms",
        "ratio",
        "crosta MB",
        "torch MB",
        if several { "  ratio range" } else { "" }
    );
    let mut keys: Vec<(String, String)> = Vec::new();
    for r in &rows {
        let k = (r.config.clone(), r.arch.clone());
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    for (config, arch) in keys {
        let find = |imp: &str| {
            rows.iter()
                .find(|r| r.config == config && r.arch == arch && r.imp == imp)
        };
        let (c, t) = (find("crosta"), find("torch"));
        let mut ratios = round_ratios(rounds, &arch, &config);
        let range = match ratios
            .iter()
            .copied()
            .fold(None, |m: Option<(f64, f64)>, x| {
                Some(m.map_or((x, x), |(lo, hi)| (lo.min(x), hi.max(x))))
            }) {
            Some((lo, hi)) if several => format!("  {lo:.2}–{hi:.2}"),
            _ => String::new(),
        };
        let ratio = if ratios.is_empty() {
            "-".into()
        } else {
            format!("{:.2}", median(&mut ratios))
        };
        println!(
            "{:<7} {:<6} {:>12} {:>12} {:>8} {:>10} {:>10}{range}",
            arch,
            config,
            fmt_ms(c),
            fmt_ms(t),
            ratio,
            fmt_mb(c),
            fmt_mb(t)
        );
    }
    println!(
        "ratio = crosta / torch median step time{} (issue 5 floors for sta: paper ≤ 0.8, small ≤ 0.5)",
        if several {
            ", median over rounds of each round's own ratio"
        } else {
            ""
        }
    );
}

/// Entry point of `crosta bench train`.
pub fn run(args: Args) -> Result<()> {
    let archs: Vec<Arch> = if args.archs.is_empty() {
        Arch::ALL.to_vec()
    } else {
        args.archs
            .iter()
            .map(|a| Arch::parse(a).with_context(|| format!("--archs {a}")))
            .collect::<Result<_>>()?
    };
    for c in &args.configs {
        ModelConfig::preset(c, Arch::Sta).with_context(|| format!("--configs {c}"))?;
    }
    if args.threads == 0 {
        bail!("--threads must be ≥ 1");
    }
    if args.rounds == 0 {
        bail!("--rounds must be ≥ 1");
    }
    if !(args.budget.is_finite() && args.budget >= 0.0) {
        bail!(
            "--budget must be a number of seconds ≥ 0, found {}",
            args.budget
        );
    }
    let spec = task_spec(&args.task)?;
    eprintln!(
        "spec {}: P {}, E {}, A {}; batch {BATCH} x {WINDOW} steps; {} threads",
        args.task, spec.proprio_dim, spec.extero_dim, spec.action_dim, args.threads
    );
    if !args.no_torch {
        let policy = std::env::var(OMP_WAIT).unwrap_or_else(|_| "unset (torch default)".into());
        eprintln!("torch children: {OMP_WAIT}={policy}");
    }
    let exe = std::env::current_exe().context("cannot locate the crosta executable")?;
    let twin = if args.no_torch {
        None
    } else {
        let py = find_python(args.venv.as_deref()).filter(|p| has_torch(p));
        match (py, twin_script()) {
            (Some(py), Some(script)) => Some((py, script)),
            (None, _) => {
                eprintln!(
                    "note: no python with torch found: torch rows skipped, crosta rows only (--venv / $CROSTA_VENV)"
                );
                None
            }
            (_, None) => {
                eprintln!(
                    "note: tools/torch_twin.py not found (set CROSTA_TORCH_TWIN): crosta rows only"
                );
                None
            }
        }
    };
    let dir = std::env::temp_dir().join(format!("crosta-bench-train-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut rounds = Vec::new();
    for round in 0..args.rounds {
        if args.rounds > 1 {
            eprintln!("round {} of {}", round + 1, args.rounds);
        }
        let result = run_rows(&args, &archs, &exe, twin.as_ref(), &dir);
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&dir);
        }
        rounds.push(result?);
    }
    let _ = std::fs::remove_dir_all(&dir);
    print_table(&rounds);
    let rows = combine_rounds(&rounds);
    match &twin {
        None => println!("(torch rows skipped: PyTorch unavailable or --no-torch)"),
        Some(_) => println!(
            "torch: {} threads, {OMP_WAIT}={}",
            args.threads,
            std::env::var(OMP_WAIT).unwrap_or_else(|_| "unset (torch default)".into())
        ),
    }
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {} rows to {}", rows.len(), path.display());
    }
    Ok(())
}

/// All rows: per config and arch a crosta child, then (if available) a torch child.
fn run_rows(
    args: &Args,
    archs: &[Arch],
    exe: &Path,
    twin: Option<&(PathBuf, PathBuf)>,
    dir: &Path,
) -> Result<Vec<Row>> {
    let mut rows = Vec::new();
    let mut torch_ok = twin.is_some();
    for config in &args.configs {
        let paper = config == "paper";
        let min_reps = args.min_reps.unwrap_or(if paper { 3 } else { 5 });
        let warmup = args.warmup.unwrap_or(if paper { 1 } else { 2 });
        for &arch in archs {
            let ckpt = dir.join(format!("{}-{config}.safetensors", arch.name()));
            let batch = dir.join(format!("{}-{config}.batch.safetensors", arch.name()));
            let mut cmd = Command::new(exe);
            cmd.args([
                "bench",
                "train-one",
                "--arch",
                arch.name(),
                "--config",
                config,
            ])
            .args(["--task", &args.task])
            .args(["--threads", &args.threads.to_string()])
            .args(["--budget", &args.budget.to_string()])
            .args(["--min-reps", &min_reps.to_string()])
            .args(["--warmup", &warmup.to_string()])
            .env("RAYON_NUM_THREADS", args.threads.to_string());
            if torch_ok {
                cmd.arg("--save-ckpt")
                    .arg(&ckpt)
                    .arg("--save-batch")
                    .arg(&batch);
            }
            let r = child_row(
                cmd,
                &format!("crosta bench train-one ({} {config})", arch.name()),
            )?;
            eprintln!(
                "{} {config} crosta: {:.1} ms, peak {}",
                r.arch,
                r.median_ms,
                fmt_mb(Some(&r)) + " MB"
            );
            rows.push(r);
            if let (true, Some((py, script))) = (torch_ok, twin) {
                let mut cmd = Command::new(py);
                cmd.arg(script)
                    .arg("bench-train")
                    .arg("--ckpt")
                    .arg(&ckpt)
                    .arg("--inputs")
                    .arg(&batch)
                    .args(["--label", config])
                    .args(["--threads", &args.threads.to_string()])
                    .args(["--budget", &args.budget.to_string()])
                    .args(["--min-reps", &min_reps.to_string()])
                    .args(["--warmup", &warmup.to_string()]);
                match child_row(
                    cmd,
                    &format!("torch_twin.py bench-train ({} {config})", arch.name()),
                ) {
                    Ok(t) => {
                        eprintln!(
                            "{} {config} torch: {:.1} ms, peak {}",
                            t.arch,
                            t.median_ms,
                            fmt_mb(Some(&t)) + " MB"
                        );
                        rows.push(t);
                    }
                    Err(e) => {
                        eprintln!("note: torch rows skipped from here on: {e:#}");
                        torch_ok = false;
                    }
                }
            }
            let _ = std::fs::remove_file(&ckpt);
            let _ = std::fs::remove_file(&batch);
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(arch: &str, imp: &str, ms: f64, rss: f64) -> Row {
        Row {
            on: crate::experiment::machine::RunOn::here(),
            arch: arch.into(),
            config: "small".into(),
            imp: imp.into(),
            median_ms: ms,
            peak_rss_mb: Some(rss),
        }
    }

    #[test]
    fn rounds_combine_to_medians_and_per_round_ratios() {
        let rounds = vec![
            vec![
                row("sta", "crosta", 30.0, 70.0),
                row("sta", "torch", 60.0, 700.0),
            ],
            vec![
                row("sta", "crosta", 50.0, 72.0),
                row("sta", "torch", 80.0, 710.0),
            ],
            vec![
                row("sta", "crosta", 40.0, 71.0),
                row("sta", "torch", 100.0, 705.0),
            ],
        ];
        let rows = combine_rounds(&rounds);
        assert_eq!(rows.len(), 2);
        assert_eq!((rows[0].imp.as_str(), rows[0].median_ms), ("crosta", 40.0));
        assert_eq!(rows[0].peak_rss_mb, Some(72.0));
        assert_eq!((rows[1].imp.as_str(), rows[1].median_ms), ("torch", 80.0));
        // Each round's own ratio, not the ratio of the medians (0.5).
        let r = round_ratios(&rounds, "sta", "small");
        assert_eq!(r, vec![0.5, 0.625, 0.4]);
        assert!(round_ratios(&rounds, "lstm", "small").is_empty());
    }

    #[test]
    fn median_takes_the_middle_of_sorted_values() {
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 3.0, 2.0]), 3.0);
        assert_eq!(median(&mut []), 0.0);
    }

    #[test]
    fn task_specs_resolve_and_unknown_tasks_fail() {
        let p = task_spec("paper-state").unwrap();
        assert_eq!((p.proprio_dim, p.extero_dim, p.action_dim), (9, 30, 8));
        let r = task_spec("planar-recall").unwrap();
        assert!(r.extero_dim > 0 && r.cameras.is_empty());
        let e = task_spec("no-such-task").unwrap_err();
        assert!(format!("{e:#}").contains("no-such-task"), "{e:#}");
    }

    #[test]
    fn rows_serialize_with_the_issue_field_names() {
        let r = Row {
            on: crate::experiment::machine::RunOn::here(),
            arch: "sta".into(),
            config: "small".into(),
            imp: "crosta".into(),
            median_ms: 1.5,
            peak_rss_mb: Some(10.0),
        };
        let v: serde_json::Value = serde_json::to_value(&r).unwrap();
        for k in ["arch", "config", "impl", "median_ms", "peak_rss_mb"] {
            assert!(v.get(k).is_some(), "missing {k} in {v}");
        }
        assert!(peak_rss_mb().is_none_or(|m| m > 0.0));
    }
}
