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

//!
//! This file reads top to bottom: the layers (`Cross`, `Block`), the policy and its
//! constructor, the sequence forward, the `Policy` impl. The fused Cached step engine is in
//! `step.rs`, the STA attention maps in `maps.rs`.

mod maps;
mod step;

use step::DecState;

use crate::config::{Arch, ModelConfig};
use crate::encoder::Encoder;
use crate::episode::EpisodeState;
use crate::error::Result;
use crate::input_check::check_seq;
use crate::nn::{merge_heads, split_heads, Act, Builder, Ctx, Linear, Mlp, RmsNorm};
use crate::observation::{SeqBatch, StepObs};
use crate::policy::{run_step, AttentionMaps, Policy};
use crate::self_attn::SelfAttn;
use crate::windowed_cross_attn::xattn_seq;
use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::attention::to_heads;
use crosta_core::rng::Rng;
use crosta_core::{EnvSpec, Tensor};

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
        let lag_rows = cfg.history_plan().lag_rows();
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
                    lag_emb: b.embedding(&format!("{p}.cross.lag_emb"), &[lag_rows, n, d]),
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

    /// Lag embeddings of layer `l` over heads: `[H,L,N,dh]` (STA; L = `lag_rows()` of the
    /// history plan) as a graph value.
    fn lag_heads(&self, c: Ctx, l: usize) -> Var {
        let g = c.g;
        let (k1, n, h) = (
            self.cfg.history_plan().lag_rows(),
            self.enc.n_tokens,
            self.cfg.n_heads,
        );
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
                    g.sta_tokens(q, kz, s, e, vz, h, &self.cfg.history_plan())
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
        let st = DecState::empty(num_envs);
        EpisodeState::new(num_envs, self.cfg.history, Box::new(st))
    }

    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
        run_step(self, &self.spec, state, obs)
    }

    fn attention_maps(&self, state: &EpisodeState, env: usize) -> Option<AttentionMaps> {
        let st = state.inner.downcast_ref::<DecState>()?;
        st.maps.get(env)?.clone()
    }
}
