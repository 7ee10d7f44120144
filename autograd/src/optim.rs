//! Optimizers matching PyTorch (`AdamW`, `Sgd`), global-norm gradient clipping, a warmup +
//! cosine learning-rate schedule, and checkpoints (params + optimizer state in one file).
//!
//! Optimizer state is stored under the reserved [`OPTIM_PREFIX`] (`optim.exp_avg.<param>`),
//! scalars (type, step counters, hyperparameters) in the safetensors metadata.

use crate::error::{AutogradError, Result};
use crate::params::{Param, ParamStore, PAR_MIN_ELEMENTS};
use crate::params_io::OPTIM_PREFIX;
use crosta_core::io::{SafeFile, SafeWriter, TensorEntry};
use crosta_core::Tensor;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// A first-order optimizer updating a [`ParamStore`] in place from its accumulated gradients.
pub trait Optimizer {
    /// The optimizer's kind as stored in checkpoints (`"adamw"`, `"sgd"`).
    fn kind(&self) -> &'static str;
    /// One update of every parameter that has a gradient (others are skipped, as in PyTorch).
    fn step(&mut self, store: &mut ParamStore);
    /// The current learning rate.
    fn lr(&self) -> f32;
    /// Sets the learning rate (for schedules).
    fn set_lr(&mut self, lr: f32);
    /// The per-parameter state tensors, named `optim.<slot>.<param name>`.
    fn state_tensors(&self, store: &ParamStore) -> Vec<(String, Tensor)>;
    /// Scalar state (kind, step counters, hyperparameters) as `optim.*` metadata entries.
    fn state_metadata(&self, store: &ParamStore) -> BTreeMap<String, String>;
    /// Restores state written by `state_tensors`/`state_metadata` (hyperparameters included,
    /// as PyTorch's `load_state_dict` does). Validates everything before changing anything.
    fn load_state(&mut self, store: &ParamStore, file: &SafeFile) -> Result<()>;
}

fn pstr(file: &SafeFile) -> String {
    file.path().display().to_string()
}

fn state_err(file: &SafeFile, detail: impl Into<String>) -> AutogradError {
    AutogradError::OptimState {
        path: pstr(file),
        detail: detail.into(),
    }
}

fn meta_get<'a>(file: &SafeFile, m: &'a BTreeMap<String, String>, key: &str) -> Result<&'a str> {
    m.get(key)
        .map(String::as_str)
        .ok_or_else(|| AutogradError::Metadata {
            path: pstr(file),
            detail: format!("key '{key}' is missing"),
        })
}

fn meta_parse<T: std::str::FromStr>(
    file: &SafeFile,
    m: &BTreeMap<String, String>,
    key: &str,
) -> Result<T> {
    let s = meta_get(file, m, key)?;
    s.parse().map_err(|_| AutogradError::Metadata {
        path: pstr(file),
        detail: format!(
            "key '{key}' = '{s}' is not a valid {}",
            std::any::type_name::<T>()
        ),
    })
}

/// Checks a hyper-parameter read from a checkpoint: finite and inside `range` (described as
/// `what` in the error, e.g. "in [0, 1)").
fn check_hyper(
    file: &SafeFile,
    key: &str,
    v: f32,
    ok: impl Fn(f32) -> bool,
    what: &str,
) -> Result<()> {
    if v.is_finite() && ok(v) {
        Ok(())
    } else {
        Err(state_err(
            file,
            format!("metadata '{key}' = {v}, expected a finite number {what}"),
        ))
    }
}

/// Checks a loaded state tensor: every value finite, and ≥ 0 when `nonneg` (second moments).
fn check_state_tensor(file: &SafeFile, name: &str, t: &Tensor, nonneg: bool) -> Result<()> {
    let bad = t
        .data()
        .iter()
        .position(|&x| !x.is_finite() || (nonneg && x < 0.0));
    match bad {
        None => Ok(()),
        Some(i) => Err(state_err(
            file,
            format!(
                "tensor '{name}' element {i} is {}, expected a finite number{}",
                t.data()[i],
                if nonneg { " ≥ 0" } else { "" }
            ),
        )),
    }
}

fn check_kind(file: &SafeFile, m: &BTreeMap<String, String>, kind: &str) -> Result<()> {
    let found = meta_get(file, m, "optim.type")?;
    if found != kind {
        return Err(state_err(
            file,
            format!("metadata 'optim.type' is '{found}', the optimizer is '{kind}'"),
        ));
    }
    Ok(())
}

/// Reads the state tensors of `slots` for every parameter of `store`. A parameter has either
/// all slots or none (no state yet). Any other `optim.*` tensor in the file is an error.
fn read_slots(
    file: &SafeFile,
    store: &ParamStore,
    slots: &[&str],
) -> Result<Vec<Option<Vec<Tensor>>>> {
    let mut out = Vec::new();
    let mut known = std::collections::BTreeSet::new();
    for (_, p) in store.iter() {
        let names: Vec<String> = slots
            .iter()
            .map(|s| format!("{OPTIM_PREFIX}{s}.{}", p.name))
            .collect();
        let present: Vec<bool> = names.iter().map(|n| file.contains(n)).collect();
        if present.iter().all(|&b| !b) {
            out.push(None);
            continue;
        }
        let mut ts = Vec::with_capacity(slots.len());
        for (n, &here) in names.iter().zip(&present) {
            if !here {
                return Err(AutogradError::MissingTensor {
                    path: pstr(file),
                    name: n.clone(),
                });
            }
            let shape = file.shape(n)?;
            if shape != p.value.shape() {
                return Err(AutogradError::ShapeMismatch {
                    path: pstr(file),
                    name: n.clone(),
                    expected: p.value.shape().to_vec(),
                    found: shape,
                });
            }
            ts.push(file.f32(n)?);
            known.insert(n.clone());
        }
        out.push(Some(ts));
    }
    for name in file.names() {
        if name.starts_with(OPTIM_PREFIX) && !known.contains(&name) && store.id(&name).is_none() {
            return Err(AutogradError::UnexpectedTensor {
                path: pstr(file),
                name,
            });
        }
    }
    Ok(out)
}

/// `value` mutable (copy-on-write if a graph still shares it) and the gradient, if any.
fn value_and_grad(p: &mut Param) -> Option<(&mut Tensor, &Tensor)> {
    let Param { value, grad, .. } = p;
    let g = grad.as_ref()?;
    Some((Arc::make_mut(value), g))
}

struct AdamState {
    step: u64,
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
}

/// AdamW as `torch.optim.AdamW` (amsgrad off): decoupled decay `p *= 1 - lr·wd`, then the
/// bias-corrected Adam update with per-parameter step counters. Scalars are formed in f64
/// like PyTorch's Python floats; the element-wise math is f32 in PyTorch's operation order.
pub struct AdamW {
    /// Learning rate.
    pub lr: f32,
    /// Coefficients of the running averages of the gradient and its square.
    pub betas: (f32, f32),
    /// Added to the denominator for stability.
    pub eps: f32,
    /// Decoupled weight decay coefficient.
    pub weight_decay: f32,
    steps: u64,
    state: Vec<Option<AdamState>>,
}

impl AdamW {
    /// AdamW with PyTorch's defaults: betas (0.9, 0.999), eps 1e-8, weight decay 0.01.
    pub fn new(lr: f32) -> AdamW {
        AdamW {
            lr,
            betas: (0.9, 0.999),
            eps: 1e-8,
            weight_decay: 0.01,
            steps: 0,
            state: Vec::new(),
        }
    }

    /// Sets the weight decay (builder style).
    pub fn with_weight_decay(mut self, wd: f32) -> AdamW {
        self.weight_decay = wd;
        self
    }

    /// Sets the betas (builder style).
    pub fn with_betas(mut self, b1: f32, b2: f32) -> AdamW {
        self.betas = (b1, b2);
        self
    }

    /// Sets eps (builder style).
    pub fn with_eps(mut self, eps: f32) -> AdamW {
        self.eps = eps;
        self
    }

    /// Number of `step` calls so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// One update with every gradient multiplied by `grad_scale` first: the same result as
    /// scaling the gradients in place (e.g. by [`clip_grad_norm`]) and then stepping, without
    /// the separate pass over them. [`Optimizer::step`] is this with a scale of 1.
    pub fn step_with_grad_scale(&mut self, store: &mut ParamStore, grad_scale: f32) {
        self.steps += 1;
        if self.state.len() < store.len() {
            self.state.resize_with(store.len(), || None);
        }
        let lr = self.lr as f64;
        let (b1, b2) = (self.betas.0 as f64, self.betas.1 as f64);
        let decay = (1.0 - lr * self.weight_decay as f64) as f32;
        let one_m_b1 = (1.0 - b1) as f32;
        let b2f = self.betas.1;
        let one_m_b2 = (1.0 - b2) as f32;
        let eps = self.eps;
        // States first (serially), then the element-wise updates over parameters in parallel:
        // each parameter's update is independent, so results do not depend on the split.
        let mut work: Vec<(&mut Tensor, &Tensor, &mut AdamState)> = Vec::new();
        for ((_, p), slot) in store.iter_mut().zip(self.state.iter_mut()) {
            let Some((value, grad)) = value_and_grad(p) else {
                continue;
            };
            let st = slot.get_or_insert_with(|| AdamState {
                step: 0,
                exp_avg: Tensor::zeros(value.shape()),
                exp_avg_sq: Tensor::zeros(value.shape()),
            });
            st.step += 1;
            work.push((value, grad, st));
        }
        let update = |(value, grad, st): &mut (&mut Tensor, &Tensor, &mut AdamState)| {
            let t = st.step as f64;
            let bc1 = 1.0 - b1.powf(t);
            let bc2 = 1.0 - b2.powf(t);
            let neg_step_size = (-(lr / bc1)) as f32;
            let bc2_sqrt = bc2.sqrt() as f32;
            let AdamState {
                exp_avg,
                exp_avg_sq,
                ..
            } = &mut **st;
            let coefs = AdamCoefs {
                grad_scale,
                decay,
                one_m_b1,
                b2: b2f,
                one_m_b2,
                bc2_sqrt,
                eps,
                neg_step_size,
            };
            adamw_elements(
                value.data_mut(),
                grad.data(),
                exp_avg.data_mut(),
                exp_avg_sq.data_mut(),
                coefs,
            );
        };
        let elements: usize = work.iter().map(|(v, _, _)| v.numel()).sum();
        if elements >= PAR_MIN_ELEMENTS && !crosta_core::threads::in_worker() {
            use rayon::prelude::*;
            work.par_iter_mut().for_each(update);
        } else {
            work.iter_mut().for_each(update);
        }
    }
}

impl Optimizer for AdamW {
    fn kind(&self) -> &'static str {
        "adamw"
    }

    fn step(&mut self, store: &mut ParamStore) {
        self.step_with_grad_scale(store, 1.0);
    }

    fn lr(&self) -> f32 {
        self.lr
    }

    fn set_lr(&mut self, lr: f32) {
        self.lr = lr;
    }

    fn state_tensors(&self, store: &ParamStore) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (id, p) in store.iter() {
            if let Some(Some(st)) = self.state.get(id.0) {
                out.push((
                    format!("{OPTIM_PREFIX}exp_avg.{}", p.name),
                    st.exp_avg.clone(),
                ));
                out.push((
                    format!("{OPTIM_PREFIX}exp_avg_sq.{}", p.name),
                    st.exp_avg_sq.clone(),
                ));
            }
        }
        out
    }

    fn state_metadata(&self, store: &ParamStore) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("optim.type".into(), self.kind().into());
        m.insert("optim.step".into(), self.steps.to_string());
        m.insert("optim.lr".into(), self.lr.to_string());
        m.insert("optim.beta1".into(), self.betas.0.to_string());
        m.insert("optim.beta2".into(), self.betas.1.to_string());
        m.insert("optim.eps".into(), self.eps.to_string());
        m.insert("optim.weight_decay".into(), self.weight_decay.to_string());
        let steps: serde_json::Map<String, serde_json::Value> = store
            .iter()
            .filter_map(|(id, p)| match self.state.get(id.0) {
                Some(Some(st)) => Some((p.name.clone(), serde_json::Value::from(st.step))),
                _ => None,
            })
            .collect();
        m.insert(
            "optim.param_steps".into(),
            serde_json::Value::Object(steps).to_string(),
        );
        m
    }

    fn load_state(&mut self, store: &ParamStore, file: &SafeFile) -> Result<()> {
        let m = file.metadata();
        check_kind(file, &m, self.kind())?;
        let steps: u64 = meta_parse(file, &m, "optim.step")?;
        let lr: f32 = meta_parse(file, &m, "optim.lr")?;
        let b1: f32 = meta_parse(file, &m, "optim.beta1")?;
        let b2: f32 = meta_parse(file, &m, "optim.beta2")?;
        let eps: f32 = meta_parse(file, &m, "optim.eps")?;
        let wd: f32 = meta_parse(file, &m, "optim.weight_decay")?;
        let ps = meta_get(file, &m, "optim.param_steps")?;
        let param_steps: BTreeMap<String, u64> =
            serde_json::from_str(ps).map_err(|e| AutogradError::Metadata {
                path: pstr(file),
                detail: format!("key 'optim.param_steps' is not a JSON map of counts: {e}"),
            })?;
        check_hyper(file, "optim.lr", lr, |v| v >= 0.0, "≥ 0")?;
        check_hyper(
            file,
            "optim.beta1",
            b1,
            |v| (0.0..1.0).contains(&v),
            "in [0, 1)",
        )?;
        check_hyper(
            file,
            "optim.beta2",
            b2,
            |v| (0.0..1.0).contains(&v),
            "in [0, 1)",
        )?;
        check_hyper(file, "optim.eps", eps, |v| v > 0.0, "> 0")?;
        check_hyper(file, "optim.weight_decay", wd, |v| v >= 0.0, "≥ 0")?;
        if let Some((name, &s)) = param_steps.iter().find(|(_, &s)| s == 0 || s > steps) {
            return Err(state_err(
                file,
                format!(
                    "metadata 'optim.param_steps' gives '{name}' {s} steps, expected 1..={steps} (optim.step)"
                ),
            ));
        }
        let slots = read_slots(file, store, &["exp_avg", "exp_avg_sq"])?;
        let mut state = Vec::new();
        for ((_, p), s) in store.iter().zip(slots) {
            let step = param_steps.get(&p.name).copied();
            match (s, step) {
                (None, None) => state.push(None),
                (Some(mut ts), Some(step)) => {
                    let exp_avg_sq = ts.pop().expect("two slots");
                    let exp_avg = ts.pop().expect("two slots");
                    let name = |slot: &str| format!("{OPTIM_PREFIX}{slot}.{}", p.name);
                    check_state_tensor(file, &name("exp_avg"), &exp_avg, false)?;
                    check_state_tensor(file, &name("exp_avg_sq"), &exp_avg_sq, true)?;
                    state.push(Some(AdamState {
                        step,
                        exp_avg,
                        exp_avg_sq,
                    }))
                }
                (Some(_), None) => {
                    return Err(state_err(
                        file,
                        format!("parameter '{}' has moments but no step count", p.name),
                    ))
                }
                (None, Some(_)) => {
                    return Err(AutogradError::MissingTensor {
                        path: pstr(file),
                        name: format!("{OPTIM_PREFIX}exp_avg.{}", p.name),
                    })
                }
            }
        }
        if let Some(name) = param_steps.keys().find(|n| store.id(n).is_none()) {
            return Err(state_err(
                file,
                format!("step count for unknown parameter '{name}'"),
            ));
        }
        self.steps = steps;
        self.lr = lr;
        self.betas = (b1, b2);
        self.eps = eps;
        self.weight_decay = wd;
        self.state = state;
        Ok(())
    }
}

/// SGD as `torch.optim.SGD` with dampening 0 and nesterov off:
/// `d = g + wd·p; buf = momentum·buf + d (buf = d on the first step); p -= lr·buf`.
pub struct Sgd {
    /// Learning rate.
    pub lr: f32,
    /// Momentum factor (0 disables the buffer).
    pub momentum: f32,
    /// L2 penalty added to the gradient.
    pub weight_decay: f32,
    steps: u64,
    bufs: Vec<Option<Tensor>>,
}

impl Sgd {
    /// Plain SGD (no momentum, no weight decay).
    pub fn new(lr: f32) -> Sgd {
        Sgd {
            lr,
            momentum: 0.0,
            weight_decay: 0.0,
            steps: 0,
            bufs: Vec::new(),
        }
    }

    /// Sets the momentum (builder style).
    pub fn with_momentum(mut self, momentum: f32) -> Sgd {
        self.momentum = momentum;
        self
    }

    /// Sets the weight decay (builder style).
    pub fn with_weight_decay(mut self, wd: f32) -> Sgd {
        self.weight_decay = wd;
        self
    }

    /// Number of `step` calls so far.
    pub fn steps(&self) -> u64 {
        self.steps
    }
}

impl Optimizer for Sgd {
    fn kind(&self) -> &'static str {
        "sgd"
    }

    fn step(&mut self, store: &mut ParamStore) {
        self.steps += 1;
        if self.bufs.len() < store.len() {
            self.bufs.resize_with(store.len(), || None);
        }
        let (lr, mom, wd) = (self.lr, self.momentum, self.weight_decay);
        let neg_lr = -lr;
        for (id, p) in store.iter_mut() {
            let Some((value, grad)) = value_and_grad(p) else {
                continue;
            };
            let x = value.data_mut();
            let g = grad.data();
            if mom == 0.0 {
                for (x, &g) in x.iter_mut().zip(g) {
                    let d = if wd != 0.0 { g + wd * *x } else { g };
                    *x += neg_lr * d;
                }
                continue;
            }
            match &mut self.bufs[id.0] {
                slot @ None => {
                    let mut buf = Tensor::zeros(grad.shape());
                    for ((x, &g), b) in x.iter_mut().zip(g).zip(buf.data_mut()) {
                        *b = if wd != 0.0 { g + wd * *x } else { g };
                        *x += neg_lr * *b;
                    }
                    *slot = Some(buf);
                }
                Some(buf) => {
                    for ((x, &g), b) in x.iter_mut().zip(g).zip(buf.data_mut()) {
                        let d = if wd != 0.0 { g + wd * *x } else { g };
                        *b = *b * mom + d;
                        *x += neg_lr * *b;
                    }
                }
            }
        }
    }

    fn lr(&self) -> f32 {
        self.lr
    }

    fn set_lr(&mut self, lr: f32) {
        self.lr = lr;
    }

    fn state_tensors(&self, store: &ParamStore) -> Vec<(String, Tensor)> {
        store
            .iter()
            .filter_map(|(id, p)| match self.bufs.get(id.0) {
                Some(Some(b)) => Some((
                    format!("{OPTIM_PREFIX}momentum_buffer.{}", p.name),
                    b.clone(),
                )),
                _ => None,
            })
            .collect()
    }

    fn state_metadata(&self, _store: &ParamStore) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("optim.type".into(), self.kind().into());
        m.insert("optim.step".into(), self.steps.to_string());
        m.insert("optim.lr".into(), self.lr.to_string());
        m.insert("optim.momentum".into(), self.momentum.to_string());
        m.insert("optim.weight_decay".into(), self.weight_decay.to_string());
        m
    }

    fn load_state(&mut self, store: &ParamStore, file: &SafeFile) -> Result<()> {
        let m = file.metadata();
        check_kind(file, &m, self.kind())?;
        let steps: u64 = meta_parse(file, &m, "optim.step")?;
        let lr: f32 = meta_parse(file, &m, "optim.lr")?;
        let mom: f32 = meta_parse(file, &m, "optim.momentum")?;
        let wd: f32 = meta_parse(file, &m, "optim.weight_decay")?;
        check_hyper(file, "optim.lr", lr, |v| v >= 0.0, "≥ 0")?;
        check_hyper(
            file,
            "optim.momentum",
            mom,
            |v| (0.0..1.0).contains(&v),
            "in [0, 1)",
        )?;
        check_hyper(file, "optim.weight_decay", wd, |v| v >= 0.0, "≥ 0")?;
        let slots = read_slots(file, store, &["momentum_buffer"])?;
        for ((_, p), s) in store.iter().zip(&slots) {
            if let Some(b) = s.as_ref().and_then(|v| v.first()) {
                let name = format!("{OPTIM_PREFIX}momentum_buffer.{}", p.name);
                check_state_tensor(file, &name, b, false)?;
            }
        }
        self.bufs = slots
            .into_iter()
            .map(|s| s.and_then(|mut v| v.pop()))
            .collect();
        self.steps = steps;
        self.lr = lr;
        self.momentum = mom;
        self.weight_decay = wd;
        Ok(())
    }
}

/// The per-step scalars of one parameter's AdamW update.
#[derive(Clone, Copy)]
struct AdamCoefs {
    grad_scale: f32,
    /// `1 − lr·weight_decay` (exactly 1 without decay, and `x·1` is `x`).
    decay: f32,
    one_m_b1: f32,
    b2: f32,
    one_m_b2: f32,
    bc2_sqrt: f32,
    eps: f32,
    neg_step_size: f32,
}

/// AdamW's element-wise update over one parameter. The scalars come by value: captured by
/// reference in a closure, LLVM could not rule out that they alias the slices, reloaded
/// them every element and left the loop scalar.
fn adamw_elements(x: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], c: AdamCoefs) {
    let n = x.len();
    let (g, m, v) = (&g[..n], &mut m[..n], &mut v[..n]);
    for i in 0..n {
        // Clipping's factor, applied here instead of in a pass of its own (`g·1` is `g`, so
        // an unscaled step is unchanged).
        let gi = g[i] * c.grad_scale;
        x[i] *= c.decay;
        // torch lerp (weight < 0.5): m + w·(g − m)
        m[i] += c.one_m_b1 * (gi - m[i]);
        v[i] = v[i] * c.b2 + c.one_m_b2 * (gi * gi);
        let denom = v[i].sqrt() / c.bc2_sqrt + c.eps;
        x[i] += c.neg_step_size * (m[i] / denom);
    }
}

/// Global L2 norm of all gradients. Each parameter's sum of squares is taken in f64 on its
/// own (in parallel over parameters), and those sums are added in parameter order, so the
/// result does not depend on the thread count.
pub fn grad_norm(store: &ParamStore) -> f32 {
    let grads: Vec<&Tensor> = store.iter().filter_map(|(_, p)| p.grad.as_ref()).collect();
    let sum_sq = |g: &&Tensor| -> f64 {
        // Eight f64 lanes, so the loop vectorizes; the tail is added after.
        let mut lanes = [0.0f64; 8];
        let chunks = g.data().chunks_exact(8);
        let tail: f64 = chunks
            .remainder()
            .iter()
            .map(|&x| (x as f64) * (x as f64))
            .sum();
        for c in chunks {
            for (l, &x) in lanes.iter_mut().zip(c) {
                *l += (x as f64) * (x as f64);
            }
        }
        lanes.iter().sum::<f64>() + tail
    };
    let elements: usize = grads.iter().map(|g| g.numel()).sum();
    let sums: Vec<f64> = if elements >= PAR_MIN_ELEMENTS && !crosta_core::threads::in_worker() {
        use rayon::prelude::*;
        grads.par_iter().map(sum_sq).collect()
    } else {
        grads.iter().map(sum_sq).collect()
    };
    sums.iter().sum::<f64>().sqrt() as f32
}

/// The factor `torch.nn.utils.clip_grad_norm_` scales gradients of global norm `norm` by:
/// `max_norm / (norm + 1e-6)` when that is below 1, else 1.
pub fn clip_coefficient(norm: f32, max_norm: f32) -> f32 {
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        coef
    } else {
        1.0
    }
}

/// Scales all gradients so their global L2 norm is at most `max_norm`, like
/// `torch.nn.utils.clip_grad_norm_` ([`clip_coefficient`]). Returns the norm before clipping
/// (check it with `is_finite` to detect blow-ups). [`AdamW::step_with_grad_scale`] applies
/// the same factor inside its update, without this extra pass over the gradients.
pub fn clip_grad_norm(store: &mut ParamStore, max_norm: f32) -> f32 {
    let norm = grad_norm(store);
    let coef = clip_coefficient(norm, max_norm);
    if coef < 1.0 {
        for (_, p) in store.iter_mut() {
            if let Some(g) = p.grad.as_mut() {
                g.data_mut().iter_mut().for_each(|x| *x *= coef);
            }
        }
    }
    norm
}

/// Linear warmup then cosine decay to `min_lr`.
///
/// `lr_at(s)` = `base_lr·(s+1)/warmup_steps` for `s < warmup_steps`, then
/// `min_lr + (base_lr − min_lr)·(1 + cos(π·p))/2` with `p = (s − warmup)/(total − warmup)`,
/// and `min_lr` from `total_steps` on.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WarmupCosine {
    /// Peak learning rate (reached at the end of warmup).
    pub base_lr: f32,
    /// Number of warmup steps (0: start at `base_lr`).
    pub warmup_steps: usize,
    /// Step at which the decay reaches `min_lr`.
    pub total_steps: usize,
    /// Final learning rate.
    pub min_lr: f32,
}

impl WarmupCosine {
    /// The learning rate for (0-based) optimizer step `step`.
    pub fn lr_at(&self, step: usize) -> f32 {
        if step < self.warmup_steps {
            return (self.base_lr as f64 * (step + 1) as f64 / self.warmup_steps as f64) as f32;
        }
        if step >= self.total_steps || self.total_steps <= self.warmup_steps {
            return if step < self.total_steps {
                self.base_lr
            } else {
                self.min_lr
            };
        }
        let p = (step - self.warmup_steps) as f64 / (self.total_steps - self.warmup_steps) as f64;
        let (base, min) = (self.base_lr as f64, self.min_lr as f64);
        (min + (base - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos())) as f32
    }
}

/// Writes parameters, optimizer state and `metadata` to `path` atomically (one file).
/// User metadata keys must not start with `optim.` (reserved for the optimizer).
pub fn save_checkpoint(
    path: impl AsRef<Path>,
    store: &ParamStore,
    optim: &dyn Optimizer,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    if let Some(k) = metadata.keys().find(|k| k.starts_with(OPTIM_PREFIX)) {
        return Err(AutogradError::Metadata {
            path: path.display().to_string(),
            detail: format!(
                "key '{k}' uses the prefix '{OPTIM_PREFIX}' reserved for optimizer state"
            ),
        });
    }
    let state = optim.state_tensors(store);
    let mut w = SafeWriter::new()
        .metadata(metadata)
        .metadata(&optim.state_metadata(store));
    for (_, p) in store.iter() {
        w.add(p.name.clone(), TensorEntry::F32(&p.value));
    }
    for (name, t) in &state {
        w.add(name.clone(), TensorEntry::F32(t));
    }
    Ok(w.write_atomic(path)?)
}

/// Loads a checkpoint written by [`save_checkpoint`] into `store` and `optim` (all or
/// nothing); returns the user metadata (the `optim.*` entries removed).
pub fn load_checkpoint(
    path: impl AsRef<Path>,
    store: &mut ParamStore,
    optim: &mut dyn Optimizer,
) -> Result<BTreeMap<String, String>> {
    let file = SafeFile::open(path)?;
    let values = store.read_params(&file)?;
    optim.load_state(store, &file)?;
    store.apply_params(values);
    let mut m = file.metadata();
    m.retain(|k, _| !k.starts_with(OPTIM_PREFIX));
    Ok(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ParamId;

    fn store_with(values: &[Tensor]) -> ParamStore {
        let mut s = ParamStore::new();
        for (i, v) in values.iter().enumerate() {
            s.add(format!("p{i}"), v.clone());
        }
        s
    }

    fn grad_at(step: usize, i: usize) -> f32 {
        (((step * 31 + i * 17) % 23) as f32 - 11.0) / 7.0
    }

    fn set_grads(s: &mut ParamStore, step: usize) {
        s.zero_grad();
        let n = s.len();
        for k in 0..n {
            let id = ParamId(k);
            let shape = s.value(id).shape().to_vec();
            let g = Tensor::from_fn(&shape, |i| grad_at(step, i + 100 * k));
            s.accumulate_one(id, &g);
        }
    }

    fn init() -> Vec<Tensor> {
        vec![
            Tensor::from_fn(&[2, 3], |i| i as f32 * 0.3 - 0.7),
            Tensor::from_fn(&[4], |i| 1.0 - i as f32 * 0.45),
        ]
    }

    #[test]
    fn optim_adamw_matches_f64_reference() {
        let (lr, b1, b2, eps, wd) = (0.01f64, 0.9f64, 0.999f64, 1e-8f64, 0.05f64);
        let mut s = store_with(&init());
        let mut opt = AdamW::new(lr as f32).with_weight_decay(wd as f32);
        let mut refp: Vec<Vec<f64>> = init()
            .iter()
            .map(|t| t.data().iter().map(|&x| x as f64).collect())
            .collect();
        let mut m: Vec<Vec<f64>> = refp.iter().map(|p| vec![0.0; p.len()]).collect();
        let mut v = m.clone();
        for step in 0..8 {
            set_grads(&mut s, step);
            opt.step(&mut s);
            let t = (step + 1) as f64;
            for k in 0..refp.len() {
                for i in 0..refp[k].len() {
                    let g = grad_at(step, i + 100 * k) as f64;
                    let p = &mut refp[k][i];
                    *p *= 1.0 - lr * wd;
                    m[k][i] = b1 * m[k][i] + (1.0 - b1) * g;
                    v[k][i] = b2 * v[k][i] + (1.0 - b2) * g * g;
                    let mh = m[k][i] / (1.0 - b1.powf(t));
                    let vh = v[k][i] / (1.0 - b2.powf(t));
                    *p -= lr * mh / (vh.sqrt() + eps);
                }
            }
        }
        for (k, r) in refp.iter().enumerate() {
            for (i, &x) in s.value(ParamId(k)).data().iter().enumerate() {
                assert!(
                    (x as f64 - r[i]).abs() < 2e-6,
                    "param {k}[{i}]: {x} vs {}",
                    r[i]
                );
            }
        }
        assert_eq!(opt.steps(), 8);
    }

    #[test]
    fn optim_sgd_matches_f64_reference() {
        for (mom, wd) in [(0.0f64, 0.0f64), (0.9, 0.0), (0.9, 0.1), (0.0, 0.1)] {
            let lr = 0.05f64;
            let mut s = store_with(&init());
            let mut opt = Sgd::new(lr as f32)
                .with_momentum(mom as f32)
                .with_weight_decay(wd as f32);
            let mut refp: Vec<Vec<f64>> = init()
                .iter()
                .map(|t| t.data().iter().map(|&x| x as f64).collect())
                .collect();
            let mut buf: Vec<Vec<f64>> = refp.iter().map(|p| vec![0.0; p.len()]).collect();
            for step in 0..6 {
                set_grads(&mut s, step);
                opt.step(&mut s);
                for k in 0..refp.len() {
                    for i in 0..refp[k].len() {
                        let d = grad_at(step, i + 100 * k) as f64 + wd * refp[k][i];
                        let upd = if mom == 0.0 {
                            d
                        } else {
                            buf[k][i] = if step == 0 { d } else { mom * buf[k][i] + d };
                            buf[k][i]
                        };
                        refp[k][i] -= lr * upd;
                    }
                }
            }
            for (k, r) in refp.iter().enumerate() {
                for (i, &x) in s.value(ParamId(k)).data().iter().enumerate() {
                    assert!(
                        (x as f64 - r[i]).abs() < 2e-5,
                        "mom {mom} wd {wd} param {k}[{i}]: {x} vs {}",
                        r[i]
                    );
                }
            }
        }
    }

    #[test]
    fn optim_params_without_grad_are_skipped() {
        let mut s = store_with(&init());
        let mut opt = AdamW::new(0.1);
        s.accumulate_one(ParamId(0), &Tensor::ones(&[2, 3]));
        opt.step(&mut s);
        assert_eq!(s.value(ParamId(1)), &init()[1]);
        assert_ne!(s.value(ParamId(0)), &init()[0]);
        let names: Vec<String> = opt.state_tensors(&s).into_iter().map(|(n, _)| n).collect();
        assert_eq!(names, vec!["optim.exp_avg.p0", "optim.exp_avg_sq.p0"]);
    }

    #[test]
    fn optim_clip_grad_norm_math() {
        let mut s = store_with(&init());
        s.accumulate_one(
            ParamId(0),
            &Tensor::from_vec(vec![3.0, 0.0, 0.0, 0.0, 0.0, 0.0], &[2, 3]),
        );
        s.accumulate_one(
            ParamId(1),
            &Tensor::from_vec(vec![0.0, 4.0, 0.0, 0.0], &[4]),
        );
        // below the limit: untouched
        let n = clip_grad_norm(&mut s, 10.0);
        assert!((n - 5.0).abs() < 1e-6);
        assert_eq!(s.get(ParamId(0)).grad.as_ref().unwrap().data()[0], 3.0);
        // above: scaled by max/(norm+1e-6)
        let n = clip_grad_norm(&mut s, 1.0);
        assert!((n - 5.0).abs() < 1e-6);
        let c = 1.0 / (5.0 + 1e-6);
        let g0 = s.get(ParamId(0)).grad.as_ref().unwrap().data()[0];
        let g1 = s.get(ParamId(1)).grad.as_ref().unwrap().data()[1];
        assert!((g0 - 3.0 * c).abs() < 1e-6 && (g1 - 4.0 * c).abs() < 1e-6);
        let n2 = clip_grad_norm(&mut s, 100.0);
        assert!((n2 - 1.0).abs() < 1e-5, "{n2}");
        // no grads at all
        let mut e = store_with(&init());
        assert_eq!(clip_grad_norm(&mut e, 1.0), 0.0);
    }

    #[test]
    fn optim_grad_norm_parallel_matches_f64_and_scaled_step_matches_clip_then_step() {
        // Large enough (3 × 2^16 elements) for the parallel paths, with ragged lengths.
        let values = vec![
            Tensor::from_fn(&[300, 257], |i| (i % 97) as f32 * 0.01 - 0.4),
            Tensor::from_fn(&[7], |i| i as f32 * 0.1),
            Tensor::from_fn(&[511, 300], |i| 0.2 - (i % 13) as f32 * 0.03),
        ];
        let mut a = store_with(&values);
        set_grads(&mut a, 3);
        let want: f64 = a
            .iter()
            .flat_map(|(_, p)| p.grad.as_ref().unwrap().data().to_vec())
            .map(|x| (x as f64) * (x as f64))
            .sum::<f64>()
            .sqrt();
        let norm = grad_norm(&a);
        assert!(
            ((norm as f64) - want).abs() < 1e-6 * want,
            "{norm} vs {want}"
        );
        // Clipping in place then stepping == stepping with the factor, bit for bit.
        let mut b = a.clone();
        let (mut oa, mut ob) = (AdamW::new(1e-2), AdamW::new(1e-2));
        for max_norm in [1.0, f32::INFINITY] {
            let mut c = a.clone();
            let n = clip_grad_norm(&mut c, max_norm);
            assert_eq!(n, grad_norm(&b));
            oa.step(&mut c);
            ob.step_with_grad_scale(&mut b, clip_coefficient(n, max_norm));
            for ((_, pc), (_, pb)) in c.iter().zip(b.iter()) {
                assert_eq!(pc.value.data(), pb.value.data(), "max_norm {max_norm}");
            }
            a = c;
            b = a.clone();
            set_grads(&mut a, 4);
            set_grads(&mut b, 4);
        }
        assert!(clip_coefficient(norm, 1.0) < 1.0 && clip_coefficient(0.5, 1.0) == 1.0);
    }

    #[test]
    fn optim_warmup_cosine_schedule() {
        let s = WarmupCosine {
            base_lr: 1.0,
            warmup_steps: 4,
            total_steps: 14,
            min_lr: 0.1,
        };
        assert!((s.lr_at(0) - 0.25).abs() < 1e-7);
        assert!((s.lr_at(3) - 1.0).abs() < 1e-7);
        assert!((s.lr_at(4) - 1.0).abs() < 1e-7);
        assert!((s.lr_at(9) - 0.55).abs() < 1e-6, "{}", s.lr_at(9));
        assert!((s.lr_at(14) - 0.1).abs() < 1e-7);
        assert!((s.lr_at(1000) - 0.1).abs() < 1e-7);
        for i in 4..14 {
            assert!(s.lr_at(i + 1) <= s.lr_at(i));
        }
        let flat = WarmupCosine {
            base_lr: 0.5,
            warmup_steps: 0,
            total_steps: 0,
            min_lr: 0.0,
        };
        assert_eq!(flat.lr_at(0), 0.0);
    }

    fn resume_case(make: &dyn Fn() -> Box<dyn Optimizer>) {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("ckpt.safetensors");
        // straight run
        let mut a = store_with(&init());
        let mut oa = make();
        for step in 0..10 {
            set_grads(&mut a, step);
            if step == 2 {
                a.get_mut(ParamId(1)).grad = None; // a skipped param: per-param steps differ
            }
            oa.step(&mut a);
        }
        // 5 steps, checkpoint, fresh objects, 5 more
        let mut b = store_with(&init());
        let mut ob = make();
        for step in 0..5 {
            set_grads(&mut b, step);
            if step == 2 {
                b.get_mut(ParamId(1)).grad = None;
            }
            ob.step(&mut b);
        }
        let mut meta = BTreeMap::new();
        meta.insert("epoch".to_string(), "5".to_string());
        save_checkpoint(&path, &b, ob.as_ref(), &meta).unwrap();
        let mut c = store_with(&[Tensor::zeros(&[2, 3]), Tensor::zeros(&[4])]);
        let mut oc = make();
        oc.set_lr(123.0);
        let m = load_checkpoint(&path, &mut c, oc.as_mut()).unwrap();
        assert_eq!(m, meta);
        assert_eq!(oc.lr(), ob.lr());
        for step in 5..10 {
            set_grads(&mut c, step);
            oc.step(&mut c);
        }
        for k in 0..2 {
            let (x, y) = (a.value(ParamId(k)).data(), c.value(ParamId(k)).data());
            assert!(
                x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()),
                "{}: param {k} differs after resume: {x:?} vs {y:?}",
                oa.kind()
            );
        }
    }

    #[test]
    fn optim_exact_resume_adamw_and_sgd() {
        resume_case(&|| Box::new(AdamW::new(0.01)));
        resume_case(&|| Box::new(Sgd::new(0.05).with_momentum(0.9).with_weight_decay(0.01)));
    }

    #[test]
    fn optim_checkpoint_errors() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("ckpt.safetensors");
        let mut s = store_with(&init());
        let mut adam = AdamW::new(0.01);
        set_grads(&mut s, 0);
        adam.step(&mut s);
        save_checkpoint(&path, &s, &adam, &BTreeMap::new()).unwrap();
        // wrong optimizer kind; the store stays untouched (all or nothing)
        let mut fresh = store_with(&[Tensor::zeros(&[2, 3]), Tensor::zeros(&[4])]);
        let mut sgd = Sgd::new(0.1);
        let e = load_checkpoint(&path, &mut fresh, &mut sgd).unwrap_err();
        assert!(
            e.to_string().contains("adamw") && e.to_string().contains("sgd"),
            "{e}"
        );
        assert_eq!(fresh.value(ParamId(0)), &Tensor::zeros(&[2, 3]));
        // the params-only loader accepts the checkpoint (optim.* tolerated)
        let mut p = store_with(&[Tensor::zeros(&[2, 3]), Tensor::zeros(&[4])]);
        p.load(&path).unwrap();
        assert_eq!(p.value(ParamId(0)), s.value(ParamId(0)));
        // a store missing a param: the optimizer state for it is unexpected
        let mut one = ParamStore::new();
        one.add("p0", Tensor::zeros(&[2, 3]));
        let mut a2 = AdamW::new(0.01);
        let e = a2
            .load_state(&one, &SafeFile::open(&path).unwrap())
            .unwrap_err();
        assert!(matches!(e, AutogradError::UnexpectedTensor { .. }), "{e}");
        // reserved user metadata key
        let mut bad = BTreeMap::new();
        bad.insert("optim.x".to_string(), "1".to_string());
        assert!(save_checkpoint(&path, &s, &adam, &bad).is_err());
        // a params-only file has no optimizer metadata
        let q = d.path().join("params.safetensors");
        s.save(&q, &BTreeMap::new()).unwrap();
        let e = load_checkpoint(&q, &mut fresh, &mut AdamW::new(0.1)).unwrap_err();
        assert!(e.to_string().contains("optim.type"), "{e}");
    }

    #[test]
    fn optim_load_validates_state() {
        let d = tempfile::tempdir().unwrap();
        let path = d.path().join("ckpt.safetensors");
        let mut s = store_with(&init());
        let mut adam = AdamW::new(0.01);
        for step in 0..3 {
            set_grads(&mut s, step);
            adam.step(&mut s);
        }
        save_checkpoint(&path, &s, &adam, &BTreeMap::new()).unwrap();
        let file = SafeFile::open(&path).unwrap();
        let meta = file.metadata();
        let tensors: Vec<(String, Tensor)> = file
            .names()
            .iter()
            .map(|n| (n.clone(), file.f32(n).unwrap()))
            .collect();
        drop(file);
        // (what to change, a needle of the error)
        type Edit = Box<dyn Fn(&mut BTreeMap<String, String>, &mut Vec<(String, Tensor)>)>;
        let set = |k: &'static str, v: &'static str| -> Edit {
            Box::new(move |m, _| {
                m.insert(k.into(), v.into());
            })
        };
        let cases: Vec<(Edit, &str)> = vec![
            (set("optim.beta1", "1.5"), "optim.beta1"),
            (set("optim.beta2", "1"), "optim.beta2"),
            (set("optim.eps", "-1"), "optim.eps"),
            (set("optim.eps", "0"), "optim.eps"),
            (set("optim.lr", "NaN"), "optim.lr"),
            (set("optim.weight_decay", "-inf"), "optim.weight_decay"),
            (
                set(
                    "optim.param_steps",
                    r#"{"p0": 18446744073709551615, "p1": 3}"#,
                ),
                "param_steps",
            ),
            (
                set("optim.param_steps", r#"{"p0": 4, "p1": 3}"#),
                "param_steps",
            ),
            (
                set("optim.param_steps", r#"{"p0": 0, "p1": 3}"#),
                "param_steps",
            ),
            (
                Box::new(|_, t| {
                    let v = &mut t
                        .iter_mut()
                        .find(|(n, _)| n == "optim.exp_avg_sq.p0")
                        .unwrap()
                        .1;
                    v.data_mut()[2] = -v.data()[2] - 1e-6;
                }),
                "optim.exp_avg_sq.p0",
            ),
            (
                Box::new(|_, t| {
                    let v = &mut t
                        .iter_mut()
                        .find(|(n, _)| n == "optim.exp_avg.p1")
                        .unwrap()
                        .1;
                    v.data_mut()[0] = f32::NAN;
                }),
                "optim.exp_avg.p1",
            ),
        ];
        for (i, (edit, needle)) in cases.iter().enumerate() {
            let (mut m, mut t) = (meta.clone(), tensors.clone());
            edit(&mut m, &mut t);
            let mut w = SafeWriter::new().metadata(&m);
            for (n, x) in &t {
                w.add(n.clone(), TensorEntry::F32(x));
            }
            let p = d.path().join(format!("bad{i}.safetensors"));
            w.write_atomic(&p).unwrap();
            let mut fresh = store_with(&init());
            let mut opt = AdamW::new(0.01);
            let e = load_checkpoint(&p, &mut fresh, &mut opt)
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "case {i}: {e}");
            assert_eq!(
                fresh.value(ParamId(0)),
                &init()[0],
                "case {i}: store changed"
            );
        }
        // SGD: momentum in [0, 1), finite buffers.
        let mut sgd = Sgd::new(0.1).with_momentum(0.9);
        set_grads(&mut s, 0);
        sgd.step(&mut s);
        save_checkpoint(&path, &s, &sgd, &BTreeMap::new()).unwrap();
        let f = SafeFile::open(&path).unwrap();
        let mut m = f.metadata();
        m.insert("optim.momentum".into(), "1.5".into());
        let t: Vec<(String, Tensor)> = f
            .names()
            .iter()
            .map(|n| (n.clone(), f.f32(n).unwrap()))
            .collect();
        let mut w = SafeWriter::new().metadata(&m);
        for (n, x) in &t {
            w.add(n.clone(), TensorEntry::F32(x));
        }
        let p = d.path().join("sgd.safetensors");
        w.write_atomic(&p).unwrap();
        let e = load_checkpoint(&p, &mut store_with(&init()), &mut Sgd::new(0.1)).unwrap_err();
        assert!(e.to_string().contains("optim.momentum"), "{e}");
    }
}
