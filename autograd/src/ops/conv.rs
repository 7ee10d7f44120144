//! Differentiable convolutions: `conv2d` (NCHW, stride, zero padding) and `conv1d_causal`
//! (dilated, left-padded), over the im2col + GEMM kernels in `crosta_core::ops::conv`.

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::ops::conv::{
    conv1d_causal, conv1d_causal_backward_input, conv1d_causal_backward_weight, conv2d,
    conv2d_backward_input, conv2d_backward_weight, conv_backward_bias,
};
use crosta_core::Tensor;

struct Conv2dBackward {
    stride: (usize, usize),
    padding: (usize, usize),
}

impl BackwardOp for Conv2dBackward {
    fn name(&self) -> &'static str {
        "conv2d"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        dy: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (x, w) = (inputs[0], inputs[1]);
        let (s, p) = (self.stride, self.padding);
        let mut res = vec![
            needs[0].then(|| conv2d_backward_input(dy, w, x.shape(), s, p)),
            needs[1].then(|| conv2d_backward_weight(dy, x, w.shape(), s, p)),
        ];
        if inputs.len() == 3 {
            res.push(needs[2].then(|| conv_backward_bias(dy)));
        }
        res
    }
}

struct Conv1dCausalBackward {
    dilation: usize,
}

impl BackwardOp for Conv1dCausalBackward {
    fn name(&self) -> &'static str {
        "conv1d_causal"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        dy: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (x, w, d) = (inputs[0], inputs[1], self.dilation);
        let mut res = vec![
            needs[0].then(|| conv1d_causal_backward_input(dy, w, x.shape(), d)),
            needs[1].then(|| conv1d_causal_backward_weight(dy, x, w.shape(), d)),
        ];
        if inputs.len() == 3 {
            res.push(needs[2].then(|| conv_backward_bias(dy)));
        }
        res
    }
}

impl Graph {
    /// 2-D convolution `x` `[B, C, H, W]` ⊛ `w` `[O, C, kh, kw]` (+ `b` `[O]`) → `[B, O, Ho, Wo]`.
    pub fn conv2d(
        &self,
        x: Var,
        w: Var,
        b: Option<Var>,
        stride: (usize, usize),
        padding: (usize, usize),
    ) -> Var {
        let bias = b.map(|b| self.value(b));
        let out = conv2d(
            &self.value(x),
            &self.value(w),
            bias.as_deref(),
            stride,
            padding,
        );
        let op = Conv2dBackward { stride, padding };
        match b {
            Some(b) => self.apply(&[x, w, b], out, op),
            None => self.apply(&[x, w], out, op),
        }
    }

    /// Causal dilated 1-D convolution `x` `[B, C, T]` ⊛ `w` `[O, C, K]` (+ `b` `[O]`) → `[B, O, T]`;
    /// output t sees only inputs ≤ t.
    pub fn conv1d_causal(&self, x: Var, w: Var, b: Option<Var>, dilation: usize) -> Var {
        let bias = b.map(|b| self.value(b));
        let out = conv1d_causal(&self.value(x), &self.value(w), bias.as_deref(), dilation);
        let op = Conv1dCausalBackward { dilation };
        match b {
            Some(b) => self.apply(&[x, w, b], out, op),
            None => self.apply(&[x, w], out, op),
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::assert_gradcheck;
    use crosta_core::Tensor;

    /// Tiny deterministic generator (xorshift64*), values in [-1, 1).
    fn t(shape: &[usize], seed: u64) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        Tensor::from_fn(shape, |_| {
            s ^= s >> 12;
            s ^= s << 25;
            s ^= s >> 27;
            let z = s.wrapping_mul(0x2545_F491_4F6C_DD1D);
            (z >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
        })
    }

    #[test]
    fn conv2d_gradients() {
        let cases = [
            ([2, 2, 5, 4], [3, 2, 3, 2], (1, 1), (0, 0)),
            ([1, 3, 5, 5], [2, 3, 3, 3], (2, 2), (1, 1)),
            ([2, 1, 4, 6], [2, 1, 2, 3], (1, 2), (1, 0)),
        ];
        for (k, (xs, ws, s, p)) in cases.into_iter().enumerate() {
            let seed = 10 * k as u64;
            let (x, w, b) = (t(&xs, seed), t(&ws, seed + 1), t(&[ws[0]], seed + 2));
            assert_gradcheck(&[x.clone(), w.clone(), b], |g, v| {
                g.conv2d(v[0], v[1], Some(v[2]), s, p)
            });
            assert_gradcheck(&[x, w], |g, v| g.conv2d(v[0], v[1], None, s, p));
        }
    }

    #[test]
    fn conv1d_causal_gradients() {
        for (k, (b, c, o, kk, tt, d)) in
            [(2, 2, 3, 3, 6, 1), (1, 3, 2, 2, 7, 2), (2, 1, 2, 3, 9, 4)]
                .into_iter()
                .enumerate()
        {
            let seed = 100 + 10 * k as u64;
            let (x, w, bias) = (
                t(&[b, c, tt], seed),
                t(&[o, c, kk], seed + 1),
                t(&[o], seed + 2),
            );
            assert_gradcheck(&[x.clone(), w.clone(), bias], |g, v| {
                g.conv1d_causal(v[0], v[1], Some(v[2]), d)
            });
            assert_gradcheck(&[x, w], |g, v| g.conv1d_causal(v[0], v[1], None, d));
        }
    }
}
