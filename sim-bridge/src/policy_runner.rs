//! `PolicyRunner`: adapts a `crosta_models::Policy` to `VecEnv`'s batch policy — `BatchObs` →
//! `StepObs`, one `policy.step` per env step for the whole batch, actions clamped to [−1, 1].
//!
//! It keeps the policy's `EpisodeState` (histories reset by the batch's `episode_start` flags),
//! applies a masking schedule to `extero_present`, times the policy, and can evaluate with a
//! shorter history K than the model was trained with (see [`PolicyRunner::with_history`]:
//! the model's state does it, `EpisodeState::with_history`).

use crate::env::Frames;
use crate::error::SimError;
use crate::masking::MaskSchedule;
use crate::vec_env::{BatchObs, BatchPolicy};
use crosta_core::{EnvSpec, Tensor, TensorU8};
use crosta_models::{Arch, EpisodeState, ModelError, Policy, StepMode, StepObs};
use std::ops::Range;
use std::time::Instant;

/// Errors of running policies in environments: from the simulator or from the model side.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// An environment, registry or option error.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A policy, checkpoint or dataset error.
    #[error(transparent)]
    Model(#[from] ModelError),
}

/// Result with [`BridgeError`].
pub type BridgeResult<T> = std::result::Result<T, BridgeError>;

fn invalid(msg: String) -> BridgeError {
    BridgeError::Sim(SimError::InvalidOption(msg))
}

/// Assembles the policy input for one step: proprio `[B,P]`, extero `[B,E]` (only when
/// `spec.extero_dim > 0`), one `[B,H,W,3]` image per camera of `spec`, `present` and the
/// batch's `episode_start` flags.
pub fn step_obs_from_batch(
    spec: &EnvSpec,
    obs: &BatchObs,
    present: &[bool],
) -> BridgeResult<StepObs> {
    let b = obs.batch;
    let check = |what: &str, want: usize, got: usize| {
        if want != got {
            Err(invalid(format!(
                "batch observation {what}: expected {want} values for batch {b}, found {got}"
            )))
        } else {
            Ok(())
        }
    };
    check("proprio", b * spec.proprio_dim, obs.proprio.len())?;
    check("extero", b * spec.extero_dim, obs.extero.len())?;
    check("episode_start", b, obs.episode_start.len())?;
    check("extero_present", b, present.len())?;
    check("cameras", spec.cameras.len(), obs.rgb.len())?;
    let mut rgb = Vec::with_capacity(spec.cameras.len());
    for cam in &spec.cameras {
        let f: &Frames = obs.rgb.iter().find(|f| f.name == cam.name).ok_or_else(|| {
            invalid(format!(
                "batch observation has no images of camera '{}'",
                cam.name
            ))
        })?;
        check(
            &format!("rgb.{}", cam.name),
            b * cam.height * cam.width * 3,
            f.data.len(),
        )?;
        rgb.push(TensorU8::from_vec(
            f.data.clone(),
            &[b, cam.height, cam.width, 3],
        ));
    }
    Ok(StepObs {
        proprio: Tensor::from_vec(obs.proprio.clone(), &[b, spec.proprio_dim]),
        extero: (spec.extero_dim > 0)
            .then(|| Tensor::from_vec(obs.extero.clone(), &[b, spec.extero_dim])),
        rgb,
        extero_present: present.to_vec(),
        episode_start: obs.episode_start.clone(),
    })
}

/// Drives a [`Policy`] over a batch of environments.
///
/// It steps either the whole batch ([`PolicyRunner::act`]) or fixed, disjoint blocks of rows
/// ([`PolicyRunner::act_rows`], one `EpisodeState` per block: `VecEnv` steps each worker
/// process's envs as soon as that worker answers). Every row's actions are the same bit for
/// bit either way: the policies' rows are independent (`rows_are_stepped_alike_whole_or_by_blocks`).
pub struct PolicyRunner<'p> {
    policy: &'p dyn Policy,
    num_envs: usize,
    settings: StateSettings,
    /// The state of each row block stepped so far (the whole batch is the block `0..B`),
    /// made at its first step.
    blocks: Vec<(Range<usize>, EpisodeState)>,
    mask: MaskSchedule,
    policy_secs: f64,
    /// Steps taken by each block.
    block_steps: Vec<usize>,
    error: Option<BridgeError>,
}

/// How the runner's episode states are made (each block's state alike).
#[derive(Clone, Copy, Debug)]
struct StateSettings {
    mode: StepMode,
    history: Option<usize>,
    bf16: bool,
    int8: bool,
}

impl<'p> PolicyRunner<'p> {
    /// A runner for `num_envs` environments stepping the policy in `mode`, with `mask`
    /// deciding `extero_present` (use [`MaskSchedule::none`] for standard inference).
    pub fn new(
        policy: &'p dyn Policy,
        num_envs: usize,
        mode: StepMode,
        mask: MaskSchedule,
    ) -> BridgeResult<Self> {
        if num_envs == 0 {
            return Err(invalid("num_envs must be at least 1".into()));
        }
        Ok(PolicyRunner {
            policy,
            num_envs,
            settings: StateSettings {
                mode,
                history: None,
                bf16: false,
                int8: false,
            },
            blocks: vec![],
            mask,
            policy_secs: 0.0,
            block_steps: vec![],
            error: None,
        })
    }

    /// The episode state of `rows` envs with this runner's settings.
    fn new_state(&self, rows: usize) -> BridgeResult<EpisodeState> {
        let s = self.settings;
        let mut st = self.policy.new_state(rows).with_mode(s.mode);
        if let Some(k) = s.history {
            st = st.with_history(k)?;
            if k < self.policy.config().history {
                st = st.with_mode(StepMode::Cached);
            }
        }
        Ok(st.with_bf16_weights(s.bf16).with_int8_weights(s.int8))
    }

    /// Evaluate with history K instead of the trained k (K ≤ k): the model's own
    /// [`EpisodeState::with_history`], so the action at t depends exactly on max(0, t−K)..t
    /// (the `Policy` window semantics with k = K). K > k is an error (the model never saw
    /// longer windows). K < k steps in `Cached` mode (the model replays the K+1 steps through
    /// its caches: identical to `Exact` for windows this short, and cheaper per step). Call
    /// before the first action.
    pub fn with_history(mut self, k: usize) -> BridgeResult<Self> {
        self.settings.history = Some(k);
        self.new_state(1)?;
        Ok(self)
    }

    /// Opt-in bf16 Cached steps (`EpisodeState::with_bf16_weights`; on AMX CPUs activations
    /// are rounded to bf16 too). Call before the first action.
    pub fn with_bf16_weights(mut self, on: bool) -> Self {
        self.settings.bf16 = on;
        self
    }

    /// Opt-in int8 Cached steps (`EpisodeState::with_int8_weights`). Call before the first
    /// action.
    pub fn with_int8_weights(mut self, on: bool) -> Self {
        self.settings.int8 = on;
        self
    }

    /// Actions `[B, A]` in [−1, 1] for the batch observation `obs`.
    pub fn act(&mut self, obs: &BatchObs) -> BridgeResult<Vec<f32>> {
        if obs.batch != self.num_envs {
            return Err(invalid(format!(
                "batch of {} observations, the runner was made for {} envs",
                obs.batch, self.num_envs
            )));
        }
        self.act_rows(0..self.num_envs, obs)
    }

    /// Actions `[R, A]` in [−1, 1] for rows `rows` of the batch alone (`obs` holds just those
    /// R rows). A runner steps fixed blocks: `rows` must be a block it stepped before or
    /// overlap none of them (the whole batch, [`PolicyRunner::act`], is the block `0..B`).
    pub fn act_rows(&mut self, rows: Range<usize>, obs: &BatchObs) -> BridgeResult<Vec<f32>> {
        let t0 = Instant::now();
        let spec = self.policy.spec();
        if rows.is_empty() || rows.end > self.num_envs || obs.batch != rows.len() {
            return Err(invalid(format!(
                "rows {rows:?} of {} envs with a batch of {} observations",
                self.num_envs, obs.batch
            )));
        }
        let b = match self.blocks.iter().position(|(r, _)| *r == rows) {
            Some(b) => b,
            None => {
                if let Some((r, _)) = self
                    .blocks
                    .iter()
                    .find(|(r, _)| r.start < rows.end && rows.start < r.end)
                {
                    return Err(invalid(format!(
                        "rows {rows:?} overlap the block {r:?} this runner steps"
                    )));
                }
                let st = self.new_state(rows.len())?;
                self.blocks.push((rows.clone(), st));
                self.block_steps.push(0);
                self.blocks.len() - 1
            }
        };
        let present = self.mask.next_rows(rows.start, &obs.episode_start);
        let step = step_obs_from_batch(spec, obs, &present)?;
        let y = self.policy.step(&mut self.blocks[b].1, &step)?;
        let a = spec.action_dim;
        if y.shape() != [rows.len(), a] {
            return Err(invalid(format!(
                "policy returned actions of shape {:?}, expected [{}, {a}]",
                y.shape(),
                rows.len()
            )));
        }
        if let Some(i) = y.data().iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!(
                "policy returned a non-finite action for env {} (joint {})",
                rows.start + i / a,
                i % a
            )));
        }
        let out = y.data().iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        self.policy_secs += t0.elapsed().as_secs_f64();
        self.block_steps[b] += 1;
        Ok(out)
    }

    /// Batch steps taken so far (stepped by blocks: the most steps of any block, i.e. the
    /// batch steps of the same run stepped whole).
    pub fn steps(&self) -> usize {
        self.block_steps.iter().copied().max().unwrap_or(0)
    }

    /// Seconds spent in the policy (input assembly, `step`, clamping) so far.
    pub fn policy_seconds(&self) -> f64 {
        self.policy_secs
    }

    /// The first error met while used as a [`BatchPolicy`] (it then returns zero actions).
    pub fn take_error(&mut self) -> Option<BridgeError> {
        self.error.take()
    }

    /// `r`, or zero actions for `rows` rows once an error was met (kept for `take_error`).
    fn or_zeros(
        &mut self,
        rows: usize,
        r: impl FnOnce(&mut Self) -> BridgeResult<Vec<f32>>,
    ) -> Vec<f32> {
        let zeros = vec![0.0; rows * self.policy.spec().action_dim];
        if self.error.is_some() {
            return zeros;
        }
        match r(self) {
            Ok(a) => a,
            Err(e) => {
                self.error = Some(e);
                zeros
            }
        }
    }
}

impl BatchPolicy for PolicyRunner<'_> {
    /// Like [`PolicyRunner::act`]; after an error, zero actions (see `take_error`).
    fn act(&mut self, obs: &BatchObs) -> Vec<f32> {
        self.or_zeros(obs.batch, |r| PolicyRunner::act(r, obs))
    }

    /// True where the policy's step runs only row-wise products: the decoder policies'
    /// Cached steps (sta, xattn, nohist: `step_linear` products whose per-row sums do not
    /// depend on the row count) and the recurrent/convolutional ones (tcn, lstm). Exact-mode
    /// sequence forwards of sta / xattn and sa go through the general GEMM, whose blocking
    /// depends on the row count, so a block's actions may differ from the whole batch's in
    /// the last bits: those step the whole batch (`rows_are_stepped_alike_whole_or_by_blocks`
    /// checks every claimed case bit for bit).
    fn steps_rows_alike(&self) -> bool {
        let s = self.settings;
        let cached = s.mode == StepMode::Cached
            || s.history.is_some_and(|k| k < self.policy.config().history);
        match self.policy.config().arch {
            Arch::Sta | Arch::Xattn => cached,
            Arch::Nohist | Arch::Tcn | Arch::Lstm => true,
            Arch::Sa => false,
        }
    }

    /// Like [`PolicyRunner::act_rows`]; after an error, zero actions.
    fn act_rows(&mut self, rows: Range<usize>, obs: &BatchObs) -> Vec<f32> {
        self.or_zeros(obs.batch, |r| PolicyRunner::act_rows(r, rows, obs))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registry::EnvOptions;
    use crate::vec_env::VecEnv;
    use crosta_models::{build_policy, ModelConfig};

    pub(crate) fn tiny_config(arch: Arch) -> ModelConfig {
        ModelConfig {
            d_model: 16,
            n_layers: 1,
            n_heads: 2,
            history: 3,
            n_extero_tokens: 2,
            cnn_channels: 4,
            rnn_hidden: 16,
            ..ModelConfig::small(arch)
        }
    }

    #[test]
    fn step_obs_shapes_state_and_camera() {
        let opts = EnvOptions {
            camera: true,
            image_size: 16,
            ..Default::default()
        };
        let mut v = VecEnv::make("planar-peg", &opts, 3, 0).unwrap();
        let spec = v.spec().clone();
        let obs = v.reset();
        let o = step_obs_from_batch(&spec, &obs, &[true, false, true]).unwrap();
        assert_eq!(o.proprio.shape(), [3, spec.proprio_dim]);
        assert_eq!(o.extero.as_ref().unwrap().shape(), [3, spec.extero_dim]);
        assert_eq!(o.rgb.len(), 1);
        assert_eq!(o.rgb[0].shape(), [3, 16, 16, 3]);
        assert_eq!(o.extero_present, vec![true, false, true]);
        assert_eq!(o.episode_start, vec![true; 3]);
        assert_eq!(
            &o.proprio.data()[spec.proprio_dim..],
            &obs.proprio[spec.proprio_dim..]
        );
        // Wrong flag count or a missing camera is an error, not a panic.
        assert!(step_obs_from_batch(&spec, &obs, &[true]).is_err());
        let mut no_cam = obs.clone();
        no_cam.rgb.clear();
        assert!(step_obs_from_batch(&spec, &no_cam, &[true; 3]).is_err());
    }

    #[test]
    fn runner_clamps_and_times() {
        let mut v = VecEnv::make("planar-peg", &EnvOptions::default(), 2, 0).unwrap();
        let p = build_policy(&tiny_config(Arch::Sta), v.spec(), 1).unwrap();
        let mut r =
            PolicyRunner::new(p.as_ref(), 2, StepMode::Exact, MaskSchedule::paper(2, 0)).unwrap();
        let mut obs = v.reset();
        for _ in 0..5 {
            let a = r.act(&obs).unwrap();
            assert_eq!(a.len(), 2 * v.spec().action_dim);
            assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
            obs = v.step(&a).unwrap().obs;
        }
        assert_eq!(r.steps(), 5);
        assert!(r.policy_seconds() > 0.0);
        let mut wrong =
            PolicyRunner::new(p.as_ref(), 3, StepMode::Exact, MaskSchedule::none(3)).unwrap();
        assert!(wrong.act(&obs).is_err());
        assert!(
            PolicyRunner::new(p.as_ref(), 1, StepMode::Exact, MaskSchedule::none(1))
                .unwrap()
                .with_history(4)
                .is_err()
        );
    }

    #[test]
    fn shorter_history_sees_exactly_the_last_k_plus_one_steps() {
        let (k, n) = (1usize, 2usize);
        let mut v = VecEnv::make("planar-peg", &EnvOptions::default(), n, 5).unwrap();
        let p = build_policy(&tiny_config(Arch::Sta), v.spec(), 3).unwrap();
        let mut short = PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n))
            .unwrap()
            .with_history(k)
            .unwrap();
        let mut full =
            PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n)).unwrap();
        let mut seen: Vec<BatchObs> = vec![];
        let mut obs = v.reset();
        let mut differs = false;
        for t in 0..6usize {
            seen.push(obs.clone());
            let xs = short.act(&obs).unwrap();
            let xf = full.act(&obs).unwrap();
            // Reference: a fresh state fed only the observations max(0, t−k)..=t.
            let mut fresh =
                PolicyRunner::new(p.as_ref(), n, StepMode::Exact, MaskSchedule::none(n)).unwrap();
            let mut xr = vec![];
            for (j, o) in seen[t.saturating_sub(k)..].iter().enumerate() {
                let mut o = o.clone();
                o.episode_start = vec![j == 0; n];
                xr = fresh.act(&o).unwrap();
            }
            let diff = |a: &[f32], b: &[f32]| {
                a.iter()
                    .zip(b)
                    .fold(0.0f32, |m, (p, q)| m.max((p - q).abs()))
            };
            assert!(
                diff(&xs, &xr) < 1e-5,
                "t {t}: shorter history differs from reference"
            );
            if t <= k {
                assert!(diff(&xs, &xf) < 1e-5, "t {t}: window not truncated yet");
            } else {
                differs |= diff(&xs, &xf) > 1e-6;
            }
            obs = v.step(&xs).unwrap().obs;
        }
        assert!(differs, "a shorter history never changed an action");
    }

    /// Batch observations of `n` envs at step t: seeded values, episode starts at t = 0 and
    /// on a few (env, step) pairs.
    fn obs_at(spec: &EnvSpec, n: usize, t: usize, rng: &mut crate::rng::SplitMix64) -> BatchObs {
        let (p, e) = (spec.proprio_dim, spec.extero_dim);
        BatchObs {
            batch: n,
            proprio_dim: p,
            extero_dim: e,
            proprio: (0..n * p).map(|_| rng.range(-1.0, 1.0)).collect(),
            extero: (0..n * e).map(|_| rng.range(-1.0, 1.0)).collect(),
            rgb: vec![],
            episode_start: (0..n)
                .map(|i| t == 0 || (t + i).is_multiple_of(7))
                .collect(),
        }
    }

    fn rows(o: &BatchObs, r: Range<usize>) -> BatchObs {
        let (p, e) = (o.proprio_dim, o.extero_dim);
        BatchObs {
            batch: r.len(),
            proprio: o.proprio[r.start * p..r.end * p].to_vec(),
            extero: o.extero[r.start * e..r.end * e].to_vec(),
            episode_start: o.episode_start[r].to_vec(),
            ..o.clone()
        }
    }

    /// Pipelined evaluation relies on it: stepping a batch by row blocks (each block its own
    /// state) gives every row the same actions, bit for bit, as stepping it whole — every
    /// arch, both step modes, the small config's real widths and a tiny one, masking on, a
    /// shorter history.
    #[test]
    fn rows_are_stepped_alike_whole_or_by_blocks() {
        let spec = crate::registry::make_env("planar-peg", &EnvOptions::default())
            .unwrap()
            .spec()
            .clone();
        let n = 8;
        let blocks = [0..3, 3..4, 4..8];
        let mut checked = 0;
        for arch in Arch::ALL {
            for cfg in [tiny_config(arch), ModelConfig::small(arch)] {
                let p = build_policy(&cfg, &spec, 7).unwrap();
                for (mode, masked, history) in [
                    (StepMode::Cached, false, None),
                    (StepMode::Exact, true, None),
                    (StepMode::Cached, true, Some(1)),
                ] {
                    let mask = || {
                        if masked {
                            MaskSchedule::paper(n, 3)
                        } else {
                            MaskSchedule::none(n)
                        }
                    };
                    let runner = || {
                        let r = PolicyRunner::new(p.as_ref(), n, mode, mask()).unwrap();
                        match history {
                            Some(k) if k <= p.config().history => r.with_history(k).unwrap(),
                            _ => r,
                        }
                    };
                    let (mut whole, mut split) = (runner(), runner());
                    let mut rng = crate::rng::SplitMix64::new(11);
                    for t in 0..12 {
                        let o = obs_at(&spec, n, t, &mut rng);
                        let a = whole.act(&o).unwrap();
                        let mut b = vec![];
                        // Blocks on one thread (as a pipelined evaluation steps them while
                        // its workers simulate), the whole batch with the thread pool.
                        for r in blocks.iter().rev() {
                            let mut x = crosta_core::threads::serial(|| {
                                split.act_rows(r.clone(), &rows(&o, r.clone()))
                            })
                            .unwrap();
                            x.extend(b);
                            b = x;
                        }
                        if !split.steps_rows_alike() {
                            // Not claimed (Exact-mode sequence forwards, sa): block and whole
                            // batch may differ in the last bits; evaluation steps them whole.
                            continue;
                        }
                        checked += 1;
                        assert_eq!(
                            a, b,
                            "{arch:?} d_model {} {mode:?} masked {masked} history {history:?} \
                             step {t}: rows stepped by blocks differ",
                            cfg.d_model
                        );
                    }

                    // Blocks are fixed: one overlapping another is an error, not a panic.
                    let o = obs_at(&spec, 2, 1, &mut rng);
                    assert!(split.act_rows(2..4, &o).is_err());
                    assert!(split.act_rows(7..9, &o).is_err());
                }
            }
        }
        // 5 archs claim some mode: sta/xattn Cached (2 of the 3 cases), nohist/tcn/lstm all 3.
        assert_eq!(checked, (2 * 2 + 3 * 3) * 2 * 12);
    }
}
