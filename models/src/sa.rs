//! The `sa` baseline: a self-attention-only Transformer over state and input tokens together;
//! per step the tokens `[Z_t (N); X_t (M)]`, attention causal in time over W(t).
//!
//! Blocks: x += SelfAttn(RMSNorm₁ x); x += FFN(RMSNorm₂ x). Final RMSNorm, per-token head on
//! the M input tokens of each step. No temporal embedding: order reaches it through causality.

use crate::config::ModelConfig;
use crate::encoder::Encoder;
use crate::episode::{EpisodeState, StepMode};
use crate::error::Result;
use crate::input_check::{check_seq, step_as_seq};
use crate::nn::{Act, Builder, Ctx, Linear, Mlp, RmsNorm};
use crate::observation::{SeqBatch, StepObs};
use crate::policy::{run_step, Policy, StepEnvs};
use crate::self_attn::SelfAttn;
use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::attention::KvCache;
use crosta_core::rng::Rng;
use crosta_core::{EnvSpec, Tensor};

struct Block {
    norm1: RmsNorm,
    attn: SelfAttn,
    norm2: RmsNorm,
    ffn: Mlp,
}

/// The `sa` policy.
pub(crate) struct SaPolicy {
    cfg: ModelConfig,
    spec: EnvSpec,
    store: ParamStore,
    enc: Encoder,
    in_proj: Linear,
    joint_emb: ParamId,
    blocks: Vec<Block>,
    norm: RmsNorm,
    head: Mlp,
}

impl SaPolicy {
    /// Builds the model.
    pub fn new(cfg: ModelConfig, spec: EnvSpec, seed: u64) -> Result<SaPolicy> {
        let mut store = ParamStore::new();
        let mut b = Builder {
            store: &mut store,
            rng: Rng::new(seed),
        };
        let d = cfg.d_model;
        let enc = Encoder::new(&mut b, &cfg, &spec)?;
        let in_proj = b.linear("input.proj", spec.proprio_dim, d, true);
        let joint_emb = b.embedding("input.joint_emb", &[spec.action_dim, d]);
        let blocks = (0..cfg.n_layers)
            .map(|l| Block {
                norm1: b.rms(&format!("blocks.{l}.norm1"), d),
                attn: SelfAttn::new(&mut b, &format!("blocks.{l}.self_attn"), d),
                norm2: b.rms(&format!("blocks.{l}.norm2"), d),
                ffn: b.mlp(&format!("blocks.{l}.ffn"), d, cfg.ffn_mult * d, d),
            })
            .collect();
        let norm = b.rms("norm", d);
        let head = b.mlp("head", d, d, 1);
        Ok(SaPolicy {
            cfg,
            spec,
            store,
            enc,
            in_proj,
            joint_emb,
            blocks,
            norm,
            head,
        })
    }

    /// Tokens `[B,T,N+M,d]` of a batch.
    fn tokens(&self, c: Ctx, sb: &SeqBatch) -> Var {
        let g = c.g;
        let (b, t) = (sb.proprio.dim(0), sb.proprio.dim(1));
        let z = self.enc.forward(
            c,
            &sb.proprio,
            sb.extero.as_ref(),
            &sb.rgb,
            &sb.extero_present,
        );
        let x = self.in_proj.fwd(c, g.constant(sb.proprio.clone()));
        let x = g.add(
            g.reshape(x, &[b, t, 1, self.cfg.d_model]),
            c.p(self.joint_emb),
        );
        g.cat(&[z, x], 2)
    }

    /// Norm + head on the input tokens: `[B,T,N+M,d]` → `[B,T,M]`.
    fn output(&self, c: Ctx, x: Var) -> Var {
        let s = c.g.shape(x);
        let n = self.enc.n_tokens;
        let x = c.g.slice(x, 2, n..s[2]);
        let y = self.head.fwd(c, self.norm.fwd(c, x), Act::Gelu);
        c.g.reshape(y, &[s[0], s[1], s[2] - n])
    }
}

impl Policy for SaPolicy {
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
        let c = Ctx { g, s: &self.store };
        let mut x = self.tokens(c, batch);
        for blk in &self.blocks {
            let a = blk
                .attn
                .seq(c, blk.norm1.fwd(c, x), self.cfg.n_heads, self.cfg.history);
            x = g.add(x, a);
            let f = blk.ffn.fwd(c, blk.norm2.fwd(c, x), Act::Gelu);
            x = g.add(x, f);
        }
        Ok(self.output(c, x))
    }

    fn new_state(&self, num_envs: usize) -> EpisodeState {
        // KV caches are built on the first Cached-mode step.
        EpisodeState::new(num_envs, self.cfg.history, Box::new(Vec::<KvCache>::new()))
    }

    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
        run_step(self, &self.spec, state, obs)
    }
}

impl StepEnvs for SaPolicy {
    fn step_envs(
        &self,
        state: &mut EpisodeState,
        obs: &StepObs,
        reset: &[usize],
    ) -> Result<Tensor> {
        if state.mode() == StepMode::Exact {
            return state.window.recompute(&self.spec, |sb, _| {
                let g = Graph::inference();
                Ok((*g.value(self.forward_sequence(&g, sb)?)).clone())
            });
        }
        let num_envs = state.num_envs;
        let caches: &mut Vec<KvCache> = state.inner_mut();
        if caches.is_empty() {
            let keys = self.enc.n_tokens + self.spec.action_dim;
            let dh = self.cfg.head_dim();
            caches.extend(
                self.blocks.iter().map(|_| {
                    KvCache::new(num_envs, self.cfg.n_heads, keys, dh, dh, self.cfg.history)
                }),
            );
        }
        for &e in reset {
            caches.iter_mut().for_each(|c| c.reset_env(e));
        }
        let g = Graph::inference();
        let c = Ctx {
            g: &g,
            s: &self.store,
        };
        let mut x = self.tokens(c, &step_as_seq(obs));
        for (blk, cache) in self.blocks.iter().zip(caches.iter_mut()) {
            let a = blk
                .attn
                .step(c, blk.norm1.fwd(c, x), self.cfg.n_heads, cache);
            x = g.add(x, a);
            let f = blk.ffn.fwd(c, blk.norm2.fwd(c, x), Act::Gelu);
            x = g.add(x, f);
        }
        let y = g.value(self.output(c, x));
        let b = y.dim(0);
        Ok(y.reshaped(&[b, self.spec.action_dim]))
    }
}
