//! Tiny PNG charts for reports: grouped bar charts and line charts with axes, tick labels, a
//! colour legend and a built-in 5×7 bitmap font (digits, letters, a few symbols).
#![allow(dead_code)]

use anyhow::{bail, Context, Result};
use std::path::Path;

/// Chart width in pixels.
const W: usize = 720;
/// Chart height in pixels.
const H: usize = 420;
/// Plot area margins: left, right, top, bottom.
const MARGIN: (usize, usize, usize, usize) = (64, 170, 20, 48);

/// Distinct series colours (Tableau 10).
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

const BLACK: [u8; 3] = [0, 0, 0];
const GREY: [u8; 3] = [220, 220, 220];

/// An RGB raster.
struct Canvas {
    w: usize,
    h: usize,
    px: Vec<u8>,
}

impl Canvas {
    fn new(w: usize, h: usize) -> Canvas {
        Canvas {
            w,
            h,
            px: vec![255; w * h * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: [u8; 3]) {
        for y in y0.min(y1)..=y0.max(y1) {
            for x in x0.min(x1)..=x0.max(x1) {
                self.set(x, y, c);
            }
        }
    }

    /// A line of width ~2 px (Bresenham, thickened).
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.rect(x, y, x + 1, y + 1, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text in the 5×7 font at scale 1 (6 px per character); unknown characters draw a box.
    fn text(&mut self, x: i64, y: i64, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.set(x + (k * 6 + col) as i64, y + row as i64, c);
                    }
                }
            }
        }
    }

    fn save(&self, path: &Path) -> Result<()> {
        let file = std::fs::File::create(path)
            .with_context(|| format!("cannot create {}", path.display()))?;
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), self.w as u32, self.h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc
            .write_header()
            .with_context(|| format!("writing {}", path.display()))?;
        w.write_image_data(&self.px)
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

/// Width in pixels of `s` in the 5×7 font.
fn text_width(s: &str) -> usize {
    s.chars().count() * 6
}

/// 5×7 glyphs, one byte per row (low 5 bits, MSB = left column); lowercase drawn as uppercase.
fn glyph(ch: char) -> [u8; 7] {
    match ch.to_ascii_uppercase() {
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        ' ' => [0; 7],
        '.' => [0, 0, 0, 0, 0, 0x0C, 0x0C],
        ',' => [0, 0, 0, 0, 0x0C, 0x04, 0x08],
        ':' => [0, 0x0C, 0x0C, 0, 0x0C, 0x0C, 0],
        '-' => [0, 0, 0, 0x1F, 0, 0, 0],
        '+' => [0, 0x04, 0x04, 0x1F, 0x04, 0x04, 0],
        '_' => [0, 0, 0, 0, 0, 0, 0x1F],
        '/' => [0, 0x01, 0x02, 0x04, 0x08, 0x10, 0],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '=' => [0, 0, 0x1F, 0, 0x1F, 0, 0],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}

/// A tick label: up to 3 significant decimals, trailing zeros removed.
fn fmt_tick(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// About five "nice" ticks covering [lo, hi].
fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| span / s <= 6.0)
        .unwrap_or(10.0 * mag);
    let mut t = (lo / step).ceil() * step;
    let mut v = vec![];
    while t <= hi + step * 1e-9 {
        v.push(t);
        t += step;
    }
    v
}

/// The plot frame: axes and y grid with ticks for [y0, y1]; returns the value → pixel map.
fn frame(c: &mut Canvas, y0: f64, y1: f64) -> impl Fn(f64) -> i64 {
    let (l, r, t, b) = MARGIN;
    let (top, bottom) = (t as f64, (H - b) as f64);
    let ymap = move |v: f64| (bottom - (v - y0) / (y1 - y0) * (bottom - top)).round() as i64;
    for tv in ticks(y0, y1) {
        let y = ymap(tv);
        c.rect(l as i64 + 1, y, (W - r) as i64, y, GREY);
        let s = fmt_tick(tv);
        c.text(l as i64 - 6 - text_width(&s) as i64, y - 3, &s, BLACK);
        c.rect(l as i64 - 4, y, l as i64, y, BLACK);
    }
    c.rect(l as i64, t as i64, l as i64, (H - b) as i64, BLACK);
    c.rect(
        l as i64,
        (H - b) as i64,
        (W - r) as i64,
        (H - b) as i64,
        BLACK,
    );
    ymap
}

/// A legend of coloured squares with names, right of the plot.
fn legend(c: &mut Canvas, names: &[String]) {
    let x = (W - MARGIN.1 + 14) as i64;
    for (i, n) in names.iter().enumerate() {
        let y = (MARGIN.2 + 6 + i * 16) as i64;
        c.rect(x, y, x + 9, y + 9, PALETTE[i % PALETTE.len()]);
        let max_chars = (MARGIN.1 - 34) / 6;
        let label: String = n.chars().take(max_chars).collect();
        c.text(x + 15, y + 1, &label, BLACK);
    }
}

/// Value range of the y axis: includes 0, padded 5 % at the top.
fn y_range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (0.0f64, 0.0f64);
    for v in vals {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi - lo < 1e-12 {
        hi = lo + 1.0;
    }
    (lo, hi + 0.05 * (hi - lo))
}

/// Grouped bar chart: one cluster per group (name drawn below), one bar per series label
/// (the same label always gets the same colour, listed in the legend).
pub fn bar_chart(path: &Path, groups: &[(String, Vec<(String, f64)>)]) -> Result<()> {
    if groups.iter().all(|g| g.1.is_empty()) {
        bail!("bar chart {}: no values to plot", path.display());
    }
    if let Some((g, (n, _))) = groups
        .iter()
        .flat_map(|g| g.1.iter().map(move |b| (&g.0, b)))
        .find(|(_, b)| !b.1.is_finite())
    {
        bail!(
            "bar chart {}: value of '{n}' in group '{g}' is not finite",
            path.display()
        );
    }
    let mut labels: Vec<String> = vec![];
    for (_, bars) in groups {
        for (n, _) in bars {
            if !labels.contains(n) {
                labels.push(n.clone());
            }
        }
    }
    let mut c = Canvas::new(W, H);
    let (y0, y1) = y_range(groups.iter().flat_map(|g| g.1.iter().map(|b| b.1)));
    let ymap = frame(&mut c, y0, y1);
    let (l, r, _, b) = MARGIN;
    let slot = (W - l - r) as f64 / groups.len() as f64;
    for (gi, (gname, bars)) in groups.iter().enumerate() {
        let gx = l as f64 + gi as f64 * slot;
        let inner = slot * 0.8;
        let bw = inner / bars.len().max(1) as f64;
        for (bi, (n, v)) in bars.iter().enumerate() {
            let ci = labels.iter().position(|x| x == n).unwrap_or(0);
            let x0 = (gx + slot * 0.1 + bi as f64 * bw).round() as i64;
            let x1 = (gx + slot * 0.1 + (bi + 1) as f64 * bw).round() as i64 - 2;
            c.rect(
                x0,
                ymap(0.0),
                x1.max(x0),
                ymap(*v),
                PALETTE[ci % PALETTE.len()],
            );
        }
        let max_chars = (slot / 6.0).floor().max(1.0) as usize;
        let s: String = gname.chars().take(max_chars).collect();
        let tx = (gx + slot / 2.0) as i64 - text_width(&s) as i64 / 2;
        c.text(tx, (H - b + 8) as i64, &s, BLACK);
    }
    legend(&mut c, &labels);
    c.save(path)
}

/// Line chart: one polyline per series (points sorted by x), legend with the series names.
pub fn line_chart(path: &Path, series: &[(String, Vec<(f64, f64)>)]) -> Result<()> {
    let pts = || series.iter().flat_map(|s| s.1.iter());
    if pts().next().is_none() {
        bail!("line chart {}: no points to plot", path.display());
    }
    if let Some(s) = series
        .iter()
        .find(|s| s.1.iter().any(|p| !p.0.is_finite() || !p.1.is_finite()))
    {
        bail!(
            "line chart {}: series '{}' has a non-finite point",
            path.display(),
            s.0
        );
    }
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in pts() {
        x0 = x0.min(p.0);
        x1 = x1.max(p.0);
    }
    if x1 - x0 < 1e-12 {
        x1 = x0 + 1.0;
    }
    let mut c = Canvas::new(W, H);
    let (y0, y1) = y_range(pts().map(|p| p.1));
    let ymap = frame(&mut c, y0, y1);
    let (l, r, _, b) = MARGIN;
    let xmap = |v: f64| (l as f64 + (v - x0) / (x1 - x0) * (W - l - r) as f64).round() as i64;
    for tv in ticks(x0, x1) {
        let x = xmap(tv);
        c.rect(x, (H - b) as i64, x, (H - b + 4) as i64, BLACK);
        let s = fmt_tick(tv);
        c.text(x - text_width(&s) as i64 / 2, (H - b + 8) as i64, &s, BLACK);
    }
    for (i, (_, p)) in series.iter().enumerate() {
        let col = PALETTE[i % PALETTE.len()];
        let mut p = p.clone();
        p.sort_by(|a, b| a.0.total_cmp(&b.0));
        for w in p.windows(2) {
            c.line(
                (xmap(w[0].0), ymap(w[0].1)),
                (xmap(w[1].0), ymap(w[1].1)),
                col,
            );
        }
        for q in &p {
            let (x, y) = (xmap(q.0), ymap(q.1));
            c.rect(x - 2, y - 2, x + 2, y + 2, col);
        }
    }
    let names: Vec<String> = series.iter().map(|s| s.0.clone()).collect();
    legend(&mut c, &names);
    c.save(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read(path: &Path) -> (usize, usize, Vec<u8>) {
        let dec = png::Decoder::new(std::fs::File::open(path).unwrap());
        let mut r = dec.read_info().unwrap();
        let mut buf = vec![0; r.output_buffer_size()];
        let info = r.next_frame(&mut buf).unwrap();
        buf.truncate(info.buffer_size());
        (info.width as usize, info.height as usize, buf)
    }

    fn count(px: &[u8], c: [u8; 3]) -> usize {
        px.chunks(3).filter(|p| *p == c).count()
    }

    #[test]
    fn charts_have_series_colours_and_reject_bad_input() {
        let dir = std::env::temp_dir().join(format!("crosta-plot-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let bars = dir.join("bars.png");
        let g = |n: &str, a: f64, b: f64| {
            (
                n.to_string(),
                vec![("sta".to_string(), a), ("lstm".to_string(), b)],
            )
        };
        bar_chart(&bars, &[g("peg", 0.8, 0.3), g("recall", 0.6, 0.1)]).unwrap();
        let (w, h, px) = read(&bars);
        assert_eq!((w, h), (W, H));
        let (a, b) = (count(&px, PALETTE[0]), count(&px, PALETTE[1]));
        assert!(a > b && b > 100, "bar areas {a} {b}");
        assert_eq!(count(&px, PALETTE[2]), 0);
        let lines = dir.join("lines.png");
        let s = |n: &str, k: f64| {
            (
                n.to_string(),
                (0..10).map(|i| (i as f64, k * i as f64)).collect(),
            )
        };
        line_chart(&lines, &[s("train", 1.0), s("val", -0.5)]).unwrap();
        let (_, _, px) = read(&lines);
        assert!(count(&px, PALETTE[0]) > 200 && count(&px, PALETTE[1]) > 200);
        assert!(line_chart(&lines, &[]).is_err());
        assert!(bar_chart(&bars, &[g("x", f64::NAN, 1.0)]).is_err());
        assert!(bar_chart(&dir.join("no/such/dir.png"), &[g("x", 1.0, 1.0)]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
        assert_eq!(fmt_tick(0.25), "0.25");
        assert_eq!(ticks(0.0, 1.0).len(), 6);
    }
}
