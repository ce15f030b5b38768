//! A flight's pictures: top-down map (thesis fig. 4.1) and the axes against time (fig. 4.4).

use std::path::Path;

use depthgen_datasets::viz;
use depthgen_plot::{self as plot, MapChart, Panel};

use super::{FlightResult, Outcome};
use crate::GenError;
use crate::world::World;

/// `png` (the top-down map) and `<stem>-axes.png` beside it (x, y, z and c against time).
pub(super) fn save_pictures(
    png: &Path,
    world: &World,
    (start, goal): (&[f64; 3], &[f64; 3]),
    path: &[PathSample],
    result: &FlightResult,
) -> Result<(), GenError> {
    let map = top_down(world, start, goal, path, result);
    plot::save_png(png, &[Panel::Map(map)], &crate::inspect::map_layout(world))?;
    let mut name = png.file_stem().unwrap_or_default().to_os_string();
    name.push("-axes.png");
    let t: Vec<f64> = path.iter().map(|s| s.t).collect();
    let p: Vec<[f64; 3]> = path.iter().map(|s| s.p).collect();
    let p_ref: Vec<[f64; 3]> = path.iter().map(|s| s.p_ref).collect();
    let c: Vec<f64> = path.iter().map(|s| s.c).collect();
    let panels = plot::position_panels(
        &format!("world {} {}", result.world, result.perception),
        &t,
        &p,
        &p_ref,
        &c,
    );
    let layout = plot::Layout {
        panel_width: 720,
        panel_height: 260,
        columns: 1,
    };
    plot::save_png(&png.with_file_name(name), &panels, &layout)?;
    Ok(())
}

/// A sample of the flown path for pictures.
#[derive(Debug, Clone, Copy)]
pub(super) struct PathSample {
    pub(super) t: f64,
    pub(super) p: [f64; 3],
    pub(super) p_ref: [f64; 3],
    pub(super) c: f64,
}

/// Thesis fig. 4.1 from above: obstacles, the reference (dashed), the flown path coloured by c
/// (turbo, 0 to 0.5), start, goal, and a cross where a collision happened.
fn top_down(
    world: &World,
    start: &[f64; 3],
    goal: &[f64; 3],
    path: &[PathSample],
    result: &FlightResult,
) -> MapChart {
    let title = format!(
        "world {} ({}), {}: {:?} after {:.1} s, path {:.1} m, min clearance {:.2} m, max c {}",
        result.world,
        world.family.name(),
        result.perception,
        result.outcome,
        result.time_s,
        result.path_length_m,
        result.min_clearance_m,
        result
            .max_c
            .map_or_else(|| "n/a".to_string(), |c| format!("{c:.2}"))
    );
    let mut map = crate::inspect::obstacle_map(world, title);
    map.paths.push(plot::Series::dashed(
        "reference",
        plot::RED,
        path.iter().map(|s| (s.p_ref[0], s.p_ref[1])).collect(),
    ));
    map.paths.push(plot::Series {
        point_colours: path
            .iter()
            .map(|s| viz::turbo((s.c / 0.5).clamp(0.0, 1.0)))
            .collect(),
        ..plot::Series::line(
            "flown path, coloured by c (0 blue .. 0.5 red)",
            viz::turbo(0.0),
            path.iter().map(|s| (s.p[0], s.p[1])).collect(),
        )
    });
    for (name, p, colour) in [("start", start, plot::BLUE), ("goal", goal, plot::GREEN)] {
        map.markers.push(plot::Marker {
            name: name.into(),
            at: [p[0], p[1]],
            colour,
            shape: plot::MarkerShape::Square,
        });
    }
    if result.outcome == Outcome::Collision
        && let Some(last) = path.last()
    {
        map.markers.push(plot::Marker {
            name: "collision".into(),
            at: [last.p[0], last.p[1]],
            colour: plot::RED,
            shape: plot::MarkerShape::Cross,
        });
    }
    map
}

/// One camera frame of a `run:` flight kept for its grid picture.
#[derive(Debug, Clone)]
pub(super) struct GridSnapshot {
    pub(super) time_s: f64,
    pub(super) rgb: Vec<u8>,
    pub(super) oracle: Vec<f32>,
    pub(super) predicted: Vec<f32>,
}

/// Frames of a flight's grid picture: the last ones before it ended, this many.
pub(super) const GRID_PICTURE_FRAMES: usize = 4;

/// `<stem>-grids.png`: the last frames of a `run:` flight, each as the oracle grid (left) and
/// the model's grid (right) on the camera image, cells coloured by depth (red below 1 m,
/// orange below 2 m, yellow below 3 m): where the model missed what hit the drone.
pub(super) fn save_grid_picture(
    png: &Path,
    frames: &[GridSnapshot],
    (width, height): (usize, usize),
    result: &FlightResult,
) -> Result<(), GenError> {
    if frames.is_empty() {
        return Ok(());
    }
    // Small cameras drawn 2x so the cell values stay readable.
    let zoom = if height < 272 { 2 } else { 1 };
    let (w, h) = (width * zoom, height * zoom);
    let caption = 12;
    let top = 14;
    let mut c = viz::Canvas::new(2 * w + 6, top + frames.len() * (h + caption), [30, 30, 30]);
    let title = format!(
        "WORLD {} {} {}   LEFT: ORACLE GRID   RIGHT: MODEL GRID (M)",
        result.world,
        outcome_word(result.outcome),
        result.perception.to_uppercase()
    );
    c.text(4, 3, 1, viz::WHITE, &title);
    for (i, f) in frames.iter().enumerate() {
        let y = top + i * (h + caption);
        let rgb = zoomed(&f.rgb, (width, height), zoom);
        for (x, grid) in [(0, &f.oracle), (w + 6, &f.predicted)] {
            c.blit(&rgb, w, h, x, y);
            draw_grid(&mut c, grid, (x, y), (w, h));
        }
        c.text(
            4,
            (y + h + 2) as i64,
            1,
            viz::WHITE,
            &format!("T = {:.2} S", f.time_s),
        );
    }
    let mut name = png.file_stem().unwrap_or_default().to_os_string();
    name.push("-grids.png");
    c.save(&png.with_file_name(name))?;
    Ok(())
}

fn outcome_word(outcome: Outcome) -> &'static str {
    match outcome {
        Outcome::Success => "SUCCESS",
        Outcome::Collision => "COLLISION",
        Outcome::Timeout => "TIMEOUT",
    }
}

/// Nearest-neighbour upscaling of interleaved RGB by `zoom`.
fn zoomed(rgb: &[u8], (w, h): (usize, usize), zoom: usize) -> Vec<u8> {
    if zoom == 1 {
        return rgb.to_vec();
    }
    let mut out = Vec::with_capacity(rgb.len() * zoom * zoom);
    for row in 0..h * zoom {
        let src_row = &rgb[(row / zoom) * w * 3..][..w * 3];
        for px in src_row.chunks_exact(3) {
            for _ in 0..zoom {
                out.extend_from_slice(px);
            }
        }
    }
    out
}

/// The 4 x 7 grid over an image at (x, y) of size (w, h): cell outlines in their depth's colour
/// and each cell's depth.
fn draw_grid(c: &mut viz::Canvas, grid: &[f32], (x, y): (usize, usize), (w, h): (usize, usize)) {
    use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
    for (i, &d) in grid.iter().enumerate().take(GRID_ROWS * GRID_COLS) {
        let (r, k) = (i / GRID_COLS, i % GRID_COLS);
        let (u0, u1) = ((k * w / GRID_COLS) as i64, ((k + 1) * w / GRID_COLS) as i64);
        let (v0, v1) = ((r * h / GRID_ROWS) as i64, ((r + 1) * h / GRID_ROWS) as i64);
        let colour = match d {
            d if d < 1.0 => viz::RED,
            d if d < 2.0 => [250, 140, 30],
            d if d < 3.0 => viz::YELLOW,
            _ => viz::GREEN,
        };
        let (ox, oy) = (x as i64, y as i64);
        c.rect(
            ox + u0 + 1,
            oy + v0 + 1,
            ox + u1 - 1,
            oy + v1 - 1,
            1,
            colour,
        );
        c.label(ox + u0 + 4, oy + v1 - 11, 1, colour, &format!("{d:.1}"));
    }
}
