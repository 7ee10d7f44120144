//! Camera observations on CPU: the software-Vulkan runtime that `tools/setup-maniskill.sh
//! --cpu-render` installs into a private prefix (trixie-backports lavapipe + trixie's glibc,
//! docs/maniskill.md §4), and running this process under it.
//!
//! Python is embedded, so the whole process must run under the prefix's dynamic loader:
//! `<prefix>/usr/lib/x86_64-linux-gnu/ld-linux-x86-64.so.2 --library-path <prefix>/usr/lib/x86_64-linux-gnu
//! PROGRAM ARGS…` with `VK_ICD_FILENAMES=<prefix>/lvp_icd.json`. Programs that opt in with
//! [`allow_reexec`] (the `crosta` binary does at start-up) re-execute themselves that way the
//! first time a ManiSkill env with cameras is requested ([`ensure_camera_rendering`]); the child
//! has `CROSTA_CPU_RENDER_ACTIVE=1`, which also tells a process that its Vulkan driver renders
//! already (set it by hand on a machine with a working GPU driver). Other programs (tests) get
//! an error naming the command, or start a child with [`CpuRender::command`].

use crate::error::{Result, SimError};
use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set (to `1`) in processes that run under the CPU-render runtime (or have a working Vulkan
/// driver for cameras otherwise); guards against re-executing twice.
pub const RENDER_ACTIVE_VAR: &str = "CROSTA_CPU_RENDER_ACTIVE";

/// Overrides the prefix location (default: `maniskill-cpu-render` next to the venv).
pub const RENDER_PREFIX_VAR: &str = "CROSTA_CPU_RENDER_PREFIX";

/// Whether [`ensure_camera_rendering`] may re-execute the process.
static REEXEC: AtomicBool = AtomicBool::new(false);

/// Lets [`ensure_camera_rendering`] replace this process by itself run under the CPU-render
/// runtime (same arguments). Only for programs whose work up to that point can be redone (the
/// `crosta` command: ManiSkill envs are created before anything is written).
pub fn allow_reexec() {
    REEXEC.store(true, Ordering::Relaxed);
}

/// True when this process already runs under the runtime (or was told its Vulkan renders).
pub fn render_active() -> bool {
    std::env::var_os(RENDER_ACTIVE_VAR).is_some_and(|v| v == "1")
}

/// The prefix location: `$CROSTA_CPU_RENDER_PREFIX`, else `maniskill-cpu-render` in the venv's
/// parent directory (what `tools/setup-maniskill.sh --cpu-render` uses).
pub fn render_prefix(venv_root: &Path) -> PathBuf {
    match std::env::var_os(RENDER_PREFIX_VAR).filter(|v| !v.is_empty()) {
        Some(p) => PathBuf::from(p),
        None => venv_root
            .parent()
            .unwrap_or_else(|| Path::new("."))
            .join("maniskill-cpu-render"),
    }
}

/// An installed CPU-render runtime.
#[derive(Clone, Debug)]
pub struct CpuRender {
    /// The prefix directory.
    pub prefix: PathBuf,
    /// Its dynamic loader.
    pub loader: PathBuf,
    /// Its library directory (`--library-path`).
    pub lib_dir: PathBuf,
    /// The lavapipe ICD file (absolute library path inside).
    pub icd: PathBuf,
}

impl CpuRender {
    /// The runtime at `prefix`; a one-line error naming the setup command when it is missing.
    pub fn locate(prefix: &Path) -> Result<Self> {
        let lib_dir = prefix.join("usr/lib/x86_64-linux-gnu");
        let r = CpuRender {
            prefix: prefix.to_path_buf(),
            loader: lib_dir.join("ld-linux-x86-64.so.2"),
            lib_dir,
            icd: prefix.join("lvp_icd.json"),
        };
        let complete = prefix.join(".stamp").is_file() && r.loader.is_file() && r.icd.is_file();
        if !complete {
            return Err(SimError::External(format!(
                "ManiSkill camera observations on CPU need the software-Vulkan runtime at {} \
                 (missing or incomplete); run tools/setup-maniskill.sh --cpu-render \
                 (or set {RENDER_PREFIX_VAR})",
                prefix.display()
            )));
        }
        Ok(r)
    }

    /// `program args…` run under the runtime's loader, with `VK_ICD_FILENAMES` and
    /// [`RENDER_ACTIVE_VAR`] set.
    pub fn command<I, S>(&self, program: &Path, args: I) -> Command
    where
        I: IntoIterator<Item = S>,
        S: AsRef<OsStr>,
    {
        let mut c = Command::new(&self.loader);
        c.arg("--library-path")
            .arg(&self.lib_dir)
            .arg(program)
            .args(args)
            .env("VK_ICD_FILENAMES", &self.icd)
            .env(RENDER_ACTIVE_VAR, "1");
        c
    }
}

/// Makes sure this process can render ManiSkill cameras: Ok when it already runs under the
/// runtime; otherwise, with [`allow_reexec`], replaces the process by itself under the runtime
/// (does not return on success); without it, an error saying how to run the program.
pub fn ensure_camera_rendering(venv_root: &Path) -> Result<()> {
    if render_active() {
        return Ok(());
    }
    let runtime = CpuRender::locate(&render_prefix(venv_root))?;
    if !REEXEC.load(Ordering::Relaxed) {
        return Err(SimError::External(format!(
            "ManiSkill camera observations need this process to run under the CPU-render \
             runtime: start it as `{} --library-path {} PROGRAM ARGS` with VK_ICD_FILENAMES={} \
             and {RENDER_ACTIVE_VAR}=1 (the crosta command does this itself)",
            runtime.loader.display(),
            runtime.lib_dir.display(),
            runtime.icd.display()
        )));
    }
    let exe = std::env::current_exe().map_err(|e| {
        SimError::External(format!(
            "cannot find this program to re-run it under the CPU-render runtime: {e}"
        ))
    })?;
    let mut cmd = runtime.command(&exe, std::env::args_os().skip(1));
    reexec(&mut cmd)
}

/// Replaces the process by `cmd`; returns only if that failed.
#[cfg(unix)]
fn reexec(cmd: &mut Command) -> Result<()> {
    use std::os::unix::process::CommandExt;
    let err = cmd.exec();
    Err(SimError::External(format!(
        "re-running under the CPU-render runtime ({}) failed: {err}",
        cmd.get_program().to_string_lossy()
    )))
}

#[cfg(not(unix))]
fn reexec(_cmd: &mut Command) -> Result<()> {
    Err(SimError::External(
        "ManiSkill camera observations on CPU are supported on Linux only".into(),
    ))
}
