//! Heatmaps: one viridis-coloured cell per value (row 0 at the top), row / column labels
//! (thinned out when they would overlap) and a colour bar with the value scale at the right.

use super::style::{self, fmt_tick, label_stride, widest_tick, CategoryAxis};
use super::{Area, DrawResult, Heatmap};
use plotters::prelude::*;

/// Width in pixels of the colour-bar strip (bar and its tick labels).
const COLOUR_BAR: u32 = 96;

/// Checks that the map can be drawn; the message says which row / label is wrong.
pub(super) fn check(h: &Heatmap) -> Result<(), String> {
    let cols = h.values.first().map_or(0, |r| r.len());
    if h.values.is_empty() || cols == 0 {
        return Err("no values to plot (the heatmap has no rows or no columns)".into());
    }
    for (r, row) in h.values.iter().enumerate() {
        if row.len() != cols {
            return Err(format!(
                "row {r} has {} values, row 0 has {cols}",
                row.len()
            ));
        }
        if let Some((c, v)) = row.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(format!("value {v} at row {r}, column {c} is not finite"));
        }
    }
    let labels = [
        ("row", &h.row_labels, h.values.len()),
        ("column", &h.col_labels, cols),
    ];
    for (what, l, n) in labels {
        if !l.is_empty() && l.len() != n {
            return Err(format!("{} {what} labels for {n} {what}s", l.len()));
        }
    }
    if let Some((lo, hi)) = h.range {
        if !(lo.is_finite() && hi.is_finite() && lo < hi) {
            return Err(format!(
                "colour range {lo}..{hi} is not an increasing finite range"
            ));
        }
    }
    Ok(())
}

/// The labels to show: the given ones, or the indices when none were given.
fn labels_or_indices(labels: &[String], n: usize) -> Vec<String> {
    if labels.is_empty() {
        (0..n).map(|i| i.to_string()).collect()
    } else {
        labels.to_vec()
    }
}

/// The colour scale: the given range, or min..max of the values (widened when all are equal).
fn value_range(h: &Heatmap) -> (f64, f64) {
    if let Some(r) = h.range {
        return r;
    }
    let all = h.values.iter().flatten();
    let lo = all.clone().copied().fold(f64::INFINITY, f64::min);
    let hi = all.copied().fold(f64::NEG_INFINITY, f64::max);
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 0.5, hi + 0.5)
    }
}

/// Draws a checked heatmap into `area`.
pub(super) fn draw(area: &Area, h: &Heatmap) -> DrawResult {
    let (rows, cols) = (h.values.len(), h.values[0].len());
    let row_labels = labels_or_indices(&h.row_labels, rows);
    let col_labels = labels_or_indices(&h.col_labels, cols);
    let (lo, hi) = value_range(h);
    let total = area.dim_in_pixel();
    let (plot, bar) = area.split_horizontally(total.0.saturating_sub(COLOUR_BAR));
    let y_area = style::Y_LABEL_AREA.max(widest_tick(area, &row_labels) + 36);
    let (pw, ph) = plot.dim_in_pixel();
    // Ticks at the labelled columns (all when labelled by index), thinned so labels never
    // overlap; rows count from the top (row r is drawn at y in [rows-1-r, rows-r]).
    let labelled =
        |l: &[String]| -> Vec<usize> { (0..l.len()).filter(|&i| !l[i].is_empty()).collect() };
    let (cols_ticked, rows_ticked) = (labelled(&col_labels), labelled(&row_labels));
    let col_stride = label_stride(
        cols_ticked.len(),
        widest_tick(area, &col_labels),
        pw.saturating_sub(y_area),
    );
    let row_stride = label_stride(
        rows_ticked.len(),
        16,
        ph.saturating_sub(style::X_LABEL_AREA + 40),
    );
    let x_axis = CategoryAxis::with_ticks(cols, cols_ticked.into_iter().step_by(col_stride));
    let y_axis = CategoryAxis::with_ticks(
        rows,
        (rows_ticked.into_iter().step_by(row_stride)).map(|r| rows - 1 - r),
    );
    let mut chart = ChartBuilder::on(&plot)
        .caption(&h.title, style::title_font())
        .margin(8)
        .x_label_area_size(style::X_LABEL_AREA)
        .y_label_area_size(y_area)
        .build_cartesian_2d(x_axis, y_axis)?;
    let col_name = |v: &f64| col_labels[CategoryAxis::index(*v, cols)].clone();
    let row_name = |v: &f64| row_labels[rows - 1 - CategoryAxis::index(*v, rows)].clone();
    chart
        .configure_mesh()
        .disable_mesh()
        .x_label_formatter(&col_name)
        .y_label_formatter(&row_name)
        .x_desc(&h.x_label)
        .y_desc(&h.y_label)
        .label_style(style::tick_font())
        .axis_desc_style(style::axis_font())
        .draw()?;
    let cell_colour = |v: f64| ViridisRGB.get_color_normalized(v.clamp(lo, hi), lo, hi);
    chart.draw_series(h.values.iter().enumerate().flat_map(|(r, row)| {
        let y = (rows - 1 - r) as f64;
        row.iter().enumerate().map(move |(c, &v)| {
            Rectangle::new(
                [(c as f64, y), (c as f64 + 1.0, y + 1.0)],
                cell_colour(v).filled(),
            )
        })
    }))?;
    draw_colour_bar(&bar, lo, hi)
}

/// The value scale: a vertical viridis gradient from `lo` (bottom) to `hi` with ticks,
/// aligned with the heatmap's plot area (same caption height and bottom label space).
fn draw_colour_bar(area: &Area, lo: f64, hi: f64) -> DrawResult {
    let mut chart = ChartBuilder::on(area)
        .caption(" ", style::title_font())
        .margin(8)
        .margin_right(4)
        .x_label_area_size(style::X_LABEL_AREA)
        .right_y_label_area_size(COLOUR_BAR - 40)
        .build_cartesian_2d(0.0..1.0, lo..hi)?;
    chart
        .configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_labels(6)
        .set_tick_mark_size(LabelAreaPosition::Right, 5)
        .y_label_formatter(&|v| fmt_tick(*v))
        .label_style(style::tick_font())
        .draw()?;
    const STEPS: usize = 128;
    let step = (hi - lo) / STEPS as f64;
    chart.draw_series((0..STEPS).map(|i| {
        let v = lo + i as f64 * step;
        Rectangle::new(
            [(0.0, v), (1.0, v + step)],
            ViridisRGB
                .get_color_normalized(v + step / 2.0, lo, hi)
                .filled(),
        )
    }))?;
    Ok(())
}
