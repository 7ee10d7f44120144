//! Demonstration datasets (docs/data-format.md §2): a directory of `manifest.json` plus
//! safetensors shards of whole episodes; the writer collectors use, the mmap reader, stats and
//! training windows.
//!
//! Layout of a dataset directory:
//! - `manifest.json` ([`Manifest`]): format version, task, backend, control mode, the full
//!   [`crosta_core::EnvSpec`], free-form collection settings, episode/step counts and the shard
//!   list with per-shard episode ranges. Rewritten atomically after every shard, so it only
//!   ever lists complete shards.
//! - `shard-00000.safetensors`, …: whole episodes. Episode `i` (global index) is stored as
//!   `ep<i>.proprio` [T,P] f32, `ep<i>.extero` [T,E] f32 (only when E > 0),
//!   `ep<i>.rgb.<camera>` [T,H,W,3] u8 (one per camera of the spec), `ep<i>.action` [T,A] f32,
//!   `ep<i>.clean` [T] u8 (1 = use in the loss). The safetensors metadata holds
//!   `format_version`, `first_episode`, `episode_count`, `spec` (JSON) and `ep<i>.meta`
//!   ([`EpisodeMeta`] as JSON).

mod manifest;
mod reader;
mod record;
mod stats;
mod window;
mod writer;

#[cfg(test)]
mod tests;

pub use manifest::{Manifest, ShardEntry, FORMAT_VERSION, MANIFEST_FILE};
pub use reader::Dataset;
pub use record::{Episode, EpisodeMeta, EpisodeRecord};
pub use stats::DatasetStats;
pub use window::{WindowIndex, WindowRef, DEFAULT_WINDOW_LEN};
pub use writer::DatasetWriter;

/// File name of shard number `k` (`shard-00003.safetensors`).
pub fn shard_file_name(k: usize) -> String {
    format!("shard-{k:05}.safetensors")
}

/// Name of tensor `field` of global episode `ep` (`ep12.proprio`, `ep12.rgb.front`).
pub fn tensor_name(ep: usize, field: &str) -> String {
    format!("ep{ep}.{field}")
}

/// Shard metadata key holding episode `ep`'s [`EpisodeMeta`] JSON.
pub fn meta_key(ep: usize) -> String {
    format!("ep{ep}.meta")
}

/// True for names the writers use for temporary files (`<name>.tmp-<pid>-<n>`).
pub(crate) fn is_temp_name(name: &str) -> bool {
    (name.starts_with("shard-") || name.starts_with(MANIFEST_FILE)) && name.contains(".tmp-")
}

/// The shard number of a file named like [`shard_file_name`], if it is one.
pub(crate) fn parse_shard_name(name: &str) -> Option<usize> {
    let digits = name.strip_prefix("shard-")?.strip_suffix(".safetensors")?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    digits.parse().ok()
}
