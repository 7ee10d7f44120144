//! End-to-end proof that the engine trains: a 2-hidden-layer MLP fits a smooth regression
//! target through the tape, masked MSE and AdamW, and its loss falls by more than 100×.

use crosta_autograd::{AdamW, Graph, Optimizer, ParamStore};
use crosta_core::rng::{linear_init, uniform_tensor, Rng};
use crosta_core::Tensor;

fn target(x: &Tensor) -> Tensor {
    // y = [sin(2 x0) + x1², x0·x1] for x ∈ [-1, 1]²
    let rows = x.dim(0);
    let mut y = Vec::with_capacity(rows * 2);
    for r in 0..rows {
        let (a, b) = (x.data()[2 * r], x.data()[2 * r + 1]);
        y.push((2.0 * a).sin() + b * b);
        y.push(a * b);
    }
    Tensor::from_vec(y, &[rows, 2])
}

#[test]
fn mlp_loss_falls_100x() {
    let mut rng = Rng::new(42);
    let mut store = ParamStore::new();
    let dims = [2usize, 64, 64, 2];
    let mut layers = Vec::new();
    for (i, w) in dims.windows(2).enumerate() {
        let (wt, bt) = linear_init(&mut rng, w[1], w[0]);
        layers.push((
            store.add(format!("layers.{i}.weight"), wt),
            store.add(format!("layers.{i}.bias"), bt),
        ));
    }
    let x = uniform_tensor(&mut rng, &[256, 2], -1.0, 1.0);
    let y = target(&x);
    let mask = vec![1.0f32; 256];
    let mut opt = AdamW::new(3e-3).with_weight_decay(0.0);
    let mut losses = Vec::new();
    for _ in 0..1500 {
        let g = Graph::new();
        let mut h = g.constant(x.clone());
        for (i, &(w, b)) in layers.iter().enumerate() {
            h = g.linear(h, store.leaf(&g, w), Some(store.leaf(&g, b)));
            if i + 1 < layers.len() {
                h = g.tanh(h);
            }
        }
        let loss = g.mse_masked(h, g.constant(y.clone()), &mask);
        losses.push(g.value(loss).item());
        let grads = g.backward(loss);
        store.zero_grad();
        store.accumulate(&grads);
        drop(g);
        opt.step(&mut store);
    }
    let first = losses[0];
    let last = *losses.last().unwrap();
    assert!(
        last.is_finite() && last < first / 100.0,
        "loss fell from {first} to {last} (want > 100×)"
    );
}
