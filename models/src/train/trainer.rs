//! The training loop: windows → batches → data-parallel steps → metrics, validation, best and
//! last checkpoints (atomic), exact resume from `last.safetensors`, NaN/Inf detection.
//!
//! `last.safetensors` is a policy checkpoint in [`save_policy`]'s format (so [`load_policy`]
//! reads it) plus AdamW state (`optim.*` tensors and metadata) and the trainer's state
//! (`train.state`, `train.config` JSON metadata). All randomness is a pure function of
//! (seed, step), so resuming needs only the step counter: a resumed run reproduces the
//! straight run bitwise (same thread count). Without a validation callback, "best" is the
//! lowest mean training loss over a validation interval.
//!
//! Normalization ([`TrainConfig::normalize`], on by default): a fresh run wraps the policy in
//! a [`NormalizedPolicy`] with the dataset's statistics; the loss is then the MSE in
//! normalized action units (see [`train_step`]). Checkpoints carry the statistics and a
//! resumed run uses the stored ones.
//!
//! [`load_policy`]: crate::checkpoint::load_policy

use super::batch::TrainData;
use super::config::TrainConfig;
use super::metrics::{MetricsLog, MetricsRecord, Progress};
use super::plot::write_curves;
use super::sampler::WindowSampler;
use super::step::train_step;
use crate::checkpoint::{first_non_finite, first_non_finite_in, normalizer_tensors};
use crate::checkpoint::{policy_from, read_policy_meta, save_policy};
use crate::checkpoint::{POLICY_FORMAT, POLICY_FORMAT_VERSION};
use crate::data::Dataset;
use crate::error::{io_err, pstr, ModelError, Result};
use crate::normalized_policy::NormalizedPolicy;
use crate::policy::Policy;
use crosta_autograd::{AdamW, Optimizer};
use crosta_core::io::{SafeFile, SafeWriter, TensorEntry};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// File name of the resumable checkpoint in a run directory.
pub const LAST_CKPT: &str = "last.safetensors";
/// File name of the best checkpoint (policy only) in a run directory.
pub const BEST_CKPT: &str = "best.safetensors";
/// File name of the loss / success-rate chart in a run directory.
pub const CURVES_FILE: &str = "curves.png";
/// Metadata key of the trainer state JSON in `last.safetensors`.
pub const STATE_KEY: &str = "train.state";
/// Metadata key of the [`TrainConfig`] JSON in `last.safetensors`.
pub const CONFIG_KEY: &str = "train.config";

/// A validation callback: runs the policy (e.g. rollouts) and returns its success rate.
pub type ValFn<'a> = &'a mut dyn FnMut(&dyn Policy) -> Result<f64>;

/// What a finished (or stopped) run reports.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainSummary {
    /// Optimizer steps completed (over all sessions).
    pub steps: usize,
    /// Loss of the last step.
    pub final_loss: f32,
    /// Best validation success rate (None without a callback).
    pub best_val: Option<f64>,
    /// Training seconds over all sessions.
    pub elapsed_s: f64,
    /// Steps per second of this session.
    pub steps_per_s: f64,
}

/// Everything besides parameters and optimizer state that an exact resume needs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct TrainState {
    /// Steps completed.
    step: usize,
    /// Epoch of the next sample (informational: derived from step, batch and windows).
    epoch: u64,
    /// Position of the next sample in its epoch's permutation (informational).
    epoch_pos: u64,
    /// Windows per epoch of the dataset trained on (checked on resume).
    windows: usize,
    elapsed_s: f64,
    best_val: Option<f64>,
    best_loss: Option<f64>,
    last_loss: Option<f32>,
    log_sum: f64,
    log_n: usize,
    val_sum: f64,
    val_n: usize,
}

impl TrainState {
    /// Checks a state read from a checkpoint: counts in range, sums finite, `step` equal to
    /// the checkpoint's `step` metadata (`step_meta`).
    fn check(&self, step_meta: &str) -> std::result::Result<(), String> {
        crate::limits::check("step", self.step, crate::limits::MAX_STEPS)?;
        if step_meta != self.step.to_string() {
            return Err(format!(
                "step {} differs from the checkpoint's 'step' metadata '{step_meta}'",
                self.step
            ));
        }
        if self.windows == 0 {
            return Err("windows is 0, expected ≥ 1".into());
        }
        let finite = [
            ("elapsed_s", Some(self.elapsed_s)),
            ("best_val", self.best_val),
            ("best_loss", self.best_loss),
            ("last_loss", self.last_loss.map(f64::from)),
            ("log_sum", Some(self.log_sum)),
            ("val_sum", Some(self.val_sum)),
        ];
        if let Some((f, v)) = finite
            .iter()
            .find(|(_, v)| v.is_some_and(|v| !v.is_finite()))
        {
            return Err(format!(
                "{f} is {}, expected a finite number",
                v.unwrap_or(0.0)
            ));
        }
        if self.log_n > self.step || self.val_n > self.step {
            return Err(format!(
                "log_n {} / val_n {} exceed the step {}",
                self.log_n, self.val_n, self.step
            ));
        }
        Ok(())
    }
}

/// A training window must hold the model's whole history window W(t) (k+1 steps), else the
/// model never trains on the lags it is stepped with.
fn check_window_covers_history(mcfg: &crate::config::ModelConfig, cfg: &TrainConfig) -> Result<()> {
    let need = mcfg.history + 1;
    if cfg.window_len < need {
        return Err(ModelError::InvalidArgument {
            name: "window_len".into(),
            detail: format!(
                "train config: --window-len {} is shorter than the model's window k+1 = {need} (history {}); use --window-len ≥ {need} or a smaller history",
                cfg.window_len, mcfg.history
            ),
        });
    }
    Ok(())
}

/// [`crate::limits::check_training_size`] for `cfg`'s batch, as a `batch` argument error.
fn check_training_size(
    mcfg: &crate::config::ModelConfig,
    spec: &crosta_core::EnvSpec,
    cfg: &TrainConfig,
) -> Result<()> {
    crate::limits::check_training_size(mcfg, spec, cfg.batch, cfg.window_len).map_err(|d| {
        ModelError::InvalidArgument {
            name: "batch".into(),
            detail: d,
        }
    })
}

/// Removes `last.safetensors.tmp-*` / `best.safetensors.tmp-*` left by a killed run (the
/// atomic writers' temporary files; the real files are complete or absent).
fn remove_stale_temp_files(run_dir: &Path) {
    let Ok(entries) = std::fs::read_dir(run_dir) else {
        return;
    };
    for e in entries.flatten() {
        let name = e.file_name();
        let name = name.to_string_lossy();
        let ours = [LAST_CKPT, BEST_CKPT]
            .iter()
            .any(|c| name.starts_with(&format!("{c}.tmp-")));
        if ours && e.path().is_file() {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// A training run over one dataset, writing into one run directory.
pub struct Trainer<'d> {
    policy: Box<dyn Policy>,
    opt: AdamW,
    data: TrainData<'d>,
    sampler: WindowSampler,
    cfg: TrainConfig,
    masking: bool,
    run_dir: PathBuf,
    state: TrainState,
    metrics: MetricsLog,
    loss_curve: Vec<(f64, f64)>,
    val_curve: Vec<(f64, f64)>,
}

/// True when `step` is a multiple of `n` (`is_multiple_of` is newer than the MSRV, 1.85).
#[allow(clippy::manual_is_multiple_of)]
fn every(step: usize, n: usize) -> bool {
    step % n == 0
}

fn ckpt_err(path: &Path, detail: String) -> ModelError {
    ModelError::Checkpoint {
        path: pstr(path),
        detail,
    }
}

impl<'d> Trainer<'d> {
    /// A fresh run of `policy` on `dataset` into `run_dir` (created; must not hold a run).
    /// Refuses a dataset whose spec does not fit the policy's, listing the differences.
    /// With `cfg.normalize` the policy is wrapped in a [`NormalizedPolicy`] with the
    /// dataset's statistics (a policy that carries a normalizer already keeps its own).
    pub fn new(
        policy: Box<dyn Policy>,
        dataset: &'d Dataset,
        cfg: TrainConfig,
        run_dir: impl AsRef<Path>,
    ) -> Result<Trainer<'d>> {
        let run_dir = run_dir.as_ref().to_path_buf();
        let mut cfg = cfg;
        cfg.validate()?;
        cfg.threads = cfg.resolved_threads();
        dataset.check_compatible(policy.spec())?;
        check_window_covers_history(policy.config(), &cfg)?;
        check_training_size(policy.config(), policy.spec(), &cfg)?;
        if run_dir.join(LAST_CKPT).exists() {
            return Err(ModelError::InvalidArgument {
                name: "run_dir".into(),
                detail: format!(
                    "{} already holds a training run ({LAST_CKPT}); resume it or choose another directory",
                    pstr(&run_dir)
                ),
            });
        }
        let metrics_path = run_dir.join(super::metrics::METRICS_FILE);
        if std::fs::metadata(&metrics_path).is_ok_and(|m| m.len() > 0) {
            return Err(ModelError::InvalidArgument {
                name: "run_dir".into(),
                detail: format!(
                    "{} holds a metrics.jsonl but no {LAST_CKPT} (not a resumable run); choose another directory or remove it",
                    pstr(&run_dir)
                ),
            });
        }
        std::fs::create_dir_all(&run_dir).map_err(|e| io_err(&run_dir, e))?;
        remove_stale_temp_files(&run_dir);
        let data = TrainData::load(dataset)?;
        let policy: Box<dyn Policy> = if cfg.normalize && policy.normalizer().is_none() {
            Box::new(NormalizedPolicy::new(policy, data.normalizer()?)?)
        } else {
            policy
        };
        let sampler = WindowSampler::new(&data.lens(), cfg.window_len, cfg.seed)?;
        let (metrics, _) = MetricsLog::open(&run_dir, 0)?;
        let opt = AdamW::new(cfg.lr).with_weight_decay(cfg.weight_decay);
        let masking = cfg.masking_for(policy.config().arch);
        let state = TrainState {
            step: 0,
            epoch: 0,
            epoch_pos: 0,
            windows: sampler.len(),
            elapsed_s: 0.0,
            best_val: None,
            best_loss: None,
            last_loss: None,
            log_sum: 0.0,
            log_n: 0,
            val_sum: 0.0,
            val_n: 0,
        };
        Ok(Trainer {
            policy,
            opt,
            data,
            sampler,
            cfg,
            masking,
            run_dir,
            state,
            metrics,
            loss_curve: Vec::new(),
            val_curve: Vec::new(),
        })
    }

    /// Continues the run in `run_dir` from its `last.safetensors` (policy, optimizer, step,
    /// best so far, config). `metrics.jsonl` is cut back to the checkpoint's step.
    pub fn resume(run_dir: impl AsRef<Path>, dataset: &'d Dataset) -> Result<Trainer<'d>> {
        let run_dir = run_dir.as_ref().to_path_buf();
        let path = run_dir.join(LAST_CKPT);
        if !path.exists() {
            return Err(ckpt_err(
                &path,
                "not found: nothing to resume (start a new run instead)".into(),
            ));
        }
        let file = SafeFile::open(&path)?;
        let (mcfg, spec, meta) = read_policy_meta(&file)?;
        let get = |k: &str| {
            meta.get(k).ok_or_else(|| {
                ckpt_err(
                    &path,
                    format!(
                        "metadata key '{k}' is missing (a policy file, not a training checkpoint?)"
                    ),
                )
            })
        };
        let mut cfg: TrainConfig = crate::json_object::parse(get(CONFIG_KEY)?)
            .map_err(|e| ckpt_err(&path, format!("metadata '{CONFIG_KEY}' is invalid: {e}")))?;
        cfg.validate()
            .map_err(|e| ckpt_err(&path, format!("metadata '{CONFIG_KEY}': {e}")))?;
        let state: TrainState = crate::json_object::parse(get(STATE_KEY)?)
            .map_err(|e| ckpt_err(&path, format!("metadata '{STATE_KEY}' is invalid: {e}")))?;
        state
            .check(get("step")?)
            .map_err(|e| ckpt_err(&path, format!("metadata '{STATE_KEY}': {e}")))?;
        check_training_size(&mcfg, &spec, &cfg)
            .map_err(|e| ckpt_err(&path, format!("metadata '{CONFIG_KEY}': {e}")))?;
        // The stored statistics, never recomputed ones: the run continues exactly. A run from
        // before normalization existed has none (its config lacks the field: default on).
        let policy = policy_from(&file, &mcfg, &spec)?;
        cfg.normalize = policy.normalizer().is_some();
        let mut opt = AdamW::new(cfg.lr).with_weight_decay(cfg.weight_decay);
        opt.load_state(policy.params(), &file)?;
        if opt.steps() > state.step as u64 {
            return Err(ckpt_err(
                &path,
                format!(
                    "metadata 'optim.step' = {} exceeds the trainer's step {} (one update per step at most)",
                    opt.steps(),
                    state.step
                ),
            ));
        }
        dataset.check_compatible(policy.spec())?;
        let data = TrainData::load(dataset)?;
        let sampler = WindowSampler::new(&data.lens(), cfg.window_len, cfg.seed)?;
        if sampler.len() != state.windows {
            return Err(ModelError::InvalidArgument {
                name: "dataset".into(),
                detail: format!(
                    "{} has {} training windows, the run in {} was trained on {}: not the same dataset",
                    pstr(dataset.dir()),
                    sampler.len(),
                    pstr(&run_dir),
                    state.windows
                ),
            });
        }
        remove_stale_temp_files(&run_dir);
        let (metrics, kept) = MetricsLog::open(&run_dir, state.step)?;
        let loss_curve = kept.iter().map(|r| (r.step as f64, r.loss)).collect();
        let val_curve = kept
            .iter()
            .filter_map(|r| r.val_success.map(|v| (r.step as f64, v)))
            .collect();
        let masking = cfg.masking_for(policy.config().arch);
        Ok(Trainer {
            policy,
            opt,
            data,
            sampler,
            cfg,
            masking,
            run_dir,
            state,
            metrics,
            loss_curve,
            val_curve,
        })
    }

    /// Changes the total step count (e.g. to extend a resumed run; the cosine schedule, if
    /// any, stretches with it). Must not be below the steps already done.
    pub fn set_total_steps(&mut self, steps: usize) -> Result<()> {
        if steps < self.state.step || steps == 0 {
            return Err(ModelError::InvalidArgument {
                name: "steps".into(),
                detail: format!(
                    "must be ≥ 1 and ≥ the {} steps already done, found {steps}",
                    self.state.step
                ),
            });
        }
        self.cfg.steps = steps;
        Ok(())
    }

    /// Changes the data-parallel chunk count (0 = pool size); results then differ from a
    /// run with another count by rounding only.
    pub fn set_threads(&mut self, threads: usize) {
        self.cfg.threads = threads;
        self.cfg.threads = self.cfg.resolved_threads();
    }

    /// Turns the stderr progress line on or off.
    pub fn set_progress(&mut self, on: bool) {
        self.cfg.progress = on;
    }

    /// The policy being trained.
    pub fn policy(&self) -> &dyn Policy {
        &*self.policy
    }

    /// The trained policy, consuming the trainer.
    pub fn into_policy(self) -> Box<dyn Policy> {
        self.policy
    }

    /// The configuration in effect (threads resolved).
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Whether temporal masking is applied.
    pub fn masking(&self) -> bool {
        self.masking
    }

    /// Steps completed so far.
    pub fn step(&self) -> usize {
        self.state.step
    }

    /// Windows per epoch.
    pub fn windows_per_epoch(&self) -> usize {
        self.sampler.len()
    }

    /// The run directory.
    pub fn run_dir(&self) -> &Path {
        &self.run_dir
    }

    /// Trains until `cfg.steps`, validating with `val` (see [`Trainer::run_until`]).
    pub fn run(&mut self, val: Option<ValFn<'_>>) -> Result<TrainSummary> {
        let end = self.cfg.steps;
        self.run_until(end, val)
    }

    /// Trains until `min(stop_at, cfg.steps)` steps are done, then writes `last.safetensors`
    /// (a graceful stop; [`Trainer::resume`] continues exactly). Validation runs every
    /// `val_every` steps and at the last step; checkpoints every `ckpt_every` steps. On a
    /// non-finite loss or gradient it returns an error naming the step, and the checkpoints
    /// on disk stay those of the last good state.
    pub fn run_until(
        &mut self,
        stop_at: usize,
        mut val: Option<ValFn<'_>>,
    ) -> Result<TrainSummary> {
        let end = stop_at.min(self.cfg.steps);
        let mut progress = Progress::new(self.cfg.progress, self.state.step);
        let t0 = Instant::now();
        let base_elapsed = self.state.elapsed_s;
        let start_step = self.state.step;
        let l = self.cfg.window_len;
        let mask = self.masking.then_some((self.cfg.seed, self.cfg.mask_prob));
        while self.state.step < end {
            let s = self.state.step;
            let samples = self.sampler.batch(s, self.cfg.batch);
            let batch = self.data.assemble(&samples, l, mask)?;
            let lr = self.cfg.lr_at(s);
            let stats = match train_step(
                &mut *self.policy,
                &mut self.opt,
                &batch,
                self.cfg.threads,
                self.cfg.clip,
                lr,
                s + 1,
            ) {
                Ok(st) => st,
                Err(e) => {
                    progress.finish();
                    return Err(e);
                }
            };
            let st = &mut self.state;
            st.step = s + 1;
            st.elapsed_s = base_elapsed + t0.elapsed().as_secs_f64();
            let g = st.step as u64 * self.cfg.batch as u64;
            st.epoch = g / st.windows as u64;
            st.epoch_pos = g % st.windows as u64;
            st.last_loss = Some(stats.loss);
            st.log_sum += stats.loss as f64;
            st.log_n += 1;
            st.val_sum += stats.loss as f64;
            st.val_n += 1;
            let step = st.step;
            let done = step == self.cfg.steps;
            let mut val_success = None;
            let validated = every(step, self.cfg.val_every) || done;
            if validated {
                val_success = self.validate(&mut val)?;
            }
            if every(step, self.cfg.log_every) || done || validated {
                let st = &mut self.state;
                let rec = MetricsRecord {
                    step,
                    loss: st.log_sum / st.log_n.max(1) as f64,
                    lr: lr as f64,
                    grad_norm: stats.grad_norm as f64,
                    elapsed_s: st.elapsed_s,
                    val_success,
                };
                st.log_sum = 0.0;
                st.log_n = 0;
                self.loss_curve.push((step as f64, rec.loss));
                if let Some(v) = val_success {
                    self.val_curve.push((step as f64, v));
                }
                self.metrics.append(&rec)?;
            }
            if validated {
                write_curves(
                    &self.run_dir.join(CURVES_FILE),
                    &self.loss_curve,
                    &self.val_curve,
                )?;
            }
            if every(step, self.cfg.ckpt_every) || step == end {
                self.save_last()?;
            }
            progress.update(step, self.cfg.steps, stats.loss);
        }
        progress.finish();
        if self.state.step > start_step || !self.loss_curve.is_empty() {
            write_curves(
                &self.run_dir.join(CURVES_FILE),
                &self.loss_curve,
                &self.val_curve,
            )?;
        }
        Ok(TrainSummary {
            steps: self.state.step,
            final_loss: self.state.last_loss.unwrap_or(f32::NAN),
            best_val: self.state.best_val,
            elapsed_s: self.state.elapsed_s,
            steps_per_s: progress.rate(self.state.step),
        })
    }

    /// Runs validation (or the training-loss stand-in) and keeps `best.safetensors`.
    fn validate(&mut self, val: &mut Option<ValFn<'_>>) -> Result<Option<f64>> {
        let step = self.state.step;
        let mut meta = BTreeMap::new();
        meta.insert("step".to_string(), step.to_string());
        let result = match val {
            Some(cb) => {
                let sr = cb(&*self.policy).map_err(|e| ModelError::Training {
                    step,
                    detail: format!("validation failed: {e}"),
                })?;
                if !sr.is_finite() {
                    return Err(ModelError::Training {
                        step,
                        detail: format!("validation returned a non-finite success rate {sr}"),
                    });
                }
                if self.state.best_val.is_none_or(|b| sr > b) {
                    self.state.best_val = Some(sr);
                    meta.insert("best_metric".into(), "val_success".into());
                    meta.insert("val_success".into(), sr.to_string());
                    save_policy(self.run_dir.join(BEST_CKPT), &*self.policy, &meta)?;
                }
                Some(sr)
            }
            None => {
                let m = self.state.val_sum / self.state.val_n.max(1) as f64;
                if self.state.val_n > 0 && self.state.best_loss.is_none_or(|b| m < b) {
                    self.state.best_loss = Some(m);
                    meta.insert("best_metric".into(), "train_loss".into());
                    meta.insert("train_loss".into(), m.to_string());
                    save_policy(self.run_dir.join(BEST_CKPT), &*self.policy, &meta)?;
                }
                None
            }
        };
        self.state.val_sum = 0.0;
        self.state.val_n = 0;
        Ok(result)
    }

    /// Writes `last.safetensors` atomically: policy format + optimizer + trainer state.
    fn save_last(&self) -> Result<()> {
        let policy = &*self.policy;
        let store = policy.params();

        let spec = serde_json::to_string(policy.spec()).expect("EnvSpec serializes");
        let state = serde_json::to_string(&self.state).expect("TrainState serializes");
        let optim_tensors = self.opt.state_tensors(store);
        let optim_named = optim_tensors.iter().map(|(n, t)| (n.as_str(), t));
        if let Some(bad) = first_non_finite(policy).or_else(|| first_non_finite_in(optim_named)) {
            return Err(ModelError::Training {
                step: self.state.step,
                detail: format!("{LAST_CKPT} not written: {bad}"),
            });
        }
        let mut w = SafeWriter::new()
            .metadata(&self.opt.state_metadata(store))
            .meta("format", POLICY_FORMAT)
            .meta("format_version", POLICY_FORMAT_VERSION)
            .meta("config", policy.config().to_json())
            .meta("env_spec", spec)
            .meta(CONFIG_KEY, self.cfg.to_json())
            .meta(STATE_KEY, state)
            .meta("step", self.state.step.to_string());
        for (_, p) in store.iter() {
            w.add(p.name.clone(), TensorEntry::F32(&p.value));
        }
        for (name, t) in &optim_tensors {
            w.add(name.clone(), TensorEntry::F32(t));
        }
        let norm_tensors = normalizer_tensors(policy);
        for (name, t) in &norm_tensors {
            w.add(name.clone(), TensorEntry::F32(t));
        }
        w.write_atomic(self.run_dir.join(LAST_CKPT))?;
        Ok(())
    }
}
