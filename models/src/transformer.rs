//! The STA Transformer (`sta`, docs/architecture.md §4) and its decoder twins `nohist` (k = 0)
//! and `xattn` (standard windowed cross-attention, paper eq. 1): M = action_dim decoder tokens
//! per step.
//!
//! Per block (pre-norm): x += SelfAttn(RMSNorm₁ x) over the window's decoder tokens;
//! x += Cross(RMSNorm₂ x, Z) with Z the window's state tokens; x += FFN(RMSNorm₃ x).
//! Then RMSNorm and a per-token MLP head → one action value per joint.
//!
//! Cached step mode runs off the graph: a packed snapshot of the weights (`FastNet`, built with
//! the caches; q/k/v and cross k/v/s fused into one product each) and preallocated buffers;
//! same math as sequence mode (tests: step == sequence ≤ 1e-4).

use crate::config::{Arch, ModelConfig};
use crate::encoder::{Encoder, EncoderStep};
use crate::error::Result;
use crate::nn::{
    heads_from_tokens, merge_heads, rms_rows, split_heads, split_items, step_heads,
    tokens_from_heads, unstep_heads, Act, Builder, Ctx, Linear, Mlp, RmsNorm, SharedMut,
};
use crate::policy::{
    begin_step, check_seq, check_step, end_step, AttentionMaps, EpisodeState, Policy, SeqBatch,
    StepMode, StepObs,
};
use crate::xattn::{xattn_seq, XattnCache};
use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::attention::{to_heads, KvCache, StaCache, StaStepConfig, StaStrategy};
use crosta_core::ops::step_linear::{Epilogue, PackedLinear, WeightFormat};
use crosta_core::rng::Rng;
use crosta_core::{EnvSpec, Tensor};

/// Multi-head self-attention projections `{q,k,v,o}` (windowed, causal in time).
pub(crate) struct SelfAttn {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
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

/// STA or lag-embedded cross-attention: `{q,k,v,(s),o}` and `lag_emb` `[k+1,N,d]`.
struct Cross {
    q: Linear,
    k: Linear,
    v: Linear,
    s: Option<Linear>,
    o: Linear,
    lag_emb: ParamId,
}

struct Block {
    norm1: RmsNorm,
    self_attn: SelfAttn,
    norm2: RmsNorm,
    cross: Cross,
    norm3: RmsNorm,
    ffn: Mlp,
}

/// `sta`, `nohist` and `xattn` policies.
pub(crate) struct DecoderPolicy {
    cfg: ModelConfig,
    spec: EnvSpec,
    store: ParamStore,
    enc: Encoder,
    in_proj: Linear,
    joint_emb: ParamId,
    blocks: Vec<Block>,
    norm: RmsNorm,
    head: Mlp,
    sta: bool,
}

/// Step-mode snapshot of one block: packed weights (same-input projections concatenated).
struct FastBlock {
    norm1: Vec<f32>,
    /// Self-attention q, k, v as one `[3d, d]` product.
    qkv: PackedLinear,
    o: PackedLinear,
    norm2: Vec<f32>,
    cq: PackedLinear,
    /// Cross k, v (and s for STA) of the state tokens as one `[2d or 3d, d]` product.
    ckvs: PackedLinear,
    co: PackedLinear,
    norm3: Vec<f32>,
    f0: PackedLinear,
    f2: PackedLinear,
}

/// Step-mode network: the packed snapshot plus scratch buffers sized for the batch, so a
/// cached step runs without the graph and without per-op allocation.
struct FastNet {
    enc: EncoderStep,
    in_proj: PackedLinear,
    joint_emb: Vec<f32>,
    blocks: Vec<FastBlock>,
    norm: Vec<f32>,
    h0: PackedLinear,
    h2: PackedLinear,
    /// Residual stream `[B·M, d]`, its normalized copy, and a wide buffer (3d or FFN width).
    x: Vec<f32>,
    xn: Vec<f32>,
    wide: Vec<f32>,
    /// State tokens `[B·N, d]` and their projections `[B·N, 2d or 3d]`.
    z: Vec<f32>,
    zp: Vec<f32>,
    /// Head layouts `[B,H,M,dh]` (q, k, v of self-attention; cross q) and `[B,H,N,dh]`.
    sq: Tensor,
    sk: Tensor,
    sv: Tensor,
    cq: Tensor,
    ck: Tensor,
    cv: Tensor,
    cs: Tensor,
    /// Attention output `[B,H,M,dh]` and in token layout `[B·M, d]`.
    att: Vec<f32>,
    att_t: Vec<f32>,
}

/// Step caches of a decoder policy.
struct DecState {
    built: bool,
    net: Option<FastNet>,
    kv: Vec<KvCache>,
    sta: Vec<StaCache>,
    xc: Vec<XattnCache>,
    /// Per layer: lag embeddings split over heads `[H,k+1,N,ds]` (STA maps).
    e: Vec<Tensor>,
    /// Per layer ring of s projections `[B][k+1][H][N][ds]` (STA maps).
    ring_s: Vec<Vec<f32>>,
    maps: Vec<Option<AttentionMaps>>,
}

impl DecoderPolicy {
    /// Builds the decoder for `cfg.arch` ∈ {sta, nohist, xattn}.
    pub fn new(cfg: ModelConfig, spec: EnvSpec, seed: u64) -> Result<DecoderPolicy> {
        let mut store = ParamStore::new();
        let mut b = Builder {
            store: &mut store,
            rng: Rng::new(seed),
        };
        let d = cfg.d_model;
        let enc = Encoder::new(&mut b, &cfg, &spec)?;
        let n = enc.n_tokens;
        let m = spec.action_dim;
        let sta = cfg.arch != Arch::Xattn;
        let in_proj = b.linear("input.proj", spec.proprio_dim, d, true);
        let joint_emb = b.embedding("input.joint_emb", &[m, d]);
        let mut blocks = Vec::new();
        for l in 0..cfg.n_layers {
            let p = format!("blocks.{l}");
            blocks.push(Block {
                norm1: b.rms(&format!("{p}.norm1"), d),
                self_attn: SelfAttn::new(&mut b, &format!("{p}.self_attn"), d),
                norm2: b.rms(&format!("{p}.norm2"), d),
                cross: Cross {
                    q: b.linear(&format!("{p}.cross.q"), d, d, true),
                    k: b.linear(&format!("{p}.cross.k"), d, d, true),
                    v: b.linear(&format!("{p}.cross.v"), d, d, true),
                    s: sta.then(|| b.linear(&format!("{p}.cross.s"), d, d, true)),
                    o: b.linear(&format!("{p}.cross.o"), d, d, true),
                    lag_emb: b.embedding(&format!("{p}.cross.lag_emb"), &[cfg.history + 1, n, d]),
                },
                norm3: b.rms(&format!("{p}.norm3"), d),
                ffn: b.mlp(&format!("{p}.ffn"), d, cfg.ffn_mult * d, d),
            });
        }
        let norm = b.rms("norm", d);
        let head = b.mlp("head", d, d, 1);
        Ok(DecoderPolicy {
            cfg,
            spec,
            store,
            enc,
            in_proj,
            joint_emb,
            blocks,
            norm,
            head,
            sta,
        })
    }

    /// Decoder input tokens `[B,T,M,d]`: Linear(proprio) + joint embedding.
    fn input_tokens(&self, c: Ctx, proprio: &Tensor) -> Var {
        let g = c.g;
        let (b, t) = (proprio.dim(0), proprio.dim(1));
        let x = self.in_proj.fwd(c, g.constant(proprio.clone()));
        let x = g.reshape(x, &[b, t, 1, self.cfg.d_model]);
        g.add(x, c.p(self.joint_emb))
    }

    /// Final norm + head: `[B,T,M,d]` → `[B,T,M]`.
    fn output(&self, c: Ctx, x: Var) -> Var {
        let s = c.g.shape(x);
        let y = self.head.fwd(c, self.norm.fwd(c, x), Act::Gelu);
        c.g.reshape(y, &s[..3])
    }

    /// Lag embeddings of layer `l` over heads: `[H,k+1,N,dh]` (STA) as a graph value.
    fn lag_heads(&self, c: Ctx, l: usize) -> Var {
        let g = c.g;
        let (k1, n, h) = (self.cfg.history + 1, self.enc.n_tokens, self.cfg.n_heads);
        let e = c.p(self.blocks[l].cross.lag_emb);
        let e = g.reshape(e, &[k1, n, h, self.cfg.head_dim()]);
        g.permute(e, &[2, 0, 1, 3])
    }

    /// xattn: the lag embeddings through W_k / W_v (no bias): `[H,(k+1)·N,dh]` each.
    fn lag_kv(&self, c: Ctx, l: usize) -> (Var, Var) {
        let g = c.g;
        let cr = &self.blocks[l].cross;
        let (k1, n, h, dh) = (
            self.cfg.history + 1,
            self.enc.n_tokens,
            self.cfg.n_heads,
            self.cfg.head_dim(),
        );
        let e = c.p(cr.lag_emb);
        let f = |w: ParamId| {
            let x = g.linear(e, c.p(w), None);
            let x = g.reshape(x, &[k1 * n, h, dh]);
            g.permute(x, &[1, 0, 2])
        };
        (f(cr.k.w), f(cr.v.w))
    }
}

impl Policy for DecoderPolicy {
    fn config(&self) -> &ModelConfig {
        &self.cfg
    }
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }
    fn params(&self) -> &ParamStore {
        &self.store
    }
    fn params_mut(&mut self) -> &mut ParamStore {
        &mut self.store
    }

    fn forward_sequence(&self, g: &Graph, batch: &SeqBatch) -> Result<Var> {
        check_seq(&self.spec, batch)?;
        Ok(self.forward_inner(g, batch, None))
    }

    fn new_state(&self, num_envs: usize) -> EpisodeState {
        // Caches are built on the first Cached-mode step (Exact mode never needs them).
        let st = DecState {
            built: false,
            net: None,
            kv: Vec::new(),
            sta: Vec::new(),
            xc: Vec::new(),
            e: Vec::new(),
            ring_s: Vec::new(),
            maps: vec![None; num_envs],
        };
        EpisodeState::new(num_envs, self.cfg.history, Box::new(st))
    }

    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
        check_step(&self.spec, state.num_envs, obs)?;
        let reset = begin_step(state, obs);
        if state.mode() == StepMode::Exact {
            return self.step_exact(state, &reset);
        }
        let steps = state.steps.clone();
        let record = state.record_attention;
        let num_envs = state.num_envs;
        let fmt = state.weight_format();
        let st: &mut DecState = state.inner_mut();
        if !st.built {
            self.build_caches(st, num_envs, fmt);
        }
        for &e in &reset {
            for kv in &mut st.kv {
                kv.reset_env(e);
            }
            for s in &mut st.sta {
                s.reset_env(e);
            }
            for x in &mut st.xc {
                x.reset_env(e);
            }
            st.maps[e] = None;
        }
        let y = self.step_cached(st, obs, &steps, record);
        end_step(state);
        Ok(y)
    }

    fn attention_maps(&self, state: &EpisodeState, env: usize) -> Option<AttentionMaps> {
        let st = state.inner.downcast_ref::<DecState>()?;
        st.maps.get(env)?.clone()
    }
}

impl DecoderPolicy {
    /// Allocates the step caches of every layer (snapshots of the lag embeddings inside).
    fn build_caches(&self, st: &mut DecState, num_envs: usize, fmt: WeightFormat) {
        let g = Graph::inference();
        let c = Ctx {
            g: &g,
            s: &self.store,
        };
        let (h, k, n, dh, m) = (
            self.cfg.n_heads,
            self.cfg.history,
            self.enc.n_tokens,
            self.cfg.head_dim(),
            self.spec.action_dim,
        );
        for l in 0..self.blocks.len() {
            st.kv.push(KvCache::new(num_envs, h, m, dh, dh, k));
            if self.sta {
                let e = (*g.value(self.lag_heads(c, l))).clone();
                let cfg = StaStepConfig {
                    batch: num_envs,
                    heads: h,
                    m,
                    n,
                    dk: dh,
                    ds: dh,
                    dv: dh,
                    history: k,
                    strategy: StaStrategy::Prefix,
                };
                st.sta.push(StaCache::new(cfg, &e));
                st.e.push(e);
                st.ring_s.push(vec![0.0; num_envs * (k + 1) * h * n * dh]);
            } else {
                let (ke, ve) = self.lag_kv(c, l);
                st.xc.push(XattnCache::new(
                    num_envs,
                    h,
                    n,
                    dh,
                    k,
                    &g.value(ke),
                    &g.value(ve),
                ));
            }
        }
        st.net = Some(self.fast_net(num_envs, fmt));
        st.built = true;
    }

    /// Packs the step-mode network for `b` envs (a snapshot of the parameters; linear weights
    /// in `fmt`: bf16-rounded or int8-quantized copies, or f32).
    fn fast_net(&self, b: usize, fmt: WeightFormat) -> FastNet {
        let s = &self.store;
        let cvt = |p: PackedLinear| p.into_format(fmt);
        let pk = |l: &Linear| cvt(l.packed(s));
        let pc = |ls: &[Linear]| cvt(Linear::packed_cat(ls, s));
        let v = |id: ParamId| s.value(id).data().to_vec();
        let (d, m, n, h) = (
            self.cfg.d_model,
            self.spec.action_dim,
            self.enc.n_tokens,
            self.cfg.n_heads,
        );
        let dh = self.cfg.head_dim();
        let blocks: Vec<FastBlock> = self
            .blocks
            .iter()
            .map(|blk| {
                let a = &blk.self_attn;
                let cr = &blk.cross;
                let mut kvs = vec![cr.k, cr.v];
                kvs.extend(cr.s);
                FastBlock {
                    norm1: v(blk.norm1.w),
                    qkv: pc(&[a.q, a.k, a.v]),
                    o: pk(&a.o),
                    norm2: v(blk.norm2.w),
                    cq: pk(&cr.q),
                    ckvs: pc(&kvs),
                    co: pk(&cr.o),
                    norm3: v(blk.norm3.w),
                    f0: pk(&blk.ffn.l0),
                    f2: pk(&blk.ffn.l2),
                }
            })
            .collect();
        let wide = blocks
            .iter()
            .map(|f| f.qkv.out_features().max(f.f0.out_features()))
            .max()
            .unwrap_or(0)
            .max(d);
        let zw = blocks
            .iter()
            .map(|f| f.ckvs.out_features())
            .max()
            .unwrap_or(0);
        let hm = || Tensor::zeros(&[b, h, m, dh]);
        let hn = || Tensor::zeros(&[b, h, n, dh]);
        FastNet {
            enc: self.enc.step_weights(s, fmt),
            in_proj: pk(&self.in_proj),
            joint_emb: v(self.joint_emb),
            blocks,
            norm: v(self.norm.w),
            h0: pk(&self.head.l0),
            h2: pk(&self.head.l2),
            x: vec![0.0; b * m * d],
            xn: vec![0.0; b * m * d],
            wide: vec![0.0; b * m * wide],
            z: vec![0.0; b * n * d],
            zp: vec![0.0; b * n * zw],
            sq: hm(),
            sk: hm(),
            sv: hm(),
            cq: hm(),
            ck: hn(),
            cv: hn(),
            cs: hn(),
            att: vec![0.0; b * h * m * dh],
            att_t: vec![0.0; b * m * d],
        }
    }

    /// One cached step on the packed network (inputs validated, caches reset as asked):
    /// actions `[B, A]`. Same math as `forward_inner` at the newest step of each env.
    fn step_cached(
        &self,
        st: &mut DecState,
        obs: &StepObs,
        steps: &[usize],
        record: bool,
    ) -> Tensor {
        let (d, m, n, h) = (
            self.cfg.d_model,
            self.spec.action_dim,
            self.enc.n_tokens,
            self.cfg.n_heads,
        );
        let dh = self.cfg.head_dim();
        let b = obs.proprio.dim(0);
        let (bm, bn) = (b * m, b * n);
        let DecState {
            net,
            kv,
            sta,
            xc,
            e,
            ring_s,
            maps,
            ..
        } = st;
        let net = net
            .as_mut()
            .expect("step caches built before a cached step");
        let FastNet {
            enc,
            in_proj,
            joint_emb,
            blocks,
            norm,
            h0,
            h2,
            x,
            xn,
            wide,
            z,
            zp,
            sq,
            sk,
            sv,
            cq,
            ck,
            cv,
            cs,
            att,
            att_t,
        } = net;
        self.enc.step_tokens(
            enc,
            &self.store,
            &obs.proprio,
            obs.extero.as_ref(),
            &obs.rgb,
            &obs.extero_present,
            z,
        );
        // Decoder input: Linear(proprio) broadcast over the M joint tokens + joint embedding.
        in_proj.forward_into(obs.proprio.data(), b, xn, d, Epilogue::None, false);
        for bi in 0..b {
            let p = &xn[bi * d..(bi + 1) * d];
            for mi in 0..m {
                let row = &mut x[(bi * m + mi) * d..(bi * m + mi + 1) * d];
                for ((o, &pv), &ev) in row.iter_mut().zip(p).zip(&joint_emb[mi * d..]) {
                    *o = pv + ev;
                }
            }
        }
        let mut layer_maps = Vec::new();
        for (l, fb) in blocks.iter().enumerate() {
            // x += SelfAttn(RMSNorm₁ x) through the KV cache.
            rms_rows(x, &fb.norm1, xn);
            let w3 = fb.qkv.out_features();
            fb.qkv.forward_into(xn, bm, wide, w3, Epilogue::None, false);
            heads_from_tokens(wide, w3, 0, m, h, dh, sq.data_mut());
            heads_from_tokens(wide, w3, d, m, h, dh, sk.data_mut());
            heads_from_tokens(wide, w3, 2 * d, m, h, dh, sv.data_mut());
            let a = kv[l].step(sq, sk, sv);
            tokens_from_heads(a.data(), m, h, dh, att_t);
            fb.o.forward_into(att_t, bm, x, d, Epilogue::None, true);
            // x += Cross(RMSNorm₂ x, z).
            rms_rows(x, &fb.norm2, xn);
            fb.cq.forward_into(xn, bm, wide, d, Epilogue::None, false);
            heads_from_tokens(wide, d, 0, m, h, dh, cq.data_mut());
            let zw = fb.ckvs.out_features();
            fb.ckvs.forward_into(z, bn, zp, zw, Epilogue::None, false);
            heads_from_tokens(zp, zw, 0, n, h, dh, ck.data_mut());
            heads_from_tokens(zp, zw, d, n, h, dh, cv.data_mut());
            if self.sta {
                heads_from_tokens(zp, zw, 2 * d, n, h, dh, cs.data_mut());
                self.push_s(&mut ring_s[l], cs, steps);
                if record {
                    layer_maps.push(self.maps_of(&ring_s[l], &e[l], steps));
                }
                sta[l].step_into(cq, ck, cs, cv, att);
                tokens_from_heads(att, m, h, dh, att_t);
            } else {
                let a = xc[l].step(cq, ck, cv);
                tokens_from_heads(a.data(), m, h, dh, att_t);
            }
            fb.co.forward_into(att_t, bm, x, d, Epilogue::None, true);
            // x += FFN(RMSNorm₃ x).
            rms_rows(x, &fb.norm3, xn);
            let fw = fb.f0.out_features();
            fb.f0.forward_into(xn, bm, wide, fw, Epilogue::Gelu, false);
            fb.f2.forward_into(wide, bm, x, d, Epilogue::None, true);
        }
        if record && self.sta {
            for e in 0..steps.len() {
                maps[e] = Some(
                    layer_maps
                        .iter()
                        .map(|lm: &Vec<Tensor>| lm[e].clone())
                        .collect(),
                );
            }
        }
        // Final norm + head (d → d, GELU, → 1 per joint token).
        rms_rows(x, norm, xn);
        h0.forward_into(xn, bm, wide, d, Epilogue::Gelu, false);
        let y = h2.forward(wide, bm, Epilogue::None);
        Tensor::from_vec(y, &[b, m])
    }

    /// Stores s `[B,H,N,ds]` of the current step into the ring (slot t mod (k+1)).
    fn push_s(&self, ring: &mut [f32], s: &Tensor, steps: &[usize]) {
        let blk = self.cfg.n_heads * self.enc.n_tokens * self.cfg.head_dim();
        let cap = self.cfg.history + 1;
        let out = SharedMut::new(ring);
        split_items(steps.len(), steps.len() * blk, |e0, e1| {
            for (e, &t) in steps.iter().enumerate().take(e1).skip(e0) {
                let dst = (e * cap + t % cap) * blk;
                // SAFETY: env e's ring slots are written by the part that owns e only.
                unsafe { out.range(dst, dst + blk) }
                    .copy_from_slice(&s.data()[e * blk..(e + 1) * blk]);
            }
        });
    }

    /// Per env `[H,|W|,N,N]` from the ring of s (cached mode).
    fn maps_of(&self, ring: &[f32], e: &Tensor, steps: &[usize]) -> Vec<Tensor> {
        let (h, n, dh) = (self.cfg.n_heads, self.enc.n_tokens, self.cfg.head_dim());
        let cap = self.cfg.history + 1;
        let blk = h * n * dh;
        steps
            .iter()
            .enumerate()
            .map(|(ei, &t)| {
                let nwin = t.min(self.cfg.history) + 1;
                self.transition_maps(e.data(), nwin, |w, hh, r, x| {
                    let tau = t + 1 - nwin + w;
                    ring[(ei * cap + tau % cap) * blk + (hh * n + r) * dh + x]
                })
            })
            .collect()
    }

    /// `[H,nwin,N,N]`: block w (oldest first) = S_w S_lastᵀ, S_w = s_w + E_{nwin−1−w}
    /// (docs/sta.md §2: S_τ = s_τ + E_{t−τ}); `s_at(w, head, token, x)` reads s.
    fn transition_maps(
        &self,
        e: &[f32],
        nwin: usize,
        s_at: impl Fn(usize, usize, usize, usize) -> f32,
    ) -> Tensor {
        let (h, n, dh) = (self.cfg.n_heads, self.enc.n_tokens, self.cfg.head_dim());
        let cap = self.cfg.history + 1;
        let big_s = |w: usize, hh: usize, r: usize, x: usize| {
            s_at(w, hh, r, x) + e[((hh * cap + (nwin - 1 - w)) * n + r) * dh + x]
        };
        Tensor::from_fn(&[h, nwin, n, n], |i| {
            let (hh, w, r, cc) = (i / (nwin * n * n), (i / (n * n)) % nwin, (i / n) % n, i % n);
            (0..dh)
                .map(|x| big_s(w, hh, r, x) * big_s(nwin - 1, hh, cc, x))
                .sum()
        })
    }

    /// Exact step: the sequence forward over each env's window (maps captured when asked).
    fn step_exact(&self, state: &mut EpisodeState, reset: &[usize]) -> Result<Tensor> {
        let record = state.record_attention && self.sta;
        let (h, n, dh) = (self.cfg.n_heads, self.enc.n_tokens, self.cfg.head_dim());
        let mut maps: Vec<(usize, AttentionMaps)> = Vec::new();
        let y = state.window.recompute(&self.spec, |sb, envs| {
            let g = Graph::inference();
            let mut cap = record.then(Vec::new);
            let y = self.forward_inner(&g, sb, cap.as_mut());
            for (i, &env) in envs.iter().enumerate() {
                let Some(cap) = cap.as_ref() else { break };
                let per_layer = cap
                    .iter()
                    .map(|(s, e)| {
                        let l = s.dim(2);
                        let sd = s.data();
                        self.transition_maps(e.data(), l, |w, hh, r, x| {
                            sd[(((i * h + hh) * l + w) * n + r) * dh + x]
                        })
                    })
                    .collect();
                maps.push((env, per_layer));
            }
            Ok((*g.value(y)).clone())
        })?;
        let st: &mut DecState = state.inner_mut();
        for &e in reset {
            st.maps[e] = None;
        }
        for (e, m) in maps {
            st.maps[e] = Some(m);
        }
        end_step(state);
        Ok(y)
    }

    /// Sequence forward (inputs validated); `capture` receives per layer the STA s `[B,H,T,N,ds]`
    /// and lag embeddings `[H,k+1,N,ds]`.
    fn forward_inner(
        &self,
        g: &Graph,
        batch: &SeqBatch,
        mut capture: Option<&mut Vec<(Tensor, Tensor)>>,
    ) -> Var {
        let c = Ctx { g, s: &self.store };
        let (h, k) = (self.cfg.n_heads, self.cfg.history);
        let z = self.enc.forward(
            c,
            &batch.proprio,
            batch.extero.as_ref(),
            &batch.rgb,
            &batch.extero_present,
        );
        let mut x = self.input_tokens(c, &batch.proprio);
        for (l, blk) in self.blocks.iter().enumerate() {
            let a = blk.self_attn.seq(c, blk.norm1.fwd(c, x), h, k);
            x = g.add(x, a);
            let cr = &blk.cross;
            let q = cr.q.fwd(c, blk.norm2.fwd(c, x));
            let (kz, vz) = (cr.k.fwd(c, z), cr.v.fwd(c, z));
            let a = match &cr.s {
                // STA, paper eq. 2 (fused prefix form; heads split inside the op).
                Some(sl) => {
                    let s = sl.fwd(c, z);
                    let e = self.lag_heads(c, l);
                    if let Some(cap) = capture.as_deref_mut() {
                        cap.push((to_heads(&g.value(s), h), (*g.value(e)).clone()));
                    }
                    g.sta_tokens(q, kz, s, e, vz, h, k, None)
                }
                None => {
                    let (ke, ve) = self.lag_kv(c, l);
                    let (q, kz, vz) = (
                        split_heads(g, q, h),
                        split_heads(g, kz, h),
                        split_heads(g, vz, h),
                    );
                    merge_heads(g, xattn_seq(g, q, kz, vz, ke, ve, k))
                }
            };
            x = g.add(x, cr.o.fwd(c, a));
            let f = blk.ffn.fwd(c, blk.norm3.fwd(c, x), Act::Gelu);
            x = g.add(x, f);
        }
        self.output(c, x)
    }
}

#[cfg(test)]
mod tests {
    use crate::config::{Arch, ModelConfig};
    use crate::policy::{build_policy, EpisodeState, StepMode, StepObs};
    use crosta_core::ops::step_linear::WeightFormat;
    use crosta_core::rng::{normal_tensor, Rng};
    use crosta_core::EnvSpec;

    /// Stated tolerance of bf16 weights vs f32 (Cached steps, `small` preset, random init):
    /// max |Δaction| ≤ `BF16_TOL` · (1 + max |action|) (measured ≈ 1.5e-3).
    const BF16_TOL: f32 = 5e-3;

    /// Stated tolerance of int8 weights vs f32 (Cached steps, `small` preset, random init):
    /// max |Δaction| ≤ `INT8_TOL` · (1 + max |action|) (measured ≈ 2.9e-3).
    const INT8_TOL: f32 = 1e-2;

    /// Max over 20 Cached steps (B = 2, a ragged extero mask) of |Δaction| / (1 + max |action|)
    /// between f32 weights and the state `reduced` makes, and whether any action differed.
    fn reduced_weight_gap(
        arch: Arch,
        reduced: impl Fn(EpisodeState) -> EpisodeState,
    ) -> (f32, bool) {
        let spec = EnvSpec::paper_state("t");
        let cfg = ModelConfig::preset("small", arch).unwrap();
        let p = build_policy(&cfg, &spec, 4).unwrap();
        let b = 2;
        let mut f32s = p.new_state(b).with_mode(StepMode::Cached);
        let mut low = reduced(p.new_state(b).with_mode(StepMode::Cached));
        let mut rng = Rng::new(9);
        let (mut worst, mut differs) = (0.0f32, false);
        for t in 0..20 {
            let obs = StepObs {
                proprio: normal_tensor(&mut rng, &[b, 9], 0.0, 1.0),
                extero: Some(normal_tensor(&mut rng, &[b, 30], 0.0, 1.0)),
                rgb: Vec::new(),
                extero_present: vec![t % 7 != 3; b],
                episode_start: vec![t == 0; b],
            };
            let y = p.step(&mut f32s, &obs).unwrap();
            let yl = p.step(&mut low, &obs).unwrap();
            let scale = 1.0 + y.data().iter().fold(0.0f32, |m, v| m.max(v.abs()));
            let d = y.max_abs_diff(&yl);
            worst = worst.max(d / scale);
            differs |= d > 0.0;
        }
        (worst, differs)
    }

    /// bf16 weights change the actions by rounding only: close to f32, but not identical.
    #[test]
    fn bf16_weights_stay_close_to_f32() {
        for arch in [Arch::Sta, Arch::Xattn] {
            let (worst, differs) = reduced_weight_gap(arch, |s| s.with_bf16_weights(true));
            eprintln!("{arch:?}: bf16 vs f32 max |Δ|/(1+max|y|) = {worst:.2e}");
            assert!(worst <= BF16_TOL, "{arch:?}: bf16 off by {worst}");
            assert!(differs, "{arch:?}: bf16 flag had no effect");
        }
    }

    /// int8 weights (per-output-channel scales) change the actions by quantization only.
    #[test]
    fn int8_weights_stay_close_to_f32() {
        for arch in [Arch::Sta, Arch::Xattn, Arch::Nohist] {
            let (worst, differs) = reduced_weight_gap(arch, |s| {
                let s = s.with_int8_weights(true);
                assert_eq!(s.weight_format(), WeightFormat::Int8);
                s
            });
            eprintln!("{arch:?}: int8 vs f32 max |Δ|/(1+max|y|) = {worst:.2e}");
            assert!(worst <= INT8_TOL, "{arch:?}: int8 off by {worst}");
            assert!(differs, "{arch:?}: int8 flag had no effect");
        }
    }
}
