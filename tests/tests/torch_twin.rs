//! The PyTorch twin (`tools/torch_twin.py`) against the Rust policies: for every architecture a
//! checkpoint saved here loads strictly in PyTorch and gives the same actions (≤ 1e-4 abs) as
//! `forward_sequence` (T = k+1 and T > k+1), the twin's cached stepper equals the sequence
//! (per-layer sliding windows), its window stepper equals Rust's `StepMode::Exact`; a policy
//! trained a few AdamW steps in Rust gives the same actions in PyTorch; checkpoints with
//! normalizer statistics give the same raw-unit actions too.
//!
//! Skips (prints a note, passes) when the venv python or torch/safetensors is missing.

use crosta_autograd::{Graph, Optimizer};
use crosta_core::io::{SafeFile, SafeWriter};
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{CameraSpec, EnvSpec, Tensor, TensorU8};
use crosta_models::{build_policy, load_policy, save_policy, Arch, ModelConfig, Policy};
use crosta_models::{Affine, NormalizedPolicy, Normalizer};
use crosta_models::{SeqBatch, StepMode, StepObs};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

const TOL: f32 = 1e-4;

/// The venv python with torch + safetensors (`$CROSTA_VENV`, else the default cache venv).
fn torch_python() -> Option<PathBuf> {
    let dir = match std::env::var_os("CROSTA_VENV").filter(|v| !v.is_empty()) {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/crosta/maniskill-venv"),
    };
    let py = ["bin/python", "bin/python3"]
        .iter()
        .map(|p| dir.join(p))
        .find(|p| p.is_file())?;
    let ok = Command::new(&py)
        .args(["-c", "import torch, safetensors"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    ok.then_some(py)
}

fn skip_note(test: &str) {
    eprintln!("note: {test} skipped: no venv python with torch + safetensors (set CROSTA_VENV)");
}

fn twin_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../tools/torch_twin.py")
}

fn spec(cameras: &[(&str, usize)]) -> EnvSpec {
    EnvSpec {
        task: "twin-test".into(),
        backend: "embedded".into(),
        control_mode: "pd_joint_delta_pos".into(),
        proprio_dim: 5,
        extero_dim: if cameras.is_empty() { 7 } else { 3 },
        cameras: cameras
            .iter()
            .map(|&(name, side)| CameraSpec {
                name: name.into(),
                height: side,
                width: side,
            })
            .collect(),
        action_dim: 4,
        control_hz: 20.0,
        max_episode_steps: 100,
    }
}

fn tiny(arch: Arch, history: usize) -> ModelConfig {
    ModelConfig {
        arch,
        d_model: 32,
        n_layers: 2,
        n_heads: 2,
        history,
        ffn_mult: 2,
        n_extero_tokens: 3,
        cnn_channels: 8,
        rnn_hidden: 24,
        tcn_kernel: 2,
        temporal_layers: 2,
        lag_clamp: None,
    }
    .normalized()
}

/// Random inputs `[B,T,…]`; extero masked at a few steps.
fn batch(spec: &EnvSpec, b: usize, t: usize, seed: u64) -> SeqBatch {
    let mut rng = Rng::new(seed);
    let proprio = normal_tensor(&mut rng, &[b, t, spec.proprio_dim], 0.0, 1.0);
    let extero =
        (spec.extero_dim > 0).then(|| normal_tensor(&mut rng, &[b, t, spec.extero_dim], 0.0, 1.0));
    let rgb = spec
        .cameras
        .iter()
        .map(|c| {
            let n = b * t * c.height * c.width * 3;
            let v: Vec<u8> = (0..n).map(|_| rng.below(256) as u8).collect();
            TensorU8::from_vec(v, &[b, t, c.height, c.width, 3])
        })
        .collect();
    let extero_present = (0..b * t).map(|i| i % 3 != 1).collect();
    SeqBatch {
        proprio,
        extero,
        rgb,
        extero_present,
    }
}

fn write_inputs(spec: &EnvSpec, sb: &SeqBatch, path: &Path) {
    let (b, t) = (sb.proprio.dim(0), sb.proprio.dim(1));
    let present = TensorU8::from_vec(
        sb.extero_present.iter().map(|&x| x as u8).collect(),
        &[b, t],
    );
    let names: Vec<String> = spec
        .cameras
        .iter()
        .map(|c| format!("rgb.{}", c.name))
        .collect();
    let mut w = SafeWriter::new()
        .f32("proprio", &sb.proprio)
        .u8("extero_present", &present);
    if let Some(e) = &sb.extero {
        w = w.f32("extero", e);
    }
    for (name, img) in names.iter().zip(&sb.rgb) {
        w = w.u8(name.clone(), img);
    }
    w.write_atomic(path).expect("write inputs");
}

/// Runs the twin on `ckpt` for each of `modes`; returns `actions.<mode>` tensors.
fn run_twin(py: &Path, ckpt: &Path, inputs: &Path, modes: &[&str]) -> Vec<Tensor> {
    let out = inputs.with_file_name("twin_out.safetensors");
    let o = Command::new(py)
        .arg(twin_script())
        .args(["run", "--ckpt"])
        .arg(ckpt)
        .arg("--inputs")
        .arg(inputs)
        .arg("--out")
        .arg(&out)
        .arg("--mode")
        .arg(modes.join(","))
        .output()
        .expect("spawn python");
    assert!(
        o.status.success(),
        "torch_twin.py failed:\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    let f = SafeFile::open(&out).expect("twin output");
    modes
        .iter()
        .map(|m| f.f32(&format!("actions.{m}")).expect("actions tensor"))
        .collect()
}

fn rust_seq(p: &dyn Policy, sb: &SeqBatch) -> Tensor {
    let g = Graph::inference();
    let y = p.forward_sequence(&g, sb).expect("forward_sequence");
    (*g.value(y)).clone()
}

/// Rust step mode over every step of `sb` (one episode per batch row) → `[B,T,A]`.
fn rust_steps(p: &dyn Policy, sb: &SeqBatch, mode: StepMode) -> Tensor {
    let (b, t) = (sb.proprio.dim(0), sb.proprio.dim(1));
    let a = p.spec().action_dim;
    let mut st = p.new_state(b).with_mode(mode);
    let mut out = vec![0.0f32; b * t * a];
    for i in 0..t {
        let obs = StepObs {
            proprio: sb.proprio.select(1, i),
            extero: sb.extero.as_ref().map(|e| e.select(1, i)),
            rgb: sb.rgb.iter().map(|im| im.select(1, i)).collect(),
            extero_present: (0..b).map(|e| sb.extero_present[e * t + i]).collect(),
            episode_start: vec![i == 0; b],
        };
        let y = p.step(&mut st, &obs).expect("step");
        for e in 0..b {
            out[(e * t + i) * a..(e * t + i + 1) * a]
                .copy_from_slice(&y.data()[e * a..(e + 1) * a]);
        }
    }
    Tensor::from_vec(out, &[b, t, a])
}

fn check(what: &str, got: &Tensor, want: &Tensor) -> f32 {
    assert_eq!(got.shape(), want.shape(), "{what}: shapes");
    let d = got.max_abs_diff(want);
    let scale = want.data().iter().fold(0.0f32, |m, x| m.max(x.abs()));
    eprintln!("{what}: max |torch − rust| = {d:.2e} (max |y| {scale:.3})");
    assert!(d <= TOL, "{what}: max abs diff {d} > {TOL}");
    assert!(scale > 1e-3, "{what}: degenerate outputs (max |y| {scale})");
    d
}

/// A normalizer far from the identity (means in ±2, stds 0.3..2) fitting `spec`.
fn test_normalizer(spec: &EnvSpec, seed: u64) -> Normalizer {
    let mut rng = Rng::new(seed);
    let mut affine = |n: usize| Affine {
        mean: (0..n).map(|_| rng.uniform_range(-2.0, 2.0)).collect(),
        std: (0..n).map(|_| rng.uniform_range(0.3, 2.0)).collect(),
    };
    Normalizer {
        proprio: affine(spec.proprio_dim),
        extero: (spec.extero_dim > 0).then(|| affine(spec.extero_dim)),
        action: affine(spec.action_dim),
    }
}

/// Every check for one (arch, spec): T = k+1 and T = k+4 sequences, twin stepper modes.
/// `normalize`: the policy is wrapped in a [`NormalizedPolicy`] (checkpoint with statistics).
fn compare_arch(
    py: &Path,
    dir: &Path,
    cfg: &ModelConfig,
    spec: &EnvSpec,
    seed: u64,
    normalize: bool,
) {
    let mut policy = build_policy(cfg, spec, seed).expect("build");
    if normalize {
        let n = test_normalizer(spec, seed + 1);
        policy = Box::new(NormalizedPolicy::new(policy, n).expect("normalizer fits"));
    }
    let norm = if normalize { "-norm" } else { "" };
    let name = format!("{}-{}cam{norm}", cfg.arch.name(), spec.cameras.len());
    let ckpt = dir.join(format!("{name}.safetensors"));
    save_policy(&ckpt, policy.as_ref(), &BTreeMap::new()).expect("save");
    let k = cfg.history;
    for (t, long) in [(k + 1, false), (k + 4, true)] {
        let sb = batch(spec, 2, t, seed + t as u64);
        let inputs = dir.join(format!("{name}-t{t}.safetensors"));
        write_inputs(spec, &sb, &inputs);
        let want = rust_seq(policy.as_ref(), &sb);
        let got = run_twin(py, &ckpt, &inputs, &["seq", "cached", "window"]);
        check(&format!("{name} T={t} seq"), &got[0], &want);
        // Transformers: cached = whole-episode sliding windows = forward_sequence;
        // tcn/lstm: both recompute the core per window.
        check(&format!("{name} T={t} twin cached"), &got[1], &want);
        let exact = if long {
            rust_steps(policy.as_ref(), &sb, StepMode::Exact)
        } else {
            want.clone()
        };
        check(
            &format!("{name} T={t} twin window vs rust Exact"),
            &got[2],
            &exact,
        );
        if long {
            let cached = rust_steps(policy.as_ref(), &sb, StepMode::Cached);
            check(
                &format!("{name} T={t} seq vs rust Cached"),
                &got[0],
                &cached,
            );
        }
    }
}

#[test]
fn twin_matches_every_arch() {
    let Some(py) = torch_python() else {
        return skip_note("twin_matches_every_arch");
    };
    let dir = tempfile::tempdir().unwrap();
    let state = spec(&[]);
    for (i, arch) in Arch::ALL.into_iter().enumerate() {
        compare_arch(
            &py,
            dir.path(),
            &tiny(arch, 3),
            &state,
            100 + i as u64,
            false,
        );
    }
}

#[test]
fn twin_matches_sta_with_cameras_and_long_history() {
    let Some(py) = torch_python() else {
        return skip_note("twin_matches_sta_with_cameras_and_long_history");
    };
    let dir = tempfile::tempdir().unwrap();
    // A 16×16 camera (2 convs) and a 4×4 one (no conv: proj from RGB).
    let cams = spec(&[("front", 16), ("wrist", 4)]);
    compare_arch(&py, dir.path(), &tiny(Arch::Sta, 2), &cams, 7, false);
    compare_arch(&py, dir.path(), &tiny(Arch::Xattn, 2), &cams, 8, false);
    // k = 15 (the paper's history) on state observations.
    compare_arch(&py, dir.path(), &tiny(Arch::Sta, 15), &spec(&[]), 9, false);
}

#[test]
fn twin_matches_normalized_checkpoints() {
    let Some(py) = torch_python() else {
        return skip_note("twin_matches_normalized_checkpoints");
    };
    let dir = tempfile::tempdir().unwrap();
    let state = spec(&[]);
    for (i, arch) in [Arch::Sta, Arch::Xattn, Arch::Sa, Arch::Tcn, Arch::Lstm]
        .into_iter()
        .enumerate()
    {
        compare_arch(
            &py,
            dir.path(),
            &tiny(arch, 3),
            &state,
            300 + i as u64,
            true,
        );
    }
    // cameras (not normalized) next to a normalized extero part
    let cams = spec(&[("front", 16)]);
    compare_arch(&py, dir.path(), &tiny(Arch::Sta, 2), &cams, 310, true);
}

#[test]
fn twin_matches_sta_trained_in_rust() {
    let Some(py) = torch_python() else {
        return skip_note("twin_matches_sta_trained_in_rust");
    };
    let dir = tempfile::tempdir().unwrap();
    let spec = spec(&[]);
    let cfg = tiny(Arch::Sta, 3);
    let mut policy = build_policy(&cfg, &spec, 42).unwrap();
    let init = dir.path().join("init.safetensors");
    save_policy(&init, policy.as_ref(), &BTreeMap::new()).unwrap();
    let train = batch(&spec, 4, 4, 1);
    let mut rng = Rng::new(2);
    let target = normal_tensor(&mut rng, &[4, 4, spec.action_dim], 0.0, 0.5);
    let mut opt = crosta_autograd::AdamW::new(1e-2);
    let mut losses = Vec::new();
    for _ in 0..8 {
        let g = Graph::new();
        let y = policy.forward_sequence(&g, &train).unwrap();
        let loss = g.mse(y, g.constant(target.clone()));
        losses.push(g.value(loss).item());
        let grads = g.backward(loss);
        policy.params_mut().zero_grad();
        policy.params_mut().accumulate(&grads);
        opt.step(policy.params_mut());
    }
    eprintln!("train losses {losses:?}");
    assert!(
        losses[losses.len() - 1] < losses[0],
        "training did not reduce the loss"
    );
    let ckpt = dir.path().join("trained.safetensors");
    let mut meta = BTreeMap::new();
    meta.insert("step".to_string(), "8".to_string());
    save_policy(&ckpt, policy.as_ref(), &meta).unwrap();
    let loaded = load_policy(&ckpt).unwrap();
    // Held-out inputs (and the training batch) through Rust and PyTorch.
    for (tag, sb) in [("held-out", batch(&spec, 2, 4, 77)), ("train", train)] {
        let inputs = dir.path().join(format!("{tag}.safetensors"));
        write_inputs(&spec, &sb, &inputs);
        let want = rust_seq(policy.as_ref(), &sb);
        assert_eq!(rust_seq(loaded.as_ref(), &sb).max_abs_diff(&want), 0.0);
        let got = run_twin(&py, &ckpt, &inputs, &["seq", "cached"]);
        check(&format!("trained sta {tag} seq"), &got[0], &want);
        check(&format!("trained sta {tag} cached"), &got[1], &want);
        // The trained weights matter: the initial checkpoint gives different actions.
        let before = run_twin(&py, &init, &inputs, &["seq"]);
        let moved = before[0].max_abs_diff(&want);
        assert!(
            moved > 10.0 * TOL,
            "trained and initial actions differ by {moved} only"
        );
    }
}
