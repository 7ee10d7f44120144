//! Training windows (docs/data-format.md §3): every step of every episode is predicted from its
//! own window of the L = 16 steps ending at it, left-padded at episode starts.
//!
//! Padding: a window ending at step t < L-1 covers only steps 0..=t; it is left-padded with
//! `pad = L - len` slots. Padded slots carry validity 0 ([`WindowRef::valid_mask`]): they are
//! excluded from the loss and attention treats them as absent (masked keys). The loss mask of
//! a real slot is additionally the step's `clean` flag.

use crate::data::Dataset;
use crate::error::{ModelError, Result};
use crosta_core::rng::Rng;

/// The window length L of docs/data-format.md §3.
pub const DEFAULT_WINDOW_LEN: usize = 16;

/// One window: steps `start..start+len` of episode `ep`, preceded by `pad` padded slots;
/// `pad + len` is the window length and the last step `start + len - 1` is predicted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct WindowRef {
    /// Episode index.
    pub ep: usize,
    /// First real step.
    pub start: usize,
    /// Number of real steps (>= 1).
    pub len: usize,
    /// Number of left-padded slots.
    pub pad: usize,
}

impl WindowRef {
    /// The predicted (last) step.
    pub fn end(&self) -> usize {
        self.start + self.len - 1
    }

    /// Validity per slot, `pad` zeros then `len` ones (length `pad + len`).
    pub fn valid_mask(&self) -> Vec<u8> {
        let mut m = vec![0u8; self.pad];
        m.resize(self.pad + self.len, 1);
        m
    }
}

/// All (episode, end step) windows of a dataset, addressed by a flat index in episode order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct WindowIndex {
    window_len: usize,
    lens: Vec<usize>,
    /// `offsets[e]` = flat index of episode e's first window; one extra entry = total.
    offsets: Vec<usize>,
}

impl WindowIndex {
    /// The windows of every episode of `ds`, with window length `window_len` (>= 1).
    pub fn new(ds: &Dataset, window_len: usize) -> Result<WindowIndex> {
        WindowIndex::from_lens(&ds.episode_lens(), window_len)
    }

    /// The windows of episodes with the given lengths.
    pub fn from_lens(lens: &[usize], window_len: usize) -> Result<WindowIndex> {
        if window_len == 0 {
            return Err(ModelError::InvalidArgument {
                name: "window_len".into(),
                detail: "expected >= 1, found 0".into(),
            });
        }
        let mut offsets = Vec::with_capacity(lens.len() + 1);
        let mut acc = 0usize;
        offsets.push(0);
        for &t in lens {
            acc += t;
            offsets.push(acc);
        }
        Ok(WindowIndex {
            window_len,
            lens: lens.to_vec(),
            offsets,
        })
    }

    /// The window length L.
    pub fn window_len(&self) -> usize {
        self.window_len
    }

    /// Number of windows (= total steps).
    pub fn len(&self) -> usize {
        *self.offsets.last().unwrap_or(&0)
    }

    /// True when there are no windows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The window of episode `ep` ending at step `end`.
    pub fn window(&self, ep: usize, end: usize) -> Result<WindowRef> {
        let t = *self.lens.get(ep).ok_or_else(|| ModelError::OutOfRange {
            what: "episode".into(),
            index: ep,
            len: self.lens.len(),
        })?;
        if end >= t {
            return Err(ModelError::OutOfRange {
                what: format!("end step of episode {ep}"),
                index: end,
                len: t,
            });
        }
        let start = (end + 1).saturating_sub(self.window_len);
        let len = end + 1 - start;
        Ok(WindowRef {
            ep,
            start,
            len,
            pad: self.window_len - len,
        })
    }

    /// The window with flat index `i` (episode order, then end step).
    pub fn get(&self, i: usize) -> Result<WindowRef> {
        if i >= self.len() {
            return Err(ModelError::OutOfRange {
                what: "window".into(),
                index: i,
                len: self.len(),
            });
        }
        // Last episode whose first window is <= i (skips empty episodes).
        let ep = self.offsets.partition_point(|&o| o <= i) - 1;
        self.window(ep, i - self.offsets[ep])
    }

    /// All windows in flat order.
    pub fn iter(&self) -> impl Iterator<Item = WindowRef> + '_ {
        self.lens.iter().enumerate().flat_map(move |(ep, &t)| {
            (0..t).map(move |end| {
                let start = (end + 1).saturating_sub(self.window_len);
                WindowRef {
                    ep,
                    start,
                    len: end + 1 - start,
                    pad: self.window_len - (end + 1 - start),
                }
            })
        })
    }

    /// A permutation of `0..len()` for `epoch`, determined by `(seed, epoch)` alone.
    pub fn epoch_order(&self, seed: u64, epoch: u64) -> Vec<usize> {
        let mut rng = Rng::new(seed ^ epoch.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let mut order: Vec<usize> = (0..self.len()).collect();
        rng.shuffle(&mut order);
        order
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn window_counts_and_padding() {
        let idx = WindowIndex::from_lens(&[3, 0, 20], 16).unwrap();
        assert_eq!(idx.len(), 23);
        let all: Vec<WindowRef> = idx.iter().collect();
        assert_eq!(all.len(), 23);
        for (i, w) in all.iter().enumerate() {
            assert_eq!(idx.get(i).unwrap(), *w, "flat {i}");
            assert_eq!(w.pad + w.len, 16);
            assert!(w.len >= 1);
        }
        // episode 0: every step is its own window end, all padded
        assert_eq!(
            idx.window(0, 0).unwrap(),
            WindowRef {
                ep: 0,
                start: 0,
                len: 1,
                pad: 15
            }
        );
        assert_eq!(
            idx.window(0, 2).unwrap(),
            WindowRef {
                ep: 0,
                start: 0,
                len: 3,
                pad: 13
            }
        );
        // episode 2 (episode 1 is empty and has no windows)
        assert_eq!(
            idx.get(3).unwrap(),
            WindowRef {
                ep: 2,
                start: 0,
                len: 1,
                pad: 15
            }
        );
        assert_eq!(
            idx.window(2, 15).unwrap(),
            WindowRef {
                ep: 2,
                start: 0,
                len: 16,
                pad: 0
            }
        );
        assert_eq!(
            idx.window(2, 19).unwrap(),
            WindowRef {
                ep: 2,
                start: 4,
                len: 16,
                pad: 0
            }
        );
        assert_eq!(idx.window(2, 19).unwrap().end(), 19);
        assert_eq!(all.iter().filter(|w| w.pad > 0).count(), 3 + 15);
        let m = idx.window(0, 2).unwrap().valid_mask();
        assert_eq!(m.len(), 16);
        assert_eq!(m.iter().filter(|&&v| v == 0).count(), 13);
        assert_eq!(&m[13..], &[1, 1, 1]);
        assert!(idx.window(0, 3).is_err());
        assert!(idx.window(3, 0).is_err());
        assert!(idx.get(23).is_err());
        assert!(WindowIndex::from_lens(&[3], 0).is_err());
        // L = 1: no padding at all
        let one = WindowIndex::from_lens(&[4], 1).unwrap();
        assert!(one.iter().all(|w| w.pad == 0 && w.len == 1));
    }

    #[test]
    fn window_epoch_shuffle_is_seeded_permutation() {
        let idx = WindowIndex::from_lens(&[30, 17, 5], 16).unwrap();
        let a = idx.epoch_order(7, 0);
        assert_eq!(a, idx.epoch_order(7, 0));
        assert_ne!(a, idx.epoch_order(7, 1));
        assert_ne!(a, idx.epoch_order(8, 0));
        assert_ne!(a, (0..idx.len()).collect::<Vec<_>>());
        let mut s = a.clone();
        s.sort();
        assert_eq!(s, (0..idx.len()).collect::<Vec<_>>());
    }
}
