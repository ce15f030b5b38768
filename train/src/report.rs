//! Pictures of an evaluation: per-sample panels as thesis fig. 2.20/2.21 (RGB, target grid,
//! predicted grid, error) and per-sequence error curves as fig. 2.11 (error of the grid's min,
//! mean and max along a sequence).

use std::path::Path;

use depthgen_datasets::viz::{self, BLACK, Canvas, WHITE};
use depthgen_datasets::{DatasetError, SequenceReader};
use depthgen_deploy::collision::risk::BandRate;

use crate::data::{Sample, TrainData};
use crate::trainer::{Evaluation, RunConfig};
use depthgen_plot::{self as plot, Axis, LineChart, Panel, PlotError, Series};

const THUMB_W: usize = 280;
const CELL: usize = 40;

fn draw_grid(
    canvas: &mut Canvas,
    grid: &[f32],
    (rows, cols): (usize, usize),
    x: i64,
    y: i64,
    error: bool,
) {
    for r in 0..rows {
        for c in 0..cols {
            let v = f64::from(grid[r * cols + c]);
            let colour = if error {
                viz::turbo((v / 2.0).clamp(0.0, 1.0))
            } else {
                viz::depth_colour(v, 0.3, 10.0)
            };
            let (x0, y0) = (x + (c * CELL) as i64, y + (r * CELL) as i64);
            canvas.fill_rect(x0, y0, x0 + CELL as i64 - 1, y0 + CELL as i64 - 1, colour);
            canvas.label(x0 + 3, y0 + 15, 1, WHITE, &format!("{v:.1}"));
        }
    }
}

fn thumbnail(rgb: &[u8], width: usize, height: usize, out_w: usize) -> (Vec<u8>, usize, usize) {
    let out_h = (height * out_w).div_ceil(width.max(1));
    let mut out = vec![0u8; out_w * out_h * 3];
    for y in 0..out_h {
        let sy = (y * height / out_h).min(height - 1);
        for x in 0..out_w {
            let sx = (x * width / out_w).min(width - 1);
            out[(y * out_w + x) * 3..][..3].copy_from_slice(&rgb[(sy * width + sx) * 3..][..3]);
        }
    }
    (out, out_w, out_h)
}

/// Up to `count` panels (evenly spaced over `samples`) in one PNG: RGB of the window's last
/// frame, target grid, predicted grid, |error|; values in m.
pub fn save_panels(
    path: &Path,
    data_dir: &Path,
    data: &TrainData,
    samples: &[Sample],
    predictions: &[f32],
    count: usize,
    title: &str,
) -> Result<(), DatasetError> {
    let (rows, cols) = data.grid;
    let cells = rows * cols;
    let picks: Vec<usize> = if samples.len() <= count {
        (0..samples.len()).collect()
    } else {
        (0..count).map(|i| i * samples.len() / count).collect()
    };
    let cam = &data.camera;
    let thumb_h = (cam.height as usize * THUMB_W).div_ceil(cam.width.max(1) as usize);
    let row_h = thumb_h.max(rows * CELL) + 28;
    let width = THUMB_W + 3 * (cols * CELL + 16) + 24;
    let mut canvas = Canvas::new(width, 30 + row_h * picks.len().max(1), WHITE);
    canvas.text(8, 8, 2, BLACK, title);
    let mut open: Option<(usize, SequenceReader)> = None;
    for (row, &i) in picks.iter().enumerate() {
        let s = samples[i];
        let seq = &data.sequences[s.sequence];
        if open.as_ref().is_none_or(|(k, _)| *k != s.sequence) {
            open = Some((s.sequence, SequenceReader::open(&data_dir.join(&seq.file))?));
        }
        let (_, reader) = open.as_mut().expect("opened above");
        let frame = reader.frame(s.frame)?;
        let (thumb, tw, th) = thumbnail(
            &frame.rgb,
            frame.width as usize,
            frame.height as usize,
            THUMB_W,
        );
        let y = 30 + row * row_h;
        canvas.blit(&thumb, tw, th, 8, y + 20);
        let target = &seq.grids[s.frame * cells..][..cells];
        let pred = &predictions[i * cells..][..cells];
        let err: Vec<f32> = pred
            .iter()
            .zip(target)
            .map(|(p, t)| (p - t).abs())
            .collect();
        canvas.text(
            8,
            y as i64 + 4,
            1,
            BLACK,
            &format!("seq {} frame {}", seq.index, s.frame),
        );
        for (k, (name, grid, is_err)) in [
            ("target", target, false),
            ("predicted", pred, false),
            ("abs error", &err[..], true),
        ]
        .into_iter()
        .enumerate()
        {
            let x = (THUMB_W + 16 + k * (cols * CELL + 16)) as i64;
            canvas.text(x, y as i64 + 4, 1, BLACK, name);
            draw_grid(&mut canvas, grid, (rows, cols), x, y as i64 + 20, is_err);
        }
    }
    canvas.save(path)
}

/// Fig. 2.11 for one sequence: |min|, |mean|, |max| errors of the grid per frame, m.
pub fn save_sequence_curves(
    path: &Path,
    data: &TrainData,
    samples: &[Sample],
    predictions: &[f32],
    sequence: usize,
    title: &str,
) -> Result<(), PlotError> {
    let cells = data.grid.0 * data.grid.1;
    let seq = &data.sequences[sequence];
    let mut series = [
        ("grid min", plot::BLUE, Vec::new()),
        ("grid mean", plot::GREEN, Vec::new()),
        ("grid max", plot::RED, Vec::new()),
    ];
    for (i, s) in samples
        .iter()
        .enumerate()
        .filter(|(_, s)| s.sequence == sequence)
    {
        let target = &seq.grids[s.frame * cells..][..cells];
        let pred = &predictions[i * cells..][..cells];
        let stat = |g: &[f32], k: usize| -> f64 {
            match k {
                0 => f64::from(g.iter().copied().fold(f32::INFINITY, f32::min)),
                1 => g.iter().map(|&v| f64::from(v)).sum::<f64>() / g.len() as f64,
                _ => f64::from(g.iter().copied().fold(f32::NEG_INFINITY, f32::max)),
            }
        };
        for (k, (_, _, pts)) in series.iter_mut().enumerate() {
            pts.push((s.frame as f64, (stat(pred, k) - stat(target, k)).abs()));
        }
    }
    let mut chart = LineChart::new(
        title,
        "frame",
        "abs error (m)",
        series
            .into_iter()
            .map(|(name, colour, points)| Series::line(name, colour, points))
            .collect(),
    );
    chart.x_axis = Axis::Integer;
    plot::save_png(path, &[Panel::Line(chart)], &plot::Layout::column())
}

/// Depth-Anything-S (metric, fine-tuned) on NYU Depth V2 as published: (delta1, AbsRel, RMSE m).
pub const DA_S_NYU: (f64, f64, f64) = (0.961, 0.073, 0.261);

/// What a run is called in reports.
pub fn model_name(rc: &RunConfig) -> &'static str {
    if rc.baseline {
        "scratch baseline"
    } else {
        "model"
    }
}

/// `eval-<split>.json`: the metrics beside the constant mean's, with the run's settings and
/// versions; the published Depth-Anything-S figures for NYU data.
pub fn eval_json(
    rc: &RunConfig,
    (run, data): (&Path, &Path),
    split: &str,
    ev: &Evaluation,
    nyu: bool,
) -> serde_json::Value {
    serde_json::json!({
        "run": run.display().to_string(),
        "data": data.display().to_string(),
        "split": split,
        "model": model_name(rc),
        "encoder": rc.config.encoder,
        "decoder": rc.config.decoder,
        "loss": ev.loss,
        "metrics": ev.metrics,
        "constant_mean_baseline": ev.baseline,
        "published_depth_anything_s_nyu": nyu.then(|| serde_json::json!({
            "delta1": DA_S_NYU.0, "abs_rel": DA_S_NYU.1, "rmse_m": DA_S_NYU.2,
            "note": "full-resolution depth maps; metrics.depth is over 4x7 grid minima",
        })),
        "versions": crate::trainer::versions(),
    })
}

/// `errors-<split>-seqNNNNN.png` (fig. 2.11) for the first four sequences `samples` visit.
pub fn save_error_curves(
    run: &Path,
    (split, name): (&str, &str),
    data: &TrainData,
    samples: &[Sample],
    predictions: &[f32],
) -> Result<(), PlotError> {
    let mut seen = Vec::new();
    for s in samples {
        if !seen.contains(&s.sequence) && seen.len() < 4 {
            seen.push(s.sequence);
            let index = data.sequences[s.sequence].index;
            save_sequence_curves(
                &run.join(format!("errors-{split}-seq{index:05}.png")),
                data,
                samples,
                predictions,
                s.sequence,
                &format!("{name} - error of the grid min, mean, max - sequence {index}"),
            )?;
        }
    }
    Ok(())
}

/// The terminal table of `depthgen eval`: grid errors and bands against the constant mean,
/// then the standard depth metrics over the grid cells; one line each, newline-terminated.
pub fn eval_table(name: &str, split: &str, ev: &Evaluation, nyu: bool) -> String {
    use std::fmt::Write as _;
    let (m, b) = (&ev.metrics, &ev.baseline);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{name} on {split} ({} windows)        model   constant-mean",
        m.samples
    );
    for (label, a, c) in [
        ("grid MAE, m", m.mae_m, b.mae_m),
        ("min error, m", m.min_error_m, b.min_error_m),
        ("mean error, m", m.mean_error_m, b.mean_error_m),
        ("max error, m", m.max_error_m, b.max_error_m),
        ("AbsRel", m.abs_rel, b.abs_rel),
        ("RMSE, m", m.rmse_m, b.rmse_m),
        ("delta<1.25", m.delta1, b.delta1),
        ("d error, m", m.d_error_m, b.d_error_m),
    ] {
        metric_row(&mut s, label, a, c);
    }
    for (bm, bb) in m.bands.iter().zip(&b.bands) {
        let _ = writeln!(
            s,
            "  band {:>4.1}-{:<4.1} m  {:>10.4} {:>12.4}  ({} cells)",
            bm.lo_m, bm.hi_m, bm.mae_m, bb.mae_m, bm.cells
        );
    }
    s.push_str(&risk_table(ev));
    s.push_str(&depth_metrics_table(ev, nyu));
    s
}

/// One table row: a metric of the model and of the constant mean.
fn metric_row(s: &mut String, label: &str, model: f64, baseline: f64) {
    use std::fmt::Write as _;
    let _ = writeln!(s, "  {label:<16} {model:>10.4} {baseline:>12.4}");
}

/// One table row per distance band: the model's and the constant mean's rate.
fn band_rate_rows(s: &mut String, label: &str, model: &[BandRate], baseline: &[BandRate]) {
    use std::fmt::Write as _;
    for (bm, bb) in model.iter().zip(baseline) {
        let _ = writeln!(
            s,
            "  {label} {:>4.1}-{:<4.1} m {:>7.4} {:>12.4}  ({} cells)",
            bm.lo_m, bm.hi_m, bm.rate, bb.rate, bm.cells
        );
    }
}

/// Missed obstacles and phantoms in the corridor cells, model against the constant mean.
fn risk_table(ev: &Evaluation) -> String {
    use std::fmt::Write as _;
    let (m, b) = (&ev.metrics.risk, &ev.baseline.risk);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "corridor cells ({}): missed obstacle (pred > truth by > max(0.5 m, 50%)), phantom (the mirror)",
        m.corridor_cells
    );
    for (label, a, c) in [
        ("missed rate", m.missed_rate, b.missed_rate),
        ("phantom rate", m.phantom_rate, b.phantom_rate),
    ] {
        metric_row(&mut s, label, a, c);
    }
    band_rate_rows(
        &mut s,
        "missed, true",
        &m.missed_by_true_depth,
        &b.missed_by_true_depth,
    );
    band_rate_rows(
        &mut s,
        "phantom, pred",
        &m.phantom_by_predicted_depth,
        &b.phantom_by_predicted_depth,
    );
    s
}

/// The standard depth metrics of the model and the constant mean (and the published figures).
fn depth_metrics_table(ev: &Evaluation, nyu: bool) -> String {
    use std::fmt::Write as _;
    let (d, bd) = (&ev.metrics.depth, &ev.baseline.depth);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "standard depth metrics over {} measured cells (target in (1e-3, 10] m; 4x7 grid minima, not pixels)",
        d.cells
    );
    let _ = writeln!(
        s,
        "  {:<16} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}",
        "", "AbsRel", "RMSE", "log10", "d1", "d2", "d3"
    );
    for (label, x) in [("model", d), ("constant-mean", bd)] {
        let _ = writeln!(
            s,
            "  {label:<16} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4} {:>8.4}",
            x.abs_rel, x.rmse_m, x.log10, x.delta1, x.delta2, x.delta3
        );
    }
    if nyu {
        let _ = writeln!(
            s,
            "  {:<16} {:>8.3} {:>8.3} {:>8} {:>8.3} {:>8} {:>8}   published, on full-resolution NYU depth maps: not the same quantity",
            "Depth-Anything-S", DA_S_NYU.1, DA_S_NYU.2, "-", DA_S_NYU.0, "-", "-"
        );
    }
    s
}
