//! What all panels share: the colour palette, text sizes, tick-label formatting and the legend
//! (drawn in a strip right of the plot, so it never covers data).

use super::font::FAMILY;
use super::{Area, DrawResult};
use plotters::prelude::*;

/// Series / bar-label colours in order of first appearance (Tableau 10).
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The colour of the `i`-th label.
pub(crate) fn colour(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

pub(crate) fn title_font() -> TextStyle<'static> {
    (FAMILY, 22).into_font().color(&BLACK)
}

pub(crate) fn axis_font() -> TextStyle<'static> {
    (FAMILY, 17).into_font().color(&BLACK)
}

pub(crate) fn tick_font() -> TextStyle<'static> {
    (FAMILY, 14).into_font().color(&BLACK)
}

fn legend_font() -> TextStyle<'static> {
    (FAMILY, 15).into_font().color(&BLACK)
}

/// Space reserved under the plot for x tick labels plus the x axis name.
pub(crate) const X_LABEL_AREA: u32 = 52;
/// Space reserved left of the plot for y tick labels plus the y axis name.
pub(crate) const Y_LABEL_AREA: u32 = 72;

/// A tick label: at most 4 significant digits, no trailing zeros, scientific when tiny or huge.
pub(crate) fn fmt_tick(v: f64) -> String {
    let a = v.abs();
    if a != 0.0 && !(1e-3..1e5).contains(&a) {
        return format!("{v:.1e}");
    }
    let s = format!("{v:.4}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// Every `stride`-th of `n` category labels fits in `pixels` when the widest is `widest` px.
pub(crate) fn label_stride(n: usize, widest: u32, pixels: u32) -> usize {
    let per = (widest + 8).max(1) as usize;
    let fit = (pixels as usize / per).max(1);
    n.div_ceil(fit).max(1)
}

/// Width in pixels of the widest of `labels` in the tick font (0 when none).
pub(crate) fn widest_tick(area: &Area, labels: &[String]) -> u32 {
    let font = tick_font();
    labels
        .iter()
        .filter_map(|l| area.estimate_text_size(l, &font).ok())
        .map(|(w, _)| w)
        .max()
        .unwrap_or(0)
}

/// Splits off a legend strip for `labels` at the right of `area` (none when there is at most
/// one unnamed entry); returns the plot part and draws the legend into the strip.
pub(crate) fn with_legend<'a>(
    area: &Area<'a>,
    labels: &[String],
) -> Result<Area<'a>, Box<dyn std::error::Error>> {
    if labels.is_empty() || (labels.len() == 1 && labels[0].is_empty()) {
        return Ok(area.clone());
    }
    let font = legend_font();
    let widest = labels
        .iter()
        .map(|l| area.estimate_text_size(l, &font).map(|s| s.0))
        .collect::<Result<Vec<_>, _>>()?
        .into_iter()
        .max()
        .unwrap_or(0);
    let total = area.dim_in_pixel().0;
    let strip = (widest + 40).min(total * 2 / 5);
    let (plot, legend) = area.split_horizontally(total - strip);
    draw_legend(&legend, labels)?;
    Ok(plot)
}

/// Coloured squares with their labels, top-aligned with the plot area under the caption.
fn draw_legend(area: &Area, labels: &[String]) -> DrawResult {
    let font = legend_font();
    let top = 44;
    let line = 24;
    for (i, label) in labels.iter().enumerate() {
        let y = top + i as i32 * line;
        area.draw(&Rectangle::new([(10, y), (24, y + 14)], colour(i).filled()))?;
        area.draw(&Text::new(label.clone(), (30, y), font.clone()))?;
    }
    Ok(())
}

/// A continuous axis over `0..n` (one unit per category: a group, a heatmap row or column)
/// whose ticks sit only at the given category centres, so each label names its category.
#[derive(Clone)]
pub(crate) struct CategoryAxis {
    n: f64,
    ticks: Vec<f64>,
}

impl CategoryAxis {
    /// Categories `0..n`, a tick at the centre of each one.
    pub(crate) fn every(n: usize) -> CategoryAxis {
        CategoryAxis::with_ticks(n, 0..n)
    }

    /// Categories `0..n`, ticks at the centres of the `ticked` ones.
    pub(crate) fn with_ticks(n: usize, ticked: impl IntoIterator<Item = usize>) -> CategoryAxis {
        let ticks = ticked.into_iter().map(|i| i as f64 + 0.5).collect();
        CategoryAxis { n: n as f64, ticks }
    }

    /// The category index of an axis value.
    pub(crate) fn index(v: f64, n: usize) -> usize {
        (v.floor().max(0.0) as usize).min(n.saturating_sub(1))
    }
}

impl plotters::coord::ranged1d::Ranged for CategoryAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let span = (limit.1 - limit.0) as f64;
        limit.0 + (value / self.n * span).round() as i32
    }

    fn key_points<H: plotters::coord::ranged1d::KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        0.0..self.n
    }
}

/// A base-10 logarithmic axis over `lo..hi` (both > 0) with ticks at 1-2-5 (or 1-2-3-5, or
/// decades only) multiples of powers of ten, so every tick gets a short label.
#[derive(Clone)]
pub(crate) struct LogAxis {
    lo: f64,
    hi: f64,
}

impl LogAxis {
    pub(crate) fn new(range: std::ops::Range<f64>) -> LogAxis {
        LogAxis {
            lo: range.start,
            hi: range.end,
        }
    }

    /// Tick values within the range: `mantissas × 10^k`.
    fn ticks(&self, mantissas: &[f64]) -> Vec<f64> {
        let (d0, d1) = (
            self.lo.log10().floor() as i32,
            self.hi.log10().ceil() as i32,
        );
        let mut out = Vec::new();
        for d in d0..=d1 {
            for m in mantissas {
                let v = m * 10f64.powi(d);
                if v >= self.lo * (1.0 - 1e-9) && v <= self.hi * (1.0 + 1e-9) {
                    out.push(v);
                }
            }
        }
        out
    }
}

impl plotters::coord::ranged1d::Ranged for LogAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        let f = (value.max(f64::MIN_POSITIVE) / self.lo).ln() / (self.hi / self.lo).ln();
        limit.0 + (f * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<H: plotters::coord::ranged1d::KeyPointHint>(&self, hint: H) -> Vec<f64> {
        let decades = (self.hi / self.lo).log10();
        let bold: &[f64] = if decades <= 1.2 {
            &[1.0, 2.0, 3.0, 5.0]
        } else if decades <= 3.5 {
            &[1.0, 2.0, 5.0]
        } else {
            &[1.0]
        };
        if hint.weight().allow_light_points() {
            // Unlabelled grid lines at the other integer mantissas.
            let light: Vec<f64> = (1..10)
                .map(f64::from)
                .filter(|m| !bold.contains(m))
                .collect();
            if decades <= 6.0 {
                return self.ticks(&light);
            }
            return Vec::new();
        }
        let mut t = self.ticks(bold);
        let most = hint.max_num_points().max(2);
        if t.len() > most {
            let stride = t.len().div_ceil(most);
            t = t.into_iter().step_by(stride).collect();
        }
        t
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}
