//! The drawing backend: plotters' bitmap area with the embedded font, fitted titles, legends,
//! the ticked mesh and the series drawing every chart shares.

use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{FontStyle, register_font};

use crate::panels::*;
use crate::ticks::*;
use crate::{PlotError, Rgb, draw_error};

/// DejaVu Sans (Bitstream Vera licence: `fonts/LICENSE-DejaVu.txt`).
pub(crate) const FONT: &[u8] = include_bytes!("../fonts/DejaVuSans.ttf");
pub(crate) const FAMILY: &str = "sans-serif";

pub(crate) fn colour(c: Rgb) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

pub(crate) fn font_ready() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| register_font(FAMILY, FontStyle::Normal, FONT).is_ok());
    if ok {
        Ok(())
    } else {
        Err(PlotError::Invalid("the embedded font does not load".into()))
    }
}

pub(crate) type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// The largest font size (down to 11 px) at which `text` fits `width`, and the text itself,
/// shortened with "..." if even that is too wide.
pub(crate) fn fitted(area: &Area<'_>, text: &str, width: u32, size: u32) -> (String, u32) {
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
pub(crate) fn finite_runs(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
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

pub(crate) fn bounds(points: impl Iterator<Item = (f64, f64)>) -> Option<[f64; 4]> {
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

pub(crate) const LEGEND_ROW: u32 = 22;

/// Legend entries in a row (wrapping) in `area`.
pub(crate) fn draw_legend(
    area: &Area<'_>,
    entries: &[(String, Rgb, Mark)],
) -> Result<(), PlotError> {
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

pub(crate) const BLACK_RGB: RGBColor = RGBColor(0, 0, 0);

/// Tick count that fits an axis of `pixels`.
pub(crate) fn tick_budget(pixels: u32) -> usize {
    ((pixels / 60) as usize).clamp(3, 10)
}

pub(crate) fn axis_ticks(lo: f64, hi: f64, axis: Axis, pixels: u32) -> (Vec<f64>, f64) {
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
pub(crate) fn title_and_legend<'a>(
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

pub(crate) fn legend_rows(area: &Area<'_>, legend: &[(String, Rgb, Mark)], width: u32) -> u32 {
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

pub(crate) fn legend_of(series: &[Series]) -> Vec<(String, Rgb, Mark)> {
    series
        .iter()
        .filter(|s| !s.name.is_empty())
        .map(|s| (s.name.clone(), s.colour, s.mark))
        .collect()
}

pub(crate) type Cartesian = Cartesian2d<TickedAxis, TickedAxis>;

/// The mesh every panel shares: axis fonts, grey grid lines at the ticks, no minor lines.
pub(crate) fn mesh<'a, 'b, 'c>(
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
pub(crate) fn chart_on<'a, 'b>(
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

pub(crate) fn draw_series(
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
