//! Locating the Python interpreter (a virtualenv with PyTorch / ManiSkill) for side-by-side runs.
//! Order: the `--venv DIR` flag, then `$CROSTA_VENV`, then `$HOME/.cache/crosta/maniskill-venv`.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The interpreter inside a virtualenv directory, if present.
fn venv_python(dir: &Path) -> Option<PathBuf> {
    ["bin/python", "bin/python3", "Scripts/python.exe"]
        .iter()
        .map(|p| dir.join(p))
        .find(|p| p.is_file())
}

/// The Python to use: `flag` (a venv dir), else `$CROSTA_VENV`, else the default cache venv.
pub fn find_python(flag: Option<&Path>) -> Option<PathBuf> {
    if let Some(dir) = flag {
        return venv_python(dir);
    }
    if let Some(dir) = std::env::var_os("CROSTA_VENV").filter(|v| !v.is_empty()) {
        return venv_python(Path::new(&dir));
    }
    let home = std::env::var_os("HOME")?;
    venv_python(&Path::new(&home).join(".cache/crosta/maniskill-venv"))
}

/// True when `python -c "import torch"` succeeds.
pub fn has_torch(python: &Path) -> bool {
    Command::new(python)
        .args(["-c", "import torch"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false)
}
