//! The paper's figures from an experiment's results, chosen by `[report] figures`:
//! `main` (grouped bars per task: archs, mean ± std, per-seed dots), `masking` (trained with /
//! without temporal masking × full / masked inference), `history` (success vs inference K, with
//! reference policies trained at K), `teaser` (successful-only vs recovery-rich demos).
//! Drawn with `crosta_ui::plot`; a figure without the data it needs is skipped with a note.

use super::results::{Group, Results};
use super::spec::{EvalVariant, Figure, Spec};
use crate::experiment::cell::task_dir_name;
use anyhow::Result;
use crosta_ui::plot::{grouped_bars, line_chart, Bar, BarGroup, Series};
use std::path::Path;

/// What a figure shows before it is drawn (kept separate so tests can check the data).
#[derive(Clone, Debug, PartialEq)]
pub enum FigureData {
    /// Grouped bars.
    Bars {
        /// Output file name.
        file: String,
        /// Title.
        title: String,
        /// Groups on x.
        groups: Vec<BarGroup>,
    },
    /// Lines over x.
    Lines {
        /// Output file name.
        file: String,
        /// Title.
        title: String,
        /// x-axis label.
        x_label: String,
        /// One line per series.
        series: Vec<Series>,
    },
}

impl FigureData {
    /// The output file name.
    pub fn file(&self) -> &str {
        match self {
            FigureData::Bars { file, .. } | FigureData::Lines { file, .. } => file,
        }
    }
}

/// A bar (in %) from a group's summary; None without results.
fn bar(label: &str, g: &Group) -> Option<Bar> {
    let s = g.summary.as_ref()?;
    Some(Bar {
        label: label.to_string(),
        mean: 100.0 * s.mean,
        err: (s.per_seed.len() > 1).then_some(100.0 * s.std),
        points: s.per_seed.iter().map(|v| 100.0 * v).collect(),
    })
}

fn find<'a>(
    r: &'a Results,
    task: &str,
    demo: &str,
    variant: &str,
    arch: &str,
    eval: &str,
) -> Option<&'a Group> {
    r.groups.iter().find(|g| {
        g.task == task
            && g.demo == demo
            && g.train_variant == variant
            && g.arch == arch
            && g.eval_variant == eval
    })
}

/// Keeps only groups with at least one bar.
fn non_empty(groups: Vec<BarGroup>) -> Vec<BarGroup> {
    groups.into_iter().filter(|g| !g.bars.is_empty()).collect()
}

/// `main`: per task a group of one bar per arch (first demo, first train variant, first eval
/// variant: the spec's headline setting).
fn main_figure(spec: &Spec, r: &Results) -> Option<FigureData> {
    let (demo, variant) = (&spec.demos[0].name, &spec.train_variants[0].name);
    let ev = spec.eval_variants[0].name();
    let groups = spec
        .tasks
        .iter()
        .map(|t| BarGroup {
            label: t.clone(),
            bars: spec
                .archs
                .iter()
                .filter_map(|a| {
                    find(r, t, demo, variant, a.name(), &ev).and_then(|g| bar(a.name(), g))
                })
                .collect(),
        })
        .collect();
    let groups = non_empty(groups);
    (!groups.is_empty()).then(|| FigureData::Bars {
        file: "main.png".into(),
        title: format!(
            "{}: success per task (demo {demo}, train {variant}, eval {ev})",
            spec.name
        ),
        groups,
    })
}

/// `masking`: per task, groups arch × train variant, bars full / masked inference.
fn masking_figures(spec: &Spec, r: &Results) -> Vec<FigureData> {
    let has = |v: EvalVariant| spec.eval_variants.contains(&v);
    if !has(EvalVariant::Full) || !has(EvalVariant::Masked) {
        return Vec::new();
    }
    let demo = &spec.demos[0].name;
    let mut out = Vec::new();
    for t in &spec.tasks {
        let mut groups = Vec::new();
        for a in &spec.archs {
            for v in &spec.train_variants {
                let bars = ["full", "masked"]
                    .iter()
                    .filter_map(|ev| {
                        find(r, t, demo, &v.name, a.name(), ev)
                            .and_then(|g| bar(&format!("{ev} inference"), g))
                    })
                    .collect();
                groups.push(BarGroup {
                    label: format!("{} ({})", a.name(), v.name),
                    bars,
                });
            }
        }
        let groups = non_empty(groups);
        if !groups.is_empty() {
            out.push(FigureData::Bars {
                file: format!("masking-{}.png", task_dir_name(t)),
                title: format!("{t}: trained with / without temporal masking × inference"),
                groups,
            });
        }
    }
    out
}

/// `history`: per task, success vs inference K for each arch's longest-history variant (from
/// its `history=K` evaluations and its `full` one at the trained k), plus one "trained at K"
/// series per arch from the other variants' `full` evaluations at their trained k.
fn history_figures(spec: &Spec, r: &Results) -> Vec<FigureData> {
    let demo = &spec.demos[0].name;
    let mut out = Vec::new();
    for t in &spec.tasks {
        let mut series = Vec::new();
        for a in &spec.archs {
            let trained_k = |variant: &str| {
                spec.cells
                    .iter()
                    .find(|c| c.task == *t && c.arch == *a && c.variant == variant)
                    .map(|c| c.model.history)
            };
            let Some(main) = spec
                .train_variants
                .iter()
                .max_by_key(|v| trained_k(&v.name).unwrap_or(0))
            else {
                continue;
            };
            let main_k = trained_k(&main.name).unwrap_or(0);
            let point = |g: Option<&Group>, k: usize| {
                g.and_then(|g| g.summary.as_ref()).map(|s| {
                    (
                        k as f64,
                        100.0 * s.mean,
                        (s.per_seed.len() > 1).then_some(100.0 * s.std),
                    )
                })
            };
            let mut inference: Vec<(f64, f64, Option<f64>)> = spec
                .eval_variants
                .iter()
                .filter_map(|ev| match ev {
                    EvalVariant::History(k) if *k <= main_k => {
                        point(find(r, t, demo, &main.name, a.name(), &ev.name()), *k)
                    }
                    _ => None,
                })
                .collect();
            // A policy at its own trained k: its `history=k` evaluation, else its `full` one.
            let at_own_k = |variant: &str, k: usize| {
                point(
                    find(r, t, demo, variant, a.name(), &format!("history={k}")),
                    k,
                )
                .or_else(|| point(find(r, t, demo, variant, a.name(), "full"), k))
            };
            if !inference.iter().any(|p| p.0 == main_k as f64) {
                inference.extend(at_own_k(&main.name, main_k));
            }
            let mut reference: Vec<(f64, f64, Option<f64>)> = spec
                .train_variants
                .iter()
                .filter(|v| v.name != main.name)
                .filter_map(|v| {
                    let k = trained_k(&v.name)?;
                    (k < main_k).then(|| at_own_k(&v.name, k)).flatten()
                })
                .collect();
            for (pts, label) in [
                (
                    &mut inference,
                    format!("{} trained at k={main_k}", a.name()),
                ),
                (&mut reference, format!("{} trained at K", a.name())),
            ] {
                pts.sort_by(|x, y| x.0.total_cmp(&y.0));
                if !pts.is_empty() {
                    series.push(Series {
                        label,
                        points: pts.clone(),
                    });
                }
            }
        }
        if series.iter().any(|s| s.points.len() > 1) {
            out.push(FigureData::Lines {
                file: format!("history-{}.png", task_dir_name(t)),
                title: format!("{t}: success vs inference history K"),
                x_label: "inference history K (steps)".into(),
                series,
            });
        }
    }
    out
}

/// `teaser`: per task, one group per arch with a bar per demonstration setting (eval full).
fn teaser_figures(spec: &Spec, r: &Results) -> Vec<FigureData> {
    if spec.demos.len() < 2 {
        return Vec::new();
    }
    let variant = &spec.train_variants[0].name;
    let ev = spec.eval_variants[0].name();
    let mut out = Vec::new();
    for t in &spec.tasks {
        let groups = spec
            .archs
            .iter()
            .map(|a| BarGroup {
                label: a.name().to_string(),
                bars: spec
                    .demos
                    .iter()
                    .filter_map(|d| {
                        let label = if d.success_only {
                            format!("{} (successful only)", d.name)
                        } else {
                            d.name.clone()
                        };
                        find(r, t, &d.name, variant, a.name(), &ev).and_then(|g| bar(&label, g))
                    })
                    .collect(),
            })
            .collect();
        let groups = non_empty(groups);
        if !groups.is_empty() {
            out.push(FigureData::Bars {
                file: format!("teaser-{}.png", task_dir_name(t)),
                title: format!("{t}: demonstrations (eval {ev})"),
                groups,
            });
        }
    }
    out
}

/// The data of every figure the spec asks for; the second list names figures that have no
/// data yet (or cannot be drawn from this spec), with the reason.
pub fn figure_data(spec: &Spec, r: &Results) -> (Vec<FigureData>, Vec<String>) {
    let mut figs = Vec::new();
    let mut notes = Vec::new();
    for f in &spec.report.figures {
        let made: Vec<FigureData> = match f {
            Figure::Main => main_figure(spec, r).into_iter().collect(),
            Figure::Masking => masking_figures(spec, r),
            Figure::History => history_figures(spec, r),
            Figure::Teaser => teaser_figures(spec, r),
        };
        if made.is_empty() {
            notes.push(format!(
                "{f:?} figure: no data yet (or the spec lacks what it needs: masking needs eval variants full and masked, history needs history=K evaluations, teaser needs two demo settings)"
            ).to_lowercase());
        }
        figs.extend(made);
    }
    (figs, notes)
}

/// Draws `figs` into `out`; returns the files written.
pub fn draw(out: &Path, figs: &[FigureData]) -> Result<Vec<String>> {
    let mut files = Vec::new();
    for f in figs {
        let path = out.join(f.file());
        match f {
            FigureData::Bars { title, groups, .. } => {
                grouped_bars(&path, title, "success rate (%)", 100.0, groups)?
            }
            FigureData::Lines {
                title,
                x_label,
                series,
                ..
            } => line_chart(&path, title, x_label, "success rate (%)", series, false)?,
        }
        files.push(f.file().to_string());
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::super::records::{EvalRecord, EvalResult};
    use super::super::results::{groups, CellResult, Results};
    use super::super::spec::SpecAdjust;
    use super::super::state::Status;
    use super::*;
    use serde_json::Value;

    /// A history + masking + teaser spec with every figure; the task id is never run.
    const SPEC: &str = r#"
name = "f"
tasks = ["planar-recall"]
archs = ["sta", "nohist"]
train_seeds = [0, 1]
[model]
history = 3
[[demos]]
name = "recovery"
episodes = 1
[[demos]]
name = "clean"
episodes = 1
success_only = true
[train]
steps = 1
[[train_variants]]
name = "k3"
[[train_variants]]
name = "k1"
model.history = 1
[eval]
episodes = 10
variants = ["full", "masked", "history=3", "history=1", "history=0"]
[report]
figures = ["main", "masking", "history", "teaser"]
"#;

    /// Fabricated success: a function of the cell and variant, so every point is checkable.
    fn rate(arch: &str, demo: &str, variant: &str, seed: u64, ev: &str) -> f64 {
        let base = if arch == "sta" { 0.5 } else { 0.2 };
        let demo_shift = if demo == "clean" { -0.1 } else { 0.0 };
        let k_shift = if variant == "k1" { -0.1 } else { 0.0 };
        let ev_shift = match ev {
            "masked" => -0.2,
            "history=1" => -0.05,
            "history=0" => -0.15,
            _ => 0.0,
        };
        base + demo_shift + k_shift + ev_shift + 0.1 * seed as f64
    }

    fn results(spec: &Spec) -> Results {
        let cells: Vec<CellResult> = spec
            .cells
            .iter()
            .map(|c| {
                let evals = spec
                    .eval_variants
                    .iter()
                    .map(|v| {
                        let ev = v.name();
                        let skip = matches!(v, EvalVariant::History(k) if *k > c.model.history);
                        let r = rate(c.arch.name(), &c.demo, &c.variant, c.seed, &ev);
                        let record = EvalRecord {
                            variant: ev.clone(),
                            settings: Value::Null,
                            skipped: skip.then(|| "K > k".to_string()),
                            result: (!skip).then(|| EvalResult {
                                success_rate: r,
                                successes: (r * 10.0).round() as usize,
                                episodes: 10,
                                per_seed: vec![(1000, r)],
                                grasp_rate: 0.0,
                                failure_counts: Default::default(),
                                mean_episode_len: 1.0,
                                history: 0,
                                policy_us_per_step: 0.0,
                                env_us_per_step: 0.0,
                                wall_seconds: 0.0,
                            }),
                            threads: 1,
                        };
                        (ev, record)
                    })
                    .collect();
                CellResult {
                    id: c.id(),
                    task: c.task.clone(),
                    demo: c.demo.clone(),
                    train_variant: c.variant.clone(),
                    arch: c.arch.name().into(),
                    seed: c.seed,
                    status: Status::Done,
                    train: None,
                    evals,
                    settings: None,
                }
            })
            .collect();
        let mut r: Results = serde_json::from_value(serde_json::json!({
            "experiment": "f", "description": "", "spec_file": "f.toml", "spec": null,
            "machine": {"git_commit": "x", "cpu_model": "x", "isa": "x", "threads": 1},
            "sessions": [], "total_wall_seconds": 0.0, "complete": true, "cells_total": 0,
            "cells_done": 0, "missing_cells": [], "cells": [], "groups": []
        }))
        .unwrap();
        r.groups = groups(spec, &cells);
        r.cells = cells;
        r
    }

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-9
    }

    #[test]
    fn figure_data_follows_the_results_and_draws() {
        let spec = Spec::parse(SPEC, "f.toml", &SpecAdjust::default()).unwrap();
        let r = results(&spec);
        let (figs, notes) = figure_data(&spec, &r);
        assert!(notes.is_empty(), "{notes:?}");
        let files: Vec<&str> = figs.iter().map(FigureData::file).collect();
        assert_eq!(
            files,
            [
                "main.png",
                "masking-planar-recall.png",
                "history-planar-recall.png",
                "teaser-planar-recall.png"
            ]
        );
        // main: sta over seeds 0.5, 0.6 → 55 ± std, with both seeds as dots.
        let FigureData::Bars { groups: g, .. } = &figs[0] else {
            panic!()
        };
        let sta = &g[0].bars[0];
        assert_eq!(
            (g[0].label.as_str(), sta.label.as_str()),
            ("planar-recall", "sta")
        );
        assert!(close(sta.mean, 55.0) && close(sta.points[1], 60.0));
        assert!(close(sta.err.unwrap(), 100.0 * (0.005f64).sqrt()));
        // masking: groups arch × variant, bars full then masked (20 points lower).
        let FigureData::Bars { groups: g, .. } = &figs[1] else {
            panic!()
        };
        assert_eq!(g.len(), 4);
        assert_eq!(g[1].label, "sta (k1)");
        assert!(close(g[1].bars[0].mean - g[1].bars[1].mean, 20.0));
        // history: sta trained at k=3 evaluated at K = 0, 1, 3; reference trained at K = 1.
        let FigureData::Lines { series, .. } = &figs[2] else {
            panic!()
        };
        let inf = series
            .iter()
            .find(|s| s.label == "sta trained at k=3")
            .unwrap();
        let xs: Vec<f64> = inf.points.iter().map(|p| p.0).collect();
        assert_eq!(xs, [0.0, 1.0, 3.0]);
        assert!(close(inf.points[0].1, 100.0 * (0.55 - 0.15)));
        let refs = series
            .iter()
            .find(|s| s.label == "sta trained at K")
            .unwrap();
        assert_eq!(refs.points.len(), 1);
        assert!(
            close(refs.points[0].0, 1.0) && close(refs.points[0].1, 100.0 * (0.55 - 0.1 - 0.05))
        );
        // nohist (k = 0) has only its own point; no reference line.
        assert!(series.iter().all(|s| s.label != "nohist trained at K"));
        // teaser: per arch, recovery-rich above successful-only by 10 points.
        let FigureData::Bars { groups: g, .. } = &figs[3] else {
            panic!()
        };
        assert_eq!(g[0].bars[1].label, "clean (successful only)");
        assert!(close(g[0].bars[0].mean - g[0].bars[1].mean, 10.0));

        let dir = tempfile::tempdir().unwrap();
        let written = draw(dir.path(), &figs).unwrap();
        assert_eq!(written.len(), 4);
        for f in written {
            let file = std::fs::File::open(dir.path().join(&f)).unwrap();
            let info = png::Decoder::new(std::io::BufReader::new(file))
                .read_info()
                .unwrap();
            assert_eq!((info.info().width, info.info().height), (960, 600), "{f}");
        }
    }

    #[test]
    fn figures_without_data_are_noted_not_drawn() {
        let spec = Spec::parse(SPEC, "f.toml", &SpecAdjust::default()).unwrap();
        let mut r = results(&spec);
        r.groups.iter_mut().for_each(|g| g.summary = None);
        let (figs, notes) = figure_data(&spec, &r);
        assert!(figs.is_empty());
        assert_eq!(notes.len(), 4);
    }
}
