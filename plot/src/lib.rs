//! depthgen's charts: line charts, bar charts (histograms) and top-down maps, drawn by plotters
//! on its bitmap backend with an embedded font (DejaVu Sans, so no system font is needed) and
//! written as PNG. Every chart in the product goes through these helpers, so they share the
//! same axes: ticks at round values (1, 2, 5 x 10^k; whole numbers for counts, frames and
//! epochs), units in the axis titles, titles shrunk to fit, legends in their own row below the
//! plot where they cannot cover data, and non-finite values skipped rather than drawn.
//! Pictures that are images rather than charts (frame + grid + depth panels) stay on the
//! dataset canvas.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

/// DejaVu Sans (Bitstream Vera licence: `fonts/LICENSE-DejaVu.txt`).
const FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");
const FAMILY: &str = "sans-serif";

/// An sRGB colour.
pub type Rgb = [u8; 3];

pub const BLUE: Rgb = [31, 119, 180];
pub const ORANGE: Rgb = [255, 127, 14];
pub const GREEN: Rgb = [44, 160, 44];
pub const RED: Rgb = [214, 39, 40];
pub const PURPLE: Rgb = [148, 103, 189];
pub const GREY: Rgb = [127, 127, 127];
pub const BLACK: Rgb = [0, 0, 0];

/// Errors writing a chart.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("drawing the chart: {0}")]
    Draw(String),
    #[error("{0}")]
    Invalid(String),
}

fn draw_error<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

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

/// Panel size in pixels and how many panels per row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub panel_width: u32,
    pub panel_height: u32,
    pub columns: u32,
}

impl Layout {
    /// `count` panels of 640 x 360 stacked vertically.
    pub fn column() -> Self {
        Self {
            panel_width: 640,
            panel_height: 360,
            columns: 1,
        }
    }

    /// Width and height of a figure of `panels` panels.
    pub fn size(&self, panels: usize) -> (u32, u32) {
        let columns = self.columns.max(1);
        let rows = (panels as u32).div_ceil(columns).max(1);
        (self.panel_width * columns, self.panel_height * rows)
    }
}

/// The step between round ticks (1, 2 or 5 x 10^k) that puts at most `max_ticks` ticks on a
/// span of `span`.
pub fn nice_step(span: f64, max_ticks: usize) -> f64 {
    let intervals = max_ticks.saturating_sub(1).max(1) as f64;
    let raw = if span.is_finite() && span > 0.0 {
        span / intervals
    } else {
        1.0
    };
    let magnitude = 10f64.powf(raw.log10().floor());
    let fraction = raw / magnitude;
    let nice = if fraction <= 1.0 {
        1.0
    } else if fraction <= 2.0 {
        2.0
    } else if fraction <= 5.0 {
        5.0
    } else {
        10.0
    };
    nice * magnitude
}

/// Round ticks covering [lo, hi]: multiples of [`nice_step`], the first at or below `lo`, the
/// last at or above `hi`. A degenerate or non-finite range gets a unit span.
pub fn nice_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    let (lo, hi) = span(lo, hi);
    let step = nice_step(hi - lo, max_ticks);
    ticks_with_step(lo, hi, step)
}

/// Whole-number ticks covering [lo, hi] (frames, epochs, counts): steps of 1, 2, 5, 10, ...
pub fn integer_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    let (lo, hi) = span(lo, hi);
    let step = nice_step(hi - lo, max_ticks).max(1.0).round();
    ticks_with_step(lo.floor(), hi.ceil(), step)
}

fn span(lo: f64, hi: f64) -> (f64, f64) {
    match (lo.is_finite(), hi.is_finite()) {
        (true, true) if hi > lo => (lo, hi),
        (true, true) => (lo - 0.5, lo + 0.5),
        _ => (0.0, 1.0),
    }
}

fn ticks_with_step(lo: f64, hi: f64, step: f64) -> Vec<f64> {
    // The tolerance keeps an end that is already a multiple of the step as the end tick.
    let first = (lo / step + 1e-9).floor();
    let last = (hi / step - 1e-9).ceil();
    let n = (last - first).clamp(1.0, 1000.0) as usize;
    // Integer multiples of the step, so no rounding noise (0.30000000000000004) reaches a label.
    (0..=n)
        .map(|i| {
            let v = (first + i as f64) * step;
            let decimals = decimals_of(step) as i32;
            let scale = 10f64.powi(decimals);
            (v * scale).round() / scale
        })
        .collect()
}

/// Decimals a label needs to show multiples of `step` exactly.
fn decimals_of(step: f64) -> usize {
    if step >= 1.0 || !step.is_finite() || step <= 0.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    }
}

/// A tick label for multiples of `step`: as many decimals as the step needs, no "-0".
pub fn tick_label(value: f64, step: f64) -> String {
    let text = format!("{:.*}", decimals_of(step), value);
    if text
        .trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        text.trim_start_matches('-').to_string()
    } else {
        text
    }
}

/// An f64 axis whose grid lines and labels sit exactly at the given ticks (plotters' own
/// key-point choice is replaced by [`nice_ticks`] / [`integer_ticks`]).
#[derive(Debug, Clone)]
struct TickedAxis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl TickedAxis {
    fn new(lo: f64, hi: f64, ticks: Vec<f64>) -> Self {
        Self { lo, hi, ticks }
    }
}

impl Ranged for TickedAxis {
    type FormatOption = DefaultFormatting;
    type ValueType = f64;

    fn map(&self, value: &f64, limit: (i32, i32)) -> i32 {
        if self.hi <= self.lo {
            return (limit.0 + limit.1) / 2;
        }
        let f = (value - self.lo) / (self.hi - self.lo);
        let px = f64::from(limit.0) + f * f64::from(limit.1 - limit.0);
        px.clamp(-1e6, 1e6).round() as i32
    }

    fn key_points<H: KeyPointHint>(&self, hint: H) -> Vec<f64> {
        if hint.weight().allow_light_points() {
            Vec::new()
        } else {
            self.ticks.clone()
        }
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

fn colour(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

fn font_ready() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(PlotError::Invalid("the embedded font does not load".into()))
    }
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The largest font size (down to 11 px) at which `text` fits `width`, and the text itself,
/// shortened with "..." if even that is too wide.
fn fitted(area: &Area<'_>, text: &str, width: u32, size: u32) -> (String, u32) {
    let fits = |t: &str, s: u32| {
        area.estimate_text_size(t, &(FAMILY, s).into_font().into_text_style(area))
            .is_ok_and(|(w, _)| w <= width)
    };
    for s in (11..=size).rev() {
        if fits(text, s) {
            return (text.to_string(), s);
        }
    }
    let mut chars: Vec<char> = text.chars().collect();
    while !chars.is_empty() {
        chars.pop();
        let t: String = chars.iter().collect::<String>() + "...";
        if fits(&t, 11) {
            return (t, 11);
        }
    }
    (String::new(), 11)
}

/// Splits a series into runs of finite points.
fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut runs = vec![Vec::new()];
    for &(x, y) in points {
        if x.is_finite() && y.is_finite() {
            if let Some(run) = runs.last_mut() {
                run.push((x, y));
            }
        } else if runs.last().is_some_and(|r| !r.is_empty()) {
            runs.push(Vec::new());
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

fn bounds(points: impl Iterator<Item = (f64, f64)>) -> Option<[f64; 4]> {
    let mut b: Option<[f64; 4]> = None;
    for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        let r = b.get_or_insert([x, x, y, y]);
        r[0] = r[0].min(x);
        r[1] = r[1].max(x);
        r[2] = r[2].min(y);
        r[3] = r[3].max(y);
    }
    b
}

const LEGEND_ROW: u32 = 22;

/// Legend entries in a row (wrapping) in `area`.
fn draw_legend(area: &Area<'_>, entries: &[(String, Rgb, Mark)]) -> Result<(), PlotError> {
    let font = (FAMILY, 13).into_font().color(&BLACK_RGB);
    let (width, _) = area.dim_in_pixel();
    let (mut x, mut y) = (12i32, 4i32);
    for (name, c, mark) in entries {
        let text_w = area
            .estimate_text_size(name, &font)
            .map_or(60, |(w, _)| w as i32);
        if x + 28 + text_w > width as i32 && x > 12 {
            x = 12;
            y += 18;
        }
        let style = colour(*c).stroke_width(2);
        match mark {
            Mark::Points => {
                area.draw(&Circle::new((x + 10, y + 8), 3, colour(*c).filled()))
                    .map_err(draw_error)?;
            }
            Mark::Line | Mark::Dashed => {
                area.draw(&PathElement::new(vec![(x, y + 8), (x + 20, y + 8)], style))
                    .map_err(draw_error)?;
            }
        }
        area.draw(&Text::new(name.clone(), (x + 26, y), font.clone()))
            .map_err(draw_error)?;
        x += 26 + text_w + 18;
    }
    Ok(())
}

const BLACK_RGB: RGBColor = RGBColor(0, 0, 0);

/// Tick count that fits an axis of `pixels`.
fn tick_budget(pixels: u32) -> usize {
    ((pixels / 60) as usize).clamp(3, 10)
}

fn axis_ticks(lo: f64, hi: f64, axis: Axis, pixels: u32) -> (Vec<f64>, f64) {
    let ticks = match axis {
        Axis::Continuous => nice_ticks(lo, hi, tick_budget(pixels)),
        Axis::Integer => integer_ticks(lo, hi, tick_budget(pixels)),
    };
    let step = if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    };
    (ticks, step)
}

/// Splits off the title row, and the legend row when there are named entries.
fn title_and_legend<'a>(
    area: &Area<'a>,
    title: &str,
    legend: &[(String, Rgb, Mark)],
) -> Result<Area<'a>, PlotError> {
    let (w, h) = area.dim_in_pixel();
    let (title_text, size) = fitted(area, title, w.saturating_sub(24), 20);
    let (head, rest) = area.split_vertically(size + 14);
    head.draw(&Text::new(
        title_text,
        (12, 6),
        (FAMILY, size).into_font().color(&BLACK_RGB),
    ))
    .map_err(draw_error)?;
    if legend.is_empty() {
        return Ok(rest);
    }
    let rows = legend_rows(area, legend, w);
    let (body, foot) = rest.split_vertically(h.saturating_sub(size + 14 + rows * LEGEND_ROW));
    draw_legend(&foot, legend)?;
    Ok(body)
}

fn legend_rows(area: &Area<'_>, legend: &[(String, Rgb, Mark)], width: u32) -> u32 {
    let font = (FAMILY, 13).into_font().into_text_style(area);
    let mut rows = 1;
    let mut x = 12;
    for (name, _, _) in legend {
        let w = area.estimate_text_size(name, &font).map_or(60, |(w, _)| w) + 44;
        if x + w > width && x > 12 {
            rows += 1;
            x = 12;
        }
        x += w;
    }
    rows
}

fn legend_of(series: &[Series]) -> Vec<(String, Rgb, Mark)> {
    series
        .iter()
        .filter(|s| !s.name.is_empty())
        .map(|s| (s.name.clone(), s.colour, s.mark))
        .collect()
}

fn draw_line_chart(area: &Area<'_>, chart: &LineChart) -> Result<(), PlotError> {
    let body = title_and_legend(area, &chart.title, &legend_of(&chart.series))?;
    let (w, h) = body.dim_in_pixel();
    let all = chart.series.iter().flat_map(|s| s.points.iter().copied());
    let [mut x0, mut x1, mut y0, mut y1] = bounds(all).unwrap_or([0.0, 1.0, 0.0, 1.0]);
    if chart.y_from_zero {
        y0 = y0.min(0.0);
        y1 = y1.max(0.0);
    }
    if x1 <= x0 {
        (x0, x1) = (x0 - 0.5, x0 + 0.5);
    }
    let (xt, xs) = axis_ticks(x0, x1, chart.x_axis, w.saturating_sub(80));
    let (yt, ys) = axis_ticks(y0, y1, chart.y_axis, h.saturating_sub(60));
    let (xr, yr) = (xt[0]..xt[xt.len() - 1], yt[0]..yt[yt.len() - 1]);
    let mut cc = chart_on(
        &body,
        TickedAxis::new(xr.start, xr.end, xt.clone()),
        TickedAxis::new(yr.start, yr.end, yt.clone()),
    )?;
    let label_font = (FAMILY, 13).into_font();
    mesh(&mut cc, 13, 225)
        .x_labels(xt.len() + 1)
        .y_labels(yt.len() + 1)
        .x_label_formatter(&|v| tick_label(*v, xs))
        .y_label_formatter(&|v| tick_label(*v, ys))
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .draw()
        .map_err(draw_error)?;
    for s in &chart.series {
        draw_series(&mut cc, s)?;
    }
    if bounds(chart.series.iter().flat_map(|s| s.points.iter().copied())).is_none() {
        let (xm, ym) = (
            (xt[0] + xt[xt.len() - 1]) / 2.0,
            (yt[0] + yt[yt.len() - 1]) / 2.0,
        );
        cc.draw_series(std::iter::once(Text::new(
            "no data",
            (xm, ym),
            label_font.color(&RGBColor(150, 150, 150)),
        )))
        .map_err(draw_error)?;
    }
    Ok(())
}

type Cartesian = Cartesian2d<TickedAxis, TickedAxis>;

/// The mesh every panel shares: axis fonts, grey grid lines at the ticks, no minor lines.
fn mesh<'a, 'b, 'c>(
    cc: &'b mut ChartContext<'a, BitMapBackend<'c>, Cartesian>,
    label_px: u32,
    grid_grey: u8,
) -> plotters::chart::MeshStyle<'a, 'b, TickedAxis, TickedAxis, BitMapBackend<'c>> {
    let mut style = cc.configure_mesh();
    style
        .label_style((FAMILY, label_px).into_font())
        .axis_desc_style((FAMILY, 14).into_font())
        .bold_line_style(RGBColor(grid_grey, grid_grey, grid_grey))
        .light_line_style(TRANSPARENT);
    style
}

/// The plotting area of every panel: the same margins and label areas, the given axes.
fn chart_on<'a, 'b>(
    body: &'a Area<'b>,
    x: TickedAxis,
    y: TickedAxis,
) -> Result<ChartContext<'a, BitMapBackend<'b>, Cartesian>, PlotError> {
    ChartBuilder::on(body)
        .margin_left(8)
        .margin_right(20)
        .margin_top(6)
        .x_label_area_size(44)
        .y_label_area_size(66)
        .build_cartesian_2d(x, y)
        .map_err(draw_error)
}

fn draw_series(
    cc: &mut ChartContext<'_, BitMapBackend<'_>, Cartesian>,
    s: &Series,
) -> Result<(), PlotError> {
    let style = colour(s.colour).stroke_width(2);
    if !s.point_colours.is_empty() {
        let coloured: Vec<((f64, f64), Rgb)> = s
            .points
            .iter()
            .copied()
            .zip(
                s.point_colours
                    .iter()
                    .copied()
                    .chain(std::iter::repeat(s.colour)),
            )
            .collect();
        for pair in coloured.windows(2) {
            let ((a, _), (b, c)) = (pair[0], pair[1]);
            if a.0.is_finite() && a.1.is_finite() && b.0.is_finite() && b.1.is_finite() {
                cc.draw_series(std::iter::once(PathElement::new(
                    vec![a, b],
                    colour(c).stroke_width(3),
                )))
                .map_err(draw_error)?;
            }
        }
        return Ok(());
    }
    for run in finite_runs(&s.points) {
        match s.mark {
            Mark::Points => {
                cc.draw_series(
                    run.iter()
                        .map(|&p| Circle::new(p, 3, colour(s.colour).filled())),
                )
                .map_err(draw_error)?;
            }
            _ if run.len() == 1 => {
                cc.draw_series(std::iter::once(Circle::new(
                    run[0],
                    3,
                    colour(s.colour).filled(),
                )))
                .map_err(draw_error)?;
            }
            Mark::Line => {
                cc.draw_series(LineSeries::new(run, style))
                    .map_err(draw_error)?;
            }
            Mark::Dashed => {
                cc.draw_series(DashedLineSeries::new(run, 8, 5, style))
                    .map_err(draw_error)?;
            }
        }
    }
    Ok(())
}

fn draw_bar_chart(area: &Area<'_>, chart: &BarChart) -> Result<(), PlotError> {
    if chart.edges.len() != chart.counts.len() {
        return Err(PlotError::Invalid(format!(
            "{}: {} bin edges for {} counts",
            chart.title,
            chart.edges.len(),
            chart.counts.len()
        )));
    }
    let body = title_and_legend(area, &chart.title, &[])?;
    let (_, h) = body.dim_in_pixel();
    let n = chart.counts.len().max(1);
    let top = chart.counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    let (yt, ys) = axis_ticks(0.0, top, Axis::Integer, h.saturating_sub(60));
    let xt: Vec<f64> = (0..n).map(|i| i as f64).collect();
    let edges = chart.edges.clone();
    let mut cc = chart_on(
        &body,
        TickedAxis::new(0.0, n as f64, xt),
        TickedAxis::new(0.0, yt[yt.len() - 1], yt.clone()),
    )?;
    // As many decimals as the edges need to print exactly (0.75 stays 0.75), at most 3.
    let decimals = edges
        .iter()
        .map(|e| {
            (0..=3)
                .find(|&d| {
                    let scale = 10f64.powi(d);
                    ((e * scale).round() / scale - e).abs() < 1e-9
                })
                .unwrap_or(3)
        })
        .max()
        .unwrap_or(0) as usize;
    mesh(&mut cc, 12, 225)
        .x_labels(n + 1)
        .y_labels(yt.len() + 1)
        .x_label_formatter(&|v| {
            let i = v.round() as usize;
            edges
                .get(i)
                .map_or_else(String::new, |e| format!("{e:.decimals$}"))
        })
        .y_label_formatter(&|v| tick_label(*v, ys))
        .x_desc(chart.x_label.as_str())
        .y_desc(chart.y_label.as_str())
        .disable_x_mesh()
        .draw()
        .map_err(draw_error)?;
    cc.draw_series(chart.counts.iter().enumerate().map(|(i, &c)| {
        Rectangle::new(
            [(i as f64 + 0.08, 0.0), (i as f64 + 0.92, c as f64)],
            colour(chart.colour).filled(),
        )
    }))
    .map_err(draw_error)?;
    let total = chart.counts.iter().sum::<u64>();
    if chart.shares && total > 0 {
        let font = (FAMILY, 11).into_font().color(&BLACK_RGB);
        cc.draw_series(
            chart
                .counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(i, &c)| {
                    let share = 100.0 * c as f64 / total as f64;
                    EmptyElement::at((i as f64 + 0.12, c as f64))
                        + Text::new(format!("{share:.0}%"), (0, -14), font.clone())
                }),
        )
        .map_err(draw_error)?;
    }
    Ok(())
}

fn draw_rates(area: &Area<'_>, chart: &RateChart) -> Result<(), PlotError> {
    let groups = chart.groups.len().max(1);
    if chart.values.len() != chart.categories.len()
        || chart.values.iter().any(|v| v.len() != chart.groups.len())
    {
        return Err(PlotError::Invalid(format!(
            "{}: values for {} categories x {} groups expected",
            chart.title,
            chart.categories.len(),
            chart.groups.len()
        )));
    }
    let legend: Vec<(String, Rgb, Mark)> = chart
        .groups
        .iter()
        .map(|(n, c)| (n.clone(), *c, Mark::Points))
        .collect();
    let body = title_and_legend(area, &chart.title, &legend)?;
    let n = chart.categories.len().max(1);
    let yt = vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0];
    let xt: Vec<f64> = (0..n).map(|i| i as f64 + 0.5).collect();
    let mut cc = chart_on(
        &body,
        TickedAxis::new(0.0, n as f64, xt),
        TickedAxis::new(0.0, 1.0, yt),
    )?;
    let names = chart.categories.clone();
    mesh(&mut cc, 13, 225)
        .x_labels(n + 1)
        .y_labels(7)
        .x_label_formatter(&|v| names.get(v.floor() as usize).cloned().unwrap_or_default())
        .y_label_formatter(&|v| format!("{:.0}%", v * 100.0))
        .y_desc(chart.y_label.as_str())
        .disable_x_mesh()
        .draw()
        .map_err(draw_error)?;
    let width = 0.8 / groups as f64;
    for (c, row) in chart.values.iter().enumerate() {
        for (g, &(rate, lo, hi)) in row.iter().enumerate() {
            let x0 = c as f64 + 0.1 + g as f64 * width;
            let fill = colour(chart.groups[g].1);
            if rate.is_finite() {
                cc.draw_series(std::iter::once(Rectangle::new(
                    [(x0 + 0.01, 0.0), (x0 + width - 0.01, rate.clamp(0.0, 1.0))],
                    fill.filled(),
                )))
                .map_err(draw_error)?;
            }
            if lo.is_finite() && hi.is_finite() {
                let xm = x0 + width / 2.0;
                let (lo, hi) = (lo.clamp(0.0, 1.0), hi.clamp(0.0, 1.0));
                cc.draw_series(std::iter::once(PathElement::new(
                    vec![(xm, lo), (xm, hi)],
                    BLACK_RGB.stroke_width(2),
                )))
                .map_err(draw_error)?;
                for y in [lo, hi] {
                    cc.draw_series(std::iter::once(
                        EmptyElement::at((xm, y))
                            + PathElement::new(vec![(-5, 0), (5, 0)], BLACK_RGB.stroke_width(2)),
                    ))
                    .map_err(draw_error)?;
                }
            }
        }
    }
    Ok(())
}

fn draw_map(area: &Area<'_>, map: &MapChart) -> Result<(), PlotError> {
    let mut legend = legend_of(&map.paths);
    legend.extend(
        map.markers
            .iter()
            .map(|m| (m.name.clone(), m.colour, Mark::Points)),
    );
    let body = title_and_legend(area, &map.title, &legend)?;
    let (w, h) = body.dim_in_pixel();
    let [mut x0, mut x1, mut y0, mut y1] = map.extent;
    if !(x1 > x0 && y1 > y0 && map.extent.iter().all(|v| v.is_finite())) {
        return Err(PlotError::Invalid(format!(
            "{}: map extent {:?} is empty or not finite",
            map.title, map.extent
        )));
    }
    // Equal metres per pixel on both axes: widen the range that is short for its side.
    let (pw, ph) = (
        f64::from(w.saturating_sub(90)),
        f64::from(h.saturating_sub(60)),
    );
    let scale = ((x1 - x0) / pw).max((y1 - y0) / ph);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (x0, x1) = (cx - scale * pw / 2.0, cx + scale * pw / 2.0);
    (y0, y1) = (cy - scale * ph / 2.0, cy + scale * ph / 2.0);
    // The same metres per pixel on both axes; each axis gets the round step its length allows.
    let x_step = nice_step(x1 - x0, tick_budget(w.saturating_sub(90)) + 2);
    let y_step = nice_step(y1 - y0, tick_budget(h.saturating_sub(60)) + 1);
    let inside = |lo: f64, hi: f64, step: f64| -> Vec<f64> {
        ticks_with_step(lo, hi, step)
            .into_iter()
            .filter(|t| *t >= lo && *t <= hi)
            .collect()
    };
    let (xt, yt) = (inside(x0, x1, x_step), inside(y0, y1, y_step));
    let mut cc = chart_on(
        &body,
        TickedAxis::new(x0, x1, xt.clone()),
        TickedAxis::new(y0, y1, yt.clone()),
    )?;
    mesh(&mut cc, 13, 235)
        .x_labels(xt.len() + 1)
        .y_labels(yt.len() + 1)
        .x_label_formatter(&|v| tick_label(*v, x_step))
        .y_label_formatter(&|v| tick_label(*v, y_step))
        .x_desc("x (m)")
        .y_desc("y (m)")
        .draw()
        .map_err(draw_error)?;
    let px_per_m = pw / (x1 - x0);
    cc.draw_series(
        map.rects
            .iter()
            .map(|(r, c)| Rectangle::new([(r[0], r[1]), (r[2], r[3])], colour(*c).filled())),
    )
    .map_err(draw_error)?;
    cc.draw_series(map.discs.iter().map(|(p, r, c)| {
        Circle::new(
            (p[0], p[1]),
            ((r * px_per_m).round() as i32).max(1),
            colour(*c).filled(),
        )
    }))
    .map_err(draw_error)?;
    for s in &map.paths {
        draw_series(&mut cc, s)?;
    }
    for m in &map.markers {
        let (x, y) = (m.at[0], m.at[1]);
        if !(x.is_finite() && y.is_finite()) {
            continue;
        }
        let c = colour(m.colour);
        match m.shape {
            MarkerShape::Square => cc
                .draw_series(std::iter::once(
                    EmptyElement::at((x, y)) + Rectangle::new([(-6, -6), (6, 6)], c.filled()),
                ))
                .map(|_| ()),
            MarkerShape::Circle => cc
                .draw_series(std::iter::once(Circle::new((x, y), 6, c.filled())))
                .map(|_| ()),
            MarkerShape::Cross => cc
                .draw_series(std::iter::once(
                    EmptyElement::at((x, y))
                        + PathElement::new(vec![(-8, -8), (8, 8)], c.stroke_width(3))
                        + PathElement::new(vec![(-8, 8), (8, -8)], c.stroke_width(3)),
                ))
                .map(|_| ()),
        }
        .map_err(draw_error)?;
    }
    Ok(())
}

/// Draws `panels` (row-major, `layout.columns` per row) into an RGB buffer; returns its width,
/// height and bytes.
pub fn render(panels: &[Panel], layout: &Layout) -> Result<(u32, u32, Vec<u8>), PlotError> {
    font_ready()?;
    let (w, h) = layout.size(panels.len());
    if w == 0 || h == 0 || u64::from(w) * u64::from(h) > 1 << 26 {
        return Err(PlotError::Invalid(format!(
            "a {w} x {h} figure: expected a positive size up to 64 Mpx"
        )));
    }
    let mut buffer = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_error)?;
        let columns = layout.columns.max(1) as usize;
        let rows = panels.len().div_ceil(columns).max(1);
        let areas = root.split_evenly((rows, columns));
        for (panel, area) in panels.iter().zip(&areas) {
            match panel {
                Panel::Line(c) => draw_line_chart(area, c)?,
                Panel::Bar(c) => draw_bar_chart(area, c)?,
                Panel::Map(c) => draw_map(area, c)?,
                Panel::Rates(c) => draw_rates(area, c)?,
            }
        }
        root.present().map_err(draw_error)?;
    }
    Ok((w, h, buffer))
}

/// Renders `panels` and writes them as an RGB PNG, atomically (a temp file renamed into place).
pub fn save_png(path: &Path, panels: &[Panel], layout: &Layout) -> Result<(), PlotError> {
    let (w, h, rgb) = render(panels, layout)?;
    let io = |source| PlotError::Io {
        path: path.display().to_string(),
        source,
    };
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, w, h);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_compression(png::Compression::Fast);
        let mut writer = encoder
            .write_header()
            .map_err(|e| PlotError::Draw(format!("PNG header: {e}")))?;
        writer
            .write_image_data(&rgb)
            .map_err(|e| PlotError::Draw(format!("PNG data: {e}")))?;
    }
    let mut tmp_name = path.file_name().unwrap_or_default().to_os_string();
    tmp_name.push(".tmp");
    let tmp = path.with_file_name(tmp_name);
    std::fs::write(&tmp, &bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        io(e)
    })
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

#[cfg(test)]
mod tests {
    use super::*;

    fn is_round(v: f64, step: f64) -> bool {
        let k = v / step;
        (k - k.round()).abs() < 1e-9
    }

    #[test]
    fn steps_are_one_two_or_five_times_a_power_of_ten() {
        for (span, max, step) in [
            (1.95 - 0.648, 5, 0.5),
            (1.0, 5, 0.5),
            (28.0, 6, 10.0),
            (0.0042, 5, 0.002),
            (2500.0, 6, 500.0),
            (3.0, 4, 1.0),
        ] {
            assert_eq!(nice_step(span, max), step, "span {span} max {max}");
        }
    }

    #[test]
    fn ticks_are_round_cover_the_range_and_fit_the_budget() {
        for (lo, hi) in [
            (0.648, 2.59),
            (3.0, 31.0),
            (-0.013, 0.021),
            (1.75, 3.25),
            (0.0, 1e6),
        ] {
            for max in 3..10 {
                let ticks = nice_ticks(lo, hi, max);
                let step = ticks[1] - ticks[0];
                assert!(ticks[0] <= lo && *ticks.last().unwrap() >= hi, "{ticks:?}");
                assert!(ticks.len() <= max + 2, "{ticks:?} for {max}");
                for t in &ticks {
                    assert!(is_round(*t, nice_step(hi - lo, max)), "{t} of {ticks:?}");
                }
                let mantissa = step / 10f64.powf(step.log10().floor());
                assert!(
                    [1.0, 2.0, 5.0].iter().any(|m| (mantissa - m).abs() < 1e-9),
                    "{step}"
                );
            }
        }
    }

    #[test]
    fn integer_axes_get_whole_number_ticks_and_labels() {
        let ticks = integer_ticks(3.0, 31.0, 6);
        assert!(ticks.iter().all(|t| t.fract() == 0.0), "{ticks:?}");
        assert_eq!(ticks, vec![0.0, 10.0, 20.0, 30.0, 40.0]);
        let epochs = integer_ticks(1.0, 4.0, 8);
        assert_eq!(epochs, vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(tick_label(17.0, 1.0), "17");
        assert_eq!(tick_label(0.30000000000000004, 0.1), "0.3");
        assert_eq!(tick_label(-0.0001, 0.5), "0.0");
        assert_eq!(tick_label(1.5, 0.5), "1.5");
    }

    fn sample_chart(points: Vec<(f64, f64)>) -> Panel {
        Panel::Line(LineChart::new(
            "per-frame absolute error of the grid minimum, mean and the constant baseline",
            "frame",
            "abs error (m)",
            vec![
                Series::line("model", BLUE, points.clone()),
                Series::dashed("constant mean", GREY, points),
            ],
        ))
    }

    #[test]
    fn charts_render_at_the_stated_size_for_normal_empty_single_and_nan_data() {
        let layout = Layout {
            panel_width: 480,
            panel_height: 300,
            columns: 2,
        };
        let cases = [
            vec![(0.0, 1.0), (1.0, 0.5), (2.0, 0.8)],
            vec![],
            vec![(3.0, 2.0)],
            vec![
                (0.0, f64::NAN),
                (1.0, 1.0),
                (f64::INFINITY, 2.0),
                (2.0, 1.5),
            ],
            vec![(f64::NAN, f64::NAN)],
        ];
        for points in cases {
            let panels = [
                sample_chart(points.clone()),
                Panel::Bar(BarChart {
                    title: "d".into(),
                    x_label: "lower bin edge (m)".into(),
                    y_label: "frames".into(),
                    edges: vec![0.0, 0.5, 1.0],
                    counts: vec![points.len() as u64, 3, 0],
                    colour: BLUE,
                    shares: true,
                }),
                Panel::Map(MapChart {
                    title: "map".into(),
                    extent: [0.0, 10.0, 0.0, 4.0],
                    rects: vec![([1.0, 1.0, 2.0, 3.0], GREY)],
                    discs: vec![([5.0, 2.0], 0.3, GREY)],
                    paths: vec![Series::line("path", BLUE, points.clone())],
                    markers: vec![Marker {
                        name: "start".into(),
                        at: [0.5, 0.5],
                        colour: GREEN,
                        shape: MarkerShape::Square,
                    }],
                }),
            ];
            let mut panels = panels.to_vec();
            panels.push(Panel::Rates(RateChart {
                title: "outcomes".into(),
                y_label: "flights".into(),
                categories: vec!["oracle".into(), "none".into()],
                groups: vec![("success".into(), GREEN), ("collision".into(), RED)],
                values: vec![
                    vec![(0.74, 0.6, 0.85), (0.2, 0.1, 0.35)],
                    vec![
                        (points.len() as f64 / 5.0, f64::NAN, 1.0),
                        (f64::NAN, 0.0, 0.1),
                    ],
                ],
            }));
            let (w, h, rgb) = render(&panels, &layout).unwrap();
            assert_eq!((w, h), (960, 600));
            assert_eq!(rgb.len(), 960 * 600 * 3);
            // Something is drawn in every panel (not all white).
            for (px, py) in [(0, 0), (480, 0), (0, 300), (480, 300)] {
                let ink = (py..py + 300)
                    .flat_map(|y| (px..px + 480).map(move |x| (y * 960 + x) * 3))
                    .filter(|&i| rgb[i] < 128)
                    .count();
                assert!(ink > 200, "panel at {px},{py}: {ink}");
            }
        }
    }

    #[test]
    fn non_finite_points_are_skipped_not_drawn() {
        let layout = Layout::column();
        let clean = vec![(0.0, 1.0), (1.0, 2.0), (2.0, 1.5)];
        let mut dirty = clean.clone();
        dirty.insert(0, (f64::NAN, 5.0));
        dirty.push((3.0, f64::INFINITY));
        dirty.push((f64::NEG_INFINITY, -3.0));
        let (_, _, a) = render(&[sample_chart(clean)], &layout).unwrap();
        let (_, _, b) = render(&[sample_chart(dirty)], &layout).unwrap();
        assert!(a == b, "non-finite points changed the picture");
    }

    #[test]
    fn a_png_is_written_atomically_with_the_figure_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.png");
        save_png(
            &path,
            &[sample_chart(vec![(0.0, 1.0), (5.0, 2.0)])],
            &Layout::column(),
        )
        .unwrap();
        let decoder =
            png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let reader = decoder.read_info().unwrap();
        let info = reader.info();
        assert_eq!((info.width, info.height), (640, 360));
        assert!(!dir.path().join("c.png.tmp").exists());
    }

    #[test]
    fn a_long_title_is_shrunk_or_shortened_to_fit() {
        font_ready().unwrap();
        let mut buffer = vec![255u8; 300 * 100 * 3];
        let root = BitMapBackend::with_buffer(&mut buffer, (300, 100)).into_drawing_area();
        let title =
            "per-frame absolute error of the grid minimum, mean and the constant-mean baseline";
        let (text, size) = fitted(&root, title, 276, 20);
        let (w, _) = root
            .estimate_text_size(&text, &(FAMILY, size).into_font().into_text_style(&root))
            .unwrap();
        assert!(w <= 276, "{text} at {size}: {w}");
        assert!(text.ends_with("...") && size == 11, "{text} {size}");
        let (short, s) = fitted(&root, "loss", 276, 20);
        assert_eq!((short.as_str(), s), ("loss", 20));
    }
}
