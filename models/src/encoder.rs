//! The shared observation encoder (docs/architecture.md §4): proprio MLP → 1 token,
//! exteroceptive MLP → `n_extero_tokens` tokens, per camera a stride-2 CNN → 4×4 = 16 tokens;
//! N state tokens per step.
//!
//! Token order per step: `[proprio, extero…, camera 0 (16)…, camera 1 (16)…]`, plus a learned
//! state-token embedding `encoder.state_emb` `[N,d]`, then RMSNorm `encoder.norm`. Temporal
//! masking: where `extero_present` is false every exteroceptive token (extero + camera) of
//! that step is replaced by the learned `encoder.mask_token` `[d]`.

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::nn::{rms_rows_inplace, Act, Builder, Ctx, Linear, Mlp, RmsNorm};
use crosta_autograd::{Graph, ParamId, ParamStore, Var};
use crosta_core::ops::step_linear::{Epilogue, PackedLinear};
use crosta_core::{EnvSpec, Tensor, TensorU8};

/// Grid side of every camera's final feature map (16 tokens per camera).
pub const CNN_GRID: usize = 4;

/// Number of stride-2 3×3 convs (padding 1, so side → ⌈side/2⌉) taking `h×w` to 4×4.
pub fn cnn_layers(h: usize, w: usize) -> Option<usize> {
    let steps = |mut s: usize| {
        let mut n = 0;
        while s > CNN_GRID {
            s = s.div_ceil(2);
            n += 1;
        }
        (s == CNN_GRID).then_some(n)
    };
    match (steps(h), steps(w)) {
        (Some(a), Some(b)) if a == b => Some(a),
        _ => None,
    }
}

/// One camera's CNN: `encoder.cameras.{i}.convs.{j}.{weight,bias}` and `.proj`.
pub(crate) struct CameraEncoder {
    convs: Vec<(ParamId, ParamId)>,
    proj: Linear,
}

impl CameraEncoder {
    /// `[B,T,16,d]` tokens of one camera's images `[B,T,H,W,3]`.
    fn tokens(&self, c: Ctx, img: &TensorU8) -> Var {
        let g = c.g;
        let (b, t, h, w) = (img.dim(0), img.dim(1), img.dim(2), img.dim(3));
        let x = img.to_f32(1.0 / 255.0).reshape(&[b * t, h, w, 3]);
        let mut x = g.permute(g.constant(x), &[0, 3, 1, 2]);
        for &(cw, cb) in &self.convs {
            x = g.gelu(g.conv2d(x, c.p(cw), Some(c.p(cb)), (2, 2), (1, 1)));
        }
        let ch = g.shape(x)[1];
        let x = g.permute(x, &[0, 2, 3, 1]);
        let x = g.reshape(x, &[b, t, CNN_GRID * CNN_GRID, ch]);
        self.proj.fwd(c, x)
    }
}

/// Step-mode snapshot of the encoder's MLP weights (packed) and token constants; cameras go
/// through the graph with the live parameters.
pub(crate) struct EncoderStep {
    proprio: (PackedLinear, PackedLinear),
    extero: Option<(PackedLinear, PackedLinear)>,
    state_emb: Vec<f32>,
    mask_token: Vec<f32>,
    norm: Vec<f32>,
    hid: Vec<f32>,
}

/// The shared encoder.
pub(crate) struct Encoder {
    proprio: Mlp,
    extero: Option<Mlp>,
    cameras: Vec<CameraEncoder>,
    norm: RmsNorm,
    state_emb: ParamId,
    mask_token: ParamId,
    n_ext: usize,
    /// State tokens per step N.
    pub n_tokens: usize,
    d: usize,
}

impl Encoder {
    /// Registers the encoder's parameters for `spec` (errors name a camera that cannot be
    /// reduced to a 4×4 grid).
    pub fn new(b: &mut Builder, cfg: &ModelConfig, spec: &EnvSpec) -> Result<Encoder> {
        let d = cfg.d_model;
        let proprio = b.mlp("encoder.proprio", spec.proprio_dim, d, d);
        let n_ext = if spec.extero_dim > 0 {
            cfg.n_extero_tokens
        } else {
            0
        };
        let extero =
            (spec.extero_dim > 0).then(|| b.mlp("encoder.extero", spec.extero_dim, d, n_ext * d));
        let mut cameras = Vec::new();
        for (i, cam) in spec.cameras.iter().enumerate() {
            let layers = cnn_layers(cam.height, cam.width).ok_or_else(|| ModelError::Config {
                context: format!("env spec camera '{}'", cam.name),
                field: "cameras".into(),
                detail: format!(
                    "image {}×{} cannot be reduced to a 4×4 grid by stride-2 convs (sides must halve to 4 in the same number of steps, e.g. 64×64)",
                    cam.height, cam.width
                ),
            })?;
            let c = cfg.cnn_channels;
            let mut convs = Vec::new();
            for j in 0..layers {
                let cin = if j == 0 { 3 } else { c };
                let (w, bias) = crosta_core::rng::conv_init(&mut b.rng, c, cin, 9);
                let w = b.store.add(
                    format!("encoder.cameras.{i}.convs.{j}.weight"),
                    w.reshape(&[c, cin, 3, 3]),
                );
                let bias = b
                    .store
                    .add(format!("encoder.cameras.{i}.convs.{j}.bias"), bias);
                convs.push((w, bias));
            }
            let cin = if layers == 0 { 3 } else { c };
            let proj = b.linear(&format!("encoder.cameras.{i}.proj"), cin, d, true);
            cameras.push(CameraEncoder { convs, proj });
        }
        let n_tokens = 1 + n_ext + CNN_GRID * CNN_GRID * cameras.len();
        let state_emb = b.embedding("encoder.state_emb", &[n_tokens, d]);
        let mask_token = b.embedding("encoder.mask_token", &[d]);
        let norm = b.rms("encoder.norm", d);
        Ok(Encoder {
            proprio,
            extero,
            cameras,
            norm,
            state_emb,
            mask_token,
            n_ext,
            n_tokens,
            d,
        })
    }

    /// State tokens `[B,T,N,d]` from proprio `[B,T,P]`, extero `[B,T,E]`, rgb per camera
    /// `[B,T,H,W,3]` and `present` `[B·T]` (shapes validated by the caller).
    pub fn forward(
        &self,
        c: Ctx,
        proprio: &Tensor,
        extero: Option<&Tensor>,
        rgb: &[TensorU8],
        present: &[bool],
    ) -> Var {
        let g = c.g;
        let (b, t) = (proprio.dim(0), proprio.dim(1));
        let d = self.d;
        let p = self.proprio.fwd(c, g.constant(proprio.clone()), Act::Gelu);
        let p = g.reshape(p, &[b, t, 1, d]);
        let mut ext = Vec::new();
        if let (Some(mlp), Some(e)) = (&self.extero, extero) {
            let x = mlp.fwd(c, g.constant(e.clone()), Act::Gelu);
            ext.push(g.reshape(x, &[b, t, self.n_ext, d]));
        }
        for (cam, img) in self.cameras.iter().zip(rgb) {
            ext.push(cam.tokens(c, img));
        }
        let mut parts = vec![p];
        if !ext.is_empty() {
            let e = if ext.len() == 1 {
                ext[0]
            } else {
                g.cat(&ext, 2)
            };
            if present.iter().any(|&x| !x) {
                // Temporal masking: tok·m + mask_token·(1 − m), m ∈ {0,1} per step (exact).
                let m = Tensor::from_fn(&[b, t, 1, 1], |i| present[i] as u8 as f32);
                let inv = Tensor::from_fn(&[b, t, 1, 1], |i| (!present[i]) as u8 as f32);
                let kept = g.mul(e, g.constant(m));
                let fill = g.mul(g.constant(inv), c.p(self.mask_token));
                parts.push(g.add(kept, fill));
            } else {
                parts.push(e);
            }
        }
        let z = if parts.len() == 1 {
            parts[0]
        } else {
            g.cat(&parts, 2)
        };
        let z = g.add(z, c.p(self.state_emb));
        self.norm.fwd(c, z)
    }
}

impl Encoder {
    /// Packs the step-mode snapshot (weights as of now; MLP weights in `fmt`).
    pub fn step_weights(
        &self,
        s: &ParamStore,
        fmt: crosta_core::ops::step_linear::WeightFormat,
    ) -> EncoderStep {
        let pk = |l: &Linear| l.packed(s).into_format(fmt);
        let pair = |m: &Mlp| (pk(&m.l0), pk(&m.l2));
        EncoderStep {
            proprio: pair(&self.proprio),
            extero: self.extero.as_ref().map(pair),
            state_emb: s.value(self.state_emb).data().to_vec(),
            mask_token: s.value(self.mask_token).data().to_vec(),
            norm: s.value(self.norm.w).data().to_vec(),
            hid: Vec::new(),
        }
    }

    /// Step mode: the normalized state tokens of one step, `z` `[B·N·d]` (overwritten), from
    /// proprio `[B,P]`, extero `[B,E]`, images `[B,H,W,3]` per camera and `present` `[B]`
    /// (shapes validated by the caller); equals [`Encoder::forward`] with T = 1.
    #[allow(clippy::too_many_arguments)]
    pub fn step_tokens(
        &self,
        w: &mut EncoderStep,
        store: &ParamStore,
        proprio: &Tensor,
        extero: Option<&Tensor>,
        rgb: &[TensorU8],
        present: &[bool],
        z: &mut [f32],
    ) {
        let (b, d, n) = (proprio.dim(0), self.d, self.n_tokens);
        assert_eq!(z.len(), b * n * d, "Encoder::step_tokens: z length");
        let ld = n * d;
        // Each MLP's second layer writes its tokens straight into their slots of z.
        let mlp =
            |hid: &mut Vec<f32>, m: &(PackedLinear, PackedLinear), x: &[f32], z: &mut [f32]| {
                hid.resize(b * m.0.out_features(), 0.0);
                m.0.forward_into(x, b, hid, m.0.out_features(), Epilogue::Gelu, false);
                m.1.forward_into(hid, b, z, ld, Epilogue::None, false);
            };
        mlp(&mut w.hid, &w.proprio, proprio.data(), z);
        let mut tok = 1;
        if let (Some(m), Some(e)) = (&w.extero, extero) {
            mlp(&mut w.hid, m, e.data(), &mut z[d..]);
            tok += self.n_ext;
        }
        if !self.cameras.is_empty() {
            let g = Graph::inference();
            let c = Ctx { g: &g, s: store };
            for (cam, img) in self.cameras.iter().zip(rgb) {
                let mut sh = img.shape().to_vec();
                sh.insert(1, 1);
                let v = g.value(cam.tokens(c, &img.reshaped(&sh)));
                let per = CNN_GRID * CNN_GRID * d;
                for bi in 0..b {
                    z[bi * ld + tok * d..bi * ld + tok * d + per]
                        .copy_from_slice(&v.data()[bi * per..(bi + 1) * per]);
                }
                tok += CNN_GRID * CNN_GRID;
            }
        }
        if tok > 1 {
            for (bi, _) in present.iter().enumerate().filter(|(_, &p)| !p) {
                for t in 1..tok {
                    z[bi * ld + t * d..bi * ld + (t + 1) * d].copy_from_slice(&w.mask_token);
                }
            }
        }
        for zb in z.chunks_exact_mut(ld) {
            for (v, &e) in zb.iter_mut().zip(&w.state_emb) {
                *v += e;
            }
            rms_rows_inplace(zb, &w.norm);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::cnn_layers;

    #[test]
    fn cnn_layer_counts() {
        assert_eq!(cnn_layers(64, 64), Some(4));
        assert_eq!(cnn_layers(4, 4), Some(0));
        assert_eq!(cnn_layers(60, 60), Some(4)); // 60→30→15→8→4
        assert_eq!(cnn_layers(64, 32), None);
        assert_eq!(cnn_layers(3, 3), None);
    }
}
