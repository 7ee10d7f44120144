//! Trainer tests: falling loss, clean-only loss, temporal masks, padding, determinism over
//! seeds and threads, exact resume, NaN/Inf stops, spec mismatch, validation callback,
//! normalization (loss in normalized units, statistics in checkpoints and on resume).

use super::*;
use crate::checkpoint::load_policy;
use crate::config::{Arch, ModelConfig};
use crate::data::{Dataset, DatasetWriter, EpisodeMeta, EpisodeRecord};
use crate::error::ModelError;
use crate::factory::build_policy;
use crate::normalize::{Affine, Normalizer};
use crate::normalized_policy::NormalizedPolicy;
use crate::policy::Policy;
use crosta_core::io::SafeFile;
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{EnvSpec, Tensor};
use std::collections::BTreeMap;
use std::path::Path;

fn spec(p: usize) -> EnvSpec {
    EnvSpec {
        task: "train-test".into(),
        backend: "embedded".into(),
        control_mode: "pd_joint_delta_pos".into(),
        proprio_dim: p,
        extero_dim: 4,
        cameras: vec![],
        action_dim: 3,
        control_hz: 20.0,
        max_episode_steps: 100,
    }
}

fn tiny(arch: Arch) -> ModelConfig {
    ModelConfig {
        arch,
        d_model: 16,
        n_layers: 1,
        n_heads: 2,
        history: 15,
        ffn_mult: 2,
        n_extero_tokens: 2,
        cnn_channels: 4,
        rnn_hidden: 16,
        tcn_kernel: 2,
        temporal_layers: 2,
        lag_clamp: None,
    }
    .normalized()
}

/// An episode of `t` steps whose action is a fixed linear function of proprio and extero;
/// steps 3 and 4 are perturbed (clean = 0).
fn episode(sp: &EnvSpec, t: usize, seed: u64) -> EpisodeRecord {
    let mut rng = Rng::new(seed);
    let proprio = normal_tensor(&mut rng, &[t, sp.proprio_dim], 0.0, 1.0);
    let extero = normal_tensor(&mut rng, &[t, sp.extero_dim], 0.0, 1.0);
    let mut action = Tensor::zeros(&[t, sp.action_dim]);
    for s in 0..t {
        for a in 0..sp.action_dim {
            let p = proprio.data()[s * sp.proprio_dim + a % sp.proprio_dim];
            let e = extero.data()[s * sp.extero_dim + a];
            action.data_mut()[s * sp.action_dim + a] = 0.6 * p - 0.4 * e;
        }
    }
    EpisodeRecord {
        proprio,
        extero: Some(extero),
        rgb: BTreeMap::new(),
        action,
        clean: (0..t).map(|s| u8::from(s != 3 && s != 4)).collect(),
        meta: EpisodeMeta::default(),
    }
}

fn write_ds(dir: &Path, eps: Vec<EpisodeRecord>) -> Dataset {
    let mut w = DatasetWriter::create(dir, &spec(3), serde_json::json!({}), 4).unwrap();
    for e in eps {
        w.append(e).unwrap();
    }
    w.finish().unwrap();
    Dataset::open(dir).unwrap()
}

fn standard_eps() -> Vec<EpisodeRecord> {
    let sp = spec(3);
    let mut v: Vec<EpisodeRecord> = (0..4).map(|i| episode(&sp, 24, 100 + i)).collect();
    v.push(episode(&sp, 10, 200)); // shorter than L: one right-padded window
    v
}

fn cfg(steps: usize) -> TrainConfig {
    TrainConfig {
        steps,
        batch: 8,
        lr: 3e-3,
        seed: 7,
        threads: 2,
        ckpt_every: 1000,
        val_every: 1000,
        log_every: 1,
        progress: false,
        ..TrainConfig::default()
    }
}

fn losses(run: &Path) -> Vec<f64> {
    read_metrics(&run.join(METRICS_FILE))
        .unwrap()
        .iter()
        .map(|r| r.loss)
        .collect()
}

fn params_of(p: &dyn Policy) -> Vec<(String, Vec<f32>)> {
    p.params()
        .iter()
        .map(|(_, q)| (q.name.clone(), q.value.data().to_vec()))
        .collect()
}

fn train(ds: &Dataset, run: &Path, c: TrainConfig, arch: Arch) -> Box<dyn Policy> {
    let policy = build_policy(&tiny(arch), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, ds, c, run).unwrap();
    t.run(None).unwrap();
    t.into_policy()
}

#[test]
fn train_loss_falls_and_outputs_are_written() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let run = d.path().join("run");
    let mut c = cfg(150);
    c.val_every = 50;
    c.ckpt_every = 50;
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, &ds, c, &run).unwrap();
    assert!(t.masking(), "temporal masking is on by default for sta");
    let sum = t.run(None).unwrap();
    assert_eq!(sum.steps, 150);
    assert_eq!(sum.best_val, None);
    let l = losses(&run);
    assert_eq!(l.len(), 150);
    let first: f64 = l[..20].iter().sum::<f64>() / 20.0;
    let last: f64 = l[130..].iter().sum::<f64>() / 20.0;
    assert!(
        last < 0.5 * first,
        "loss did not fall: first-20 {first}, last-20 {last}"
    );
    // last and best are policy checkpoints; the chart is a PNG
    let p = load_policy(run.join(LAST_CKPT)).unwrap();
    assert_eq!(params_of(&*p), params_of(t.policy()));
    load_policy(run.join(BEST_CKPT)).unwrap();
    let png = std::fs::read(run.join(CURVES_FILE)).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    // a second fresh run into the same directory is refused
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let e = Trainer::new(policy, &ds, cfg(5), &run).err().unwrap();
    assert!(e.to_string().contains(LAST_CKPT), "{e}");
}

#[test]
fn window_shorter_than_the_history_window_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    // tiny: k = 15, so the window must hold 16 steps.
    let mut c = cfg(1);
    c.window_len = 15;
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let e = Trainer::new(policy, &ds, c, d.path().join("short"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("window-len 15") && e.contains("k+1 = 16") && !e.contains('\n'),
        "{e}"
    );
    let mut c = cfg(1);
    c.window_len = 16;
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    Trainer::new(policy, &ds, c, d.path().join("exact")).unwrap();
}

#[test]
fn perturbed_steps_do_not_affect_the_loss() {
    let d = tempfile::tempdir().unwrap();
    let base = standard_eps();
    let mut changed = base.clone();
    for ep in &mut changed {
        let a = ep.action.shape()[1];
        for s in [3usize, 4] {
            for x in &mut ep.action.data_mut()[s * a..(s + 1) * a] {
                *x = 50.0;
            }
        }
    }
    let mut clean_changed = base.clone();
    clean_changed[0].action.data_mut()[0] += 5.0;
    clean_changed[1].action.data_mut()[0] += 5.0;
    let runs: Vec<_> = [base, changed, clean_changed]
        .into_iter()
        .enumerate()
        .map(|(i, eps)| {
            let ds = write_ds(&d.path().join(format!("ds{i}")), eps);
            let run = d.path().join(format!("run{i}"));
            let p = train(&ds, &run, cfg(6), Arch::Sta);
            (losses(&run), params_of(&*p))
        })
        .collect();
    assert_eq!(
        runs[0], runs[1],
        "targets of clean=0 steps changed the training"
    );
    assert_ne!(
        runs[0].0, runs[2].0,
        "the test cannot see a change of clean targets"
    );
}

#[test]
fn temporal_masks_spare_position_0_and_span_2_to_half_l() {
    let l = 16;
    let mut seen = [false; 17];
    for g in 0..2000 {
        let (s, k) = temporal_mask(3, g, l, 1.0).expect("prob 1 always masks");
        assert!(
            s >= 1 && (2..=l / 2).contains(&k) && s + k <= l,
            "({s}, {k})"
        );
        seen[k] = true;
    }
    assert!(
        (2..=8).all(|k| seen[k]),
        "not every k in 2..=8 drawn: {seen:?}"
    );
    assert!((0..100).all(|g| temporal_mask(3, g, l, 0.0).is_none()));
    let some = (0..400)
        .filter(|&g| temporal_mask(3, g, l, 0.5).is_some())
        .count();
    assert!(
        (120..280).contains(&some),
        "{some} of 400 masked at p = 0.5"
    );
    assert!(
        temporal_mask(3, 0, 3, 1.0).is_none(),
        "no room for k ≥ 2 when L < 4"
    );
    // through batch assembly: the masked run of each window is contiguous and spares 0
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let data = TrainData::load(&ds).unwrap();
    let mut sampler = WindowSampler::new(&data.lens(), l, 5).unwrap();
    let samples = sampler.batch(0, 32);
    let b = data.assemble(&samples, l, Some((5, 1.0))).unwrap();
    for (w, &(g, _)) in b.seq.extero_present.chunks(l).zip(&samples) {
        assert!(w[0]);
        let masked: Vec<usize> = (0..l).filter(|&j| !w[j]).collect();
        let (s, k) = temporal_mask(5, g, l, 1.0).unwrap();
        assert_eq!(masked, (s..s + k).collect::<Vec<_>>());
    }
    // the trainer's default: on for sta only, overridable
    let p = build_policy(&tiny(Arch::Xattn), ds.spec(), 1).unwrap();
    let t = Trainer::new(p, &ds, cfg(1), d.path().join("r1")).unwrap();
    assert!(!t.masking());
    let mut c = cfg(1);
    c.temporal_mask = Some(false);
    let p = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let t = Trainer::new(p, &ds, c, d.path().join("r2")).unwrap();
    assert!(!t.masking());
}

#[test]
fn windows_cover_every_offset_and_pad_short_episodes_right() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let data = TrainData::load(&ds).unwrap();
    let s = WindowSampler::new(&data.lens(), 16, 0).unwrap();
    assert_eq!(s.len(), 4 * 9 + 1);
    let short = *s.windows().iter().find(|w| w.ep == 4).unwrap();
    assert_eq!((short.start, short.len), (0, 10));
    let mut order = s.epoch_order(3);
    order.sort();
    assert_eq!(order, (0..s.len() as u32).collect::<Vec<_>>());
    assert_ne!(s.epoch_order(3), s.epoch_order(4));
    let b = data.assemble(&[(0, short)], 16, None).unwrap();
    let ep = ds.episode(4).unwrap();
    let want: Vec<f32> = (0..16)
        .map(|j| if j < 10 && j != 3 && j != 4 { 1.0 } else { 0.0 })
        .collect();
    assert_eq!(b.row_mask, want);
    let p = 3;
    for j in 0..16 {
        let src = j.min(9);
        assert_eq!(
            &b.seq.proprio.data()[j * p..(j + 1) * p],
            &ep.proprio.data()[src * p..(src + 1) * p]
        );
    }
    assert!(b.seq.extero_present.iter().all(|&x| x));
}

#[test]
fn same_seed_is_bitwise_deterministic_and_threads_agree() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let run = |name: &str, threads: usize| {
        let mut c = cfg(8);
        c.threads = threads;
        let r = d.path().join(name);
        let p = train(&ds, &r, c, Arch::Sta);
        (losses(&r), params_of(&*p))
    };
    let a = run("a", 2);
    let b = run("b", 2);
    assert_eq!(a, b, "two runs with the same seed differ");
    let one = run("one", 1);
    let three = run("three", 3);
    for other in [&one, &three] {
        for (x, y) in a.0.iter().zip(&other.0) {
            assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "{x} vs {y}");
        }
    }
    let mut c = cfg(8);
    c.seed = 8;
    let r = d.path().join("seed8");
    train(&ds, &r, c, Arch::Sta);
    assert_ne!(losses(&r), a.0, "the seed has no effect");
}

#[test]
fn resume_continues_exactly() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let mut c = cfg(12);
    c.ckpt_every = 4;
    c.val_every = 5;
    c.warmup = 3;
    c.cosine = true;
    let straight = d.path().join("straight");
    let p_straight = train(&ds, &straight, c.clone(), Arch::Sta);
    let split = d.path().join("split");
    {
        let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
        let mut t = Trainer::new(policy, &ds, c, &split).unwrap();
        assert_eq!(t.run_until(6, None).unwrap().steps, 6);
    }
    // a crashed session may have logged past the checkpoint: resume drops those lines
    let mut m = std::fs::read_to_string(split.join(METRICS_FILE)).unwrap();
    m.push_str("{\"step\":7,\"loss\":123.0,\"lr\":0.0,\"grad_norm\":0.0,\"elapsed_s\":0.0}\n");
    std::fs::write(split.join(METRICS_FILE), m).unwrap();
    let mut t = Trainer::resume(&split, &ds).unwrap();
    assert_eq!(t.step(), 6);
    t.run(None).unwrap();
    assert_eq!(losses(&split), losses(&straight));
    assert_eq!(params_of(t.policy()), params_of(&*p_straight));
    let best = |r: &Path| SafeFile::open(r.join(BEST_CKPT)).unwrap().metadata()["step"].clone();
    assert_eq!(best(&split), best(&straight));
    // resuming a run dir without a checkpoint names the file
    let e = Trainer::resume(d.path().join("nothing"), &ds)
        .err()
        .unwrap();
    assert!(e.to_string().contains(LAST_CKPT), "{e}");
}

#[test]
fn non_finite_loss_stops_with_the_step_and_keeps_the_last_good_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let sp = spec(3);
    let mut bad = episode(&sp, 16, 9);
    bad.action.data_mut()[0] = 1e30; // squared: overflows f32 → Inf loss
    let ds = write_ds(&d.path().join("ds"), vec![episode(&sp, 40, 8), bad]);
    let data = TrainData::load(&ds).unwrap();
    // a seed whose first batches avoid the bad window for a while
    let (seed, hit) = (0..100u64)
        .map(|seed| {
            let mut s = WindowSampler::new(&data.lens(), 16, seed).unwrap();
            (seed, (0..).find(|&g| s.sample(g).ep == 1).unwrap() as usize)
        })
        .find(|&(_, hit)| hit >= 3)
        .unwrap();
    let mut c = cfg(50);
    c.batch = 1;
    c.seed = seed;
    c.ckpt_every = 1;
    // Normalization would scale the outlier down to a finite loss (std over the data).
    c.normalize = false;
    let run = d.path().join("run");
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, &ds, c, &run).unwrap();
    let e = t.run(None).unwrap_err();
    assert!(
        matches!(e, ModelError::Training { step, .. } if step == hit + 1),
        "expected step {}: {e}",
        hit + 1
    );
    assert!(e.to_string().contains(&format!("step {}", hit + 1)), "{e}");
    let meta = SafeFile::open(run.join(LAST_CKPT)).unwrap().metadata();
    assert_eq!(meta["step"], hit.to_string());
    let p = load_policy(run.join(LAST_CKPT)).unwrap();
    assert!(p
        .params()
        .iter()
        .all(|(_, q)| q.value.data().iter().all(|x| x.is_finite())));
    assert_eq!(
        params_of(&*p),
        params_of(t.policy()),
        "parameters changed by the bad step"
    );
    // an injected NaN parameter fails at step 1 and writes no checkpoint
    let ok = write_ds(&d.path().join("ok"), standard_eps());
    let mut policy = build_policy(&tiny(Arch::Sta), ok.spec(), 1).unwrap();
    let id = policy.params().iter().next().unwrap().0;
    policy.params_mut().value_mut(id).data_mut()[0] = f32::NAN;
    let run2 = d.path().join("run2");
    let mut t = Trainer::new(policy, &ok, cfg(5), &run2).unwrap();
    let e = t.run(None).unwrap_err();
    assert!(matches!(e, ModelError::Training { step: 1, .. }), "{e}");
    assert!(!run2.join(LAST_CKPT).exists());
}

#[test]
fn dataset_spec_mismatch_is_refused() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let policy = build_policy(&tiny(Arch::Sta), &spec(5), 1).unwrap();
    let e = Trainer::new(policy, &ds, cfg(1), d.path().join("run"))
        .err()
        .unwrap();
    assert!(matches!(e, ModelError::SpecMismatch { .. }), "{e}");
    assert!(e.to_string().contains("proprio_dim: 3 vs 5"), "{e}");
    let mut c = cfg(1);
    c.batch = 0;
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let e = Trainer::new(policy, &ds, c, d.path().join("run"))
        .err()
        .unwrap();
    assert!(e.to_string().contains("'batch'"), "{e}");
    let e = TrainConfig::from_json("{\"stepz\": 3}", "train.json").unwrap_err();
    assert!(e.to_string().contains("stepz"), "{e}");
}

#[test]
fn validation_callback_keeps_the_best_checkpoint() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let run = d.path().join("run");
    let mut c = cfg(6);
    c.val_every = 2;
    c.log_every = 3;
    let policy = build_policy(&tiny(Arch::Lstm), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, &ds, c, &run).unwrap();
    let rates = [0.2, 0.5, 0.3];
    let mut calls = 0;
    let mut cb = |_: &dyn Policy| -> crate::Result<f64> {
        calls += 1;
        Ok(rates[calls - 1])
    };
    let sum = t.run(Some(&mut cb)).unwrap();
    assert_eq!(sum.best_val, Some(0.5));
    let meta = SafeFile::open(run.join(BEST_CKPT)).unwrap().metadata();
    assert_eq!(
        (meta["step"].as_str(), meta["val_success"].as_str()),
        ("4", "0.5")
    );
    let recs = read_metrics(&run.join(METRICS_FILE)).unwrap();
    let steps: Vec<usize> = recs.iter().map(|r| r.step).collect();
    assert_eq!(steps, vec![2, 3, 4, 6]);
    let vals: Vec<Option<f64>> = recs.iter().map(|r| r.val_success).collect();
    assert_eq!(vals, vec![Some(0.2), None, Some(0.5), Some(0.3)]);
    // a failing callback stops training with the step
    let policy = build_policy(&tiny(Arch::Lstm), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, &ds, cfg(6), d.path().join("run2")).unwrap();
    let mut failing = |_: &dyn Policy| -> crate::Result<f64> {
        Err(ModelError::InvalidArgument {
            name: "env".into(),
            detail: "boom".into(),
        })
    };
    let e = t.run(Some(&mut failing)).unwrap_err();
    assert!(
        e.to_string().contains("step 6") && e.to_string().contains("boom"),
        "{e}"
    );
}

#[test]
fn chunked_gradients_match_one_chunk() {
    let sp = spec(3);
    let batch = synthetic_batch(&sp, 5, 16, 3);
    let mut p1 = build_policy(&tiny(Arch::Sta), &sp, 2).unwrap();
    let mut p3 = build_policy(&tiny(Arch::Sta), &sp, 2).unwrap();
    let mut b = batch.clone();
    for (i, m) in b.row_mask.iter_mut().enumerate() {
        *m = if i % 7 == 0 { 0.0 } else { 1.0 };
    }
    let (l1, n1) = compute_gradients(&mut *p1, &b, 1).unwrap();
    let (l3, n3) = compute_gradients(&mut *p3, &b, 3).unwrap();
    assert_eq!(n1, n3);
    assert!((l1 - l3).abs() <= 1e-6 * l1.abs().max(1.0), "{l1} vs {l3}");
    for ((_, a), (_, c)) in p1.params().iter().zip(p3.params().iter()) {
        match (a.grad.as_ref(), c.grad.as_ref()) {
            (None, None) => {}
            (Some(ga), Some(gc)) => {
                assert!(
                    ga.max_abs_diff(gc) <= 1e-5,
                    "{}: {}",
                    a.name,
                    ga.max_abs_diff(gc)
                )
            }
            _ => panic!("{}: gradient present with one chunk count only", a.name),
        }
    }
    assert_eq!(
        b.split(3)
            .iter()
            .map(|c| c.batch_size())
            .collect::<Vec<_>>(),
        vec![2, 2, 1]
    );
    assert!(time_train_steps(&mut *p1, &batch, 1, 1).unwrap() > 0.0);
}

/// A normalizer far from the identity for `spec(3)`.
fn test_normalizer(sp: &EnvSpec) -> Normalizer {
    let affine = |n: usize, k: f32| Affine {
        mean: (0..n).map(|i| k * (i as f32 - 1.0)).collect(),
        std: (0..n).map(|i| 0.3 + k * i as f32).collect(),
    };
    Normalizer {
        proprio: affine(sp.proprio_dim, 0.5),
        extero: Some(affine(sp.extero_dim, 1.5)),
        action: affine(sp.action_dim, 2.0),
    }
}

#[test]
fn normalized_loss_is_the_mse_in_normalized_action_units() {
    let sp = spec(3);
    let mut b = synthetic_batch(&sp, 3, 5, 11);
    for (i, m) in b.row_mask.iter_mut().enumerate() {
        *m = if i % 4 == 1 { 0.0 } else { 1.0 };
    }
    let n = test_normalizer(&sp);
    let inner = build_policy(&tiny(Arch::Sta), &sp, 4).unwrap();
    let mut p = NormalizedPolicy::new(inner, n.clone()).unwrap();
    let (loss, rows) = compute_gradients(&mut p, &b, 1).unwrap();
    // by hand: raw predictions of the wrapper, Σ mask·Σ_a ((pred − target)/std_a)² / (A·Σ mask)
    let g = crosta_autograd::Graph::inference();
    let pred = g.value(p.forward_sequence(&g, &b.seq).unwrap());
    let a = sp.action_dim;
    let mut sum = 0.0f64;
    for ((pr, tr), &m) in pred
        .data()
        .chunks_exact(a)
        .zip(b.targets.data().chunks_exact(a))
        .zip(&b.row_mask)
    {
        for j in 0..a {
            let d = (pr[j] as f64 - tr[j] as f64) / n.action.std[j] as f64;
            sum += m as f64 * d * d;
        }
    }
    let want = sum / (a * rows) as f64;
    assert_eq!(rows, 11);
    assert!(
        (loss as f64 - want).abs() <= 1e-5 * want,
        "loss {loss} vs hand-computed {want}"
    );
    // the plain MSE in raw units is a different number (the test can tell them apart)
    let raw = g.value(g.mse_masked(
        g.constant((*pred).clone()),
        g.constant(b.targets.clone()),
        &b.row_mask,
    ));
    assert!(
        (raw.item() as f64 - want).abs() > 0.1 * want,
        "{} vs {want}",
        raw.item()
    );
    // gradients = the inner model trained on normalized inputs and targets
    let mut inner = build_policy(&tiny(Arch::Sta), &sp, 4).unwrap();
    let mut nb = b.clone();
    nb.seq.proprio = n.proprio.normalize(&b.seq.proprio);
    nb.seq.extero = Some(
        n.extero
            .as_ref()
            .unwrap()
            .normalize(b.seq.extero.as_ref().unwrap()),
    );
    nb.targets = n.action.normalize(&b.targets);
    let (inner_loss, _) = compute_gradients(&mut *inner, &nb, 1).unwrap();
    assert!(
        (inner_loss - loss).abs() <= 1e-5 * loss,
        "{inner_loss} vs {loss}"
    );
    let mut compared = 0;
    for ((_, x), (_, y)) in p.params().iter().zip(inner.params().iter()) {
        match (x.grad.as_ref(), y.grad.as_ref()) {
            (None, None) => {} // e.g. the mask token: no masked step in the batch
            (Some(gx), Some(gy)) => {
                compared += 1;
                let scale = gy.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
                let d = gx.max_abs_diff(gy);
                assert!(
                    d <= 1e-4 * scale.max(1e-3),
                    "{}: gradient differs by {d} (max {scale})",
                    x.name
                );
            }
            _ => panic!("{}: gradient in one run only", x.name),
        }
    }
    assert!(
        compared + 1 >= p.params().len(),
        "{compared} gradients compared"
    );
}
#[test]
fn trainer_normalizes_by_default_and_checkpoints_carry_the_statistics() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let run = d.path().join("run");
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let mut t = Trainer::new(policy, &ds, cfg(4), &run).unwrap();
    let want = Normalizer::from_dataset(&ds).unwrap();
    assert_eq!(t.policy().normalizer(), Some(&want));
    t.run(None).unwrap();
    for f in [LAST_CKPT, BEST_CKPT] {
        let p = load_policy(run.join(f)).unwrap();
        assert_eq!(p.normalizer(), Some(&want), "{f}");
        assert_eq!(params_of(&*p), params_of(t.policy()), "{f}");
    }
    // off: no wrapper, no statistics in the files, raw-unit loss
    let mut c = cfg(4);
    c.normalize = false;
    let off = d.path().join("off");
    let p = train(&ds, &off, c, Arch::Sta);
    assert!(p.normalizer().is_none());
    assert!(load_policy(off.join(LAST_CKPT))
        .unwrap()
        .normalizer()
        .is_none());
    assert_ne!(losses(&off), losses(&run));
    // a config JSON from before the field existed turns it on
    assert!(
        TrainConfig::from_json("{\"steps\": 3}", "t.json")
            .unwrap()
            .normalize
    );
}

#[test]
fn resume_uses_the_stored_statistics() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    // same episode lengths (same windows), other values: other statistics
    let mut other = standard_eps();
    for ep in &mut other {
        ep.action
            .data_mut()
            .iter_mut()
            .for_each(|x| *x = *x * 3.0 + 1.0);
    }
    let ds2 = write_ds(&d.path().join("ds2"), other);
    let stats = Normalizer::from_dataset(&ds).unwrap();
    assert_ne!(Normalizer::from_dataset(&ds2).unwrap(), stats);
    let run = d.path().join("run");
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    Trainer::new(policy, &ds, cfg(6), &run)
        .unwrap()
        .run_until(3, None)
        .unwrap();
    let mut t = Trainer::resume(&run, &ds2).unwrap();
    assert_eq!(t.policy().normalizer(), Some(&stats));
    t.run(None).unwrap();
    assert_eq!(
        load_policy(run.join(LAST_CKPT)).unwrap().normalizer(),
        Some(&stats)
    );
}

#[test]
fn resume_of_a_run_from_before_normalization_stays_unnormalized() {
    use crosta_core::io::SafeWriter;
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let mut c = cfg(6);
    c.normalize = false;
    let straight = d.path().join("straight");
    let p_straight = train(&ds, &straight, c.clone(), Arch::Sta);
    let run = d.path().join("run");
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    Trainer::new(policy, &ds, c, &run)
        .unwrap()
        .run_until(3, None)
        .unwrap();
    // rewrite last.safetensors as an old build wrote it: train.config without `normalize`
    let path = run.join(LAST_CKPT);
    let file = SafeFile::open(&path).unwrap();
    let mut meta = file.metadata();
    let mut json: serde_json::Value = serde_json::from_str(&meta["train.config"]).unwrap();
    assert!(json.as_object_mut().unwrap().remove("normalize").is_some());
    meta.insert("train.config".into(), json.to_string());
    let tensors: Vec<(String, Tensor)> = file
        .names()
        .into_iter()
        .map(|n| (n.clone(), file.f32(&n).unwrap()))
        .collect();
    drop(file);
    let mut w = SafeWriter::new().metadata(&meta);
    for (n, t) in &tensors {
        w = w.f32(n.clone(), t);
    }
    w.write_atomic(&path).unwrap();
    let mut t = Trainer::resume(&run, &ds).unwrap();
    assert!(!t.config().normalize && t.policy().normalizer().is_none());
    t.run(None).unwrap();
    assert_eq!(losses(&run), losses(&straight));
    assert_eq!(params_of(t.policy()), params_of(&*p_straight));
}

#[test]
fn nan_guard_checks_the_updated_parameters() {
    // Finite loss and gradients, but an update that overflows (an infinite learning rate,
    // as corrupt optimizer state could give): the step fails naming a parameter.
    let sp = spec(3);
    let mut p = build_policy(&tiny(Arch::Sta), &sp, 0).unwrap();
    let batch = synthetic_batch(&sp, 2, 4, 0);
    let mut opt = crosta_autograd::AdamW::new(1.0);
    let e = train_step(&mut *p, &mut opt, &batch, 1, 1.0, f32::INFINITY, 1).unwrap_err();
    assert!(e.to_string().contains("non-finite parameter"), "{e}");
}

#[test]
fn metrics_resume_truncates_bytes_without_reformatting() {
    let d = tempfile::tempdir().unwrap();
    let path = d.path().join(METRICS_FILE);
    // Hand-formatted records (serde would print them differently): kept byte for byte.
    let kept = "{\"step\":1,\"loss\":1.00000000000000000001,\"lr\":1e-4,\"grad_norm\":0.5,\"elapsed_s\":0.1}\n\
                {\"step\":2,\"loss\":0.5, \"lr\":1E-4,\"grad_norm\":0.25,\"elapsed_s\":0.2}\n";
    let after = "{\"step\":3,\"loss\":0.2,\"lr\":1e-4,\"grad_norm\":0.1,\"elapsed_s\":0.3}\n{\"step\":4,\"lo";
    std::fs::write(&path, format!("{kept}{after}")).unwrap();
    let (mut log, recs) = super::metrics::MetricsLog::open(d.path(), 2).unwrap();
    assert_eq!(recs.len(), 2);
    assert_eq!(std::fs::read_to_string(&path).unwrap(), kept);
    log.append(&recs[1]).unwrap();
    assert!(std::fs::read_to_string(&path).unwrap().starts_with(kept));
    // A half-written last line (a kill mid-append) is dropped even when its step is kept.
    std::fs::write(&path, format!("{kept}{{\"step\":2,")).unwrap();
    let (_, recs) = super::metrics::MetricsLog::open(d.path(), 5).unwrap();
    assert_eq!(recs.len(), 2);
    assert_eq!(std::fs::read_to_string(&path).unwrap(), kept);
}

#[test]
fn new_run_refuses_a_directory_with_foreign_metrics() {
    let d = tempfile::tempdir().unwrap();
    let ds = write_ds(&d.path().join("ds"), standard_eps());
    let out = d.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join(METRICS_FILE), "mine\n").unwrap();
    let policy = build_policy(&tiny(Arch::Sta), ds.spec(), 1).unwrap();
    let e = Trainer::new(policy, &ds, cfg(2), &out).err().unwrap();
    assert!(e.to_string().contains("metrics.jsonl"), "{e}");
    assert_eq!(
        std::fs::read_to_string(out.join(METRICS_FILE)).unwrap(),
        "mine\n"
    );
}
