//! Line charts as PNG (training curves, per-sequence error curves) on the dataset canvas.

use std::path::Path;

use depthgen_datasets::DatasetError;
use depthgen_datasets::viz::{BLACK, Canvas, GREY, Rgb, WHITE, text_width};

/// One named series of (x, y) points.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub colour: Rgb,
    pub points: Vec<(f64, f64)>,
}

/// A chart panel: title, axis names, series.
#[derive(Debug, Clone)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

const PANEL_W: usize = 640;
const PANEL_H: usize = 360;
const MARGIN_L: i64 = 70;
const MARGIN_R: i64 = 20;
const MARGIN_T: i64 = 36;
const MARGIN_B: i64 = 46;

fn fmt_tick(v: f64) -> String {
    if v.abs() >= 100.0 || v == 0.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// Draws `chart` with its top-left corner at (ox, oy).
fn draw(canvas: &mut Canvas, chart: &Chart, ox: i64, oy: i64) {
    let (w, h) = (PANEL_W as i64, PANEL_H as i64);
    let pts = chart.series.iter().flat_map(|s| s.points.iter());
    let (mut x0, mut x1, mut y0, mut y1) =
        (f64::INFINITY, f64::NEG_INFINITY, 0.0f64, f64::NEG_INFINITY);
    for &(x, y) in pts {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !x0.is_finite() {
        (x0, x1, y1) = (0.0, 1.0, 1.0);
    }
    if x1 <= x0 {
        x1 = x0 + 1.0;
    }
    if y1 <= y0 {
        y1 = y0 + 1.0;
    }
    y1 += 0.05 * (y1 - y0);
    let (px0, px1) = (ox + MARGIN_L, ox + w - MARGIN_R);
    let (py0, py1) = (oy + MARGIN_T, oy + h - MARGIN_B);
    let to_px = |x: f64, y: f64| -> (i64, i64) {
        let u = px0 as f64 + (x - x0) / (x1 - x0) * (px1 - px0) as f64;
        let v = py1 as f64 - (y - y0) / (y1 - y0) * (py1 - py0) as f64;
        (u.round() as i64, v.round() as i64)
    };
    canvas.text(ox + MARGIN_L, oy + 8, 2, BLACK, &chart.title);
    for i in 0..=4 {
        let fy = y0 + (y1 - y0) * f64::from(i) / 4.0;
        let (_, v) = to_px(x0, fy);
        canvas.line(px0, v, px1, v, [225, 225, 225]);
        let t = fmt_tick(fy);
        canvas.text(px0 - 6 - text_width(&t, 1), v - 3, 1, BLACK, &t);
        let fx = x0 + (x1 - x0) * f64::from(i) / 4.0;
        let (u, _) = to_px(fx, y0);
        let t = fmt_tick(fx);
        canvas.text(u - text_width(&t, 1) / 2, py1 + 6, 1, BLACK, &t);
    }
    canvas.rect(px0, py0, px1, py1, 1, GREY);
    canvas.text(
        (px0 + px1) / 2 - text_width(&chart.x_label, 1) / 2,
        py1 + 22,
        1,
        BLACK,
        &chart.x_label,
    );
    canvas.text(ox + 4, oy + MARGIN_T - 12, 1, BLACK, &chart.y_label);
    for (k, s) in chart.series.iter().enumerate() {
        let mut prev: Option<(i64, i64)> = None;
        for &(x, y) in &s.points {
            if !(x.is_finite() && y.is_finite()) {
                prev = None;
                continue;
            }
            let p = to_px(x, y);
            if let Some(q) = prev {
                canvas.line(q.0, q.1, p.0, p.1, s.colour);
            } else if s.points.len() == 1 {
                canvas.fill_rect(p.0 - 2, p.1 - 2, p.0 + 2, p.1 + 2, s.colour);
            }
            prev = Some(p);
        }
        let lx = px1 - 170;
        let ly = py0 + 8 + 14 * k as i64;
        canvas.fill_rect(lx, ly + 2, lx + 14, ly + 5, s.colour);
        canvas.text(lx + 20, ly, 1, BLACK, &s.name);
    }
}

/// Writes `charts` stacked vertically into one PNG.
pub fn save_charts(path: &Path, charts: &[Chart]) -> Result<(), DatasetError> {
    let mut canvas = Canvas::new(PANEL_W, PANEL_H * charts.len().max(1), WHITE);
    for (i, c) in charts.iter().enumerate() {
        draw(&mut canvas, c, 0, (i * PANEL_H) as i64);
    }
    canvas.save(path)
}
