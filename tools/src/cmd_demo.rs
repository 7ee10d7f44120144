//! `crosta demo`: the main job on the embedded tasks — collect recovery-rich demonstrations,
//! train STA and its rivals, evaluate them on held-out seeds, and write a report.

use crate::plot;
use anyhow::{bail, Context, Result};
use crosta_models::config::{Arch, ModelConfig};
use crosta_models::data::Dataset;
use crosta_models::train::{read_metrics, TrainConfig, Trainer};
use crosta_models::{build_policy, StepMode};
use crosta_sim::collect_dataset::{collect_to_dataset, CollectOptions};
use crosta_sim::eval::{eval_base_seed, evaluate, EvalOptions, EvalReport};
use crosta_sim::{collect_episode, list_tasks, make_env, make_expert, EnvOptions, PerturbConfig};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Flags of `crosta demo`.
#[derive(clap::Args, Debug, Clone)]
pub struct DemoArgs {
    /// Small budget (≈ 3 minutes) that still collects, trains and evaluates for real.
    #[arg(long)]
    pub quick: bool,
    /// Output directory.
    #[arg(long, default_value = "runs/demo")]
    pub out: PathBuf,
    /// Tasks (comma-separated task ids).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "planar-peg,planar-recall"
    )]
    pub tasks: Vec<String>,
    /// Architectures to train (comma-separated): sta, xattn, nohist, sa, tcn, lstm.
    #[arg(long, value_delimiter = ',', default_value = "sta,xattn,nohist")]
    pub archs: Vec<String>,
    /// Demonstration episodes per task (default 1000; 200 with --quick).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Training steps per (task, arch), for every task (default: 3000 on the history task and 2000
    /// on the others, sized to the 15-minute budget; 400 with --quick).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Evaluation episodes per (task, arch) on held-out seeds (default 100; 20 with --quick).
    #[arg(long)]
    pub eval_episodes: Option<usize>,
    /// Learning rate for the small demo models.
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f32,
    /// Train every architecture with temporal masking (the trainer's default for sta). Off in the
    /// demo: within its short budget masking costs sta most of its success (measured on
    /// planar-recall, 1500 steps: 11% success unmasked vs 0% masked; see README).
    #[arg(long)]
    pub temporal_mask: bool,
    /// Seed for collection, initialisation and training.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Start from scratch: delete the output directory's earlier data and runs.
    #[arg(long)]
    pub fresh: bool,
}

struct Budget {
    episodes: usize,
    /// Training steps on the history task.
    history_steps: usize,
    /// Training steps on every other task.
    steps: usize,
    eval_episodes: usize,
}

impl Budget {
    /// Training steps per architecture on a task of `kind` (`history` or `precision`).
    fn steps_for(&self, kind: &str) -> usize {
        if kind == "history" {
            self.history_steps
        } else {
            self.steps
        }
    }
}

fn budget(a: &DemoArgs) -> Budget {
    // Sized to the budgets on 2 cores (default ≤ 15 min, quick ≤ 3 min) at today's speeds.
    // Training dominates: sta ≈ 20, xattn ≈ 19, nohist ≈ 25 steps/s on the idle 2-core machine
    // (small config) ⇒ ≈ 0.14 s per step count over the 3 archs of one task; collection and
    // evaluation take ≈ 1 minute. The history task gets the larger share: it is the one whose
    // result depends on history, and its success kept rising with steps (sta 11% at 1500, 39%
    // at 3000 steps in the measurements behind these budgets).
    let (e, hs, s, v) = if a.quick {
        (200, 400, 400, 20)
    } else {
        (1000, 3000, 2000, 100)
    };
    Budget {
        episodes: a.episodes.unwrap_or(e),
        history_steps: a.steps.unwrap_or(hs),
        steps: a.steps.unwrap_or(s),
        eval_episodes: a.eval_episodes.unwrap_or(v),
    }
}

fn stage(msg: &str) {
    eprintln!("\n== {msg}");
}

/// Runs the demo.
pub fn run(args: &DemoArgs) -> Result<()> {
    let b = budget(args);
    let known: Vec<String> = list_tasks().into_iter().map(|t| t.id.to_string()).collect();
    for t in &args.tasks {
        if !known.contains(t) {
            bail!(
                "--tasks: unknown task '{t}' (expected one of {})",
                known.join(", ")
            );
        }
    }
    let archs: Vec<Arch> = args
        .archs
        .iter()
        .map(|a| Arch::parse(a).map_err(|e| anyhow::anyhow!("--archs: {e}")))
        .collect::<Result<_>>()?;
    if args.fresh && args.out.exists() {
        std::fs::remove_dir_all(&args.out)
            .with_context(|| format!("removing {}", args.out.display()))?;
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let t0 = Instant::now();
    let mut results = BTreeMap::new();
    let mut rows: Vec<Value> = Vec::new();
    let mut loss_series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    let mut bars: Vec<(String, Vec<(String, f64)>)> = Vec::new();
    for task in &args.tasks {
        let info = list_tasks()
            .into_iter()
            .find(|t| t.id == task.as_str())
            .unwrap();
        let kind = info.kind.to_string();
        // 1. Demonstrations (resumable: an interrupted demo continues its collection).
        let data_dir = args.out.join("data").join(task);
        stage(&format!(
            "{task} ({kind}): collecting {} expert demonstrations with perturbations",
            b.episodes
        ));
        let copts = CollectOptions {
            episodes: b.episodes,
            seed: args.seed,
            perturb: PerturbConfig::default(),
            resume: data_dir.exists(),
            ..CollectOptions::default()
        };
        let tc = Instant::now();
        let stats = collect_to_dataset(task, &copts, &data_dir, &mut progress_line("collect"))
            .with_context(|| format!("collecting {task} into {}", data_dir.display()))?;
        end_progress();
        eprintln!(
            "   {} episodes, {} steps, demo success {:.0}%, perturbed steps {:.0}%, episodes with recovery {:.0}% ({:.1}s)",
            stats.episodes,
            stats.steps,
            100.0 * stats.expert_success_rate,
            100.0 * stats.perturbed_step_fraction,
            100.0 * stats.recovery_episode_fraction,
            tc.elapsed().as_secs_f64()
        );
        let ds =
            Dataset::open(&data_dir).with_context(|| format!("opening {}", data_dir.display()))?;
        // 2. The expert on the held-out evaluation seeds (clean view), for reference.
        let expert_rate = expert_success(task, b.eval_episodes)?;
        eprintln!("   expert on held-out seeds: {:.0}%", 100.0 * expert_rate);
        let mut policies = BTreeMap::new();
        let mut task_bars = vec![("expert".to_string(), expert_rate)];
        let steps = b.steps_for(&kind);
        for &arch in &archs {
            // 3. Train (small config).
            let name = arch.name();
            let run_dir = args.out.join("runs").join(format!("{task}-{name}"));
            stage(&format!(
                "{task}: training {name} (small config, {} steps)",
                steps
            ));
            let cfg = ModelConfig::small(arch);
            let policy = build_policy(&cfg, ds.spec(), args.seed)
                .with_context(|| format!("building {name}"))?;
            let tcfg = TrainConfig {
                steps: steps,
                lr: args.lr,
                warmup: (steps / 20).max(1),
                cosine: true,
                min_lr: args.lr * 0.05,
                seed: args.seed,
                ckpt_every: steps.max(1),
                val_every: steps.max(1),
                log_every: (steps / 60).max(1),
                temporal_mask: Some(args.temporal_mask),
                ..TrainConfig::default()
            };
            if run_dir.exists() {
                std::fs::remove_dir_all(&run_dir)
                    .with_context(|| format!("removing {}", run_dir.display()))?;
            }
            let tt = Instant::now();
            let mut trainer = Trainer::new(policy, &ds, tcfg, &run_dir)
                .with_context(|| format!("training {name} on {task}"))?;
            let summary = trainer
                .run(None)
                .with_context(|| format!("training {name} on {task}"))?;
            let train_s = tt.elapsed().as_secs_f64();
            eprintln!(
                "   final loss {:.4}, {:.1} steps/s, {:.0}s",
                summary.final_loss, summary.steps_per_s, train_s
            );
            let policy = trainer.into_policy();
            if let Ok(m) = read_metrics(&run_dir.join("metrics.jsonl")) {
                loss_series.push((
                    format!("{task}/{name}"),
                    m.iter()
                        .map(|r| (r.step as f64, r.loss.max(1e-8).log10()))
                        .collect(),
                ));
            }
            // 4. Evaluate on held-out seeds.
            stage(&format!(
                "{task}: evaluating {name} on {} held-out episodes",
                b.eval_episodes
            ));
            let eopts = EvalOptions {
                episodes: b.eval_episodes,
                seeds: vec![args.seed + 1000],
                // Incremental per-layer caches (the paper's Q/K/S caching): the fast path.
                step_mode: StepMode::Cached,
                num_envs: 16,
                ..EvalOptions::default()
            };
            let rep: EvalReport = evaluate(policy.as_ref(), task, &eopts)
                .with_context(|| format!("evaluating {name} on {task}"))?;
            let env_steps_per_s = rep.num_envs as f64 * 1e6
                / (rep.env_us_per_step + rep.policy_us_per_step).max(1e-9);
            eprintln!(
                "   success {:.0}%, object grasped in {:.0}% of episodes, mean length {:.0}, policy {:.0} µs / env {:.0} µs per batch step ({:.0} env steps/s)",
                100.0 * rep.success_rate,
                100.0 * rep.grasp_rate,
                rep.mean_episode_len,
                rep.policy_us_per_step,
                rep.env_us_per_step,
                env_steps_per_s
            );
            task_bars.push((name.to_string(), rep.success_rate));
            policies.insert(name.to_string(), json!(rep.success_rate));
            rows.push(json!({
                "task": task, "kind": kind, "arch": name, "success_rate": rep.success_rate,
                "eval_episodes": rep.episodes, "train_steps": summary.steps, "final_loss": summary.final_loss,
                "train_seconds": train_s, "train_steps_per_s": summary.steps_per_s,
                "rollout_env_steps_per_s": env_steps_per_s, "policy_us_per_step": rep.policy_us_per_step,
                "env_us_per_step": rep.env_us_per_step, "num_envs": rep.num_envs,
                "grasp_rate": rep.grasp_rate, "failure_counts": rep.failure_counts,
            }));
        }
        results.insert(
            task.clone(),
            json!({
                "kind": kind,
                "expert": expert_rate,
                "policies": policies,
                "dataset": serde_json::to_value(&stats).unwrap_or(Value::Null),
            }),
        );
        bars.push((task.clone(), task_bars));
    }
    let total_s = t0.elapsed().as_secs_f64();
    let results_json = json!({
        "tasks": results,
        "runs": rows,
        "settings": {
            "quick": args.quick, "episodes": b.episodes, "train_steps": b.steps, "history_train_steps": b.history_steps,
            "eval_episodes": b.eval_episodes, "lr": args.lr, "seed": args.seed, "temporal_mask": args.temporal_mask,
            "config": "small", "threads": rayon::current_num_threads(),
        },
        "total_seconds": total_s,
    });
    write_atomic(
        &args.out.join("results.json"),
        serde_json::to_string_pretty(&results_json)?.as_bytes(),
    )?;
    plot::bar_chart(&args.out.join("success.png"), &bars).context("writing success.png")?;
    if !loss_series.is_empty() {
        plot::line_chart(&args.out.join("loss.png"), &loss_series).context("writing loss.png")?;
    }
    let report = markdown_report(&results_json, &archs);
    write_atomic(&args.out.join("report.md"), report.as_bytes())?;
    println!("\n{report}");
    eprintln!(
        "wrote {}/report.md, results.json, success.png, loss.png ({:.0}s in all)",
        args.out.display(),
        total_s
    );
    Ok(())
}

/// Success rate of the privileged expert (no perturbation) on the evaluation seeds.
fn expert_success(task: &str, episodes: usize) -> Result<f64> {
    let mut env = make_env(task, &EnvOptions::default())?;
    let mut expert = make_expert(task)?;
    let clean = PerturbConfig {
        prob: 0.0,
        ..PerturbConfig::default()
    };
    let base = eval_base_seed(1000);
    let mut ok = 0;
    for i in 0..episodes {
        let ep = collect_episode(env.as_mut(), expert.as_mut(), &clean, base + i as u64)?;
        ok += ep.success as usize;
    }
    Ok(ok as f64 / episodes.max(1) as f64)
}

fn markdown_report(r: &Value, archs: &[Arch]) -> String {
    let mut s = String::new();
    s.push_str("# crosta demo\n\n");
    let st = &r["settings"];
    s.push_str(&format!(
        "Embedded planar tasks, state observations; {} demonstrations per task (with perturbations), \
         small config, {} training steps on the history task and {} on the others (temporal masking {}), \
         {} held-out evaluation episodes per cell, {} threads. Total {:.0} s.\n\n",
        st["episodes"], st["history_train_steps"], st["train_steps"],
        if st["temporal_mask"].as_bool().unwrap_or(false) { "on" } else { "off" },
        st["eval_episodes"], st["threads"], r["total_seconds"].as_f64().unwrap_or(0.0)
    ));
    s.push_str("## Success rate (held-out seeds)\n\n| task | kind | expert |");
    for a in archs {
        s.push_str(&format!(" {} |", a.name()));
    }
    s.push_str("\n|---|---|---|");
    for _ in archs {
        s.push_str("---|");
    }
    s.push('\n');
    if let Some(tasks) = r["tasks"].as_object() {
        for (task, t) in tasks {
            s.push_str(&format!(
                "| {task} | {} | {:.0}% |",
                t["kind"].as_str().unwrap_or(""),
                100.0 * t["expert"].as_f64().unwrap_or(0.0)
            ));
            for a in archs {
                match t["policies"][a.name()].as_f64() {
                    Some(v) => s.push_str(&format!(" {:.0}% |", 100.0 * v)),
                    None => s.push_str(" – |"),
                }
            }
            s.push('\n');
        }
    }
    s.push_str("\n## Partial progress (held-out episodes)\n\n| task | arch | object grasped | failure events |\n|---|---|---|---|\n");
    if let Some(rows) = r["runs"].as_array() {
        for x in rows {
            let failures = x["failure_counts"]
                .as_object()
                .map(|m| {
                    m.iter()
                        .map(|(k, v)| format!("{k} {v}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                })
                .filter(|f| !f.is_empty())
                .unwrap_or_else(|| "none".into());
            s.push_str(&format!(
                "| {} | {} | {:.0}% | {failures} |\n",
                x["task"].as_str().unwrap_or(""),
                x["arch"].as_str().unwrap_or(""),
                100.0 * x["grasp_rate"].as_f64().unwrap_or(0.0),
            ));
        }
    }
    s.push_str("\n## Training and rollouts\n\n| task | arch | train steps | final loss | train time (s) | steps/s | rollout env steps/s | policy µs / batch step |\n|---|---|---|---|---|---|---|---|\n");
    if let Some(rows) = r["runs"].as_array() {
        for x in rows {
            s.push_str(&format!(
                "| {} | {} | {} | {:.4} | {:.0} | {:.1} | {:.0} | {:.0} |\n",
                x["task"].as_str().unwrap_or(""),
                x["arch"].as_str().unwrap_or(""),
                x["train_steps"],
                x["final_loss"].as_f64().unwrap_or(f64::NAN),
                x["train_seconds"].as_f64().unwrap_or(0.0),
                x["train_steps_per_s"].as_f64().unwrap_or(0.0),
                x["rollout_env_steps_per_s"].as_f64().unwrap_or(0.0),
                x["policy_us_per_step"].as_f64().unwrap_or(0.0),
            ));
        }
    }
    s.push_str("\nCharts: `success.png` (success rate per task: expert, then each architecture), `loss.png` (log10 training loss per run).\n");
    s
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension(format!("tmp-{}", std::process::id()));
    std::fs::write(&tmp, bytes).with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("renaming {} to {}", tmp.display(), path.display()))?;
    Ok(())
}

fn progress_line(what: &'static str) -> impl FnMut(usize, usize) {
    let tty = std::io::stderr().is_terminal();
    let mut last = Instant::now();
    move |done, total| {
        if tty && (last.elapsed().as_millis() > 200 || done == total) {
            last = Instant::now();
            eprint!("\r   {what}: {done}/{total}");
            let _ = std::io::stderr().flush();
        }
    }
}

fn end_progress() {
    if std::io::stderr().is_terminal() {
        eprintln!();
    }
}
