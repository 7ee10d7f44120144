//! Summary statistics of a dataset (`crosta dataset stats`): counts, expert success rate,
//! how much of the data is perturbed, how many episodes contain a recovery.

use super::reader::Dataset;
use super::record::EpisodeMeta;
use serde::{Deserialize, Serialize};
use std::fmt;

/// Dataset statistics; serializes to JSON with exactly these keys. Fractions are 0 for an
/// empty dataset (never NaN).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetStats {
    /// Number of episodes.
    pub episodes: usize,
    /// Total number of steps.
    pub steps: usize,
    /// Fraction of episodes whose `success` flag is set.
    pub expert_success_rate: f64,
    /// Fraction of all steps inside a perturbation window (overlapping windows count once).
    pub perturbed_step_fraction: f64,
    /// Fraction of episodes whose `had_recovery` flag is set.
    pub recovery_episode_fraction: f64,
    /// Mean steps per episode.
    pub mean_episode_len: f64,
}

fn frac(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}

impl DatasetStats {
    /// Statistics of `(length, metadata)` pairs, one per episode.
    pub fn from_episodes<'a>(
        episodes: impl IntoIterator<Item = (usize, &'a EpisodeMeta)>,
    ) -> DatasetStats {
        let (mut n, mut steps, mut success, mut perturbed, mut recovered) = (0, 0, 0, 0, 0);
        for (len, m) in episodes {
            n += 1;
            steps += len;
            success += m.success as usize;
            recovered += m.had_recovery as usize;
            perturbed += m.perturbed_steps(len);
        }
        DatasetStats {
            episodes: n,
            steps,
            expert_success_rate: frac(success, n),
            perturbed_step_fraction: frac(perturbed, steps),
            recovery_episode_fraction: frac(recovered, n),
            mean_episode_len: frac(steps, n),
        }
    }

    /// Statistics of an opened dataset (metadata only; no tensor payload is read).
    pub fn of(ds: &Dataset) -> DatasetStats {
        let lens = ds.episode_lens();
        DatasetStats::from_episodes(
            (0..ds.len()).filter_map(|i| ds.episode_meta(i).ok().map(|m| (lens[i], m))),
        )
    }

    /// The statistics as a JSON object.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::json!({
            "episodes": self.episodes,
            "steps": self.steps,
            "expert_success_rate": self.expert_success_rate,
            "perturbed_step_fraction": self.perturbed_step_fraction,
            "recovery_episode_fraction": self.recovery_episode_fraction,
            "mean_episode_len": self.mean_episode_len,
        })
    }
}

/// A two-column table, one statistic per line.
impl fmt::Display for DatasetStats {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "{:<27}{}", "episodes", self.episodes)?;
        writeln!(f, "{:<27}{}", "steps", self.steps)?;
        writeln!(
            f,
            "{:<27}{:.4}",
            "expert_success_rate", self.expert_success_rate
        )?;
        writeln!(
            f,
            "{:<27}{:.4}",
            "perturbed_step_fraction", self.perturbed_step_fraction
        )?;
        writeln!(
            f,
            "{:<27}{:.4}",
            "recovery_episode_fraction", self.recovery_episode_fraction
        )?;
        write!(f, "{:<27}{:.2}", "mean_episode_len", self.mean_episode_len)
    }
}
