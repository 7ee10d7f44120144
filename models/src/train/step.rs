//! One optimizer step, data-parallel over threads: the batch is split into chunks, each
//! chunk's forward/backward runs on its own `Graph` in rayon, gradients are summed in order.
//!
//! Each chunk's masked-MSE (in normalized action units when the policy has a normalizer) is
//! weighted by its share of supervised rows, so the total is the loss of the whole batch (one
//! mean over all supervised rows, as with one thread). Kernels run sequentially inside rayon
//! workers; with one chunk the step runs on the calling thread and kernels may use the pool
//! themselves. Fixed seed + chunk count ⇒ bitwise-equal results.

use super::batch::TrainBatch;
use crate::error::{ModelError, Result};
use crate::policy::Policy;
use crosta_autograd::{clip_coefficient, grad_norm, AdamW, Gradients, Graph, Optimizer};
use crosta_core::rng::{normal_tensor, Rng};
use crosta_core::{EnvSpec, TensorU8};
use rayon::prelude::*;
use std::time::Instant;

/// What one step measured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepStats {
    /// Masked MSE of the batch (before the update).
    pub loss: f32,
    /// Global gradient norm before clipping.
    pub grad_norm: f32,
    /// Rows that counted in the loss.
    pub supervised_rows: usize,
}

/// Forward + backward of one chunk, its loss scaled by `weight`.
fn chunk_grads(policy: &dyn Policy, c: &TrainBatch, weight: f32) -> Result<(f32, Gradients)> {
    let g = Graph::new();
    let pred = policy.forward_sequence(&g, &c.seq)?;
    let ps = g.shape(pred);
    if ps != c.targets.shape() {
        return Err(ModelError::PolicyInput {
            field: "forward_sequence output".into(),
            expected: format!("{:?}", c.targets.shape()),
            found: format!("{ps:?}"),
        });
    }
    // With a normalizer the loss is the MSE in normalized action units, ((pred − target)/std)²
    // per dimension: its gradient is that of the inner model trained on normalized targets.
    let (pred, target) = match policy.normalizer() {
        Some(n) => (
            n.action.normalize_var(&g, pred),
            g.constant(n.action.normalize(&c.targets)),
        ),
        None => (pred, g.constant(c.targets.clone())),
    };
    let loss = g.mse_masked(pred, target, &c.row_mask);
    let scaled = g.scale(loss, weight);
    let value = g.value(scaled).item();
    let grads = g.backward(scaled);
    Ok((value, grads))
}

/// Computes the batch loss and accumulates its gradients into `policy`'s parameters
/// (cleared first), over `threads` chunks. Returns the loss and the supervised row count.
pub fn compute_gradients(
    policy: &mut dyn Policy,
    batch: &TrainBatch,
    threads: usize,
) -> Result<(f32, usize)> {
    policy.params_mut().zero_grad();
    let total = batch.supervised_rows();
    if total == 0 {
        return Ok((0.0, 0));
    }
    let chunks = batch.split(threads);
    let work: Vec<(&TrainBatch, f32)> = chunks
        .iter()
        .map(|c| (c, (c.supervised_rows() as f64 / total as f64) as f32))
        .filter(|(_, w)| *w > 0.0)
        .collect();
    let shared: &dyn Policy = &*policy;
    let results: Vec<Result<(f32, Gradients)>> = if work.len() == 1 {
        vec![chunk_grads(shared, work[0].0, work[0].1)]
    } else {
        work.par_iter()
            .map(|&(c, w)| chunk_grads(shared, c, w))
            .collect()
    };
    let mut loss = 0.0f64;
    let mut passes = Vec::with_capacity(results.len());
    for r in results {
        let (l, grads) = r?;
        loss += l as f64;
        passes.push(grads);
    }
    policy.params_mut().accumulate_passes(passes);
    Ok((loss as f32, total))
}

/// One full optimizer step at learning rate `lr`: gradients, clipping (`clip` 0 = off),
/// finiteness check, AdamW update. `step` (1-based) names the step in errors; on a
/// non-finite loss or gradient nothing is updated. A batch without supervised rows is skipped.
pub fn train_step(
    policy: &mut dyn Policy,
    opt: &mut AdamW,
    batch: &TrainBatch,
    threads: usize,
    clip: f32,
    lr: f32,
    step: usize,
) -> Result<StepStats> {
    let (loss, rows) = compute_gradients(policy, batch, threads)?;
    let store = policy.params_mut();
    let max_norm = if clip > 0.0 { clip } else { f32::INFINITY };
    let grad_norm = if rows == 0 { 0.0 } else { grad_norm(store) };
    if !loss.is_finite() || !grad_norm.is_finite() {
        store.zero_grad();
        return Err(ModelError::Training {
            step,
            detail: format!(
                "non-finite loss {loss} or gradient norm {grad_norm}; parameters not updated"
            ),
        });
    }
    if rows > 0 {
        opt.set_lr(lr);
        // Clipping (torch's clip_grad_norm_ factor) is applied inside the update.
        opt.step_with_grad_scale(store, clip_coefficient(grad_norm, max_norm));
    }
    store.zero_grad();
    // The NaN guard's second half: a finite gradient can still give non-finite parameters
    // (e.g. from corrupt optimizer state); the run stops before any checkpoint sees them.
    let params = store.iter().map(|(_, p)| (p.name.as_str(), &*p.value));
    if let Some(bad) = crate::checkpoint::first_non_finite_in(params) {
        return Err(ModelError::Training {
            step,
            detail: format!("non-finite parameter after the update: {bad}"),
        });
    }
    Ok(StepStats {
        loss,
        grad_norm,
        supervised_rows: rows,
    })
}

/// A random batch fitting `spec` (B windows of L steps, all rows supervised), for benches.
pub fn synthetic_batch(spec: &EnvSpec, b: usize, l: usize, seed: u64) -> TrainBatch {
    let mut rng = Rng::new(seed);
    let seq = crate::observation::SeqBatch {
        proprio: normal_tensor(&mut rng, &[b, l, spec.proprio_dim], 0.0, 1.0),
        extero: (spec.extero_dim > 0)
            .then(|| normal_tensor(&mut rng, &[b, l, spec.extero_dim], 0.0, 1.0)),
        rgb: spec
            .cameras
            .iter()
            .map(|c| {
                TensorU8::from_fn(&[b, l, c.height, c.width, 3], |_| {
                    (rng.next_u64() & 0xff) as u8
                })
            })
            .collect(),
        extero_present: vec![true; b * l],
    };
    TrainBatch {
        seq,
        targets: normal_tensor(&mut rng, &[b, l, spec.action_dim], 0.0, 0.5),
        row_mask: vec![1.0; b * l],
    }
}

/// Mean wall-clock seconds per training step (forward, backward, clipping, AdamW) over `n`
/// steps on `batch`, after one warm-up step; the policy's parameters are trained in place.
pub fn time_train_steps(
    policy: &mut dyn Policy,
    batch: &TrainBatch,
    threads: usize,
    n: usize,
) -> Result<f64> {
    let mut opt = AdamW::new(8e-5);
    train_step(policy, &mut opt, batch, threads, 1.0, 8e-5, 1)?;
    let n = n.max(1);
    let t0 = Instant::now();
    for i in 0..n {
        train_step(policy, &mut opt, batch, threads, 1.0, 8e-5, i + 2)?;
    }
    Ok(t0.elapsed().as_secs_f64() / n as f64)
}
