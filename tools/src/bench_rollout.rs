//! `crosta bench rollout`: environment steps per second of a `VecEnv` driven by a random
//! policy and by freshly initialised STA policies (small / paper presets), policy vs sim time,
//! for one or several batch sizes (`--num-envs 1,8`: B envs in one process, one batched policy
//! call per step). Works for embedded and ManiSkill tasks (`--env maniskill:StackCube-v1`).

use anyhow::{bail, Context, Result};
use crosta_models::{build_policy, Arch, ModelConfig, StepMode};
use crosta_sim::eval::parse_step_mode;
use crosta_sim::masking::MaskSchedule;
use crosta_sim::policy_runner::PolicyRunner;
use crosta_sim::rng::SplitMix64;
use crosta_sim::{EnvOptions, VecEnv};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `crosta bench rollout`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Task id.
    #[arg(long, default_value = "planar-peg")]
    env: String,
    /// Render the camera (and give policies image input).
    #[arg(long)]
    camera: bool,
    /// Camera image side in pixels.
    #[arg(long, default_value_t = 64, value_name = "PX")]
    image_size: usize,
    /// Policies to drive the envs: random, sta-small, sta-paper (comma-separated).
    #[arg(
        long,
        default_value = "random,sta-small,sta-paper",
        value_delimiter = ','
    )]
    policy: Vec<String>,
    /// Environments stepped together; a comma-separated list gives one row per batch size.
    #[arg(long, default_value = "1", value_delimiter = ',', value_name = "B,..")]
    num_envs: Vec<usize>,
    /// Batch steps per policy (default: 20000 random, 300 sta-small, 60 sta-paper; ManiSkill
    /// tasks: 400, 200, 60, divided by B for B > 1, at least 20).
    #[arg(long, value_name = "N")]
    steps: Option<usize>,
    /// Step mode of the STA policies: exact or cached.
    #[arg(long, default_value = "cached", value_name = "MODE")]
    step_mode: String,
    /// Write the rows as a JSON array to FILE.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// One measurement.
#[derive(Serialize, Debug)]
struct Row {
    env: String,
    policy: String,
    camera: bool,
    num_envs: usize,
    step_mode: String,
    batch_steps: usize,
    env_steps_per_s: f64,
    policy_us_per_step: f64,
    env_us_per_step: f64,
    policy_share: f64,
}

/// Steps `venv` `steps` times with `act`; returns (policy seconds, env seconds).
fn drive(
    venv: &mut VecEnv,
    steps: usize,
    act: &mut dyn FnMut(&crosta_sim::BatchObs) -> Result<Vec<f32>>,
) -> Result<(f64, f64)> {
    let mut obs = venv.reset();
    let (mut tp, mut te) = (0.0, 0.0);
    for _ in 0..steps {
        let t0 = Instant::now();
        let a = act(&obs)?;
        let t1 = Instant::now();
        obs = venv.step(&a)?.obs;
        te += t1.elapsed().as_secs_f64();
        tp += (t1 - t0).as_secs_f64();
    }
    Ok((tp, te))
}

/// Runs `crosta bench rollout`.
pub fn run(a: Args) -> Result<()> {
    if a.num_envs.is_empty() || a.num_envs.contains(&0) {
        bail!("--num-envs: expected batch sizes of at least 1");
    }
    let mode = parse_step_mode(&a.step_mode).context("--step-mode")?;
    let opts = EnvOptions {
        camera: a.camera,
        image_size: a.image_size,
        max_episode_steps: None,
    };
    let mut rows = vec![];
    println!(
        "{:<11}{:>5}{:>14}{:>16}{:>14}{:>9}",
        "policy", "B", "env steps/s", "policy µs/step", "env µs/step", "policy%"
    );
    let maniskill = a.env.starts_with("maniskill:");
    // Default batch steps per policy (ManiSkill steps cost milliseconds, embedded ones µs).
    let default_steps = |policy: &str, b: usize| -> usize {
        let base = match (maniskill, policy) {
            (false, "random") => 20_000,
            (false, "sta-small") => 300,
            (false, _) => 60,
            (true, "random") => 400,
            (true, "sta-small") => 200,
            (true, _) => 60,
        };
        if maniskill {
            (base / b).max(20)
        } else {
            base
        }
    };
    for &num_envs in &a.num_envs {
        for name in &a.policy {
            let row = measure(&a, &opts, mode, name, num_envs, &default_steps)?;
            println!(
                "{:<11}{:>5}{:>14.0}{:>16.1}{:>14.1}{:>8.1}%",
                row.policy,
                row.num_envs,
                row.env_steps_per_s,
                row.policy_us_per_step,
                row.env_us_per_step,
                100.0 * row.policy_share
            );
            rows.push(row);
        }
    }
    if let Some(path) = &a.json {
        std::fs::write(path, serde_json::to_string_pretty(&rows)?)
            .with_context(|| format!("--json: cannot write {}", path.display()))?;
    }
    Ok(())
}

/// One row: policy `name` driving `num_envs` envs.
fn measure(
    a: &Args,
    opts: &EnvOptions,
    mode: StepMode,
    name: &str,
    num_envs: usize,
    default_steps: &dyn Fn(&str, usize) -> usize,
) -> Result<Row> {
    let mut venv =
        VecEnv::make(&a.env, opts, num_envs, 0).with_context(|| format!("--env {}", a.env))?;
    let spec = venv.spec().clone();
    let (tp, te, steps) = match name {
        "random" => {
            let steps = a.steps.unwrap_or_else(|| default_steps("random", num_envs));
            let mut rng = SplitMix64::new(7);
            let n = num_envs * spec.action_dim;
            let mut act =
                |_: &crosta_sim::BatchObs| Ok((0..n).map(|_| rng.range(-1.0, 1.0)).collect());
            let (tp, te) = drive(&mut venv, steps, &mut act)?;
            (tp, te, steps)
        }
        "sta-small" | "sta-paper" => {
            let preset = name.trim_start_matches("sta-");
            let steps = a.steps.unwrap_or_else(|| default_steps(name, num_envs));
            let cfg = ModelConfig::preset(preset, Arch::Sta)?;
            let policy = build_policy(&cfg, &spec, 0)?;
            let mut runner = PolicyRunner::new(
                policy.as_ref(),
                num_envs,
                mode,
                MaskSchedule::none(num_envs),
            )?;
            let mut act = |o: &crosta_sim::BatchObs| Ok(runner.act(o)?);
            let (tp, te) = drive(&mut venv, steps, &mut act)?;
            (tp, te, steps)
        }
        other => {
            bail!("--policy: unknown policy '{other}', expected random, sta-small or sta-paper")
        }
    };
    let total = (tp + te).max(1e-12);
    Ok(Row {
        env: a.env.clone(),
        policy: name.to_string(),
        camera: a.camera,
        num_envs,
        step_mode: crosta_sim::eval::step_mode_name(if name == "random" {
            StepMode::Exact
        } else {
            mode
        })
        .to_string(),
        batch_steps: steps,
        env_steps_per_s: (steps * num_envs) as f64 / total,
        policy_us_per_step: tp * 1e6 / steps.max(1) as f64,
        env_us_per_step: te * 1e6 / steps.max(1) as f64,
        policy_share: tp / total,
    })
}
