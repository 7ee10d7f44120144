//! `crosta-models`: layers, the STA Transformer and baselines, demonstration datasets,
//! the trainer and checkpoint I/O. Depends on `crosta-core` and `crosta-autograd` only.

pub mod data;
pub mod error;

pub use error::{ModelError, Result};

pub use crosta_core::io::atomic_file;
pub mod checkpoint;
pub mod config;
pub mod encoder;
pub mod episode;
pub mod factory;
mod input_check;
pub mod json_object;
pub mod limits;
mod nn;
pub mod normalize;
pub mod normalized_policy;
pub mod observation;
pub mod policy;
#[cfg(test)]
mod policy_tests;
pub mod report;
mod sa;
mod self_attn;
mod temporal;
mod transformer;
mod window_buf;
mod windowed_cross_attn;

pub use checkpoint::{load_policy, save_policy};
pub use config::{Arch, ModelConfig};
pub use episode::{EpisodeState, StepMode};
pub use factory::{build_policy, validate_spec};
pub use normalize::{Affine, Normalizer};
pub use normalized_policy::NormalizedPolicy;
pub use observation::{SeqBatch, StepObs};
pub use policy::{AttentionMaps, Policy};
pub use report::param_report;

pub mod train;
