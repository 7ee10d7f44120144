//! Hostile inputs never crash crosta (issue 19). A seeded fuzz suite over corrupted
//! checkpoints (header bytes, metadata JSON fields, sizes, tensors, optimizer and trainer
//! state), dataset manifests and shards, TOML model configs, train configs and command-line
//! flags. Every case is built to be invalid and must give `Err` (in-process) or a non-zero
//! exit (the `crosta` binary, run under an address-space limit): exactly one error line that
//! names what was wrong, no panic, no abort, no allocation beyond the limit, and never an
//! exit 0 with a non-finite checkpoint. Kill tests SIGKILL training (also while a resume cuts
//! `metrics.jsonl` back) and collection at several points, resume, and compare with runs
//! that were never interrupted.
//!
//! The in-process cases run inside this test process under `RLIMIT_AS` = [`TEST_MEM_LIMIT`]
//! (so an allocation from a hostile size aborts the test instead of succeeding); the CLI
//! cases run as subprocesses under [`CLI_MEM_LIMIT`]. The seed is [`SEED`], or
//! `CROSTA_FUZZ_SEED` when set (the failing case's message names its seed and index).

use crosta_core::io::{SafeFile, SafeWriter};
use crosta_core::{Tensor, TensorU8};
use crosta_models::data::Dataset;
use crosta_models::train::Trainer;
use crosta_models::{build_policy, Arch, ModelConfig};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_crosta");
/// Default fuzz seed.
const SEED: u64 = 19;
/// Address-space limit of every `crosta` subprocess (the tiny legitimate runs of the
/// fixture and the kill tests run under it too, so it does not reject real work).
const CLI_MEM_LIMIT: u64 = 3 << 30;
/// Address-space limit of this test process (in-process cases).
const TEST_MEM_LIMIT: u64 = 8 << 30;

// ---------------------------------------------------------------------------------------
// Small tools: a seeded generator, limits, running crosta, checking a failure.

/// SplitMix64: a tiny seeded generator (the suite must not depend on crosta's own RNG).
struct Rng(u64);

impl Rng {
    fn new(salt: u64) -> Rng {
        let seed = std::env::var("CROSTA_FUZZ_SEED")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(SEED);
        Rng(seed ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15))
    }
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    fn pick<'a, T>(&mut self, xs: &'a [T]) -> &'a T {
        &xs[self.below(xs.len())]
    }
}

fn limit_this_process() {
    static ONCE: OnceLock<()> = OnceLock::new();
    ONCE.get_or_init(|| {
        let lim = libc::rlimit {
            rlim_cur: TEST_MEM_LIMIT,
            rlim_max: libc::RLIM_INFINITY,
        };
        // SAFETY: setrlimit only reads the struct.
        assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_AS, &lim) }, 0);
    });
}

/// A `crosta` command under the memory limit (and with `SIGXFSZ` ignored, so a file-size
/// limit makes writes fail with EFBIG like a full disk instead of killing the process).
fn crosta_cmd(args: &[&str], file_size_limit: Option<u64>) -> Command {
    let mut cmd = Command::new(BIN);
    cmd.args(args).stdin(Stdio::null());
    // SAFETY: only async-signal-safe calls (setrlimit, signal) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            let lim = libc::rlimit {
                rlim_cur: CLI_MEM_LIMIT,
                rlim_max: CLI_MEM_LIMIT,
            };
            libc::setrlimit(libc::RLIMIT_AS, &lim);
            if let Some(f) = file_size_limit {
                let lim = libc::rlimit {
                    rlim_cur: f,
                    rlim_max: f,
                };
                libc::setrlimit(libc::RLIMIT_FSIZE, &lim);
                libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
            }
            Ok(())
        });
    }
    cmd
}

fn crosta(args: &[&str]) -> Output {
    crosta_cmd(args, None).output().expect("run crosta")
}

fn crosta_ok(args: &[&str]) -> Output {
    let out = crosta(args);
    assert!(
        out.status.success(),
        "crosta {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Checks a hostile CLI case: exit code 1 (or clap's 2), never a signal (abort, OOM kill)
/// or a panic (101); exactly one stderr line starting with `error:`, naming one of
/// `needles`; no panic or allocation-failure text anywhere.
fn assert_cli_rejects(case: &str, out: &Output, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    let code = out.status.code();
    assert!(
        matches!(code, Some(1) | Some(2)),
        "{case}: expected a clean failure, got {:?} (signal {:?}); stderr:\n{err}",
        out.status,
        std::os::unix::process::ExitStatusExt::signal(&out.status)
    );
    for bad in [
        "panicked",
        "memory allocation",
        "RUST_BACKTRACE",
        "stack overflow",
    ] {
        assert!(
            !err.contains(bad),
            "{case}: stderr contains '{bad}':\n{err}"
        );
    }
    let lines: Vec<&str> = err.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(
        lines.len(),
        1,
        "{case}: expected one error line, stderr:\n{err}"
    );
    assert!(
        needles.iter().any(|n| lines[0].contains(n)),
        "{case}: the error does not name any of {needles:?}: {}",
        lines[0]
    );
}

/// Checks a hostile in-process case: `Err` with a one-line message naming one of
/// `needles`, and no panic.
fn assert_rejects<T, E: std::fmt::Display>(
    case: &str,
    f: impl FnOnce() -> Result<T, E>,
    needles: &[&str],
) {
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(f));
    let msg = match r {
        Err(_) => panic!("{case}: panicked"),
        Ok(Ok(_)) => panic!("{case}: accepted (expected an error naming {needles:?})"),
        Ok(Err(e)) => e.to_string(),
    };
    assert!(!msg.contains('\n'), "{case}: multi-line error: {msg}");
    assert!(
        needles.iter().any(|n| msg.contains(n)),
        "{case}: the error does not name any of {needles:?}: {msg}"
    );
}

// ---------------------------------------------------------------------------------------
// safetensors files as values (to mutate metadata and tensors).

#[derive(Clone)]
enum Data {
    F(Tensor),
    U(TensorU8),
}

#[derive(Clone)]
struct St {
    meta: BTreeMap<String, String>,
    tensors: Vec<(String, Data)>,
}

fn read_st(p: &Path) -> St {
    let f = SafeFile::open(p).unwrap();
    let tensors = f
        .names()
        .into_iter()
        .map(|n| {
            let d = if f.dtype(&n).unwrap() == "U8" {
                Data::U(f.u8(&n).unwrap())
            } else {
                Data::F(f.f32(&n).unwrap())
            };
            (n, d)
        })
        .collect();
    St {
        meta: f.metadata(),
        tensors,
    }
}

fn write_st(p: &Path, st: &St) {
    let mut w = SafeWriter::new().metadata(&st.meta);
    for (n, d) in &st.tensors {
        w = match d {
            Data::F(t) => w.f32(n.clone(), t),
            Data::U(t) => w.u8(n.clone(), t),
        };
    }
    w.write_atomic(p).unwrap();
}

impl St {
    fn f32_mut(&mut self, name: &str) -> &mut Tensor {
        match self.tensors.iter_mut().find(|(n, _)| n == name) {
            Some((_, Data::F(t))) => t,
            _ => panic!("no f32 tensor {name}"),
        }
    }
    fn names_with(&self, prefix: &str) -> Vec<String> {
        let mut v: Vec<String> = self
            .tensors
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(n, _)| n.clone())
            .collect();
        v.sort();
        v
    }
    /// Sets `field` of the JSON object stored under metadata `key`.
    fn set_json(&mut self, key: &str, field: &str, v: Value) {
        let mut o: Value = serde_json::from_str(&self.meta[key]).unwrap();
        o[field] = v;
        self.meta.insert(key.into(), o.to_string());
    }
}

/// The header (JSON) byte range of a safetensors file.
fn header_range(bytes: &[u8]) -> std::ops::Range<usize> {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    8..8 + n
}

/// A control character (never valid unescaped in JSON, not whitespace).
fn control_char(rng: &mut Rng) -> u8 {
    *rng.pick(&[0u8, 1, 2, 7, 8, 11, 12, 14, 27, 31])
}

// ---------------------------------------------------------------------------------------
// The fixture: a tiny dataset and a tiny finished run, made by the real CLI.

const TINY_TOML: &str = "preset = \"small\"\nd_model = 16\nn_layers = 1\nn_heads = 2\nhistory = 3\nn_extero_tokens = 1\ncnn_channels = 4\nrnn_hidden = 16\n";

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
    data: PathBuf,
    run: PathBuf,
    toml: PathBuf,
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `crosta train` arguments of the tiny run (`steps` steps, a checkpoint every `ckpt`).
fn train_args(f: &Fixture, out: &Path, steps: usize, ckpt: usize) -> Vec<String> {
    [
        "train",
        "--data",
        s(&f.data),
        "--out",
        s(out),
        "--config",
        s(&f.toml),
        "--steps",
        &steps.to_string(),
        "--batch",
        "2",
        "--window-len",
        "4",
        "--ckpt-every",
        &ckpt.to_string(),
        "--val-every",
        &ckpt.to_string(),
        "--log-every",
        "1",
        "--threads",
        "1",
        "--lr",
        "1e-3",
        "--quiet",
    ]
    .iter()
    .map(|x| x.to_string())
    .collect()
}

/// `crosta train --resume` arguments for `run` (optionally with a new total step count).
fn resume_args(f: &Fixture, run: &Path, steps: Option<usize>) -> Vec<String> {
    let mut v: Vec<String> = [
        "train",
        "--resume",
        "--data",
        s(&f.data),
        "--out",
        s(run),
        "--quiet",
    ]
    .iter()
    .map(|x| x.to_string())
    .collect();
    if let Some(n) = steps {
        v.extend(["--steps".to_string(), n.to_string()]);
    }
    v
}

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().to_path_buf();
        let data = root.join("data");
        let toml = root.join("tiny.toml");
        std::fs::write(&toml, TINY_TOML).unwrap();
        crosta_ok(&[
            "collect",
            "--env",
            "planar-peg",
            "--episodes",
            "4",
            "--episodes-per-shard",
            "2",
            "--threads",
            "1",
            "--max-steps",
            "30",
            "--out",
            s(&data),
        ]);
        let f = Fixture {
            _dir: dir,
            root: root.clone(),
            data,
            run: root.join("run"),
            toml,
        };
        crosta_ok(&strs(&train_args(&f, &f.run, 6, 3)));
        f
    })
}

/// A fresh directory under the fixture's root.
fn fresh_dir(name: &str) -> PathBuf {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let d = fixture().root.join(format!("{name}-{n}"));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

// ---------------------------------------------------------------------------------------
// Mutation catalogues. Each returns a description, the mutation and what the error must
// name. Every mutation makes the input invalid on its own.

/// Hostile values of model-config fields: (field, value, needles).
fn config_field_cases() -> Vec<(&'static str, Value)> {
    let big = [
        json!(1u64 << 40),
        json!(1_000_000_000u64),
        json!(100_000_000u64),
        json!(10_000_000u64),
        json!(u64::MAX),
    ];
    let mut v = Vec::new();
    for f in [
        "d_model",
        "n_layers",
        "n_heads",
        "history",
        "ffn_mult",
        "n_extero_tokens",
        "cnn_channels",
        "rnn_hidden",
        "tcn_kernel",
        "temporal_layers",
    ] {
        for b in &big {
            v.push((f, b.clone()));
        }
        v.push((f, json!(-1)));
        v.push((f, json!(1.5)));
        v.push((f, json!("16")));
        v.push((f, Value::Null));
        v.push((f, json!([16])));
    }
    for f in [
        "d_model",
        "n_layers",
        "n_heads",
        "ffn_mult",
        "rnn_hidden",
        "temporal_layers",
    ] {
        v.push((f, json!(0)));
    }
    v.push(("tcn_kernel", json!(1)));
    // Within the limits but not the weights in the file: caught by the value count.
    v.push(("d_model", json!(32)));
    v.push(("d_model", json!(4096)));
    v.push(("n_layers", json!(2)));
    v.push(("n_layers", json!(64)));
    v.push(("history", json!(4096)));
    v.push(("n_extero_tokens", json!(256)));
    v.push(("ffn_mult", json!(16)));
    v.push(("d_model", json!(18)));
    v.push(("arch", json!("gpt")));
    v.push(("arch", json!(3)));
    v.push(("extra_field", json!(1)));
    v
}

fn spec_field_cases() -> Vec<(&'static str, Value)> {
    let mut v = Vec::new();
    for f in [
        "proprio_dim",
        "extero_dim",
        "action_dim",
        "max_episode_steps",
    ] {
        for b in [
            json!(1_000_000_000_000u64),
            json!(1u64 << 40),
            json!(u64::MAX),
            json!(-3),
            json!("9"),
        ] {
            v.push((f, b));
        }
    }
    v.push(("proprio_dim", json!(0)));
    v.push(("action_dim", json!(0)));
    v.push(("action_dim", json!(7))); // within limits: the value count differs
    v.push(("extero_dim", json!(5)));
    v.push((
        "cameras",
        json!([{"name": "c", "height": 1u64 << 40, "width": 64}]),
    ));
    v.push((
        "cameras",
        json!([{"name": "c", "height": 64, "width": 1_000_000_000u64}]),
    ));
    v.push(("cameras", json!([{"name": "c", "height": 64, "width": 64}])));
    v.push((
        "cameras",
        json!(vec![json!({"name": "c", "height": 4, "width": 4}); 9]),
    ));
    v.push(("cameras", json!("none")));
    v.push(("control_hz", json!("fast")));
    v
}

// ---------------------------------------------------------------------------------------
// In-process fuzz: ≥ 1,000 cases over checkpoints, optimizer/trainer state, datasets,
// TOML and train configs.

#[derive(Default)]
struct Counts(BTreeMap<&'static str, usize>);

impl Counts {
    fn add(&mut self, kind: &'static str) {
        *self.0.entry(kind).or_default() += 1;
    }
    fn total(&self) -> usize {
        self.0.values().sum()
    }
}

/// Corrupt checkpoint bytes: truncation, a wrong header length, a control character in the
/// header JSON, trailing garbage. `load_policy` must fail naming the file.
fn fuzz_checkpoint_bytes(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let f = fixture();
    let src = f.run.join("last.safetensors");
    let orig = std::fs::read(&src).unwrap();
    let dir = fresh_dir("ckpt-bytes");
    for i in 0..n {
        let path = dir.join(format!("c{i}.safetensors"));
        let mut b = orig.clone();
        let h = header_range(&b);
        let what = match i % 4 {
            0 => {
                b.truncate(rng.below(orig.len()));
                "truncated"
            }
            1 => {
                let n = loop {
                    let cand = match rng.below(3) {
                        0 => rng.next(),
                        1 => (h.len() as u64).wrapping_add(1 + rng.below(64) as u64),
                        _ => rng.below(h.len()) as u64,
                    };
                    if cand != h.len() as u64 {
                        break cand;
                    }
                };
                b[..8].copy_from_slice(&n.to_le_bytes());
                "header length"
            }
            2 => {
                let at = h.start + rng.below(h.len());
                b[at] = control_char(rng);
                "header byte"
            }
            _ => {
                let extra = 1 + rng.below(4096);
                b.extend((0..extra).map(|_| rng.next() as u8));
                "trailing bytes"
            }
        };
        std::fs::write(&path, &b).unwrap();
        let name = path.file_name().unwrap().to_str().unwrap().to_string();
        assert_rejects(
            &format!("checkpoint bytes case {i} ({what})"),
            || crosta_models::load_policy(&path),
            &[&name],
        );
        counts.add("checkpoint header/bytes");
    }
}

/// Checkpoint metadata and tensors: hostile `config` / `env_spec` fields, format keys,
/// non-object JSON, removed / reshaped / extra tensors. `load_policy` must fail.
fn fuzz_checkpoint_meta(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let f = fixture();
    let base = read_st(&f.run.join("best.safetensors"));
    let dir = fresh_dir("ckpt-meta");
    let cfg_cases = config_field_cases();
    let spec_cases = spec_field_cases();
    let params: Vec<String> = base
        .tensors
        .iter()
        .map(|(n, _)| n.clone())
        .filter(|n| !n.starts_with("normalizer."))
        .collect();
    for i in 0..n {
        let mut st = base.clone();
        let (what, needles): (String, Vec<String>) = match i % 6 {
            0 | 1 => {
                let (field, v) = rng.pick(&cfg_cases).clone();
                st.set_json("config", field, v.clone());
                (
                    format!("config.{field} = {v}"),
                    vec![field.into(), "parameter values".into()],
                )
            }
            2 => {
                let (field, v) = rng.pick(&spec_cases).clone();
                st.set_json("env_spec", field, v.clone());
                (
                    format!("env_spec.{field} = {v}"),
                    vec![field.into(), "parameter values".into()],
                )
            }
            3 => {
                let key = *rng.pick(&["format", "format_version", "config", "env_spec"]);
                let how = rng.below(4);
                match how {
                    0 => {
                        st.meta.remove(key);
                    }
                    1 => {
                        st.meta.insert(key.into(), "[1, 2, 3]".into());
                    }
                    2 => {
                        let v = st.meta[key].clone();
                        let cut = rng.below(v.len().max(1));
                        st.meta.insert(key.into(), v[..cut].to_string() + "\u{1}");
                    }
                    _ => {
                        // The object's values as an array, read by position if accepted.
                        let o: Value = serde_json::from_str(&st.meta[key]).unwrap_or(json!({}));
                        let arr: Vec<Value> = o
                            .as_object()
                            .map(|m| m.values().cloned().collect())
                            .unwrap_or_default();
                        let v = if arr.is_empty() {
                            json!([0])
                        } else {
                            json!(arr)
                        };
                        st.meta.insert(key.into(), v.to_string());
                    }
                }
                (format!("metadata '{key}' mutation {how}"), vec![key.into()])
            }
            4 => {
                let victim = rng.pick(&params).clone();
                st.tensors.retain(|(n, _)| *n != victim);
                (format!("tensor {victim} removed"), vec![victim])
            }
            _ => {
                let victim = rng.pick(&params).clone();
                let how = rng.below(3);
                let t = st.f32_mut(&victim);
                let shape = t.shape().to_vec();
                let numel = t.numel();
                // Same values, other shape (a transposed / flattened weight), or more values.
                let same_count = [
                    vec![shape.iter().rev().copied().collect::<Vec<_>>()],
                    vec![vec![numel, 1]],
                    vec![vec![1, numel, 1]],
                ]
                .concat();
                let new = match same_count.iter().find(|s| **s != shape) {
                    Some(s) if how < 2 => t.clone().reshape(s),
                    _ => Tensor::zeros(&[numel + 1 + rng.below(7)]),
                };
                *t = new;
                (format!("tensor {victim} reshaped ({how})"), vec![victim])
            }
        };
        let path = dir.join(format!("m{i}.safetensors"));
        write_st(&path, &st);
        let needles: Vec<&str> = needles.iter().map(String::as_str).collect();
        assert_rejects(
            &format!("checkpoint metadata case {i} ({what})"),
            || crosta_models::load_policy(&path),
            &needles,
        );
        counts.add("checkpoint metadata/sizes/tensors");
    }
}

/// Optimizer and trainer state of `last.safetensors`: `Trainer::resume` must fail before
/// training (corrupt moments, step counts, hyper-parameters, train.config, train.state).
fn fuzz_resume_state(rng: &mut Rng, counts: &mut Counts, n: usize, ds: &Dataset) {
    let f = fixture();
    let base = read_st(&f.run.join("last.safetensors"));
    let sq = base.names_with("optim.exp_avg_sq.");
    let avg: Vec<String> = base
        .names_with("optim.exp_avg.")
        .into_iter()
        .filter(|n| !n.starts_with("optim.exp_avg_sq."))
        .collect();
    let step: u64 = base.meta["optim.step"].parse().unwrap();
    let train_step: u64 = base.meta["step"].parse().unwrap();
    let param_names: Vec<String> = sq
        .iter()
        .map(|n| n.trim_start_matches("optim.exp_avg_sq.").to_string())
        .collect();
    let bad_unit = ["1.5", "1", "-0.1", "NaN", "inf", "-inf", "x", ""];
    let bad_pos = ["-1", "0", "NaN", "-inf", "inf", "x"];
    for i in 0..n {
        let mut st = base.clone();
        let (what, needle): (String, String) = match i % 10 {
            0 => {
                let name = rng.pick(&sq).clone();
                let t = st.f32_mut(&name);
                let k = rng.below(t.numel());
                t.data_mut()[k] = -(t.data()[k].abs() + 1e-3);
                (format!("sign flip in {name}[{k}]"), name)
            }
            1 => {
                let name = rng.pick(&[sq.clone(), avg.clone()].concat()).clone();
                let t = st.f32_mut(&name);
                let k = rng.below(t.numel());
                t.data_mut()[k] = *rng.pick(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY]);
                (format!("non-finite {name}[{k}]"), name)
            }
            2 => {
                let p = rng.pick(&param_names).clone();
                let v = *rng.pick(&[u64::MAX, 0, step + 1, 1 << 63]);
                let mut m: Value = serde_json::from_str(&st.meta["optim.param_steps"]).unwrap();
                m[&p] = json!(v);
                st.meta.insert("optim.param_steps".into(), m.to_string());
                (format!("param_steps[{p}] = {v}"), "param_steps".into())
            }
            3 => {
                let key = *rng.pick(&["optim.beta1", "optim.beta2"]);
                let v = *rng.pick(&bad_unit);
                st.meta.insert(key.into(), v.into());
                (format!("{key} = {v}"), key.into())
            }
            4 => {
                let key = *rng.pick(&["optim.eps", "optim.lr", "optim.weight_decay"]);
                let v = if key == "optim.eps" {
                    *rng.pick(&bad_pos)
                } else {
                    *rng.pick(&["-1", "NaN", "inf", "-inf", "x"])
                };
                st.meta.insert(key.into(), v.into());
                (format!("{key} = {v}"), key.into())
            }
            5 => {
                let v = [
                    format!("{}", train_step + 1),
                    u64::MAX.to_string(),
                    "-1".into(),
                ];
                let v = rng.pick(&v).clone();
                st.meta.insert("optim.step".into(), v.clone());
                (format!("optim.step = {v}"), "optim.step".into())
            }
            6 => {
                let key = *rng.pick(&["optim.type", "optim.param_steps", "optim.step"]);
                let how = rng.below(2);
                if how == 0 {
                    st.meta.remove(key);
                } else {
                    st.meta.insert(key.into(), "[\"sgd\"]".into());
                }
                (format!("{key} removed/garbled ({how})"), key.into())
            }
            7 => {
                let (field, v) = rng
                    .pick(&[
                        ("batch", json!(1_000_000_000u64)),
                        ("batch", json!(0)),
                        ("window_len", json!(1_000_000_000u64)),
                        ("threads", json!(1_000_000_000u64)),
                        ("steps", json!(0)),
                        ("steps", json!(1u64 << 62)),
                        ("lr", json!(-1.0)),
                        ("mask_prob", json!(2.0)),
                        ("clip", json!(-1.0)),
                        ("warmup", json!(1u64 << 62)),
                        ("batch", json!("16")),
                    ])
                    .clone();
                st.set_json("train.config", field, v.clone());
                (format!("train.config.{field} = {v}"), field.into())
            }
            8 => {
                let (field, v) = rng
                    .pick(&[
                        ("step", json!(train_step + 5)),
                        ("step", json!(u64::MAX)),
                        ("windows", json!(0)),
                        ("log_n", json!(1u64 << 40)),
                        ("elapsed_s", json!("soon")),
                        ("best_loss", json!([1.0])),
                    ])
                    .clone();
                st.set_json("train.state", field, v.clone());
                (format!("train.state.{field} = {v}"), field.into())
            }
            _ => {
                let key = *rng.pick(&["train.config", "train.state"]);
                let o: Value = serde_json::from_str(&st.meta[key]).unwrap();
                let arr: Vec<Value> = o.as_object().unwrap().values().cloned().collect();
                st.meta.insert(key.into(), json!(arr).to_string());
                (format!("{key} as a JSON array"), key.into())
            }
        };
        let run = fresh_dir("resume-state");
        write_st(&run.join("last.safetensors"), &st);
        assert_rejects(
            &format!("resume state case {i} ({what})"),
            || Trainer::resume(&run, ds).map(|_| ()),
            &[&needle],
        );
        let _ = std::fs::remove_dir_all(&run);
        counts.add("optimizer/trainer state");
    }
}

/// Dataset manifests: sizes (2⁶² episodes, self-consistent), shard lists (100k entries,
/// duplicates, paths, gaps), spec fields, truncated / garbled / non-object JSON.
fn fuzz_manifests(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let f = fixture();
    let base: Value =
        serde_json::from_str(&std::fs::read_to_string(f.data.join("manifest.json")).unwrap())
            .unwrap();
    let spec_cases = spec_field_cases();
    for i in 0..n {
        let mut m = base.clone();
        let mut raw: Option<String> = None;
        let (what, needles): (String, Vec<String>) = match i % 8 {
            0 => {
                let big = *rng.pick(&[1u64 << 62, 1u64 << 40, 100_000_000, u64::MAX / 2]);
                m["shards"][0]["episode_count"] = json!(big);
                let rest: u64 = m["shards"].as_array().unwrap()[1..]
                    .iter()
                    .map(|s| s["episode_count"].as_u64().unwrap())
                    .sum();
                m["episode_count"] = json!(big + rest);
                (
                    format!("self-consistent episode_count {big}"),
                    vec!["episode".into()],
                )
            }
            1 => {
                let field = *rng.pick(&["episode_count", "step_count", "episodes_per_shard"]);
                let v = rng
                    .pick(&[json!(0), json!(1u64 << 62), json!(-1), json!("4")])
                    .clone();
                if field != "episodes_per_shard" && v == json!(0) {
                    m[field] = json!(999);
                } else {
                    m[field] = v;
                }
                (format!("{field} changed"), vec![field.into()])
            }
            2 => {
                let k = rng.below(4);
                let shards = m["shards"].as_array_mut().unwrap();
                let needle = match k {
                    0 => {
                        shards[1]["file"] = shards[0]["file"].clone();
                        "listed twice"
                    }
                    1 => {
                        shards[0]["file"] =
                            json!(*rng.pick(&["../x", "/etc/passwd", ".hidden", "", "a/b"]));
                        "file"
                    }
                    2 => {
                        shards[1]["first_episode"] = json!(7);
                        "first_episode"
                    }
                    _ => {
                        shards[0]["episode_count"] = json!(0);
                        "no episodes"
                    }
                };
                (format!("shard list mutation {k}"), vec![needle.into()])
            }
            3 => {
                let (field, v) = rng.pick(&spec_cases).clone();
                m["spec"][field] = v.clone();
                let needles = vec![field.into()];
                (format!("spec.{field} = {v}"), needles)
            }
            4 => {
                let text = serde_json::to_string_pretty(&base).unwrap();
                let cut = rng.below(text.len());
                raw = Some(text[..cut].to_string());
                (format!("truncated at {cut}"), vec!["manifest".into()])
            }
            5 => {
                let mut text = serde_json::to_string_pretty(&base).unwrap().into_bytes();
                let at = rng.below(text.len());
                text[at] = control_char(rng);
                raw = Some(String::from_utf8_lossy(&text).into_owned());
                (format!("control char at {at}"), vec!["manifest".into()])
            }
            6 => {
                let field = *rng.pick(&["format_version", "task", "backend", "shards", "spec"]);
                let v = rng
                    .pick(&[json!(2), json!(null), json!({}), json!("other")])
                    .clone();
                m[field] = v;
                (
                    format!("{field} replaced"),
                    vec![field.into(), "manifest".into()],
                )
            }
            _ => {
                // Many shard entries (the last listed one is missing): rejected in linear
                // time. 100k entries in one case of the run, 2k in the others.
                let count = if i == 7 { 100_000 } else { 2_000 };
                let shards: Vec<Value> = (0..count)
                    .map(|k| json!({"file": format!("shard-{k:07}.safetensors"), "first_episode": k, "episode_count": 1, "step_count": 1}))
                    .collect();
                m["shards"] = json!(shards);
                m["episode_count"] = json!(count);
                m["step_count"] = json!(count);
                (format!("{count} shard entries"), vec!["shard".into()])
            }
        };
        let dir = fresh_dir("manifest");
        for e in std::fs::read_dir(&f.data).unwrap() {
            let e = e.unwrap();
            let name = e.file_name();
            if name != "manifest.json" {
                std::fs::hard_link(e.path(), dir.join(&name)).unwrap();
            }
        }
        let text = raw.unwrap_or_else(|| serde_json::to_string_pretty(&m).unwrap());
        std::fs::write(dir.join("manifest.json"), text).unwrap();
        let needles: Vec<&str> = needles.iter().map(String::as_str).collect();
        assert_rejects(
            &format!("manifest case {i} ({what})"),
            || Dataset::open(&dir).map(|_| ()),
            &needles,
        );
        let _ = std::fs::remove_dir_all(&dir);
        counts.add("dataset manifest");
    }
}

/// Dataset shards: bytes (truncation, header control chars), metadata (ranges, version,
/// spec, episode metadata), tensors (missing, extra, reshaped, clean flag 2) and NaN / Inf
/// payloads (found by `check_all_finite`, which `dataset stats` and `train` run).
fn fuzz_shards(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let f = fixture();
    let shard_names: Vec<String> = {
        let mut v: Vec<String> = std::fs::read_dir(&f.data)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".safetensors"))
            .collect();
        v.sort();
        v
    };
    for i in 0..n {
        let dir = fresh_dir("shard");
        for e in std::fs::read_dir(&f.data).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dir.join(e.file_name())).unwrap();
        }
        let shard = rng.pick(&shard_names).clone();
        let path = dir.join(&shard);
        let mut st = read_st(&path);
        let ep_tensors: Vec<String> = st.tensors.iter().map(|(n, _)| n.clone()).collect();
        let first: usize = st.meta["first_episode"].parse().unwrap();
        let mut check_payload = false;
        let what = match i % 7 {
            0 => {
                let mut b = std::fs::read(&path).unwrap();
                b.truncate(rng.below(b.len()));
                std::fs::write(&path, b).unwrap();
                "truncated".to_string()
            }
            1 => {
                let mut b = std::fs::read(&path).unwrap();
                let h = header_range(&b);
                let at = h.start + rng.below(h.len());
                b[at] = control_char(rng);
                std::fs::write(&path, b).unwrap();
                format!("header byte {at}")
            }
            2 => {
                let key = *rng.pick(&["first_episode", "episode_count", "format_version", "spec"]);
                let v = match key {
                    "spec" => {
                        let mut sp: Value = serde_json::from_str(&st.meta["spec"]).unwrap();
                        sp["action_dim"] = json!(1_000_000_000_000u64);
                        sp.to_string()
                    }
                    _ => rng
                        .pick(&["9", "x", "-1", "18446744073709551615"])
                        .to_string(),
                };
                st.meta.insert(key.into(), v);
                write_st(&path, &st);
                format!("metadata {key}")
            }
            3 => {
                let key = format!("ep{first}.meta");
                st.meta.insert(
                    key.clone(),
                    rng.pick(&["[]", "{", "7", "{\"x\":1}"]).to_string(),
                );
                write_st(&path, &st);
                format!("metadata {key}")
            }
            4 => {
                let victim = rng.pick(&ep_tensors).clone();
                match rng.below(3) {
                    0 => st.tensors.retain(|(n, _)| *n != victim),
                    1 => st.tensors.push((
                        format!("ep{}.proprio", first + 100),
                        Data::F(Tensor::zeros(&[1, 1])),
                    )),
                    _ => {
                        let (_, d) = st.tensors.iter_mut().find(|(n, _)| *n == victim).unwrap();
                        *d = match d {
                            Data::F(t) => Data::F(t.clone().reshape(&[t.numel(), 1, 1])),
                            Data::U(t) => Data::U(TensorU8::from_vec(
                                vec![0; t.numel() + 1],
                                &[t.numel() + 1],
                            )),
                        };
                    }
                }
                write_st(&path, &st);
                format!("tensor {victim}")
            }
            5 => {
                let name = format!("ep{first}.clean");
                if let Some((_, Data::U(t))) = st.tensors.iter_mut().find(|(n, _)| *n == name) {
                    let k = rng.below(t.numel());
                    t.data_mut()[k] = 2 + rng.below(250) as u8;
                }
                write_st(&path, &st);
                format!("clean flag in {name}")
            }
            _ => {
                let fields = ["proprio", "action", "extero"];
                let ep = first + rng.below(2);
                let name = format!("ep{ep}.{}", rng.pick(&fields));
                let t = st.f32_mut(&name);
                let k = rng.below(t.numel());
                t.data_mut()[k] = *rng.pick(&[f32::NAN, f32::INFINITY, f32::NEG_INFINITY]);
                write_st(&path, &st);
                check_payload = true;
                format!("non-finite {name}[{k}]")
            }
        };
        assert_rejects(
            &format!("shard case {i} ({shard}: {what})"),
            || {
                let ds = Dataset::open(&dir)?;
                if check_payload {
                    ds.check_all_finite()?;
                }
                Ok::<_, crosta_models::ModelError>(())
            },
            &[&shard],
        );
        let _ = std::fs::remove_dir_all(&dir);
        counts.add("dataset shard");
    }
}

/// TOML model configs (`--config file.toml`): hostile sizes, combinations over the
/// parameter budget, wrong types, unknown keys, garbage. Parsing plus building must fail.
fn fuzz_toml(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let spec = crosta_core::EnvSpec::paper_state("fuzz");
    let fields: [(&str, &[&str]); 10] = [
        (
            "d_model",
            &[
                "0",
                "1099511627776",
                "1000000000",
                "4097",
                "-1",
                "1.5",
                "\"x\"",
                "100",
            ],
        ),
        ("n_layers", &["0", "100000000", "65", "-2", "true"]),
        ("n_heads", &["0", "257", "3", "7", "-1"]),
        ("history", &["4097", "1000000", "-1", "2.5", "\"k\""]),
        ("ffn_mult", &["0", "17", "1000000", "-4"]),
        ("n_extero_tokens", &["0", "10000000", "257", "1e3"]),
        ("cnn_channels", &["0", "1025", "99999999999"]),
        ("rnn_hidden", &["0", "8193", "1000000000"]),
        ("tcn_kernel", &["0", "1", "65", "1000000"]),
        ("temporal_layers", &["0", "17", "100000000"]),
    ];
    for i in 0..n {
        let arch = *rng.pick(&Arch::ALL);
        let (text, needles): (String, Vec<&str>) = match i % 5 {
            0..=2 => {
                let (f, vals) = rng.pick(&fields);
                let v = rng.pick(vals);
                // n_heads that do not divide the preset's d_model; others invalid anyway.
                let mut t = format!(
                    "preset = \"{}\"\n{f} = {v}\n",
                    rng.pick(&["small", "paper"])
                );
                if *f == "n_heads" && (*v == "3" || *v == "7") {
                    t.push_str("d_model = 128\n");
                }
                if *f == "d_model" && *v == "100" {
                    t.push_str("n_heads = 8\n");
                }
                (t, vec![f])
            }
            3 => {
                let (d, l, extra) = *rng.pick(&[
                    (4096, 64, ""),
                    (4096, 16, "ffn_mult = 16\n"),
                    (2048, 64, "ffn_mult = 16\n"),
                    (4096, 8, "history = 4096\nn_extero_tokens = 256\n"),
                    (1024, 4, "history = 4096\nn_extero_tokens = 256\n"),
                ]);
                let t = format!(
                    "d_model = {d}\nn_layers = {l}\nn_heads = 8\nrnn_hidden = 8192\ntemporal_layers = 16\ntcn_kernel = 64\n{extra}"
                );
                // nohist refuses the history before sizes are added up.
                (t, vec!["parameter count", "history"])
            }
            _ => {
                let k = rng.below(4);
                let t = match k {
                    0 => "dmodel = 64\n".to_string(),
                    1 => "preset = \"huge\"\n".to_string(),
                    2 => {
                        let mut b = TINY_TOML.as_bytes().to_vec();
                        let at = rng.below(b.len());
                        b[at] = control_char(rng);
                        String::from_utf8_lossy(&b).into_owned()
                    }
                    _ => "d_model = [1, 2]\n[n_layers]\n".to_string(),
                };
                (t, vec!["fuzz.toml"])
            }
        };
        assert_rejects(
            &format!("toml case {i} ({arch:?}: {text:?})"),
            || {
                let c = ModelConfig::from_toml_str(&text, "fuzz.toml", arch)?;
                build_policy(&c, &spec, 0).map(|_| ())
            },
            &needles,
        );
        counts.add("TOML model config");
    }
}

/// `--train-config` JSON: hostile sizes, out-of-range values, arrays, unknown fields.
fn fuzz_train_config(rng: &mut Rng, counts: &mut Counts, n: usize) {
    let cases: &[(&str, &str)] = &[
        ("batch", r#"{"batch": 1000000000}"#),
        ("batch", r#"{"batch": 0}"#),
        ("batch", r#"{"batch": 9223372036854775807}"#),
        ("window_len", r#"{"window_len": 1000000000}"#),
        ("batch", r#"{"batch": 4096, "window_len": 4096}"#),
        ("threads", r#"{"threads": 1000000}"#),
        ("steps", r#"{"steps": 0}"#),
        ("steps", r#"{"steps": 1000000000000}"#),
        ("lr", r#"{"lr": -1}"#),
        ("lr", r#"{"lr": 0}"#),
        ("mask_prob", r#"{"mask_prob": 2}"#),
        ("clip", r#"{"clip": -1}"#),
        ("weight_decay", r#"{"weight_decay": -0.5}"#),
        ("array", r#"[10, 16]"#),
        ("array", r#"[1000000000, 1000000000, 0.1]"#),
        ("string", r#""batch""#),
        ("bacth", r#"{"bacth": 4}"#),
        ("EOF", r#"{"batch": 4"#),
        ("warmup", r#"{"warmup": 1000000000000}"#),
    ];
    for i in 0..n {
        let (needle, text) = rng.pick(cases);
        assert_rejects(
            &format!("train config case {i} ({text})"),
            || crosta_models::train::TrainConfig::from_json(text, "fuzz.json"),
            &[needle],
        );
        counts.add("train config JSON");
    }
}

#[test]
fn hostile_inputs_in_process_fuzz() {
    limit_this_process();
    let f = fixture();
    let ds = Dataset::open(&f.data).unwrap();
    let mut rng = Rng::new(1);
    let mut counts = Counts::default();
    let t0 = Instant::now();
    fuzz_checkpoint_bytes(&mut rng, &mut counts, 240);
    fuzz_checkpoint_meta(&mut rng, &mut counts, 300);
    fuzz_resume_state(&mut rng, &mut counts, 250, &ds);
    fuzz_manifests(&mut rng, &mut counts, 160);
    fuzz_shards(&mut rng, &mut counts, 140);
    fuzz_toml(&mut rng, &mut counts, 250);
    fuzz_train_config(&mut rng, &mut counts, 60);
    for (k, n) in &counts.0 {
        eprintln!("hostile in-process: {n:>5} cases  {k}");
    }
    eprintln!(
        "hostile in-process: {} cases in {:.1} s",
        counts.total(),
        t0.elapsed().as_secs_f64()
    );
    assert!(counts.total() >= 1000, "only {} cases", counts.total());
}

// ---------------------------------------------------------------------------------------
// The `crosta` binary under a memory limit: the issue's cases and flags.

/// A checkpoint (from the fixture's best.safetensors) with `config` / `env_spec` fields set.
fn hostile_checkpoint(dir: &Path, name: &str, key: &str, field: &str, v: Value) -> PathBuf {
    let mut st = read_st(&fixture().run.join("best.safetensors"));
    st.set_json(key, field, v);
    let p = dir.join(name);
    write_st(&p, &st);
    p
}

/// One edit of a checkpoint's contents.
type Mutation = Box<dyn FnOnce(&mut St)>;

/// A run directory whose last.safetensors has one optimizer / trainer mutation applied.
fn hostile_run(name: &str, mutate: impl FnOnce(&mut St)) -> PathBuf {
    let run = fresh_dir(name);
    copy_dir(&fixture().run, &run);
    let mut st = read_st(&run.join("last.safetensors"));
    mutate(&mut st);
    write_st(&run.join("last.safetensors"), &st);
    run
}

#[test]
fn hostile_inputs_cli() {
    let f = fixture();
    let dir = fresh_dir("cli");
    let mut cases = 0usize;
    let mut check = |case: &str, args: &[&str], needles: &[&str]| {
        assert_cli_rejects(case, &crosta(args), needles);
        cases += 1;
    };
    // 1. Sizes from checkpoint metadata, before anything is allocated (`eval` builds the model).
    for (field, v) in [
        ("action_dim", json!(1_000_000_000_000u64)),
        ("proprio_dim", json!(1u64 << 40)),
    ] {
        let p = hostile_checkpoint(&dir, &format!("{field}.safetensors"), "env_spec", field, v);
        check(
            field,
            &["eval", "--ckpt", s(&p), "--episodes", "1"],
            &[field],
        );
    }
    for (field, v) in [
        ("d_model", json!(1u64 << 40)),
        ("d_model", json!(1_000_000_000u64)),
        ("n_layers", json!(100_000_000u64)),
        ("n_extero_tokens", json!(10_000_000u64)),
        ("d_model", json!(4096)),
        ("n_layers", json!(64)),
        ("history", json!(4096)),
    ] {
        let p = hostile_checkpoint(
            &dir,
            &format!("{field}-{v}.safetensors"),
            "config",
            field,
            v,
        );
        let case = format!("eval --ckpt with config.{field}");
        check(
            &case,
            &["eval", "--ckpt", s(&p), "--episodes", "1"],
            &[field, "'config'"],
        );
    }
    // … from a TOML --config (inspect builds every architecture).
    for (i, body) in [
        "d_model = 1000000000\n",
        "d_model = 1099511627776\n",
        "n_layers = 100000000\n",
        "n_extero_tokens = 10000000\n",
        "d_model = 4096\nn_layers = 64\n",
        "history = 4096\nn_extero_tokens = 256\nd_model = 1024\n",
    ]
    .iter()
    .enumerate()
    {
        let p = dir.join(format!("big{i}.toml"));
        std::fs::write(&p, body).unwrap();
        let field = body.split(' ').next().unwrap();
        check(
            &format!("inspect --config {body:?}"),
            &["inspect", "--config", s(&p)],
            &[field, "parameter count"],
        );
    }
    // … from flags.
    let data = s(&f.data);
    let out = dir.join("never");
    let o = s(&out);
    for (flag, v) in [
        ("--batch", "1000000000"),
        ("--batch", "0"),
        ("--window-len", "1000000000"),
        ("--threads", "0"),
        ("--threads", "1000000"),
        ("--steps", "0"),
        ("--steps", "1000000000000"),
        ("--lr", "NaN"),
        ("--lr", "-1"),
        ("--mask-prob", "2"),
        ("--mask-prob", "NaN"),
        ("--clip", "-1"),
        ("--batch", "99999999999999999999999"),
        ("--steps", "-3"),
    ] {
        let name = flag.trim_start_matches("--").replace('-', "_");
        let arg = format!("{flag}={v}");
        check(
            &format!("train {arg}"),
            &["train", "--data", data, "--out", o, "--quiet", &arg],
            &[&name, flag],
        );
        assert!(
            !out.join("metrics.jsonl").exists(),
            "train {flag} {v} left a run behind"
        );
    }
    // --train-config: a JSON array (read by position before), hostile sizes.
    for (i, body) in [
        "[10, 1000000000]",
        "{\"batch\": 1000000000}",
        "{\"window_len\": 100000, \"batch\": 1000}",
        "\"batch\"",
    ]
    .iter()
    .enumerate()
    {
        let p = dir.join(format!("tc{i}.json"));
        std::fs::write(&p, body).unwrap();
        check(
            &format!("--train-config {body}"),
            &["train", "--data", data, "--out", o, "--train-config", s(&p)],
            &["array", "batch", "window_len", "string"],
        );
    }
    for (flag, v) in [
        ("--num-envs", "0"),
        ("--num-envs", "1000000000"),
        ("--episodes", "1000000000000"),
        ("--max-steps", "1000000000000"),
        ("--history", "1000000000"),
        ("--schedule", "greedy"),
    ] {
        let ckpt = f.run.join("best.safetensors");
        check(
            &format!("eval {flag} {v}"),
            &["eval", "--ckpt", s(&ckpt), flag, v],
            &[flag],
        );
    }
    for (flag, v) in [
        ("--threads", "0"),
        ("--episodes", "1000000000000"),
        ("--image-size", "1000000"),
        ("--episodes-per-shard", "1000000000000"),
    ] {
        check(
            &format!("collect {flag} {v}"),
            &[
                "collect",
                "--episodes",
                "2",
                "--out",
                s(&dir.join("c")),
                flag,
                v,
            ],
            &[flag],
        );
    }
    // collect --resume with another --episodes-per-shard than the dataset's.
    let copy = fresh_dir("collect-resume");
    copy_dir(&f.data, &copy);
    let before = std::fs::read(copy.join("manifest.json")).unwrap();
    check(
        "collect --resume --episodes-per-shard 3",
        &[
            "collect",
            "--resume",
            "--episodes",
            "6",
            "--episodes-per-shard",
            "3",
            "--threads",
            "1",
            "--out",
            s(&copy),
        ],
        &["--episodes-per-shard"],
    );
    assert_eq!(std::fs::read(copy.join("manifest.json")).unwrap(), before);

    // Corrupt checkpoint bytes through `eval` and `train --resume` (seeded).
    let mut rng = Rng::new(2);
    let orig = std::fs::read(f.run.join("last.safetensors")).unwrap();
    for i in 0..12 {
        let mut b = orig.clone();
        let h = header_range(&b);
        match i % 3 {
            0 => b.truncate(rng.below(orig.len())),
            1 => b[..8]
                .copy_from_slice(&(h.len() as u64 + 1 + rng.below(1 << 20) as u64).to_le_bytes()),
            _ => b[h.start + rng.below(h.len())] = control_char(&mut rng),
        }
        if i < 6 {
            let p = dir.join(format!("bytes{i}.safetensors"));
            std::fs::write(&p, &b).unwrap();
            let name = format!("bytes{i}.safetensors");
            check(
                &format!("eval corrupt bytes {i}"),
                &["eval", "--ckpt", s(&p)],
                &[&name],
            );
        } else {
            let run = fresh_dir("bytes-run");
            copy_dir(&f.run, &run);
            std::fs::write(run.join("last.safetensors"), &b).unwrap();
            check(
                &format!("train --resume corrupt bytes {i}"),
                &[
                    "train",
                    "--resume",
                    "--data",
                    data,
                    "--out",
                    s(&run),
                    "--quiet",
                ],
                &["last.safetensors"],
            );
            assert_eq!(std::fs::read(run.join("last.safetensors")).unwrap(), b);
        }
    }
    // 1. A self-consistent manifest with 2^62 episodes; 100k shard entries.
    for (i, (count, shards)) in [(1u64 << 62, 2usize), (100_000, 100_000)]
        .iter()
        .enumerate()
    {
        let d = fresh_dir("big-manifest");
        let mut m: Value =
            serde_json::from_str(&std::fs::read_to_string(f.data.join("manifest.json")).unwrap())
                .unwrap();
        let list: Vec<Value> = (0..*shards)
            .map(|k| {
                let n = if *shards == 2 { count / 2 } else { 1 };
                json!({"file": format!("s{k}.safetensors"), "first_episode": k as u64 * n, "episode_count": n, "step_count": n})
            })
            .collect();
        m["shards"] = json!(list);
        m["episode_count"] = json!(count);
        m["step_count"] = json!(count);
        std::fs::write(d.join("manifest.json"), m.to_string()).unwrap();
        check(
            &format!("dataset stats big manifest {i}"),
            &["dataset", "stats", s(&d)],
            &["episode", "shard"],
        );
        check(
            &format!("train on big manifest {i}"),
            &["train", "--data", s(&d), "--out", o, "--quiet"],
            &["episode", "shard"],
        );
    }

    // 2. Corrupt optimizer state: train --resume fails, last.safetensors stays as it was.
    let psq = read_st(&f.run.join("last.safetensors")).names_with("optim.exp_avg_sq.")[0].clone();
    let mutations: Vec<(&str, Mutation)> = vec![
        (
            "exp_avg_sq",
            Box::new(move |st: &mut St| {
                let t = st.f32_mut(&psq);
                t.data_mut()[0] = -(t.data()[0].abs() + 1.0);
            }),
        ),
        (
            "param_steps",
            Box::new(|st: &mut St| {
                let mut m: Value = serde_json::from_str(&st.meta["optim.param_steps"]).unwrap();
                for (_, v) in m.as_object_mut().unwrap() {
                    *v = json!(u64::MAX);
                }
                st.meta.insert("optim.param_steps".into(), m.to_string());
            }),
        ),
        (
            "optim.beta1",
            Box::new(|st: &mut St| {
                st.meta.insert("optim.beta1".into(), "1.5".into());
            }),
        ),
        (
            "optim.eps",
            Box::new(|st: &mut St| {
                st.meta.insert("optim.eps".into(), "-1".into());
            }),
        ),
        (
            "batch",
            Box::new(|st: &mut St| st.set_json("train.config", "batch", json!(1_000_000_000u64))),
        ),
    ];
    for (needle, m) in mutations {
        let run = hostile_run("bad-optim", m);
        let before = std::fs::read(run.join("last.safetensors")).unwrap();
        check(
            &format!("train --resume with corrupt {needle}"),
            &[
                "train",
                "--resume",
                "--data",
                data,
                "--out",
                s(&run),
                "--steps",
                "12",
                "--quiet",
            ],
            &[needle],
        );
        assert_eq!(
            std::fs::read(run.join("last.safetensors")).unwrap(),
            before,
            "{needle}: checkpoint changed"
        );
    }

    // 4. NaN in a dataset: `dataset stats` and `train` name the shard and the dataset.
    let nan = fresh_dir("nan-data");
    copy_dir(&f.data, &nan);
    let shard = nan.join("shard-00000.safetensors");
    let mut st = read_st(&shard);
    st.f32_mut("ep1.action").data_mut()[3] = f32::NAN;
    write_st(&shard, &st);
    check(
        "dataset stats with NaN",
        &["dataset", "stats", s(&nan)],
        &["shard-00000.safetensors"],
    );
    check(
        "train with NaN data",
        &[
            "train",
            "--data",
            s(&nan),
            "--out",
            s(&dir.join("nan-run")),
            "--quiet",
        ],
        &[s(&nan)],
    );
    // OS errors once: the cause appears a single time.
    let missing = dir.join("absent.safetensors");
    let out = crosta(&["eval", "--ckpt", s(&missing)]);
    assert_cli_rejects("missing checkpoint", &out, &["absent.safetensors"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.matches("No such file").count(), 1, "{err}");
    cases += 1;
    // train --out into a directory that holds a metrics.jsonl but no run: refused, untouched.
    let other = fresh_dir("not-a-run");
    std::fs::write(other.join("metrics.jsonl"), "{\"mine\": 1}\n").unwrap();
    assert_cli_rejects(
        "train --out non-run dir",
        &crosta(&[
            "train",
            "--data",
            data,
            "--out",
            s(&other),
            "--config",
            s(&f.toml),
            "--steps",
            "2",
            "--quiet",
        ]),
        &["metrics.jsonl"],
    );
    assert_eq!(
        std::fs::read_to_string(other.join("metrics.jsonl")).unwrap(),
        "{\"mine\": 1}\n"
    );
    cases += 1;
    // --json on a full disk (a file-size limit): fails, and no 0-byte or partial report.
    let report = dir.join("report.json");
    std::fs::write(&report, "old").unwrap();
    let out = crosta_cmd(
        &[
            "inspect",
            "--config",
            "small",
            "--arch",
            "sta",
            "--json",
            s(&report),
        ],
        Some(64),
    )
    .output()
    .unwrap();
    assert_cli_rejects("inspect --json on a full disk", &out, &["--json"]);
    assert_eq!(std::fs::read_to_string(&report).unwrap(), "old");
    cases += 1;
    let leftovers: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp-"))
        .collect();
    assert!(leftovers.is_empty(), "temporary files left: {leftovers:?}");
    eprintln!(
        "hostile CLI: {cases} cases (subprocesses under a {} GiB address-space limit)",
        CLI_MEM_LIMIT >> 30
    );
    assert!(cases >= 60, "{cases}");
}

// ---------------------------------------------------------------------------------------
// SIGKILL at several points: training, a resume's metrics cut, collection.

fn spawn(args: &[String]) -> Child {
    crosta_cmd(&strs(args), None)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Polls `cond` every millisecond (up to 60 s); then SIGKILLs `child`. Returns whether
/// the condition was met before the child exited by itself.
fn kill_when(child: &mut Child, cond: impl Fn() -> bool) -> bool {
    let t0 = Instant::now();
    let met = loop {
        if cond() {
            break true;
        }
        if child.try_wait().unwrap().is_some() || t0.elapsed() > Duration::from_secs(60) {
            break false;
        }
        std::thread::sleep(Duration::from_millis(1));
    };
    let _ = child.kill();
    let _ = child.wait();
    met
}

fn metrics_lines(run: &Path) -> usize {
    std::fs::read(run.join("metrics.jsonl"))
        .map(|b| b.iter().filter(|&&c| c == b'\n').count())
        .unwrap_or(0)
}

/// A record without its wall-clock field (the only thing a resume may change).
fn without_time(line: &str) -> Value {
    let mut v: Value = serde_json::from_str(line).unwrap();
    v.as_object_mut().unwrap().remove("elapsed_s");
    v
}

/// The tensors of a checkpoint (bitwise, as bytes), without its metadata.
fn tensor_bytes(p: &Path) -> Vec<(String, Vec<u8>)> {
    read_st(p)
        .tensors
        .into_iter()
        .map(|(n, d)| {
            let b = match d {
                Data::F(t) => t.data().iter().flat_map(|x| x.to_le_bytes()).collect(),
                Data::U(t) => t.data().to_vec(),
            };
            (n, b)
        })
        .collect()
}

fn ckpt_step(p: &Path) -> usize {
    SafeFile::open(p).unwrap().metadata()["step"]
        .parse()
        .unwrap()
}

/// After a kill: the checkpoint opens and loads, metrics.jsonl holds complete records.
fn check_after_kill(case: &str, run: &Path) -> (usize, Vec<u8>) {
    let last = run.join("last.safetensors");
    crosta_models::load_policy(&last).unwrap_or_else(|e| panic!("{case}: {e}"));
    let step = ckpt_step(&last);
    let bytes = std::fs::read(run.join("metrics.jsonl")).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    let complete: Vec<&str> = text
        .split_inclusive('\n')
        .filter(|l| l.ends_with('\n'))
        .collect();
    assert!(
        complete.len() >= step,
        "{case}: {} records for checkpoint step {step}",
        complete.len()
    );
    (step, bytes)
}

/// Compares a resumed run with the straight one: bitwise tensors, equal records (but
/// elapsed_s), and the records up to the kill's checkpoint byte-identical to before.
fn compare_runs(case: &str, straight: &Path, resumed: &Path, step: usize, before: &[u8]) {
    for ck in ["last.safetensors", "best.safetensors"] {
        assert!(
            tensor_bytes(&straight.join(ck)) == tensor_bytes(&resumed.join(ck)),
            "{case}: {ck} differs from the straight run"
        );
    }
    let a = std::fs::read_to_string(straight.join("metrics.jsonl")).unwrap();
    let b = std::fs::read_to_string(resumed.join("metrics.jsonl")).unwrap();
    let (la, lb): (Vec<&str>, Vec<&str>) = (a.lines().collect(), b.lines().collect());
    assert_eq!(la.len(), lb.len(), "{case}: record count");
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!(without_time(x), without_time(y), "{case}");
    }
    let kept: usize = before
        .split_inclusive(|&c| c == b'\n')
        .take(step)
        .map(|l| l.len())
        .sum();
    assert_eq!(
        &b.as_bytes()[..kept],
        &before[..kept],
        "{case}: old records were rewritten"
    );
}

#[test]
fn hostile_kill_training_and_resume() {
    let f = fixture();
    let steps = 240;
    let straight = fresh_dir("kill-straight");
    crosta_ok(&strs(&train_args(f, &straight, steps, 7)));
    let mut points = 0;
    for (k, lines) in [15usize, 90, 170].iter().enumerate() {
        let run = fresh_dir("kill-run");
        let mut child = spawn(&train_args(f, &run, steps, 7));
        let ckpt = run.join("last.safetensors");
        let met = kill_when(&mut child, || {
            metrics_lines(&run) >= *lines && ckpt.exists()
        });
        assert!(met, "kill point {k}: the run ended before {lines} records");
        let case = format!("training killed after ≥ {lines} records");
        let (step, before) = check_after_kill(&case, &run);
        std::fs::write(run.join("last.safetensors.tmp-999999-0"), b"left by a kill").unwrap();
        crosta_ok(&strs(&resume_args(f, &run, None)));
        assert!(
            !run.join("last.safetensors.tmp-999999-0").exists(),
            "{case}: temp file kept"
        );
        compare_runs(&case, &straight, &run, step, &before);
        points += 1;
    }
    // A resume killed while it cuts metrics.jsonl back: restore a checkpoint from step 7
    // with 240 records in the log, then kill resumes at delays spread over their start.
    let run = fresh_dir("kill-cut");
    crosta_ok(&strs(&train_args(f, &run, 7, 7)));
    let early = std::fs::read(run.join("last.safetensors")).unwrap();
    let resume = resume_args(f, &run, Some(steps));
    crosta_ok(&strs(&resume));
    let full = std::fs::read(run.join("metrics.jsonl")).unwrap();
    let first7: usize = full
        .split_inclusive(|&c| c == b'\n')
        .take(7)
        .map(|l| l.len())
        .sum();
    for delay_us in [0u64, 500, 1000, 2000, 3000, 5000, 8000, 12000, 20000] {
        std::fs::write(run.join("last.safetensors"), &early).unwrap();
        std::fs::write(run.join("metrics.jsonl"), &full).unwrap();
        let mut child = spawn(&resume);
        std::thread::sleep(Duration::from_micros(delay_us));
        let _ = child.kill();
        let _ = child.wait();
        let now = std::fs::read(run.join("metrics.jsonl")).unwrap();
        let case = format!("resume killed after {delay_us} µs");
        assert!(
            now.len() >= first7,
            "{case}: metrics.jsonl lost records ({} bytes)",
            now.len()
        );
        assert_eq!(
            &now[..first7],
            &full[..first7],
            "{case}: kept records changed"
        );
        let step = ckpt_step(&run.join("last.safetensors"));
        assert!(step >= 7, "{case}");
        points += 1;
    }
    std::fs::write(run.join("last.safetensors"), &early).unwrap();
    std::fs::write(run.join("metrics.jsonl"), &full).unwrap();
    crosta_ok(&strs(&resume));
    compare_runs("resume after killed cuts", &straight, &run, 7, &full);
    eprintln!("hostile kill: {points} training kill points");
}

#[test]
fn hostile_kill_collection_and_resume() {
    let root = fresh_dir("kill-collect");
    let args = |out: &Path, resume: bool| -> Vec<String> {
        let mut v: Vec<String> = [
            "collect",
            "--env",
            "planar-peg",
            "--episodes",
            "600",
            "--episodes-per-shard",
            "10",
            "--threads",
            "1",
            "--max-steps",
            "40",
            "--out",
            s(out),
        ]
        .iter()
        .map(|x| x.to_string())
        .collect();
        if resume {
            v.push("--resume".into());
        }
        v
    };
    let straight = root.join("straight");
    crosta_ok(&strs(&args(&straight, false)));
    let shards_listed = |d: &Path| -> usize {
        std::fs::read_to_string(d.join("manifest.json"))
            .ok()
            .and_then(|t| serde_json::from_str::<Value>(&t).ok())
            .map(|m| m["shards"].as_array().map(Vec::len).unwrap_or(0))
            .unwrap_or(0)
    };
    for (k, at) in [2usize, 20, 45].iter().enumerate() {
        let d = root.join(format!("killed{k}"));
        let mut child = spawn(&args(&d, false));
        let met = kill_when(&mut child, || shards_listed(&d) >= *at);
        assert!(met, "collection ended before {at} shards");
        // Everything the manifest lists is complete and stays unchanged by the resume.
        let ds = Dataset::open(&d).unwrap_or_else(|e| panic!("after kill {k}: {e}"));
        let kept: Vec<(String, Vec<u8>)> = ds
            .manifest()
            .shards
            .iter()
            .map(|e| (e.file.clone(), std::fs::read(d.join(&e.file)).unwrap()))
            .collect();
        drop(ds);
        crosta_ok(&strs(&args(&d, true)));
        for (file, bytes) in &kept {
            assert_eq!(
                &std::fs::read(d.join(file)).unwrap(),
                bytes,
                "kill {k}: {file} changed"
            );
        }
        let a = Dataset::open(&straight).unwrap();
        let b = Dataset::open(&d).unwrap();
        assert_eq!(a.manifest().shards, b.manifest().shards, "kill {k}");
        for e in &a.manifest().shards {
            assert!(
                std::fs::read(straight.join(&e.file)).unwrap()
                    == std::fs::read(d.join(&e.file)).unwrap(),
                "kill {k}: {} differs from the straight collection",
                e.file
            );
        }
        let tmp = std::fs::read_dir(&d)
            .unwrap()
            .filter(|e| {
                e.as_ref()
                    .unwrap()
                    .file_name()
                    .to_string_lossy()
                    .contains(".tmp-")
            })
            .count();
        assert_eq!(tmp, 0, "kill {k}: temporary files left");
    }
}
