//! One drawing function per panel type.

use plotters::prelude::*;

use crate::backend::*;
use crate::panels::*;
use crate::ticks::*;
use crate::{PlotError, Rgb, draw_error};

pub(crate) fn draw_line_chart(area: &Area<'_>, chart: &LineChart) -> Result<(), PlotError> {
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

pub(crate) fn draw_bar_chart(area: &Area<'_>, chart: &BarChart) -> Result<(), PlotError> {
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

pub(crate) fn draw_rates(area: &Area<'_>, chart: &RateChart) -> Result<(), PlotError> {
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

pub(crate) fn draw_map(area: &Area<'_>, map: &MapChart) -> Result<(), PlotError> {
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
