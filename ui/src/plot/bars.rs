//! Grouped bar charts: groups along x, within a group one bar per label (colour by label,
//! shared legend), ±err error bars and the individual points (e.g. seeds) as dots.

use super::style::{self, colour, fmt_tick, with_legend, CategoryAxis};
use super::{Area, BarChart, DrawResult};
use plotters::prelude::*;

/// Fraction of a group's slot covered by its bars.
const GROUP_FILL: f64 = 0.8;

/// Checks that the chart can be drawn; the message says what is wrong where.
pub(super) fn check(c: &BarChart) -> Result<(), String> {
    if c.groups.iter().all(|g| g.bars.is_empty()) {
        return Err("no bars to plot".into());
    }
    if !(c.y_max.is_finite() && c.y_min.is_finite() && c.y_min < c.y_max) {
        return Err(format!(
            "y_max must be a number above y_min, got y_min {} and y_max {}",
            c.y_min, c.y_max
        ));
    }
    for g in &c.groups {
        for b in &g.bars {
            let at = || format!("bar '{}' of group '{}'", b.label, g.label);
            if !b.mean.is_finite() {
                return Err(format!("{}: mean {} is not finite", at(), b.mean));
            }
            if let Some(e) = b.err {
                if !(e.is_finite() && e >= 0.0) {
                    return Err(format!("{}: error {e} is not a finite value >= 0", at()));
                }
            }
            if let Some(p) = b.points.iter().find(|p| !p.is_finite()) {
                return Err(format!("{}: point {p} is not finite", at()));
            }
        }
    }
    Ok(())
}

/// The bar labels in order of first appearance (their index is their colour).
fn bar_labels(c: &BarChart) -> Vec<String> {
    let mut labels: Vec<String> = Vec::new();
    for b in c.groups.iter().flat_map(|g| &g.bars) {
        if !labels.contains(&b.label) {
            labels.push(b.label.clone());
        }
    }
    labels
}

/// Draws a checked chart into `area`.
pub(super) fn draw(area: &Area, c: &BarChart) -> DrawResult {
    let labels = bar_labels(c);
    let plot = with_legend(area, &labels)?;
    let n = c.groups.len();
    let mut chart = ChartBuilder::on(&plot)
        .caption(&c.title, style::title_font())
        .margin(8)
        .x_label_area_size(style::X_LABEL_AREA)
        .y_label_area_size(style::Y_LABEL_AREA)
        .build_cartesian_2d(CategoryAxis::every(n), c.y_min..c.y_max)?;
    let group_label = |v: &f64| c.groups[CategoryAxis::index(*v, n)].label.clone();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_label_formatter(&group_label)
        .y_label_formatter(&|v| fmt_tick(*v))
        .y_desc(&c.y_label)
        .label_style(style::tick_font())
        .axis_desc_style(style::axis_font())
        .y_max_light_lines(1)
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .draw()?;
    let clamp = |v: f64| v.clamp(c.y_min, c.y_max);
    if c.y_min < 0.0 && c.y_max > 0.0 {
        let n = n as f64;
        chart.draw_series(std::iter::once(PathElement::new(
            vec![(0.0, 0.0), (n, 0.0)],
            BLACK,
        )))?;
    }
    for (gi, g) in c.groups.iter().enumerate() {
        let width = GROUP_FILL / g.bars.len().max(1) as f64;
        for (bi, b) in g.bars.iter().enumerate() {
            let li = labels.iter().position(|l| *l == b.label).unwrap_or(0);
            let x0 = gi as f64 + (1.0 - GROUP_FILL) / 2.0 + bi as f64 * width;
            let (x1, xc) = (x0 + width * 0.92, x0 + width * 0.46);
            chart.draw_series(std::iter::once(Rectangle::new(
                [(x0, clamp(0.0)), (x1, clamp(b.mean))],
                colour(li).filled(),
            )))?;
            if let Some(e) = b.err {
                let (lo, hi, cap) = (clamp(b.mean - e), clamp(b.mean + e), width * 0.15);
                let stroke = BLACK.stroke_width(2);
                chart.draw_series([
                    PathElement::new(vec![(xc, lo), (xc, hi)], stroke),
                    PathElement::new(vec![(xc - cap, lo), (xc + cap, lo)], stroke),
                    PathElement::new(vec![(xc - cap, hi), (xc + cap, hi)], stroke),
                ])?;
            }
            // Points spread across the middle half of the bar so that equal values stay visible;
            // a white ring keeps a dot visible on any bar colour.
            let m = b.points.len();
            let spread = |k: usize| match m {
                1 => 0.0,
                _ => (k as f64 / (m - 1) as f64 - 0.5) * width * 0.5,
            };
            let dots: Vec<(f64, f64)> = (b.points.iter().enumerate())
                .map(|(k, &p)| (xc + spread(k), clamp(p)))
                .collect();
            chart.draw_series(dots.iter().map(|&d| Circle::new(d, 4, WHITE.filled())))?;
            chart.draw_series(dots.iter().map(|&d| Circle::new(d, 3, BLACK.filled())))?;
        }
    }
    Ok(())
}
