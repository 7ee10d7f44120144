//! Training output: `metrics.jsonl` (one JSON object per logged step, cut back to the
//! checkpoint on resume by truncating at a byte offset: the kept records stay byte for byte
//! as they were written, and a kill at any moment leaves either the old or the cut file)
//! and the training progress on stderr (through crosta-ui).

use crate::error::{io_err, Result};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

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
    /// Opens `dir/metrics.jsonl` keeping the leading complete records with
    /// `step ≤ keep_until`: the file is truncated (one `set_len`, never rewritten) at the end
    /// of the last such line, dropping what was logged after the checkpoint a run resumes
    /// from, a half-written last line, and anything after a line that does not parse.
    /// Returns the log and the kept records. A missing file is created empty.
    pub fn open(dir: &Path, keep_until: usize) -> Result<(MetricsLog, Vec<MetricsRecord>)> {
        let path = dir.join(METRICS_FILE);
        let mut kept = Vec::new();
        let mut keep_bytes = 0u64;
        if path.exists() {
            let bytes = std::fs::read(&path).map_err(|e| io_err(&path, e))?;
            let mut pos = 0usize;
            while let Some(nl) = bytes[pos..].iter().position(|&b| b == b'\n') {
                let line = &bytes[pos..pos + nl];
                match serde_json::from_slice::<MetricsRecord>(line) {
                    Ok(r) if r.step <= keep_until => kept.push(r),
                    _ => break,
                }
                pos += nl + 1;
            }
            keep_bytes = pos as u64;
        }
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| io_err(&path, e))?;
        let len = file.metadata().map_err(|e| io_err(&path, e))?.len();
        if len > keep_bytes {
            file.set_len(keep_bytes)
                .and_then(|_| file.sync_all())
                .map_err(|e| io_err(&path, e))?;
        }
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

/// The trainer's progress on stderr (crosta-ui's bar on a terminal, plain lines in logs):
/// `train step/total` with rate, ETA and the loss.
pub struct Progress {
    enabled: bool,
    start: Instant,
    start_step: usize,
    /// Created at the first update, when the total is known.
    shown: Option<crosta_ui::progress::Progress>,
}

impl Progress {
    /// A progress display (silent when `enabled` is false) for a session starting at `step`.
    pub fn new(enabled: bool, step: usize) -> Progress {
        Progress {
            enabled,
            start: Instant::now(),
            start_step: step,
            shown: None,
        }
    }

    /// Steps per second of this session.
    pub fn rate(&self, step: usize) -> f64 {
        let dt = self.start.elapsed().as_secs_f64();
        if dt > 0.0 {
            step.saturating_sub(self.start_step) as f64 / dt
        } else {
            0.0
        }
    }

    /// Reports step `step` of `total` with the step's loss (display rate-limited by crosta-ui).
    pub fn update(&mut self, step: usize, total: usize, loss: f32) {
        if !self.enabled {
            return;
        }
        let start = self.start_step as u64;
        let shown = self.shown.get_or_insert_with(|| {
            crosta_ui::progress::Progress::new("train", total as u64).resumed_at(start)
        });
        shown.set_message(format!("loss {loss:.5}"));
        shown.set(step as u64);
    }

    /// Ends the display with a final report.
    pub fn finish(&mut self) {
        if let Some(p) = &mut self.shown {
            p.finish("");
        }
    }
}
