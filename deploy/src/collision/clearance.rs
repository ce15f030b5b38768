//! Keeping a distance from every obstacle patch, whatever the speed. c (thesis eq. 4.4) comes
//! from the time to collision along the heading: it is bounded by 0.5 while the TTC is
//! positive, it fades as the drone slows, and it cannot see a pole beside the drone. The
//! clearance residual (not in the thesis) is a distance penalty on the predicted positions,
//!
//!   r = sum_j s softplus((R - dist_j) / s),
//!
//! with dist_j the distance from the drone's centre to patch j taken as a box: the patch's
//! rectangle (its half extents across and up) extruded `thickness_m` behind its face (an
//! obstacle seen from the front goes on behind its near face; how far no frame says). The box's
//! axes follow the predicted heading on the ground plane, as the corridor's do. r is zero
//! (to 1e-13) beyond R + 30 s and grows like R - dist inside the radius, without bound in the
//! squared cost near contact. Written by hand: a box distance and a softplus, no crate needed.

use serde::{Deserialize, Serialize};

use super::smooth::{WorldPatch, sigmoid, softplus};
use super::view::horizontal_heading;
use super::{SettingError, check_weight, require_setting};

/// Weight and shape of the clearance residual (`nmpc.clearance` in the config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClearanceCost {
    /// Q_d on r^2 (stage-scaled by dt like the other stage costs); 0 = off. Active only while
    /// obstacles are set.
    pub weight: f64,
    /// R: the distance from the drone's centre below which r rises, m.
    pub radius_m: f64,
    /// s: the softplus width, m.
    pub softness_m: f64,
    /// How far behind its face a patch's box reaches, m.
    pub thickness_m: f64,
    /// Differentiate r through the height too (off: as the collision term, the NMPC keeps its
    /// distance in the horizontal plane; r still counts at the predicted height).
    pub vertical_gradient: bool,
    /// Differentiate r along the heading too. Off: the term only steers (a patch just passed
    /// would push the drone forward, one ahead would brake it, which is c's job); r still counts
    /// wherever the patch lies.
    pub heading_gradient: bool,
    /// Keep the along-heading part where it brakes (r rises as the drone moves forward: a patch
    /// ahead), drop it where it would push the drone on (a patch just passed). Without it a
    /// drone flying at a face has no gradient from r at all (the face's middle is straight
    /// ahead, nothing to steer by) and only c, below 0.5 while TTC > 0, slows it. Off by
    /// default: with it a drone brought to a stop square in front of a face stays there (nothing
    /// steers it round; docs/tuning-notes.md).
    #[serde(default)]
    pub brake_gradient: bool,
}

impl Default for ClearanceCost {
    /// Off (the thesis' cost); the NMPC's default sets the tuned weight
    /// ([`crate::nmpc::TUNED_CLEARANCE_WEIGHT`]). R = 0.4 m: the drone's 0.3 m plus 0.1 m.
    fn default() -> Self {
        Self {
            weight: 0.0,
            radius_m: 0.4,
            softness_m: 0.05,
            thickness_m: 0.3,
            vertical_gradient: false,
            heading_gradient: false,
            brake_gradient: false,
        }
    }
}

/// An obstacle of the clearance term: a patch's box, reaching `reach_m` further along the
/// heading at both ends (in front of its face and beyond its thickness). A frame's own patches
/// reach 0; a merged memory's box ([`super::merge::merge_boxes`]) reaches as far as its members
/// lie from its centre on the ground plane, so it holds each of their boxes at every heading.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClearanceBox {
    pub patch: WorldPatch,
    /// How far the box reaches beyond the patch's own box along the heading, m (>= 0).
    pub reach_m: f64,
}

impl ClearanceBox {
    /// Every value finite, the patch's and the reach.
    pub fn is_finite(&self) -> bool {
        self.patch.is_finite() && self.reach_m.is_finite()
    }
}

impl From<WorldPatch> for ClearanceBox {
    /// The patch's own box (reach 0).
    fn from(patch: WorldPatch) -> Self {
        Self {
            patch,
            reach_m: 0.0,
        }
    }
}

/// r and its gradient with respect to the position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ClearanceResidual {
    pub r: f64,
    pub dr_dp: [f64; 3],
    /// The smallest patch distance, m (infinite without patches).
    pub min_distance_m: f64,
}

/// Beyond this many softness widths outside the radius a patch adds nothing (softplus(-30) is
/// 1e-13).
const CUTOFF: f64 = 30.0;

/// The distance from the origin to a box along one axis: its gap to [lo, hi] and d gap / d x
/// for the box's centre coordinate x (the box moves with x).
fn axis_gap(lo: f64, hi: f64) -> (f64, f64) {
    if lo > 0.0 {
        (lo, 1.0)
    } else if hi < 0.0 {
        (-hi, -1.0)
    } else {
        (0.0, 0.0)
    }
}

impl ClearanceCost {
    /// The distance from the drone at `p` with heading `h` (unit, on the ground plane) to an
    /// obstacle's box, and d dist / d p.
    pub fn distance(&self, obstacle: &ClearanceBox, p: &[f64; 3], h: [f64; 2]) -> (f64, [f64; 3]) {
        let (patch, reach) = (&obstacle.patch, obstacle.reach_m);
        let u: [f64; 3] = std::array::from_fn(|i| patch.centre_in_world[i] - p[i]);
        // Camera-like axes of the heading: x right, y down, z forward.
        let x = h[1] * u[0] - h[0] * u[1];
        let y = -u[2];
        let z = h[0] * u[0] + h[1] * u[1];
        let (gx, sx) = axis_gap(x - patch.half_x_m, x + patch.half_x_m);
        let (gy, sy) = axis_gap(y - patch.half_y_m, y + patch.half_y_m);
        let (gz, sz) = axis_gap(z - reach, z + self.thickness_m + reach);
        let dist = (gx * gx + gy * gy + gz * gz).sqrt();
        if dist <= 0.0 {
            return (0.0, [0.0; 3]);
        }
        // d dist / d (x, y, z), then d (x, y, z) / d u, and d u / d p = -I.
        let (ax, ay, az) = (gx * sx / dist, gy * sy / dist, gz * sz / dist);
        let du = [ax * h[1] + az * h[0], -ax * h[0] + az * h[1], -ay];
        (dist, du.map(|d| -d))
    }

    /// r at position `p` with attitude `q` (w, x, y, z) against `obstacles`, and dr/dp.
    pub fn residual(
        &self,
        obstacles: &[ClearanceBox],
        p: &[f64; 3],
        q: &[f64; 4],
    ) -> ClearanceResidual {
        let h = horizontal_heading(q);
        let s = self.softness_m;
        let mut out = ClearanceResidual {
            min_distance_m: f64::INFINITY,
            ..ClearanceResidual::default()
        };
        for obstacle in obstacles {
            let (dist, ddist) = self.distance(obstacle, p, h);
            out.min_distance_m = out.min_distance_m.min(dist);
            let x = (self.radius_m - dist) / s;
            if x < -CUTOFF {
                continue;
            }
            out.r += s * softplus(x);
            let w = sigmoid(x);
            for i in 0..3 {
                out.dr_dp[i] -= w * ddist[i];
            }
        }
        let along = out.dr_dp[0] * h[0] + out.dr_dp[1] * h[1];
        let brakes = self.brake_gradient && along > 0.0;
        if !self.heading_gradient && !brakes {
            out.dr_dp[0] -= along * h[0];
            out.dr_dp[1] -= along * h[1];
        }
        if !self.vertical_gradient {
            out.dr_dp[2] = 0.0;
        }
        out
    }

    /// Appends to `out` the obstacles that can add to r somewhere in the region `lo..=hi`
    /// (world axes, e.g. a horizon's predicted positions): a box lies within
    /// sqrt(hx^2 + hy^2 + (thickness + reach)^2) of its centre, so one whose centre is farther
    /// than that plus R + 30 s (and a micrometre) from the region adds exactly nothing at any
    /// heading. r and its gradient over `out` are those over `obstacles` to the bit.
    pub fn near_boxes(
        &self,
        obstacles: &[ClearanceBox],
        (lo, hi): ([f64; 3], [f64; 3]),
        out: &mut Vec<ClearanceBox>,
    ) {
        let cutoff_m = self.radius_m + CUTOFF * self.softness_m + 1e-6;
        out.extend(obstacles.iter().filter(|b| {
            let c = &b.patch.centre_in_world;
            let gap: [f64; 3] = std::array::from_fn(|i| (lo[i] - c[i]).max(c[i] - hi[i]).max(0.0));
            let along = self.thickness_m + b.reach_m;
            let size = (b.patch.half_x_m.powi(2) + b.patch.half_y_m.powi(2) + along * along).sqrt();
            let gap = (gap[0] * gap[0] + gap[1] * gap[1] + gap[2] * gap[2]).sqrt();
            // A non-finite box (NaN compares unordered) stays for the NMPC's check.
            (gap - size).partial_cmp(&cutoff_m) != Some(std::cmp::Ordering::Greater)
        }));
    }

    /// Every setting in range: Err((field, value, what was expected)).
    pub fn check(&self) -> Result<(), SettingError> {
        check_weight(self.weight)?;
        let r = self.radius_m;
        require_setting("radius_m", r, r > 0.0 && r <= 10.0, "in (0, 10] m")?;
        let s = self.softness_m;
        require_setting("softness_m", s, s > 0.0 && s <= 1.0, "in (0, 1] m")?;
        let t = self.thickness_m;
        require_setting("thickness_m", t, (0.0..=10.0).contains(&t), "in [0, 10] m")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::test_poses::{LEVEL, yawed};

    /// R = 0.5 m, the radius the hand values below are derived with.
    /// dr / dp_i by central differences (step 1e-6 m).
    fn central_difference(
        cost: &ClearanceCost,
        boxes: &[ClearanceBox],
        p: [f64; 3],
        q: &[f64; 4],
        i: usize,
    ) -> f64 {
        let e = 1e-6;
        let (mut hi, mut lo) = (p, p);
        hi[i] += e;
        lo[i] -= e;
        (cost.residual(boxes, &hi, q).r - cost.residual(boxes, &lo, q).r) / (2.0 * e)
    }

    fn half_metre() -> ClearanceCost {
        ClearanceCost {
            radius_m: 0.5,
            ..ClearanceCost::default()
        }
    }

    fn patch(c: [f64; 3], hx: f64, hy: f64) -> ClearanceBox {
        WorldPatch {
            centre_in_world: c,
            half_x_m: hx,
            half_y_m: hy,
        }
        .into()
    }

    #[test]
    fn the_distance_is_that_of_the_extruded_box() {
        let cost = ClearanceCost::default();
        let h = [1.0, 0.0];
        // A 0.4 m wide, 1 m tall patch 2 m ahead (world x), 0.3 m deep behind its face.
        let wall = patch([2.0, 0.0, 1.0], 0.2, 0.5);
        let at = |p: [f64; 3]| cost.distance(&wall, &p, h).0;
        // Head-on: the face, 2 m.
        assert!((at([0.0, 0.0, 1.0]) - 2.0).abs() < 1e-12);
        // Beside the box, level with its middle depth: the side, 1 m - 0.2 m (world y is left,
        // camera x right).
        assert!((at([2.15, 1.0, 1.0]) - 0.8).abs() < 1e-12);
        // Behind it: the back face at 2.3 m.
        assert!((at([3.0, 0.0, 1.0]) - 0.7).abs() < 1e-12);
        // Off a corner: above the top and beside: (0.5, 0.3) -> 0.5831.
        let corner = at([2.1, 0.5, 2.0]);
        assert!((corner - 0.3f64.hypot(0.5)).abs() < 1e-12, "{corner}");
        // Inside: 0.
        assert_eq!(at([2.1, 0.0, 1.0]), 0.0);
        // The box turns with the heading: yawed 90 deg left, world y is forward, so the same
        // patch is 0.3 m deep along world y and 0.2 m wide along world x.
        let yaw = horizontal_heading(&yawed(std::f64::consts::FRAC_PI_2));
        let left = cost.distance(&wall, &[2.0, -1.0, 1.0], yaw).0;
        assert!((left - 1.0).abs() < 1e-9, "{left}");
        let side = cost.distance(&wall, &[1.0, 0.1, 1.0], yaw).0;
        assert!((side - 0.8).abs() < 1e-9, "{side}");
        // A merged box reaching 0.2 m further along the heading at both ends: its face at
        // 1.8 m, its back at 2.5 m, its side as before.
        let merged = ClearanceBox {
            reach_m: 0.2,
            ..wall
        };
        let at = |p: [f64; 3]| cost.distance(&merged, &p, h).0;
        assert!((at([0.0, 0.0, 1.0]) - 1.8).abs() < 1e-12);
        assert!((at([3.0, 0.0, 1.0]) - 0.5).abs() < 1e-12);
        assert!((at([2.15, 1.0, 1.0]) - 0.8).abs() < 1e-12);
    }

    #[test]
    fn the_gradient_matches_central_differences() {
        let cost = ClearanceCost {
            vertical_gradient: true,
            heading_gradient: true,
            ..half_metre()
        };
        let patches = [
            patch([1.0, 0.3, 1.2], 0.3, 0.4),
            patch([1.4, -0.5, 0.8], 0.2, 0.2),
            patch([0.6, 0.0, 2.0], 0.5, 0.1),
        ];
        for (p, yaw) in [
            ([0.4, 0.1, 1.0], 0.0),
            ([1.0, -0.3, 0.9], 0.4),
            ([0.9, 0.6, 1.5], -0.3),
            ([1.1, -0.1, 0.9], 1.2),
        ] {
            let q = yawed(yaw);
            let g = cost.residual(&patches, &p, &q);
            assert!(g.r > 1e-3, "not near any patch at {p:?}: {}", g.r);
            for i in 0..3 {
                let fd = central_difference(&cost, &patches, p, &q, i);
                assert!(
                    (fd - g.dr_dp[i]).abs() < 1e-6,
                    "{p:?} {i}: {fd} vs {}",
                    g.dr_dp[i]
                );
            }
        }
    }

    #[test]
    fn zero_far_away_and_rising_near_without_a_height_gradient() {
        let cost = half_metre();
        let pole = [patch([3.0, 0.0, 1.0], 0.2, 1.0)];
        let far = cost.residual(&pole, &[0.0, 0.0, 1.0], &LEVEL);
        assert!(far.r < 1e-12 && far.dr_dp == [0.0; 3]);
        assert!((far.min_distance_m - 3.0).abs() < 1e-12);
        // 0.3 m from the face, inside R = 0.5: r ~ R - dist = 0.2, pushed back along -x (with
        // the heading gradient).
        let near = cost.residual(&pole, &[2.7, 0.0, 1.0], &LEVEL);
        assert!((near.r - 0.2).abs() < 1e-3, "{}", near.r);
        let along = ClearanceCost {
            heading_gradient: true,
            ..cost
        };
        let pushed = along.residual(&pole, &[2.7, 0.0, 1.0], &LEVEL);
        assert!((pushed.dr_dp[0] - sigmoid(4.0)).abs() < 1e-9 && pushed.dr_dp[1].abs() < 1e-12);
        // By default only the part across the heading is kept: nothing to steer head-on.
        assert_eq!(near.dr_dp, [0.0; 3]);
        // Level with the box's top corner: the height gradient is dropped.
        let above = cost.residual(&pole, &[2.7, 0.0, 2.2], &LEVEL);
        assert!(above.r > 0.0 && above.dr_dp[2] == 0.0);
        // Two poles either side of a gap sum: the middle of the gap has zero lateral gradient.
        let gap = [
            patch([1.0, 0.6, 1.0], 0.2, 1.0),
            patch([1.0, -0.6, 1.0], 0.2, 1.0),
        ];
        let mid = cost.residual(&gap, &[1.1, 0.0, 1.0], &LEVEL);
        assert!(mid.r > 0.0 && mid.dr_dp[1].abs() < 1e-12);
        let off = cost.residual(&gap, &[1.1, 0.1, 1.0], &LEVEL);
        assert!(
            off.dr_dp[1] > 0.0,
            "pushed back to the middle: {:?}",
            off.dr_dp
        );
        // Across a yawed heading the kept gradient is orthogonal to it.
        let q = yawed(0.3);
        let h = horizontal_heading(&q);
        let g = cost.residual(&gap, &[1.1, 0.1, 1.0], &q).dr_dp;
        assert!((g[0] * h[0] + g[1] * h[1]).abs() < 1e-12 && g[0].hypot(g[1]) > 0.0);
    }

    #[test]
    fn the_brake_gradient_brakes_for_a_face_ahead_and_never_pushes_on() {
        let cost = ClearanceCost {
            brake_gradient: true,
            ..half_metre()
        };
        // 0.3 m in front of a pole's face, head-on: r rises moving forward, so the full
        // gradient is kept (sigmoid(4) along +x, as with the heading gradient on) and matches
        // central differences.
        let pole = [patch([3.0, 0.0, 1.0], 0.2, 1.0)];
        let p = [2.7, 0.05, 1.0];
        let ahead = cost.residual(&pole, &p, &LEVEL);
        assert!(ahead.dr_dp[0] > 0.9 * sigmoid(4.0), "{:?}", ahead.dr_dp);
        for i in 0..2 {
            let fd = central_difference(&cost, &pole, p, &LEVEL, i);
            assert!(
                (fd - ahead.dr_dp[i]).abs() < 1e-6,
                "{i}: {fd} {:?}",
                ahead.dr_dp
            );
        }
        // 0.2 m past its back (thickness 0.3 m: the back at 3.3 m), beside the line: r falls
        // moving forward, so the along-heading part is dropped (no push on) and only the
        // sideways part is left.
        let passed = cost.residual(&pole, &[3.5, 0.3, 1.0], &LEVEL);
        assert!(
            passed.r > 0.0 && passed.dr_dp[0] == 0.0,
            "{:?}",
            passed.dr_dp
        );
        assert!(passed.dr_dp[1] < 0.0, "{:?}", passed.dr_dp);
        let plain = half_metre().residual(&pole, &[3.5, 0.3, 1.0], &LEVEL);
        assert_eq!(passed.dr_dp, plain.dr_dp);
    }

    #[test]
    fn the_near_boxes_give_the_same_bits_and_drop_only_the_far_ones() {
        let cost = ClearanceCost::default();
        let boxes: Vec<ClearanceBox> = (0..60)
            .map(|i| {
                let f = f64::from(i);
                ClearanceBox {
                    reach_m: 0.05 * (f % 3.0),
                    ..patch(
                        [0.3 * f - 6.0, (0.7 * f).sin() * 3.0, 1.0 + 0.02 * f],
                        0.3,
                        0.6,
                    )
                }
            })
            .collect();
        let region = ([0.0, -0.5, 0.8], [3.0, 0.5, 1.6]);
        let mut near = Vec::new();
        cost.near_boxes(&boxes, region, &mut near);
        assert!(
            near.len() < boxes.len() / 2 && !near.is_empty(),
            "{}",
            near.len()
        );
        for i in 0..50 {
            let t = f64::from(i) / 49.0;
            let p = [3.0 * t, 0.5 - t, 0.8 + 0.8 * (1.0 - t)];
            for yaw in [0.0, 0.9, -2.0] {
                let q = yawed(yaw);
                let (all, few) = (cost.residual(&boxes, &p, &q), cost.residual(&near, &p, &q));
                assert_eq!((all.r, all.dr_dp), (few.r, few.dr_dp), "{p:?} {yaw}");
            }
        }
        // A box right beside the region stays, one far off goes.
        let beside = patch([3.5, 0.0, 1.0], 0.1, 0.1);
        let far = patch([8.0, 0.0, 1.0], 0.1, 0.1);
        near.clear();
        cost.near_boxes(&[beside, far], region, &mut near);
        assert_eq!(near, [beside]);
    }

    #[test]
    fn refuses_out_of_range_settings_by_name() {
        assert!(ClearanceCost::default().check().is_ok());
        let bad = |c: ClearanceCost| c.check().unwrap_err().0;
        let d = ClearanceCost::default();
        assert_eq!(bad(ClearanceCost { weight: -1.0, ..d }), "weight");
        assert_eq!(bad(ClearanceCost { radius_m: 0.0, ..d }), "radius_m");
        assert_eq!(
            bad(ClearanceCost {
                softness_m: f64::NAN,
                ..d
            }),
            "softness_m"
        );
        assert_eq!(
            bad(ClearanceCost {
                thickness_m: -0.1,
                ..d
            }),
            "thickness_m"
        );
    }
}
