//! Running one cell: compare its settings with what its directory holds (re-run from scratch
//! when they changed), train it with periodic validation rollouts (or resume the interrupted
//! training exactly), then evaluate the evaluated checkpoint under every eval variant, keeping
//! each finished variant.

use super::cell::{evaluated_checkpoint, Cell};
use super::data::train_data_dir;
use super::records::{
    changed_keys, read_json, write_json, EvalRecord, EvalResult, TrainRecord, CELL_FILE, EVAL_DIR,
    RUN_DIR, TRAIN_FILE,
};
use super::reuse;
use super::spec::{EvalVariant, Spec};
use super::state::{cell_state, eval_settings, TRAIN_SHARE};
use anyhow::{Context, Result};
use crosta_core::io::SafeFile;
use crosta_models::data::{Dataset, DatasetStats};
use crosta_models::train::{Trainer, ValFn, BEST_CKPT, LAST_CKPT};
use crosta_models::{build_policy, load_policy, ModelError, Policy};
use crosta_sim::eval::{episode_step_limit, evaluate, EvalOptions};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::mpsc::Sender;
use std::time::Instant;

/// Hidden test hooks that stop the run inside a cell, as an interruption would.
#[derive(Clone, Copy, Debug, Default)]
pub struct StopRules {
    /// Stop a cell's training once it reaches this step (its checkpoint is written).
    pub after_steps: Option<usize>,
    /// Stop a cell after this many evaluation variants were finished in this session.
    pub after_evals: Option<usize>,
}

/// How a cell session ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Trained and evaluated under every variant.
    Finished,
    /// Stopped early by a [`StopRules`] hook.
    Stopped,
}

/// What jobs tell the experiment's progress display.
#[derive(Debug)]
pub enum Event {
    /// Job `job` works on cell `cell`, which is `fraction` done; `text` says at what.
    Stage {
        /// Job index.
        job: usize,
        /// Cell index in the spec.
        cell: usize,
        /// Current stage.
        text: String,
        /// Fraction of the cell done.
        fraction: f64,
    },
    /// A line for the log.
    Log(String),
    /// Job `job` ended its session on cell `cell`.
    Ended {
        /// Job index.
        job: usize,
        /// Cell index in the spec.
        cell: usize,
        /// The outcome, or the error as one line.
        outcome: std::result::Result<Outcome, String>,
    },
}

/// Sends a job's events (a dropped receiver is ignored: the run is ending).
pub struct Reporter {
    /// Channel to the display.
    pub tx: Sender<Event>,
    /// Job index.
    pub job: usize,
    /// Cell index.
    pub cell: usize,
}

impl Reporter {
    fn stage(&self, text: String, fraction: f64) {
        let _ = self.tx.send(Event::Stage {
            job: self.job,
            cell: self.cell,
            text,
            fraction,
        });
    }

    fn log(&self, text: String) {
        let _ = self.tx.send(Event::Log(text));
    }
}

/// Runs (or continues) cell `idx` of `spec` in `out` on the current rayon pool.
pub fn run_cell(
    spec: &Spec,
    out: &Path,
    idx: usize,
    stop: StopRules,
    sources: &[PathBuf],
    rep: &Reporter,
) -> Result<Outcome> {
    let cell = &spec.cells[idx];
    let dir = cell.dir(out);
    if cell_state(spec, out, cell).train.is_none() {
        if let Some(src) = reuse::find_trained(spec, cell, sources) {
            reuse::import_trained(&src, &dir, &cell.settings(spec))?;
            rep.log(format!(
                "{}: trained cell copied from {} (same settings)",
                cell.id(),
                src.display()
            ));
        }
    }
    prepare_dir(spec, cell, &dir, rep)?;
    let trained = read_json::<TrainRecord>(&dir.join(TRAIN_FILE)).is_some();
    if !trained && train_cell(spec, out, cell, &dir, stop, rep)?.is_none() {
        return Ok(Outcome::Stopped);
    }
    evaluate_cell(spec, cell, &dir, stop, rep)
}

/// Makes `dir` hold this cell's settings: keeps it when `cell.json` matches, else empties it
/// (saying which settings changed) and writes the new `cell.json`.
fn prepare_dir(spec: &Spec, cell: &Cell, dir: &Path, rep: &Reporter) -> Result<()> {
    let settings = cell.settings(spec);
    let path = dir.join(CELL_FILE);
    if dir.exists() {
        match read_json::<Value>(&path) {
            Some(stored) if stored == settings => return Ok(()),
            Some(stored) => rep.log(format!(
                "{}: settings changed ({}); re-running it from scratch",
                cell.id(),
                changed_keys(&stored, &settings, 6).join(", ")
            )),
            None => rep.log(format!(
                "{}: {} has no readable {CELL_FILE}; starting the cell from scratch",
                cell.id(),
                dir.display()
            )),
        }
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    write_json(&path, &settings)
}

/// Trains the cell to its last step (None if a stop rule ended the session first).
fn train_cell(
    spec: &Spec,
    out: &Path,
    cell: &Cell,
    dir: &Path,
    stop: StopRules,
    rep: &Reporter,
) -> Result<Option<TrainRecord>> {
    let id = cell.id();
    let demo = spec
        .demos
        .iter()
        .find(|d| d.name == cell.demo)
        .expect("cells name spec demos");
    let data_dir = train_data_dir(out, &cell.task, demo);
    let ds = Dataset::open(&data_dir).with_context(|| format!("opening {}", data_dir.display()))?;
    let run_dir = dir.join(RUN_DIR);
    let mut trainer = if run_dir.join(LAST_CKPT).exists() {
        let t = Trainer::resume(&run_dir, &ds)
            .with_context(|| format!("{id}: resuming the training in {}", run_dir.display()))?;
        rep.log(format!("{id}: resuming training at step {}", t.step()));
        t
    } else {
        if run_dir.exists() {
            // Validation or metrics written before the first checkpoint: start over.
            std::fs::remove_dir_all(&run_dir)
                .with_context(|| format!("removing {}", run_dir.display()))?;
        }
        let policy = build_policy(&cell.model, ds.spec(), cell.seed)
            .with_context(|| format!("{id}: building the policy"))?;
        Trainer::new(policy, &ds, cell.train.clone(), &run_dir)
            .with_context(|| format!("{id}: starting the training"))?
    };
    trainer.set_progress(false);
    let total = cell.train.steps;
    let frac = |step: usize| TRAIN_SHARE * step as f64 / total.max(1) as f64;
    let val_opts = spec.validation.as_ref().map(|v| EvalOptions {
        episodes: v.episodes,
        seeds: vec![v.seed],
        num_envs: v.num_envs.unwrap_or(spec.eval.num_envs),
        max_steps: episode_step_limit(&cell.task, ds.spec().max_episode_steps, spec.eval.max_steps),
        step_mode: spec.step_mode,
        bf16_weights: spec.eval.bf16,
        // ManiSkill: the envs in worker processes, one per core (EvalOptions::workers).
        workers: None,
        ..EvalOptions::default()
    });
    let mut validate = |p: &dyn Policy| -> crosta_models::Result<f64> {
        let opts = val_opts.as_ref().expect("called with validation only");
        evaluate(p, &cell.task, opts)
            .map(|r| r.success_rate)
            .map_err(|e| ModelError::InvalidArgument {
                name: "validation".into(),
                detail: e.to_string(),
            })
    };
    let limit = stop.after_steps.map_or(total, |s| s.min(total));
    let every = cell.train.ckpt_every.max(1);
    while trainer.step() < limit {
        let step = trainer.step();
        rep.stage(format!("{id}: training, step {step}/{total}"), frac(step));
        let next = ((step / every + 1) * every).min(limit);
        let val: Option<ValFn<'_>> = match val_opts {
            Some(_) => Some(&mut validate),
            None => None,
        };
        trainer
            .run_until(next, val)
            .with_context(|| format!("{id}: training"))?;
    }
    if trainer.step() < total {
        rep.log(format!(
            "{id}: stopped at step {} (--stop-after-steps)",
            trainer.step()
        ));
        return Ok(None);
    }
    let summary = trainer
        .run_until(total, None)
        .with_context(|| format!("{id}: training"))?;
    let (best_val_success, best_val_step) = if spec.validation.is_some() {
        best_meta(&run_dir.join(BEST_CKPT))?
    } else {
        (None, None)
    };
    let record = TrainRecord {
        steps: summary.steps,
        final_loss: summary.final_loss as f64,
        best_val_success,
        best_val_step,
        train_seconds: summary.elapsed_s,
        threads: rayon::current_num_threads(),
        dataset: DatasetStats::of(&ds),
    };
    write_json(&dir.join(TRAIN_FILE), &record)?;
    rep.log(format!(
        "{id}: trained {} steps, final loss {:.4}{} ({:.0} s)",
        record.steps,
        record.final_loss,
        match (best_val_success, best_val_step) {
            (Some(s), Some(k)) => format!(", best validation {:.0}% at step {k}", 100.0 * s),
            _ => String::new(),
        },
        record.train_seconds
    ));
    Ok(Some(record))
}

/// Validation success and step stored in `best.safetensors`'s metadata.
fn best_meta(path: &Path) -> Result<(Option<f64>, Option<usize>)> {
    let meta = SafeFile::open(path)
        .with_context(|| format!("reading {}", path.display()))?
        .metadata();
    Ok((
        meta.get("val_success").and_then(|s| s.parse().ok()),
        meta.get("step").and_then(|s| s.parse().ok()),
    ))
}

/// Evaluates the cell under every variant not yet finished with the current settings.
fn evaluate_cell(
    spec: &Spec,
    cell: &Cell,
    dir: &Path,
    stop: StopRules,
    rep: &Reporter,
) -> Result<Outcome> {
    let id = cell.id();
    let ckpt_name = match evaluated_checkpoint(spec) {
        "best" => BEST_CKPT,
        _ => LAST_CKPT,
    };
    let ckpt = dir.join(RUN_DIR).join(ckpt_name);
    let mut policy: Option<Box<dyn Policy>> = None;
    let n = spec.eval_variants.len();
    let mut finished_now = 0;
    for (k, &v) in spec.eval_variants.iter().enumerate() {
        let path = dir.join(EVAL_DIR).join(format!("{}.json", v.file_stem()));
        let settings = eval_settings(spec, cell, v);
        if read_json::<EvalRecord>(&path).is_some_and(|r| r.settings == settings) {
            continue;
        }
        let frac = TRAIN_SHARE + (1.0 - TRAIN_SHARE) * k as f64 / n as f64;
        let record = match v {
            EvalVariant::History(h) if h > cell.model.history => EvalRecord {
                variant: v.name(),
                settings,
                skipped: Some(format!(
                    "inference history {h} exceeds the trained history k = {}",
                    cell.model.history
                )),
                result: None,
                threads: rayon::current_num_threads(),
            },
            _ => {
                rep.stage(format!("{id}: evaluating ({})", v.name()), frac);
                if policy.is_none() {
                    if !ckpt.exists() && super::restore::is_restored(dir) {
                        anyhow::bail!(
                            "{id}: restored from a results file without checkpoints, so it cannot \
                             be evaluated under `{}`; delete {} to retrain it",
                            v.name(),
                            dir.display()
                        );
                    }
                    policy = Some(
                        load_policy(&ckpt)
                            .with_context(|| format!("{id}: loading {}", ckpt.display()))?,
                    );
                }
                let p = policy.as_deref().expect("loaded above");
                let result = evaluate_variant(spec, cell, p, v)?;
                rep.log(format!(
                    "{id}: {} success {:.0}% ({} of {} episodes)",
                    v.name(),
                    100.0 * result.success_rate,
                    result.successes,
                    result.episodes
                ));
                EvalRecord {
                    variant: v.name(),
                    settings,
                    skipped: None,
                    result: Some(result),
                    threads: rayon::current_num_threads(),
                }
            }
        };
        write_json(&path, &record)?;
        finished_now += 1;
        if stop.after_evals == Some(finished_now) && k + 1 < n {
            rep.log(format!(
                "{id}: stopped after {finished_now} evaluation(s) (--stop-after-evals)"
            ));
            return Ok(Outcome::Stopped);
        }
    }
    Ok(Outcome::Finished)
}

/// One evaluation of `policy` under variant `v`.
fn evaluate_variant(
    spec: &Spec,
    cell: &Cell,
    policy: &dyn Policy,
    v: EvalVariant,
) -> Result<EvalResult> {
    let opts = EvalOptions {
        episodes: spec.eval.episodes,
        seeds: spec.eval.seeds.clone(),
        num_envs: spec.eval.num_envs,
        max_steps: episode_step_limit(
            &cell.task,
            policy.spec().max_episode_steps,
            spec.eval.max_steps,
        ),
        mask_exteroceptive: v == EvalVariant::Masked,
        history: match v {
            EvalVariant::History(h) => Some(h),
            _ => None,
        },
        step_mode: spec.step_mode,
        bf16_weights: spec.eval.bf16,
        int8_weights: false,
        // ManiSkill: the envs in worker processes, one per core (EvalOptions::workers).
        workers: None,
        ..EvalOptions::default()
    };
    let t0 = Instant::now();
    let r = evaluate(policy, &cell.task, &opts)
        .with_context(|| format!("{}: evaluating ({})", cell.id(), v.name()))?;
    Ok(EvalResult {
        success_rate: r.success_rate,
        successes: r.per_episode.iter().filter(|e| e.success).count(),
        episodes: r.episodes,
        per_seed: r.per_seed,
        grasp_rate: r.grasp_rate,
        failure_counts: r.failure_counts,
        mean_episode_len: r.mean_episode_len,
        history: r.history,
        policy_us_per_step: r.policy_us_per_step,
        env_us_per_step: r.env_us_per_step,
        wall_seconds: t0.elapsed().as_secs_f64(),
    })
}
