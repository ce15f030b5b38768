//! PX4 over uXRCE-DDS (`cfmpc --px4`): the `px4_msgs` messages, their topics per PX4 release,
//! the frame conversions between PX4 (NED world, FRD body) and depthgen (z-up world, FLU body),
//! the motor model that normalises the NMPC's rotor commands the way PX4's control allocator
//! reads them, the offboard policy (heartbeat, stale odometry, arming only when asked) and the
//! DDS participant that carries it all (RustDDS, ROS 2 wire conventions).

pub mod autopilot;
pub mod bridge;
pub mod claim;
pub mod dds;
pub mod frames;
pub mod motors;
pub mod msgs;

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// A PX4 release whose `px4_msgs` layouts and topic names cfmpc speaks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Release {
    #[serde(rename = "1.15")]
    V1_15,
    #[serde(rename = "1.16")]
    V1_16,
    #[serde(rename = "1.17")]
    V1_17,
}

impl Release {
    pub const ALL: [Release; 3] = [Release::V1_15, Release::V1_16, Release::V1_17];

    pub fn name(self) -> &'static str {
        match self {
            Release::V1_15 => "1.15",
            Release::V1_16 => "1.16",
            Release::V1_17 => "1.17",
        }
    }

    /// Message versioning (1.16+): a topic whose message has `MESSAGE_VERSION = n > 0` carries
    /// the `_vn` suffix. Of the topics cfmpc uses only `VehicleStatus` is versioned (1).
    fn versioned(self) -> bool {
        self != Release::V1_15
    }
}

impl fmt::Display for Release {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Release {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Release::ALL
            .into_iter()
            .find(|r| r.name() == s)
            .ok_or_else(|| {
                format!("'{s}' is not a supported PX4 release (expected 1.15, 1.16 or 1.17)")
            })
    }
}

/// One PX4 topic: its ROS 2 name (under `/fmu`) and its `px4_msgs` type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Topic {
    VehicleOdometry,
    VehicleStatus,
    OffboardControlMode,
    VehicleThrustSetpoint,
    VehicleTorqueSetpoint,
    ActuatorMotors,
    VehicleRatesSetpoint,
    VehicleCommand,
}

impl Topic {
    pub const ALL: [Topic; 8] = [
        Topic::VehicleOdometry,
        Topic::VehicleStatus,
        Topic::OffboardControlMode,
        Topic::VehicleThrustSetpoint,
        Topic::VehicleTorqueSetpoint,
        Topic::ActuatorMotors,
        Topic::VehicleRatesSetpoint,
        Topic::VehicleCommand,
    ];

    /// The message's name in `px4_msgs` (`.msg` file stem).
    pub fn message(self) -> &'static str {
        match self {
            Topic::VehicleOdometry => "VehicleOdometry",
            Topic::VehicleStatus => "VehicleStatus",
            Topic::OffboardControlMode => "OffboardControlMode",
            Topic::VehicleThrustSetpoint => "VehicleThrustSetpoint",
            Topic::VehicleTorqueSetpoint => "VehicleTorqueSetpoint",
            Topic::ActuatorMotors => "ActuatorMotors",
            Topic::VehicleRatesSetpoint => "VehicleRatesSetpoint",
            Topic::VehicleCommand => "VehicleCommand",
        }
    }

    /// PX4 publishes it (`/fmu/out/...`) rather than subscribing (`/fmu/in/...`).
    pub fn is_output(self) -> bool {
        matches!(self, Topic::VehicleOdometry | Topic::VehicleStatus)
    }

    fn base(self) -> &'static str {
        match self {
            Topic::VehicleOdometry => "vehicle_odometry",
            Topic::VehicleStatus => "vehicle_status",
            Topic::OffboardControlMode => "offboard_control_mode",
            Topic::VehicleThrustSetpoint => "vehicle_thrust_setpoint",
            Topic::VehicleTorqueSetpoint => "vehicle_torque_setpoint",
            Topic::ActuatorMotors => "actuator_motors",
            Topic::VehicleRatesSetpoint => "vehicle_rates_setpoint",
            Topic::VehicleCommand => "vehicle_command",
        }
    }

    /// The ROS 2 topic name, e.g. `/drone1/fmu/out/vehicle_status_v1` (namespace = PX4's
    /// `UXRCE_DDS_NS`, empty for none).
    pub fn ros_name(self, release: Release, namespace: &str) -> String {
        let dir = if self.is_output() { "out" } else { "in" };
        let suffix = if self == Topic::VehicleStatus && release.versioned() {
            "_v1"
        } else {
            ""
        };
        let ns = namespace.trim_matches('/');
        let prefix = if ns.is_empty() {
            String::new()
        } else {
            format!("/{ns}")
        };
        format!("{prefix}/fmu/{dir}/{}{suffix}", self.base())
    }

    /// The DDS topic name: ROS 2's `rt` prefix before the ROS name.
    pub fn dds_name(self, release: Release, namespace: &str) -> String {
        format!("rt{}", self.ros_name(release, namespace))
    }

    /// The DDS type name rmw gives a ROS 2 message: `px4_msgs::msg::dds_::T_`.
    pub fn dds_type(self) -> String {
        format!("px4_msgs::msg::dds_::{}_", self.message())
    }
}

/// A namespace as PX4's `UXRCE_DDS_NS` takes it: ROS 2 name tokens (letters, digits, `_`, not
/// starting with a digit), `/`-separated.
pub fn check_namespace(ns: &str) -> Result<(), String> {
    let trimmed = ns.trim_matches('/');
    if trimmed.is_empty() {
        return Ok(());
    }
    for token in trimmed.split('/') {
        let ok = !token.is_empty()
            && !token.starts_with(|c: char| c.is_ascii_digit())
            && token.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
        if !ok {
            return Err(format!(
                "namespace '{ns}': '{token}' is not a ROS 2 name token (letters, digits, _; not starting with a digit)"
            ));
        }
    }
    Ok(())
}
