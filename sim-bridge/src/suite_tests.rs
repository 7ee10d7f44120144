//! Integration tests of the planar suite: determinism, expert success (clean and perturbed),
//! induced failures with recovery, renderer pixels, error cases, the history requirement.

use crate::collect::{collect_episode, Episode};
use crate::env::{Env, FailureKind};
use crate::error::SimError;
use crate::expert::{Expert, RecallExpert};
use crate::geom::Pose2;
use crate::perturb::PerturbConfig;
use crate::registry::{list_tasks, make_env, make_expert, make_planar, EnvOptions};
use crate::render::{BACKGROUND, PEG};
use crate::tasks::NUM_ZONES;
use crate::vec_env::{BatchObs, VecEnv};

fn run(
    id: &str,
    expert: &mut dyn Expert,
    cfg: &PerturbConfig,
    seeds: std::ops::Range<u64>,
) -> Vec<Episode> {
    let mut env = make_env(id, &EnvOptions::default()).unwrap();
    seeds
        .map(|s| collect_episode(env.as_mut(), expert, cfg, s).unwrap())
        .collect()
}

fn rate(eps: &[Episode], f: impl Fn(&Episode) -> bool) -> f64 {
    eps.iter().filter(|e| f(e)).count() as f64 / eps.len() as f64
}

#[test]
fn expert_success_clean_and_perturbed() {
    for t in list_tasks() {
        let mut ex = make_expert(t.id).unwrap();
        let clean = run(t.id, ex.as_mut(), &PerturbConfig::none(), 0..50);
        let pert = run(t.id, ex.as_mut(), &PerturbConfig::always(), 1000..1050);
        let sc = rate(&clean, |e| e.success);
        let sp = rate(&pert, |e| e.success);
        let rec = rate(&pert, |e| e.had_failure_then_recovery);
        let clean_fail = rate(&clean, |e| !e.failures.is_empty());
        let mean_len = clean.iter().map(|e| e.len).sum::<usize>() as f64 / 50.0;
        eprintln!(
            "{}: clean success {sc:.2} (mean len {mean_len:.1}, with failures {clean_fail:.2}); perturbed success {sp:.2}; failure+recovery {rec:.2}",
            t.id
        );
        for e in pert.iter().filter(|e| !e.success).take(3) {
            eprintln!(
                "  perturbed failure seed {} len {} windows {:?} failures {:?}",
                e.seed, e.len, e.windows, e.failures
            );
        }
        for e in clean.iter().filter(|e| !e.success).take(3) {
            eprintln!(
                "  clean failure seed {} len {} failures {:?}",
                e.seed, e.len, e.failures
            );
        }
        assert!(sc >= 0.9, "{}: clean expert success {sc}", t.id);
        assert!(sp >= 0.7, "{}: perturbed expert success {sp}", t.id);
        assert!(rec >= 0.3, "{}: failure+recovery share {rec}", t.id);
        // Clean labels are false exactly inside the windows.
        for e in &pert {
            for (t_, c) in e.clean.iter().enumerate() {
                assert_eq!(*c, !e.windows.iter().any(|w| w.contains(t_)));
            }
        }
    }
}

#[test]
fn same_seed_same_observations() {
    for t in list_tasks() {
        let opts = EnvOptions {
            camera: true,
            ..Default::default()
        };
        let mut a = make_env(t.id, &opts).unwrap();
        let mut b = make_env(t.id, &opts).unwrap();
        let mut ea = make_expert(t.id).unwrap();
        let mut eb = make_expert(t.id).unwrap();
        let cfg = PerturbConfig::always();
        let x = collect_episode(a.as_mut(), ea.as_mut(), &cfg, 42).unwrap();
        let y = collect_episode(b.as_mut(), eb.as_mut(), &cfg, 42).unwrap();
        assert_eq!(x, y, "{}", t.id);
        assert_eq!(x.rgb[0].count(), x.len);
        let z = collect_episode(b.as_mut(), eb.as_mut(), &cfg, 43).unwrap();
        assert_ne!(x.extero[..8], z.extero[..8]);
        // Random actions too, observation by observation.
        let o1 = a.reset(7);
        let o2 = b.reset(7);
        assert_eq!(o1, o2);
        let mut rng = crate::rng::SplitMix64::new(3);
        for _ in 0..60 {
            let act: Vec<f32> = (0..4).map(|_| rng.range(-1.0, 1.0)).collect();
            let (r1, r2) = (a.step(&act).unwrap(), b.step(&act).unwrap());
            assert_eq!(r1, r2);
            if r1.done() {
                break;
            }
        }
    }
}

#[test]
fn perturbations_cause_failures_that_are_recovered() {
    let mut ex = make_expert("planar-peg").unwrap();
    let pert = run(
        "planar-peg",
        ex.as_mut(),
        &PerturbConfig::always(),
        2000..2040,
    );
    let missed = pert
        .iter()
        .filter(|e| e.failures.iter().any(|f| f.1 == FailureKind::MissedGrasp))
        .count();
    let hit = pert
        .iter()
        .filter(|e| e.failures.iter().any(|f| f.1 == FailureKind::Collision))
        .count();
    let rec = pert.iter().filter(|e| e.had_failure_then_recovery).count();
    eprintln!("planar-peg perturbed: {missed}/40 missed grasps, {hit}/40 collisions, {rec}/40 failure+recovery");
    assert!(missed > 0 && hit > 0, "both failure modes appear");
    assert!(rec * 10 >= 40 * 3);
    // Every failure happens at or after the window opens (the expert alone does not fail).
    for e in &pert {
        if let (Some(w), Some(f)) = (e.windows.first(), e.failures.first()) {
            assert!(
                f.0 >= w.start,
                "seed {}: failure at {} before window {:?}",
                e.seed,
                f.0,
                w
            );
        }
    }
    // p = 0: no windows, all clean.
    let clean = run("planar-peg", ex.as_mut(), &PerturbConfig::none(), 0..10);
    assert!(clean
        .iter()
        .all(|e| e.windows.is_empty() && e.clean.iter().all(|c| *c)));
}

#[test]
fn recall_needs_the_cue() {
    let id = "planar-recall";
    let mut expert = RecallExpert::new();
    let mut blind = RecallExpert::ignoring_cue();
    let good = run(id, &mut expert, &PerturbConfig::none(), 0..60);
    let base = run(id, &mut blind, &PerturbConfig::none(), 0..60);
    let (sg, sb) = (rate(&good, |e| e.success), rate(&base, |e| e.success));
    eprintln!(
        "planar-recall: expert with cue {sg:.2}, cue-ignoring baseline {sb:.2} (chance 0.33)"
    );
    assert!(sg >= 0.9);
    assert!((0.12..=0.55).contains(&sb), "baseline {sb}");
    // The cue is visible only briefly, and the arm leaves the lift within 16 steps of the last sighting.
    for e in &good {
        let cue_seen: Vec<usize> = (0..e.len)
            .filter(|t| {
                e.extero[t * e.extero_dim + 8..t * e.extero_dim + 8 + NUM_ZONES]
                    .iter()
                    .any(|v| *v > 0.5)
            })
            .collect();
        assert!(
            !cue_seen.is_empty() && cue_seen.len() <= 3 * 3,
            "seed {}",
            e.seed
        );
        let last = *cue_seen.last().unwrap();
        let moves =
            (last + 1..e.len).find(|t| e.actions[t * 4..t * 4 + 3].iter().any(|a| a.abs() > 1e-3));
        let first_move = moves.expect("the arm carries the puck after the cue");
        assert!(
            first_move - last <= 16,
            "decision {} steps after the last cue",
            first_move - last
        );
    }
}

#[test]
fn renderer_draws_peg_where_it_is() {
    let mut env = make_planar(
        "planar-peg",
        &EnvOptions {
            camera: true,
            ..Default::default()
        },
    )
    .unwrap();
    let obs = env.reset(5);
    assert_eq!(obs.rgb.len(), 1);
    assert_eq!(obs.rgb[0].1.shape(), &[64, 64, 3]);
    assert_eq!(obs.rgb[0].1.data(), &env.render(64).data[..]);
    let peg = Pose2::new(0.5, 0.1, 0.0);
    env.set_object(peg);
    let c = env.render(64);
    let (r, col) = c.pixel_of(peg.pos());
    assert_eq!(c.get(r as usize, col as usize), PEG);
    let (r2, c2) = c.pixel_of(Pose2::new(0.5, 0.2, 0.0).pos());
    assert_eq!(c.get(r2 as usize, c2 as usize), BACKGROUND);
    assert_eq!(c.get(63, 0), BACKGROUND);
    let peg_px = c.data.chunks(3).filter(|p| *p == PEG).count();
    // 19 cm × 5 cm of body at 2.5 cm/pixel ≈ 15 pixels.
    assert!((8..=30).contains(&peg_px), "{peg_px} peg pixels");
    // Other sizes work too.
    let big = make_planar(
        "planar-recall",
        &EnvOptions {
            camera: true,
            image_size: 96,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(big.spec().cameras[0].height, 96);
    assert!(big
        .render(96)
        .data
        .chunks(3)
        .any(|p| p == crate::render::ZONE));
}

#[test]
fn bad_input_is_an_error() {
    let mut env = make_env("planar-peg", &EnvOptions::default()).unwrap();
    env.reset(1);
    assert!(matches!(
        env.step(&[0.0; 3]),
        Err(SimError::ActionLength {
            expected: 4,
            got: 3
        })
    ));
    assert!(matches!(
        env.step(&[0.0, f32::NAN, 0.0, 0.0]),
        Err(SimError::NonFiniteAction { index: 1 })
    ));
    assert!(matches!(
        make_env("planar-nope", &EnvOptions::default()),
        Err(SimError::UnknownTask { .. })
    ));
    assert!(matches!(
        make_expert("StackCube-v1"),
        Err(SimError::UnknownTask { .. })
    ));
    let bad = EnvOptions {
        image_size: 2,
        ..Default::default()
    };
    assert!(matches!(
        make_env("planar-peg", &bad),
        Err(SimError::InvalidOption(_))
    ));
    let short = EnvOptions {
        max_episode_steps: Some(3),
        ..Default::default()
    };
    let mut e = make_env("planar-peg", &short).unwrap();
    for _ in 0..3 {
        e.step(&[0.0; 4]).unwrap();
    }
    assert!(matches!(e.step(&[0.0; 4]), Err(SimError::EpisodeOver)));
    let cfg = PerturbConfig {
        prob: 2.0,
        ..Default::default()
    };
    let mut ex = make_expert("planar-peg").unwrap();
    assert!(collect_episode(e.as_mut(), ex.as_mut(), &cfg, 0).is_err());
    let tasks = list_tasks();
    assert_eq!(tasks.len(), 2);
    assert!(tasks
        .iter()
        .all(|t| t.id.starts_with("planar-") && (t.kind == "precision" || t.kind == "history")));
}

#[test]
fn vec_env_batches_and_auto_resets() {
    let opts = EnvOptions {
        camera: true,
        image_size: 32,
        max_episode_steps: Some(20),
        ..Default::default()
    };
    let mut v = VecEnv::make("planar-peg", &opts, 3, 100).unwrap();
    let obs = v.reset();
    assert_eq!(
        (obs.batch, obs.proprio.len(), obs.extero.len()),
        (3, 12, 3 * 18)
    );
    assert_eq!(obs.rgb[0].data.len(), 3 * 32 * 32 * 3);
    assert!(obs.episode_start.iter().all(|s| *s));
    let mut calls = 0;
    let mut policy = |o: &BatchObs| {
        calls += 1;
        vec![0.3; o.batch * 4]
    };
    let stats = v.evaluate(&mut policy, 7).unwrap();
    let seeds: Vec<u64> = stats.episodes.iter().map(|e| e.seed).collect();
    assert_eq!(seeds, (100..107).collect::<Vec<_>>());
    assert!(stats.episodes.iter().all(|e| e.len == 20 && !e.success));
    // A constant action never reaches the peg: nothing held, nothing to fail at.
    assert!(stats
        .episodes
        .iter()
        .all(|e| !e.grasped && e.failures.is_empty()));
    assert_eq!(calls, 60, "one policy call per step for the whole batch");
    assert!(matches!(v.step(&[0.0; 5]), Err(SimError::BatchSize { .. })));
    // Experts driven through the batch (world views), reset at episode starts.
    let mut v = VecEnv::make("planar-recall", &EnvOptions::default(), 4, 0).unwrap();
    let mut experts: Vec<RecallExpert> = (0..4).map(|_| RecallExpert::new()).collect();
    let mut obs = v.reset();
    let mut done = Vec::new();
    while done.len() < 8 {
        let views = v.world_views();
        let mut actions = Vec::new();
        for (i, ex) in experts.iter_mut().enumerate() {
            if obs.episode_start[i] {
                ex.reset(0);
            }
            actions.extend(ex.act(views[i].as_ref().unwrap()));
        }
        let r = v.step(&actions).unwrap();
        done.extend(r.finished);
        obs = r.obs;
    }
    assert!(done.iter().all(|e| e.success), "{done:?}");
    // Success on recall needs a grasp; the per-episode trackers restart with each episode.
    assert!(done.iter().all(|e| e.grasped), "{done:?}");
    assert!(done
        .iter()
        .all(|e| !e.failures.contains(&crate::FailureKind::WrongTarget)));
}

#[test]
fn rollout_throughput() {
    for t in list_tasks() {
        let a = crate::bench::bench_rollout(t.id, false, 200_000).unwrap();
        let b = crate::bench::bench_rollout(t.id, true, 20_000).unwrap();
        eprintln!(
            "{}: {a:.0} steps/s without camera, {b:.0} with a 64x64 camera",
            t.id
        );
        assert!(a > 0.0 && b > 0.0);
    }
}
