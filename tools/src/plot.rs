//! The chart calls of `crosta demo` (`bar_chart`, `line_chart`), kept as thin forwards to
//! crosta-ui's figures until the demo command calls [`crosta_ui::plot`] itself.

use anyhow::Result;
use crosta_ui::plot::{grouped_bars, Bar, BarGroup, Series};
use std::path::Path;

/// Success-rate bars: one group per (name, bars), one bar per (label, rate); y over
/// [0, max(1, largest value)].
pub fn bar_chart(path: &Path, groups: &[(String, Vec<(String, f64)>)]) -> Result<()> {
    let groups: Vec<BarGroup> = (groups.iter())
        .map(|(label, bars)| BarGroup {
            label: label.clone(),
            bars: (bars.iter())
                .map(|(label, mean)| Bar {
                    label: label.clone(),
                    mean: *mean,
                    err: None,
                    points: Vec::new(),
                })
                .collect(),
        })
        .collect();
    let largest = (groups.iter().flat_map(|g| &g.bars))
        .map(|b| b.mean)
        .filter(|m| m.is_finite())
        .fold(1.0, f64::max);
    grouped_bars(path, "Success rate", "success rate", largest, &groups)?;
    Ok(())
}

/// Loss curves, one per (name, (step, loss) points); log y when every loss is > 0.
pub fn line_chart(path: &Path, series: &[(String, Vec<(f64, f64)>)]) -> Result<()> {
    let series: Vec<Series> = (series.iter())
        .map(|(label, pts)| Series {
            label: label.clone(),
            points: pts.iter().map(|&(x, y)| (x, y, None)).collect(),
        })
        .collect();
    let log_y = (series.iter().flat_map(|s| &s.points)).all(|p| p.1 > 0.0);
    crosta_ui::plot::line_chart(path, "Training loss", "step", "loss", &series, log_y)?;
    Ok(())
}
