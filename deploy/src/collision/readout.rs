//! How a cell's depth is read off the decoder's bin distribution: the expectation
//! sum_k p_k b_k (thesis fig. 2.6), or a lower quantile of it, which keeps a cell whose
//! distribution puts some mass near as near (a risk-aware grid; the thesis reads the
//! expectation only). The NMPC's input stays a grid either way.

use serde::{Deserialize, Serialize};

/// The readout of a grid from per-cell bin probabilities.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum GridReadout {
    /// sum_k p_k b_k.
    #[default]
    Expectation,
    /// The q-quantile, 0 < q < 1, of the bins' histogram (see [`bin_quantile`]).
    Quantile(f64),
}

impl GridReadout {
    /// `None` or a quantile in (0, 1); anything else is refused with what was expected.
    pub fn from_quantile(q: Option<f64>) -> Result<Self, String> {
        match q {
            None => Ok(Self::Expectation),
            Some(q) if q > 0.0 && q < 1.0 => Ok(Self::Quantile(q)),
            Some(q) => Err(format!("grid quantile {q}: expected a number in (0, 1)")),
        }
    }

    /// Reads `cells` depths (m) from probabilities laid out bin-major, (K, cells) as the
    /// decoder's (1, K, rows, cols) output, into `out`.
    pub fn read(&self, probabilities: &[f32], bins_m: &[f64], out: &mut [f32]) {
        let cells = out.len();
        if bins_m.is_empty() || probabilities.len() != bins_m.len() * cells {
            out.fill(f32::NAN);
            return;
        }
        let mut p = vec![0.0f64; bins_m.len()];
        for (cell, value) in out.iter_mut().enumerate() {
            for (k, pk) in p.iter_mut().enumerate() {
                *pk = f64::from(probabilities[k * cells + cell]);
            }
            *value = match *self {
                Self::Expectation => p.iter().zip(bins_m).map(|(pk, b)| pk * b).sum::<f64>(),
                Self::Quantile(q) => bin_quantile(&p, bins_m, q),
            } as f32;
        }
    }
}

/// The q-quantile of a distribution over increasing bins b_0 < ... < b_{K-1}, each bin's mass
/// spread uniformly in log depth between the geometric midpoints to its neighbours (the end
/// bins as wide on their outer side as on their inner one): the median of a one-hot
/// distribution at b_k is b_k, and the quantile is continuous and increasing in q. Probabilities are normalised here; a
/// distribution with no (or infinite) mass, or bins that are not positive and increasing,
/// gives NaN (the collision model reads NaN as nothing seen).
pub fn bin_quantile(p: &[f64], bins_m: &[f64], q: f64) -> f64 {
    let total: f64 = p.iter().filter(|v| **v > 0.0).sum();
    // Bins come from a run's config or a bundle's manifest: positive, finite, increasing.
    let bins_ok = crate::collision::bins_are_valid(bins_m);
    if total <= 0.0 || !total.is_finite() || p.len() != bins_m.len() || !bins_ok {
        return f64::NAN;
    }
    let log_b: Vec<f64> = bins_m.iter().map(|b| b.ln()).collect();
    let last = log_b.len() - 1;
    let edge = |k: usize| -> (f64, f64) {
        let below = if k == 0 {
            2.0 * log_b[0] - log_b.get(1).copied().unwrap_or(log_b[0])
        } else {
            log_b[k - 1]
        };
        let above = if k == last {
            2.0 * log_b[last] - log_b[last.saturating_sub(1)]
        } else {
            log_b[k + 1]
        };
        ((below + log_b[k]) / 2.0, (log_b[k] + above) / 2.0)
    };
    let target = q.clamp(0.0, 1.0) * total;
    let mut below = 0.0;
    for (k, &pk) in p.iter().enumerate() {
        let pk = pk.max(0.0);
        if pk > 0.0 && below + pk >= target {
            let (lo, hi) = edge(k);
            let t = ((target - below) / pk).clamp(0.0, 1.0);
            return (lo + t * (hi - lo)).exp();
        }
        below += pk;
    }
    bins_m[last]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::depth_bins;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() <= 1e-9 * b.abs().max(1.0)
    }

    #[test]
    fn the_median_of_a_one_hot_is_its_bin() {
        let bins = depth_bins(8, 0.01, 10.0);
        for k in 0..8 {
            let mut p = vec![0.0; 8];
            p[k] = 1.0;
            assert!(close(bin_quantile(&p, &bins, 0.5), bins[k]), "bin {k}");
        }
    }

    #[test]
    fn mass_spreads_between_geometric_midpoints() {
        let bins = [1.0, 4.0, 16.0];
        // Bin 1 spans [2, 8] in log depth: its quarter point is 2 * 4^0.25.
        let p = [0.0, 1.0, 0.0];
        assert!(close(bin_quantile(&p, &bins, 0.25), 2.0 * 4f64.powf(0.25)));
        assert!(close(bin_quantile(&p, &bins, 0.0), 2.0));
        assert!(close(bin_quantile(&p, &bins, 1.0), 8.0));
        // Half the mass in bin 0 (spanning [0.5, 2]), half in bin 2 ([8, 32]).
        let p = [0.5, 0.0, 0.5];
        assert!(close(bin_quantile(&p, &bins, 0.25), 1.0));
        assert!(close(bin_quantile(&p, &bins, 0.5), 2.0));
        assert!(close(bin_quantile(&p, &bins, 0.75), 16.0));
        assert!(close(bin_quantile(&p, &bins, 0.0), 0.5));
        // Unnormalised and negative entries: normalised over the positive mass.
        let p = [1.0, -0.5, 1.0];
        assert!(close(bin_quantile(&p, &bins, 0.5), 2.0));
        assert!(bin_quantile(&[0.0, 0.0, 0.0], &bins, 0.5).is_nan());
        // Bins that are not positive and increasing give NaN, not a made-up depth.
        assert!(bin_quantile(&[0.5, 0.5], &[0.0, 1.0], 0.5).is_nan());
        assert!(bin_quantile(&[0.5, 0.5], &[2.0, 1.0], 0.5).is_nan());
    }

    #[test]
    fn quantile_increases_with_q_and_stays_below_the_expectation_for_a_spread() {
        let bins = depth_bins(8, 0.01, 10.0);
        let p = [0.0, 0.0, 0.0, 0.05, 0.15, 0.3, 0.3, 0.2];
        let mut last = 0.0;
        for i in 1..20 {
            let v = bin_quantile(&p, &bins, f64::from(i) / 20.0);
            assert!(v >= last);
            last = v;
        }
        let readout = |r: GridReadout| {
            let probs: Vec<f32> = p.iter().map(|&v| v as f32).collect();
            let mut out = [0.0f32; 1];
            r.read(&probs, &bins, &mut out);
            out[0]
        };
        let expectation = readout(GridReadout::Expectation);
        let expected: f64 = p.iter().zip(&bins).map(|(a, b)| a * b).sum();
        assert!((f64::from(expectation) - expected).abs() < 1e-5);
        assert!(readout(GridReadout::Quantile(0.2)) < expectation);
    }

    #[test]
    fn readout_lays_out_cells_bin_major_and_refuses_bad_quantiles() {
        let bins = [1.0, 4.0];
        // Two cells: cell 0 all in bin 0, cell 1 all in bin 1; layout (K, cells).
        let probs = [1.0, 0.0, 0.0, 1.0];
        let mut out = [0.0f32; 2];
        GridReadout::Quantile(0.5).read(&probs, &bins, &mut out);
        assert!(
            (out[0] - 1.0).abs() < 1e-6 && (out[1] - 4.0).abs() < 1e-6,
            "{out:?}"
        );
        GridReadout::Expectation.read(&probs[..3], &bins, &mut out);
        assert!(out.iter().all(|v| v.is_nan()));
        assert_eq!(
            GridReadout::from_quantile(None),
            Ok(GridReadout::Expectation)
        );
        assert_eq!(
            GridReadout::from_quantile(Some(0.2)),
            Ok(GridReadout::Quantile(0.2))
        );
        for bad in [0.0, 1.0, -0.1, f64::NAN] {
            assert!(GridReadout::from_quantile(Some(bad)).is_err());
        }
    }
}
