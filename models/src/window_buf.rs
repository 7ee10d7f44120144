//! The observation window of step mode: a per-env ring of the last K+1 observations. Exact
//! mode re-runs the sequence forward over each env's window W(t) (envs of equal window length
//! batched together) and keeps the last position; Cached mode with a shorter history K
//! replays the window through the caches ([`ObsWindow::replay_step`]).

use crate::error::Result;
use crate::observation::{SeqBatch, StepObs};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use std::collections::{BTreeMap, VecDeque};

/// One env's observation at one step.
#[derive(Clone, Debug)]
struct Row {
    proprio: Vec<f32>,
    extero: Option<Vec<f32>>,
    rgb: Vec<Vec<u8>>,
    present: bool,
}

/// The last ≤ `cap` observations of every env.
#[derive(Clone, Debug)]
pub(crate) struct ObsWindow {
    cap: usize,
    envs: Vec<VecDeque<Row>>,
}

impl ObsWindow {
    /// Empty windows for `num_envs` envs, `cap` = k+1 steps each.
    pub fn new(num_envs: usize, cap: usize) -> ObsWindow {
        ObsWindow {
            cap,
            envs: vec![VecDeque::new(); num_envs],
        }
    }

    /// Clears env `e` (new episode).
    pub fn reset(&mut self, e: usize) {
        self.envs[e].clear();
    }

    /// Appends one observation per env (shapes already validated).
    pub fn push(&mut self, o: &StepObs) {
        let p = o.proprio.dim(1);
        for (e, q) in self.envs.iter_mut().enumerate() {
            let row = Row {
                proprio: o.proprio.data()[e * p..(e + 1) * p].to_vec(),
                extero: o.extero.as_ref().map(|x| {
                    let n = x.dim(1);
                    x.data()[e * n..(e + 1) * n].to_vec()
                }),
                rgb: o
                    .rgb
                    .iter()
                    .map(|im| {
                        let n = im.numel() / im.dim(0);
                        im.data()[e * n..(e + 1) * n].to_vec()
                    })
                    .collect(),
                present: o.extero_present[e],
            };
            q.push_back(row);
            if q.len() > self.cap {
                q.pop_front();
            }
        }
    }

    /// Clears the envs whose episode starts in `o`, then appends `o`.
    pub fn push_episode(&mut self, o: &StepObs) {
        for (e, &start) in o.episode_start.iter().enumerate() {
            if start {
                self.reset(e);
            }
        }
        self.push(o);
    }

    /// The longest window held (steps).
    pub fn longest(&self) -> usize {
        self.envs.iter().map(VecDeque::len).max().unwrap_or(0)
    }

    /// Step `j` of a replay of `len` steps (`template`: the newest observation, for shapes).
    /// Each env's window is right-aligned: a shorter one is padded at the front with its
    /// first row, flagged as an episode start up to and including its real first step, so
    /// every env's replay ends with exactly its window, started from cleared caches.
    pub fn replay_step(&self, template: &StepObs, j: usize, len: usize) -> StepObs {
        let b = self.envs.len();
        let mut proprio = Vec::with_capacity(template.proprio.numel());
        let mut extero = Vec::new();
        let mut rgb: Vec<Vec<u8>> = template
            .rgb
            .iter()
            .map(|im| Vec::with_capacity(im.numel()))
            .collect();
        let mut present = Vec::with_capacity(b);
        let mut start = Vec::with_capacity(b);
        for ring in &self.envs {
            let pad = len - ring.len();
            let row = &ring[j.saturating_sub(pad)];
            proprio.extend_from_slice(&row.proprio);
            if let Some(x) = &row.extero {
                extero.extend_from_slice(x);
            }
            for (dst, src) in rgb.iter_mut().zip(&row.rgb) {
                dst.extend_from_slice(src);
            }
            present.push(row.present);
            start.push(j <= pad);
        }
        StepObs {
            proprio: Tensor::from_vec(proprio, template.proprio.shape()),
            extero: template
                .extero
                .as_ref()
                .map(|x| Tensor::from_vec(extero, x.shape())),
            rgb: rgb
                .into_iter()
                .zip(&template.rgb)
                .map(|(d, im)| TensorU8::from_vec(d, im.shape()))
                .collect(),
            extero_present: present,
            episode_start: start,
        }
    }

    /// A `[G, len, …]` batch of the windows of `envs` (all of length `len`).
    fn batch(&self, spec: &EnvSpec, envs: &[usize], len: usize) -> SeqBatch {
        let gsz = envs.len();
        let rows = || envs.iter().flat_map(|&e| self.envs[e].iter());
        let proprio: Vec<f32> = rows().flat_map(|r| r.proprio.iter().copied()).collect();
        let extero = (spec.extero_dim > 0).then(|| {
            let d: Vec<f32> = rows()
                .flat_map(|r| r.extero.as_ref().expect("extero validated").iter().copied())
                .collect();
            Tensor::from_vec(d, &[gsz, len, spec.extero_dim])
        });
        let rgb = spec
            .cameras
            .iter()
            .enumerate()
            .map(|(i, c)| {
                let d: Vec<u8> = rows().flat_map(|r| r.rgb[i].iter().copied()).collect();
                TensorU8::from_vec(d, &[gsz, len, c.height, c.width, 3])
            })
            .collect();
        SeqBatch {
            proprio: Tensor::from_vec(proprio, &[gsz, len, spec.proprio_dim]),
            extero,
            rgb,
            extero_present: rows().map(|r| r.present).collect(),
        }
    }

    /// Runs `run` (a sequence forward returning `[G,len,A]`) on every group of envs with equal
    /// window length; returns the last position of each env's window, `[B,A]`.
    pub fn recompute(
        &self,
        spec: &EnvSpec,
        mut run: impl FnMut(&SeqBatch, &[usize]) -> Result<Tensor>,
    ) -> Result<Tensor> {
        let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (e, q) in self.envs.iter().enumerate() {
            groups.entry(q.len()).or_default().push(e);
        }
        let a = spec.action_dim;
        let mut out = vec![0.0f32; self.envs.len() * a];
        for (len, envs) in groups {
            let y = run(&self.batch(spec, &envs, len), &envs)?;
            for (i, &e) in envs.iter().enumerate() {
                let src = (i * len + len - 1) * a;
                out[e * a..(e + 1) * a].copy_from_slice(&y.data()[src..src + a]);
            }
        }
        Ok(Tensor::from_vec(out, &[self.envs.len(), a]))
    }
}
