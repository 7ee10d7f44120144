//! Numerically stable softmax / log-softmax over the last axis, plus their backward rules as
//! row kernels (shared with the fused attention kernels).

use crate::ops::fastmath::exp_f32;
use crate::Tensor;

/// Length of the last axis (1 for a rank-0 tensor).
fn row_len(t: &Tensor) -> usize {
    t.shape().last().copied().unwrap_or(1)
}

/// In-place softmax of one row (max subtracted first). A row of all −inf gives NaN, as PyTorch.
pub fn softmax_row(row: &mut [f32]) {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut s = 0.0f32;
    for x in row.iter_mut() {
        *x = exp_f32(*x - m);
        s += *x;
    }
    let inv = 1.0 / s;
    row.iter_mut().for_each(|x| *x *= inv);
}

/// In-place log-softmax of one row: x − max − ln Σ exp(x − max).
pub fn log_softmax_row(row: &mut [f32]) {
    let m = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let s: f32 = row.iter().map(|&x| exp_f32(x - m)).sum();
    let c = m + s.ln();
    row.iter_mut().for_each(|x| *x -= c);
}

/// Softmax backward for one row: dx = y ⊙ (dy − Σ dy ⊙ y), with `y` the softmax output.
pub fn softmax_row_backward(y: &[f32], dy: &[f32], dx: &mut [f32]) {
    let dot: f32 = y.iter().zip(dy).map(|(&a, &b)| a * b).sum();
    for ((d, &yv), &g) in dx.iter_mut().zip(y).zip(dy) {
        *d = yv * (g - dot);
    }
}

/// Log-softmax backward for one row: dx = dy − exp(y) · Σ dy, with `y` the log-softmax output.
pub fn log_softmax_row_backward(y: &[f32], dy: &[f32], dx: &mut [f32]) {
    let s: f32 = dy.iter().sum();
    for ((d, &yv), &g) in dx.iter_mut().zip(y).zip(dy) {
        *d = g - exp_f32(yv) * s;
    }
}

/// Applies `f` to each last-axis row of a copy of `t`.
fn per_row(t: &Tensor, f: fn(&mut [f32])) -> Tensor {
    let mut out = t.clone();
    let n = row_len(t);
    if n > 0 {
        out.data_mut().chunks_exact_mut(n).for_each(f);
    }
    out
}

/// Softmax over the last axis.
pub fn softmax_last(t: &Tensor) -> Tensor {
    per_row(t, softmax_row)
}

/// Log-softmax over the last axis.
pub fn log_softmax_last(t: &Tensor) -> Tensor {
    per_row(t, log_softmax_row)
}

/// Applies a row backward rule over matching rows of `y` and `dy`.
fn per_row_backward(
    op: &str,
    y: &Tensor,
    dy: &Tensor,
    f: fn(&[f32], &[f32], &mut [f32]),
) -> Tensor {
    assert_eq!(
        y.shape(),
        dy.shape(),
        "{op}: output {:?} and gradient {:?} differ",
        y.shape(),
        dy.shape()
    );
    let mut dx = Tensor::zeros(y.shape());
    let n = row_len(y);
    if n > 0 {
        for ((yr, gr), dr) in y
            .data()
            .chunks_exact(n)
            .zip(dy.data().chunks_exact(n))
            .zip(dx.data_mut().chunks_exact_mut(n))
        {
            f(yr, gr, dr);
        }
    }
    dx
}

/// Gradient of [`softmax_last`] given its output `y` and the output gradient `dy`.
pub fn softmax_last_backward(y: &Tensor, dy: &Tensor) -> Tensor {
    per_row_backward("softmax_last_backward", y, dy, softmax_row_backward)
}

/// Gradient of [`log_softmax_last`] given its output `y` and the output gradient `dy`.
pub fn log_softmax_last_backward(y: &Tensor, dy: &Tensor) -> Tensor {
    per_row_backward("log_softmax_last_backward", y, dy, log_softmax_row_backward)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal_tensor, Rng};

    /// Naive oracle in f64 without max subtraction (inputs kept moderate).
    fn naive(t: &Tensor, log: bool) -> Tensor {
        let n = row_len(t);
        let mut out = Vec::new();
        for row in t.data().chunks(n) {
            let s: f64 = row.iter().map(|&x| (x as f64).exp()).sum();
            out.extend(row.iter().map(|&x| {
                if log {
                    (x as f64 - s.ln()) as f32
                } else {
                    ((x as f64).exp() / s) as f32
                }
            }));
        }
        Tensor::from_vec(out, t.shape())
    }

    #[test]
    fn matches_oracle_on_random_shapes() {
        let mut rng = Rng::new(31);
        for shape in [vec![7], vec![3, 5], vec![2, 3, 4], vec![4, 1]] {
            let t = normal_tensor(&mut rng, &shape, 0.0, 3.0);
            let s = softmax_last(&t);
            assert!(s.max_abs_diff(&naive(&t, false)) < 1e-6, "{shape:?}");
            let l = log_softmax_last(&t);
            assert!(l.max_abs_diff(&naive(&t, true)) < 1e-5, "{shape:?}");
            for row in s.data().chunks(*shape.last().unwrap()) {
                assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn stable_for_large_inputs() {
        let t = Tensor::from_vec(vec![1000.0, 1001.0, -1e4, 999.0], &[1, 4]);
        let s = softmax_last(&t);
        assert!(s.data().iter().all(|x| x.is_finite()));
        let shifted = t.map(|x| x - 1000.0);
        assert!(s.max_abs_diff(&naive(&shifted, false)) < 1e-6);
        // x − c with x, c near 1000 carries f32 rounding of ~6e-5.
        let l = log_softmax_last(&t);
        assert!(l.max_abs_diff(&naive(&shifted, true)) < 2e-4);
        assert!(l.data()[2] < -1e4 + 1.0 && l.data()[2].is_finite());
        assert_eq!(softmax_last(&Tensor::scalar(3.0)).item(), 1.0);
    }

    #[test]
    fn backward_rows_match_jacobian() {
        // dx_i = Σ_j J_ji dy_j with J_ji = y_j (δ_ij − y_i) for softmax.
        let mut rng = Rng::new(32);
        let x = normal_tensor(&mut rng, &[2, 5], 0.0, 1.0);
        let dy = normal_tensor(&mut rng, &[2, 5], 0.0, 1.0);
        let y = softmax_last(&x);
        let dx = softmax_last_backward(&y, &dy);
        let ly = log_softmax_last(&x);
        let ldx = log_softmax_last_backward(&ly, &dy);
        for r in 0..2 {
            for i in 0..5 {
                let (mut want, mut lwant) = (0.0f32, 0.0f32);
                for j in 0..5 {
                    let yi = y.at(&[r, i]);
                    let yj = y.at(&[r, j]);
                    let d = if i == j { 1.0 } else { 0.0 };
                    want += yj * (d - yi) * dy.at(&[r, j]);
                    lwant += (d - yi) * dy.at(&[r, j]);
                }
                assert!((dx.at(&[r, i]) - want).abs() < 1e-6);
                assert!((ldx.at(&[r, i]) - lwant).abs() < 1e-5);
            }
        }
    }
}
