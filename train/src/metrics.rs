//! Metrics on predicted grids (thesis ch. 2.4, fig. 2.11): grid MAE, errors of the grid's min /
//! mean / max, AbsRel, RMSE, delta < 1.25, the corridor distance d read off the grid, and errors
//! per distance band.

use depthgen_deploy::collision::risk::{GridRisk, RiskSummary};
use serde::{Deserialize, Serialize};

/// Distance bands of the per-band errors, m (target cell depth in [lo, hi)).
pub use depthgen_deploy::collision::risk::BANDS_M;

/// Error of one distance band.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct BandError {
    pub lo_m: f32,
    pub hi_m: f32,
    pub cells: u64,
    pub mae_m: f64,
}

/// All metrics of a set of predictions.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct GridMetrics {
    pub samples: u64,
    /// Mean |pred - target| over all cells, m.
    pub mae_m: f64,
    /// Mean |min(pred) - min(target)| per grid, m.
    pub min_error_m: f64,
    pub mean_error_m: f64,
    pub max_error_m: f64,
    pub abs_rel: f64,
    pub rmse_m: f64,
    /// Share of cells with max(pred/target, target/pred) < 1.25.
    pub delta1: f64,
    /// Mean |d(pred grid) - d label|, m: d read off the grid as the minimum over the cells the
    /// corridor box overlaps.
    pub d_error_m: f64,
    pub bands: Vec<BandError>,
    /// The standard monocular-depth metrics over the measured cells (BTS's protocol on a grid).
    #[serde(default)]
    pub depth: DepthMetrics,
    /// Missed obstacles and phantoms over the corridor box's cells: what decides a flight.
    #[serde(default)]
    pub risk: RiskSummary,
}

/// Valid target depths of the standard metrics, m: (1e-3, 10], as BTS evaluates NYU.
pub const VALID_DEPTH_M: (f32, f32) = (1e-3, 10.0);

/// The metrics NYU Depth V2 results are quoted in (Eigen et al.; BTS), computed here over grid
/// cells whose target is measured and inside [`VALID_DEPTH_M`], not over full-resolution pixels.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// Cells counted.
    pub cells: u64,
    /// mean |p - t| / t.
    pub abs_rel: f64,
    /// sqrt(mean (p - t)^2), m.
    pub rmse_m: f64,
    /// mean |log10 p - log10 t|.
    pub log10: f64,
    /// Shares of cells with max(p/t, t/p) below 1.25, 1.25^2, 1.25^3.
    pub delta1: f64,
    pub delta2: f64,
    pub delta3: f64,
}

/// Accumulates [`GridMetrics`] batch by batch.
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    cells: usize,
    n: u64,
    abs: f64,
    sq: f64,
    rel: f64,
    delta: u64,
    min_e: f64,
    mean_e: f64,
    max_e: f64,
    d_e: f64,
    band_abs: [f64; 4],
    band_n: [u64; 4],
    std_n: u64,
    std_rel: f64,
    std_sq: f64,
    std_log10: f64,
    std_delta: [u64; 3],
    risk: GridRisk,
}

pub use depthgen_deploy::collision::risk::cells_in_box;

/// d read off a grid: the minimum over `cells`, `max_m` when there are none.
pub fn d_from_grid(grid: &[f32], cells: &[usize], max_m: f32) -> f32 {
    cells.iter().map(|&i| grid[i]).fold(max_m, f32::min)
}

impl MetricsAccumulator {
    pub fn new(cells: usize) -> Self {
        Self {
            cells,
            n: 0,
            abs: 0.0,
            sq: 0.0,
            rel: 0.0,
            delta: 0,
            min_e: 0.0,
            mean_e: 0.0,
            max_e: 0.0,
            d_e: 0.0,
            band_abs: [0.0; 4],
            band_n: [0; 4],
            std_n: 0,
            std_rel: 0.0,
            std_sq: 0.0,
            std_log10: 0.0,
            std_delta: [0; 3],
            risk: GridRisk::default(),
        }
    }

    /// The standard metrics of one cell (only a target inside [`VALID_DEPTH_M`] counts).
    fn standard(&mut self, p: f32, t: f32) {
        let (lo, hi) = VALID_DEPTH_M;
        if !(t > lo && t <= hi && p > 0.0) {
            return;
        }
        let (p, t) = (f64::from(p), f64::from(t));
        self.std_n += 1;
        self.std_rel += (p - t).abs() / t;
        self.std_sq += (p - t) * (p - t);
        self.std_log10 += (p.log10() - t.log10()).abs();
        let ratio = (p / t).max(t / p);
        for (k, limit) in [1.25, 1.25f64.powi(2), 1.25f64.powi(3)].iter().enumerate() {
            if ratio < *limit {
                self.std_delta[k] += 1;
            }
        }
    }

    /// Adds one grid with its corridor label `d_m` and the cells its corridor box overlaps.
    pub fn add(&mut self, pred: &[f32], target: &[f32], d_m: f32, box_cells: &[usize]) {
        self.add_measured(pred, target, &vec![true; target.len()], d_m, box_cells);
    }

    /// [`Self::add`] with a mask of measured target cells: every cell counts in the grid
    /// metrics (an unmeasured cell's target is the range maximum), only measured cells with a
    /// target in [`VALID_DEPTH_M`] in the standard depth metrics.
    pub fn add_measured(
        &mut self,
        pred: &[f32],
        target: &[f32],
        measured: &[bool],
        d_m: f32,
        box_cells: &[usize],
    ) {
        debug_assert_eq!(pred.len(), self.cells);
        self.n += 1;
        for ((&p, &t), &m) in pred.iter().zip(target).zip(measured) {
            if m {
                self.standard(p, t);
            }
            let e = f64::from((p - t).abs());
            self.abs += e;
            self.sq += e * e;
            self.rel += e / f64::from(t.max(1e-6));
            if (p / t).max(t / p) < 1.25 {
                self.delta += 1;
            }
            if let Some(b) = BANDS_M.iter().position(|&(lo, hi)| t >= lo && t < hi) {
                self.band_abs[b] += e;
                self.band_n[b] += 1;
            }
        }
        let stats = |g: &[f32]| {
            let min = g.iter().copied().fold(f32::INFINITY, f32::min);
            let max = g.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let mean = g.iter().map(|&v| f64::from(v)).sum::<f64>() / g.len() as f64;
            (f64::from(min), mean, f64::from(max))
        };
        let (pmin, pmean, pmax) = stats(pred);
        let (tmin, tmean, tmax) = stats(target);
        self.min_e += (pmin - tmin).abs();
        self.mean_e += (pmean - tmean).abs();
        self.max_e += (pmax - tmax).abs();
        let d_pred = d_from_grid(pred, box_cells, 10.0);
        self.d_e += f64::from((d_pred - d_m).abs());
        self.risk.add(pred, target, box_cells);
    }

    pub fn finish(&self) -> GridMetrics {
        let n = self.n.max(1) as f64;
        let cells = n * self.cells as f64;
        GridMetrics {
            samples: self.n,
            mae_m: self.abs / cells,
            min_error_m: self.min_e / n,
            mean_error_m: self.mean_e / n,
            max_error_m: self.max_e / n,
            abs_rel: self.rel / cells,
            rmse_m: (self.sq / cells).sqrt(),
            delta1: self.delta as f64 / cells,
            d_error_m: self.d_e / n,
            bands: BANDS_M
                .iter()
                .enumerate()
                .map(|(i, &(lo, hi))| BandError {
                    lo_m: lo,
                    hi_m: hi.min(10.0),
                    cells: self.band_n[i],
                    mae_m: if self.band_n[i] == 0 {
                        0.0
                    } else {
                        self.band_abs[i] / self.band_n[i] as f64
                    },
                })
                .collect(),
            depth: {
                let n = self.std_n.max(1) as f64;
                DepthMetrics {
                    cells: self.std_n,
                    abs_rel: self.std_rel / n,
                    rmse_m: (self.std_sq / n).sqrt(),
                    log10: self.std_log10 / n,
                    delta1: self.std_delta[0] as f64 / n,
                    delta2: self.std_delta[1] as f64 / n,
                    delta3: self.std_delta[2] as f64 / n,
                }
            },
            risk: self.risk.summary(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_metrics_count_measured_cells_inside_the_valid_range() {
        let mut acc = MetricsAccumulator::new(4);
        // Cells: counted (2 vs 1), counted (1 vs 1), unmeasured, target beyond 10 m.
        acc.add_measured(
            &[2.0, 1.0, 4.0, 9.0],
            &[1.0, 1.0, 5.0, 12.0],
            &[true, true, false, true],
            1.0,
            &[],
        );
        let m = acc.finish();
        let d = &m.depth;
        assert_eq!(d.cells, 2);
        assert!((d.abs_rel - 0.5).abs() < 1e-12);
        assert!((d.rmse_m - 0.5f64.sqrt()).abs() < 1e-12);
        assert!((d.log10 - 2f64.log10() / 2.0).abs() < 1e-12);
        // Ratio 2 is above 1.25, 1.5625 and 1.953125; ratio 1 below all three.
        assert_eq!((d.delta1, d.delta2, d.delta3), (0.5, 0.5, 0.5));
        // The grid metrics still count every cell.
        assert!((m.mae_m - (1.0 + 0.0 + 1.0 + 3.0) / 4.0).abs() < 1e-12);
        let mut near = MetricsAccumulator::new(1);
        near.add(&[1.9], &[1.0], 1.0, &[]);
        assert_eq!(near.finish().depth.delta3, 1.0, "1.9 < 1.25^3");
    }
}
