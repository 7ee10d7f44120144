//! The `tcn` and `lstm` baselines: a per-step feature (flattened state tokens ++ a proprio
//! projection → Linear → hidden), a temporal core over W(t), and a final ReLU FFN → A.
//!
//! `tcn`: `temporal_layers` causal dilated conv1d layers (kernel `tcn_kernel`, dilations 1, 2,
//! 4, …), each x += ReLU(LayerNorm(conv(x))). `lstm`: a PyTorch-style multi-layer LSTM
//! (`lstm.weight_ih_l0`, gates i, f, g, o), then LayerNorm + ReLU. Both run the core on each
//! window W(t) separately (one pass when T ≤ k+1), so the action at t depends on W(t) only;
//! `step` keeps the last ≤ k+1 features per env and recomputes the core over them.

use crate::config::{Arch, ModelConfig};
use crate::encoder::Encoder;
use crate::episode::EpisodeState;
use crate::error::Result;
use crate::input_check::{check_seq, step_as_seq};
use crate::nn::{Act, Builder, Ctx, LayerNorm, Linear, Mlp};
use crate::observation::{SeqBatch, StepObs};
use crate::policy::{run_step, Policy, StepEnvs};
use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::rng::{uniform_tensor, Rng};
use crosta_core::{EnvSpec, Tensor};
use std::collections::{BTreeMap, VecDeque};

struct TcnLayer {
    w: ParamId,
    b: ParamId,
    dilation: usize,
    norm: LayerNorm,
}

struct LstmLayer {
    w_ih: ParamId,
    w_hh: ParamId,
    b_ih: ParamId,
    b_hh: ParamId,
}

enum Core {
    Tcn(Vec<TcnLayer>),
    Lstm(Vec<LstmLayer>, LayerNorm),
}

/// `tcn` and `lstm` policies.
pub(crate) struct TemporalPolicy {
    cfg: ModelConfig,
    spec: EnvSpec,
    store: ParamStore,
    enc: Encoder,
    feat_proprio: Linear,
    feat_proj: Linear,
    core: Core,
    head: Mlp,
}

impl TemporalPolicy {
    /// Builds the model for `cfg.arch` ∈ {tcn, lstm}.
    pub fn new(cfg: ModelConfig, spec: EnvSpec, seed: u64) -> Result<TemporalPolicy> {
        let mut store = ParamStore::new();
        let mut b = Builder {
            store: &mut store,
            rng: Rng::new(seed),
        };
        let (d, h) = (cfg.d_model, cfg.rnn_hidden);
        let enc = Encoder::new(&mut b, &cfg, &spec)?;
        let n = enc.n_tokens;
        let feat_proprio = b.linear("feat.proprio", spec.proprio_dim, d, true);
        let feat_proj = b.linear("feat.proj", (n + 1) * d, h, true);
        let core = if cfg.arch == Arch::Tcn {
            let k = cfg.tcn_kernel;
            Core::Tcn(
                (0..cfg.temporal_layers)
                    .map(|l| {
                        let (w, bias) = crosta_core::rng::conv_init(&mut b.rng, h, h, k);
                        TcnLayer {
                            w: b.store
                                .add(format!("tcn.{l}.conv.weight"), w.reshape(&[h, h, k])),
                            b: b.store.add(format!("tcn.{l}.conv.bias"), bias),
                            dilation: 1 << l,
                            norm: b.layer_norm(&format!("tcn.{l}.norm"), h),
                        }
                    })
                    .collect(),
            )
        } else {
            // PyTorch nn.LSTM init: every tensor U(−1/√h, 1/√h).
            let bound = 1.0 / (h as f32).sqrt();
            let u = |name: String, shape: &[usize], b: &mut Builder| {
                let t = uniform_tensor(&mut b.rng, shape, -bound, bound);
                b.store.add(name, t)
            };
            let layers = (0..cfg.temporal_layers)
                .map(|l| LstmLayer {
                    w_ih: u(format!("lstm.weight_ih_l{l}"), &[4 * h, h], &mut b),
                    w_hh: u(format!("lstm.weight_hh_l{l}"), &[4 * h, h], &mut b),
                    b_ih: u(format!("lstm.bias_ih_l{l}"), &[4 * h], &mut b),
                    b_hh: u(format!("lstm.bias_hh_l{l}"), &[4 * h], &mut b),
                })
                .collect();
            Core::Lstm(layers, b.layer_norm("norm", h))
        };
        let head = b.mlp("head", h, h, spec.action_dim);
        Ok(TemporalPolicy {
            cfg,
            spec,
            store,
            enc,
            feat_proprio,
            feat_proj,
            core,
            head,
        })
    }

    /// Per-step features `[B,T,hidden]`.
    fn features(&self, c: Ctx, sb: &SeqBatch) -> Var {
        let g = c.g;
        let (b, t) = (sb.proprio.dim(0), sb.proprio.dim(1));
        let z = self.enc.forward(
            c,
            &sb.proprio,
            sb.extero.as_ref(),
            &sb.rgb,
            &sb.extero_present,
        );
        let z = g.reshape(z, &[b, t, self.enc.n_tokens * self.cfg.d_model]);
        let p = self.feat_proprio.fwd(c, g.constant(sb.proprio.clone()));
        self.feat_proj.fwd(c, g.cat(&[z, p], 2))
    }

    /// The temporal core over whole sequences `[Bw,L,h]` → `[Bw,L,h]` (from a zero state).
    fn core(&self, c: Ctx, x: Var) -> Var {
        let g = c.g;
        match &self.core {
            Core::Tcn(layers) => {
                let mut x = x;
                for l in layers {
                    let xc = g.permute(x, &[0, 2, 1]);
                    let y = g.conv1d_causal(xc, c.p(l.w), Some(c.p(l.b)), l.dilation);
                    let y = g.relu(l.norm.fwd(c, g.permute(y, &[0, 2, 1])));
                    x = g.add(x, y);
                }
                x
            }
            Core::Lstm(layers, norm) => {
                let s = g.shape(x);
                let (bw, len, h) = (s[0], s[1], self.cfg.rnn_hidden);
                let mut inp = x;
                for l in layers {
                    let xi = g.linear(inp, c.p(l.w_ih), Some(c.p(l.b_ih)));
                    let mut hp = g.constant(Tensor::zeros(&[bw, h]));
                    let mut cp = g.constant(Tensor::zeros(&[bw, h]));
                    let mut outs = Vec::with_capacity(len);
                    for t in 0..len {
                        let rec = g.linear(hp, c.p(l.w_hh), Some(c.p(l.b_hh)));
                        let gates = g.add(g.select(xi, 1, t), rec);
                        let (hn, cn) = g.lstm_cell(gates, cp);
                        outs.push(hn);
                        hp = hn;
                        cp = cn;
                    }
                    inp = g.stack(&outs, 1);
                }
                g.relu(norm.fwd(c, inp))
            }
        }
    }

    /// The core applied per window W(t): `[B,T,h]` → `[B,T,h]`.
    fn windowed(&self, c: Ctx, f: Var) -> Var {
        let g = c.g;
        let s = g.shape(f);
        let (b, t, h) = (s[0], s[1], s[2]);
        let l = self.cfg.history + 1;
        let l0 = t.min(l);
        let first = self.core(c, if l0 == t { f } else { g.slice(f, 1, 0..l0) });
        if t == l0 {
            return first;
        }
        // Windows ending at t ≥ k+1, batched: [B·(T−l0), k+1, h], keep the last position.
        let rows = g.reshape(f, &[b * t, h]);
        let mut idx = Vec::with_capacity(b * (t - l0) * l);
        for bb in 0..b {
            for end in l0..t {
                idx.extend((end + 1 - l..=end).map(|tau| bb * t + tau));
            }
        }
        let win = g.reshape(g.index_rows(rows, &idx), &[b * (t - l0), l, h]);
        let out = self.core(c, win);
        let last = g.reshape(g.slice(out, 1, l - 1..l), &[b, t - l0, h]);
        g.cat(&[first, last], 1)
    }
}

/// Step state: the last ≤ k+1 features of each env.
struct TemporalState {
    feats: Vec<VecDeque<Vec<f32>>>,
}

impl Policy for TemporalPolicy {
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
        let f = self.features(c, batch);
        let y = self.windowed(c, f);
        let head_act = Act::Relu;
        Ok(self.head.fwd(c, y, head_act))
    }

    fn new_state(&self, num_envs: usize) -> EpisodeState {
        let st = TemporalState {
            feats: vec![VecDeque::new(); num_envs],
        };
        EpisodeState::new(num_envs, self.cfg.history, Box::new(st)).with_own_window()
    }

    fn step(&self, state: &mut EpisodeState, obs: &StepObs) -> Result<Tensor> {
        run_step(self, &self.spec, state, obs)
    }
}

impl StepEnvs for TemporalPolicy {
    fn step_envs(
        &self,
        state: &mut EpisodeState,
        obs: &StepObs,
        reset: &[usize],
    ) -> Result<Tensor> {
        // The last ≤ K+1 features per env (K = the state's history, k unless shortened).
        let cap = state.history() + 1;
        let st: &mut TemporalState = state.inner_mut();
        for &e in reset {
            st.feats[e].clear();
        }
        let g = Graph::inference();
        let c = Ctx {
            g: &g,
            s: &self.store,
        };
        let f = g.value(self.features(c, &step_as_seq(obs)));
        let (b, h, a) = (f.dim(0), f.dim(2), self.spec.action_dim);
        for (e, q) in st.feats.iter_mut().enumerate() {
            q.push_back(f.data()[e * h..(e + 1) * h].to_vec());
            if q.len() > cap {
                q.pop_front();
            }
        }
        // Recompute the core over each env's window; envs with equal window length batched.
        let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
        for (e, q) in st.feats.iter().enumerate() {
            groups.entry(q.len()).or_default().push(e);
        }
        let mut out = vec![0.0f32; b * a];
        for (len, envs) in groups {
            let mut data = Vec::with_capacity(envs.len() * len * h);
            for &e in &envs {
                st.feats[e].iter().for_each(|r| data.extend_from_slice(r));
            }
            let x = g.constant(Tensor::from_vec(data, &[envs.len(), len, h]));
            let y = self.core(c, x);
            let y = g.slice(y, 1, len - 1..len);
            let y = g.value(self.head.fwd(c, y, Act::Relu));
            for (i, &e) in envs.iter().enumerate() {
                out[e * a..(e + 1) * a].copy_from_slice(&y.data()[i * a..(i + 1) * a]);
            }
        }
        Ok(Tensor::from_vec(out, &[b, a]))
    }
}
