//! `curves.png`: a tiny line-chart rasterizer (no text): training loss (blue, log scale,
//! min..max of the run) and validation success rate (orange, 0..1) over steps.

use crate::error::{io_err, ModelError, Result};
use std::path::Path;

/// Chart size in pixels.
const W: usize = 800;
const H: usize = 400;
const MARGIN: usize = 30;
const BLUE: [u8; 3] = [31, 119, 180];
const ORANGE: [u8; 3] = [255, 127, 14];

struct Canvas {
    px: Vec<u8>,
}

impl Canvas {
    fn new() -> Canvas {
        Canvas {
            px: vec![255; W * H * 3],
        }
    }

    fn set(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < W && (y as usize) < H {
            let i = (y as usize * W + x as usize) * 3;
            self.px[i..i + 3].copy_from_slice(&c);
        }
    }

    /// A 2-pixel-thick Bresenham line.
    fn line(&mut self, (x0, y0): (i64, i64), (x1, y1): (i64, i64), c: [u8; 3]) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.set(x, y, c);
            self.set(x, y + 1, c);
            self.set(x + 1, y, c);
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

    fn dot(&mut self, (x, y): (i64, i64), c: [u8; 3]) {
        for dy in -2..=2 {
            for dx in -2..=2 {
                self.set(x + dx, y + dy, c);
            }
        }
    }
}

/// Maps a series to pixel coordinates: x over [x0, x1], y over [lo, hi] (bottom to top).
fn to_px(pts: &[(f64, f64)], x0: f64, x1: f64, lo: f64, hi: f64) -> Vec<(i64, i64)> {
    let (pw, ph) = ((W - 2 * MARGIN) as f64, (H - 2 * MARGIN) as f64);
    let sx = if x1 > x0 { pw / (x1 - x0) } else { 0.0 };
    let sy = if hi > lo { ph / (hi - lo) } else { 0.0 };
    pts.iter()
        .map(|&(x, y)| {
            let px = MARGIN as f64 + (x - x0) * sx;
            let py = (H - MARGIN) as f64 - (y - lo) * sy - if hi > lo { 0.0 } else { ph / 2.0 };
            (px.round() as i64, py.round() as i64)
        })
        .collect()
}

/// Renders the chart as RGB pixels `[H, W, 3]` (exposed for tests).
pub fn render(loss: &[(f64, f64)], success: &[(f64, f64)]) -> (usize, usize, Vec<u8>) {
    let mut c = Canvas::new();
    let grey = [220, 220, 220];
    for q in 1..4 {
        let y = (MARGIN + (H - 2 * MARGIN) * q / 4) as i64;
        c.line((MARGIN as i64, y), ((W - MARGIN) as i64, y), grey);
    }
    let (l, r, t, b) = (
        MARGIN as i64,
        (W - MARGIN) as i64,
        MARGIN as i64,
        (H - MARGIN) as i64,
    );
    c.line((l, b), (r, b), [0, 0, 0]);
    c.line((l, t), (l, b), [0, 0, 0]);
    c.line((r, t), (r, b), [0, 0, 0]);
    let xs = loss.iter().chain(success).map(|p| p.0);
    let x0 = xs.clone().fold(f64::INFINITY, f64::min);
    let x1 = xs.fold(f64::NEG_INFINITY, f64::max);
    let ll: Vec<(f64, f64)> = loss
        .iter()
        .filter(|p| p.1.is_finite() && p.1 > 0.0)
        .map(|&(x, y)| (x, y.log10()))
        .collect();
    if !ll.is_empty() {
        let lo = ll.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let hi = ll.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let px = to_px(&ll, x0, x1, lo, hi);
        for w in px.windows(2) {
            c.line(w[0], w[1], BLUE);
        }
        if px.len() == 1 {
            c.dot(px[0], BLUE);
        }
    }
    let sp: Vec<(f64, f64)> = success
        .iter()
        .filter(|p| p.1.is_finite())
        .copied()
        .collect();
    let px = to_px(&sp, x0, x1, 0.0, 1.0);
    for w in px.windows(2) {
        c.line(w[0], w[1], ORANGE);
    }
    for &p in &px {
        c.dot(p, ORANGE);
    }
    (W, H, c.px)
}

/// Writes the chart of `loss` and `success` (step, value) series to `path` as PNG.
pub fn write_curves(path: &Path, loss: &[(f64, f64)], success: &[(f64, f64)]) -> Result<()> {
    let (w, h, px) = render(loss, success);
    let tmp = path.with_extension("png.tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| io_err(&tmp, e))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let png_err = |e: png::EncodingError| ModelError::Io {
        path: tmp.display().to_string(),
        cause: std::io::Error::other(e.to_string()),
    };
    let mut wr = enc.write_header().map_err(png_err)?;
    wr.write_image_data(&px).map_err(png_err)?;
    wr.finish().map_err(png_err)?;
    std::fs::rename(&tmp, path).map_err(|e| io_err(path, e))
}
