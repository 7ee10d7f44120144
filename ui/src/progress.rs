//! Progress of a long loop (training steps, collected episodes): on a terminal an `indicatif`
//! bar with rate and ETA redrawn in place; when stderr is not a terminal (CI, a log file)
//! plain lines, the first at once, then at most one per [`LINE_INTERVAL`], and one at the end,
//! so logs stay readable.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

/// Least time between two plain lines.
pub const LINE_INTERVAL: Duration = Duration::from_secs(5);
/// Plain lines show a rate and ETA only once this much time has passed.
pub const MIN_RATE_TIME: Duration = Duration::from_secs(1);

/// Where the progress goes.
enum Sink {
    /// Nothing is shown.
    Hidden,
    /// A terminal bar.
    Bar(ProgressBar),
    /// Plain lines into `out`, at most one per `every` (plus the final one).
    Lines {
        out: Box<dyn Write + Send>,
        every: Duration,
        last: Option<Instant>,
    },
}

/// A progress bar / counter of `done` out of `total` units (`total` 0: unknown, a counter).
pub struct Progress {
    label: String,
    total: u64,
    done: u64,
    /// Units already done when this session started (resumed work): the rate counts only
    /// what follows.
    start_done: u64,
    start: Instant,
    message: String,
    finished: bool,
    sink: Sink,
}

impl Progress {
    /// Progress on stderr: a bar on a terminal, plain lines otherwise.
    pub fn new(label: &str, total: u64) -> Progress {
        if std::io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(
                (total > 0).then_some(total),
                ProgressDrawTarget::stderr_with_hz(4),
            );
            bar.set_style(bar_style(total > 0));
            bar.set_prefix(label.to_string());
            Progress::with_sink(label, total, Sink::Bar(bar))
        } else {
            Progress::lines(label, total, Box::new(std::io::stderr()), LINE_INTERVAL)
        }
    }

    /// Progress that shows nothing (e.g. `--quiet`); still counts, for [`Progress::rate`].
    pub fn hidden(label: &str, total: u64) -> Progress {
        Progress::with_sink(label, total, Sink::Hidden)
    }

    /// Plain lines into `out`, at most one per `every` besides the first and the final one.
    pub fn lines(label: &str, total: u64, out: Box<dyn Write + Send>, every: Duration) -> Progress {
        let sink = Sink::Lines {
            out,
            every,
            last: None,
        };
        Progress::with_sink(label, total, sink)
    }

    fn with_sink(label: &str, total: u64, sink: Sink) -> Progress {
        Progress {
            label: label.to_string(),
            total,
            done: 0,
            start_done: 0,
            start: Instant::now(),
            message: String::new(),
            finished: false,
            sink,
        }
    }

    /// Starts from `done` units finished earlier (a resumed run); nothing is printed.
    pub fn resumed_at(mut self, done: u64) -> Progress {
        self.done = done;
        self.start_done = done;
        if let Sink::Bar(bar) = &self.sink {
            bar.set_position(done);
            bar.reset_eta();
        }
        self
    }

    /// Units done so far.
    pub fn done(&self) -> u64 {
        self.done
    }

    /// Units per second since this session started.
    pub fn rate(&self) -> f64 {
        let secs = self.start.elapsed().as_secs_f64();
        if secs > 0.0 {
            self.done.saturating_sub(self.start_done) as f64 / secs
        } else {
            0.0
        }
    }

    /// Reports `done` units finished.
    pub fn set(&mut self, done: u64) {
        self.done = done;
        match &mut self.sink {
            Sink::Hidden => {}
            Sink::Bar(bar) => bar.set_position(done),
            Sink::Lines { every, last, .. } => {
                if last.is_none_or(|t| t.elapsed() >= *every) {
                    self.write_line();
                }
            }
        }
    }

    /// Sets the text shown after the counts (e.g. the current loss).
    pub fn set_message(&mut self, msg: impl Into<String>) {
        self.message = msg.into();
        if let Sink::Bar(bar) = &self.sink {
            bar.set_message(self.message.clone());
        }
    }

    /// Prints `line` on its own (above the bar on a terminal).
    pub fn println(&mut self, line: &str) {
        match &mut self.sink {
            Sink::Hidden => {}
            Sink::Bar(bar) => bar.println(line),
            Sink::Lines { out, .. } => {
                let _ = writeln!(out, "{line}");
                let _ = out.flush();
            }
        }
    }

    /// Ends the progress with a last report followed by `msg` (may be empty); later calls do
    /// nothing.
    pub fn finish(&mut self, msg: &str) {
        if self.finished {
            return;
        }
        self.finished = true;
        if !msg.is_empty() {
            self.message = msg.to_string();
        }
        match &self.sink {
            Sink::Hidden => {}
            Sink::Bar(bar) => bar.finish_with_message(self.message.clone()),
            Sink::Lines { .. } => self.write_line(),
        }
    }

    /// Writes the plain line and notes when.
    fn write_line(&mut self) {
        let line = self.plain_line();
        if let Sink::Lines { out, last, .. } = &mut self.sink {
            let _ = writeln!(out, "{line}");
            let _ = out.flush();
            *last = Some(Instant::now());
        }
    }

    /// `label: done/total (pct%), rate/s, ETA, elapsed, message`; rate and ETA only after
    /// [`MIN_RATE_TIME`] (a rate over a few milliseconds means nothing).
    fn plain_line(&self) -> String {
        let secs = self.start.elapsed().as_secs_f64();
        let rate = self.rate();
        let mut s = format!("{}: {}", self.label, self.done);
        if self.total > 0 {
            let pct = 100.0 * self.done as f64 / self.total as f64;
            s.push_str(&format!("/{} ({pct:.0}%)", self.total));
        }
        if secs >= MIN_RATE_TIME.as_secs_f64() {
            s.push_str(&format!(", {} /s", fmt_rate(rate)));
            if self.total > 0 && self.done < self.total && rate > 0.0 {
                let left = (self.total - self.done) as f64 / rate;
                s.push_str(&format!(", ETA {}", fmt_secs(left)));
            }
        }
        s.push_str(&format!(", {} elapsed", fmt_secs(secs)));
        if !self.message.is_empty() {
            s.push_str(&format!(", {}", self.message));
        }
        s
    }
}

impl Drop for Progress {
    /// A bar dropped unfinished (an error path) stays on screen as it was.
    fn drop(&mut self) {
        if let Sink::Bar(bar) = &self.sink {
            if !self.finished {
                bar.abandon();
            }
        }
    }
}

/// The terminal bar's layout (with a known total) or counter's (without); `{rate}` is the
/// bar's smoothed rate with 3 significant digits.
fn bar_style(known_total: bool) -> ProgressStyle {
    let template = if known_total {
        "{prefix} [{bar:30.cyan/blue}] {pos}/{len} ({percent}%)  {rate}/s  ETA {eta}  {msg}"
    } else {
        "{spinner} {prefix} {pos}  {rate}/s  {elapsed}  {msg}"
    };
    ProgressStyle::with_template(template)
        .expect("the progress template is valid")
        .with_key(
            "rate",
            |s: &indicatif::ProgressState, w: &mut dyn std::fmt::Write| {
                let _ = w.write_str(&fmt_rate(s.per_sec()));
            },
        )
        .progress_chars("=> ")
}

/// Rates with 3 significant digits (`0.123`, `12.3`, `1234`).
fn fmt_rate(r: f64) -> String {
    if r >= 100.0 {
        format!("{r:.0}")
    } else if r >= 10.0 {
        format!("{r:.1}")
    } else if r >= 1.0 {
        format!("{r:.2}")
    } else {
        format!("{r:.3}")
    }
}

/// `1h02m`, `3m05s`, `12s`.
pub fn fmt_secs(s: f64) -> String {
    let s = s.max(0.0).round() as u64;
    if s >= 3600 {
        format!("{}h{:02}m", s / 3600, (s % 3600) / 60)
    } else if s >= 60 {
        format!("{}m{:02}s", s / 60, s % 60)
    } else {
        format!("{s}s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// A `Write` whose bytes the test can read afterwards.
    #[derive(Clone, Default)]
    struct Captured(Arc<Mutex<Vec<u8>>>);

    impl Write for Captured {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Captured {
        fn lines(&self) -> Vec<String> {
            let text = String::from_utf8(self.0.lock().unwrap().clone()).unwrap();
            text.lines().map(str::to_string).collect()
        }
    }

    #[test]
    fn plain_lines_are_rate_limited_with_first_and_final_line() {
        let out = Captured::default();
        let hour = Duration::from_secs(3600);
        let mut p = Progress::lines("collect", 10, Box::new(out.clone()), hour);
        for i in 1..=10 {
            p.set(i);
            p.set_message(format!("loss {i}"));
        }
        p.println("a note");
        p.finish("");
        p.finish("again");
        let lines = out.lines();
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert!(lines[0].starts_with("collect: 1/10 (10%)"), "{}", lines[0]);
        assert_eq!(lines[1], "a note");
        assert!(
            lines[2].starts_with("collect: 10/10 (100%)"),
            "{}",
            lines[2]
        );
        assert!(lines[2].ends_with("loss 10"), "{}", lines[2]);
    }

    #[test]
    fn zero_interval_prints_every_update_and_unknown_total_counts() {
        let out = Captured::default();
        let mut p = Progress::lines("steps", 0, Box::new(out.clone()), Duration::ZERO);
        p.set(1);
        p.set(2);
        p.finish("ok");
        let lines = out.lines();
        assert_eq!(lines.len(), 3, "{lines:?}");
        assert!(lines[1].starts_with("steps: 2, "), "{}", lines[1]);
        assert!(!lines[1].contains('%') && !lines[1].contains("ETA"));
        // Well under MIN_RATE_TIME: no rate yet.
        assert!(!lines[1].contains("/s"), "{}", lines[1]);
        assert!(lines[2].ends_with(", ok"), "{}", lines[2]);
    }

    #[test]
    fn resumed_rate_counts_only_this_session() {
        let mut p = Progress::hidden("train", 100).resumed_at(90);
        assert_eq!(p.done(), 90);
        assert_eq!(p.rate(), 0.0);
        std::thread::sleep(Duration::from_millis(20));
        p.set(95);
        let r = p.rate();
        // 5 units in at least 20 ms: at most 250/s, and counted from 90, not 0.
        assert!(r > 0.0 && r <= 250.0, "rate {r}");
    }

    #[test]
    fn terminal_templates_parse() {
        // `bar_style` panics on a template error; both layouts must parse.
        for known_total in [true, false] {
            let bar = ProgressBar::hidden();
            bar.set_style(bar_style(known_total));
        }
    }

    #[test]
    fn seconds_format() {
        assert_eq!(fmt_secs(12.4), "12s");
        assert_eq!(fmt_secs(185.0), "3m05s");
        assert_eq!(fmt_secs(3720.0), "1h02m");
        assert_eq!(fmt_rate(1234.4), "1234");
        assert_eq!(fmt_rate(0.1234), "0.123");
    }
}
