//! `crosta bench attention`: microbenchmark of the STA and cross-attention kernels (step and
//! train mode) side by side with PyTorch rows from `benches/torch_attention.py`; table + JSON.
//!
//! Kernels (impl "crosta"): sta-naive (step: `Recompute` cache, recomputes every block of the
//! window), sta-paper, sta-prefix, sta-unbounded (whole-episode window, lag clamp R = 15, warmed
//! for k+1 steps), xattn-kv (KV cache), xattn-full (step: recomputes all k+1 window positions,
//! as a cacheless multi-layer policy must). Train mode = sequence forward + backward over
//! T = min(k+1, t_cap) steps (t_cap 64, quick 16; recorded as "t"), batches 1 and 16 (quick: B=1, k=15).
//! Quick mode: step B=1 at k ∈ {1,15,255} and B=64 at k=15.
//! Step rows are one new step on a warm (full-window) cache. Ratios are to sta-prefix (crosta)
//! of the same (mode, batch, k).
//! sta-prefix rows (step and train) with k > 16 use the default lag clamp R = 16 (lags ≥ R share
//! E_R, docs/sta.md §6; column "R"); k ≤ 16 and every other kernel, torch included, are exact.

use crosta_core::attention::{
    sta_backward, sta_forward, window_attention_backward, window_attention_forward, History,
    KvCache, StaCache, StaInputs, StaStepConfig, StaStrategy,
};
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// Options of `crosta bench attention`.
#[derive(clap::Args, Debug, Clone)]
pub struct AttentionArgs {
    /// Short sweep (k ∈ {1,15,255}, train T ≤ 16); finishes in under a minute.
    #[arg(long)]
    pub quick: bool,
    /// Write the JSON records to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Skip the PyTorch rows even when torch is importable.
    #[arg(long)]
    pub no_torch: bool,
    /// History lengths to sweep (comma-separated; overrides the default sweep).
    #[arg(long, value_delimiter = ',')]
    pub ks: Vec<usize>,
    /// Batch sizes for step mode (comma-separated; default 1,64).
    #[arg(long, value_delimiter = ',')]
    pub batches: Vec<usize>,
}

/// One benchmark record (the JSON row format shared with the PyTorch script).
#[derive(Serialize, Debug, Clone)]
pub struct Row {
    /// Kernel name.
    pub kernel: String,
    /// "step" or "train".
    pub mode: String,
    /// Batch size B.
    pub batch: usize,
    /// History length k.
    pub k: usize,
    /// Decoder tokens M.
    pub m: usize,
    /// State tokens N.
    pub n: usize,
    /// Model width d.
    pub d: usize,
    /// Heads H.
    pub heads: usize,
    /// Median time in microseconds.
    pub median_us: f64,
    /// "crosta" or "torch".
    #[serde(rename = "impl")]
    pub imp: String,
    /// Sequence length (train mode).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub t: Option<usize>,
    /// median_us / median_us of the sta-prefix crosta row of the same (mode, batch, k).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratio: Option<f64>,
    /// Lag clamp R (lags ≥ R share E_R) when the kernel used one.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lag_clamp: Option<usize>,
    /// Where it ran (CPU model, crosta's kernel path).
    #[serde(flatten)]
    pub on: crate::experiment::machine::RunOn,
}

const D: usize = 512;
const H: usize = 8;
const M: usize = 8;
const N: usize = 16;
const DH: usize = D / H;
const UNBOUNDED_R: usize = 15;

use crosta_core::testing::rand;

/// Median of repeated timings of `f` (one warm-up, ≥ 3 reps, up to `budget_s` or `max_reps`).
fn time_us(mut f: impl FnMut(), budget_s: f64, max_reps: usize) -> f64 {
    f();
    let start = Instant::now();
    let mut v = Vec::new();
    while v.len() < 3 || (start.elapsed().as_secs_f64() < budget_s && v.len() < max_reps) {
        let t0 = Instant::now();
        f();
        v.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn row(kernel: &str, mode: &str, batch: usize, k: usize, us: f64, t: Option<usize>) -> Row {
    Row {
        on: crate::experiment::machine::RunOn::here(),
        kernel: kernel.into(),
        mode: mode.into(),
        batch,
        k,
        m: M,
        n: N,
        d: D,
        heads: H,
        median_us: us,
        imp: "crosta".into(),
        t,
        ratio: None,
        lag_clamp: None,
    }
}

fn step_rows(b: usize, k: usize, budget: f64, rows: &mut Vec<Row>) {
    let q = rand(&[b, H, M, DH], 1);
    let kk = rand(&[b, H, N, DH], 2);
    let s = rand(&[b, H, N, DH], 3);
    let v = rand(&[b, H, N, DH], 4);
    for (name, strategy) in [
        ("sta-naive", StaStrategy::Recompute),
        ("sta-paper", StaStrategy::Paper),
        ("sta-prefix", StaStrategy::Prefix),
        ("sta-unbounded", StaStrategy::Unbounded),
    ] {
        let hist = if strategy == StaStrategy::Unbounded {
            UNBOUNDED_R
        } else {
            k
        };
        let history = if strategy == StaStrategy::Prefix {
            History::with_default_lags(k)
        } else {
            History::exact(hist)
        };
        let clamp = history.lag_clamp();
        let cfg = StaStepConfig {
            batch: b,
            heads: H,
            m: M,
            n: N,
            dk: DH,
            ds: DH,
            dv: DH,
            history,
            strategy,
        };
        let e = rand(&[H, history.lag_rows(), N, DH], 5);
        let mut cache = StaCache::new(cfg, &e);
        for _ in 0..=k {
            cache.step(&q, &kk, &s, &v);
        }
        let mut out = vec![0.0f32; b * H * M * DH];
        let us = time_us(|| cache.step_into(&q, &kk, &s, &v, &mut out), budget, 2000);
        let mut r = row(name, "step", b, k, us, None);
        r.lag_clamp = clamp;
        rows.push(r);
    }
    let mut kv = KvCache::new(b, H, N, DH, DH, k);
    for _ in 0..=k {
        kv.step(&q, &kk, &v);
    }
    rows.push(row(
        "xattn-kv",
        "step",
        b,
        k,
        time_us(|| drop(kv.step(&q, &kk, &v)), budget, 2000),
        None,
    ));
    // Cacheless: all k+1 window positions recomputed (skipped where it would take > ~1 s).
    if b * (k + 1) * (k + 1) <= 64 * 16 * 16 {
        let w = k + 1;
        let (qw, kw, vw) = (
            rand(&[b, H, w, M, DH], 6),
            rand(&[b, H, w, N, DH], 7),
            rand(&[b, H, w, N, DH], 8),
        );
        let us = time_us(
            || drop(window_attention_forward(&qw, &kw, &vw, k)),
            budget,
            500,
        );
        rows.push(row("xattn-full", "step", b, k, us, None));
    }
}

fn train_rows(b: usize, k: usize, t: usize, budget: f64, rows: &mut Vec<Row>) {
    let q = rand(&[b, H, t, M, DH], 11);
    let kk = rand(&[b, H, t, N, DH], 12);
    let s = rand(&[b, H, t, N, DH], 13);
    let history = History::with_default_lags(k);
    let clamp = history.lag_clamp();
    let e = rand(&[H, history.lag_rows(), N, DH], 14);
    let v = rand(&[b, H, t, N, DH], 15);
    let w = rand(&[b, H, t, M, DH], 16);
    let x = StaInputs::new(&q, &kk, &s, &e, &v);
    let us = time_us(
        || {
            let (_, saved) = sta_forward(x, &history);
            drop(sta_backward(x, &history, &saved, &w));
        },
        budget,
        200,
    );
    let mut r = row("sta-prefix", "train", b, k, us, Some(t));
    r.lag_clamp = clamp;
    rows.push(r);
    let us = time_us(
        || {
            let (o, lse) = window_attention_forward(&q, &kk, &v, k);
            drop(window_attention_backward(&q, &kk, &v, k, &o, &lse, &w));
        },
        budget,
        200,
    );
    rows.push(row("xattn-full", "train", b, k, us, Some(t)));
}

fn python() -> PathBuf {
    if let Ok(v) = std::env::var("CROSTA_VENV") {
        return PathBuf::from(v).join("bin/python");
    }
    let venv = PathBuf::from("/root/.cache/crosta/maniskill-venv/bin/python");
    if venv.exists() {
        venv
    } else {
        PathBuf::from("python3")
    }
}

fn torch_script() -> Option<PathBuf> {
    let mut c: Vec<PathBuf> = Vec::new();
    if let Ok(p) = std::env::var("CROSTA_TORCH_SCRIPT") {
        c.push(p.into());
    }
    c.push("benches/torch_attention.py".into());
    c.push(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../benches/torch_attention.py"));
    c.into_iter().find(|p| p.exists())
}

fn join(v: &[(usize, usize)]) -> String {
    v.iter()
        .map(|(b, k)| format!("{b}:{k}"))
        .collect::<Vec<_>>()
        .join(",")
}

/// Runs the PyTorch script; returns its rows, or a one-line reason why there are none.
fn torch_rows(
    step: &[(usize, usize)],
    train: &[(usize, usize)],
    t_cap: usize,
    budget: f64,
    min_reps: usize,
) -> Result<Vec<Row>, String> {
    let script =
        torch_script().ok_or("benches/torch_attention.py not found (set CROSTA_TORCH_SCRIPT)")?;
    let out = std::process::Command::new(python())
        .arg(&script)
        .args(["--step-cases", &join(step), "--train-cases", &join(train)])
        .args(["--min-reps", &min_reps.to_string()])
        .args([
            "--t-cap",
            &t_cap.to_string(),
            "--budget",
            &budget.to_string(),
        ])
        .output()
        .map_err(|e| format!("cannot run {}: {e}", python().display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        return Err(format!(
            "torch script failed: {}",
            err.lines().last().unwrap_or("")
        ));
    }
    let mut rows = Vec::new();
    for line in String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter(|l| l.starts_with('{'))
    {
        let v: serde_json::Value =
            serde_json::from_str(line).map_err(|e| format!("bad torch row {line}: {e}"))?;
        let g = |f: &str| v[f].as_u64().unwrap_or(0) as usize;
        rows.push(Row {
            on: crate::experiment::machine::RunOn::here(),
            kernel: v["kernel"].as_str().unwrap_or("?").into(),
            mode: v["mode"].as_str().unwrap_or("?").into(),
            batch: g("batch"),
            k: g("k"),
            m: g("m"),
            n: g("n"),
            d: g("d"),
            heads: g("heads"),
            median_us: v["median_us"].as_f64().unwrap_or(f64::NAN),
            imp: "torch".into(),
            t: v["t"].as_u64().map(|x| x as usize),
            ratio: None,
            lag_clamp: None,
        });
    }
    Ok(rows)
}

fn find<'a>(rows: &'a [Row], kernel: &str, mode: &str, b: usize, k: usize) -> Option<&'a Row> {
    rows.iter()
        .find(|r| r.kernel == kernel && r.mode == mode && r.batch == b && r.k == k)
}

/// Runs the benchmark: prints the table and the floor checks, writes JSON when asked.
pub fn run(args: &AttentionArgs) -> anyhow::Result<()> {
    let full_ks = vec![1, 3, 7, 15, 31, 63, 127, 255];
    let custom = !args.ks.is_empty() || !args.batches.is_empty();
    let ks = if !args.ks.is_empty() {
        args.ks.clone()
    } else if args.quick {
        vec![1, 15, 255]
    } else {
        full_ks
    };
    let batches = if !args.batches.is_empty() {
        args.batches.clone()
    } else if args.quick {
        vec![1]
    } else {
        vec![1, 64]
    };
    let train_b = if args.quick { vec![1] } else { vec![1, 16] };
    let cross = |bs: &[usize], ks: &[usize]| -> Vec<(usize, usize)> {
        bs.iter()
            .flat_map(|&b| ks.iter().map(move |&k| (b, k)))
            .collect()
    };
    let mut step_cases = cross(&batches, &ks);
    let mut train_cases = cross(&train_b, &ks);
    if args.quick && !custom {
        // Quick: B = 1 over k ∈ {1, 15, 255}, plus B = 64 at k = 15; train T ≤ 16 at k = 15.
        step_cases.push((64, 15));
        train_cases = vec![(1, 15)];
    }
    let t_cap = if args.quick { 16 } else { 64 };
    let budget = if args.quick { 0.05 } else { 0.4 };
    let mut rows = Vec::new();
    for &(b, k) in &step_cases {
        eprintln!("step B={b} k={k}");
        step_rows(b, k, budget, &mut rows);
    }
    for &(b, k) in &train_cases {
        eprintln!("train B={b} k={k}");
        train_rows(b, k, (k + 1).min(t_cap), budget, &mut rows);
    }
    if !args.no_torch {
        eprintln!("torch rows ({})", python().display());
        match torch_rows(
            &step_cases,
            &train_cases,
            t_cap,
            budget,
            if args.quick { 2 } else { 3 },
        ) {
            Ok(r) => rows.extend(r),
            Err(e) => eprintln!("no PyTorch rows: {e}"),
        }
    }
    let refs: Vec<Option<f64>> = rows
        .iter()
        .map(|r| find(&rows, "sta-prefix", &r.mode, r.batch, r.k).map(|x| x.median_us))
        .collect();
    for (r, rf) in rows.iter_mut().zip(refs) {
        r.ratio = rf.map(|x| r.median_us / x);
    }
    println!(
        "{:<14} {:<5} {:>4} {:>4} {:>4} {:>3} {:>3} {:>4} {:>2} {:>3} {:<6} {:>12} {:>9}",
        "kernel", "mode", "B", "k", "T", "M", "N", "d", "H", "R", "impl", "median_us", "×prefix"
    );
    for r in &rows {
        println!(
            "{:<14} {:<5} {:>4} {:>4} {:>4} {:>3} {:>3} {:>4} {:>2} {:>3} {:<6} {:>12.1} {:>9.2}",
            r.kernel,
            r.mode,
            r.batch,
            r.k,
            r.t.map_or("-".into(), |t| t.to_string()),
            r.m,
            r.n,
            r.d,
            r.heads,
            r.lag_clamp.map_or("-".into(), |x| x.to_string()),
            r.imp,
            r.median_us,
            r.ratio.unwrap_or(f64::NAN)
        );
    }
    // Floors from the issue, and the STA-vs-cross-attention cost ratio across k.
    let mut floors = Vec::new();
    let mut check = |name: String, value: Option<f64>, ok: fn(f64) -> bool| {
        if let Some(v) = value {
            println!(
                "{name}: {v:.2} {}",
                if ok(v) { "(ok)" } else { "(BELOW FLOOR)" }
            );
            floors.push(serde_json::json!({"check": name, "value": v, "ok": ok(v)}));
        }
    };
    let mut bs: Vec<usize> = step_cases.iter().map(|c| c.0).collect();
    bs.dedup();
    for &b in &bs {
        let ratio = |a: Option<&Row>, c: Option<&Row>| Some(a?.median_us / c?.median_us);
        check(
            format!("sta-prefix step B={b}: time(k=255)/time(k=15) ≤ 1.25"),
            ratio(
                find(&rows, "sta-prefix", "step", b, 255),
                find(&rows, "sta-prefix", "step", b, 15),
            ),
            |v| v <= 1.25,
        );
        check(
            format!("sta-unbounded step B={b}: time(k=255)/time(k=15) ≤ 1.25"),
            ratio(
                find(&rows, "sta-unbounded", "step", b, 255),
                find(&rows, "sta-unbounded", "step", b, 15),
            ),
            |v| v <= 1.25,
        );
    }
    let r = |a: Option<&Row>, c: Option<&Row>| Some(a?.median_us / c?.median_us);
    check(
        "torch sta-einsum / sta-prefix, step B=1 k=15 ≥ 10".into(),
        r(
            find(&rows, "sta-einsum", "step", 1, 15),
            find(&rows, "sta-prefix", "step", 1, 15),
        ),
        |v| v >= 10.0,
    );
    check(
        "torch xattn-sdpa / xattn-kv, step B=1 k=15 ≥ 1".into(),
        r(
            find(&rows, "xattn-sdpa", "step", 1, 15),
            find(&rows, "xattn-kv", "step", 1, 15),
        ),
        |v| v >= 1.0,
    );
    for &b in &train_b {
        for &k in &ks {
            check(
                format!("torch sta-einsum / sta-prefix, train B={b} k={k} ≥ 2"),
                r(
                    find(&rows, "sta-einsum", "train", b, k),
                    find(&rows, "sta-prefix", "train", b, k),
                ),
                |v| v >= 2.0,
            );
        }
    }
    println!("STA / cross-attention cost ratio across k (sta-prefix k > 16: lag clamp R = 16):");
    for &k in &ks {
        for &b in &batches {
            if let Some(v) = r(
                find(&rows, "sta-prefix", "step", b, k),
                find(&rows, "xattn-kv", "step", b, k),
            ) {
                println!("  step  B={b:<3} k={k:<4} sta-prefix/xattn-kv = {v:.2}");
            }
        }
        for &b in &train_b {
            if let Some(v) = r(
                find(&rows, "sta-prefix", "train", b, k),
                find(&rows, "xattn-full", "train", b, k),
            ) {
                println!("  train B={b:<3} k={k:<4} sta-prefix/xattn-full = {v:.2}");
            }
        }
    }
    // The clamped STA step side by side across k (e.g. `--ks 15,31,63`): flat in k once the
    // clamp is on (k > 16), as the lag sum is then a sliding sum (docs/sta.md §6).
    println!("sta-prefix step median across k (k > 16: lag clamp R = 16):");
    for &b in &batches {
        let cells: Vec<String> = ks
            .iter()
            .filter_map(|&k| find(&rows, "sta-prefix", "step", b, k))
            .map(|r| {
                let clamp = r.lag_clamp.map_or("exact".into(), |x| format!("R {x}"));
                format!("k={} ({clamp}) {:.1} µs", r.k, r.median_us)
            })
            .collect();
        if !cells.is_empty() {
            println!("  B={b:<3} {}", cells.join(" | "));
        }
    }
    if let Some(path) = &args.json {
        let doc = serde_json::json!({ "rows": rows, "floors": floors, "t_cap": t_cap, "unbounded_r": UNBOUNDED_R });
        let text = serde_json::to_string_pretty(&doc)?;
        crosta_core::io::atomic_file::write_atomic(path, text.as_bytes())
            .map_err(|e| anyhow::anyhow!("cannot write --json {}: {e}", path.display()))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
