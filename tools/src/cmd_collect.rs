//! `crosta collect`: expert demonstrations (optionally perturbed) of an embedded or ManiSkill task
//! (`--env maniskill:StackCube-v1`, needs the `maniskill` feature) into a
//! dataset directory, with a progress line on stderr and the dataset's statistics at the end.

use anyhow::{bail, Context, Result};
use crosta_sim::collect_dataset::{collect_to_dataset, CollectOptions};
use crosta_sim::registry::{backend_of, Backend, SimBackend};
use crosta_sim::PerturbConfig;
use crosta_ui::progress::Progress;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `crosta collect`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Task id (`planar-peg`, `planar-recall`, or `maniskill:StackCube-v1` /
    /// `maniskill:PegInsertionSide-v1` with the maniskill feature).
    #[arg(long, default_value = "planar-peg")]
    env: String,
    /// Episodes the dataset should hold (with --resume: in total).
    #[arg(long)]
    episodes: usize,
    /// Dataset directory to create (or continue with --resume).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Probability that an episode's expert view is perturbed (default 0.5 for the embedded
    /// tasks, 0.8 for ManiSkill tasks: at 0.5 fewer than half of their episodes recover from
    /// an induced failure, some perturbed windows end before the expert acts on them).
    #[arg(long, value_name = "P")]
    perturb_prob: Option<f64>,
    /// Perturbation window length in steps, `A..B` inclusive (or one number).
    #[arg(long, value_name = "A..B")]
    perturb_steps: Option<String>,
    /// Perturbation position offset in cm, `A..B` (or one number).
    #[arg(long, value_name = "CM")]
    perturb_offset: Option<String>,
    /// Base seed: episode i uses seed S + i.
    #[arg(long, default_value_t = 0, value_name = "S")]
    seed: u64,
    /// Record RGB cameras: the embedded tasks' top-down camera, or every camera of a
    /// ManiSkill task (on CPU this needs `tools/setup-maniskill.sh --cpu-render`; crosta then
    /// re-runs itself under that runtime).
    #[arg(long)]
    camera: bool,
    /// Camera image side in pixels.
    #[arg(long, default_value_t = 64, value_name = "PX")]
    image_size: usize,
    /// Episodes per shard file [default: 50; with --resume: the dataset's, which it must equal].
    #[arg(long, value_name = "N")]
    episodes_per_shard: Option<usize>,
    /// Continue an interrupted collection in DIR (same settings required).
    #[arg(long)]
    resume: bool,
    /// Collection threads of embedded tasks.
    #[arg(long, default_value_t = 2, value_name = "N")]
    threads: usize,
    /// ManiSkill tasks: worker processes, episodes spread over them (the dataset is the same
    /// for any count) [default: one per core]; 0 = collect in this process on one env.
    #[arg(long, value_name = "W")]
    workers: Option<usize>,
    /// Where ManiSkill physics runs: cpu (default) or gpu. Collection runs on cpu only: the
    /// experts are per-env Python objects (docs/maniskill.md, GPU simulation).
    #[arg(long, default_value = "cpu", value_name = "cpu|gpu")]
    sim_backend: String,
    /// Step limit per episode (ManiSkill default: StackCube 200, others 250, room for recovery).
    #[arg(long, value_name = "N")]
    max_steps: Option<usize>,
}

/// Perturbation window length for ManiSkill tasks when --perturb-steps is not given: the
/// 3-D arm needs about 10–12 steps to act on a wrong pose (move over, descend, close), so the
/// embedded tasks' 8..15 would mostly end before the mistake happens.
pub(crate) const MANISKILL_PERTURB_STEPS: (usize, usize) = (15, 25);

/// Default --perturb-prob for the embedded tasks.
pub(crate) const EMBEDDED_PERTURB_PROB: f64 = 0.5;

/// Default --perturb-prob for ManiSkill tasks: measured recovery-episode fraction at 0.5 was
/// below the 50% floor (not every perturbed window makes the expert fail), at 0.8 above it.
pub(crate) const MANISKILL_PERTURB_PROB: f64 = 0.8;

/// Parses `A..B` or `A` for flag `flag` into an inclusive (lo, hi) with lo ≤ hi.
fn parse_range<T: std::str::FromStr + PartialOrd + Copy>(flag: &str, s: &str) -> Result<(T, T)> {
    let parse = |x: &str| {
        x.trim()
            .parse::<T>()
            .ok()
            .with_context(|| format!("{flag}: '{s}' is not a number or a range A..B"))
    };
    let (lo, hi) = match s.split_once("..") {
        Some((a, b)) => (parse(a)?, parse(b.trim_start_matches('='))?),
        None => {
            let v = parse(s)?;
            (v, v)
        }
    };
    if lo > hi {
        bail!("{flag}: range '{s}' has its start after its end");
    }
    Ok((lo, hi))
}

/// Builds the perturbation config from the flags.
fn perturb_config(a: &Args) -> Result<PerturbConfig> {
    let maniskill = backend_of(&a.env).backend == Backend::ManiSkill;
    let prob = a.perturb_prob.unwrap_or(if maniskill {
        MANISKILL_PERTURB_PROB
    } else {
        EMBEDDED_PERTURB_PROB
    });
    if !(0.0..=1.0).contains(&prob) {
        bail!("--perturb-prob: expected a probability in [0, 1], found {prob}");
    }
    let mut p = PerturbConfig {
        prob,
        ..PerturbConfig::default()
    };
    if maniskill {
        p.len_range = MANISKILL_PERTURB_STEPS;
    }
    if let Some(s) = &a.perturb_steps {
        p.len_range = parse_range("--perturb-steps", s)?;
        if p.len_range.0 == 0 {
            bail!("--perturb-steps: windows need at least 1 step, found '{s}'");
        }
    }
    if let Some(s) = &a.perturb_offset {
        let (lo, hi): (f32, f32) = parse_range("--perturb-offset", s)?;
        if !(lo >= 0.0 && hi.is_finite()) {
            bail!("--perturb-offset: expected non-negative centimetres, found '{s}'");
        }
        p.pos_offset = (lo / 100.0, hi / 100.0);
    }
    Ok(p)
}

/// Runs `crosta collect`.
pub fn run(a: Args) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes: expected at least 1");
    }
    if a.threads == 0 {
        bail!("--threads: expected at least 1, found 0");
    }
    if SimBackend::parse(&a.sim_backend)? == SimBackend::Gpu {
        bail!(
            "--sim-backend gpu: collection runs on cpu only (the ManiSkill experts are per-env Python objects, not batched); use eval or bench rollout on gpu"
        );
    }
    use crosta_models::limits::{check, MAX_EPISODES, MAX_EPISODE_STEPS, MAX_IMAGE_SIDE};
    for (flag, v, max) in [
        ("--episodes", a.episodes, MAX_EPISODES),
        ("--threads", a.threads, crosta_models::limits::MAX_THREADS),
        (
            "--workers",
            a.workers.unwrap_or(0),
            crosta_models::limits::MAX_THREADS,
        ),
        ("--image-size", a.image_size, MAX_IMAGE_SIDE),
        (
            "--episodes-per-shard",
            a.episodes_per_shard.unwrap_or(0),
            MAX_EPISODES,
        ),
        ("--max-steps", a.max_steps.unwrap_or(0), MAX_EPISODE_STEPS),
    ] {
        check(flag, v, max).map_err(anyhow::Error::msg)?;
    }
    // A resumed collection continues with the dataset's shard size: a different one given
    // explicitly is an error, not silently ignored. (--resume into an empty directory starts.)
    let has_manifest = crosta_models::data::Manifest::path_in(&a.out).exists();
    let episodes_per_shard = if a.resume && has_manifest {
        let m = crosta_models::data::Manifest::load(&a.out)
            .with_context(|| format!("--resume: cannot continue {}", a.out.display()))?;
        if let Some(n) = a.episodes_per_shard.filter(|&n| n != m.episodes_per_shard) {
            bail!(
                "--episodes-per-shard {n}: the dataset in {} was collected with {}; a resumed collection keeps it (leave the flag out)",
                a.out.display(),
                m.episodes_per_shard
            );
        }
        m.episodes_per_shard
    } else {
        a.episodes_per_shard.unwrap_or(50)
    };
    let opts = CollectOptions {
        episodes: a.episodes,
        seed: a.seed,
        perturb: perturb_config(&a)?,
        camera: a.camera,
        image_size: a.image_size,
        episodes_per_shard,
        resume: a.resume,
        threads: if backend_of(&a.env).supports_workers {
            // CollectOptions::threads is the worker-process count on ManiSkill tasks.
            a.workers
                .unwrap_or_else(|| crosta_sim::batch_env::worker_count(None, a.episodes))
        } else if a.workers.is_some() {
            bail!("--workers applies to tasks whose simulator runs worker processes (ManiSkill); embedded tasks collect on --threads");
        } else {
            a.threads
        },
        max_episode_steps: a.max_steps,
    };
    if a.max_steps == Some(0) {
        bail!("--max-steps: expected at least 1");
    }
    let t0 = Instant::now();
    // Created at the first report, which says how many episodes a resumed run already has.
    let mut shown: Option<Progress> = None;
    let label = format!("collect {}", a.env);
    let mut progress = |done: usize, total: usize| {
        let p = shown
            .get_or_insert_with(|| Progress::new(&label, total as u64).resumed_at(done as u64));
        p.set(done as u64);
    };
    let stats = collect_to_dataset(&a.env, &opts, &a.out, &mut progress)
        .with_context(|| format!("collecting into {}", a.out.display()))?;
    if let Some(p) = &mut shown {
        p.finish("");
    }
    println!("{:<27}{}", "dataset", a.out.display());
    println!("{:<27}{:.1}", "seconds", t0.elapsed().as_secs_f64());
    println!("{stats}");
    Ok(())
}
