//! Differentiable fused attention: STA (`Graph::sta`, prefix form with its fused backward) and
//! windowed cross-/self-attention (`Graph::cross_attention`, `Graph::window_self_attention`).

use crate::graph::{BackwardOp, Graph, Var};
use crosta_core::attention::{
    from_heads, sta_backward_clamped, sta_forward_clamped, sta_forward_train_clamped, to_heads,
    window_attention_backward, window_attention_forward, StaSaved,
};
use crosta_core::Tensor;

struct StaBackward {
    history: usize,
    lag_clamp: Option<usize>,
    saved: StaSaved,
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
        let g = sta_backward_clamped(
            inputs[0],
            inputs[1],
            inputs[2],
            inputs[3],
            inputs[4],
            self.history,
            self.lag_clamp,
            &self.saved,
            grad_out,
        );
        [g.dq, g.dk, g.ds, g.de, g.dv]
            .into_iter()
            .zip(needs)
            .map(|(t, &n)| n.then_some(t))
            .collect()
    }
}

struct WindowBackward {
    history: usize,
    lse: Tensor,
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
        let (dq, dk, dv) = window_attention_backward(
            inputs[0],
            inputs[1],
            inputs[2],
            self.history,
            output,
            &self.lse,
            grad_out,
        );
        [dq, dk, dv]
            .into_iter()
            .zip(needs)
            .map(|(t, &n)| n.then_some(t))
            .collect()
    }
}

/// Head-major copies of the token-major inputs, kept for the backward pass.
struct Heads {
    heads: usize,
    q: Tensor,
    k: Tensor,
    s: Tensor,
    v: Tensor,
}

struct StaTokensBackward {
    history: usize,
    lag_clamp: Option<usize>,
    saved: StaSaved,
    h: Heads,
}

impl BackwardOp for StaTokensBackward {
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
        let h = &self.h;
        let g = sta_backward_clamped(
            &h.q,
            &h.k,
            &h.s,
            inputs[3],
            &h.v,
            self.history,
            self.lag_clamp,
            &self.saved,
            &to_heads(grad_out, h.heads),
        );
        let (dq, dk, ds, dv) = (
            from_heads(&g.dq),
            from_heads(&g.dk),
            from_heads(&g.ds),
            from_heads(&g.dv),
        );
        [dq, dk, ds, g.de, dv]
            .into_iter()
            .zip(needs)
            .map(|(t, &n)| n.then_some(t))
            .collect()
    }
}

struct WindowTokensBackward {
    history: usize,
    lse: Tensor,
    out: Tensor,
    h: Heads,
}

impl BackwardOp for WindowTokensBackward {
    fn name(&self) -> &'static str {
        "window_attention"
    }
    fn backward(
        &self,
        _inputs: &[&Tensor],
        _output: &Tensor,
        grad_out: &Tensor,
        needs: &[bool],
    ) -> Vec<Option<Tensor>> {
        let h = &self.h;
        let (dq, dk, dv) = window_attention_backward(
            &h.q,
            &h.k,
            &h.v,
            self.history,
            &self.out,
            &self.lse,
            &to_heads(grad_out, h.heads),
        );
        [dq, dk, dv]
            .into_iter()
            .zip(needs)
            .map(|(t, &n)| n.then(|| from_heads(&t)))
            .collect()
    }
}

impl Graph {
    /// [`Graph::sta_clamped`] on token-major activations: q `[B,T,M,H·dk]`, k `[B,T,N,H·dk]`,
    /// s `[B,T,N,H·ds]`, v `[B,T,N,H·dv]` (e stays `[H,L,N,ds]`) → `[B,T,M,H·dv]`. The head
    /// split and merge happen inside the op, so the model needs no reshape/permute nodes.
    #[allow(clippy::too_many_arguments)]
    pub fn sta_tokens(
        &self,
        q: Var,
        k: Var,
        s: Var,
        e: Var,
        v: Var,
        heads: usize,
        history: usize,
        lag_clamp: Option<usize>,
    ) -> Var {
        let h = Heads {
            heads,
            q: to_heads(&self.value(q), heads),
            k: to_heads(&self.value(k), heads),
            s: to_heads(&self.value(s), heads),
            v: to_heads(&self.value(v), heads),
        };
        let ev = self.value(e);
        let inputs = [q, k, s, e, v];
        if self.is_inference() || !inputs.iter().any(|&x| self.requires_grad(x)) {
            let out = sta_forward_clamped(&h.q, &h.k, &h.s, &ev, &h.v, history, lag_clamp);
            return self.constant_like(&inputs, from_heads(&out));
        }
        let (out, saved) =
            sta_forward_train_clamped(&h.q, &h.k, &h.s, &ev, &h.v, history, lag_clamp);
        self.apply(
            &inputs,
            from_heads(&out),
            StaTokensBackward {
                history,
                lag_clamp,
                saved,
                h,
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
        let h = Heads {
            heads,
            q: to_heads(&self.value(q), heads),
            k: to_heads(&self.value(k), heads),
            s: Tensor::zeros(&[0]),
            v: to_heads(&self.value(v), heads),
        };
        let (out, lse) = window_attention_forward(&h.q, &h.k, &h.v, history);
        let tokens = from_heads(&out);
        self.apply(
            &[q, k, v],
            tokens,
            WindowTokensBackward {
                history,
                lse,
                out,
                h,
            },
        )
    }

    /// STA (paper eq. 2, DESIGN §3) over a sequence: q `[B,H,T,M,dk]`, k `[B,H,T,N,dk]`,
    /// s `[B,H,T,N,ds]`, lag embeddings e `[H,k+1,N,ds]`, v `[B,H,T,N,dv]` → `[B,H,T,M,dv]`.
    pub fn sta(&self, q: Var, k: Var, s: Var, e: Var, v: Var, history: usize) -> Var {
        self.sta_clamped(q, k, s, e, v, history, None)
    }

    /// [`Graph::sta`] with a lag clamp R (DESIGN §3): lags ≥ R share E_R, so e needs only
    /// min(R,k)+1 rows (`crosta_core::attention::lag_rows`); `None` is the exact formula.
    /// Matches `StaCache::with_lag_clamp` in step mode (training and inference agree).
    #[allow(clippy::too_many_arguments)]
    pub fn sta_clamped(
        &self,
        q: Var,
        k: Var,
        s: Var,
        e: Var,
        v: Var,
        history: usize,
        lag_clamp: Option<usize>,
    ) -> Var {
        let (qv, kv, sv, ev, vv) = (
            self.value(q),
            self.value(k),
            self.value(s),
            self.value(e),
            self.value(v),
        );
        let inputs = [q, k, s, e, v];
        if self.is_inference() || !inputs.iter().any(|&x| self.requires_grad(x)) {
            let out = sta_forward_clamped(&qv, &kv, &sv, &ev, &vv, history, lag_clamp);
            return self.constant_like(&inputs, out);
        }
        let (out, saved) = sta_forward_train_clamped(&qv, &kv, &sv, &ev, &vv, history, lag_clamp);
        self.apply(
            &inputs,
            out,
            StaBackward {
                history,
                lag_clamp,
                saved,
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
        self.apply(&[q, k, v], out, WindowBackward { history, lse })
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
    use crosta_core::attention::sta_naive;
    use crosta_core::Tensor;

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(99);
        Tensor::from_fn(shape, |_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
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
            assert_gradcheck(&xs, |g, v| g.sta(v[0], v[1], v[2], v[3], v[4], k));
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
        let out = g.value(g.sta(v[0], v[1], v[2], v[3], v[4], 2));
        let want = sta_naive(&xs[0], &xs[1], &xs[2], &xs[3], &xs[4], 2);
        assert!(out.max_abs_diff(&want) < 1e-5);
        let gi = Graph::inference();
        let vi: Vec<_> = xs.iter().map(|x| gi.constant(x.clone())).collect();
        let oi = gi.value(gi.sta(vi[0], vi[1], vi[2], vi[3], vi[4], 2));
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
        assert_gradcheck(&xs, |g, v| {
            g.sta_clamped(v[0], v[1], v[2], v[3], v[4], k, Some(r))
        });
        let g = Graph::new();
        let v: Vec<_> = xs.iter().map(|x| g.variable(x.clone())).collect();
        let out = g.value(g.sta_clamped(v[0], v[1], v[2], v[3], v[4], k, Some(r)));
        let want = crosta_core::attention::sta_naive_general(
            &xs[0],
            &xs[1],
            &xs[2],
            &xs[3],
            &xs[4],
            Some(k),
            r,
            k,
        );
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
            let lags = clamp.map_or(k, |r: usize| r.min(k)) + 1;
            let xs = [
                rand(&[b, t, m, d], 41),
                rand(&[b, t, n, d], 42),
                rand(&[b, t, n, d], 43),
                rand(&[h, lags, n, dh], 44),
                rand(&[b, t, n, d], 45),
            ];
            assert_gradcheck(&xs, |g, v| {
                g.sta_tokens(v[0], v[1], v[2], v[3], v[4], h, k, clamp)
            });
            let g = Graph::new();
            let v: Vec<_> = xs.iter().map(|x| g.variable(x.clone())).collect();
            let got = g.value(g.sta_tokens(v[0], v[1], v[2], v[3], v[4], h, k, clamp));
            let hm = |i: usize| g.constant(to_heads(&xs[i], h));
            let want = g.value(g.sta_clamped(hm(0), hm(1), hm(2), v[3], hm(4), k, clamp));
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
