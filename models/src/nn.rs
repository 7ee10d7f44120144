//! Small layers shared by every policy (Linear, RMSNorm, LayerNorm, 2-layer MLP, head
//! split/merge) over a [`ParamStore`] with PyTorch `state_dict` names.

use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::ops::norm::{LAYER_NORM_EPS, RMS_NORM_EPS};
use crosta_core::rng::{linear_init, normal_tensor, Rng};
use crosta_core::Tensor;

/// Registers parameters with PyTorch-default initialization.
pub(crate) struct Builder<'a> {
    /// The store receiving parameters.
    pub store: &'a mut ParamStore,
    /// The init generator.
    pub rng: Rng,
}

impl Builder<'_> {
    /// `nn.Linear(inp, out)`: `{name}.weight` `[out, inp]` (+ `{name}.bias` `[out]`).
    pub fn linear(&mut self, name: &str, inp: usize, out: usize, bias: bool) -> Linear {
        let (w, b) = linear_init(&mut self.rng, out, inp);
        let w = self.store.add(format!("{name}.weight"), w);
        let b = bias.then(|| self.store.add(format!("{name}.bias"), b));
        Linear { w, b }
    }

    /// `nn.RMSNorm(d)`: `{name}.weight` `[d]` = 1.
    pub fn rms(&mut self, name: &str, d: usize) -> RmsNorm {
        RmsNorm {
            w: self.store.add(format!("{name}.weight"), Tensor::ones(&[d])),
        }
    }

    /// `nn.LayerNorm(d)`: weight 1, bias 0.
    pub fn layer_norm(&mut self, name: &str, d: usize) -> LayerNorm {
        LayerNorm {
            w: self.store.add(format!("{name}.weight"), Tensor::ones(&[d])),
            b: self.store.add(format!("{name}.bias"), Tensor::zeros(&[d])),
        }
    }

    /// A learned embedding-like tensor `name` with N(0, 0.02²) entries.
    pub fn embedding(&mut self, name: &str, shape: &[usize]) -> ParamId {
        let t = normal_tensor(&mut self.rng, shape, 0.0, 0.02);
        self.store.add(name, t)
    }

    /// `nn.Sequential(Linear(inp, hid), act, Linear(hid, out))`: `{name}.0`, `{name}.2`.
    pub fn mlp(&mut self, name: &str, inp: usize, hid: usize, out: usize) -> Mlp {
        Mlp {
            l0: self.linear(&format!("{name}.0"), inp, hid, true),
            l2: self.linear(&format!("{name}.2"), hid, out, true),
        }
    }
}

/// Binds a store to a graph: parameter leaves on demand.
#[derive(Clone, Copy)]
pub(crate) struct Ctx<'a> {
    /// The graph being recorded.
    pub g: &'a Graph,
    /// The parameters.
    pub s: &'a ParamStore,
}

impl Ctx<'_> {
    /// A leaf for parameter `id`.
    pub fn p(&self, id: ParamId) -> Var {
        self.s.leaf(self.g, id)
    }
}

/// `x Wᵀ + b` over the last axis.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Linear {
    /// Weight `[out, in]`.
    pub w: ParamId,
    /// Bias `[out]`.
    pub b: Option<ParamId>,
}

impl Linear {
    /// Applies the layer.
    pub fn fwd(&self, c: Ctx, x: Var) -> Var {
        c.g.linear(x, c.p(self.w), self.b.map(|b| c.p(b)))
    }
}

/// RMSNorm over the last axis.
#[derive(Clone, Copy, Debug)]
pub(crate) struct RmsNorm {
    /// Gain `[d]`.
    pub w: ParamId,
}

impl RmsNorm {
    /// Applies the norm (eps = `RMS_NORM_EPS`).
    pub fn fwd(&self, c: Ctx, x: Var) -> Var {
        c.g.rms_norm(x, c.p(self.w), RMS_NORM_EPS)
    }
}

/// LayerNorm over the last axis.
#[derive(Clone, Copy, Debug)]
pub(crate) struct LayerNorm {
    /// Gain `[d]`.
    pub w: ParamId,
    /// Bias `[d]`.
    pub b: ParamId,
}

impl LayerNorm {
    /// Applies the norm (eps = `LAYER_NORM_EPS`).
    pub fn fwd(&self, c: Ctx, x: Var) -> Var {
        c.g.layer_norm(x, c.p(self.w), c.p(self.b), LAYER_NORM_EPS)
    }
}

/// Activation between the two layers of an [`Mlp`].
#[derive(Clone, Copy, Debug)]
pub(crate) enum Act {
    /// GELU (Transformers, encoder).
    Gelu,
    /// ReLU (TCN / LSTM).
    Relu,
}

/// Linear → activation → Linear.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Mlp {
    /// First layer (`.0`).
    pub l0: Linear,
    /// Second layer (`.2`).
    pub l2: Linear,
}

impl Mlp {
    /// Applies the MLP with activation `act`.
    pub fn fwd(&self, c: Ctx, x: Var, act: Act) -> Var {
        let h = self.l0.fwd(c, x);
        let h = match act {
            Act::Gelu => c.g.gelu(h),
            Act::Relu => c.g.relu(h),
        };
        self.l2.fwd(c, h)
    }
}

/// `[B,T,X,d]` → `[B,H,T,X,d/H]`.
pub(crate) fn split_heads(g: &Graph, x: Var, h: usize) -> Var {
    let s = g.shape(x);
    let (b, t, n, d) = (s[0], s[1], s[2], s[3]);
    let x = g.reshape(x, &[b, t, n, h, d / h]);
    g.permute(x, &[0, 3, 1, 2, 4])
}

/// `[B,H,T,X,dh]` → `[B,T,X,H·dh]`.
pub(crate) fn merge_heads(g: &Graph, x: Var) -> Var {
    let s = g.shape(x);
    let (b, h, t, n, dh) = (s[0], s[1], s[2], s[3], s[4]);
    let x = g.permute(x, &[0, 2, 3, 1, 4]);
    g.reshape(x, &[b, t, n, h * dh])
}

/// `[B,1,X,d]` graph value → `[B,H,X,d/H]` tensor (the layout of the step caches).
pub(crate) fn step_heads(g: &Graph, x: Var, h: usize) -> Tensor {
    let s = g.shape(x);
    let (b, n, d) = (s[0], s[2], s[3]);
    let v = g.value(x);
    v.reshaped(&[b, n, h, d / h]).permute(&[0, 2, 1, 3])
}

/// A step cache's `[B,H,X,dh]` output as a `[B,1,X,H·dh]` graph constant.
pub(crate) fn unstep_heads(g: &Graph, out: Tensor) -> Var {
    let s = out.shape().to_vec();
    let (b, h, n, dh) = (s[0], s[1], s[2], s[3]);
    let t = out.permute(&[0, 2, 1, 3]).reshape(&[b, 1, n, h * dh]);
    g.constant(t)
}
