use std::time::Instant;

use depthgen_datasets::manifest::SequenceStats;
use depthgen_datasets::writer::Transform;
use depthgen_datasets::{DroneState, Imu, Labels, Motors};
use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::camera_pitch;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::GenError;
use crate::config::GenConfig;
use crate::controller::{BodyState, Se3Controller};
use crate::drone;
use crate::plant::{Plant, PlantSetup};
use crate::trajectory::{FlightPlan, Reference, plan_flight};
use crate::world::{Family, SceneOptions, World};

pub use depthgen_datasets::mix_seed;

/// The world and flight of sequence `index`, derived from the config seed alone.
#[derive(Debug, Clone)]
pub struct SequencePlan {
    pub index: u32,
    pub world_seed: u64,
    pub world: World,
    pub flight: FlightPlan,
}

impl SequencePlan {
    /// Draws the family, the world and the flight of sequence `index`.
    pub fn new(cfg: &GenConfig, index: u32) -> Result<Self, GenError> {
        let duration = f64::from(cfg.frames_per_sequence()) / cfg.camera.rate_hz;
        for attempt in 0..16u64 {
            let world_seed = mix_seed(cfg.seed, u64::from(index) << 8 | attempt);
            let mut rng = ChaCha8Rng::seed_from_u64(world_seed);
            let families = &cfg.world.families;
            let family: Family = families[rng.random_range(0..families.len())];
            let world = World::generate(world_seed, family, &cfg.world);
            let mut flight_rng = ChaCha8Rng::seed_from_u64(mix_seed(world_seed, 1));
            let ahead = cfg.camera.position_m[0];
            if let Some(flight) = plan_flight(&world, &cfg.flight, &mut flight_rng, duration, ahead)
            {
                return Ok(Self {
                    index,
                    world_seed,
                    world,
                    flight,
                });
            }
        }
        Err(GenError::Plan(format!(
            "sequence {index}: no free start point in 16 worlds; lower world.clutter"
        )))
    }

    /// The full scene (world + drone) as MJCF.
    pub fn scene_mjcf(&self, cfg: &GenConfig) -> String {
        let (body, top) = drone::drone_mjcf(&cfg.quadrotor, &cfg.camera);
        self.world.scene_mjcf(&SceneOptions {
            timestep_s: cfg.sim.physics_dt_s,
            offwidth: cfg.camera.width,
            offheight: cfg.camera.height,
            worldbody_extra: body,
            top_level_extra: top,
        })
    }
}

/// One camera frame on its way to the writer.
#[derive(Debug, Clone)]
pub struct FramePacket {
    pub time_ns: u64,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub state: DroneState,
    pub labels: Labels,
    pub world_from_body: Transform,
}

/// What the simulator hands to the writer, in time order.
#[derive(Debug, Clone)]
pub enum Packet {
    Frame(Box<FramePacket>),
    Imu(u64, Imu),
    Motors(u64, Motors),
}

/// How a flight ended and what it saw.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightSummary {
    pub frames: u32,
    pub ended_by_contact: bool,
    pub contact_time_s: Option<f64>,
    pub contact_geom: Option<String>,
    pub stats: SequenceStats,
}

/// Seconds spent per stage on the simulator thread.
#[derive(Debug, Clone, Copy, Default)]
pub struct SimTimers {
    pub physics_s: f64,
    pub render_s: f64,
}

/// Physics step in integer nanoseconds (sim time stamps are exact integers).
fn dt_ns(cfg: &GenConfig) -> u64 {
    (cfg.sim.physics_dt_s * 1e9).round() as u64
}

/// Physics step at which camera frame `k` is taken: the first step at or after k / rate.
pub(crate) fn frame_step(k: u64, rate_hz: f64, dt_s: f64) -> u64 {
    ((k as f64 / rate_hz) / dt_s - 1e-9).ceil() as u64
}

pub(crate) fn steps_per(rate_hz: f64, dt_s: f64) -> u64 {
    ((1.0 / rate_hz) / dt_s).round().max(1.0) as u64
}

/// The labels of one frame from its depth and the drone's state (the camera looks along body x).
pub fn frame_labels(
    cfg: &GenConfig,
    camera: &PinholeCamera,
    depth: &[f32],
    state: &BodyState,
) -> Labels {
    let forward = state.world_from_body * Vector3::x();
    let pitch = camera_pitch(forward.into());
    Labels::from_depth(&cfg.labels, camera, depth, pitch, state.v.dot(&forward))
}

/// Reads the free-joint state (qvel's angular part is in the body frame).
pub(crate) fn body_state<M: ModelType>(data: &MjData<M>) -> BodyState {
    let q = data.qpos();
    let v = data.qvel();
    BodyState {
        p: Vector3::new(q[0], q[1], q[2]),
        v: Vector3::new(v[0], v[1], v[2]),
        world_from_body: UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            q[3], q[4], q[5], q[6],
        )),
        w: Vector3::new(v[3], v[4], v[5]),
    }
}

/// Flies `plan` in MuJoCo, renders the camera at its rate and hands every sample to `send`.
/// Each frame is rendered into the (RGB, depth) buffers `buffers` gives: ones the writer has
/// finished with, so a frame reuses memory instead of faulting in fresh pages. Ends after the
/// configured number of frames or at the first contact. Each physics step runs the stages in
/// order: plant half-step, contact, control, camera, actuation, IMU.
pub fn simulate(
    cfg: &GenConfig,
    plan: &SequencePlan,
    send: &mut dyn FnMut(Packet) -> Result<(), GenError>,
    buffers: &mut dyn FnMut() -> (Vec<u8>, Vec<f32>),
    timers: &mut SimTimers,
) -> Result<FlightSummary, GenError> {
    let xml = plan.scene_mjcf(cfg);
    let model = MjModel::from_xml_string(&xml)
        .map_err(|e| GenError::Mujoco(format!("loading the scene MJCF: {e}")))?;
    let params = &cfg.quadrotor;
    let (start, _) = plan.flight.sample(0.0);
    let rotation = UnitQuaternion::from_euler_angles(0.0, 0.0, start.yaw);
    let q = rotation.quaternion();
    let setup = PlantSetup {
        start_p: start.p,
        start_q: [q.w, q.i, q.j, q.k],
        physics_dt_s: cfg.sim.physics_dt_s,
        render: Some((cfg.camera.width, cfg.camera.height)),
    };
    let mut plant = Plant::new(&model, params, setup)?;
    let controller = Se3Controller::new(params);
    let dt_s = cfg.sim.physics_dt_s;
    let dt = dt_ns(cfg);
    let control_every = steps_per(cfg.sim.control_hz, dt_s);
    let imu_every = steps_per(cfg.sim.imu_hz, dt_s);
    let frames_wanted = u64::from(cfg.frames_per_sequence());
    let mut capture = FrameCapture::new(cfg, plan);
    let mut summary = FlightSummary {
        frames: 0,
        ended_by_contact: false,
        contact_time_s: None,
        contact_geom: None,
        stats: SequenceStats::new(),
    };
    let mut step = 0u64;
    let mut reference = (start, 0usize);
    while capture.next_frame < frames_wanted {
        let t0 = Instant::now();
        let time_ns = step * dt;
        let t = time_ns as f64 * 1e-9;
        plant.begin_step();
        if let Some(geom) = plant.contact() {
            summary.ended_by_contact = true;
            summary.contact_time_s = Some(t);
            summary.contact_geom = geom;
            break;
        }
        let state = plant.body();
        if step.is_multiple_of(control_every) {
            reference = plan.flight.sample(t);
            let command_krpm = controller.command(&state, &reference.0);
            let motors = Motors {
                command_krpm,
                rotor_krpm: plant.rotor_krpm(),
                thrust_n: plant.thrust_n(),
            };
            send(Packet::Motors(time_ns, motors))?;
            plant.command(command_krpm);
        }
        timers.physics_s += t0.elapsed().as_secs_f64();
        if step == frame_step(capture.next_frame, cfg.camera.rate_hz, dt_s) {
            let frame = capture.capture(&mut plant, buffers, timers, (&state, reference))?;
            send(Packet::Frame(Box::new(FramePacket { time_ns, ..frame })))?;
        }
        let t2 = Instant::now();
        plant.end_step();
        if step.is_multiple_of(imu_every) {
            let (accel, gyro) = plant.imu();
            send(Packet::Imu(time_ns, Imu { accel, gyro }))?;
        }
        step += 1;
        timers.physics_s += t2.elapsed().as_secs_f64();
    }
    summary.frames = capture.next_frame as u32;
    summary.stats = capture.stats;
    Ok(summary)
}

/// The camera stage of a sequence: renders a frame, labels it and adds it to the statistics.
struct FrameCapture<'a> {
    cfg: &'a GenConfig,
    plan: &'a SequencePlan,
    camera: PinholeCamera,
    camera_offset: Vector3<f64>,
    stats: SequenceStats,
    next_frame: u64,
}

impl<'a> FrameCapture<'a> {
    fn new(cfg: &'a GenConfig, plan: &'a SequencePlan) -> Self {
        Self {
            cfg,
            plan,
            camera: crate::dataset::camera_of(cfg),
            camera_offset: Vector3::from(cfg.camera.position_m),
            stats: SequenceStats::new(),
            next_frame: 0,
        }
    }

    /// The frame of the current state (its time stamp left at 0 for the caller to set).
    fn capture(
        &mut self,
        plant: &mut Plant<'_>,
        buffers: &mut dyn FnMut() -> (Vec<u8>, Vec<f32>),
        timers: &mut SimTimers,
        (state, (reference, segment)): (&BodyState, (Reference, usize)),
    ) -> Result<FramePacket, GenError> {
        let t1 = Instant::now();
        let (mut rgb, mut depth) = buffers();
        plant.render(&mut rgb, &mut depth)?;
        timers.render_s += t1.elapsed().as_secs_f64();
        let camera_in_world = state.p + state.world_from_body * self.camera_offset;
        let clearance = self.plan.world.sdf(camera_in_world.into());
        let labels = frame_labels(self.cfg, &self.camera, &depth, state);
        self.add_stats(state, clearance, &depth, &labels);
        let q = state.world_from_body.quaternion();
        let drone_state = DroneState {
            p: state.p.into(),
            v: state.v.into(),
            q: [q.w, q.i, q.j, q.k],
            w: state.w.into(),
            p_ref: reference.p,
            v_ref: reference.v,
            yaw_ref: reference.yaw,
            camera_clearance_m: clearance,
            segment: segment as u32,
        };
        let world_from_body = Transform {
            translation: state.p.into(),
            rotation: [q.w, q.i, q.j, q.k],
        };
        self.next_frame += 1;
        Ok(FramePacket {
            time_ns: 0,
            rgb,
            depth,
            state: drone_state,
            labels,
            world_from_body,
        })
    }

    fn add_stats(&mut self, state: &BodyState, clearance: f64, depth: &[f32], labels: &Labels) {
        let stats = &mut self.stats;
        let min_depth = depthgen_deploy::collision::min_depth(depth);
        let speed = state.v.norm();
        stats.clearance_m.add(clearance);
        stats.min_depth_m.add(f64::from(min_depth));
        stats.speed_mps.add(speed);
        stats.clearance_min_m = stats.clearance_min_m.min(clearance);
        stats.add_labels(labels.d_m, labels.c);
        stats.speed_max_mps = stats.speed_max_mps.max(speed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_steps_at_60_hz_on_2_ms() {
        // 1/60 s = 8.33 steps: frames land on steps 0, 9, 17, 25, 34.
        let steps: Vec<u64> = (0..5).map(|k| frame_step(k, 60.0, 0.002)).collect();
        assert_eq!(steps, vec![0, 9, 17, 25, 34]);
        assert_eq!(frame_step(3, 100.0, 0.002), 15);
    }
}
