//! The escape direction (not in the thesis): where the newest frame's obstacles close the way
//! along the line reference, the reference steers toward a point in the nearest gap of the
//! camera's view instead, so the NMPC is led into a gap rather than braking head-on in front of
//! an obstacle whose c has no lateral gradient (a wide patch dead ahead).
//!
//! Every frame: the free distance along a fan of horizontal headings about the camera's
//! ([`free_distance`]: the nearest patch that overlaps a corridor of the drone's width and
//! height along that heading). The way is open when the heading toward the line reference's aim
//! point (`aim_m` ahead on the line with its lateral slack, [`super::lateral_slack_offset`]) has
//! at least `open_m` free, or when the goal is nearer than `open_m`: then the line is used.
//! Otherwise a target held from an earlier frame is kept while it is more than `aim_m / 2` away
//! with a free way to it, or a new one is chosen ([`choose_heading`]): the centre of the open
//! run of the fan (contiguous headings with `open_m` free) nearest the reference's heading among
//! runs at least `min_gap_deg` wide, the widest run if none is, the heading with the most free
//! distance if none is open; the target is the point `aim_m` along it. While a target is held
//! the reference runs from `lead` s of travel ahead of the drone straight toward it at the
//! mission speed ([`Escape::reference`]).

use serde::{Deserialize, Serialize};

use crate::collision::CollisionModel;
use crate::collision::smooth::WorldPatch;
use crate::runtime::protocol::MissionMsg;
use crate::runtime::{first_out_of_range, lateral_slack_offset, within};

/// Settings of the escape direction (`escape` in the controller config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EscapeConfig {
    /// The aim point's distance along a heading, m; 0 = off (the thesis' line reference).
    pub aim_m: f64,
    /// A heading with at least this free distance is open, m.
    pub open_m: f64,
    /// The fan: headings within this of the camera's, deg (inside the view's half angle).
    pub max_angle_deg: f64,
    /// Between headings of the fan, deg.
    pub step_deg: f64,
    /// Open runs at least this wide are gaps; the nearest gap to the reference wins, deg.
    pub min_gap_deg: f64,
}

impl Default for EscapeConfig {
    /// Off (`aim_m` 0): on the 2 m tuning worlds every setting tried flew fewer worlds than
    /// without it (docs/tuning-notes.md, "What limits the system"). The other values are [`EscapeConfig::on`]'s.
    fn default() -> Self {
        Self {
            aim_m: 0.0,
            open_m: 3.0,
            max_angle_deg: 20.0,
            step_deg: 2.5,
            min_gap_deg: 7.5,
        }
    }
}

/// The aim distance `fly --escape-aim` was tried with first, m.
pub const ESCAPE_AIM_M: f64 = 2.0;

impl EscapeConfig {
    /// On, with the aim and fan the tuning worlds did best with (still below off).
    pub fn on() -> Self {
        Self {
            aim_m: ESCAPE_AIM_M,
            ..Self::default()
        }
    }

    /// Whether the escape is on.
    pub fn is_on(&self) -> bool {
        self.aim_m > 0.0
    }

    /// Each setting in range: `Err((field, value, expected))` for the first that is not.
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        let checks = [
            (
                "aim_m",
                self.aim_m,
                within(self.aim_m, 0.0, 20.0),
                "0..=20 m (0 = off)",
            ),
            (
                "open_m",
                self.open_m,
                within(self.open_m, 0.1, 50.0),
                "0.1..=50 m",
            ),
            (
                "max_angle_deg",
                self.max_angle_deg,
                within(self.max_angle_deg, 1.0, 80.0),
                "1..=80 deg",
            ),
            (
                "step_deg",
                self.step_deg,
                within(self.step_deg, 0.1, self.max_angle_deg),
                "0.1 deg..=max_angle_deg",
            ),
            (
                "min_gap_deg",
                self.min_gap_deg,
                within(self.min_gap_deg, 0.0, 2.0 * self.max_angle_deg),
                "0..=2 x max_angle_deg",
            ),
        ];
        first_out_of_range(checks)
    }

    /// The fan's headings about `camera_heading` (rad), from right to left.
    fn fan(&self, camera_heading: f64) -> Vec<f64> {
        let steps = (self.max_angle_deg / self.step_deg).floor() as i32;
        (-steps..=steps)
            .map(|k| camera_heading + (f64::from(k) * self.step_deg).to_radians())
            .collect()
    }
}

/// The free distance from `origin` along the horizontal heading `heading_rad` (about world z
/// from world x) for the corridor of `model` (width across the heading, height about the
/// origin's height): the along-distance of the nearest face of the patches that overlap it,
/// `max_depth_m` when none does. `patch_x` is the horizontal unit vector of the patches' x
/// extent (the x axis of the camera that saw them).
pub fn free_distance(
    model: &CollisionModel,
    patches: &[WorldPatch],
    patch_x: [f64; 2],
    origin: [f64; 3],
    heading_rad: f64,
) -> f64 {
    let u = [heading_rad.cos(), heading_rad.sin()];
    let n = [-u[1], u[0]];
    let along_extent = (u[0] * patch_x[0] + u[1] * patch_x[1]).abs();
    let across_extent = (n[0] * patch_x[0] + n[1] * patch_x[1]).abs();
    let mut free = model.max_depth_m;
    for p in patches {
        let d: [f64; 3] = std::array::from_fn(|i| p.centre_in_world[i] - origin[i]);
        let along = u[0] * d[0] + u[1] * d[1];
        let across = n[0] * d[0] + n[1] * d[1];
        let near = along - p.half_x_m * along_extent;
        let overlaps = along > 0.0
            && across.abs() <= model.width_m / 2.0 + p.half_x_m * across_extent
            && d[2].abs() <= model.height_m / 2.0 + p.half_y_m;
        if overlaps {
            free = free.min(near.max(0.0));
        }
    }
    free
}

/// The camera's horizontal heading and the horizontal unit x axis (right) of a camera
/// attitude (w, x, y, z) whose optical z looks forward; None when it looks straight up or down.
pub(crate) fn camera_axes(world_from_camera: [f64; 4]) -> Option<(f64, [f64; 2])> {
    let [w, x, y, z] = world_from_camera;
    // Columns 2 (optical z) and 0 (optical x) of the rotation matrix, horizontal parts.
    let forward = [2.0 * (x * z + w * y), 2.0 * (y * z - w * x)];
    let right = [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)];
    let (nf, nr) = (forward[0].hypot(forward[1]), right[0].hypot(right[1]));
    if !(nf > 1e-6 && nr > 1e-6 && nf.is_finite() && nr.is_finite()) {
        return None;
    }
    Some((forward[1].atan2(forward[0]), [right[0] / nr, right[1] / nr]))
}

/// The mission line's horizontal unit direction and its left normal; None without extent.
pub(crate) fn line_axes(m: &MissionMsg) -> Option<([f64; 2], [f64; 2])> {
    let (dx, dy) = (m.goal[0] - m.start[0], m.goal[1] - m.start[1]);
    let len = dx.hypot(dy);
    (len > 1e-9 && len.is_finite()).then(|| ([dx / len, dy / len], [-dy / len, dx / len]))
}

/// The point `aim_m` ahead of `origin`'s projection on the line moved by `shift`, short of
/// the goal (the line's end): where the reference goes without an escape.
fn line_aim(
    m: &MissionMsg,
    (t, _): ([f64; 2], [f64; 2]),
    shift: [f64; 3],
    origin: [f64; 3],
    aim_m: f64,
) -> [f64; 3] {
    let len = (m.goal[0] - m.start[0]).hypot(m.goal[1] - m.start[1]);
    let along = (origin[0] - m.start[0]) * t[0] + (origin[1] - m.start[1]) * t[1];
    let s = (along + aim_m).clamp(0.0, len);
    [
        m.start[0] + t[0] * s + shift[0],
        m.start[1] + t[1] * s + shift[1],
        origin[2],
    ]
}

/// Heading and horizontal distance from `origin` to `point`.
fn toward(origin: [f64; 3], point: [f64; 3]) -> (f64, f64) {
    let (dx, dy) = (point[0] - origin[0], point[1] - origin[1]);
    (dy.atan2(dx), dx.hypot(dy))
}

/// Angle from `b` to `a`, wrapped to (-pi, pi].
fn angle_between(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    if d > std::f64::consts::PI {
        d - std::f64::consts::TAU
    } else {
        d
    }
}

/// The chosen heading of a fan (right to left) with free distances `free`: the centre of the
/// open run nearest `preferred` among runs at least `min_gap` wide, else the widest open run,
/// else the heading with the most free distance (see the module docs).
pub fn choose_heading(
    fan: &[f64],
    free: &[f64],
    open_m: f64,
    min_gap_rad: f64,
    preferred: f64,
) -> Option<f64> {
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut start = None;
    for (i, &f) in free.iter().enumerate() {
        match (f >= open_m, start) {
            (true, None) => start = Some(i),
            (false, Some(s)) => {
                runs.push((s, i - 1));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        runs.push((s, free.len() - 1));
    }
    let width = |&(a, b): &(usize, usize)| (fan[b] - fan[a]).abs();
    let centre = |&(a, b): &(usize, usize)| (fan[a] + fan[b]) / 2.0;
    let gap = runs
        .iter()
        .filter(|r| width(r) + 1e-9 >= min_gap_rad)
        .min_by(|a, b| {
            let (da, db) = (
                angle_between(centre(a), preferred).abs(),
                angle_between(centre(b), preferred).abs(),
            );
            da.total_cmp(&db)
        });
    if let Some(r) = gap.or_else(|| runs.iter().max_by(|a, b| width(a).total_cmp(&width(b)))) {
        return Some(centre(r));
    }
    let best = free.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1))?;
    fan.get(best.0).copied()
}

/// The escape state of a line mission: the point it steers to, if any.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Escape {
    target: Option<[f64; 3]>,
}

impl Escape {
    /// The point the reference steers to while an escape is held (world, at the camera's
    /// height when chosen).
    pub fn target(&self) -> Option<[f64; 3]> {
        self.target
    }

    /// Forgets the held escape (a new mission).
    pub fn reset(&mut self) {
        self.target = None;
    }

    /// The reference position and velocity `t` s ahead for a drone at `p`: toward the held
    /// target at `speed_mps` from `lead_s` s of travel ahead of the drone (stopping there), or
    /// `line` (the line reference with its lateral slack) without an escape.
    pub fn reference(
        &self,
        p: [f64; 3],
        (speed_mps, lead_s): (f64, f64),
        t: f64,
        line: impl FnOnce() -> ([f64; 3], [f64; 3]),
    ) -> ([f64; 3], [f64; 3]) {
        let Some(g) = self.target else {
            return line();
        };
        let d: [f64; 3] = std::array::from_fn(|i| g[i] - p[i]);
        let dist = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        if dist < 1e-9 || !dist.is_finite() {
            return (g, [0.0; 3]);
        }
        let travel = speed_mps * (lead_s + t);
        let u: [f64; 3] = std::array::from_fn(|i| d[i] / dist);
        match travel < dist {
            true => (
                std::array::from_fn(|i| p[i] + u[i] * travel),
                std::array::from_fn(|i| u[i] * speed_mps),
            ),
            false => (g, [0.0; 3]),
        }
    }

    /// Decides on the newest frame's `patches` (fixed in the world) seen by a camera at
    /// `camera_in_world` with attitude `world_from_camera`, for `mission` with the lateral
    /// slack `slack_m` (see the module docs).
    pub fn on_frame(
        &mut self,
        cfg: &EscapeConfig,
        model: &CollisionModel,
        patches: &[WorldPatch],
        (camera_in_world, world_from_camera): ([f64; 3], [f64; 4]),
        mission: &MissionMsg,
        slack_m: f64,
    ) {
        let (Some((camera_heading, patch_x)), Some(axes), true) = (
            camera_axes(world_from_camera),
            line_axes(mission),
            cfg.is_on() && camera_in_world.iter().all(|v| v.is_finite()),
        ) else {
            self.target = None;
            return;
        };
        let o = camera_in_world;
        let max_angle = cfg.max_angle_deg.to_radians();
        let free_to = |heading: f64, need: f64| {
            angle_between(heading, camera_heading).abs() <= max_angle
                && free_distance(model, patches, patch_x, o, heading) >= need
        };
        // The way along the line is open (free for open_m), or the goal is within open_m (the
        // line's last metres are the collision term's alone).
        let goal = [mission.goal[0], mission.goal[1], o[2]];
        let slack_shift = lateral_slack_offset(mission, o, slack_m);
        let (line_heading, _) = toward(o, line_aim(mission, axes, slack_shift, o, cfg.aim_m));
        if toward(o, goal).1 < cfg.open_m || free_to(line_heading, cfg.open_m) {
            self.target = None;
            return;
        }
        // A held target still ahead (more than half the aim away) with a free way to it stays.
        if let Some(g) = self.target {
            let (heading, dist) = toward(o, g);
            if dist > cfg.aim_m / 2.0 && free_to(heading, dist) {
                return;
            }
        }
        let fan = cfg.fan(camera_heading);
        let free: Vec<f64> = fan
            .iter()
            .map(|&h| free_distance(model, patches, patch_x, o, h))
            .collect();
        let preferred = self.target.map_or(line_heading, |g| toward(o, g).0);
        let min_gap = cfg.min_gap_deg.to_radians();
        if let Some(heading) = choose_heading(&fan, &free, cfg.open_m, min_gap, preferred) {
            self.target = Some([
                o[0] + cfg.aim_m * heading.cos(),
                o[1] + cfg.aim_m * heading.sin(),
                o[2],
            ]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::PinholeCamera;
    use crate::collision::smooth::{CameraMount, camera_pose, grid_patches_in_world};
    use crate::collision::{GRID_COLS, GRID_ROWS};

    const LEVEL: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    fn mission() -> MissionMsg {
        MissionMsg {
            start: [0.0, 0.0, 1.5],
            goal: [30.0, 0.0, 1.5],
            speed_mps: 2.0,
            hold_s: 0.5,
        }
    }

    fn patch(centre_in_world: [f64; 3], half_x_m: f64, half_y_m: f64) -> WorldPatch {
        WorldPatch {
            centre_in_world,
            half_x_m,
            half_y_m,
        }
    }

    /// A level camera at (0, 0, 1.5) facing world x, and a grid's patches in the world.
    fn grid_in_world(grid: &[f32]) -> (([f64; 3], [f64; 4]), Vec<WorldPatch>) {
        let camera = PinholeCamera::from_fovy(240, 136, 60.0);
        let pose = camera_pose(
            [0.0, 0.0, 1.5],
            LEVEL,
            &CameraMount {
                position_in_body_m: [0.0; 3],
            },
        );
        let model = CollisionModel::default();
        let world = grid_patches_in_world(&model, grid, &camera, pose, &mut Vec::new());
        (pose, world)
    }

    /// A wall of cells at `depth_m`, free (10 m) in `free_cols`.
    fn wall(depth_m: f32, free_cols: &[usize]) -> Vec<f32> {
        (0..GRID_ROWS * GRID_COLS)
            .map(|i| {
                if free_cols.contains(&(i % GRID_COLS)) {
                    10.0
                } else {
                    depth_m
                }
            })
            .collect()
    }

    #[test]
    fn free_distance_is_the_near_face_of_what_overlaps_the_corridor() {
        let model = CollisionModel::default();
        // A level camera facing world x: its x axis (right) is world -y.
        let x_axis = [0.0, -1.0];
        let pole = [patch([3.0, 0.0, 1.5], 0.1, 0.5)];
        let o = [0.0, 0.0, 1.5];
        assert!((free_distance(&model, &pole, x_axis, o, 0.0) - 3.0).abs() < 1e-12);
        // Across the heading the pole is 3 sin(t) away; it overlaps while that is within
        // w/2 + 0.1 cos(t): at 7 deg 0.366 <= 0.399, at 8 deg 0.418 > 0.399.
        let near = 3.0 * 7f64.to_radians().cos() - 0.1 * 7f64.to_radians().sin();
        let at7 = free_distance(&model, &pole, x_axis, o, 7f64.to_radians());
        assert!((at7 - near).abs() < 1e-12, "{at7} vs {near}");
        assert_eq!(
            free_distance(&model, &pole, x_axis, o, 8f64.to_radians()),
            10.0
        );
        assert_eq!(
            free_distance(&model, &pole, x_axis, o, -8f64.to_radians()),
            10.0
        );
        // Above the corridor (h/2 + half_y = 0.15 + 0.5 < 1 m) or behind: free.
        let above = [patch([3.0, 0.0, 2.5], 0.1, 0.5)];
        assert_eq!(free_distance(&model, &above, x_axis, o, 0.0), 10.0);
        let behind = [patch([-3.0, 0.0, 1.5], 0.1, 0.5)];
        assert_eq!(free_distance(&model, &behind, x_axis, o, 0.0), 10.0);
    }

    #[test]
    fn the_chosen_heading_is_the_centre_of_the_nearest_wide_gap() {
        // A fan of 0.1 rad steps from -0.4 to 0.4 rad.
        let fan: Vec<f64> = (-4..=4).map(|k| 0.1 * f64::from(k)).collect();
        let open = 3.0;
        let chosen = |free: &[f64], min_gap: f64, preferred: f64| {
            choose_heading(&fan, free, open, min_gap, preferred).map(|h| (h * 1e6).round() / 1e6)
        };
        // Runs [-0.4, -0.3] (0.1 wide), [0, 0.2] (0.2 wide), [0.4] (0 wide).
        let free = [5.0, 5.0, 1.0, 1.0, 9.0, 9.0, 9.0, 1.0, 4.0];
        assert_eq!(chosen(&free, 0.1, -0.4), Some(-0.35));
        assert_eq!(chosen(&free, 0.1, 0.3), Some(0.1));
        // Only [0, 0.2] is 0.2 wide: chosen wherever the reference points.
        assert_eq!(chosen(&free, 0.2, -0.4), Some(0.1));
        // None is 0.3 wide: the widest run.
        assert_eq!(chosen(&free, 0.3, -0.4), Some(0.1));
        // Nothing open: the heading with the most free distance.
        let closed = [1.0, 2.0, 2.5, 1.0, 0.5, 0.1, 0.0, 1.0, 2.0];
        assert_eq!(chosen(&closed, 0.1, 0.0), Some(-0.2));
        assert_eq!(choose_heading(&[], &[], open, 0.1, 0.0), None);
    }

    #[test]
    fn a_wall_with_a_gap_on_the_right_steers_right_and_an_open_way_releases_it() {
        let cfg = EscapeConfig::on();
        let model = CollisionModel::default();
        // Columns 4 and 5 look 8.3 to 36 deg right of the axis (x / z from 1 / 7 to 5 / 7 of
        // tan(45.5 deg)); column 3's patch ends 0.29 m right at 2 m, so a 0.6 m corridor clears
        // it from atan((0.29 + 0.3) / 2) = 16.5 deg right, up to the fan's 20 deg.
        let (pose, patches) = grid_in_world(&wall(2.0, &[4, 5]));
        let mut escape = Escape::default();
        escape.on_frame(&cfg, &model, &patches, pose, &mission(), 0.25);
        let g = escape.target().expect("an escape");
        let heading = g[1].atan2(g[0]).to_degrees();
        assert!(
            (-20.0..-16.5).contains(&heading),
            "{g:?}: heading {heading} deg"
        );
        assert!(
            (g[0].hypot(g[1]) - cfg.aim_m).abs() < 1e-12 && g[2] == 1.5,
            "{g:?}"
        );
        // The same frame again: the target is 2 m away with a free way to it, so it stays.
        escape.on_frame(&cfg, &model, &patches, pose, &mission(), 0.25);
        assert_eq!(escape.target(), Some(g));
        // Mirrored: the gap on the left steers left by as much.
        let (pose_left, mirrored) = grid_in_world(&wall(2.0, &[1, 2]));
        let mut left = Escape::default();
        left.on_frame(&cfg, &model, &mirrored, pose_left, &mission(), 0.25);
        let gl = left.target().expect("an escape");
        assert!(
            (gl[1] + g[1]).abs() < 1e-9 && (gl[0] - g[0]).abs() < 1e-9,
            "{gl:?} vs {g:?}"
        );
        // Nothing within open_m ahead: released.
        let (pose_open, open) = grid_in_world(&wall(5.0, &[]));
        escape.on_frame(&cfg, &model, &open, pose_open, &mission(), 0.25);
        assert_eq!(escape.target(), None);
        // The goal nearer than open_m: the line, whatever the frame shows.
        let near_goal = MissionMsg {
            goal: [2.5, 0.0, 1.5],
            ..mission()
        };
        escape.on_frame(&cfg, &model, &patches, pose, &near_goal, 0.25);
        assert_eq!(escape.target(), None);
    }

    #[test]
    fn the_reference_runs_toward_the_target_from_the_lead_and_stops_there() {
        let line = || ([9.0; 3], [1.0; 3]);
        let mut escape = Escape::default();
        assert_eq!(escape.reference([0.0; 3], (2.0, 0.5), 0.3, line), line());
        escape.target = Some([3.0, 4.0, 0.0]);
        // 5 m away along (0.6, 0.8): 2 m/s from 0.5 s ahead.
        let (p, v) = escape.reference([0.0; 3], (2.0, 0.5), 0.5, line);
        assert!(
            (p[0] - 1.2).abs() < 1e-12 && (p[1] - 1.6).abs() < 1e-12 && p[2] == 0.0,
            "{p:?}"
        );
        assert!(
            (v[0] - 1.2).abs() < 1e-12 && (v[1] - 1.6).abs() < 1e-12,
            "{v:?}"
        );
        assert_eq!(
            escape.reference([0.0; 3], (2.0, 0.5), 2.0, line),
            ([3.0, 4.0, 0.0], [0.0; 3])
        );
        escape.reset();
        assert_eq!(escape.target(), None);
    }

    #[test]
    fn off_keeps_the_lateral_slack_and_bad_settings_are_named() {
        let (pose, patches) = grid_in_world(&wall(2.0, &[4, 5]));
        let mut escape = Escape::default();
        let off = EscapeConfig::default();
        escape.on_frame(
            &off,
            &CollisionModel::default(),
            &patches,
            pose,
            &mission(),
            0.25,
        );
        assert_eq!(escape.target(), None);
        assert_eq!(EscapeConfig::on().check(), Ok(()));
        let bad = EscapeConfig {
            step_deg: 40.0,
            ..EscapeConfig::on()
        };
        assert_eq!(bad.check().map_err(|e| e.0), Err("step_deg"));
        let nan = EscapeConfig {
            aim_m: f64::NAN,
            ..EscapeConfig::on()
        };
        assert_eq!(nan.check().map_err(|e| e.0), Err("aim_m"));
    }
}
