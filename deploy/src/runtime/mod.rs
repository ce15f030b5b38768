//! The deployment runtime behind `cfmpc`: a transport-free [`Controller`] that turns the state
//! estimate, the latest perception grid (with its camera pose stamp) and a mission into rotor
//! commands at the control rate, with the fallbacks a drone needs (stale perception: no
//! collision term and a flag; NaN or a failed solve: hover and a restart). `depthgen fly` runs
//! the same controller in process, so the in-process loop and the `cfmpc` process over UDP are
//! one algorithm.

/// A UDP client of cfmpc (spawns the process for `fly --controller cfmpc`).
pub mod client;
/// The escape direction: the reference steered toward a gap where the way closes.
pub mod escape;
/// The grid's rise limit: a cell's depth falls at once and rises at a bounded rate.
pub mod grid_rise;
/// The gap planner: the reference follows a path through a map of what the frames showed.
pub mod planner;
/// The versioned UDP protocol (deploy/PROTOCOL.md).
pub mod protocol;
pub mod speed;

use std::collections::VecDeque;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::PinholeCamera;
use crate::collision::clearance::ClearanceBox;
use crate::collision::merge::merge_boxes;
use crate::collision::smooth::{CameraPatch, WorldPatch, grid_patches_in_world};
use crate::collision::{GRID_COLS, GRID_ROWS};
use crate::nmpc::model::{Input, State};
use crate::nmpc::{Nmpc, NmpcConfig, NmpcError};
use escape::{Escape, EscapeConfig};
use grid_rise::GridRise;
use planner::{Planner, PlannerConfig};
use protocol::{CommandMsg, GridMsg, MissionMsg, StateMsg, TrajectoryMsg, status};
use speed::{SpeedGovernor, SpeedGovernorConfig};

/// Everything the controller is configured with (`cfmpc.json` in a bundle).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    pub nmpc: NmpcConfig,
    /// The camera the grids come from (intrinsics decide each cell's patch).
    pub camera: PinholeCamera,
    /// Obstacles of frames up to this old stay where the newest frame cannot see them, s.
    pub memory_s: f64,
    /// ... and only within this range of the camera, m.
    pub memory_range_m: f64,
    /// The clearance term's memory (`nmpc.clearance`), s: obstacles of frames up to this old
    /// that the newest frame cannot see (within `memory_range_m`) stay for the distance term
    /// only, not for c; 0 = the same obstacles as c.
    pub clearance_memory_s: f64,
    /// The clearance memory's remembered patches merged per voxel of this side, m: one box per
    /// voxel that holds its members' boxes at every heading, so the distance term sees fewer
    /// boxes and never more clearance ([`crate::collision::merge`]); 0 = unmerged. The newest
    /// frame's patches are never merged.
    pub clearance_merge_m: f64,
    /// A grid older than this (state stamp minus grid stamp) no longer counts, s.
    pub perception_timeout_s: f64,
    /// Without a state for this long, cfmpc sends hover commands, s.
    pub state_timeout_s: f64,
    /// Reference governor of line missions: the reference stays at most this far ahead of the
    /// drone along the line, in seconds of the mission speed (0 = off: the reference runs on
    /// whatever the drone does, the thesis' setting). See [`ReferenceGovernor`].
    pub reference_lead_s: f64,
    /// The heading of the reference attitude: `world-x` (level, body x along world x: the
    /// thesis' reference, what `fly` uses by default), `mission` (level, facing along a line
    /// mission; trajectories keep world x) or `velocity` (level, facing along the drone's
    /// horizontal velocity, at most [`VELOCITY_YAW_MAX_RAD`] off the mission's heading: the
    /// camera looks where the drone is going while it swerves).
    #[serde(skip_serializing_if = "ReferenceYaw::is_world_x")]
    pub reference_yaw: ReferenceYaw,
    /// Lateral slack of line missions: a drone pushed off the line keeps a reference at most
    /// this far nearer the line than itself, so the pull back is bounded (0 = off, the thesis'
    /// reference on the line). See [`lateral_slack_offset`].
    pub reference_lateral_slack_m: f64,
    /// The escape direction of line missions (not in the thesis; off by default): where the
    /// newest frame closes the way, the reference steers toward a gap. See [`escape`].
    pub escape: EscapeConfig,
    /// The gap planner of line missions (not in the thesis; off by default): the reference
    /// follows a path planned through a map of the frames' obstacles. See [`planner`]; when on,
    /// it replaces the escape direction.
    #[serde(skip_serializing_if = "PlannerConfig::is_off")]
    pub planner: PlannerConfig,
    /// The speed governor of line missions (not in the thesis; `headway_s` 0 = off): above 2
    /// m/s the reference slows while an obstacle stands in the corridor ahead. See [`speed`].
    pub speed_governor: SpeedGovernorConfig,
    /// The NMPC's per-axis speed bound during a line mission, as a multiple of the mission's
    /// speed (not in the thesis; 0 = off: `nmpc.v_max_mps` throughout). Catching up with the
    /// reference after a swerve, the drone sprints at twice the mission's speed into the next
    /// obstacle; the bound keeps it near the speed it was sent at. See [`mission_v_max`].
    pub speed_bound_ratio: f64,
    /// The grid's rise limit, m/s (not in the thesis; 0 = off): a cell's depth falls at once
    /// but rises at most this fast from frame to frame, so a near face read far for a few
    /// frames keeps what the frames before saw. See [`grid_rise`].
    #[serde(skip_serializing_if = "is_zero")]
    pub grid_rise_mps: f64,
    /// `cfmpc --px4`: the motor model and the offboard timing (absent: the defaults of
    /// [`crate::px4::bridge::Px4Config`]).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub px4: Option<crate::px4::bridge::Px4Config>,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            nmpc: NmpcConfig::default(),
            camera: PinholeCamera::from_fovy(240, 136, 60.0),
            memory_s: DEFAULT_MEMORY_S,
            memory_range_m: 3.0,
            clearance_memory_s: DEFAULT_CLEARANCE_MEMORY_S,
            clearance_merge_m: DEFAULT_CLEARANCE_MERGE_M,
            perception_timeout_s: 0.25,
            state_timeout_s: 0.05,
            reference_lead_s: DEFAULT_REFERENCE_LEAD_S,
            reference_yaw: ReferenceYaw::WorldX,
            reference_lateral_slack_m: DEFAULT_REFERENCE_LATERAL_SLACK_M,
            escape: EscapeConfig::default(),
            planner: PlannerConfig::default(),
            speed_governor: SpeedGovernorConfig::default(),
            speed_bound_ratio: DEFAULT_SPEED_BOUND_RATIO,
            grid_rise_mps: 0.0,
            px4: None,
        }
    }
}

/// A settings check: (field, value, whether it is in range, the expected range).
pub(crate) type RangeCheck = (&'static str, f64, bool, &'static str);

/// The first setting out of range as `Err((field, value, expected))`, shared by the reference
/// options' `check`s.
pub(crate) fn first_out_of_range(
    checks: impl IntoIterator<Item = RangeCheck>,
) -> Result<(), (&'static str, f64, &'static str)> {
    match checks.into_iter().find(|c| !c.2) {
        Some((field, value, _, expected)) => Err((field, value, expected)),
        None => Ok(()),
    }
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

/// Whether `v` is finite and within `lo..=hi`.
pub(crate) fn within(v: f64, lo: f64, hi: f64) -> bool {
    v.is_finite() && v >= lo && v <= hi
}

/// The shift of a line reference toward a drone at `p` that is off the line, horizontal and
/// perpendicular to the line: the drone's lateral offset less `slack_m`, zero within `slack_m`
/// of the line. The reference then stays at most `slack_m` to the line's side of the drone, so
/// a drone that swerved round one obstacle drifts back instead of being yanked across the next
/// (0 or a line without horizontal extent: no shift).
pub fn lateral_slack_offset(m: &MissionMsg, p: [f64; 3], slack_m: f64) -> [f64; 3] {
    let (dx, dy) = (m.goal[0] - m.start[0], m.goal[1] - m.start[1]);
    let len = dx.hypot(dy);
    if slack_m <= 0.0 || len < 1e-9 || !p.iter().all(|v| v.is_finite()) {
        return [0.0; 3];
    }
    let left = [-dy / len, dx / len];
    let offset = (p[0] - m.start[0]) * left[0] + (p[1] - m.start[1]) * left[1];
    let shift = offset.signum() * (offset.abs() - slack_m).max(0.0);
    [shift * left[0], shift * left[1], 0.0]
}

/// The default speed bound of line missions, a multiple of the mission speed (see
/// [`ControllerConfig::speed_bound_ratio`]), chosen by `depthgen fly --sweep vmax=...` on the
/// tuning worlds (48 per point, oracle; unbounded in brackets): 2 m spacing 44 and 43 of 48 on
/// two seeds (43, 38), 2.5 and 3 m 48 (48), 4 m/s 47 (47), 5 m/s 45 (44); 1.125 / 1.5 x at 2 m
/// 41 / 42.
pub const DEFAULT_SPEED_BOUND_RATIO: f64 = 1.25;

/// The lowest speed bound a line mission gets, m/s (a hovering mission still moves).
pub const MIN_MISSION_V_MAX_MPS: f64 = 1.0;

/// The NMPC's speed bound for `mission`: `ratio` x its speed, at least
/// [`MIN_MISSION_V_MAX_MPS`], at most `v_max_mps` (the configured bound; also with `ratio` 0).
pub fn mission_v_max(mission: &MissionMsg, ratio: f64, v_max_mps: f64) -> f64 {
    if ratio <= 0.0 || !mission.speed_mps.is_finite() {
        return v_max_mps;
    }
    (ratio * mission.speed_mps)
        .max(MIN_MISSION_V_MAX_MPS)
        .min(v_max_mps)
}

/// The default reference lead, chosen by `depthgen fly --sweep lead=...` on the tuning worlds.
pub const DEFAULT_REFERENCE_LEAD_S: f64 = 0.5;

/// The default clearance memory, s, chosen by `depthgen fly --sweep clearance_memory=...` on 24
/// tuning worlds at 2 m (Q_d 1e3; 0: 14 successes, 0.5: 21, 1: 21, 2: 4): 0.5 s at 2 m/s keeps
/// the poles just passed (a metre behind) without the far patches of older frames.
pub const DEFAULT_CLEARANCE_MEMORY_S: f64 = 0.5;

/// The default voxel of the clearance memory's merge, m (see
/// [`ControllerConfig::clearance_merge_m`]), chosen by `depthgen fly --sweep merge=...` on the
/// 24 tuning worlds at 2 m (0: 21, 0.1: 22, 0.2: 23, 0.3: 23): the merged boxes are a little
/// larger than the raw ones, and fewer.
pub const DEFAULT_CLEARANCE_MERGE_M: f64 = 0.2;

/// The default obstacle memory, s: none (the latest frame's patches only). Chosen by `depthgen
/// fly --sweep` on the 2.5 m tuning worlds (0.5 s: 17 of 24, 0: 20, 0 with the lateral slack:
/// 23); remembered patches hold a drone that has swerved off a gap it has already passed.
pub const DEFAULT_MEMORY_S: f64 = 0.0;

/// The default lateral slack of line references, m (see [`lateral_slack_offset`]). Chosen with
/// [`DEFAULT_MEMORY_S`] on the 2.5 m tuning worlds (0: 20 of 24, 0.25: 23, 0.5: 22).
pub const DEFAULT_REFERENCE_LATERAL_SLACK_M: f64 = 0.25;

/// Where the reference attitude faces (see [`ControllerConfig::reference_yaw`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ReferenceYaw {
    #[default]
    WorldX,
    Mission,
    Velocity,
}

/// `velocity` yaw: the largest turn away from the mission's heading (60 deg: the goal stays
/// inside the camera's horizontal view of 91 deg at the default camera only while turned less).
pub const VELOCITY_YAW_MAX_RAD: f64 = std::f64::consts::FRAC_PI_3;

/// `velocity` yaw: below this horizontal speed the reference faces the mission's heading, and it
/// turns in fully from twice this speed on, m/s (a hovering drone's velocity has no direction).
pub const VELOCITY_YAW_MIN_MPS: f64 = 0.4;

impl ReferenceYaw {
    pub fn is_world_x(&self) -> bool {
        *self == ReferenceYaw::WorldX
    }

    /// The reference attitude (w, x, y, z) for a line from `start` to `goal`: a yaw about world
    /// z. `velocity` without a velocity (see [`Self::attitude_toward`]) faces the mission.
    pub fn attitude(self, start: [f64; 3], goal: [f64; 3]) -> [f64; 4] {
        self.attitude_toward(start, goal, [0.0; 3])
    }

    /// The reference attitude for a line from `start` to `goal` while the drone moves at
    /// `velocity` (world, m/s): only `velocity` yaw looks at it.
    pub fn attitude_toward(self, start: [f64; 3], goal: [f64; 3], velocity: [f64; 3]) -> [f64; 4] {
        let yaw = match self {
            ReferenceYaw::WorldX => 0.0,
            ReferenceYaw::Mission => mission_heading(start, goal),
            ReferenceYaw::Velocity => {
                let heading = mission_heading(start, goal);
                heading + velocity_turn(heading, velocity)
            }
        };
        let half = 0.5 * yaw;
        [half.cos(), 0.0, 0.0, half.sin()]
    }
}

/// The heading of the line from `start` to `goal` (0 for a vertical or empty line), rad.
fn mission_heading(start: [f64; 3], goal: [f64; 3]) -> f64 {
    let (dx, dy) = (goal[0] - start[0], goal[1] - start[1]);
    if dx.hypot(dy) < 1e-6 {
        0.0
    } else {
        dy.atan2(dx)
    }
}

/// The turn from `heading` toward the horizontal `velocity`: its angle off the heading, clamped
/// to [`VELOCITY_YAW_MAX_RAD`] and faded in between [`VELOCITY_YAW_MIN_MPS`] and twice that.
fn velocity_turn(heading: f64, velocity: [f64; 3]) -> f64 {
    let speed = velocity[0].hypot(velocity[1]);
    if !speed.is_finite() || speed <= VELOCITY_YAW_MIN_MPS {
        return 0.0;
    }
    let off = velocity[1].atan2(velocity[0]) - heading;
    // Wrapped into (-pi, pi].
    let off = off
        - std::f64::consts::TAU * ((off + std::f64::consts::PI) / std::f64::consts::TAU).floor();
    let fade = ((speed - VELOCITY_YAW_MIN_MPS) / VELOCITY_YAW_MIN_MPS).min(1.0);
    fade * off.clamp(-VELOCITY_YAW_MAX_RAD, VELOCITY_YAW_MAX_RAD)
}

/// The mission clock of a line reference, held back while the drone is held back: it advances
/// with time but never past the point where the reference would be more than `lead_s` x speed
/// ahead of the drone's projection on the line, and never runs backwards. The reference still
/// ignores the obstacles (it stays on the straight line); what changes is that a drone slowed
/// or pushed aside by the collision term is not then pulled into the next obstacle by a
/// reference metres ahead of it (measured: catch-up sprints at twice the mission speed and 45
/// degrees of roll were the oracle's collisions in the tuning forests). A function of the
/// stamped states only, so every copy fed the same states agrees (the in-process controller,
/// cfmpc and `fly`'s pictures).
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceGovernor {
    lead_s: f64,
    /// Mission time and the stamp it was taken at.
    clock: Option<(u64, f64)>,
}

impl ReferenceGovernor {
    /// A governor with the given lead (0 = off: the mission time is the time since its start).
    pub fn new(lead_s: f64) -> Self {
        Self {
            lead_s,
            clock: None,
        }
    }

    /// The mission time of the state stamped `stamp_ns` at position `p` for `mission` started
    /// at `start_ns`, s.
    pub fn advance(
        &mut self,
        mission: &MissionMsg,
        start_ns: u64,
        stamp_ns: u64,
        p: [f64; 3],
    ) -> f64 {
        self.advance_at_rate(mission, start_ns, stamp_ns, p, 1.0)
    }

    /// [`advance`](Self::advance) with the mission clock running at `rate` (the speed
    /// governor's scale, [`speed::SpeedGovernor`]; 1 = real time).
    pub fn advance_at_rate(
        &mut self,
        mission: &MissionMsg,
        start_ns: u64,
        stamp_ns: u64,
        p: [f64; 3],
        rate: f64,
    ) -> f64 {
        let since = stamp_ns.saturating_sub(start_ns) as f64 * 1e-9;
        // Off, or a mission that never moves (speed 0): nothing to wait for.
        let governed = rate < 1.0 || self.clock.is_some_and(|(_, t)| t < since);
        if (self.lead_s <= 0.0 && !governed) || mission.speed_mps <= 0.0 {
            return since;
        }
        let t = match self.clock {
            None => since,
            Some((last_ns, last_t)) => {
                let dt = stamp_ns.saturating_sub(last_ns) as f64 * 1e-9 * rate;
                let d: [f64; 3] = std::array::from_fn(|i| mission.goal[i] - mission.start[i]);
                let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
                let along = (0..3)
                    .map(|i| (p[i] - mission.start[i]) * d[i] / len)
                    .sum::<f64>();
                let cap = if self.lead_s > 0.0 {
                    mission.hold_s + along.max(0.0) / mission.speed_mps + self.lead_s
                } else {
                    f64::INFINITY
                };
                (last_t + dt).min(cap).max(last_t)
            }
        };
        self.clock = Some((stamp_ns, t));
        t
    }
}

/// A mission: a straight line at constant speed after a hold, or sampled trajectory points.
#[derive(Debug, Clone, PartialEq)]
pub enum Reference {
    Line {
        start_ns: u64,
        mission: MissionMsg,
    },
    Points {
        start_ns: u64,
        trajectory: TrajectoryMsg,
    },
}

/// The NMPC's state vector (p, v, q, w) of a state message.
fn state_vector(s: &StateMsg) -> State {
    let mut x = State::zeros();
    for i in 0..3 {
        x[i] = s.p[i];
        x[3 + i] = s.v[i];
        x[10 + i] = s.w[i];
    }
    for i in 0..4 {
        x[6 + i] = s.q[i];
    }
    x
}

/// Position and velocity of a straight-line mission `t` s after its start: hold at the start
/// for `hold_s`, then `speed_mps` along the line, then hold at the goal.
pub fn line_reference(m: &MissionMsg, t: f64) -> ([f64; 3], [f64; 3]) {
    let d: [f64; 3] = std::array::from_fn(|i| m.goal[i] - m.start[i]);
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt().max(1e-9);
    let s = (m.speed_mps * (t - m.hold_s)).clamp(0.0, len);
    let moving = s > 0.0 && s < len;
    (
        std::array::from_fn(|i| m.start[i] + d[i] / len * s),
        std::array::from_fn(|i| {
            if moving {
                d[i] / len * m.speed_mps
            } else {
                0.0
            }
        }),
    )
}

impl Reference {
    /// Position and velocity at stamp time + `t` s; a line at mission time `line_t` + `t`.
    fn at(&self, stamp_ns: u64, line_t: f64, t: f64) -> ([f64; 3], [f64; 3]) {
        match self {
            Reference::Line { mission, .. } => line_reference(mission, line_t + t),
            Reference::Points {
                start_ns,
                trajectory,
            } => {
                let since = stamp_ns.saturating_sub(*start_ns) as f64 * 1e-9 + t;
                let last = trajectory.points.len() - 1;
                let x = (since / trajectory.dt_s).max(0.0);
                let i = (x.floor() as usize).min(last);
                let j = (i + 1).min(last);
                let f = if i == last { 0.0 } else { x - i as f64 };
                let (p0, v0) = trajectory.points[i];
                let (p1, v1) = trajectory.points[j];
                (
                    std::array::from_fn(|k| p0[k] + f * (p1[k] - p0[k])),
                    std::array::from_fn(|k| v0[k] + f * (v1[k] - v0[k])),
                )
            }
        }
    }
}

/// The rotation matrix of a (w, x, y, z) quaternion, normalised first.
fn rotation_world_from(q: &[f64; 4]) -> [[f64; 3]; 3] {
    let r = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        q[0], q[1], q[2], q[3],
    ))
    .to_rotation_matrix();
    let m = r.matrix();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// Obstacles of recent frames: the newest frame's patches, plus older frames' patches that the
/// newest camera cannot see (behind it or outside its horizontal field of view) and that lie
/// within range; the NMPC keeps avoiding what just left the image.
#[derive(Debug, Clone, Default)]
pub struct ObstacleMemory {
    frames: VecDeque<(u64, Vec<WorldPatch>)>,
}

impl ObstacleMemory {
    /// Delivers a frame's patches (fixed in the world) taken at `frame_ns` by a camera at
    /// `camera_in_world` with attitude `world_from_camera`; writes the obstacles into `out`.
    #[allow(clippy::too_many_arguments)]
    pub fn deliver(
        &mut self,
        frame_ns: u64,
        camera_in_world: [f64; 3],
        world_from_camera: [f64; 4],
        tan_half_fovx: f64,
        keep_ns: u64,
        range_m: f64,
        patches: Vec<WorldPatch>,
        out: &mut Vec<WorldPatch>,
    ) {
        let pc = camera_in_world;
        let r = rotation_world_from(&world_from_camera);
        out.clear();
        out.extend_from_slice(&patches);
        self.frames.retain(|(s, _)| s + keep_ns >= frame_ns);
        for (_, old) in &self.frames {
            for patch in old {
                let v: [f64; 3] = std::array::from_fn(|i| patch.centre_in_world[i] - pc[i]);
                // camera_from_world = R^T
                let z = r[0][2] * v[0] + r[1][2] * v[1] + r[2][2] * v[2];
                let x = r[0][0] * v[0] + r[1][0] * v[1] + r[2][0] * v[2];
                let range = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                let unseen = z <= 0.0 || x.abs() > z * tan_half_fovx;
                if unseen && range <= range_m {
                    out.push(*patch);
                }
            }
        }
        if keep_ns > 0 {
            self.frames.push_back((frame_ns, patches));
        }
    }
}

/// The clearance term's boxes from what its memory holds (`held`: the newest frame's `fresh`
/// patches first): those as they are, the remembered ones merged per voxel of `voxel_m` (never
/// more boxes than `held`, so `out` fits wherever `held` did).
fn merge_remembered(held: &[WorldPatch], fresh: usize, voxel_m: f64, out: &mut Vec<ClearanceBox>) {
    let (newest, remembered) = held.split_at(fresh.min(held.len()));
    out.clear();
    out.extend(newest.iter().map(|&p| ClearanceBox::from(p)));
    let remembered: Vec<ClearanceBox> = remembered.iter().map(|&p| p.into()).collect();
    merge_boxes(&remembered, voxel_m, out);
}

/// The controller: NMPC, obstacles, mission and the latest stamps.
#[derive(Debug)]
pub struct Controller {
    cfg: ControllerConfig,
    nmpc: Nmpc,
    x_ref: Vec<State>,
    u_ref: Input,
    reference: Option<Reference>,
    governor: ReferenceGovernor,
    speed: SpeedGovernor,
    memory: ObstacleMemory,
    clearance_memory: ObstacleMemory,
    /// What the clearance memory holds (with `clearance_memory_s` > 0): the newest frame's
    /// patches first, then the remembered ones.
    clearance_remembered: Vec<WorldPatch>,
    /// The clearance term's obstacles: the newest frame's patches and the remembered ones
    /// merged (`clearance_merge_m`).
    clearance_obstacles: Vec<ClearanceBox>,
    escape: Escape,
    planner: Planner,
    /// The velocity of the last valid state, m/s (the planner's arcs start along it).
    velocity: [f64; 3],
    obstacles: Vec<WorldPatch>,
    cells: Vec<CameraPatch>,
    last_grid_ns: Option<u64>,
    stale_cleared: bool,
    /// Whether the solver has stepped (before that, a mission moves its first guess).
    stepped: bool,
    /// The NMPC's speed bound for the reference now followed, m/s ([`mission_v_max`]).
    v_max_mps: f64,
    /// The grid's rise limit ([`ControllerConfig::grid_rise_mps`]) and the cells it let through.
    grid_rise: GridRise,
    /// The grid after the rise limit (the message's own depths while it is off).
    limited_depth_m: Vec<f32>,
}

/// Errors of the controller's inputs.
#[derive(Debug, thiserror::Error)]
pub enum ControllerError {
    #[error(transparent)]
    Nmpc(#[from] NmpcError),
    #[error("{0}")]
    Input(String),
}

/// Largest camera side the controller accepts, px.
pub const MAX_CAMERA_SIDE_PX: u32 = 8192;

/// `Ok` when `ok`, else the refusal naming the config key, its value and the accepted range.
fn require(
    ok: bool,
    key: &str,
    value: impl std::fmt::Debug,
    expected: &str,
) -> Result<(), ControllerError> {
    if ok {
        Ok(())
    } else {
        Err(ControllerError::Input(format!(
            "{key} = {value:?}: expected {expected}"
        )))
    }
}

/// The controller's own settings (the NMPC checks its own): each key in its documented range.
fn validate_controller_config(cfg: &ControllerConfig) -> Result<(), ControllerError> {
    let within = |v: f64, lo: f64, hi: f64| v >= lo && v <= hi;
    // (key, value, lowest, highest, what the message says is expected)
    #[rustfmt::skip]
    let ranges = [
        ("reference_lead_s", cfg.reference_lead_s, 0.0, 60.0, "0..=60 s (0 = off)"),
        ("reference_lateral_slack_m", cfg.reference_lateral_slack_m, 0.0, 100.0, "0..=100 m (0 = off)"),
        ("memory_s", cfg.memory_s, 0.0, 60.0, "0..=60 s"),
        ("clearance_memory_s", cfg.clearance_memory_s, 0.0, 60.0, "0..=60 s (0 = c's obstacles)"),
        ("clearance_merge_m", cfg.clearance_merge_m, 0.0, 2.0, "0..=2 m (0 = unmerged)"),
        ("memory_range_m", cfg.memory_range_m, 0.0, 100.0, "0..=100 m"),
        ("perception_timeout_s", cfg.perception_timeout_s, 0.0, 60.0, "0..=60 s"),
        ("state_timeout_s", cfg.state_timeout_s, 1e-3, 60.0, "0.001..=60 s"),
        ("speed_bound_ratio", cfg.speed_bound_ratio, 0.0, 100.0, "0..=100 (0 = off)"),
        ("grid_rise_mps", cfg.grid_rise_mps, 0.0, 1000.0, "0..=1000 m/s (0 = off)"),
    ];
    for (key, value, lo, hi, expected) in ranges {
        require(within(value, lo, hi), key, value, expected)?;
    }
    // Below 1 cm a patch's voxel index (position / side) nears i64's range and saturates.
    let merge = cfg.clearance_merge_m;
    require(
        merge == 0.0 || merge >= 0.01,
        "clearance_merge_m",
        merge,
        "0 (unmerged) or 0.01..=2 m",
    )?;
    if let Err((field, value, expected)) = cfg.escape.check() {
        return Err(ControllerError::Input(format!(
            "escape.{field} = {value}: expected {expected}"
        )));
    }
    if let Err((field, value, expected)) = cfg.planner.check() {
        return Err(ControllerError::Input(format!(
            "planner.{field} = {value}: expected {expected}"
        )));
    }
    if let Err((field, value, expected)) = cfg.speed_governor.check() {
        return Err(ControllerError::Input(format!(
            "speed_governor.{field} = {value}: expected {expected}"
        )));
    }
    if let Some(px4) = &cfg.px4 {
        px4.validate().map_err(ControllerError::Input)?;
    }
    let c = &cfg.camera;
    let side_ok = |v: u32| (1..=MAX_CAMERA_SIDE_PX).contains(&v);
    let size = (c.width, c.height);
    require(
        side_ok(c.width) && side_ok(c.height),
        "camera width x height",
        size,
        "1..=8192 px each",
    )?;
    let focal_ok = within(c.fx, 1.0, 1e6) && within(c.fy, 1.0, 1e6);
    require(focal_ok, "camera fx, fy", (c.fx, c.fy), "1..=1e6 px")?;
    let centre_ok = c.cx.is_finite() && c.cy.is_finite();
    require(centre_ok, "camera cx, cy", (c.cx, c.cy), "finite px")
}

impl Controller {
    /// A controller whose solver starts at hover at `x0`.
    pub fn new(cfg: ControllerConfig, x0: &State) -> Result<Self, ControllerError> {
        Nmpc::validate(&cfg.nmpc)?;
        validate_controller_config(&cfg)?;
        let nmpc = Nmpc::new(cfg.nmpc.clone(), x0);
        let n = cfg.nmpc.horizon;
        let u_ref = nmpc.hover_command();
        let capacity = cfg.nmpc.collision.max_patches;
        Ok(Self {
            nmpc,
            x_ref: vec![State::zeros(); n + 1],
            u_ref,
            reference: None,
            governor: ReferenceGovernor::new(cfg.reference_lead_s),
            speed: SpeedGovernor::default(),
            memory: ObstacleMemory::default(),
            clearance_memory: ObstacleMemory::default(),
            clearance_remembered: Vec::with_capacity(capacity),
            clearance_obstacles: Vec::with_capacity(capacity),
            escape: Escape::default(),
            planner: Planner::default(),
            velocity: [0.0; 3],
            obstacles: Vec::with_capacity(capacity),
            cells: Vec::with_capacity(GRID_ROWS * GRID_COLS),
            last_grid_ns: None,
            stale_cleared: false,
            stepped: false,
            v_max_mps: cfg.nmpc.v_max_mps,
            grid_rise: GridRise::default(),
            limited_depth_m: Vec::with_capacity(GRID_ROWS * GRID_COLS),
            cfg,
        })
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The reference the last control step tracked, one state per NMPC node (position,
    /// velocity and attitude set; the rest zero).
    pub fn reference_nodes(&self) -> &[State] {
        &self.x_ref
    }

    /// The solver (predictions, obstacles, collision probabilities of the last step).
    pub fn nmpc(&self) -> &Nmpc {
        &self.nmpc
    }

    /// The NMPC's config with the reference's speed bound ([`mission_v_max`]): a solver
    /// restarted after a failed step keeps the mission's bound.
    /// The gap planner's map and path (empty while the planner is off).
    pub fn planner(&self) -> &Planner {
        &self.planner
    }

    fn nmpc_config(&self) -> NmpcConfig {
        let mut cfg = self.cfg.nmpc.clone();
        cfg.v_max_mps = self.v_max_mps;
        cfg
    }

    /// Sets the speed bound of the reference now followed (never fails: `v_max_mps` is
    /// finite and at least the validated bound or 1 m/s).
    fn bound_speed(&mut self, v_max_mps: f64) {
        self.v_max_mps = v_max_mps;
        let _ = self.nmpc.set_v_max(v_max_mps);
    }

    /// Before the first step, the solver's first guess becomes hover at `p` (as the drone
    /// waits at a mission's start), so every controller given the same messages agrees.
    fn first_guess_at(&mut self, p: [f64; 3]) {
        if self.stepped {
            return;
        }
        let mut x0 = State::zeros();
        x0.fixed_rows_mut::<3>(0).copy_from_slice(&p);
        x0[6] = 1.0;
        self.nmpc = Nmpc::new(self.nmpc_config(), &x0);
        // The obstacles fitted the same capacity before.
        let _ = self.nmpc.set_obstacles(&self.obstacles);
    }

    /// Whether a mission or trajectory has been set (otherwise states get the hover command).
    pub fn has_reference(&self) -> bool {
        self.reference.is_some()
    }

    /// Starts a straight-line mission at `stamp_ns`.
    pub fn set_mission(&mut self, stamp_ns: u64, mission: MissionMsg) {
        self.first_guess_at(mission.start);
        self.bound_speed(mission_v_max(
            &mission,
            self.cfg.speed_bound_ratio,
            self.cfg.nmpc.v_max_mps,
        ));
        self.governor = ReferenceGovernor::new(self.cfg.reference_lead_s);
        self.speed = SpeedGovernor::default();
        self.escape.reset();
        self.planner.reset();
        self.grid_rise.reset();
        self.reference = Some(Reference::Line {
            start_ns: stamp_ns,
            mission,
        });
    }

    /// Follows sampled points from `stamp_ns`.
    pub fn set_trajectory(&mut self, stamp_ns: u64, trajectory: TrajectoryMsg) {
        let Some((p, _)) = trajectory.points.first() else {
            // No points: nothing to follow (the protocol refuses such a message already).
            return;
        };
        self.first_guess_at(*p);
        // A trajectory's speeds are its own: the configured bound.
        self.bound_speed(self.cfg.nmpc.v_max_mps);
        self.reference = Some(Reference::Points {
            start_ns: stamp_ns,
            trajectory,
        });
    }

    /// A perception grid (4 x 7 minimum depths) taken at `frame_ns`: each cell becomes its
    /// fronto-parallel patch, fixed in the world at the frame's camera pose.
    pub fn on_grid(&mut self, frame_ns: u64, grid: &GridMsg) -> Result<(), ControllerError> {
        if (usize::from(grid.rows), usize::from(grid.cols)) != (GRID_ROWS, GRID_COLS) {
            return Err(ControllerError::Input(format!(
                "grid of {} x {} cells, expected {GRID_ROWS} x {GRID_COLS}",
                grid.rows, grid.cols
            )));
        }
        self.limited_depth_m.clear();
        self.limited_depth_m.extend_from_slice(&grid.depth_m);
        self.grid_rise.limit(
            self.cfg.grid_rise_mps,
            self.cfg.perception_timeout_s,
            frame_ns,
            &mut self.limited_depth_m,
        );
        let world = grid_patches_in_world(
            &self.cfg.nmpc.collision.model,
            &self.limited_depth_m,
            &self.cfg.camera,
            (grid.camera_in_world, grid.world_from_camera),
            &mut self.cells,
        );
        self.on_patches(
            frame_ns,
            grid.camera_in_world,
            grid.world_from_camera,
            world,
        )
    }

    /// A frame's obstacles as world patches (in-process perception that is not a grid).
    pub fn on_patches(
        &mut self,
        frame_ns: u64,
        camera_in_world: [f64; 3],
        world_from_camera: [f64; 4],
        patches: Vec<WorldPatch>,
    ) -> Result<(), ControllerError> {
        let tan_half_fovx = f64::from(self.cfg.camera.width) / 2.0 / self.cfg.camera.fx;
        if let Some(Reference::Line { mission, .. }) = &self.reference {
            self.speed
                .on_frame(&self.cfg.speed_governor, &patches, camera_in_world, mission);
            self.escape.on_frame(
                &self.cfg.escape,
                &self.cfg.nmpc.collision.model,
                &patches,
                (camera_in_world, world_from_camera),
                mission,
                self.cfg.reference_lateral_slack_m,
            );
            self.planner.on_frame(
                &self.cfg.planner,
                &self.cfg.nmpc.collision.model,
                &patches,
                (camera_in_world, world_from_camera),
                tan_half_fovx,
                self.velocity,
                mission,
            );
        }
        // Each memory takes the frame and writes what it holds, capped at the NMPC's buffer.
        let (range_m, capacity) = (self.cfg.memory_range_m, self.cfg.nmpc.collision.max_patches);
        let remember = |memory: &mut ObstacleMemory, keep_s: f64, patches, out: &mut Vec<_>| {
            let keep_ns = (keep_s * 1e9).round() as u64;
            memory.deliver(
                frame_ns,
                camera_in_world,
                world_from_camera,
                tan_half_fovx,
                keep_ns,
                range_m,
                patches,
                out,
            );
            out.truncate(capacity);
        };
        let clearance_memory_s = self.cfg.clearance_memory_s;
        if clearance_memory_s > 0.0 {
            let fresh = patches.len();
            let held = &mut self.clearance_remembered;
            remember(
                &mut self.clearance_memory,
                clearance_memory_s,
                patches.clone(),
                held,
            );
            merge_remembered(
                held,
                fresh,
                self.cfg.clearance_merge_m,
                &mut self.clearance_obstacles,
            );
        }
        remember(
            &mut self.memory,
            self.cfg.memory_s,
            patches,
            &mut self.obstacles,
        );
        self.nmpc.set_obstacles(&self.obstacles)?;
        if clearance_memory_s > 0.0 {
            self.nmpc
                .set_clearance_obstacles(&self.clearance_obstacles)?;
        }
        self.last_grid_ns = Some(frame_ns);
        self.stale_cleared = false;
        Ok(())
    }

    /// The command for the state estimate stamped `stamp_ns`: one SQP-RTI step toward the
    /// mission, or hover with the reason in the status bits.
    pub fn on_state(&mut self, stamp_ns: u64, s: &StateMsg) -> CommandMsg {
        let flags = self.perception_flags(stamp_ns);
        let x = state_vector(s);
        if !x.iter().all(|v| v.is_finite()) {
            return self.hover_command(flags | status::INVALID_STATE | status::HOVER_FALLBACK);
        }
        self.velocity = s.v;
        let Some(reference) = &self.reference else {
            return self.hover_command(flags | status::NO_REFERENCE);
        };
        let rate = match reference {
            Reference::Line { .. } => self.speed.scale_at(&self.cfg.speed_governor, stamp_ns),
            Reference::Points { .. } => 1.0,
        };
        let line_t = match reference {
            Reference::Line { start_ns, mission } => self
                .governor
                .advance_at_rate(mission, *start_ns, stamp_ns, s.p, rate),
            Reference::Points { .. } => 0.0,
        };
        let dt = self.cfg.nmpc.dt_s;
        let attitude = match reference {
            Reference::Line { mission, .. } => {
                self.cfg
                    .reference_yaw
                    .attitude_toward(mission.start, mission.goal, s.v)
            }
            Reference::Points { .. } => [1.0, 0.0, 0.0, 0.0],
        };
        // q and -q are one attitude; the cost compares components, so take the measured sign
        // nearer the reference (a heading past 180 deg from it would otherwise look far away).
        let mut x = x;
        let dot: f64 = (0..4).map(|i| x[6 + i] * attitude[i]).sum();
        if dot < 0.0 {
            for i in 6..10 {
                x[i] = -x[i];
            }
        }
        let (shift, speed_lead) = match reference {
            Reference::Line { mission, .. } => (
                lateral_slack_offset(mission, s.p, self.cfg.reference_lateral_slack_m),
                Some((mission.speed_mps, self.cfg.reference_lead_s)),
            ),
            Reference::Points { .. } => ([0.0; 3], None),
        };
        for (j, node) in self.x_ref.iter_mut().enumerate() {
            let t = j as f64 * dt;
            let line = || {
                let (rp, rv) = reference.at(stamp_ns, line_t, t * rate);
                (
                    std::array::from_fn(|i| rp[i] + shift[i]),
                    rv.map(|v| v * rate),
                )
            };
            let (rp, rv) = match speed_lead {
                Some((speed, lead)) if !self.planner.path().is_empty() => {
                    self.planner.reference(s.p, (speed * rate, lead), t, line)
                }
                Some(speed_lead) => self.escape.reference(s.p, speed_lead, t, line),
                None => line(),
            };
            *node = State::zeros();
            node.fixed_rows_mut::<3>(0).copy_from_slice(&rp);
            node.fixed_rows_mut::<3>(3).copy_from_slice(&rv);
            node.fixed_rows_mut::<4>(6).copy_from_slice(&attitude);
        }
        self.solve(&x, flags)
    }

    /// NO_PERCEPTION before the first grid; PERCEPTION_STALE (obstacles dropped once) when the
    /// latest grid is older than the perception timeout.
    fn perception_flags(&mut self, stamp_ns: u64) -> u32 {
        let Some(g) = self.last_grid_ns else {
            return status::NO_PERCEPTION;
        };
        let age = stamp_ns.saturating_sub(g) as f64 * 1e-9;
        if age <= self.cfg.perception_timeout_s {
            return 0;
        }
        if !self.stale_cleared {
            // Never fails: an empty set fits any capacity.
            let _ = self.nmpc.set_obstacles(&[]);
            self.stale_cleared = true;
        }
        status::PERCEPTION_STALE
    }

    /// Hover at the model's hover speed with `flags`.
    fn hover_command(&self, flags: u32) -> CommandMsg {
        CommandMsg {
            rotor_krpm: [self.cfg.nmpc.quadrotor.hover_krpm(); 4],
            status: flags,
            qp_iterations: 0,
            solve_us: 0.0,
            collision_probability: 0.0,
            obstacles: 0,
        }
    }

    /// One SQP-RTI step from `x` toward the filled reference; on NaN or a QP failure, hover and
    /// restart the solver from the measured state (the obstacles stay).
    fn solve(&mut self, x: &State, flags: u32) -> CommandMsg {
        let t0 = Instant::now();
        self.stepped = true;
        let result = self.nmpc.step(x, &self.x_ref, &self.u_ref);
        let solve_us = t0.elapsed().as_secs_f64() * 1e6;
        let max = self.cfg.nmpc.quadrotor.rotor_krpm_max;
        match result {
            Ok(info) => CommandMsg {
                rotor_krpm: std::array::from_fn(|i| info.u0[i].clamp(0.0, max)),
                status: flags | status::SOLVED,
                qp_iterations: info.qp_iterations as u32,
                solve_us: solve_us as f32,
                collision_probability: self
                    .nmpc
                    .collision_probabilities()
                    .first()
                    .copied()
                    .unwrap_or(0.0) as f32,
                obstacles: self.nmpc.obstacles().len() as u32,
            },
            Err(_) => {
                self.nmpc = Nmpc::new(self.nmpc_config(), x);
                if !self.stale_cleared {
                    let _ = self.nmpc.set_obstacles(&self.obstacles);
                }
                CommandMsg {
                    solve_us: solve_us as f32,
                    ..self.hover_command(flags | status::HOVER_FALLBACK)
                }
            }
        }
    }

    /// The command sent when no state arrived within the state timeout.
    pub fn stale_state_command(&self) -> CommandMsg {
        CommandMsg {
            rotor_krpm: [self.cfg.nmpc.quadrotor.hover_krpm(); 4],
            status: status::STALE_STATE | status::HOVER_FALLBACK,
            qp_iterations: 0,
            solve_us: 0.0,
            collision_probability: 0.0,
            obstacles: self.nmpc.obstacles().len() as u32,
        }
    }
}
