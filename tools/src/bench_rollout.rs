//! `crosta bench rollout`: environment steps per second of a `VecEnv` driven by a random
//! policy and by freshly initialised STA policies (small / paper presets), policy vs sim time,
//! for one or several batch sizes (`--num-envs 1,8`, one batched policy call per step; ManiSkill
//! tasks run B envs in B worker processes unless `--workers` says otherwise, 0 = in-process;
//! `--sim-backend gpu`: all B in one batched ManiSkill GPU env). Works for embedded and
//! ManiSkill tasks (`--env maniskill:StackCube-v1`); defaults follow the task's registered
//! backend (`registry::backend_of`).
//! Reports wall time and process CPU time (all threads) of policy vs env steps; the CPU ratio
//! does not move when other processes share the cores.

use anyhow::{bail, Context, Result};
use crosta_models::{build_policy, Arch, ModelConfig, StepMode};
use crosta_sim::eval::parse_step_mode;
use crosta_sim::masking::MaskSchedule;
use crosta_sim::policy_runner::PolicyRunner;
use crosta_sim::registry::{backend_of, SimBackend};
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
    /// ManiSkill tasks: worker processes [default: one per env, B processes for B envs];
    /// 0 = step the envs one after another in this process.
    #[arg(long, value_name = "W")]
    workers: Option<usize>,
    /// Where ManiSkill physics runs: cpu (worker processes / in-process) or gpu (ManiSkill's
    /// batched GPU simulation, all B envs in one process; needs CUDA).
    #[arg(long, default_value = "cpu", value_name = "cpu|gpu")]
    sim_backend: String,
    /// Batch steps per policy (default: 20000 random, 300 sta-small, 60 sta-paper; ManiSkill
    /// tasks: 400, 200, 60, divided by B for B > 1, at least 20).
    #[arg(long, value_name = "N")]
    steps: Option<usize>,
    /// Threads for the STA policies' steps: 0 = the global pool (RAYON_NUM_THREADS), N > 0 =
    /// a pool of N (1: a sequential policy step). On a 2-core machine shared with other work
    /// the small config at B ≤ 8 was sometimes faster with 1 (fork-join waits for a
    /// descheduled worker), within the noise after the packed step kernels.
    #[arg(long, default_value_t = 0, value_name = "N")]
    policy_threads: usize,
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
    /// ManiSkill worker processes (0: in this process or on the GPU; embedded tasks: 0).
    workers: usize,
    /// `cpu` or `gpu` (where the physics ran).
    sim_backend: &'static str,
    step_mode: String,
    /// Threads of the policy step (0: the global pool).
    policy_threads: usize,
    batch_steps: usize,
    env_steps_per_s: f64,
    policy_us_per_step: f64,
    env_us_per_step: f64,
    policy_share: f64,
    /// CPU time of the whole process (all threads) during policy steps, per batch step.
    policy_cpu_us_per_step: f64,
    /// CPU time of the whole process during env steps, per batch step.
    env_cpu_us_per_step: f64,
    /// Where it ran (CPU model, crosta's kernel path).
    #[serde(flatten)]
    on: crate::experiment::machine::RunOn,
}

/// CPU seconds used so far by every thread of this process (0 where unsupported). Unlike wall
/// time it does not grow when other processes take the cores, so on a shared machine the CPU
/// ratio policy / env is the steadier figure.
fn process_cpu_seconds() -> f64 {
    #[cfg(target_os = "linux")]
    {
        let mut ts = libc::timespec {
            tv_sec: 0,
            tv_nsec: 0,
        };
        // SAFETY: clock_gettime writes one timespec through a valid pointer.
        if unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut ts) } == 0 {
            return ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9;
        }
    }
    0.0
}

/// Wall and process-CPU seconds spent in policy and in env steps.
#[derive(Default)]
struct Times {
    policy: f64,
    env: f64,
    policy_cpu: f64,
    env_cpu: f64,
}

/// Steps `venv` `steps` times with `act`.
fn drive(
    venv: &mut VecEnv,
    steps: usize,
    act: &mut dyn FnMut(&crosta_sim::BatchObs) -> Result<Vec<f32>>,
) -> Result<Times> {
    let mut obs = venv.reset();
    let mut t = Times::default();
    for _ in 0..steps {
        let (t0, c0) = (Instant::now(), process_cpu_seconds());
        let a = act(&obs)?;
        let (t1, c1) = (Instant::now(), process_cpu_seconds());
        obs = venv.step(&a)?.obs;
        t.env += t1.elapsed().as_secs_f64();
        t.env_cpu += process_cpu_seconds() - c1;
        t.policy += (t1 - t0).as_secs_f64();
        t.policy_cpu += c1 - c0;
    }
    Ok(t)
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
        workers: None,
        sim_backend: SimBackend::parse(&a.sim_backend)?,
    };
    let mut rows: Vec<Row> = vec![];
    // The header comes after the first measurement: making a ManiSkill env with cameras may
    // re-run the process under the CPU-render runtime, which would print it twice.
    let header = || {
        println!(
            "{:<11}{:>5}{:>5}{:>14}{:>16}{:>14}{:>12}{:>16}",
            "policy",
            "B",
            "W",
            "env steps/s",
            "policy µs/step",
            "env µs/step",
            "policy/sim",
            "CPU policy/sim"
        )
    };
    let slow = backend_of(&a.env).slow_steps;
    let policy_threads = a.policy_threads;
    // A dedicated pool (its workers flush subnormals like the global one); kernels called
    // inside a pool's worker run sequentially, so 1 thread means a sequential policy step.
    let pool = (policy_threads > 0)
        .then(|| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(policy_threads)
                .start_handler(|_| crosta_core::threads::flush_denormals_on_this_thread())
                .build()
        })
        .transpose()
        .context("--policy-threads: cannot start the policy thread pool")?;
    // Default batch steps per policy (ManiSkill steps cost milliseconds, embedded ones µs).
    let default_steps = |policy: &str, b: usize| -> usize {
        let base = match (slow, policy) {
            (false, "random") => 20_000,
            (false, "sta-small") => 300,
            (false, _) => 60,
            (true, "random") => 400,
            (true, "sta-small") => 200,
            (true, _) => 60,
        };
        if slow {
            (base / b).max(20)
        } else {
            base
        }
    };
    for &num_envs in &a.num_envs {
        for name in &a.policy {
            let row = measure(
                &a,
                &opts,
                mode,
                name,
                num_envs,
                &default_steps,
                pool.as_ref(),
            )?;
            if rows.is_empty() {
                header();
            }
            let ratio = |p: f64, e: f64| p / e.max(1e-12);
            println!(
                "{:<11}{:>5}{:>5}{:>14.0}{:>16.1}{:>14.1}{:>12.3}{:>16.3}",
                row.policy,
                row.num_envs,
                row.workers,
                row.env_steps_per_s,
                row.policy_us_per_step,
                row.env_us_per_step,
                ratio(row.policy_us_per_step, row.env_us_per_step),
                ratio(row.policy_cpu_us_per_step, row.env_cpu_us_per_step)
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
    pool: Option<&rayon::ThreadPool>,
) -> Result<Row> {
    let workers = if backend_of(&a.env).supports_workers && opts.sim_backend == SimBackend::Cpu {
        a.workers.unwrap_or(num_envs).min(num_envs)
    } else {
        0
    };
    let opts = EnvOptions {
        workers: Some(workers),
        ..opts.clone()
    };
    let mut venv =
        VecEnv::make(&a.env, &opts, num_envs, 0).with_context(|| format!("--env {}", a.env))?;
    let spec = venv.spec().clone();
    let (t, steps) = match name {
        "random" => {
            let steps = a.steps.unwrap_or_else(|| default_steps("random", num_envs));
            let mut rng = SplitMix64::new(7);
            let n = num_envs * spec.action_dim;
            let mut act =
                |_: &crosta_sim::BatchObs| Ok((0..n).map(|_| rng.range(-1.0, 1.0)).collect());
            (drive(&mut venv, steps, &mut act)?, steps)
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
            let mut act = |o: &crosta_sim::BatchObs| match pool {
                Some(p) => Ok(p.install(|| runner.act(o))?),
                None => Ok(runner.act(o)?),
            };
            (drive(&mut venv, steps, &mut act)?, steps)
        }
        other => {
            bail!("--policy: unknown policy '{other}', expected random, sta-small or sta-paper")
        }
    };
    let (tp, te) = (t.policy, t.env);
    let total = (tp + te).max(1e-12);
    Ok(Row {
        on: crate::experiment::machine::RunOn::here(),
        env: a.env.clone(),
        policy: name.to_string(),
        camera: a.camera,
        num_envs,
        workers,
        sim_backend: opts.sim_backend.name(),
        step_mode: crosta_sim::eval::step_mode_name(if name == "random" {
            StepMode::Exact
        } else {
            mode
        })
        .to_string(),
        policy_threads: pool.map_or(0, |p| p.current_num_threads()),
        batch_steps: steps,
        env_steps_per_s: (steps * num_envs) as f64 / total,
        policy_us_per_step: tp * 1e6 / steps.max(1) as f64,
        env_us_per_step: te * 1e6 / steps.max(1) as f64,
        policy_share: tp / total,
        policy_cpu_us_per_step: t.policy_cpu * 1e6 / steps.max(1) as f64,
        env_cpu_us_per_step: t.env_cpu * 1e6 / steps.max(1) as f64,
    })
}
