//! Differentiable reductions: sum / mean / max along an axis and sum / mean of all elements.
//! Sum and mean spread the gradient back evenly; max routes it to the (first) argmax.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::elementwise::broadcast_to;
use crosta_core::ops::reduce::{
    max_axis_with_indices, mean_all, mean_axis, reduced_shape, sum_all, sum_axis,
};
use crosta_core::Tensor;

/// Sum (scale 1) or mean (scale 1/n) along `axis`: dx = broadcast(g) · scale.
struct SpreadAxisBackward {
    axis: usize,
    mean: bool,
}

impl BackwardOp for SpreadAxisBackward {
    fn name(&self) -> &'static str {
        if self.mean {
            "mean_axis"
        } else {
            "sum_axis"
        }
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let x = inputs[0];
        vec![needs[0].then(|| {
            let kept = g.reshaped(&reduced_shape(x.shape(), self.axis, true));
            let mut dx = broadcast_to(&kept, x.shape());
            if self.mean {
                let inv = 1.0 / x.shape()[self.axis] as f32;
                dx.data_mut().iter_mut().for_each(|v| *v *= inv);
            }
            dx
        })]
    }
}

struct MaxAxisBackward {
    axis: usize,
    indices: Vec<usize>,
}

impl BackwardOp for MaxAxisBackward {
    fn name(&self) -> &'static str {
        "max_axis"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let x = inputs[0];
        vec![needs[0].then(|| {
            let (outer, n, inner) = x.split_at_axis(self.axis);
            let mut dx = Tensor::zeros(x.shape());
            let (dd, gd) = (dx.data_mut(), g.data());
            for o in 0..outer {
                for i in 0..inner {
                    let j = o * inner + i;
                    dd[(o * n + self.indices[j]) * inner + i] += gd[j];
                }
            }
            dx
        })]
    }
}

/// Sum (scale 1) or mean (scale 1/numel) of all elements: dx = g · scale everywhere.
struct SpreadAllBackward {
    mean: bool,
}

impl BackwardOp for SpreadAllBackward {
    fn name(&self) -> &'static str {
        if self.mean {
            "mean_all"
        } else {
            "sum_all"
        }
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let x = inputs[0];
        let scale = if self.mean {
            1.0 / x.numel() as f32
        } else {
            1.0
        };
        vec![needs[0].then(|| Tensor::full(x.shape(), g.item() * scale))]
    }
}

impl Graph {
    /// Sum along `axis` (the axis kept as size 1 when `keepdim`).
    pub fn sum_axis(&self, x: Var, axis: usize, keepdim: bool) -> Var {
        let out = sum_axis(&self.value(x), axis, keepdim);
        self.apply(&[x], out, SpreadAxisBackward { axis, mean: false })
    }

    /// Mean along `axis`.
    pub fn mean_axis(&self, x: Var, axis: usize, keepdim: bool) -> Var {
        let out = mean_axis(&self.value(x), axis, keepdim);
        self.apply(&[x], out, SpreadAxisBackward { axis, mean: true })
    }

    /// Max along `axis`; the gradient goes to the first maximum of each slice.
    pub fn max_axis(&self, x: Var, axis: usize, keepdim: bool) -> Var {
        let (out, indices) = max_axis_with_indices(&self.value(x), axis, keepdim);
        self.apply(&[x], out, MaxAxisBackward { axis, indices })
    }

    /// Sum of all elements (rank 0).
    pub fn sum_all(&self, x: Var) -> Var {
        let out = sum_all(&self.value(x));
        self.apply(&[x], out, SpreadAllBackward { mean: false })
    }

    /// Mean of all elements (rank 0).
    pub fn mean_all(&self, x: Var) -> Var {
        let out = mean_all(&self.value(x));
        self.apply(&[x], out, SpreadAllBackward { mean: true })
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::ops::loss::testutil::{distinct, randn};
    use crosta_core::Tensor;

    #[test]
    fn axis_reduction_gradients() {
        for (k, shape) in [vec![5], vec![3, 4], vec![2, 3, 4]].into_iter().enumerate() {
            let x = randn(&shape, 300 + k as u64);
            for axis in 0..shape.len() {
                for keep in [false, true] {
                    assert_gradcheck(std::slice::from_ref(&x), |g, v| {
                        g.sum_axis(v[0], axis, keep)
                    });
                    assert_gradcheck(std::slice::from_ref(&x), |g, v| {
                        g.mean_axis(v[0], axis, keep)
                    });
                    // Distinct values 0.1 apart: no ties within the finite-difference step.
                    let d = distinct(&shape, 400 + k as u64);
                    assert_gradcheck(&[d], |g, v| g.max_axis(v[0], axis, keep));
                }
            }
        }
    }

    #[test]
    fn max_gradient_avoids_ties() {
        // Well-separated values (gaps ≫ the finite-difference step).
        let x = Tensor::from_vec(vec![0.1, 2.0, -1.0, 3.0, 1.0, -2.0], &[2, 3]);
        assert_gradcheck(&[x], |g, v| g.max_axis(v[0], 1, false));
    }

    #[test]
    fn all_reduction_gradients() {
        let x = randn(&[2, 3, 2], 310);
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.sum_all(v[0]));
        assert_gradcheck(&[x], |g, v| g.mean_all(v[0]));
        assert_gradcheck(&[Tensor::scalar(1.5)], |g, v| g.mean_all(v[0]));
    }
}
