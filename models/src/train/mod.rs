//! The trainer (docs/data-format.md §3): start-offset windows of L steps, masked MSE on clean
//! steps, temporal masking, AdamW with clipping and schedules, data-parallel steps, checkpoints.
//!
//! Layout: [`config`] (settings), [`sampler`] (windows, epoch order, temporal masks),
//! [`batch`] (assembly), [`step`] (one data-parallel optimizer step, timing helpers),
//! [`trainer`] (the loop, checkpoints, resume), [`metrics`] (jsonl + progress), [`plot`] (PNG).

pub mod batch;
pub mod config;
pub mod metrics;
pub mod plot;
pub mod sampler;
pub mod step;
pub mod trainer;

#[cfg(test)]
mod tests;

pub use batch::{TrainBatch, TrainData};
pub use config::TrainConfig;
pub use metrics::{read_metrics, MetricsRecord, METRICS_FILE};
pub use sampler::{temporal_mask, Window, WindowSampler};
pub use step::{compute_gradients, synthetic_batch, time_train_steps, train_step, StepStats};
pub use trainer::{TrainSummary, Trainer, ValFn, BEST_CKPT, CURVES_FILE, LAST_CKPT};
