//! `crosta attention-map`: the paper's attention figure. Rolls an sta / nohist policy out
//! (cached step mode, standard inference) on one episode of a task from reset seed S, records
//! the state-transition weights S_τ S_tᵀ (paper eq. 2; per layer `[H, |W|, N, N]`, block w =
//! window step τ, oldest first, rows τ's tokens, columns t's tokens) at the chosen steps t, and
//! draws per step a heatmap of the weights averaged over heads (rows: the N current tokens,
//! columns: the |W|·N window tokens, oldest first) next to the per-head sums over tokens for
//! each window step. `--json` writes every number.

use anyhow::{bail, Context, Result};
use crosta_core::Tensor;
use crosta_models::encoder::CNN_GRID;
use crosta_models::{Arch, Policy, StepMode};
use crosta_sim::eval::env_options_for;
use crosta_sim::policy_runner::step_obs_from_batch;
use crosta_sim::VecEnv;
use crosta_ui::plot::{figure, Bar, BarChart, BarGroup, Heatmap, Panel};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// Options of `crosta attention-map`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Policy checkpoint (.safetensors of an sta or nohist policy).
    #[arg(long, value_name = "FILE")]
    ckpt: PathBuf,
    /// Task id (`planar-peg`, `planar-recall`, `maniskill:<Task>` with the maniskill feature).
    #[arg(long, value_name = "ENV")]
    env: String,
    /// Reset seed of the episode.
    #[arg(long, default_value_t = 0, value_name = "S")]
    seed: u64,
    /// Episode steps t (0 = the first observation) to show, comma-separated.
    #[arg(
        long,
        default_value = "4,10,29,39",
        value_delimiter = ',',
        value_name = "T,.."
    )]
    steps: Vec<usize>,
    /// Layer whose weights are shown: `last` or its index (0 = first).
    #[arg(long, default_value = "last", value_name = "last|N")]
    layer: String,
    /// Override of the task's step limit (ManiSkill tasks default to the policy's training
    /// limit, as in `crosta eval`).
    #[arg(long, value_name = "N")]
    max_steps: Option<usize>,
    /// The figure (PNG).
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
    /// Also write the numbers as JSON to FILE.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
}

/// The weights at one chosen step.
#[derive(Serialize)]
struct StepMaps {
    /// Episode step t.
    t: usize,
    /// The window's episode steps τ, oldest first (|W| = min(t, k) + 1).
    window: Vec<usize>,
    /// S_τ S_tᵀ of the layer: `[H][|W|][N (τ's tokens)][N (t's tokens)]`.
    maps: Vec<Vec<Vec<Vec<f32>>>>,
    /// Mean over heads, transposed per block:
    /// `[N (t's tokens)][|W|·N (τ's tokens, oldest first)]`.
    mean_over_heads: Vec<Vec<f32>>,
    /// Per head and window step, the sum over both token axes: `[H][|W|]`.
    head_sums: Vec<Vec<f32>>,
}

/// What `--json` writes.
#[derive(Serialize)]
struct Report {
    ckpt: String,
    env: String,
    seed: u64,
    arch: String,
    layer: usize,
    layers: usize,
    heads: usize,
    history: usize,
    /// Names of the N state tokens of a step, in model order.
    tokens: Vec<String>,
    steps: Vec<StepMaps>,
}

/// Runs `crosta attention-map`.
pub fn run(a: Args) -> Result<()> {
    let mut steps = a.steps.clone();
    steps.sort_unstable();
    steps.dedup();
    if steps.is_empty() {
        bail!("--steps: expected at least one episode step");
    }
    let policy = crosta_models::load_policy(&a.ckpt)
        .with_context(|| format!("loading checkpoint {}", a.ckpt.display()))?;
    let cfg = policy.config();
    if !matches!(cfg.arch, Arch::Sta | Arch::Nohist) {
        bail!(
            "--ckpt {}: arch {} records no state-transition attention (only sta and nohist do)",
            a.ckpt.display(),
            cfg.arch.name()
        );
    }
    let layers = cfg.n_layers;
    let layer = parse_layer(&a.layer, layers)?;
    let max_steps =
        crosta_sim::eval::episode_step_limit(&a.env, policy.spec().max_episode_steps, a.max_steps);
    let recorded = record_maps(policy.as_ref(), &a.env, a.seed, &steps, max_steps)?;
    let heads = cfg.n_heads;
    let mut report = Report {
        ckpt: a.ckpt.display().to_string(),
        env: a.env.clone(),
        seed: a.seed,
        arch: cfg.arch.name().to_string(),
        layer,
        layers,
        heads,
        history: cfg.history,
        tokens: Vec::new(),
        steps: Vec::new(),
    };
    for (t, maps) in &recorded {
        report.steps.push(step_maps(*t, &maps[layer]));
    }
    report.tokens = token_names(policy.as_ref(), recorded[0].1[layer].dim(2));
    let title = format!(
        "State-transition weights S_τ S_tᵀ: {}, {} seed {}, layer {layer} (of {layers})",
        a.ckpt.file_name().unwrap_or_default().to_string_lossy(),
        a.env,
        a.seed,
    );
    draw(&a.out, &title, &report).with_context(|| format!("--out {}", a.out.display()))?;
    println!("figure written to {}", a.out.display());
    if let Some(path) = &a.json {
        let text = serde_json::to_string_pretty(&report)?;
        crosta_models::atomic_file::write_atomic(path, text.as_bytes())
            .with_context(|| format!("--json {}", path.display()))?;
        println!("numbers written to {}", path.display());
    }
    Ok(())
}

/// `last` or a layer index below `layers`.
fn parse_layer(s: &str, layers: usize) -> Result<usize> {
    if s == "last" {
        return Ok(layers - 1);
    }
    match s.parse::<usize>() {
        Ok(l) if l < layers => Ok(l),
        Ok(l) => bail!(
            "--layer {l}: the model has {layers} layers (0..{})",
            layers - 1
        ),
        Err(_) => bail!("--layer '{s}': expected 'last' or a layer index"),
    }
}

/// Steps `policy` (cached mode, nothing masked) through one episode of `env_id` from reset
/// seed `seed` and returns, at each of the ascending `steps`, the maps of every layer.
fn record_maps(
    policy: &dyn Policy,
    env_id: &str,
    seed: u64,
    steps: &[usize],
    max_steps: Option<usize>,
) -> Result<Vec<(usize, Vec<Tensor>)>> {
    let opts = env_options_for(policy, max_steps);
    let mut env =
        VecEnv::make(env_id, &opts, 1, seed).with_context(|| format!("--env {env_id}"))?;
    let differences = policy.spec().incompatibilities(env.spec());
    if !differences.is_empty() {
        bail!(
            "--env {env_id} does not match the checkpoint's environment: {}",
            differences.join("; ")
        );
    }
    let mut state = policy.new_state(1).with_mode(StepMode::Cached);
    state.record_attention = true;
    let mut obs = env.reset();
    let last = *steps.last().expect("steps are not empty");
    let mut out = Vec::new();
    for t in 0..=last {
        let step_obs = step_obs_from_batch(policy.spec(), &obs, &[true])?;
        let actions = policy.step(&mut state, &step_obs)?;
        if steps.contains(&t) {
            let maps = policy
                .attention_maps(&state, 0)
                .with_context(|| format!("the policy recorded no attention at step {t}"))?;
            out.push((t, maps));
        }
        if t == last {
            break;
        }
        let actions: Vec<f32> = actions.data().iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let r = env.step(&actions)?;
        if r.terminated[0] || r.truncated[0] {
            let how = if r.success[0] { "succeeded" } else { "ended" };
            bail!(
                "--steps {last}: the episode from seed {seed} {how} after step {t}; choose steps up to {t}"
            );
        }
        obs = r.obs;
    }
    Ok(out)
}

/// The JSON / figure numbers of one step's `[H, |W|, N, N]` maps.
fn step_maps(t: usize, m: &Tensor) -> StepMaps {
    let (h, nwin, n) = (m.dim(0), m.dim(1), m.dim(2));
    let d = m.data();
    let at = |hh: usize, w: usize, r: usize, c: usize| d[((hh * nwin + w) * n + r) * n + c];
    let maps = (0..h)
        .map(|hh| {
            (0..nwin)
                .map(|w| {
                    (0..n)
                        .map(|r| (0..n).map(|c| at(hh, w, r, c)).collect())
                        .collect()
                })
                .collect()
        })
        .collect();
    let mean_over_heads = (0..n)
        .map(|c| {
            (0..nwin * n)
                .map(|wr| (0..h).map(|hh| at(hh, wr / n, wr % n, c)).sum::<f32>() / h as f32)
                .collect()
        })
        .collect();
    let head_sums = (0..h)
        .map(|hh| {
            (0..nwin)
                .map(|w| (0..n * n).map(|rc| at(hh, w, rc / n, rc % n)).sum())
                .collect()
        })
        .collect();
    StepMaps {
        t,
        window: (t + 1 - nwin..=t).collect(),
        maps,
        mean_over_heads,
        head_sums,
    }
}

/// Names of the N state tokens in the encoder's order: proprio, extero…, 4×4 per camera
/// (indices when the count does not match the spec, e.g. a future encoder layout).
fn token_names(policy: &dyn Policy, n: usize) -> Vec<String> {
    let spec = policy.spec();
    let mut names = vec!["proprio".to_string()];
    if spec.extero_dim > 0 {
        names.extend((0..policy.config().n_extero_tokens).map(|i| format!("extero {i}")));
    }
    for cam in &spec.cameras {
        for cell in 0..CNN_GRID * CNN_GRID {
            names.push(format!(
                "{} {},{}",
                cam.name,
                cell / CNN_GRID,
                cell % CNN_GRID
            ));
        }
    }
    if names.len() == n {
        names
    } else {
        (0..n).map(|i| format!("token {i}")).collect()
    }
}

/// Smallest and largest of `values`, widened to include 0 and padded by 10 %.
fn padded_range(values: impl Iterator<Item = f32>) -> (f64, f64) {
    let (lo, hi) = values.fold((0.0f64, 0.0f64), |(lo, hi), v| {
        (lo.min(v as f64), hi.max(v as f64))
    });
    if hi - lo <= 0.0 {
        return (-1.0, 1.0);
    }
    let pad = 0.1 * (hi - lo);
    (if lo < 0.0 { lo - pad } else { 0.0 }, hi + pad)
}

/// The figure: one row per chosen step, heatmap left, per-head sums right; colour scale and
/// bar axis shared by all rows so steps compare.
fn draw(path: &Path, title: &str, r: &Report) -> Result<()> {
    let all = || {
        r.steps
            .iter()
            .flat_map(|s| s.mean_over_heads.iter().flatten().copied())
    };
    let lo = all().fold(f32::INFINITY, f32::min) as f64;
    let hi = all().fold(f32::NEG_INFINITY, f32::max) as f64;
    let colour_range = (hi > lo).then_some((lo, hi));
    let (y_min, y_max) = padded_range(
        r.steps
            .iter()
            .flat_map(|s| s.head_sums.iter().flatten().copied()),
    );
    let n = r.tokens.len();
    let mut panels = Vec::new();
    for s in &r.steps {
        let col_labels = (s.window.iter())
            .flat_map(|tau| {
                (0..n).map(move |i| {
                    if i == 0 {
                        tau.to_string()
                    } else {
                        String::new()
                    }
                })
            })
            .collect();
        panels.push(Panel::Heatmap(Heatmap {
            title: format!("t = {}: mean over heads", s.t),
            x_label: format!("window step τ (oldest first), {n} tokens each"),
            y_label: "token at t".into(),
            values: (s.mean_over_heads.iter())
                .map(|row| row.iter().map(|&v| v as f64).collect())
                .collect(),
            row_labels: r.tokens.clone(),
            col_labels,
            range: colour_range,
        }));
        let groups = (s.window.iter().enumerate())
            .map(|(w, tau)| BarGroup {
                label: tau.to_string(),
                bars: (0..r.heads)
                    .map(|h| Bar {
                        label: format!("head {h}"),
                        mean: s.head_sums[h][w] as f64,
                        err: None,
                        points: Vec::new(),
                    })
                    .collect(),
            })
            .collect();
        panels.push(Panel::Bars(BarChart {
            title: format!("t = {}: per-head sums over tokens", s.t),
            y_label: "Σ S_τ S_tᵀ".into(),
            y_min,
            y_max,
            groups,
        }));
    }
    let size = (1600, 70 + 430 * r.steps.len() as u32);
    figure(path, title, size, &[3.0, 2.0], &panels)?;
    Ok(())
}
