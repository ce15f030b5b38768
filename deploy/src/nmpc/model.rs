//! Quadrotor dynamics of thesis eq. 4.2-4.3 with rotor speeds (krpm) as inputs, their exact
//! Jacobians, and one RK4 step with its exact sensitivities (the derivative of the discrete map,
//! as acados' ERK integrator computes by forward differentiation).

use nalgebra::{SMatrix, SVector};

use crate::QuadrotorParams;
use crate::quadrotor::GRAVITY;

pub const NX: usize = 13;
pub const NU: usize = 4;

/// [p, v, q (w, x, y, z), w]
pub type State = SVector<f64, NX>;
pub type Input = SVector<f64, NU>;
pub type StateJacobian = SMatrix<f64, NX, NX>;
pub type InputJacobian = SMatrix<f64, NX, NU>;

/// Continuous dynamics xdot = f(x, u).
pub fn ode(q: &QuadrotorParams, x: &State, u: &Input) -> State {
    let (qw, qx, qy, qz) = (x[6], x[7], x[8], x[9]);
    let (wx, wy, wz) = (x[10], x[11], x[12]);
    let s = u.map(|ui| ui * ui);
    let thrust = q.kf * (s[0] + s[1] + s[2] + s[3]);
    let kl = q.kf * q.arm_m;
    let tau = [
        kl * (s[0] + s[1] - s[2] - s[3]),
        kl * (-s[0] + s[1] + s[2] - s[3]),
        q.ktau * (s[0] - s[1] + s[2] - s[3]),
    ];
    let [jx, jy, jz] = q.inertia;
    let a = thrust / q.mass_kg;
    let rz = [
        2.0 * (qx * qz + qw * qy),
        2.0 * (qy * qz - qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    ];
    State::from([
        x[3],
        x[4],
        x[5],
        rz[0] * a,
        rz[1] * a,
        rz[2] * a - GRAVITY,
        0.5 * (-qx * wx - qy * wy - qz * wz),
        0.5 * (qw * wx + qy * wz - qz * wy),
        0.5 * (qw * wy - qx * wz + qz * wx),
        0.5 * (qw * wz + qx * wy - qy * wx),
        (tau[0] - (jz - jy) * wy * wz) / jx,
        (tau[1] - (jx - jz) * wz * wx) / jy,
        (tau[2] - (jy - jx) * wx * wy) / jz,
    ])
}

/// Jacobians (df/dx, df/du) of [`ode`].
pub fn ode_jacobians(q: &QuadrotorParams, x: &State, u: &Input) -> (StateJacobian, InputJacobian) {
    let (qw, qx, qy, qz) = (x[6], x[7], x[8], x[9]);
    let (wx, wy, wz) = (x[10], x[11], x[12]);
    let [jx, jy, jz] = q.inertia;
    let m = q.mass_kg;
    let s: f64 = u.iter().map(|ui| ui * ui).sum();
    let a = q.kf * s / m;
    let mut fx = StateJacobian::zeros();
    for i in 0..3 {
        fx[(i, 3 + i)] = 1.0;
    }
    // d(rz)/d(qw, qx, qy, qz), times thrust / m
    let drz = [
        [2.0 * qy, 2.0 * qz, 2.0 * qw, 2.0 * qx],
        [-2.0 * qx, -2.0 * qw, 2.0 * qz, 2.0 * qy],
        [0.0, -4.0 * qx, -4.0 * qy, 0.0],
    ];
    for (i, row) in drz.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            fx[(3 + i, 6 + j)] = a * v;
        }
    }
    let dq_dq = [
        [0.0, -wx, -wy, -wz],
        [wx, 0.0, wz, -wy],
        [wy, -wz, 0.0, wx],
        [wz, wy, -wx, 0.0],
    ];
    let dq_dw = [[-qx, -qy, -qz], [qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw]];
    for i in 0..4 {
        for j in 0..4 {
            fx[(6 + i, 6 + j)] = 0.5 * dq_dq[i][j];
        }
        for j in 0..3 {
            fx[(6 + i, 10 + j)] = 0.5 * dq_dw[i][j];
        }
    }
    fx[(10, 11)] = -(jz - jy) * wz / jx;
    fx[(10, 12)] = -(jz - jy) * wy / jx;
    fx[(11, 10)] = -(jx - jz) * wz / jy;
    fx[(11, 12)] = -(jx - jz) * wx / jy;
    fx[(12, 10)] = -(jy - jx) * wy / jz;
    fx[(12, 11)] = -(jy - jx) * wx / jz;

    let mut fu = InputJacobian::zeros();
    let rz = [
        2.0 * (qx * qz + qw * qy),
        2.0 * (qy * qz - qw * qx),
        1.0 - 2.0 * (qx * qx + qy * qy),
    ];
    let kl = q.kf * q.arm_m;
    let tx = [1.0, 1.0, -1.0, -1.0];
    let ty = [-1.0, 1.0, 1.0, -1.0];
    let tz = [1.0, -1.0, 1.0, -1.0];
    for k in 0..NU {
        let ds = 2.0 * u[k];
        for i in 0..3 {
            fu[(3 + i, k)] = rz[i] * q.kf * ds / m;
        }
        fu[(10, k)] = kl * tx[k] * ds / jx;
        fu[(11, k)] = kl * ty[k] * ds / jy;
        fu[(12, k)] = q.ktau * tz[k] * ds / jz;
    }
    (fx, fu)
}

/// One classic RK4 step of length `h`.
pub fn rk4(q: &QuadrotorParams, x: &State, u: &Input, h: f64) -> State {
    let k1 = ode(q, x, u);
    let k2 = ode(q, &(x + k1 * (h / 2.0)), u);
    let k3 = ode(q, &(x + k2 * (h / 2.0)), u);
    let k4 = ode(q, &(x + k3 * h), u);
    x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0)
}

/// One RK4 step and its exact Jacobians (dF/dx, dF/du).
pub fn rk4_with_jacobians(
    q: &QuadrotorParams,
    x: &State,
    u: &Input,
    h: f64,
) -> (State, StateJacobian, InputJacobian) {
    let eye = StateJacobian::identity();
    let k1 = ode(q, x, u);
    let (a1, b1) = ode_jacobians(q, x, u);
    let x2 = x + k1 * (h / 2.0);
    let k2 = ode(q, &x2, u);
    let (a2, b2) = ode_jacobians(q, &x2, u);
    // d(stage state)/dz and d(k)/dz, split into x and u parts.
    let dk1x = a1;
    let dk1u = b1;
    let dk2x = a2 * (eye + dk1x * (h / 2.0));
    let dk2u = a2 * (dk1u * (h / 2.0)) + b2;
    let x3 = x + k2 * (h / 2.0);
    let k3 = ode(q, &x3, u);
    let (a3, b3) = ode_jacobians(q, &x3, u);
    let dk3x = a3 * (eye + dk2x * (h / 2.0));
    let dk3u = a3 * (dk2u * (h / 2.0)) + b3;
    let x4 = x + k3 * h;
    let k4 = ode(q, &x4, u);
    let (a4, b4) = ode_jacobians(q, &x4, u);
    let dk4x = a4 * (eye + dk3x * h);
    let dk4u = a4 * (dk3u * h) + b4;
    let next = x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (h / 6.0);
    let fx = eye + (dk1x + dk2x * 2.0 + dk3x * 2.0 + dk4x) * (h / 6.0);
    let fu = (dk1u + dk2u * 2.0 + dk3u * 2.0 + dk4u) * (h / 6.0);
    (next, fx, fu)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> (QuadrotorParams, State, Input) {
        let q = QuadrotorParams::default();
        let mut x = State::zeros();
        x.copy_from_slice(&[
            0.3, -0.2, 1.0, 0.5, -0.4, 0.2, 0.0, 0.0, 0.0, 0.0, 0.7, -1.1, 0.4,
        ]);
        let quat = nalgebra::Vector4::new(0.9, 0.1, -0.3, 0.2).normalize();
        x.fixed_rows_mut::<4>(6).copy_from(&quat);
        (q, x, Input::new(6.5, 7.2, 8.1, 5.9))
    }

    #[test]
    fn hover_is_an_equilibrium() {
        let q = QuadrotorParams::default();
        let mut x = State::zeros();
        x[6] = 1.0;
        let h = q.hover_krpm();
        assert!(ode(&q, &x, &Input::repeat(h)).norm() < 1e-12);
    }

    #[test]
    fn jacobians_match_central_differences() {
        let (q, x, u) = sample();
        let (fx, fu) = ode_jacobians(&q, &x, &u);
        let (_, gx, gu) = rk4_with_jacobians(&q, &x, &u, 0.05);
        let e = 1e-6;
        for j in 0..NX {
            let mut d = State::zeros();
            d[j] = e;
            let num = (ode(&q, &(x + d), &u) - ode(&q, &(x - d), &u)) / (2.0 * e);
            assert!((num - fx.column(j)).norm() < 1e-7, "df/dx column {j}");
            let num = (rk4(&q, &(x + d), &u, 0.05) - rk4(&q, &(x - d), &u, 0.05)) / (2.0 * e);
            assert!((num - gx.column(j)).norm() < 1e-7, "dF/dx column {j}");
        }
        for j in 0..NU {
            let mut d = Input::zeros();
            d[j] = e;
            let num = (ode(&q, &x, &(u + d)) - ode(&q, &x, &(u - d))) / (2.0 * e);
            assert!((num - fu.column(j)).norm() < 1e-7, "df/du column {j}");
            let num = (rk4(&q, &x, &(u + d), 0.05) - rk4(&q, &x, &(u - d), 0.05)) / (2.0 * e);
            assert!((num - gu.column(j)).norm() < 1e-7, "dF/du column {j}");
        }
        assert!((rk4_with_jacobians(&q, &x, &u, 0.05).0 - rk4(&q, &x, &u, 0.05)).norm() < 1e-15);
    }
}
