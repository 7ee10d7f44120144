//! The Cached step engine of the decoder policies: a packed snapshot of the weights
//! (`FastNet`, q/k/v and cross k/v/s each fused into one product), the per-layer caches
//! (`KvCache`, `StaCache` or `XattnCache`) and preallocated buffers, so a step runs off the
//! graph; plus the Exact step (the sequence forward over each env's window). Same math as
//! `DecoderPolicy::forward_inner` (tests: step == sequence ≤ 1e-4).

use super::DecoderPolicy;
use crate::encoder::EncoderStep;
use crate::episode::{EpisodeState, StepMode};
use crate::error::Result;
use crate::nn::{heads_from_tokens, rms_rows, tokens_from_heads, Ctx, Linear};
use crate::observation::StepObs;
use crate::policy::{AttentionMaps, StepEnvs};
use crate::windowed_cross_attn::XattnCache;
use crosta_autograd::{Graph, ParamId};
use crosta_core::attention::{KvCache, StaCache, StaStepConfig, StaStrategy};
use crosta_core::ops::step_linear::{Epilogue, PackedLinear, WeightFormat};
use crosta_core::Tensor;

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
pub(super) struct DecState {
    built: bool,
    net: Option<FastNet>,
    kv: Vec<KvCache>,
    sta: Vec<StaCache>,
    xc: Vec<XattnCache>,
    /// Per layer: lag embeddings split over heads `[H,k+1,N,ds]` (STA maps).
    e: Vec<Tensor>,
    /// Per layer ring of s projections `[B][k+1][H][N][ds]` (STA maps).
    ring_s: Vec<Vec<f32>>,
    /// Per env: the maps of its latest step, when recorded.
    pub(super) maps: Vec<Option<AttentionMaps>>,
}

impl DecState {
    /// No caches yet: they are built on the first Cached step.
    pub(super) fn empty(num_envs: usize) -> DecState {
        DecState {
            built: false,
            net: None,
            kv: Vec::new(),
            sta: Vec::new(),
            xc: Vec::new(),
            e: Vec::new(),
            ring_s: Vec::new(),
            maps: vec![None; num_envs],
        }
    }
}

impl StepEnvs for DecoderPolicy {
    fn step_envs(
        &self,
        state: &mut EpisodeState,
        obs: &StepObs,
        reset: &[usize],
    ) -> Result<Tensor> {
        if state.mode() == StepMode::Exact {
            return self.step_exact(state, reset);
        }
        let steps = state.steps.clone();
        let record = state.record_attention;
        let num_envs = state.num_envs;
        let fmt = state.weight_format();
        let st: &mut DecState = state.inner_mut();
        if !st.built {
            self.build_caches(st, num_envs, fmt);
        }
        for &e in reset {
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
        Ok(self.step_cached(st, obs, &steps, record))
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
                    history: self.cfg.history_plan(),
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
        Ok(y)
    }
}

#[cfg(test)]
mod tests {
    use crate::config::{Arch, ModelConfig};
    use crate::episode::{EpisodeState, StepMode};
    use crate::factory::build_policy;
    use crate::observation::StepObs;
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
