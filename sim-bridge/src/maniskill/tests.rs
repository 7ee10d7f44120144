//! Tests of the ManiSkill bridge; each skips (prints a note, passes) when the venv is absent.
//! Python starts once per process, so the missing-venv checks use the pure locator functions.

use super::*;
use crate::env::Env;
use crate::error::SimError;
use crate::registry::make_env;
use crate::rng::SplitMix64;
use std::path::Path;

/// The venv, or `None` after printing why the test is skipped.
fn venv_or_skip(test: &str) -> Option<VenvInfo> {
    match venv_from_env() {
        Ok(v) => Some(v),
        Err(e) => {
            eprintln!("skipping {test}: {e}");
            None
        }
    }
}

fn random_action(rng: &mut SplitMix64, dim: usize) -> Vec<f32> {
    (0..dim).map(|_| rng.range(-1.0, 1.0)).collect()
}

/// Expected (proprio, extero, action) dims of the paper tasks in ManiSkill 3.0.1.
fn expected_dims(id: &str) -> (usize, usize, usize) {
    match id {
        "StackCube-v1" => (9, 30, 8),
        "PegInsertionSide-v1" => (9, 25, 8),
        "TwoRobotStackCube-v1" => (18, 40, 16),
        "UnitreeG1TransportBox-v1" => (25, 27, 25),
        _ => unreachable!(),
    }
}

#[test]
fn maniskill_paper_tasks_create_and_step() {
    let Some(venv) = venv_or_skip("maniskill_paper_tasks_create_and_step") else {
        return;
    };
    for id in PAPER_TASKS {
        let mut env = ManiSkillEnv::with_venv(venv.clone(), id, None).expect(id);
        let spec = env.spec().clone();
        assert_eq!(spec.task, format!("maniskill:{id}"));
        assert_eq!(spec.backend, "maniskill");
        assert_eq!(spec.control_mode, "pd_joint_delta_pos");
        assert_eq!(
            (spec.proprio_dim, spec.extero_dim, spec.action_dim),
            expected_dims(id),
            "{id}"
        );
        assert_eq!(spec.control_hz, 20.0, "{id}");
        let limit = if id == "StackCube-v1" { 50 } else { 100 };
        assert_eq!(spec.max_episode_steps, limit, "{id}");
        let obs = env.try_reset(1).expect(id);
        assert_eq!(obs.proprio.len(), spec.proprio_dim);
        assert_eq!(obs.extero.len(), spec.extero_dim);
        let mut rng = SplitMix64::new(7);
        for t in 1..=3 {
            let r = env
                .step(&random_action(&mut rng, spec.action_dim))
                .expect(id);
            assert_eq!(r.info.elapsed_steps, t, "{id}");
            assert_eq!(r.obs.proprio.len(), spec.proprio_dim);
            assert!(r
                .obs
                .extero
                .iter()
                .chain(&r.obs.proprio)
                .all(|v| v.is_finite()));
        }
        assert!(matches!(
            env.step(&[0.0; 3]),
            Err(SimError::ActionLength { got: 3, .. })
        ));
    }
}

#[test]
fn maniskill_same_seed_same_observations() {
    let Some(_) = venv_or_skip("maniskill_same_seed_same_observations") else {
        return;
    };
    let mut env = make_env("maniskill:StackCube-v1", &Default::default()).unwrap();
    let dim = env.spec().action_dim;
    let mut run = |seed: u64| {
        let mut obs = vec![env.reset(seed)];
        let mut rng = SplitMix64::new(11);
        for _ in 0..4 {
            obs.push(env.step(&random_action(&mut rng, dim)).unwrap().obs);
        }
        obs
    };
    let a = run(3);
    let b = run(3);
    let c = run(4);
    assert_eq!(a, b);
    assert_ne!(
        a[0].extero, c[0].extero,
        "different seeds place the cubes differently"
    );
    assert_ne!(a[0].extero, a[4].extero, "random actions move the gripper");
}

#[test]
fn maniskill_python_exceptions_are_errors_and_env_recreates() {
    let Some(venv) = venv_or_skip("maniskill_python_exceptions_are_errors_and_env_recreates")
    else {
        return;
    };
    let err = ManiSkillEnv::with_venv(venv.clone(), "NoSuchTask-v9", None)
        .err()
        .expect("unknown id must fail")
        .to_string();
    assert!(
        err.contains("Python raised") && err.contains("NoSuchTask-v9"),
        "{err}"
    );

    let mut env = ManiSkillEnv::with_venv(venv, "StackCube-v1", Some(5)).unwrap();
    assert_eq!(env.spec().max_episode_steps, 5);
    env.try_reset(0).unwrap();
    // 3 bytes are not a whole float32: numpy raises inside the bridge.
    let err = env
        .step_bytes(&[0u8; 3])
        .expect_err("malformed action")
        .to_string();
    assert!(
        err.contains("ManiSkill step: Python raised") && err.contains("Error"),
        "{err}"
    );
    env.recreate().unwrap();
    assert!(matches!(env.step(&[0.0; 8]), Err(SimError::EpisodeOver)));
    env.try_reset(0).unwrap();
    let mut last = None;
    for _ in 0..5 {
        last = Some(env.step(&[0.0; 8]).unwrap());
    }
    assert!(last.unwrap().truncated, "the step limit override truncates");
}

#[test]
fn maniskill_missing_venv_is_a_one_line_error() {
    let dir = Path::new("/nonexistent/crosta-venv");
    assert_eq!(
        venv_dir(Some("/nonexistent/crosta-venv"), Some("/root")).as_deref(),
        Some(dir)
    );
    assert_eq!(
        venv_dir(None, Some("/home/u")).unwrap(),
        Path::new("/home/u/.cache/crosta/maniskill-venv")
    );
    assert_eq!(venv_dir(Some(""), None), None);
    let msg = inspect_venv(dir).unwrap_err().to_string();
    assert!(!msg.contains('\n'), "{msg}");
    assert!(msg.contains("tools/setup-maniskill.sh") && msg.contains("/nonexistent/crosta-venv"));
}

#[test]
fn maniskill_venv_without_mani_skill_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("pyvenv.cfg"),
        "home = /usr/bin\nversion = 3.11.7\n",
    )
    .unwrap();
    let msg = inspect_venv(dir.path()).unwrap_err().to_string();
    assert!(msg.contains("mani_skill is not installed"), "{msg}");
    std::fs::create_dir_all(dir.path().join("lib/python3.11/site-packages/mani_skill")).unwrap();
    let v = inspect_venv(dir.path()).unwrap();
    assert_eq!(v.python_version, "3.11");
    assert_eq!(v.vulkan_dir, None);
}

/// Steps/s of StackCube-v1 with random actions (run with `--ignored --nocapture`).
#[test]
#[ignore]
fn maniskill_bench_stackcube_steps_per_second() {
    let Some(venv) = venv_or_skip("maniskill_bench_stackcube_steps_per_second") else {
        return;
    };
    let mut env = ManiSkillEnv::with_venv(venv, "StackCube-v1", None).unwrap();
    let mut rng = SplitMix64::new(1);
    let (mut steps, mut seed) = (0usize, 0u64);
    let start = std::time::Instant::now();
    env.reset(seed);
    while steps < 1000 {
        let r = env.step(&random_action(&mut rng, 8)).unwrap();
        steps += 1;
        if r.done() {
            seed += 1;
            env.reset(seed);
        }
    }
    let secs = start.elapsed().as_secs_f64();
    println!(
        "StackCube-v1 random actions: {:.1} steps/s ({steps} steps, {} resets)",
        steps as f64 / secs,
        seed
    );
}
