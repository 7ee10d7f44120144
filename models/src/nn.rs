//! Small layers shared by every policy (Linear, RMSNorm, LayerNorm, 2-layer MLP, head
//! split/merge) over a [`ParamStore`] with PyTorch `state_dict` names.

use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::ops::norm::{LAYER_NORM_EPS, RMS_NORM_EPS};
use crosta_core::ops::step_linear::PackedLinear;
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

    /// A learned embedding-like tensor `name` with N(0, 1) entries.
    pub fn embedding(&mut self, name: &str, shape: &[usize]) -> ParamId {
        // PyTorch's `nn.Embedding` default. With GPT-style N(0, 0.02²) the M decoder tokens
        // (one shared proprio projection + a per-joint embedding) start nearly identical and the
        // demo models fit 10–20% slower (loss at 400 steps: sta 0.0995 → 0.0823).
        let t = normal_tensor(&mut self.rng, shape, 0.0, 1.0);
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

    /// A packed snapshot of the layer for step mode.
    pub fn packed(&self, s: &ParamStore) -> PackedLinear {
        Linear::packed_cat(&[*self], s)
    }

    /// A packed snapshot of same-input layers whose outputs are concatenated in order.
    pub fn packed_cat(parts: &[Linear], s: &ParamStore) -> PackedLinear {
        let ps: Vec<_> = parts
            .iter()
            .map(|l| (s.value(l.w), l.b.map(|b| s.value(b))))
            .collect();
        PackedLinear::cat(&ps)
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

/// Step-mode glue (norms, head splits) moving fewer floats than this runs on one thread.
const PAR_MIN_FLOATS: usize = 1 << 16;

/// Runs `f(lo, hi)` over ranges covering `0..items`: split across the thread team
/// (`crosta_core::team`) when the job moves at least [`PAR_MIN_FLOATS`] floats, else once.
pub(crate) fn split_items(items: usize, floats: usize, f: impl Fn(usize, usize) + Sync) {
    let threads = crosta_core::threads::num_threads();
    let parts = if floats >= PAR_MIN_FLOATS {
        threads.min(items)
    } else {
        1
    };
    if parts <= 1 {
        f(0, items);
        return;
    }
    crosta_core::team::par_parts(parts, |p| f(items * p / parts, items * (p + 1) / parts));
}

/// A mutable slice shared with [`split_items`] parts that write disjoint ranges of it.
#[derive(Clone, Copy)]
pub(crate) struct SharedMut {
    ptr: *mut f32,
    len: usize,
}
// SAFETY: only used through `range`, whose callers write disjoint ranges.
unsafe impl Send for SharedMut {}
unsafe impl Sync for SharedMut {}

impl SharedMut {
    pub(crate) fn new(s: &mut [f32]) -> SharedMut {
        SharedMut {
            ptr: s.as_mut_ptr(),
            len: s.len(),
        }
    }

    /// Elements `lo..hi`.
    ///
    /// # Safety
    /// No two live ranges overlap, and the slice outlives them.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn range(&self, lo: usize, hi: usize) -> &mut [f32] {
        assert!(
            lo <= hi && hi <= self.len,
            "SharedMut: {lo}..{hi} of {}",
            self.len
        );
        std::slice::from_raw_parts_mut(self.ptr.add(lo), hi - lo)
    }
}

/// Step mode: `dst[r] = RMSNorm(src[r]) ⊙ w` for every row of width `w.len()` (as
/// `ops::norm::rms_norm`, eps = `RMS_NORM_EPS`); rows split over the team at large B.
pub(crate) fn rms_rows(src: &[f32], w: &[f32], dst: &mut [f32]) {
    let d = w.len();
    if d == 0 {
        return;
    }
    let rows = (src.len() / d).min(dst.len() / d);
    let out = SharedMut::new(dst);
    split_items(rows, 2 * rows * d, |lo, hi| {
        // SAFETY: parts own disjoint row ranges.
        let dst = unsafe { out.range(lo * d, hi * d) };
        for (o, x) in dst
            .chunks_exact_mut(d)
            .zip(src[lo * d..hi * d].chunks_exact(d))
        {
            let ms = x.iter().map(|&v| v * v).sum::<f32>() / d as f32;
            let r = 1.0 / (ms + RMS_NORM_EPS).sqrt();
            for ((o, &v), &wv) in o.iter_mut().zip(x).zip(w) {
                *o = v * (r * wv);
            }
        }
    });
}

/// [`rms_rows`] in place.
pub(crate) fn rms_rows_inplace(x: &mut [f32], w: &[f32]) {
    let d = w.len();
    if d == 0 {
        return;
    }
    for x in x.chunks_exact_mut(d) {
        let ms = x.iter().map(|&v| v * v).sum::<f32>() / d as f32;
        let r = 1.0 / (ms + RMS_NORM_EPS).sqrt();
        for (v, &wv) in x.iter_mut().zip(w) {
            *v *= r * wv;
        }
    }
}

/// Copies `b` envs' blocks of `dh` floats, one per (head, token), envs split over the team at
/// large B: for env `bi`, head `hh`, token `xi`, `at(bi, hh, xi)` gives the block's offset in
/// `src` and its offset within the env's `H·X·dh` span of `dst`.
fn copy_env_blocks(
    src: &[f32],
    dst: &mut [f32],
    (b, h, x, dh): (usize, usize, usize, usize),
    at: impl Fn(usize, usize, usize) -> (usize, usize) + Sync,
) {
    let per_env = h * x * dh;
    let out = SharedMut::new(dst);
    split_items(b, b * per_env, |b0, b1| {
        for bi in b0..b1 {
            // SAFETY: parts own disjoint env ranges.
            let env = unsafe { out.range(bi * per_env, (bi + 1) * per_env) };
            for hh in 0..h {
                for xi in 0..x {
                    let (s, d) = at(bi, hh, xi);
                    env[d..d + dh].copy_from_slice(&src[s..s + dh]);
                }
            }
        }
    });
}

/// Step mode: token-layout rows `src[(b·X + x)·ld + off + h·dh ..][..dh]` → `dst`
/// `[B,H,X,dh]` (the layout of the step caches); `dst.len()` = B·H·X·dh. Envs split over
/// the team at large B.
pub(crate) fn heads_from_tokens(
    src: &[f32],
    ld: usize,
    off: usize,
    x: usize,
    h: usize,
    dh: usize,
    dst: &mut [f32],
) {
    let b = dst.len() / (h * x * dh).max(1);
    copy_env_blocks(src, dst, (b, h, x, dh), |bi, hh, xi| {
        ((bi * x + xi) * ld + off + hh * dh, (hh * x + xi) * dh)
    });
}

/// Step mode: `[B,H,X,dh]` → token layout `[B·X, H·dh]` (envs split over the team at large B).
pub(crate) fn tokens_from_heads(src: &[f32], x: usize, h: usize, dh: usize, dst: &mut [f32]) {
    let b = src.len() / (h * x * dh).max(1);
    copy_env_blocks(src, dst, (b, h, x, dh), |bi, hh, xi| {
        (((bi * h + hh) * x + xi) * dh, (xi * h + hh) * dh)
    });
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

#[cfg(test)]
mod tests {
    use super::*;
    use crosta_core::rng::{normal_tensor, Rng};

    /// The step-mode glue equals its plain definition, at a size that splits over threads
    /// (B = 64 envs, 16 tokens, 8 heads of 64: 2¹⁹ floats) and at one that does not.
    #[test]
    fn step_glue_matches_reference_split_or_not() {
        let mut rng = Rng::new(11);
        for &(b, x, h, dh) in &[(64, 16, 8, 64), (2, 3, 2, 4)] {
            let d = h * dh;
            let (ld, off) = (3 * d + 5, d + 2);
            let src = normal_tensor(&mut rng, &[b * x * ld], 0.0, 1.0);
            let src = src.data();
            let mut heads = vec![f32::NAN; b * h * x * dh];
            heads_from_tokens(src, ld, off, x, h, dh, &mut heads);
            for bi in 0..b {
                for hh in 0..h {
                    for xi in 0..x {
                        for j in 0..dh {
                            assert_eq!(
                                heads[((bi * h + hh) * x + xi) * dh + j],
                                src[(bi * x + xi) * ld + off + hh * dh + j]
                            );
                        }
                    }
                }
            }
            let mut tokens = vec![f32::NAN; b * x * d];
            tokens_from_heads(&heads, x, h, dh, &mut tokens);
            for r in 0..b * x {
                assert_eq!(
                    &tokens[r * d..(r + 1) * d],
                    &src[r * ld + off..r * ld + off + d]
                );
            }
            let w = normal_tensor(&mut rng, &[d], 1.0, 0.1);
            let mut normed = vec![f32::NAN; b * x * d];
            rms_rows(&tokens, w.data(), &mut normed);
            let mut inplace = tokens.clone();
            rms_rows_inplace(&mut inplace, w.data());
            assert_eq!(normed, inplace);
            for r in 0..b * x {
                let row = &tokens[r * d..(r + 1) * d];
                let ms = row.iter().map(|&v| (v as f64).powi(2)).sum::<f64>() / d as f64;
                let inv = 1.0 / (ms + RMS_NORM_EPS as f64).sqrt();
                for j in 0..d {
                    let want = row[j] as f64 * inv * w.data()[j] as f64;
                    assert!((normed[r * d + j] as f64 - want).abs() < 1e-5 * (1.0 + want.abs()));
                }
            }
        }
    }
}
