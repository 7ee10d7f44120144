//! `report.md`: per (task, demo, train variant, eval variant) the success of every arch over
//! training seeds — mean ± std, 95% interval (which kind), per-seed values, STA vs each rival
//! ("within noise" when the intervals overlap) — plus datasets, training, settings, commit,
//! CPU and wall time. A report with cells missing is marked PARTIAL and lists them.

use super::results::{Group, Results};
use super::stats::{IntervalMethod, Verdict};
use crosta_models::data::DatasetStats;
use crosta_ui::progress::fmt_secs;
use std::fmt::Write;

fn pct(x: f64) -> String {
    format!("{:.1}", 100.0 * x)
}

fn verdict(g: &Group) -> &'static str {
    match g.sta_versus {
        Some(Verdict::WithinNoise) => "within noise",
        Some(Verdict::Higher) => "STA higher",
        Some(Verdict::Lower) => "STA lower",
        None => "–",
    }
}

fn mean_std(g: &Group) -> String {
    match &g.summary {
        Some(s) => format!("{} ± {}", pct(s.mean), pct(s.std)),
        None => match &g.skipped {
            Some(_) => "skipped".into(),
            None => "–".into(),
        },
    }
}

/// The report text.
pub fn render(r: &Results) -> String {
    let mut s = String::new();
    let partial = if r.complete { "" } else { " (PARTIAL)" };
    let _ = writeln!(s, "# Experiment `{}`{partial}\n", r.experiment);
    if !r.description.is_empty() {
        let _ = writeln!(s, "{}\n", r.description.trim());
    }
    let jobs: Vec<String> = r
        .sessions
        .iter()
        .map(|x| format!("{}×{}", x.jobs, x.threads_per_job))
        .collect();
    // The code that produced the cells is the sessions' commits (HEAD may have moved since).
    let mut commits: Vec<&str> = r.sessions.iter().map(|x| x.git_commit.as_str()).collect();
    commits.dedup();
    let commits = if commits.is_empty() {
        r.machine.git_commit.clone()
    } else {
        commits.join("`, `")
    };
    // The CPUs the cells ran on: a study may move between machines.
    let mut cpus: Vec<(String, usize)> = Vec::new();
    for x in &r.sessions {
        let name = x.cpu.clone().unwrap_or_else(|| "not recorded".into());
        match cpus.iter_mut().find(|(c, _)| *c == name) {
            Some(e) => e.1 += 1,
            None => cpus.push((name, 1)),
        }
    }
    let cpu = if cpus.is_empty() {
        format!("CPU {} ({})", r.machine.cpu_model, r.machine.isa)
    } else {
        let per: Vec<String> = cpus
            .iter()
            .map(|(c, n)| format!("{c} in {n} session(s)"))
            .collect();
        format!(
            "CPU {}; report written on {} ({})",
            per.join(", "),
            r.machine.cpu_model,
            r.machine.isa
        )
    };
    let _ = writeln!(
        s,
        "Spec `{}`; commit `{}`; {}, {} threads; {} session(s) (jobs × threads: {}), \
         total wall time {}.\n",
        r.spec_file,
        commits,
        cpu,
        r.machine.threads,
        r.sessions.len(),
        if jobs.is_empty() {
            "–".into()
        } else {
            jobs.join(", ")
        },
        fmt_secs(r.total_wall_seconds)
    );
    if !r.complete {
        let _ = writeln!(
            s,
            "**PARTIAL**: {} of {} cells are not done; their numbers are missing below:\n",
            r.missing_cells.len(),
            r.cells_total
        );
        for id in &r.missing_cells {
            let _ = writeln!(s, "- `{id}`");
        }
        s.push('\n');
    }
    let _ = writeln!(
        s,
        "Success rates in %, over training seeds. Interval: 95%, `t` = Student t over the \
         per-seed rates, `Wilson` = Wilson score interval of the pooled episodes (one seed). \
         \"within noise\": STA's interval and the rival's overlap, so neither is claimed better.\n"
    );
    overview(&mut s, r);
    details(&mut s, r);
    datasets(&mut s, r);
    training(&mut s, r);
    let _ = writeln!(
        s,
        "## Settings (resolved spec)\n\n```json\n{}\n```",
        serde_json::to_string_pretty(&r.spec).unwrap_or_default()
    );
    s
}

/// Distinct values in first-seen order.
fn distinct<T: PartialEq>(it: impl Iterator<Item = T>) -> Vec<T> {
    let mut v: Vec<T> = Vec::new();
    for x in it {
        if !v.contains(&x) {
            v.push(x);
        }
    }
    v
}

/// A group's table: (task, demo, train variant).
fn row_key(g: &Group) -> (&str, &str, &str) {
    (&g.task, &g.demo, &g.train_variant)
}

/// One table per eval variant: rows (task, demo, train variant), columns archs, mean ± std.
fn overview(s: &mut String, r: &Results) {
    let archs = distinct(r.groups.iter().map(|g| g.arch.as_str()));
    for ev in distinct(r.groups.iter().map(|g| g.eval_variant.as_str())) {
        let _ = writeln!(s, "## Overview: eval `{ev}` (mean ± std)\n");
        let _ = write!(s, "| task | demo | train variant |");
        for a in &archs {
            let _ = write!(s, " {a} |");
        }
        let _ = write!(s, "\n|---|---|---|");
        for _ in &archs {
            s.push_str("---|");
        }
        s.push('\n');
        let rows: Vec<&Group> = r.groups.iter().filter(|g| g.eval_variant == ev).collect();
        for key in distinct(rows.iter().map(|g| row_key(g))) {
            let _ = write!(s, "| {} | {} | {} |", key.0, key.1, key.2);
            for a in &archs {
                let cell = rows
                    .iter()
                    .find(|g| row_key(g) == key && g.arch == *a)
                    .map_or("–".to_string(), |g| mean_std(g));
                let _ = write!(s, " {cell} |");
            }
            s.push('\n');
        }
        s.push('\n');
    }
}

fn details(s: &mut String, r: &Results) {
    let _ = writeln!(s, "## Details\n");
    let same_table =
        |a: &Group, b: &Group| row_key(a) == row_key(b) && a.eval_variant == b.eval_variant;
    for table in r.groups.chunk_by(same_table) {
        let g0 = &table[0];
        let _ = writeln!(
            s,
            "### {} · demo `{}` · train `{}` · eval `{}`\n\n\
             | arch | mean ± std | 95% interval | per seed | seeds | STA vs |\n|---|---|---|---|---|---|",
            g0.task, g0.demo, g0.train_variant, g0.eval_variant
        );
        for g in table {
            let (interval, seeds) = match &g.summary {
                Some(x) => (
                    format!(
                        "[{}, {}] {}",
                        pct(x.low),
                        pct(x.high),
                        match x.method {
                            IntervalMethod::T => "t",
                            IntervalMethod::Wilson => "Wilson",
                        }
                    ),
                    x.per_seed
                        .iter()
                        .map(|v| pct(*v))
                        .collect::<Vec<_>>()
                        .join(", "),
                ),
                None => (g.skipped.clone().unwrap_or_else(|| "–".into()), "–".into()),
            };
            let _ = writeln!(
                s,
                "| {} | {} | {interval} | {seeds} | {}/{} | {} |",
                g.arch,
                mean_std(g),
                g.seeds_done.len(),
                g.seeds_total,
                verdict(g)
            );
        }
        s.push('\n');
    }
}

fn datasets(s: &mut String, r: &Results) {
    let _ = writeln!(
        s,
        "## Datasets\n\n| task | demo | episodes | steps | expert success | perturbed steps | episodes with recovery |\n|---|---|---|---|---|---|---|"
    );
    // One row per distinct dataset. A setting collected again (a new machine, its output
    // directory lost) should give the same data; where it did not, both rows are shown with
    // the cells that trained on each.
    let mut seen: Vec<(&str, &str, &DatasetStats, Vec<String>)> = Vec::new();
    for c in &r.cells {
        let Some(t) = &c.train else { continue };
        let leaf = format!("{}/s{}", c.arch, c.seed);
        match seen
            .iter_mut()
            .find(|(task, demo, d, _)| *task == c.task && *demo == c.demo && **d == t.dataset)
        {
            Some(row) => row.3.push(leaf),
            None => seen.push((c.task.as_str(), c.demo.as_str(), &t.dataset, vec![leaf])),
        }
    }
    let mut differing = Vec::new();
    for (task, demo, d, cells) in &seen {
        let again = seen.iter().filter(|x| x.0 == *task && x.1 == *demo).count() > 1;
        let _ = writeln!(
            s,
            "| {} | {}{} | {} | {} | {}% | {}% | {}% |",
            task,
            demo,
            if again {
                format!(" (cells {})", cells.join(", "))
            } else {
                String::new()
            },
            d.episodes,
            d.steps,
            pct(d.expert_success_rate),
            pct(d.perturbed_step_fraction),
            pct(d.recovery_episode_fraction)
        );
        if again && !differing.contains(&(task, demo)) {
            differing.push((task, demo));
        }
    }
    for (task, demo) in differing {
        let _ = writeln!(
            s,
            "\n{task} / {demo} was collected more than once with the same settings and the \
             datasets differ (collected on another machine?); the rows say which cells trained \
             on which."
        );
    }
    s.push('\n');
}

fn training(s: &mut String, r: &Results) {
    let _ = writeln!(
        s,
        "## Training and evaluation per cell\n\n| cell | steps | final loss | best validation (step) | train time | eval (variant: success %, grasp %) |\n|---|---|---|---|---|---|"
    );
    for c in &r.cells {
        let Some(t) = &c.train else {
            let _ = writeln!(s, "| `{}` | not trained | | | | |", c.id);
            continue;
        };
        let best = match (t.best_val_success, t.best_val_step) {
            (Some(v), Some(k)) => format!("{}% ({k})", pct(v)),
            _ => "–".into(),
        };
        let evals: Vec<String> = c
            .evals
            .iter()
            .map(|(k, e)| match &e.result {
                Some(x) => format!("{k}: {}, {}", pct(x.success_rate), pct(x.grasp_rate)),
                None => format!("{k}: skipped"),
            })
            .collect();
        let _ = writeln!(
            s,
            "| `{}` | {} | {:.4} | {best} | {} | {} |",
            c.id,
            t.steps,
            t.final_loss,
            fmt_secs(t.train_seconds),
            evals.join("; ")
        );
    }
    s.push('\n');
}
