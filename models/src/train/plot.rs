//! `curves.png` of a run directory: the training loss over steps (log scale) and, when the
//! run validated, the validation success rate over steps (0..1) below it; drawn by crosta-ui.

use crate::error::{pstr, ModelError, Result};
use crosta_ui::plot::{figure, LineChart, Panel, PlotError, Series};
use std::path::Path;

/// Figure size in pixels: one panel, or two stacked when there is a success curve.
const ONE_PANEL: (u32, u32) = (960, 540);
const TWO_PANELS: (u32, u32) = (960, 900);

/// The panels for `loss` and `success` (step, value) series: points that cannot be drawn
/// (non-finite, or a loss ≤ 0 on the log scale) are left out; a curve with no points left
/// gets no panel.
pub fn curve_panels(loss: &[(f64, f64)], success: &[(f64, f64)]) -> Vec<Panel> {
    let series = |label: &str, pts: &[(f64, f64)], keep: fn(f64) -> bool| Series {
        label: label.into(),
        points: (pts.iter())
            .filter(|p| p.0.is_finite() && keep(p.1))
            .map(|&(x, y)| (x, y, None))
            .collect(),
    };
    let loss = series("", loss, |y| y.is_finite() && y > 0.0);
    let success = series("", success, f64::is_finite);
    // Both panels over the same steps, so they line up.
    let steps = (loss.points.iter().chain(&success.points)).map(|p| p.0);
    let (first, last) = steps.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    let pad = 0.02 * (last - first).max(1.0);
    let x_range = (first <= last).then_some((first - pad, last + pad));
    let mut panels = Vec::new();
    if !loss.points.is_empty() {
        panels.push(Panel::Lines(LineChart {
            title: "Training loss".into(),
            x_label: "step".into(),
            y_label: "loss (log scale)".into(),
            series: vec![loss],
            log_y: true,
            x_range,
            y_range: None,
        }));
    }
    if !success.points.is_empty() {
        panels.push(Panel::Lines(LineChart {
            title: "Validation success rate".into(),
            x_label: "step".into(),
            y_label: "success rate".into(),
            series: vec![success],
            log_y: false,
            x_range,
            y_range: Some((0.0, 1.0)),
        }));
    }
    panels
}

/// Writes the chart of `loss` and `success` (step, value) series to `path` as PNG
/// (atomically); with no drawable point at all nothing is written.
pub fn write_curves(path: &Path, loss: &[(f64, f64)], success: &[(f64, f64)]) -> Result<()> {
    let panels = curve_panels(loss, success);
    let size = match panels.len() {
        0 => return Ok(()),
        1 => ONE_PANEL,
        _ => TWO_PANELS,
    };
    figure(path, "", size, &[1.0], &panels).map_err(|e| ModelError::Io {
        path: pstr(path),
        cause: match e {
            PlotError::Io { cause, .. } => cause,
            PlotError::Invalid { msg, .. } | PlotError::Draw { msg, .. } => {
                std::io::Error::other(msg)
            }
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn size_of(path: &Path) -> (u32, u32) {
        let info = png::Decoder::new(std::fs::File::open(path).unwrap())
            .read_info()
            .unwrap()
            .info()
            .clone();
        (info.width, info.height)
    }

    #[test]
    fn curves_have_a_success_panel_only_when_validated() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("curves.png");
        let loss: Vec<(f64, f64)> = (1..=50).map(|s| (s as f64, 1.0 / s as f64)).collect();
        write_curves(&path, &loss, &[]).unwrap();
        assert_eq!(size_of(&path), ONE_PANEL);
        write_curves(&path, &loss, &[(25.0, 0.4), (50.0, 0.7)]).unwrap();
        assert_eq!(size_of(&path), TWO_PANELS);
        // Undrawable points are dropped, not errors: a zero loss (log scale) and a NaN.
        let panels = curve_panels(&[(1.0, 0.0), (2.0, f64::NAN), (3.0, 0.5)], &[]);
        match &panels[..] {
            [Panel::Lines(c)] => assert_eq!(c.series[0].points, vec![(3.0, 0.5, None)]),
            other => panic!("expected one loss panel, got {other:?}"),
        }
        let missing = dir.path().join("no/such/curves.png");
        let e = write_curves(&missing, &loss, &[]).unwrap_err().to_string();
        assert!(e.contains(&missing.display().to_string()), "{e}");
    }
}
