//! Line charts: one colour per series (legend at the right), points marked, optional ±err
//! error bars, linear or logarithmic y.

use super::style::{self, colour, fmt_tick, with_legend, LogAxis};
use super::{Area, DrawResult, LineChart, Series};
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;
use std::ops::Range;

/// Checks that the chart can be drawn; the message names the offending series.
pub(super) fn check(c: &LineChart) -> Result<(), String> {
    if c.series.iter().all(|s| s.points.is_empty()) {
        return Err("no points to plot".into());
    }
    if let Some((lo, hi)) = c.x_range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!(
                "x range {lo}..{hi} is not an increasing finite range"
            ));
        }
    }
    if let Some((lo, hi)) = c.y_range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi && (!c.log_y || lo > 0.0)) {
            return Err(format!(
                "y range {lo}..{hi} is not an increasing finite range (> 0 on a log scale)"
            ));
        }
    }
    for s in &c.series {
        for &(x, y, e) in &s.points {
            if !x.is_finite() || !y.is_finite() || e.is_some_and(|e| !(e.is_finite() && e >= 0.0)) {
                return Err(format!(
                    "series '{}': point ({x}, {y}, ±{e:?}) is not finite (error must be >= 0)",
                    s.label
                ));
            }
            if c.log_y && y <= 0.0 {
                return Err(format!(
                    "series '{}': y = {y} at x = {x} cannot be drawn on a log scale (needs y > 0)",
                    s.label
                ));
            }
        }
    }
    Ok(())
}

/// `lo..hi` widened so that a single value still spans a visible range.
fn widen(lo: f64, hi: f64, log: bool) -> Range<f64> {
    if log {
        let (lo, hi) = if hi / lo < 1.0001 {
            (lo / 2.0, hi * 2.0)
        } else {
            (lo, hi)
        };
        let pad = (hi / lo).powf(0.05);
        return lo / pad..hi * pad;
    }
    let span = hi - lo;
    if span <= 1e-12 * hi.abs().max(1.0) {
        let d = (hi.abs() * 0.1).max(0.5);
        return lo - d..hi + d;
    }
    lo - 0.05 * span..hi + 0.05 * span
}

/// Draws a checked chart into `area`.
pub(super) fn draw(area: &Area, c: &LineChart) -> DrawResult {
    let labels: Vec<String> = c.series.iter().map(|s| s.label.clone()).collect();
    let plot = with_legend(area, &labels)?;
    let points = || c.series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    let (mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y, e) in points() {
        let e = e.unwrap_or(0.0);
        x0 = x0.min(x);
        x1 = x1.max(x);
        let low = if c.log_y && y - e <= 0.0 { y } else { y - e };
        y0 = y0.min(low);
        y1 = y1.max(y + e);
    }
    let xs = match c.x_range {
        Some((lo, hi)) => lo..hi,
        None if x1 > x0 => {
            let pad = 0.02 * (x1 - x0);
            x0 - pad..x1 + pad
        }
        None => x0 - 0.5..x1 + 0.5,
    };
    let ys = match c.y_range {
        Some((lo, hi)) => lo..hi,
        None => widen(y0, y1, c.log_y),
    };
    if c.log_y {
        draw_in(&plot, c, xs, LogAxis::new(ys.clone()), ys)
    } else {
        draw_in(&plot, c, xs, ys.clone(), ys)
    }
}

/// Draws the chart on a linear x axis `xs` and a y axis `ys` (linear or log) spanning
/// `y_span` (points and error bars outside are cut at its ends; points outside `xs` left out).
fn draw_in<Y>(plot: &Area, c: &LineChart, xs: Range<f64>, ys: Y, y_span: Range<f64>) -> DrawResult
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let x_span = xs.end - xs.start;
    let mut chart = ChartBuilder::on(plot)
        .caption(&c.title, style::title_font())
        .margin(8)
        .margin_right(20)
        .x_label_area_size(style::X_LABEL_AREA)
        .y_label_area_size(style::Y_LABEL_AREA)
        .build_cartesian_2d(xs.clone(), ys)?;
    chart
        .configure_mesh()
        .x_label_formatter(&|v| fmt_tick(*v))
        .y_label_formatter(&|v| fmt_tick(*v))
        .x_desc(&c.x_label)
        .y_desc(&c.y_label)
        .label_style(style::tick_font())
        .axis_desc_style(style::axis_font())
        .x_max_light_lines(1)
        .y_max_light_lines(if c.log_y { 10 } else { 1 })
        .light_line_style(RGBColor(236, 236, 236))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    for (i, s) in c.series.iter().enumerate() {
        let col = colour(i);
        let clip = |y: f64| y.clamp(y_span.start, y_span.end);
        let pts: Vec<_> = (sorted(s).into_iter())
            .filter(|p| p.0 >= xs.start && p.0 <= xs.end)
            .map(|(x, y, e)| (x, clip(y), e.map(|e| (clip(y - e), clip(y + e)))))
            .collect();
        chart.draw_series(LineSeries::new(
            pts.iter().map(|p| (p.0, p.1)),
            col.stroke_width(2),
        ))?;
        chart.draw_series(pts.iter().map(|p| Circle::new((p.0, p.1), 3, col.filled())))?;
        let cap = x_span * 0.006;
        for &(x, _, bar) in &pts {
            let Some((lo, hi)) = bar.filter(|(lo, hi)| hi > lo) else {
                continue;
            };
            chart.draw_series([
                PathElement::new(vec![(x, lo), (x, hi)], col.stroke_width(1)),
                PathElement::new(vec![(x - cap, lo), (x + cap, lo)], col.stroke_width(1)),
                PathElement::new(vec![(x - cap, hi), (x + cap, hi)], col.stroke_width(1)),
            ])?;
        }
    }
    Ok(())
}

/// The series' points in x order.
fn sorted(s: &Series) -> Vec<(f64, f64, Option<f64>)> {
    let mut p = s.points.clone();
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    p
}
