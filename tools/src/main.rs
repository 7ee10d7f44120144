//! The `crosta` command-line program: a subcommand dispatcher (`crosta bench matmul`, …).
//! One file per command; errors print one line and exit non-zero.

mod bench_attention;
mod bench_matmul;
mod bench_policy;
mod bench_rollout;
mod cmd_collect;
mod cmd_dataset;
mod cmd_demo;
mod cmd_eval;
mod cmd_train;
mod plot;
mod pyenv;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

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
    /// Demonstration datasets.
    Dataset {
        #[command(subcommand)]
        what: cmd_dataset::DatasetCmd,
    },
}

/// `crosta bench …` targets.
#[derive(Subcommand)]
enum BenchCmd {
    /// f32 GEMM on the policy's shapes: crosta (plain, [out,in] weights, packed) vs PyTorch.
    Matmul(bench_matmul::Args),
    /// STA and cross-attention kernels: step and train modes across history lengths.
    Attention(bench_attention::AttentionArgs),
    /// Env steps/s with a random and fresh STA policies, policy vs sim time.
    Rollout(bench_rollout::Args),
    /// Policy step latency per arch: crosta (cached/exact) vs the PyTorch twin.
    Policy(bench_policy::Args),
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Bench { what } => match what {
            BenchCmd::Matmul(args) => bench_matmul::run(args),
            BenchCmd::Attention(a) => bench_attention::run(&a),
            BenchCmd::Rollout(a) => bench_rollout::run(a),
            BenchCmd::Policy(a) => bench_policy::run(a),
        },
        Cmd::Dataset { what } => cmd_dataset::run(&what),
        Cmd::Train(args) => cmd_train::run(&args),
        Cmd::Demo(args) => cmd_demo::run(&args),
        Cmd::Collect(a) => cmd_collect::run(a),
        Cmd::Eval(a) => cmd_eval::run(a),
    }
}

fn main() -> ExitCode {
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
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
