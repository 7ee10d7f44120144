//! Policy evaluation by rollouts: success rate per evaluation seed and overall, episode
//! lengths, and policy time vs environment time per batch step, as a JSON-ready report.
//!
//! Seeds: evaluation seed `s` runs `episodes` episodes with env reset seeds
//! `eval_base_seed(s) + j`, j = 0..episodes, where `eval_base_seed(s) = 2^40 + s·2^24`.
//! These never overlap the seeds collections use (`--seed S` + episode index, small numbers)
//! nor each other (up to 2^24 episodes per seed). The masking schedule is seeded from `s` too,
//! so a report is reproducible from (checkpoint, env, options).

use crate::env::FailureKind;
use crate::masking::MaskSchedule;
use crate::policy_runner::{BridgeError, BridgeResult, PolicyRunner};
use crate::registry::{EnvOptions, SimBackend};
use crate::vec_env::{Schedule, VecEnv};
use crosta_models::{Policy, StepMode};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::time::Instant;

/// First env seed of evaluation seed 0 (far above any collection seed).
pub const EVAL_SEED_OFFSET: u64 = 1 << 40;
/// Distance between the env seed ranges of consecutive evaluation seeds.
pub const EVAL_SEED_STRIDE: u64 = 1 << 24;

/// The first env reset seed of evaluation seed `s`.
pub fn eval_base_seed(s: u64) -> u64 {
    EVAL_SEED_OFFSET.wrapping_add(s.wrapping_mul(EVAL_SEED_STRIDE))
}

/// The step limit of an evaluation episode: `flag` when given; else, on a ManiSkill task, the
/// limit the policy's demonstrations were collected with (`trained`, 0 = unknown): ManiSkill's
/// registered limits leave no room to recover; else None (the task's own limit).
pub fn episode_step_limit(env_id: &str, trained: usize, flag: Option<usize>) -> Option<usize> {
    let by_collection = crate::registry::backend_of(env_id).eval_uses_collection_step_limit;
    flag.or_else(|| (by_collection && trained > 0).then_some(trained))
}

/// How to evaluate.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Episodes per evaluation seed.
    pub episodes: usize,
    /// Evaluation seeds (at least one).
    pub seeds: Vec<u64>,
    /// Environments stepped together (capped at `episodes`).
    pub num_envs: usize,
    /// Override of the task's step limit.
    pub max_steps: Option<usize>,
    /// Use the paper's masked-inference protocol ([`crate::masking`]).
    pub mask_exteroceptive: bool,
    /// Evaluate with this history K ≤ the trained k (None = the trained one).
    pub history: Option<usize>,
    /// Step mode of Transformer policies.
    pub step_mode: StepMode,
    /// Cached steps of the decoder policies in bf16 (`EpisodeState::with_bf16_weights`).
    pub bf16_weights: bool,
    /// Cached steps of the decoder policies with int8 weights
    /// (`EpisodeState::with_int8_weights`).
    pub int8_weights: bool,
    /// ManiSkill tasks: worker processes for the envs (`Some(0)`: in this process; None: one
    /// per core up to `num_envs`); see `EnvOptions::workers`.
    pub workers: Option<usize>,
    /// Where the physics runs (`gpu`: ManiSkill's batched GPU simulation, one process).
    pub sim_backend: SimBackend,
    /// Which env slot runs which episode (`Fixed`, the default: episode j on slot j mod
    /// `num_envs`; `Dynamic`: the next episode to a free slot, see [`Schedule`]).
    pub schedule: Schedule,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            episodes: 100,
            seeds: vec![0, 1, 2],
            num_envs: 8,
            max_steps: None,
            mask_exteroceptive: false,
            history: None,
            step_mode: StepMode::Exact,
            bf16_weights: false,
            int8_weights: false,
            workers: None,
            sim_backend: SimBackend::Cpu,
            schedule: Schedule::Fixed,
        }
    }
}

/// One evaluated episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalEpisode {
    /// Evaluation seed it belongs to.
    pub eval_seed: u64,
    /// Env reset seed.
    pub env_seed: u64,
    /// Steps taken.
    pub len: usize,
    /// Whether it ended in success.
    pub success: bool,
    /// Whether the policy held the object at any step (partial progress).
    pub grasped: bool,
    /// Failure events of the episode (missed grasps, collisions, drops, wrong targets).
    pub failures: Vec<FailureKind>,
    /// Set when the simulator raised or its worker died (the episode counts as failed): the
    /// last lines of the Python traceback or the dead worker's stderr.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Result of [`evaluate`]; `*_us_per_step` are per batch step (all `num_envs` envs once).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Task id.
    pub env_id: String,
    /// Architecture of the policy.
    pub arch: String,
    /// Mean of the per-seed success rates.
    pub success_rate: f64,
    /// Success rate of each evaluation seed.
    pub per_seed: Vec<(u64, f64)>,
    /// Mean episode length over all episodes.
    pub mean_episode_len: f64,
    /// Fraction of episodes in which the object was grasped at least once.
    pub grasp_rate: f64,
    /// Failure events over all episodes, by kind (`missed_grasp`, `collision`, `dropped`,
    /// `wrong_target`).
    pub failure_counts: BTreeMap<String, usize>,
    /// Environment time per batch step (µs).
    pub env_us_per_step: f64,
    /// Policy time per batch step (µs).
    pub policy_us_per_step: f64,
    /// Total episodes run.
    pub episodes: usize,
    /// Environments per batch.
    pub num_envs: usize,
    /// `exact` or `cached`.
    pub step_mode: String,
    /// Whether the masked-inference protocol was on.
    pub mask_exteroceptive: bool,
    /// History used at inference.
    pub history: usize,
    /// The episode schedule (absent in reports of the default `fixed` one, and in reports
    /// written before the field existed).
    #[serde(default, skip_serializing_if = "Schedule::is_fixed")]
    pub schedule: Schedule,
    /// Every episode, by seed.
    pub per_episode: Vec<EvalEpisode>,
}

/// Snake-case name of a failure kind (report keys).
pub fn failure_name(f: FailureKind) -> &'static str {
    match f {
        FailureKind::MissedGrasp => "missed_grasp",
        FailureKind::Collision => "collision",
        FailureKind::Dropped => "dropped",
        FailureKind::WrongTarget => "wrong_target",
    }
}

/// Lowercase name of a step mode (`exact`, `cached`).
pub fn step_mode_name(m: StepMode) -> &'static str {
    match m {
        StepMode::Exact => "exact",
        StepMode::Cached => "cached",
    }
}

/// Parses `exact` / `cached`.
pub fn parse_step_mode(s: &str) -> BridgeResult<StepMode> {
    match s {
        "exact" => Ok(StepMode::Exact),
        "cached" => Ok(StepMode::Cached),
        _ => Err(invalid(format!(
            "step mode '{s}': expected 'exact' or 'cached'"
        ))),
    }
}

fn invalid(msg: String) -> BridgeError {
    BridgeError::Sim(crate::error::SimError::InvalidOption(msg))
}

/// Env options matching what `policy` observes (camera and image size from its spec).
pub fn env_options_for(policy: &dyn Policy, max_steps: Option<usize>) -> EnvOptions {
    let cam = policy.spec().cameras.first();
    EnvOptions {
        camera: cam.is_some(),
        image_size: cam.map_or(EnvOptions::default().image_size, |c| c.height),
        max_episode_steps: max_steps,
        ..EnvOptions::default()
    }
}

/// Rolls `policy` out on task `env_id` for every seed of `opts` (see the module doc for the
/// seed scheme) and reports success rates, lengths and timings.
pub fn evaluate(policy: &dyn Policy, env_id: &str, opts: &EvalOptions) -> BridgeResult<EvalReport> {
    if opts.episodes == 0 {
        return Err(invalid("episodes must be at least 1".into()));
    }
    if opts.seeds.is_empty() {
        return Err(invalid(
            "seeds: expected at least one evaluation seed".into(),
        ));
    }
    if opts.num_envs == 0 {
        return Err(invalid("num_envs must be at least 1".into()));
    }
    let n = opts.num_envs.min(opts.episodes);
    let env_opts = EnvOptions {
        workers: opts.workers,
        sim_backend: opts.sim_backend,
        ..env_options_for(policy, opts.max_steps)
    };
    let history = opts.history.unwrap_or(policy.config().history);
    let (mut per_seed, mut per_episode) = (vec![], vec![]);
    let (mut policy_secs, mut total_secs, mut steps) = (0.0, 0.0, 0usize);
    // One set of envs (worker processes) for every seed: `evaluate` resets them.
    let mut venv = VecEnv::make(env_id, &env_opts, n, eval_base_seed(opts.seeds[0]))?;
    let diff = policy.spec().incompatibilities(venv.spec());
    if !diff.is_empty() {
        return Err(invalid(format!(
            "the policy was built for another environment than '{env_id}': {}",
            diff.join("; ")
        )));
    }
    for &s in &opts.seeds {
        venv.set_base_seed(eval_base_seed(s));
        let mask = if opts.mask_exteroceptive {
            MaskSchedule::paper(n, s)
        } else {
            MaskSchedule::none(n)
        };
        let mut runner = PolicyRunner::new(policy, n, opts.step_mode, mask)?;
        if let Some(k) = opts.history {
            runner = runner.with_history(k)?;
        }
        runner = runner
            .with_bf16_weights(opts.bf16_weights)
            .with_int8_weights(opts.int8_weights);
        let t0 = Instant::now();
        let stats = venv.evaluate_with(&mut runner, opts.episodes, opts.schedule)?;
        total_secs += t0.elapsed().as_secs_f64();
        if let Some(e) = runner.take_error() {
            return Err(e);
        }
        policy_secs += runner.policy_seconds();
        steps += runner.steps();
        per_seed.push((s, stats.success_rate()));
        per_episode.extend(stats.episodes.iter().map(|e| EvalEpisode {
            eval_seed: s,
            env_seed: e.seed,
            len: e.len,
            success: e.success,
            grasped: e.grasped,
            failures: e.failures.clone(),
            error: e.error.clone(),
        }));
    }
    let mean =
        |v: &mut dyn Iterator<Item = f64>, count: usize| v.sum::<f64>() / count.max(1) as f64;
    let steps_f = steps.max(1) as f64;
    let mut failure_counts = BTreeMap::new();
    for f in per_episode.iter().flat_map(|e| &e.failures) {
        *failure_counts
            .entry(failure_name(*f).to_string())
            .or_insert(0) += 1;
    }
    Ok(EvalReport {
        grasp_rate: per_episode.iter().filter(|e| e.grasped).count() as f64
            / per_episode.len().max(1) as f64,
        failure_counts,
        env_id: env_id.to_string(),
        arch: policy.config().arch.name().to_string(),
        success_rate: mean(&mut per_seed.iter().map(|p| p.1), per_seed.len()),
        per_seed,
        mean_episode_len: mean(
            &mut per_episode.iter().map(|e| e.len as f64),
            per_episode.len(),
        ),
        env_us_per_step: (total_secs - policy_secs).max(0.0) * 1e6 / steps_f,
        policy_us_per_step: policy_secs * 1e6 / steps_f,
        episodes: per_episode.len(),
        num_envs: n,
        step_mode: step_mode_name(opts.step_mode).to_string(),
        mask_exteroceptive: opts.mask_exteroceptive,
        history,
        schedule: opts.schedule,
        per_episode,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crosta_models::{build_policy, Arch, ModelConfig};

    #[test]
    fn step_limit_is_the_flag_else_the_trained_one_on_maniskill() {
        assert_eq!(episode_step_limit("planar-peg", 90, Some(7)), Some(7));
        assert_eq!(episode_step_limit("planar-peg", 90, None), None);
        assert_eq!(
            episode_step_limit("maniskill:StackCube-v1", 90, None),
            Some(90)
        );
        assert_eq!(episode_step_limit("maniskill:StackCube-v1", 0, None), None);
        assert_eq!(
            episode_step_limit("maniskill:StackCube-v1", 90, Some(5)),
            Some(5)
        );
    }

    fn tiny(arch: Arch, spec: &crosta_core::EnvSpec) -> Box<dyn Policy> {
        let cfg = ModelConfig {
            d_model: 16,
            n_layers: 1,
            n_heads: 2,
            history: 3,
            n_extero_tokens: 2,
            cnn_channels: 4,
            rnn_hidden: 16,
            ..ModelConfig::small(arch)
        };
        build_policy(&cfg, spec, 0).unwrap()
    }

    fn spec(id: &str) -> crosta_core::EnvSpec {
        crate::registry::make_env(id, &EnvOptions::default())
            .unwrap()
            .spec()
            .clone()
    }

    #[test]
    fn evaluates_a_fresh_policy_end_to_end() {
        let p = tiny(Arch::Sta, &spec("planar-peg"));
        let opts = EvalOptions {
            episodes: 3,
            seeds: vec![0, 4],
            num_envs: 2,
            max_steps: Some(20),
            mask_exteroceptive: true,
            history: Some(1),
            step_mode: StepMode::Cached,
            bf16_weights: true,
            int8_weights: false,
            workers: None,
            sim_backend: SimBackend::Cpu,
            schedule: Schedule::Fixed,
        };
        let r = evaluate(p.as_ref(), "planar-peg", &opts).unwrap();
        assert_eq!(r.episodes, 6);
        assert_eq!(r.per_seed.len(), 2);
        assert!((0.0..=1.0).contains(&r.success_rate));
        assert!(r.per_seed.iter().all(|(_, x)| (0.0..=1.0).contains(x)));
        assert!(r.per_episode.iter().all(|e| e.len > 0 && e.len <= 20));
        assert!(r.mean_episode_len > 0.0 && r.mean_episode_len <= 20.0);
        assert!(r.policy_us_per_step > 0.0);
        assert_eq!(r.history, 1);
        // Env seeds follow the documented scheme.
        let mut s0: Vec<u64> = r
            .per_episode
            .iter()
            .filter(|e| e.eval_seed == 4)
            .map(|e| e.env_seed)
            .collect();
        s0.sort();
        assert_eq!(
            s0,
            (0..3).map(|j| eval_base_seed(4) + j).collect::<Vec<_>>()
        );
        let json = serde_json::to_string(&r).unwrap();
        let back: EvalReport = serde_json::from_str(&json).unwrap();
        assert_eq!(
            (back.per_seed, back.per_episode),
            (r.per_seed.clone(), r.per_episode.clone())
        );
        // Deterministic: the same options give the same episodes.
        let r2 = evaluate(p.as_ref(), "planar-peg", &opts).unwrap();
        assert_eq!(r2.per_episode, r.per_episode);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let p = tiny(Arch::Lstm, &spec("planar-peg"));
        let opts = EvalOptions {
            episodes: 1,
            seeds: vec![0],
            num_envs: 1,
            max_steps: Some(5),
            ..Default::default()
        };
        let e = evaluate(p.as_ref(), "planar-nope", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("planar-nope"), "{e}");
        let e = evaluate(p.as_ref(), "planar-recall", &opts)
            .unwrap_err()
            .to_string();
        assert!(e.contains("another environment"), "{e}");
        let e = evaluate(
            p.as_ref(),
            "planar-peg",
            &EvalOptions {
                history: Some(9),
                ..opts.clone()
            },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("history"), "{e}");
        assert!(evaluate(
            p.as_ref(),
            "planar-peg",
            &EvalOptions {
                seeds: vec![],
                ..opts.clone()
            }
        )
        .is_err());
        assert!(evaluate(
            p.as_ref(),
            "planar-peg",
            &EvalOptions {
                episodes: 0,
                ..opts
            }
        )
        .is_err());
        assert!(parse_step_mode("fast").is_err());
        assert_eq!(parse_step_mode("cached").unwrap(), StepMode::Cached);
    }
}
