//! `crosta experiment status`: a table of every cell (done / partial with its step or
//! evaluations / pending / stale), the core-seconds spent so far and an estimate of what is
//! left, from the measured seconds per training step and per evaluation; pending cells that
//! `[run] reuse` will copy from another experiment are marked and not counted as training.

use super::reuse;
use super::spec::Spec;
use super::state::{cell_state, CellState, Status};
use crosta_ui::progress::fmt_secs;
use std::fmt::Write;
use std::path::Path;

/// The status text of `spec`'s cells in `out`.
pub fn render(spec: &Spec, out: &Path) -> String {
    let states: Vec<CellState> = spec
        .cells
        .iter()
        .map(|c| cell_state(spec, out, c))
        .collect();
    let width = spec
        .cells
        .iter()
        .map(|c| c.id().len())
        .max()
        .unwrap_or(4)
        .max(4);
    let sources = reuse::sources(spec, out, &[]);
    let copyable: Vec<bool> = spec
        .cells
        .iter()
        .zip(&states)
        .map(|(c, st)| st.train.is_none() && reuse::find_trained(spec, c, &sources).is_some())
        .collect();
    let mut s = String::new();
    let _ = writeln!(s, "{:<width$}  {:<28}  {:>10}", "cell", "state", "core-s");
    let (mut done, mut partial, mut pending) = (0, 0, 0);
    for ((c, st), &copy) in spec.cells.iter().zip(&states).zip(&copyable) {
        let state = match &st.status {
            _ if copy => {
                pending += 1;
                "pending (trained copy found)".to_string()
            }
            Status::Done => {
                done += 1;
                "done".to_string()
            }
            Status::Training { step, steps, .. } => {
                partial += 1;
                format!("partial: step {step}/{steps}")
            }
            Status::Evaluating { done: d, total } => {
                partial += 1;
                format!("partial: evaluated {d}/{total}")
            }
            Status::Pending => {
                pending += 1;
                "pending".to_string()
            }
            Status::Stale => {
                pending += 1;
                "pending (settings changed)".to_string()
            }
        };
        let _ = writeln!(
            s,
            "{:<width$}  {:<28}  {:>10.0}",
            c.id(),
            state,
            st.core_seconds()
        );
    }
    let spent: f64 = states.iter().map(CellState::core_seconds).sum();
    let _ = writeln!(
        s,
        "\n{done} done, {partial} partial, {pending} pending of {}; {:.0} core-seconds spent ({}).",
        spec.cells.len(),
        spent,
        fmt_secs(spent)
    );
    let copies = copyable.iter().filter(|&&c| c).count();
    if copies > 0 {
        let _ = writeln!(
            s,
            "{copies} cell(s) will be copied from {} (same settings; `[run] reuse`), not trained.",
            sources
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let _ = writeln!(s, "{}", estimate(spec, &states, &copyable));
    s
}

/// "About N core-seconds left" from the finished cells' per-step and per-evaluation costs.
fn estimate(spec: &Spec, states: &[CellState], copyable: &[bool]) -> String {
    let (mut train_s, mut train_steps, mut eval_s, mut evals) = (0.0, 0usize, 0.0, 0usize);
    for st in states {
        if let Some(t) = &st.train {
            train_s += t.train_seconds * t.threads as f64;
            train_steps += t.steps;
        }
        for e in st.evals.values() {
            if let Some(r) = &e.result {
                eval_s += r.wall_seconds * e.threads as f64;
                evals += 1;
            }
        }
    }
    if train_steps == 0 {
        return "Estimate of what is left: unknown until a cell has finished training.".into();
    }
    let per_step = train_s / train_steps as f64;
    let per_eval = if evals > 0 {
        eval_s / evals as f64
    } else {
        0.0
    };
    let n_variants = spec.eval_variants.len();
    let mut left = 0.0;
    for ((c, st), &copy) in spec.cells.iter().zip(states).zip(copyable) {
        let (steps_left, evals_left) = match &st.status {
            Status::Done => (0, 0),
            _ if copy => (0, n_variants),
            Status::Training { step, steps, .. } => (steps.saturating_sub(*step), n_variants),
            Status::Evaluating { done, total } => (0, total - done),
            Status::Pending | Status::Stale => (c.train.steps, n_variants),
        };
        left += steps_left as f64 * per_step + evals_left as f64 * per_eval;
    }
    let threads = spec
        .run
        .threads
        .unwrap_or_else(rayon::current_num_threads)
        .max(1);
    format!(
        "Estimate of what is left: {left:.0} core-seconds (≈ {} wall on {threads} threads; {:.3} core-s per training step, {:.0} core-s per evaluation, collection not included).",
        fmt_secs(left / threads as f64),
        per_step,
        per_eval
    )
}
