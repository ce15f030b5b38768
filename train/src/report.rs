//! Pictures of an evaluation: per-sample panels as thesis fig. 2.20/2.21 (RGB, target grid,
//! predicted grid, error) and per-sequence error curves as fig. 2.11 (error of the grid's min,
//! mean and max along a sequence).

use std::path::Path;

use depthgen_datasets::viz::{self, BLACK, Canvas, WHITE};
use depthgen_datasets::{DatasetError, SequenceReader};

use crate::data::{Sample, TrainData};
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
