//! Locating the ManiSkill virtualenv (`CROSTA_VENV`, else `$HOME/.cache/crosta/maniskill-venv`)
//! before the interpreter starts: pure functions, so a missing venv is a one-line error.

use crate::error::{Result, SimError};
use std::path::{Path, PathBuf};

/// Environment variable naming the venv directory.
pub const VENV_ENV_VAR: &str = "CROSTA_VENV";

/// What the embedding needs to know about the venv.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct VenvInfo {
    /// The venv directory.
    pub root: PathBuf,
    /// `major.minor` of the interpreter that created it (from `pyvenv.cfg`).
    pub python_version: String,
    /// Its full `major.minor.patch` (the embedded interpreter must be the same release: the
    /// venv's stdlib extension modules are built for it).
    pub python_release: String,
    /// Its `lib/pythonX.Y/site-packages`.
    pub site_packages: PathBuf,
    /// Private Vulkan driver installed by the setup script (`<root>/vulkan`), if present.
    pub vulkan_dir: Option<PathBuf>,
}

/// The venv directory: `env_var` if set and non-empty, else `<home>/.cache/crosta/maniskill-venv`.
pub fn venv_dir(env_var: Option<&str>, home: Option<&str>) -> Option<PathBuf> {
    match env_var {
        Some(v) if !v.is_empty() => Some(PathBuf::from(v)),
        _ => home
            .filter(|h| !h.is_empty())
            .map(|h| Path::new(h).join(".cache/crosta/maniskill-venv")),
    }
}

/// Inspects the venv at `root`; a one-line error naming the setup script when it is unusable.
pub fn inspect_venv(root: &Path) -> Result<VenvInfo> {
    let missing = |what: &str| {
        SimError::External(format!(
            "ManiSkill venv not usable at {} ({what}); run tools/setup-maniskill.sh or set {VENV_ENV_VAR}",
            root.display()
        ))
    };
    let cfg =
        std::fs::read_to_string(root.join("pyvenv.cfg")).map_err(|_| missing("no pyvenv.cfg"))?;
    let version = cfg
        .lines()
        .filter_map(|l| l.split_once('='))
        .find(|(k, _)| matches!(k.trim(), "version" | "version_info"))
        .map(|(_, v)| v.trim().to_string())
        .ok_or_else(|| missing("pyvenv.cfg has no version"))?;
    let major_minor: String = version.split('.').take(2).collect::<Vec<_>>().join(".");
    let site_packages = root.join(format!("lib/python{major_minor}/site-packages"));
    if !site_packages.join("mani_skill").is_dir() {
        return Err(missing("mani_skill is not installed in it"));
    }
    let vulkan = root.join("vulkan");
    Ok(VenvInfo {
        root: root.to_path_buf(),
        python_version: major_minor,
        python_release: version.split('.').take(3).collect::<Vec<_>>().join("."),
        site_packages,
        vulkan_dir: vulkan.join("lvp_icd.json").is_file().then_some(vulkan),
    })
}

/// The venv named by this process's environment (`CROSTA_VENV`, `HOME`).
pub fn venv_from_env() -> Result<VenvInfo> {
    let var = std::env::var(VENV_ENV_VAR).ok();
    let home = std::env::var("HOME").ok();
    let dir = venv_dir(var.as_deref(), home.as_deref()).ok_or_else(|| {
        SimError::External(format!(
            "ManiSkill venv not found: neither {VENV_ENV_VAR} nor HOME is set; run tools/setup-maniskill.sh"
        ))
    })?;
    inspect_venv(&dir)
}
