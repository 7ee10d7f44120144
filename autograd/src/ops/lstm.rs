//! Differentiable LSTM cell (PyTorch gate order i, f, g, o): one fused op producing `[h | c]`
//! (`[B, 2H]`) followed by two differentiable slices, so both outputs stay on the tape.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::lstm::{lstm_cell, lstm_cell_backward};
use crosta_core::Tensor;

struct LstmCellBackward;

impl BackwardOp for LstmCellBackward {
    fn name(&self) -> &'static str {
        "lstm_cell"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        output: &Tensor,
        grad: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (gates, c_prev) = (inputs[0], inputs[1]);
        let hd = c_prev.dim(1);
        // output and grad are [B, 2H] = [h | c].
        let c = output.slice(1, hd..2 * hd);
        let (dh, dc) = (grad.slice(1, 0..hd), grad.slice(1, hd..2 * hd));
        let (dg, dcp) = lstm_cell_backward(gates, c_prev, &c, Some(&dh), Some(&dc));
        vec![needs[0].then_some(dg), needs[1].then_some(dcp)]
    }
}

impl Graph {
    /// One LSTM step: `gates` `[B, 4H]` (= x·W_ihᵀ + b_ih + h·W_hhᵀ + b_hh, blocks i, f, g, o) and
    /// `c_prev` `[B, H]` → `(h, c)`, each `[B, H]`.
    pub fn lstm_cell(&self, gates: Var, c_prev: Var) -> (Var, Var) {
        let (h, c) = lstm_cell(&self.value(gates), &self.value(c_prev));
        let hd = h.dim(1);
        let hc = Tensor::cat(&[&h, &c], 1);
        let hc = self.apply(&[gates, c_prev], hc, LstmCellBackward);
        (self.slice(hc, 1, 0..hd), self.slice(hc, 1, hd..2 * hd))
    }
}

#[cfg(test)]
mod tests {
    use crate::{assert_gradcheck, Graph};
    use crosta_core::Tensor;

    /// Tiny deterministic generator (xorshift64*), values in [-scale, scale).
    fn t(shape: &[usize], seed: u64, scale: f32) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Tensor::from_fn(shape, |_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let z = s.wrapping_mul(0x2545_F491_4F6C_DD1D);
            ((z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * scale
        })
    }

    #[test]
    fn lstm_cell_gradients_both_outputs() {
        for (b, hd, seed) in [(2, 3, 1), (1, 5, 2), (3, 2, 3)] {
            let gates = t(&[b, 4 * hd], seed, 1.5);
            let cp = t(&[b, hd], seed + 50, 1.0);
            let ins = [gates, cp];
            assert_gradcheck(&ins, |g, v| g.lstm_cell(v[0], v[1]).0);
            assert_gradcheck(&ins, |g, v| g.lstm_cell(v[0], v[1]).1);
            // Both outputs feeding one result.
            assert_gradcheck(&ins, |g, v| {
                let (h, c) = g.lstm_cell(v[0], v[1]);
                g.cat(&[c, h], 0)
            });
        }
    }

    #[test]
    fn lstm_cell_values_match_kernel() {
        let g = Graph::new();
        let (gates, cp) = (t(&[2, 12], 9, 1.0), t(&[2, 3], 10, 1.0));
        let (h, c) = g.lstm_cell(g.variable(gates.clone()), g.constant(cp.clone()));
        let (eh, ec) = crosta_core::ops::lstm::lstm_cell(&gates, &cp);
        assert_eq!(*g.value(h), eh);
        assert_eq!(*g.value(c), ec);
    }

    /// A 5-step LSTM from `linear` + `lstm_cell`, differentiated end to end with respect to the
    /// inputs, both weight matrices, the bias and the initial state. The gates
    /// x·W_ihᵀ + h·W_hhᵀ + b are one `linear` of [x | h] with [W_ih | W_hh] (the same sum).
    #[test]
    fn lstm_five_steps_end_to_end() {
        let (b, d, hd, steps) = (2, 3, 2, 5);
        let ins = [
            t(&[steps, b, d], 1, 1.0), // x
            t(&[4 * hd, d], 2, 0.6),   // W_ih
            t(&[4 * hd, hd], 3, 0.6),  // W_hh
            t(&[4 * hd], 4, 0.3),      // b
            t(&[b, hd], 6, 0.5),       // h0
            t(&[b, hd], 7, 0.5),       // c0
        ];
        assert_gradcheck(&ins, |g, v| {
            let w = g.cat(&[v[1], v[2]], 1);
            let (mut h, mut c) = (v[4], v[5]);
            let mut outs = Vec::new();
            for s in 0..steps {
                let xh = g.cat(&[g.select(v[0], 0, s), h], 1);
                let gates = g.linear(xh, w, Some(v[3]));
                (h, c) = g.lstm_cell(gates, c);
                outs.push(h);
            }
            outs.push(c);
            g.stack(&outs, 0)
        });
    }
}
