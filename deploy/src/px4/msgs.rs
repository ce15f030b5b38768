//! PX4's uORB messages as ROS 2 sees them (`px4_msgs`), field for field in `.msg` order so that
//! serde's CDR form is the wire form (plain CDR, XCDR1 little-endian, as rmw writes it).
//! Layouts are the same in 1.15, 1.16 and 1.17 except `VehicleStatus` (1.16 dropped
//! `avoidance_system_required` and `avoidance_system_valid`); constants are not on the wire.

use serde::{Deserialize, Serialize};

/// `px4_msgs/msg/VehicleOdometry`: pose and twist of the vehicle (NED world, FRD body).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleOdometry {
    pub timestamp: u64,
    /// When the state was sampled (µs since PX4 boot): the state's stamp.
    pub timestamp_sample: u64,
    pub pose_frame: u8,
    pub position: [f32; 3],
    /// FRD body -> reference frame, (w, x, y, z).
    pub q: [f32; 4],
    pub velocity_frame: u8,
    pub velocity: [f32; 3],
    /// Body rates in FRD, rad/s.
    pub angular_velocity: [f32; 3],
    pub position_variance: [f32; 3],
    pub orientation_variance: [f32; 3],
    pub velocity_variance: [f32; 3],
    pub reset_counter: u8,
    pub quality: i8,
}

impl VehicleOdometry {
    pub const POSE_FRAME_NED: u8 = 1;
    pub const POSE_FRAME_FRD: u8 = 2;
    pub const VELOCITY_FRAME_NED: u8 = 1;
    pub const VELOCITY_FRAME_FRD: u8 = 2;
    pub const VELOCITY_FRAME_BODY_FRD: u8 = 3;
}

/// `px4_msgs/msg/VehicleStatus` in one release's layout: the fields in `.msg` order, with the
/// release's extra flags between `parachute_system_healthy` and `rc_calibration_in_progress`.
macro_rules! vehicle_status {
    ($(#[$doc:meta])* $name:ident { $($extra:ident),* }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
        pub struct $name {
            pub timestamp: u64,
            pub armed_time: u64,
            pub takeoff_time: u64,
            pub arming_state: u8,
            pub latest_arming_reason: u8,
            pub latest_disarming_reason: u8,
            pub nav_state_timestamp: u64,
            pub nav_state_user_intention: u8,
            pub nav_state: u8,
            pub executor_in_charge: u8,
            pub valid_nav_states_mask: u32,
            pub can_set_nav_states_mask: u32,
            pub failure_detector_status: u16,
            pub hil_state: u8,
            pub vehicle_type: u8,
            pub failsafe: bool,
            pub failsafe_and_user_took_over: bool,
            pub failsafe_defer_state: u8,
            pub gcs_connection_lost: bool,
            pub gcs_connection_lost_counter: u8,
            pub high_latency_data_link_lost: bool,
            pub is_vtol: bool,
            pub is_vtol_tailsitter: bool,
            pub in_transition_mode: bool,
            pub in_transition_to_fw: bool,
            pub system_type: u8,
            pub system_id: u8,
            pub component_id: u8,
            pub safety_button_available: bool,
            pub safety_off: bool,
            pub power_input_valid: bool,
            pub usb_connected: bool,
            pub open_drone_id_system_present: bool,
            pub open_drone_id_system_healthy: bool,
            pub parachute_system_present: bool,
            pub parachute_system_healthy: bool,
            $(pub $extra: bool,)*
            pub rc_calibration_in_progress: bool,
            pub calibration_enabled: bool,
            pub pre_flight_checks_pass: bool,
        }
    };
}

vehicle_status!(
    /// `px4_msgs/msg/VehicleStatus` of PX4 1.15 (with the two avoidance flags).
    VehicleStatusV15 { avoidance_system_required, avoidance_system_valid }
);
vehicle_status!(
    /// `px4_msgs/msg/VehicleStatus` of PX4 1.16 and 1.17 (message version 1).
    VehicleStatusV16 {}
);

/// What cfmpc reads of a `VehicleStatus`, the same for every release.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
pub struct VehicleStatusView {
    pub timestamp: u64,
    pub arming_state: u8,
    pub nav_state: u8,
    pub failsafe: bool,
    pub system_id: u8,
    pub component_id: u8,
    pub pre_flight_checks_pass: bool,
}

impl VehicleStatusView {
    pub const ARMING_STATE_ARMED: u8 = 2;
    pub const NAVIGATION_STATE_OFFBOARD: u8 = 14;

    pub fn armed(&self) -> bool {
        self.arming_state == Self::ARMING_STATE_ARMED
    }

    pub fn offboard(&self) -> bool {
        self.nav_state == Self::NAVIGATION_STATE_OFFBOARD
    }
}

macro_rules! status_view {
    ($t:ty) => {
        impl From<&$t> for VehicleStatusView {
            fn from(s: &$t) -> Self {
                Self {
                    timestamp: s.timestamp,
                    arming_state: s.arming_state,
                    nav_state: s.nav_state,
                    failsafe: s.failsafe,
                    system_id: s.system_id,
                    component_id: s.component_id,
                    pre_flight_checks_pass: s.pre_flight_checks_pass,
                }
            }
        }
    };
}
status_view!(VehicleStatusV15);
status_view!(VehicleStatusV16);

macro_rules! status_from_view {
    ($t:ty) => {
        impl From<VehicleStatusView> for $t {
            /// A status with the view's fields, the others zero (what a simulated PX4 sends).
            fn from(v: VehicleStatusView) -> Self {
                Self {
                    timestamp: v.timestamp,
                    arming_state: v.arming_state,
                    nav_state: v.nav_state,
                    failsafe: v.failsafe,
                    system_id: v.system_id,
                    component_id: v.component_id,
                    pre_flight_checks_pass: v.pre_flight_checks_pass,
                    ..Self::default()
                }
            }
        }
    };
}
status_from_view!(VehicleStatusV15);
status_from_view!(VehicleStatusV16);

/// `px4_msgs/msg/OffboardControlMode`: the offboard heartbeat and which setpoint PX4 follows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct OffboardControlMode {
    pub timestamp: u64,
    pub position: bool,
    pub velocity: bool,
    pub acceleration: bool,
    pub attitude: bool,
    pub body_rate: bool,
    pub thrust_and_torque: bool,
    pub direct_actuator: bool,
}

/// `px4_msgs/msg/VehicleThrustSetpoint` and `VehicleTorqueSetpoint` (the same layout):
/// normalised thrust (FRD, -1..1; up is -z) or torque (FRD, -1..1).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleAxisSetpoint {
    pub timestamp: u64,
    pub timestamp_sample: u64,
    pub xyz: [f32; 3],
}

/// `px4_msgs/msg/ActuatorMotors`: normalised motor commands (0..1 for unidirectional
/// motors), NaN = stopped.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ActuatorMotors {
    pub timestamp: u64,
    pub timestamp_sample: u64,
    pub reversible_flags: u16,
    pub control: [f32; 12],
}

impl ActuatorMotors {
    pub const NUM_CONTROLS: usize = 12;
}

/// `px4_msgs/msg/VehicleRatesSetpoint`: body rates (FRD, rad/s) and normalised thrust.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleRatesSetpoint {
    pub timestamp: u64,
    pub roll: f32,
    pub pitch: f32,
    pub yaw: f32,
    pub thrust_body: [f32; 3],
    pub reset_integral: bool,
}

/// `px4_msgs/msg/VehicleCommand`: MAVLink-style commands (arming, mode switches).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct VehicleCommand {
    pub timestamp: u64,
    pub param1: f32,
    pub param2: f32,
    pub param3: f32,
    pub param4: f32,
    pub param5: f64,
    pub param6: f64,
    pub param7: f32,
    pub command: u32,
    pub target_system: u8,
    pub target_component: u8,
    pub source_system: u8,
    pub source_component: u16,
    pub confirmation: u8,
    pub from_external: bool,
}

impl VehicleCommand {
    pub const DO_SET_MODE: u32 = 176;
    pub const COMPONENT_ARM_DISARM: u32 = 400;
    /// `DO_SET_MODE` param2: PX4's offboard main mode (param1 = 1: custom mode).
    pub const PX4_CUSTOM_MAIN_MODE_OFFBOARD: f32 = 6.0;
}

/// The CDR encapsulation header of little-endian plain CDR (`CDR_LE`), as rmw writes it.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Why bytes are not a message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CdrError {
    #[error("{0} bytes: shorter than the 4-byte encapsulation header")]
    Short(usize),
    #[error("encapsulation {0:02x?}: expected CDR_LE (00 01 00 00)")]
    Encapsulation([u8; 2]),
    #[error("CDR body: {0}")]
    Body(String),
    #[error("{left} bytes left after the message (a different layout or release?)")]
    Trailing { left: usize },
}

/// A message as a serialized ROS 2 sample: the CDR_LE header, then the plain-CDR body (the
/// same bytes RustDDS puts on the wire).
pub fn to_cdr<T: Serialize>(msg: &T) -> Vec<u8> {
    let mut out = CDR_LE_HEADER.to_vec();
    // Fixed-size structs of numbers and bools: serialization cannot fail.
    if let Ok(body) = rustdds::cdr_encoding::to_vec::<T, byteorder::LittleEndian>(msg) {
        out.extend_from_slice(&body);
    }
    out
}

/// The message in a serialized ROS 2 sample, checked: CDR_LE header, every byte read (at most 3
/// bytes of final padding left).
pub fn from_cdr<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, CdrError> {
    if bytes.len() < 4 {
        return Err(CdrError::Short(bytes.len()));
    }
    if bytes[..2] != CDR_LE_HEADER[..2] {
        return Err(CdrError::Encapsulation([bytes[0], bytes[1]]));
    }
    let body = &bytes[4..];
    let (msg, used) = rustdds::cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(body)
        .map_err(|e| CdrError::Body(e.to_string()))?;
    let left = body.len().saturating_sub(used);
    if left > 3 {
        return Err(CdrError::Trailing { left });
    }
    Ok(msg)
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    pub sec: i32,
    pub nanosec: u32,
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    pub stamp: Time,
    pub frame_id: String,
}

/// `geometry_msgs/msg/Point` and the position of a pose.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// `geometry_msgs/msg/Quaternion` (x, y, z, w order, as ROS writes it).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct RosQuaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

/// `geometry_msgs/msg/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Pose {
    pub position: Point,
    pub orientation: RosQuaternion,
}

/// `geometry_msgs/msg/PoseStamped`: the goal rviz2's and Foxglove's goal tools publish
/// (`/goal_pose`), taken by `cfmpc --mission-topic`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    pub header: Header,
    pub pose: Pose,
}
