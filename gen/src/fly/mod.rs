//! Closed-loop flights (`depthgen fly`): MuJoCo plant on its 2 ms step with the motor lag, the
//! collision-aware NMPC at 100 Hz on the true state, the camera rendered offscreen at its rate,
//! perception -> obstacle patches stamped with the frame's camera pose -> NMPC after a latency.
//! Each flight ends in success (goal reached, no contact), collision (any contact; which geom)
//! or timeout (no progress for 5 s, or the time limit).

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::readout::GridReadout;
use depthgen_deploy::collision::risk::GridRisk;
use depthgen_deploy::collision::smooth::CameraMount;
use depthgen_deploy::nmpc::{Nmpc, NmpcConfig};
use depthgen_deploy::runtime::ReferenceYaw;
use depthgen_deploy::runtime::escape::EscapeConfig;
use depthgen_deploy::runtime::planner::PlannerConfig;
use depthgen_deploy::runtime::speed::SpeedGovernorConfig;
use serde::{Deserialize, Serialize};

use crate::GenError;
use crate::config::CameraConfig;
use crate::sequence::mix_seed;
use crate::world::{Family, ForestConfig, SceneOptions, World};

mod link;
mod pictures;
mod pilot;
mod record;
pub mod recording;
pub mod report;
mod sensing;
pub mod shards;
mod writer;

use crate::controller::BodyState;
use crate::drone;
use crate::plant::{Plant, PlantSetup};
use depthgen_datasets::Imu;
pub use link::ControllerChoice;
use mujoco_rs::prelude::MjModel;
use pilot::Pilot;
use record::{FlightLog, Judge, Verdict};
use recording::{FlightRecorder, FrameState};
pub use report::wilson_interval;
use sensing::Sensing;
use writer::FlightWriter;
pub use writer::flight_topics;

/// What the NMPC sees of the world.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PerceptionMode {
    /// No collision term: the tracking-only baseline.
    None,
    /// The 4 x 7 grid of the rendered exact depth, through the label code.
    Oracle,
    /// The full rendered depth, min-pooled into `depth_block_px` blocks: the upper bound.
    Depth,
    /// A trained model (run folder), through a [`Perception`] the caller supplies.
    Run(String),
}

impl PerceptionMode {
    /// The name used in tables and file names.
    pub fn name(&self) -> String {
        match self {
            PerceptionMode::None => "none".into(),
            PerceptionMode::Oracle => "oracle".into(),
            PerceptionMode::Depth => "depth".into(),
            PerceptionMode::Run(dir) => format!("run:{dir}"),
        }
    }
}

impl std::str::FromStr for PerceptionMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" => Ok(Self::None),
            "oracle" => Ok(Self::Oracle),
            "depth" => Ok(Self::Depth),
            _ => match s.strip_prefix("run:") {
                Some(dir) if !dir.is_empty() => Ok(Self::Run(dir.to_string())),
                _ => Err(format!(
                    "unknown perception '{s}' (expected none, oracle, depth or run:DIR)"
                )),
            },
        }
    }
}

/// Everything that defines a set of flights (recorded in every output).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlyConfig {
    pub family: Family,
    pub forest: ForestConfig,
    /// Cruise speed of the reference, m/s (0.5..=5).
    pub speed_mps: f64,
    /// Distance from start to goal along x, m (0: the world's length minus 3.5 m).
    pub goal_distance_m: f64,
    /// Flight altitude, m.
    pub altitude_m: f64,
    /// Goal reached within this distance, m.
    pub goal_radius_m: f64,
    /// Time limit beyond the reference's arrival, s.
    pub extra_time_s: f64,
    /// Timeout when the distance to the goal has not shrunk by 0.1 m for this long, s.
    pub stall_s: f64,
    /// The render camera (its rate is the perception rate; default 30 Hz, 136 x 240).
    pub camera: CameraConfig,
    /// Perception latency: a frame's obstacles reach the NMPC this long after it, s.
    pub latency_s: f64,
    /// Obstacles of past frames that have left the camera's view are kept this long (and within
    /// `memory_range_m` of the drone), s; 0 = the latest frame only (the thesis', and the
    /// default: remembered patches hold the drone off gaps it has already passed).
    pub memory_s: f64,
    pub memory_range_m: f64,
    /// The clearance term's memory (`nmpc.clearance`), s: patches that left the view stay for
    /// the distance term only; 0 = the same obstacles as c (default 0.5).
    pub clearance_memory_s: f64,
    /// The clearance memory's remembered patches merged per voxel of this side, m (0 =
    /// unmerged; never more clearance than the raw patches, `deploy::collision::merge`).
    pub clearance_merge_m: f64,
    /// Reference governor: the line reference stays at most this many seconds (of the mission
    /// speed) ahead of the drone; 0 = off, the thesis' reference that runs on regardless.
    pub reference_lead_s: f64,
    /// The heading the reference attitude asks for: `world-x` (the thesis', the default) or
    /// `velocity` (toward the drone's horizontal velocity: the camera looks where it swerves to).
    #[serde(skip_serializing_if = "ReferenceYaw::is_world_x")]
    pub reference_yaw: ReferenceYaw,
    /// Lateral slack of the line reference, m: the reference stays at most this far nearer the
    /// line than the drone (0 = off, the thesis' reference on the line; default 0.25).
    pub reference_lateral_slack_m: f64,
    /// The escape direction (not in the thesis): where the newest frame closes the way along
    /// the reference, it steers toward the nearest gap (`aim_m` 0 = off, the default: it
    /// lowered the 2 m tuning worlds' success, docs/tuning-notes.md, "What limits the system").
    pub escape: EscapeConfig,
    /// The gap planner (not in the thesis; `horizon_m` 0 = off, the default): the reference
    /// follows a path planned through a map of the frames' obstacles (`deploy::runtime::planner`).
    #[serde(default, skip_serializing_if = "PlannerConfig::is_off")]
    pub planner: PlannerConfig,
    /// The speed governor (not in the thesis; `headway_s` 0 = off): above its floor (2 m/s) the
    /// reference slows while an obstacle stands in the corridor ahead (`deploy::runtime::speed`).
    pub speed_governor: SpeedGovernorConfig,
    /// The NMPC's per-axis speed bound as a multiple of the mission speed (not in the thesis;
    /// 0 = off, `nmpc.v_max_mps`; `deploy::runtime::ControllerConfig::speed_bound_ratio`).
    pub speed_bound_ratio: f64,
    /// The grid's rise limit, m/s (not in the thesis; 0 = off, the default): a cell's depth
    /// falls at once and rises at most this fast (`deploy::runtime::grid_rise`).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub grid_rise_mps: f64,
    /// Block size of the `depth` mode's min-pooling, px.
    pub depth_block_px: u32,
    /// Gaussian noise on the state the NMPC sees (position m, velocity m/s); 0 = exact.
    pub state_noise: [f64; 2],
    /// `run:` modes: read each cell's depth as this lower quantile of the model's bin
    /// distribution (0 < q < 1) instead of its expectation (absent = the expectation, as
    /// trained): a cell with some probability of being near stays near.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub grid_quantile: Option<f64>,
    pub physics_dt_s: f64,
    pub control_hz: f64,
    pub nmpc: NmpcConfig,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}

impl FlyConfig {
    /// How `run:` modes read their grid off the model (validated with the config).
    pub fn grid_readout(&self) -> GridReadout {
        GridReadout::from_quantile(self.grid_quantile).unwrap_or_default()
    }
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            family: Family::Forest,
            // The benchmark's spacing (docs/tuning-notes.md): at 3 m the oracle flies 100% of the
            // evaluation worlds, at 2.5 m 92%, at 2 m (the generator's default) 16%.
            forest: ForestConfig {
                spacing_m: 3.0,
                ..ForestConfig::default()
            },
            speed_mps: 2.0,
            goal_distance_m: 0.0,
            altitude_m: 1.5,
            goal_radius_m: 1.0,
            extra_time_s: 15.0,
            stall_s: 5.0,
            camera: CameraConfig {
                width: 240,
                height: 136,
                fovy_deg: 60.0,
                rate_hz: 30.0,
                position_m: [0.12, 0.0, 0.0],
            },
            latency_s: 1.0 / 30.0,
            memory_s: depthgen_deploy::runtime::DEFAULT_MEMORY_S,
            memory_range_m: 3.0,
            clearance_memory_s: depthgen_deploy::runtime::DEFAULT_CLEARANCE_MEMORY_S,
            clearance_merge_m: depthgen_deploy::runtime::DEFAULT_CLEARANCE_MERGE_M,
            reference_lead_s: depthgen_deploy::runtime::DEFAULT_REFERENCE_LEAD_S,
            reference_yaw: ReferenceYaw::WorldX,
            reference_lateral_slack_m: depthgen_deploy::runtime::DEFAULT_REFERENCE_LATERAL_SLACK_M,
            escape: EscapeConfig::default(),
            planner: PlannerConfig::default(),
            speed_governor: SpeedGovernorConfig::default(),
            speed_bound_ratio: depthgen_deploy::runtime::DEFAULT_SPEED_BOUND_RATIO,
            grid_rise_mps: 0.0,
            depth_block_px: 12,
            state_noise: [0.0, 0.0],
            grid_quantile: None,
            physics_dt_s: 0.002,
            control_hz: 100.0,
            nmpc: NmpcConfig::default(),
        }
    }
}

/// `Ok` when `ok`, else the refusal naming the fly setting `key`, its value and what it expects.
fn require(
    ok: bool,
    key: &str,
    value: impl std::fmt::Display,
    expected: &str,
) -> Result<(), GenError> {
    match ok {
        true => Ok(()),
        false => Err(GenError::Plan(format!(
            "invalid fly setting {key} = {value}: expected {expected}"
        ))),
    }
}

impl FlyConfig {
    /// Range checks before any work; errors name the key.
    pub fn validate(&self) -> Result<(), GenError> {
        self.validate_world()?;
        self.validate_camera()?;
        self.validate_loop()?;
        Nmpc::validate(&self.nmpc).map_err(|e| GenError::Plan(e.to_string()))
    }

    /// The mission and the forest: speed, spacing, size, altitude, time limits.
    fn validate_world(&self) -> Result<(), GenError> {
        let forest = &self.forest;
        let (speed, spacing) = (self.speed_mps, forest.spacing_m);
        require((0.5..=5.0).contains(&speed), "speed", speed, "0.5..=5 m/s")?;
        let spacing_ok = (1.5..=3.0).contains(&spacing) || self.family != Family::Forest;
        require(spacing_ok, "spacing", spacing, "1.5..=3 m")?;
        let (length, width) = (forest.length_m, forest.width_m);
        require(
            (10.0..=200.0).contains(&length),
            "forest.length_m",
            length,
            "10..=200 m",
        )?;
        require(
            (3.0..=50.0).contains(&width),
            "forest.width_m",
            width,
            "3..=50 m",
        )?;
        let altitude = self.altitude_m;
        require(
            (0.5..=3.0).contains(&altitude),
            "altitude_m",
            altitude,
            "0.5..=3 m",
        )?;
        let times = [self.extra_time_s, self.stall_s, self.goal_radius_m];
        require(
            times.iter().all(|v| (0.1..=600.0).contains(v))
                && (0.0..=1000.0).contains(&self.goal_distance_m),
            "extra_time_s / stall_s / goal_radius_m / goal_distance_m",
            format!("{times:?} / {}", self.goal_distance_m),
            "0.1..=600 each, goal distance 0..=1000 m",
        )
    }

    /// The render camera: rate, size, field of view and mount.
    fn validate_camera(&self) -> Result<(), GenError> {
        let c = &self.camera;
        require(
            (1.0..=120.0).contains(&c.rate_hz),
            "camera rate",
            c.rate_hz,
            "1..=120 Hz",
        )?;
        require(
            (16..=1920).contains(&c.width) && (16..=1080).contains(&c.height),
            "camera size",
            format!("{}x{}", c.width, c.height),
            "16..=1920 x 16..=1080",
        )?;
        require(
            (10.0..=120.0).contains(&c.fovy_deg) && c.position_m.iter().all(|v| v.abs() <= 1.0),
            "camera",
            format!("fovy {} deg, position {:?}", c.fovy_deg, c.position_m),
            "fovy 10..=120 deg, position within 1 m of the body",
        )
    }

    /// The loop: latency, memory, reference lead, depth pooling, state noise, physics and
    /// control rates.
    /// The line reference's options: the escape, the planner, the speed governor and bound.
    fn validate_reference_options(&self) -> Result<(), GenError> {
        if let Err((field, value, expected)) = self.escape.check() {
            require(false, &format!("escape.{field}"), value, expected)?;
        }
        if let Err((field, value, expected)) = self.planner.check() {
            require(false, &format!("planner.{field}"), value, expected)?;
        }
        if let Err((field, value, expected)) = self.speed_governor.check() {
            require(false, &format!("speed_governor.{field}"), value, expected)?;
        }
        let bound = self.speed_bound_ratio;
        require(
            (0.0..=100.0).contains(&bound),
            "speed_bound_ratio",
            bound,
            "0..=100 (0 = off)",
        )?;
        let rise = self.grid_rise_mps;
        require(
            (0.0..=1000.0).contains(&rise),
            "grid_rise_mps",
            rise,
            "0..=1000 m/s (0 = off)",
        )
    }

    fn validate_loop(&self) -> Result<(), GenError> {
        require(
            (0.0..=1.0).contains(&self.latency_s),
            "latency",
            self.latency_s,
            "0..=1 s",
        )?;
        require(
            (0.0..=10.0).contains(&self.memory_s) && (0.0..=20.0).contains(&self.memory_range_m),
            "memory_s / memory_range_m",
            format!("{} / {}", self.memory_s, self.memory_range_m),
            "0..=10 s and 0..=20 m",
        )?;
        require(
            (0.0..=10.0).contains(&self.clearance_memory_s),
            "clearance_memory_s",
            self.clearance_memory_s,
            "0..=10 s",
        )?;
        // Below 1 cm the voxel index of a patch (its position / side) nears i64's range and
        // saturates: distinct patches would collapse into one box.
        let merge = self.clearance_merge_m;
        require(
            merge == 0.0 || (0.01..=2.0).contains(&merge),
            "clearance_merge_m",
            merge,
            "0 (unmerged) or 0.01..=2 m",
        )?;
        let slack = self.reference_lateral_slack_m;
        require(
            (0.0..=10.0).contains(&slack),
            "reference_lateral_slack_m",
            slack,
            "0..=10 m (0 = off)",
        )?;
        let lead = self.reference_lead_s;
        require(
            (0.0..=60.0).contains(&lead),
            "reference_lead_s",
            lead,
            "0..=60 s (0 = off)",
        )?;
        self.validate_reference_options()?;
        let block = self.depth_block_px;
        require((1..=64).contains(&block), "depth_block_px", block, "1..=64")?;
        let noise = self.state_noise;
        let noise_ok = noise.iter().all(|s| (0.0..=1.0).contains(s));
        require(noise_ok, "state_noise", format!("{noise:?}"), "0..=1 each")?;
        let quantile = self.grid_quantile;
        let quantile_ok = GridReadout::from_quantile(quantile).is_ok();
        require(
            quantile_ok,
            "grid_quantile",
            format!("{quantile:?}"),
            "0 < q < 1",
        )?;
        let dt = self.physics_dt_s;
        require(dt > 0.0 && dt <= 0.01, "physics_dt_s", dt, "(0, 0.01] s")?;
        let control_steps = 1.0 / (self.control_hz * dt);
        require(
            control_steps >= 1.0 && (control_steps - control_steps.round()).abs() < 1e-9,
            "control_hz",
            self.control_hz,
            "a rate whose period is a whole number of physics steps",
        )
    }
}

impl FlyConfig {
    /// This config with one tunable setting set (`depthgen fly --sweep`): `qc` (Q_c), `corridor`
    /// and `depth` (the smoothing scales, m), `width` and `height` (the NMPC's corridor, m), `lead` (reference lead, s), `slack` (lateral slack,
    /// m), `quantile`, `ttc0` (the NMPC's TTC0 of eq. 4.4, s), `qv` (Q_v of the view term) and
    /// `view_angle` (its half angle, deg), the clearance term's `qd`, `clearance` (R, m),
    /// `thickness` (m) and `brake` (0 / 1: its braking gradient), `qvel` (Q of the velocity,
    /// every axis), `vmax` (the NMPC's per-axis speed bound, m/s), `speed_bound` (that bound as a multiple of
    /// the mission speed), `grid_rise` (the grid's rise limit, m/s), the memories, the speed governor's, the escape's and the planner's
    /// (`planner`: its horizon, m, 0 = off; `planner_clearance`, `planner_soft`,
    /// `planner_proximity`, `planner_lateral`, `planner_unknown`, `planner_switch`, `planner_corridor`, `planner_depth`, `planner_hard`; `planner_arcs` 0 / 1 for the arcs, with
    /// `planner_accel`, `planner_slow` and `planner_turn`) keys; None for another.
    pub fn with_tuned(&self, key: &str, value: f64) -> Option<FlyConfig> {
        let mut c = self.clone();
        match key {
            "qc" => c.nmpc.collision.weight = value,
            "corridor" => c.nmpc.collision.smoothing.corridor_m = value,
            "width" => c.nmpc.collision.model.width_m = value,
            "height" => c.nmpc.collision.model.height_m = value,
            "qd" => c.nmpc.clearance.weight = value,
            "clearance" => c.nmpc.clearance.radius_m = value,
            "thickness" => c.nmpc.clearance.thickness_m = value,
            "brake" => c.nmpc.clearance.brake_gradient = value != 0.0,
            "qvel" => c.nmpc.q_velocity = [value; 3],
            "vmax" => c.nmpc.v_max_mps = value,
            "speed_bound" => c.speed_bound_ratio = value,
            "grid_rise" => c.grid_rise_mps = value,
            "clearance_memory" => c.clearance_memory_s = value,
            "merge" => c.clearance_merge_m = value,
            "depth" => c.nmpc.collision.smoothing.depth_m = value,
            "lead" => c.reference_lead_s = value,
            "slack" => c.reference_lateral_slack_m = value,
            "ttc0" => c.nmpc.collision.model.ttc0_s = value,
            "qv" => c.nmpc.view.weight = value,
            "view_angle" => c.nmpc.view.half_angle_deg = value,
            "headway" => c.speed_governor.headway_s = value,
            "min_speed" => c.speed_governor.min_speed_mps = value,
            "governor_corridor" => c.speed_governor.corridor_half_m = value,
            "governor_rise" => c.speed_governor.rise_per_s = value,
            "escape_aim" => c.escape.aim_m = value,
            "escape_open" => c.escape.open_m = value,
            "escape_gap" => c.escape.min_gap_deg = value,
            "escape_angle" => c.escape.max_angle_deg = value,
            "planner" => c.planner.horizon_m = value,
            "planner_clearance" => c.planner.clearance_m = value,
            "planner_soft" => c.planner.soft_m = value,
            "planner_proximity" => c.planner.proximity_weight = value,
            "planner_lateral" => c.planner.lateral_weight = value,
            "planner_unknown" => c.planner.unknown_weight = value,
            "planner_switch" => c.planner.switch_weight = value,
            "planner_corridor" => c.planner.corridor_half_m = value,
            "planner_depth" => c.planner.depth_m = value,
            "planner_hard" => c.planner.hard_m = value,
            "planner_arcs" => c.planner.arcs = value != 0.0,
            "planner_accel" => c.planner.lateral_accel_mps2 = value,
            "planner_slow" => c.planner.slow_weight = value,
            "planner_turn" => c.planner.turn_weight = value,
            "quantile" => c.grid_quantile = Some(value),
            _ => return None,
        }
        Some(c)
    }
}

/// A perception model the caller supplies (the `run:DIR` mode): one rendered frame in, the
/// coarse grid (row-major 4 x 7, m) of that frame out. Frames arrive in time order.
pub trait Perception {
    fn grid(&mut self, rgb: &[u8], width: u32, height: u32) -> Result<[f32; 28], String>;
}

/// How a flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Outcome {
    Success,
    Collision,
    Timeout,
}

/// One flight's result (deterministic: no wall-clock figures).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlightResult {
    pub world: u32,
    pub world_seed: u64,
    pub perception: String,
    pub outcome: Outcome,
    /// The geom touched, for collisions.
    pub contact_geom: Option<String>,
    pub time_s: f64,
    pub path_length_m: f64,
    pub mean_speed_mps: f64,
    pub max_speed_mps: f64,
    /// Smallest distance from the body centre to any surface (world geometry), m; contact
    /// happens below about the drone's radius, 0.3 m.
    pub min_clearance_m: f64,
    /// The controller's collision probability c over the control steps; `None` where the link
    /// does not carry it (`--controller px4`: PX4 returns only the motor command).
    pub mean_c: Option<f64>,
    pub max_c: Option<f64>,
    /// Frames whose oracle grid put an obstacle in the corridor nearer than the exact depth
    /// (grid-based distance short of the exact one), and by how much on average, m.
    pub grid_short_frames: u32,
    pub grid_frames: u32,
    pub grid_short_mean_m: f64,
    /// `run:` modes: the model's grid against the oracle grid of the same frames, in the
    /// corridor cells (missed obstacles by true depth, phantoms by predicted depth).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub learned_grid: Option<GridRisk>,
}

/// Wall-clock figures of one flight (kept apart: they differ between runs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FlightTiming {
    /// NMPC solve time per control step, µs.
    pub solve_us: Vec<f64>,
    /// State sent to command received (the solve plus, for cfmpc, the UDP round trip), µs.
    pub link_us: Vec<f64>,
    /// `run:` modes: the model's time per camera frame (image in, grid out), µs.
    #[serde(default)]
    pub perception_us: Vec<f64>,
    pub wall_s: f64,
    /// CPU time of the flight's own thread over the flight, s (Linux; 0 elsewhere): beside
    /// `wall_s` it shows how much of the wall clock the machine gave the flight (steal time and
    /// other tenants show as a ratio below 1).
    #[serde(default)]
    pub cpu_s: f64,
    pub sim_s: f64,
}

/// CPU seconds the calling thread has used (utime + stime of `/proc/thread-self/stat`, in
/// Linux's 100 Hz ticks); `None` where the file is not there.
pub fn thread_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let (_, rest) = stat.rsplit_once(')')?;
    let mut fields = rest.split_whitespace().skip(11);
    let utime: u64 = fields.next()?.parse().ok()?;
    let stime: u64 = fields.next()?.parse().ok()?;
    Some((utime + stime) as f64 / 100.0)
}

/// The world seed of flight `index` for `seed` (a hash: neighbouring seeds share no world).
pub fn flight_world_seed(seed: u64, index: u32) -> u64 {
    mix_seed(seed, 0xF1 << 32 | u64::from(index))
}

/// The world of flight `index` for `seed`.
pub fn flight_world(cfg: &FlyConfig, seed: u64, index: u32) -> World {
    world_of_seed(cfg, flight_world_seed(seed, index))
}

/// The flight world of `world_seed` (a recorded flight's map is redrawn from it).
pub fn world_of_seed(cfg: &FlyConfig, world_seed: u64) -> World {
    match cfg.family {
        Family::Forest => World::forest(world_seed, &cfg.forest, 1.0),
        family => World::generate(world_seed, family, &crate::config::WorldConfig::default()),
    }
}

/// Start and goal: along x through the world's middle (y moved to free space).
fn start_and_goal(cfg: &FlyConfig, world: &World) -> ([f64; 3], [f64; 3]) {
    let [lx, ly, _] = world.size;
    let z = cfg.altitude_m;
    let x0 = 1.5f64.min(lx / 4.0);
    let free_y = |x: f64| {
        (0..40)
            .map(|i| {
                let k = f64::from(i);
                ly / 2.0
                    + if i % 2 == 0 {
                        k / 2.0
                    } else {
                        -(k + 1.0) / 2.0
                    } * 0.25
            })
            .find(|&y| y > 0.5 && y < ly - 0.5 && world.sdf([x, y, z]) > 0.8)
            .unwrap_or(ly / 2.0)
    };
    let length = if cfg.goal_distance_m > 0.0 {
        cfg.goal_distance_m
    } else {
        lx - x0 - 2.0
    };
    let x1 = (x0 + length).min(lx - 1.0);
    ([x0, free_y(x0), z], [x1, free_y(x1), z])
}

/// How many of the flown worlds (each world seed once) any controller could pass: a path at
/// the flight altitude from the start to the goal keeping the drone's radius from every
/// surface ([`crate::passage::has_passage`]). `None` outside the forest family, where obstacles
/// do not all span the altitude and the plane's search is no bound.
pub fn passable_worlds(cfg: &FlyConfig, world_seeds: &[u64]) -> Option<PassableWorlds> {
    if cfg.family != Family::Forest {
        return None;
    }
    let mut seeds = world_seeds.to_vec();
    seeds.sort_unstable();
    seeds.dedup();
    let passable = seeds
        .iter()
        .filter(|&&seed| {
            let world = world_of_seed(cfg, seed);
            let ends = start_and_goal(cfg, &world);
            let found =
                crate::passage::has_passage(&world, ends, drone::DRONE_RADIUS_M, cfg.goal_radius_m);
            found == Some(true)
        })
        .count();
    Some(PassableWorlds {
        passable,
        of: seeds.len(),
        clearance_m: drone::DRONE_RADIUS_M,
    })
}

/// The ceiling of a world set's success rate: `passable` of `of` worlds have a path keeping
/// `clearance_m` from every surface.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PassableWorlds {
    pub passable: usize,
    pub of: usize,
    pub clearance_m: f64,
}

/// Output files of one flight (None: nothing written).
#[derive(Debug, Clone, Copy)]
pub struct FlightOutputs<'a> {
    pub mcap: Option<&'a Path>,
    pub png: Option<&'a Path>,
    /// `fly --record`: the flight as a dataset sequence (flights with a camera only).
    pub record: Option<recording::RecordTarget<'a>>,
}

/// Flies one world in closed loop: each physics step runs the stages in order (plant half-step,
/// contact and outcome, perception, deliveries, control, actuation), as MuJoCo's own
/// `mj_step1` / controls / `mj_step2` split.
#[allow(clippy::too_many_arguments)]
pub fn fly_one(
    cfg: &FlyConfig,
    seed: u64,
    index: u32,
    mode: &PerceptionMode,
    perception: Option<&mut dyn Perception>,
    outputs: FlightOutputs<'_>,
    metadata: &BTreeMap<String, String>,
    controller: &ControllerChoice,
) -> Result<(FlightResult, FlightTiming), GenError> {
    let wall = Instant::now();
    let cpu_before = thread_cpu_s();
    let world = flight_world(cfg, seed, index);
    let (start, goal) = start_and_goal(cfg, &world);
    let scene_xml = scene_xml(cfg, &world);
    let model = MjModel::from_xml_string(&scene_xml)
        .map_err(|e| GenError::Mujoco(format!("loading the flight scene: {e}")))?;
    let plant = flight_plant(&model, cfg, mode, start)?;
    let camera = PinholeCamera::from_fovy(cfg.camera.width, cfg.camera.height, cfg.camera.fovy_deg);
    // The NMPC sees from where the render camera is.
    let mount = CameraMount {
        position_in_body_m: cfg.camera.position_m,
    };
    let mut sensing = Sensing::new(cfg, mode, perception, camera, mount)?;
    if outputs.png.is_some() {
        sensing = sensing.keep_snapshots();
    }
    let pilot = Pilot::new(
        cfg,
        flight_nmpc(cfg, mode, mount),
        camera,
        (start, goal),
        (seed, index),
        controller,
    )?;
    let writer = outputs
        .mcap
        .map(|path| FlightWriter::create(path, &world, (start, goal), body_from_camera(cfg)))
        .transpose()?;
    let recorder = open_recorder(outputs.record, cfg, mode, camera)?;
    let mut flight = Flight {
        world: &world,
        plant,
        sensing,
        pilot,
        writer,
        recorder,
        log: FlightLog::new(start),
        judge: Judge::new(cfg, start, goal),
    };
    let dt_ns = (cfg.physics_dt_s * 1e9).round() as u64;
    let (outcome, contact_geom, time_s) = flight.run(dt_ns)?;
    let verdict = Verdict {
        world: index,
        world_seed: world.seed,
        perception: mode.name(),
        outcome,
        contact_geom,
        time_s,
    };
    let closing = FlightClosing {
        metadata,
        scene_xml,
        png: outputs.png,
        ends: (start, goal),
        camera,
    };
    let (result, mut timing) = flight.finish(verdict, closing)?;
    timing.wall_s = wall.elapsed().as_secs_f64();
    timing.cpu_s = thread_cpu_s()
        .zip(cpu_before)
        .map_or(0.0, |(after, before)| after - before);
    timing.sim_s = time_s;
    Ok((result, timing))
}

/// What closing a flight's outputs needs beside the flight itself.
struct FlightClosing<'a> {
    metadata: &'a BTreeMap<String, String>,
    scene_xml: String,
    png: Option<&'a Path>,
    ends: ([f64; 3], [f64; 3]),
    camera: PinholeCamera,
}

/// Everything a flight's step loop drives (built by [`fly_one`], taken apart at the end).
struct Flight<'w, 'm, 'p, 'r> {
    world: &'w World,
    plant: Plant<'m>,
    sensing: Sensing<'p>,
    pilot: Pilot,
    writer: Option<FlightWriter>,
    recorder: Option<FlightRecorder<'r>>,
    log: FlightLog,
    judge: Judge,
}

impl Flight<'_, '_, '_, '_> {
    /// Steps until the flight ends: the outcome, the geom touched and the simulated time, s.
    fn run(&mut self, dt_ns: u64) -> Result<(Outcome, Option<String>, f64), GenError> {
        let mut step = 0u64;
        loop {
            if let Some((outcome, geom)) = self.step(step, step * dt_ns)? {
                return Ok((outcome, geom, (step * dt_ns) as f64 * 1e-9));
            }
            step += 1;
        }
    }

    /// The flight's result, and its outputs closed: the MCAP with the result in its metadata,
    /// the recorded sequence, the pictures; the timings the pilot and perception measured.
    fn finish(
        self,
        verdict: Verdict,
        closing: FlightClosing<'_>,
    ) -> Result<(FlightResult, FlightTiming), GenError> {
        let mut sensing = self.sensing;
        let result = self.log.result(verdict, sensing.check, sensing.risk);
        if let Some(w) = self.writer {
            w.finish(with_result(closing.metadata, &result))?;
        }
        if let Some(r) = self.recorder {
            r.finish(&result, closing.scene_xml)?;
        }
        if let Some(png) = closing.png {
            let (start, goal) = &closing.ends;
            let picture = (self.world, (start, goal), self.log.path.as_slice());
            save_flight_pictures(png, picture, &sensing, closing.camera, &result)?;
        }
        let mut timing = self.pilot.timing;
        timing.perception_us = std::mem::take(&mut sensing.perception_us);
        Ok((result, timing))
    }

    /// One physics step: the contact and outcome checks, then the camera, control and IMU
    /// stages; the outcome (and the geom touched) once the flight has ended.
    fn step(
        &mut self,
        step: u64,
        time_ns: u64,
    ) -> Result<Option<(Outcome, Option<String>)>, GenError> {
        self.plant.begin_step();
        if let Some(geom) = self.plant.contact() {
            return Ok(Some((Outcome::Collision, geom)));
        }
        let state = self.plant.body();
        self.log.clearance(self.world.sdf(state.p.into()));
        if let Some(outcome) = self.judge.judge(state.p.into(), time_ns as f64 * 1e-9) {
            return Ok(Some((outcome, None)));
        }
        self.camera_stage(step, time_ns, &state)?;
        let control_step = self.pilot.is_due(step);
        if control_step {
            self.control_stage(step, time_ns, &state)?;
        }
        self.plant.end_step();
        if let (true, Some(r)) = (control_step, self.recorder.as_mut()) {
            let (accel, gyro) = self.plant.imu();
            r.imu(time_ns, &Imu { accel, gyro })?;
        }
        Ok(None)
    }

    /// A camera frame when one is due (rendered, recorded), and the perception deliveries.
    fn camera_stage(&mut self, step: u64, time_ns: u64, state: &BodyState) -> Result<(), GenError> {
        let sensed =
            self.sensing
                .sense(step, time_ns, &mut self.plant, state, self.writer.as_mut())?;
        if let (true, Some(r)) = (sensed, self.recorder.as_mut()) {
            record_frame(r, &self.sensing, &self.pilot, self.world, (time_ns, state))?;
        }
        let pilot = &mut self.pilot;
        self.sensing.deliver_due(step, |d| pilot.deliver(d))
    }

    /// The NMPC's command on the rotors (and in the recording).
    fn control_stage(
        &mut self,
        step: u64,
        time_ns: u64,
        state: &BodyState,
    ) -> Result<(), GenError> {
        let cmd =
            self.pilot
                .control((step, time_ns), state, &mut self.log, self.writer.as_mut())?;
        self.plant.command(cmd.rotor_krpm);
        if let Some(r) = self.recorder.as_mut() {
            r.motors(time_ns, &self.plant.motors(cmd.rotor_krpm))?;
        }
        Ok(())
    }
}

/// The dataset recorder of `--record` (flights with a camera only).
fn open_recorder<'a>(
    target: Option<recording::RecordTarget<'a>>,
    cfg: &FlyConfig,
    mode: &PerceptionMode,
    camera: PinholeCamera,
) -> Result<Option<FlightRecorder<'a>>, GenError> {
    match target {
        Some(target) if Sensing::renders(mode) => {
            Ok(Some(FlightRecorder::create(target, cfg, camera)?))
        }
        _ => Ok(None),
    }
}

/// The flight's top-down, axes and (`run:` modes) grid pictures beside `png`.
fn save_flight_pictures(
    png: &Path,
    (world, ends, path): (&World, (&[f64; 3], &[f64; 3]), &[pictures::PathSample]),
    sensing: &Sensing<'_>,
    camera: PinholeCamera,
    result: &FlightResult,
) -> Result<(), GenError> {
    pictures::save_pictures(png, world, ends, path, result)?;
    let size = (camera.width as usize, camera.height as usize);
    pictures::save_grid_picture(png, &sensing.grid_picture_frames(), size, result)
}

/// The drone level at `start`, with a renderer when the mode uses the camera.
fn flight_plant<'m>(
    model: &'m MjModel,
    cfg: &FlyConfig,
    mode: &PerceptionMode,
    start: [f64; 3],
) -> Result<Plant<'m>, GenError> {
    let setup = PlantSetup {
        start_p: start,
        start_q: [1.0, 0.0, 0.0, 0.0],
        physics_dt_s: cfg.physics_dt_s,
        render: Sensing::renders(mode).then_some((cfg.camera.width, cfg.camera.height)),
    };
    Plant::new(model, &cfg.nmpc.quadrotor, setup)
}

/// The flight's MCAP metadata: the run's, with the flight's result.
fn with_result(
    metadata: &BTreeMap<String, String>,
    result: &FlightResult,
) -> BTreeMap<String, String> {
    let mut meta = metadata.clone();
    meta.insert(
        "result".into(),
        serde_json::to_string(result).unwrap_or_default(),
    );
    meta
}

/// The flight scene (world + drone + camera) as MJCF.
fn scene_xml(cfg: &FlyConfig, world: &World) -> String {
    let (body, top) = drone::drone_mjcf(&cfg.nmpc.quadrotor, &cfg.camera);
    world.scene_mjcf(&SceneOptions {
        timestep_s: cfg.physics_dt_s,
        offwidth: cfg.camera.width,
        offheight: cfg.camera.height,
        worldbody_extra: body,
        top_level_extra: top,
    })
}

/// Where the render camera sits on the body (its optical frame: x right, y down, z ahead).
fn body_from_camera(cfg: &FlyConfig) -> depthgen_datasets::writer::Transform {
    let rotation = drone::body_from_camera_rotation();
    let q = rotation.quaternion();
    depthgen_datasets::writer::Transform {
        translation: cfg.camera.position_m,
        rotation: [q.w, q.i, q.j, q.k],
    }
}

/// The recording stage at a camera frame: the frame sensing just rendered, the state, the
/// reference the pilot flies to and the camera's clearance.
fn record_frame(
    recorder: &mut FlightRecorder<'_>,
    sensing: &Sensing<'_>,
    pilot: &Pilot,
    world: &World,
    (time_ns, state): (u64, &BodyState),
) -> Result<(), GenError> {
    let (rgb, depth) = sensing.frame();
    let at = FrameState {
        time_ns,
        body: state,
        reference: pilot.reference(),
        reference_yaw_rad: pilot.reference_yaw_rad(),
        camera_clearance_m: world.sdf(recorder.camera_in_world(state)),
    };
    recorder.frame(&at, rgb, depth)
}

/// The flight's NMPC: seeing from the render camera's mount; no collision term without
/// perception.
fn flight_nmpc(cfg: &FlyConfig, mode: &PerceptionMode, mount: CameraMount) -> NmpcConfig {
    let mut nmpc = cfg.nmpc.clone();
    nmpc.collision.mount = mount;
    if *mode == PerceptionMode::None {
        nmpc.collision.weight = 0.0;
    }
    nmpc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_thread_cpu_clock_counts_work_and_not_sleep() {
        let Some(t0) = thread_cpu_s() else {
            return; // not Linux
        };
        std::thread::sleep(std::time::Duration::from_millis(200));
        let t1 = thread_cpu_s().unwrap();
        assert!(t1 - t0 < 0.05, "sleeping used {} s of CPU", t1 - t0);
        let start = std::time::Instant::now();
        let mut x = 0u64;
        while start.elapsed().as_secs_f64() < 0.3 {
            x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
        }
        let t2 = thread_cpu_s().unwrap();
        assert!(
            t2 - t1 > 0.05 && t2 - t1 < 0.5,
            "0.3 s of spinning used {} s",
            t2 - t1
        );
    }
    use crate::world::Shape;

    #[test]
    fn wilson_by_hand() {
        // 8 of 10: (0.4902, 0.9433) (Wilson 1927, z = 1.96).
        let (lo, hi) = wilson_interval(8, 10);
        assert!(
            (lo - 0.4902).abs() < 1e-3 && (hi - 0.9433).abs() < 1e-3,
            "{lo} {hi}"
        );
        let (lo, hi) = wilson_interval(0, 50);
        assert!(lo.abs() < 1e-12);
        assert!((hi - 0.0713).abs() < 1e-3, "{hi}");
    }

    #[test]
    fn forest_keeps_spacing_and_clear_ends() {
        let cfg = ForestConfig::default();
        let w = World::forest(3, &cfg, 1.0);
        let trees: Vec<_> = w
            .obstacles
            .iter()
            .filter(|o| o.name.starts_with("pole") || o.name.starts_with("box"))
            .map(|o| match o.shape {
                Shape::Cylinder { center, .. } => center,
                Shape::Box { center, .. } => [center[0], center[1]],
            })
            .collect();
        assert!(trees.len() > 20, "{} obstacles", trees.len());
        for (i, a) in trees.iter().enumerate() {
            assert!(a[0] >= cfg.clear_start_m && a[0] <= cfg.length_m - cfg.clear_end_m);
            for b in &trees[i + 1..] {
                assert!((a[0] - b[0]).hypot(a[1] - b[1]) >= cfg.spacing_m - 1e-12);
            }
        }
        assert_eq!(w, World::forest(3, &cfg, 1.0));
    }

    #[test]
    fn tuning_worlds_never_fly_an_evaluation_world() {
        // Evaluation: seed 0 (the docs/results.md), also seeds 1..9 a user might pick; tuning and
        // recording: TUNING_SEED_MIN (the sweep's seed + 1000000) and the rounds above it.
        let evaluation: std::collections::HashSet<u64> = (0..10u64)
            .flat_map(|seed| (0..2000).map(move |i| flight_world_seed(seed, i)))
            .collect();
        assert_eq!(evaluation.len(), 20_000, "evaluation worlds repeat a seed");
        let min = recording::TUNING_SEED_MIN;
        for seed in [min, min + 1, 2 * min, 3 * min] {
            for i in 0..2000 {
                let w = flight_world_seed(seed, i);
                assert!(
                    !evaluation.contains(&w),
                    "tuning seed {seed} world {i} is an evaluation world"
                );
            }
        }
        let cfg = FlyConfig::default();
        let refused = recording::RecordingIdentity::new(&cfg, 0, 5, &[PerceptionMode::Oracle]);
        assert!(refused.unwrap_err().to_string().contains("tuning worlds"));
        let id = recording::RecordingIdentity::new(
            &cfg,
            recording::TUNING_SEED_MIN,
            5,
            &[
                PerceptionMode::None,
                PerceptionMode::Oracle,
                PerceptionMode::Depth,
            ],
        )
        .unwrap();
        // `none` renders nothing: the recorded modes are the others, numbered from 0.
        assert_eq!(id.total_sequences(), 10);
        assert_eq!(id.index(&PerceptionMode::None, 1), None);
        assert_eq!(id.index(&PerceptionMode::Oracle, 1), Some(1));
        assert_eq!(id.index(&PerceptionMode::Depth, 4), Some(9));
    }

    #[test]
    fn perception_modes_parse() {
        assert_eq!(
            "oracle".parse::<PerceptionMode>(),
            Ok(PerceptionMode::Oracle)
        );
        assert_eq!(
            "run:runs/a".parse::<PerceptionMode>(),
            Ok(PerceptionMode::Run("runs/a".into()))
        );
        assert!("run:".parse::<PerceptionMode>().is_err());
        assert!(
            "lidar"
                .parse::<PerceptionMode>()
                .unwrap_err()
                .contains("expected")
        );
    }

    #[test]
    fn sweep_keys_set_the_view_clearance_and_escape_terms_and_out_of_range_values_are_named() {
        let cfg = FlyConfig::default();
        let tuned = cfg.with_tuned("qv", 3e3).unwrap();
        assert_eq!(tuned.nmpc.view.weight, 3e3);
        let angle = cfg.with_tuned("view_angle", 25.0).unwrap();
        assert_eq!(angle.nmpc.view.half_angle_deg, 25.0);
        assert!(cfg.with_tuned("view", 1.0).is_none());
        let err = cfg.with_tuned("view_angle", 90.0).unwrap().validate();
        assert!(err.unwrap_err().to_string().contains("view.half_angle_deg"));
        // The clearance term and its memory, the NMPC's corridor.
        assert!(cfg.nmpc.clearance.weight > 0.0 && cfg.clearance_memory_s > 0.0);
        let c = cfg.with_tuned("qd", 0.0).unwrap();
        assert_eq!(c.nmpc.clearance.weight, 0.0);
        let c = cfg.with_tuned("clearance", 0.5).unwrap();
        assert_eq!(c.nmpc.clearance.radius_m, 0.5);
        let c = cfg.with_tuned("thickness", 0.0).unwrap();
        assert_eq!(c.nmpc.clearance.thickness_m, 0.0);
        let c = cfg.with_tuned("clearance_memory", 1.0).unwrap();
        assert_eq!(c.clearance_memory_s, 1.0);
        assert!(cfg.clearance_merge_m > 0.0);
        let c = cfg.with_tuned("merge", 0.0).unwrap();
        assert!(c.clearance_merge_m == 0.0 && c.validate().is_ok());
        let err = cfg.with_tuned("merge", 3.0).unwrap().validate();
        let err = err.unwrap_err().to_string();
        assert!(err.contains("clearance_merge_m"), "{err}");
        let c = cfg.with_tuned("width", 0.8).unwrap();
        assert_eq!(c.nmpc.collision.model.width_m, 0.8);
        let c = cfg.with_tuned("height", 0.4).unwrap();
        assert_eq!(c.nmpc.collision.model.height_m, 0.4);
        let err = cfg.with_tuned("clearance", -1.0).unwrap().validate();
        let err = err.unwrap_err().to_string();
        assert!(err.contains("clearance.radius_m"), "{err}");
        let err = cfg.with_tuned("clearance_memory", 11.0).unwrap().validate();
        let err = err.unwrap_err().to_string();
        assert!(err.contains("clearance_memory_s"), "{err}");
        // The escape direction: off by default, on through its aim; its keys are range-checked.
        assert!(!cfg.escape.is_on());
        let on = cfg.with_tuned("escape_aim", 2.0).unwrap();
        assert!(on.escape.is_on() && on.validate().is_ok());
        let fan = on.with_tuned("escape_angle", 15.0).unwrap();
        assert_eq!(fan.escape.max_angle_deg, 15.0);
        let err = on.with_tuned("escape_open", 0.0).unwrap().validate();
        let err = err.unwrap_err().to_string();
        assert!(err.contains("escape.open_m"), "{err}");
        // The gap planner: off by default (and then absent from the config's JSON), on
        // through its horizon; its keys are range-checked by name.
        assert!(!cfg.planner.is_on());
        assert!(!serde_json::to_string(&cfg).unwrap().contains("planner"));
        let on = cfg.with_tuned("planner", 6.0).unwrap();
        assert!(on.planner.is_on() && on.validate().is_ok());
        let soft = on.with_tuned("planner_soft", 0.1).unwrap().validate();
        let soft = soft.unwrap_err().to_string();
        assert!(soft.contains("planner.soft_m"), "{soft}");
        let far = on.with_tuned("planner", 9.0).unwrap().validate();
        assert!(far.unwrap_err().to_string().contains("planner.horizon_m"));
        // Its arcs: on through `planner_arcs`, their weights and bound checked by name.
        let arcs = on.with_tuned("planner_arcs", 1.0).unwrap();
        assert!(arcs.planner.arcs && arcs.validate().is_ok());
        for (key, field) in [
            ("planner_turn", "planner.turn_weight"),
            ("planner_slow", "planner.slow_weight"),
            ("planner_accel", "planner.lateral_accel_mps2"),
        ] {
            let bad = arcs.with_tuned(key, -1.0).unwrap().validate();
            assert!(bad.unwrap_err().to_string().contains(field), "{key}");
        }
    }
}
