//! The plant of a simulated flight (dataset sequences and closed-loop flights): the scene in
//! MuJoCo stepped in two halves, the rotors with their first-order lag, contacts, the IMU and
//! the offscreen camera.

use depthgen_deploy::quadrotor::QuadrotorParams;
use mujoco_rs::prelude::*;

use crate::GenError;
use crate::controller::BodyState;
use crate::drone::names;
use crate::render::CameraRenderer;
use crate::sequence::body_state;

/// Where a flight starts and what the plant renders.
#[derive(Debug, Clone, Copy)]
pub(crate) struct PlantSetup {
    pub(crate) start_p: [f64; 3],
    /// world_from_body at the start (w, x, y, z).
    pub(crate) start_q: [f64; 4],
    pub(crate) physics_dt_s: f64,
    /// The render camera's size (width, height); None: no renderer.
    pub(crate) render: Option<(u32, u32)>,
}

/// MuJoCo's state of one flight, stepped in two halves (`mj_step1`, controls, `mj_step2`).
pub(crate) struct Plant<'m> {
    model: &'m MjModel,
    data: MjData<&'m MjModel>,
    renderer: Option<CameraRenderer>,
    /// Rotor thrust coefficient: thrust = kf * krpm^2 per rotor.
    kf: f64,
    /// The motors' first-order lag per physics step, 1 - exp(-dt / tau).
    lag: f64,
    rotor_krpm: [f64; 4],
    command_krpm: [f64; 4],
}

impl<'m> Plant<'m> {
    /// The drone at the setup's start pose, rotors at hover.
    pub(crate) fn new(
        model: &'m MjModel,
        params: &QuadrotorParams,
        setup: PlantSetup,
    ) -> Result<Self, GenError> {
        let mut data = MjData::new(model);
        let camera_id = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, names::CAMERA)
            .ok_or_else(|| GenError::Mujoco("no fpv camera in the scene".into()))?;
        let renderer = match setup.render {
            Some((width, height)) => Some(CameraRenderer::new(model, camera_id, width, height)?),
            None => None,
        };
        {
            let qpos = data.qpos_mut();
            qpos[..3].copy_from_slice(&setup.start_p);
            qpos[3..7].copy_from_slice(&setup.start_q);
        }
        data.forward();
        let lag = if params.motor_tau_s > 0.0 {
            1.0 - (-setup.physics_dt_s / params.motor_tau_s).exp()
        } else {
            1.0
        };
        let hover = params.hover_krpm();
        Ok(Self {
            model,
            data,
            renderer,
            kf: params.kf,
            lag,
            rotor_krpm: [hover; 4],
            command_krpm: [hover; 4],
        })
    }

    /// The first half of a physics step: positions, contacts, forces up to the controls.
    pub(crate) fn begin_step(&mut self) {
        self.data.step1();
    }

    /// The body's state after `begin_step`.
    pub(crate) fn body(&self) -> BodyState {
        body_state(&self.data)
    }

    /// The geom the drone touches, if any contact exists (`Some(None)`: a contact whose other
    /// geom has no name).
    pub(crate) fn contact(&self) -> Option<Option<String>> {
        if self.data.ffi().ncon <= 0 {
            return None;
        }
        let contact = &self.data.contact()[0];
        let is_drone = |g: i32| {
            self.model
                .id_to_name(MjtObjBase::mjOBJ_GEOM, g as usize)
                .is_some_and(|n| n.starts_with("drone_"))
        };
        let other = if is_drone(contact.geom1) {
            contact.geom2
        } else {
            contact.geom1
        };
        Some(
            self.model
                .id_to_name(MjtObjBase::mjOBJ_GEOM, other as usize)
                .map(str::to_string),
        )
    }

    /// The camera's RGB and depth of the current state.
    pub(crate) fn render(
        &mut self,
        rgb: &mut Vec<u8>,
        depth: &mut Vec<f32>,
    ) -> Result<(), GenError> {
        match self.renderer.as_mut() {
            Some(renderer) => renderer.render(&mut self.data, rgb, depth),
            None => Err(GenError::Render(
                "this flight has no camera renderer".into(),
            )),
        }
    }

    /// The rotors' speeds now, krpm.
    pub(crate) fn rotor_krpm(&self) -> [f64; 4] {
        self.rotor_krpm
    }

    /// Rotor thrusts now, N.
    pub(crate) fn thrust_n(&self) -> [f64; 4] {
        self.rotor_krpm.map(|u| self.kf * u * u)
    }

    /// The command just given with what the rotors do now (the dataset's `/drone/motors`).
    pub(crate) fn motors(&self, command_krpm: [f64; 4]) -> depthgen_datasets::Motors {
        depthgen_datasets::Motors {
            command_krpm,
            rotor_krpm: self.rotor_krpm(),
            thrust_n: self.thrust_n(),
        }
    }

    /// The IMU after `end_step`: accelerometer (m/s^2) and gyro (rad/s), body frame.
    pub(crate) fn imu(&self) -> ([f64; 3], [f64; 3]) {
        let s = self.data.sensordata();
        ([s[0], s[1], s[2]], [s[3], s[4], s[5]])
    }

    /// The controller's rotor command, held until the next one.
    pub(crate) fn command(&mut self, rotor_krpm: [f64; 4]) {
        self.command_krpm = rotor_krpm;
    }

    /// The rotors follow the command through their lag, then the second half of the step.
    pub(crate) fn end_step(&mut self) {
        for (i, u) in self.rotor_krpm.iter_mut().enumerate() {
            *u += self.lag * (self.command_krpm[i] - *u);
        }
        let ctrl = self.data.ctrl_mut();
        for i in 0..4 {
            ctrl[i] = self.kf * self.rotor_krpm[i] * self.rotor_krpm[i];
        }
        self.data.step2();
    }
}
