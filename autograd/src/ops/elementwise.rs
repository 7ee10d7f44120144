//! Differentiable elementwise ops: broadcasting add/sub/mul/div (gradients summed back to the
//! input shapes), scalar scale/shift, and unary neg/exp/log/sqrt/square/abs.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::elementwise as ew;
use crosta_core::Tensor;

#[derive(Clone, Copy)]
enum Binary {
    Add,
    Sub,
    Mul,
    Div,
}

struct BinaryBackward(Binary);

impl BackwardOp for BinaryBackward {
    fn name(&self) -> &'static str {
        match self.0 {
            Binary::Add => "add",
            Binary::Sub => "sub",
            Binary::Mul => "mul",
            Binary::Div => "div",
        }
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        out: &Tensor,
        g: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (a, b) = (inputs[0], inputs[1]);
        // Same shape: the gradient as is (no second copy); broadcast: summed down.
        let red = |t: Tensor, like: &Tensor| {
            if t.shape() == like.shape() {
                t
            } else {
                ew::reduce_to_shape(&t, like.shape())
            }
        };
        let (da, db) = match self.0 {
            Binary::Add => (
                needs[0].then(|| red(g.clone(), a)),
                needs[1].then(|| red(g.clone(), b)),
            ),
            Binary::Sub => (
                needs[0].then(|| red(g.clone(), a)),
                needs[1].then(|| red(ew::neg(g), b)),
            ),
            Binary::Mul => (
                needs[0].then(|| red(ew::mul(g, b), a)),
                needs[1].then(|| red(ew::mul(g, a), b)),
            ),
            // d(a/b)/da = 1/b ; d(a/b)/db = −(a/b)/b = −out/b.
            Binary::Div => (
                needs[0].then(|| red(ew::div(g, b), a)),
                needs[1].then(|| red(ew::neg(&ew::div(&ew::mul(g, out), b)), b)),
            ),
        };
        vec![da, db]
    }
}

#[derive(Clone, Copy)]
enum Unary {
    Scale(f32),
    AddScalar,
    Neg,
    Exp,
    Log,
    Sqrt,
    Square,
    Abs,
}

struct UnaryBackward(Unary);

/// Elementwise `f(x, y, g)` over three equal-shaped tensors.
fn zip3(x: &Tensor, y: &Tensor, g: &Tensor, f: impl Fn(f32, f32, f32) -> f32) -> Tensor {
    let data = x
        .data()
        .iter()
        .zip(y.data())
        .zip(g.data())
        .map(|((&x, &y), &g)| f(x, y, g))
        .collect();
    Tensor::from_vec(data, x.shape())
}

impl BackwardOp for UnaryBackward {
    fn name(&self) -> &'static str {
        match self.0 {
            Unary::Scale(_) => "scale",
            Unary::AddScalar => "add_scalar",
            Unary::Neg => "neg",
            Unary::Exp => "exp",
            Unary::Log => "log",
            Unary::Sqrt => "sqrt",
            Unary::Square => "square",
            Unary::Abs => "abs",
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
        let x = inputs[0];
        let dx = match self.0 {
            Unary::Scale(s) => ew::scale(g, s),
            Unary::AddScalar => g.clone(),
            Unary::Neg => ew::neg(g),
            Unary::Exp => zip3(x, out, g, |_, y, g| g * y),
            Unary::Log => zip3(x, out, g, |x, _, g| g / x),
            Unary::Sqrt => zip3(x, out, g, |_, y, g| g * 0.5 / y),
            Unary::Square => zip3(x, out, g, |x, _, g| 2.0 * x * g),
            Unary::Abs => zip3(x, out, g, |x, _, g| {
                if x > 0.0 {
                    g
                } else if x < 0.0 {
                    -g
                } else {
                    0.0
                }
            }),
        };
        vec![Some(dx)]
    }
}

impl Graph {
    fn binary(&self, a: Var, b: Var, kind: Binary) -> Var {
        let (av, bv) = (self.value(a), self.value(b));
        let out = match kind {
            Binary::Add => ew::add(&av, &bv),
            Binary::Sub => ew::sub(&av, &bv),
            Binary::Mul => ew::mul(&av, &bv),
            Binary::Div => ew::div(&av, &bv),
        };
        self.apply(&[a, b], out, BinaryBackward(kind))
    }

    fn unary(&self, x: Var, out: Tensor, kind: Unary) -> Var {
        self.apply(&[x], out, UnaryBackward(kind))
    }

    /// `a + b` with NumPy broadcasting.
    pub fn add(&self, a: Var, b: Var) -> Var {
        self.binary(a, b, Binary::Add)
    }

    /// `a − b` with NumPy broadcasting.
    pub fn sub(&self, a: Var, b: Var) -> Var {
        self.binary(a, b, Binary::Sub)
    }

    /// `a ⊙ b` with NumPy broadcasting.
    pub fn mul(&self, a: Var, b: Var) -> Var {
        self.binary(a, b, Binary::Mul)
    }

    /// `a / b` with NumPy broadcasting.
    pub fn div(&self, a: Var, b: Var) -> Var {
        self.binary(a, b, Binary::Div)
    }

    /// `s · x` for a constant `s`.
    pub fn scale(&self, x: Var, s: f32) -> Var {
        let out = ew::scale(&self.value(x), s);
        self.unary(x, out, Unary::Scale(s))
    }

    /// `x + s` for a constant `s`.
    pub fn add_scalar(&self, x: Var, s: f32) -> Var {
        let out = ew::add_scalar(&self.value(x), s);
        self.unary(x, out, Unary::AddScalar)
    }

    /// `−x`.
    pub fn neg(&self, x: Var) -> Var {
        let out = ew::neg(&self.value(x));
        self.unary(x, out, Unary::Neg)
    }

    /// `eˣ` elementwise.
    pub fn exp(&self, x: Var) -> Var {
        let out = ew::exp(&self.value(x));
        self.unary(x, out, Unary::Exp)
    }

    /// Natural log elementwise.
    pub fn log(&self, x: Var) -> Var {
        let out = ew::log(&self.value(x));
        self.unary(x, out, Unary::Log)
    }

    /// Square root elementwise.
    pub fn sqrt(&self, x: Var) -> Var {
        let out = ew::sqrt(&self.value(x));
        self.unary(x, out, Unary::Sqrt)
    }

    /// `x²` elementwise.
    pub fn square(&self, x: Var) -> Var {
        let out = ew::square(&self.value(x));
        self.unary(x, out, Unary::Square)
    }

    /// `|x|` elementwise (gradient 0 at 0).
    pub fn abs(&self, x: Var) -> Var {
        let out = ew::abs(&self.value(x));
        self.unary(x, out, Unary::Abs)
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crate::ops::loss::testutil::{away_from_zero, randn};
    use crosta_core::Tensor;

    fn broadcast_cases() -> Vec<(Vec<usize>, Vec<usize>)> {
        vec![
            (vec![3, 4], vec![3, 4]),
            (vec![2, 1, 4], vec![3, 1]),
            (vec![5, 4], vec![4]),
            (vec![4], vec![2, 4]),
            (vec![2, 3], vec![]),
            (vec![], vec![3]),
            (vec![2, 3, 1], vec![1, 3, 2]),
        ]
    }

    #[test]
    fn binary_gradients_with_broadcasting() {
        for (i, (sa, sb)) in broadcast_cases().into_iter().enumerate() {
            let a = randn(&sa, 100 + i as u64);
            let b = away_from_zero(&randn(&sb, 200 + i as u64), 0.7);
            let ins = [a, b];
            assert_gradcheck(&ins, |g, v| g.add(v[0], v[1]));
            assert_gradcheck(&ins, |g, v| g.sub(v[0], v[1]));
            assert_gradcheck(&ins, |g, v| g.mul(v[0], v[1]));
            assert_gradcheck(&ins, |g, v| g.div(v[0], v[1]));
        }
    }

    #[test]
    fn same_var_on_both_sides_accumulates() {
        let a = randn(&[3, 2], 5);
        assert_gradcheck(&[a], |g, v| g.mul(v[0], v[0]));
    }

    #[test]
    fn unary_gradients() {
        let x = randn(&[2, 3, 4], 7);
        let pos = x.map(|v| v.abs() + 0.5);
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.scale(v[0], -1.5));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.add_scalar(v[0], 2.0));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.neg(v[0]));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.exp(v[0]));
        assert_gradcheck(std::slice::from_ref(&x), |g, v| g.square(v[0]));
        assert_gradcheck(&[away_from_zero(&x, 0.1)], |g, v| g.abs(v[0]));
        assert_gradcheck(std::slice::from_ref(&pos), |g, v| g.log(v[0]));
        assert_gradcheck(&[pos], |g, v| g.sqrt(v[0]));
        assert_gradcheck(&[Tensor::scalar(0.7)], |g, v| g.exp(v[0]));
    }

    #[test]
    fn constants_get_no_gradient() {
        let g = crate::Graph::new();
        let a = g.variable(randn(&[2, 3], 1));
        let c = g.constant(randn(&[3], 2));
        let y = g.mul(a, c);
        let l = g.sum_all(y);
        let grads = g.backward(l);
        assert!(grads.get(c).is_none());
        assert_eq!(grads.get(a).unwrap().shape(), &[2, 3]);
    }
}
