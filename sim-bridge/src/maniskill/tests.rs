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
fn maniskill_seeds_fit_32_bits_and_keep_small_seeds() {
    for s in [0u64, 1, 12345, (1 << 31) - 1] {
        assert_eq!(maniskill_seed(s), s);
    }
    let eval: Vec<u64> = (0..100).map(|j| maniskill_seed((1 << 40) + j)).collect();
    assert!(eval.iter().all(|&s| ((1 << 31)..(1 << 32)).contains(&s)));
    let mut uniq = eval.clone();
    uniq.sort();
    uniq.dedup();
    assert_eq!(uniq.len(), eval.len());
    assert_eq!(maniskill_seed(u64::MAX), maniskill_seed(u64::MAX));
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
    assert_eq!(v.python_release, "3.11.7");
    assert_eq!(v.vulkan_dir, None);
}

/// The embedded interpreter is the venv's release, so stdlib extension modules load (a binary
/// that picked up another libpython 3.11.x from the loader's path failed on `import ssl`).
#[test]
fn maniskill_embedded_python_loads_stdlib_extension_modules() {
    let Some(venv) = venv_or_skip("maniskill_embedded_python_loads_stdlib_extension_modules")
    else {
        return;
    };
    python::with_python(|py| {
        python::bridge(py, &venv).unwrap();
        for m in ["ssl", "_ssl", "ctypes", "sqlite3", "lzma"] {
            if let Err(e) = py.import(m) {
                panic!("{}", python::py_error(py, &format!("import {m}"), &e));
            }
        }
    });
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

/// Makes the next `step` of `env`'s Python bridge raise (once: a recreated env is clean).
fn inject_step_error(env: &ManiSkillEnv) {
    use pyo3::prelude::*;
    super::python::with_python(|py| {
        let code = c"def inject(b):\n    def step(a):\n        raise RuntimeError('injected failure')\n    b.step = step\n";
        let m = pyo3::types::PyModule::from_code(py, code, c"inject.py", c"crosta_inject").unwrap();
        m.getattr("inject")
            .unwrap()
            .call1((env.py_bridge().bind(py),))
            .unwrap();
    });
}

#[test]
fn maniskill_python_error_in_recovery_mode_ends_the_episode_and_continues() {
    let Some(venv) = venv_or_skip("maniskill_python_error_in_recovery_mode") else {
        return;
    };
    let mut env = ManiSkillEnv::with_venv(venv, "StackCube-v1", None).unwrap();
    env.set_recover(true);
    env.try_reset(0).unwrap();
    env.step(&[0.0; 8]).unwrap();
    let before = python_errors_survived();
    inject_step_error(&env);
    let r = env
        .step(&[0.0; 8])
        .expect("recovery mode turns the error into a failed episode");
    assert!(r.terminated && !r.success);
    assert_eq!(python_errors_survived(), before + 1);
    // The env was recreated: the next episode runs normally.
    env.reset(1);
    let r = env.step(&[0.0; 8]).unwrap();
    assert_eq!(r.info.elapsed_steps, 1);
}

#[test]
fn maniskill_expert_collection_training_and_evaluation() {
    use crate::collect_dataset::CollectOptions;
    use crate::perturb::PerturbConfig;
    use crosta_models::data::Dataset;
    let Some(venv) = venv_or_skip("maniskill_expert_collection_training_and_evaluation") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let opts = CollectOptions {
        episodes: 2,
        seed: 3,
        perturb: PerturbConfig {
            prob: 1.0,
            len_range: (15, 25),
            ..PerturbConfig::default()
        },
        episodes_per_shard: 1,
        ..CollectOptions::default()
    };
    // A Python error in the first episode: the env is recreated and the episode redone.
    let mut env = ManiSkillEnv::with_venv(
        venv,
        "StackCube-v1",
        Some(collect::default_collect_steps("StackCube-v1")),
    )
    .unwrap();
    inject_step_error(&env);
    let original = super::python::with_python(|py| env.py_bridge().bind(py).as_ptr() as usize);
    let expert_env = collect::InProcess::new(&mut env).unwrap();
    let mut calls = vec![];
    let stored = CollectOptions {
        max_episode_steps: Some(collect::default_collect_steps("StackCube-v1")),
        threads: 0,
        ..opts.clone()
    };
    let stats = crate::collect_dataset::collect_with(
        "maniskill:StackCube-v1",
        &stored,
        "maniskill-ik-stackcube-v1",
        vec![Box::new(expert_env)],
        &data,
        &mut |d, t| calls.push((d, t)),
        &|_| unreachable!("one in-process env"),
    )
    .expect("collection survives one Python error");
    assert_eq!(calls.last(), Some(&(2, 2)));
    let now = super::python::with_python(|py| env.py_bridge().bind(py).as_ptr() as usize);
    assert_ne!(
        original, now,
        "the failing episode recreated the Python env"
    );
    assert_eq!(stats.episodes, 2);
    assert!(stats.perturbed_step_fraction > 0.0);
    let ds = Dataset::open(&data).unwrap();
    assert_eq!(ds.spec().task, "maniskill:StackCube-v1");
    assert_eq!(ds.spec().max_episode_steps, 200);
    for i in 0..ds.len() {
        let e = ds.episode(i).unwrap();
        assert_eq!(e.meta.seed, 3 + i as u64);
        assert_eq!(e.meta.expert_id, "maniskill-ik-stackcube-v1");
        assert_eq!(
            e.meta.perturbations.len(),
            1,
            "prob 1: one window per episode"
        );
        for (t, &c) in e.clean.iter().enumerate() {
            let inside = e
                .meta
                .perturbations
                .iter()
                .any(|&(s, n)| t >= s && t < s + n);
            assert_eq!(c == 0, inside, "episode {i} step {t}");
        }
        assert!(e.action.data().iter().all(|v| (-1.0..=1.0).contains(v)));
    }
    // Resuming a finished collection adds nothing.
    let again = CollectOptions {
        resume: true,
        ..opts.clone()
    };
    let stats2 = collect_to_dataset_for_test(&data, &again);
    assert_eq!(stats2.episodes, 2);

    train_and_evaluate_briefly(&ds, "maniskill:StackCube-v1", tmp.path());
}

/// 5 training steps of a small STA policy on `ds`, then a 2-episode evaluation on `task`
/// (10 steps each), checking the losses are finite and the episodes run to their end.
fn train_and_evaluate_briefly(ds: &crosta_models::data::Dataset, task: &str, tmp: &Path) {
    use crate::eval::{evaluate, EvalOptions};
    use crosta_models::train::{TrainConfig, Trainer};
    use crosta_models::{build_policy, Arch, ModelConfig};
    let cfg = TrainConfig {
        steps: 5,
        batch: 2,
        threads: 1,
        window_len: 16,
        progress: false,
        ckpt_every: 5,
        val_every: 5,
        log_every: 1,
        ..TrainConfig::default()
    };
    let mcfg = ModelConfig::preset("small", Arch::Sta).unwrap();
    let policy = build_policy(&mcfg, ds.spec(), 0).unwrap();
    let run = tmp.join("run");
    let mut trainer = Trainer::new(policy, ds, cfg, &run).unwrap();
    let summary = trainer.run(None).unwrap();
    assert_eq!(summary.steps, 5);
    assert!(summary.final_loss.is_finite());
    let eval = EvalOptions {
        episodes: 2,
        seeds: vec![0],
        num_envs: 2,
        max_steps: Some(10),
        ..EvalOptions::default()
    };
    let report = evaluate(trainer.policy(), task, &eval).unwrap();
    assert_eq!(report.episodes, 2);
    assert_eq!(report.env_id, task);
    // Full-length episodes: a Python error (e.g. a seed ManiSkill rejects) would end one early
    // (the counter of survived errors is process-wide, so other tests may move it).
    assert!(
        report.per_episode.iter().all(|e| e.len == 10 || e.success),
        "{:?}",
        report.per_episode
    );
}

/// A 2-episode perturbed collection on `task` (`maniskill:<id>`) with its expert, its dataset
/// stats and layout, then `train_and_evaluate_briefly`.
fn expert_collection_training_and_evaluation(
    test: &str,
    task: &str,
    expert: &str,
    steps: usize,
    dims: (usize, usize),
) {
    use crate::collect_dataset::{collect_to_dataset, CollectOptions};
    use crate::perturb::PerturbConfig;
    use crosta_models::data::Dataset;
    if venv_or_skip(test).is_none() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let opts = CollectOptions {
        episodes: 2,
        seed: 0,
        perturb: PerturbConfig {
            prob: 1.0,
            len_range: (15, 25),
            ..PerturbConfig::default()
        },
        ..CollectOptions::default()
    };
    let stats = collect_to_dataset(task, &opts, &data, &mut |_, _| {}).unwrap();
    assert_eq!(stats.episodes, 2);
    assert!(stats.perturbed_step_fraction > 0.0);
    // The experts solve most seeds (README table); both of two failing is a regression.
    assert!(stats.expert_success_rate >= 0.5, "{stats:?}");
    let ds = Dataset::open(&data).unwrap();
    assert_eq!(ds.spec().task, task);
    assert_eq!(ds.spec().max_episode_steps, steps);
    assert_eq!((ds.spec().proprio_dim, ds.spec().action_dim), dims);
    for i in 0..ds.len() {
        let e = ds.episode(i).unwrap();
        assert_eq!(e.meta.expert_id, expert);
        for (t, &c) in e.clean.iter().enumerate() {
            let inside = e
                .meta
                .perturbations
                .iter()
                .any(|&(s, n)| t >= s && t < s + n);
            assert_eq!(c == 0, inside, "episode {i} step {t}");
        }
    }
    train_and_evaluate_briefly(&ds, task, tmp.path());
}

#[test]
fn maniskill_two_robot_stack_cube_expert_collection_training_and_evaluation() {
    expert_collection_training_and_evaluation(
        "maniskill_two_robot_stack_cube_expert_collection_training_and_evaluation",
        "maniskill:TwoRobotStackCube-v1",
        "maniskill-ik-tworobotstackcube-v1",
        300,
        (18, 16),
    );
}

#[test]
fn maniskill_unitree_g1_transport_box_expert_collection_training_and_evaluation() {
    expert_collection_training_and_evaluation(
        "maniskill_unitree_g1_transport_box_expert_collection_training_and_evaluation",
        "maniskill:UnitreeG1TransportBox-v1",
        "maniskill-ik-unitreeg1transportbox-v1",
        250,
        (25, 25),
    );
}

/// `collect_to_dataset` through the registry route (the `maniskill:` prefix).
fn collect_to_dataset_for_test(
    dir: &Path,
    opts: &crate::collect_dataset::CollectOptions,
) -> crosta_models::data::DatasetStats {
    crate::collect_dataset::collect_to_dataset("maniskill:StackCube-v1", opts, dir, &mut |_, _| {})
        .unwrap()
}

#[test]
fn maniskill_import_h5_written_by_record_episode() {
    use pyo3::prelude::*;
    let Some(venv) = venv_or_skip("maniskill_import_h5_written_by_record_episode") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().display().to_string();
    // A fixture in ManiSkill's own format: the expert under mani_skill's RecordEpisode wrapper.
    let h5: String = super::python::with_python(|py| {
        let m = super::python::expert_module(py, &venv).unwrap();
        m.call_method1("record_h5", ("StackCube-v1", dir, "fixture", 2, 5, 100))
            .unwrap()
            .extract()
            .unwrap()
    });
    let info = import::h5_info(Path::new(&h5)).unwrap();
    assert_eq!(info.env_id, "StackCube-v1");
    assert_eq!(info.control_mode, "pd_joint_delta_pos");
    assert_eq!(info.episodes, 2);
    let out = tmp.path().join("ds");
    let stats = import::import_h5(Path::new(&h5), &out, 50).unwrap();
    assert_eq!(stats.episodes, 2);
    assert_eq!(stats.perturbed_step_fraction, 0.0);
    let ds = crosta_models::data::Dataset::open(&out).unwrap();
    assert_eq!(ds.spec().task, "maniskill:StackCube-v1");
    // The first imported observation is what our env observes after the same seeded reset.
    let mut env = ManiSkillEnv::with_venv(venv, "StackCube-v1", None).unwrap();
    for i in 0..2 {
        let e = ds.episode(i).unwrap();
        assert_eq!(e.meta.seed, 5 + i as u64);
        let obs = env.try_reset(e.meta.seed).unwrap();
        let p = obs.proprio.len();
        let close = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
        assert!(
            close(&e.proprio.data()[..p], &obs.proprio),
            "episode {i} proprio"
        );
        let x = obs.extero.len();
        assert!(
            close(&e.extero.as_ref().unwrap().data()[..x], &obs.extero),
            "episode {i} extero"
        );
    }
    // Other control modes are refused with the conversion command.
    let json = h5.replace(".h5", ".json");
    let text = std::fs::read_to_string(&json).unwrap();
    std::fs::write(&json, text.replace("pd_joint_delta_pos", "pd_joint_pos")).unwrap();
    let err = import::import_h5(Path::new(&h5), &tmp.path().join("ds2"), 50)
        .unwrap_err()
        .to_string();
    assert!(err.contains("replay_trajectory"), "{err}");
}

#[test]
fn maniskill_missing_cpu_render_runtime_is_a_one_line_error() {
    let err = CpuRender::locate(Path::new("/nonexistent/crosta-cpu-render"))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("tools/setup-maniskill.sh --cpu-render"),
        "{err}"
    );
    assert!(err.contains("/nonexistent/crosta-cpu-render"), "{err}");
    assert!(!err.contains('\n'), "{err}");
}

/// Marker the child process prints when the camera checks passed.
const CAMERAS_OK: &str = "crosta-maniskill-cameras-ok";

/// StackCube-v1 with its two cameras at 128² pixels: shapes, spec, non-constant images that
/// change when the arm moves, state layout unchanged. Runs in a child process under the
/// CPU-render runtime (`tools/setup-maniskill.sh --cpu-render`); skipped when it is missing.
#[test]
fn maniskill_stackcube_cameras_render() {
    let Some(venv) = venv_or_skip("maniskill_stackcube_cameras_render") else {
        return;
    };
    if !render::render_active() {
        let runtime = match CpuRender::locate(&render::render_prefix(&venv.root)) {
            Ok(r) => r,
            Err(e) => {
                eprintln!("skipping maniskill_stackcube_cameras_render: {e}");
                return;
            }
        };
        let exe = std::env::current_exe().expect("test binary path");
        let name = format!(
            "{}::maniskill_stackcube_cameras_render",
            module_path!()
                .split_once("::")
                .map_or(module_path!(), |(_, m)| m)
        );
        let out = runtime
            .command(
                &exe,
                [name.as_str(), "--exact", "--nocapture", "--test-threads=1"],
            )
            .output()
            .expect("starting the test binary under the CPU-render loader");
        let text = format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            out.status.success(),
            "child under the runtime failed:\n{text}"
        );
        assert!(
            text.contains(CAMERAS_OK),
            "child did not run the checks:\n{text}"
        );
        return;
    }
    let mut env = ManiSkillEnv::with_options(venv, "StackCube-v1", None, Some(128)).unwrap();
    let spec = env.spec().clone();
    let names: Vec<&str> = spec.cameras.iter().map(|c| c.name.as_str()).collect();
    assert_eq!(names, ["base_camera", "hand_camera"]);
    assert!(spec
        .cameras
        .iter()
        .all(|c| (c.height, c.width) == (128, 128)));
    assert_eq!(
        (spec.proprio_dim, spec.extero_dim),
        (9, 30),
        "state layout must not change with cameras"
    );
    let first = env.try_reset(3).unwrap();
    let mut rng = SplitMix64::new(5);
    let mut last = first.clone();
    for _ in 0..5 {
        last = env
            .step(&random_action(&mut rng, spec.action_dim))
            .unwrap()
            .obs;
    }
    for (obs, when) in [(&first, "reset"), (&last, "step 5")] {
        assert_eq!(obs.rgb.len(), 2, "{when}");
        for (name, img) in &obs.rgb {
            assert_eq!(img.shape(), [128, 128, 3], "{name} at {when}");
            let d = img.data();
            let (lo, hi) = (d.iter().min().unwrap(), d.iter().max().unwrap());
            assert!(hi > lo, "{name} at {when}: constant image ({lo})");
        }
    }
    // The wrist camera moves with the arm.
    assert_ne!(
        first.rgb[1].1.data(),
        last.rgb[1].1.data(),
        "hand_camera did not change"
    );
    println!("{CAMERAS_OK}");
}

/// The batched (GPU) backend's code path on the CPU: `BatchBridge` with physx_cpu and one env
/// steps exactly like `ManiSkillEnv` (same seed, same actions, same observations, same
/// auto-reset to the next seed), so what runs on a GPU is this code with N envs.
#[test]
fn maniskill_batched_backend_on_cpu_matches_the_single_env() {
    use crate::batch_env::BatchEnv;
    let Some(venv) = venv_or_skip("maniskill_batched_backend_on_cpu_matches_the_single_env") else {
        return;
    };
    let opts = EnvOptions {
        max_episode_steps: Some(6),
        ..EnvOptions::default()
    };
    let mut batched = gpu::GpuEnvs::new("StackCube-v1", &opts, 1, gpu::PHYSX_CPU).unwrap();
    let mut single = ManiSkillEnv::with_venv(venv, "StackCube-v1", Some(6)).unwrap();
    assert_eq!(batched.spec(), single.spec());
    let first = batched.reset_all(&[17]);
    assert_eq!(first[0], single.reset(17));
    let mut rng = SplitMix64::new(5);
    let mut ended = 0;
    for t in 0..9 {
        let a = random_action(&mut rng, single.spec().action_dim);
        let st = batched.step_all(&a, &[true], &[18]).unwrap()[0]
            .take()
            .expect("an active env steps");
        let r = single.step(&a).unwrap();
        assert_eq!(st.result.obs, r.obs, "step {t}");
        assert_eq!(
            (
                st.result.reward,
                st.result.terminated,
                st.result.truncated,
                st.result.success
            ),
            (r.reward, r.terminated, r.truncated, r.success),
            "step {t}"
        );
        assert_eq!(
            st.result.info.elapsed_steps, r.info.elapsed_steps,
            "step {t}"
        );
        assert_eq!(st.next.is_some(), r.done(), "step {t}");
        if let Some(next) = st.next {
            assert_eq!(
                next,
                single.reset(18),
                "the next episode starts from its seed"
            );
            ended += 1;
        }
    }
    assert_eq!(ended, 1, "a 6-step limit ends the episode once in 9 steps");
    // Too many envs for the CPU backend, cameras, and bad actions are clear errors.
    assert!(gpu::GpuEnvs::new("StackCube-v1", &opts, 2, gpu::PHYSX_CPU).is_err());
    let cams = EnvOptions {
        camera: true,
        ..opts.clone()
    };
    let e = gpu::GpuEnvs::new("StackCube-v1", &cams, 1, gpu::PHYSX_CPU)
        .err()
        .unwrap();
    assert!(e.to_string().contains("cameras"), "{e}");
    assert!(batched.step_all(&[f32::NAN; 8], &[true], &[0]).is_err());
}

/// The real GPU backend (`--sim-backend gpu`): runs where torch sees CUDA, else prints why it
/// is skipped; either way asking for it without CUDA must be a clear one-line error.
#[test]
fn maniskill_gpu_backend_steps_batches_or_says_why_not() {
    use crate::registry::{make_batch, SimBackend};
    let Some(venv) = venv_or_skip("maniskill_gpu_backend_steps_batches_or_says_why_not") else {
        return;
    };
    let opts = EnvOptions {
        max_episode_steps: Some(20),
        sim_backend: SimBackend::Gpu,
        ..EnvOptions::default()
    };
    if !gpu::cuda_available(&venv).unwrap() {
        let e = make_batch("maniskill:StackCube-v1", &opts, 4)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("needs a CUDA GPU") && !e.contains('\n'), "{e}");
        eprintln!(
            "skipping the GPU part of maniskill_gpu_backend_steps_batches_or_says_why_not: torch.cuda.is_available() is false on this machine"
        );
        return;
    }
    let n = 4;
    let mut v = crate::vec_env::VecEnv::make("maniskill:StackCube-v1", &opts, n, 100).unwrap();
    let a = v.spec().action_dim;
    let obs = v.reset();
    assert_eq!(obs.batch, n);
    // Env i's first observation depends on its seed only: seed 101 (env 1 here) gives the
    // same start as env 0 of a batch whose base seed is 101.
    let mut w = crate::vec_env::VecEnv::make("maniskill:StackCube-v1", &opts, n, 101).unwrap();
    let wobs = w.reset();
    let p = v.spec().proprio_dim + v.spec().extero_dim;
    let row = |o: &crate::vec_env::BatchObs, i: usize| {
        let mut r = o.proprio[i * o.proprio_dim..(i + 1) * o.proprio_dim].to_vec();
        r.extend_from_slice(&o.extero[i * o.extero_dim..(i + 1) * o.extero_dim]);
        r
    };
    assert_eq!(row(&obs, 1).len(), p);
    for (x, y) in row(&obs, 1).iter().zip(row(&wobs, 0)) {
        assert!((x - y).abs() < 1e-4, "{x} vs {y}");
    }
    let mut rng = SplitMix64::new(3);
    let mut finished = 0;
    for _ in 0..25 {
        let actions: Vec<f32> = (0..n * a).map(|_| rng.range(-1.0, 1.0)).collect();
        let st = v.step(&actions).unwrap();
        assert!(st.obs.proprio.iter().all(|x| x.is_finite()));
        finished += st.finished.len();
    }
    assert!(
        finished >= n,
        "a 20-step limit ends every env's episode in 25 steps"
    );
}
