//! Finite-difference gradient check: compares the tape's gradients of
//! L = Σ w ⊙ f(inputs) (w fixed random weights) with central differences accumulated in f64.

use crate::graph::{Graph, Var};
use crosta_core::Tensor;

/// Settings for [`gradcheck`].
#[derive(Clone, Copy, Debug)]
pub struct GradcheckOpts {
    /// Finite-difference step.
    pub eps: f32,
    /// Allowed absolute error.
    pub atol: f64,
    /// Allowed error relative to the larger of the two gradient magnitudes.
    pub rtol: f64,
    /// Seed of the random output weights.
    pub seed: u64,
}

impl Default for GradcheckOpts {
    fn default() -> Self {
        GradcheckOpts {
            eps: 1e-2,
            atol: 2e-3,
            rtol: 2e-2,
            seed: 7,
        }
    }
}

/// Deterministic pseudo-random weights in [-1, 1] (splitmix64), independent of `crosta_core::rng`.
fn weights(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed.wrapping_add(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}

/// Checks the gradient of `f` with respect to every input. `f` builds its output from the
/// given leaf vars; it is called once on a recording graph and twice per input element on
/// inference graphs. Returns a message naming the first input and element that disagree.
pub fn gradcheck(
    inputs: &[Tensor],
    f: impl Fn(&Graph, &[Var]) -> Var,
    opts: GradcheckOpts,
) -> Result<(), String> {
    let eval = |xs: &[Tensor]| -> (Tensor, f64, Vec<f64>) {
        let g = Graph::inference();
        let vars: Vec<Var> = xs.iter().map(|x| g.constant(x.clone())).collect();
        let y = g.value(f(&g, &vars));
        let w = weights(y.numel(), opts.seed);
        let l = y.data().iter().zip(&w).map(|(&a, &b)| a as f64 * b).sum();
        ((*y).clone(), l, w)
    };
    let (_, _, w) = eval(inputs);
    let g = Graph::new();
    let vars: Vec<Var> = inputs.iter().map(|x| g.variable(x.clone())).collect();
    let y = f(&g, &vars);
    let seed = Tensor::from_vec(w.iter().map(|&v| v as f32).collect(), &g.shape(y));
    let grads = g.backward_with(y, seed);
    let mut xs: Vec<Tensor> = inputs.to_vec();
    for (i, v) in vars.iter().enumerate() {
        let analytic = grads
            .get(*v)
            .cloned()
            .unwrap_or_else(|| Tensor::zeros(inputs[i].shape()));
        for j in 0..inputs[i].numel() {
            let orig = xs[i].data()[j];
            xs[i].data_mut()[j] = orig + opts.eps;
            let (_, lp, _) = eval(&xs);
            xs[i].data_mut()[j] = orig - opts.eps;
            let (_, lm, _) = eval(&xs);
            xs[i].data_mut()[j] = orig;
            let numeric = (lp - lm) / (2.0 * opts.eps as f64);
            let a = analytic.data()[j] as f64;
            let tol = opts.atol + opts.rtol * a.abs().max(numeric.abs());
            if (a - numeric).abs() > tol || !a.is_finite() {
                return Err(format!(
                    "input {i} (shape {:?}) element {j}: analytic {a:.6e} vs numeric {numeric:.6e} (tolerance {tol:.2e})",
                    inputs[i].shape()
                ));
            }
        }
    }
    Ok(())
}

/// [`gradcheck`] that panics with its message (for tests).
pub fn assert_gradcheck(inputs: &[Tensor], f: impl Fn(&Graph, &[Var]) -> Var) {
    if let Err(e) = gradcheck(inputs, f, GradcheckOpts::default()) {
        panic!("gradcheck failed: {e}");
    }
}
