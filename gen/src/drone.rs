use std::fmt::Write as _;

use depthgen_deploy::QuadrotorParams;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion};

use crate::config::CameraConfig;

/// Radius of the sphere around the body origin that holds every drone geom, m.
pub const DRONE_RADIUS_M: f64 = 0.30;
/// Propeller disc radius, m.
const PROP_RADIUS_M: f64 = 0.08;

/// Names used in the drone's MJCF.
pub mod names {
    pub const BODY: &str = "drone";
    pub const CAMERA: &str = "fpv";
    pub const IMU_SITE: &str = "imu";
    /// Drone geoms are in this group, which MuJoCo hides by default: the camera sees only the world.
    pub const GEOM_GROUP: usize = 3;
}

/// Rotor positions in the body frame (X layout, ARCHITECTURE.md "Deployment"), m.
pub fn rotor_positions(params: &QuadrotorParams) -> [[f64; 3]; 4] {
    let l = params.arm_m;
    [[l, l, 0.02], [-l, l, 0.02], [-l, -l, 0.02], [l, -l, 0.02]]
}

/// Spin direction of each rotor: sign of its yaw reaction torque.
pub const ROTOR_SPIN: [f64; 4] = [1.0, -1.0, 1.0, -1.0];

/// Rotation camera_from... as `body_from_camera`: optical x right = -body y, y down = -body z,
/// z forward = body x (OpenCV optical frame on a forward camera).
pub fn body_from_camera_rotation() -> UnitQuaternion<f64> {
    let m = Matrix3::new(
        0.0, 0.0, 1.0, //
        -1.0, 0.0, 0.0, //
        0.0, -1.0, 0.0,
    );
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))
}

/// The drone's `<body>` (for `<worldbody>`) and its actuators and sensors (top level).
/// Rotors are `motor` actuators whose control is thrust in N, with the yaw reaction torque in
/// their gear; the first-order motor lag on rotor speed runs in the simulator loop.
pub fn drone_mjcf(params: &QuadrotorParams, camera: &CameraConfig) -> (String, String) {
    let mut body = String::new();
    let [ix, iy, iz] = params.inertia;
    let g = names::GEOM_GROUP;
    let _ = writeln!(body, r#"    <body name="{}" pos="0 0 1">"#, names::BODY);
    let _ = writeln!(body, r#"      <freejoint name="drone_root"/>"#);
    let _ = writeln!(
        body,
        r#"      <inertial pos="0 0 0" mass="{}" diaginertia="{ix} {iy} {iz}"/>"#,
        params.mass_kg
    );
    let _ = writeln!(
        body,
        r#"      <geom name="drone_frame" type="box" size="0.08 0.05 0.03" group="{g}" rgba="0.2 0.2 0.2 1"/>"#
    );
    for (i, p) in rotor_positions(params).iter().enumerate() {
        let _ = writeln!(
            body,
            r#"      <geom name="drone_arm{i}" type="capsule" fromto="0 0 0 {} {} 0" size="0.012" group="{g}" rgba="0.3 0.3 0.3 1"/>"#,
            p[0], p[1]
        );
        let _ = writeln!(
            body,
            r#"      <geom name="drone_prop{i}" type="cylinder" pos="{} {} {}" size="{PROP_RADIUS_M} 0.005" group="{g}" rgba="0.8 0.8 0.8 0.5"/>"#,
            p[0], p[1], p[2]
        );
        let _ = writeln!(
            body,
            r#"      <site name="rotor{i}" pos="{} {} {}"/>"#,
            p[0], p[1], p[2]
        );
    }
    let _ = writeln!(
        body,
        r#"      <site name="{}" pos="0 0 0"/>"#,
        names::IMU_SITE
    );
    let [cx, cy, cz] = camera.position_m;
    // MuJoCo cameras look down their -z with +y up: x = -body y, y = body z.
    let _ = writeln!(
        body,
        r#"      <camera name="{}" pos="{cx} {cy} {cz}" xyaxes="0 -1 0 0 0 1" fovy="{}"/>"#,
        names::CAMERA,
        camera.fovy_deg
    );
    let _ = writeln!(body, "    </body>");

    let mut top = String::new();
    let ratio = params.ktau / params.kf;
    let _ = writeln!(top, "  <actuator>");
    for (i, spin) in ROTOR_SPIN.iter().enumerate() {
        let _ = writeln!(
            top,
            r#"    <motor name="thrust{i}" site="rotor{i}" gear="0 0 1 0 0 {}" ctrlrange="0 {}"/>"#,
            spin * ratio,
            params.rotor_thrust_max()
        );
    }
    let _ = writeln!(top, "  </actuator>");
    let _ = writeln!(top, "  <sensor>");
    let _ = writeln!(
        top,
        r#"    <accelerometer name="accel" site="{}"/>"#,
        names::IMU_SITE
    );
    let _ = writeln!(top, r#"    <gyro name="gyro" site="{}"/>"#, names::IMU_SITE);
    let _ = writeln!(top, "  </sensor>");
    (body, top)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn optical_axes_in_body() {
        let r = body_from_camera_rotation();
        let z = r * Vector3::z();
        let x = r * Vector3::x();
        let y = r * Vector3::y();
        assert!(
            (z - Vector3::x()).norm() < 1e-12,
            "optical z = body forward"
        );
        assert!((x + Vector3::y()).norm() < 1e-12, "optical x = body right");
        assert!((y + Vector3::z()).norm() < 1e-12, "optical y = body down");
    }

    #[test]
    fn props_stay_inside_drone_radius() {
        let p = QuadrotorParams::default();
        for r in rotor_positions(&p) {
            assert!(r[0].hypot(r[1]) + PROP_RADIUS_M <= DRONE_RADIUS_M + 1e-9);
        }
    }
}
