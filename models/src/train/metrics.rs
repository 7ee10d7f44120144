//! Training output: `metrics.jsonl` (one JSON object per logged step, truncated back to the
//! checkpoint on resume) and the stderr progress line (\r-redrawn on a terminal, else lines).

use crate::error::{io_err, Result};
use serde::{Deserialize, Serialize};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// File name of the metrics log inside a run directory.
pub const METRICS_FILE: &str = "metrics.jsonl";

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsRecord {
    /// Optimizer steps completed (1-based).
    pub step: usize,
    /// Mean training loss over the steps since the previous line.
    pub loss: f64,
    /// Learning rate of this step.
    pub lr: f64,
    /// Gradient norm (before clipping) of this step.
    pub grad_norm: f64,
    /// Training seconds so far (summed over resumed sessions).
    pub elapsed_s: f64,
    /// Validation success rate, when validation ran at this step.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub val_success: Option<f64>,
}

/// Appends records to `metrics.jsonl`.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens `dir/metrics.jsonl` keeping only records with `step ≤ keep_until` (all other
    /// lines, e.g. logged after the checkpoint a run resumes from, are dropped); returns the
    /// log and the kept records.
    pub fn open(dir: &Path, keep_until: usize) -> Result<(MetricsLog, Vec<MetricsRecord>)> {
        let path = dir.join(METRICS_FILE);
        let mut kept = Vec::new();
        if path.exists() {
            let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
            for line in text.lines() {
                if let Ok(r) = serde_json::from_str::<MetricsRecord>(line) {
                    if r.step <= keep_until {
                        kept.push(r);
                    }
                }
            }
        }
        let mut body = String::new();
        for r in &kept {
            body.push_str(&serde_json::to_string(r).expect("record serializes"));
            body.push('\n');
        }
        std::fs::write(&path, body).map_err(|e| io_err(&path, e))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .map_err(|e| io_err(&path, e))?;
        Ok((MetricsLog { path, file }, kept))
    }

    /// Appends one record (flushed).
    pub fn append(&mut self, r: &MetricsRecord) -> Result<()> {
        let mut line = serde_json::to_string(r).expect("record serializes");
        line.push('\n');
        self.file
            .write_all(line.as_bytes())
            .and_then(|_| self.file.flush())
            .map_err(|e| io_err(&self.path, e))
    }
}

/// Reads every record of a `metrics.jsonl` (lines that do not parse are skipped).
pub fn read_metrics(path: &Path) -> Result<Vec<MetricsRecord>> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    Ok(text
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect())
}

/// The stderr progress line: step/total, loss, it/s, ETA.
pub struct Progress {
    enabled: bool,
    tty: bool,
    last: Option<Instant>,
    start: Instant,
    start_step: usize,
    drawn: bool,
}

impl Progress {
    /// A progress line (silent when `enabled` is false) for a session starting at `step`.
    pub fn new(enabled: bool, step: usize) -> Progress {
        Progress {
            enabled,
            tty: std::io::stderr().is_terminal(),
            last: None,
            start: Instant::now(),
            start_step: step,
            drawn: false,
        }
    }

    /// Steps per second of this session.
    pub fn rate(&self, step: usize) -> f64 {
        let dt = self.start.elapsed().as_secs_f64();
        if dt > 0.0 {
            (step - self.start_step) as f64 / dt
        } else {
            0.0
        }
    }

    /// Reports step `step` of `total`; rate-limited (4 Hz on a terminal, every 10 s else).
    pub fn update(&mut self, step: usize, total: usize, loss: f32, force: bool) {
        if !self.enabled {
            return;
        }
        let every = if self.tty {
            Duration::from_millis(250)
        } else {
            Duration::from_secs(10)
        };
        if !force && self.last.is_some_and(|t| t.elapsed() < every) {
            return;
        }
        self.last = Some(Instant::now());
        let rate = self.rate(step);
        let eta = if rate > 0.0 {
            fmt_secs(total.saturating_sub(step) as f64 / rate)
        } else {
            "?".into()
        };
        let msg = format!("train {step}/{total}  loss {loss:.5}  {rate:.2} it/s  ETA {eta}");
        let mut err = std::io::stderr().lock();
        if self.tty {
            let _ = write!(err, "\r\x1b[2K{msg}");
            self.drawn = true;
        } else {
            let _ = writeln!(err, "{msg}");
        }
        let _ = err.flush();
    }

    /// Ends the redrawn line (a newline on a terminal).
    pub fn finish(&mut self) {
        if self.enabled && self.tty && self.drawn {
            eprintln!();
            self.drawn = false;
        }
    }
}

/// `1h02m`, `3m05s`, `12s`.
fn fmt_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}
