//! Per-feature normalization of a policy's state inputs and actions (standard practice in
//! LeRobot and robomimic): every proprio / extero feature and every action dimension is mapped
//! to `(x − mean) / std`, with mean and std computed from the training dataset.
//!
//! Why: ManiSkill state vectors mix metres, quaternions and velocities, unscaled; behaviour
//! cloning on them learns badly. The statistics travel with the policy (checkpoint tensors
//! `normalizer.{proprio,extero,action}.{mean,std}`, see [`Normalizer::tensors`]) and are applied
//! by [`NormalizedPolicy`](crate::normalized_policy::NormalizedPolicy), so every caller still
//! sees raw units. Images are not normalized (the encoder scales them already).
//!
//! Statistics: population mean and std (divide by n) per feature in f64. Observations over
//! every step of every episode; actions over clean steps only (the loss sees only those, and
//! perturbed steps' actions are not demonstrations). Stds are floored at [`OBS_STD_FLOOR`] and
//! [`ACTION_STD_FLOOR`] so a feature that is (nearly) constant in the data does not blow small
//! deviations up at inference.

use crate::data::Dataset;
use crate::error::{pstr, ModelError, Result};
use crosta_autograd::{Graph, Var};
use crosta_core::io::SafeFile;
use crosta_core::{EnvSpec, Tensor};

/// Name prefix of the normalizer's tensors in a checkpoint.
pub const NORMALIZER_PREFIX: &str = "normalizer.";

/// Smallest std of an observation feature (units of the raw feature). A feature constant in
/// the data gets this std: a deviation of 0.1 at inference then reads as 10 std, not ∞.
pub const OBS_STD_FLOOR: f32 = 1e-2;

/// Smallest std of an action dimension. Lower than [`OBS_STD_FLOOR`] because actions are
/// outputs: a constant dimension is learned as its mean and the floor only bounds how much
/// a normalized-unit error is shrunk when converted back.
pub const ACTION_STD_FLOOR: f32 = 1e-3;

/// One per-feature affine map: normalized = (raw − mean) / std, raw = normalized · std + mean.
#[derive(Clone, Debug, PartialEq)]
pub struct Affine {
    /// Per-feature mean (raw units).
    pub mean: Vec<f32>,
    /// Per-feature standard deviation (raw units, > 0).
    pub std: Vec<f32>,
}

/// `f(x, mean, std)` applied to each row of `x` (rows along the last axis, length `mean.len()`).
fn map_rows(x: &Tensor, a: &Affine, f: impl Fn(f32, f32, f32) -> f32) -> Tensor {
    let n = a.dim();
    assert_eq!(
        x.shape().last().copied(),
        Some(n),
        "normalizer of {n} features applied to a tensor of shape {:?}",
        x.shape()
    );
    let mut out = Vec::with_capacity(x.numel());
    for row in x.data().chunks_exact(n) {
        out.extend(
            row.iter()
                .zip(&a.mean)
                .zip(&a.std)
                .map(|((&v, &m), &s)| f(v, m, s)),
        );
    }
    Tensor::from_vec(out, x.shape())
}

impl Affine {
    /// The identity map on `n` features (mean 0, std 1).
    pub fn identity(n: usize) -> Affine {
        Affine {
            mean: vec![0.0; n],
            std: vec![1.0; n],
        }
    }

    /// Number of features.
    pub fn dim(&self) -> usize {
        self.mean.len()
    }

    /// `(x − mean) / std` over the last axis of `x` (panics if its length is not `dim()`).
    pub fn normalize(&self, x: &Tensor) -> Tensor {
        map_rows(x, self, |v, m, s| (v - m) / s)
    }

    /// `z · std + mean` over the last axis of `z` (panics if its length is not `dim()`).
    pub fn denormalize(&self, z: &Tensor) -> Tensor {
        map_rows(z, self, |v, m, s| v * s + m)
    }

    fn constants(&self, g: &Graph) -> (Var, Var) {
        let n = [self.dim()];
        (
            g.constant(Tensor::from_vec(self.mean.clone(), &n)),
            g.constant(Tensor::from_vec(self.std.clone(), &n)),
        )
    }

    /// [`Affine::normalize`] on the graph (mean and std are constants).
    pub fn normalize_var(&self, g: &Graph, x: Var) -> Var {
        let (m, s) = self.constants(g);
        g.div(g.sub(x, m), s)
    }

    /// [`Affine::denormalize`] on the graph (mean and std are constants).
    pub fn denormalize_var(&self, g: &Graph, z: Var) -> Var {
        let (m, s) = self.constants(g);
        g.add(g.mul(z, s), m)
    }

    /// Checks length `dim` (named `what`), finiteness and std > 0; the message names the
    /// tensor (`{name}.mean` / `{name}.std`).
    fn check(&self, name: &str, dim: usize, what: &str) -> std::result::Result<(), String> {
        for (part, v) in [("mean", &self.mean), ("std", &self.std)] {
            if v.len() != dim {
                return Err(format!(
                    "tensor '{name}.{part}' has {} values, expected {dim} ({what} of the env spec)",
                    v.len()
                ));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(format!(
                    "tensor '{name}.{part}' holds a non-finite value ({} at index {i})",
                    v[i]
                ));
            }
        }
        if let Some(i) = self.std.iter().position(|&s| s <= 0.0) {
            return Err(format!(
                "tensor '{name}.std' must be > 0 everywhere, found {} at index {i}",
                self.std[i]
            ));
        }
        Ok(())
    }
}

/// The normalization of one policy: proprio, extero (when the spec has any) and actions.
#[derive(Clone, Debug, PartialEq)]
pub struct Normalizer {
    /// Proprioception, `proprio_dim` features.
    pub proprio: Affine,
    /// Exteroceptive state, `extero_dim` features (None exactly when `extero_dim` is 0).
    pub extero: Option<Affine>,
    /// Actions, `action_dim` features.
    pub action: Affine,
}

/// The normalizer's parts, as named in checkpoint tensors (`normalizer.<part>.mean`).
const PARTS: [&str; 3] = ["proprio", "extero", "action"];

impl Normalizer {
    /// Statistics of `ds` (see the module docs). Reads every episode once.
    pub fn from_dataset(ds: &Dataset) -> Result<Normalizer> {
        let mut acc = StatsBuilder::new(ds.spec());
        for i in 0..ds.len() {
            let ep = ds.episode(i)?;
            acc.add_episode(&ep.proprio, ep.extero.as_ref(), &ep.action, &ep.clean);
        }
        acc.finish(&pstr(ds.dir()))
    }

    /// The parts present, in checkpoint order: (tensor-name prefix, spec field, map).
    fn parts(&self) -> Vec<(String, &'static str, &Affine)> {
        [
            Some(&self.proprio),
            self.extero.as_ref(),
            Some(&self.action),
        ]
        .into_iter()
        .zip(PARTS)
        .filter_map(|(a, p)| a.map(|a| (format!("{NORMALIZER_PREFIX}{p}"), p, a)))
        .collect()
    }

    /// Checks the normalizer against `spec`: lengths, finiteness, std > 0. The error is one
    /// line naming the tensor (`normalizer.proprio.std`, …).
    pub fn check(&self, spec: &EnvSpec) -> std::result::Result<(), String> {
        match (spec.extero_dim, &self.extero) {
            (0, Some(_)) => {
                return Err(format!(
                    "tensors '{NORMALIZER_PREFIX}extero.*' given, but the env spec has extero_dim 0"
                ))
            }
            (e, None) if e > 0 => {
                return Err(format!(
                    "tensor '{NORMALIZER_PREFIX}extero.mean' is missing (the env spec has extero_dim {e})"
                ))
            }
            _ => {}
        }
        for (name, part, a) in self.parts() {
            let dim = match part {
                "proprio" => spec.proprio_dim,
                "extero" => spec.extero_dim,
                _ => spec.action_dim,
            };
            a.check(&name, dim, &format!("{part}_dim"))?;
        }
        Ok(())
    }

    /// The checkpoint tensors: `normalizer.<part>.mean` / `.std`, each 1-D f32.
    pub fn tensors(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, _, a) in self.parts() {
            let n = [a.dim()];
            out.push((format!("{name}.mean"), Tensor::from_vec(a.mean.clone(), &n)));
            out.push((format!("{name}.std"), Tensor::from_vec(a.std.clone(), &n)));
        }
        out
    }

    /// The normalizer stored in a checkpoint, checked against `spec`; `None` when the file has
    /// no `normalizer.*` tensor (a checkpoint trained without normalization).
    pub fn read(file: &SafeFile, spec: &EnvSpec) -> Result<Option<Normalizer>> {
        let names: Vec<String> = file
            .names()
            .into_iter()
            .filter(|n| n.starts_with(NORMALIZER_PREFIX))
            .collect();
        if names.is_empty() {
            return Ok(None);
        }
        let bad = |detail: String| ModelError::Checkpoint {
            path: pstr(file.path()),
            detail,
        };
        let known: Vec<String> = PARTS
            .iter()
            .flat_map(|p| ["mean", "std"].map(|s| format!("{NORMALIZER_PREFIX}{p}.{s}")))
            .collect();
        if let Some(n) = names.iter().find(|n| !known.contains(n)) {
            return Err(bad(format!(
                "unknown tensor '{n}' (a normalizer has {})",
                known.join(", ")
            )));
        }
        let read = |part: &str| -> Result<Option<Affine>> {
            let name = |s: &str| format!("{NORMALIZER_PREFIX}{part}.{s}");
            let (m, s) = (name("mean"), name("std"));
            match (file.contains(&m), file.contains(&s)) {
                (false, false) => return Ok(None),
                (true, false) => {
                    return Err(bad(format!("tensor '{s}' is missing ('{m}' is given)")))
                }
                (false, true) => {
                    return Err(bad(format!("tensor '{m}' is missing ('{s}' is given)")))
                }
                (true, true) => {}
            }
            let vec_of = |n: &str| -> Result<Vec<f32>> {
                let t = file.f32(n)?;
                if t.rank() != 1 {
                    return Err(bad(format!(
                        "tensor '{n}' has shape {:?}, expected one dimension",
                        t.shape()
                    )));
                }
                Ok(t.into_data())
            };
            Ok(Some(Affine {
                mean: vec_of(&m)?,
                std: vec_of(&s)?,
            }))
        };
        let required = |part: &str| -> Result<Affine> {
            read(part)?.ok_or_else(|| {
                bad(format!(
                    "tensor '{NORMALIZER_PREFIX}{part}.mean' is missing (the file has other normalizer tensors)"
                ))
            })
        };
        let n = Normalizer {
            proprio: required("proprio")?,
            extero: read("extero")?,
            action: required("action")?,
        };
        n.check(spec).map_err(bad)?;
        Ok(Some(n))
    }
}

/// Running per-feature mean and sum of squared deviations (Welford), in f64.
#[derive(Clone, Debug)]
struct FeatureStats {
    n: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
}

impl FeatureStats {
    fn new(dim: usize) -> FeatureStats {
        FeatureStats {
            n: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
        }
    }

    fn add_row(&mut self, row: &[f32]) {
        self.n += 1;
        let inv_n = 1.0 / self.n as f64;
        for ((m, m2), &x) in self.mean.iter_mut().zip(&mut self.m2).zip(row) {
            let d = x as f64 - *m;
            *m += d * inv_n;
            *m2 += d * (x as f64 - *m);
        }
    }

    /// Mean and floored population std as f32; None without any row.
    fn finish(&self, floor: f32) -> Option<Affine> {
        (self.n > 0).then(|| Affine {
            mean: self.mean.iter().map(|&m| m as f32).collect(),
            std: self
                .m2
                .iter()
                .map(|&m2| ((m2 / self.n as f64).sqrt() as f32).max(floor))
                .collect(),
        })
    }
}

/// Accumulates a [`Normalizer`] episode by episode (shared by [`Normalizer::from_dataset`]
/// and the trainer, which has the episodes in memory already).
#[derive(Clone, Debug)]
pub(crate) struct StatsBuilder {
    spec: EnvSpec,
    proprio: FeatureStats,
    extero: Option<FeatureStats>,
    action: FeatureStats,
}

impl StatsBuilder {
    pub(crate) fn new(spec: &EnvSpec) -> StatsBuilder {
        StatsBuilder {
            spec: spec.clone(),
            proprio: FeatureStats::new(spec.proprio_dim),
            extero: (spec.extero_dim > 0).then(|| FeatureStats::new(spec.extero_dim)),
            action: FeatureStats::new(spec.action_dim),
        }
    }

    /// One episode: `[T,P]`, `[T,E]`, `[T,A]` and T clean flags (shapes as validated by the
    /// dataset reader).
    pub(crate) fn add_episode(
        &mut self,
        proprio: &Tensor,
        extero: Option<&Tensor>,
        action: &Tensor,
        clean: &[u8],
    ) {
        let s = &self.spec;
        for row in proprio.data().chunks_exact(s.proprio_dim) {
            self.proprio.add_row(row);
        }
        if let (Some(acc), Some(x)) = (&mut self.extero, extero) {
            for row in x.data().chunks_exact(s.extero_dim) {
                acc.add_row(row);
            }
        }
        for (row, &c) in action.data().chunks_exact(s.action_dim).zip(clean) {
            if c == 1 {
                self.action.add_row(row);
            }
        }
    }

    /// The normalizer; `source` names the data in errors (no steps, no clean steps, values
    /// too large for f32 statistics).
    pub(crate) fn finish(&self, source: &str) -> Result<Normalizer> {
        let bad = |detail: String| ModelError::InvalidArgument {
            name: "dataset".into(),
            detail: format!("{source}: cannot compute normalization statistics: {detail}"),
        };
        let proprio = self
            .proprio
            .finish(OBS_STD_FLOOR)
            .ok_or_else(|| bad("it has no steps".into()))?;
        let action = self
            .action
            .finish(ACTION_STD_FLOOR)
            .ok_or_else(|| bad("it has no clean steps (clean = 1)".into()))?;
        let extero = self
            .extero
            .as_ref()
            .map(|e| {
                e.finish(OBS_STD_FLOOR)
                    .ok_or_else(|| bad("it has no exteroceptive rows".into()))
            })
            .transpose()?;
        let n = Normalizer {
            proprio,
            extero,
            action,
        };
        n.check(&self.spec).map_err(bad)?;
        Ok(n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{DatasetWriter, EpisodeMeta, EpisodeRecord};
    use crosta_core::rng::{normal_tensor, Rng};
    use std::collections::BTreeMap;

    fn spec() -> EnvSpec {
        EnvSpec {
            task: "norm-test".into(),
            backend: "embedded".into(),
            control_mode: "pd_joint_delta_pos".into(),
            proprio_dim: 3,
            extero_dim: 4,
            cameras: vec![],
            action_dim: 2,
            control_hz: 20.0,
            max_episode_steps: 100,
        }
    }

    /// Random episodes with per-feature offsets and scales (metres next to velocities), one
    /// constant proprio feature and random clean flags; perturbed actions are far off.
    fn episodes() -> Vec<EpisodeRecord> {
        let mut rng = Rng::new(5);
        [7usize, 12, 3, 9]
            .iter()
            .map(|&t| {
                let scale = |x: Tensor, off: &[f32], sc: &[f32]| {
                    let n = off.len();
                    Tensor::from_fn(x.shape(), |i| x.data()[i] * sc[i % n] + off[i % n])
                };
                let p = normal_tensor(&mut rng, &[t, 3], 0.0, 1.0);
                let e = normal_tensor(&mut rng, &[t, 4], 0.0, 1.0);
                let a = normal_tensor(&mut rng, &[t, 2], 0.0, 1.0);
                let clean: Vec<u8> = (0..t).map(|_| u8::from(rng.below(4) != 0)).collect();
                let mut action = scale(a, &[0.5, -2.0], &[0.1, 3.0]);
                for (row, &c) in action.data_mut().chunks_exact_mut(2).zip(&clean) {
                    if c == 0 {
                        row.fill(100.0);
                    }
                }
                EpisodeRecord {
                    proprio: scale(p, &[1.5, 7.0, -3.0], &[0.02, 0.0, 4.0]),
                    extero: Some(scale(e, &[0.0, 1.0, 2.0, -1.0], &[1.0, 0.5, 10.0, 0.3])),
                    rgb: BTreeMap::new(),
                    action,
                    clean,
                    meta: EpisodeMeta::default(),
                }
            })
            .collect()
    }

    /// Two-pass f64 mean and population std of `rows`.
    fn naive(rows: &[&[f32]]) -> (Vec<f64>, Vec<f64>) {
        let d = rows[0].len();
        let n = rows.len() as f64;
        let mean: Vec<f64> = (0..d)
            .map(|j| rows.iter().map(|r| r[j] as f64).sum::<f64>() / n)
            .collect();
        let std = (0..d)
            .map(|j| {
                let ss: f64 = rows.iter().map(|r| (r[j] as f64 - mean[j]).powi(2)).sum();
                (ss / n).sqrt()
            })
            .collect();
        (mean, std)
    }

    fn assert_affine(got: &Affine, (mean, std): (Vec<f64>, Vec<f64>), floor: f32, what: &str) {
        for j in 0..mean.len() {
            let (m, s) = (mean[j] as f32, (std[j] as f32).max(floor));
            let tol = |x: f32| 1e-6 * x.abs().max(1.0);
            assert!(
                (got.mean[j] - m).abs() <= tol(m),
                "{what} mean[{j}]: {} vs {m}",
                got.mean[j]
            );
            assert!(
                (got.std[j] - s).abs() <= tol(s),
                "{what} std[{j}]: {} vs {s}",
                got.std[j]
            );
        }
    }

    #[test]
    fn stats_match_a_naive_f64_computation_with_clean_only_actions() {
        let sp = spec();
        let eps = episodes();
        let dir = tempfile::tempdir().unwrap();
        let mut w = DatasetWriter::create(dir.path(), &sp, serde_json::json!({}), 2).unwrap();
        for e in eps.clone() {
            w.append(e).unwrap();
        }
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let n = Normalizer::from_dataset(&ds).unwrap();
        let rows = |f: &dyn Fn(&EpisodeRecord) -> &Tensor, d: usize, clean_only: bool| {
            let mut v: Vec<&[f32]> = Vec::new();
            for e in &eps {
                for (r, &c) in f(e).data().chunks_exact(d).zip(&e.clean) {
                    if !clean_only || c == 1 {
                        v.push(r);
                    }
                }
            }
            v
        };
        let p = rows(&|e| &e.proprio, 3, false);
        let x = rows(&|e| e.extero.as_ref().unwrap(), 4, false);
        let a = rows(&|e| &e.action, 2, true);
        assert_eq!(p.len(), 31);
        assert!(a.len() < 31, "the test needs perturbed steps");
        assert_affine(&n.proprio, naive(&p), OBS_STD_FLOOR, "proprio");
        assert_affine(
            n.extero.as_ref().unwrap(),
            naive(&x),
            OBS_STD_FLOOR,
            "extero",
        );
        assert_affine(&n.action, naive(&a), ACTION_STD_FLOOR, "action");
        // the constant proprio feature gets the floor; the perturbed actions (100) stay out
        assert_eq!(n.proprio.std[1], OBS_STD_FLOOR);
        assert!((n.proprio.mean[1] - 7.0).abs() < 1e-6);
        assert!(
            n.action.mean.iter().all(|m| m.abs() < 10.0),
            "{:?}",
            n.action
        );
        assert!(n.check(&sp).is_ok());
    }

    #[test]
    fn normalize_and_denormalize_are_inverse_on_tensors_and_graphs() {
        let a = Affine {
            mean: vec![1.0, -2.0, 0.5],
            std: vec![0.5, 4.0, 1e-3],
        };
        let x = Tensor::from_fn(&[2, 2, 3], |i| i as f32 * 0.3 - 1.0);
        let z = a.normalize(&x);
        let want = (x.data()[5] - 0.5) / 1e-3;
        assert_eq!(z.data()[5], want);
        assert!(a.denormalize(&z).max_abs_diff(&x) < 1e-5);
        let g = Graph::inference();
        let zv = a.normalize_var(&g, g.constant(x.clone()));
        assert_eq!(g.value(zv).data(), z.data());
        let back = a.denormalize_var(&g, zv);
        assert_eq!(g.value(back).data(), a.denormalize(&z).data());
        assert_eq!(Affine::identity(3).normalize(&x).data(), x.data());
    }

    #[test]
    fn empty_or_unclean_data_is_a_clear_error() {
        let sp = spec();
        let e = StatsBuilder::new(&sp).finish("ds").unwrap_err().to_string();
        assert!(e.contains("ds") && e.contains("no steps"), "{e}");
        let mut b = StatsBuilder::new(&sp);
        let ep = &episodes()[0];
        b.add_episode(&ep.proprio, ep.extero.as_ref(), &ep.action, &[0; 7]);
        let e = b.finish("ds").unwrap_err().to_string();
        assert!(e.contains("no clean steps"), "{e}");
    }
}
