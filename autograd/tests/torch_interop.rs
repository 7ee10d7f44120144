//! PyTorch interop: safetensors files written here are read by `safetensors.torch` and vice
//! versa, and AdamW / SGD / clip_grad_norm trajectories are compared against torch itself.
//!
//! Needs the ManiSkill venv python with torch + safetensors; skipped with a note otherwise.

use crosta_autograd::optim::{clip_grad_norm, AdamW, Optimizer, Sgd};
use crosta_autograd::{ParamId, ParamStore};
use crosta_core::io::{SafeFile, SafeWriter};
use crosta_core::{Tensor, TensorU8};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

const VENV_PYTHON: &str = "/root/.cache/crosta/maniskill-venv/bin/python";

/// The venv python when it can import torch and safetensors.torch, else None (with a note).
/// Checked once per test binary (importing torch takes seconds).
fn python() -> Option<PathBuf> {
    static PY: OnceLock<Option<PathBuf>> = OnceLock::new();
    PY.get_or_init(|| {
        let py = PathBuf::from(VENV_PYTHON);
        if !py.exists() {
            eprintln!("note: {VENV_PYTHON} not found; skipping the PyTorch interop tests");
            return None;
        }
        let ok = Command::new(&py)
            .args(["-c", "import torch, safetensors.torch"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if !ok {
            eprintln!("note: torch/safetensors not importable by {VENV_PYTHON}; skipping");
            return None;
        }
        Some(py)
    })
    .clone()
}

fn run_py(py: &Path, script: &str, args: &[&Path]) {
    let out = Command::new(py)
        .arg("-c")
        .arg(script)
        .args(args)
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "python failed:\nstdout: {}\nstderr: {}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
}

const READ_WRITE: &str = r#"
import sys, torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
src, dst = sys.argv[1], sys.argv[2]
t = load_file(src)
w = torch.arange(12, dtype=torch.float32).reshape(3, 4) * 0.37 - 1.5
assert t["w"].dtype == torch.float32 and torch.equal(t["w"], w), t["w"]
img = (torch.arange(12) * 21 % 256).to(torch.uint8).reshape(2, 2, 3)
assert t["rgb.front"].dtype == torch.uint8 and torch.equal(t["rgb.front"], img)
assert t["s"].shape == () and t["s"].item() == 2.5
with safe_open(src, "pt") as f:
    assert f.metadata() == {"config": '{"width": 128}', "format": "1"}, f.metadata()
out = {
    "a": torch.linspace(-2, 2, 10, dtype=torch.float32).reshape(2, 5),
    "flags": torch.tensor([1, 0, 1], dtype=torch.uint8),
    "mask": torch.tensor([True, False], dtype=torch.bool),
    "h": torch.ones(3, dtype=torch.float16),
}
save_file(out, dst, metadata={"from": "torch"})
"#;

#[test]
fn interop_safetensors_both_directions() {
    let Some(py) = python() else { return };
    let d = tempfile::tempdir().unwrap();
    let (src, dst) = (
        d.path().join("rust.safetensors"),
        d.path().join("torch.safetensors"),
    );
    let w = Tensor::from_fn(&[3, 4], |i| i as f32 * 0.37 - 1.5);
    let img = TensorU8::from_fn(&[2, 2, 3], |i| (i * 21 % 256) as u8);
    let s = Tensor::scalar(2.5);
    SafeWriter::new()
        .f32("w", &w)
        .u8("rgb.front", &img)
        .f32("s", &s)
        .meta("config", "{\"width\": 128}")
        .meta("format", "1")
        .write_atomic(&src)
        .unwrap();
    run_py(&py, READ_WRITE, &[&src, &dst]);
    let f = SafeFile::open(&dst).unwrap();
    assert_eq!(f.metadata()["from"], "torch");
    let a = f.f32("a").unwrap();
    assert_eq!(a.shape(), &[2, 5]);
    for (i, &x) in a.data().iter().enumerate() {
        assert!(
            (x - (-2.0 + 4.0 * i as f32 / 9.0)).abs() < 1e-6,
            "a[{i}] = {x}"
        );
    }
    assert_eq!(f.u8("flags").unwrap().data(), &[1, 0, 1]);
    assert_eq!(f.u8("mask").unwrap().data(), &[1, 0]);
    let e = f.f32("h").unwrap_err().to_string();
    assert!(e.contains("F16") && e.contains("F32"), "{e}");
}

const OPTIM: &str = r#"
import sys, torch
from safetensors import safe_open
from safetensors.torch import load_file, save_file
src, dst = sys.argv[1], sys.argv[2]
t = load_file(src)
with safe_open(src, "pt") as f:
    m = f.metadata()
steps = int(m["steps"])
out = {}
for kind in ["adamw", "sgd", "clip"]:
    p = torch.nn.Parameter(t["init"].clone())
    if kind == "adamw":
        opt = torch.optim.AdamW([p], lr=float(m["lr"]), weight_decay=float(m["wd"]))
    else:
        opt = torch.optim.SGD([p], lr=float(m["lr"]), momentum=0.9, weight_decay=float(m["wd"]))
    for s in range(steps):
        p.grad = t[f"grad.{s}"].clone()
        if kind == "clip":
            n = torch.nn.utils.clip_grad_norm_([p], 1.0)
            out[f"norm.{s}"] = n.reshape(1).float()
        opt.step()
    out[kind] = p.detach().clone()
save_file(out, dst)
"#;

#[test]
fn interop_optimizers_match_torch() {
    let Some(py) = python() else { return };
    let d = tempfile::tempdir().unwrap();
    let (src, dst) = (
        d.path().join("in.safetensors"),
        d.path().join("out.safetensors"),
    );
    let steps = 20;
    let (lr, wd) = (0.01f32, 0.05f32);
    let init = Tensor::from_fn(&[7, 5], |i| ((i * 37 % 19) as f32 - 9.0) / 6.0);
    let grads: Vec<Tensor> = (0..steps)
        .map(|s| Tensor::from_fn(&[7, 5], |i| (((s * 13 + i * 29) % 31) as f32 - 15.0) / 8.0))
        .collect();
    let names: Vec<String> = (0..steps).map(|s| format!("grad.{s}")).collect();
    let mut w = SafeWriter::new()
        .f32("init", &init)
        .meta("steps", steps.to_string())
        .meta("lr", lr.to_string())
        .meta("wd", wd.to_string());
    for (n, g) in names.iter().zip(&grads) {
        w.add(n.clone(), crosta_core::io::TensorEntry::F32(g));
    }
    w.write_atomic(&src).unwrap();
    run_py(&py, OPTIM, &[&src, &dst]);
    let f = SafeFile::open(&dst).unwrap();

    let run = |opt: &mut dyn Optimizer, clip: bool| -> (Tensor, Vec<f32>) {
        let mut store = ParamStore::new();
        let id = store.add("p", init.clone());
        let mut norms = Vec::new();
        for g in &grads {
            store.zero_grad();
            store.accumulate_one(id, g);
            if clip {
                norms.push(clip_grad_norm(&mut store, 1.0));
            }
            opt.step(&mut store);
        }
        (store.value(ParamId(0)).clone(), norms)
    };
    let (adam, _) = run(&mut AdamW::new(lr).with_weight_decay(wd), false);
    let sgd = || Sgd::new(lr).with_momentum(0.9).with_weight_decay(wd);
    let (plain, _) = run(&mut sgd(), false);
    let (clipped, norms) = run(&mut sgd(), true);
    for (name, ours) in [("adamw", &adam), ("sgd", &plain), ("clip", &clipped)] {
        let theirs = f.f32(name).unwrap();
        let diff = ours.max_abs_diff(&theirs);
        let same = ours
            .data()
            .iter()
            .zip(theirs.data())
            .filter(|(a, b)| a.to_bits() == b.to_bits())
            .count();
        eprintln!(
            "{name}: max |ours - torch| = {diff:e}, bitwise equal {same}/{}",
            ours.numel()
        );
        assert!(diff < 1e-5, "{name}: differs from torch by {diff}");
    }
    for (s, &n) in norms.iter().enumerate() {
        let t = f.f32(&format!("norm.{s}")).unwrap().data()[0];
        assert!(
            (n - t).abs() <= 1e-5 * t.abs().max(1.0),
            "norm {s}: {n} vs torch {t}"
        );
    }
}
