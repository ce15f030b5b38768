use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};

/// Standard gravity in m/s^2.
pub const GRAVITY: f64 = 9.81;

/// The reference quadrotor (ARCHITECTURE.md, "Deployment"): X layout, rotors 0..3 at
/// (+l,+l), (-l,+l), (-l,-l), (+l,-l) in the body frame, spinning +,-,+,- about body z.
/// Thrust per rotor = kf * u^2 with u in krpm; yaw torque = ktau * u^2 (thesis eq. 4.2-4.3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct QuadrotorParams {
    pub mass_kg: f64,
    /// Diagonal of the body inertia, kg m^2.
    pub inertia: [f64; 3],
    /// Moment arm of each rotor along body x and y, m.
    pub arm_m: f64,
    /// Thrust coefficient, N / krpm^2.
    pub kf: f64,
    /// Yaw torque coefficient, N m / krpm^2.
    pub ktau: f64,
    /// Rotor speed bounds, krpm.
    pub rotor_krpm_max: f64,
    /// First-order motor time constant, s.
    pub motor_tau_s: f64,
}

impl Default for QuadrotorParams {
    fn default() -> Self {
        let mass_kg = 1.3;
        let rotor_krpm_max = 10.0;
        // Full thrust = 2 x weight.
        let kf = 2.0 * mass_kg * GRAVITY / (4.0 * rotor_krpm_max * rotor_krpm_max);
        Self {
            mass_kg,
            inertia: [0.012, 0.012, 0.02],
            arm_m: 0.15,
            kf,
            ktau: 0.016 * kf,
            rotor_krpm_max,
            motor_tau_s: 0.03,
        }
    }
}

impl QuadrotorParams {
    /// Rotor speed at which the four rotors carry the weight, krpm.
    pub fn hover_krpm(&self) -> f64 {
        (self.mass_kg * GRAVITY / (4.0 * self.kf)).sqrt()
    }

    /// Largest thrust of one rotor, N.
    pub fn rotor_thrust_max(&self) -> f64 {
        self.kf * self.rotor_krpm_max * self.rotor_krpm_max
    }

    /// Maps rotor thrusts (N) to [collective thrust, tau_x, tau_y, tau_z].
    pub fn mixer(&self) -> Matrix4<f64> {
        let l = self.arm_m;
        let c = self.ktau / self.kf;
        Matrix4::new(
            1.0, 1.0, 1.0, 1.0, //
            l, l, -l, -l, //
            -l, l, l, -l, //
            c, -c, c, -c,
        )
    }

    /// Rotor speeds (krpm, clipped to the bounds) that best produce a collective thrust (N) and
    /// body torques (N m).
    pub fn allocate(&self, thrust: f64, torque: [f64; 3]) -> [f64; 4] {
        let wrench = Vector4::new(thrust, torque[0], torque[1], torque[2]);
        let inverse = self
            .mixer()
            .try_inverse()
            .expect("the X mixer is invertible for a positive arm and ktau");
        let rotor_thrust = inverse * wrench;
        let max = self.rotor_thrust_max();
        std::array::from_fn(|i| (rotor_thrust[i].clamp(0.0, max) / self.kf).sqrt())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_speed_matches_design() {
        let q = QuadrotorParams::default();
        assert!((q.hover_krpm() - 50f64.sqrt()).abs() < 1e-12);
        let u = q.allocate(q.mass_kg * GRAVITY, [0.0; 3]);
        for ui in u {
            assert!((ui - q.hover_krpm()).abs() < 1e-9);
        }
    }

    #[test]
    fn mixer_matches_anchor_torques() {
        // tau_x = kf l (s0+s1-s2-s3), tau_y = kf l (-s0+s1+s2-s3), tau_z = ktau (s0-s1+s2-s3).
        let q = QuadrotorParams::default();
        let s = [1.0, 2.0, 3.0, 5.0];
        let w = q.mixer() * Vector4::from_iterator(s.iter().map(|si| q.kf * si));
        let l = q.arm_m;
        assert!((w[1] - q.kf * l * (s[0] + s[1] - s[2] - s[3])).abs() < 1e-12);
        assert!((w[2] - q.kf * l * (-s[0] + s[1] + s[2] - s[3])).abs() < 1e-12);
        assert!((w[3] - q.ktau * (s[0] - s[1] + s[2] - s[3])).abs() < 1e-12);
    }
}
