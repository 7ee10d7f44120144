//! The paper's masked-inference protocol (§ "Impact of Temporal Masking on Training and
//! Inference Robustness"): exteroceptive input is removed for runs of n consecutive steps.
//!
//! Paper text: "we remove visual observations for n consecutive steps where n ranges from 0 to
//! L−1, with L being the total sequence length, ensuring at least one timestep retains the full
//! observation, with n resampled with 0.1 probability when it reaches zero, otherwise standard
//! inference conditions apply."
//!
//! Implemented per environment, deterministically from a seed:
//! - at an episode start the counter n is drawn uniformly from `[0, L−1]` and the first step
//!   is always present (so every episode sees the scene at least once);
//! - while n > 0 a step is masked and n decreases by one;
//! - when n = 0 the step is present and, with probability `resample_prob` (0.1), a new n is
//!   drawn from `[0, L−1]`, taking effect from the next step.
//!
//! Hence every masked run has length ≤ L−1 and is preceded by a present step: any L
//! consecutive steps contain at least one present step.

use crate::error::{Result, SimError};
use crate::rng::SplitMix64;

/// The paper's sequence length L (runs of at most L−1 masked steps).
pub const PAPER_SEQ_LEN: usize = 16;
/// The paper's resampling probability when the counter reaches zero.
pub const PAPER_RESAMPLE_PROB: f64 = 0.1;

/// Parameters of the masked-inference protocol.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaskConfig {
    /// Sequence length L; n is drawn from `[0, L−1]`.
    pub seq_len: usize,
    /// Probability of drawing a new n at a step where the counter is zero.
    pub resample_prob: f64,
}

impl Default for MaskConfig {
    fn default() -> Self {
        MaskConfig {
            seq_len: PAPER_SEQ_LEN,
            resample_prob: PAPER_RESAMPLE_PROB,
        }
    }
}

impl MaskConfig {
    /// Checks `seq_len ≥ 1` and `resample_prob ∈ [0, 1]`.
    pub fn validate(&self) -> Result<()> {
        if self.seq_len == 0 {
            return Err(SimError::InvalidOption(
                "masking: seq_len must be at least 1".into(),
            ));
        }
        if !(0.0..=1.0).contains(&self.resample_prob) {
            return Err(SimError::InvalidOption(format!(
                "masking: resample_prob must lie in [0, 1], found {}",
                self.resample_prob
            )));
        }
        Ok(())
    }
}

/// Per-environment masking state for a batch; `None` config = nothing is ever masked.
#[derive(Clone, Debug)]
pub struct MaskSchedule {
    cfg: Option<MaskConfig>,
    rng: Vec<SplitMix64>,
    remaining: Vec<usize>,
}

impl MaskSchedule {
    /// A schedule that never masks (standard inference).
    pub fn none(num_envs: usize) -> Self {
        MaskSchedule {
            cfg: None,
            rng: vec![],
            remaining: vec![0; num_envs],
        }
    }

    /// The paper protocol for `num_envs` envs; env `i` draws from stream `i` of `seed`.
    pub fn paper(num_envs: usize, seed: u64) -> Self {
        Self::new(num_envs, seed, MaskConfig::default()).expect("paper config is valid")
    }

    /// The protocol with `cfg` (validated).
    pub fn new(num_envs: usize, seed: u64, cfg: MaskConfig) -> Result<Self> {
        cfg.validate()?;
        Ok(MaskSchedule {
            cfg: Some(cfg),
            rng: (0..num_envs)
                .map(|i| SplitMix64::stream(seed, 0x6d61_736b ^ i as u64))
                .collect(),
            remaining: vec![0; num_envs],
        })
    }

    /// Whether masking is enabled.
    pub fn enabled(&self) -> bool {
        self.cfg.is_some()
    }

    /// `[B]` presence flags for the next step (`episode_start[i]` restarts env i's schedule).
    pub fn next(&mut self, episode_start: &[bool]) -> Vec<bool> {
        self.next_rows(0, episode_start)
    }

    /// [`MaskSchedule::next`] for envs `first .. first + episode_start.len()` only (each env
    /// has its own stream, so stepping the batch by row blocks gives every env the same flags
    /// as stepping it whole).
    pub fn next_rows(&mut self, first: usize, episode_start: &[bool]) -> Vec<bool> {
        let Some(cfg) = self.cfg else {
            return vec![true; episode_start.len()];
        };
        let hi = cfg.seq_len - 1;
        episode_start
            .iter()
            .enumerate()
            .map(|(j, &start)| {
                let i = first + j;
                let rng = &mut self.rng[i];
                if start {
                    self.remaining[i] = rng.int(0, hi);
                    return true;
                }
                if self.remaining[i] > 0 {
                    self.remaining[i] -= 1;
                    return false;
                }
                if rng.chance(cfg.resample_prob) {
                    self.remaining[i] = rng.int(0, hi);
                }
                true
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Flags of env 0 over `steps` steps of one episode.
    fn run(seed: u64, steps: usize, cfg: MaskConfig) -> Vec<bool> {
        let mut m = MaskSchedule::new(1, seed, cfg).unwrap();
        (0..steps).map(|t| m.next(&[t == 0])[0]).collect()
    }

    #[test]
    fn runs_are_bounded_and_never_all_masked() {
        let cfg = MaskConfig::default();
        let mut max_run = 0;
        let mut masked = 0;
        for seed in 0..50 {
            let f = run(seed, 400, cfg);
            assert!(f[0], "first step of an episode must be present");
            let mut run_len = 0;
            for &p in &f {
                if p {
                    run_len = 0;
                } else {
                    run_len += 1;
                    masked += 1;
                    max_run = max_run.max(run_len);
                    assert!(run_len < cfg.seq_len, "masked run {run_len} ≥ L");
                }
            }
            for w in f.windows(cfg.seq_len) {
                assert!(w.iter().any(|&p| p), "window of L steps fully masked");
            }
        }
        // The protocol really masks, with long runs occurring.
        assert!(masked > 1000, "only {masked} masked steps");
        assert!(max_run >= 10, "longest run {max_run}");
    }

    #[test]
    fn deterministic_resets_and_disabled() {
        let cfg = MaskConfig::default();
        assert_eq!(run(7, 200, cfg), run(7, 200, cfg));
        assert_ne!(run(7, 200, cfg), run(8, 200, cfg));
        let mut m = MaskSchedule::none(3);
        assert!(!m.enabled());
        assert_eq!(m.next(&[true, false, false]), vec![true; 3]);
        // An episode start ends a masked run immediately.
        let mut m = MaskSchedule::new(
            1,
            0,
            MaskConfig {
                seq_len: 16,
                resample_prob: 1.0,
            },
        )
        .unwrap();
        for t in 0..100 {
            let start = t % 5 == 0;
            let f = m.next(&[start])[0];
            if start {
                assert!(f);
            }
        }
        assert!(MaskSchedule::new(
            1,
            0,
            MaskConfig {
                seq_len: 0,
                resample_prob: 0.1
            }
        )
        .is_err());
        assert!(MaskSchedule::new(
            1,
            0,
            MaskConfig {
                seq_len: 4,
                resample_prob: 1.5
            }
        )
        .is_err());
    }
}
