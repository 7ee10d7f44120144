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
