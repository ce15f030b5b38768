//! The two grid errors that decide a flight, counted over the corridor cells by distance band:
//! the missed obstacle (a cell predicted well beyond its true depth while the truth is near:
//! the drone flies into it) and the phantom (a cell predicted well short of its true depth: the
//! drone swerves off the line round nothing, into what it cannot see). A grid's MAE mixes the
//! two with harmless errors far away; these rates say whether a model flies.

use serde::{Deserialize, Serialize};

/// Distance bands, m: a missed obstacle is banded by its true depth, a phantom by its
/// predicted depth (the depth the controller reacts to); [lo, hi).
pub const BANDS_M: [(f32, f32); 4] = [(0.0, 1.0), (1.0, 2.0), (2.0, 5.0), (5.0, 10.0001)];

/// "Well beyond": a prediction counts as a miss when it exceeds the truth by more than
/// `MISS_MARGIN_M` and by more than `MISS_RATIO - 1` of the truth.
pub const MISS_MARGIN_M: f32 = 0.5;
/// See [`MISS_MARGIN_M`].
pub const MISS_RATIO: f32 = 1.5;

/// True when `far` reads well beyond `near` (both m): `far - near > max(margin, (ratio-1) near)`.
fn well_beyond(far: f32, near: f32) -> bool {
    far - near > MISS_MARGIN_M.max((MISS_RATIO - 1.0) * near)
}

/// A missed obstacle: `predicted` well beyond `truth`.
pub fn is_missed(predicted: f32, truth: f32) -> bool {
    well_beyond(predicted, truth)
}

/// A phantom: `truth` well beyond `predicted` (the mirror image of a miss).
pub fn is_phantom(predicted: f32, truth: f32) -> bool {
    well_beyond(truth, predicted)
}

/// The band of a depth, `None` outside every band (NaN, negative, beyond the last).
fn band_of(depth_m: f32) -> Option<usize> {
    BANDS_M
        .iter()
        .position(|&(lo, hi)| depth_m >= lo && depth_m < hi)
}

/// Cells of a `rows x cols` grid over a `width x height` image that the box [u0, v0, u1, v1]
/// overlaps (the grid's cell bounds as in `CollisionModel::coarse_grid`).
pub fn cells_in_box(
    box_px: [f64; 4],
    (rows, cols): (usize, usize),
    (width, height): (u32, u32),
) -> Vec<usize> {
    let (w, h) = (f64::from(width), f64::from(height));
    let mut out = Vec::new();
    for r in 0..rows {
        let (y0, y1) = (
            (r as f64 * h / rows as f64).floor(),
            ((r + 1) as f64 * h / rows as f64).floor(),
        );
        for c in 0..cols {
            let (x0, x1) = (
                (c as f64 * w / cols as f64).floor(),
                ((c + 1) as f64 * w / cols as f64).floor(),
            );
            if box_px[0] < x1 && box_px[2] > x0 && box_px[1] < y1 && box_px[3] > y0 {
                out.push(r * cols + c);
            }
        }
    }
    out
}

/// Counts per distance band: cells looked at and the error events among them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct BandCounts {
    pub cells: [u64; 4],
    pub events: [u64; 4],
}

impl BandCounts {
    fn add(&mut self, depth_m: f32, event: bool) {
        if let Some(b) = band_of(depth_m) {
            self.cells[b] += 1;
            self.events[b] += u64::from(event);
        }
    }

    fn merge(&mut self, other: &Self) {
        for b in 0..BANDS_M.len() {
            self.cells[b] += other.cells[b];
            self.events[b] += other.events[b];
        }
    }

    /// All events over all cells counted (0 when none).
    pub fn rate(&self) -> f64 {
        ratio(self.events.iter().sum(), self.cells.iter().sum())
    }

    /// Per band: (lo, hi, cells, events, rate).
    pub fn bands(&self) -> Vec<BandRate> {
        BANDS_M
            .iter()
            .enumerate()
            .map(|(b, &(lo, hi))| BandRate {
                lo_m: lo,
                hi_m: hi.min(10.0),
                cells: self.cells[b],
                events: self.events[b],
                rate: ratio(self.events[b], self.cells[b]),
            })
            .collect()
    }
}

fn ratio(k: u64, n: u64) -> f64 {
    if n == 0 { 0.0 } else { k as f64 / n as f64 }
}

/// One band's share of error events.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BandRate {
    pub lo_m: f32,
    pub hi_m: f32,
    pub cells: u64,
    pub events: u64,
    pub rate: f64,
}

/// View-fill classes of a near miss: the share of a frame's cells truly nearer than
/// [`BANDS_M`]'s first band, (lo, hi]; for the 4 x 7 grid 1-2, 3-7, 8-14 and 15-28 cells.
pub const FILL_SHARES: [(f64, f64); 4] = [(0.0, 0.1), (0.1, 0.25), (0.25, 0.5), (0.5, 1.0)];

/// The view-fill class of a grid whose `near` of `cells` cells are near (`None` without any).
fn fill_class(near: usize, cells: usize) -> Option<usize> {
    let share = near as f64 / cells.max(1) as f64;
    FILL_SHARES
        .iter()
        .position(|&(lo, hi)| share > lo && share <= hi + 1e-12)
}

/// Missed obstacles (banded by true depth) and phantoms (banded by predicted depth) over the
/// corridor cells of a set of predicted grids, and the near misses by how much of the view the
/// near obstacle fills (a thin pole or a face filling the frame).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct GridRisk {
    pub missed: BandCounts,
    pub phantom: BandCounts,
    /// Corridor cells truly in the first band and their misses, by [`FILL_SHARES`] class.
    #[serde(default)]
    pub near_missed_by_fill: BandCounts,
}

impl GridRisk {
    /// Counts the `corridor` cells of one predicted grid against its true grid (m).
    pub fn add(&mut self, predicted: &[f32], truth: &[f32], corridor: &[usize]) {
        let is_near = |t: f32| band_of(t) == Some(0);
        let fill = fill_class(truth.iter().filter(|&&t| is_near(t)).count(), truth.len());
        for &i in corridor {
            let (Some(&p), Some(&t)) = (predicted.get(i), truth.get(i)) else {
                continue;
            };
            self.missed.add(t, is_missed(p, t));
            self.phantom.add(p, is_phantom(p, t));
            if let (true, Some(class)) = (is_near(t), fill) {
                self.near_missed_by_fill.cells[class] += 1;
                self.near_missed_by_fill.events[class] += u64::from(is_missed(p, t));
            }
        }
    }

    /// Adds another set's counts.
    pub fn merge(&mut self, other: &Self) {
        self.missed.merge(&other.missed);
        self.phantom.merge(&other.phantom);
        self.near_missed_by_fill.merge(&other.near_missed_by_fill);
    }

    /// The summary entry: overall and per-band rates of both errors.
    pub fn summary(&self) -> RiskSummary {
        RiskSummary {
            corridor_cells: self.missed.cells.iter().sum(),
            missed_rate: self.missed.rate(),
            phantom_rate: self.phantom.rate(),
            missed_by_true_depth: self.missed.bands(),
            phantom_by_predicted_depth: self.phantom.bands(),
            near_missed_by_view_fill: FILL_SHARES
                .iter()
                .enumerate()
                .map(|(k, &(lo, hi))| FillRate {
                    near_share_above: lo,
                    near_share_to: hi,
                    cells: self.near_missed_by_fill.cells[k],
                    events: self.near_missed_by_fill.events[k],
                    rate: ratio(
                        self.near_missed_by_fill.events[k],
                        self.near_missed_by_fill.cells[k],
                    ),
                })
                .collect(),
        }
    }
}

/// One view-fill class's near misses: corridor cells truly under 1 m in frames where more
/// than `near_share_above` and at most `near_share_to` of all cells are under 1 m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FillRate {
    pub near_share_above: f64,
    pub near_share_to: f64,
    pub cells: u64,
    pub events: u64,
    pub rate: f64,
}

/// [`GridRisk`] as rates, for reports (`eval-*.json`, `fly`'s `summary.json`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RiskSummary {
    pub corridor_cells: u64,
    pub missed_rate: f64,
    pub phantom_rate: f64,
    pub missed_by_true_depth: Vec<BandRate>,
    pub phantom_by_predicted_depth: Vec<BandRate>,
    /// The near misses (true 0-1 m) by how much of the view is that near ([`FILL_SHARES`]).
    #[serde(default)]
    pub near_missed_by_view_fill: Vec<FillRate>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_miss_needs_both_the_margin_and_the_ratio() {
        // Near: the 0.5 m margin decides (0.5 * 0.6 = 0.3 < 0.5).
        assert!(!is_missed(1.09, 0.6) && is_missed(1.11, 0.6));
        // Far: the ratio decides (0.5 * 4 = 2 > 0.5).
        assert!(!is_missed(6.0, 4.0) && is_missed(6.01, 4.0));
        // The mirror image.
        assert!(is_phantom(0.6, 1.11) && !is_phantom(4.0, 6.0));
        assert!(!is_missed(f32::NAN, 1.0) && !is_phantom(f32::NAN, 1.0));
    }

    #[test]
    fn counts_only_corridor_cells_in_their_bands() {
        let truth = [0.8, 3.0, 9.0, 0.5];
        let predicted = [2.0, 3.1, 1.0, 0.5];
        let mut risk = GridRisk::default();
        risk.add(&predicted, &truth, &[0, 1, 2]);
        // Cell 0: truth 0.8 (band 0), predicted 2.0: a miss; cell 2: predicted 1.0 (band 1)
        // against 9 m: a phantom; cell 3 is outside the corridor.
        assert_eq!(risk.missed.cells, [1, 0, 1, 1]);
        assert_eq!(risk.missed.events, [1, 0, 0, 0]);
        assert_eq!(risk.phantom.cells, [0, 1, 2, 0]);
        assert_eq!(risk.phantom.events, [0, 1, 0, 0]);
        let s = risk.summary();
        assert_eq!(s.corridor_cells, 3);
        assert!((s.missed_rate - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(s.missed_by_true_depth[0].rate, 1.0);
        let mut twice = risk;
        twice.merge(&risk);
        assert_eq!(twice.summary().missed_rate, s.missed_rate);
        assert_eq!(twice.missed.cells, [2, 0, 2, 2]);
    }

    #[test]
    fn near_misses_are_classed_by_how_much_of_the_view_is_near() {
        // A 4 x 7 grid: one near cell (a thin pole, 1 of 28: class 0), missed.
        let mut truth = [8.0f32; 28];
        truth[3] = 0.6;
        let mut predicted = truth;
        predicted[3] = 3.0;
        let mut risk = GridRisk::default();
        risk.add(&predicted, &truth, &[3, 10]);
        assert_eq!(risk.near_missed_by_fill.cells, [1, 0, 0, 0]);
        assert_eq!(risk.near_missed_by_fill.events, [1, 0, 0, 0]);
        // 16 of 28 near (a face filling the view, class 3): two corridor cells, one missed.
        let mut face = [8.0f32; 28];
        face[..16].fill(0.5);
        let mut read = face;
        read[0] = 2.5;
        risk.add(&read, &face, &[0, 1, 20]);
        assert_eq!(risk.near_missed_by_fill.cells, [1, 0, 0, 2]);
        assert_eq!(risk.near_missed_by_fill.events, [1, 0, 0, 1]);
        // 7 of 28 (0.25, the top of class 1) and 8 of 28 (class 2) sit either side of a bound.
        let mut seven = [8.0f32; 28];
        seven[..7].fill(0.9);
        risk.add(&seven, &seven, &[0]);
        let mut eight = [8.0f32; 28];
        eight[..8].fill(0.9);
        risk.add(&eight, &eight, &[0]);
        assert_eq!(risk.near_missed_by_fill.cells, [1, 1, 1, 2]);
        let fill = risk.summary().near_missed_by_view_fill;
        assert_eq!((fill[0].rate, fill[3].rate, fill[1].rate), (1.0, 0.5, 0.0));
    }

    #[test]
    fn box_cells_follow_the_grid_bounds() {
        // A 70 x 40 image: cells of 10 x 10 px; the box [15, 5, 25, 12] spans columns 1-2 of
        // rows 0-1.
        assert_eq!(
            cells_in_box([15.0, 5.0, 25.0, 12.0], (4, 7), (70, 40)),
            vec![1, 2, 8, 9]
        );
        assert!(cells_in_box([80.0, 0.0, 90.0, 10.0], (4, 7), (70, 40)).is_empty());
    }
}
