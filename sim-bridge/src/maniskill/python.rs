//! The embedded interpreter: started once per process, pointed explicitly at the venv's
//! site-packages (whatever libpython was loaded), bridge module loaded; errors → `SimError`.

use super::venv::VenvInfo;
use crate::error::SimError;
use pyo3::prelude::*;
use pyo3::sync::PyOnceLock;
use pyo3::types::PyModule;

/// Source of the Python half of the bridge.
pub(super) const BRIDGE_SRC: &str = include_str!("../../python/maniskill_bridge.py");

/// Source of the Python experts (loaded on first use, after the bridge activated the venv).
pub(super) const EXPERT_SRC: &str = include_str!("../../python/maniskill_expert.py");

/// Experts kept in files of their own, as (module name, file name, source): loaded after
/// `EXPERT_SRC` (module `crosta_maniskill_expert`, which they import), each adds its task to
/// that module's `EXPERTS` table.
pub(super) const TASK_EXPERTS: [(&std::ffi::CStr, &std::ffi::CStr, &str); 2] = [
    (
        c"crosta_maniskill_expert_two_robot",
        c"maniskill_expert_two_robot.py",
        include_str!("../../python/maniskill_expert_two_robot.py"),
    ),
    (
        c"crosta_maniskill_expert_g1",
        c"maniskill_expert_g1.py",
        include_str!("../../python/maniskill_expert_g1.py"),
    ),
];

/// The expert module, or why loading it failed.
static EXPERT: PyOnceLock<Result<Py<PyModule>, String>> = PyOnceLock::new();

/// How many non-empty traceback lines an error keeps.
const TRACEBACK_LINES: usize = 8;

/// The activated bridge module, or why activation failed (kept: Python starts once).
static BRIDGE: PyOnceLock<Result<Py<PyModule>, String>> = PyOnceLock::new();

/// Serializes every bridge call in the process (taken before the GIL, never while holding it).
static CALLS: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Runs `f` with the GIL, one bridge call at a time: ManiSkill's `reset` seeds torch's global
/// RNG and then samples from it, and the GIL may switch threads in between, so envs stepped
/// from several threads would otherwise lose same-seed determinism.
pub fn with_python<R>(f: impl for<'py> FnOnce(Python<'py>) -> R) -> R {
    let _guard = CALLS
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    Python::attach(f)
}

/// A Python exception as a `SimError`, with the last lines of its traceback.
pub fn py_error(py: Python<'_>, context: &str, err: &PyErr) -> SimError {
    let formatted = (|| -> PyResult<String> {
        let tb = py.import("traceback")?;
        let lines: Vec<String> = tb
            .call_method1("format_exception", (err.value(py),))?
            .extract()?;
        Ok(lines.concat())
    })()
    .unwrap_or_else(|_| err.to_string());
    let lines: Vec<&str> = formatted.lines().filter(|l| !l.trim().is_empty()).collect();
    let tail = lines[lines.len().saturating_sub(TRACEBACK_LINES)..].join("\n");
    SimError::External(format!("{context}: Python raised:\n{tail}"))
}

/// The bridge module, activating `venv` on first use in this process (later venvs are ignored:
/// one interpreter, one venv per process). Checks that the loaded libpython is the release
/// the venv was made by, since its stdlib extension modules and packages are built for it.
pub fn bridge<'py>(py: Python<'py>, venv: &VenvInfo) -> Result<Bound<'py, PyModule>, SimError> {
    let module = BRIDGE.get_or_init(py, || activate(py, venv));
    match module {
        Ok(m) => Ok(m.bind(py).clone()),
        Err(e) => Err(SimError::External(e.clone())),
    }
}

/// Loads the bridge source as module `crosta_maniskill_bridge` and activates the venv.
fn activate(py: Python<'_>, venv: &VenvInfo) -> Result<Py<PyModule>, String> {
    let to_string = |ctx: &str, e: PyErr| py_error(py, ctx, &e).to_string();
    let code = std::ffi::CString::new(BRIDGE_SRC).map_err(|e| e.to_string())?;
    let module = PyModule::from_code(
        py,
        &code,
        c"maniskill_bridge.py",
        c"crosta_maniskill_bridge",
    )
    .map_err(|e| to_string("loading the bridge module", e))?;
    let vulkan = venv.vulkan_dir.as_ref().map(|p| p.display().to_string());
    let version: String = module
        .call_method1(
            "activate_venv",
            (venv.site_packages.display().to_string(), vulkan),
        )
        .and_then(|v| v.extract())
        .map_err(|e| to_string("activating the venv", e))?;
    if version != venv.python_release {
        return Err(format!(
            "embedded Python is {version} but the venv at {} was made by Python {}: the stdlib \
             extension modules of one release need not load in another (e.g. `_ssl`). Rebuild \
             crosta with PYO3_PYTHON set to that Python (its build records the libpython \
             directory as an rpath), run with LD_LIBRARY_PATH set to that Python's lib \
             directory, or recreate the venv with tools/setup-maniskill.sh",
            venv.root.display(),
            venv.python_release
        ));
    }
    Ok(module.unbind())
}

/// The expert module (`maniskill_expert.py`), loaded once; `venv` activates the bridge first.
pub fn expert_module<'py>(
    py: Python<'py>,
    venv: &VenvInfo,
) -> Result<Bound<'py, PyModule>, SimError> {
    bridge(py, venv)?;
    let module = EXPERT.get_or_init(py, || {
        // `from_code` registers each module in `sys.modules`, so later ones can import it.
        let load = |src: &str, file: &std::ffi::CStr, name: &std::ffi::CStr| {
            let code = std::ffi::CString::new(src).map_err(|e| e.to_string())?;
            PyModule::from_code(py, &code, file, name).map_err(|e| {
                let context = format!("loading the expert module {}", file.to_string_lossy());
                py_error(py, &context, &e).to_string()
            })
        };
        let main = load(
            EXPERT_SRC,
            c"maniskill_expert.py",
            c"crosta_maniskill_expert",
        )?;
        for (name, file, src) in TASK_EXPERTS {
            load(src, file, name)?;
        }
        Ok(main.unbind())
    });
    match module {
        Ok(m) => Ok(m.bind(py).clone()),
        Err(e) => Err(SimError::External(e.clone())),
    }
}
