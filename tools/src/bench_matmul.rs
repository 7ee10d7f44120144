//! `crosta bench matmul`: f32 GEMM GFLOP/s on the policy's shapes, crosta vs PyTorch.
//! Each thread count runs in a fresh child process (`RAYON_NUM_THREADS=t`), torch via a script.

use anyhow::{bail, Context, Result};
use crosta_benches::{gflops, rand_vec, time_per_call, MATMUL_SHAPES};
use crosta_core::ops::matmul::{gemm_slices_with, Backend};
use crosta_core::ops::packed::PackedMatrix;
use crosta_core::Tensor;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

/// Options of `crosta bench matmul`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Write all rows (crosta and torch) as a JSON array to FILE.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    /// Shorter timing budget per row (noisier).
    #[arg(long)]
    quick: bool,
    /// Thread counts to measure, comma-separated.
    #[arg(long, default_value = "1,2", value_delimiter = ',')]
    threads: Vec<usize>,
    /// Virtualenv holding PyTorch (else $CROSTA_VENV, else ~/.cache/crosta/maniskill-venv).
    #[arg(long, value_name = "DIR")]
    venv: Option<PathBuf>,
    /// The PyTorch timing script (default: benches/torch_matmul.py of this checkout).
    #[arg(long, value_name = "FILE")]
    script: Option<PathBuf>,
    /// Repeat the whole sweep N times (crosta and torch back to back per thread count) and
    /// report medians.
    #[arg(long, default_value_t = 1, value_name = "N")]
    repeat: usize,
    /// Skip the PyTorch side.
    #[arg(long)]
    no_torch: bool,
    /// Also time each backend (faer, gemm, kernel) explicitly.
    #[arg(long)]
    all_backends: bool,
    /// Internal: measure in this process with the global pool and print JSON rows.
    #[arg(long, hide = true)]
    child: bool,
}

/// One measurement.
#[derive(Serialize, Deserialize, Clone, Debug)]
struct Row {
    m: usize,
    k: usize,
    n: usize,
    #[serde(rename = "impl")]
    imp: String,
    threads: usize,
    variant: String,
    gflops: f64,
    /// Where it ran (CPU model, crosta's kernel path).
    #[serde(flatten)]
    on: crate::experiment::machine::RunOn,
}

/// Default location of the torch script, fixed at compile time.
fn default_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../benches/torch_matmul.py")
}

/// Times every crosta variant in this process (thread count = rayon's global pool).
fn measure_here(quick: bool, all_backends: bool) -> Vec<Row> {
    let budget = Duration::from_millis(if quick { 150 } else { 600 });
    let threads = rayon::current_num_threads();
    let mut rows = Vec::new();
    for (si, &(m, k, n)) in MATMUL_SHAPES.iter().enumerate() {
        let x = rand_vec(m * k, si as u64);
        let w_kn = rand_vec(k * n, 10 + si as u64);
        let w_nk = rand_vec(n * k, 20 + si as u64);
        let mut out = vec![0.0f32; m * n];
        let mut push = |variant: &str, secs: f64| {
            rows.push(Row {
                on: crate::experiment::machine::RunOn::here(),
                m,
                k,
                n,
                imp: "crosta".into(),
                threads,
                variant: variant.into(),
                gflops: gflops(m, k, n, secs),
            })
        };
        let mut backends = vec![("", Backend::Auto)];
        if all_backends {
            backends.extend([
                ("-faer", Backend::Faer),
                ("-gemm", Backend::Gemm),
                ("-kernel", Backend::Kernel),
                ("-pack", Backend::Packed),
            ]);
        }
        for (suffix, be) in backends {
            for (name, tb, w) in [("plain", false, &w_kn), ("wt", true, &w_nk)] {
                let secs = time_per_call(
                    || gemm_slices_with(be, &mut out, &x, w, m, k, n, false, tb, false),
                    budget,
                );
                push(&format!("{name}{suffix}"), secs);
            }
        }
        let packed = PackedMatrix::pack(&Tensor::from_vec(w_nk.clone(), &[n, k]));
        let secs = time_per_call(|| packed.matmul_into(&x, m, &mut out, false), budget);
        push("packed", secs);
    }
    rows
}

/// Runs this binary again with `RAYON_NUM_THREADS=t` and parses its rows.
fn measure_child(t: usize, args: &Args) -> Result<Vec<Row>> {
    let exe = std::env::current_exe().context("cannot locate the crosta binary")?;
    let mut cmd = Command::new(exe);
    cmd.args(["bench", "matmul", "--child"])
        .env("RAYON_NUM_THREADS", t.to_string());
    if args.quick {
        cmd.arg("--quick");
    }
    if args.all_backends {
        cmd.arg("--all-backends");
    }
    let out = cmd.output().context("cannot run the benchmark child")?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!(
            "benchmark child ({t} threads) failed: {}",
            err.lines().last().unwrap_or("")
        );
    }
    serde_json::from_slice(&out.stdout).context("benchmark child printed bad JSON")
}

/// Runs the PyTorch script at `t` threads if a Python with torch is found; `None` (with a
/// note) otherwise.
fn measure_torch(args: &Args, t: usize) -> Result<Option<Vec<Row>>> {
    let Some(py) = crate::pyenv::find_python(args.venv.as_deref()) else {
        eprintln!("note: no Python venv found (--venv / CROSTA_VENV); crosta rows only");
        return Ok(None);
    };
    if !crate::pyenv::has_torch(&py) {
        eprintln!(
            "note: {} cannot import torch; crosta rows only",
            py.display()
        );
        return Ok(None);
    }
    let script = args.script.clone().unwrap_or_else(default_script);
    if !script.is_file() {
        bail!("torch script {} not found (use --script)", script.display());
    }
    let mut cmd = Command::new(&py);
    cmd.arg(&script).args(["--threads", &t.to_string()]);
    if args.quick {
        cmd.arg("--quick");
    }
    let out = cmd
        .output()
        .with_context(|| format!("cannot run {}", py.display()))?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        bail!("torch script failed: {}", err.lines().last().unwrap_or(""));
    }
    let rows = serde_json::from_slice(&out.stdout).context("torch script printed bad JSON")?;
    Ok(Some(rows))
}

/// Torch's row with the layout of crosta row `r` (packed ↔ wt), if measured.
fn torch_twin<'a>(rows: &'a [Row], r: &Row) -> Option<&'a Row> {
    let base = r.variant.split('-').next().unwrap_or("");
    let tv = if base == "packed" { "wt" } else { base };
    rows.iter().find(|t| {
        t.imp == "torch"
            && (t.m, t.k, t.n, t.threads) == (r.m, r.k, r.n, r.threads)
            && t.variant == tv
    })
}

/// Prints one line per crosta row next to torch's row of the same layout; `ratios[i]` is
/// the ratio of crosta row `i` (in order of appearance).
fn print_table(rows: &[Row], ratios: &[Option<f64>], sweeps: usize) {
    println!(
        "{:>4} {:>4} {:>5} {:>3}  {:<12} {:>8} {:>8} {:>6}",
        "m", "k", "n", "thr", "variant", "crosta", "torch", "ratio"
    );
    for (r, ratio) in rows.iter().filter(|r| r.imp == "crosta").zip(ratios) {
        let ts = torch_twin(rows, r).map_or("-".into(), |t| format!("{:.1}", t.gflops));
        let ratio = ratio.map_or("-".into(), |x| format!("{x:.2}"));
        println!(
            "{:>4} {:>4} {:>5} {:>3}  {:<12} {:>8.1} {:>8} {:>6}",
            r.m, r.k, r.n, r.threads, r.variant, r.gflops, ts, ratio
        );
    }
    println!(
        "(GFLOP/s, median of ~10 ms batches and of {sweeps} sweep(s); ratio = crosta / torch, same layout, \
         the median over sweeps of each sweep's own ratio: crosta and torch run back to back per thread count)"
    );
}

/// Per crosta row (in order of appearance), the median over sweeps of that sweep's
/// crosta / torch ratio (rows matched by position; sweeps are identical).
fn paired_ratios(runs: &[Vec<Row>]) -> Vec<Option<f64>> {
    let crosta: Vec<usize> = (0..runs[0].len())
        .filter(|&i| runs[0][i].imp == "crosta")
        .collect();
    crosta
        .iter()
        .map(|&i| {
            let mut v: Vec<f64> = runs
                .iter()
                .filter_map(|rows| {
                    let r = rows.get(i)?;
                    Some(r.gflops / torch_twin(rows, r)?.gflops)
                })
                .collect();
            v.sort_by(|a, b| a.total_cmp(b));
            (!v.is_empty()).then(|| v[v.len() / 2])
        })
        .collect()
}

/// Per-row median GFLOP/s over repeated sweeps (rows matched by position; sweeps are identical).
fn median_rows(runs: &[Vec<Row>]) -> Vec<Row> {
    let mut out = runs[0].clone();
    for (i, row) in out.iter_mut().enumerate() {
        let mut v: Vec<f64> = runs
            .iter()
            .filter_map(|r| r.get(i).map(|x| x.gflops))
            .collect();
        v.sort_by(|a, b| a.total_cmp(b));
        row.gflops = v[v.len() / 2];
    }
    out
}

/// Entry point of `crosta bench matmul`.
pub fn run(args: Args) -> Result<()> {
    if args.child {
        let rows = measure_here(args.quick, args.all_backends);
        println!("{}", serde_json::to_string(&rows)?);
        return Ok(());
    }
    if args.threads.is_empty() || args.threads.contains(&0) {
        bail!("--threads needs positive counts, e.g. 1,2");
    }
    let mut runs: Vec<Vec<Row>> = Vec::new();
    let mut torch_ok = !args.no_torch;
    for _ in 0..args.repeat.max(1) {
        // Per thread count, crosta then torch right after: the machine's speed drifts over
        // seconds, so each ratio compares measurements taken close together.
        let (mut rows, mut torch_rows) = (Vec::new(), Vec::new());
        for &t in &args.threads {
            rows.extend(measure_child(t, &args)?);
            if torch_ok {
                match measure_torch(&args, t)? {
                    Some(r) => torch_rows.extend(r),
                    None => torch_ok = false,
                }
            }
        }
        rows.extend(torch_rows);
        runs.push(rows);
    }
    if !torch_ok {
        for rows in &mut runs {
            rows.retain(|r| r.imp == "crosta");
        }
    }
    let rows = median_rows(&runs);
    print_table(&rows, &paired_ratios(&runs), runs.len());
    if let Some(path) = &args.json {
        let text = serde_json::to_string_pretty(&rows)?;
        std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))?;
        println!("wrote {} rows to {}", rows.len(), path.display());
    }
    Ok(())
}
