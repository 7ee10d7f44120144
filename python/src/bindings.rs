//! The pyo3 classes of the `crosta` module: `Policy` (a loaded checkpoint and its step
//! options) and `State` (the per-env inference state, caches inside). Reading numpy arrays
//! and checking their dtypes happens here; shapes and presence are checked by
//! [`crate::obs_input`]. The step itself runs with the GIL released and subnormals flushed, as
//! in the `crosta` binary ([`crate::denormals`]).
//!
//! Copies: a C-contiguous array of the right dtype is read in place and copied once into the
//! owned tensor the Rust step takes ([`StepObs`] owns its data); any other array (a view, a
//! float64 array, a list) is converted once by `numpy.ascontiguousarray` first. The actions
//! are handed to numpy without a copy.

use crate::denormals::{init_pool, with_flushed_denormals};
use crate::obs_input::{assemble, unknown_key, Array, Dtype, Expected, ObsArrays, ObsLayout};
use crosta_models::{EpisodeState, ModelError, StepMode};
use numpy::{Element, IntoPyArray, PyArray2, PyArrayDyn, PyArrayMethods, PyUntypedArrayMethods};
use pyo3::exceptions::{PyFileNotFoundError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyTuple};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

/// Identity of each loaded policy, so a state is only stepped by the policy that made it.
static NEXT_POLICY_ID: AtomicU64 = AtomicU64::new(1);

fn value_err(msg: impl Into<String>) -> PyErr {
    PyValueError::new_err(msg.into())
}

/// Input errors of the Rust step become ValueError, anything else RuntimeError.
fn model_err(e: ModelError) -> PyErr {
    match e {
        ModelError::PolicyInput { .. } | ModelError::InvalidArgument { .. } => {
            value_err(e.to_string())
        }
        _ => PyRuntimeError::new_err(e.to_string()),
    }
}

/// A crosta policy loaded from a checkpoint (`crosta train`'s `.safetensors`).
#[pyclass(name = "Policy", module = "crosta", frozen)]
pub struct PyPolicy {
    policy: Box<dyn crosta_models::Policy>,
    id: u64,
    mode: StepMode,
    bf16: bool,
    int8: bool,
}

/// The inference state of `num_envs` environments for one policy (made by `Policy.new_state`).
#[pyclass(name = "State", module = "crosta", frozen)]
pub struct PyState {
    policy_id: u64,
    num_envs: usize,
    inner: Mutex<EpisodeState>,
}

fn parse_mode(step_mode: &str) -> PyResult<StepMode> {
    match step_mode {
        "cached" => Ok(StepMode::Cached),
        "exact" => Ok(StepMode::Exact),
        other => Err(value_err(format!(
            "step_mode: expected \"cached\" or \"exact\", got {other:?}"
        ))),
    }
}

/// `json.loads(text)`.
fn json_to_py<'py>(py: Python<'py>, text: &str) -> PyResult<Bound<'py, PyAny>> {
    py.import("json")?.call_method1("loads", (text,))
}

/// The elements of an array for `exp`: in place when C-contiguous with the right dtype,
/// else converted once (float keys accept any real dtype; uint8 and bool keys only their own).
fn read_array<'py, T: Element + Copy>(
    py: Python<'py>,
    obj: &Bound<'py, PyAny>,
    exp: &Expected,
) -> PyResult<Array<T>> {
    if let Ok(a) = obj.cast::<PyArrayDyn<T>>() {
        if let Some(v) = contiguous(a, exp)? {
            return Ok(v);
        }
    }
    let np = py.import("numpy")?;
    let found = |what: String| value_err(exp.mismatch(&what));
    let arr = np
        .call_method1("asarray", (obj,))
        .map_err(|_| found(format!("a {} (not array-like)", type_name(obj))))?;
    let dtype = arr.getattr("dtype")?;
    let kind: String = dtype.getattr("kind")?.extract()?;
    let name: String = dtype.getattr("name")?.extract()?;
    let accepted = match exp.dtype {
        Dtype::F32 => matches!(kind.as_str(), "f" | "i" | "u"),
        Dtype::U8 => name == "uint8",
        Dtype::Bool => kind == "b",
    };
    if !accepted {
        return Err(found(format!("dtype {name}")));
    }
    let converted = np.call_method1("ascontiguousarray", (arr, exp.dtype.name()))?;
    let a = converted
        .cast::<PyArrayDyn<T>>()
        .map_err(|_| found(format!("dtype {name} (conversion failed)")))?;
    contiguous(a, exp)?.ok_or_else(|| found("an array numpy could not make contiguous".into()))
}

/// The array's shape and a copy of its elements when it is C-contiguous (None otherwise).
fn contiguous<T: Element + Copy>(
    a: &Bound<'_, PyArrayDyn<T>>,
    exp: &Expected,
) -> PyResult<Option<Array<T>>> {
    let ro = a
        .try_readonly()
        .map_err(|e| value_err(format!("{}: cannot read the array ({e})", exp.key)))?;
    // `as_slice` also accepts Fortran order, whose elements are not in row-major order.
    if !ro.is_c_contiguous() {
        return Ok(None);
    }
    Ok(ro.as_slice().ok().map(|s| Array {
        shape: ro.shape().to_vec(),
        data: s.to_vec(),
    }))
}

fn type_name(obj: &Bound<'_, PyAny>) -> String {
    obj.get_type()
        .name()
        .map(|n| n.to_string())
        .unwrap_or_else(|_| "object".into())
}

/// The arrays of the observation dict `obs` for `layout` (unknown keys are errors).
fn read_obs<'py>(
    py: Python<'py>,
    obs: &Bound<'py, PyAny>,
    layout: &ObsLayout,
) -> PyResult<ObsArrays> {
    let dict = obs.cast::<PyDict>().map_err(|_| {
        value_err(format!(
            "obs: expected a dict with keys proprio, extero, rgb, extero_present, episode_start, got a {}",
            type_name(obs)
        ))
    })?;
    let mut out = ObsArrays::default();
    for (k, v) in dict.iter() {
        let key: String = k.extract().map_err(|_| {
            value_err(format!(
                "obs: keys must be strings, got a {}",
                type_name(&k)
            ))
        })?;
        match key.as_str() {
            "proprio" => out.proprio = Some(read_array(py, &v, &layout.proprio)?),
            "extero" => {
                // Without an extero part in the spec, `assemble` names the error (any shape).
                let fallback = Expected {
                    key: "obs[\"extero\"]".into(),
                    dtype: Dtype::F32,
                    dims: "[B, E]",
                    shape: vec![layout.proprio.shape[0], 0],
                };
                let exp = layout.extero.as_ref().unwrap_or(&fallback);
                out.extero = Some(read_array(py, &v, exp)?);
            }
            "rgb" => {
                let items: Vec<Bound<'py, PyAny>> = if let Ok(l) = v.cast::<PyList>() {
                    l.iter().collect()
                } else if let Ok(t) = v.cast::<PyTuple>() {
                    t.iter().collect()
                } else {
                    return Err(value_err(layout.rgb_count(&format!("a {}", type_name(&v)))));
                };
                if items.len() != layout.rgb.len() {
                    return Err(value_err(
                        layout.rgb_count(&format!("{} arrays", items.len())),
                    ));
                }
                out.rgb = Some(
                    items
                        .iter()
                        .zip(&layout.rgb)
                        .map(|(x, exp)| read_array(py, x, exp))
                        .collect::<PyResult<Vec<_>>>()?,
                );
            }
            "extero_present" => {
                out.extero_present = Some(read_array(py, &v, &layout.extero_present)?)
            }
            "episode_start" => out.episode_start = Some(read_array(py, &v, &layout.episode_start)?),
            other => return Err(value_err(unknown_key(other))),
        }
    }
    Ok(out)
}

#[pymethods]
impl PyPolicy {
    /// Loads a checkpoint (the file `crosta eval --ckpt` takes). `bf16` / `int8`: the opt-in
    /// reduced-precision weights of cached steps (decoder archs: sta, nohist, xattn; actions
    /// within ~5e-3·(1 + max|a|) resp. 1e-2·(1 + max|a|) of f32). `step_mode`: "cached"
    /// (incremental caches, the deployment path) or "exact" (window recompute, the training
    /// semantics; f32 only).
    #[staticmethod]
    #[pyo3(signature = (path, bf16 = false, int8 = false, step_mode = "cached"))]
    fn load(
        py: Python<'_>,
        path: PathBuf,
        bf16: bool,
        int8: bool,
        step_mode: &str,
    ) -> PyResult<PyPolicy> {
        let mode = parse_mode(step_mode)?;
        if bf16 && int8 {
            return Err(value_err("bf16 and int8: choose one"));
        }
        if (bf16 || int8) && mode != StepMode::Cached {
            return Err(value_err(
                "bf16 / int8 apply to cached steps only; use step_mode=\"cached\"",
            ));
        }
        if !path.is_file() {
            return Err(PyFileNotFoundError::new_err(format!(
                "policy checkpoint {} not found",
                path.display()
            )));
        }
        let policy = py
            .detach(|| crosta_models::load_policy(&path))
            .map_err(|e| value_err(format!("loading {}: {e}", path.display())))?;
        Ok(PyPolicy {
            policy,
            id: NEXT_POLICY_ID.fetch_add(1, Ordering::Relaxed),
            mode,
            bf16,
            int8,
        })
    }

    /// A fresh state for `num_envs` environments (all at episode start); `history`: evaluate
    /// with a shorter history K ≤ the trained one.
    #[pyo3(signature = (num_envs, history = None))]
    fn new_state(&self, num_envs: usize, history: Option<usize>) -> PyResult<PyState> {
        use crosta_models::limits::{check, MAX_ENVS};
        if num_envs == 0 {
            return Err(value_err("num_envs: expected at least 1, got 0"));
        }
        check("num_envs", num_envs, MAX_ENVS).map_err(value_err)?;
        let mut st = self
            .policy
            .new_state(num_envs)
            .with_mode(self.mode)
            .with_bf16_weights(self.bf16)
            .with_int8_weights(self.int8);
        if let Some(k) = history {
            st = st.with_history(k).map_err(model_err)?;
        }
        Ok(PyState {
            policy_id: self.id,
            num_envs,
            inner: Mutex::new(st),
        })
    }

    /// Actions `[B, A]` float32 for one observation per env (see the module docs for `obs`);
    /// advances `state`.
    fn step<'py>(
        &self,
        py: Python<'py>,
        state: &PyState,
        obs: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyArray2<f32>>> {
        if state.policy_id != self.id {
            return Err(value_err(
                "state: made by another Policy; use this policy's new_state()",
            ));
        }
        let mut guard = state.inner.try_lock().map_err(|_| {
            PyRuntimeError::new_err("state: another thread is stepping it (or a step panicked)")
        })?;
        let layout = ObsLayout::new(self.policy.spec(), state.num_envs);
        let obs = assemble(&layout, read_obs(py, obs, &layout)?).map_err(value_err)?;
        let policy = &*self.policy;
        let st: &mut EpisodeState = &mut guard;
        let y = py
            .detach(|| with_flushed_denormals(|| policy.step(st, &obs)))
            .map_err(model_err)?;
        let (b, a) = (y.dim(0), y.dim(1));
        let y = numpy::ndarray::Array2::from_shape_vec((b, a), y.into_data())
            .map_err(|e| PyRuntimeError::new_err(format!("actions: {e}")))?;
        Ok(y.into_pyarray(py))
    }

    /// The environment spec the policy was trained for (proprio_dim, extero_dim, cameras, …).
    #[getter]
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let text = serde_json::to_string(self.policy.spec())
            .map_err(|e| PyRuntimeError::new_err(format!("spec: {e}")))?;
        json_to_py(py, &text)
    }

    /// The model configuration (arch, d_model, n_layers, history, …).
    #[getter]
    fn config<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        json_to_py(py, &self.policy.config().to_json())
    }

    /// The weight format of cached steps: "f32", "bf16" or "int8".
    #[getter]
    fn weights(&self) -> &'static str {
        match (self.bf16, self.int8) {
            (_, true) => "int8",
            (true, _) => "bf16",
            _ => "f32",
        }
    }

    /// "cached" or "exact".
    #[getter]
    fn step_mode(&self) -> &'static str {
        match self.mode {
            StepMode::Cached => "cached",
            StepMode::Exact => "exact",
        }
    }

    fn __repr__(&self) -> String {
        let c = self.policy.config();
        format!(
            "crosta.Policy(arch={}, d_model={}, n_layers={}, history={}, step_mode={}, weights={})",
            c.arch.name(),
            c.d_model,
            c.n_layers,
            c.history,
            self.step_mode(),
            self.weights()
        )
    }
}

#[pymethods]
impl PyState {
    /// Number of environments.
    #[getter]
    fn num_envs(&self) -> usize {
        self.num_envs
    }

    /// Steps each env has taken since its episode start.
    #[getter]
    fn steps(&self) -> PyResult<Vec<usize>> {
        let st = self
            .inner
            .try_lock()
            .map_err(|_| PyRuntimeError::new_err("state: another thread is stepping it"))?;
        Ok(st.steps.clone())
    }

    fn __repr__(&self) -> String {
        format!("crosta.State(num_envs={})", self.num_envs)
    }
}

/// The `crosta` module.
#[pymodule]
fn crosta(m: &Bound<'_, PyModule>) -> PyResult<()> {
    init_pool();
    m.add_class::<PyPolicy>()?;
    m.add_class::<PyState>()?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
