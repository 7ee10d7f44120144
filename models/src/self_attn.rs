//! The self-attention layer of the Transformer policies (sta, nohist, xattn decoders and the
//! sa baseline): projections `{q,k,v,o}`, windowed and causal in time (paper eq. 1 without
//! lag embeddings), in sequence mode on the graph and step mode through a KV cache.

use crate::nn::{step_heads, unstep_heads, Builder, Ctx, Linear};
use crosta_autograd::Var;
use crosta_core::attention::KvCache;

/// Multi-head self-attention projections `{q,k,v,o}` (windowed, causal in time).
pub(crate) struct SelfAttn {
    pub q: Linear,
    pub k: Linear,
    pub v: Linear,
    pub o: Linear,
}

impl SelfAttn {
    /// Registers `{name}.{q,k,v,o}` (d → d, with bias).
    pub fn new(b: &mut Builder, name: &str, d: usize) -> SelfAttn {
        SelfAttn {
            q: b.linear(&format!("{name}.q"), d, d, true),
            k: b.linear(&format!("{name}.k"), d, d, true),
            v: b.linear(&format!("{name}.v"), d, d, true),
            o: b.linear(&format!("{name}.o"), d, d, true),
        }
    }

    /// Sequence mode: `[B,T,X,d]` → `[B,T,X,d]`, step t sees all tokens of W(t).
    pub fn seq(&self, c: Ctx, x: Var, heads: usize, k: usize) -> Var {
        let g = c.g;
        let a = g.window_attention_tokens(
            self.q.fwd(c, x),
            self.k.fwd(c, x),
            self.v.fwd(c, x),
            heads,
            k,
        );
        self.o.fwd(c, a)
    }

    /// Step mode: `[B,1,X,d]` through the layer's KV cache.
    pub fn step(&self, c: Ctx, x: Var, heads: usize, cache: &mut KvCache) -> Var {
        let g = c.g;
        let q = step_heads(g, self.q.fwd(c, x), heads);
        let kk = step_heads(g, self.k.fwd(c, x), heads);
        let v = step_heads(g, self.v.fwd(c, x), heads);
        let a = cache.step(&q, &kk, &v);
        self.o.fwd(c, unstep_heads(g, a))
    }
}
