//! PNG figures drawn with `plotters`: grouped bar charts ([`grouped_bars`]), line charts
//! ([`line_chart`]), heatmaps with a colour bar ([`heatmap`]), and several such panels in one
//! figure ([`figure`]). Input is checked first (an empty or non-finite input is an error naming
//! the file); the PNG is written atomically (temp file + rename).

mod bars;
mod font;
mod heatmap;
mod lines;
mod output;
mod style;

use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

pub use style::PALETTE;

/// Size in pixels (width, height) of the single-panel charts.
pub const CHART_SIZE: (u32, u32) = (960, 600);

/// Why a figure was not written; every message names the file.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The input cannot be drawn (empty, non-finite, inconsistent); nothing was written.
    #[error("figure {}: {msg}", path.display())]
    Invalid { path: PathBuf, msg: String },
    /// The PNG could not be written (missing directory, permissions, disk).
    #[error("figure {}: cannot write: {cause}", path.display())]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    /// plotters failed while drawing.
    #[error("figure {}: drawing failed: {msg}", path.display())]
    Draw { path: PathBuf, msg: String },
}

/// One bar: its label picks the colour (shared legend), `err` draws ±err, `points` (e.g. the
/// per-seed values) are drawn as dots over the bar.
#[derive(Clone, Debug, PartialEq)]
pub struct Bar {
    pub label: String,
    pub mean: f64,
    pub err: Option<f64>,
    pub points: Vec<f64>,
}

/// The bars of one x position (e.g. one task), labelled below the axis.
#[derive(Clone, Debug, PartialEq)]
pub struct BarGroup {
    pub label: String,
    pub bars: Vec<Bar>,
}

/// One line of a line chart: points (x, y, ±err), drawn in x order.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, Option<f64>)>,
}

/// A grouped bar chart panel; y axis over [y_min, y_max] (y_min < 0 for signed values),
/// bars drawn from 0.
#[derive(Clone, Debug, PartialEq)]
pub struct BarChart {
    pub title: String,
    pub y_label: String,
    pub y_min: f64,
    pub y_max: f64,
    pub groups: Vec<BarGroup>,
}

/// A line chart panel; `log_y` draws y on a log scale (all y must then be > 0); `x_range` /
/// `y_range` fix the axes (e.g. 0..1 for rates, or the same steps in stacked panels;
/// default: the data's range, padded).
#[derive(Clone, Debug, PartialEq)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub log_y: bool,
    pub x_range: Option<(f64, f64)>,
    pub y_range: Option<(f64, f64)>,
}

/// A heatmap panel of `values[row][col]` (row 0 at the top) with a colour bar. Empty
/// `row_labels` / `col_labels` label rows / columns by index; within given labels an empty
/// one gets no tick. `range` fixes the colour scale (default: min..max of the values).
#[derive(Clone, Debug, PartialEq)]
pub struct Heatmap {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub values: Vec<Vec<f64>>,
    pub row_labels: Vec<String>,
    pub col_labels: Vec<String>,
    pub range: Option<(f64, f64)>,
}

/// One panel of a [`figure`].
#[derive(Clone, Debug, PartialEq)]
pub enum Panel {
    Bars(BarChart),
    Lines(LineChart),
    Heatmap(Heatmap),
}

/// Grouped bars (groups on x, one colour per bar label, shared legend), error bars = ±err,
/// individual points (e.g. per-seed values) drawn as dots; y in [0, y_max]. [`CHART_SIZE`].
pub fn grouped_bars(
    path: &Path,
    title: &str,
    y_label: &str,
    y_max: f64,
    groups: &[BarGroup],
) -> Result<(), PlotError> {
    let panel = Panel::Bars(BarChart {
        title: title.into(),
        y_label: y_label.into(),
        y_min: 0.0,
        y_max,
        groups: groups.to_vec(),
    });
    figure(path, "", CHART_SIZE, &[1.0], std::slice::from_ref(&panel))
}

/// Line chart, one colour per series, optional error bars, legend; log_y optional.
/// [`CHART_SIZE`].
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    log_y: bool,
) -> Result<(), PlotError> {
    let panel = Panel::Lines(LineChart {
        title: title.into(),
        x_label: x_label.into(),
        y_label: y_label.into(),
        series: series.to_vec(),
        log_y,
        x_range: None,
        y_range: None,
    });
    figure(path, "", CHART_SIZE, &[1.0], std::slice::from_ref(&panel))
}

/// Heatmap of `map.values` [rows][cols] with a colour bar and per-row/col axis labels.
/// [`CHART_SIZE`].
pub fn heatmap(path: &Path, map: &Heatmap) -> Result<(), PlotError> {
    let panel = Panel::Heatmap(map.clone());
    figure(path, "", CHART_SIZE, &[1.0], std::slice::from_ref(&panel))
}

/// Several panels in one `size` figure under an optional `title` (empty: none): panels fill a
/// grid row by row with `column_widths.len()` columns of those relative widths; rows share
/// the height equally.
pub fn figure(
    path: &Path,
    title: &str,
    size: (u32, u32),
    column_widths: &[f64],
    panels: &[Panel],
) -> Result<(), PlotError> {
    let invalid = |msg: String| PlotError::Invalid {
        path: path.to_path_buf(),
        msg,
    };
    if panels.is_empty() {
        return Err(invalid("no panels to draw".into()));
    }
    if column_widths.is_empty() || column_widths.iter().any(|w| !(w.is_finite() && *w > 0.0)) {
        return Err(invalid(format!(
            "column widths must be positive numbers, got {column_widths:?}"
        )));
    }
    if size.0 < 64 || size.1 < 64 {
        return Err(invalid(format!(
            "size {}x{} is too small (at least 64x64)",
            size.0, size.1
        )));
    }
    for (i, p) in panels.iter().enumerate() {
        let checked = match p {
            Panel::Bars(c) => bars::check(c),
            Panel::Lines(c) => lines::check(c),
            Panel::Heatmap(h) => heatmap::check(h),
        };
        checked.map_err(|m| {
            invalid(if panels.len() == 1 {
                m
            } else {
                format!("panel {}: {m}", i + 1)
            })
        })?;
    }
    let draw_err = |msg: String| PlotError::Draw {
        path: path.to_path_buf(),
        msg,
    };
    font::ensure_registered().map_err(draw_err)?;
    let mut pixels = vec![255u8; size.0 as usize * size.1 as usize * 3];
    draw_grid(&mut pixels, size, title, column_widths, panels)
        .map_err(|e| draw_err(e.to_string()))?;
    output::write_png(path, size, &pixels)
}

/// The drawing area panels are drawn on.
pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;
/// What a panel's drawing returns (plotters' errors, boxed).
pub(crate) type DrawResult = Result<(), Box<dyn std::error::Error>>;

/// Draws the title and the panel grid into the RGB buffer.
fn draw_grid(
    pixels: &mut [u8],
    size: (u32, u32),
    title: &str,
    column_widths: &[f64],
    panels: &[Panel],
) -> DrawResult {
    let mut root = BitMapBackend::with_buffer(pixels, size).into_drawing_area();
    root.fill(&WHITE)?;
    if !title.is_empty() {
        root = root.margin(8, 0, 0, 0).titled(title, style::title_font())?;
    }
    let columns = column_widths.len();
    let rows = panels.len().div_ceil(columns);
    let total: f64 = column_widths.iter().sum();
    let width = root.dim_in_pixel().0 as f64;
    let mut edges = Vec::new();
    let mut acc = 0.0;
    for w in &column_widths[..columns - 1] {
        acc += w;
        edges.push((acc / total * width).round() as i32);
    }
    let mut cells = Vec::new();
    for row in root.split_evenly((rows, 1)) {
        cells.extend(row.split_by_breakpoints(&edges, Vec::<i32>::new()));
    }
    for (panel, cell) in panels.iter().zip(&cells) {
        let cell = cell.margin(6, 6, 6, 6);
        match panel {
            Panel::Bars(c) => bars::draw(&cell, c)?,
            Panel::Lines(c) => lines::draw(&cell, c)?,
            Panel::Heatmap(h) => heatmap::draw(&cell, h)?,
        }
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests;
