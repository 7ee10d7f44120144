//! Tests of every policy architecture: step mode equals sequence mode (window semantics,
//! ragged per-env resets, temporal masking), one training step, checkpoints, reports.

use crate::checkpoint::{load_policy, save_policy};
use crate::config::{Arch, ModelConfig};
use crate::episode::StepMode;
use crate::factory::build_policy;
use crate::normalize::{Affine, Normalizer};
use crate::normalized_policy::NormalizedPolicy;
use crate::observation::{SeqBatch, StepObs};
use crate::policy::Policy;
use crate::report::{format_param_report, param_report};
use crosta_autograd::{AdamW, Graph, Optimizer};
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{CameraSpec, EnvSpec, Tensor, TensorU8};
use std::collections::BTreeMap;

const TOL: f32 = 1e-4;

fn spec(p: usize, e: usize, a: usize, cams: usize) -> EnvSpec {
    EnvSpec {
        task: "test".into(),
        backend: "embedded".into(),
        control_mode: "pd_joint_delta_pos".into(),
        proprio_dim: p,
        extero_dim: e,
        cameras: (0..cams)
            .map(|i| CameraSpec {
                name: format!("cam{i}"),
                height: 8,
                width: 8,
            })
            .collect(),
        action_dim: a,
        control_hz: 20.0,
        max_episode_steps: 100,
    }
}

fn state_spec() -> EnvSpec {
    spec(3, 5, 3, 0)
}

fn tiny(arch: Arch) -> ModelConfig {
    ModelConfig {
        arch,
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        history: 15,
        ffn_mult: 2,
        n_extero_tokens: 2,
        cnn_channels: 4,
        rnn_hidden: 16,
        tcn_kernel: 2,
        temporal_layers: 4,
        lag_clamp: None,
    }
    .normalized()
}

/// One env's episode stream of `t` steps.
struct Stream {
    proprio: Tensor,
    extero: Option<Tensor>,
    rgb: Vec<TensorU8>,
    present: Vec<bool>,
}

fn stream(spec: &EnvSpec, t: usize, seed: u64, masked: &[usize]) -> Stream {
    let mut rng = Rng::new(seed);
    Stream {
        proprio: normal_tensor(&mut rng, &[t, spec.proprio_dim], 0.0, 1.0),
        extero: (spec.extero_dim > 0)
            .then(|| normal_tensor(&mut rng, &[t, spec.extero_dim], 0.0, 1.0)),
        rgb: spec
            .cameras
            .iter()
            .map(|c| {
                TensorU8::from_fn(&[t, c.height, c.width, 3], |_| (rng.next_u64() % 256) as u8)
            })
            .collect(),
        present: (0..t).map(|i| !masked.contains(&i)).collect(),
    }
}

/// A B = 1 sequence batch of steps `r` of a stream.
fn seq_of(s: &Stream, r: std::ops::Range<usize>) -> SeqBatch {
    let add_b = |t: Tensor| {
        let mut sh = t.shape().to_vec();
        sh.insert(0, 1);
        t.reshape(&sh)
    };
    SeqBatch {
        proprio: add_b(s.proprio.slice(0, r.clone())),
        extero: s.extero.as_ref().map(|e| add_b(e.slice(0, r.clone()))),
        rgb: s
            .rgb
            .iter()
            .map(|im| {
                let x = im.slice(0, r.clone());
                let mut sh = x.shape().to_vec();
                sh.insert(0, 1);
                x.reshape(&sh)
            })
            .collect(),
        extero_present: s.present[r].to_vec(),
    }
}

/// Step `t` of each env's stream (`idx[e]` = index into env e's stream) as a StepObs.
fn obs_of(streams: &[Stream], idx: &[usize], starts: &[bool]) -> StepObs {
    let cat = |f: &dyn Fn(&Stream, usize) -> Tensor| {
        let parts: Vec<Tensor> = streams.iter().zip(idx).map(|(s, &i)| f(s, i)).collect();
        Tensor::stack(&parts.iter().collect::<Vec<_>>(), 0)
    };
    StepObs {
        proprio: cat(&|s, i| s.proprio.select(0, i)),
        extero: streams[0]
            .extero
            .as_ref()
            .map(|_| cat(&|s, i| s.extero.as_ref().unwrap().select(0, i))),
        rgb: (0..streams[0].rgb.len())
            .map(|c| {
                let parts: Vec<TensorU8> = streams
                    .iter()
                    .zip(idx)
                    .map(|(s, &i)| s.rgb[c].select(0, i))
                    .collect();
                TensorU8::stack(&parts.iter().collect::<Vec<_>>(), 0)
            })
            .collect(),
        extero_present: streams
            .iter()
            .zip(idx)
            .map(|(s, &i)| s.present[i])
            .collect(),
        episode_start: starts.to_vec(),
    }
}

/// Actions `[T,A]` of forward_sequence over steps `r` of a stream.
fn seq_actions(p: &dyn Policy, s: &Stream, r: std::ops::Range<usize>) -> Tensor {
    let g = Graph::inference();
    let y = p.forward_sequence(&g, &seq_of(s, r)).unwrap();
    let y = g.value(y);
    y.reshaped(&y.shape()[1..])
}

fn assert_close(a: &Tensor, b: &Tensor, what: &str) {
    let d = a.max_abs_diff(b);
    assert!(d <= TOL, "{what}: max abs diff {d}");
}

/// One env, 25 steps (> k = 15), masked steps included: step == sequence over the window.
fn check_single_episode(arch: Arch, spec: &EnvSpec, mode: StepMode) {
    let p = build_policy(&tiny(arch), spec, 7).unwrap();
    check_single_episode_of(&*p, spec, mode);
}

/// [`check_single_episode`] for a given policy (bare or wrapped).
fn check_single_episode_of(p: &dyn Policy, spec: &EnvSpec, mode: StepMode) {
    let arch = p.config().arch;
    let s = stream(spec, 25, 11, &[4, 5, 6, 19]);
    let mut st = p.new_state(1).with_mode(mode);
    let mut outs = Vec::new();
    for t in 0..25 {
        outs.push(
            p.step(&mut st, &obs_of(std::slice::from_ref(&s), &[t], &[t == 0]))
                .unwrap(),
        );
    }
    let head = seq_actions(p, &s, 0..16);
    for (t, o) in outs.iter().enumerate().take(16) {
        assert_close(
            &o.select(0, 0),
            &head.select(0, t),
            &format!("{arch:?} {mode:?} t {t}"),
        );
    }
    match mode {
        StepMode::Exact => {
            let full = seq_actions(p, &s, 0..25);
            for end in [20usize, 25] {
                let w = seq_actions(p, &s, end - 16..end);
                assert_close(
                    &outs[end - 1].select(0, 0),
                    &w.select(0, 15),
                    &format!("{arch:?} slid window ending {end}"),
                );
                if matches!(arch, Arch::Tcn | Arch::Lstm) {
                    // Their sequence mode is windowed per position for T > k+1 too.
                    let (a, b) = (full.select(0, end - 1), w.select(0, 15));
                    assert_close(&a, &b, &format!("{arch:?} long sequence, end {end}"));
                }
            }
        }
        StepMode::Cached => {
            let full = seq_actions(p, &s, 0..25);
            if arch != Arch::Nohist {
                // Sliding-window attention over 2 layers reaches past W(t): the modes differ.
                let w = seq_actions(p, &s, 9..25);
                let d = outs[24].select(0, 0).max_abs_diff(&w.select(0, 15));
                assert!(
                    d > 1e-6,
                    "{arch:?}: cached equals exact after sliding ({d})"
                );
            }
            for (t, o) in outs.iter().enumerate() {
                assert_close(
                    &o.select(0, 0),
                    &full.select(0, t),
                    &format!("{arch:?} cached t {t}"),
                );
            }
        }
    }
}

/// Three envs with ragged episode starts in one batch: each env's step output equals the
/// sequence forward over its own current window.
fn check_ragged(arch: Arch, mode: StepMode) {
    let spec = state_spec();
    let p = build_policy(&tiny(arch), &spec, 3).unwrap();
    let streams: Vec<Stream> = (0..3)
        .map(|e| stream(&spec, 40, 100 + e, &[2, 3]))
        .collect();
    // Env e starts a new episode at global steps `starts[e]` (and at 0).
    let starts: [&[usize]; 3] = [&[0], &[0, 4], &[0, 9, 13]];
    let mut st = p.new_state(3).with_mode(mode);
    let mut ep_start = [0usize; 3];
    for t in 0..22 {
        let flags: Vec<bool> = (0..3).map(|e| starts[e].contains(&t)).collect();
        for e in 0..3 {
            if flags[e] {
                ep_start[e] = t;
            }
        }
        let y = p.step(&mut st, &obs_of(&streams, &[t; 3], &flags)).unwrap();
        if [5, 14, 21].contains(&t) {
            for e in 0..3 {
                let from = match mode {
                    StepMode::Exact => ep_start[e].max((t + 1).saturating_sub(16)),
                    StepMode::Cached => ep_start[e],
                };
                let w = seq_actions(&*p, &streams[e], from..t + 1);
                let last = w.dim(0) - 1;
                assert_close(
                    &y.select(0, e),
                    &w.select(0, last),
                    &format!("{arch:?} env {e} t {t}"),
                );
            }
        }
    }
    assert_eq!(st.steps, vec![22, 18, 9]);
}

/// The masking flag changes the output (and a masked step differs from an unmasked one).
fn check_masking_matters(arch: Arch) {
    let spec = state_spec();
    let p = build_policy(&tiny(arch), &spec, 5).unwrap();
    let a = stream(&spec, 6, 9, &[]);
    let b = stream(&spec, 6, 9, &[5]);
    let ya = seq_actions(&*p, &a, 0..6);
    let yb = seq_actions(&*p, &b, 0..6);
    assert_close(&ya.slice(0, 0..5), &yb.slice(0, 0..5), "unmasked prefix");
    assert!(
        ya.select(0, 5).max_abs_diff(&yb.select(0, 5)) > 1e-6,
        "{arch:?}: mask ignored"
    );
}

/// forward_sequence + mse_masked + backward + AdamW: every parameter gets a non-zero
/// gradient and every parameter changes.
fn check_train_step(arch: Arch, spec: &EnvSpec) {
    let mut p = build_policy(&tiny(arch), spec, 1).unwrap();
    let s1 = stream(spec, 16, 21, &[3, 4, 5]);
    let s2 = stream(spec, 16, 22, &[9]);
    let (b1, b2) = (seq_of(&s1, 0..16), seq_of(&s2, 0..16));
    let cat = |a: &Tensor, b: &Tensor| Tensor::cat(&[a, b], 0);
    let batch = SeqBatch {
        proprio: cat(&b1.proprio, &b2.proprio),
        extero: b1
            .extero
            .as_ref()
            .map(|e| cat(e, b2.extero.as_ref().unwrap())),
        rgb: b1
            .rgb
            .iter()
            .zip(&b2.rgb)
            .map(|(x, y)| TensorU8::cat(&[x, y], 0))
            .collect(),
        extero_present: [b1.extero_present.clone(), b2.extero_present.clone()].concat(),
    };
    let before: Vec<Tensor> = p.params().iter().map(|(_, q)| (*q.value).clone()).collect();
    let g = Graph::new();
    let y = p.forward_sequence(&g, &batch).unwrap();
    assert_eq!(g.shape(y), vec![2, 16, spec.action_dim]);
    let mut rng = Rng::new(4);
    let target = g.constant(normal_tensor(&mut rng, &[2, 16, spec.action_dim], 0.0, 1.0));
    let mask: Vec<f32> = (0..32)
        .map(|i| if i % 5 == 0 { 0.0 } else { 1.0 })
        .collect();
    let loss = g.mse_masked(y, target, &mask);
    let grads = g.backward(loss);
    p.params_mut().accumulate(&grads);
    for (_, q) in p.params().iter() {
        let gr = q
            .grad
            .as_ref()
            .unwrap_or_else(|| panic!("{arch:?}: no gradient for {}", q.name));
        let norm: f32 = gr.data().iter().map(|x| x * x).sum();
        assert!(norm > 0.0, "{arch:?}: zero gradient for {}", q.name);
    }
    let mut opt = AdamW::new(1e-3);
    opt.step(p.params_mut());
    for ((_, q), b) in p.params().iter().zip(&before) {
        assert!(
            q.value.max_abs_diff(b) > 0.0,
            "{arch:?}: {} unchanged",
            q.name
        );
    }
}

macro_rules! arch_tests {
    ($($name:ident: $arch:expr, $cached:expr;)*) => {$(
        mod $name {
            use super::*;
            #[test]
            fn step_equals_sequence_exact() {
                check_single_episode($arch, &state_spec(), StepMode::Exact);
            }
            #[test]
            fn step_equals_sequence_cached() {
                if $cached {
                    check_single_episode($arch, &state_spec(), StepMode::Cached);
                }
            }
            #[test]
            fn ragged_resets() {
                check_ragged($arch, StepMode::Exact);
                if $cached {
                    check_ragged($arch, StepMode::Cached);
                }
            }
            #[test]
            fn masking_matters() {
                check_masking_matters($arch);
            }
            #[test]
            fn train_step() {
                check_train_step($arch, &state_spec());
            }
        }
    )*};
}

arch_tests! {
    sta: Arch::Sta, true;
    nohist: Arch::Nohist, true;
    xattn: Arch::Xattn, true;
    sa: Arch::Sa, true;
    tcn: Arch::Tcn, false;
    lstm: Arch::Lstm, false;
}

/// `EpisodeState::with_history(K)`: for every arch and both step modes, with ragged episode
/// starts, the action at t equals the sequence forward over only the last K+1 steps of the
/// episode (what the runner's replay used to compute), and differs from the full history.
#[test]
fn with_history_equals_sequence_over_the_last_k_plus_one_steps() {
    let spec = state_spec();
    for arch in Arch::ALL {
        let p = build_policy(&tiny(arch), &spec, 4).unwrap();
        let streams: Vec<Stream> = (0..2).map(|e| stream(&spec, 24, 60 + e, &[3])).collect();
        for mode in [StepMode::Exact, StepMode::Cached] {
            for big_k in [0usize, 3]
                .into_iter()
                .filter(|&kk| kk <= p.config().history)
            {
                let mut st = p.new_state(2).with_mode(mode).with_history(big_k).unwrap();
                assert_eq!(st.history(), big_k);
                let mut full = p.new_state(2).with_mode(mode);
                let mut ep_start = [0usize; 2];
                let mut differs = false;
                for t in 0..20 {
                    let flags = [t == 0, t == 0 || t == 9];
                    for e in 0..2 {
                        if flags[e] {
                            ep_start[e] = t;
                        }
                    }
                    let obs = obs_of(&streams, &[t; 2], &flags);
                    let y = p.step(&mut st, &obs).unwrap();
                    let yf = p.step(&mut full, &obs).unwrap();
                    for e in 0..2 {
                        let from = ep_start[e].max(t.saturating_sub(big_k));
                        let w = seq_actions(&*p, &streams[e], from..t + 1);
                        let what = format!("{arch:?} {mode:?} K {big_k} env {e} t {t}");
                        assert_close(&y.select(0, e), &w.select(0, w.dim(0) - 1), &what);
                        if t - ep_start[e] > big_k {
                            differs |= y.select(0, e).max_abs_diff(&yf.select(0, e)) > 1e-6;
                        }
                    }
                }
                if arch != Arch::Nohist {
                    assert!(
                        differs,
                        "{arch:?} {mode:?} K {big_k}: history never mattered"
                    );
                }
            }
        }
        // K = k is the plain path; K > k is refused with a one-line error.
        let k = p.config().history;
        assert_eq!(p.new_state(1).with_history(k).unwrap().history(), k);
        let e = p
            .new_state(1)
            .with_history(k + 1)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("--history") && !e.contains('\n'), "{e}");
    }
}

/// `EpisodeState::with_history(K)` on a model trained with k gives the same actions as a
/// model *built* with history K on the same weights: each K-model parameter is the k-model's
/// (its first K+1 rows where the shape depends on k: lag embeddings). STA's normalizer is
/// 1/√(dk·ds·max(k,1)) of the trained k (docs/sta.md), so for sta the K-model's query
/// projections carry the factor √(max(K,1)/max(k,1)); every other arch is compared as is.
/// Both step modes of the shortened state are compared with the K-model in Exact mode.
#[test]
fn with_history_equals_a_model_built_with_that_history() {
    let spec = state_spec();
    let (k, big_k) = (6usize, 2usize);
    for arch in Arch::ALL.into_iter().filter(|&a| a != Arch::Nohist) {
        let cfg = ModelConfig {
            history: k,
            ..tiny(arch)
        };
        let trained = build_policy(&cfg, &spec, 21).unwrap();
        let mut built = build_policy(
            &ModelConfig {
                history: big_k,
                ..cfg.clone()
            },
            &spec,
            99,
        )
        .unwrap();
        let fold = if arch == Arch::Sta {
            ((big_k.max(1) as f32) / (k.max(1) as f32)).sqrt()
        } else {
            1.0
        };
        let ids: Vec<_> = built
            .params()
            .iter()
            .map(|(id, q)| (id, q.name.clone()))
            .collect();
        for (id, name) in ids {
            let src = trained.params();
            let from = src.value(src.id(&name).expect("same parameter names"));
            let want = built.params().value(id).shape().to_vec();
            let mut v = if from.shape() == want.as_slice() {
                from.clone()
            } else {
                assert_eq!(from.shape()[1..], want[1..], "{arch:?} {name}");
                from.slice(0, 0..want[0])
            };
            if name.contains(".cross.q.") {
                v = v.map(|x| x * fold);
            }
            *built.params_mut().value_mut(id) = v;
        }
        let streams: Vec<Stream> = (0..2).map(|e| stream(&spec, 16, 80 + e, &[4])).collect();
        // The K-model in Exact mode (training semantics: each action from the last K+1
        // observations); its Cached mode is the whole-episode semantics, which stacked layers
        // let reach past K, so it is not the reference.
        for mode in [StepMode::Exact, StepMode::Cached] {
            let mut short = trained
                .new_state(2)
                .with_mode(mode)
                .with_history(big_k)
                .unwrap();
            let mut other = built.new_state(2).with_mode(StepMode::Exact);
            for t in 0..14 {
                let flags = [t == 0, t == 0 || t == 7];
                let obs = obs_of(&streams, &[t; 2], &flags);
                let a = trained.step(&mut short, &obs).unwrap();
                let b = built.step(&mut other, &obs).unwrap();
                assert_close(&a, &b, &format!("{arch:?} {mode:?} k {k} K {big_k} t {t}"));
            }
        }
    }
}

/// A k = 63 STA model with the lag clamp R = 16 (model config field `lag_clamp`): lag
/// embeddings of R+1 rows, trains (every parameter gets a gradient), and steps equal to the
/// sequence forward in both modes past the window.
#[test]
fn clamped_long_history_trains_and_steps() {
    let spec = state_spec();
    let cfg = ModelConfig {
        history: 63,
        lag_clamp: Some(16),
        n_layers: 1,
        ..tiny(Arch::Sta)
    };
    let mut p = build_policy(&cfg, &spec, 9).unwrap();
    let lag = p
        .params()
        .iter()
        .find(|(_, q)| q.name.ends_with("cross.lag_emb"))
        .map(|(_, q)| q.value.shape().to_vec())
        .unwrap();
    assert_eq!(lag, vec![17, 3, 16]);
    let t_len = 70;
    let s = stream(&spec, t_len, 13, &[5, 40]);
    // One training step over a 64-step window: gradients everywhere, finite loss.
    let g = Graph::new();
    let y = p.forward_sequence(&g, &seq_of(&s, 0..64)).unwrap();
    let target = g.constant(Tensor::zeros(&[1, 64, spec.action_dim]));
    let loss = g.mse_masked(y, target, &[1.0; 64]);
    assert!(g.value(loss).data()[0].is_finite());
    let grads = g.backward(loss);
    p.params_mut().accumulate(&grads);
    for (_, q) in p.params().iter() {
        let norm: f32 = q.grad.as_ref().unwrap().data().iter().map(|x| x * x).sum();
        assert!(norm > 0.0, "zero gradient for {}", q.name);
    }
    AdamW::new(1e-3).step(p.params_mut());
    // Step mode (new state after the update) equals sequence mode.
    let full = seq_actions(&*p, &s, 0..t_len);
    for mode in [StepMode::Exact, StepMode::Cached] {
        let mut st = p.new_state(1).with_mode(mode);
        for t in 0..t_len {
            let y = p
                .step(&mut st, &obs_of(std::slice::from_ref(&s), &[t], &[t == 0]))
                .unwrap();
            let want = match mode {
                // Exact: the sequence over W(t) (64 steps once t ≥ 63).
                StepMode::Exact if t >= 64 => {
                    let w = seq_actions(&*p, &s, t - 63..t + 1);
                    w.select(0, 63)
                }
                // Cached (and Exact while t ≤ k): the whole-episode sequence.
                _ => full.select(0, t),
            };
            assert_close(&y.select(0, 0), &want, &format!("k 63 R 16 {mode:?} t {t}"));
        }
    }
}

#[test]
fn camera_spec_sta_and_lstm() {
    // One 8×8 camera, no extero: CNN path (1 conv to 4×4), masking of camera tokens.
    let spec = spec(3, 0, 2, 1);
    check_single_episode(Arch::Sta, &spec, StepMode::Exact);
    check_single_episode(Arch::Sta, &spec, StepMode::Cached);
    check_train_step(Arch::Sta, &spec);
    check_train_step(Arch::Lstm, &spec);
}

#[test]
fn sta_attention_maps() {
    let spec = state_spec();
    let p = build_policy(&tiny(Arch::Sta), &spec, 2).unwrap();
    let s = stream(&spec, 20, 5, &[]);
    for mode in [StepMode::Exact, StepMode::Cached] {
        let mut st = p.new_state(1).with_mode(mode);
        st.record_attention = true;
        for t in 0..20 {
            p.step(&mut st, &obs_of(std::slice::from_ref(&s), &[t], &[t == 0]))
                .unwrap();
        }
        let maps = p.attention_maps(&st, 0).expect("maps recorded");
        assert_eq!(maps.len(), 2);
        assert_eq!(maps[0].shape(), &[2, 16, 3, 3]);
        if mode == StepMode::Exact {
            // Windows agree in both modes at layer 0 (same s and E there).
            let mut sc = p.new_state(1).with_mode(StepMode::Cached);
            sc.record_attention = true;
            for t in 0..20 {
                p.step(&mut sc, &obs_of(std::slice::from_ref(&s), &[t], &[t == 0]))
                    .unwrap();
            }
            let mc = p.attention_maps(&sc, 0).unwrap();
            assert_close(&maps[0], &mc[0], "layer-0 maps, exact vs cached");
        }
    }
    // Not recorded unless asked.
    let mut st = p.new_state(1);
    p.step(&mut st, &obs_of(std::slice::from_ref(&s), &[0], &[true]))
        .unwrap();
    assert!(p.attention_maps(&st, 0).is_none());
}

#[test]
fn bad_inputs_are_errors() {
    let spec = state_spec();
    let p = build_policy(&tiny(Arch::Sta), &spec, 2).unwrap();
    let s = stream(&spec, 4, 5, &[]);
    let mut b = seq_of(&s, 0..4);
    b.extero = None;
    let e = p
        .forward_sequence(&Graph::inference(), &b)
        .unwrap_err()
        .to_string();
    assert!(e.contains("extero"), "{e}");
    let mut st = p.new_state(2);
    let o = obs_of(std::slice::from_ref(&s), &[0], &[true]);
    let e = p.step(&mut st, &o).unwrap_err().to_string();
    assert!(e.contains("proprio") && e.contains("[2,3]"), "{e}");
    let mut bad = tiny(Arch::Sta);
    bad.n_heads = 3;
    assert!(build_policy(&bad, &spec, 0)
        .err()
        .unwrap()
        .to_string()
        .contains("n_heads"));
    let mut cam = crate::policy_tests::spec(3, 0, 2, 1);
    cam.cameras[0].height = 12;
    let e = build_policy(&tiny(Arch::Sta), &cam, 0)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("cam0") && e.contains("12"), "{e}");
}

#[test]
fn checkpoint_roundtrip_all_archs() {
    let dir = tempfile::tempdir().unwrap();
    let spec = state_spec();
    let s = stream(&spec, 5, 8, &[2]);
    for arch in Arch::ALL {
        let p = build_policy(&tiny(arch), &spec, 9).unwrap();
        let path = dir.path().join(format!("{}.safetensors", arch.name()));
        let mut meta = BTreeMap::new();
        meta.insert("step".to_string(), "12".to_string());
        save_policy(&path, &*p, &meta).unwrap();
        let q = load_policy(&path).unwrap();
        assert!(q.normalizer().is_none(), "no normalizer saved, none loaded");
        assert_eq!(q.config(), p.config());
        assert_eq!(q.spec(), p.spec());
        let (ya, yb) = (seq_actions(&*p, &s, 0..5), seq_actions(&*q, &s, 0..5));
        assert_eq!(ya.data(), yb.data(), "{arch:?}");
    }
    let names: Vec<String> = build_policy(&tiny(Arch::Sta), &spec, 0)
        .unwrap()
        .params()
        .iter()
        .map(|(_, p)| p.name.clone())
        .collect();
    for n in [
        "encoder.proprio.0.weight",
        "encoder.extero.2.bias",
        "encoder.state_emb",
        "encoder.mask_token",
        "input.joint_emb",
        "blocks.0.self_attn.q.weight",
        "blocks.1.cross.s.weight",
        "blocks.0.cross.lag_emb",
        "blocks.1.ffn.2.weight",
        "norm.weight",
        "head.0.weight",
    ] {
        assert!(names.iter().any(|x| x == n), "missing {n}");
    }
}

#[test]
fn checkpoint_errors() {
    use crosta_core::io::SafeWriter;
    let dir = tempfile::tempdir().unwrap();
    let spec = state_spec();
    let p = build_policy(&tiny(Arch::Sta), &spec, 9).unwrap();
    let good = dir.path().join("good.safetensors");
    save_policy(&good, &*p, &BTreeMap::new()).unwrap();
    let file = crosta_core::io::SafeFile::open(&good).unwrap();
    let meta = file.metadata();
    let tensors: Vec<(String, Tensor)> = p
        .params()
        .iter()
        .map(|(_, q)| (q.name.clone(), (*q.value).clone()))
        .collect();
    // Rewrites the checkpoint with edited metadata / tensors; returns load's error.
    let write = |name: &str, meta: &BTreeMap<String, String>, ts: &[(String, Tensor)]| {
        let path = dir.path().join(name);
        let mut w = SafeWriter::new().metadata(meta);
        for (n, t) in ts {
            w = w.f32(n.clone(), t);
        }
        w.write_atomic(&path).unwrap();
        load_policy(&path).err().unwrap().to_string()
    };
    let mut m = meta.clone();
    m.insert(
        "config".into(),
        meta["config"].replace("\"sta\"", "\"gpt\""),
    );
    let e = write("arch.safetensors", &m, &tensors);
    assert!(e.contains("gpt"), "{e}");
    let mut m = meta.clone();
    m.insert("format_version".into(), "9".into());
    assert!(write("ver.safetensors", &m, &tensors).contains("format_version"));
    let mut m = meta.clone();
    m.remove("format");
    assert!(write("fmt.safetensors", &m, &tensors).contains("format"));
    let e = write("missing.safetensors", &meta, &tensors[1..]);
    assert!(e.contains(&tensors[0].0) && e.contains("missing"), "{e}");
    let mut extra = tensors.clone();
    extra.push(("blocks.9.bogus".into(), Tensor::zeros(&[2])));
    let e = write("extra.safetensors", &meta, &extra);
    assert!(e.contains("blocks.9.bogus"), "{e}");
    let mut shp = tensors.clone();
    let i = shp
        .iter()
        .position(|(n, _)| n == "input.joint_emb")
        .unwrap();
    shp[i].1 = Tensor::zeros(&[4, 16]);
    let e = write("shape.safetensors", &meta, &shp);
    assert!(
        e.contains("input.joint_emb") && e.contains("[4, 16]") && e.contains("[3, 16]"),
        "{e}"
    );
    let corrupt = dir.path().join("corrupt.safetensors");
    std::fs::write(&corrupt, b"not a safetensors file at all").unwrap();
    let e = load_policy(&corrupt).err().unwrap().to_string();
    assert!(e.contains("corrupt.safetensors"), "{e}");
    let mut reserved = BTreeMap::new();
    reserved.insert("config".to_string(), "x".to_string());
    assert!(save_policy(dir.path().join("r.safetensors"), &*p, &reserved).is_err());
}

/// A normalizer far from the identity (means up to ±3, stds 0.2..3) fitting `spec`.
fn test_normalizer(spec: &EnvSpec, seed: u64) -> Normalizer {
    let mut rng = Rng::new(seed);
    let mut affine = |n: usize| Affine {
        mean: (0..n).map(|_| rng.uniform_range(-3.0, 3.0)).collect(),
        std: (0..n).map(|_| rng.uniform_range(0.2, 3.0)).collect(),
    };
    Normalizer {
        proprio: affine(spec.proprio_dim),
        extero: (spec.extero_dim > 0).then(|| affine(spec.extero_dim)),
        action: affine(spec.action_dim),
    }
}

fn normalized(arch: Arch, spec: &EnvSpec, seed: u64) -> NormalizedPolicy {
    let inner = build_policy(&tiny(arch), spec, seed).unwrap();
    NormalizedPolicy::new(inner, test_normalizer(spec, seed + 1)).unwrap()
}

/// The wrapper is `denormalize ∘ inner ∘ normalize` in sequence mode, and its step mode
/// equals its sequence mode (both step modes), for every architecture family.
#[test]
fn normalized_policy_step_equals_sequence_and_wraps_the_inner_model() {
    let state = state_spec();
    for arch in [Arch::Sta, Arch::Xattn, Arch::Sa, Arch::Tcn, Arch::Lstm] {
        let p = normalized(arch, &state, 30);
        let n = p.normalizer().unwrap().clone();
        let s = stream(&state, 6, 31, &[2]);
        let raw = seq_actions(&p, &s, 0..6);
        let ns = Stream {
            proprio: n.proprio.normalize(&s.proprio),
            extero: s
                .extero
                .as_ref()
                .map(|e| n.extero.as_ref().unwrap().normalize(e)),
            rgb: s.rgb.clone(),
            present: s.present.clone(),
        };
        let want = n.action.denormalize(&seq_actions(p.inner(), &ns, 0..6));
        assert_close(
            &raw,
            &want,
            &format!("{arch:?} wrapper = denorm ∘ inner ∘ norm"),
        );
        assert!(
            raw.max_abs_diff(&seq_actions(p.inner(), &s, 0..6)) > 1e-3,
            "{arch:?}: the normalizer has no effect"
        );
        check_single_episode_of(&p, &state, StepMode::Exact);
        if !matches!(arch, Arch::Tcn | Arch::Lstm) {
            check_single_episode_of(&p, &state, StepMode::Cached);
        }
    }
    // cameras and no extero: images pass through unchanged
    let cam = spec(3, 0, 2, 1);
    check_single_episode_of(&normalized(Arch::Sta, &cam, 40), &cam, StepMode::Exact);
}

#[test]
fn normalized_policy_refuses_a_misfit_or_second_normalizer() {
    let spec = state_spec();
    let inner = || build_policy(&tiny(Arch::Sta), &spec, 0).unwrap();
    let mut n = test_normalizer(&spec, 1);
    n.action.std[1] = 0.0;
    let e = NormalizedPolicy::new(inner(), n).err().unwrap().to_string();
    assert!(
        e.contains("normalizer.action.std") && e.contains("> 0"),
        "{e}"
    );
    let mut n = test_normalizer(&spec, 1);
    n.extero = None;
    let e = NormalizedPolicy::new(inner(), n).err().unwrap().to_string();
    assert!(
        e.contains("normalizer.extero.mean") && e.contains("extero_dim 5"),
        "{e}"
    );
    let twice = Box::new(normalized(Arch::Sta, &spec, 2));
    let e = NormalizedPolicy::new(twice, test_normalizer(&spec, 1))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("already"), "{e}");
}

#[test]
fn checkpoint_roundtrip_with_normalizer() {
    let dir = tempfile::tempdir().unwrap();
    for (spec, arch) in [(state_spec(), Arch::Sta), (spec(3, 0, 2, 1), Arch::Lstm)] {
        let p = normalized(arch, &spec, 12);
        let path = dir.path().join(format!("{}.safetensors", arch.name()));
        save_policy(&path, &p, &BTreeMap::new()).unwrap();
        let names = crosta_core::io::SafeFile::open(&path).unwrap().names();
        let stats: Vec<&String> = names
            .iter()
            .filter(|n| n.starts_with("normalizer."))
            .collect();
        assert_eq!(
            stats.len(),
            if spec.extero_dim > 0 { 6 } else { 4 },
            "{stats:?}"
        );
        let q = load_policy(&path).unwrap();
        assert_eq!(q.normalizer(), p.normalizer());
        assert_eq!(params_of(&*q), params_of(&p));
        let s = stream(&spec, 5, 13, &[1]);
        assert_eq!(
            seq_actions(&p, &s, 0..5).data(),
            seq_actions(&*q, &s, 0..5).data()
        );
        let mut st = q.new_state(1);
        let y = q.step(&mut st, &obs_of(std::slice::from_ref(&s), &[0], &[true]));
        assert_close(
            &y.unwrap().select(0, 0),
            &seq_actions(&p, &s, 0..1).select(0, 0),
            "step",
        );
    }
}

fn params_of(p: &dyn Policy) -> Vec<(String, Vec<f32>)> {
    p.params()
        .iter()
        .map(|(_, q)| (q.name.clone(), q.value.data().to_vec()))
        .collect()
}

/// Named tensors of a checkpoint.
type Named = Vec<(String, Tensor)>;

/// Bad normalizer tensors in a checkpoint: one-line errors naming the tensor.
#[test]
fn checkpoint_normalizer_errors() {
    use crosta_core::io::SafeWriter;
    let dir = tempfile::tempdir().unwrap();
    let spec = state_spec();
    let p = normalized(Arch::Sta, &spec, 3);
    let good = dir.path().join("good.safetensors");
    save_policy(&good, &p, &BTreeMap::new()).unwrap();
    let file = crosta_core::io::SafeFile::open(&good).unwrap();
    let meta = file.metadata();
    let tensors: Named = file
        .names()
        .into_iter()
        .map(|n| (n.clone(), file.f32(&n).unwrap()))
        .collect();
    // Rewrites the checkpoint with `edit` applied; returns load's error (one line).
    let load_edited = |case: &str, edit: &dyn Fn(&mut Named)| {
        let mut ts = tensors.clone();
        edit(&mut ts);
        let path = dir.path().join(format!("{case}.safetensors"));
        let mut w = SafeWriter::new().metadata(&meta);
        for (n, t) in &ts {
            w = w.f32(n.clone(), t);
        }
        w.write_atomic(&path).unwrap();
        let e = load_policy(&path).err().unwrap().to_string();
        assert_eq!(e.lines().count(), 1, "{case}: {e}");
        e
    };
    let set = |name: &'static str, t: Tensor| {
        move |ts: &mut Named| {
            ts.iter_mut().find(|(n, _)| n == name).unwrap().1 = t.clone();
        }
    };
    let e = load_edited("len", &set("normalizer.proprio.mean", Tensor::zeros(&[4])));
    assert!(
        e.contains("normalizer.proprio.mean") && e.contains("4 values, expected 3"),
        "{e}"
    );
    let nan = Tensor::from_vec(vec![1.0, f32::NAN, 1.0, 1.0, 1.0], &[5]);
    let e = load_edited("nan", &set("normalizer.extero.mean", nan));
    assert!(
        e.contains("normalizer.extero.mean") && e.contains("NaN"),
        "{e}"
    );
    let e = load_edited("zero", &set("normalizer.action.std", Tensor::zeros(&[3])));
    assert!(
        e.contains("normalizer.action.std") && e.contains("> 0"),
        "{e}"
    );
    let neg = Tensor::from_vec(vec![1.0, -0.5, 1.0], &[3]);
    let e = load_edited("neg", &set("normalizer.proprio.std", neg));
    assert!(
        e.contains("normalizer.proprio.std") && e.contains("-0.5"),
        "{e}"
    );
    let e = load_edited("2d", &set("normalizer.action.mean", Tensor::zeros(&[1, 3])));
    assert!(
        e.contains("normalizer.action.mean") && e.contains("[1, 3]"),
        "{e}"
    );
    let e = load_edited("missing", &|ts| {
        ts.retain(|(n, _)| n != "normalizer.action.std")
    });
    assert!(
        e.contains("normalizer.action.std") && e.contains("missing"),
        "{e}"
    );
    let e = load_edited("unknown", &|ts| {
        ts.push(("normalizer.goal.mean".into(), Tensor::zeros(&[2])))
    });
    assert!(e.contains("normalizer.goal.mean"), "{e}");
    // a model parameter still cannot hide among them
    let e = load_edited("extra", &|ts| {
        ts.push(("blocks.9.bogus".into(), Tensor::zeros(&[2])))
    });
    assert!(e.contains("blocks.9.bogus"), "{e}");
}

#[test]
fn param_report_groups() {
    let spec = state_spec();
    for arch in Arch::ALL {
        let p = build_policy(&tiny(arch), &spec, 0).unwrap();
        let r = param_report(&*p);
        let (last, total) = r.last().unwrap().clone();
        assert_eq!(last, "total");
        assert_eq!(total, p.params().num_elements());
        assert_eq!(r[..r.len() - 1].iter().map(|x| x.1).sum::<usize>(), total);
        assert!(r.iter().any(|(m, _)| m == "encoder"));
        assert!(format_param_report(&*p).contains("total"));
    }
}

/// Prints the paper-config counts (P=9, E=30, A=8): `cargo test -p crosta-models
/// print_paper_param_counts -- --ignored --nocapture`.
#[test]
#[ignore]
fn print_paper_param_counts() {
    let spec = spec(9, 30, 8, 0);
    for arch in Arch::ALL {
        let p = build_policy(&ModelConfig::paper(arch), &spec, 0).unwrap();
        print!("{}", format_param_report(&*p));
    }
}

/// Prints rough timings at the paper config (P=9, E=30, A=8; batch 16 × 16 steps; step batch
/// 1): `cargo test -p crosta-models paper_config_timings -- --ignored --nocapture`.
#[test]
#[ignore]
fn paper_config_timings() {
    let spec = spec(9, 30, 8, 0);
    for arch in Arch::ALL {
        let p = build_policy(&ModelConfig::paper(arch), &spec, 0).unwrap();
        let streams: Vec<Stream> = (0..16).map(|e| stream(&spec, 16, e, &[3])).collect();
        let parts: Vec<SeqBatch> = streams.iter().map(|s| seq_of(s, 0..16)).collect();
        let batch = SeqBatch {
            proprio: Tensor::cat(&parts.iter().map(|b| &b.proprio).collect::<Vec<_>>(), 0),
            extero: Some(Tensor::cat(
                &parts
                    .iter()
                    .map(|b| b.extero.as_ref().unwrap())
                    .collect::<Vec<_>>(),
                0,
            )),
            rgb: vec![],
            extero_present: parts
                .iter()
                .flat_map(|b| b.extero_present.clone())
                .collect(),
        };
        let t0 = std::time::Instant::now();
        let g = Graph::new();
        let y = p.forward_sequence(&g, &batch).unwrap();
        let loss = g.mse(y, g.constant(Tensor::zeros(&[16, 16, 8])));
        let _ = g.backward(loss);
        let train = t0.elapsed();
        let mut times = Vec::new();
        for mode in [StepMode::Exact, StepMode::Cached] {
            let mut st = p.new_state(1).with_mode(mode);
            for t in 0..15 {
                p.step(&mut st, &obs_of(&streams[..1], &[t], &[t == 0]))
                    .unwrap();
            }
            let t0 = std::time::Instant::now();
            p.step(&mut st, &obs_of(&streams[..1], &[15], &[false]))
                .unwrap();
            times.push(t0.elapsed());
        }
        println!(
            "{:<6} fwd+bwd {:>8.1} ms   step exact {:>7.1} ms   step cached {:>7.1} ms",
            arch.name(),
            train.as_secs_f64() * 1e3,
            times[0].as_secs_f64() * 1e3,
            times[1].as_secs_f64() * 1e3
        );
    }
}

/// Cached step cost of the `small` STA model against k, exact lags vs the lag clamp R = 16
/// (prints only; not a timing assertion). Measured on a warm cache past the window, 16 envs:
/// `cargo test --release -p crosta-models sta_step_cost_against_k -- --ignored --nocapture`.
#[test]
#[ignore]
fn sta_step_cost_against_k() {
    let spec = spec(9, 30, 8, 0);
    let envs = 16;
    for (k, clamp) in [(15, None), (63, None), (63, Some(16)), (255, Some(16))] {
        let cfg = ModelConfig {
            history: k,
            lag_clamp: clamp,
            ..ModelConfig::small(Arch::Sta)
        };
        let p = build_policy(&cfg, &spec, 0).unwrap();
        let steps = k + 1 + 20;
        let streams: Vec<Stream> = (0..envs as u64)
            .map(|e| stream(&spec, steps, e, &[]))
            .collect();
        let mut st = p.new_state(envs).with_mode(StepMode::Cached);
        let mut timed = Vec::new();
        for t in 0..steps {
            let obs = obs_of(&streams, &vec![t; envs], &vec![t == 0; envs]);
            let t0 = std::time::Instant::now();
            p.step(&mut st, &obs).unwrap();
            if t > k {
                timed.push(t0.elapsed().as_secs_f64() * 1e6);
            }
        }
        timed.sort_by(f64::total_cmp);
        println!(
            "k {k:>3} lag_clamp {clamp:?}: cached step (16 envs) median {:>8.1} µs",
            timed[timed.len() / 2]
        );
    }
}
