//! Differentiable RMSNorm and LayerNorm over the last axis (PyTorch semantics), with gradients
//! for the input and the affine parameters; row statistics are recomputed in backward.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::norm::{layer_norm, layer_norm_backward, rms_norm, rms_norm_backward};
use crosta_core::Tensor;

struct RmsNormBackward {
    eps: f32,
}

impl BackwardOp for RmsNormBackward {
    fn name(&self) -> &'static str {
        "rms_norm"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (dx, dw) = rms_norm_backward(inputs[0], inputs[1], self.eps, g);
        vec![needs[0].then_some(dx), needs[1].then_some(dw)]
    }
}

struct LayerNormBackward {
    eps: f32,
}

impl BackwardOp for LayerNormBackward {
    fn name(&self) -> &'static str {
        "layer_norm"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (dx, dw, db) = layer_norm_backward(inputs[0], inputs[1], self.eps, g);
        vec![
            needs[0].then_some(dx),
            needs[1].then_some(dw),
            needs[2].then_some(db),
        ]
    }
}

impl Graph {
    /// RMSNorm over the last axis: x / √(mean(x²) + eps) · weight (`weight` `[D]`; crosta's
    /// default eps is [`crosta_core::ops::norm::RMS_NORM_EPS`]).
    pub fn rms_norm(&self, x: Var, weight: Var, eps: f32) -> Var {
        let out = rms_norm(&self.value(x), &self.value(weight), eps);
        self.apply(&[x, weight], out, RmsNormBackward { eps })
    }

    /// LayerNorm over the last axis with `weight`, `bias` `[D]` (biased variance; default eps
    /// [`crosta_core::ops::norm::LAYER_NORM_EPS`]).
    pub fn layer_norm(&self, x: Var, weight: Var, bias: Var, eps: f32) -> Var {
        let out = layer_norm(&self.value(x), &self.value(weight), &self.value(bias), eps);
        self.apply(&[x, weight, bias], out, LayerNormBackward { eps })
    }
}

#[cfg(test)]
mod tests {
    use crate::ops::loss::testutil::randn;
    use crate::{gradcheck, GradcheckOpts};

    /// Norms divide by a row statistic, so use a smaller step and f32-level tolerances.
    fn opts() -> GradcheckOpts {
        GradcheckOpts {
            eps: 3e-3,
            atol: 3e-3,
            rtol: 3e-2,
            seed: 7,
        }
    }

    #[test]
    fn rms_norm_gradients() {
        for (k, shape) in [vec![5], vec![3, 4], vec![2, 2, 6]].into_iter().enumerate() {
            let d = *shape.last().unwrap();
            let x = randn(&shape, 600 + k as u64);
            let w = randn(&[d], 610 + k as u64).map(|v| v + 1.0);
            let r = gradcheck(&[x, w], |g, v| g.rms_norm(v[0], v[1], 1e-6), opts());
            r.unwrap_or_else(|e| panic!("{shape:?}: {e}"));
        }
    }

    #[test]
    fn layer_norm_gradients() {
        for (k, shape) in [vec![5], vec![3, 4], vec![2, 2, 6]].into_iter().enumerate() {
            let d = *shape.last().unwrap();
            let x = randn(&shape, 620 + k as u64);
            let w = randn(&[d], 630 + k as u64).map(|v| v + 1.0);
            let b = randn(&[d], 640 + k as u64);
            let r = gradcheck(
                &[x, w, b],
                |g, v| g.layer_norm(v[0], v[1], v[2], 1e-5),
                opts(),
            );
            r.unwrap_or_else(|e| panic!("{shape:?}: {e}"));
        }
    }
}
