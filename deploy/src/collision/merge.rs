//! The clearance memory holds each pole once per frame that saw it (0.5 s at 30 Hz: 15
//! copies, a little apart, as each frame's cell rays meet the surface elsewhere). Merging per
//! voxel replaces a voxel's boxes by one that contains every one of them at every heading, so
//! the distance term sees fewer boxes and never more clearance than the raw ones gave.
//!
//! The predicted heading turns a box about the vertical only. A member whose centre lies rho_i
//! from the merged centre on the ground plane is offset by at most rho_i across and along any
//! heading, and not at all in height; so the merged box, with half width max_i(hx_i + rho_i),
//! the members' vertical span and a reach max_i(reach_i + rho_i) along the heading, contains
//! each member's box at every heading, and a box that contains another is nowhere farther.
//! Written by hand (a sort by voxel and one pass per voxel): no crate merges such boxes.

use super::clearance::ClearanceBox;
use super::smooth::WorldPatch;

/// The voxel of a centre: floor(c / side) per axis (a saturating cast).
fn voxel_of(centre: &[f64; 3], side_m: f64) -> [i64; 3] {
    centre.map(|v| (v / side_m).floor() as i64)
}

/// Appends to `out` one box per voxel of side `voxel_m` (cubes on the world axes, by the boxes'
/// centres), each containing its members' boxes at every heading, in voxel order (the same
/// boxes give the same bytes). `voxel_m` 0 appends `boxes` unmerged; a box with a non-finite
/// value is passed on unmerged, for the NMPC's check to refuse.
pub fn merge_boxes(boxes: &[ClearanceBox], voxel_m: f64, out: &mut Vec<ClearanceBox>) {
    if voxel_m.is_nan() || voxel_m <= 0.0 {
        out.extend_from_slice(boxes);
        return;
    }
    let mut keyed: Vec<([i64; 3], usize)> = Vec::with_capacity(boxes.len());
    for (i, b) in boxes.iter().enumerate() {
        if b.is_finite() {
            keyed.push((voxel_of(&b.patch.centre_in_world, voxel_m), i));
        } else {
            out.push(*b);
        }
    }
    // (voxel, index) pairs are distinct: the order does not depend on the sort.
    keyed.sort_unstable();
    for run in keyed.chunk_by(|a, b| a.0 == b.0) {
        let members = run.iter().map(|&(_, i)| &boxes[i]);
        out.push(match run {
            [(_, only)] => boxes[*only],
            _ => enclosing_box(members),
        });
    }
}

/// The box containing each member's box at every heading (the module's doc).
fn enclosing_box<'a>(members: impl Iterator<Item = &'a ClearanceBox> + Clone) -> ClearanceBox {
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for b in members.clone() {
        let c = &b.patch.centre_in_world;
        for i in 0..2 {
            lo[i] = lo[i].min(c[i]);
            hi[i] = hi[i].max(c[i]);
        }
        lo[2] = lo[2].min(c[2] - b.patch.half_y_m);
        hi[2] = hi[2].max(c[2] + b.patch.half_y_m);
    }
    let centre: [f64; 3] = std::array::from_fn(|i| 0.5 * (lo[i] + hi[i]));
    let (mut half_x_m, mut reach_m) = (0.0f64, 0.0f64);
    for b in members {
        let c = &b.patch.centre_in_world;
        let rho = (c[0] - centre[0]).hypot(c[1] - centre[1]);
        half_x_m = half_x_m.max(b.patch.half_x_m + rho);
        reach_m = reach_m.max(b.reach_m + rho);
    }
    ClearanceBox {
        patch: WorldPatch {
            centre_in_world: centre,
            half_x_m,
            half_y_m: 0.5 * (hi[2] - lo[2]),
        },
        reach_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::clearance::ClearanceCost;
    use proptest::prelude::*;

    fn pole(x: f64, y: f64, z: f64, half_y_m: f64) -> ClearanceBox {
        WorldPatch {
            centre_in_world: [x, y, z],
            half_x_m: 0.2,
            half_y_m,
        }
        .into()
    }

    #[test]
    fn a_voxels_copies_become_one_box_by_hand() {
        // Three copies of a pole in the voxel [4, 0, 3] of 0.5 m, one in the next voxel.
        let raw = [
            pole(2.0, 0.0, 1.5, 1.0),
            pole(2.7, 0.0, 1.5, 1.0),
            pole(2.1, 0.0, 1.6, 0.5),
            pole(2.0, 0.1, 1.5, 1.0),
        ];
        let mut merged = Vec::new();
        merge_boxes(&raw, 0.5, &mut merged);
        assert_eq!(merged.len(), 2);
        // The ground-plane centre is the middle of [2.0, 2.1] x [0, 0.1]; every member is
        // hypot(0.05, 0.05) from it; the span in height is [0.5, 2.5].
        let rho = 0.05f64.hypot(0.05);
        let b = merged[0];
        let c = b.patch.centre_in_world;
        assert!(
            (c[0] - 2.05).abs() < 1e-12 && (c[1] - 0.05).abs() < 1e-12,
            "{c:?}"
        );
        assert!((c[2] - 1.5).abs() < 1e-12 && (b.patch.half_y_m - 1.0).abs() < 1e-12);
        assert!((b.patch.half_x_m - (0.2 + rho)).abs() < 1e-12);
        assert!((b.reach_m - rho).abs() < 1e-12);
        // Alone in its voxel: unchanged.
        assert_eq!(merged[1], raw[1]);
        // Off: the boxes as they are.
        merged.clear();
        merge_boxes(&raw, 0.0, &mut merged);
        assert_eq!(merged, raw);
    }

    #[test]
    fn a_non_finite_box_is_passed_on_for_the_nmpc_to_refuse() {
        let raw = [pole(2.0, 0.0, 1.5, 1.0), pole(2.1, f64::NAN, 1.5, 1.0)];
        let mut merged = Vec::new();
        merge_boxes(&raw, 0.5, &mut merged);
        assert_eq!(merged.len(), 2);
        assert!(merged.iter().any(|b| b.patch.centre_in_world[1].is_nan()));
    }

    fn box_strategy() -> impl Strategy<Value = ClearanceBox> {
        (
            (-1.0..1.0f64, -1.0..1.0f64, 0.0..2.0f64),
            (0.0..0.5f64, 0.0..0.8f64, 0.0..0.2f64),
        )
            .prop_map(|((x, y, z), (hx, hy, reach_m))| ClearanceBox {
                patch: WorldPatch {
                    centre_in_world: [x, y, z],
                    half_x_m: hx,
                    half_y_m: hy,
                },
                reach_m,
            })
    }

    proptest! {
        /// The merged boxes are never farther than the nearest raw box from any point at any
        /// heading (the nearest obstacle is never lost), and never more than the raw ones.
        #[test]
        fn merging_never_reports_more_clearance(
            raw in prop::collection::vec(box_strategy(), 1..40),
            voxel_m in 0.05..1.5f64,
            points in prop::collection::vec(
                ((-3.0..3.0f64, -3.0..3.0f64, -1.0..3.0f64), -3.2..3.2f64), 8),
            thickness_m in 0.0..0.6f64,
        ) {
            let mut merged = Vec::new();
            merge_boxes(&raw, voxel_m, &mut merged);
            prop_assert!(!merged.is_empty() && merged.len() <= raw.len());
            // Tight too: no box grows by more than its voxel's ground-plane diagonal.
            let grow = voxel_m * std::f64::consts::SQRT_2 + 1e-12;
            let (hx, reach) = raw.iter().fold((0.0f64, 0.0f64), |(h, r), b| {
                (h.max(b.patch.half_x_m), r.max(b.reach_m))
            });
            prop_assert!(merged.iter().all(|b| b.patch.half_x_m <= hx + grow && b.reach_m <= reach + grow));
            let cost = ClearanceCost { thickness_m, ..ClearanceCost::default() };
            for ((x, y, z), yaw) in points {
                let (p, h) = ([x, y, z], [f64::cos(yaw), f64::sin(yaw)]);
                let nearest = |boxes: &[ClearanceBox]| {
                    boxes.iter().map(|b| cost.distance(b, &p, h).0).fold(f64::INFINITY, f64::min)
                };
                let (d_raw, d_merged) = (nearest(&raw), nearest(&merged));
                prop_assert!(d_merged <= d_raw + 1e-12, "{d_merged} > {d_raw} at {p:?}, yaw {yaw}");
            }
        }
    }
}
