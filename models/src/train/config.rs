//! The trainer's configuration (`TrainConfig`): optimizer, schedule, windows, temporal
//! masking, data parallelism, checkpoint/validation/log cadence; serde with defaults.

use crate::config::Arch;
use crate::error::{ModelError, Result};
use serde::{Deserialize, Serialize};

/// Training settings. Every field has a default (see [`TrainConfig::default`]), so a JSON or
/// TOML file only needs the fields it changes.
///
/// Defaults and why: AdamW with PyTorch's betas/eps, lr 8e-5 and batch 16 (paper table),
/// weight decay 0.01 (PyTorch's AdamW default; the paper states no other value), gradient
/// clipping at global norm 1.0, constant lr (no warmup, no cosine), windows of 16 steps,
/// per-feature normalization of observations and actions (LeRobot / robomimic practice).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Total optimizer steps.
    pub steps: usize,
    /// Windows per batch.
    pub batch: usize,
    /// Peak learning rate.
    pub lr: f32,
    /// AdamW decoupled weight decay.
    pub weight_decay: f32,
    /// Max global gradient norm (0 disables clipping).
    pub clip: f32,
    /// Linear warmup steps (0: none).
    pub warmup: usize,
    /// Cosine decay from `lr` to `min_lr` over `steps` (after warmup).
    pub cosine: bool,
    /// Final learning rate of the cosine decay.
    pub min_lr: f32,
    /// Seed of every random choice of the trainer (window order, temporal masks).
    pub seed: u64,
    /// Data-parallel chunks per batch (0: `rayon::current_num_threads()`, resolved at start).
    pub threads: usize,
    /// Temporal masking on/off; `None` = the architecture's default (on for `sta` only).
    pub temporal_mask: Option<bool>,
    /// Probability that a window gets a temporal mask (when masking is on).
    pub mask_prob: f64,
    /// Write `last.safetensors` every this many steps (and at the end).
    pub ckpt_every: usize,
    /// Validate (and update `best.safetensors`) every this many steps (and at the end).
    pub val_every: usize,
    /// Append a `metrics.jsonl` line every this many steps (loss = mean since the last line).
    pub log_every: usize,
    /// Window length L (steps per sample).
    pub window_len: usize,
    /// Show the progress line on stderr.
    pub progress: bool,
    /// Per-feature mean/std normalization of proprio, extero and actions from the dataset
    /// ([`crate::normalize`]), stored in the checkpoints; the loss is in normalized action
    /// units. On by default (a `train.config` written before the field existed loads with it
    /// on, but a resume follows its checkpoint: no statistics there, no normalization).
    pub normalize: bool,
}

impl Default for TrainConfig {
    fn default() -> TrainConfig {
        TrainConfig {
            steps: 10_000,
            batch: 16,
            lr: 8e-5,
            weight_decay: 0.01,
            clip: 1.0,
            warmup: 0,
            cosine: false,
            min_lr: 0.0,
            seed: 0,
            threads: 0,
            temporal_mask: None,
            mask_prob: 1.0,
            ckpt_every: 500,
            val_every: 1000,
            log_every: 10,
            window_len: 16,
            progress: true,
            normalize: true,
        }
    }
}

/// An invalid train config field (named as the field, which is also the CLI flag's name).
fn bad(field: &str, detail: String) -> ModelError {
    ModelError::InvalidArgument {
        name: field.into(),
        detail: format!("train config: {detail}"),
    }
}

impl TrainConfig {
    /// Checks every field; the error names the field and what was expected.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("steps", self.steps),
            ("batch", self.batch),
            ("ckpt_every", self.ckpt_every),
            ("val_every", self.val_every),
            ("log_every", self.log_every),
            ("window_len", self.window_len),
        ];
        for (f, v) in positive {
            if v == 0 {
                return Err(bad(f, "must be ≥ 1, found 0".into()));
            }
        }
        use crate::limits::{self, MAX_BATCH, MAX_BATCH_ROWS, MAX_STEPS, MAX_THREADS};
        let bounded = [
            ("steps", self.steps, MAX_STEPS),
            ("batch", self.batch, MAX_BATCH),
            ("window_len", self.window_len, limits::MAX_WINDOW_LEN),
            ("threads", self.threads, MAX_THREADS),
            ("warmup", self.warmup, MAX_STEPS),
            (
                "batch × window_len",
                self.batch.saturating_mul(self.window_len),
                MAX_BATCH_ROWS,
            ),
        ];
        for (f, v, max) in bounded {
            limits::check(f, v, max).map_err(|d| bad(f.split(' ').next().unwrap_or(f), d))?;
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(bad(
                "lr",
                format!("must be a finite number > 0, found {}", self.lr),
            ));
        }
        let nonneg = [
            ("weight_decay", self.weight_decay),
            ("clip", self.clip),
            ("min_lr", self.min_lr),
        ];
        for (f, v) in nonneg {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(f, format!("must be a finite number ≥ 0, found {v}")));
            }
        }
        if !(self.mask_prob.is_finite() && (0.0..=1.0).contains(&self.mask_prob)) {
            return Err(bad(
                "mask_prob",
                format!("must lie in [0, 1], found {}", self.mask_prob),
            ));
        }
        Ok(())
    }

    /// Whether temporal masking is on for `arch` (explicit setting, else on for `sta`).
    pub fn masking_for(&self, arch: Arch) -> bool {
        self.temporal_mask.unwrap_or(arch == Arch::Sta)
    }

    /// The data-parallel chunk count (0 resolved to the rayon pool size).
    pub fn resolved_threads(&self) -> usize {
        if self.threads == 0 {
            rayon::current_num_threads().max(1)
        } else {
            self.threads
        }
    }

    /// The learning rate of (0-based) optimizer step `step`: linear warmup to `lr`, then
    /// constant, or a cosine decay to `min_lr` reached at `steps` when `cosine` is set.
    pub fn lr_at(&self, step: usize) -> f32 {
        if self.cosine {
            return crosta_autograd::WarmupCosine {
                base_lr: self.lr,
                warmup_steps: self.warmup,
                total_steps: self.steps,
                min_lr: self.min_lr,
            }
            .lr_at(step);
        }
        if step < self.warmup {
            (self.lr as f64 * (step + 1) as f64 / self.warmup as f64) as f32
        } else {
            self.lr
        }
    }

    /// Parses a JSON object of overrides (unknown fields are errors naming `context`).
    pub fn from_json(text: &str, context: &str) -> Result<TrainConfig> {
        let c: TrainConfig =
            crate::json_object::parse(text).map_err(|e| ModelError::InvalidArgument {
                name: context.into(),
                detail: format!("not a valid train config (JSON): {e}"),
            })?;
        c.validate()?;
        Ok(c)
    }

    /// The configuration as one JSON line.
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("TrainConfig serializes")
    }
}
