//! `crosta attention-map` end to end on a tiny sta checkpoint: the JSON maps equal the maps the
//! model returns when this test steps it itself on the same episode (env stepped directly,
//! observations assembled here), the derived means / per-head sums follow from them, the PNG
//! has the documented size, and bad input is a one-line error.

use crosta_core::{EnvSpec, Tensor};
use crosta_models::{build_policy, save_policy, Arch, ModelConfig, Policy, StepMode, StepObs};
use crosta_sim::{make_env, EnvOptions, Observation};
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

const ENV: &str = "planar-peg";
const SEED: u64 = 7;
const STEPS: [usize; 3] = [2, 9, 20];
const LAYER: usize = 0;

fn tiny(arch: Arch) -> ModelConfig {
    ModelConfig {
        arch,
        d_model: 16,
        n_layers: 2,
        n_heads: 2,
        history: 6,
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

fn env_spec() -> EnvSpec {
    make_env(ENV, &EnvOptions::default())
        .unwrap()
        .spec()
        .clone()
}

/// Writes a freshly initialised policy of `arch` to `dir/name` and returns it.
fn checkpoint(dir: &Path, name: &str, arch: Arch) -> Box<dyn Policy> {
    let policy = build_policy(&tiny(arch), &env_spec(), 11).unwrap();
    save_policy(dir.join(name), policy.as_ref(), &BTreeMap::new()).unwrap();
    policy
}

fn crosta(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_crosta"))
        .args(args)
        .output()
        .unwrap()
}

/// The policy input of one observation of one env (no camera, nothing masked).
fn step_obs(o: &Observation, first: bool) -> StepObs {
    StepObs {
        proprio: Tensor::from_vec(o.proprio.clone(), &[1, o.proprio.len()]),
        extero: (!o.extero.is_empty())
            .then(|| Tensor::from_vec(o.extero.clone(), &[1, o.extero.len()])),
        rgb: vec![],
        extero_present: vec![true],
        episode_start: vec![first],
    }
}

/// The layer-`LAYER` maps at each of `STEPS`, stepping the policy and env here.
fn expected_maps(policy: &dyn Policy) -> Vec<Tensor> {
    let mut env = make_env(ENV, &EnvOptions::default()).unwrap();
    let mut state = policy.new_state(1).with_mode(StepMode::Cached);
    state.record_attention = true;
    let mut obs = env.reset(SEED);
    let mut out = vec![];
    for t in 0..=*STEPS.last().unwrap() {
        let a = policy.step(&mut state, &step_obs(&obs, t == 0)).unwrap();
        if STEPS.contains(&t) {
            out.push(policy.attention_maps(&state, 0).unwrap()[LAYER].clone());
        }
        let a: Vec<f32> = a.data().iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let r = env.step(&a).unwrap();
        assert!(!r.terminated && !r.truncated, "episode ended at {t}");
        obs = r.obs;
    }
    out
}

fn floats(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(floats).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap()],
        other => panic!("not a number: {other}"),
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-5 * (1.0 + b.abs())
}

#[test]
fn json_maps_equal_the_models_own_and_the_png_has_the_figure_size() {
    let dir = tempfile::tempdir().unwrap();
    let policy = checkpoint(dir.path(), "sta.safetensors", Arch::Sta);
    let (fig, json) = (dir.path().join("fig.png"), dir.path().join("maps.json"));
    let steps = STEPS.map(|s| s.to_string()).join(",");
    let out = crosta(&[
        "attention-map",
        "--ckpt",
        dir.path().join("sta.safetensors").to_str().unwrap(),
        "--env",
        ENV,
        "--seed",
        &SEED.to_string(),
        "--steps",
        &steps,
        "--layer",
        &LAYER.to_string(),
        "--out",
        fig.to_str().unwrap(),
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["layer"], LAYER);
    assert_eq!(report["heads"], 2);
    let want = expected_maps(policy.as_ref());
    let got = report["steps"].as_array().unwrap();
    assert_eq!(got.len(), STEPS.len());
    for ((s, m), &t) in got.iter().zip(&want).zip(&STEPS) {
        assert_eq!(s["t"], t);
        let (h, nwin, n) = (m.dim(0), m.dim(1), m.dim(2));
        assert_eq!(nwin, t.min(6) + 1, "window length at t = {t}");
        let window: Vec<usize> = (t + 1 - nwin..=t).collect();
        assert_eq!(s["window"], serde_json::json!(window));
        // The maps themselves: exactly the model's f32 values (JSON holds each f32's shortest
        // decimal, which parses back to the same f32), in [H][|W|][N][N] order.
        let maps: Vec<f32> = floats(&s["maps"]).iter().map(|&v| v as f32).collect();
        assert_eq!(maps, m.data(), "maps at t = {t}");
        let model: Vec<f64> = m.data().iter().map(|&v| v as f64).collect();
        // Mean over heads with rows = current tokens, columns = window tokens oldest first.
        let at = |hh: usize, w: usize, r: usize, c: usize| model[((hh * nwin + w) * n + r) * n + c];
        let mean = &s["mean_over_heads"];
        for c in 0..n {
            for w in 0..nwin {
                for r in 0..n {
                    let want = (0..h).map(|hh| at(hh, w, r, c)).sum::<f64>() / h as f64;
                    let got = mean[c][w * n + r].as_f64().unwrap();
                    assert!(
                        close(got, want),
                        "mean t={t} c={c} w={w} r={r}: {got} vs {want}"
                    );
                }
            }
        }
        for hh in 0..h {
            for w in 0..nwin {
                let want: f64 = (0..n * n).map(|rc| at(hh, w, rc / n, rc % n)).sum();
                let got = s["head_sums"][hh][w].as_f64().unwrap();
                assert!(
                    close(got, want),
                    "head sum t={t} h={hh} w={w}: {got} vs {want}"
                );
            }
        }
    }
    let info = png::Decoder::new(std::fs::File::open(&fig).unwrap())
        .read_info()
        .unwrap()
        .info()
        .clone();
    assert_eq!(
        (info.width, info.height),
        (1600, 70 + 430 * STEPS.len() as u32)
    );
}

/// Runs the command expecting failure; returns its single stderr line.
fn fails(args: &[&str]) -> String {
    let out = crosta(args);
    assert!(!out.status.success(), "expected failure: {args:?}");
    let err = String::from_utf8_lossy(&out.stderr).trim().to_string();
    assert_eq!(err.lines().count(), 1, "{err}");
    err
}

#[test]
fn bad_arch_layer_and_steps_are_one_line_errors() {
    let dir = tempfile::tempdir().unwrap();
    checkpoint(dir.path(), "sta.safetensors", Arch::Sta);
    checkpoint(dir.path(), "lstm.safetensors", Arch::Lstm);
    let ckpt = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let fig = dir.path().join("fig.png");
    let run = |ck: &str, extra: &[&str]| {
        let mut a = vec!["attention-map", "--ckpt", ck, "--env", ENV, "--out"];
        a.push(fig.to_str().unwrap());
        a.extend_from_slice(extra);
        fails(&a)
    };
    let e = run(&ckpt("lstm.safetensors"), &[]);
    assert!(
        e.contains("arch lstm") && e.contains("only sta and nohist"),
        "{e}"
    );
    let e = run(&ckpt("sta.safetensors"), &["--layer", "2"]);
    assert!(e.contains("--layer 2: the model has 2 layers"), "{e}");
    let e = run(
        &ckpt("sta.safetensors"),
        &["--max-steps", "5", "--steps", "3,8"],
    );
    assert!(e.contains("--steps 8") && e.contains("after step 4"), "{e}");
    assert!(!fig.exists());
}
