//! PX4's frames and depthgen's: PX4 states poses in a NED (or heading-free FRD) world with an
//! FRD body; depthgen's world is z-up (taken as ENU, REP 103) with an FLU body. Both maps are
//! their own inverse: world (x, y, z)_ENU = (y, x, -z)_NED, body (x, y, z)_FLU = (x, -y, -z)_FRD.

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

use super::msgs::VehicleOdometry;
use crate::runtime::protocol::StateMsg;

/// A vector from the NED world to the ENU world (and back: the map is an involution).
pub fn ned_to_enu(v: [f64; 3]) -> [f64; 3] {
    [v[1], v[0], -v[2]]
}

/// A vector from the FRD body to the FLU body (and back).
pub fn frd_to_flu(v: [f64; 3]) -> [f64; 3] {
    [v[0], -v[1], -v[2]]
}

fn enu_from_ned() -> UnitQuaternion<f64> {
    let m = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

fn frd_from_flu() -> UnitQuaternion<f64> {
    let m = Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// `ned_from_frd` (w, x, y, z) -> `enu_from_flu` (w, x, y, z).
pub fn attitude_to_enu_flu(q_ned_frd: [f64; 4]) -> [f64; 4] {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(
        q_ned_frd[0],
        q_ned_frd[1],
        q_ned_frd[2],
        q_ned_frd[3],
    ));
    let r = enu_from_ned() * q * frd_from_flu();
    positive_w([r.w, r.i, r.j, r.k])
}

/// `enu_from_flu` (w, x, y, z) -> `ned_from_frd` (w, x, y, z): the inverse of
/// [`attitude_to_enu_flu`].
pub fn attitude_to_ned_frd(q_enu_flu: [f64; 4]) -> [f64; 4] {
    let q = UnitQuaternion::from_quaternion(Quaternion::new(
        q_enu_flu[0],
        q_enu_flu[1],
        q_enu_flu[2],
        q_enu_flu[3],
    ));
    let r = enu_from_ned().inverse() * q * frd_from_flu().inverse();
    positive_w([r.w, r.i, r.j, r.k])
}

/// q and -q are one attitude; the one with w >= 0 keeps results comparable.
fn positive_w(q: [f64; 4]) -> [f64; 4] {
    if q[0] < 0.0 { q.map(|c| -c) } else { q }
}

/// Why an odometry sample cannot be a state estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OdometryError {
    #[error("pose_frame {0} is neither NED (1) nor FRD (2)")]
    PoseFrame(u8),
    #[error("velocity_frame {0} is none of NED (1), FRD (2), BODY_FRD (3)")]
    VelocityFrame(u8),
    #[error("{0} is not finite")]
    NotFinite(&'static str),
    #[error("quaternion norm {0} is not 1 (within 1e-2)")]
    QuaternionNorm(f64),
}

/// A PX4 odometry sample as depthgen's state estimate (z-up world, FLU body), checked: known
/// frames, finite values, a unit quaternion (normalised after the check).
pub fn state_from_odometry(o: &VehicleOdometry) -> Result<StateMsg, OdometryError> {
    let f = |a: [f32; 3]| a.map(f64::from);
    if o.pose_frame != VehicleOdometry::POSE_FRAME_NED
        && o.pose_frame != VehicleOdometry::POSE_FRAME_FRD
    {
        return Err(OdometryError::PoseFrame(o.pose_frame));
    }
    let finite = |a: &[f32]| a.iter().all(|v| v.is_finite());
    for (name, ok) in [
        ("position", finite(&o.position)),
        ("q", finite(&o.q)),
        ("velocity", finite(&o.velocity)),
        ("angular_velocity", finite(&o.angular_velocity)),
    ] {
        if !ok {
            return Err(OdometryError::NotFinite(name));
        }
    }
    let q = o.q.map(f64::from);
    let norm = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    if (norm - 1.0).abs() > 1e-2 {
        return Err(OdometryError::QuaternionNorm(norm));
    }
    let q_ned_frd = q.map(|c| c / norm);
    let q_enu_flu = attitude_to_enu_flu(q_ned_frd);
    let v = match o.velocity_frame {
        VehicleOdometry::VELOCITY_FRAME_NED | VehicleOdometry::VELOCITY_FRAME_FRD => {
            ned_to_enu(f(o.velocity))
        }
        VehicleOdometry::VELOCITY_FRAME_BODY_FRD => {
            let r = UnitQuaternion::from_quaternion(Quaternion::new(
                q_enu_flu[0],
                q_enu_flu[1],
                q_enu_flu[2],
                q_enu_flu[3],
            ));
            let v_flu = Vector3::from(frd_to_flu(f(o.velocity)));
            (r * v_flu).into()
        }
        other => return Err(OdometryError::VelocityFrame(other)),
    };
    Ok(StateMsg {
        p: ned_to_enu(f(o.position)),
        v,
        q: q_enu_flu,
        w: frd_to_flu(f(o.angular_velocity)),
    })
}

/// depthgen's state as PX4 odometry (NED world and velocity, FRD body) stamped `timestamp_us`:
/// what the simulator side publishes when it plays PX4.
pub fn odometry_from_state(s: &StateMsg, timestamp_us: u64) -> VehicleOdometry {
    let g = |a: [f64; 3]| a.map(|v| v as f32);
    let q = attitude_to_ned_frd(s.q).map(|c| c as f32);
    VehicleOdometry {
        timestamp: timestamp_us,
        timestamp_sample: timestamp_us,
        pose_frame: VehicleOdometry::POSE_FRAME_NED,
        position: g(ned_to_enu(s.p)),
        q,
        velocity_frame: VehicleOdometry::VELOCITY_FRAME_NED,
        velocity: g(ned_to_enu(s.v)),
        angular_velocity: g(frd_to_flu(s.w)),
        position_variance: [0.0; 3],
        orientation_variance: [0.0; 3],
        velocity_variance: [0.0; 3],
        reset_counter: 0,
        quality: 100,
    }
}
