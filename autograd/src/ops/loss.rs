//! Losses: plain MSE and the trainer's row-masked MSE ("MSE on clean steps only"), as scalar
//! graph nodes with gradients for prediction and target.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::Tensor;

/// Row-weighted squared error: L = Σ_r m_r Σ_a (p − t)² / denom over rows of the last axis.
struct MaskedMseBackward {
    mask: Vec<f32>,
    denom: f64,
}

/// Rows (over the last axis, length `a`) of `pred`, checking `target` and the mask.
fn rows_of(op: &str, pred: &Tensor, target: &Tensor, mask_len: Option<usize>) -> (usize, usize) {
    assert_eq!(
        pred.shape(),
        target.shape(),
        "{op}: prediction {:?} and target {:?} differ",
        pred.shape(),
        target.shape()
    );
    let a = pred.shape().last().copied().unwrap_or(1);
    let rows = pred.numel().checked_div(a).unwrap_or(0);
    if let Some(m) = mask_len {
        assert_eq!(
            m,
            rows,
            "{op}: {m} mask weights for {rows} rows of prediction {:?}",
            pred.shape()
        );
    }
    (rows, a)
}

impl BackwardOp for MaskedMseBackward {
    fn name(&self) -> &'static str {
        "mse_masked"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (p, t) = (inputs[0], inputs[1]);
        if !needs[0] && !needs[1] {
            return vec![None, None];
        }
        let a = p.shape().last().copied().unwrap_or(1);
        let c = 2.0 * g.item() as f64 / self.denom;
        let mut dp = Tensor::zeros(p.shape());
        if a > 0 {
            for (((dr, pr), tr), &m) in dp
                .data_mut()
                .chunks_exact_mut(a)
                .zip(p.data().chunks_exact(a))
                .zip(t.data().chunks_exact(a))
                .zip(&self.mask)
            {
                let k = c * m as f64;
                for ((d, &pv), &tv) in dr.iter_mut().zip(pr).zip(tr) {
                    *d = (k * (pv as f64 - tv as f64)) as f32;
                }
            }
        }
        let dt = needs[1].then(|| dp.map(|v| -v));
        vec![needs[0].then_some(dp), dt]
    }
}

impl Graph {
    /// Masked MSE: Σ_rows mask·Σ_a (pred − target)² / (A · max(Σ mask, 1)), where rows run over
    /// the last axis (length A) and `row_mask` holds one weight per row (1 supervised, 0 masked).
    pub fn mse_masked(&self, pred: Var, target: Var, row_mask: &[f32]) -> Var {
        let (p, t) = (self.value(pred), self.value(target));
        let (_, a) = rows_of("mse_masked", &p, &t, Some(row_mask.len()));
        let msum: f64 = row_mask.iter().map(|&m| m as f64).sum();
        let denom = a as f64 * msum.max(1.0);
        let mut total = 0.0f64;
        if a > 0 {
            for ((pr, tr), &m) in p
                .data()
                .chunks_exact(a)
                .zip(t.data().chunks_exact(a))
                .zip(row_mask)
            {
                if m != 0.0 {
                    let se: f64 = pr
                        .iter()
                        .zip(tr)
                        .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
                        .sum();
                    total += m as f64 * se;
                }
            }
        }
        let out = Tensor::scalar((total / denom) as f32);
        let back = MaskedMseBackward {
            mask: row_mask.to_vec(),
            denom,
        };
        self.apply(&[pred, target], out, back)
    }

    /// Mean squared error over all elements (shapes must match; 0 for empty inputs).
    pub fn mse(&self, pred: Var, target: Var) -> Var {
        let (rows, _) = rows_of("mse", &self.value(pred), &self.value(target), None);
        self.mse_masked(pred, target, &vec![1.0; rows])
    }
}

/// Shared helpers for the gradient-check tests of every op file.
#[cfg(test)]
pub(crate) mod testutil {
    use crosta_core::rng::{normal_tensor, Rng};
    use crosta_core::Tensor;

    /// Standard-normal test input from a seed.
    pub fn randn(shape: &[usize], seed: u64) -> Tensor {
        normal_tensor(&mut Rng::new(seed), shape, 0.0, 1.0)
    }

    /// `t` with every |value| below `min` pushed out to ±`min` (keeps inputs off kinks/poles).
    pub fn away_from_zero(t: &Tensor, min: f32) -> Tensor {
        t.map(|v| if v.abs() < min { min.copysign(v) } else { v })
    }

    /// Distinct values 0.1 apart in a seeded random order (no near-ties for max).
    pub fn distinct(shape: &[usize], seed: u64) -> Tensor {
        let n: usize = shape.iter().product();
        let mut order: Vec<usize> = (0..n).collect();
        Rng::new(seed).shuffle(&mut order);
        Tensor::from_vec(
            order
                .iter()
                .map(|&i| i as f32 * 0.1 - n as f32 * 0.05)
                .collect(),
            shape,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::testutil::randn;
    use crate::{assert_gradcheck, Graph};

    #[test]
    fn masked_mse_value_matches_definition() {
        let g = Graph::new();
        let p = g.constant(crosta_core::Tensor::from_vec(
            vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            &[3, 2],
        ));
        let t = g.constant(crosta_core::Tensor::zeros(&[3, 2]));
        // Rows 0 and 2 supervised: (1 + 4 + 25 + 36) / (2 · 2).
        let l = g.mse_masked(p, t, &[1.0, 0.0, 1.0]);
        assert!((g.value(l).item() - 16.5).abs() < 1e-6);
        // Nothing supervised: the max(Σ mask, 1) guard gives 0, not NaN.
        let l0 = g.mse_masked(p, t, &[0.0, 0.0, 0.0]);
        assert_eq!(g.value(l0).item(), 0.0);
        let m = g.mse(p, t);
        assert!((g.value(m).item() - 91.0 / 6.0).abs() < 1e-5);
    }

    #[test]
    fn loss_gradients() {
        let p = randn(&[2, 3, 4], 900);
        let t = randn(&[2, 3, 4], 901);
        let mask = [1.0, 0.0, 1.0, 1.0, 0.0, 0.5];
        assert_gradcheck(&[p.clone(), t.clone()], |g, v| {
            g.mse_masked(v[0], v[1], &mask)
        });
        assert_gradcheck(&[p, t], |g, v| g.mse(v[0], v[1]));
    }

    #[test]
    fn masked_rows_get_zero_gradient() {
        let g = Graph::new();
        let p = g.variable(randn(&[3, 2], 902));
        let t = g.constant(randn(&[3, 2], 903));
        let l = g.mse_masked(p, t, &[1.0, 0.0, 1.0]);
        let grads = g.backward(l);
        let dp = grads.get(p).unwrap();
        assert_eq!(&dp.data()[2..4], &[0.0, 0.0]);
        assert!(dp.data()[0] != 0.0);
    }

    #[test]
    #[should_panic(expected = "mse_masked: 2 mask weights for 3 rows")]
    fn mask_length_checked() {
        let g = Graph::new();
        let p = g.constant(crosta_core::Tensor::zeros(&[3, 2]));
        g.mse_masked(p, p, &[1.0, 1.0]);
    }
}
