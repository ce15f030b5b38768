//! Axis ticks at round values (1, 2, 5 x 10^k; whole numbers for counts) and their labels, and
//! the plotters axis that draws exactly those ticks.

use plotters::coord::ranged1d::{DefaultFormatting, KeyPointHint, Ranged};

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

pub(crate) fn span(lo: f64, hi: f64) -> (f64, f64) {
    match (lo.is_finite(), hi.is_finite()) {
        (true, true) if hi > lo => (lo, hi),
        (true, true) => (lo - 0.5, lo + 0.5),
        _ => (0.0, 1.0),
    }
}

pub(crate) fn ticks_with_step(lo: f64, hi: f64, step: f64) -> Vec<f64> {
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
pub(crate) fn decimals_of(step: f64) -> usize {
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
pub(crate) struct TickedAxis {
    lo: f64,
    hi: f64,
    ticks: Vec<f64>,
}

impl TickedAxis {
    pub(crate) fn new(lo: f64, hi: f64, ticks: Vec<f64>) -> Self {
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
