//! PX4 over uXRCE-DDS: message bytes against rosbags (golden CDR from `.msg` text), topic names
//! per release, hand-derived frame conversions and motor-model normalisation, the offboard
//! policy on a test clock, and cfmpc against a fake PX4 on Cyclone DDS (an independent DDS).

use std::path::PathBuf;
use std::process::{Command, Stdio};

use depthgen_deploy::QuadrotorParams;
use depthgen_deploy::px4::bridge::{Bridge, CommandMode, Px4Config, Setpoint, StampClock};
use depthgen_deploy::px4::claim::{Progress, Request};
use depthgen_deploy::px4::frames::{self, attitude_to_enu_flu, attitude_to_ned_frd};
use depthgen_deploy::px4::motors::{Allocation, MotorModel};
use depthgen_deploy::px4::msgs::{self, *};
use depthgen_deploy::px4::{Release, Topic};
use depthgen_deploy::runtime::protocol::{CommandMsg, StateMsg, status};
use serde::Serialize;
use serde::de::DeserializeOwned;

/// The test venv's Python (scripts/bootstrap.sh installs cyclonedds and rosbags there).
fn peer_python() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.deps/py/bin/python");
    assert!(
        p.exists(),
        "{} is missing: run `make test` (scripts/bootstrap.sh installs the Python peers)",
        p.display()
    );
    p
}

fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/px4")
        .join(name)
}

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

fn assert_q(a: [f64; 4], b: [f64; 4]) {
    // q and -q are one rotation.
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    assert!(close(dot.abs(), 1.0, 1e-9), "{a:?} != {b:?}");
}

// --- golden CDR ------------------------------------------------------------------------------------

fn check_golden<T: Serialize + DeserializeOwned + PartialEq + std::fmt::Debug>(
    release: &str,
    name: &str,
    golden: &serde_json::Value,
) {
    let entry = &golden[release][name];
    let fields: T = serde_json::from_value(entry["fields"].clone())
        .unwrap_or_else(|e| panic!("{release} {name}: fields do not fit the struct: {e}"));
    let hex = entry["cdr"].as_str().expect("cdr hex");
    let bytes: Vec<u8> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).expect("hex"))
        .collect();
    let ours = msgs::to_cdr(&fields);
    assert_eq!(
        ours, bytes,
        "{release} {name}: our CDR differs from rosbags'"
    );
    let back: T = msgs::from_cdr(&bytes).unwrap_or_else(|e| panic!("{release} {name}: {e}"));
    assert_eq!(
        back, fields,
        "{release} {name}: rosbags' bytes read back differently"
    );
}

#[test]
fn every_message_is_byte_identical_to_rosbags_for_every_release() {
    let out = Command::new(peer_python())
        .arg(script("golden_cdr.py"))
        .output()
        .expect("python");
    assert!(
        out.status.success(),
        "golden_cdr.py: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let golden: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    for r in Release::ALL {
        let r = r.name();
        check_golden::<VehicleOdometry>(r, "VehicleOdometry", &golden);
        check_golden::<OffboardControlMode>(r, "OffboardControlMode", &golden);
        check_golden::<VehicleAxisSetpoint>(r, "VehicleThrustSetpoint", &golden);
        check_golden::<VehicleAxisSetpoint>(r, "VehicleTorqueSetpoint", &golden);
        check_golden::<ActuatorMotors>(r, "ActuatorMotors", &golden);
        check_golden::<VehicleRatesSetpoint>(r, "VehicleRatesSetpoint", &golden);
        check_golden::<VehicleCommand>(r, "VehicleCommand", &golden);
        if r == "1.15" {
            check_golden::<VehicleStatusV15>(r, "VehicleStatus", &golden);
        } else {
            check_golden::<VehicleStatusV16>(r, "VehicleStatus", &golden);
        }
    }
    check_golden::<PoseStamped>("ros2", "PoseStamped", &golden);
    // Malformed samples are errors, not panics or partial messages.
    assert!(msgs::from_cdr::<VehicleOdometry>(&[0, 1, 0, 0, 1, 2]).is_err());
    assert!(
        msgs::from_cdr::<VehicleOdometry>(&[0, 0, 0, 0]).is_err(),
        "big-endian header refused"
    );
    assert!(msgs::from_cdr::<VehicleOdometry>(&[0, 1]).is_err());
}

// --- topics -----------------------------------------------------------------------------------------

#[test]
fn topic_and_type_names_follow_px4_and_ros2_conventions() {
    assert_eq!(
        Topic::VehicleOdometry.dds_name(Release::V1_15, ""),
        "rt/fmu/out/vehicle_odometry"
    );
    assert_eq!(
        Topic::VehicleStatus.dds_name(Release::V1_15, ""),
        "rt/fmu/out/vehicle_status"
    );
    assert_eq!(
        Topic::VehicleStatus.dds_name(Release::V1_16, ""),
        "rt/fmu/out/vehicle_status_v1"
    );
    assert_eq!(
        Topic::VehicleStatus.dds_name(Release::V1_17, "/drone1/"),
        "rt/drone1/fmu/out/vehicle_status_v1"
    );
    assert_eq!(
        Topic::OffboardControlMode.ros_name(Release::V1_16, "drone1"),
        "/drone1/fmu/in/offboard_control_mode"
    );
    assert_eq!(
        Topic::VehicleCommand.dds_name(Release::V1_17, ""),
        "rt/fmu/in/vehicle_command"
    );
    assert_eq!(
        Topic::ActuatorMotors.dds_name(Release::V1_16, ""),
        "rt/fmu/in/actuator_motors"
    );
    assert_eq!(
        Topic::VehicleThrustSetpoint.dds_type(),
        "px4_msgs::msg::dds_::VehicleThrustSetpoint_"
    );
    assert!("1.14".parse::<Release>().is_err());
    assert!(depthgen_deploy::px4::check_namespace("drone_1/a").is_ok());
    for bad in ["1drone", "a b", "a//b", "dr-one"] {
        assert!(depthgen_deploy::px4::check_namespace(bad).is_err(), "{bad}");
    }
}

// --- frames -----------------------------------------------------------------------------------------

fn odometry(q: [f32; 4], velocity_frame: u8, v: [f32; 3]) -> VehicleOdometry {
    VehicleOdometry {
        timestamp_sample: 1,
        pose_frame: VehicleOdometry::POSE_FRAME_NED,
        position: [1.0, 2.0, -3.0],
        q,
        velocity_frame,
        velocity: v,
        angular_velocity: [0.1, 0.2, 0.3],
        ..VehicleOdometry::default()
    }
}

#[test]
fn odometry_becomes_the_hand_derived_z_up_flu_state() {
    let h = std::f64::consts::FRAC_1_SQRT_2;
    // Level, nose north (NED identity): in ENU the body x points along +y, a yaw of +90 deg.
    let s =
        frames::state_from_odometry(&odometry([1.0, 0.0, 0.0, 0.0], 1, [3.0, 4.0, -5.0])).unwrap();
    assert_eq!(
        s.p,
        [2.0, 1.0, 3.0],
        "NED (1, 2, -3) is 1 m north, 2 m east, 3 m up"
    );
    assert_eq!(s.v, [4.0, 3.0, 5.0]);
    assert_q(s.q, [h, 0.0, 0.0, h]);
    assert!(
        s.w.iter()
            .zip([0.1, -0.2, -0.3])
            .all(|(a, b)| close(*a, b, 1e-7)),
        "{:?}",
        s.w
    );
    // Nose east (yaw +90 deg about down): the ENU identity.
    let east = [h as f32, 0.0, 0.0, h as f32];
    let s = frames::state_from_odometry(&odometry(east, 1, [0.0; 3])).unwrap();
    assert_q(s.q, [1.0, 0.0, 0.0, 0.0]);
    // Nose north and 10 deg up (pitch +10 about FRD y): body x = (0, cos 10, sin 10) in ENU.
    let p = 10f64.to_radians() / 2.0;
    let s = frames::state_from_odometry(&odometry(
        [p.cos() as f32, 0.0, p.sin() as f32, 0.0],
        1,
        [0.0; 3],
    ))
    .unwrap();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        s.q[0], s.q[1], s.q[2], s.q[3],
    ));
    let nose = q * nalgebra::Vector3::x();
    let want = [0.0, 10f64.to_radians().cos(), 10f64.to_radians().sin()];
    assert!((0..3).all(|i| close(nose[i], want[i], 1e-6)), "{nose:?}");
    // Body-frame velocity: nose north, 1 m/s to the right (FRD y) is 1 m/s east.
    let s =
        frames::state_from_odometry(&odometry([1.0, 0.0, 0.0, 0.0], 3, [0.0, 1.0, 0.0])).unwrap();
    assert!(
        (0..3).all(|i| close(s.v[i], [1.0, 0.0, 0.0][i], 1e-6)),
        "{:?}",
        s.v
    );
}

#[test]
fn frame_maps_round_trip_and_bad_odometry_is_refused() {
    let q = [0.3f64, -0.5, 0.7, 0.2];
    let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    let q = q.map(|c| c / n);
    assert_q(attitude_to_ned_frd(attitude_to_enu_flu(q)), q);
    let s = StateMsg {
        p: [1.0, -2.0, 3.0],
        v: [0.5, 0.25, -1.0],
        q,
        w: [0.1, -0.2, 0.3],
    };
    let back = frames::state_from_odometry(&frames::odometry_from_state(&s, 5)).unwrap();
    for i in 0..3 {
        assert!(
            close(back.p[i], s.p[i], 1e-6)
                && close(back.v[i], s.v[i], 1e-6)
                && close(back.w[i], s.w[i], 1e-6)
        );
    }
    assert_q(back.q, s.q);
    let good = odometry([1.0, 0.0, 0.0, 0.0], 1, [0.0; 3]);
    for (what, o) in [
        (
            "NaN",
            VehicleOdometry {
                position: [f32::NAN, 0.0, 0.0],
                ..good
            },
        ),
        (
            "pose frame",
            VehicleOdometry {
                pose_frame: 0,
                ..good
            },
        ),
        (
            "velocity frame",
            VehicleOdometry {
                velocity_frame: 9,
                ..good
            },
        ),
        (
            "quaternion",
            VehicleOdometry {
                q: [2.0, 0.0, 0.0, 0.0],
                ..good
            },
        ),
    ] {
        assert!(frames::state_from_odometry(&o).is_err(), "{what} accepted");
    }
}

// --- motor model --------------------------------------------------------------------------------

#[test]
fn normalised_setpoints_are_the_hand_derived_px4_allocator_inputs() {
    let quad = QuadrotorParams::default();
    let (l, ct, km) = (quad.arm_m, quad.rotor_thrust_max(), quad.ktau / quad.kf);
    let a = Allocation::new(&MotorModel::quad_x(&quad)).unwrap();
    let weight = quad.mass_kg * depthgen_deploy::quadrotor::GRAVITY;
    // Thrust: PX4's scale is mean |M_z| = 1 / (4 CT): hover = -m g / (4 CT) (= -0.5 here: full
    // thrust is twice the weight).
    let hover = a.normalise(weight, [0.0; 3]);
    assert!(close(
        f64::from(hover.thrust[2]),
        -weight / (4.0 * ct),
        1e-6
    ));
    assert!(close(f64::from(hover.thrust[2]), -0.5, 1e-6));
    // Roll: the roll column of M is (-1, 1, 1, -1) / (4 CT l); its scale sqrt(|M_0|^2 / 2) =
    // 1 / (2 sqrt 2 CT l); FLU and FRD share x.
    let tau = 0.1;
    let roll = a.normalise(weight, [tau, 0.0, 0.0]);
    assert!(
        close(
            f64::from(roll.torque[0]),
            tau / (2.0 * 2f64.sqrt() * ct * l),
            1e-6
        ),
        "{roll:?}"
    );
    // Pitch about FLU y is minus pitch about FRD y.
    let pitch = a.normalise(weight, [0.0, tau, 0.0]);
    assert!(close(
        f64::from(pitch.torque[1]),
        -tau / (2.0 * 2f64.sqrt() * ct * l),
        1e-6
    ));
    // Yaw: column (1, 1, -1, -1) / (4 KM CT), scale = its max.
    let yaw = a.normalise(weight, [0.0, 0.0, 0.01]);
    assert!(
        close(f64::from(yaw.torque[2]), -0.01 / (4.0 * km * ct), 1e-6),
        "{yaw:?}"
    );
    // Motors: hover is 0.5 each; a yaw torque up (FLU, counter-clockwise from above) speeds
    // the clockwise rotors 3 and 4 of PX4's quad X.
    assert!(
        a.motor_commands(weight, [0.0; 3])
            .iter()
            .all(|u| close(f64::from(*u), 0.5, 1e-6))
    );
    let u = a.motor_commands(weight, [0.0, 0.0, 0.01]);
    assert!(
        u[2] > 0.5 && u[3] > 0.5 && u[0] < 0.5 && u[1] < 0.5,
        "{u:?}"
    );
    // The NMPC's own hover rotor speeds give the same wrench.
    let (t, torque) =
        depthgen_deploy::px4::motors::wrench_from_rotor_krpm(&quad, [quad.hover_krpm(); 4]);
    assert!(close(t, weight, 1e-9) && torque.iter().all(|v| v.abs() < 1e-12));
    let flat = MotorModel {
        rotors: vec![MotorModel::quad_x(&quad).rotors[0]; 4],
    };
    assert!(
        Allocation::new(&flat).is_err(),
        "four rotors in one place cannot roll"
    );
}

// --- offboard policy ----------------------------------------------------------------------------

fn hover_cmd(q: &QuadrotorParams, bits: u32) -> CommandMsg {
    CommandMsg {
        rotor_krpm: [q.hover_krpm(); 4],
        status: bits,
        qp_iterations: 0,
        solve_us: 0.0,
        collision_probability: 0.0,
        obstacles: 0,
    }
}

#[test]
fn heartbeat_setpoints_and_commands_follow_the_offboard_policy() {
    let quad = QuadrotorParams::default();
    let cfg = Px4Config::default();
    let mut b = Bridge::new(
        CommandMode::ThrustTorque,
        cfg.clone(),
        quad.clone(),
        false,
        false,
    )
    .unwrap();
    // Before odometry: heartbeat at 20 Hz, no setpoint.
    let beats = (0..1000)
        .filter(|k| b.heartbeat_due(f64::from(*k) * 1e-3, 0).is_some())
        .count();
    assert_eq!(beats, 20);
    assert!(b.setpoint(&hover_cmd(&quad, 0), None, 0, 0).is_none());
    let o = |k: u64| VehicleOdometry {
        timestamp_sample: k,
        ..odometry([1.0, 0.0, 0.0, 0.0], 1, [0.0; 3])
    };
    // Odometry for 2 s at 100 Hz: setpoints equal the motor model's hover; no vehicle command
    // without --engage / --arm.
    for k in 0..200u64 {
        let now = 1.0 + k as f64 * 0.01;
        b.on_odometry(&o(k + 1), now, k + 1).unwrap();
        match b.setpoint(&hover_cmd(&quad, 0), None, 0, 0) {
            Some(Setpoint::ThrustTorque { thrust, torque }) => {
                assert!(close(
                    f64::from(thrust.xyz[2]),
                    f64::from(b.hover_thrust()),
                    1e-6
                ));
                assert!(torque.xyz.iter().all(|v| v.abs() < 1e-6));
            }
            other => panic!("{other:?}"),
        }
        assert!(b.vehicle_commands_due(now, 0).is_empty());
        assert!(b.check_stale(now).is_none());
    }
    assert!(
        b.on_odometry(&o(5), 3.0, 5).is_err(),
        "an older sample is refused"
    );
    // Silence: stale after the timeout, heartbeat and setpoints stop, counted once.
    assert!(b.check_stale(3.0 + cfg.odometry_timeout_s).is_some());
    assert!(b.check_stale(3.5).is_none());
    assert!(
        b.heartbeat_due(3.5, 0).is_none() && b.setpoint(&hover_cmd(&quad, 0), None, 0, 0).is_none()
    );
    assert_eq!(b.counters.stale_stops, 1);
    // Back: streaming again; a hover fallback is counted.
    b.on_odometry(&o(1000), 4.0, 1000).unwrap();
    assert!(
        b.setpoint(&hover_cmd(&quad, status::HOVER_FALLBACK), None, 0, 0)
            .is_some()
    );
    assert_eq!(b.counters.hover_fallbacks, 1);
    assert!(b.heartbeat_due(4.0, 0).is_some());

    // --engage --arm: after engage_after_s of streaming, once a second until the status shows it
    // (the claim's other cases: `engage_and_arm_act_until_confirmed_and_never_take_the_vehicle_back`).
    let mut b = Bridge::new(CommandMode::Motors, cfg.clone(), quad.clone(), true, true).unwrap();
    b.on_odometry(&o(1), 0.0, 1).unwrap();
    assert!(b.vehicle_commands_due(0.5, 0).is_empty());
    let sent = b.vehicle_commands_due(cfg.engage_after_s, 0);
    let kinds: Vec<u32> = sent.iter().map(|c| c.command).collect();
    assert_eq!(
        kinds,
        [
            VehicleCommand::DO_SET_MODE,
            VehicleCommand::COMPONENT_ARM_DISARM
        ]
    );
    assert_eq!(
        sent[0].param2,
        VehicleCommand::PX4_CUSTOM_MAIN_MODE_OFFBOARD
    );
    assert!(
        b.vehicle_commands_due(cfg.engage_after_s + 0.5, 0)
            .is_empty(),
        "not twice a second"
    );
    b.on_status(VehicleStatusView {
        arming_state: VehicleStatusView::ARMING_STATE_ARMED,
        nav_state: VehicleStatusView::NAVIGATION_STATE_OFFBOARD,
        system_id: 1,
        ..VehicleStatusView::default()
    });
    b.on_odometry(&o(2), 3.0, 2).unwrap();
    assert!(
        b.vehicle_commands_due(3.0, 0).is_empty(),
        "done: nothing more is sent"
    );
    assert!(
        matches!(b.heartbeat_due(3.0, 0), Some(h) if h.direct_actuator && !h.thrust_and_torque)
    );
}

#[test]
fn odometry_stamps_are_judged_against_the_clock_and_never_freeze_the_order() {
    let quad = QuadrotorParams::default();
    let cfg = Px4Config::default();
    let mut b = Bridge::new(CommandMode::Rates, cfg.clone(), quad.clone(), false, false).unwrap();
    let at = |stamp_us: u64| VehicleOdometry {
        timestamp_sample: stamp_us,
        ..odometry([1.0, 0.0, 0.0, 0.0], 1, [0.0; 3])
    };
    // ROS time 1000 s; the samples at 100 Hz.
    let clock = |k: u64| 1_000_000_000 + k * 10_000;
    let now = |k: u64| k as f64 * 0.01;
    b.on_odometry(&at(clock(0)), now(0), clock(0)).unwrap();
    // Corrupted stamps ahead of the clock: refused, counted, and the next real sample flies.
    for (k, bad) in [
        (1, u64::MAX),
        (2, clock(2) + 1_000_000_000_000_000),
        (3, clock(3) + 1_000_000_000),
    ] {
        let e = b.on_odometry(&at(bad), now(k), clock(k)).unwrap_err();
        assert!(e.contains("ahead of this computer's clock"), "{e}");
    }
    b.on_odometry(&at(clock(4)), now(4), clock(4)).unwrap();
    assert_eq!(b.counters.odometry_stamp_refused, 3);
    assert_eq!(b.counters.odometry_out_of_order, 0);
    // 5 s old, delivered on time: stale by its stamp.
    let e = b
        .on_odometry(&at(clock(5) - 5_000_000), now(5), clock(5))
        .unwrap_err();
    assert!(e.contains("s old"), "{e}");
    // Within the window: 30 ms ahead (clock offsets, jitter) and 50 ms old (transport).
    b.on_odometry(&at(clock(6) + 30_000), now(6), clock(6))
        .unwrap();
    b.on_odometry(&at(clock(20) - 50_000), now(20), clock(20))
        .unwrap();
    b.on_odometry(&at(clock(21)), now(21), clock(21)).unwrap();
    assert_eq!(b.counters.odometry, 5);

    // A free-running clock (PX4's boot time, a simulator): not judged against this computer's
    // clock, but a jump ahead of the time between arrivals is refused all the same.
    let free = Px4Config {
        stamp_clock: StampClock::FreeRunning,
        ..cfg.clone()
    };
    let mut b = Bridge::new(CommandMode::Rates, free, quad, false, false).unwrap();
    b.on_odometry(&at(5_000), 0.0, clock(0)).unwrap();
    let e = b.on_odometry(&at(u64::MAX), 0.01, clock(1)).unwrap_err();
    assert!(e.contains("jumps"), "{e}");
    b.on_odometry(&at(15_000), 0.01, clock(1)).unwrap();
    // After a 2 s gap a sample 2 s on is in order.
    b.on_odometry(&at(2_015_000), 2.01, clock(201)).unwrap();
    assert_eq!(b.counters.odometry, 3);
}

fn status_view(arming_state: u8, nav_state: u8, failsafe: bool) -> VehicleStatusView {
    VehicleStatusView {
        arming_state,
        nav_state,
        failsafe,
        system_id: 1,
        ..VehicleStatusView::default()
    }
}

const ARMED: u8 = VehicleStatusView::ARMING_STATE_ARMED;
const DISARMED: u8 = 1;
const OFFBOARD: u8 = VehicleStatusView::NAVIGATION_STATE_OFFBOARD;
const POSCTL: u8 = 2;
const AUTO_LAND: u8 = 18;

/// An `--engage --arm` bridge streaming odometry at 100 Hz over `[from, to)` (sample stamps
/// continue from `k0`), with `status` (if any) each 0.1 s: the vehicle commands sent, with their
/// times.
fn stream(
    b: &mut Bridge,
    k0: u64,
    from: f64,
    to: f64,
    status: Option<VehicleStatusView>,
) -> Vec<(f64, u32)> {
    let mut sent = Vec::new();
    let steps = ((to - from) * 100.0).round() as u64;
    for k in 0..steps {
        let now = from + k as f64 * 0.01;
        if let (Some(s), 0) = (status, k % 10) {
            b.on_status(s);
        }
        let o = VehicleOdometry {
            timestamp_sample: k0 + k + 1,
            ..odometry([1.0, 0.0, 0.0, 0.0], 1, [0.0; 3])
        };
        b.on_odometry(&o, now, o.timestamp_sample).unwrap();
        assert!(b.check_stale(now).is_none());
        sent.extend(
            b.vehicle_commands_due(now, 0)
                .iter()
                .map(|c| (now, c.command)),
        );
    }
    sent
}

#[test]
fn engage_and_arm_act_until_confirmed_and_never_take_the_vehicle_back() {
    let quad = QuadrotorParams::default();
    let cfg = Px4Config::default();
    let bridge = || {
        Bridge::new(
            CommandMode::ThrustTorque,
            cfg.clone(),
            quad.clone(),
            true,
            true,
        )
        .unwrap()
    };
    let tries = cfg.command_tries as usize;

    // Confirmed, then the pilot switches to Position mode: nothing is sent again, even with the
    // vehicle out of offboard and odometry fresh for 10 s.
    let mut b = bridge();
    let first = stream(&mut b, 0, 0.0, 1.5, None);
    assert_eq!(first.len(), 2, "{first:?}");
    b.on_status(status_view(ARMED, OFFBOARD, false));
    assert_eq!(b.claim().progress(Request::Offboard), Progress::Confirmed);
    assert_eq!(b.claim().progress(Request::Arm), Progress::Confirmed);
    assert!(!b.claim().ended());
    assert!(
        stream(
            &mut b,
            1000,
            1.5,
            3.0,
            Some(status_view(ARMED, OFFBOARD, false))
        )
        .is_empty()
    );
    let later = stream(
        &mut b,
        2000,
        3.0,
        13.0,
        Some(status_view(ARMED, POSCTL, false)),
    );
    assert!(
        later.is_empty(),
        "the pilot's Position mode overridden: {later:?}"
    );
    assert!(b.claim().ended());
    assert_eq!(b.counters.claim_ended, 1);
    let notes = b.take_notes().join("\n");
    assert!(
        notes.contains("confirmed offboard") && notes.contains("undone"),
        "{notes}"
    );
    // The heartbeat and setpoints go on (PX4 ignores them outside offboard).
    assert!(b.heartbeat_due(13.5, 0).is_some());
    assert!(b.setpoint(&hover_cmd(&quad, 0), None, 0, 0).is_some());

    // Confirmed, then the pilot disarms: never re-armed.
    let mut b = bridge();
    stream(
        &mut b,
        0,
        0.0,
        1.5,
        Some(status_view(DISARMED, POSCTL, false)),
    );
    stream(
        &mut b,
        1000,
        1.5,
        2.0,
        Some(status_view(ARMED, OFFBOARD, false)),
    );
    let later = stream(
        &mut b,
        2000,
        2.0,
        8.0,
        Some(status_view(DISARMED, OFFBOARD, false)),
    );
    assert!(later.is_empty(), "the pilot's disarm overridden: {later:?}");
    assert!(b.claim().ended());

    // Confirmed, then an odometry gap: PX4 lands (failsafe). When odometry returns, no command
    // pulls it out of the failsafe into offboard; the heartbeat resumes.
    let mut b = bridge();
    stream(&mut b, 0, 0.0, 1.5, None);
    b.on_status(status_view(ARMED, OFFBOARD, false));
    assert!(b.check_stale(1.5 + 2.0 * cfg.odometry_timeout_s).is_some());
    assert!(
        b.claim().ended(),
        "an odometry gap after the commands ends the claim"
    );
    let later = stream(
        &mut b,
        1000,
        3.0,
        10.0,
        Some(status_view(ARMED, AUTO_LAND, true)),
    );
    assert!(later.is_empty(), "pulled out of the failsafe: {later:?}");
    assert!(b.heartbeat_due(10.0, 0).is_some());

    // The same gap without any vehicle_status: the commands do not resume either.
    let mut b = bridge();
    let before = stream(&mut b, 0, 0.0, 2.5, None);
    assert_eq!(before.len(), 4, "{before:?}");
    assert!(b.check_stale(2.5 + 2.0 * cfg.odometry_timeout_s).is_some());
    assert!(stream(&mut b, 1000, 3.0, 10.0, None).is_empty());
    assert_eq!(b.claim().progress(Request::Offboard), Progress::Withdrawn);

    // No status at all: `command_tries` tries each, one a second, then cfmpc gives up, says so
    // and sends nothing more.
    let mut b = bridge();
    let sent = stream(&mut b, 0, 0.0, 20.0, None);
    let offboard: Vec<f64> = sent
        .iter()
        .filter(|(_, c)| *c == VehicleCommand::DO_SET_MODE)
        .map(|(t, _)| *t)
        .collect();
    assert_eq!(offboard.len(), tries, "{sent:?}");
    assert_eq!(sent.len(), 2 * tries, "{sent:?}");
    assert!(
        offboard.windows(2).all(|w| w[1] - w[0] >= 0.999),
        "{offboard:?}"
    );
    assert_eq!(b.counters.commands_given_up, 1);
    assert_eq!(b.counters.claim_ended, 1);
    assert!(
        b.take_notes()
            .join("\n")
            .contains(&format!("after {tries} tries"))
    );

    // A failsafe before PX4 confirmed anything: the claim ends at once.
    let mut b = bridge();
    let sent = stream(
        &mut b,
        0,
        0.0,
        5.0,
        Some(status_view(DISARMED, AUTO_LAND, true)),
    );
    assert!(sent.is_empty(), "{sent:?}");
    assert!(b.claim().ended());

    // A gap before any command went out changes nothing: engage_after_s restarts, then the
    // commands go out.
    let mut b = bridge();
    stream(&mut b, 0, 0.0, 0.5, None);
    assert!(b.check_stale(0.5 + 2.0 * cfg.odometry_timeout_s).is_some());
    assert!(!b.claim().ended());
    let sent = stream(&mut b, 1000, 2.0, 3.5, None);
    assert_eq!(sent.len(), 2, "{sent:?}");
    assert!(sent[0].0 >= 2.0 + cfg.engage_after_s - 1e-9, "{sent:?}");

    // Only --engage: an armed vehicle in Position mode is switched once, never armed.
    let mut b = Bridge::new(CommandMode::Rates, cfg.clone(), quad.clone(), true, false).unwrap();
    let sent = stream(&mut b, 0, 0.0, 1.5, Some(status_view(ARMED, POSCTL, false)));
    assert_eq!(
        sent.iter().map(|c| c.1).collect::<Vec<_>>(),
        [VehicleCommand::DO_SET_MODE]
    );
    assert_eq!(b.claim().progress(Request::Arm), Progress::NotAsked);
}

// --- cfmpc against a fake PX4 on Cyclone DDS -----------------------------------------------------

/// What the fake PX4 saw: per topic, samples with their arrival time `t` (s from the first
/// odometry).
struct Seen {
    heartbeat_before_odometry: u64,
    received: serde_json::Value,
    /// The fake vehicle's state at the end (`armed`, `nav_state`, `failsafe`).
    vehicle: serde_json::Value,
    /// cfmpc's stderr.
    log: String,
}

impl Seen {
    fn times(&self, topic: &str) -> Vec<f64> {
        self.received[topic]
            .as_array()
            .unwrap()
            .iter()
            .map(|s| s["t"].as_f64().unwrap())
            .collect()
    }
    fn samples(&self, topic: &str) -> &Vec<serde_json::Value> {
        self.received[topic].as_array().unwrap()
    }
}

/// cfmpc with `cfmpc_args` and the fake PX4 with `fake_args` on a domain of their own; odometry
/// for `seconds`, then `silence`.
fn fly_fake_px4(cfmpc_args: &[&str], fake_args: &[&str], seconds: f64, silence: f64) -> Seen {
    // A domain per flight: tests run in parallel and must not hear each other.
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let domain = (100 + (std::process::id() * 7 + k) % 130).to_string();
    let mut cfmpc = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--listen", "127.0.0.1:0", "--exit-when-idle", "3"])
        .args(cfmpc_args)
        .env("ROS_DOMAIN_ID", &domain)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("cfmpc");
    let out = Command::new(peer_python())
        .arg(script("fake_px4.py"))
        .args([
            "--domain",
            &domain,
            "--seconds",
            &seconds.to_string(),
            "--silence",
            &silence.to_string(),
        ])
        .args(fake_args)
        .output()
        .expect("fake_px4.py");
    let _ = cfmpc.kill();
    let log = cfmpc
        .wait_with_output()
        .map(|o| String::from_utf8_lossy(&o.stderr).into_owned())
        .unwrap_or_default();
    assert!(
        out.status.success(),
        "fake_px4.py: {}\ncfmpc: {log}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("fake_px4 json");
    Seen {
        heartbeat_before_odometry: v["heartbeat_before_odometry"].as_u64().unwrap(),
        received: v["received"].clone(),
        vehicle: v["vehicle"].clone(),
        log,
    }
}

fn rate_hz(times: &[f64], from: f64, to: f64) -> f64 {
    times.iter().filter(|t| **t >= from && **t < to).count() as f64 / (to - from)
}

#[test]
fn cfmpc_hovers_a_fake_px4_on_cyclone_and_stops_when_odometry_stops() {
    // Nose east (the reference heading): holding the first position is an equilibrium.
    let seen = fly_fake_px4(
        &["--px4", "1.16"],
        &["--release", "1.16", "--yaw-deg", "90"],
        2.0,
        1.0,
    );
    assert!(
        seen.heartbeat_before_odometry >= 1,
        "heartbeat from start-up"
    );
    let beats = seen.times("offboard_control_mode");
    let hz = rate_hz(&beats, 0.25, 1.75);
    assert!(hz >= 10.0, "heartbeat at {hz} Hz");
    let hb = &seen.samples("offboard_control_mode")[0];
    assert_eq!(hb["thrust_and_torque"], true);
    assert_eq!(hb["direct_actuator"], false);
    // A hovering vehicle without a mission: held in closed loop at its position, which for a
    // vehicle at rest is the motor model's hover thrust and no torque.
    let thrust = seen.samples("vehicle_thrust_setpoint");
    assert!(
        thrust.len() >= 50,
        "{} thrust setpoints for 200 odometry samples",
        thrust.len()
    );
    for s in thrust {
        let z = s["xyz"][2].as_f64().unwrap();
        assert!(close(z, -0.5, 1e-3), "hover thrust {z}");
    }
    assert!(seen.samples("vehicle_torque_setpoint").iter().all(|s| {
        s["xyz"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| v.as_f64().unwrap().abs() < 1e-3)
    }));
    assert!(
        seen.samples("vehicle_command").is_empty(),
        "no arming or mode switch without --arm/--engage"
    );
    assert!(
        seen.samples("actuator_motors").is_empty()
            && seen.samples("vehicle_rates_setpoint").is_empty()
    );
    // Odometry stops at 2 s: the heartbeat and the setpoints stop within the timeout (0.1 s)
    // plus delivery (generous: CI machines are loaded).
    let last_beat = beats.iter().copied().fold(0.0, f64::max);
    let last_thrust = seen
        .times("vehicle_thrust_setpoint")
        .into_iter()
        .fold(0.0, f64::max);
    assert!(
        last_beat < 2.6 && last_thrust < 2.5,
        "still streaming at {last_beat} / {last_thrust} s"
    );
}

#[test]
fn cfmpc_flies_a_moving_fake_px4_toward_the_mission_in_every_command_mode() {
    // Nose north at 1.5 m, mission 5 m north (ENU +y): the NMPC pitches the nose down (negative
    // FRD pitch torque / rate) and, its reference facing +x (east), yaws right (positive FRD z).
    let mission = ["--mission-to", "0,5,1.5", "--mission-hold", "0"];
    fn with<'a>(mode: &'a str, release: &'a str, mission: [&'a str; 4]) -> Vec<&'a str> {
        let mut a = vec!["--px4", release, "--px4-command", mode];
        a.extend(mission);
        a
    }
    let seen = fly_fake_px4(
        &with("thrust-torque", "1.17", mission),
        &["--release", "1.17", "--north-speed", "0.2"],
        1.0,
        0.5,
    );
    let torque = seen.samples("vehicle_torque_setpoint");
    assert!(torque.len() >= 25, "{} torque setpoints", torque.len());
    let mean = |i: usize| {
        torque
            .iter()
            .map(|s| s["xyz"][i].as_f64().unwrap())
            .sum::<f64>()
            / torque.len() as f64
    };
    assert!(
        mean(1) < -0.01,
        "pitch torque {} should tip the nose north",
        mean(1)
    );
    assert!(
        mean(2) > 0.01,
        "yaw torque {} should turn toward east",
        mean(2)
    );

    let seen = fly_fake_px4(
        &with("rates", "1.16", mission),
        &["--release", "1.16"],
        1.0,
        0.5,
    );
    let rates = seen.samples("vehicle_rates_setpoint");
    assert!(rates.len() >= 25, "{} rate setpoints", rates.len());
    let pitch = rates
        .iter()
        .map(|s| s["pitch"].as_f64().unwrap())
        .sum::<f64>()
        / rates.len() as f64;
    assert!(pitch < 0.0, "pitch rate {pitch}");
    assert!(
        rates
            .iter()
            .all(|s| s["thrust_body"][2].as_f64().unwrap() < -0.1)
    );
    assert_eq!(seen.samples("offboard_control_mode")[0]["body_rate"], true);

    // 1.15, a namespace, motors, --engage --arm against a status that follows the commands.
    let mut a = with("motors", "1.15", mission);
    a.extend(["--px4-namespace", "drone1", "--engage", "--arm"]);
    let seen = fly_fake_px4(
        &a,
        &["--release", "1.15", "--namespace", "drone1", "--status"],
        2.5,
        0.5,
    );
    let motors = seen.samples("actuator_motors");
    assert!(motors.len() >= 50, "{} motor setpoints", motors.len());
    for s in motors {
        let c = s["control"].as_array().unwrap();
        assert!(
            c[..4]
                .iter()
                .all(|u| (0.0..=1.0).contains(&u.as_f64().unwrap()))
        );
        assert!(
            c[4..].iter().all(serde_json::Value::is_null),
            "unused motors are NaN"
        );
    }
    let commands: Vec<u64> = seen
        .samples("vehicle_command")
        .iter()
        .map(|c| c["command"].as_u64().unwrap())
        .collect();
    assert_eq!(
        commands,
        [176, 400],
        "mode switch and arm once each (the status confirmed them)"
    );
}

#[test]
fn cfmpc_refuses_odometry_stamped_off_its_clock_and_flies_on() {
    // One sample stamped 2^64-1 us at 0.5 s; from 1.5 s samples stamped 5 s old.
    let seen = fly_fake_px4(
        &["--px4", "1.16"],
        &[
            "--release",
            "1.16",
            "--future-sample-at",
            "0.5",
            "--old-from",
            "1.5",
            "--yaw-deg",
            "90",
        ],
        2.5,
        0.5,
    );
    let thrust = seen.times("vehicle_thrust_setpoint");
    assert!(
        rate_hz(&thrust, 0.7, 1.4) >= 20.0,
        "frozen after the corrupted stamp: {} Hz",
        rate_hz(&thrust, 0.7, 1.4)
    );
    let last = thrust.iter().copied().fold(0.0, f64::max);
    assert!(last < 1.9, "old samples flown until {last} s");
    let beats = seen.times("offboard_control_mode");
    assert!(
        rate_hz(&beats, 2.0, 2.5) == 0.0,
        "heartbeat on stale odometry"
    );
    assert!(
        seen.log.contains("ahead of this computer's clock"),
        "{}",
        seen.log
    );
    assert!(seen.log.contains("s old"), "{}", seen.log);
}

/// The vehicle commands a fake PX4 received, with their times.
fn commands(seen: &Seen) -> Vec<(f64, u64)> {
    seen.samples("vehicle_command")
        .iter()
        .map(|c| (c["t"].as_f64().unwrap(), c["command"].as_u64().unwrap()))
        .collect()
}

#[test]
fn cfmpc_never_takes_the_vehicle_back_from_the_pilot_or_the_failsafe() {
    let engage = ["--px4", "1.16", "--engage", "--arm"];
    // The pilot switches to Position mode at 2.5 s, after PX4 confirmed offboard and arming
    // (~1 s): the fake PX4 follows any command it gets, so a re-engage would show.
    let seen = fly_fake_px4(
        &engage,
        &["--release", "1.16", "--status", "--pilot-at", "2.5"],
        4.5,
        0.5,
    );
    let sent = commands(&seen);
    assert_eq!(
        sent.iter().map(|c| c.1).collect::<Vec<_>>(),
        [176, 400],
        "{sent:?}"
    );
    assert!(sent.iter().all(|c| c.0 < 2.5), "{sent:?}");
    assert_eq!(
        seen.vehicle["nav_state"], 2,
        "the pilot's Position mode stays"
    );
    assert!(seen.log.contains("undone"), "{}", seen.log);
    let beats = seen.times("offboard_control_mode");
    assert!(rate_hz(&beats, 3.0, 4.0) >= 10.0, "the heartbeat goes on");

    // An odometry gap at 2 s for 1 s: PX4 lands (failsafe) and cfmpc, when odometry returns,
    // resumes the heartbeat but never pulls the vehicle back into offboard.
    let seen = fly_fake_px4(
        &engage,
        &["--release", "1.16", "--status", "--odometry-gap", "2,1"],
        5.0,
        0.5,
    );
    let sent = commands(&seen);
    assert_eq!(
        sent.iter().map(|c| c.1).collect::<Vec<_>>(),
        [176, 400],
        "{sent:?}"
    );
    assert_eq!(seen.vehicle["nav_state"], 18, "{:?}", seen.vehicle);
    assert_eq!(seen.vehicle["failsafe"], true);
    let beats = seen.times("offboard_control_mode");
    assert!(rate_hz(&beats, 2.3, 2.9) == 0.0, "no heartbeat in the gap");
    assert!(rate_hz(&beats, 3.5, 4.5) >= 10.0, "the heartbeat resumes");

    // The same gap with no vehicle_status at all: one try before the gap, none after.
    let seen = fly_fake_px4(
        &engage,
        &["--release", "1.16", "--odometry-gap", "1.5,1"],
        4.5,
        0.5,
    );
    let sent = commands(&seen);
    assert_eq!(
        sent.iter().map(|c| c.1).collect::<Vec<_>>(),
        [176, 400],
        "{sent:?}"
    );
    assert!(sent.iter().all(|c| c.0 < 1.6), "{sent:?}");
    assert!(seen.log.contains("odometry was lost"), "{}", seen.log);
}

// --- perception.py's ROS 2 side ---------------------------------------------------------------

/// The camera pose (position, world_from_camera optical) cfmpc's own conversion gives for an
/// odometry sample and a camera mount.
fn camera_pose_from_rust(o: &VehicleOdometry, mount: [f64; 3]) -> [f64; 7] {
    let s = frames::state_from_odometry(o).unwrap();
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        s.q[0], s.q[1], s.q[2], s.q[3],
    ));
    let c = nalgebra::Vector3::from(s.p) + q * nalgebra::Vector3::from(mount);
    let body_from_optical =
        nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.5, -0.5, 0.5, -0.5));
    let wc = q * body_from_optical;
    [c[0], c[1], c[2], wc.w, wc.i, wc.j, wc.k]
}

#[test]
fn perception_reads_ros2_images_and_px4_odometry_and_publishes_the_grid() {
    static NEXT: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let domain = (20 + (std::process::id() * 3 + k) % 70).to_string();
    let perception = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../export/src/perception.py");
    let out = Command::new(peer_python())
        .arg(script("perception_ros2.py"))
        .arg(&perception)
        .env("ROS_DOMAIN_ID", &domain)
        .output()
        .expect("python");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "perception_ros2.py: {stderr}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("json");
    // Poses: at a sample, cfmpc's conversion with the mount; halfway, the hand-derived
    // interpolation (NED x 1.0 -> 1.1, yaw 0 -> 10 deg: ENU (2, 1.05, 3), yaw 85 deg); none
    // before the first sample or 200 ms after the last.
    assert_eq!(v["odometry_samples"], 2);
    let pose = |key: &str| -> Vec<f64> {
        v[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let first = VehicleOdometry {
        pose_frame: 1,
        position: [1.0, 2.0, -3.0],
        q: [1.0, 0.0, 0.0, 0.0],
        velocity_frame: 1,
        ..VehicleOdometry::default()
    };
    let want = camera_pose_from_rust(&first, [0.12, 0.0, 0.0]);
    let got = pose("camera_at_first");
    for i in 0..3 {
        assert!(close(got[i], want[i], 1e-6), "{got:?} vs {want:?}");
    }
    assert_q(
        [got[3], got[4], got[5], got[6]],
        [want[3], want[4], want[5], want[6]],
    );
    let mid = pose("camera_at_middle");
    let yaw = 85f64.to_radians();
    let hand = [2.0 + 0.12 * yaw.cos(), 1.05 + 0.12 * yaw.sin(), 3.0];
    assert!(
        (0..3).all(|i| close(mid[i], hand[i], 1e-5)),
        "{mid:?} vs {hand:?}"
    );
    assert!(v["camera_before"].is_null() && v["camera_long_after"].is_null());
    // Hostile odometry refused by reason (a future stamp did not freeze the two real samples);
    // a resent sample may add "out of order", nothing else.
    let reasons: Vec<&str> = v["odometry_skips"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .filter(|k| *k != "odometry: out of order")
        .collect();
    assert_eq!(reasons.len(), 4, "{}", v["odometry_skips"]);
    assert_eq!(
        v["replay_first_stamp_us"],
        1_700_000_000_000_000u64 - 5_000_000,
        "--replay takes a recording's old stamps"
    );
    for reason in [
        "stamp ahead of the clock",
        "not finite",
        "not a unit quaternion",
        "stamp too old",
    ] {
        let n = v["odometry_skips"][format!("odometry: {reason}")].as_u64();
        assert!(
            n.is_some_and(|n| n >= 1),
            "{reason}: {}",
            v["odometry_skips"]
        );
    }
    // Frames: rgb8, bgr8 with padded rows, rgba8, mono8 decode to the published pixels.
    let frames = v["frames"].as_array().unwrap();
    assert_eq!(frames.len(), 4, "{frames:?}");
    let rgb = &v["expected_rgb"];
    for f in &frames[..3] {
        assert_eq!(&f["rgb"], rgb, "{}", f["encoding"]);
    }
    let mono = &frames[3]["rgb"];
    assert_eq!(mono[1][2], serde_json::json!([15, 15, 15]), "mono8 is grey");
    assert_eq!(
        frames[1]["stamp_ns"].as_u64().unwrap() - frames[0]["stamp_ns"].as_u64().unwrap(),
        33_000_000
    );
    // Malformed frames: refused with the reason, nothing decoded.
    assert_eq!(v["after_refused"], 0);
    assert!(
        stderr.contains("encoding 'yuv422'") && stderr.contains("step 9 / 5 bytes"),
        "{stderr}"
    );
    let t0_ns = 1_700_000_000_000_000_000u64;
    assert_eq!(
        v["after_bad_stamps"],
        serde_json::json!([
            t0_ns + 150_000_000,
            t0_ns + 150_000_001,
            t0_ns + 150_000_002
        ]),
        "the good frame after each bad stamp"
    );
    let skips = &v["frame_skips"];
    for reason in [
        "bad header stamp",
        "stamp ahead of the clock",
        "stamp too old",
        "encoding",
        "step",
    ] {
        assert_eq!(
            skips[format!("/camera/image_raw frame: {reason}")],
            1,
            "{reason}: {skips}"
        );
    }
    // The grid topic: a 7 x 4 32FC1 image of the grid, stamped with the frame.
    let g = &v["grid_image"];
    assert_eq!(
        (
            g["width"].as_u64(),
            g["height"].as_u64(),
            g["step"].as_u64()
        ),
        (Some(7), Some(4), Some(28))
    );
    assert_eq!(g["encoding"], "32FC1");
    assert_eq!(g["stamp"], serde_json::json!([1_700_000_000u64, 123]));
    assert_eq!(g["values"], v["grid_sent"]);
}

// --- the reference heading ---------------------------------------------------------------------

/// Yaw torque (N m, about world up) of the first command for a drone hovering nose north with a
/// mission 5 m north, under `yaw`.
fn first_yaw_torque(yaw: depthgen_deploy::runtime::ReferenceYaw) -> f64 {
    use depthgen_deploy::runtime::protocol::MissionMsg;
    use depthgen_deploy::runtime::{Controller, ControllerConfig};
    let cfg = ControllerConfig {
        reference_yaw: yaw,
        ..ControllerConfig::default()
    };
    let h = std::f64::consts::FRAC_1_SQRT_2;
    let mut x0 = depthgen_deploy::nmpc::model::State::zeros();
    x0[2] = 1.5;
    x0[6] = h;
    x0[9] = h;
    let mut c = Controller::new(cfg.clone(), &x0).unwrap();
    c.set_mission(
        0,
        MissionMsg {
            start: [0.0, 0.0, 1.5],
            goal: [0.0, 5.0, 1.5],
            speed_mps: 1.0,
            hold_s: 0.0,
        },
    );
    let s = StateMsg {
        p: [0.0, 0.0, 1.5],
        v: [0.0; 3],
        q: [h, 0.0, 0.0, h],
        w: [0.0; 3],
    };
    let cmd = c.on_state(1_000_000, &s);
    assert!(cmd.status & status::SOLVED != 0);
    depthgen_deploy::px4::motors::wrench_from_rotor_krpm(&cfg.nmpc.quadrotor, cmd.rotor_krpm).1[2]
}

#[test]
fn a_mission_heading_keeps_the_camera_on_the_flight_direction() {
    use depthgen_deploy::runtime::ReferenceYaw;
    // World-x reference (the thesis'): a nose-north drone turns right, toward east.
    let world_x = first_yaw_torque(ReferenceYaw::WorldX);
    assert!(world_x < -1e-4, "yaw torque {world_x}");
    // Facing the mission: no turn.
    let mission = first_yaw_torque(ReferenceYaw::Mission);
    assert!(
        mission.abs() < 1e-3 * world_x.abs(),
        "yaw torque {mission} vs {world_x}"
    );
    // A westward mission is yaw 180 deg, whichever sign the measured quaternion has.
    let q = ReferenceYaw::Mission.attitude([0.0; 3], [-5.0, 0.0, 0.0]);
    assert_q(q, [0.0, 0.0, 0.0, 1.0]);
    assert_eq!(
        ReferenceYaw::WorldX.attitude([0.0; 3], [-5.0, 0.0, 0.0]),
        [1.0, 0.0, 0.0, 0.0]
    );
}

#[test]
fn a_goal_on_a_ros2_topic_starts_a_mission() {
    // Hold until the goal (0, 5) ENU arrives at 0.2 s, then tip the nose north.
    let seen = fly_fake_px4(
        &["--px4", "1.16", "--mission-topic", "/goal_pose"],
        &["--release", "1.16", "--goal", "0,5"],
        1.2,
        0.3,
    );
    let torque = seen.samples("vehicle_torque_setpoint");
    let pitch_between = |a: f64, b: f64| {
        let v: Vec<f64> = torque
            .iter()
            .filter(|s| (a..b).contains(&s["t"].as_f64().unwrap()))
            .map(|s| s["xyz"][1].as_f64().unwrap())
            .collect();
        assert!(!v.is_empty(), "no torque setpoints in {a}..{b} s");
        v.iter().sum::<f64>() / v.len() as f64
    };
    assert!(
        pitch_between(0.0, 0.15).abs() < 5e-3,
        "holding before the goal: no pitch"
    );
    assert!(pitch_between(0.4, 1.2) < -0.01, "nose down toward the goal");
}

#[test]
fn bad_px4_settings_are_refused_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    for (cfg, want) in [
        (
            r#"{"px4": {"heartbeat_hz": 5}}"#,
            "px4.heartbeat_hz = 5: expected 10..=1000",
        ),
        (
            r#"{"px4": {"odometry_timeout_s": -1}}"#,
            "px4.odometry_timeout_s",
        ),
        (
            r#"{"px4": {"motors": {"rotors": []}}}"#,
            "px4.motors.rotors: 0 rotors, expected 4..=12",
        ),
        (
            r#"{"px4": {"command_tries": 0}}"#,
            "px4.command_tries = 0: expected 1..=60",
        ),
        (r#"{"px4": {"heartbeat": 20}}"#, "unknown field `heartbeat`"),
        (r#"{"px4": []}"#, "px4: expected a JSON object of settings"),
        (
            r#"{"nmpc": {"collision": []}}"#,
            "nmpc.collision: expected a JSON object",
        ),
        (r#"{"clearance_merge_m": 1e-19}"#, "clearance_merge_m"),
        (r#"{"reference_yaw": "north"}"#, "unknown variant `north`"),
    ] {
        let path = dir.path().join("c.json");
        std::fs::write(&path, cfg).unwrap();
        let o = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
            .args(["--print-config", "--config"])
            .arg(&path)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        // --print-config parses but does not validate: run the PX4 mode's start-up instead.
        let o2 = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
            .args([
                "--listen",
                "127.0.0.1:0",
                "--px4",
                "1.16",
                "--exit-when-idle",
                "0",
                "--config",
            ])
            .arg(&path)
            .output()
            .unwrap();
        let err2 = String::from_utf8_lossy(&o2.stderr);
        assert!(
            (!o.status.success() && err.contains(want))
                || (!o2.status.success() && err2.contains(want)),
            "{cfg}: {err} / {err2}"
        );
    }
    let o = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--px4", "1.14"])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a supported PX4 release"));
    let o = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--arm"])
        .output()
        .unwrap();
    assert!(!o.status.success(), "--arm without --px4");
    let o = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--listen", "127.0.0.1:0", "--mission-speed", "2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("--px4"), "{err}");
    let o = Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args([
            "--listen",
            "127.0.0.1:0",
            "--px4",
            "1.16",
            "--px4-namespace",
            "1bad",
        ])
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&o.stderr).contains("not a ROS 2 name token"));
}
