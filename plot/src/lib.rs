//! depthgen's charts: line charts, bar charts (histograms) and top-down maps, drawn by plotters
//! on its bitmap backend with an embedded font (DejaVu Sans, so no system font is needed) and
//! written as PNG. Every chart in the product goes through these helpers, so they share the
//! same axes: ticks at round values (1, 2, 5 x 10^k; whole numbers for counts, frames and
//! epochs), units in the axis titles, titles shrunk to fit, legends in their own row below the
//! plot where they cannot cover data, and non-finite values skipped rather than drawn.
//! Pictures that are images rather than charts (frame + grid + depth panels) stay on the
//! dataset canvas.

mod backend;
mod charts;
mod layout;
mod panels;
mod ticks;

pub use layout::{Layout, render, save_png};
pub use panels::{
    Axis, BarChart, LineChart, MapChart, Mark, Marker, MarkerShape, Panel, RateChart, Series,
    position_panels,
};
pub use ticks::{integer_ticks, nice_step, nice_ticks, tick_label};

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

pub(crate) fn draw_error<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::*;
    use plotters::prelude::{BitMapBackend, IntoDrawingArea, IntoFont, IntoTextStyle};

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
