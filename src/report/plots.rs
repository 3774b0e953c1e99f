//! Line plots of training logs and bar charts of evaluation tables (plotters, PNG).
use super::{draw_err, ensure_font, save_png, FONT};
use crate::{Error, Result};
use plotters::prelude::*;
use std::path::Path;

/// Size (px) of every plot.
pub const PLOT_SIZE: (u32, u32) = (960, 540);

/// Series colours, in order (a colour-blind-safe palette).
pub const PALETTE: [RGBColor; 8] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(120, 120, 120),
    RGBColor(240, 228, 66),
];

/// (step, value) of `key` on every line of a JSONL log that has both as numbers.
/// A line that is not a JSON object is an error naming the file and line.
pub fn read_series(path: &Path, key: &str) -> Result<Vec<(f64, f64)>> {
    let text = std::fs::read_to_string(path).map_err(Error::io(path))?;
    let mut out = vec![];
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v: serde_json::Value = serde_json::from_str(line).map_err(|e| {
            Error::Data(format!("{} line {}: not JSON: {e}", path.display(), i + 1))
        })?;
        let obj = v.as_object().ok_or_else(|| {
            Error::Data(format!(
                "{} line {}: not a JSON object",
                path.display(),
                i + 1
            ))
        })?;
        let num = |k: &str| obj.get(k).and_then(|x| x.as_f64());
        if let (Some(s), Some(y)) = (num("step"), num(key)) {
            out.push((s, y));
        }
    }
    Ok(out)
}

fn range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
        (a.min(v), b.max(v))
    });
    if lo == hi {
        (lo - 0.5, hi + 0.5)
    } else {
        (lo, hi)
    }
}

/// Plot `keys` against `step` for each labelled JSONL log (one line per run and key) into
/// `out` (PNG, `PLOT_SIZE`). Errors when no log has any of the keys.
pub fn loss_curves(runs: &[(&str, &Path)], keys: &[&str], out: &Path) -> Result<()> {
    let mut series = vec![];
    for (label, path) in runs {
        for key in keys {
            let pts = read_series(path, key)?;
            if !pts.is_empty() {
                let name = if keys.len() > 1 {
                    format!("{label} {key}")
                } else {
                    label.to_string()
                };
                series.push((name, pts));
            }
        }
    }
    if series.is_empty() {
        let files: Vec<_> = runs.iter().map(|(_, p)| p.display().to_string()).collect();
        return Err(Error::Data(format!(
            "loss curves: none of {keys:?} with a `step` in {files:?}"
        )));
    }
    ensure_font()?;
    let all = || series.iter().flat_map(|(_, p)| p.iter());
    let (x0, x1) = range(all().map(|p| p.0));
    let (y0, y1) = range(all().map(|p| p.1));
    let pad = (y1 - y0) * 0.05;
    let (w, h) = PLOT_SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let what = out.display().to_string();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(&what))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(keys.join(", "), (FONT, 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d(x0..x1, (y0 - pad)..(y1 + pad))
            .map_err(draw_err(&what))?;
        chart
            .configure_mesh()
            .x_desc("step")
            .label_style((FONT, 14))
            .draw()
            .map_err(draw_err(&what))?;
        for (i, (name, pts)) in series.iter().enumerate() {
            let c = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(draw_err(&what))?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], c.stroke_width(3)));
        }
        chart
            .configure_series_labels()
            .label_font((FONT, 14))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err(&what))?;
        root.present().map_err(draw_err(&what))?;
    }
    save_png(buf, w, h, out)
}

/// One bar panel per metric (its own scale), one bar per arm in `PALETTE` order:
/// `values[arm][metric]`; a non-finite value leaves its bar out.
pub fn metric_bars(arms: &[&str], metrics: &[&str], values: &[Vec<f64>], out: &Path) -> Result<()> {
    if arms.is_empty() || metrics.is_empty() {
        return Err(Error::Data("metric bars: no arms or no metrics".into()));
    }
    if values.len() != arms.len() || values.iter().any(|r| r.len() != metrics.len()) {
        return Err(Error::Data(format!(
            "metric bars: values must be {} arms x {} metrics, got rows of {:?}",
            arms.len(),
            metrics.len(),
            values.iter().map(|r| r.len()).collect::<Vec<_>>()
        )));
    }
    ensure_font()?;
    let (w, h) = PLOT_SIZE;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    let what = out.display().to_string();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err(&what))?;
        let panels = root.split_evenly((1, metrics.len()));
        for (m, panel) in panels.iter().enumerate() {
            let col: Vec<f64> = values
                .iter()
                .map(|r| r[m])
                .filter(|v| v.is_finite())
                .collect();
            let (lo, hi) = range(col.iter().copied().chain([0.0]));
            let pad = (hi - lo) * 0.08;
            let x_label = |x: &SegmentValue<usize>| match x {
                SegmentValue::CenterOf(i) if *i < arms.len() => arms[*i].to_string(),
                _ => String::new(),
            };
            let mut chart = ChartBuilder::on(panel)
                .caption(metrics[m], (FONT, 20))
                .margin(10)
                .x_label_area_size(40)
                .y_label_area_size(52)
                .build_cartesian_2d((0..arms.len() - 1).into_segmented(), lo.min(0.0)..hi + pad)
                .map_err(draw_err(&what))?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_label_formatter(&x_label)
                .label_style((FONT, 13))
                .draw()
                .map_err(draw_err(&what))?;
            let bars = values.iter().enumerate().filter_map(|(a, r)| {
                let v = r[m];
                v.is_finite().then(|| {
                    let c = PALETTE[a % PALETTE.len()];
                    let mut bar = Rectangle::new(
                        [
                            (SegmentValue::Exact(a), 0.0),
                            (SegmentValue::Exact(a + 1), v),
                        ],
                        c.filled(),
                    );
                    bar.set_margin(0, 0, 6, 6);
                    bar
                })
            });
            chart.draw_series(bars).map_err(draw_err(&what))?;
        }
        root.present().map_err(draw_err(&what))?;
    }
    save_png(buf, w, h, out)
}
