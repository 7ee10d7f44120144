//! Where a result came from: the git commit of the working tree, the CPU model and the SIMD
//! path the kernels take on it (recorded next to every number, docs/architecture.md §6).

use serde::{Deserialize, Serialize};

/// The machine and code a run used.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MachineInfo {
    /// The commit (see [`git_commit`]).
    pub git_commit: String,
    /// /proc/cpuinfo's first `model name`, or `unknown`.
    pub cpu_model: String,
    /// The kernel path in use (`crosta_core::cpu::isa_name`): `scalar`, `avx2`, `avx512` or
    /// `amx` (records before this commit say `avx2+fma` / `baseline` for avx2 / scalar).
    pub isa: String,
    /// Threads of the process's rayon pool.
    pub threads: usize,
}

/// `git rev-parse HEAD` in the current directory, else in the directory of the running
/// binary (a `target/` inside the checkout it was built from), else `unknown`.
pub fn git_commit() -> String {
    let exe_dir = std::env::current_exe()
        .ok()
        .and_then(|p| p.parent().map(|d| d.to_path_buf()));
    let dirs = [Some(std::path::PathBuf::from(".")), exe_dir];
    dirs.iter()
        .flatten()
        .find_map(|dir| {
            std::process::Command::new("git")
                .arg("-C")
                .arg(dir)
                .args(["rev-parse", "HEAD"])
                .stderr(std::process::Stdio::null())
                .output()
                .ok()
                .filter(|o| o.status.success())
                .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
                .filter(|s| !s.is_empty())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The first `model name` line of /proc/cpuinfo.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_string())
        })
        .unwrap_or_else(|| "unknown".into())
}

/// The kernel path crosta dispatches to now (`crosta_core::cpu::isa_name`: `scalar`,
/// `avx2`, `avx512` or `amx`, after any `CROSTA_ISA` cap).
pub fn isa() -> String {
    crosta_core::cpu::isa_name().into()
}

/// Where a bench row ran: the CPU model and crosta's kernel path (flattened into every
/// `crosta bench` JSON row; torch/ORT rows of the same run get the same values).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunOn {
    /// /proc/cpuinfo's `model name` ([`cpu_model`]).
    #[serde(default = "cached_cpu_model")]
    pub cpu_model: String,
    /// crosta's kernel path ([`isa`]).
    #[serde(default = "isa")]
    pub isa: String,
}

fn cached_cpu_model() -> String {
    static MODEL: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    MODEL.get_or_init(cpu_model).clone()
}

impl RunOn {
    /// This machine, now.
    pub fn here() -> RunOn {
        RunOn {
            cpu_model: cached_cpu_model(),
            isa: isa(),
        }
    }
}

impl MachineInfo {
    /// Probes the current machine.
    pub fn probe() -> MachineInfo {
        MachineInfo {
            git_commit: git_commit(),
            cpu_model: cpu_model(),
            isa: isa(),
            threads: rayon::current_num_threads(),
        }
    }
}
