//! Draws one example of every figure kind into a directory, to look at them:
//! `cargo run --release -p crosta-ui --example gallery -- DIR`.

use crosta_ui::plot::*;
use std::path::PathBuf;

fn main() -> Result<(), PlotError> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| ".".into()));
    let bar = |label: &str, mean: f64, points: &[f64]| Bar {
        label: label.into(),
        mean,
        err: Some(0.05 + mean * 0.1),
        points: points.to_vec(),
    };
    let groups: Vec<BarGroup> = ["planar-peg", "planar-recall", "StackCube-v1"]
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let k = 1.0 - 0.25 * i as f64;
            BarGroup {
                label: t.to_string(),
                bars: vec![
                    bar("sta", 0.9 * k, &[0.85 * k, 0.9 * k, 0.95 * k]),
                    bar("lstm", 0.5 * k, &[0.4 * k, 0.5 * k, 0.6 * k]),
                    bar("xattn", 0.7 * k, &[0.65 * k, 0.7 * k, 0.75 * k]),
                    bar("nohist", 0.2 * k, &[0.1 * k, 0.2 * k, 0.3 * k]),
                ],
            }
        })
        .collect();
    grouped_bars(
        &dir.join("bars.png"),
        "Success rate per task",
        "success rate",
        1.0,
        &groups,
    )?;
    let series: Vec<Series> = ["sta", "lstm"]
        .iter()
        .enumerate()
        .map(|(i, l)| Series {
            label: l.to_string(),
            points: (1..=30)
                .map(|s| {
                    let x = s as f64 * 100.0;
                    let y = (1.0 + i as f64) * 2.0 / (s as f64).sqrt();
                    (x, y, Some(y * 0.1))
                })
                .collect(),
        })
        .collect();
    line_chart(
        &dir.join("lines.png"),
        "Training loss",
        "step",
        "loss",
        &series,
        false,
    )?;
    line_chart(
        &dir.join("lines_log.png"),
        "Training loss",
        "step",
        "loss",
        &series,
        true,
    )?;
    let values: Vec<Vec<f64>> = (0..4)
        .map(|r| {
            (0..40)
                .map(|c| ((r * 7 + c * 3) % 11) as f64 / 10.0)
                .collect()
        })
        .collect();
    let map = Heatmap {
        title: "State-transition attention".into(),
        x_label: "window step (4 tokens each, oldest first)".into(),
        y_label: "current token".into(),
        values,
        row_labels: (0..4).map(|i| format!("s{i}")).collect(),
        col_labels: (0..40)
            .map(|i| match i % 4 {
                0 => format!("{}", 20 + i / 4),
                _ => String::new(),
            })
            .collect(),
        range: None,
    };
    heatmap(&dir.join("heatmap.png"), &map)?;
    let heads = BarChart {
        title: "per-head sum".into(),
        y_label: "weight".into(),
        y_min: -1.0,
        y_max: 4.0,
        groups: (0..4)
            .map(|h| BarGroup {
                label: format!("h{h}"),
                bars: vec![Bar {
                    label: String::new(),
                    mean: h as f64 * 1.2 - 0.8,
                    err: None,
                    points: vec![],
                }],
            })
            .collect(),
    };
    let panels = vec![
        Panel::Heatmap(map.clone()),
        Panel::Bars(heads.clone()),
        Panel::Heatmap(map),
        Panel::Bars(heads),
    ];
    figure(
        &dir.join("figure.png"),
        "Attention at steps 4 and 10",
        (1400, 900),
        &[3.0, 1.0],
        &panels,
    )
}
