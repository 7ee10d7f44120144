//! Batch assembly: windows of a dataset → a [`SeqBatch`] plus action targets `[B,L,A]` and
//! the loss row mask (clean ∧ not padding), temporal masks applied; splitting into chunks.

use super::sampler::{temporal_mask, Window};
use crate::data::Dataset;
use crate::error::{pstr, ModelError, Result};
use crate::normalize::{Normalizer, StatsBuilder};
use crate::observation::SeqBatch;
use crosta_core::{EnvSpec, Tensor, TensorU8};

/// One supervised batch: inputs, targets and which rows count in the loss.
#[derive(Clone, Debug)]
pub struct TrainBatch {
    /// Policy inputs, `B` windows of `L` steps.
    pub seq: SeqBatch,
    /// Demonstrated actions `[B,L,A]`.
    pub targets: Tensor,
    /// `[B·L]`: 1 where the step is clean and not padding, else 0.
    pub row_mask: Vec<f32>,
}

impl TrainBatch {
    /// Number of windows B.
    pub fn batch_size(&self) -> usize {
        self.seq.proprio.dim(0)
    }

    /// Steps per window L.
    pub fn window_len(&self) -> usize {
        self.seq.proprio.dim(1)
    }

    /// Number of rows that count in the loss.
    pub fn supervised_rows(&self) -> usize {
        self.row_mask.iter().filter(|&&m| m != 0.0).count()
    }

    /// Windows `range` of the batch (along B).
    pub fn slice(&self, range: std::ops::Range<usize>) -> TrainBatch {
        let l = self.window_len();
        let rows = range.start * l..range.end * l;
        TrainBatch {
            seq: SeqBatch {
                proprio: self.seq.proprio.slice(0, range.clone()),
                extero: self.seq.extero.as_ref().map(|e| e.slice(0, range.clone())),
                rgb: self
                    .seq
                    .rgb
                    .iter()
                    .map(|im| im.slice(0, range.clone()))
                    .collect(),
                extero_present: self.seq.extero_present[rows.clone()].to_vec(),
            },
            targets: self.targets.slice(0, range),
            row_mask: self.row_mask[rows].to_vec(),
        }
    }

    /// Splits into at most `parts` contiguous non-empty chunks of near-equal size, in order.
    pub fn split(&self, parts: usize) -> Vec<TrainBatch> {
        let b = self.batch_size();
        let parts = parts.clamp(1, b.max(1));
        if parts == 1 {
            return vec![self.clone()];
        }
        let (q, r) = (b / parts, b % parts);
        let mut out = Vec::with_capacity(parts);
        let mut at = 0;
        for i in 0..parts {
            let n = q + usize::from(i < r);
            out.push(self.slice(at..at + n));
            at += n;
        }
        out
    }
}

/// The f32 parts of one episode, kept in memory for batch assembly.
#[derive(Clone, Debug)]
struct EpisodeData {
    proprio: Tensor,
    extero: Option<Tensor>,
    action: Tensor,
    clean: Vec<u8>,
}

/// A dataset prepared for batch assembly: proprio/extero/actions/clean flags in memory,
/// images read zero-copy from the dataset's mapped shards.
pub struct TrainData<'d> {
    spec: EnvSpec,
    episodes: Vec<EpisodeData>,
    ds: &'d Dataset,
}

impl<'d> TrainData<'d> {
    /// Loads the f32 tensors of every episode of `ds`.
    pub fn load(ds: &'d Dataset) -> Result<TrainData<'d>> {
        let mut episodes = Vec::new();
        for i in 0..ds.len() {
            let ep = ds.episode(i)?;
            ds.check_finite(i, &ep)?;
            episodes.push(EpisodeData {
                proprio: ep.proprio,
                extero: ep.extero,
                action: ep.action,
                clean: ep.clean,
            });
        }
        Ok(TrainData {
            spec: ds.spec().clone(),
            episodes,
            ds,
        })
    }

    /// The dataset's normalization statistics ([`Normalizer::from_dataset`], from the
    /// episodes already in memory).
    pub fn normalizer(&self) -> Result<Normalizer> {
        let mut acc = StatsBuilder::new(&self.spec);
        for ep in &self.episodes {
            acc.add_episode(&ep.proprio, ep.extero.as_ref(), &ep.action, &ep.clean);
        }
        acc.finish(&pstr(self.ds.dir()))
    }

    /// Episode lengths, in order.
    pub fn lens(&self) -> Vec<usize> {
        self.episodes.iter().map(|e| e.clean.len()).collect()
    }

    /// The spec of the data.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// Assembles `samples` (global sample index, window) into a batch of windows of length
    /// `l`; when `mask` is `Some((seed, prob))`, temporal masks are drawn per sample index.
    pub fn assemble(
        &self,
        samples: &[(u64, Window)],
        l: usize,
        mask: Option<(u64, f64)>,
    ) -> Result<TrainBatch> {
        let spec = &self.spec;
        let b = samples.len();
        let (p, e, a) = (spec.proprio_dim, spec.extero_dim, spec.action_dim);
        let mut proprio = Vec::with_capacity(b * l * p);
        let mut extero = Vec::with_capacity(b * l * e);
        let mut action = Vec::with_capacity(b * l * a);
        let mut row_mask = Vec::with_capacity(b * l);
        let mut present = Vec::with_capacity(b * l);
        let frame: Vec<usize> = spec
            .cameras
            .iter()
            .map(|c| c.height * c.width * 3)
            .collect();
        let mut rgb: Vec<Vec<u8>> = frame
            .iter()
            .map(|f| Vec::with_capacity(b * l * f))
            .collect();
        for &(g, w) in samples {
            let ep = self
                .episodes
                .get(w.ep)
                .ok_or_else(|| ModelError::OutOfRange {
                    what: "episode of the training data".into(),
                    index: w.ep,
                    len: self.episodes.len(),
                })?;
            let t = ep.clean.len();
            if w.len == 0 || w.start + w.len > t || w.len > l {
                return Err(ModelError::InvalidArgument {
                    name: "window".into(),
                    detail: format!(
                        "{}..{} of episode {} ({} steps) does not fit a window of {l}",
                        w.start,
                        w.start + w.len,
                        w.ep,
                        t
                    ),
                });
            }
            let span = mask.and_then(|(seed, prob)| temporal_mask(seed, g, l, prob));
            let images: Vec<&[u8]> = spec
                .cameras
                .iter()
                .map(|c| self.ds.rgb_bytes(w.ep, &c.name))
                .collect::<Result<_>>()?;
            for j in 0..l {
                let src = w.start + j.min(w.len - 1);
                proprio.extend_from_slice(&ep.proprio.data()[src * p..(src + 1) * p]);
                if let Some(x) = &ep.extero {
                    extero.extend_from_slice(&x.data()[src * e..(src + 1) * e]);
                }
                action.extend_from_slice(&ep.action.data()[src * a..(src + 1) * a]);
                for ((dst, img), &f) in rgb.iter_mut().zip(&images).zip(&frame) {
                    dst.extend_from_slice(&img[src * f..(src + 1) * f]);
                }
                let supervised = j < w.len && ep.clean[src] == 1;
                row_mask.push(if supervised { 1.0 } else { 0.0 });
                present.push(!matches!(span, Some((s, k)) if j >= s && j < s + k));
            }
        }
        let seq = SeqBatch {
            proprio: Tensor::from_vec(proprio, &[b, l, p]),
            extero: (e > 0).then(|| Tensor::from_vec(extero, &[b, l, e])),
            rgb: rgb
                .into_iter()
                .zip(&spec.cameras)
                .map(|(v, c)| TensorU8::from_vec(v, &[b, l, c.height, c.width, 3]))
                .collect(),
            extero_present: present,
        };
        Ok(TrainBatch {
            seq,
            targets: Tensor::from_vec(action, &[b, l, a]),
            row_mask,
        })
    }
}
