//! `crosta train`: trains a policy on a dataset directory into a run directory (checkpoints,
//! metrics.jsonl, curves.png, summary.json); `--resume` continues a run exactly.

use anyhow::{bail, Context};
use crosta_models::atomic_file::write_atomic;
use crosta_models::data::Dataset;
use crosta_models::train::{TrainConfig, TrainSummary, Trainer, ValFn};
use crosta_models::{build_policy, Arch, ModelConfig};
use std::path::PathBuf;

/// Arguments of `crosta train`.
#[derive(clap::Args, Debug, Clone)]
pub struct TrainArgs {
    /// Dataset directory (the one holding manifest.json).
    #[arg(long)]
    pub data: PathBuf,
    /// Architecture: sta, xattn, nohist, sa, tcn, lstm [default: sta].
    #[arg(long)]
    pub arch: Option<String>,
    /// Model configuration: `small`, `paper`, or a TOML file of overrides [default: small].
    #[arg(long)]
    pub config: Option<String>,
    /// Training configuration as a JSON file (TrainConfig fields; flags override it).
    #[arg(long)]
    pub train_config: Option<PathBuf>,
    /// Run directory (created): last/best.safetensors, metrics.jsonl, curves.png.
    #[arg(long)]
    pub out: PathBuf,
    /// Total optimizer steps (with --resume: extends or shortens the run).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Windows per batch [default: 16].
    #[arg(long)]
    pub batch: Option<usize>,
    /// Learning rate [default: 8e-5].
    #[arg(long)]
    pub lr: Option<f32>,
    /// AdamW weight decay [default: 0.01].
    #[arg(long)]
    pub weight_decay: Option<f32>,
    /// Max global gradient norm, 0 = off [default: 1.0].
    #[arg(long)]
    pub clip: Option<f32>,
    /// Linear warmup steps [default: 0].
    #[arg(long)]
    pub warmup: Option<usize>,
    /// Cosine decay of the learning rate to 0 over the run.
    #[arg(long)]
    pub cosine: bool,
    /// Seed of the model init and of every training draw [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Data-parallel threads per batch [default: the rayon pool size].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Continue the run in --out from its last.safetensors.
    #[arg(long)]
    pub resume: bool,
    /// Turn temporal masking off (it is on by default for sta only).
    #[arg(long, conflicts_with = "temporal_mask")]
    pub no_temporal_mask: bool,
    /// Turn temporal masking on for any architecture.
    #[arg(long)]
    pub temporal_mask: bool,
    /// Probability that a window is temporally masked [default: 1.0].
    #[arg(long)]
    pub mask_prob: Option<f64>,
    /// Write last.safetensors every N steps [default: 500].
    #[arg(long)]
    pub ckpt_every: Option<usize>,
    /// Validate / update best.safetensors every N steps [default: 1000].
    #[arg(long)]
    pub val_every: Option<usize>,
    /// Append to metrics.jsonl every N steps [default: 10].
    #[arg(long)]
    pub log_every: Option<usize>,
    /// Window length L [default: 16].
    #[arg(long)]
    pub window_len: Option<usize>,
    /// No progress line on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Train on raw observations and actions (by default each proprio / extero feature and
    /// action dimension is normalized by the dataset's mean and std, stored in the checkpoint).
    #[arg(long)]
    pub no_normalize: bool,
}

impl TrainArgs {
    /// Flags that change the training itself (refused with --resume), by flag name.
    fn config_flags(&self) -> Vec<&'static str> {
        let mut v = Vec::new();
        let mut f = |on: bool, name: &'static str| {
            if on {
                v.push(name);
            }
        };
        f(self.arch.is_some(), "--arch");
        f(self.config.is_some(), "--config");
        f(self.train_config.is_some(), "--train-config");
        f(self.batch.is_some(), "--batch");
        f(self.lr.is_some(), "--lr");
        f(self.weight_decay.is_some(), "--weight-decay");
        f(self.clip.is_some(), "--clip");
        f(self.warmup.is_some(), "--warmup");
        f(self.cosine, "--cosine");
        f(self.seed.is_some(), "--seed");
        f(self.no_temporal_mask, "--no-temporal-mask");
        f(self.temporal_mask, "--temporal-mask");
        f(self.mask_prob.is_some(), "--mask-prob");
        f(self.ckpt_every.is_some(), "--ckpt-every");
        f(self.val_every.is_some(), "--val-every");
        f(self.log_every.is_some(), "--log-every");
        f(self.window_len.is_some(), "--window-len");
        f(self.no_normalize, "--no-normalize");
        v
    }

    /// The training configuration: defaults, then --train-config, then flags.
    fn train_config(&self) -> anyhow::Result<TrainConfig> {
        let mut c = match &self.train_config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("--train-config {}", p.display()))?;
                TrainConfig::from_json(&text, &p.display().to_string())?
            }
            None => TrainConfig::default(),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { c.$f = v; } )* };
        }
        set!(
            steps,
            batch,
            lr,
            weight_decay,
            clip,
            warmup,
            seed,
            threads,
            mask_prob
        );
        set!(ckpt_every, val_every, log_every, window_len);
        if self.cosine {
            c.cosine = true;
        }
        if self.no_temporal_mask {
            c.temporal_mask = Some(false);
        } else if self.temporal_mask {
            c.temporal_mask = Some(true);
        }
        if self.quiet {
            c.progress = false;
        }
        if self.no_normalize {
            c.normalize = false;
        }
        c.validate()?;
        Ok(c)
    }
}

/// Runs `crosta train` without validation rollouts (best = lowest training loss).
pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    run_with_validation(args, None).map(|_| ())
}

/// Runs `crosta train`; `val` (e.g. sim-bridge rollouts returning a success rate) is called
/// every `--val-every` steps and decides best.safetensors. Writes `summary.json` in --out.
pub fn run_with_validation(
    args: &TrainArgs,
    val: Option<ValFn<'_>>,
) -> anyhow::Result<TrainSummary> {
    if args.threads == Some(0) {
        bail!("--threads: expected at least 1, found 0 (leave it out for the rayon pool size)");
    }
    let ds = Dataset::open(&args.data)?;
    let mut trainer = if args.resume {
        let refused = args.config_flags();
        if !refused.is_empty() {
            bail!(
                "--resume continues with the settings stored in {}; remove {} (only --steps, --threads and --quiet may change)",
                args.out.join(crosta_models::train::LAST_CKPT).display(),
                refused.join(", ")
            );
        }
        let mut t = Trainer::resume(&args.out, &ds)?;
        if let Some(s) = args.steps {
            t.set_total_steps(s)?;
        }
        if let Some(n) = args.threads {
            t.set_threads(n);
        }
        if args.quiet {
            t.set_progress(false);
        }
        t
    } else {
        let arch = Arch::parse(args.arch.as_deref().unwrap_or("sta"))?;
        let mcfg =
            ModelConfig::from_preset_or_file(args.config.as_deref().unwrap_or("small"), arch)?;
        let cfg = args.train_config()?;
        let policy = build_policy(&mcfg, ds.spec(), cfg.seed)?;
        Trainer::new(policy, &ds, cfg, &args.out)?
    };
    if trainer.policy().normalizer().is_some() {
        println!(
            "normalizing proprio, extero and actions per feature (mean/std of the dataset, stored in the checkpoint; --no-normalize turns it off)"
        );
    } else {
        println!("not normalizing: the policy sees raw observations and actions");
    }
    let summary = trainer.run(val)?;
    let json = serde_json::json!({
        "steps": summary.steps,
        "final_loss": summary.final_loss,
        "best_val": summary.best_val,
        "elapsed_s": summary.elapsed_s,
        "steps_per_s": summary.steps_per_s,
        "arch": trainer.policy().config().arch.name(),
        "dataset": args.data.display().to_string(),
    });
    let path = args.out.join("summary.json");
    let text = serde_json::to_string_pretty(&json)? + "\n";
    write_atomic(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    println!(
        "trained {} steps in {:.1} s ({:.2} steps/s), final loss {:.5}; run in {}",
        summary.steps,
        summary.elapsed_s,
        summary.steps_per_s,
        summary.final_loss,
        args.out.display()
    );
    Ok(summary)
}
