use depthgen_deploy::QuadrotorParams;
use depthgen_deploy::quadrotor::GRAVITY;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use crate::trajectory::Reference;

/// The measured state the controller sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    pub p: Vector3<f64>,
    /// World-frame velocity.
    pub v: Vector3<f64>,
    pub world_from_body: UnitQuaternion<f64>,
    /// Body-frame angular velocity.
    pub w: Vector3<f64>,
}

/// Geometric tracking controller on SE(3) (Lee, Leok, McClamroch 2010) with the rotor allocation
/// of the X quadrotor; output = rotor speed commands in krpm.
#[derive(Debug, Clone)]
pub struct Se3Controller {
    params: QuadrotorParams,
    kx: Vector3<f64>,
    kv: Vector3<f64>,
    kr: Vector3<f64>,
    kw: Vector3<f64>,
    max_tilt_rad: f64,
}

fn vee(m: &Matrix3<f64>) -> Vector3<f64> {
    Vector3::new(m[(2, 1)], m[(0, 2)], m[(1, 0)])
}

impl Se3Controller {
    /// Gains from closed-loop natural frequencies: position 3 rad/s, attitude 15 rad/s (roll,
    /// pitch) and 6 rad/s (yaw), damping 0.8-0.9, scaled by mass and inertia.
    pub fn new(params: &QuadrotorParams) -> Self {
        let m = params.mass_kg;
        let j = Vector3::from(params.inertia);
        let (wp, zp) = (3.0, 0.9);
        let wa = Vector3::new(15.0, 15.0, 6.0);
        let za = 0.8;
        Self {
            params: params.clone(),
            kx: Vector3::new(1.0, 1.0, 1.3) * m * wp * wp,
            kv: Vector3::new(1.0, 1.0, 1.2) * 2.0 * zp * wp * m,
            kr: j.component_mul(&wa.component_mul(&wa)),
            kw: j.component_mul(&wa) * 2.0 * za,
            max_tilt_rad: 35f64.to_radians(),
        }
    }

    /// Rotor speed commands (krpm) that track `reference` from `state`.
    pub fn command(&self, state: &BodyState, reference: &Reference) -> [f64; 4] {
        let m = self.params.mass_kg;
        let e3 = Vector3::z();
        let ex = state.p - Vector3::from(reference.p);
        let ev = state.v - Vector3::from(reference.v);
        let mut force = -self.kx.component_mul(&ex) - self.kv.component_mul(&ev)
            + m * GRAVITY * e3
            + m * Vector3::from(reference.a);
        force.z = force.z.max(0.2 * m * GRAVITY);
        let horizontal = force.xy().norm();
        let limit = force.z * self.max_tilt_rad.tan();
        if horizontal > limit {
            let scale = limit / horizontal;
            force.x *= scale;
            force.y *= scale;
        }
        let rotation = state.world_from_body.to_rotation_matrix().into_inner();
        let b3 = force.normalize();
        let b1c = Vector3::new(reference.yaw.cos(), reference.yaw.sin(), 0.0);
        let b2 = b3.cross(&b1c).normalize();
        let b1 = b2.cross(&b3);
        let desired = Matrix3::from_columns(&[b1, b2, b3]);
        let thrust = force.dot(&(rotation * e3));
        let er = 0.5 * vee(&(desired.transpose() * rotation - rotation.transpose() * desired));
        let w_desired = rotation.transpose() * desired * Vector3::new(0.0, 0.0, reference.yaw_rate);
        let ew = state.w - w_desired;
        let j = Matrix3::from_diagonal(&Vector3::from(self.params.inertia));
        let torque = -self.kr.component_mul(&er) - self.kw.component_mul(&ew)
            + state.w.cross(&(j * state.w));
        self.params.allocate(thrust, [torque.x, torque.y, torque.z])
    }
}
