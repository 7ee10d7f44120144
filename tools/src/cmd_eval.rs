//! `crosta eval`: success rate of a policy checkpoint by rollouts on an embedded or ManiSkill
//! task (`--env maniskill:StackCube-v1`, maniskill feature), per evaluation seed, with optional
//! masked inference / shorter history; table and JSON report.

use anyhow::{bail, Context, Result};
use crosta_sim::eval::{episode_step_limit, evaluate, parse_step_mode, EvalOptions};
use std::path::PathBuf;

/// Options of `crosta eval`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Policy checkpoint (.safetensors written by `crosta train`).
    #[arg(long, value_name = "FILE")]
    ckpt: PathBuf,
    /// Task id.
    #[arg(long, default_value = "planar-peg")]
    env: String,
    /// Episodes per evaluation seed.
    #[arg(long, default_value_t = 100, value_name = "N")]
    episodes: usize,
    /// Evaluation seeds, comma-separated (seed s uses env seeds 2^40 + s·2^24 + j).
    #[arg(
        long,
        default_value = "0,1,2",
        value_delimiter = ',',
        value_name = "S,.."
    )]
    seeds: Vec<u64>,
    /// Override of the task's step limit (ManiSkill tasks default to the limit the policy's
    /// demonstrations were collected with, e.g. 200 for StackCube, not ManiSkill's 50).
    #[arg(long, value_name = "N")]
    max_steps: Option<usize>,
    /// The paper's masked inference: drop exteroceptive input for runs of up to 15 steps.
    #[arg(long)]
    mask_exteroceptive: bool,
    /// Evaluate with history K (≤ the trained history).
    #[arg(long, value_name = "K")]
    history: Option<usize>,
    /// Environments stepped together.
    #[arg(long, default_value_t = 8, value_name = "B")]
    num_envs: usize,
    /// ManiSkill tasks: worker processes the envs run in [default: one per core, up to
    /// --num-envs]; 0 = step them one after another in this process.
    #[arg(long, value_name = "W")]
    workers: Option<usize>,
    /// Where ManiSkill physics runs: cpu (worker processes / in-process) or gpu (ManiSkill's
    /// batched GPU simulation, all --num-envs envs in one process; needs CUDA).
    #[arg(long, default_value = "cpu", value_name = "cpu|gpu")]
    sim_backend: String,
    /// Which env slot runs which episode: fixed (episode j on slot j mod --num-envs, the
    /// default and every result recorded so far) or dynamic (the next episode to a free slot:
    /// the batch stays full, so worker processes stay busy; other episodes-on-slots, hence on
    /// ManiSkill other outcomes than fixed, the same for any --workers).
    #[arg(long, default_value = "fixed", value_name = "fixed|dynamic")]
    schedule: String,
    /// Transformer step mode: exact (window recompute) or cached (incremental).
    #[arg(long, default_value = "exact", value_name = "MODE")]
    step_mode: String,
    /// Cached steps in bf16 (sta, nohist, xattn; weights, and on AMX CPUs activations, rounded
    /// to bf16; actions within ~2e-3 of f32); needs `--step-mode cached`.
    #[arg(long)]
    bf16: bool,
    /// Cached steps with int8 weights (sta, nohist, xattn; per-output-channel scales,
    /// activations f32; actions within ~3e-3 of f32); needs `--step-mode cached`.
    #[arg(long, conflicts_with = "bf16")]
    int8: bool,
    /// Write the report as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// Runs `crosta eval`.
pub fn run(a: Args) -> Result<()> {
    if a.seeds.is_empty() {
        bail!("--seeds: expected at least one seed");
    }
    use crosta_models::limits::{check, MAX_ENVS, MAX_EPISODES, MAX_EPISODE_STEPS, MAX_HISTORY};
    let max_steps = a.max_steps.unwrap_or(0);
    for (flag, v, max) in [
        ("--episodes", a.episodes, MAX_EPISODES),
        ("--num-envs", a.num_envs, MAX_ENVS),
        ("--seeds (count)", a.seeds.len(), 10_000),
        ("--max-steps", max_steps, MAX_EPISODE_STEPS),
        ("--history", a.history.unwrap_or(0), MAX_HISTORY),
        ("--workers", a.workers.unwrap_or(0), MAX_ENVS),
    ] {
        check(flag, v, max).map_err(anyhow::Error::msg)?;
    }
    if a.num_envs == 0 || a.episodes == 0 {
        bail!("--episodes and --num-envs: expected at least 1");
    }
    let step_mode = parse_step_mode(&a.step_mode).context("--step-mode")?;
    let schedule = crosta_sim::Schedule::parse(&a.schedule).context("--schedule")?;
    if a.bf16 && step_mode != crosta_models::StepMode::Cached {
        anyhow::bail!("--bf16 applies to cached steps only; add --step-mode cached");
    }
    if a.int8 && step_mode != crosta_models::StepMode::Cached {
        anyhow::bail!("--int8 applies to cached steps only; add --step-mode cached");
    }
    let policy = crosta_models::load_policy(&a.ckpt)
        .with_context(|| format!("loading checkpoint {}", a.ckpt.display()))?;
    let max_steps = episode_step_limit(&a.env, policy.spec().max_episode_steps, a.max_steps);
    let opts = EvalOptions {
        episodes: a.episodes,
        seeds: a.seeds.clone(),
        num_envs: a.num_envs,
        max_steps,
        mask_exteroceptive: a.mask_exteroceptive,
        history: a.history,
        step_mode,
        bf16_weights: a.bf16,
        int8_weights: a.int8,
        workers: a.workers,
        sim_backend: crosta_sim::registry::SimBackend::parse(&a.sim_backend)?,
        schedule,
    };
    let r = evaluate(policy.as_ref(), &a.env, &opts)
        .with_context(|| format!("evaluating {} on {}", a.ckpt.display(), a.env))?;
    println!(
        "{} on {}: arch {}, history {}, step mode {}, masked inference {}",
        a.ckpt.display(),
        r.env_id,
        r.arch,
        r.history,
        if a.bf16 {
            format!("{} (bf16)", r.step_mode)
        } else if a.int8 {
            format!("{} (int8)", r.step_mode)
        } else {
            r.step_mode.to_string()
        },
        if r.mask_exteroceptive { "on" } else { "off" }
    );
    if !r.schedule.is_fixed() {
        println!("episode schedule {}", r.schedule.name());
    }
    println!("{:<10}{:>10}{:>10}", "seed", "episodes", "success");
    for (s, rate) in &r.per_seed {
        let n = r.per_episode.iter().filter(|e| e.eval_seed == *s).count();
        println!("{s:<10}{n:>10}{rate:>10.3}");
    }
    println!("{:<10}{:>10}{:>10.3}", "mean", r.episodes, r.success_rate);
    println!("mean episode length {:.1} steps", r.mean_episode_len);
    let failures: Vec<String> = r
        .failure_counts
        .iter()
        .map(|(k, n)| format!("{k} {n}"))
        .collect();
    println!(
        "object grasped in {:.1}% of episodes; failure events: {}",
        100.0 * r.grasp_rate,
        if failures.is_empty() {
            "none".to_string()
        } else {
            failures.join(", ")
        }
    );
    println!(
        "per batch step of {} envs: policy {:.0} µs, env {:.0} µs",
        r.num_envs, r.policy_us_per_step, r.env_us_per_step
    );
    let errors: Vec<_> = r.per_episode.iter().filter(|e| e.error.is_some()).collect();
    if !errors.is_empty() {
        println!(
            "{} episode(s) failed because the simulator raised or its worker died (counted as failures):",
            errors.len()
        );
        for e in errors {
            let msg = e.error.as_deref().unwrap_or_default();
            println!(
                "  seed {} env seed {}: {}",
                e.eval_seed,
                e.env_seed,
                msg.replace('\n', "\n    ")
            );
        }
    }
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&r)?;
        crosta_models::atomic_file::write_atomic(path, text.as_bytes())
            .with_context(|| format!("--json: cannot write {}", path.display()))?;
        println!("report written to {}", path.display());
    }
    Ok(())
}
