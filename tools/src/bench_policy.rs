//! `crosta bench policy`: policy step latency per architecture, crosta vs the PyTorch twin
//! (`tools/torch_twin.py`) on the same checkpoint in the same run.
//!
//! Shapes: state observations with spec P = 9, E = 30, A = 8 (N = 1 + 15 = 16 state tokens,
//! M = 8), history 15; configs `paper` (d 512, 4 layers) and `small` (d 128, 2 layers);
//! batches 1 and 64. Optional image path (`--image`): sta with two 128×128 cameras
//! (E = 0, N = 33), config label `<config>-img`.
//!
//! Impls: `crosta` (StepMode::Cached: KV / STA caches), `crosta-bf16` (the same with the opt-in
//! bf16 step, `EpisodeState::with_bf16_weights`: bf16 weights, and on AMX CPUs bf16 activations
//! on the tile unit; decoder archs), `crosta-int8` (the opt-in int8 step,
//! `EpisodeState::with_int8_weights`; decoder archs), `crosta-exact` (StepMode::Exact:
//! recompute over W(t); transformers only — tcn/lstm always recompute their core), `torch-window`
//! (the twin's forward_sequence over W(t) each step), `torch-cached` (the twin's incremental
//! stepper), `ort` (the twin's cached step exported with `torch.onnx.export`, caches as explicit
//! inputs/outputs, run by onnxruntime with 2 intra-op threads; decoder archs on state
//! observations; before timing, its actions over a 2(k+1)-step sequence are checked against
//! crosta's, relative error ≤ 1e-3), `crosta-py` (the `crosta` row's step called from the venv's
//! Python through the `crosta` extension module, `python/bench_step.py`, numpy in and out;
//! needs `tools/setup-python-module.sh`). Every row is one step on a warm state (k+1 steps taken
//! first); crosta, torch and ORT all use 2 threads (torch.set_num_threads(2); crosta's pool as
//! configured, `RAYON_NUM_THREADS`). Every row records the CPU model and crosta's ISA path
//! (`crosta_core::cpu::isa_name`, capped by `CROSTA_ISA`).

use crate::pyenv::{find_python, has_torch};
use anyhow::{bail, Context, Result};
use crosta_core::ops::step_linear::WeightFormat;
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{CameraSpec, EnvSpec, TensorU8};
use crosta_models::{build_policy, save_policy, Arch, ModelConfig, Policy, StepMode, StepObs};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Options of `crosta bench policy`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Write the JSON rows to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Short run (under 2 minutes): config small only unless --configs is given, short budgets,
    /// window-recompute rows (crosta-exact, torch-window) at B = 1 only.
    #[arg(long)]
    pub quick: bool,
    /// Architectures (comma-separated; default all six).
    #[arg(long, value_delimiter = ',')]
    pub archs: Vec<String>,
    /// Model presets (comma-separated: paper, small; default paper,small, quick: small).
    #[arg(long, value_delimiter = ',')]
    pub configs: Vec<String>,
    /// Batch sizes (comma-separated; default 1,64).
    #[arg(long, value_delimiter = ',')]
    pub batches: Vec<usize>,
    /// Also time the image-encoder path (sta, two 128×128 cameras).
    #[arg(long)]
    pub image: bool,
    /// Skip the PyTorch rows.
    #[arg(long)]
    pub no_torch: bool,
    /// Impls to time (comma-separated: crosta, crosta-bf16, crosta-int8, crosta-exact,
    /// torch-window, torch-cached, ort, crosta-py; default all that apply).
    #[arg(long, value_delimiter = ',')]
    pub impls: Vec<String>,
    /// Time budget per row in seconds (default 0.6, quick 0.15; at most 500 reps per row).
    #[arg(long)]
    pub budget: Option<f64>,
    /// Also report CPU time per crosta step (all threads, from /proc/self/task/*/schedstat):
    /// less sensitive than wall time to other processes on a shared machine.
    #[arg(long)]
    pub cpu: bool,
    /// Virtualenv with PyTorch (default: $CROSTA_VENV, then ~/.cache/crosta/maniskill-venv).
    #[arg(long)]
    pub venv: Option<PathBuf>,
}

/// One JSON row.
#[derive(Serialize, Deserialize, Debug, Clone)]
pub struct Row {
    /// Architecture name.
    pub arch: String,
    /// Config label (`paper`, `small`, `paper-img`, …).
    pub config: String,
    /// Batch size (environments stepped together).
    pub batch: usize,
    /// `crosta`, `crosta-exact`, `torch-window` or `torch-cached`.
    #[serde(rename = "impl")]
    pub imp: String,
    /// Median latency of one step in milliseconds.
    pub median_ms: f64,
    /// Where it ran (CPU model, crosta's kernel path).
    #[serde(flatten)]
    pub on: crate::experiment::machine::RunOn,
}

/// Prints timed rows to stderr as they come in (one line each).
fn print_rows(rows: &[Row]) {
    for x in rows {
        eprintln!(
            "{} {} B={} {}: {:.3} ms",
            x.arch, x.config, x.batch, x.imp, x.median_ms
        );
    }
}

/// The paper's state-observation spec: P = 9, E = 30, A = 8.
fn state_spec() -> EnvSpec {
    EnvSpec::paper_state("bench-policy")
}

/// Two 128×128 cameras, no exteroceptive vector.
fn image_spec() -> EnvSpec {
    let cam = |name: &str| CameraSpec {
        name: name.into(),
        height: 128,
        width: 128,
    };
    EnvSpec {
        extero_dim: 0,
        cameras: vec![cam("base"), cam("hand")],
        ..state_spec()
    }
}

fn obs(spec: &EnvSpec, b: usize, seed: u64, start: bool) -> StepObs {
    let mut rng = Rng::new(seed);
    StepObs {
        proprio: normal_tensor(&mut rng, &[b, spec.proprio_dim], 0.0, 1.0),
        extero: (spec.extero_dim > 0)
            .then(|| normal_tensor(&mut rng, &[b, spec.extero_dim], 0.0, 1.0)),
        rgb: spec
            .cameras
            .iter()
            .map(|c| {
                let n = b * c.height * c.width * 3;
                TensorU8::from_vec(
                    (0..n).map(|_| rng.below(256) as u8).collect(),
                    &[b, c.height, c.width, 3],
                )
            })
            .collect(),
        extero_present: vec![true; b],
        episode_start: vec![start; b],
    }
}

/// (Median, minimum) ms of `f` after the warm-up done by the caller: ≥ `min_reps`, up to `budget_s`.
fn quantiles_ms(
    mut f: impl FnMut() -> Result<()>,
    budget_s: f64,
    min_reps: usize,
) -> Result<(f64, f64)> {
    let start = Instant::now();
    let mut v = Vec::new();
    while v.len() < min_reps || (start.elapsed().as_secs_f64() < budget_s && v.len() < 500) {
        let t0 = Instant::now();
        f()?;
        v.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Ok((v[v.len() / 2], v[0]))
}

/// Nanoseconds this process's threads have run on a CPU (Linux; None elsewhere).
fn process_cpu_ns() -> Option<u64> {
    crosta_core::cpu::peak::process_cpu_ns()
}

/// crosta step latency of `policy` in `mode` at batch `b` (warm: k+1 steps first); with
/// `cpu`, also prints the mean CPU time per step over the timed steps.
fn crosta_ms(
    policy: &dyn Policy,
    b: usize,
    mode: StepMode,
    budget: f64,
    min_reps: usize,
    cpu: bool,
) -> Result<f64> {
    crosta_ms_with(policy, b, mode, WeightFormat::F32, budget, min_reps, cpu)
}

/// [`crosta_ms`] with the opt-in bf16 or int8 weights (`EpisodeState::with_bf16_weights`,
/// `with_int8_weights`).
fn crosta_ms_with(
    policy: &dyn Policy,
    b: usize,
    mode: StepMode,
    format: WeightFormat,
    budget: f64,
    min_reps: usize,
    cpu: bool,
) -> Result<f64> {
    let spec = policy.spec();
    let first = obs(spec, b, 1, true);
    let next = obs(spec, b, 2, false);
    let mut st = policy
        .new_state(b)
        .with_mode(mode)
        .with_bf16_weights(format == WeightFormat::Bf16)
        .with_int8_weights(format == WeightFormat::Int8);
    policy.step(&mut st, &first)?;
    for _ in 0..policy.config().history {
        policy.step(&mut st, &next)?;
    }
    let c0 = process_cpu_ns();
    let mut reps = 0usize;
    let (ms, min) = quantiles_ms(
        || {
            reps += 1;
            policy.step(&mut st, &next).map(drop).map_err(Into::into)
        },
        budget,
        min_reps,
    )?;
    if let (true, Some(c0), Some(c1)) = (cpu, c0, process_cpu_ns()) {
        eprintln!(
            "  {} B={b} {mode:?}{}: cpu {:.3} ms/step (all threads, {reps} steps), min wall {min:.3} ms",
            policy.config().arch.name(),
            match format {
                WeightFormat::F32 => "",
                WeightFormat::Bf16 => " bf16",
                WeightFormat::Int8 => " int8",
            },
            (c1 - c0) as f64 / 1e6 / reps as f64
        );
    }
    Ok(ms)
}

/// Writes `path`: an observation sequence of `steps` steps at batch `b` (`proprio`, `extero`
/// `[B,T,·]`, all extero present) and crosta's Cached-mode actions for it (`actions`
/// `[B,T,A]`), the reference the ORT export is checked against.
fn write_ort_check(policy: &dyn Policy, b: usize, steps: usize, path: &Path) -> Result<()> {
    let spec = policy.spec();
    let (p, e, a) = (spec.proprio_dim, spec.extero_dim, spec.action_dim);
    let mut st = policy.new_state(b).with_mode(StepMode::Cached);
    let (mut pro, mut ext, mut act) = (
        vec![0.0f32; b * steps * p],
        vec![0.0f32; b * steps * e],
        vec![0.0f32; b * steps * a],
    );
    for t in 0..steps {
        let o = obs(spec, b, 100 + t as u64, t == 0);
        let y = policy.step(&mut st, &o)?;
        for i in 0..b {
            let at = |w: usize| (i * steps + t) * w..(i * steps + t + 1) * w;
            pro[at(p)].copy_from_slice(&o.proprio.data()[i * p..(i + 1) * p]);
            if let Some(x) = &o.extero {
                ext[at(e)].copy_from_slice(&x.data()[i * e..(i + 1) * e]);
            }
            act[at(a)].copy_from_slice(&y.data()[i * a..(i + 1) * a]);
        }
    }
    let pro = crosta_core::Tensor::from_vec(pro, &[b, steps, p]);
    let ext = crosta_core::Tensor::from_vec(ext, &[b, steps, e]);
    let act = crosta_core::Tensor::from_vec(act, &[b, steps, a]);
    let mut w = crosta_core::io::SafeWriter::new()
        .f32("proprio", &pro)
        .f32("actions", &act);
    if e > 0 {
        w = w.f32("extero", &ext);
    }
    w.write_atomic(path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn twin_script() -> Option<PathBuf> {
    let mut c: Vec<PathBuf> = Vec::new();
    if let Ok(p) = std::env::var("CROSTA_TORCH_TWIN") {
        c.push(p.into());
    }
    c.push("tools/torch_twin.py".into());
    c.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("torch_twin.py"));
    c.into_iter().find(|p| p.exists())
}

/// One case to time with torch: checkpoint, config label, batches, impls (and for `ort`, the
/// crosta reference sequence path, `{b}` standing for the batch).
struct TorchCase {
    ckpt: PathBuf,
    check: Option<String>,
    label: String,
    batches: Vec<usize>,
    impls: Vec<&'static str>,
}

/// Runs the twin's bench on `case`; rows or a one-line reason.
fn torch_rows(py: &Path, case: &TorchCase, budget: f64, min_reps: usize) -> Result<Vec<Row>> {
    let script = twin_script().context("tools/torch_twin.py not found (set CROSTA_TORCH_TWIN)")?;
    let join = |v: &[String]| v.join(",");
    let out = std::process::Command::new(py)
        .arg(&script)
        .arg("bench")
        .arg("--ckpt")
        .arg(&case.ckpt)
        .args(["--labels", &case.label])
        .args([
            "--batches",
            &join(
                &case
                    .batches
                    .iter()
                    .map(|b| b.to_string())
                    .collect::<Vec<_>>(),
            ),
        ])
        .args([
            "--impls",
            &join(&case.impls.iter().map(|s| s.to_string()).collect::<Vec<_>>()),
        ])
        .args(["--threads", "2", "--budget", &budget.to_string()])
        .args(
            case.check
                .as_deref()
                .map(|c| ["--check", c])
                .iter()
                .flatten(),
        )
        .args(["--min-reps", &min_reps.to_string()])
        .output()
        .with_context(|| format!("cannot run {}", py.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "torch_twin.py bench failed: {}",
            err.lines().last().unwrap_or("")
        );
    }
    // The ORT reference check's verdict ("ort sta paper B=1: actions match crosta's …").
    for l in String::from_utf8_lossy(&out.stderr).lines() {
        if l.starts_with("ort ") {
            eprintln!("{l}");
        }
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('['))
        .unwrap_or("[]");
    serde_json::from_str(line).with_context(|| format!("bad torch rows: {line}"))
}

/// The venv python (as for the torch rows) if it can `import crosta` (the extension module);
/// else None, with a note.
fn module_python(venv: Option<&Path>) -> Option<PathBuf> {
    let py = find_python(venv).filter(|p| {
        std::process::Command::new(p)
            .args(["-c", "import crosta"])
            .output()
            .is_ok_and(|o| o.status.success())
    });
    if py.is_none() {
        eprintln!("note: no python with the crosta module: crosta-py rows skipped (tools/setup-python-module.sh)");
    }
    py
}

/// The `crosta-py` rows: `python/bench_step.py` times the step of `ckpt` through the module.
fn module_rows(
    py: &Path,
    ckpt: &Path,
    label: &str,
    batches: &[usize],
    budget: f64,
    min_reps: usize,
) -> Result<Vec<Row>> {
    let script = [
        PathBuf::from("python/bench_step.py"),
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/bench_step.py"),
    ]
    .into_iter()
    .find(|p| p.exists())
    .context("python/bench_step.py not found")?;
    let batches: Vec<String> = batches.iter().map(|b| b.to_string()).collect();
    let out = std::process::Command::new(py)
        .arg(&script)
        .arg("--ckpt")
        .arg(ckpt)
        .args(["--label", label, "--batches", &batches.join(",")])
        .args([
            "--budget",
            &budget.to_string(),
            "--min-reps",
            &min_reps.to_string(),
        ])
        .output()
        .with_context(|| format!("cannot run {}", py.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!("bench_step.py failed: {}", err.lines().last().unwrap_or(""));
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('['))
        .unwrap_or("[]");
    serde_json::from_str(line).with_context(|| format!("bad crosta-py rows: {line}"))
}

fn print_table(rows: &[Row]) {
    let impls = [
        "crosta",
        "crosta-bf16",
        "crosta-int8",
        "crosta-exact",
        "torch-window",
        "torch-cached",
        "ort",
        "crosta-py",
    ];
    let on = crate::experiment::machine::RunOn::here();
    println!("CPU {} · crosta ISA path {}", on.cpu_model, on.isa);
    println!(
        "{:<7} {:<10} {:>5} {:>12} {:>12} {:>12} {:>13} {:>13} {:>13} {:>12} {:>12}",
        "arch",
        "config",
        "B",
        impls[0],
        impls[1],
        impls[2],
        impls[3],
        impls[4],
        impls[5],
        impls[6],
        impls[7]
    );
    let mut keys: Vec<(String, String, usize)> = Vec::new();
    for r in rows {
        let k = (r.config.clone(), r.arch.clone(), r.batch);
        if !keys.contains(&k) {
            keys.push(k);
        }
    }
    for (config, arch, b) in keys {
        let cell = |imp: &str| {
            rows.iter()
                .find(|r| r.config == config && r.arch == arch && r.batch == b && r.imp == imp)
                .map_or("-".to_string(), |r| format!("{:.3} ms", r.median_ms))
        };
        println!(
            "{:<7} {:<10} {:>5} {:>12} {:>12} {:>12} {:>13} {:>13} {:>13} {:>12} {:>12}",
            arch,
            config,
            b,
            cell(impls[0]),
            cell(impls[1]),
            cell(impls[2]),
            cell(impls[3]),
            cell(impls[4]),
            cell(impls[5]),
            cell(impls[6]),
            cell(impls[7])
        );
    }
}

/// Entry point.
pub fn run(args: Args) -> Result<()> {
    let archs: Vec<Arch> = if args.archs.is_empty() {
        Arch::ALL.to_vec()
    } else {
        args.archs
            .iter()
            .map(|a| Arch::parse(a))
            .collect::<std::result::Result<_, _>>()?
    };
    let configs: Vec<String> = match (&args.configs, args.quick) {
        (c, _) if !c.is_empty() => c.clone(),
        (_, true) => vec!["small".into()],
        (_, false) => vec!["paper".into(), "small".into()],
    };
    let batches = if args.batches.is_empty() {
        vec![1, 64]
    } else {
        args.batches.clone()
    };
    let (budget, min_reps) = if args.quick { (0.15, 3) } else { (0.6, 5) };
    let budget = args.budget.unwrap_or(budget);
    if !(budget.is_finite() && budget >= 0.0) {
        bail!("--budget: expected seconds ≥ 0, got {budget}");
    }
    const IMPLS: [&str; 8] = [
        "crosta",
        "crosta-bf16",
        "crosta-int8",
        "crosta-exact",
        "torch-window",
        "torch-cached",
        "ort",
        "crosta-py",
    ];
    if let Some(bad) = args.impls.iter().find(|i| !IMPLS.contains(&i.as_str())) {
        bail!(
            "--impls: unknown impl '{bad}' (expected one of {})",
            IMPLS.join(", ")
        );
    }
    let want = |imp: &str| args.impls.is_empty() || args.impls.iter().any(|i| i == imp);
    let py = if args.no_torch {
        None
    } else {
        match find_python(args.venv.as_deref()) {
            Some(p) if has_torch(&p) => Some(p),
            _ => {
                eprintln!(
                    "note: no python with torch found: torch rows skipped (--venv / $CROSTA_VENV)"
                );
                None
            }
        }
    };
    let module_py = want("crosta-py")
        .then(|| module_python(args.venv.as_deref()))
        .flatten();
    let dir = std::env::temp_dir().join(format!("crosta-bench-policy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut rows = Vec::new();
    let mut torch_failed = false;
    let mut cases: Vec<(Arch, String, EnvSpec, ModelConfig)> = Vec::new();
    for c in &configs {
        for &a in &archs {
            cases.push((a, c.clone(), state_spec(), ModelConfig::preset(c, a)?));
        }
        if args.image && archs.contains(&Arch::Sta) {
            cases.push((
                Arch::Sta,
                format!("{c}-img"),
                image_spec(),
                ModelConfig::preset(c, Arch::Sta)?,
            ));
        }
    }
    for (arch, label, spec, cfg) in cases {
        let policy = build_policy(&cfg, &spec, 0)?;
        let image = !spec.cameras.is_empty();
        let mut torch_impls = Vec::new();
        for &b in &batches {
            // Window recompute (Exact / torch-window) costs seconds a step at B = 64 with two
            // 128×128 cameras, and ~1 s at B = 64 in general: B = 1 only there and in --quick.
            let recompute = b == 1 || !(image || args.quick);
            let exact = (arch.is_decoder() || arch == Arch::Sa) && recompute;
            let mut push = |imp: &str, ms: f64| {
                eprintln!("{} {label} B={b} {imp}: {ms:.3} ms", arch.name());
                rows.push(Row {
                    on: crate::experiment::machine::RunOn::here(),
                    arch: arch.name().into(),
                    config: label.clone(),
                    batch: b,
                    imp: imp.into(),
                    median_ms: ms,
                });
            };
            if want("crosta") {
                push(
                    "crosta",
                    crosta_ms(
                        policy.as_ref(),
                        b,
                        StepMode::Cached,
                        budget,
                        min_reps,
                        args.cpu,
                    )?,
                );
            }
            if arch.is_decoder() && want("crosta-bf16") {
                push(
                    "crosta-bf16",
                    crosta_ms_with(
                        policy.as_ref(),
                        b,
                        StepMode::Cached,
                        WeightFormat::Bf16,
                        budget,
                        min_reps,
                        args.cpu,
                    )?,
                );
            }
            if arch.is_decoder() && want("crosta-int8") {
                push(
                    "crosta-int8",
                    crosta_ms_with(
                        policy.as_ref(),
                        b,
                        StepMode::Cached,
                        WeightFormat::Int8,
                        budget,
                        min_reps,
                        args.cpu,
                    )?,
                );
            }
            if exact && want("crosta-exact") {
                push(
                    "crosta-exact",
                    crosta_ms(
                        policy.as_ref(),
                        b,
                        StepMode::Exact,
                        budget,
                        min_reps,
                        args.cpu,
                    )?,
                );
            }
            torch_impls.push((b, recompute));
        }
        if let Some(py) = &module_py {
            let ckpt = dir.join(format!("{}-{label}-py.safetensors", arch.name()));
            save_policy(&ckpt, policy.as_ref(), &BTreeMap::new())?;
            match module_rows(py, &ckpt, &label, &batches, budget, min_reps) {
                Ok(r) => {
                    print_rows(&r);
                    rows.extend(r);
                }
                Err(e) => eprintln!("note: crosta-py rows skipped: {e:#}"),
            }
        }
        let Some(py) = py.as_ref().filter(|_| !torch_failed) else {
            continue;
        };
        let ckpt = dir.join(format!("{}-{label}.safetensors", arch.name()));
        save_policy(&ckpt, policy.as_ref(), &BTreeMap::new())?;
        // ORT: the twin's cached step of a decoder on state observations, checked against
        // crosta's actions over two windows first.
        let ort = want("ort") && arch.is_decoder() && !image;
        let check = ort.then(|| {
            dir.join(format!("{}-{label}-check-{{b}}.safetensors", arch.name()))
                .display()
                .to_string()
        });
        if let Some(c) = &check {
            for &(b, _) in &torch_impls {
                let steps = 2 * (policy.config().history + 1);
                write_ort_check(
                    policy.as_ref(),
                    b,
                    steps,
                    Path::new(&c.replace("{b}", &b.to_string())),
                )?;
            }
        }
        // One twin call per impl set (torch-window only where recompute rows are timed).
        let mut groups: Vec<TorchCase> = Vec::new();
        for (b, window) in torch_impls {
            let impls: Vec<&'static str> = ["torch-window", "torch-cached", "ort"]
                .into_iter()
                .filter(|&i| want(i) && (window || i != "torch-window") && (ort || i != "ort"))
                .collect();
            if impls.is_empty() {
                continue;
            }
            match groups.iter_mut().find(|g| g.impls == impls) {
                Some(g) => g.batches.push(b),
                None => groups.push(TorchCase {
                    ckpt: ckpt.clone(),
                    check: check.clone(),
                    label: label.clone(),
                    batches: vec![b],
                    impls,
                }),
            }
        }
        for g in &groups {
            match torch_rows(py, g, budget, min_reps) {
                Ok(r) => {
                    print_rows(&r);
                    rows.extend(r);
                }
                Err(e) => {
                    eprintln!("note: torch rows skipped: {e:#}");
                    torch_failed = true;
                }
            }
        }
        let _ = std::fs::remove_file(&ckpt);
    }
    let _ = std::fs::remove_dir_all(&dir);
    print_table(&rows);
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows)?;
        std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))?;
        println!("wrote {} rows to {}", rows.len(), path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The ORT reference file holds the observation sequence and the actions crosta takes on
    /// it: re-stepping a fresh state on the stored observations gives the stored actions.
    #[test]
    fn ort_check_file_holds_crosta_actions() {
        let spec = state_spec();
        let cfg = ModelConfig::preset("small", Arch::Sta).unwrap();
        let policy = build_policy(&cfg, &spec, 3).unwrap();
        let dir = std::env::temp_dir().join(format!("crosta-ort-check-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("check.safetensors");
        let (b, steps) = (2, 5);
        write_ort_check(policy.as_ref(), b, steps, &path).unwrap();
        let f = crosta_core::io::SafeFile::open(&path).unwrap();
        let (pro, ext, act) = (
            f.f32("proprio").unwrap(),
            f.f32("extero").unwrap(),
            f.f32("actions").unwrap(),
        );
        let a = spec.action_dim;
        assert_eq!(act.shape(), &[b, steps, a]);
        let mut st = policy.new_state(b).with_mode(StepMode::Cached);
        for t in 0..steps {
            let o = StepObs {
                proprio: pro.select(1, t),
                extero: Some(ext.select(1, t)),
                rgb: vec![],
                extero_present: vec![true; b],
                episode_start: vec![t == 0; b],
            };
            let y = policy.step(&mut st, &o).unwrap();
            assert!(y.max_abs_diff(&act.select(1, t)) == 0.0, "step {t}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn rows_record_cpu_model_and_isa() {
        let r = Row {
            on: crate::experiment::machine::RunOn::here(),
            arch: "sta".into(),
            config: "small".into(),
            batch: 1,
            imp: "ort".into(),
            median_ms: 1.0,
        };
        let v: serde_json::Value = serde_json::to_value(&r).unwrap();
        assert_eq!(v["isa"], crosta_core::cpu::isa_name());
        assert!(v["cpu_model"].as_str().is_some_and(|s| !s.is_empty()));
        // Rows from the twin (no machine fields) get this machine's.
        let back: Row = serde_json::from_str(
            r#"{"arch":"sta","config":"small","batch":1,"impl":"ort","median_ms":2.0}"#,
        )
        .unwrap();
        assert_eq!(back.on, r.on);
    }
}
