//! Real-ManiSkill tests of the worker processes (skip without the venv): vector stepping in
//! workers equals in-process stepping, a killed worker is survived, collections do not depend
//! on the worker count.

use super::make_worker_pool;
use crate::collect_dataset::{collect_to_dataset, CollectOptions};
use crate::perturb::PerturbConfig;
use crate::registry::EnvOptions;
use crate::rng::SplitMix64;
use crate::vec_env::VecEnv;

fn venv_or_skip(test: &str) -> bool {
    match super::venv_from_env() {
        Ok(_) => true,
        Err(e) => {
            eprintln!("{test}: skipped ({e})");
            false
        }
    }
}

fn opts(workers: usize, max_steps: usize) -> EnvOptions {
    EnvOptions {
        max_episode_steps: Some(max_steps),
        workers: Some(workers),
        ..EnvOptions::default()
    }
}

/// Every batch observation of a rollout, and its finished episodes as (env, seed, length).
type Trace = (Vec<Vec<f32>>, Vec<(usize, u64, usize)>);

/// Steps `v` `steps` times with seeded random actions: every observation and finished episode.
fn rollout(v: &mut VecEnv, steps: usize) -> Trace {
    let mut rng = SplitMix64::new(5);
    let n = v.len() * v.spec().action_dim;
    let first = v.reset();
    let mut seen = vec![[first.proprio, first.extero].concat()];
    let mut finished = vec![];
    for _ in 0..steps {
        let a: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0)).collect();
        let r = v.step(&a).unwrap();
        seen.push([r.obs.proprio, r.obs.extero].concat());
        finished.extend(r.finished.iter().map(|e| (e.env, e.seed, e.len)));
    }
    (seen, finished)
}

#[test]
fn maniskill_workers_step_like_in_process_envs() {
    if !venv_or_skip("maniskill_workers_step_like_in_process_envs") {
        return;
    }
    // 3 envs: 2 workers hold blocks of 1 and 2; episodes of 6 steps, so auto-resets happen.
    let id = "maniskill:StackCube-v1";
    let mut local = VecEnv::make(id, &opts(0, 6), 3, 100).unwrap();
    let mut pooled = VecEnv::make(id, &opts(2, 6), 3, 100).unwrap();
    assert_eq!(local.spec(), pooled.spec());
    let (a, fa) = rollout(&mut local, 14);
    let (b, fb) = rollout(&mut pooled, 14);
    assert_eq!(fa, fb, "the same episodes end at the same steps");
    assert_eq!(fa.len(), 6, "two episodes per env ended");
    for (t, (x, y)) in a.iter().zip(&b).enumerate() {
        assert_eq!(x, y, "batch observation {t}: workers and in-process differ");
    }
}

#[test]
fn maniskill_killed_worker_fails_its_episodes_and_the_run_continues() {
    if !venv_or_skip("maniskill_killed_worker_fails_its_episodes_and_the_run_continues") {
        return;
    }
    let pool = make_worker_pool("maniskill:StackCube-v1", &opts(2, 8), 2)
        .unwrap()
        .expect("a ManiSkill task gets a pool");
    let pids = pool.worker_pids();
    assert_eq!(pids.len(), 2);
    let mut v = VecEnv::from_batch(Box::new(pool), 7);
    let a = vec![0.0; 2 * v.spec().action_dim];
    for _ in 0..3 {
        assert!(v.step(&a).unwrap().finished.is_empty());
    }
    let killed = std::process::Command::new("kill")
        .args(["-9", &pids[0].to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let r = v.step(&a).unwrap();
    assert_eq!(r.finished.len(), 1, "{:?}", r.finished);
    let failed = &r.finished[0];
    assert_eq!((failed.env, failed.seed, failed.success), (0, 7, false));
    let msg = failed.error.as_deref().expect("the failure says why");
    assert!(msg.contains("killed by signal 9"), "{msg}");
    assert!(r.obs.episode_start[0] && !r.obs.episode_start[1]);
    // The run goes on: env 0 starts its next seed on the restarted worker, env 1 is untouched
    // and ends its 8-step episode normally.
    let mut ended = vec![];
    for _ in 0..8 {
        ended.extend(v.step(&a).unwrap().finished);
    }
    let env1 = ended.iter().find(|e| e.env == 1).expect("env 1 finished");
    assert_eq!((env1.seed, env1.len, env1.error.clone()), (8, 8, None));
    let env0 = ended
        .iter()
        .find(|e| e.env == 0)
        .expect("env 0 finished again");
    assert_eq!((env0.seed, env0.len, env0.error.clone()), (9, 8, None));
}

#[test]
fn maniskill_killed_worker_fails_both_halves_of_its_block() {
    if !venv_or_skip("maniskill_killed_worker_fails_both_halves_of_its_block") {
        return;
    }
    use crate::batch_env::BatchEnv;
    // One worker, 4 envs: stepped as two halves (envs 0-1, 2-3), the groups of a pipelined
    // evaluation. The worker dies while the first half is with the policy and the second is
    // being simulated: the second half fails at once, the first at its next step, each env
    // with the seed it was given for its next episode, and the restarted worker goes on.
    let mut pool = make_worker_pool("maniskill:StackCube-v1", &opts(1, 8), 4)
        .unwrap()
        .expect("a ManiSkill task gets a pool");
    assert_eq!(pool.groups(), vec![0..2, 2..4]);
    let a = vec![0.0; 2 * pool.spec().action_dim];
    pool.reset_all(&[10, 11, 12, 13]);
    let on = [true, true];
    pool.start_group(0, &a, &on, &[20, 21]).unwrap();
    pool.start_group(1, &a, &on, &[22, 23]).unwrap();
    let first = pool.finish_group(0).unwrap();
    assert!(first.iter().all(|s| s.as_ref().unwrap().error.is_none()));
    let pid = pool.worker_pids()[0];
    let killed = std::process::Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let check = |stepped: Vec<Option<crate::batch_env::Stepped>>| {
        for s in stepped {
            let s = s.expect("every env of the half stepped");
            let msg = s.error.as_deref().expect("the failure says why");
            assert!(msg.contains("killed by signal 9"), "{msg}");
            assert!(s.result.terminated && !s.result.success && s.next.is_some());
        }
    };
    check(pool.finish_group(1).unwrap());
    pool.start_group(0, &a, &on, &[20, 21]).unwrap();
    check(pool.finish_group(0).unwrap());
    assert_ne!(pool.worker_pids()[0], pid, "restarted");
    // Both halves step normally on the new worker, pipelined and whole.
    pool.start_group(0, &a, &on, &[30, 31]).unwrap();
    pool.start_group(1, &a, &on, &[32, 33]).unwrap();
    for g in [0, 1] {
        let stepped = pool.finish_group(g).unwrap();
        assert!(stepped.iter().all(|s| s.as_ref().unwrap().error.is_none()));
    }
    // Whole-batch stepping: a worker killed between steps fails all four episodes in one step.
    let pid = pool.worker_pids()[0];
    let mut v = VecEnv::from_batch(Box::new(pool), 40);
    let a = vec![0.0; 4 * v.spec().action_dim];
    assert!(v.step(&a).unwrap().finished.is_empty());
    std::process::Command::new("kill")
        .args(["-9", &pid.to_string()])
        .status()
        .unwrap();
    let r = v.step(&a).unwrap();
    let mut failed: Vec<(usize, u64)> = r.finished.iter().map(|e| (e.env, e.seed)).collect();
    failed.sort();
    assert_eq!(
        failed,
        vec![(0, 40), (1, 41), (2, 42), (3, 43)],
        "{:?}",
        r.finished
    );
    assert!(r.finished.iter().all(|e| e.error.is_some() && !e.success));
    assert!(v.step(&a).unwrap().finished.is_empty(), "the run goes on");
}

#[test]
fn maniskill_hung_worker_is_killed_at_its_deadline_and_the_run_continues() {
    if !venv_or_skip("maniskill_hung_worker_is_killed_at_its_deadline_and_the_run_continues") {
        return;
    }
    // The test hook of maniskill_worker.py: a worker whose pid is in this file sleeps (neither
    // answers nor dies) at its next step. Other tests' workers never find their pid in it.
    let tmp = tempfile::tempdir().unwrap();
    let hang = tmp.path().join("hang-pid");
    std::env::set_var("CROSTA_WORKER_TEST_HANG_FILE", &hang);
    let mut pool = make_worker_pool("maniskill:StackCube-v1", &opts(2, 8), 2)
        .unwrap()
        .expect("a ManiSkill task gets a pool");
    pool.set_request_timeout(std::time::Duration::from_secs(4));
    let pids = pool.worker_pids();
    let mut v = VecEnv::from_batch(Box::new(pool), 7);
    let a = vec![0.0; 2 * v.spec().action_dim];
    for _ in 0..3 {
        assert!(v.step(&a).unwrap().finished.is_empty());
    }
    std::fs::write(&hang, pids[1].to_string()).unwrap();
    let t0 = std::time::Instant::now();
    let r = v.step(&a).unwrap();
    let waited = t0.elapsed();
    assert!(!hang.exists(), "the hung worker claimed the hook file");
    assert_eq!(r.finished.len(), 1, "{:?}", r.finished);
    let failed = &r.finished[0];
    assert_eq!((failed.env, failed.seed, failed.success), (1, 8, false));
    let msg = failed.error.as_deref().expect("the failure says why");
    assert!(
        msg.contains(&format!("(pid {})", pids[1]))
            && msg.contains("did not answer within 4 s (CROSTA_WORKER_TIMEOUT_S) and was killed"),
        "{msg}"
    );
    assert!(waited.as_secs_f64() >= 4.0, "it waited for the deadline");
    assert!(r.obs.episode_start[1] && !r.obs.episode_start[0]);
    // The hung process is gone, and the run goes on: env 0 ends its 8-step episode normally,
    // env 1 runs its next seed on the restarted worker (which has the same deadline).
    let alive = std::process::Command::new("kill")
        .args(["-0", &pids[1].to_string()])
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(!alive.success(), "the hung worker was killed");
    let mut ended = vec![];
    for _ in 0..8 {
        ended.extend(v.step(&a).unwrap().finished);
    }
    let env0 = ended.iter().find(|e| e.env == 0).expect("env 0 finished");
    assert_eq!((env0.seed, env0.len, env0.error.clone()), (7, 8, None));
    let env1 = ended
        .iter()
        .find(|e| e.env == 1)
        .expect("env 1 finished again");
    assert_eq!((env1.seed, env1.len, env1.error.clone()), (10, 8, None));
}

#[test]
fn worker_timeout_is_positive_seconds_or_a_clear_error() {
    use super::worker::{parse_timeout, DEFAULT_TIMEOUT_S};
    use std::time::Duration;
    assert_eq!(
        parse_timeout(None).unwrap(),
        Duration::from_secs_f64(DEFAULT_TIMEOUT_S)
    );
    assert_eq!(
        parse_timeout(Some(" 2.5")).unwrap(),
        Duration::from_millis(2500)
    );
    for bad in ["0", "-3", "soon", "inf", ""] {
        let e = parse_timeout(Some(bad)).unwrap_err().to_string();
        assert!(
            e.contains("CROSTA_WORKER_TIMEOUT_S") && e.contains("positive number of seconds"),
            "{bad}: {e}"
        );
    }
}

#[test]
fn maniskill_collection_is_the_same_for_any_worker_count() {
    if !venv_or_skip("maniskill_collection_is_the_same_for_any_worker_count") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let collect = |threads: usize| {
        let dir = tmp.path().join(format!("w{threads}"));
        let o = CollectOptions {
            episodes: 3,
            seed: 21,
            perturb: PerturbConfig {
                prob: 1.0,
                len_range: (15, 25),
                ..PerturbConfig::default()
            },
            episodes_per_shard: 2,
            threads,
            max_episode_steps: Some(90),
            ..CollectOptions::default()
        };
        let stats = collect_to_dataset("maniskill:StackCube-v1", &o, &dir, &mut |_, _| {}).unwrap();
        (dir, stats)
    };
    // One worker, two workers: the same files, byte for byte (workers rebuild the scene at
    // every episode, so an episode depends on its seed only; in-process collection does not,
    // and its datasets differ from these after the first perturbed contact, docs §10).
    let (d0, s0) = collect(1);
    let (d2, s2) = collect(2);
    let d1 = tmp.path().join("w3");
    let o3 = collect(3);
    assert_eq!(s0, s2);
    assert_eq!(s0, o3.1);
    assert_eq!(s2.episodes, 3);
    let mut names: Vec<_> = std::fs::read_dir(&d0)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert!(names.len() >= 3, "{names:?}");
    for name in names {
        let f0 = std::fs::read(d0.join(&name)).unwrap();
        for d in [&d1, &d2] {
            assert!(
                f0 == std::fs::read(d.join(&name)).unwrap(),
                "{} differs from the one-worker collection's",
                d.join(&name).display()
            );
        }
    }
}

#[test]
fn maniskill_collection_worker_killed_mid_episode_is_restarted_and_the_episode_redone() {
    use super::collect::{collect_episode_on, ExpertEnv};
    use super::collect_workers::RemoteExpertEnv;
    use super::worker::WorkerConfig;
    if !venv_or_skip(
        "maniskill_collection_worker_killed_mid_episode_is_restarted_and_the_episode_redone",
    ) {
        return;
    }
    let cfg = WorkerConfig {
        venv: super::venv_from_env().unwrap(),
        env_id: "StackCube-v1".into(),
        max_episode_steps: Some(40),
        image_size: None,
    };
    let perturb = PerturbConfig::default();
    let mut envs = RemoteExpertEnv::start_many(&cfg, 2).unwrap();
    let mut other = envs.pop().unwrap();
    let mut env = envs.pop().unwrap();
    let clean = collect_episode_on(&mut other, &perturb, 4).unwrap();
    env.reset(4).unwrap();
    let (a, _) = env.act(None).unwrap();
    env.step(&a).unwrap();
    let killed = std::process::Command::new("kill")
        .args(["-9", &env.pid().to_string()])
        .status()
        .unwrap();
    assert!(killed.success());
    let err = env.step(&a).unwrap_err().to_string();
    assert!(err.contains("killed by signal 9"), "{err}");
    let old = env.pid();
    env.restart().unwrap();
    assert_ne!(env.pid(), old);
    let redone = collect_episode_on(&mut env, &perturb, 4).unwrap();
    assert_eq!(redone.len, clean.len);
    assert_eq!(
        redone.actions, clean.actions,
        "the redone episode is the seed's episode"
    );
    assert_eq!(redone.extero, clean.extero);
}

#[test]
fn maniskill_dynamic_schedule_is_the_same_for_any_worker_count() {
    if !venv_or_skip("maniskill_dynamic_schedule_is_the_same_for_any_worker_count") {
        return;
    }
    // 3 slots, 7 episodes of 5 steps per evaluation, two evaluations on the same envs (as
    // `eval::evaluate` does for several seeds): in-process, 1 and 2 workers see the same
    // observations and report the same episodes on the same slots.
    use crate::vec_env::{BatchObs, Schedule};
    let id = "maniskill:StackCube-v1";
    let run = |workers: usize| {
        let mut v = VecEnv::make(id, &opts(workers, 5), 3, 100).unwrap();
        let (mut seen, mut episodes) = (vec![], vec![]);
        for base in [100u64, 200] {
            v.set_base_seed(base);
            let mut rng = SplitMix64::new(base);
            let a_dim = v.spec().action_dim;
            let mut policy = |o: &BatchObs| {
                seen.push([o.proprio.clone(), o.extero.clone()].concat());
                (0..o.batch * a_dim)
                    .map(|_| rng.range(-1.0, 1.0))
                    .collect::<Vec<f32>>()
            };
            let stats = v.evaluate_with(&mut policy, 7, Schedule::Dynamic).unwrap();
            episodes.extend(
                stats
                    .episodes
                    .iter()
                    .map(|e| (e.env, e.seed, e.len, e.success, e.error.clone())),
            );
        }
        (seen, episodes)
    };
    let (obs0, ep0) = run(0);
    assert_eq!(ep0.len(), 14);
    assert!(ep0.iter().all(|e| e.4.is_none()), "{ep0:?}");
    for w in [1, 2] {
        let (obs, ep) = run(w);
        assert_eq!(ep, ep0, "{w} workers: other episodes");
        assert_eq!(obs.len(), obs0.len());
        for (t, (x, y)) in obs.iter().zip(&obs0).enumerate() {
            assert_eq!(x, y, "{w} workers, policy call {t}: other observations");
        }
    }
}

#[test]
fn maniskill_pipelined_eval_is_the_same_as_whole_batch_stepping() {
    if !venv_or_skip("maniskill_pipelined_eval_is_the_same_as_whole_batch_stepping") {
        return;
    }
    // A (random-weight) sta policy through `PolicyRunner`, 5 slots, 11 episodes of at most 6
    // steps, two evaluations on the same envs, both schedules: in-process (whole batch, one
    // policy call per step), 1 worker and 2 workers (pipelined: the policy steps each half of
    // a worker's block as its reply arrives, while the worker simulates the other half) report
    // the same episodes, bit for bit (returns compared exactly: every action enters them).
    use crate::masking::MaskSchedule;
    use crate::policy_runner::PolicyRunner;
    use crate::vec_env::{BatchObs, BatchPolicy, Schedule};
    use crosta_models::{build_policy, Arch, ModelConfig, StepMode};
    use std::ops::Range;

    /// Counts the calls a runner gets, by kind.
    struct Counted<'a> {
        inner: PolicyRunner<'a>,
        whole: usize,
        rows: usize,
    }
    impl BatchPolicy for Counted<'_> {
        fn act(&mut self, obs: &BatchObs) -> Vec<f32> {
            self.whole += 1;
            BatchPolicy::act(&mut self.inner, obs)
        }
        fn steps_rows_alike(&self) -> bool {
            self.inner.steps_rows_alike()
        }
        fn act_rows(&mut self, rows: Range<usize>, obs: &BatchObs) -> Vec<f32> {
            self.rows += 1;
            BatchPolicy::act_rows(&mut self.inner, rows, obs)
        }
    }

    let id = "maniskill:StackCube-v1";
    let spec = VecEnv::make(id, &opts(0, 6), 1, 0).unwrap().spec().clone();
    let cfg = ModelConfig {
        d_model: 32,
        n_layers: 1,
        n_heads: 2,
        history: 3,
        ..ModelConfig::small(Arch::Sta)
    };
    let p = build_policy(&cfg, &spec, 3).unwrap();
    type Episode = (usize, u64, usize, u32, bool, Option<String>);
    let run = |workers: usize, schedule: Schedule| {
        let mut v = VecEnv::make(id, &opts(workers, 6), 5, 0).unwrap();
        let (mut episodes, mut calls) = (Vec::<Episode>::new(), (0, 0));
        for base in [300u64, 400] {
            v.set_base_seed(base);
            let runner = PolicyRunner::new(
                p.as_ref(),
                5,
                StepMode::Cached,
                MaskSchedule::paper(5, base),
            )
            .unwrap();
            let mut policy = Counted {
                inner: runner,
                whole: 0,
                rows: 0,
            };
            let stats = v.evaluate_with(&mut policy, 11, schedule).unwrap();
            assert!(policy.inner.take_error().is_none());
            calls = (calls.0 + policy.whole, calls.1 + policy.rows);
            episodes.extend(stats.episodes.iter().map(|e| {
                (
                    e.env,
                    e.seed,
                    e.len,
                    e.ret.to_bits(),
                    e.success,
                    e.error.clone(),
                )
            }));
        }
        (episodes, calls)
    };
    for schedule in [Schedule::Fixed, Schedule::Dynamic] {
        let (ep0, calls0) = run(0, schedule);
        assert_eq!(ep0.len(), 22);
        assert!(ep0.iter().all(|e| e.5.is_none()), "{ep0:?}");
        assert_eq!(calls0.1, 0, "in-process: whole-batch steps only");
        let (ep1, calls1) = run(1, schedule);
        assert_eq!(calls1.0, 0, "one worker: its two halves pipelined");
        assert!(calls1.1 > 0);
        assert_eq!(ep1, ep0, "{schedule:?}: 1 worker differs from in-process");
        let (ep2, calls2) = run(2, schedule);
        assert_eq!(calls2.0, 0, "two workers: pipelined steps only");
        assert!(calls2.1 > 0);
        assert_eq!(
            ep2, ep0,
            "{schedule:?}: 2 workers (pipelined) differ from in-process"
        );
    }
}
