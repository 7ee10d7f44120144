//! Differentiable fused attention: STA (`Graph::sta`, prefix form with its fused backward) and
//! windowed cross-/self-attention (`Graph::cross_attention`, `Graph::window_self_attention`).

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::attention::{
    from_heads, sta_backward, sta_forward, to_heads, window_attention_backward,
    window_attention_forward, History, StaInputs, StaSaved,
};
use crosta_core::Tensor;

/// Head-major copies `[B,H,T,X,d]` of token-major inputs `[B,T,X,H·d]` (the `*_tokens` ops),
/// kept for the backward pass; `None` entries (STA's lag embeddings) are used as they are.
struct TokenMajor {
    heads: usize,
    head_major: Vec<Option<Tensor>>,
}

impl TokenMajor {
    fn new(heads: usize, values: &[&Tensor], split: &[bool]) -> TokenMajor {
        let head_major = values
            .iter()
            .zip(split)
            .map(|(v, &s)| s.then(|| to_heads(v, heads)))
            .collect();
        TokenMajor { heads, head_major }
    }

    /// Input `i` in the kernels' head-major layout.
    fn input<'a>(&'a self, inputs: &[&'a Tensor], i: usize) -> &'a Tensor {
        self.head_major[i].as_ref().unwrap_or(inputs[i])
    }
}

/// The kernels' inputs and output gradient in head-major layout, converting when `tm` is set.
fn kernel_inputs<'a>(
    tm: &'a Option<TokenMajor>,
    inputs: &[&'a Tensor],
    grad_out: &'a Tensor,
) -> (Vec<&'a Tensor>, std::borrow::Cow<'a, Tensor>) {
    match tm {
        None => (inputs.to_vec(), std::borrow::Cow::Borrowed(grad_out)),
        Some(t) => (
            (0..inputs.len()).map(|i| t.input(inputs, i)).collect(),
            std::borrow::Cow::Owned(to_heads(grad_out, t.heads)),
        ),
    }
}

/// Keeps the gradients that are needed, back in token-major layout where the input was split.
fn input_grads(tm: &Option<TokenMajor>, grads: Vec<Tensor>, needs: &[bool]) -> Vec<Option<Tensor>> {
    grads
        .into_iter()
        .zip(needs)
        .enumerate()
        .map(|(i, (g, &n))| {
            n.then(|| match tm {
                Some(t) if t.head_major[i].is_some() => from_heads(&g),
                _ => g,
            })
        })
        .collect()
}

struct StaBackward {
    history: History,
    saved: StaSaved,
    tokens: Option<TokenMajor>,
}

impl BackwardOp for StaBackward {
    fn name(&self) -> &'static str {
        "sta"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _output: &Tensor,
        grad_out: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (x, go) = kernel_inputs(&self.tokens, inputs, grad_out);
        let x = StaInputs::new(x[0], x[1], x[2], x[3], x[4]);
        let g = sta_backward(x, &self.history, &self.saved, &go);
        input_grads(&self.tokens, vec![g.dq, g.dk, g.ds, g.de, g.dv], needs)
    }
}

struct WindowBackward {
    history: usize,
    lse: Tensor,
    /// The head-major output when the op is token-major (else the node's own output).
    head_major_out: Option<Tensor>,
    tokens: Option<TokenMajor>,
}

impl BackwardOp for WindowBackward {
    fn name(&self) -> &'static str {
        "window_attention"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        output: &Tensor,
        grad_out: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let (x, go) = kernel_inputs(&self.tokens, inputs, grad_out);
        let out = self.head_major_out.as_ref().unwrap_or(output);
        let (dq, dk, dv) =
            window_attention_backward(x[0], x[1], x[2], self.history, out, &self.lse, &go);
        input_grads(&self.tokens, vec![dq, dk, dv], needs)
    }
}

impl Graph {
    /// [`Graph::sta`] on token-major activations: q `[B,T,M,H·dk]`, keys `[B,T,N,H·dk]`,
    /// s `[B,T,N,H·ds]`, v `[B,T,N,H·dv]` (e stays `[H,L,N,ds]`) → `[B,T,M,H·dv]`. The head
    /// split and merge happen inside the op, so the model needs no reshape/permute nodes.
    #[allow(clippy::too_many_arguments)]
    pub fn sta_tokens(
        &self,
        q: Var,
        keys: Var,
        s: Var,
        e: Var,
        v: Var,
        heads: usize,
        history: &History,
    ) -> Var {
        let inputs = [q, keys, s, e, v];
        let values: Vec<_> = inputs.iter().map(|&x| self.value(x)).collect();
        let refs: Vec<&Tensor> = values.iter().map(|v| &**v).collect();
        let tm = TokenMajor::new(heads, &refs, &[true, true, true, false, true]);
        let x: Vec<&Tensor> = (0..5).map(|i| tm.input(&refs, i)).collect();
        let (out, saved) = sta_forward(StaInputs::new(x[0], x[1], x[2], x[3], x[4]), history);
        let out = from_heads(&out);
        if self.is_inference() || !inputs.iter().any(|&x| self.requires_grad(x)) {
            return self.constant_like(&inputs, out);
        }
        self.apply(
            &inputs,
            out,
            StaBackward {
                history: *history,
                saved,
                tokens: Some(tm),
            },
        )
    }

    /// [`Graph::window_self_attention`] / [`Graph::cross_attention`] on token-major
    /// activations: q `[B,T,M,H·dk]`, k `[B,T,N,H·dk]`, v `[B,T,N,H·dv]` → `[B,T,M,H·dv]`.
    pub fn window_attention_tokens(
        &self,
        q: Var,
        k: Var,
        v: Var,
        heads: usize,
        history: usize,
    ) -> Var {
        let values = [self.value(q), self.value(k), self.value(v)];
        let refs: Vec<&Tensor> = values.iter().map(|v| &**v).collect();
        let tm = TokenMajor::new(heads, &refs, &[true; 3]);
        let x: Vec<&Tensor> = (0..3).map(|i| tm.input(&refs, i)).collect();
        let (out, lse) = window_attention_forward(x[0], x[1], x[2], history);
        let tokens = from_heads(&out);
        self.apply(
            &[q, k, v],
            tokens,
            WindowBackward {
                history,
                lse,
                head_major_out: Some(out),
                tokens: Some(tm),
            },
        )
    }

    /// STA (paper eq. 2, docs/sta.md §2) over a sequence: q `[B,H,T,M,dk]`, keys
    /// `[B,H,T,N,dk]`, s `[B,H,T,N,ds]`, lag embeddings e `[H,L,N,ds]` (L ≥
    /// `history.lag_rows()`), v `[B,H,T,N,dv]` → `[B,H,T,M,dv]`. `history` sets the window and
    /// the lag plan (exact, or clamped at R: docs/sta.md §6), the same value `StaCache` steps
    /// with, so training and inference agree.
    pub fn sta(&self, q: Var, keys: Var, s: Var, e: Var, v: Var, history: &History) -> Var {
        let values = [q, keys, s, e, v].map(|x| self.value(x));
        let inputs = [q, keys, s, e, v];
        let x = StaInputs::new(&values[0], &values[1], &values[2], &values[3], &values[4]);
        let (out, saved) = sta_forward(x, history);
        if self.is_inference() || !inputs.iter().any(|&x| self.requires_grad(x)) {
            return self.constant_like(&inputs, out);
        }
        self.apply(
            &inputs,
            out,
            StaBackward {
                history: *history,
                saved,
                tokens: None,
            },
        )
    }

    /// Standard windowed cross-attention (paper eq. 1): queries of step t `[M,dk]` attend to
    /// the N state tokens of every step in W(t); k/v `[B,H,T,N,·]` already carry any time
    /// embedding the caller adds.
    pub fn cross_attention(&self, q: Var, k: Var, v: Var, history: usize) -> Var {
        self.window_attention(q, k, v, history)
    }

    /// Causal self-attention over the decoder tokens of the window: q, k, v `[B,H,T,M,·]`;
    /// step t's queries see all M tokens of every step in W(t), the current one included.
    pub fn window_self_attention(&self, q: Var, k: Var, v: Var, history: usize) -> Var {
        let (qs, ks) = (self.shape(q), self.shape(k));
        assert!(
            qs.len() == 5 && ks.len() == 5 && qs[3] == ks[3],
            "window_self_attention: q {qs:?} and k {ks:?} must both be [B,H,T,M,d] with the same M"
        );
        self.window_attention(q, k, v, history)
    }

    fn window_attention(&self, q: Var, k: Var, v: Var, history: usize) -> Var {
        let (out, lse) =
            window_attention_forward(&self.value(q), &self.value(k), &self.value(v), history);
        self.apply(
            &[q, k, v],
            out,
            WindowBackward {
                history,
                lse,
                head_major_out: None,
                tokens: None,
            },
        )
    }

    /// Records a value computed from `inputs` without a backward rule (no gradient wanted).
    fn constant_like(&self, inputs: &[Var], out: Tensor) -> Var {
        // `apply` keeps no rule when no input needs a gradient; the no-op rule is never run.
        self.apply(inputs, out, NoGrad)
    }
}

struct NoGrad;

impl BackwardOp for NoGrad {
    fn name(&self) -> &'static str {
        "no_grad"
    }
    fn backward(
        &self,
        inputs: &[&Tensor],
        _: &Tensor,
        _: &Tensor,
        _: &[bool],
    ) -> Vec<Option<Tensor>> {
        vec![None; inputs.len()]
    }
}

#[cfg(test)]
mod tests {
    use crate::{assert_gradcheck, Graph};
    use crosta_core::attention::{sta_naive, History, StaInputs};
    use crosta_core::testing::rand;
    use crosta_core::Tensor;

    fn at(x: &[Tensor; 5]) -> StaInputs<'_> {
        StaInputs::new(&x[0], &x[1], &x[2], &x[3], &x[4])
    }

    #[test]
    fn sta_gradcheck() {
        // (b, h, t, m, n, dk, ds, dv, k): window sliding, k = 0, and T ≤ k.
        for &(b, h, t, m, n, dk, ds, dv, k) in &[
            (2, 2, 4, 2, 3, 2, 3, 2, 1),
            (1, 1, 3, 2, 2, 3, 2, 2, 0),
            (2, 1, 3, 3, 2, 2, 2, 2, 4),
        ] {
            let xs = [
                rand(&[b, h, t, m, dk], 1),
                rand(&[b, h, t, n, dk], 2),
                rand(&[b, h, t, n, ds], 3),
                rand(&[h, k + 1, n, ds], 4),
                rand(&[b, h, t, n, dv], 5),
            ];
            assert_gradcheck(&xs, |g, v| {
                g.sta(v[0], v[1], v[2], v[3], v[4], &History::exact(k))
            });
        }
    }

    #[test]
    fn sta_value_is_the_oracle() {
        let xs = [
            rand(&[2, 2, 6, 3, 8], 1),
            rand(&[2, 2, 6, 5, 8], 2),
            rand(&[2, 2, 6, 5, 3], 3),
            rand(&[2, 3, 5, 3], 4),
            rand(&[2, 2, 6, 5, 4], 5),
        ];
        let g = Graph::new();
        let v: Vec<_> = xs.iter().map(|x| g.variable(x.clone())).collect();
        let out = g.value(g.sta(v[0], v[1], v[2], v[3], v[4], &History::exact(2)));
        let want = sta_naive(at(&xs), &History::exact(2));
        assert!(out.max_abs_diff(&want) < 1e-5);
        let gi = Graph::inference();
        let vi: Vec<_> = xs.iter().map(|x| gi.constant(x.clone())).collect();
        let oi = gi.value(gi.sta(vi[0], vi[1], vi[2], vi[3], vi[4], &History::exact(2)));
        assert!(oi.max_abs_diff(&want) < 1e-5);
    }

    #[test]
    fn sta_clamped_gradcheck_and_oracle() {
        // k = 5 with R = 2: lags 2..5 share E_2 (E has R+1 rows).
        let (b, h, t, m, n, dk, ds, dv, k, r) = (1, 2, 7, 2, 2, 2, 2, 2, 5, 2);
        let xs = [
            rand(&[b, h, t, m, dk], 31),
            rand(&[b, h, t, n, dk], 32),
            rand(&[b, h, t, n, ds], 33),
            rand(&[h, r + 1, n, ds], 34),
            rand(&[b, h, t, n, dv], 35),
        ];
        let hist = History::clamped(k, r);
        assert_gradcheck(&xs, |g, v| g.sta(v[0], v[1], v[2], v[3], v[4], &hist));
        let g = Graph::new();
        let v: Vec<_> = xs.iter().map(|x| g.variable(x.clone())).collect();
        let out = g.value(g.sta(v[0], v[1], v[2], v[3], v[4], &hist));
        let want = crosta_core::attention::sta_naive_general(at(&xs), Some(k), r, k);
        assert!(out.max_abs_diff(&want) < 1e-5);
    }

    #[test]
    fn cross_and_self_attention_gradcheck() {
        for &(b, h, t, m, n, dk, dv, k) in &[(2, 1, 4, 2, 3, 3, 2, 1), (1, 2, 3, 3, 2, 2, 3, 0)] {
            let xs = [
                rand(&[b, h, t, m, dk], 11),
                rand(&[b, h, t, n, dk], 12),
                rand(&[b, h, t, n, dv], 13),
            ];
            assert_gradcheck(&xs, |g, v| g.cross_attention(v[0], v[1], v[2], k));
            let ys = [
                rand(&[b, h, t, m, dk], 21),
                rand(&[b, h, t, m, dk], 22),
                rand(&[b, h, t, m, dv], 23),
            ];
            assert_gradcheck(&ys, |g, v| g.window_self_attention(v[0], v[1], v[2], k));
        }
    }

    #[test]
    fn token_major_ops_gradcheck_and_equal_head_major() {
        use crosta_core::attention::{from_heads, to_heads};
        // (b, h, t, m, n, dh, k, clamp): sliding window, and a clamped one.
        for &(b, h, t, m, n, dh, k, clamp) in
            &[(2, 2, 4, 2, 3, 2, 1, None), (1, 2, 6, 2, 2, 2, 4, Some(2))]
        {
            let d = h * dh;
            let hist = History::new(k, clamp);
            let lags = hist.lag_rows();
            let xs = [
                rand(&[b, t, m, d], 41),
                rand(&[b, t, n, d], 42),
                rand(&[b, t, n, d], 43),
                rand(&[h, lags, n, dh], 44),
                rand(&[b, t, n, d], 45),
            ];
            assert_gradcheck(&xs, |g, v| {
                g.sta_tokens(v[0], v[1], v[2], v[3], v[4], h, &hist)
            });
            let g = Graph::new();
            let v: Vec<_> = xs.iter().map(|x| g.variable(x.clone())).collect();
            let got = g.value(g.sta_tokens(v[0], v[1], v[2], v[3], v[4], h, &hist));
            let hm = |i: usize| g.constant(to_heads(&xs[i], h));
            let want = g.value(g.sta(hm(0), hm(1), hm(2), v[3], hm(4), &hist));
            assert!(got.max_abs_diff(&from_heads(&want)) < 1e-6);
            let ys = [
                rand(&[b, t, m, d], 51),
                rand(&[b, t, n, d], 52),
                rand(&[b, t, n, d], 53),
            ];
            assert_gradcheck(&ys, |g, v| {
                g.window_attention_tokens(v[0], v[1], v[2], h, k)
            });
            let g = Graph::new();
            let v: Vec<_> = ys.iter().map(|x| g.variable(x.clone())).collect();
            let got = g.value(g.window_attention_tokens(v[0], v[1], v[2], h, k));
            let hm = |i: usize| g.constant(to_heads(&ys[i], h));
            let want = g.value(g.cross_attention(hm(0), hm(1), hm(2), k));
            assert!(got.max_abs_diff(&from_heads(&want)) < 1e-6);
        }
    }
}
