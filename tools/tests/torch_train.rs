//! `tools/torch_train.py` (the PyTorch twin trained under torchrun / DDP) end to end on a small
//! planar-peg dataset, `--config small`, a few dozen steps, 2 torch threads in all:
//!
//! - `torchrun --nproc_per_node 2` (gloo) and one process (stopped halfway and resumed) give
//!   the same loss curve for the same global batch (relative tolerance [`PROC_TOL`]);
//! - started from crosta's initial weights (`--init`), its loss curve equals `crosta train`'s
//!   with the same flags (relative tolerance [`CROSTA_TOL`]): same windows, order, masks,
//!   clean-step loss, normalization, AdamW, warmup + cosine, clipping;
//! - the loss falls; the checkpoint loads in `crosta eval` and in `load_policy`, whose actions
//!   equal the twin's on the same file within 1e-5;
//! - bad input gives one line and a non-zero exit.
//!
//! Skips (prints a note, passes) when the venv python with torch + safetensors, or its
//! torchrun, is missing — like the other twin tests (`tests/tests/torch_twin.rs`).

use crosta_autograd::Graph;
use crosta_core::io::{SafeFile, SafeWriter};
use crosta_core::{Tensor, TensorU8};
use crosta_models::data::Dataset;
use crosta_models::{build_policy, load_policy, save_policy, Arch, ModelConfig, SeqBatch};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_crosta");
/// Steps of every run: "a few dozen".
const STEPS: usize = 30;
/// One vs two processes: the same math, only float summation order differs (the loss and the
/// gradients are summed in two partial sums, then by gloo's all-reduce). Measured 6.2e-7
/// relative at most over the 30 steps; Adam can amplify rounding in near-zero gradients and
/// other CPUs take other kernels, hence the 16× margin.
const PROC_TOL: f64 = 1e-5;
/// torch vs crosta from the same initial weights: the same draws through two sets of kernels
/// (matmul blocking, softmax, reductions), so rounding only. Measured 2.7e-7 relative at most
/// over the 30 steps; any real difference (a window, a mask, the lr schedule, a
/// normalization) moves the loss by far more than this.
const CROSTA_TOL: f64 = 1e-4;
/// crosta `load_policy` vs the twin on the same checkpoint, raw action units.
const ACTION_TOL: f32 = 1e-5;

/// The venv (`$CROSTA_VENV`, else the default cache venv) if its python has torch +
/// safetensors and it has torchrun: (python, torchrun).
fn venv() -> Option<(PathBuf, PathBuf)> {
    let dir = match std::env::var_os("CROSTA_VENV").filter(|v| !v.is_empty()) {
        Some(d) => PathBuf::from(d),
        None => PathBuf::from(std::env::var_os("HOME")?).join(".cache/crosta/maniskill-venv"),
    };
    let py = dir.join("bin/python");
    let torchrun = dir.join("bin/torchrun");
    if !py.is_file() || !torchrun.is_file() {
        return None;
    }
    let ok = Command::new(&py)
        .args(["-c", "import torch, safetensors, torch.distributed"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    ok.then_some((py, torchrun))
}

fn script(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(name)
}

fn run(cmd: &mut Command, what: &str) -> Output {
    let o = cmd
        .output()
        .unwrap_or_else(|e| panic!("{what}: spawn: {e}"));
    assert!(
        o.status.success(),
        "{what} failed ({}):\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    o
}

/// The training flags shared by every run (crosta train and torch_train.py alike).
fn train_flags(data: &Path) -> Vec<String> {
    let f = format!(
        "--arch sta --config small --steps {STEPS} --batch 8 --lr 1e-3 --warmup 5 --cosine \
         --seed 3 --log-every 1 --ckpt-every 1000"
    );
    let mut v = vec!["--data".to_string(), data.display().to_string()];
    v.extend(f.split_whitespace().map(String::from));
    v
}

/// `torch_train.py` under `torchrun --nproc_per_node procs` (procs > 1, one thread each) or
/// as one plain process with two threads.
fn torch_train(py: &Path, torchrun: &Path, procs: usize, args: &[String], what: &str) -> Output {
    let mut c = if procs > 1 {
        let mut c = Command::new(torchrun);
        c.args(["--standalone", "--nproc_per_node", &procs.to_string()]);
        c.env("OMP_NUM_THREADS", "1");
        c
    } else {
        let mut c = Command::new(py);
        c.env("OMP_NUM_THREADS", "2");
        c
    };
    c.arg(script("torch_train.py")).args(args).arg("--quiet");
    run(&mut c, what)
}

/// The `loss` of every line of a metrics JSONL file, checked to be steps 1..=STEPS.
fn losses(path: &Path) -> Vec<f64> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let recs: Vec<serde_json::Value> = text
        .lines()
        .map(|l| serde_json::from_str(l).expect("metrics line is JSON"))
        .collect();
    let steps: Vec<u64> = recs.iter().map(|r| r["step"].as_u64().unwrap()).collect();
    assert_eq!(
        steps,
        (1..=STEPS as u64).collect::<Vec<_>>(),
        "{}: steps",
        path.display()
    );
    recs.iter().map(|r| r["loss"].as_f64().unwrap()).collect()
}

/// Largest relative difference of two loss curves; panics above `tol`, naming the step.
fn same_curve(what: &str, a: &[f64], b: &[f64], tol: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let mut worst = 0.0f64;
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        let rel = (x - y).abs() / x.abs().max(1e-6);
        assert!(
            rel <= tol,
            "{what}: step {} loss {x} vs {y} (relative {rel:.2e} > {tol:.0e})",
            i + 1
        );
        worst = worst.max(rel);
    }
    eprintln!(
        "{what}: max relative loss difference {worst:.2e} over {} steps",
        a.len()
    );
    worst
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Episodes 0 and 1 of `ds`, their first `t` steps, as a batch `[2,t,…]` (all present).
fn dataset_batch(ds: &Dataset, t: usize) -> SeqBatch {
    let (mut p, mut e) = (Vec::new(), Vec::new());
    let spec = ds.spec();
    for i in 0..2 {
        let ep = ds.episode(i).unwrap();
        p.extend_from_slice(&ep.proprio.data()[..t * spec.proprio_dim]);
        e.extend_from_slice(&ep.extero.as_ref().unwrap().data()[..t * spec.extero_dim]);
    }
    SeqBatch {
        proprio: Tensor::from_vec(p, &[2, t, spec.proprio_dim]),
        extero: Some(Tensor::from_vec(e, &[2, t, spec.extero_dim])),
        rgb: vec![],
        extero_present: vec![true; 2 * t],
    }
}

/// Actions of `ckpt` on `sb` from crosta (`load_policy`) and from the twin (`torch_twin.py run`).
fn actions_both(py: &Path, ckpt: &Path, sb: &SeqBatch, dir: &Path) -> (Tensor, Tensor) {
    let policy = load_policy(ckpt).expect("crosta loads the torch-trained checkpoint");
    assert!(
        policy.normalizer().is_some(),
        "checkpoint carries the normalizer"
    );
    let g = Graph::inference();
    let y = policy.forward_sequence(&g, sb).expect("forward_sequence");
    let rust = (*g.value(y)).clone();
    let inputs = dir.join("inputs.safetensors");
    let (b, t) = (sb.proprio.dim(0), sb.proprio.dim(1));
    let present = TensorU8::from_vec(vec![1; b * t], &[b, t]);
    SafeWriter::new()
        .f32("proprio", &sb.proprio)
        .f32("extero", sb.extero.as_ref().unwrap())
        .u8("extero_present", &present)
        .write_atomic(&inputs)
        .unwrap();
    let out = dir.join("twin_actions.safetensors");
    run(
        Command::new(py)
            .env("OMP_NUM_THREADS", "2")
            .arg(script("torch_twin.py"))
            .args(["run", "--mode", "seq", "--ckpt"])
            .arg(ckpt)
            .arg("--inputs")
            .arg(&inputs)
            .arg("--out")
            .arg(&out),
        "torch_twin.py run",
    );
    let twin = SafeFile::open(&out).unwrap().f32("actions").unwrap();
    (rust, twin)
}

#[test]
fn torchrun_ddp_trains_the_twin_into_crosta_checkpoints() {
    let Some((py, torchrun)) = venv() else {
        eprintln!("note: torch_train test skipped: no venv python with torch + safetensors + torchrun (set CROSTA_VENV)");
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let data = dir.join("data");
    run(
        Command::new(BIN)
            .args([
                "collect",
                "--env",
                "planar-peg",
                "--episodes",
                "8",
                "--threads",
                "1",
                "--out",
            ])
            .arg(&data),
        "crosta collect",
    );
    let flags = train_flags(&data);
    let with = |extra: &[&str]| -> Vec<String> {
        let mut v = flags.clone();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let path = |name: &str| dir.join(name).display().to_string();

    // Two processes, straight through; one process, stopped at step 12 and resumed.
    let (ddp, single) = (path("ddp.safetensors"), path("single.safetensors"));
    torch_train(
        &py,
        &torchrun,
        2,
        &with(&["--out", &ddp]),
        "torchrun 2 processes",
    );
    torch_train(
        &py,
        &torchrun,
        1,
        &with(&["--out", &single, "--stop-at", "12"]),
        "1 process, first 12 steps",
    );
    torch_train(
        &py,
        &torchrun,
        1,
        &with(&["--out", &single, "--resume"]),
        "1 process, resumed",
    );
    let l2 = losses(&dir.join("ddp.metrics.jsonl"));
    let l1 = losses(&dir.join("single.metrics.jsonl"));
    same_curve(
        "1 process (resumed at 12) vs torchrun 2 processes",
        &l1,
        &l2,
        PROC_TOL,
    );
    let (first, last) = (mean(&l2[..5]), mean(&l2[STEPS - 5..]));
    eprintln!("loss: first 5 steps {first:.4}, last 5 steps {last:.4}");
    assert!(
        last < 0.8 * first,
        "loss did not fall: first 5 steps {first}, last 5 {last}"
    );

    // From crosta's initial weights: the loss curve of crosta train.
    let ds = Dataset::open(&data).unwrap();
    let init = dir.join("init.safetensors");
    let p = build_policy(&ModelConfig::small(Arch::Sta), ds.spec(), 3).unwrap();
    save_policy(&init, &*p, &BTreeMap::new()).unwrap();
    let from_init = path("from_init.safetensors");
    let init_s = init.display().to_string();
    torch_train(
        &py,
        &torchrun,
        2,
        &with(&["--out", &from_init, "--init", &init_s]),
        "torchrun --init",
    );
    let run_dir = dir.join("crosta_run");
    let mut c = Command::new(BIN);
    c.arg("train")
        .args(&flags)
        .args(["--threads", "1", "--quiet", "--out"])
        .arg(&run_dir);
    run(&mut c, "crosta train");
    let lc = losses(&run_dir.join("metrics.jsonl"));
    let lt = losses(&dir.join("from_init.metrics.jsonl"));
    same_curve(
        "torch_train --init (2 processes) vs crosta train",
        &lt,
        &lc,
        CROSTA_TOL,
    );

    // The checkpoint in crosta: eval runs it; its actions equal the twin's.
    let o = run(
        Command::new(BIN)
            .args([
                "eval",
                "--env",
                "planar-peg",
                "--seeds",
                "0",
                "--episodes",
                "2",
                "--num-envs",
                "2",
            ])
            .args(["--max-steps", "40", "--ckpt"])
            .arg(&ddp),
        "crosta eval of the torch-trained checkpoint",
    );
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(text.contains("success"), "crosta eval output: {text}");
    let t = ds
        .episode(0)
        .unwrap()
        .clean
        .len()
        .min(ds.episode(1).unwrap().clean.len())
        .min(24);
    let sb = dataset_batch(&ds, t);
    let (rust, twin) = actions_both(&py, Path::new(&ddp), &sb, dir);
    assert_eq!(rust.shape(), twin.shape());
    let d = rust.max_abs_diff(&twin);
    let scale = rust.data().iter().fold(0.0f32, |m, x| m.max(x.abs()));
    eprintln!("crosta vs twin actions of the torch-trained checkpoint: max |diff| {d:.2e} (max |a| {scale:.3})");
    assert!(scale > 1e-3, "degenerate actions (max |a| {scale})");
    assert!(
        d <= ACTION_TOL,
        "crosta vs twin actions differ by {d} > {ACTION_TOL}"
    );

    // Bad input: one line, non-zero exit.
    let o = Command::new(&py)
        .arg(script("torch_train.py"))
        .args([
            "--data",
            &path("no-such-dir"),
            "--out",
            &path("x.safetensors"),
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "a missing dataset must fail");
    assert_eq!(err.trim().lines().count(), 1, "one line, got: {err}");
    assert!(err.contains("manifest.json"), "names the file: {err}");
}
