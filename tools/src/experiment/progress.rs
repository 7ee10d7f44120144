//! The experiment's single progress line: cells done / total, what each job is doing, elapsed
//! time and ETA. An `indicatif` bar on a terminal; plain lines at most every
//! [`PLAIN_EVERY`] (and when a cell ends) when stderr is not a terminal, so CI logs stay short.

use crosta_ui::progress::fmt_secs;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::collections::BTreeMap;
use std::io::IsTerminal;
use std::time::{Duration, Instant};

/// Interval of the plain progress lines.
pub const PLAIN_EVERY: Duration = Duration::from_secs(15);

/// Progress units per cell.
const UNITS: f64 = 1000.0;

/// Progress over the cells this invocation may run.
pub struct ExperimentProgress {
    bar: ProgressBar,
    tty: bool,
    started: Instant,
    last_plain: Option<Instant>,
    /// Fraction done of each cell that counts (index → fraction).
    fractions: BTreeMap<usize, f64>,
    /// Sum of the fractions when this session started (for the ETA).
    start_sum: f64,
    /// What each job does now.
    stages: BTreeMap<usize, String>,
    /// A stage outside the jobs (collection).
    main_stage: Option<String>,
}

impl ExperimentProgress {
    /// Progress over `fractions` (cell index → fraction already done).
    pub fn new(fractions: BTreeMap<usize, f64>) -> ExperimentProgress {
        let tty = std::io::stderr().is_terminal();
        let len = (fractions.len() as f64 * UNITS) as u64;
        let target = if tty {
            ProgressDrawTarget::stderr_with_hz(4)
        } else {
            ProgressDrawTarget::hidden()
        };
        let bar = ProgressBar::with_draw_target(Some(len), target);
        bar.set_style(
            ProgressStyle::with_template("{bar:24.cyan/blue} {wide_msg}")
                .expect("valid template")
                .progress_chars("=> "),
        );
        let start_sum = fractions.values().sum();
        let mut p = ExperimentProgress {
            bar,
            tty,
            started: Instant::now(),
            last_plain: None,
            fractions,
            start_sum,
            stages: BTreeMap::new(),
            main_stage: None,
        };
        p.redraw(false);
        p
    }

    fn done_cells(&self) -> usize {
        self.fractions.values().filter(|&&f| f >= 1.0).count()
    }

    fn sum(&self) -> f64 {
        self.fractions.values().sum()
    }

    /// Estimated time left from this session's rate (None before any progress).
    pub fn eta(&self) -> Option<Duration> {
        let gained = self.sum() - self.start_sum;
        let left = self.fractions.len() as f64 - self.sum();
        if gained <= 1e-9 {
            return None;
        }
        let secs = self.started.elapsed().as_secs_f64() * left / gained;
        Some(Duration::from_secs_f64(secs.max(0.0)))
    }

    fn line(&self) -> String {
        let mut stages: Vec<&str> = self.main_stage.iter().map(String::as_str).collect();
        stages.extend(self.stages.values().map(String::as_str));
        format!(
            "cells {}/{} · {} · elapsed {} · ETA {}",
            self.done_cells(),
            self.fractions.len(),
            if stages.is_empty() {
                "idle".to_string()
            } else {
                stages.join(" | ")
            },
            fmt_secs(self.started.elapsed().as_secs_f64()),
            self.eta()
                .map_or_else(|| "?".to_string(), |d| fmt_secs(d.as_secs_f64()))
        )
    }

    fn redraw(&mut self, force_plain: bool) {
        self.bar.set_position((self.sum() * UNITS) as u64);
        if self.tty {
            self.bar.set_message(self.line());
        } else if force_plain || self.last_plain.is_none_or(|t| t.elapsed() >= PLAIN_EVERY) {
            self.last_plain = Some(Instant::now());
            eprintln!("[experiment] {}", self.line());
        }
    }

    /// A stage outside the cell jobs (e.g. collection); None clears it.
    pub fn main_stage(&mut self, text: Option<String>) {
        self.main_stage = text;
        self.redraw(false);
    }

    /// Job `job` works on `cell`, `fraction` done.
    pub fn stage(&mut self, job: usize, cell: usize, text: String, fraction: f64) {
        self.stages.insert(job, text);
        if let Some(f) = self.fractions.get_mut(&cell) {
            *f = fraction.clamp(0.0, 1.0);
        }
        self.redraw(false);
    }

    /// Job `job` ended its session on `cell`, leaving it `fraction` done.
    pub fn ended(&mut self, job: usize, cell: usize, fraction: f64) {
        self.stages.remove(&job);
        if let Some(f) = self.fractions.get_mut(&cell) {
            *f = fraction.clamp(0.0, 1.0);
        }
        self.redraw(true);
    }

    /// Prints a log line above the bar.
    pub fn log(&self, msg: &str) {
        if self.tty {
            self.bar.println(msg);
        } else {
            eprintln!("{msg}");
        }
    }

    /// Periodic refresh (plain lines, elapsed time).
    pub fn tick(&mut self) {
        self.redraw(false);
    }

    /// Ends the bar (cleared on a terminal) with one last plain line.
    pub fn finish(&mut self) {
        self.stages.clear();
        self.main_stage = None;
        if self.tty {
            self.bar.finish_and_clear();
        }
        eprintln!("[experiment] {}", self.line());
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eta_needs_progress_and_counts_done_cells() {
        let mut p = ExperimentProgress::new([(0, 1.0), (1, 0.0), (2, 0.5)].into());
        assert_eq!(p.done_cells(), 1);
        assert!(p.eta().is_none());
        p.stage(0, 1, "training".into(), 0.5);
        assert!(p.eta().is_some());
        assert!(p.line().contains("cells 1/3") && p.line().contains("training"));
        p.ended(0, 1, 1.0);
        assert_eq!(p.done_cells(), 2);
        assert!(!p.line().contains("training"));
    }
}
