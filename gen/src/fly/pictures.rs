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
        "world {} ({}), {}: {:?} after {:.1} s, path {:.1} m, min clearance {:.2} m, max c {:.2}",
        result.world,
        world.family.name(),
        result.perception,
        result.outcome,
        result.time_s,
        result.path_length_m,
        result.min_clearance_m,
        result.max_c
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
