//! Training samples: start-offset windows of L steps over episodes, visited in a seeded
//! per-epoch permutation, and temporal masks; every draw is a pure function of (seed, index).
//!
//! Windows: an episode of T ≥ L steps gives the windows starting at 0..=T−L (every offset);
//! a shorter episode gives one window [0, T), RIGHT-padded to L by repeating its last step,
//! the padded positions excluded from the loss. Right padding is safe because every policy is
//! causal: position j only sees positions ≤ j, so the padding never reaches a real step.
//! (The dataset's `WindowIndex` is end-indexed and left-padded; the trainer does not use it.)

use crate::error::{ModelError, Result};
use crosta_core::rng::Rng;

/// One training window: `len` real steps of episode `ep` from `start`, padded to L.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    /// Episode index.
    pub ep: usize,
    /// First step.
    pub start: usize,
    /// Real steps (≤ L; < L only for an episode shorter than L).
    pub len: usize,
}

/// Stream tags, so that window order and masks never share random numbers.
const TAG_ORDER: u64 = 0x006f_7264_6572;
const TAG_MASK: u64 = 0x6d61_736b;

/// splitmix64 finalizer: a bijective 64-bit mix.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A generator determined by (seed, tag, index) only.
pub fn stream(seed: u64, tag: u64, index: u64) -> Rng {
    Rng::new(mix(mix(mix(seed) ^ tag) ^ index))
}

/// Every window of a dataset with episode lengths `lens`, and the seeded epoch order.
#[derive(Clone, Debug)]
pub struct WindowSampler {
    windows: Vec<Window>,
    window_len: usize,
    seed: u64,
    cached_epoch: Option<(u64, Vec<u32>)>,
}

impl WindowSampler {
    /// All start-offset windows of length `window_len` over episodes of lengths `lens`.
    pub fn new(lens: &[usize], window_len: usize, seed: u64) -> Result<WindowSampler> {
        if window_len == 0 {
            return Err(ModelError::InvalidArgument {
                name: "window_len".into(),
                detail: "expected ≥ 1, found 0".into(),
            });
        }
        let mut windows = Vec::new();
        for (ep, &t) in lens.iter().enumerate() {
            if t == 0 {
                continue;
            }
            if t < window_len {
                windows.push(Window {
                    ep,
                    start: 0,
                    len: t,
                });
            } else {
                for start in 0..=t - window_len {
                    windows.push(Window {
                        ep,
                        start,
                        len: window_len,
                    });
                }
            }
        }
        if windows.is_empty() {
            return Err(ModelError::InvalidArgument {
                name: "dataset".into(),
                detail: "has no steps to train on (0 episodes or all empty)".into(),
            });
        }
        if windows.len() > u32::MAX as usize {
            return Err(ModelError::InvalidArgument {
                name: "dataset".into(),
                detail: format!("{} windows exceed the sampler's limit", windows.len()),
            });
        }
        Ok(WindowSampler {
            windows,
            window_len,
            seed,
            cached_epoch: None,
        })
    }

    /// Number of windows (samples per epoch).
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    /// True when there are no windows (never, after a successful `new`).
    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// Window length L.
    pub fn window_len(&self) -> usize {
        self.window_len
    }

    /// All windows in dataset order.
    pub fn windows(&self) -> &[Window] {
        &self.windows
    }

    /// The permutation of window indices visited in epoch `epoch`.
    pub fn epoch_order(&self, epoch: u64) -> Vec<u32> {
        let mut order: Vec<u32> = (0..self.windows.len() as u32).collect();
        stream(self.seed, TAG_ORDER, epoch).shuffle(&mut order);
        order
    }

    /// The `g`-th sample of the whole run (epoch g / n, position g % n of its permutation).
    pub fn sample(&mut self, g: u64) -> Window {
        let n = self.windows.len() as u64;
        let (epoch, pos) = (g / n, (g % n) as usize);
        if self.cached_epoch.as_ref().map(|c| c.0) != Some(epoch) {
            self.cached_epoch = Some((epoch, self.epoch_order(epoch)));
        }
        let order = &self.cached_epoch.as_ref().expect("just cached").1;
        self.windows[order[pos] as usize]
    }

    /// The samples of optimizer step `step` (0-based): global samples step·B .. step·B + B.
    pub fn batch(&mut self, step: usize, batch: usize) -> Vec<(u64, Window)> {
        let first = step as u64 * batch as u64;
        (first..first + batch as u64)
            .map(|g| (g, self.sample(g)))
            .collect()
    }
}

/// The temporal mask of global sample `g`: `None`, or the masked positions `start..start+k`
/// with k ~ U[2, L/2] and start ~ U[1, L−k] (position 0, the oldest, is never masked).
/// Drawn with probability `prob`; never for L < 4 (no room for k ≥ 2 within L/2).
pub fn temporal_mask(seed: u64, g: u64, window_len: usize, prob: f64) -> Option<(usize, usize)> {
    let l = window_len;
    if l < 4 || prob <= 0.0 {
        return None;
    }
    let mut rng = stream(seed, TAG_MASK, g);
    if rng.uniform_f64() >= prob {
        return None;
    }
    let k = 2 + rng.below(l / 2 - 1);
    let start = 1 + rng.below(l - k);
    Some((start, k))
}
