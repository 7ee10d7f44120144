//! Cells: one task × demonstration setting × train variant × architecture × training seed.
//! Resolves each cell's `ModelConfig` and `TrainConfig` from the spec's layers, names its
//! directory, and writes the settings a finished cell is compared against (`cell.json`).

use super::spec::{Spec, SpecError, SpecResult, TrainVariant};
use crosta_models::config::{Arch, ModelConfig};
use crosta_models::train::TrainConfig;
use serde::de::DeserializeOwned;
use serde::Serialize;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Data-parallel chunks per training batch unless `[train] chunks` says otherwise. Fixed (not
/// the thread count) so that results do not depend on the machine or on `--jobs`: the chunk
/// split decides the summation order of the gradients.
pub const DEFAULT_CHUNKS: usize = 2;

/// Largest interval between resumable checkpoints (steps) when `[train] ckpt_every` is unset.
pub const MAX_CKPT_EVERY: usize = 500;

/// One trained policy of the experiment, with its fully resolved settings.
#[derive(Clone, Debug, PartialEq)]
pub struct Cell {
    /// Task id.
    pub task: String,
    /// Demonstration setting name.
    pub demo: String,
    /// Train variant name.
    pub variant: String,
    /// Architecture.
    pub arch: Arch,
    /// Training seed (initialisation, window order, temporal masks).
    pub seed: u64,
    /// Model sizes.
    pub model: ModelConfig,
    /// Trainer settings (`seed`, `val_every`, `threads` = chunks, `progress` off).
    pub train: TrainConfig,
}

/// A task id as one directory level (`maniskill:StackCube-v1` → `maniskill-StackCube-v1`).
pub fn task_dir_name(task: &str) -> String {
    task.replace(':', "-")
}

impl Cell {
    /// `task/demo/variant/arch/s<seed>`: how messages and tables name the cell.
    pub fn id(&self) -> String {
        format!(
            "{}/{}/{}/{}/s{}",
            self.task,
            self.demo,
            self.variant,
            self.arch.name(),
            self.seed
        )
    }

    /// The cell's directory under the experiment's output directory.
    pub fn dir(&self, out: &Path) -> PathBuf {
        out.join("cells")
            .join(task_dir_name(&self.task))
            .join(&self.demo)
            .join(&self.variant)
            .join(format!("{}-s{}", self.arch.name(), self.seed))
    }

    /// Everything that determines the trained policy (`cell.json`); a stored copy that
    /// differs means the cell is re-run from scratch.
    pub fn settings(&self, spec: &Spec) -> Value {
        let demo = spec
            .demos
            .iter()
            .find(|d| d.name == self.demo)
            .expect("cells name spec demos");
        let collect = super::data::collect_options(&self.task, demo, 1);
        let v = json!({
            "task": self.task,
            "demo": {
                "name": demo.name,
                "episodes": demo.episodes,
                "seed": demo.seed,
                "success_only": demo.success_only,
                "perturb": collect.perturb,
            },
            "train_variant": self.variant,
            "arch": self.arch.name(),
            "seed": self.seed,
            "model": self.model,
            "train": self.train,
            "validation": spec.validation.as_ref().map(|v| json!({
                "every": v.every,
                "episodes": v.episodes,
                "seed": v.seed,
                "num_envs": v.num_envs.unwrap_or(spec.eval.num_envs),
                "step_mode": spec.eval.step_mode,
                "max_steps": spec.eval.max_steps,
            })),
            "evaluated_checkpoint": evaluated_checkpoint(spec),
        });
        // As stored: a JSON round trip may move floats by an ulp.
        serde_json::from_str(&v.to_string()).expect("settings parse")
    }
}

/// `best` (by validation success) with `[validation]`, else `last`.
pub fn evaluated_checkpoint(spec: &Spec) -> &'static str {
    if spec.validation.is_some() {
        "best"
    } else {
        "last"
    }
}

/// Train keys the spec may not set (the runner owns them), with the reason.
const RUNNER_OWNED: [(&str, &str); 4] = [
    ("seed", "set by train_seeds"),
    (
        "threads",
        "use `chunks` (data-parallel chunks per batch, fixed so results do not depend on --jobs)",
    ),
    ("val_every", "set by [validation] every"),
    ("progress", "the experiment shows its own progress"),
];

/// A key, the section it was written in (for messages) and its value.
type Layered<'a> = Vec<(&'a str, String, &'a toml::Value)>;

/// Overlays `keys` onto `base` through serde (so the target's own types apply); a key that
/// is not in `allowed` or has the wrong type is an error naming the section and key.
fn overlay<T: Serialize + DeserializeOwned>(
    o: &str,
    base: &T,
    keys: &Layered,
    allowed: &[String],
) -> SpecResult<T> {
    let mut json = serde_json::to_value(base).expect("config serializes");
    for (key, section, value) in keys {
        if !allowed.iter().any(|a| a == key) {
            return Err(SpecError(format!(
                "{o}: {section}.{key}: unknown key (expected one of {})",
                allowed.join(", ")
            )));
        }
        let v = serde_json::to_value(value)
            .map_err(|e| SpecError(format!("{o}: {section}.{key}: unsupported value: {e}")))?;
        let mut probe = json.clone();
        probe[*key] = v.clone();
        serde_json::from_value::<T>(probe)
            .map_err(|e| SpecError(format!("{o}: {section}.{key}: {e}")))?;
        json[*key] = v;
    }
    Ok(serde_json::from_value(json).expect("checked key by key"))
}

/// The field names of `value` (a struct serialized as an object), minus `drop`, plus `add`.
fn field_names(value: &impl Serialize, drop: &[&str], add: &[&str]) -> Vec<String> {
    let json = serde_json::to_value(value).expect("config serializes");
    let mut names: Vec<String> = json
        .as_object()
        .map(|m| {
            m.keys()
                .filter(|k| !drop.contains(&k.as_str()))
                .cloned()
                .collect()
        })
        .unwrap_or_default();
    names.extend(add.iter().map(|s| s.to_string()));
    names
}

/// Later layers win: one entry per key, in the order first seen.
fn merge<'a>(layers: &[(String, &'a toml::Table)]) -> Layered<'a> {
    let mut out: Layered<'a> = Vec::new();
    for (section, t) in layers {
        for (k, v) in t.iter() {
            match out.iter_mut().find(|(key, _, _)| key == k) {
                Some(slot) => *slot = (k.as_str(), section.clone(), v),
                None => out.push((k.as_str(), section.clone(), v)),
            }
        }
    }
    out
}

fn take<'a>(keys: &mut Layered<'a>, name: &str) -> Option<(String, &'a toml::Value)> {
    let i = keys.iter().position(|(k, _, _)| *k == name)?;
    let (_, s, v) = keys.remove(i);
    Some((s, v))
}

fn fraction(o: &str, section: &str, key: &str, v: &toml::Value) -> SpecResult<f64> {
    let f = v
        .as_float()
        .or_else(|| v.as_integer().map(|i| i as f64))
        .ok_or_else(|| SpecError(format!("{o}: {section}.{key}: expected a number")))?;
    if !(0.0..=1.0).contains(&f) {
        return Err(SpecError(format!(
            "{o}: {section}.{key}: expected a fraction in [0, 1], found {f}"
        )));
    }
    Ok(f)
}

/// The trainer settings of a cell: `TrainConfig` defaults, then `[train]`, then
/// `[train.per_task.<task>]`, then the variant's keys.
fn resolve_train(spec: &Spec, task: &str, v: &TrainVariant, seed: u64) -> SpecResult<TrainConfig> {
    let o = spec.origin.as_str();
    let empty = toml::Table::new();
    let layers = [
        ("train".to_string(), &spec.train),
        (
            format!("train.per_task.\"{task}\""),
            spec.per_task.get(task).unwrap_or(&empty),
        ),
        (format!("train_variants '{}'", v.name), &v.train),
    ];
    let mut keys = merge(&layers);
    for (k, why) in RUNNER_OWNED {
        if let Some((_, s, _)) = keys.iter().find(|(key, _, _)| *key == k) {
            return Err(SpecError(format!("{o}: {s}.{k}: not a spec key ({why})")));
        }
    }
    let warmup_fraction = take(&mut keys, "warmup_fraction");
    let min_lr_fraction = take(&mut keys, "min_lr_fraction");
    let chunks = take(&mut keys, "chunks");
    let sets = |name: &str| keys.iter().any(|(k, _, _)| *k == name);
    for (frac, plain) in [(&warmup_fraction, "warmup"), (&min_lr_fraction, "min_lr")] {
        if let (Some((s, _)), true) = (frac, sets(plain)) {
            return Err(SpecError(format!(
                "{o}: {s}: set either {plain} or {plain}_fraction, not both"
            )));
        }
    }
    let explicit_ckpt = sets("ckpt_every");
    let base = TrainConfig {
        seed,
        threads: DEFAULT_CHUNKS,
        progress: false,
        ..TrainConfig::default()
    };
    let allowed = field_names(
        &base,
        &RUNNER_OWNED.map(|(k, _)| k),
        &["warmup_fraction", "min_lr_fraction", "chunks", "per_task"],
    );
    let mut cfg = overlay(o, &base, &keys, &allowed)?;
    if let Some((s, v)) = chunks {
        match v.as_integer() {
            Some(n) if n >= 1 => cfg.threads = n as usize,
            _ => {
                return Err(SpecError(format!(
                    "{o}: {s}.chunks: expected a whole number ≥ 1, found {v}"
                )))
            }
        }
    }
    if let Some((s, v)) = warmup_fraction {
        cfg.warmup = (fraction(o, &s, "warmup_fraction", v)? * cfg.steps as f64).round() as usize;
    }
    if let Some((s, v)) = min_lr_fraction {
        cfg.min_lr = (fraction(o, &s, "min_lr_fraction", v)? * cfg.lr as f64) as f32;
    }
    cfg.val_every = spec.validation.as_ref().map_or(cfg.steps, |v| v.every);
    if !explicit_ckpt {
        cfg.ckpt_every = MAX_CKPT_EVERY
            .min(cfg.val_every)
            .min((cfg.steps / 20).max(1));
    }
    cfg.validate().map_err(|e| {
        SpecError(format!(
            "{o}: train settings of task {task}, variant {}: {e}",
            v.name
        ))
    })?;
    Ok(cfg)
}

/// The model of a cell: the preset (`[model] preset`, default `small`), then `[model]`'s
/// keys, then the variant's `model.*` keys. `nohist` ignores `history` (always 0).
fn resolve_model(spec: &Spec, v: &TrainVariant, arch: Arch) -> SpecResult<ModelConfig> {
    let o = spec.origin.as_str();
    let layers = [
        ("model".to_string(), &spec.model),
        (format!("train_variants '{}'.model", v.name), &v.model),
    ];
    let mut keys = merge(&layers);
    let preset = match take(&mut keys, "preset") {
        None => "small".to_string(),
        Some((s, toml::Value::String(p))) => {
            if !matches!(p.as_str(), "small" | "paper") {
                return Err(SpecError(format!(
                    "{o}: {s}.preset: unknown preset '{p}' (expected small or paper)"
                )));
            }
            p.clone()
        }
        Some((s, _)) => return Err(SpecError(format!("{o}: {s}.preset: expected a string"))),
    };
    if let Some((_, s, _)) = keys.iter().find(|(k, _, _)| *k == "arch") {
        return Err(SpecError(format!(
            "{o}: {s}.arch: not a model key here (the spec's archs list sets it)"
        )));
    }
    if arch == Arch::Nohist {
        take(&mut keys, "history");
    }
    let base = ModelConfig::preset(&preset, arch).expect("preset checked");
    let allowed = field_names(&base, &["arch"], &["preset"]);
    let cfg = overlay(o, &base, &keys, &allowed)?.normalized();
    let context = format!("{o}: model of {} (variant {})", arch.name(), v.name);
    cfg.validate(&context)
        .map_err(|e| SpecError(e.to_string()))?;
    Ok(cfg)
}

/// Every cell of `spec` in run order: task, demo, variant, arch, seed.
pub fn resolve_cells(spec: &Spec) -> SpecResult<Vec<Cell>> {
    let mut cells = Vec::new();
    for task in &spec.tasks {
        for demo in &spec.demos {
            for v in &spec.train_variants {
                for &arch in &spec.archs {
                    let model = resolve_model(spec, v, arch)?;
                    for &seed in &spec.train_seeds {
                        cells.push(Cell {
                            task: task.clone(),
                            demo: demo.name.clone(),
                            variant: v.name.clone(),
                            arch,
                            seed,
                            model: model.clone(),
                            train: resolve_train(spec, task, v, seed)?,
                        });
                    }
                }
            }
        }
    }
    Ok(cells)
}

#[cfg(test)]
mod tests {
    use super::super::spec::SpecAdjust;
    use super::*;

    const SPEC: &str = r#"
name = "c"
tasks = ["planar-peg", "maniskill:StackCube-v1"]
archs = ["sta", "lstm"]
train_seeds = [3]
[[demos]]
name = "d"
episodes = 2
[train]
steps = 400
lr = 2e-3
min_lr_fraction = 0.5
chunks = 3
[eval]
episodes = 1
"#;

    #[test]
    fn layers_and_defaults() {
        let s = Spec::parse(SPEC, "c.toml", &SpecAdjust::default()).unwrap();
        assert_eq!(s.cells.len(), 4);
        let c = &s.cells[0];
        assert_eq!(c.model, ModelConfig::small(Arch::Sta));
        assert_eq!((c.train.seed, c.train.threads, c.train.steps), (3, 3, 400));
        assert_eq!(c.train.min_lr, 1e-3);
        // No validation: validated (best by loss) only at the end; checkpoints every 20 steps.
        assert_eq!((c.train.val_every, c.train.ckpt_every), (400, 20));
        assert_eq!(
            c.dir(Path::new("o")),
            Path::new("o/cells/planar-peg/d/base/sta-s3")
        );
        assert_eq!(
            s.cells[2].dir(Path::new("o")),
            Path::new("o/cells/maniskill-StackCube-v1/d/base/sta-s3")
        );
        assert_eq!(s.cells[1].id(), "planar-peg/d/base/lstm/s3");
        // Settings: comparable after a JSON round trip; differ between seeds.
        let a = c.settings(&s);
        let back: Value = serde_json::from_str(&a.to_string()).unwrap();
        assert_eq!(a, back);
        assert_eq!(a["demo"]["perturb"]["prob"], 0.5);
        assert_eq!(s.cells[2].settings(&s)["demo"]["perturb"]["prob"], 0.8);
        assert_ne!(a, s.cells[1].settings(&s));
    }
}
