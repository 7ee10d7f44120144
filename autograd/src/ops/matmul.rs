//! Differentiable matrix products: `matmul` (transposes, batching, shared 2-D right operand)
//! and `linear` (x · Wᵀ + b, PyTorch weight layout).

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::matmul::{gemm_new, linear, matmul};
use crosta_core::Tensor;

struct MatmulBackward {
    ta: bool,
    tb: bool,
}

/// Sums `t` `[..., r, c]` over its leading dims into `[r, c]`.
fn sum_batches(t: &Tensor) -> Tensor {
    let r = t.rank();
    let (rows, cols) = (t.shape()[r - 2], t.shape()[r - 1]);
    let mut out = Tensor::zeros(&[rows, cols]);
    for chunk in t.data().chunks(rows * cols) {
        out.data_mut()
            .iter_mut()
            .zip(chunk)
            .for_each(|(o, &x)| *o += x);
    }
    out
}

impl BackwardOp for MatmulBackward {
    fn name(&self) -> &'static str {
        "matmul"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        dc: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (a, b) = (inputs[0], inputs[1]);
        let (ta, tb) = (self.ta, self.tb);
        let b_shared = b.rank() == 2 && a.rank() > 2;
        // d op(A) = dC · op(B)ᵀ ;  d op(B) = op(A)ᵀ · dC   (transposed back where stored transposed)
        let da = needs[0].then(|| {
            if !ta {
                matmul(dc, b, false, !tb)
            } else if !b_shared {
                matmul(b, dc, tb, true)
            } else {
                // op(B) · dC_iᵀ per batch: expand b.
                let batch = dc.numel() / (dc.shape()[dc.rank() - 2] * dc.shape()[dc.rank() - 1]);
                let bs: Vec<&Tensor> = std::iter::repeat_n(b, batch).collect();
                let bb = Tensor::stack(&bs, 0);
                let dcf =
                    dc.reshaped(&[batch, dc.shape()[dc.rank() - 2], dc.shape()[dc.rank() - 1]]);
                matmul(&bb, &dcf, tb, true).reshape(a.shape())
            }
        });
        let db = needs[1].then(|| {
            let full = if !tb {
                matmul(a, dc, !ta, false)
            } else {
                matmul(dc, a, true, ta)
            };
            if b_shared {
                sum_batches(&full)
            } else {
                full
            }
        });
        vec![da, db]
    }
}

struct LinearBackward {
    has_bias: bool,
}

impl BackwardOp for LinearBackward {
    fn name(&self) -> &'static str {
        "linear"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        dy: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (x, w) = (inputs[0], inputs[1]);
        let (out_f, in_f) = (w.shape()[0], w.shape()[1]);
        let rows = x.numel() / in_f.max(1);
        // Straight on the flat buffers: dX = dY·W `[rows,in]`, dW = dYᵀ·X `[out,in]`.
        let dx = needs[0].then(|| {
            let dx = gemm_new(dy.data(), w.data(), rows, out_f, in_f, false, false);
            Tensor::from_vec(dx, x.shape())
        });
        let dw = needs[1].then(|| {
            let dw = gemm_new(dy.data(), x.data(), out_f, rows, in_f, true, false);
            Tensor::from_vec(dw, &[out_f, in_f])
        });
        let mut res = vec![dx, dw];
        if self.has_bias {
            res.push(needs[2].then(|| {
                let mut db = Tensor::zeros(&[out_f]);
                for row in dy.data().chunks(out_f) {
                    db.data_mut()
                        .iter_mut()
                        .zip(row)
                        .for_each(|(d, &g)| *d += g);
                }
                db
            }));
        }
        res
    }
}

impl Graph {
    /// `op(a) · op(b)` over the last two axes (see [`crosta_core::ops::matmul::matmul`]).
    pub fn matmul(&self, a: Var, b: Var, ta: bool, tb: bool) -> Var {
        let out = matmul(&self.value(a), &self.value(b), ta, tb);
        self.apply(&[a, b], out, MatmulBackward { ta, tb })
    }

    /// `x · Wᵀ + b` with `w` `[out, in]` and optional bias `[out]`.
    pub fn linear(&self, x: Var, w: Var, b: Option<Var>) -> Var {
        let bias = b.map(|b| self.value(b));
        let out = linear(&self.value(x), &self.value(w), bias.as_deref());
        match b {
            Some(b) => self.apply(&[x, w, b], out, LinearBackward { has_bias: true }),
            None => self.apply(&[x, w], out, LinearBackward { has_bias: false }),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crosta_core::Tensor;

    fn t(shape: &[usize], seed: u32) -> Tensor {
        Tensor::from_fn(shape, |i| {
            (((i as u32 + 1).wrapping_mul(2654435761u32 ^ seed) >> 8) % 1000) as f32 / 500.0 - 1.0
        })
    }

    #[test]
    fn matmul_gradients_all_transposes() {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            let a = if ta {
                t(&[2, 4, 3], 1)
            } else {
                t(&[2, 3, 4], 1)
            };
            let b = if tb {
                t(&[2, 5, 4], 2)
            } else {
                t(&[2, 4, 5], 2)
            };
            assert_gradcheck(&[a, b], |g, v| g.matmul(v[0], v[1], ta, tb));
            // shared 2-D right operand
            let a = if ta {
                t(&[2, 4, 3], 3)
            } else {
                t(&[2, 3, 4], 3)
            };
            let b = if tb { t(&[5, 4], 4) } else { t(&[4, 5], 4) };
            assert_gradcheck(&[a, b], |g, v| g.matmul(v[0], v[1], ta, tb));
        }
    }

    #[test]
    fn linear_gradients() {
        let x = t(&[2, 3, 4], 5);
        let w = t(&[6, 4], 6);
        let b = t(&[6], 7);
        assert_gradcheck(&[x.clone(), w.clone(), b], |g, v| {
            g.linear(v[0], v[1], Some(v[2]))
        });
        assert_gradcheck(&[x, w], |g, v| g.linear(v[0], v[1], None));
    }
}
