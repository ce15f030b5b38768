//! The motor model that turns the NMPC's rotor speeds into what PX4 takes: a body wrench
//! (collective thrust, torques) normalised the way PX4's control allocator reads
//! `vehicle_thrust_setpoint` / `vehicle_torque_setpoint`, or per-motor commands for
//! `actuator_motors`. The rotors are PX4's own `CA_ROTORn_*` parameters (position in FRD,
//! thrust coefficient CT = full thrust of one motor in N, moment ratio KM, positive for a
//! counter-clockwise rotor seen from above), so the same numbers go into PX4 and into cfmpc.
//!
//! PX4 (`ControlAllocationPseudoInverse`) allocates u = M' c with M = pinv(B), B the 6 x n
//! effectiveness (moment = CT (r x a) - CT KM a, thrust = CT a, a = (0, 0, -1)) and M' = M with
//! column k divided by a scale s_k (roll/pitch: max over the two of sqrt(|M_k|^2 / (n/2)); yaw:
//! max of M_2; thrust: mean |M_k| over the non-zero entries). A physical wrench b is therefore
//! the normalised setpoint c = s * b, element by element.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::quadrotor::QuadrotorParams;

/// One rotor as PX4's `CA_ROTORn_PX`, `_PY` (FRD body, m), `_CT` (N at full command), `_KM`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rotor {
    pub px_m: f64,
    pub py_m: f64,
    pub ct_n: f64,
    pub km: f64,
}

/// The airframe's rotors in PX4's motor order (`actuator_motors.control[i]` is rotor i).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorModel {
    pub rotors: Vec<Rotor>,
}

/// Why a motor model cannot be used.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MotorModelError {
    #[error("px4.motors.rotors: {0} rotors, expected 4..=12")]
    RotorCount(usize),
    #[error("px4.motors.rotors[{index}]: {what}")]
    Rotor { index: usize, what: String },
    #[error("px4.motors: the rotors cannot produce thrust, roll, pitch and yaw independently")]
    Singular,
}

impl MotorModel {
    /// The quadrotor the NMPC models, in PX4's quad-X order (`CA_AIRFRAME` multirotor, 4001):
    /// 1 front right (CCW), 2 rear left (CCW), 3 front left (CW), 4 rear right (CW).
    pub fn quad_x(q: &QuadrotorParams) -> Self {
        let (l, ct, km) = (q.arm_m, q.rotor_thrust_max(), q.ktau / q.kf);
        let rotor = |px_m, py_m, km| Rotor {
            px_m,
            py_m,
            ct_n: ct,
            km,
        };
        Self {
            rotors: vec![
                rotor(l, l, km),
                rotor(-l, -l, km),
                rotor(l, -l, -km),
                rotor(-l, l, -km),
            ],
        }
    }

    /// Ranges of every rotor value.
    pub fn validate(&self) -> Result<(), MotorModelError> {
        let n = self.rotors.len();
        if !(4..=12).contains(&n) {
            return Err(MotorModelError::RotorCount(n));
        }
        for (index, r) in self.rotors.iter().enumerate() {
            let bad = |what: String| MotorModelError::Rotor { index, what };
            if !(r.px_m.is_finite() && r.py_m.is_finite() && r.px_m.hypot(r.py_m) <= 5.0) {
                return Err(bad(format!(
                    "position ({}, {}) m: expected finite, within 5 m",
                    r.px_m, r.py_m
                )));
            }
            if !(r.ct_n.is_finite() && r.ct_n > 0.0 && r.ct_n <= 1000.0) {
                return Err(bad(format!("ct_n {}: expected 0 < CT <= 1000 N", r.ct_n)));
            }
            if !(r.km.is_finite() && r.km.abs() <= 1.0) {
                return Err(bad(format!("km {}: expected |KM| <= 1", r.km)));
            }
        }
        Ok(())
    }

    /// PX4's effectiveness matrix B (rows: torque x, y, z, thrust x, y, z; FRD).
    pub fn effectiveness(&self) -> DMatrix<f64> {
        let mut b = DMatrix::zeros(6, self.rotors.len());
        for (i, r) in self.rotors.iter().enumerate() {
            // a = (0, 0, -1); r x a = (-py, px, 0); moment = CT (r x a) - CT KM a.
            b[(0, i)] = -r.ct_n * r.py_m;
            b[(1, i)] = r.ct_n * r.px_m;
            b[(2, i)] = r.ct_n * r.km;
            b[(5, i)] = -r.ct_n;
        }
        b
    }
}

/// The motor model prepared for conversion: M = pinv(B) and PX4's column scales.
#[derive(Debug, Clone)]
pub struct Allocation {
    mix: DMatrix<f64>,
    scale: [f64; 6],
}

/// A body wrench normalised as PX4 reads it: thrust (FRD, -1..=0 along z) and torque
/// (FRD, -1..=1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NormalisedWrench {
    pub thrust: [f32; 3],
    pub torque: [f32; 3],
}

impl Allocation {
    pub fn new(model: &MotorModel) -> Result<Self, MotorModelError> {
        model.validate()?;
        let b = model.effectiveness();
        let mix = b
            .clone()
            .pseudo_inverse(1e-12)
            .map_err(|_| MotorModelError::Singular)?;
        // Thrust z, roll, pitch and yaw must be reachable: B M = I on those rows.
        let bm = &b * &mix;
        for k in [0, 1, 2, 5] {
            if (bm[(k, k)] - 1.0).abs() > 1e-6 {
                return Err(MotorModelError::Singular);
            }
        }
        let n = model.rotors.len();
        let col = |k: usize| mix.column(k).iter().copied().collect::<Vec<f64>>();
        let rp_scale = |k: usize| {
            let c = col(k);
            let non_zero = c.iter().filter(|v| v.abs() > 1e-3).count().max(1);
            (c.iter().map(|v| v * v).sum::<f64>() / (non_zero as f64 / 2.0)).sqrt()
        };
        let rp = rp_scale(0).max(rp_scale(1));
        let yaw = col(2).into_iter().fold(f64::NEG_INFINITY, f64::max);
        let thrust_scale = |k: usize| {
            let c = col(k);
            let non_zero = c
                .iter()
                .filter(|v| v.abs() > f64::from(f32::EPSILON))
                .count();
            (non_zero > 0).then(|| c.iter().map(|v| v.abs()).sum::<f64>() / non_zero as f64)
        };
        let tz = thrust_scale(5).unwrap_or(1.0);
        let tx = thrust_scale(3).unwrap_or(tz);
        let ty = thrust_scale(4).unwrap_or(tz);
        debug_assert_eq!(mix.nrows(), n);
        Ok(Self {
            mix,
            scale: [rp, rp, yaw, tx, ty, tz],
        })
    }

    fn wrench_frd(thrust_n: f64, torque_flu: [f64; 3]) -> DVector<f64> {
        let t = super::frames::frd_to_flu(torque_flu);
        DVector::from_vec(vec![t[0], t[1], t[2], 0.0, 0.0, -thrust_n])
    }

    /// The setpoints PX4's allocator turns back into this wrench (collective thrust in N along
    /// body up, torques in N m about the FLU axes), clamped to PX4's ranges.
    pub fn normalise(&self, thrust_n: f64, torque_flu: [f64; 3]) -> NormalisedWrench {
        let b = Self::wrench_frd(thrust_n, torque_flu);
        let c: [f64; 6] = std::array::from_fn(|k| b[k] * self.scale[k]);
        NormalisedWrench {
            thrust: [0.0, 0.0, c[5].clamp(-1.0, 0.0) as f32],
            torque: [0, 1, 2].map(|k| c[k].clamp(-1.0, 1.0) as f32),
        }
    }

    /// Per-motor commands (0..=1, PX4's motor order) that produce this wrench.
    pub fn motor_commands(&self, thrust_n: f64, torque_flu: [f64; 3]) -> Vec<f32> {
        let u = &self.mix * Self::wrench_frd(thrust_n, torque_flu);
        u.iter().map(|v| v.clamp(0.0, 1.0) as f32).collect()
    }

    /// The wrench (collective thrust N along body up, torques N m about FLU) that PX4's
    /// allocator realises for normalised setpoints: the inverse of [`Allocation::normalise`].
    pub fn wrench_of_normalised(&self, thrust: [f32; 3], torque: [f32; 3]) -> (f64, [f64; 3]) {
        let b: [f64; 6] = std::array::from_fn(|k| {
            let c = if k < 3 { torque[k] } else { thrust[k - 3] };
            f64::from(c) / self.scale[k]
        });
        (-b[5], super::frames::frd_to_flu([b[0], b[1], b[2]]))
    }

    /// The wrench per-motor commands (PX4's order; NaN = stopped) produce: B u.
    pub fn wrench_of_motors(
        &self,
        effectiveness: &DMatrix<f64>,
        control: &[f32],
    ) -> (f64, [f64; 3]) {
        let n = self.motors().min(control.len());
        let mut b = [0.0; 6];
        for (i, u) in control.iter().take(n).enumerate() {
            let u = if u.is_finite() {
                f64::from(*u).clamp(0.0, 1.0)
            } else {
                0.0
            };
            for (k, bk) in b.iter_mut().enumerate() {
                *bk += effectiveness[(k, i)] * u;
            }
        }
        (-b[5], super::frames::frd_to_flu([b[0], b[1], b[2]]))
    }

    /// Number of motors.
    pub fn motors(&self) -> usize {
        self.mix.nrows()
    }
}

/// The wrench the NMPC's rotor speeds produce on its own model: collective thrust (N, body up)
/// and torques (N m, FLU), through the model's mixer (thesis eq. 4.2-4.3).
pub fn wrench_from_rotor_krpm(q: &QuadrotorParams, rotor_krpm: [f64; 4]) -> (f64, [f64; 3]) {
    let f = nalgebra::Vector4::from(rotor_krpm.map(|u| q.kf * u * u));
    let w = q.mixer() * f;
    (w[0], [w[1], w[2], w[3]])
}
