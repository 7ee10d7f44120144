//! The `crosta` command-line program: a subcommand dispatcher (`crosta bench matmul`, …).
//! One file per command; errors print one line and exit non-zero.

mod bench_attention;
mod bench_gemm;
mod bench_matmul;
mod bench_policy;
mod bench_rollout;
mod bench_train;
mod cmd_attention_map;
mod cmd_collect;
mod cmd_dataset;
mod cmd_demo;
mod cmd_eval;
mod cmd_inspect;
mod cmd_train;
mod experiment;
mod pyenv;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Large freed blocks are kept for reuse (see `crosta_core::block_cache`): a training step
/// frees and reallocates its whole activation set every step.
#[global_allocator]
static ALLOCATOR: crosta_core::block_cache::BlockCache = crosta_core::block_cache::BlockCache;

/// crosta: State Transition Attention policies on the CPU.
#[derive(Parser)]
#[command(name = "crosta", version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

/// Top-level commands.
#[derive(Subcommand)]
enum Cmd {
    /// The main job: collect demonstrations on the embedded tasks, train STA and rivals,
    /// evaluate on held-out seeds, write runs/demo/report.md.
    Demo(cmd_demo::DemoArgs),
    /// Benchmarks (side by side with PyTorch where available).
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
    /// Train a policy on a dataset (checkpoints, metrics.jsonl, curves.png).
    Train(cmd_train::TrainArgs),
    /// Collect expert demonstrations into a dataset directory.
    Collect(cmd_collect::Args),
    /// Evaluate a policy checkpoint by rollouts.
    Eval(cmd_eval::Args),
    /// The paper's attention figure: STA state-transition weights along one rolled-out episode.
    AttentionMap(cmd_attention_map::Args),
    /// Parameter counts per module (one architecture or all six) next to the paper's sizes.
    Inspect(cmd_inspect::Args),
    /// Demonstration datasets.
    Dataset {
        #[command(subcommand)]
        what: cmd_dataset::DatasetCmd,
    },
    /// Resumable studies from a spec file (experiments/*.toml): run, status, report.
    Experiment {
        #[command(subcommand)]
        what: experiment::ExperimentCmd,
    },
}

/// `crosta bench …` targets.
#[derive(Subcommand)]
enum BenchCmd {
    /// f32 GEMM on the policy's shapes: crosta (plain, [out,in] weights, packed) vs PyTorch.
    Matmul(bench_matmul::Args),
    /// The GEMMs of one policy step alone (f32, bf16, int8): GFLOP/s and fraction of FMA peak.
    Gemm(bench_gemm::Args),
    /// STA and cross-attention kernels: step and train modes across history lengths.
    Attention(bench_attention::AttentionArgs),
    /// Env steps/s with a random and fresh STA policies, policy vs sim time.
    Rollout(bench_rollout::Args),
    /// Policy step latency per arch: crosta (cached/exact) vs the PyTorch twin.
    Policy(bench_policy::Args),
    /// Training step time per arch (forward + backward + AdamW), crosta vs the PyTorch twin.
    Train(bench_train::Args),
    /// One crosta row of `bench train` (run as a child process by it).
    #[command(hide = true)]
    TrainOne(bench_train::OneArgs),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Bench { what } => match what {
            BenchCmd::Matmul(args) => bench_matmul::run(args),
            BenchCmd::Gemm(a) => bench_gemm::run(a),
            BenchCmd::Attention(a) => bench_attention::run(&a),
            BenchCmd::Rollout(a) => bench_rollout::run(a),
            BenchCmd::Policy(a) => bench_policy::run(a),
            BenchCmd::Train(a) => bench_train::run(a),
            BenchCmd::TrainOne(a) => bench_train::run_one(a),
        },
        Cmd::Dataset { what } => cmd_dataset::run(&what),
        Cmd::Train(args) => cmd_train::run(&args),
        Cmd::Demo(args) => cmd_demo::run(&args),
        Cmd::Collect(a) => cmd_collect::run(a),
        Cmd::Eval(a) => cmd_eval::run(a),
        Cmd::Inspect(a) => cmd_inspect::run(&a),
        Cmd::AttentionMap(a) => cmd_attention_map::run(a),
        Cmd::Experiment { what } => experiment::run(&what),
    }
}

/// Keeps freed tensor buffers in the process instead of returning them to the kernel: glibc
/// serves large blocks with fresh `mmap`s by default, so every training step re-faulted and
/// re-zeroed its activations (15× more page faults, ≈ 10% of a training step's time).
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator thresholds; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20); // glibc's maximum
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

fn main() -> ExitCode {
    tune_allocator();
    // ManiSkill cameras on CPU: crosta may re-run itself under the CPU-render runtime
    // (crosta_sim::maniskill::render) when a ManiSkill env with cameras is requested.
    #[cfg(feature = "maniskill")]
    crosta_sim::maniskill::allow_cpu_render_reexec();
    // Subnormal floats stall SIMD units ~100×; see `flush_denormals_on_this_thread`.
    crosta_core::threads::init_threads_flushing_denormals();
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            // clap renders help/version on stdout and usage errors on stderr.
            let _ = e.print();
            return if e.use_stderr() {
                ExitCode::from(2)
            } else {
                ExitCode::SUCCESS
            };
        }
    };
    // CROSTA_ISA caps the kernels' instruction set (crosta_core::cpu): refuse a typo here
    // rather than let the library ignore it with a warning.
    match crosta_core::cpu::env_cap() {
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
        Ok(cap) => {
            if let Some(note) = cap.and_then(crosta_core::cpu::isa::cap_note) {
                eprintln!("note: {note}");
            }
            // Set here, so the library does not read (and warn about) the variable again.
            crosta_core::cpu::set_cap(cap);
        }
    }
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
