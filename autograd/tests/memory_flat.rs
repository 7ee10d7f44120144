//! Memory stays flat over a long training loop: 3000 steps of a tiny two-layer linear model with
//! AdamW, a fresh graph per step; resident memory at step 3000 ≈ resident memory at step 300.
//!
//! The only test in this binary, so no other test thread allocates while RSS is measured.

use crosta_autograd::optim::{clip_grad_norm, AdamW, Optimizer};
use crosta_autograd::{BackwardOp, Graph, ParamStore, Var};
use crosta_core::Tensor;
use std::sync::Arc;

/// Resident set size in bytes: `VmRSS` from `/proc/self/status` (in KiB, independent of the
/// page size), else the resident field of `/proc/self/statm` assuming 4 KiB pages.
fn rss_bytes() -> Option<u64> {
    if let Ok(s) = std::fs::read_to_string("/proc/self/status") {
        if let Some(line) = s.lines().find(|l| l.starts_with("VmRSS:")) {
            let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
            return Some(kb * 1024);
        }
    }
    let s = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = s.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// `mean((pred - target)²)` over all elements, with its backward rule (local: a loss op may
/// not exist yet in `ops/`).
struct MseBackward;

impl BackwardOp for MseBackward {
    fn name(&self) -> &'static str {
        "test_mse"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _output: &Tensor,
        grad_out: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (p, t) = (inputs[0], inputs[1]);
        let scale = 2.0 * grad_out.data()[0] / p.numel() as f32;
        let dp = Tensor::from_fn(p.shape(), |i| scale * (p.data()[i] - t.data()[i]));
        let dt = needs[1].then(|| dp.data().iter().map(|x| -x).collect::<Vec<f32>>());
        vec![
            needs[0].then_some(dp),
            dt.map(|d| Tensor::from_vec(d, t.shape())),
        ]
    }
}

fn mse(g: &Graph, pred: Var, target: Var) -> Var {
    let (p, t) = (g.value(pred), g.value(target));
    let n = p.numel() as f32;
    let loss: f32 = p
        .data()
        .iter()
        .zip(t.data())
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f32>()
        / n;
    g.apply(&[pred, target], Tensor::scalar(loss), MseBackward)
}

fn pseudo(i: usize, seed: usize) -> f32 {
    let h = (i as u32 ^ (seed as u32).wrapping_mul(0x9e37_79b9)).wrapping_mul(2_654_435_761);
    ((h >> 8) % 2001) as f32 / 1000.0 - 1.0
}

#[test]
fn memory_flat_over_3000_steps() {
    let Some(_) = rss_bytes() else {
        eprintln!("note: no /proc/self/status or statm; skipping the memory test");
        return;
    };
    let (batch, din, hidden, dout) = (64, 16, 64, 4);
    let x = Tensor::from_fn(&[batch, din], |i| pseudo(i, 1));
    let teacher = Tensor::from_fn(&[dout, din], |i| pseudo(i, 2));
    let y = crosta_core::ops::matmul::linear(&x, &teacher, None);

    let mut store = ParamStore::new();
    let w1 = store.add(
        "l1.weight",
        Tensor::from_fn(&[hidden, din], |i| 0.25 * pseudo(i, 3)),
    );
    let b1 = store.add("l1.bias", Tensor::zeros(&[hidden]));
    let w2 = store.add(
        "l2.weight",
        Tensor::from_fn(&[dout, hidden], |i| 0.12 * pseudo(i, 4)),
    );
    let b2 = store.add("l2.bias", Tensor::zeros(&[dout]));
    let mut opt = AdamW::new(3e-3);

    let mut first_loss = None;
    let mut last_loss = f32::NAN;
    let mut rss_300 = 0u64;
    for step in 1..=3000 {
        {
            let g = Graph::new();
            let xv = g.constant(x.clone());
            let yv = g.constant(y.clone());
            let h = g.linear(xv, store.leaf(&g, w1), Some(store.leaf(&g, b1)));
            let out = g.linear(h, store.leaf(&g, w2), Some(store.leaf(&g, b2)));
            let loss = mse(&g, out, yv);
            last_loss = g.value(loss).item();
            first_loss.get_or_insert(last_loss);
            let grads = g.backward(loss);
            store.accumulate(&grads);
        }
        // the graph is gone: the store holds the only reference to every value
        for (_, p) in store.iter() {
            assert_eq!(
                Arc::strong_count(&p.value),
                1,
                "step {step}: '{}' is still shared after the graph was dropped",
                p.name
            );
        }
        clip_grad_norm(&mut store, 10.0);
        opt.step(&mut store);
        store.zero_grad();
        if step % 100 == 0 {
            // an inference pass too: it must not retain anything either
            let g = Graph::inference();
            let xv = g.constant(x.clone());
            let h = g.linear(xv, store.leaf(&g, w1), Some(store.leaf(&g, b1)));
            let out = g.linear(h, store.leaf(&g, w2), Some(store.leaf(&g, b2)));
            assert_eq!(g.shape(out), vec![batch, dout]);
        }
        if step == 300 {
            rss_300 = rss_bytes().unwrap();
        }
    }
    let rss_3000 = rss_bytes().unwrap();
    let first = first_loss.unwrap();
    eprintln!(
        "loss {first:.4} -> {last_loss:.6}; RSS at step 300: {} KiB, at step 3000: {} KiB",
        rss_300 / 1024,
        rss_3000 / 1024
    );
    assert!(
        last_loss < 0.01 * first,
        "training did not converge: {first} -> {last_loss}"
    );
    let margin = 8 << 20;
    assert!(
        rss_3000 <= rss_300 + margin,
        "RSS grew from {} KiB (step 300) to {} KiB (step 3000): intermediates are leaking",
        rss_300 / 1024,
        rss_3000 / 1024
    );
}
