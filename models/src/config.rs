//! Model configuration: the architecture and its sizes, the `paper` and `small` presets, TOML
//! overrides and validation (every error names the source and the field).

use crate::error::{ModelError, Result};
use crosta_core::attention::History;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which policy architecture (docs/architecture.md §4): STA Transformer or one of five baselines.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Arch {
    /// STA Transformer (paper eq. 2).
    Sta,
    /// Transformer with standard windowed cross-attention (paper eq. 1).
    Xattn,
    /// STA Transformer that sees only the current step (k = 0).
    Nohist,
    /// Self-attention-only Transformer over state and input tokens together.
    Sa,
    /// Causal dilated temporal convolution network.
    Tcn,
    /// Multi-layer LSTM.
    Lstm,
}

impl Arch {
    /// All architectures, in report order.
    pub const ALL: [Arch; 6] = [
        Arch::Sta,
        Arch::Xattn,
        Arch::Nohist,
        Arch::Sa,
        Arch::Tcn,
        Arch::Lstm,
    ];

    /// The lowercase name (`sta`, `xattn`, …).
    pub fn name(self) -> &'static str {
        match self {
            Arch::Sta => "sta",
            Arch::Xattn => "xattn",
            Arch::Nohist => "nohist",
            Arch::Sa => "sa",
            Arch::Tcn => "tcn",
            Arch::Lstm => "lstm",
        }
    }

    /// Parses a lowercase name; the error lists the valid ones.
    pub fn parse(s: &str) -> Result<Arch> {
        Arch::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| ModelError::Config {
                context: "arch".into(),
                field: "arch".into(),
                detail: format!(
                    "unknown architecture '{s}', expected one of sta, xattn, nohist, sa, tcn, lstm"
                ),
            })
    }

    /// True for the Transformer decoders with a cross-attention (sta, xattn, nohist).
    pub fn is_decoder(self) -> bool {
        matches!(self, Arch::Sta | Arch::Xattn | Arch::Nohist)
    }
}

/// Sizes and options of a policy. Serialized as JSON into checkpoints.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// The architecture.
    pub arch: Arch,
    /// Token width d (decoder and encoder).
    pub d_model: usize,
    /// Transformer blocks.
    pub n_layers: usize,
    /// Attention heads (d_model must be divisible by it).
    pub n_heads: usize,
    /// History length k: the window is W(t) = max(0, t−k)..t (forced to 0 for `nohist`).
    pub history: usize,
    /// FFN hidden width as a multiple of d_model.
    pub ffn_mult: usize,
    /// Tokens produced from the exteroceptive vector (state-observation mode).
    pub n_extero_tokens: usize,
    /// Channels of every conv layer of the camera CNN.
    pub cnn_channels: usize,
    /// Hidden width of the TCN / LSTM baselines.
    pub rnn_hidden: usize,
    /// Kernel size of the TCN's causal convolutions (dilations 1, 2, 4, …).
    pub tcn_kernel: usize,
    /// Layers of the TCN / LSTM baselines.
    pub temporal_layers: usize,
    /// STA lag clamp R (docs/sta.md §6): lags ≥ R share the embedding E_R, so the lag
    /// embeddings have min(R, k)+1 rows and a step costs O(R) whatever k is. Absent: every lag
    /// 0..=k has its own embedding (the paper's formula). `sta` only; 1 ≤ R ≤ k.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lag_clamp: Option<usize>,
}

/// The same fields, all optional: a TOML override file (plus `preset`, the base to start from).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfigOverride {
    preset: Option<String>,
    d_model: Option<usize>,
    n_layers: Option<usize>,
    n_heads: Option<usize>,
    history: Option<usize>,
    ffn_mult: Option<usize>,
    n_extero_tokens: Option<usize>,
    cnn_channels: Option<usize>,
    rnn_hidden: Option<usize>,
    tcn_kernel: Option<usize>,
    temporal_layers: Option<usize>,
    lag_clamp: Option<usize>,
}

impl ModelConfig {
    /// The paper configuration: d 512, 4 layers, 8 heads, k 15, hidden 512.
    pub fn paper(arch: Arch) -> ModelConfig {
        ModelConfig {
            arch,
            d_model: 512,
            n_layers: 4,
            n_heads: 8,
            history: 15,
            ffn_mult: 4,
            n_extero_tokens: 15,
            cnn_channels: 64,
            rnn_hidden: 512,
            tcn_kernel: 2,
            temporal_layers: 4,
            lag_clamp: None,
        }
        .normalized()
    }

    /// The CI configuration: d 128, 2 layers, 4 heads, k 15, hidden 128, 3 exteroceptive tokens
    /// (N = 4 state tokens per step in state mode: the per-step cost of K/V/S projections and of
    /// cross-attention scales with N; 3 tokens fit as well as 15 on the planar tasks).
    pub fn small(arch: Arch) -> ModelConfig {
        ModelConfig {
            d_model: 128,
            n_layers: 2,
            n_heads: 4,
            n_extero_tokens: 3,
            cnn_channels: 32,
            rnn_hidden: 128,
            ..ModelConfig::paper(arch)
        }
        .normalized()
    }

    /// A named preset (`paper` or `small`).
    pub fn preset(name: &str, arch: Arch) -> Result<ModelConfig> {
        match name {
            "paper" => Ok(ModelConfig::paper(arch)),
            "small" => Ok(ModelConfig::small(arch)),
            _ => Err(ModelError::Config {
                context: name.into(),
                field: "preset".into(),
                detail: format!("unknown preset '{name}', expected 'paper' or 'small'"),
            }),
        }
    }

    /// A preset name, or the path of a TOML file whose fields override a preset (key
    /// `preset`, default `paper`); the result is validated.
    pub fn from_preset_or_file(name_or_path: &str, arch: Arch) -> Result<ModelConfig> {
        if matches!(name_or_path, "paper" | "small") {
            let c = ModelConfig::preset(name_or_path, arch)?;
            c.validate(name_or_path)?;
            return Ok(c);
        }
        let path = Path::new(name_or_path);
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Config {
            context: name_or_path.into(),
            field: "preset".into(),
            detail: format!("not a preset name (paper, small) and not a readable file: {e}"),
        })?;
        ModelConfig::from_toml_str(&text, name_or_path, arch)
    }

    /// Parses TOML overrides (`context` names the source in errors) onto a preset.
    pub fn from_toml_str(text: &str, context: &str, arch: Arch) -> Result<ModelConfig> {
        let o: ConfigOverride = toml::from_str(text).map_err(|e| ModelError::Config {
            context: context.into(),
            field: "toml".into(),
            detail: e.to_string().trim().replace('\n', " "),
        })?;
        let mut c =
            ModelConfig::preset(o.preset.as_deref().unwrap_or("paper"), arch).map_err(|_| {
                ModelError::Config {
                    context: context.into(),
                    field: "preset".into(),
                    detail: format!(
                        "unknown preset '{}', expected 'paper' or 'small'",
                        o.preset.clone().unwrap_or_default()
                    ),
                }
            })?;
        let set = |dst: &mut usize, v: Option<usize>| {
            if let Some(v) = v {
                *dst = v;
            }
        };
        set(&mut c.d_model, o.d_model);
        set(&mut c.n_layers, o.n_layers);
        set(&mut c.n_heads, o.n_heads);
        set(&mut c.history, o.history);
        set(&mut c.ffn_mult, o.ffn_mult);
        set(&mut c.n_extero_tokens, o.n_extero_tokens);
        set(&mut c.cnn_channels, o.cnn_channels);
        set(&mut c.rnn_hidden, o.rnn_hidden);
        set(&mut c.tcn_kernel, o.tcn_kernel);
        set(&mut c.temporal_layers, o.temporal_layers);
        if o.lag_clamp.is_some() {
            c.lag_clamp = o.lag_clamp;
        }
        if arch == Arch::Nohist && c.history != 0 && o.history.is_some() {
            return Err(ModelError::Config {
                context: context.into(),
                field: "history".into(),
                detail: format!("nohist requires history 0, found {}", c.history),
            });
        }
        let c = c.normalized();
        c.validate(context)?;
        Ok(c)
    }

    /// Applies forced settings (`nohist` ⇒ history 0).
    pub fn normalized(mut self) -> ModelConfig {
        if self.arch == Arch::Nohist {
            self.history = 0;
        }
        self
    }

    /// Checks the sizes; `context` names the source in the error.
    pub fn validate(&self, context: &str) -> Result<()> {
        let err = |field: &str, detail: String| {
            Err(ModelError::Config {
                context: context.into(),
                field: field.into(),
                detail,
            })
        };
        let positive = [
            ("d_model", self.d_model),
            ("n_layers", self.n_layers),
            ("n_heads", self.n_heads),
            ("ffn_mult", self.ffn_mult),
            ("n_extero_tokens", self.n_extero_tokens),
            ("cnn_channels", self.cnn_channels),
            ("rnn_hidden", self.rnn_hidden),
            ("temporal_layers", self.temporal_layers),
        ];
        for (f, v) in positive {
            if v == 0 {
                return err(f, "must be ≥ 1, found 0".into());
            }
        }
        if let Err((f, detail)) = crate::limits::check_model_config(self) {
            return err(&f, detail);
        }
        if !self.d_model.is_multiple_of(self.n_heads) {
            return err(
                "n_heads",
                format!(
                    "d_model {} must be divisible by n_heads {}",
                    self.d_model, self.n_heads
                ),
            );
        }
        if self.tcn_kernel < 2 {
            return err(
                "tcn_kernel",
                format!("must be ≥ 2, found {}", self.tcn_kernel),
            );
        }
        if self.arch == Arch::Nohist && self.history != 0 {
            return err(
                "history",
                format!("nohist requires 0, found {}", self.history),
            );
        }
        if let Some(r) = self.lag_clamp {
            if self.arch != Arch::Sta {
                return err(
                    "lag_clamp",
                    format!(
                        "applies to arch sta only (found arch {}); remove it",
                        self.arch.name()
                    ),
                );
            }
            if r == 0 || r > self.history {
                return err(
                    "lag_clamp",
                    format!("must lie in 1..=history ({}), found {r}", self.history),
                );
            }
        }
        Ok(())
    }

    /// The policy's history: window length k and lag plan (exact, or clamped at
    /// `lag_clamp`), the one value sequence mode and step mode both read.
    pub fn history_plan(&self) -> History {
        History::new(self.history, self.lag_clamp)
    }

    /// Head width d / H.
    pub fn head_dim(&self) -> usize {
        self.d_model / self.n_heads
    }

    /// The config as JSON (checkpoint metadata).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("ModelConfig serializes")
    }

    /// Parses and validates the JSON written by [`ModelConfig::to_json`].
    pub fn from_json(s: &str, context: &str) -> Result<ModelConfig> {
        let c: ModelConfig = crate::json_object::parse(s).map_err(|detail| ModelError::Config {
            context: context.into(),
            field: "config".into(),
            detail,
        })?;
        c.validate(context)?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_and_nohist() {
        let p = ModelConfig::paper(Arch::Sta);
        assert_eq!(
            (p.d_model, p.n_layers, p.n_heads, p.history),
            (512, 4, 8, 15)
        );
        let s = ModelConfig::small(Arch::Lstm);
        assert_eq!(
            (s.d_model, s.n_layers, s.n_heads, s.rnn_hidden),
            (128, 2, 4, 128)
        );
        assert_eq!(ModelConfig::paper(Arch::Nohist).history, 0);
        assert!(ModelConfig::preset("huge", Arch::Sta).is_err());
    }

    #[test]
    fn toml_overrides_and_errors() {
        let c =
            ModelConfig::from_toml_str("preset = \"small\"\nd_model = 64\n", "t.toml", Arch::Sta)
                .unwrap();
        assert_eq!((c.d_model, c.n_layers), (64, 2));
        let e = ModelConfig::from_toml_str("d_model = 100\nn_heads = 8\n", "t.toml", Arch::Sta)
            .unwrap_err()
            .to_string();
        assert!(e.contains("t.toml") && e.contains("n_heads"), "{e}");
        let e = ModelConfig::from_toml_str("dmodel = 1\n", "t.toml", Arch::Sta)
            .unwrap_err()
            .to_string();
        assert!(e.contains("dmodel"), "{e}");
        assert!(ModelConfig::from_toml_str("history = 3\n", "t", Arch::Nohist).is_err());
        let e = ModelConfig::from_preset_or_file("/nonexistent.toml", Arch::Sta).unwrap_err();
        assert!(e.to_string().contains("/nonexistent.toml"));
    }

    #[test]
    fn toml_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.toml");
        std::fs::write(&path, "preset = \"small\"\nhistory = 7\nrnn_hidden = 64\n").unwrap();
        let c = ModelConfig::from_preset_or_file(path.to_str().unwrap(), Arch::Lstm).unwrap();
        assert_eq!((c.d_model, c.history, c.rnn_hidden), (128, 7, 64));
        let c = ModelConfig::from_preset_or_file(path.to_str().unwrap(), Arch::Nohist);
        assert!(c.unwrap_err().to_string().contains("history"));
        assert_eq!(
            ModelConfig::from_preset_or_file("small", Arch::Sa).unwrap(),
            ModelConfig::small(Arch::Sa)
        );
    }

    #[test]
    fn lag_clamp_field_is_validated_and_optional_in_json() {
        let c = ModelConfig::from_toml_str(
            "preset = \"small\"\nhistory = 63\nlag_clamp = 16\n",
            "t.toml",
            Arch::Sta,
        )
        .unwrap();
        assert_eq!(c.history_plan(), History::clamped(63, 16));
        assert_eq!(ModelConfig::from_json(&c.to_json(), "x").unwrap(), c);
        // Absent means exact, and is not written (older checkpoints read the same).
        let plain = ModelConfig::small(Arch::Sta);
        assert!(!plain.to_json().contains("lag_clamp"));
        assert_eq!(plain.history_plan(), History::exact(15));
        for (text, arch) in [
            ("history = 8\nlag_clamp = 9\n", Arch::Sta),
            ("lag_clamp = 0\n", Arch::Sta),
            ("lag_clamp = 4\n", Arch::Xattn),
        ] {
            let e = ModelConfig::from_toml_str(text, "t.toml", arch)
                .unwrap_err()
                .to_string();
            assert!(e.contains("lag_clamp") && e.contains("t.toml"), "{e}");
        }
    }

    #[test]
    fn json_roundtrip_and_unknown_arch() {
        let c = ModelConfig::small(Arch::Xattn);
        assert_eq!(ModelConfig::from_json(&c.to_json(), "x").unwrap(), c);
        let bad = c.to_json().replace("\"xattn\"", "\"gpt\"");
        let e = ModelConfig::from_json(&bad, "ckpt")
            .unwrap_err()
            .to_string();
        assert!(e.contains("gpt"), "{e}");
    }
}
