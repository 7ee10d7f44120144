//! Differentiable activations: GELU (exact erf form), ReLU, tanh and sigmoid.
//! tanh and sigmoid differentiate from their saved outputs; GELU and ReLU from the input.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::activation::{gelu, gelu_grad_scalar, relu, sigmoid, tanh};
use crosta_core::ops::elementwise::zip_map_par;
use crosta_core::Tensor;

#[derive(Clone, Copy)]
enum Act {
    Gelu,
    Relu,
    Tanh,
    Sigmoid,
}

struct ActBackward(Act);

impl BackwardOp for ActBackward {
    fn name(&self) -> &'static str {
        match self.0 {
            Act::Gelu => "gelu",
            Act::Relu => "relu",
            Act::Tanh => "tanh",
            Act::Sigmoid => "sigmoid",
        }
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        if !needs[0] {
            return vec![None];
        }
        let dx = match self.0 {
            Act::Gelu => zip_map_par(inputs[0], g, |x, g| g * gelu_grad_scalar(x)),
            // Subgradient 0 at x = 0, as PyTorch.
            Act::Relu => zip_map_par(inputs[0], g, |x, g| if x > 0.0 { g } else { 0.0 }),
            Act::Tanh => zip_map_par(out, g, |y, g| g * (1.0 - y * y)),
            Act::Sigmoid => zip_map_par(out, g, |y, g| g * y * (1.0 - y)),
        };
        vec![Some(dx)]
    }
}

impl Graph {
    fn activation(&self, x: Var, act: Act) -> Var {
        let xv = self.value(x);
        let out = match act {
            Act::Gelu => gelu(&xv),
            Act::Relu => relu(&xv),
            Act::Tanh => tanh(&xv),
            Act::Sigmoid => sigmoid(&xv),
        };
        self.apply(&[x], out, ActBackward(act))
    }

    /// GELU, exact form 0.5·x·(1 + erf(x/√2)) (PyTorch's default).
    pub fn gelu(&self, x: Var) -> Var {
        self.activation(x, Act::Gelu)
    }

    /// max(x, 0).
    pub fn relu(&self, x: Var) -> Var {
        self.activation(x, Act::Relu)
    }

    /// Hyperbolic tangent.
    pub fn tanh(&self, x: Var) -> Var {
        self.activation(x, Act::Tanh)
    }

    /// Logistic sigmoid.
    pub fn sigmoid(&self, x: Var) -> Var {
        self.activation(x, Act::Sigmoid)
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::ops::loss::testutil::{away_from_zero, randn};

    #[test]
    fn activation_gradients() {
        let x = randn(&[3, 4, 2], 700).map(|v| 2.0 * v);
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.gelu(v[0]));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.tanh(v[0]));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.sigmoid(v[0]));
        // ReLU away from its kink.
        assert_gradcheck(&[away_from_zero(&x, 0.1)], |g, v| g.relu(v[0]));
    }
}
