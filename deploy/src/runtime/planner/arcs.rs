//! The gap planner in the drone's state space (`planner.arcs`; off by default): the A* cell
//! path turns 60-90 degrees between poles 1.5 m apart, and a drone following it from behind
//! cuts its corners (docs/tuning-notes.md, "The gap planner"). Here the path starts where the
//! drone is, along its velocity, and is flown no faster than its bends allow:
//! 1. **Cost to go.** Dijkstra from the finish (the line `horizon_m` ahead) back over the map,
//!    with the A* step costs, gives every cell the cost of the cheapest way on from it: which
//!    gap sequence leads through.
//! 2. **Arcs.** A fan of paths: a first arc of [`FIRST_M`] turning by one of [`TURNS`] angles
//!    in +-[`MAX_TURN_RAD`], then a second of [`SECOND_M`] by another. Each is
//!    flown at the mission speed or, where it bends more, at the speed whose sideways
//!    acceleration on its tightest arc is `lateral_accel_mps2` (v = sqrt(a / kappa)), and no
//!    faster than the drone can stop in before its first blocked point braking as hard
//!    (v = sqrt(2 a d)).
//!    They start from the previous frame's path [`COMMIT_M`] ahead of the drone (along its
//!    tangent there, so the reference does not jump from frame to frame) while the drone is
//!    within [`REPLAN_M`] of it, else from the drone along its velocity.
//! 3. **Choice.** The cheapest of those that end facing forward along the line: its own step
//!    costs (the A*'s, with the switching cost off the previous frame's path), the cost to go
//!    from its end, `slow_weight` x the share of the mission speed it gives up and
//!    `turn_weight` per rad it turns (both arcs, and from its end onto the way on). The path
//!    is the arc and then the way down the cost to go to the finish; the reference runs along
//!    it at the arc's speed.

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use super::{
    LineFrame, OccupancyMap, OrdF64, PlannerConfig, cell_view, cost_per_m, near_path,
    nearest_arc_length, point_at,
};

/// Turns per arc, evenly from -[`MAX_TURN_RAD`] to +[`MAX_TURN_RAD`].
pub const TURNS: usize = 9;
/// The largest turn of one arc, rad (75 deg: two arcs turn the drone at most 150 deg, never
/// round a loop).
pub const MAX_TURN_RAD: f64 = 75.0 * std::f64::consts::PI / 180.0;
/// The first arc's length, m.
pub const FIRST_M: f64 = 0.75;
/// The second arc's, m.
pub const SECOND_M: f64 = 1.75;
/// Below this the drone's velocity gives no heading and the camera's is used, m/s; no arc is
/// flown slower.
pub const MIN_HEADING_SPEED_MPS: f64 = 0.3;
/// The new arcs start this far along the previous path beyond the drone's nearest point, m.
pub const COMMIT_M: f64 = 0.3;
/// ... while the drone is within this of that path, m.
pub const REPLAN_M: f64 = 0.3;
/// The way on from an arc's end is taken toward the point this many cells down the cost to go.
pub const JOIN_CELLS: usize = 5;
/// Samples along an arc, m (half the default cell).
const STEP_M: f64 = 0.05;

/// The cheapest way from each cell of `map` to the finish (`finish_m` along `line`), over the
/// cells within the corridor and no more than 2 m behind `start` (infinite elsewhere).
pub(super) fn cost_to_go(
    cfg: &PlannerConfig,
    map: &OccupancyMap,
    line: &LineFrame,
    distances: &[f32],
    start: [f64; 2],
    finish_m: f64,
) -> Vec<f64> {
    let side = map.side;
    let behind_m = line.coordinates(start).0 - 2.0;
    let inside = |xy: [f64; 2]| {
        let (along, across) = line.coordinates(xy);
        across.abs() <= cfg.corridor_half_m && along >= behind_m
    };
    let mut g = vec![f64::INFINITY; side * side];
    let mut open = BinaryHeap::new();
    for (k, cost) in g.iter_mut().enumerate() {
        let xy = map.centre(k);
        if inside(xy) && line.coordinates(xy).0 >= finish_m - map.cell_m / 2.0 {
            *cost = 0.0;
            open.push(Reverse((OrdF64(0.0), k)));
        }
    }
    while let Some(Reverse((OrdF64(here_g), k))) = open.pop() {
        if here_g > g[k] {
            continue; // A stale entry.
        }
        let into_here = cost_per_m(cfg, cell_view(map, line, distances, start, k, true));
        for (n, step) in map.neighbours(k) {
            if !inside(map.centre(n)) {
                continue;
            }
            let via = here_g + step * into_here;
            if via < g[n] {
                g[n] = via;
                open.push(Reverse((OrdF64(via), n)));
            }
        }
    }
    g
}

/// The points of a two-arc path from `start` along `heading` (rad): `lengths` m at
/// `curvatures` 1/m, sampled every [`STEP_M`].
pub fn two_arcs(
    start: [f64; 2],
    heading: f64,
    lengths: [f64; 2],
    curvatures: [f64; 2],
) -> Vec<[f64; 2]> {
    let mut points = vec![start];
    let (mut p, mut theta) = (start, heading);
    for (length, kappa) in lengths.into_iter().zip(curvatures) {
        let n = (length / STEP_M).ceil().max(1.0) as usize;
        let ds = length / n as f64;
        for _ in 0..n {
            // Exact on the arc: the chord at the mean heading of the step.
            let mid = theta + 0.5 * kappa * ds;
            let chord = if kappa.abs() * ds > 1e-9 {
                2.0 * (0.5 * kappa * ds).sin() / kappa
            } else {
                ds
            };
            p = [p[0] + chord * mid.cos(), p[1] + chord * mid.sin()];
            theta += kappa * ds;
            points.push(p);
        }
    }
    points
}

/// Where the arcs start on the `previous` arc for a drone at `o`: the point [`COMMIT_M`]
/// beyond the drone's nearest one, its heading (rad), and the path from `o` to it; None
/// without an arc, past its end, with the drone more than [`REPLAN_M`] off it or where it
/// faces back along the line's direction `along`.
pub(super) fn committed_start(
    previous: &[[f64; 2]],
    o: [f64; 2],
    along: [f64; 2],
) -> Option<([f64; 2], f64, Vec<[f64; 2]>)> {
    if previous.len() < 2 {
        return None;
    }
    let s0 = nearest_arc_length(previous, o);
    let (q, _) = point_at(previous, s0);
    if (q[0] - o[0]).hypot(q[1] - o[1]) > REPLAN_M {
        return None;
    }
    let (xy, tangent) = point_at(previous, s0 + COMMIT_M);
    let u = tangent.filter(|u| u[0] * along[0] + u[1] * along[1] > 0.0)?;
    let mut lead_in = vec![o];
    let mut walked = 0.0;
    for w in previous.windows(2) {
        walked += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        if walked > s0 && walked < s0 + COMMIT_M {
            lead_in.push(w[1]);
        }
    }
    lead_in.push(xy);
    Some((xy, u[1].atan2(u[0]), lead_in))
}

/// The speed at which `kappa` (1/m) takes `lateral_accel_mps2`, at most `mission_speed_mps`
/// and at least [`MIN_HEADING_SPEED_MPS`], m/s.
fn arc_speed(cfg: &PlannerConfig, kappa: f64, mission_speed_mps: f64) -> f64 {
    let v = (cfg.lateral_accel_mps2 / kappa.abs().max(1e-9)).sqrt();
    v.min(mission_speed_mps).max(MIN_HEADING_SPEED_MPS)
}

/// The length of `points` before the first within `clearance_m` of an occupied cell, m (all
/// of it when none is).
fn free_length(
    map: &OccupancyMap,
    distances: &[f32],
    points: &[[f64; 2]],
    clearance_m: f64,
) -> f64 {
    let mut walked = 0.0;
    for w in points.windows(2) {
        let blocked = map
            .index(w[1])
            .is_none_or(|k| f64::from(distances[k]) < clearance_m);
        if blocked {
            return walked;
        }
        walked += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
    }
    f64::INFINITY
}

/// The speed from which the drone stops within `free_m` braking at `lateral_accel_mps2`
/// (v = sqrt(2 a d)), m/s.
fn stopping_speed(cfg: &PlannerConfig, free_m: f64) -> f64 {
    (2.0 * cfg.lateral_accel_mps2 * free_m).sqrt()
}

/// The state of the drone the arcs start from.
#[derive(Debug, Clone, Copy)]
pub(super) struct ArcStart {
    /// Where the arcs start (world x, y).
    pub xy: [f64; 2],
    /// Their initial heading about world z from world x, rad.
    pub heading: f64,
    /// The fastest they are flown, m/s.
    pub mission_speed_mps: f64,
}

/// A chosen arc path.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct ArcPlan {
    /// The arc, then the way down the cost to go.
    pub path: Vec<[f64; 2]>,
    /// How many of `path`'s points are the arc's.
    pub arc_points: usize,
    /// Its speed as a fraction of the mission's.
    pub scale: f64,
}

/// The cheapest arc path; None when no arc ends where the finish can be reached.
pub(super) fn choose(
    cfg: &PlannerConfig,
    map: &OccupancyMap,
    line: &LineFrame,
    distances: &[f32],
    (start, previous): (ArcStart, &[[f64; 2]]),
    to_go: &[f64],
) -> Option<ArcPlan> {
    let kept = near_path(map, previous);
    let mission = start.mission_speed_mps.max(MIN_HEADING_SPEED_MPS);
    let turn = |c: usize| MAX_TURN_RAD * (2.0 * c as f64 / (TURNS - 1) as f64 - 1.0);
    let mut best: Option<(f64, Vec<[f64; 2]>, f64)> = None;
    for a in 0..TURNS {
        for b in 0..TURNS {
            let (turns, end_heading) = ([turn(a), turn(b)], start.heading + turn(a) + turn(b));
            if end_heading.cos() * line.along[0] + end_heading.sin() * line.along[1] <= 0.0 {
                continue; // Ends facing back along the line.
            }
            let kappa = [turns[0] / FIRST_M, turns[1] / SECOND_M];
            let points = two_arcs(start.xy, start.heading, [FIRST_M, SECOND_M], kappa);
            let v = arc_speed(cfg, kappa[0].abs().max(kappa[1].abs()), mission)
                .min(stopping_speed(
                    cfg,
                    free_length(map, distances, &points, cfg.clearance_m),
                ))
                .max(MIN_HEADING_SPEED_MPS);
            let view = (&points[..], start.xy);
            let Some(cost) = arc_cost(cfg, map, line, distances, view, &kept, to_go) else {
                continue;
            };
            let bend =
                turns[0].abs() + turns[1].abs() + join_angle(map, to_go, &points, end_heading);
            let total = cost + cfg.slow_weight * (1.0 - v / mission) + cfg.turn_weight * bend;
            if best.as_ref().is_none_or(|(c, _, _)| total < *c) {
                best = Some((total, points, v / mission));
            }
        }
    }
    let (_, mut path, scale) = best?;
    let (end, arc_points) = (*path.last()?, path.len());
    path.extend(descend(map, to_go, end).into_iter().skip(1));
    Some(ArcPlan {
        path,
        arc_points,
        scale,
    })
}

/// The angle between an arc's end heading (rad) and the way on down the cost to go from its
/// end (the direction to the point [`JOIN_CELLS`] cells down it), rad; 0 at the finish.
fn join_angle(map: &OccupancyMap, to_go: &[f64], points: &[[f64; 2]], end_heading: f64) -> f64 {
    let Some(&end) = points.last() else {
        return 0.0;
    };
    let way = descend(map, to_go, end);
    let Some(&ahead) = way.get(JOIN_CELLS.min(way.len().saturating_sub(1))) else {
        return 0.0;
    };
    let d = [ahead[0] - end[0], ahead[1] - end[1]];
    if d[0].hypot(d[1]) < 1e-9 {
        return 0.0;
    }
    let diff = d[1].atan2(d[0]) - end_heading;
    diff.sin().atan2(diff.cos()).abs()
}

/// The way down the cost to go from `xy` to the finish: cell centres, each the cheapest
/// neighbour of the last, until none is cheaper (at most one window's worth of cells).
fn descend(map: &OccupancyMap, to_go: &[f64], xy: [f64; 2]) -> Vec<[f64; 2]> {
    let Some(mut k) = map.index(xy) else {
        return Vec::new();
    };
    let mut way = vec![map.centre(k)];
    for _ in 0..2 * map.side {
        let next = map
            .neighbours(k)
            .map(|(n, _)| n)
            .min_by(|&x, &y| to_go[x].total_cmp(&to_go[y]));
        match next {
            Some(n) if to_go[n] < to_go[k] => {
                k = n;
                way.push(map.centre(k));
            }
            _ => break,
        }
    }
    way
}

/// The arc's step costs plus the cost to go from its end; None when it leaves the window or
/// ends where the finish cannot be reached.
fn arc_cost(
    cfg: &PlannerConfig,
    map: &OccupancyMap,
    line: &LineFrame,
    distances: &[f32],
    (points, start): (&[[f64; 2]], [f64; 2]),
    kept: &Option<Vec<bool>>,
    to_go: &[f64],
) -> Option<f64> {
    let mut cost = 0.0;
    for w in points.windows(2) {
        let k = map.index(w[1])?;
        let ds = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let is_kept = kept.as_ref().is_none_or(|near| near[k]);
        cost += ds * cost_per_m(cfg, cell_view(map, line, distances, start, k, is_kept));
    }
    let end = map.index(*points.last()?)?;
    to_go[end].is_finite().then_some(cost + to_go[end])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_arcs_keep_their_length_and_bend_by_curvature_times_length() {
        // A quarter circle of radius 1 (kappa 1 over pi/2 m) from the origin heading +x ends
        // at (1, 1); a straight second arc of 1 m then runs on along +y to (1, 2).
        let quarter = std::f64::consts::FRAC_PI_2;
        let points = two_arcs([0.0, 0.0], 0.0, [quarter, 1.0], [1.0, 0.0]);
        let length: f64 = points
            .windows(2)
            .map(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]))
            .sum();
        assert!((length - (quarter + 1.0)).abs() < 1e-3, "{length}");
        let end = points[points.len() - 1];
        assert!(
            (end[0] - 1.0).abs() < 1e-9 && (end[1] - 2.0).abs() < 1e-9,
            "{end:?}"
        );
        let joint = points[(quarter / STEP_M).ceil() as usize];
        assert!(
            (joint[0] - 1.0).abs() < 1e-9 && (joint[1] - 1.0).abs() < 1e-9,
            "{joint:?}"
        );
    }

    #[test]
    fn the_next_arcs_start_on_the_previous_path_ahead_of_a_drone_near_it() {
        // The line's direction: 45 deg between the corner's legs (+x, then +y).
        const X: [f64; 2] = [std::f64::consts::FRAC_1_SQRT_2; 2];
        let previous = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        let (xy, heading, lead_in) = committed_start(&previous, [0.8, 0.1], X).unwrap();
        // Nearest at 0.8 m along; 0.3 m on is round the corner, 0.1 m up the second leg.
        assert!(
            (xy[0] - 1.0).abs() < 1e-12 && (xy[1] - 0.1).abs() < 1e-12,
            "{xy:?}"
        );
        assert!((heading - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        assert_eq!(lead_in, vec![[0.8, 0.1], [1.0, 0.0], xy]);
        assert!(
            committed_start(&previous, [0.5, 0.5], X).is_none(),
            "0.5 m off: replan"
        );
        assert!(
            committed_start(&previous, [1.0, 0.9], X).is_none(),
            "past its end"
        );
        assert!(committed_start(&[], [0.0, 0.0], X).is_none());
        // Where the arc runs back along the line: from the drone instead.
        let back = [[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]];
        assert!(committed_start(&back, [0.9, 0.0], X).is_none());
    }

    #[test]
    fn an_arc_is_flown_no_faster_than_the_drone_stops_before_its_first_blocked_point() {
        let cfg = PlannerConfig::default();
        let mut map = OccupancyMap::new(cfg.cell_m, 80, [0.0, 0.0]);
        map.integrate(
            &[([2.0, -1.0], [2.0, 1.0])],
            [0.0, 0.0],
            (0.0, 0.7),
            (10.0, 0.4),
        );
        let distances = map.distances();
        let straight = two_arcs([0.0, 0.0], 0.0, [1.0, 2.0], [0.0, 0.0]);
        let free = free_length(&map, &distances, &straight, cfg.clearance_m);
        // The wall's cells start at x = 2 (to a cell): blocked from 0.35 m before it.
        assert!((free - (2.0 - cfg.clearance_m)).abs() <= 0.1, "{free}");
        // v^2 = 2 a d: 5 m/s^2 over 1.6 m is 4 m/s.
        assert!((stopping_speed(&cfg, 1.6) - 4.0).abs() < 1e-12);
        let away = two_arcs([0.0, 0.0], std::f64::consts::PI, [1.0, 2.0], [0.0, 0.0]);
        assert_eq!(
            free_length(&map, &distances, &away, cfg.clearance_m),
            f64::INFINITY
        );
    }

    #[test]
    fn an_arc_is_flown_at_the_speed_its_curvature_allows() {
        let cfg = PlannerConfig::default();
        // a = v^2 kappa: 5 m/s^2 on a 2.5 /m bend at sqrt(2) m/s.
        assert!((arc_speed(&cfg, 2.5, 2.0) - 2f64.sqrt()).abs() < 1e-12);
        assert_eq!(arc_speed(&cfg, 0.0, 2.0), 2.0, "straight: the mission's");
        assert_eq!(arc_speed(&cfg, 1e3, 2.0), MIN_HEADING_SPEED_MPS);
    }
}
