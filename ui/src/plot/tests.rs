use super::*;
use plotters::prelude::{ColorMap, ViridisRGB};

/// Width, height and RGB bytes of a PNG file.
fn decode(path: &Path) -> (u32, u32, Vec<u8>) {
    let dec = png::Decoder::new(std::fs::File::open(path).unwrap());
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    buf.truncate(info.buffer_size());
    assert_eq!(info.color_type, png::ColorType::Rgb);
    (info.width, info.height, buf)
}

fn count(px: &[u8], c: RGBColor) -> usize {
    px.chunks(3).filter(|p| *p == [c.0, c.1, c.2]).count()
}

fn non_white(px: &[u8]) -> usize {
    px.chunks(3).filter(|p| *p != [255, 255, 255]).count()
}

fn bar(label: &str, mean: f64, err: Option<f64>, points: &[f64]) -> Bar {
    Bar {
        label: label.into(),
        mean,
        err,
        points: points.to_vec(),
    }
}

fn groups(with_spread: bool) -> Vec<BarGroup> {
    let (e, p1, p2) = if with_spread {
        (Some(0.1), vec![0.7, 0.8, 0.9], vec![0.2, 0.3, 0.4])
    } else {
        (None, vec![], vec![])
    };
    vec![
        BarGroup {
            label: "peg".into(),
            bars: vec![bar("sta", 0.8, e, &p1), bar("lstm", 0.3, e, &p2)],
        },
        BarGroup {
            label: "recall".into(),
            bars: vec![bar("sta", 0.6, e, &p1), bar("lstm", 0.1, e, &p2)],
        },
    ]
}

/// Only the finished PNGs remain in `dir` (no temp files).
fn assert_only(dir: &Path, names: &[&str]) {
    let mut found: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    found.sort();
    let mut want: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    want.sort();
    assert_eq!(found, want);
}

#[test]
fn grouped_bars_draws_bars_by_label_colour_with_errors_and_points() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.png");
    grouped_bars(&plain, "Success", "success rate", 1.0, &groups(false)).unwrap();
    let (w, h, px) = decode(&plain);
    assert_eq!((w, h), CHART_SIZE);
    // Bar areas follow the means (sta 0.8 + 0.6 vs lstm 0.3 + 0.1); a third colour is unused.
    let (sta, lstm) = (count(&px, PALETTE[0]), count(&px, PALETTE[1]));
    assert!(sta > 2 * lstm && lstm > 1000, "bar areas {sta} {lstm}");
    assert_eq!(count(&px, PALETTE[2]), 0);
    let spread = dir.path().join("spread.png");
    grouped_bars(&spread, "Success", "success rate", 1.0, &groups(true)).unwrap();
    let (_, _, px2) = decode(&spread);
    // Error bars and per-seed dots are black marks over the bars.
    let black = |p: &[u8]| count(p, RGBColor(0, 0, 0));
    assert!(
        black(&px2) > black(&px) + 100,
        "{} vs {}",
        black(&px2),
        black(&px)
    );
    assert_only(dir.path(), &["plain.png", "spread.png"]);
}

#[test]
fn line_chart_draws_each_series_linear_and_log() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("lines.png");
    let s = |label: &str, k: f64| Series {
        label: label.into(),
        points: (1..=20)
            .map(|i| (i as f64 * 100.0, k / i as f64, Some(0.05 * k / i as f64)))
            .collect(),
    };
    for log_y in [false, true] {
        line_chart(
            &path,
            "Loss",
            "step",
            "loss",
            &[s("train", 1.0), s("val", 3.0)],
            log_y,
        )
        .unwrap();
        let (w, h, px) = decode(&path);
        assert_eq!((w, h), CHART_SIZE);
        assert!(count(&px, PALETTE[0]) > 300, "log_y {log_y}");
        assert!(count(&px, PALETTE[1]) > 300, "log_y {log_y}");
    }
    let bad = Series {
        label: "val".into(),
        points: vec![(0.0, 1.0, None), (1.0, 0.0, None)],
    };
    let e = line_chart(&path, "t", "x", "y", std::slice::from_ref(&bad), true).unwrap_err();
    assert!(
        e.to_string().contains("series 'val'") && e.to_string().contains("log"),
        "{e}"
    );
    line_chart(&path, "t", "x", "y", &[bad], false).unwrap();
    let nan = Series {
        label: "nan".into(),
        points: vec![(0.0, f64::NAN, None)],
    };
    assert!(line_chart(&path, "t", "x", "y", &[nan], false).is_err());
}

#[test]
fn heatmap_colours_cells_by_value() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("heat.png");
    let map = Heatmap {
        title: "attention".into(),
        x_label: "key".into(),
        y_label: "query".into(),
        values: vec![vec![0.0, 0.5, 1.0], vec![1.0, 0.25, 0.0]],
        row_labels: vec!["q0".into(), "q1".into()],
        col_labels: vec![],
        range: Some((0.0, 1.0)),
    };
    heatmap(&path, &map).unwrap();
    let (w, h, px) = decode(&path);
    assert_eq!((w, h), CHART_SIZE);
    let viridis = |v: f64| ViridisRGB.get_color_normalized(v, 0.0, 1.0);
    // Two cells each of the extreme values: large areas of exactly those colours.
    for v in [0.0, 1.0] {
        assert!(count(&px, viridis(v)) > 20_000, "cells of value {v}");
    }
    let mut ragged = map.clone();
    ragged.values[1].pop();
    let e = heatmap(&path, &ragged).unwrap_err().to_string();
    assert!(e.contains("row 1 has 2 values"), "{e}");
    let mut labels = map.clone();
    labels.col_labels = vec!["a".into()];
    let e = heatmap(&path, &labels).unwrap_err().to_string();
    assert!(e.contains("1 column labels for 3 columns"), "{e}");
}

#[test]
fn figure_places_panels_at_the_requested_size() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("fig.png");
    let map = Heatmap {
        title: "step 4".into(),
        x_label: String::new(),
        y_label: String::new(),
        values: vec![vec![0.1, 0.9], vec![0.4, 0.6]],
        row_labels: vec![],
        col_labels: vec![],
        range: None,
    };
    let bars = BarChart {
        title: "heads".into(),
        y_label: "sum".into(),
        y_min: -1.0,
        y_max: 2.0,
        groups: groups(false),
    };
    let panels = [
        Panel::Heatmap(map.clone()),
        Panel::Bars(bars.clone()),
        Panel::Heatmap(map),
        Panel::Bars(bars),
    ];
    figure(&path, "Attention", (1100, 900), &[2.0, 1.0], &panels).unwrap();
    let (w, h, px) = decode(&path);
    assert_eq!((w, h), (1100, 900));
    assert!(non_white(&px) > 50_000);
    assert!(count(&px, PALETTE[0]) > 1000);
    let e = figure(&path, "x", (1100, 900), &[0.0], &panels).unwrap_err();
    assert!(e.to_string().contains("column widths"), "{e}");
    let mut broken = panels.to_vec();
    if let Panel::Bars(b) = &mut broken[3] {
        b.y_max = f64::NAN;
    }
    let e = figure(&path, "x", (1100, 900), &[2.0, 1.0], &broken).unwrap_err();
    assert!(e.to_string().contains("panel 4: y_max"), "{e}");
    let backwards = Panel::Lines(LineChart {
        title: String::new(),
        x_label: String::new(),
        y_label: String::new(),
        series: vec![Series {
            label: "s".into(),
            points: vec![(1.0, 1.0, None)],
        }],
        log_y: false,
        x_range: Some((5.0, 1.0)),
        y_range: None,
    });
    let e = figure(&path, "", (800, 600), &[1.0], &[backwards]).unwrap_err();
    assert!(e.to_string().contains("x range 5..1"), "{e}");
}

#[test]
fn empty_input_and_bad_paths_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.png");
    let named = |e: PlotError, what: &str| {
        let m = e.to_string();
        assert!(
            m.contains(&path.display().to_string()) && m.contains(what),
            "{m}"
        );
    };
    named(
        grouped_bars(&path, "t", "y", 1.0, &[]).unwrap_err(),
        "no bars",
    );
    named(
        line_chart(&path, "t", "x", "y", &[], false).unwrap_err(),
        "no points",
    );
    let empty = Heatmap {
        title: String::new(),
        x_label: String::new(),
        y_label: String::new(),
        values: vec![],
        row_labels: vec![],
        col_labels: vec![],
        range: None,
    };
    named(heatmap(&path, &empty).unwrap_err(), "no values");
    named(
        figure(&path, "t", (800, 600), &[1.0], &[]).unwrap_err(),
        "no panels",
    );
    assert!(!path.exists());
    let missing = dir.path().join("no/such/dir/bars.png");
    let e = grouped_bars(&missing, "t", "y", 1.0, &groups(false)).unwrap_err();
    assert!(matches!(e, PlotError::Io { .. }), "{e:?}");
    assert!(
        e.to_string().contains(&missing.display().to_string()),
        "{e}"
    );
    assert_only(dir.path(), &[]);
}
