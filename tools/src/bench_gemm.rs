//! `crosta bench gemm`: the GEMMs of one cached policy step alone, on the step's real shapes,
//! in f32, bf16 and int8 weights, as GFLOP/s and as a fraction of this machine's measured
//! FMA peak on the active vector path (AVX-512 or AVX2, `crosta_core::cpu::peak`).
//!
//! Shapes (sta decoder, state observations as `bench policy`: M = 8 joint tokens, N = 1 +
//! `n_extero_tokens` state tokens, per env): per layer `qkv` (B·M × d → 3d), `o` (d → d,
//! accumulated into the residual), `cq` (d → d), `ckvs` (B·N × d → 3d: K, V, S), `co`
//! (d → d, accumulated), `f0` (d → ffn, GELU), `f2` (ffn → d, accumulated); then the head's
//! `h0` (d → d, GELU). Every layer has its own weights, so a step streams all of them as the
//! real step does. The formats are interleaved round by round (A/B on a shared machine);
//! medians, the spread (min–max) and the mean CPU time per step (all threads) are printed, and two
//! fractions of peak: wall GFLOP/s over the `threads`-thread FMA peak, and GFLOP per
//! CPU-second over one core's peak per CPU-second (the one that stays meaningful when other
//! processes share the cores).

use anyhow::{bail, Result};
use crosta_core::cpu::peak::{active_fma_gflops, active_fma_gflops_per_cpu_second};
use crosta_core::ops::step_linear::{Epilogue, PackedLinear, WeightFormat};
use crosta_core::rng::{normal_tensor, Rng};
use crosta_models::{Arch, ModelConfig};
use std::time::Instant;

/// Options of `crosta bench gemm`.
#[derive(clap::Args, Debug, Clone)]
pub struct Args {
    /// Model preset whose shapes are timed: paper or small.
    #[arg(long, default_value = "paper")]
    pub config: String,
    /// Batch sizes (environments per step; comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "64")]
    pub batches: Vec<usize>,
    /// Weight formats (comma-separated: f32, bf16, int8).
    #[arg(long, value_delimiter = ',', default_value = "f32,bf16,int8")]
    pub formats: Vec<String>,
    /// Timed rounds (each times every format once, in turn).
    #[arg(long, default_value_t = 9)]
    pub rounds: usize,
    /// Also time each product shape alone (f32 and every format, medians).
    #[arg(long)]
    pub shapes: bool,
}

/// One product of the step: name, rows, in, out, epilogue, accumulate into the output.
#[derive(Clone, Copy)]
struct Product {
    name: &'static str,
    rows: usize,
    k: usize,
    n: usize,
    act: Epilogue,
    acc: bool,
}

impl Product {
    fn flops(&self) -> f64 {
        2.0 * (self.rows * self.k * self.n) as f64
    }
}

/// The decoder products of one step, in order, for `b` envs (one layer's worth).
fn layer_products(cfg: &ModelConfig, b: usize) -> Vec<Product> {
    let (d, ffn) = (cfg.d_model, cfg.d_model * cfg.ffn_mult);
    let (bm, bn) = (b * 8, b * (1 + cfg.n_extero_tokens));
    let p = |name, rows, k, n, act, acc| Product {
        name,
        rows,
        k,
        n,
        act,
        acc,
    };
    vec![
        p("qkv", bm, d, 3 * d, Epilogue::None, false),
        p("o", bm, d, d, Epilogue::None, true),
        p("cq", bm, d, d, Epilogue::None, false),
        p("ckvs", bn, d, 3 * d, Epilogue::None, false),
        p("co", bm, d, d, Epilogue::None, true),
        p("f0", bm, d, ffn, Epilogue::Gelu, false),
        p("f2", bm, ffn, d, Epilogue::None, true),
    ]
}

fn parse_format(s: &str) -> Result<WeightFormat> {
    Ok(match s.trim() {
        "f32" => WeightFormat::F32,
        "bf16" => WeightFormat::Bf16,
        "int8" => WeightFormat::Int8,
        other => bail!("--formats: unknown format '{other}' (expected f32, bf16 or int8)"),
    })
}

/// Nanoseconds this process's threads have run on a CPU (Linux; None elsewhere).
fn cpu_ns() -> Option<u64> {
    crosta_core::cpu::peak::process_cpu_ns()
}

/// Median, min and max of `v` (sorted in place).
fn stats(v: &mut [f64]) -> (f64, f64, f64) {
    v.sort_by(|a, b| a.total_cmp(b));
    (v[v.len() / 2], v[0], v[v.len() - 1])
}

/// Every product of a step with its own weights and input/output buffers.
struct StepGemms {
    products: Vec<Product>,
    layers: Vec<PackedLinear>,
    inputs: Vec<Vec<f32>>,
    outputs: Vec<Vec<f32>>,
}

impl StepGemms {
    fn new(cfg: &ModelConfig, b: usize, format: WeightFormat, rng: &mut Rng) -> StepGemms {
        let mut products = Vec::new();
        for _ in 0..cfg.n_layers {
            products.extend(layer_products(cfg, b));
        }
        let d = cfg.d_model;
        products.push(Product {
            name: "h0",
            rows: b * 8,
            k: d,
            n: d,
            act: Epilogue::Gelu,
            acc: false,
        });
        let layers = products
            .iter()
            .map(|p| {
                let w = normal_tensor(rng, &[p.n, p.k], 0.0, 0.05);
                let bias = normal_tensor(rng, &[p.n], 0.0, 0.1);
                PackedLinear::new(&w, Some(&bias)).into_format(format)
            })
            .collect();
        let inputs = products
            .iter()
            .map(|p| normal_tensor(rng, &[p.rows, p.k], 0.0, 1.0).data().to_vec())
            .collect();
        let outputs = products.iter().map(|p| vec![0.0; p.rows * p.n]).collect();
        StepGemms {
            products,
            layers,
            inputs,
            outputs,
        }
    }

    /// Runs the products `which` (indices) once.
    fn run(&mut self, which: &[usize]) {
        for &i in which {
            let p = self.products[i];
            self.layers[i].forward_into(
                &self.inputs[i],
                p.rows,
                &mut self.outputs[i],
                p.n,
                p.act,
                p.acc,
            );
        }
    }
}

/// Wall ms and CPU ms of one call of `f`.
fn timed(mut f: impl FnMut()) -> (f64, Option<f64>) {
    let c0 = cpu_ns();
    let t0 = Instant::now();
    f();
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu = c0.zip(cpu_ns()).map(|(a, b)| (b - a) as f64 / 1e6);
    (wall, cpu)
}

pub fn run(args: Args) -> Result<()> {
    let cfg = match args.config.as_str() {
        "paper" => ModelConfig::paper(Arch::Sta),
        "small" => ModelConfig::small(Arch::Sta),
        other => bail!("--config: unknown preset '{other}' (expected paper or small)"),
    };
    if args.rounds == 0 {
        bail!("--rounds: expected at least 1");
    }
    if let Some(b) = args.batches.iter().find(|&&b| b == 0) {
        bail!("--batches: expected sizes ≥ 1, got {b}");
    }
    let formats: Vec<WeightFormat> = args
        .formats
        .iter()
        .map(|s| parse_format(s))
        .collect::<Result<_>>()?;
    let threads = crosta_core::threads::num_threads();
    let peak = active_fma_gflops(threads, 0.5);
    // One core's FMA peak per second of CPU time it got: on a shared machine wall time
    // counts the time other processes hold the core, CPU time does not.
    let core_peak = active_fma_gflops_per_cpu_second(0.5);
    println!(
        "CPU {} · crosta ISA path {} · {threads} threads · {} FMA peak {} ({} per core per CPU-second)",
        crate::experiment::machine::cpu_model(),
        crosta_core::cpu::isa_name(),
        crosta_core::cpu::vector_isa().name().to_uppercase(),
        peak.map_or("n/a".into(), |p| format!("{p:.1} GFLOP/s")),
        core_peak.map_or("n/a".into(), |p| format!("{p:.1} GFLOP/s"))
    );
    let mut rng = Rng::new(7);
    for &b in &args.batches {
        let mut sets: Vec<StepGemms> = formats
            .iter()
            .map(|&f| StepGemms::new(&cfg, b, f, &mut rng))
            .collect();
        let all: Vec<usize> = (0..sets[0].products.len()).collect();
        let flops: f64 = sets[0].products.iter().map(Product::flops).sum();
        for s in sets.iter_mut() {
            s.run(&all); // warm-up
        }
        let mut walls = vec![Vec::new(); formats.len()];
        let mut cpus = vec![Vec::new(); formats.len()];
        for _ in 0..args.rounds {
            for (fi, s) in sets.iter_mut().enumerate() {
                let (w, c) = timed(|| s.run(&all));
                walls[fi].push(w);
                if let Some(c) = c {
                    cpus[fi].push(c);
                }
            }
        }
        println!(
            "\n{} B={b}: {} products, {:.2} GFLOP per step",
            args.config,
            all.len(),
            flops / 1e9
        );
        println!(
            "{:<6} {:>10} {:>18} {:>9} {:>9} {:>8} {:>12}",
            "format", "median ms", "min–max ms", "CPU ms", "GFLOP/s", "of peak", "of CPU peak"
        );
        for (fi, f) in formats.iter().enumerate() {
            let (med, lo, hi) = stats(&mut walls[fi]);
            // Mean CPU time per step: schedstat advances at scheduler events, so a single
            // short call may read 0; the mean over the rounds does not lose that time.
            let total: f64 = cpus[fi].iter().sum();
            let cpu = (total > 0.0).then(|| total / cpus[fi].len() as f64);
            let gf = flops / med / 1e6;
            // GFLOP per CPU-second against one core's peak per CPU-second.
            let of_cpu = cpu.zip(core_peak).map(|(c, p)| 100.0 * flops / c / 1e6 / p);
            println!(
                "{:<6} {med:>10.2} {:>18} {:>9} {gf:>9.1} {:>8} {:>12}",
                format!("{f:?}").to_lowercase(),
                format!("{lo:.2}–{hi:.2}"),
                cpu.map_or("–".into(), |c| format!("{c:.2}")),
                peak.map_or("–".into(), |p| format!("{:.0}%", 100.0 * gf / p)),
                of_cpu.map_or("–".into(), |f| format!("{f:.0}%"))
            );
        }
        if args.shapes {
            println!("per product (layer 0, medians of {} rounds):", args.rounds);
            let first: Vec<Product> = sets[0].products.iter().take(7).copied().collect();
            for (i, p) in first.into_iter().enumerate() {
                let mut line = format!("  {:<5} {:>5}×{:<4}→{:<5}", p.name, p.rows, p.k, p.n);
                for (fi, s) in sets.iter_mut().enumerate() {
                    let mut v: Vec<f64> =
                        (0..args.rounds).map(|_| timed(|| s.run(&[i])).0).collect();
                    let med = stats(&mut v).0;
                    let gf = p.flops() / med / 1e6;
                    line += &format!(
                        "  {}: {med:.3} ms {gf:.1} GF/s",
                        format!("{:?}", formats[fi]).to_lowercase()
                    );
                }
                println!("{line}");
            }
        }
    }
    Ok(())
}
