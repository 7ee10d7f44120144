//! The sizes crosta accepts from files and flags, stated in one place: every count that
//! comes from a checkpoint's metadata, a TOML `--config`, a `train.config`, a dataset
//! manifest or a command-line flag is checked against these limits *before* anything is
//! allocated from it, so hostile input gets a one-line error instead of an abort or an
//! unbounded allocation.
//!
//! The limits are generous (the paper's model is d 512, 4 layers, 23M parameters; these
//! allow a model ~6× its size and batches far beyond the paper's 16 × 16), but bounded so a
//! model, its AdamW state and a training batch stay within a few GB.

use crate::config::{Arch, ModelConfig};
use crate::encoder::{cnn_layers, CNN_GRID};
use crosta_core::EnvSpec;

/// Largest token width `d_model`.
pub const MAX_D_MODEL: usize = 4096;
/// Largest number of Transformer blocks.
pub const MAX_N_LAYERS: usize = 64;
/// Largest number of attention heads.
pub const MAX_N_HEADS: usize = 256;
/// Largest history length k.
pub const MAX_HISTORY: usize = 4096;
/// Largest FFN width multiple.
pub const MAX_FFN_MULT: usize = 16;
/// Largest number of exteroceptive tokens.
pub const MAX_EXTERO_TOKENS: usize = 256;
/// Largest CNN channel count.
pub const MAX_CNN_CHANNELS: usize = 1024;
/// Largest hidden width of the TCN / LSTM baselines.
pub const MAX_RNN_HIDDEN: usize = 8192;
/// Largest TCN kernel size.
pub const MAX_TCN_KERNEL: usize = 64;
/// Largest number of TCN / LSTM layers.
pub const MAX_TEMPORAL_LAYERS: usize = 16;
/// Most parameters a model may have (2²⁷ = 134M, 512 MiB of f32; ×4 with AdamW + grads).
pub const MAX_PARAMS: u128 = 1 << 27;

/// Largest proprioceptive / exteroceptive / action vector length of an env spec.
pub const MAX_OBS_DIM: usize = 4096;
/// Most cameras of an env spec.
pub const MAX_CAMERAS: usize = 8;
/// Largest camera image side in pixels.
pub const MAX_IMAGE_SIDE: usize = 1024;
/// Largest episode step limit.
pub const MAX_EPISODE_STEPS: usize = 10_000_000;

/// Largest training batch (windows per step).
pub const MAX_BATCH: usize = 65_536;
/// Largest training window length L.
pub const MAX_WINDOW_LEN: usize = 4096;
/// Most rows (batch × window length) of one training batch.
pub const MAX_BATCH_ROWS: usize = 1 << 20;
/// Most values of one assembled training batch (observations and targets, images as
/// bytes / 4): 2²⁸, 1 GiB.
pub const MAX_BATCH_VALUES: u128 = 1 << 28;
/// Most token activations of one training batch (rows × tokens × d_model × layers, a
/// rough proxy of the graph's size): 2³⁰.
pub const MAX_ACTIVATION_VALUES: u128 = 1 << 30;
/// Most optimizer steps of a run.
pub const MAX_STEPS: usize = 1_000_000_000;
/// Most data-parallel chunks / worker threads.
pub const MAX_THREADS: usize = 1024;
/// Most parallel environments of an evaluation.
pub const MAX_ENVS: usize = 4096;

/// Most episodes of a dataset (or of one collection / evaluation).
pub const MAX_EPISODES: usize = 10_000_000;
/// Most shards a dataset manifest may list.
pub const MAX_SHARDS: usize = 1 << 20;
/// Most steps a dataset manifest may claim.
pub const MAX_DATASET_STEPS: usize = 1 << 40;

/// `Err("<field> = <value> exceeds the limit <max> …")` when `value > max`: the detail of
/// an error the caller wraps with its source (file, flag).
pub fn check(field: &str, value: usize, max: usize) -> Result<(), String> {
    if value > max {
        Err(exceeds(field, value as u128, max as u128))
    } else {
        Ok(())
    }
}

fn exceeds(field: &str, value: u128, max: u128) -> String {
    format!("{field} = {value} exceeds the limit of {max} (crosta_models::limits)")
}

/// Checks every size of a model config against the limits (field, value and limit named).
pub fn check_model_config(c: &ModelConfig) -> Result<(), (String, String)> {
    let fields = [
        ("d_model", c.d_model, MAX_D_MODEL),
        ("n_layers", c.n_layers, MAX_N_LAYERS),
        ("n_heads", c.n_heads, MAX_N_HEADS),
        ("history", c.history, MAX_HISTORY),
        ("ffn_mult", c.ffn_mult, MAX_FFN_MULT),
        ("n_extero_tokens", c.n_extero_tokens, MAX_EXTERO_TOKENS),
        ("cnn_channels", c.cnn_channels, MAX_CNN_CHANNELS),
        ("rnn_hidden", c.rnn_hidden, MAX_RNN_HIDDEN),
        ("tcn_kernel", c.tcn_kernel, MAX_TCN_KERNEL),
        ("temporal_layers", c.temporal_layers, MAX_TEMPORAL_LAYERS),
    ];
    for (f, v, max) in fields {
        check(f, v, max).map_err(|d| (f.to_string(), d))?;
    }
    Ok(())
}

/// Checks the sizes of an env spec (dimensions, cameras, image sides, step limit).
pub fn check_spec(s: &EnvSpec) -> Result<(), (String, String)> {
    let mut fields = vec![
        ("proprio_dim".to_string(), s.proprio_dim, MAX_OBS_DIM),
        ("extero_dim".to_string(), s.extero_dim, MAX_OBS_DIM),
        ("action_dim".to_string(), s.action_dim, MAX_OBS_DIM),
        ("cameras".to_string(), s.cameras.len(), MAX_CAMERAS),
        (
            "max_episode_steps".to_string(),
            s.max_episode_steps,
            MAX_EPISODE_STEPS,
        ),
    ];
    for c in s.cameras.iter().take(MAX_CAMERAS + 1) {
        fields.push((
            format!("cameras.{}.height", c.name),
            c.height,
            MAX_IMAGE_SIDE,
        ));
        fields.push((format!("cameras.{}.width", c.name), c.width, MAX_IMAGE_SIDE));
    }
    for (f, v, max) in fields {
        check(&f, v, max).map_err(|d| (f.clone(), d))?;
    }
    Ok(())
}

/// Checks the parameter count of `cfg` for `spec` (see [`param_count`]) against
/// [`MAX_PARAMS`]; call after [`check_model_config`] and [`check_spec`].
pub fn check_param_count(cfg: &ModelConfig, spec: &EnvSpec) -> Result<u128, String> {
    let n = param_count(cfg, spec);
    if n > MAX_PARAMS {
        return Err(exceeds(
            &format!("parameter count of config {}", cfg.to_json()),
            n,
            MAX_PARAMS,
        ));
    }
    Ok(n)
}

/// Checks that a training batch of `batch` windows of `window_len` steps for `cfg` and
/// `spec` stays within [`MAX_BATCH_VALUES`] and [`MAX_ACTIVATION_VALUES`] (each factor is
/// bounded on its own; this bounds their product).
pub fn check_training_size(
    cfg: &ModelConfig,
    spec: &EnvSpec,
    batch: usize,
    window_len: usize,
) -> Result<(), String> {
    let u = |x: usize| x as u128;
    let rows = u(batch) * u(window_len);
    let pixels: u128 = spec
        .cameras
        .iter()
        .map(|c| u(c.height) * u(c.width) * 3 / 4)
        .sum();
    let per_row = u(spec.proprio_dim) + u(spec.extero_dim) + 2 * u(spec.action_dim) + pixels;
    let values = rows * per_row;
    if values > MAX_BATCH_VALUES {
        return Err(exceeds(
            &format!("batch {batch} × window_len {window_len} × {per_row} values per step"),
            values,
            MAX_BATCH_VALUES,
        ));
    }
    let tokens = 1
        + u(cfg.n_extero_tokens)
        + u(CNN_GRID * CNN_GRID) * u(spec.cameras.len())
        + u(spec.action_dim);
    let width = u(cfg.d_model.max(cfg.rnn_hidden));
    let depth = u(cfg.n_layers.max(cfg.temporal_layers));
    let acts = rows * tokens * width * depth;
    if acts > MAX_ACTIVATION_VALUES {
        return Err(exceeds(
            &format!(
                "batch {batch} × window_len {window_len} × {tokens} tokens × width {width} × {depth} layers"
            ),
            acts,
            MAX_ACTIVATION_VALUES,
        ));
    }
    Ok(())
}

/// The exact number of parameters `build_policy(cfg, spec, _)` creates, computed without
/// allocating anything (u128: no overflow for any usize inputs below the limits). A
/// checkpoint's tensors must hold exactly this many values before its model is built; a
/// test checks it against every built architecture.
pub fn param_count(cfg: &ModelConfig, spec: &EnvSpec) -> u128 {
    let u = |x: usize| x as u128;
    let linear = |i: u128, o: u128| i * o + o;
    let mlp = |i: u128, h: u128, o: u128| linear(i, h) + linear(h, o);
    let d = u(cfg.d_model);
    let (p, e, a) = (u(spec.proprio_dim), u(spec.extero_dim), u(spec.action_dim));
    // The shared encoder (encoder.rs).
    let n_ext = if e > 0 { u(cfg.n_extero_tokens) } else { 0 };
    let mut enc = mlp(p, d, d);
    if e > 0 {
        enc += mlp(e, d, n_ext * d);
    }
    let ch = u(cfg.cnn_channels);
    for cam in &spec.cameras {
        let layers = u(cnn_layers(cam.height, cam.width).unwrap_or(0));
        if layers > 0 {
            enc += (ch * 3 * 9 + ch) + (layers - 1) * (ch * ch * 9 + ch);
        }
        enc += linear(if layers == 0 { 3 } else { ch }, d);
    }
    let n_tokens = 1 + n_ext + u(CNN_GRID * CNN_GRID) * u(spec.cameras.len());
    enc += n_tokens * d + d + d;
    let layers = u(cfg.n_layers);
    let ffn = mlp(d, u(cfg.ffn_mult) * d, d);
    let self_attn = 4 * linear(d, d);
    match cfg.arch {
        Arch::Sta | Arch::Nohist | Arch::Xattn => {
            let cross_linears = if cfg.arch == Arch::Xattn { 4 } else { 5 };
            let lag = u(cfg.history_plan().lag_rows()) * n_tokens * d;
            let block = 3 * d + self_attn + cross_linears * linear(d, d) + lag + ffn;
            enc + linear(p, d) + a * d + layers * block + d + mlp(d, d, 1)
        }
        Arch::Sa => {
            let block = 2 * d + self_attn + ffn;
            enc + linear(p, d) + a * d + layers * block + d + mlp(d, d, 1)
        }
        Arch::Tcn | Arch::Lstm => {
            let h = u(cfg.rnn_hidden);
            let tl = u(cfg.temporal_layers);
            let core = if cfg.arch == Arch::Tcn {
                tl * (h * h * u(cfg.tcn_kernel) + h + 2 * h)
            } else {
                tl * (2 * 4 * h * h + 2 * 4 * h) + 2 * h
            };
            enc + linear(p, d) + linear((n_tokens + 1) * d, h) + core + mlp(h, h, a)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::build_policy;
    use crosta_core::CameraSpec;

    fn specs() -> Vec<EnvSpec> {
        let state = EnvSpec::paper_state("t");
        let mut no_extero = state.clone();
        no_extero.extero_dim = 0;
        let mut camera = state.clone();
        camera.cameras = vec![
            CameraSpec {
                name: "front".into(),
                height: 16,
                width: 16,
            },
            CameraSpec {
                name: "wrist".into(),
                height: 4,
                width: 4,
            },
        ];
        vec![state, no_extero, camera]
    }

    /// Oracle: the formula equals the parameter count of every built architecture.
    #[test]
    fn param_count_matches_built_models() {
        for spec in specs() {
            for arch in Arch::ALL {
                let mut cfg = ModelConfig::small(arch);
                cfg.d_model = 16;
                cfg.n_heads = 2;
                cfg.rnn_hidden = 12;
                cfg.cnn_channels = 5;
                cfg.history = if arch == Arch::Nohist { 0 } else { 3 };
                cfg.n_extero_tokens = 2;
                cfg.tcn_kernel = 3;
                cfg.temporal_layers = 2;
                let p = build_policy(&cfg, &spec, 0).unwrap();
                let built: usize = p.params().iter().map(|(_, q)| q.value.numel()).sum();
                assert_eq!(param_count(&cfg, &spec), built as u128, "{arch:?} {spec:?}");
            }
        }
    }

    #[test]
    fn limits_name_field_value_and_limit() {
        let mut c = ModelConfig::small(Arch::Sta);
        c.d_model = 1 << 40;
        let (f, d) = check_model_config(&c).unwrap_err();
        assert_eq!(f, "d_model");
        assert!(d.contains("1099511627776") && d.contains("4096"), "{d}");
        let mut s = EnvSpec::paper_state("t");
        s.action_dim = 1_000_000_000_000;
        let (f, d) = check_spec(&s).unwrap_err();
        assert!(f == "action_dim" && d.contains("1000000000000"), "{f}: {d}");
        let mut big = ModelConfig::paper(Arch::Sta);
        big.d_model = 4096;
        big.n_layers = 64;
        let e = check_param_count(&big, &EnvSpec::paper_state("t")).unwrap_err();
        assert!(
            e.contains("parameter count") && e.contains("134217728"),
            "{e}"
        );
        assert!(
            check_param_count(&ModelConfig::paper(Arch::Sta), &EnvSpec::paper_state("t")).is_ok()
        );
        let (paper, spec) = (ModelConfig::paper(Arch::Sta), EnvSpec::paper_state("t"));
        assert!(check_training_size(&paper, &spec, 16, 16).is_ok());
        assert!(check_training_size(&paper, &spec, 256, 64).is_ok());
        let e = check_training_size(&paper, &spec, 65_536, 16).unwrap_err();
        assert!(e.contains("batch 65536") && e.contains("exceeds"), "{e}");
    }
}
