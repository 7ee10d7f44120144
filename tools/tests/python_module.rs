//! The `crosta` Python module (`python/`, installed into the venv by
//! `tools/setup-python-module.sh`) against crosta's own Rust step on the same checkpoints and
//! inputs: this test writes random-init checkpoints (a normalized sta on state observations,
//! and an sta with a camera) plus an observation sequence with episode restarts and masked
//! steps, and crosta's actions for it in every mode the module offers (cached f32 / bf16 /
//! int8, exact f32); `python/tests/test_module.py` then loads the checkpoints through the
//! module, steps the same sequence and checks the actions (1e-6; bf16 / int8 also within
//! their stated tolerance of f32), zero-copy and converted inputs, and that every bad input
//! raises ValueError with the key and the expected shape.
//!
//! Skips (prints a note, passes) when the venv python cannot `import crosta` — unless
//! `CROSTA_REQUIRE_PYTHON_MODULE=1` (tools/test.sh sets it after installing the module), when
//! that is a failure.

use crosta_core::io::SafeWriter;
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{CameraSpec, EnvSpec, Tensor, TensorU8};
use crosta_models::{
    build_policy, save_policy, Affine, Arch, ModelConfig, NormalizedPolicy, Normalizer, Policy,
    StepMode, StepObs,
};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Environments stepped together.
const B: usize = 3;
/// Steps of the sequence (longer than the history, so caches slide).
const T: usize = 10;

/// The venv python if it can import the module, numpy and safetensors.
fn module_python() -> Option<PathBuf> {
    let dir = match std::env::var_os("CROSTA_VENV").filter(|v| !v.is_empty()) {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/crosta/maniskill-venv"),
    };
    let py = dir.join("bin/python");
    let ok = Command::new(&py)
        .args(["-c", "import crosta, numpy, safetensors.numpy"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    ok.then_some(py)
}

fn config(arch: Arch) -> ModelConfig {
    ModelConfig {
        d_model: 32,
        n_layers: 2,
        n_heads: 2,
        history: 4,
        n_extero_tokens: 2,
        cnn_channels: 4,
        ..ModelConfig::small(arch)
    }
    .normalized()
}

fn state_spec() -> EnvSpec {
    EnvSpec {
        proprio_dim: 5,
        extero_dim: 7,
        action_dim: 4,
        ..EnvSpec::paper_state("python-module")
    }
}

fn image_spec() -> EnvSpec {
    EnvSpec {
        extero_dim: 0,
        cameras: vec![CameraSpec {
            name: "hand".into(),
            height: 8,
            width: 8,
        }],
        ..state_spec()
    }
}

/// A non-trivial normalizer for `spec` (so the module's path through it is exercised).
fn normalizer(spec: &EnvSpec) -> Normalizer {
    let affine = |n: usize, s: f32| Affine {
        mean: (0..n).map(|i| 0.1 * i as f32 - 0.2).collect(),
        std: (0..n).map(|i| s + 0.05 * i as f32).collect(),
    };
    Normalizer {
        proprio: affine(spec.proprio_dim, 0.7),
        extero: (spec.extero_dim > 0).then(|| affine(spec.extero_dim, 1.3)),
        action: affine(spec.action_dim, 0.4),
    }
}

/// The observation of step `t`: env 1 restarts at t = 6, env 2's extero is masked at t = 3..5.
fn step_obs(spec: &EnvSpec, t: usize, rng: &mut Rng) -> StepObs {
    StepObs {
        proprio: normal_tensor(rng, &[B, spec.proprio_dim], 0.0, 1.0),
        extero: (spec.extero_dim > 0).then(|| normal_tensor(rng, &[B, spec.extero_dim], 0.0, 1.0)),
        rgb: spec
            .cameras
            .iter()
            .map(|c| {
                let n = B * c.height * c.width * 3;
                TensorU8::from_vec(
                    (0..n).map(|_| rng.below(256) as u8).collect(),
                    &[B, c.height, c.width, 3],
                )
            })
            .collect(),
        extero_present: (0..B).map(|e| !(e == 2 && (3..6).contains(&t))).collect(),
        episode_start: (0..B).map(|e| t == 0 || (e == 1 && t == 6)).collect(),
    }
}

/// crosta's actions `[T,B,A]` for `seq` in `mode` with `format` weights.
fn actions(policy: &dyn Policy, seq: &[StepObs], mode: StepMode, format: &str) -> Tensor {
    let mut st = policy
        .new_state(B)
        .with_mode(mode)
        .with_bf16_weights(format == "bf16")
        .with_int8_weights(format == "int8");
    let ys: Vec<Tensor> = seq
        .iter()
        .map(|o| policy.step(&mut st, o).expect("step"))
        .collect();
    Tensor::stack(&ys.iter().collect::<Vec<_>>(), 0)
}

fn flags(seq: &[StepObs], f: impl Fn(&StepObs) -> &Vec<bool>) -> TensorU8 {
    let data = seq
        .iter()
        .flat_map(|o| f(o).iter().map(|&x| x as u8))
        .collect();
    TensorU8::from_vec(data, &[seq.len(), B])
}

/// Writes `<name>.safetensors` (the checkpoint) and `<name>-case.safetensors` (inputs and
/// crosta's actions) into `dir`.
fn write_case(dir: &Path, name: &str, policy: &dyn Policy, seed: u64) {
    save_policy(
        dir.join(format!("{name}.safetensors")),
        policy,
        &BTreeMap::new(),
    )
    .unwrap();
    let spec = policy.spec();
    let mut rng = Rng::new(seed);
    let seq: Vec<StepObs> = (0..T).map(|t| step_obs(spec, t, &mut rng)).collect();
    let proprio = Tensor::stack(&seq.iter().map(|o| &o.proprio).collect::<Vec<_>>(), 0);
    let extero = (spec.extero_dim > 0).then(|| {
        let parts: Vec<&Tensor> = seq.iter().map(|o| o.extero.as_ref().unwrap()).collect();
        Tensor::stack(&parts, 0)
    });
    let rgb: Vec<TensorU8> = (0..spec.cameras.len())
        .map(|c| TensorU8::stack(&seq.iter().map(|o| &o.rgb[c]).collect::<Vec<_>>(), 0))
        .collect();
    let present = flags(&seq, |o| &o.extero_present);
    let start = flags(&seq, |o| &o.episode_start);
    let refs = [
        (
            "actions_f32",
            actions(policy, &seq, StepMode::Cached, "f32"),
        ),
        (
            "actions_bf16",
            actions(policy, &seq, StepMode::Cached, "bf16"),
        ),
        (
            "actions_int8",
            actions(policy, &seq, StepMode::Cached, "int8"),
        ),
        (
            "actions_exact",
            actions(policy, &seq, StepMode::Exact, "f32"),
        ),
    ];
    let mut w = SafeWriter::new()
        .f32("proprio", &proprio)
        .u8("extero_present", &present)
        .u8("episode_start", &start);
    if let Some(e) = &extero {
        w = w.f32("extero", e);
    }
    for (c, r) in rgb.iter().enumerate() {
        w = w.u8(format!("rgb{c}"), r);
    }
    for (k, a) in &refs {
        w = w.f32(*k, a);
    }
    w.write_atomic(dir.join(format!("{name}-case.safetensors")))
        .unwrap();
}

#[test]
fn python_module_steps_like_crosta() {
    let Some(py) = module_python() else {
        let msg = "the venv python cannot `import crosta, numpy, safetensors.numpy` (run tools/setup-python-module.sh)";
        if std::env::var("CROSTA_REQUIRE_PYTHON_MODULE").as_deref() == Ok("1") {
            panic!("{msg}");
        }
        eprintln!("note: python_module test skipped: {msg}");
        return;
    };
    // Subnormals flushed, as in the `crosta` binary and the module's step.
    crosta_core::threads::init_threads_flushing_denormals();
    let dir = tempfile::tempdir().unwrap();
    let spec = state_spec();
    let inner = build_policy(&config(Arch::Sta), &spec, 7).unwrap();
    let state = NormalizedPolicy::new(inner, normalizer(&spec)).unwrap();
    write_case(dir.path(), "state", &state, 11);
    let image = build_policy(&config(Arch::Sta), &image_spec(), 8).unwrap();
    write_case(dir.path(), "image", image.as_ref(), 12);

    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../python/tests/test_module.py");
    let out = Command::new(&py)
        .arg(&script)
        .arg(dir.path())
        .output()
        .expect("run the python test");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("{stdout}");
    assert!(
        out.status.success(),
        "{} failed:\n{stdout}\n{stderr}",
        script.display()
    );
    assert!(stdout.contains("all checks passed"), "{stdout}");
}
