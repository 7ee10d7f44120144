//! The `crosta` command-line program: a subcommand dispatcher (`crosta bench matmul`, …).
//! One file per command; errors print one line and exit non-zero.

mod bench_attention;
mod bench_matmul;
mod cmd_dataset;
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
    /// Benchmarks (side by side with PyTorch where available).
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
    },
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
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.cmd {
        Cmd::Bench { what } => match what {
            BenchCmd::Matmul(args) => bench_matmul::run(args),
            BenchCmd::Attention(a) => bench_attention::run(&a),
        },
        Cmd::Dataset { what } => cmd_dataset::run(&what),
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
