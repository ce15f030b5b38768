//! The gap planner (not in the thesis; off by default): a line mission's reference follows a
//! path planned through a top-down occupancy map of what the frames have shown, instead of the
//! straight line, so the drone could thread a sequence of gaps rather than swerve round one
//! obstacle at a time. On the tuning worlds it flew fewer than the line reference at every
//! density (docs/tuning-notes.md, "The gap planner"): kept as the map and search a state-space
//! planner can build on.
//!
//! Every frame ([`Planner::on_frame`]):
//! 1. **Map.** The patches that overlap the drone's corridor height are horizontal segments,
//!    occupied with `depth_m` behind them; rays across the camera's horizontal view mark the
//!    cells up to the nearest segment free (log-odds, so a wide far patch that a nearer frame
//!    sees past is cleared). Cells that left the view keep what was last seen: a box beside the
//!    drone stays.
//! 2. **Plan.** A* on the map from the drone to the line `horizon_m` ahead of it, at most
//!    `corridor_half_m` off the line: a step costs its length times 1, plus `proximity_weight`
//!    rising quadratically from `soft_m` to `clearance_m` off the nearest occupied cell, plus
//!    `lateral_weight` per metre off the line, `unknown_weight` in cells no frame has seen and
//!    `switch_weight` more than [`KEEP_M`] off the previous frame's path; cells within
//!    `clearance_m` of an occupied one cost [`BLOCKED`] times more within `hard_m` of the drone
//!    and [`FAR_BLOCKED`] beyond (passable, so a drone already too near an obstacle still gets a
//!    way out, and a far wide patch does not wall off the gap behind it).
//! 3. **Reference.** The path, shortened where a straight segment keeps the clearance, is
//!    followed from the drone's nearest point on it at the mission speed from `lead` s of
//!    travel ahead ([`Planner::reference`]).

pub mod arcs;

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use serde::{Deserialize, Serialize};

use crate::collision::CollisionModel;
use crate::collision::smooth::WorldPatch;
use crate::runtime::escape::{camera_axes, line_axes};
use crate::runtime::protocol::MissionMsg;
use crate::runtime::{RangeCheck, first_out_of_range, within};

/// Settings of the gap planner (`planner` in the controller config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlannerConfig {
    /// How far ahead along the line the path goes, m; 0 = off (the line reference).
    pub horizon_m: f64,
    /// The map's cell side, m.
    pub cell_m: f64,
    /// The map's side, m: a square window that follows the drone.
    pub window_m: f64,
    /// Cells nearer than this to an occupied cell are blocked, m (the drone's half width and
    /// a margin).
    pub clearance_m: f64,
    /// Within this of an occupied cell a step costs more, m.
    pub soft_m: f64,
    /// The extra cost per metre of path at `clearance_m`, falling quadratically to 0 at
    /// `soft_m`.
    pub proximity_weight: f64,
    /// The extra cost per metre of path per metre off the line.
    pub lateral_weight: f64,
    /// The extra cost per metre of path through cells no frame has seen.
    pub unknown_weight: f64,
    /// Blocked cells cost [`BLOCKED`] times more within this of the drone and
    /// [`FAR_BLOCKED`] times more beyond, m: a far cell's patch is wide (0.29 m per metre of
    /// depth in the 4 x 7 grid) and hides the gaps a nearer frame will show.
    pub hard_m: f64,
    /// The path stays within this of the line, m (the mission's corridor).
    pub corridor_half_m: f64,
    /// What a frame shows occupied reaches this far behind the face it sees, m (poles and
    /// boxes have a body behind their face; a later frame that sees there clears it).
    pub depth_m: f64,
    /// The extra cost per metre of path more than [`KEEP_M`] off the previous frame's path, so
    /// the plan does not flip between two gaps of nearly the same cost from frame to frame.
    pub switch_weight: f64,
    /// Plan in the drone's state space ([`arcs`]): the path is the cheapest of a fan of
    /// two-arc paths of bounded curvature from the drone's position and velocity, scored by
    /// their own cost plus the map's cost to go from their end; off = the A* cell path.
    pub arcs: bool,
    /// The arcs' acceleration bound, m/s^2: an arc bending by kappa is flown at most at
    /// sqrt(this / kappa), and no faster than it can brake at this before its first blocked
    /// point.
    pub lateral_accel_mps2: f64,
    /// The extra cost of an arc per share of the mission speed its bends give up (1 for a
    /// standstill).
    pub slow_weight: f64,
    /// The extra cost of an arc per rad it turns (see [`arcs`]).
    pub turn_weight: f64,
}

/// Cells within this of the previous path cost no `switch_weight`, m.
pub const KEEP_M: f64 = 0.25;

/// The horizon `fly --planner` turns the planner on with, m.
pub const PLANNER_HORIZON_M: f64 = 6.0;

/// A step into a blocked cell costs this many times its length.
pub const BLOCKED: f64 = 100.0;
/// ... and this many times beyond `hard_m` of the drone.
pub const FAR_BLOCKED: f64 = 4.0;

impl Default for PlannerConfig {
    /// Off (`horizon_m` 0); the other values are [`PlannerConfig::on`]'s.
    fn default() -> Self {
        Self {
            horizon_m: 0.0,
            cell_m: 0.1,
            window_m: 16.0,
            clearance_m: 0.35,
            soft_m: 0.8,
            proximity_weight: 3.0,
            lateral_weight: 0.3,
            unknown_weight: 0.5,
            switch_weight: 5.0,
            depth_m: 0.4,
            corridor_half_m: 2.5,
            hard_m: 2.5,
            arcs: false,
            lateral_accel_mps2: 5.0,
            slow_weight: 2.0,
            turn_weight: 1.0,
        }
    }
}

impl PlannerConfig {
    /// On, with the horizon [`PLANNER_HORIZON_M`].
    pub fn on() -> Self {
        Self {
            horizon_m: PLANNER_HORIZON_M,
            ..Self::default()
        }
    }

    /// Whether the planner is on.
    pub fn is_on(&self) -> bool {
        self.horizon_m > 0.0
    }

    /// Whether the planner is off (configs leave it out then).
    pub fn is_off(&self) -> bool {
        !self.is_on()
    }

    /// The map's cells per side.
    fn side(&self) -> usize {
        (self.window_m / self.cell_m).round() as usize
    }

    /// Each setting in range: `Err((field, value, expected))` for the first that is not. The
    /// window holds at most 400 x 400 cells (the map's size is bounded by its settings).
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        let map = self.map_checks();
        let costs = self.cost_checks();
        let arcs = self.arc_checks();
        first_out_of_range(map.into_iter().chain(costs).chain(arcs))
    }

    /// The map's and the horizon's settings.
    fn map_checks(&self) -> [RangeCheck; 3] {
        [
            (
                "cell_m",
                self.cell_m,
                within(self.cell_m, 0.02, 1.0),
                "0.02..=1 m",
            ),
            (
                "window_m",
                self.window_m,
                within(self.window_m, 4.0, 100.0) && self.window_m / self.cell_m <= 400.0,
                "4..=100 m and at most 400 cells of cell_m",
            ),
            (
                "horizon_m",
                self.horizon_m,
                within(self.horizon_m, 0.0, self.window_m / 2.0 - 1.0),
                "0..=window_m / 2 - 1 m (0 = off)",
            ),
        ]
    }

    /// The path costs' settings.
    fn cost_checks(&self) -> [RangeCheck; 9] {
        [
            (
                "clearance_m",
                self.clearance_m,
                within(self.clearance_m, 0.0, 5.0),
                "0..=5 m",
            ),
            (
                "soft_m",
                self.soft_m,
                within(self.soft_m, self.clearance_m, 10.0),
                "clearance_m..=10 m",
            ),
            (
                "proximity_weight",
                self.proximity_weight,
                within(self.proximity_weight, 0.0, 1e3),
                "0..=1000",
            ),
            (
                "lateral_weight",
                self.lateral_weight,
                within(self.lateral_weight, 0.0, 1e3),
                "0..=1000 per m",
            ),
            (
                "unknown_weight",
                self.unknown_weight,
                within(self.unknown_weight, 0.0, 1e3),
                "0..=1000",
            ),
            (
                "depth_m",
                self.depth_m,
                within(self.depth_m, 0.0, 5.0),
                "0..=5 m",
            ),
            (
                "hard_m",
                self.hard_m,
                within(self.hard_m, 0.0, 100.0),
                "0..=100 m",
            ),
            (
                "corridor_half_m",
                self.corridor_half_m,
                within(self.corridor_half_m, 0.1, 50.0),
                "0.1..=50 m",
            ),
            (
                "switch_weight",
                self.switch_weight,
                within(self.switch_weight, 0.0, 1e3),
                "0..=1000",
            ),
        ]
    }

    /// The arcs' settings.
    fn arc_checks(&self) -> [RangeCheck; 3] {
        [
            (
                "lateral_accel_mps2",
                self.lateral_accel_mps2,
                within(self.lateral_accel_mps2, 0.5, 30.0),
                "0.5..=30 m/s^2",
            ),
            (
                "slow_weight",
                self.slow_weight,
                within(self.slow_weight, 0.0, 1e3),
                "0..=1000",
            ),
            (
                "turn_weight",
                self.turn_weight,
                within(self.turn_weight, 0.0, 1e3),
                "0..=1000 per rad",
            ),
        ]
    }
}

/// Log-odds added by a frame that shows a cell occupied, and taken by one that sees past it.
const HIT: f32 = 1.0;
const MISS: f32 = 0.35;
const LOG_ODDS_RANGE: (f32, f32) = (-2.0, 3.0);
/// A cell above this log-odds is occupied.
const OCCUPIED: f32 = 0.5;
/// Between rays across the camera's view, rad (0.5 deg: 9 cm apart at 10 m).
const RAY_STEP_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;
/// The map recentres on the drone once it is this far from the window's centre, m.
const RECENTRE_M: f64 = 1.0;

/// A square top-down occupancy map in the world, following the drone.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyMap {
    cell_m: f64,
    side: usize,
    /// World (x, y) of cell (0, 0)'s corner.
    origin: [f64; 2],
    log_odds: Vec<f32>,
    seen: Vec<bool>,
    /// The frame that last marked each cell occupied / free (one update per frame).
    hit_frame: Vec<u32>,
    free_frame: Vec<u32>,
    frame: u32,
}

impl OccupancyMap {
    /// An unseen map of `side` x `side` cells of `cell_m` centred on `centre`.
    pub fn new(cell_m: f64, side: usize, centre: [f64; 2]) -> Self {
        let n = side * side;
        Self {
            cell_m,
            side,
            origin: Self::origin_for(cell_m, side, centre),
            log_odds: vec![0.0; n],
            seen: vec![false; n],
            hit_frame: vec![0; n],
            free_frame: vec![0; n],
            frame: 0,
        }
    }

    /// The corner of a window centred on `centre`, on the world's cell lattice.
    fn origin_for(cell_m: f64, side: usize, centre: [f64; 2]) -> [f64; 2] {
        let half = side as f64 * cell_m / 2.0;
        centre.map(|c| ((c - half) / cell_m).round() * cell_m)
    }

    /// The cell (column along world x, row along world y) holding `xy`, if inside.
    pub fn cell_of(&self, xy: [f64; 2]) -> Option<(usize, usize)> {
        let i = ((xy[0] - self.origin[0]) / self.cell_m).floor();
        let j = ((xy[1] - self.origin[1]) / self.cell_m).floor();
        let side = self.side as f64;
        (i >= 0.0 && j >= 0.0 && i < side && j < side).then_some((i as usize, j as usize))
    }

    fn index(&self, xy: [f64; 2]) -> Option<usize> {
        self.cell_of(xy).map(|(i, j)| j * self.side + i)
    }

    /// The world (x, y) of a cell's centre.
    fn centre(&self, index: usize) -> [f64; 2] {
        let (i, j) = (index % self.side, index / self.side);
        [
            self.origin[0] + (i as f64 + 0.5) * self.cell_m,
            self.origin[1] + (j as f64 + 0.5) * self.cell_m,
        ]
    }

    /// The 8-connected neighbours of cell `k` inside the window, with the step to each, m.
    fn neighbours(&self, k: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        let side = self.side as i64;
        let (i, j) = ((k as i64) % side, (k as i64) / side);
        NEIGHBOURS.iter().filter_map(move |&(di, dj)| {
            let (ni, nj) = (i + di, j + dj);
            let inside = ni >= 0 && nj >= 0 && ni < side && nj < side;
            let diagonal = if di != 0 && dj != 0 {
                std::f64::consts::SQRT_2
            } else {
                1.0
            };
            inside.then(|| ((nj * side + ni) as usize, self.cell_m * diagonal))
        })
    }

    /// Whether the cell holding `xy` is occupied (false outside the window).
    pub fn is_occupied(&self, xy: [f64; 2]) -> bool {
        self.index(xy).is_some_and(|k| self.log_odds[k] > OCCUPIED)
    }

    /// Whether some frame has shown the cell holding `xy` (false outside the window).
    pub fn is_seen(&self, xy: [f64; 2]) -> bool {
        self.index(xy).is_some_and(|k| self.seen[k])
    }

    /// Moves the window to centre on `p` once `p` is [`RECENTRE_M`] off its centre, keeping
    /// the cells both windows hold.
    pub fn follow(&mut self, p: [f64; 2]) {
        let half = self.side as f64 * self.cell_m / 2.0;
        let off = [p[0] - self.origin[0] - half, p[1] - self.origin[1] - half];
        if off[0].abs() < RECENTRE_M && off[1].abs() < RECENTRE_M {
            return;
        }
        let mut moved = Self::new(self.cell_m, self.side, p);
        moved.frame = self.frame;
        let shift =
            [0, 1].map(|a| ((moved.origin[a] - self.origin[a]) / self.cell_m).round() as i64);
        let side = self.side as i64;
        for j in 0..side {
            for i in 0..side {
                let (si, sj) = (i + shift[0], j + shift[1]);
                if si < 0 || sj < 0 || si >= side || sj >= side {
                    continue;
                }
                let (to, from) = ((j * side + i) as usize, (sj * side + si) as usize);
                moved.log_odds[to] = self.log_odds[from];
                moved.seen[to] = self.seen[from];
            }
        }
        *self = moved;
    }

    /// One frame: `segments` (the obstacles at the corridor's height, horizontal end points)
    /// occupied, and `depth_m` behind them along the rays from `origin` across the view
    /// (`heading` +- `half_fov` rad), which mark the cells up to the nearest segment (or
    /// `range_m`) free.
    pub fn integrate(
        &mut self,
        segments: &[([f64; 2], [f64; 2])],
        origin: [f64; 2],
        (heading, half_fov): (f64, f64),
        (range_m, depth_m): (f64, f64),
    ) {
        self.frame = self.frame.wrapping_add(1).max(1);
        let step = self.cell_m / 2.0;
        for &(a, b) in segments {
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            let n = (len / step).ceil().max(1.0) as usize;
            for k in 0..=n {
                let s = k as f64 / n as f64;
                self.mark_hit([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])]);
            }
        }
        let rays = (2.0 * half_fov / RAY_STEP_RAD).ceil().max(1.0) as usize;
        for r in 0..=rays {
            let h = heading - half_fov + 2.0 * half_fov * r as f64 / rays as f64;
            let u = [h.cos(), h.sin()];
            let hit = segments
                .iter()
                .filter_map(|&(a, b)| ray_hits_segment(origin, u, a, b))
                .fold(range_m, f64::min);
            if hit < range_m {
                for k in 0..=(depth_m / step).floor() as usize {
                    let d = hit + k as f64 * step;
                    self.mark_hit([origin[0] + d * u[0], origin[1] + d * u[1]]);
                }
            }
            let n = ((hit - self.cell_m) / step).floor();
            for k in 0..n.max(0.0) as usize {
                let d = k as f64 * step;
                self.mark_free([origin[0] + d * u[0], origin[1] + d * u[1]]);
            }
        }
    }

    fn mark_hit(&mut self, xy: [f64; 2]) {
        if let Some(k) = self.index(xy)
            && self.hit_frame[k] != self.frame
        {
            self.hit_frame[k] = self.frame;
            self.seen[k] = true;
            self.log_odds[k] = (self.log_odds[k] + HIT).min(LOG_ODDS_RANGE.1);
        }
    }

    fn mark_free(&mut self, xy: [f64; 2]) {
        if let Some(k) = self.index(xy)
            && self.hit_frame[k] != self.frame
            && self.free_frame[k] != self.frame
        {
            self.free_frame[k] = self.frame;
            self.seen[k] = true;
            self.log_odds[k] = (self.log_odds[k] - MISS).max(LOG_ODDS_RANGE.0);
        }
    }

    /// Each cell's distance to the nearest occupied cell, m (two-pass chamfer with steps 1 and
    /// sqrt 2; infinite in a map with none).
    pub fn distances(&self) -> Vec<f32> {
        let side = self.side;
        let mut d: Vec<f32> = self
            .log_odds
            .iter()
            .map(|&l| if l > OCCUPIED { 0.0 } else { f32::INFINITY })
            .collect();
        let (c, diag) = (
            self.cell_m as f32,
            self.cell_m as f32 * std::f32::consts::SQRT_2,
        );
        let forward = [(-1, -1, diag), (0, -1, c), (1, -1, diag), (-1, 0, c)];
        let backward = [(1, 1, diag), (0, 1, c), (-1, 1, diag), (1, 0, c)];
        let relax = |d: &mut Vec<f32>, i: usize, j: usize, (di, dj, w): (i64, i64, f32)| {
            let (ni, nj) = (i as i64 + di, j as i64 + dj);
            if ni >= 0 && nj >= 0 && (ni as usize) < side && (nj as usize) < side {
                let via = d[nj as usize * side + ni as usize] + w;
                let k = j * side + i;
                if via < d[k] {
                    d[k] = via;
                }
            }
        };
        for j in 0..side {
            for i in 0..side {
                forward.iter().for_each(|&n| relax(&mut d, i, j, n));
            }
        }
        for j in (0..side).rev() {
            for i in (0..side).rev() {
                backward.iter().for_each(|&n| relax(&mut d, i, j, n));
            }
        }
        d
    }
}

/// The distance along the ray `origin + t u` (t > 0) to the segment a-b, if it crosses it.
fn ray_hits_segment(origin: [f64; 2], u: [f64; 2], a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let e = [b[0] - a[0], b[1] - a[1]];
    let denom = u[0] * e[1] - u[1] * e[0];
    if denom.abs() < 1e-12 {
        return None;
    }
    let w = [a[0] - origin[0], a[1] - origin[1]];
    let t = (w[0] * e[1] - w[1] * e[0]) / denom;
    let s = (w[0] * u[1] - w[1] * u[0]) / denom;
    (t > 0.0 && (0.0..=1.0).contains(&s)).then_some(t)
}

/// The line of a mission in the plane: its start, direction and left normal.
#[derive(Debug, Clone, Copy)]
struct LineFrame {
    start: [f64; 2],
    along: [f64; 2],
    left: [f64; 2],
    length_m: f64,
}

impl LineFrame {
    fn of(mission: &MissionMsg) -> Option<Self> {
        let (along, left) = line_axes(mission)?;
        let length_m =
            (mission.goal[0] - mission.start[0]).hypot(mission.goal[1] - mission.start[1]);
        Some(Self {
            start: [mission.start[0], mission.start[1]],
            along,
            left,
            length_m,
        })
    }

    /// (along, across) of `xy`.
    fn coordinates(&self, xy: [f64; 2]) -> (f64, f64) {
        let d = [xy[0] - self.start[0], xy[1] - self.start[1]];
        (
            d[0] * self.along[0] + d[1] * self.along[1],
            d[0] * self.left[0] + d[1] * self.left[1],
        )
    }
}

/// What the search knows of a cell besides its place.
#[derive(Debug, Clone, Copy)]
struct CellView {
    /// To the nearest occupied cell, m.
    distance_m: f64,
    /// Off the line, m.
    across_m: f64,
    seen: bool,
    /// Within [`KEEP_M`] of the previous path (true without one).
    kept: bool,
    /// From the drone, m.
    range_m: f64,
}

/// What the cost of a step into cell `k` depends on, for a drone at `start`.
fn cell_view(
    map: &OccupancyMap,
    line: &LineFrame,
    distances: &[f32],
    start: [f64; 2],
    k: usize,
    kept: bool,
) -> CellView {
    let xy = map.centre(k);
    CellView {
        distance_m: f64::from(distances[k]),
        across_m: line.coordinates(xy).1,
        seen: map.seen[k],
        kept,
        range_m: (xy[0] - start[0]).hypot(xy[1] - start[1]),
    }
}

/// The step cost per metre into a cell (see the module docs).
fn cost_per_m(cfg: &PlannerConfig, cell: CellView) -> f64 {
    let CellView {
        distance_m,
        across_m,
        seen,
        kept,
        range_m,
    } = cell;
    let mut cost = 1.0 + cfg.lateral_weight * across_m.abs();
    if !seen {
        cost += cfg.unknown_weight;
    }
    if !kept {
        cost += cfg.switch_weight;
    }
    if distance_m < cfg.soft_m {
        let span = (cfg.soft_m - cfg.clearance_m).max(1e-9);
        let x = ((cfg.soft_m - distance_m) / span).min(1.0);
        cost += cfg.proximity_weight * x * x;
    }
    if distance_m < cfg.clearance_m {
        cost *= if range_m <= cfg.hard_m {
            BLOCKED
        } else {
            FAR_BLOCKED
        };
    }
    cost
}

/// A* on `map` from `start` to any cell at least `finish_m` along `line`: the cells' centres
/// from the start's to the finish's, None when no cell of the window reaches the finish.
fn search(
    cfg: &PlannerConfig,
    map: &OccupancyMap,
    line: &LineFrame,
    distances: &[f32],
    (start, previous): ([f64; 2], &[[f64; 2]]),
    finish_m: f64,
) -> Option<Vec<[f64; 2]>> {
    let start_k = map.index(start)?;
    let kept = near_path(map, previous);
    let side = map.side;
    let mut g = vec![f64::INFINITY; side * side];
    let mut came_from = vec![u32::MAX; side * side];
    let mut open = BinaryHeap::new();
    let remaining = |xy: [f64; 2]| (finish_m - line.coordinates(xy).0).max(0.0);
    g[start_k] = 0.0;
    open.push(Reverse((OrdF64(remaining(map.centre(start_k))), start_k)));
    while let Some(Reverse((OrdF64(f), k))) = open.pop() {
        let here = map.centre(k);
        if f > g[k] + remaining(here) + 1e-9 {
            continue; // A stale entry.
        }
        if line.coordinates(here).0 >= finish_m - map.cell_m / 2.0 {
            return Some(walk_back(map, &came_from, k));
        }
        for (n, step) in map.neighbours(k) {
            if line.coordinates(map.centre(n)).1.abs() > cfg.corridor_half_m {
                continue;
            }
            let is_kept = kept.as_ref().is_none_or(|k| k[n]);
            let cell = cell_view(map, line, distances, start, n, is_kept);
            let per_m = cost_per_m(cfg, cell);
            let via = g[k] + step * per_m;
            if via < g[n] {
                g[n] = via;
                came_from[n] = k as u32;
                open.push(Reverse((OrdF64(via + remaining(map.centre(n))), n)));
            }
        }
    }
    None
}

const NEIGHBOURS: [(i64, i64); 8] = [
    (1, 0),
    (1, 1),
    (0, 1),
    (-1, 1),
    (-1, 0),
    (-1, -1),
    (0, -1),
    (1, -1),
];

/// Which cells lie within [`KEEP_M`] of `path` (None without a path).
fn near_path(map: &OccupancyMap, path: &[[f64; 2]]) -> Option<Vec<bool>> {
    if path.len() < 2 {
        return None;
    }
    let mut near = vec![false; map.side * map.side];
    let reach = (KEEP_M / map.cell_m).round() as i64;
    let side = map.side as i64;
    for w in path.windows(2) {
        let len = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
        let n = (len / map.cell_m).ceil().max(1.0) as usize;
        for k in 0..=n {
            let s = k as f64 / n as f64;
            let xy = [
                w[0][0] + s * (w[1][0] - w[0][0]),
                w[0][1] + s * (w[1][1] - w[0][1]),
            ];
            let Some((i, j)) = map.cell_of(xy) else {
                continue;
            };
            for dj in -reach..=reach {
                for di in -reach..=reach {
                    let (ni, nj) = (i as i64 + di, j as i64 + dj);
                    if ni >= 0
                        && nj >= 0
                        && ni < side
                        && nj < side
                        && di * di + dj * dj <= reach * reach
                    {
                        near[(nj * side + ni) as usize] = true;
                    }
                }
            }
        }
    }
    Some(near)
}

/// The cells' centres from the search's start to `k`.
fn walk_back(map: &OccupancyMap, came_from: &[u32], mut k: usize) -> Vec<[f64; 2]> {
    let mut path = vec![map.centre(k)];
    while came_from[k] != u32::MAX {
        k = came_from[k] as usize;
        path.push(map.centre(k));
    }
    path.reverse();
    path
}

/// An f64 ordered by `total_cmp` (the heap's key).
#[derive(Debug, Clone, Copy, PartialEq)]
struct OrdF64(f64);

impl Eq for OrdF64 {}

impl PartialOrd for OrdF64 {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for OrdF64 {
    fn cmp(&self, other: &Self) -> std::cmp::Ordering {
        self.0.total_cmp(&other.0)
    }
}

/// `path` with the corners a straight segment can cut: from each kept point, the farthest
/// later point whose segment stays as far from the occupied cells as the path between them
/// (and at least `clearance_m`, where the path is).
fn shorten(
    map: &OccupancyMap,
    distances: &[f32],
    clearance_m: f64,
    path: &[[f64; 2]],
) -> Vec<[f64; 2]> {
    let clearance_at = |xy: [f64; 2]| map.index(xy).map_or(0.0, |k| f64::from(distances[k]));
    let mut kept = Vec::new();
    let mut from = 0;
    while from + 1 < path.len() {
        kept.push(path[from]);
        let mut least = f64::INFINITY;
        let mut to = from + 1;
        for (end, &p) in path.iter().enumerate().skip(from + 1) {
            least = least.min(clearance_at(p));
            let need = least.min(clearance_m);
            if segment_keeps(map, path[from], p, |xy| clearance_at(xy) + 1e-6 >= need) {
                to = end;
            } else {
                break;
            }
        }
        from = to;
    }
    kept.extend(path.last());
    kept
}

/// Whether every point of the segment a-b, sampled at half a cell, satisfies `ok`.
fn segment_keeps(
    map: &OccupancyMap,
    a: [f64; 2],
    b: [f64; 2],
    ok: impl Fn([f64; 2]) -> bool,
) -> bool {
    let len = (b[0] - a[0]).hypot(b[1] - a[1]);
    let n = (len / (map.cell_m / 2.0)).ceil().max(1.0) as usize;
    (0..=n).all(|k| {
        let s = k as f64 / n as f64;
        ok([a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1])])
    })
}

/// The planner of a line mission: its map and the path of the last frame.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Planner {
    map: Option<OccupancyMap>,
    path: Vec<[f64; 2]>,
    /// The chosen arc path's speed as a fraction of the mission's (None: the mission's).
    speed_scale: Option<f64>,
    /// How many of the path's points are the arc's (the rest is the way on; 0 for A*).
    arc_points: usize,
}

impl Planner {
    /// The planned path (world x, y), empty before a plan.
    pub fn path(&self) -> &[[f64; 2]] {
        &self.path
    }

    /// The map, once a frame has arrived.
    pub fn map(&self) -> Option<&OccupancyMap> {
        self.map.as_ref()
    }

    /// Forgets the map and the path (a new mission).
    pub fn reset(&mut self) {
        self.map = None;
        self.path.clear();
        self.speed_scale = None;
        self.arc_points = 0;
    }

    /// Maps the frame's `patches` (fixed in the world, seen by a camera at `camera_in_world`
    /// with attitude `world_from_camera` and horizontal half view `atan(tan_half_fovx)`) and
    /// plans `mission`'s path from the camera (see the module docs; the arcs start along the
    /// drone's horizontal `velocity`).
    #[allow(clippy::too_many_arguments)]
    pub fn on_frame(
        &mut self,
        cfg: &PlannerConfig,
        model: &CollisionModel,
        patches: &[WorldPatch],
        (camera_in_world, world_from_camera): ([f64; 3], [f64; 4]),
        tan_half_fovx: f64,
        velocity: [f64; 3],
        mission: &MissionMsg,
    ) {
        let (Some((heading, patch_x)), Some(line), true) = (
            camera_axes(world_from_camera),
            LineFrame::of(mission),
            cfg.is_on() && camera_in_world.iter().all(|v| v.is_finite()),
        ) else {
            self.path.clear();
            return;
        };
        let o = [camera_in_world[0], camera_in_world[1]];
        let map = self
            .map
            .get_or_insert_with(|| OccupancyMap::new(cfg.cell_m, cfg.side(), o));
        map.follow(o);
        let segments = corridor_segments(model, patches, patch_x, camera_in_world[2]);
        let ranges = (model.max_depth_m, cfg.depth_m);
        map.integrate(&segments, o, (heading, tan_half_fovx.atan()), ranges);
        let finish_m = (line.coordinates(o).0 + cfg.horizon_m).min(line.length_m);
        let distances = map.distances();
        let previous = std::mem::take(&mut self.path);
        self.speed_scale = None;
        if cfg.arcs {
            let frame = (&line, &distances[..], o, finish_m);
            self.plan_arcs(
                cfg,
                frame,
                arc_heading(velocity, heading),
                previous,
                mission,
            );
            return;
        }
        self.path = match search(cfg, map, &line, &distances, (o, &previous), finish_m) {
            Some(cells) => shorten(map, &distances, cfg.clearance_m, &cells),
            None => Vec::new(),
        };
        if let Some(first) = self.path.first_mut() {
            *first = o;
        }
    }

    /// The arcs' plan ([`arcs`]) from the previous one's arc (`previous`, its first
    /// `self.arc_points`) or, away from it, from the camera at `o` along `heading` (rad).
    fn plan_arcs(
        &mut self,
        cfg: &PlannerConfig,
        (line, distances, o, finish_m): (&LineFrame, &[f32], [f64; 2], f64),
        heading: f64,
        previous: Vec<[f64; 2]>,
        mission: &MissionMsg,
    ) {
        let Some(map) = self.map.as_ref() else {
            return;
        };
        let to_go = arcs::cost_to_go(cfg, map, line, distances, o, finish_m);
        let arc = &previous[..self.arc_points.min(previous.len())];
        let (xy, heading, lead_in) =
            arcs::committed_start(arc, o, line.along).unwrap_or((o, heading, vec![o]));
        let start = arcs::ArcStart {
            xy,
            heading,
            mission_speed_mps: mission.speed_mps,
        };
        self.arc_points = 0;
        if let Some(plan) = arcs::choose(cfg, map, line, distances, (start, &previous), &to_go) {
            self.arc_points = lead_in.len() - 1 + plan.arc_points;
            self.path = lead_in;
            self.path.extend(plan.path.into_iter().skip(1));
            self.speed_scale = Some(plan.scale);
        }
    }

    /// The reference position and velocity `t` s ahead for a drone at `p`: along the path
    /// from the drone's nearest point on it, `speed_mps` x (`lead_s` + `t`) ahead (stopping at
    /// its end; an arc path at its own speed), at the height of `line` (the line reference);
    /// `line` itself without a path.
    pub fn reference(
        &self,
        p: [f64; 3],
        (speed_mps, lead_s): (f64, f64),
        t: f64,
        line: impl FnOnce() -> ([f64; 3], [f64; 3]),
    ) -> ([f64; 3], [f64; 3]) {
        if self.path.len() < 2 {
            return line();
        }
        let z = line().0[2];
        let speed_mps = speed_mps * self.speed_scale.unwrap_or(1.0);
        let start = nearest_arc_length(&self.path, [p[0], p[1]]);
        let (xy, tangent) = point_at(&self.path, start + speed_mps * (lead_s + t));
        (
            [xy[0], xy[1], z],
            match tangent {
                Some(u) => [u[0] * speed_mps, u[1] * speed_mps, 0.0],
                None => [0.0; 3],
            },
        )
    }
}

/// The heading the arcs start along: the horizontal velocity's, or the camera's `heading`
/// (rad) below [`arcs::MIN_HEADING_SPEED_MPS`] or for a drone moving away from where the
/// camera looks (more than 90 deg off it: the arcs would start into what no frame shows).
fn arc_heading(velocity: [f64; 3], heading: f64) -> f64 {
    let along_camera = velocity[0] * heading.cos() + velocity[1] * heading.sin();
    if velocity[0].hypot(velocity[1]) >= arcs::MIN_HEADING_SPEED_MPS && along_camera > 0.0 {
        velocity[1].atan2(velocity[0])
    } else {
        heading
    }
}

/// The patches that overlap a corridor of `model`'s height about `height_m` as horizontal
/// segments along `patch_x` (the seeing camera's horizontal x axis).
fn corridor_segments(
    model: &CollisionModel,
    patches: &[WorldPatch],
    patch_x: [f64; 2],
    height_m: f64,
) -> Vec<([f64; 2], [f64; 2])> {
    patches
        .iter()
        .filter(|p| {
            p.is_finite()
                && (p.centre_in_world[2] - height_m).abs() <= model.height_m / 2.0 + p.half_y_m
        })
        .map(|p| {
            let c = p.centre_in_world;
            let h = [patch_x[0] * p.half_x_m, patch_x[1] * p.half_x_m];
            ([c[0] - h[0], c[1] - h[1]], [c[0] + h[0], c[1] + h[1]])
        })
        .collect()
}

/// The arc length of the point of `path` nearest `xy`.
fn nearest_arc_length(path: &[[f64; 2]], xy: [f64; 2]) -> f64 {
    let (mut best, mut best_d2, mut walked) = (0.0, f64::INFINITY, 0.0);
    for w in path.windows(2) {
        let e = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
        let len2 = e[0] * e[0] + e[1] * e[1];
        let s = if len2 > 0.0 {
            (((xy[0] - w[0][0]) * e[0] + (xy[1] - w[0][1]) * e[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let q = [w[0][0] + s * e[0], w[0][1] + s * e[1]];
        let d2 = (xy[0] - q[0]).powi(2) + (xy[1] - q[1]).powi(2);
        if d2 < best_d2 {
            (best, best_d2) = (walked + s * len2.sqrt(), d2);
        }
        walked += len2.sqrt();
    }
    best
}

/// The point `s` along `path` and the unit tangent there; the end and None past it.
fn point_at(path: &[[f64; 2]], s: f64) -> ([f64; 2], Option<[f64; 2]>) {
    let mut walked = 0.0;
    for w in path.windows(2) {
        let e = [w[1][0] - w[0][0], w[1][1] - w[0][1]];
        let len = e[0].hypot(e[1]);
        if len > 0.0 && s < walked + len {
            let f = ((s - walked) / len).max(0.0);
            return (
                [w[0][0] + f * e[0], w[0][1] + f * e[1]],
                Some([e[0] / len, e[1] / len]),
            );
        }
        walked += len;
    }
    (path[path.len() - 1], None)
}

#[cfg(test)]
mod tests {
    use super::*;

    const FOV: (f64, f64) = (0.0, std::f64::consts::FRAC_PI_4);

    fn map_at(centre: [f64; 2]) -> OccupancyMap {
        let cfg = PlannerConfig::on();
        OccupancyMap::new(cfg.cell_m, cfg.side(), centre)
    }

    fn mission() -> MissionMsg {
        MissionMsg {
            start: [0.0, 0.0, 1.5],
            goal: [30.0, 0.0, 1.5],
            speed_mps: 2.0,
            hold_s: 0.5,
        }
    }

    /// The distance from `p` to the segment a-b.
    fn to_segment(p: [f64; 2], (a, b): ([f64; 2], [f64; 2])) -> f64 {
        let e = [b[0] - a[0], b[1] - a[1]];
        let s = (((p[0] - a[0]) * e[0] + (p[1] - a[1]) * e[1]) / (e[0] * e[0] + e[1] * e[1]))
            .clamp(0.0, 1.0);
        (p[0] - a[0] - s * e[0]).hypot(p[1] - a[1] - s * e[1])
    }

    #[test]
    fn a_frame_marks_the_wall_occupied_the_way_to_it_free_and_behind_it_unseen() {
        let mut map = map_at([0.0, 0.0]);
        let wall = [([3.0, -1.0], [3.0, 1.0])];
        map.integrate(&wall, [0.0, 0.0], FOV, (10.0, 0.4));
        assert!(map.is_occupied([3.0, 0.0]) && map.is_occupied([3.0, 0.9]));
        assert!(map.is_seen([1.5, 0.0]) && !map.is_occupied([1.5, 0.0]));
        assert!(map.is_occupied([3.35, 0.0]), "a body behind the face");
        assert!(!map.is_seen([4.5, 0.0]), "behind the wall nothing is seen");
        // Beside the wall, inside the 45 deg half view, the rays run on to 10 m.
        assert!(map.is_seen([6.0, 3.0]) && !map.is_occupied([6.0, 3.0]));
        // Outside the view (60 deg off the heading) nothing is seen.
        assert!(!map.is_seen([1.0, 1.8]));
        assert!(map.distances()[map.index([3.0, 1.5]).unwrap()] > 0.4);
    }

    #[test]
    fn nearer_frames_clear_the_part_of_a_wide_far_patch_they_see_past() {
        let mut map = map_at([0.0, 0.0]);
        // Far: one cell's patch 1.4 m wide over a 0.4 m pole at x = 5.
        map.integrate(&[([5.0, -0.7], [5.0, 0.7])], [0.0, 0.0], FOV, (10.0, 0.4));
        assert!(map.is_occupied([5.0, 0.6]));
        // Near: the same pole, narrow.
        for _ in 0..2 {
            map.integrate(&[([5.0, -0.2], [5.0, 0.2])], [3.0, 0.0], FOV, (10.0, 0.4));
        }
        assert!(!map.is_occupied([5.0, 0.6]), "seen past twice: free");
        assert!(map.is_occupied([5.0, 0.0]), "the pole stays");
    }

    #[test]
    fn the_window_follows_the_drone_and_keeps_what_it_saw() {
        let mut map = map_at([0.0, 0.0]);
        map.integrate(&[([2.0, -0.2], [2.0, 0.2])], [0.0, 0.0], FOV, (10.0, 0.4));
        map.follow([0.5, 0.0]);
        assert_eq!(
            map.cell_of([0.0, 0.0]),
            map_at([0.0, 0.0]).cell_of([0.0, 0.0])
        );
        map.follow([3.0, 0.5]);
        assert_ne!(
            map.cell_of([0.0, 0.0]),
            map_at([0.0, 0.0]).cell_of([0.0, 0.0])
        );
        assert!(map.is_occupied([2.0, 0.0]) && map.is_seen([1.0, 0.0]));
        // Far behind the new window: gone.
        map.follow([20.0, 0.0]);
        assert!(!map.is_seen([2.0, 0.0]));
    }

    #[test]
    fn the_path_threads_the_gap_keeping_the_clearance() {
        let cfg = PlannerConfig::on();
        let mut map = map_at([0.0, 0.0]);
        // A wall across the line at x = 4 with a 1 m gap between y = 0.2 and 1.2.
        let walls = [([4.0, -3.0], [4.0, 0.2]), ([4.0, 1.2], [4.0, 3.0])];
        map.integrate(&walls, [0.0, 0.0], FOV, (10.0, 0.4));
        let line = LineFrame::of(&mission()).unwrap();
        let distances = map.distances();
        let cells = search(&cfg, &map, &line, &distances, ([0.0, 0.0], &[]), 6.0).unwrap();
        let path = shorten(&map, &distances, cfg.clearance_m, &cells);
        assert!(
            path.len() < cells.len() / 4,
            "{} of {} cells kept",
            path.len(),
            cells.len()
        );
        assert!(path.last().unwrap()[0] >= 5.9);
        // Where it crosses the wall: inside the gap with the clearance either side (a cell's
        // half diagonal of the map's rounding allowed).
        let w = path
            .windows(2)
            .find(|w| w[0][0] <= 4.0 && w[1][0] > 4.0)
            .unwrap();
        let y = w[0][1] + (4.0 - w[0][0]) / (w[1][0] - w[0][0]) * (w[1][1] - w[0][1]);
        let slop = cfg.cell_m * std::f64::consts::SQRT_2;
        assert!(
            y > 0.2 + cfg.clearance_m - slop && y < 1.2 - cfg.clearance_m + slop,
            "y {y}"
        );
        for w in path.windows(2) {
            for k in 0..=20 {
                let s = f64::from(k) / 20.0;
                let p = [
                    w[0][0] + s * (w[1][0] - w[0][0]),
                    w[0][1] + s * (w[1][1] - w[0][1]),
                ];
                let near = walls
                    .iter()
                    .map(|&seg| to_segment(p, seg))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    near > cfg.clearance_m - slop,
                    "{p:?} is {near} m from the wall"
                );
            }
        }
    }

    #[test]
    fn the_arcs_bend_toward_the_gap_the_cost_to_go_leads_through_and_keep_the_clearance() {
        let cfg = PlannerConfig {
            arcs: true,
            ..PlannerConfig::on()
        };
        let mut map = map_at([0.0, 0.0]);
        // The wall of the A* test, 3 m ahead: a 1 m gap between y = 0.2 and 1.2.
        let walls = [([3.0, -3.0], [3.0, 0.2]), ([3.0, 1.2], [3.0, 3.0])];
        map.integrate(&walls, [0.0, 0.0], FOV, (10.0, 0.4));
        let line = LineFrame::of(&mission()).unwrap();
        let distances = map.distances();
        let to_go = arcs::cost_to_go(&cfg, &map, &line, &distances, [0.0, 0.0], 6.0);
        let at = |xy: [f64; 2]| to_go[map.index(xy).unwrap()];
        assert_eq!(at([6.05, 0.0]), 0.0, "the finish");
        // In front of the gap the way on is the 3.5 m through it (at least its length);
        // in front of the wall it is longer by the way round.
        assert!(
            at([2.5, 0.7]) >= 3.4 && at([2.5, 0.7]) < at([2.5, -1.5]),
            "{}",
            at([2.5, 0.7])
        );
        let start = arcs::ArcStart {
            xy: [0.0, 0.0],
            heading: 0.0,
            mission_speed_mps: 2.0,
        };
        let arcs::ArcPlan { path, scale, .. } =
            arcs::choose(&cfg, &map, &line, &distances, (start, &[]), &to_go).unwrap();
        assert!(scale > 0.0 && scale <= 1.0, "{scale}");
        assert_eq!(path[0], [0.0, 0.0]);
        // The first 5 cm step turns by half its curvature times its length at most.
        let first_turn = path[1][1].atan2(path[1][0]);
        let kappa_max = arcs::MAX_TURN_RAD / arcs::FIRST_M;
        assert!(
            first_turn.abs() <= 0.5 * kappa_max * 0.05 + 1e-9,
            "leaves along the heading"
        );
        // The arc and the way on down the cost to go pass the wall inside the gap and reach
        // the finish.
        let w = path
            .windows(2)
            .find(|w| w[0][0] <= 3.0 && w[1][0] > 3.0)
            .unwrap();
        let slop = cfg.cell_m * std::f64::consts::SQRT_2;
        assert!(w[0][1] > 0.2 + cfg.clearance_m - slop && w[0][1] < 1.2 - cfg.clearance_m + slop);
        assert!(path[path.len() - 1][0] >= 5.9, "{:?}", path[path.len() - 1]);
        for p in &path {
            let near = walls
                .iter()
                .map(|&seg| to_segment(*p, seg))
                .fold(f64::INFINITY, f64::min);
            assert!(
                near > cfg.clearance_m - slop,
                "{p:?} is {near} m from the wall"
            );
        }
        // A drone sliding sideways (along +y, a little forward) starts its arcs along its
        // velocity.
        let sideways = arc_heading([0.01, 1.0, 0.0], 0.0);
        assert!((sideways - 1f64.atan2(0.01)).abs() < 1e-12);
        assert_eq!(
            arc_heading([0.1, 0.1, 0.0], 0.3),
            0.3,
            "too slow: the camera's"
        );
        assert_eq!(
            arc_heading([-1.0, 0.5, 0.0], 0.0),
            0.0,
            "backward: the camera's"
        );
    }

    #[test]
    fn without_obstacles_the_path_is_the_line_and_the_reference_runs_along_it() {
        let mut planner = Planner::default();
        let camera = ([0.0, 0.0, 1.5], [0.5, -0.5, 0.5, -0.5]);
        let (heading, _) = camera_axes(camera.1).unwrap();
        assert!(heading.abs() < 1e-9, "the optical axis along world x");
        let cfg = PlannerConfig::on();
        planner.on_frame(
            &cfg,
            &CollisionModel::default(),
            &[],
            camera,
            1.0,
            [0.0; 3],
            &mission(),
        );
        let path = planner.path();
        assert_eq!(path.len(), 2, "{path:?}");
        assert!(path[1][1].abs() < 0.1 && (path[1][0] - cfg.horizon_m).abs() < 0.1);
        let line = || ([0.0, 0.0, 1.5], [2.0, 0.0, 0.0]);
        let (p, v) = planner.reference([1.0, 0.2, 1.4], (2.0, 0.5), 0.0, line);
        assert!(
            (p[0] - 2.0).abs() < 0.05 && p[1].abs() < 0.05 && p[2] == 1.5,
            "{p:?}"
        );
        assert!(
            (v[0] - 2.0).abs() < 1e-3 && v[1].abs() < 0.05 && v[2] == 0.0,
            "{v:?}"
        );
        // Past the path's end: its end, at rest.
        let (p, v) = planner.reference([1.0, 0.0, 1.5], (2.0, 0.5), 10.0, line);
        assert_eq!((p[0], p[1], v), (path[1][0], path[1][1], [0.0; 3]));
    }

    #[test]
    fn settings_out_of_range_are_named() {
        let bad = |f: fn(&mut PlannerConfig)| {
            let mut c = PlannerConfig::on();
            f(&mut c);
            c.check().unwrap_err().0
        };
        assert!(PlannerConfig::on().check().is_ok() && PlannerConfig::default().check().is_ok());
        assert_eq!(bad(|c| c.cell_m = 0.01), "cell_m");
        assert_eq!(bad(|c| c.window_m = 80.0), "window_m", "800 cells a side");
        assert_eq!(bad(|c| c.horizon_m = 7.5), "horizon_m");
        assert_eq!(bad(|c| c.soft_m = 0.2), "soft_m");
        assert_eq!(bad(|c| c.lateral_weight = f64::NAN), "lateral_weight");
    }
}
