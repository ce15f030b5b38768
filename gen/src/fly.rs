//! Closed-loop flights (`depthgen fly`): MuJoCo plant on its 2 ms step with the motor lag, the
//! collision-aware NMPC at 100 Hz on the true state, the camera rendered offscreen at its rate,
//! perception -> obstacle patches stamped with the frame's camera pose -> NMPC after a latency.
//! Each flight ends in success (goal reached, no contact), collision (any contact; which geom)
//! or timeout (no progress for 5 s, or the time limit).

use std::collections::{BTreeMap, VecDeque};
use std::path::Path;
use std::time::Instant;

use depthgen_datasets::viz;
use depthgen_datasets::{DroneState, WriterOptions};
use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::smooth::{
    CameraMount, CameraPatch, WorldPatch, camera_pose, patches_in_world,
};
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::nmpc::{Nmpc, NmpcConfig};
use depthgen_deploy::runtime::client::CfmpcClient;
use depthgen_deploy::runtime::protocol::{CommandMsg, GridMsg, MissionMsg, StateMsg};
use depthgen_deploy::runtime::{Controller, ControllerConfig, ReferenceGovernor, line_reference};
use depthgen_plot::{self as plot, MapChart, Panel};
use mujoco_rs::prelude::*;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::GenError;
use crate::config::CameraConfig;
use crate::drone::{self, names};
use crate::render::CameraRenderer;
use crate::sequence::{body_state, frame_step, mix_seed, steps_per};
use crate::world::{Family, ForestConfig, SceneOptions, World};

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
    /// `memory_range_m` of the drone), s; 0 = the latest frame only (the thesis).
    pub memory_s: f64,
    pub memory_range_m: f64,
    /// Reference governor: the line reference stays at most this many seconds (of the mission
    /// speed) ahead of the drone; 0 = off, the thesis' reference that runs on regardless.
    pub reference_lead_s: f64,
    /// Block size of the `depth` mode's min-pooling, px.
    pub depth_block_px: u32,
    /// Gaussian noise on the state the NMPC sees (position m, velocity m/s); 0 = exact.
    pub state_noise: [f64; 2],
    pub physics_dt_s: f64,
    pub control_hz: f64,
    pub nmpc: NmpcConfig,
}

impl Default for FlyConfig {
    fn default() -> Self {
        Self {
            family: Family::Forest,
            // The benchmark's spacing (README "fly"): at 3 m the oracle flies 98% of the
            // evaluation worlds, at 2.5 m 76%, at 2 m (the generator's default) 10%.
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
            memory_s: 0.5,
            memory_range_m: 3.0,
            reference_lead_s: depthgen_deploy::runtime::DEFAULT_REFERENCE_LEAD_S,
            depth_block_px: 12,
            state_noise: [0.0, 0.0],
            physics_dt_s: 0.002,
            control_hz: 100.0,
            nmpc: NmpcConfig::default(),
        }
    }
}

impl FlyConfig {
    /// Range checks before any work; errors name the key.
    pub fn validate(&self) -> Result<(), GenError> {
        let bad = |key: &str, value: String, expected: &str| {
            Err(GenError::Plan(format!(
                "invalid fly setting {key} = {value}: expected {expected}"
            )))
        };
        if !(0.5..=5.0).contains(&self.speed_mps) {
            return bad("speed", self.speed_mps.to_string(), "0.5..=5 m/s");
        }
        if !(1.5..=3.0).contains(&self.forest.spacing_m) && self.family == Family::Forest {
            return bad("spacing", self.forest.spacing_m.to_string(), "1.5..=3 m");
        }
        if !(10.0..=200.0).contains(&self.forest.length_m) {
            return bad(
                "forest.length_m",
                self.forest.length_m.to_string(),
                "10..=200 m",
            );
        }
        if !(3.0..=50.0).contains(&self.forest.width_m) {
            return bad(
                "forest.width_m",
                self.forest.width_m.to_string(),
                "3..=50 m",
            );
        }
        if !(1.0..=120.0).contains(&self.camera.rate_hz) {
            return bad("camera rate", self.camera.rate_hz.to_string(), "1..=120 Hz");
        }
        if !(16..=1920).contains(&self.camera.width) || !(16..=1080).contains(&self.camera.height) {
            return bad(
                "camera size",
                format!("{}x{}", self.camera.width, self.camera.height),
                "16..=1920 x 16..=1080",
            );
        }
        if !(0.0..=1.0).contains(&self.latency_s) {
            return bad("latency", self.latency_s.to_string(), "0..=1 s");
        }
        if !(0.0..=10.0).contains(&self.memory_s) || !(0.0..=20.0).contains(&self.memory_range_m) {
            return bad(
                "memory_s / memory_range_m",
                format!("{} / {}", self.memory_s, self.memory_range_m),
                "0..=10 s and 0..=20 m",
            );
        }
        if !(0.0..=60.0).contains(&self.reference_lead_s) {
            return bad(
                "reference_lead_s",
                self.reference_lead_s.to_string(),
                "0..=60 s (0 = off)",
            );
        }
        if !(1..=64).contains(&self.depth_block_px) {
            return bad("depth_block_px", self.depth_block_px.to_string(), "1..=64");
        }
        if !(0.5..=3.0).contains(&self.altitude_m) {
            return bad("altitude_m", self.altitude_m.to_string(), "0.5..=3 m");
        }
        if !(self.state_noise.iter().all(|s| (0.0..=1.0).contains(s))) {
            return bad(
                "state_noise",
                format!("{:?}", self.state_noise),
                "0..=1 each",
            );
        }
        if !(self.physics_dt_s > 0.0 && self.physics_dt_s <= 0.01) {
            return bad("physics_dt_s", self.physics_dt_s.to_string(), "(0, 0.01] s");
        }
        let control_steps = 1.0 / (self.control_hz * self.physics_dt_s);
        if !(control_steps >= 1.0 && (control_steps - control_steps.round()).abs() < 1e-9) {
            return bad(
                "control_hz",
                self.control_hz.to_string(),
                "a rate whose period is a whole number of physics steps",
            );
        }
        if !(10.0..=120.0).contains(&self.camera.fovy_deg)
            || !self.camera.position_m.iter().all(|v| v.abs() <= 1.0)
        {
            return bad(
                "camera",
                format!(
                    "fovy {} deg, position {:?}",
                    self.camera.fovy_deg, self.camera.position_m
                ),
                "fovy 10..=120 deg, position within 1 m of the body",
            );
        }
        let times = [self.extra_time_s, self.stall_s, self.goal_radius_m];
        if !times.iter().all(|v| (0.1..=600.0).contains(v))
            || !(0.0..=1000.0).contains(&self.goal_distance_m)
        {
            return bad(
                "extra_time_s / stall_s / goal_radius_m / goal_distance_m",
                format!("{times:?} / {}", self.goal_distance_m),
                "0.1..=600 each, goal distance 0..=1000 m",
            );
        }
        Nmpc::validate(&self.nmpc).map_err(|e| GenError::Plan(e.to_string()))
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
    pub mean_c: f64,
    pub max_c: f64,
    /// Frames whose oracle grid put an obstacle in the corridor nearer than the exact depth
    /// (grid-based distance short of the exact one), and by how much on average, m.
    pub grid_short_frames: u32,
    pub grid_frames: u32,
    pub grid_short_mean_m: f64,
}

/// Wall-clock figures of one flight (kept apart: they differ between runs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct FlightTiming {
    /// NMPC solve time per control step, µs.
    pub solve_us: Vec<f64>,
    /// State sent to command received (the solve plus, for cfmpc, the UDP round trip), µs.
    pub link_us: Vec<f64>,
    pub wall_s: f64,
    pub sim_s: f64,
}

/// The world of flight `index` for `seed`.
pub fn flight_world(cfg: &FlyConfig, seed: u64, index: u32) -> World {
    let world_seed = mix_seed(seed, 0xF1 << 32 | u64::from(index));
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

/// Patches of the `depth` mode: the depth min-pooled into `block` px blocks.
fn depth_patches(
    depth: &[f32],
    camera: &PinholeCamera,
    block: u32,
    max_depth: f64,
    out: &mut Vec<CameraPatch>,
) {
    let (w, h) = (camera.width, camera.height);
    for by in (0..h).step_by(block as usize) {
        for bx in (0..w).step_by(block as usize) {
            let (x1, y1) = ((bx + block).min(w), (by + block).min(h));
            let mut z = f32::INFINITY;
            for row in by..y1 {
                for &d in &depth[(row * w + bx) as usize..(row * w + x1) as usize] {
                    if d < z {
                        z = d;
                    }
                }
            }
            let z = f64::from(z);
            if !(z > 0.0 && z < max_depth) {
                continue;
            }
            let (u0, u1, v0, v1) = (f64::from(bx), f64::from(x1), f64::from(by), f64::from(y1));
            out.push(CameraPatch {
                centre_in_camera: camera.unproject([(u0 + u1) / 2.0, (v0 + v1) / 2.0], z),
                half_x_m: (u1 - u0) / 2.0 / camera.fx * z,
                half_y_m: (v1 - v0) / 2.0 / camera.fy * z,
            });
        }
    }
}

/// One frame's obstacles on their way to the NMPC, with the camera pose they were seen from.
#[derive(Debug)]
struct Delivery {
    due_step: u64,
    frame_ns: u64,
    camera_in_world: [f64; 3],
    world_from_camera: [f64; 4],
    obstacles: FrameObstacles,
}

/// What a frame tells the controller.
#[derive(Debug)]
enum FrameObstacles {
    /// The 4 x 7 grid (oracle, run:DIR): the deployment path, also over the cfmpc protocol.
    Grid(Vec<f32>),
    /// Patches already in the world (depth mode; in process only).
    Patches(Vec<WorldPatch>),
}

/// Which controller closes the loop.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ControllerChoice {
    /// The deployment controller in this process.
    InProcess,
    /// A `cfmpc` process started per flight, over the UDP protocol on loopback.
    Cfmpc { binary: std::path::PathBuf },
}

/// The controller of one flight: in process, or a cfmpc process (with its config file).
enum ControlLink {
    Local(Box<Controller>),
    Remote {
        client: CfmpcClient,
        _config: tempfile::NamedTempFile,
    },
}

impl ControlLink {
    fn open(
        choice: &ControllerChoice,
        cfg: ControllerConfig,
        x0: &State,
    ) -> Result<Self, GenError> {
        match choice {
            ControllerChoice::InProcess => Ok(ControlLink::Local(Box::new(
                Controller::new(cfg, x0).map_err(|e| GenError::Plan(e.to_string()))?,
            ))),
            ControllerChoice::Cfmpc { binary } => {
                let mut file = tempfile::NamedTempFile::new()
                    .map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
                serde_json::to_writer(&mut file, &cfg)
                    .map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
                let client =
                    CfmpcClient::spawn(binary, file.path(), std::time::Duration::from_secs(5))
                        .map_err(|e| GenError::Plan(e.to_string()))?;
                Ok(ControlLink::Remote {
                    client,
                    _config: file,
                })
            }
        }
    }

    fn mission(&mut self, stamp_ns: u64, m: MissionMsg) -> Result<(), GenError> {
        match self {
            ControlLink::Local(c) => {
                c.set_mission(stamp_ns, m);
                Ok(())
            }
            ControlLink::Remote { client, .. } => client
                .mission(stamp_ns, m)
                .map_err(|e| GenError::Plan(e.to_string())),
        }
    }

    fn deliver(&mut self, d: Delivery) -> Result<(), GenError> {
        let err = |e: String| GenError::Plan(format!("obstacles: {e}"));
        let (frame_ns, pc, qc) = (d.frame_ns, d.camera_in_world, d.world_from_camera);
        match (self, d.obstacles) {
            (ControlLink::Local(c), FrameObstacles::Grid(depth_m)) => c
                .on_grid(frame_ns, &grid_msg(pc, qc, depth_m))
                .map_err(|e| err(e.to_string())),
            (ControlLink::Local(c), FrameObstacles::Patches(p)) => c
                .on_patches(frame_ns, pc, qc, p)
                .map_err(|e| err(e.to_string())),
            (ControlLink::Remote { client, .. }, FrameObstacles::Grid(depth_m)) => client
                .grid(frame_ns, &grid_msg(pc, qc, depth_m))
                .map_err(|e| err(e.to_string())),
            (ControlLink::Remote { .. }, FrameObstacles::Patches(_)) => Err(err(
                "cfmpc takes grids: the depth mode runs in process only".into(),
            )),
        }
    }

    fn state(&mut self, stamp_ns: u64, s: &StateMsg) -> Result<CommandMsg, GenError> {
        match self {
            ControlLink::Local(c) => Ok(c.on_state(stamp_ns, s)),
            ControlLink::Remote { client, .. } => client
                .state(stamp_ns, s)
                .map_err(|e| GenError::Plan(e.to_string())),
        }
    }

    /// The solver, where it runs in this process (its plan goes into the flight's MCAP).
    fn nmpc(&self) -> Option<&Nmpc> {
        match self {
            ControlLink::Local(c) => Some(c.nmpc()),
            ControlLink::Remote { .. } => None,
        }
    }
}

fn grid_msg(camera_in_world: [f64; 3], world_from_camera: [f64; 4], depth_m: Vec<f32>) -> GridMsg {
    GridMsg {
        camera_in_world,
        world_from_camera,
        rows: GRID_ROWS as u16,
        cols: GRID_COLS as u16,
        depth_m,
    }
}

/// Output files of one flight (None: nothing written).
#[derive(Debug, Clone, Copy)]
pub struct FlightOutputs<'a> {
    pub mcap: Option<&'a Path>,
    pub png: Option<&'a Path>,
}

/// A sample of the flown path for pictures.
#[derive(Debug, Clone, Copy)]
struct PathSample {
    t: f64,
    p: [f64; 3],
    p_ref: [f64; 3],
    c: f64,
}

/// Flies one world in closed loop.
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
    let world = flight_world(cfg, seed, index);
    let (start, goal) = start_and_goal(cfg, &world);
    let (body, top) = drone::drone_mjcf(&cfg.nmpc.quadrotor, &cfg.camera);
    let xml = world.scene_mjcf(&SceneOptions {
        timestep_s: cfg.physics_dt_s,
        offwidth: cfg.camera.width,
        offheight: cfg.camera.height,
        worldbody_extra: body,
        top_level_extra: top,
    });
    let model = MjModel::from_xml_string(&xml)
        .map_err(|e| GenError::Mujoco(format!("loading the flight scene: {e}")))?;
    let mut data = MjData::new(&model);
    let camera_id = model
        .name_to_id(MjtObjBase::mjOBJ_CAMERA, names::CAMERA)
        .ok_or_else(|| GenError::Mujoco("no fpv camera in the scene".into()))?;
    let needs_render = *mode != PerceptionMode::None;
    let mut renderer = if needs_render {
        Some(CameraRenderer::new(
            &model,
            camera_id,
            cfg.camera.width,
            cfg.camera.height,
        )?)
    } else {
        None
    };
    let mut perception = perception;
    if matches!(mode, PerceptionMode::Run(_)) && perception.is_none() {
        return Err(GenError::Plan(
            "perception run:DIR needs a model (the CLI loads it)".into(),
        ));
    }
    {
        let qpos = data.qpos_mut();
        qpos[..3].copy_from_slice(&start);
        qpos[3..7].copy_from_slice(&[1.0, 0.0, 0.0, 0.0]);
    }
    data.forward();

    let params = cfg.nmpc.quadrotor.clone();
    let camera = PinholeCamera::from_fovy(cfg.camera.width, cfg.camera.height, cfg.camera.fovy_deg);
    let model_c = cfg.nmpc.collision.model;
    // The NMPC sees from where the render camera is.
    let mount = CameraMount {
        position_in_body_m: cfg.camera.position_m,
    };
    let mut nmpc_cfg = cfg.nmpc.clone();
    nmpc_cfg.collision.mount = mount;
    if *mode == PerceptionMode::None {
        nmpc_cfg.collision.weight = 0.0;
    }
    let mut x = State::zeros();
    x.fixed_rows_mut::<3>(0).copy_from_slice(&start);
    x[6] = 1.0;
    let n = nmpc_cfg.horizon;
    let mut x_ref = vec![State::zeros(); n + 1];

    let dt_s = cfg.physics_dt_s;
    let dt_ns = (dt_s * 1e9).round() as u64;
    let control_every = steps_per(cfg.control_hz, dt_s);
    let lag = if params.motor_tau_s > 0.0 {
        1.0 - (-dt_s / params.motor_tau_s).exp()
    } else {
        1.0
    };
    let len = (0..3)
        .map(|i| (goal[i] - start[i]).powi(2))
        .sum::<f64>()
        .sqrt();
    let time_limit = 0.5 + len / cfg.speed_mps + cfg.extra_time_s;
    let latency_steps = (cfg.latency_s / dt_s).round() as u64;
    // The deployment controller (or cfmpc) with the render camera; memory in whole steps.
    let keep_steps = (cfg.memory_s / dt_s).round() as u64;
    let mut link = ControlLink::open(
        controller,
        ControllerConfig {
            nmpc: nmpc_cfg.clone(),
            camera,
            memory_s: keep_steps as f64 * dt_s,
            memory_range_m: cfg.memory_range_m,
            perception_timeout_s: 0.25,
            state_timeout_s: 1.0,
            reference_lead_s: cfg.reference_lead_s,
        },
        &x,
    )?;
    let mission = MissionMsg {
        start,
        goal,
        speed_mps: cfg.speed_mps,
        hold_s: 0.5,
    };
    link.mission(0, mission)?;
    // The controller's mission clock, replayed here for the pictures (same states, same clock).
    let mut governor = ReferenceGovernor::new(cfg.reference_lead_s);

    let mut writer = match outputs.mcap {
        Some(path) => Some(FlightWriter::create(path)?),
        None => None,
    };
    let mut rng = ChaCha8Rng::seed_from_u64(mix_seed(seed, u64::from(index) ^ 0x5eed));
    let mut noise = || {
        // Box-Muller: a standard normal draw, deterministic per flight.
        let u1: f64 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    };

    let hover = params.hover_krpm();
    let mut rotor_krpm = [hover; 4];
    let mut command_krpm = [hover; 4];
    let mut pending: VecDeque<Delivery> = VecDeque::new();
    let (mut rgb, mut depth) = (Vec::new(), Vec::new());
    let mut camera_patches = Vec::new();
    let mut timing = FlightTiming::default();
    let mut path: Vec<PathSample> = Vec::new();
    let (mut path_length, mut max_speed, mut speed_sum, mut speed_n) = (0.0, 0.0f64, 0.0, 0u64);
    let (mut c_sum, mut c_n, mut c_max) = (0.0, 0u64, 0.0f64);
    let mut min_clearance = f64::INFINITY;
    let (mut best_goal, mut best_goal_t) = (f64::INFINITY, 0.0);
    let (mut short_frames, mut grid_frames, mut short_sum) = (0u32, 0u32, 0.0);
    let mut last_p = start;
    let mut next_frame = 0u64;
    let outcome;
    let mut contact_geom = None;
    let mut step = 0u64;
    loop {
        let time_ns = step * dt_ns;
        let t = time_ns as f64 * 1e-9;
        data.step1();
        if data.ffi().ncon > 0 {
            let contact = &data.contact()[0];
            let is_drone = |g: i32| {
                model
                    .id_to_name(MjtObjBase::mjOBJ_GEOM, g as usize)
                    .is_some_and(|n| n.starts_with("drone_"))
            };
            let other = if is_drone(contact.geom1) {
                contact.geom2
            } else {
                contact.geom1
            };
            outcome = Outcome::Collision;
            contact_geom = model
                .id_to_name(MjtObjBase::mjOBJ_GEOM, other as usize)
                .map(str::to_string);
            break;
        }
        let state = body_state(&data);
        let p: [f64; 3] = state.p.into();
        min_clearance = min_clearance.min(world.sdf(p));
        let to_goal = (0..3).map(|i| (goal[i] - p[i]).powi(2)).sum::<f64>().sqrt();
        if to_goal < cfg.goal_radius_m {
            outcome = Outcome::Success;
            break;
        }
        if to_goal < best_goal - 0.1 {
            best_goal = to_goal;
            best_goal_t = t;
        }
        if t - best_goal_t > cfg.stall_s || t > time_limit {
            outcome = Outcome::Timeout;
            break;
        }

        // Perception: render at the camera rate, deliver after the latency.
        if needs_render && step == frame_step(next_frame, cfg.camera.rate_hz, dt_s) {
            let renderer = renderer.as_mut().expect("rendering modes have a renderer");
            renderer.render(&mut data, &mut rgb, &mut depth)?;
            let q = state.world_from_body.quaternion();
            let forward = state.world_from_body * Vector3::x();
            let pitch = depthgen_deploy::collision::camera_pitch(forward.into());
            let exact_d = model_c.min_distance(&depth, &camera, pitch);
            let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
            model_c.coarse_grid(&depth, camera.width as usize, &mut grid);
            // How far the oracle grid's corridor distance falls short of the exact one.
            let mut cells = Vec::new();
            model_c.grid_patches(&grid, &camera, &mut cells);
            let grid_d = cells
                .iter()
                .filter(|c| {
                    model_c.patch_in_corridor(c.centre_in_camera, [c.half_x_m, c.half_y_m], pitch)
                })
                .map(|c| c.centre_in_camera[2])
                .fold(model_c.max_depth_m, f64::min);
            grid_frames += 1;
            if grid_d < exact_d - 0.05 {
                short_frames += 1;
                short_sum += exact_d - grid_d;
            }
            let (pc, qc) = camera_pose(p, [q.w, q.i, q.j, q.k], &mount);
            let obstacles = match mode {
                PerceptionMode::Oracle => FrameObstacles::Grid(grid.to_vec()),
                PerceptionMode::Depth => {
                    camera_patches.clear();
                    depth_patches(
                        &depth,
                        &camera,
                        cfg.depth_block_px,
                        model_c.max_depth_m,
                        &mut camera_patches,
                    );
                    let mut world_patches = Vec::with_capacity(camera_patches.len());
                    patches_in_world(&camera_patches, pc, qc, &mut world_patches);
                    FrameObstacles::Patches(world_patches)
                }
                PerceptionMode::Run(_) => FrameObstacles::Grid(
                    perception
                        .as_mut()
                        .expect("checked above")
                        .grid(&rgb, camera.width, camera.height)
                        .map_err(GenError::Plan)?
                        .to_vec(),
                ),
                PerceptionMode::None => FrameObstacles::Patches(Vec::new()),
            };
            if let Some(w) = writer.as_mut() {
                w.write_grid(time_ns, &grid, exact_d)?;
            }
            if *mode != PerceptionMode::None {
                pending.push_back(Delivery {
                    due_step: step + latency_steps,
                    frame_ns: time_ns,
                    camera_in_world: pc,
                    world_from_camera: qc,
                    obstacles,
                });
            }
            next_frame += 1;
        }
        while pending.front().is_some_and(|d| d.due_step <= step) {
            let d = pending.pop_front().expect("checked");
            link.deliver(d)?;
        }

        if step.is_multiple_of(control_every) {
            let q = state.world_from_body.quaternion();
            let (sp, sv) = (cfg.state_noise[0], cfg.state_noise[1]);
            let mut xm = State::zeros();
            for i in 0..3 {
                xm[i] = state.p[i] + if sp > 0.0 { sp * noise() } else { 0.0 };
                xm[3 + i] = state.v[i] + if sv > 0.0 { sv * noise() } else { 0.0 };
                xm[10 + i] = state.w[i];
            }
            xm[6] = q.w;
            xm[7] = q.i;
            xm[8] = q.j;
            xm[9] = q.k;
            let cmd_p: [f64; 3] = std::array::from_fn(|i| xm[i]);
            let t0 = Instant::now();
            let cmd = link.state(
                time_ns,
                &StateMsg {
                    p: std::array::from_fn(|i| xm[i]),
                    v: std::array::from_fn(|i| xm[3 + i]),
                    q: std::array::from_fn(|i| xm[6 + i]),
                    w: std::array::from_fn(|i| xm[10 + i]),
                },
            )?;
            timing.solve_us.push(f64::from(cmd.solve_us));
            timing.link_us.push(t0.elapsed().as_secs_f64() * 1e6);
            command_krpm = cmd.rotor_krpm;
            let c_now = f64::from(cmd.collision_probability);
            c_sum += c_now;
            c_n += 1;
            c_max = c_max.max(c_now);
            let speed = state.v.norm();
            max_speed = max_speed.max(speed);
            speed_sum += speed;
            speed_n += 1;
            path_length += (0..3)
                .map(|i| (p[i] - last_p[i]).powi(2))
                .sum::<f64>()
                .sqrt();
            last_p = p;
            let mission_t = governor.advance(&mission, 0, time_ns, cmd_p);
            let (p_ref, v_ref) = line_reference(&mission, mission_t);
            if step.is_multiple_of(control_every * 2) {
                path.push(PathSample {
                    t,
                    p,
                    p_ref,
                    c: c_now,
                });
            }
            if let Some(w) = writer.as_mut() {
                for (j, node) in x_ref.iter_mut().enumerate() {
                    let (rp, rv) = line_reference(&mission, mission_t + j as f64 * nmpc_cfg.dt_s);
                    *node = State::zeros();
                    node.fixed_rows_mut::<3>(0).copy_from_slice(&rp);
                    node.fixed_rows_mut::<3>(3).copy_from_slice(&rv);
                    node[6] = 1.0;
                }
                let qd = [q.w, q.i, q.j, q.k];
                w.write_control(
                    time_ns,
                    &state,
                    qd,
                    (p_ref, v_ref),
                    (link.nmpc(), &cmd),
                    &x_ref,
                    min_clearance,
                )?;
            }
        }

        for (i, u) in rotor_krpm.iter_mut().enumerate() {
            *u += lag * (command_krpm[i] - *u);
        }
        {
            let ctrl = data.ctrl_mut();
            for i in 0..4 {
                ctrl[i] = params.kf * rotor_krpm[i] * rotor_krpm[i];
            }
        }
        data.step2();
        step += 1;
    }
    let time_s = (step * dt_ns) as f64 * 1e-9;
    let result = FlightResult {
        world: index,
        world_seed: world.seed,
        perception: mode.name(),
        outcome,
        contact_geom,
        time_s,
        path_length_m: path_length,
        mean_speed_mps: if speed_n > 0 {
            speed_sum / speed_n as f64
        } else {
            0.0
        },
        max_speed_mps: max_speed,
        min_clearance_m: min_clearance,
        mean_c: if c_n > 0 { c_sum / c_n as f64 } else { 0.0 },
        max_c: c_max,
        grid_short_frames: short_frames,
        grid_frames,
        grid_short_mean_m: if short_frames > 0 {
            short_sum / f64::from(short_frames)
        } else {
            0.0
        },
    };
    if let Some(w) = writer {
        let mut meta = metadata.clone();
        meta.insert(
            "result".into(),
            serde_json::to_string(&result).unwrap_or_default(),
        );
        w.finish(meta)?;
    }
    if let Some(png) = outputs.png {
        let map = top_down(&world, &start, &goal, &path, &result);
        plot::save_png(png, &[Panel::Map(map)], &crate::inspect::map_layout(&world))?;
        let mut name = png.file_stem().unwrap_or_default().to_os_string();
        name.push("-axes.png");
        let t: Vec<f64> = path.iter().map(|s| s.t).collect();
        let p: Vec<[f64; 3]> = path.iter().map(|s| s.p).collect();
        let p_ref: Vec<[f64; 3]> = path.iter().map(|s| s.p_ref).collect();
        let c: Vec<f64> = path.iter().map(|s| s.c).collect();
        let panels = plot::position_panels(
            &format!("world {} {}", result.world, result.perception),
            &t,
            &p,
            &p_ref,
            &c,
        );
        let layout = plot::Layout {
            panel_width: 720,
            panel_height: 260,
            columns: 1,
        };
        plot::save_png(&png.with_file_name(name), &panels, &layout)?;
    }
    timing.wall_s = wall.elapsed().as_secs_f64();
    timing.sim_s = time_s;
    Ok((result, timing))
}

/// The controller's view and the drone's state as MCAP (dataset schemas + `/nmpc/*`).
struct FlightWriter {
    inner: depthgen_datasets::writer::SequenceWriter,
    state: u16,
    plan: u16,
    reference: u16,
    collision: u16,
    grid: u16,
}

/// `/nmpc/plan`: the predicted path of the current solution.
#[derive(Serialize)]
struct PlanMessage<'a> {
    p: &'a [[f64; 3]],
    v: &'a [[f64; 3]],
}

/// `/nmpc/collision`: smooth c_i per node, obstacles in use, clearance.
#[derive(Serialize)]
struct CollisionMessage<'a> {
    c: &'a [f64],
    c0: f64,
    obstacles: usize,
    min_clearance_m: f64,
}

const PLAN_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcPlan","type":"object","properties":{"p":{"type":"array","description":"predicted positions at the N+1 nodes, m"},"v":{"type":"array","description":"predicted velocities, m/s"}}}"#;
const COLLISION_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcCollision","type":"object","properties":{"c":{"type":"array","items":{"type":"number"},"description":"smooth collision probability per node"},"c0":{"type":"number"},"obstacles":{"type":"integer"},"min_clearance_m":{"type":"number"}}}"#;
const GRID_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.FlightGrid","type":"object","properties":{"grid_m":{"type":"array","items":{"type":"number"},"description":"oracle 4x7 grid of the frame, m"},"d_exact_m":{"type":"number","description":"exact corridor distance of the frame, m"}}}"#;

impl FlightWriter {
    fn create(path: &Path) -> Result<Self, GenError> {
        let mut inner =
            depthgen_datasets::writer::SequenceWriter::create(path, &WriterOptions::default())?;
        let state = inner
            .channel_for_topic(depthgen_datasets::messages::topics::STATE)
            .ok_or_else(|| GenError::Encode("no /drone/state channel".into()))?;
        let plan = inner.add_json_channel("/nmpc/plan", "depthgen.NmpcPlan", PLAN_SCHEMA)?;
        let reference =
            inner.add_json_channel("/nmpc/reference", "depthgen.NmpcPlan", PLAN_SCHEMA)?;
        let collision = inner.add_json_channel(
            "/nmpc/collision",
            "depthgen.NmpcCollision",
            COLLISION_SCHEMA,
        )?;
        let grid =
            inner.add_json_channel("/perception/grid", "depthgen.FlightGrid", GRID_SCHEMA)?;
        Ok(Self {
            inner,
            state,
            plan,
            reference,
            collision,
            grid,
        })
    }

    fn write_grid(&mut self, time_ns: u64, grid: &[f32], d_exact: f64) -> Result<(), GenError> {
        let msg = serde_json::json!({ "grid_m": grid, "d_exact_m": d_exact });
        Ok(self.inner.write_json(self.grid, time_ns, &msg)?)
    }

    #[allow(clippy::too_many_arguments)]
    fn write_control(
        &mut self,
        time_ns: u64,
        state: &crate::controller::BodyState,
        q: [f64; 4],
        (p_ref, v_ref): ([f64; 3], [f64; 3]),
        (nmpc, cmd): (Option<&Nmpc>, &CommandMsg),
        x_ref: &[State],
        min_clearance: f64,
    ) -> Result<(), GenError> {
        let drone_state = DroneState {
            p: state.p.into(),
            v: state.v.into(),
            q,
            w: state.w.into(),
            p_ref,
            v_ref,
            yaw_ref: 0.0,
            camera_clearance_m: min_clearance,
            segment: 0,
        };
        self.inner.write_json(self.state, time_ns, &drone_state)?;
        // The plan is known where the solver runs in this process.
        if let Some(nmpc) = nmpc {
            let xs = nmpc.predicted_states();
            let p: Vec<[f64; 3]> = xs.iter().map(|x| [x[0], x[1], x[2]]).collect();
            let v: Vec<[f64; 3]> = xs.iter().map(|x| [x[3], x[4], x[5]]).collect();
            self.inner
                .write_json(self.plan, time_ns, &PlanMessage { p: &p, v: &v })?;
        }
        let p: Vec<[f64; 3]> = x_ref.iter().map(|x| [x[0], x[1], x[2]]).collect();
        let v: Vec<[f64; 3]> = x_ref.iter().map(|x| [x[3], x[4], x[5]]).collect();
        self.inner
            .write_json(self.reference, time_ns, &PlanMessage { p: &p, v: &v })?;
        let msg = CollisionMessage {
            c: nmpc.map_or(&[], Nmpc::collision_probabilities),
            c0: f64::from(cmd.collision_probability),
            obstacles: cmd.obstacles as usize,
            min_clearance_m: min_clearance,
        };
        Ok(self.inner.write_json(self.collision, time_ns, &msg)?)
    }

    fn finish(self, metadata: BTreeMap<String, String>) -> Result<(), GenError> {
        self.inner.finish("depthgen.fly", metadata)?;
        Ok(())
    }
}

/// Thesis fig. 4.1 from above: obstacles, the reference (dashed), the flown path coloured by c
/// (turbo, 0 to 0.5), start, goal, and a cross where a collision happened.
fn top_down(
    world: &World,
    start: &[f64; 3],
    goal: &[f64; 3],
    path: &[PathSample],
    result: &FlightResult,
) -> MapChart {
    let title = format!(
        "world {} ({}), {}: {:?} after {:.1} s, path {:.1} m, min clearance {:.2} m, max c {:.2}",
        result.world,
        world.family.name(),
        result.perception,
        result.outcome,
        result.time_s,
        result.path_length_m,
        result.min_clearance_m,
        result.max_c
    );
    let mut map = crate::inspect::obstacle_map(world, title);
    map.paths.push(plot::Series::dashed(
        "reference",
        plot::RED,
        path.iter().map(|s| (s.p_ref[0], s.p_ref[1])).collect(),
    ));
    map.paths.push(plot::Series {
        point_colours: path
            .iter()
            .map(|s| viz::turbo((s.c / 0.5).clamp(0.0, 1.0)))
            .collect(),
        ..plot::Series::line(
            "flown path, coloured by c (0 blue .. 0.5 red)",
            viz::turbo(0.0),
            path.iter().map(|s| (s.p[0], s.p[1])).collect(),
        )
    });
    for (name, p, colour) in [("start", start, plot::BLUE), ("goal", goal, plot::GREEN)] {
        map.markers.push(plot::Marker {
            name: name.into(),
            at: [p[0], p[1]],
            colour,
            shape: plot::MarkerShape::Square,
        });
    }
    if result.outcome == Outcome::Collision
        && let Some(last) = path.last()
    {
        map.markers.push(plot::Marker {
            name: "collision".into(),
            at: [last.p[0], last.p[1]],
            colour: plot::RED,
            shape: plot::MarkerShape::Cross,
        });
    }
    map
}

/// Wilson score interval (95%) of k successes in n trials.
pub fn wilson_interval(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let z = 1.959_963_984_540_054f64;
    let (k, n) = (k as f64, n as f64);
    let p = k / n;
    let denom = 1.0 + z * z / n;
    let centre = (p + z * z / (2.0 * n)) / denom;
    let half = z * ((p * (1.0 - p) / n + z * z / (4.0 * n * n)).sqrt()) / denom;
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;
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
}
