//! Experiment spec files (`experiments/*.toml`): the schema, parsing and validation. Every
//! problem is one line naming the file and the key; a valid spec resolves into its cells.
//!
//! Schema (every table denies unknown keys; see `experiments/README.md` for the full list):
//! `name`, `description`, `tasks`, `archs`, `train_seeds`, `[model]` (preset + `ModelConfig`
//! overrides), `[[demos]]` (named demonstration settings), `[train]` (`TrainConfig` fields, plus
//! `warmup_fraction`, `min_lr_fraction`, `chunks` and `[train.per_task.<task>]`),
//! `[[train_variants]]` (a name plus train keys and a `model` table), `[validation]`, `[eval]`,
//! `[report]`, `[run]`.

use super::cell::{resolve_cells, Cell};
use crosta_models::config::Arch;
use crosta_models::StepMode;
use crosta_sim::eval::parse_step_mode;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// A spec problem: one line, already naming the file and the key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct SpecError(pub String);

/// Result of spec parsing.
pub type SpecResult<T> = std::result::Result<T, SpecError>;

/// One named demonstration setting (`[[demos]]`): what the expert collects for every task.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DemoSpec {
    /// Name (a directory name: letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// Episodes to collect per task.
    pub episodes: usize,
    /// Probability that an episode's expert view is perturbed (default: the backend's, 0.5
    /// embedded, 0.8 ManiSkill; must be 0 or absent with `success_only`).
    #[serde(default)]
    pub perturb_prob: Option<f64>,
    /// Successful-only demonstrations (the paper's teaser, left): no perturbations, and
    /// episodes in which the expert failed are dropped.
    #[serde(default)]
    pub success_only: bool,
    /// Collection seed: episode i uses env seed `seed + i`.
    #[serde(default)]
    pub seed: u64,
}

/// Periodic validation rollouts during training (`[validation]`); the best checkpoint by
/// validation success is the one evaluated.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ValidationSpec {
    /// Validate every this many training steps (and at the last step).
    pub every: usize,
    /// Episodes per validation.
    pub episodes: usize,
    /// Evaluation seed of the validation episodes (keep it apart from `[eval] seeds`).
    #[serde(default = "default_validation_seed")]
    pub seed: u64,
    /// Environments stepped together (default: `[eval] num_envs`).
    #[serde(default)]
    pub num_envs: Option<usize>,
}

fn default_validation_seed() -> u64 {
    500
}

/// How an evaluation runs the policy: full observations, the paper's masked exteroception, or
/// a shorter inference history K.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum EvalVariant {
    /// Everything observed, trained history.
    Full,
    /// Masked exteroceptive input (the paper's masked-inference protocol).
    Masked,
    /// Inference history K (≤ the trained k; cells trained with a smaller k skip it).
    History(usize),
}

impl EvalVariant {
    /// Parses `full`, `masked` or `history=K`.
    pub fn parse(s: &str) -> Result<EvalVariant, String> {
        match s {
            "full" => Ok(EvalVariant::Full),
            "masked" => Ok(EvalVariant::Masked),
            _ => match s.strip_prefix("history=").map(str::parse::<usize>) {
                Some(Ok(k)) => Ok(EvalVariant::History(k)),
                _ => Err(format!(
                    "'{s}' is not an eval variant (expected full, masked or history=K with K a whole number)"
                )),
            },
        }
    }

    /// The spec spelling (`full`, `masked`, `history=7`).
    pub fn name(self) -> String {
        match self {
            EvalVariant::Full => "full".into(),
            EvalVariant::Masked => "masked".into(),
            EvalVariant::History(k) => format!("history={k}"),
        }
    }

    /// The variant as a file-name stem (`full`, `masked`, `history-7`).
    pub fn file_stem(self) -> String {
        self.name().replace('=', "-")
    }
}

/// Final evaluation of every trained cell (`[eval]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EvalSpec {
    /// Episodes per evaluation seed.
    pub episodes: usize,
    /// Evaluation seeds (env seeds 2^40 + s·2^24 + j, apart from collection seeds).
    #[serde(default = "default_eval_seeds")]
    pub seeds: Vec<u64>,
    /// Variants every cell is evaluated under: `full`, `masked`, `history=K`.
    #[serde(default = "default_eval_variants")]
    pub variants: Vec<String>,
    /// Environments stepped together.
    #[serde(default = "default_num_envs")]
    pub num_envs: usize,
    /// Step mode of the Transformer policies: `cached` or `exact`.
    #[serde(default = "default_step_mode")]
    pub step_mode: String,
    /// Cached steps with bf16 weights.
    #[serde(default)]
    pub bf16: bool,
    /// Override of the task's step limit (ManiSkill: default the limit the demonstrations
    /// were collected with).
    #[serde(default)]
    pub max_steps: Option<usize>,
}

fn default_eval_seeds() -> Vec<u64> {
    vec![1000]
}
fn default_eval_variants() -> Vec<String> {
    vec!["full".into()]
}
fn default_num_envs() -> usize {
    8
}
fn default_step_mode() -> String {
    "cached".into()
}

/// The paper's figures a report can draw.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Figure {
    /// Grouped bars per task: success of every arch (mean ± std, per-seed dots).
    Main,
    /// Trained with / without temporal masking × full / masked inference.
    Masking,
    /// Success vs inference history K, with reference policies trained at K.
    History,
    /// Successful-only vs recovery-rich demonstrations.
    Teaser,
}

/// `[report]`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReportSpec {
    /// Figures to draw (`main`, `masking`, `history`, `teaser`).
    #[serde(default)]
    pub figures: Vec<Figure>,
}

/// `[run]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    /// Cells trained side by side (threads split between them).
    #[serde(default = "default_jobs")]
    pub jobs: usize,
    /// Threads in all (default: the rayon pool size, i.e. `RAYON_NUM_THREADS` or the cores).
    #[serde(default)]
    pub threads: Option<usize>,
    /// Other experiments whose finished cells and datasets this one may copy instead of
    /// training or collecting again (names of sibling output directories, e.g. `"paper-main"`
    /// for `runs/experiments/paper-main`; see `reuse.rs`).
    #[serde(default)]
    pub reuse: Vec<String>,
}

fn default_jobs() -> usize {
    1
}

impl Default for RunSpec {
    fn default() -> Self {
        RunSpec {
            jobs: 1,
            threads: None,
            reuse: Vec::new(),
        }
    }
}

/// The file as written (before validation).
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawSpec {
    name: String,
    #[serde(default)]
    description: String,
    tasks: Vec<String>,
    archs: Vec<String>,
    train_seeds: Vec<u64>,
    #[serde(default)]
    model: toml::Table,
    demos: Vec<DemoSpec>,
    #[serde(default)]
    train: toml::Table,
    #[serde(default)]
    train_variants: Vec<toml::Table>,
    #[serde(default)]
    validation: Option<ValidationSpec>,
    eval: EvalSpec,
    #[serde(default)]
    report: ReportSpec,
    #[serde(default)]
    run: RunSpec,
}

/// A named set of train / model overrides (`[[train_variants]]`), e.g. `temporal_mask = false`
/// or `model.history = 7`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainVariant {
    /// Name (a directory name).
    pub name: String,
    /// Train keys it overrides.
    pub train: toml::Table,
    /// Model keys it overrides.
    pub model: toml::Table,
}

/// Changes `crosta demo` applies to its embedded spec before validation.
#[derive(Clone, Debug, Default)]
pub struct SpecAdjust {
    /// Replace the task list.
    pub tasks: Option<Vec<String>>,
    /// Replace the architecture list.
    pub archs: Option<Vec<String>>,
    /// Added to every seed (demo collection, training, validation, evaluation).
    pub seed_offset: u64,
}

/// A validated spec and its cells.
#[derive(Clone, Debug, Serialize)]
pub struct Spec {
    /// Where it came from (a path, or `name (embedded)`), used in every message.
    #[serde(skip)]
    pub origin: String,
    /// Experiment name (the default output directory is `runs/experiments/<name>`).
    pub name: String,
    /// Free text.
    pub description: String,
    /// Task ids.
    pub tasks: Vec<String>,
    /// Architectures.
    pub archs: Vec<Arch>,
    /// Training seeds (initialisation, window order, temporal masks).
    pub train_seeds: Vec<u64>,
    /// Model preset + overrides.
    pub model: toml::Table,
    /// Demonstration settings.
    pub demos: Vec<DemoSpec>,
    /// Train keys (without `per_task`).
    pub train: toml::Table,
    /// Train keys per task.
    pub per_task: BTreeMap<String, toml::Table>,
    /// Train variants (one called `base` without overrides when the spec lists none).
    pub train_variants: Vec<TrainVariant>,
    /// Validation rollouts (None: the last checkpoint is evaluated).
    pub validation: Option<ValidationSpec>,
    /// Final evaluation.
    pub eval: EvalSpec,
    /// Parsed `eval.variants`, in spec order.
    #[serde(skip)]
    pub eval_variants: Vec<EvalVariant>,
    /// Parsed `eval.step_mode`.
    #[serde(skip)]
    pub step_mode: StepMode,
    /// Report settings.
    pub report: ReportSpec,
    /// Run settings.
    pub run: RunSpec,
    /// Every cell, in run order (task, demo, variant, arch, seed).
    #[serde(skip)]
    pub cells: Vec<Cell>,
}

/// Line number (1-based) and the `[table]` header in effect at byte `pos` of `text`.
fn locate(text: &str, pos: usize) -> (usize, Option<String>) {
    let before = &text[..pos.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let header = before
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| l.starts_with('['))
        .map(|l| l.split('#').next().unwrap_or(l).trim().to_string());
    (line, header)
}

/// A TOML / schema error as one line: file, line, table and toml's message.
fn toml_error(origin: &str, text: &str, e: &toml::de::Error) -> SpecError {
    let msg = e.message().trim().replace('\n', " ");
    match e.span() {
        Some(span) => {
            let (line, header) = locate(text, span.start);
            let table = header.map(|h| format!(" {h}")).unwrap_or_default();
            SpecError(format!("{origin}: line {line}{table}: {msg}"))
        }
        None => SpecError(format!("{origin}: {msg}")),
    }
}

/// True for names usable as one directory level.
fn is_dir_name(s: &str) -> bool {
    !s.is_empty()
        && s != "."
        && s != ".."
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
}

/// Embedded task ids and, with the maniskill feature, the ManiSkill tasks that have an expert.
pub fn known_tasks() -> Vec<String> {
    let embedded = crosta_sim::list_tasks()
        .into_iter()
        .map(|t| t.id.to_string());
    #[cfg_attr(not(feature = "maniskill"), allow(unused_mut))]
    let mut v: Vec<String> = embedded.collect();
    #[cfg(feature = "maniskill")]
    v.extend(
        crosta_sim::maniskill::collect::EXPERT_TASKS
            .iter()
            .map(|t| format!("{}{t}", crosta_sim::maniskill::TASK_PREFIX)),
    );
    v
}

/// Prefix of ManiSkill task ids (the registry's).
pub use crosta_sim::registry::MANISKILL_PREFIX;

fn check_task(origin: &str, i: usize, t: &str) -> SpecResult<()> {
    let known = known_tasks();
    if known.iter().any(|k| k == t) {
        return Ok(());
    }
    // Without the feature ManiSkill ids are accepted here (status / report need no
    // simulator); `run` refuses them before starting.
    if !cfg!(feature = "maniskill") && t.len() > MANISKILL_PREFIX.len() {
        if let Some(rest) = t.strip_prefix(MANISKILL_PREFIX) {
            if is_dir_name(rest) {
                return Ok(());
            }
        }
    }
    Err(SpecError(format!(
        "{origin}: tasks[{i}]: unknown task '{t}' (expected one of {}{})",
        known.join(", "),
        if cfg!(feature = "maniskill") {
            ""
        } else {
            ", or maniskill:<Task> with --features maniskill"
        }
    )))
}

fn no_duplicates<T: Ord + Clone + std::fmt::Debug>(
    origin: &str,
    key: &str,
    items: &[T],
) -> SpecResult<()> {
    let mut seen = BTreeSet::new();
    for x in items {
        if !seen.insert(x.clone()) {
            return Err(SpecError(format!("{origin}: {key}: {x:?} is listed twice")));
        }
    }
    Ok(())
}

fn non_empty<T>(origin: &str, key: &str, v: &[T]) -> SpecResult<()> {
    if v.is_empty() {
        return Err(SpecError(format!(
            "{origin}: {key}: expected at least one entry, found an empty list"
        )));
    }
    Ok(())
}

fn positive(origin: &str, key: &str, v: usize) -> SpecResult<()> {
    if v == 0 {
        return Err(SpecError(format!("{origin}: {key}: must be ≥ 1, found 0")));
    }
    Ok(())
}

impl Spec {
    /// Reads and validates the spec file at `path`.
    pub fn load(path: &Path) -> SpecResult<Spec> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| SpecError(format!("{origin}: cannot read the spec: {e}")))?;
        Spec::parse(&text, &origin, &SpecAdjust::default())
    }

    /// Parses and validates spec text; `origin` names it in messages.
    pub fn parse(text: &str, origin: &str, adjust: &SpecAdjust) -> SpecResult<Spec> {
        let mut raw: RawSpec = toml::from_str(text).map_err(|e| toml_error(origin, text, &e))?;
        if let Some(t) = &adjust.tasks {
            raw.tasks = t.clone();
        }
        if let Some(a) = &adjust.archs {
            raw.archs = a.clone();
        }
        if adjust.seed_offset != 0 {
            let o = adjust.seed_offset;
            raw.train_seeds.iter_mut().for_each(|s| *s += o);
            raw.demos.iter_mut().for_each(|d| d.seed += o);
            raw.eval.seeds.iter_mut().for_each(|s| *s += o);
            if let Some(v) = &mut raw.validation {
                v.seed += o;
            }
        }
        Spec::validate(raw, origin)
    }

    fn validate(raw: RawSpec, origin: &str) -> SpecResult<Spec> {
        let o = origin;
        if !is_dir_name(&raw.name) {
            return Err(SpecError(format!(
                "{o}: name: '{}' must be a directory name (letters, digits, '-', '_', '.')",
                raw.name
            )));
        }
        non_empty(o, "tasks", &raw.tasks)?;
        for (i, t) in raw.tasks.iter().enumerate() {
            check_task(o, i, t)?;
        }
        no_duplicates(o, "tasks", &raw.tasks)?;
        non_empty(o, "archs", &raw.archs)?;
        let archs = raw
            .archs
            .iter()
            .enumerate()
            .map(|(i, a)| {
                Arch::parse(a).map_err(|_| {
                    SpecError(format!(
                        "{o}: archs[{i}]: unknown architecture '{a}' (expected one of sta, xattn, nohist, sa, tcn, lstm)"
                    ))
                })
            })
            .collect::<SpecResult<Vec<Arch>>>()?;
        no_duplicates(o, "archs", &raw.archs)?;
        non_empty(o, "train_seeds", &raw.train_seeds)?;
        no_duplicates(o, "train_seeds", &raw.train_seeds)?;
        non_empty(o, "demos", &raw.demos)?;
        for (i, d) in raw.demos.iter().enumerate() {
            let key = format!("demos[{i}]");
            if !is_dir_name(&d.name) {
                return Err(SpecError(format!(
                    "{o}: {key}.name: '{}' must be a directory name (letters, digits, '-', '_', '.')",
                    d.name
                )));
            }
            positive(o, &format!("{key}.episodes"), d.episodes)?;
            if let Some(p) = d.perturb_prob {
                if !(0.0..=1.0).contains(&p) {
                    return Err(SpecError(format!(
                        "{o}: {key}.perturb_prob: expected a probability in [0, 1], found {p}"
                    )));
                }
                if d.success_only && p > 0.0 {
                    return Err(SpecError(format!(
                        "{o}: {key}.perturb_prob: success_only demonstrations are unperturbed; remove perturb_prob or set it to 0 (found {p})"
                    )));
                }
            }
        }
        let names: Vec<&str> = raw.demos.iter().map(|d| d.name.as_str()).collect();
        no_duplicates(o, "demos.name", &names)?;

        let (train, per_task) = split_per_task(o, raw.train, &raw.tasks)?;
        let mut variants = Vec::new();
        for (i, t) in raw.train_variants.into_iter().enumerate() {
            variants.push(parse_variant(o, i, t)?);
        }
        if variants.is_empty() {
            variants.push(TrainVariant {
                name: "base".into(),
                train: toml::Table::new(),
                model: toml::Table::new(),
            });
        }
        let vnames: Vec<&str> = variants.iter().map(|v| v.name.as_str()).collect();
        no_duplicates(o, "train_variants.name", &vnames)?;

        if let Some(v) = &raw.validation {
            positive(o, "validation.every", v.every)?;
            positive(o, "validation.episodes", v.episodes)?;
            if let Some(n) = v.num_envs {
                positive(o, "validation.num_envs", n)?;
            }
        }
        let e = &raw.eval;
        positive(o, "eval.episodes", e.episodes)?;
        non_empty(o, "eval.seeds", &e.seeds)?;
        no_duplicates(o, "eval.seeds", &e.seeds)?;
        non_empty(o, "eval.variants", &e.variants)?;
        let eval_variants = e
            .variants
            .iter()
            .enumerate()
            .map(|(i, s)| {
                EvalVariant::parse(s)
                    .map_err(|d| SpecError(format!("{o}: eval.variants[{i}]: {d}")))
            })
            .collect::<SpecResult<Vec<_>>>()?;
        no_duplicates(o, "eval.variants", &eval_variants)?;
        positive(o, "eval.num_envs", e.num_envs)?;
        if let Some(m) = e.max_steps {
            positive(o, "eval.max_steps", m)?;
        }
        let step_mode = parse_step_mode(&e.step_mode).map_err(|_| {
            SpecError(format!(
                "{o}: eval.step_mode: '{}' is not a step mode (expected cached or exact)",
                e.step_mode
            ))
        })?;
        if e.bf16 && step_mode != StepMode::Cached {
            return Err(SpecError(format!(
                "{o}: eval.bf16: bf16 applies to cached steps only; set step_mode = \"cached\""
            )));
        }
        no_duplicates(
            o,
            "report.figures",
            &raw.report
                .figures
                .iter()
                .map(|f| format!("{f:?}"))
                .collect::<Vec<_>>(),
        )?;
        positive(o, "run.jobs", raw.run.jobs)?;
        if let Some(t) = raw.run.threads {
            positive(o, "run.threads", t)?;
        }
        for (i, r) in raw.run.reuse.iter().enumerate() {
            let plain = !r.is_empty()
                && r != "."
                && r != ".."
                && !r.contains(['/', '\\'])
                && r != &raw.name;
            if !plain {
                return Err(SpecError(format!(
                    "{o}: run.reuse[{i}]: '{r}' must name another experiment (a sibling output directory name, not a path and not this experiment)"
                )));
            }
        }
        let mut spec = Spec {
            origin: origin.to_string(),
            name: raw.name,
            description: raw.description,
            tasks: raw.tasks,
            archs,
            train_seeds: raw.train_seeds,
            model: raw.model,
            demos: raw.demos,
            train,
            per_task,
            train_variants: variants,
            validation: raw.validation,
            eval: raw.eval,
            eval_variants,
            step_mode,
            report: raw.report,
            run: raw.run,
            cells: Vec::new(),
        };
        spec.cells = resolve_cells(&spec)?;
        spec.check_history_variants()?;
        Ok(spec)
    }

    /// `history=K` needs some cell trained with k ≥ K (cells with a smaller k skip it).
    fn check_history_variants(&self) -> SpecResult<()> {
        let max_k = self
            .cells
            .iter()
            .map(|c| c.model.history)
            .max()
            .unwrap_or(0);
        for (i, v) in self.eval_variants.iter().enumerate() {
            if let EvalVariant::History(k) = *v {
                if k > max_k {
                    return Err(SpecError(format!(
                        "{}: eval.variants[{i}]: history={k} exceeds the history every cell is trained with (largest k = {max_k})",
                        self.origin
                    )));
                }
            }
        }
        Ok(())
    }

    /// The spec as JSON (results.json's `spec`).
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("the spec serializes")
    }
}

/// Splits `[train]` into its own keys and `[train.per_task.<task>]` tables (tasks checked).
fn split_per_task(
    o: &str,
    mut train: toml::Table,
    tasks: &[String],
) -> SpecResult<(toml::Table, BTreeMap<String, toml::Table>)> {
    let mut per_task = BTreeMap::new();
    if let Some(v) = train.remove("per_task") {
        let toml::Value::Table(t) = v else {
            return Err(SpecError(format!(
                "{o}: train.per_task: expected a table of tables ([train.per_task.\"<task>\"])"
            )));
        };
        for (task, v) in t {
            if !tasks.contains(&task) {
                return Err(SpecError(format!(
                    "{o}: train.per_task.\"{task}\": not one of the spec's tasks ({})",
                    tasks.join(", ")
                )));
            }
            let toml::Value::Table(keys) = v else {
                return Err(SpecError(format!(
                    "{o}: train.per_task.\"{task}\": expected a table of train keys"
                )));
            };
            per_task.insert(task, keys);
        }
    }
    Ok((train, per_task))
}

/// One `[[train_variants]]` entry: `name`, train keys, optional `model` table.
fn parse_variant(o: &str, i: usize, mut t: toml::Table) -> SpecResult<TrainVariant> {
    let key = format!("train_variants[{i}]");
    let name = match t.remove("name") {
        Some(toml::Value::String(s)) => s,
        Some(_) => {
            return Err(SpecError(format!("{o}: {key}.name: expected a string")));
        }
        None => {
            return Err(SpecError(format!(
                "{o}: {key}: missing key 'name' (every train variant is named)"
            )))
        }
    };
    if !is_dir_name(&name) {
        return Err(SpecError(format!(
            "{o}: {key}.name: '{name}' must be a directory name (letters, digits, '-', '_', '.')"
        )));
    }
    let model = match t.remove("model") {
        Some(toml::Value::Table(m)) => m,
        Some(_) => {
            return Err(SpecError(format!(
                "{o}: {key}.model: expected a table of model keys (e.g. model.history = 7)"
            )))
        }
        None => toml::Table::new(),
    };
    if t.contains_key("per_task") {
        return Err(SpecError(format!(
            "{o}: {key}.per_task: per-task train keys belong in [train.per_task.<task>]"
        )));
    }
    Ok(TrainVariant {
        name,
        train: t,
        model,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A valid tiny spec; tests break one key at a time.
    pub(crate) const GOOD: &str = r#"
name = "t"
tasks = ["planar-recall"]
archs = ["sta", "nohist"]
train_seeds = [0, 1]
[model]
preset = "small"
d_model = 16
n_layers = 1
n_heads = 2
history = 3
[[demos]]
name = "recovery"
episodes = 4
[train]
steps = 10
lr = 1e-3
warmup_fraction = 0.1
[[train_variants]]
name = "unmasked"
temporal_mask = false
[[train_variants]]
name = "k1"
model.history = 1
[validation]
every = 5
episodes = 2
[eval]
episodes = 2
variants = ["full", "masked", "history=2"]
num_envs = 2
"#;

    fn parse(text: &str) -> SpecResult<Spec> {
        Spec::parse(text, "x.toml", &SpecAdjust::default())
    }

    fn err(text: &str) -> String {
        let e = parse(text).expect_err("spec should be rejected").0;
        assert!(e.starts_with("x.toml"), "names the file: {e}");
        assert!(!e.contains('\n'), "one line: {e}");
        e
    }

    fn edit(from: &str, to: &str) -> String {
        assert!(GOOD.contains(from), "{from}");
        GOOD.replacen(from, to, 1)
    }

    #[test]
    fn good_spec_resolves_every_cell() {
        let s = parse(GOOD).unwrap();
        // 1 task × 1 demo × 2 variants × 2 archs × 2 seeds.
        assert_eq!(s.cells.len(), 8);
        assert_eq!(s.eval_variants.len(), 3);
        let c = &s.cells[0];
        assert_eq!(c.model.d_model, 16);
        assert_eq!(c.train.steps, 10);
        assert_eq!(c.train.warmup, 1);
        assert_eq!(c.train.val_every, 5);
        assert!(!c.train.progress);
        let k1: Vec<_> = s.cells.iter().filter(|c| c.variant == "k1").collect();
        assert!(k1.iter().all(|c| c.model.history <= 1));
        assert!(s
            .cells
            .iter()
            .filter(|c| c.arch == Arch::Nohist)
            .all(|c| c.model.history == 0));
        assert_eq!(
            s.cells
                .iter()
                .filter(|c| c.variant == "unmasked")
                .map(|c| c.train.temporal_mask)
                .collect::<BTreeSet<_>>(),
            [Some(false)].into()
        );
    }

    #[test]
    fn every_bad_key_is_a_one_line_error_naming_it() {
        let cases: Vec<(String, &str)> = vec![
            (edit("name = \"t\"", "name = \"t\"\ncolour = 1"), "colour"),
            (
                edit(
                    "archs = [\"sta\", \"nohist\"]",
                    "archs = [\"sta\", \"gpt\"]",
                ),
                "archs[1]",
            ),
            (edit("archs = [\"sta\", \"nohist\"]", "archs = []"), "archs"),
            (
                edit(
                    "archs = [\"sta\", \"nohist\"]",
                    "archs = [\"sta\", \"sta\"]",
                ),
                "archs",
            ),
            (
                edit("tasks = [\"planar-recall\"]", "tasks = [\"planar-nope\"]"),
                "tasks[0]",
            ),
            (edit("tasks = [\"planar-recall\"]", "tasks = []"), "tasks"),
            (
                edit("train_seeds = [0, 1]", "train_seeds = []"),
                "train_seeds",
            ),
            (edit("episodes = 4", "episodes = 0"), "demos[0].episodes"),
            (
                edit("episodes = 4", "episodes = 4\nperturb_prob = 1.5"),
                "demos[0].perturb_prob",
            ),
            (
                edit(
                    "episodes = 4",
                    "episodes = 4\nsuccess_only = true\nperturb_prob = 0.5",
                ),
                "demos[0].perturb_prob",
            ),
            (edit("episodes = 4", "episodes = 4\nflavour = 2"), "flavour"),
            (edit("steps = 10", "steps = 0"), "steps"),
            (
                edit("steps = 10", "steps = 10\nlearning_rate = 1"),
                "learning_rate",
            ),
            (edit("steps = 10", "steps = \"ten\""), "train.steps"),
            (edit("steps = 10", "steps = 10\nseed = 3"), "train.seed"),
            (
                edit("steps = 10", "steps = 10\nwarmup = 2"),
                "warmup_fraction",
            ),
            (edit("d_model = 16", "d_model = 15"), "n_heads"),
            (edit("d_model = 16", "dmodel = 16"), "dmodel"),
            (edit("preset = \"small\"", "preset = \"huge\""), "preset"),
            (edit("name = \"k1\"\n", ""), "train_variants[1]"),
            (
                edit("temporal_mask = false", "temporal_mask = 3"),
                "temporal_mask",
            ),
            (edit("model.history = 1", "model.histroy = 1"), "histroy"),
            (
                edit("name = \"k1\"", "name = \"unmasked\""),
                "train_variants.name",
            ),
            (edit("every = 5", "every = 0"), "validation.every"),
            (
                edit("[eval]\nepisodes = 2", "[eval]\nepisodes = 0"),
                "eval.episodes",
            ),
            (edit("\"history=2\"]", "\"history=x\"]"), "eval.variants[2]"),
            (edit("\"history=2\"]", "\"history=4\"]"), "eval.variants[2]"),
            (edit("\"history=2\"]", "\"sideways\"]"), "eval.variants[2]"),
            (
                edit(
                    "variants = [\"full\", \"masked\", \"history=2\"]",
                    "variants = []",
                ),
                "eval.variants",
            ),
            (
                edit("num_envs = 2", "num_envs = 2\nstep_mode = \"fast\""),
                "eval.step_mode",
            ),
            (edit("num_envs = 2", "num_envs = 0"), "eval.num_envs"),
            (
                edit("num_envs = 2", "num_envs = 2\n[run]\nreuse = [\"../x\"]"),
                "run.reuse[0]",
            ),
            (
                edit(
                    "num_envs = 2",
                    "num_envs = 2\n[report]\nfigures = [\"pie\"]",
                ),
                "pie",
            ),
            (
                edit("num_envs = 2", "num_envs = 2\n[run]\njobs = 0"),
                "run.jobs",
            ),
            (
                edit("[[demos]]\nname = \"recovery\"\nepisodes = 4\n", ""),
                "demos",
            ),
            (edit("[eval]", "[evaluation]"), "evaluation"),
            (
                edit(
                    "steps = 10",
                    "steps = 10\n[train.per_task.\"planar-peg\"]\nsteps = 3",
                ),
                "planar-peg",
            ),
            (edit("name = \"t\"", "name = \"a/b\""), "name"),
        ];
        for (text, key) in cases {
            let e = err(&text);
            assert!(e.contains(key), "error should name '{key}': {e}");
        }
    }

    #[test]
    fn toml_syntax_errors_name_the_line() {
        let e = err(&edit("steps = 10", "steps = = 10"));
        assert!(e.contains("line "), "{e}");
        let e = err(&edit("[eval]\nepisodes = 2", "[eval]\nepisdes = 2"));
        assert!(e.contains("[eval]") && e.contains("episdes"), "{e}");
    }

    #[test]
    fn per_task_keys_and_adjustments_apply() {
        let text = edit(
            "warmup_fraction = 0.1",
            "warmup_fraction = 0.1\n[train.per_task.\"planar-recall\"]\nsteps = 20",
        );
        let s = parse(&text).unwrap();
        assert!(s
            .cells
            .iter()
            .all(|c| c.train.steps == 20 && c.train.warmup == 2));
        let adj = SpecAdjust {
            tasks: None,
            archs: Some(vec!["sta".into()]),
            seed_offset: 5,
        };
        let s = Spec::parse(GOOD, "x.toml", &adj).unwrap();
        assert_eq!(s.archs, vec![Arch::Sta]);
        assert_eq!(s.train_seeds, vec![5, 6]);
        assert_eq!(s.eval.seeds, vec![1005]);
        assert_eq!(s.demos[0].seed, 5);
        assert!(s.cells.iter().all(|c| c.train.seed >= 5));
    }

    #[test]
    fn eval_variant_names_round_trip() {
        for s in ["full", "masked", "history=0", "history=15"] {
            assert_eq!(EvalVariant::parse(s).unwrap().name(), s);
        }
        assert_eq!(EvalVariant::History(7).file_stem(), "history-7");
        assert!(EvalVariant::parse("history=-1").is_err());
    }
}
