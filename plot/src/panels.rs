//! The panel types: line, bar, rate and map charts with their series and markers, and the
//! panels of thesis fig. 4.4.

use crate::{BLUE, GREY, RED, Rgb};

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    Line,
    Dashed,
    Points,
}

/// One named series of (x, y) points; NaN or infinite points are skipped (a line breaks there).
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub colour: Rgb,
    pub points: Vec<(f64, f64)>,
    pub mark: Mark,
    /// Per-point colours (a path coloured by speed); empty: `colour` throughout.
    pub point_colours: Vec<Rgb>,
}

impl Series {
    /// A solid line.
    pub fn line(name: impl Into<String>, colour: Rgb, points: Vec<(f64, f64)>) -> Self {
        Self {
            name: name.into(),
            colour,
            points,
            mark: Mark::Line,
            point_colours: Vec::new(),
        }
    }

    /// A dashed line (references, thresholds).
    pub fn dashed(name: impl Into<String>, colour: Rgb, points: Vec<(f64, f64)>) -> Self {
        Self {
            mark: Mark::Dashed,
            ..Self::line(name, colour, points)
        }
    }

    /// Unconnected dots.
    pub fn points(name: impl Into<String>, colour: Rgb, points: Vec<(f64, f64)>) -> Self {
        Self {
            mark: Mark::Points,
            ..Self::line(name, colour, points)
        }
    }
}

/// What an axis counts: continuous values, or whole numbers (frames, epochs, counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Axis {
    Continuous,
    Integer,
}

/// A line chart. Axis titles carry the unit, e.g. "abs error (m)".
#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub x_axis: Axis,
    pub y_axis: Axis,
    /// Keep 0 on the y axis (errors, losses, probabilities).
    pub y_from_zero: bool,
    pub series: Vec<Series>,
}

impl LineChart {
    /// A chart with continuous axes and y from zero.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
        series: Vec<Series>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            x_axis: Axis::Continuous,
            y_axis: Axis::Continuous,
            y_from_zero: true,
            series,
        }
    }
}

/// A histogram: bin i counts [edges[i], edges[i + 1]); the last bin counts from its edge up.
#[derive(Debug, Clone)]
pub struct BarChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
    pub colour: Rgb,
    /// Print each bin's share of the total above its bar.
    pub shares: bool,
}

/// Grouped bars of rates in [0, 1] with their confidence intervals (outcome rates per
/// perception mode): `values[c][g]` = (rate, low, high) of group g in category c.
#[derive(Debug, Clone)]
pub struct RateChart {
    pub title: String,
    pub y_label: String,
    pub categories: Vec<String>,
    pub groups: Vec<(String, Rgb)>,
    pub values: Vec<Vec<(f64, f64, f64)>>,
}

/// A marker on a map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MarkerShape {
    Square,
    Cross,
    Circle,
}

/// A named point on a map (start, goal, collision).
#[derive(Debug, Clone)]
pub struct Marker {
    pub name: String,
    pub at: [f64; 2],
    pub colour: Rgb,
    pub shape: MarkerShape,
}

/// A top-down map in metres with equal scales on both axes (thesis fig. 4.1): filled
/// rectangles and discs (obstacles), paths, markers.
#[derive(Debug, Clone)]
pub struct MapChart {
    pub title: String,
    /// [x_min, x_max, y_min, y_max], m.
    pub extent: [f64; 4],
    /// Filled axis-aligned rectangles [x0, y0, x1, y1], m.
    pub rects: Vec<([f64; 4], Rgb)>,
    /// Filled discs: centre, radius (m).
    pub discs: Vec<([f64; 2], f64, Rgb)>,
    pub paths: Vec<Series>,
    pub markers: Vec<Marker>,
}

/// One panel of a figure.
#[derive(Debug, Clone)]
pub enum Panel {
    Line(LineChart),
    Bar(BarChart),
    Map(MapChart),
    Rates(RateChart),
}

/// Thesis fig. 4.4: one panel per axis with the position and its reference over time, and one
/// with the collision probability (the controller's c at its current node). `t` in s, positions
/// in m.
pub fn position_panels(
    title: &str,
    t: &[f64],
    position: &[[f64; 3]],
    reference: &[[f64; 3]],
    collision_probability: &[f64],
) -> Vec<Panel> {
    let axis = |k: usize, v: &[[f64; 3]]| -> Vec<(f64, f64)> {
        t.iter().zip(v).map(|(&t, p)| (t, p[k])).collect()
    };
    let mut panels: Vec<Panel> = ["x", "y", "z"]
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let mut c = LineChart::new(
                format!("{title}: {name} position"),
                "time (s)",
                format!("{name} (m)"),
                vec![
                    Series::line("position", BLUE, axis(k, position)),
                    Series::dashed("reference", GREY, axis(k, reference)),
                ],
            );
            c.y_from_zero = false;
            Panel::Line(c)
        })
        .collect();
    panels.push(Panel::Line(LineChart::new(
        format!("{title}: collision probability"),
        "time (s)",
        "c (-)",
        vec![Series::line(
            "c at the current node",
            RED,
            t.iter()
                .copied()
                .zip(collision_probability.iter().copied())
                .collect(),
        )],
    )));
    panels
}
