//! Differentiable softmax and log-softmax over the last axis (backward from the saved output).

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::softmax::{
    log_softmax_last, log_softmax_last_backward, softmax_last, softmax_last_backward,
};
use crosta_core::Tensor;

struct SoftmaxBackward {
    log: bool,
}

impl BackwardOp for SoftmaxBackward {
    fn name(&self) -> &'static str {
        if self.log {
            "log_softmax_last"
        } else {
            "softmax_last"
        }
    }
    fn backward(
        &self,
        _inputs: &[&Tensor],
        out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        vec![needs[0].then(|| {
            if self.log {
                log_softmax_last_backward(out, g)
            } else {
                softmax_last_backward(out, g)
            }
        })]
    }
}

impl Graph {
    /// Softmax over the last axis.
    pub fn softmax_last(&self, x: Var) -> Var {
        let out = softmax_last(&self.value(x));
        self.apply(&[x], out, SoftmaxBackward { log: false })
    }

    /// Log-softmax over the last axis.
    pub fn log_softmax_last(&self, x: Var) -> Var {
        let out = log_softmax_last(&self.value(x));
        self.apply(&[x], out, SoftmaxBackward { log: true })
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::ops::loss::testutil::randn;

    #[test]
    fn softmax_gradients() {
        for (k, shape) in [vec![6], vec![3, 4], vec![2, 2, 5], vec![3, 1]]
            .into_iter()
            .enumerate()
        {
            let x = randn(&shape, 500 + k as u64);
            assert_gradcheck(std::slice::from_ref(&x), |g, v| g.softmax_last(v[0]));
            assert_gradcheck(&[x], |g, v| g.log_softmax_last(v[0]));
        }
    }
}
