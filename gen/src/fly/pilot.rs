//! The control stage at the control rate: the (noisy) state to the controller, its rotor command
//! back, the mission clock replayed for the pictures and the flight's MCAP.

use std::time::Instant;

use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::CollisionModel;
use depthgen_deploy::collision::smooth::grid_patches_in_world;
use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::runtime::escape::{Escape, EscapeConfig};
use depthgen_deploy::runtime::planner::{Planner, PlannerConfig};
use depthgen_deploy::runtime::protocol::{CommandMsg, MissionMsg, StateMsg};
use depthgen_deploy::runtime::speed::{SpeedGovernor, SpeedGovernorConfig};
use depthgen_deploy::runtime::{
    ControllerConfig, ReferenceGovernor, ReferenceYaw, lateral_slack_offset, line_reference,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::link::{ControlLink, Delivery, FrameObstacles};
use super::record::FlightLog;
use super::writer::FlightWriter;
use super::{ControllerChoice, FlightTiming, FlyConfig};
use crate::GenError;
use crate::controller::BodyState;
use crate::sequence::{mix_seed, steps_per};

/// The controller link with the mission it flies and what the loop measures of it.
pub(super) struct Pilot {
    link: ControlLink,
    mission: MissionMsg,
    /// The controller's mission clock, replayed here for the pictures (same states, same clock).
    governor: ReferenceGovernor,
    /// The controller's lateral slack, replayed with the clock.
    lateral_slack_m: f64,
    /// The controller's reference lead, s (the escape's reference starts this far ahead).
    governor_lead_s: f64,
    /// The controller's escape direction, replayed on the frames it is delivered.
    escape: Escape,
    escape_cfg: EscapeConfig,
    /// The controller's gap planner, replayed on the same frames.
    planner: Planner,
    planner_cfg: PlannerConfig,
    /// The controller's speed governor, replayed on the same frames and states, and the rate
    /// it gave the last control step.
    speed: SpeedGovernor,
    speed_cfg: SpeedGovernorConfig,
    speed_rate: f64,
    /// The collision model and camera the controller makes a grid's patches with.
    model: CollisionModel,
    camera: PinholeCamera,
    /// The controller's reference heading, replayed for the MCAP's reference attitude.
    reference_yaw: ReferenceYaw,
    nmpc_dt_s: f64,
    control_every: u64,
    state_noise: [f64; 2],
    /// The velocity of the last measured state (the planner's arcs start along it).
    velocity: [f64; 3],
    rng: ChaCha8Rng,
    x_ref: Vec<State>,
    /// The line reference (position, velocity) of the last control step.
    reference: ([f64; 3], [f64; 3]),
    /// The reference heading of the last control step, rad.
    reference_yaw_rad: f64,
    pub(super) timing: FlightTiming,
}

impl Pilot {
    /// Opens the controller (in process or cfmpc) and sends it the mission.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn new(
        cfg: &FlyConfig,
        nmpc: NmpcConfig,
        camera: PinholeCamera,
        (start, goal): ([f64; 3], [f64; 3]),
        (seed, index): (u64, u32),
        choice: &ControllerChoice,
    ) -> Result<Self, GenError> {
        let mut x = State::zeros();
        x.fixed_rows_mut::<3>(0).copy_from_slice(&start);
        x[6] = 1.0;
        let dt_s = cfg.physics_dt_s;
        // Memory in whole physics steps.
        let keep_steps = (cfg.memory_s / dt_s).round() as u64;
        let horizon = nmpc.horizon;
        let nmpc_dt_s = nmpc.dt_s;
        let controller = ControllerConfig {
            nmpc,
            camera,
            memory_s: keep_steps as f64 * dt_s,
            memory_range_m: cfg.memory_range_m,
            clearance_memory_s: (cfg.clearance_memory_s / dt_s).round() * dt_s,
            clearance_merge_m: cfg.clearance_merge_m,
            perception_timeout_s: 0.25,
            state_timeout_s: 1.0,
            reference_lead_s: cfg.reference_lead_s,
            reference_yaw: cfg.reference_yaw,
            reference_lateral_slack_m: cfg.reference_lateral_slack_m,
            escape: cfg.escape,
            planner: cfg.planner,
            speed_governor: cfg.speed_governor,
            speed_bound_ratio: cfg.speed_bound_ratio,
            grid_rise_mps: cfg.grid_rise_mps,
            px4: None,
        };
        let model = controller.nmpc.collision.model;
        let mut link = ControlLink::open(choice, controller, &x)?;
        let mission = MissionMsg {
            start,
            goal,
            speed_mps: cfg.speed_mps,
            hold_s: 0.5,
        };
        link.mission(0, mission)?;
        Ok(Self {
            link,
            mission,
            governor: ReferenceGovernor::new(cfg.reference_lead_s),
            lateral_slack_m: cfg.reference_lateral_slack_m,
            governor_lead_s: cfg.reference_lead_s,
            escape: Escape::default(),
            escape_cfg: cfg.escape,
            planner: Planner::default(),
            planner_cfg: cfg.planner,
            speed: SpeedGovernor::default(),
            speed_cfg: cfg.speed_governor,
            speed_rate: 1.0,
            model,
            camera,
            reference_yaw: cfg.reference_yaw,
            nmpc_dt_s,
            control_every: steps_per(cfg.control_hz, dt_s),
            state_noise: cfg.state_noise,
            velocity: [0.0; 3],
            rng: ChaCha8Rng::seed_from_u64(mix_seed(seed, u64::from(index) ^ 0x5eed)),
            x_ref: vec![State::zeros(); horizon + 1],
            reference: (start, [0.0; 3]),
            reference_yaw_rad: 0.0,
            timing: FlightTiming::default(),
        })
    }

    /// Delivers a frame's obstacles to the controller, and replays its escape decision and its
    /// speed governor's target.
    pub(super) fn deliver(&mut self, d: Delivery) -> Result<(), GenError> {
        if self.escape_cfg.is_on() || self.planner_cfg.is_on() || !self.speed_cfg.is_off() {
            let pose = (d.camera_in_world, d.world_from_camera);
            let grid_world;
            let patches = match &d.obstacles {
                FrameObstacles::Grid(depth_m) => {
                    let mut cells = Vec::new();
                    grid_world =
                        grid_patches_in_world(&self.model, depth_m, &self.camera, pose, &mut cells);
                    &grid_world
                }
                FrameObstacles::Patches(p) => p,
            };
            if self.escape_cfg.is_on() {
                self.escape.on_frame(
                    &self.escape_cfg,
                    &self.model,
                    patches,
                    pose,
                    &self.mission,
                    self.lateral_slack_m,
                );
            }
            if self.planner_cfg.is_on() {
                let tan_half_fovx = f64::from(self.camera.width) / 2.0 / self.camera.fx;
                self.planner.on_frame(
                    &self.planner_cfg,
                    &self.model,
                    patches,
                    pose,
                    tan_half_fovx,
                    self.velocity,
                    &self.mission,
                );
            }
            self.speed
                .on_frame(&self.speed_cfg, patches, d.camera_in_world, &self.mission);
        }
        self.link.deliver(d)
    }

    /// The line reference (position, velocity) of the last control step.
    pub(super) fn reference(&self) -> ([f64; 3], [f64; 3]) {
        self.reference
    }

    /// The reference heading of the last control step (about world z from world x), rad.
    pub(super) fn reference_yaw_rad(&self) -> f64 {
        self.reference_yaw_rad
    }

    /// Whether `step` is a control step.
    pub(super) fn is_due(&self, step: u64) -> bool {
        step.is_multiple_of(self.control_every)
    }

    /// One control step: the measured state out, the command back, logged and recorded.
    pub(super) fn control(
        &mut self,
        (step, time_ns): (u64, u64),
        state: &BodyState,
        log: &mut FlightLog,
        writer: Option<&mut FlightWriter>,
    ) -> Result<CommandMsg, GenError> {
        let measured = self.measure(state);
        let t0 = Instant::now();
        let cmd = self.link.state(time_ns, &measured)?;
        self.velocity = measured.v;
        self.timing.solve_us.push(f64::from(cmd.solve_us));
        self.timing.link_us.push(t0.elapsed().as_secs_f64() * 1e6);
        self.speed_rate = self.speed.scale_at(&self.speed_cfg, time_ns);
        let mission_t =
            self.governor
                .advance_at_rate(&self.mission, 0, time_ns, measured.p, self.speed_rate);
        let shift = lateral_slack_offset(&self.mission, measured.p, self.lateral_slack_m);
        let reference = self.reference_at(measured.p, mission_t, shift, 0.0);
        self.reference = reference;
        let sample_path = step.is_multiple_of(self.control_every * 2);
        log.control_step(
            time_ns,
            state,
            reference.0,
            self.link
                .carries_c()
                .then_some(f64::from(cmd.collision_probability)),
            sample_path,
        );
        let attitude =
            self.reference_yaw
                .attitude_toward(self.mission.start, self.mission.goal, measured.v);
        self.reference_yaw_rad = yaw_of(attitude);
        if let Some(w) = writer {
            self.fill_reference(measured.p, mission_t, shift, attitude);
            let q = state.world_from_body.quaternion();
            w.write_control(
                time_ns,
                state,
                [q.w, q.i, q.j, q.k],
                reference,
                (self.link.nmpc(), &cmd),
                &self.x_ref,
                log.min_clearance_m,
            )?;
        }
        Ok(cmd)
    }

    /// The state the controller sees: the true one plus the configured Gaussian noise.
    fn measure(&mut self, state: &BodyState) -> StateMsg {
        let q = state.world_from_body.quaternion();
        let [sp, sv] = self.state_noise;
        let mut p = [0.0; 3];
        let mut v = [0.0; 3];
        for i in 0..3 {
            p[i] = state.p[i] + if sp > 0.0 { sp * self.noise() } else { 0.0 };
            v[i] = state.v[i] + if sv > 0.0 { sv * self.noise() } else { 0.0 };
        }
        StateMsg {
            p,
            v,
            q: [q.w, q.i, q.j, q.k],
            w: state.w.into(),
        }
    }

    /// Box-Muller: a standard normal draw, deterministic per flight.
    fn noise(&mut self) -> f64 {
        let u1: f64 = 1.0 - self.rng.random::<f64>();
        let u2: f64 = self.rng.random();
        (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
    }

    /// The reference `t` s ahead for a drone at `p` (as the controller builds it): the line
    /// at mission time `mission_t` + `t` moved by the lateral slack's `shift`, or toward the
    /// held escape target.
    fn reference_at(
        &self,
        p: [f64; 3],
        mission_t: f64,
        shift: [f64; 3],
        t: f64,
    ) -> ([f64; 3], [f64; 3]) {
        let speed_lead = (self.mission.speed_mps, self.governor_lead_s);
        let rate = self.speed_rate;
        let line = || {
            let (rp, rv) = line_reference(&self.mission, mission_t + t * rate);
            (
                std::array::from_fn(|i| rp[i] + shift[i]),
                rv.map(|v| v * rate),
            )
        };
        if !self.planner.path().is_empty() {
            let governed = (speed_lead.0 * rate, speed_lead.1);
            return self.planner.reference(p, governed, t, line);
        }
        self.escape.reference(p, speed_lead, t, line)
    }

    /// The reference at the NMPC's nodes for a drone at `p` (see [`Self::reference_at`]),
    /// facing `attitude`.
    fn fill_reference(&mut self, p: [f64; 3], mission_t: f64, shift: [f64; 3], attitude: [f64; 4]) {
        for j in 0..self.x_ref.len() {
            let (rp, rv) = self.reference_at(p, mission_t, shift, j as f64 * self.nmpc_dt_s);
            let node = &mut self.x_ref[j];
            *node = State::zeros();
            node.fixed_rows_mut::<3>(0).copy_from_slice(&rp);
            node.fixed_rows_mut::<3>(3).copy_from_slice(&rv);
            node.fixed_rows_mut::<4>(6).copy_from_slice(&attitude);
        }
    }
}

/// The heading of a level attitude quaternion (w, x, y, z) about world z, rad.
pub(super) fn yaw_of(q: [f64; 4]) -> f64 {
    2.0 * q[3].atan2(q[0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fly::FlyConfig;
    use crate::fly::link::{Delivery, FrameObstacles};

    /// The pictures' and the MCAP's reference is the one the controller tracks, also while the
    /// speed governor slows a 4 m/s mission for a wall of obstacles 2 m ahead.
    #[test]
    fn the_replayed_reference_is_the_controllers_under_the_speed_governor() {
        let cfg = FlyConfig {
            speed_mps: 4.0,
            ..FlyConfig::default()
        };
        let (slowed, _) = replayed_reference_is_the_controllers(&cfg, vec![2.0; 28]);
        assert!(slowed, "the governor never acted");
    }

    /// With the gap planner on, before a wall 3 m ahead open in its two left columns (world
    /// +y): the replayed reference is still the controller's, and it leaves the line.
    #[test]
    fn the_replayed_reference_is_the_controllers_with_the_planner() {
        let cfg = FlyConfig {
            planner: depthgen_deploy::runtime::planner::PlannerConfig::on(),
            ..FlyConfig::default()
        };
        let grid = (0..28)
            .map(|i| if i % 7 < 2 { 10.0 } else { 3.0 })
            .collect();
        let (_, max_y_off) = replayed_reference_is_the_controllers(&cfg, grid);
        assert!(
            max_y_off > 0.3,
            "the reference followed the path left: {max_y_off} m"
        );
    }

    /// The same with the planner's arcs (their start follows the replayed states' velocity).
    #[test]
    fn the_replayed_reference_is_the_controllers_with_the_planners_arcs() {
        let cfg = FlyConfig {
            planner: depthgen_deploy::runtime::planner::PlannerConfig {
                arcs: true,
                ..depthgen_deploy::runtime::planner::PlannerConfig::on()
            },
            ..FlyConfig::default()
        };
        let grid = (0..28)
            .map(|i| if i % 7 < 2 { 10.0 } else { 3.0 })
            .collect();
        let (_, max_y_off) = replayed_reference_is_the_controllers(&cfg, grid);
        assert!(max_y_off > 0.3, "the reference bent left: {max_y_off} m");
    }

    /// Flies 150 control steps of a drone held at the start before `grid` and checks the
    /// replayed reference against the controller's first node: whether the governor slowed it
    /// and the reference's largest move toward world +y off the line.
    fn replayed_reference_is_the_controllers(cfg: &FlyConfig, grid: Vec<f32>) -> (bool, f64) {
        let camera =
            PinholeCamera::from_fovy(cfg.camera.width, cfg.camera.height, cfg.camera.fovy_deg);
        let (start, goal) = ([1.5, 5.0, 1.5], [25.0, 5.0, 1.5]);
        let mut pilot = Pilot::new(
            cfg,
            NmpcConfig::default(),
            camera,
            (start, goal),
            (0, 0),
            &ControllerChoice::InProcess,
        )
        .unwrap();
        // Camera at the start looking along world x (optical: x right = world -y, y down =
        // world -z, z forward = world x).
        let world_from_camera = [0.5, -0.5, 0.5, -0.5];
        pilot
            .deliver(Delivery {
                due_step: 0,
                frame_ns: 0,
                camera_in_world: start,
                world_from_camera,
                obstacles: FrameObstacles::Grid(grid),
            })
            .unwrap();
        let mut log = FlightLog::new(start);
        let state = BodyState {
            p: nalgebra::Vector3::from(start),
            v: nalgebra::Vector3::zeros(),
            world_from_body: nalgebra::UnitQuaternion::identity(),
            w: nalgebra::Vector3::zeros(),
        };
        let (mut slowed, mut max_y_off) = (false, 0.0_f64);
        for k in 1..=150u64 {
            let time_ns = k * 10_000_000;
            pilot.control((k, time_ns), &state, &mut log, None).unwrap();
            let ours = pilot.reference();
            let controller = pilot.link.controller().unwrap();
            let node = &controller.reference_nodes()[0];
            for i in 0..3 {
                assert!(
                    (ours.0[i] - node[i]).abs() < 1e-9,
                    "step {k}: {ours:?} vs {node}"
                );
                assert!(
                    (ours.1[i] - node[3 + i]).abs() < 1e-9,
                    "step {k}: {ours:?} vs {node}"
                );
            }
            slowed |= pilot.speed_rate < 0.99;
            max_y_off = max_y_off.max(ours.0[1] - start[1]);
        }
        (slowed, max_y_off)
    }
}
