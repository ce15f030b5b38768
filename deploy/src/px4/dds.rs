//! The DDS side of the PX4 link (RustDDS): one participant on `ROS_DOMAIN_ID`, topics named and
//! typed as ROS 2 does (`rt/...`, `px4_msgs::msg::dds_::T_`), plain CDR. [`CompanionLink`] is
//! cfmpc's end (odometry and status in, heartbeat, setpoints and commands out);
//! [`AutopilotLink`] is PX4's end, played by the simulator in `fly --controller px4` and tests.
//!
//! QoS: PX4's outputs are read BEST_EFFORT / VOLATILE / KEEP_LAST (PX4's recommended
//! subscriber QoS; it matches PX4's writers); cfmpc's outputs are written RELIABLE / VOLATILE /
//! KEEP_LAST 1, which matches readers asking for either reliability.

use rustdds::no_key::{DataReader, DataWriter};
use rustdds::policy::{Durability, History, Reliability};
use rustdds::serialization::{CDRDeserializerAdapter, CDRSerializerAdapter};
use rustdds::{
    DomainParticipant, DomainParticipantBuilder, QosPolicies, QosPolicyBuilder, TopicKind,
};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::bridge::{CommandMode, Setpoint};
use super::msgs::{
    ActuatorMotors, OffboardControlMode, VehicleAxisSetpoint, VehicleCommand, VehicleOdometry,
    VehicleRatesSetpoint, VehicleStatusV15, VehicleStatusV16, VehicleStatusView,
};
use super::{Release, Topic};

type Reader<T> = DataReader<T, CDRDeserializerAdapter<T>>;
type Writer<T> = DataWriter<T, CDRSerializerAdapter<T>>;

/// Why the link could not be set up or used.
#[derive(Debug, thiserror::Error)]
pub enum DdsError {
    #[error("ROS_DOMAIN_ID '{0}': expected an integer 0..=232")]
    DomainId(String),
    #[error("DDS participant on domain {domain}: {message}")]
    Participant { domain: u16, message: String },
    #[error("DDS topic {topic}: {message}")]
    Topic { topic: String, message: String },
    #[error("DDS write on {topic}: {message}")]
    Write { topic: String, message: String },
}

/// The domain from `ROS_DOMAIN_ID` (unset or empty: 0), as ROS 2 reads it.
pub fn domain_from_env() -> Result<u16, DdsError> {
    match std::env::var("ROS_DOMAIN_ID") {
        Ok(s) if !s.trim().is_empty() => s
            .trim()
            .parse::<u16>()
            .ok()
            .filter(|d| *d <= 232)
            .ok_or(DdsError::DomainId(s)),
        _ => Ok(0),
    }
}

fn sensor_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::BestEffort)
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 5 })
        .build()
}

fn command_qos() -> QosPolicies {
    QosPolicyBuilder::new()
        .reliability(Reliability::Reliable {
            max_blocking_time: rustdds::Duration::from_millis(5),
        })
        .durability(Durability::Volatile)
        .history(History::KeepLast { depth: 1 })
        .build()
}

/// One participant with the release and namespace its topic names come from.
struct Node {
    participant: DomainParticipant,
    release: Release,
    namespace: String,
}

impl Node {
    fn open(domain: u16, release: Release, namespace: &str) -> Result<Self, DdsError> {
        super::check_namespace(namespace)
            .map_err(|message| DdsError::Participant { domain, message })?;
        let participant =
            DomainParticipantBuilder::new(domain)
                .build()
                .map_err(|e| DdsError::Participant {
                    domain,
                    message: format!("{e:?}"),
                })?;
        Ok(Self {
            participant,
            release,
            namespace: namespace.to_string(),
        })
    }

    fn topic(&self, t: Topic, qos: &QosPolicies) -> Result<rustdds::Topic, DdsError> {
        let name = t.dds_name(self.release, &self.namespace);
        self.participant
            .create_topic(name.clone(), t.dds_type(), qos, TopicKind::NoKey)
            .map_err(|e| DdsError::Topic {
                topic: name,
                message: e.to_string(),
            })
    }

    fn reader<T: DeserializeOwned + 'static>(
        &self,
        t: Topic,
        qos: QosPolicies,
    ) -> Result<Reader<T>, DdsError> {
        let topic = self.topic(t, &qos)?;
        let err = |e: String| DdsError::Topic {
            topic: t.dds_name(self.release, &self.namespace),
            message: e,
        };
        let sub = self
            .participant
            .create_subscriber(&qos)
            .map_err(|e| err(format!("{e:?}")))?;
        sub.create_datareader_no_key_cdr::<T>(&topic, Some(qos))
            .map_err(|e| err(format!("{e:?}")))
    }

    fn writer<T: Serialize>(&self, t: Topic, qos: QosPolicies) -> Result<Writer<T>, DdsError> {
        let topic = self.topic(t, &qos)?;
        let err = |e: String| DdsError::Topic {
            topic: t.dds_name(self.release, &self.namespace),
            message: e,
        };
        let publisher = self
            .participant
            .create_publisher(&qos)
            .map_err(|e| err(format!("{e:?}")))?;
        publisher
            .create_datawriter_no_key_cdr::<T>(&topic, Some(qos))
            .map_err(|e| err(format!("{e:?}")))
    }

    fn name(&self, t: Topic) -> String {
        t.dds_name(self.release, &self.namespace)
    }
}

/// Every sample now waiting on `reader`; a sample that does not deserialize is counted in
/// `refused` (RustDDS reports it as an error) and skipped.
fn drain<T: DeserializeOwned + 'static>(reader: &mut Reader<T>, refused: &mut u64) -> Vec<T> {
    let mut out = Vec::new();
    // Bounded: a flood cannot hold the control loop.
    for _ in 0..256 {
        match reader.take_next_sample() {
            Ok(Some(s)) => out.push(s.into_value()),
            Ok(None) => break,
            Err(_) => *refused += 1,
        }
    }
    out
}

fn write<T: Serialize + std::fmt::Debug>(
    w: &Writer<T>,
    topic: &str,
    sample: T,
) -> Result<(), DdsError> {
    w.write(sample, None).map_err(|e| DdsError::Write {
        topic: topic.to_string(),
        message: e.to_string(),
    })
}

enum StatusReader {
    V15(Reader<VehicleStatusV15>),
    V16(Reader<VehicleStatusV16>),
}

/// A ROS 2 topic outside PX4's set, its DDS name from a ROS 2 name (`/goal_pose` ->
/// `rt/goal_pose`).
pub fn ros_topic_dds_name(ros_name: &str) -> Result<String, String> {
    let ok = ros_name.starts_with('/')
        && ros_name.len() > 1
        && !ros_name.ends_with('/')
        && ros_name[1..].split('/').all(|t| {
            !t.is_empty()
                && !t.starts_with(|c: char| c.is_ascii_digit())
                && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        });
    if ok {
        Ok(format!("rt{ros_name}"))
    } else {
        Err(format!(
            "topic '{ros_name}': expected an absolute ROS 2 name like /goal_pose"
        ))
    }
}

/// A reader of `geometry_msgs/PoseStamped` goals on a ROS 2 topic.
pub struct GoalReader {
    reader: Reader<super::msgs::PoseStamped>,
    pub refused: u64,
}

impl GoalReader {
    pub fn poll(&mut self) -> Vec<super::msgs::PoseStamped> {
        drain(&mut self.reader, &mut self.refused)
    }
}

impl std::fmt::Debug for GoalReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GoalReader")
            .field("refused", &self.refused)
            .finish_non_exhaustive()
    }
}

/// cfmpc's end of the link.
pub struct CompanionLink {
    node: Node,
    odometry: Reader<VehicleOdometry>,
    status: StatusReader,
    heartbeat: Writer<OffboardControlMode>,
    thrust: Option<Writer<VehicleAxisSetpoint>>,
    torque: Option<Writer<VehicleAxisSetpoint>>,
    motors: Option<Writer<ActuatorMotors>>,
    rates: Option<Writer<VehicleRatesSetpoint>>,
    command: Writer<VehicleCommand>,
    /// Samples that did not deserialize.
    pub refused: u64,
}

impl CompanionLink {
    /// The participant with readers for PX4's outputs and writers for the mode's setpoints.
    pub fn open(
        domain: u16,
        release: Release,
        namespace: &str,
        mode: CommandMode,
    ) -> Result<Self, DdsError> {
        let node = Node::open(domain, release, namespace)?;
        let status = match release {
            Release::V1_15 => StatusReader::V15(node.reader(Topic::VehicleStatus, sensor_qos())?),
            Release::V1_16 | Release::V1_17 => {
                StatusReader::V16(node.reader(Topic::VehicleStatus, sensor_qos())?)
            }
        };
        let tt = mode == CommandMode::ThrustTorque;
        Ok(Self {
            odometry: node.reader(Topic::VehicleOdometry, sensor_qos())?,
            status,
            heartbeat: node.writer(Topic::OffboardControlMode, command_qos())?,
            thrust: tt
                .then(|| node.writer(Topic::VehicleThrustSetpoint, command_qos()))
                .transpose()?,
            torque: tt
                .then(|| node.writer(Topic::VehicleTorqueSetpoint, command_qos()))
                .transpose()?,
            motors: (mode == CommandMode::Motors)
                .then(|| node.writer(Topic::ActuatorMotors, command_qos()))
                .transpose()?,
            rates: (mode == CommandMode::Rates)
                .then(|| node.writer(Topic::VehicleRatesSetpoint, command_qos()))
                .transpose()?,
            command: node.writer(Topic::VehicleCommand, command_qos())?,
            node,
            refused: 0,
        })
    }

    /// Odometry samples received since the last call, oldest first.
    pub fn odometry(&mut self) -> Vec<VehicleOdometry> {
        drain(&mut self.odometry, &mut self.refused)
    }

    /// Status samples received since the last call, as the release-independent view.
    pub fn status(&mut self) -> Vec<VehicleStatusView> {
        match &mut self.status {
            StatusReader::V15(r) => drain(r, &mut self.refused)
                .iter()
                .map(VehicleStatusView::from)
                .collect(),
            StatusReader::V16(r) => drain(r, &mut self.refused)
                .iter()
                .map(VehicleStatusView::from)
                .collect(),
        }
    }

    pub fn heartbeat(&self, m: OffboardControlMode) -> Result<(), DdsError> {
        write(
            &self.heartbeat,
            &self.node.name(Topic::OffboardControlMode),
            m,
        )
    }

    pub fn setpoint(&self, s: Setpoint) -> Result<(), DdsError> {
        let missing = |t: Topic| DdsError::Write {
            topic: self.node.name(t),
            message: "not the link's command mode".into(),
        };
        match s {
            Setpoint::ThrustTorque { thrust, torque } => {
                let w = self
                    .thrust
                    .as_ref()
                    .ok_or_else(|| missing(Topic::VehicleThrustSetpoint))?;
                write(w, &self.node.name(Topic::VehicleThrustSetpoint), thrust)?;
                let w = self
                    .torque
                    .as_ref()
                    .ok_or_else(|| missing(Topic::VehicleTorqueSetpoint))?;
                write(w, &self.node.name(Topic::VehicleTorqueSetpoint), torque)
            }
            Setpoint::Motors(m) => {
                let w = self
                    .motors
                    .as_ref()
                    .ok_or_else(|| missing(Topic::ActuatorMotors))?;
                write(w, &self.node.name(Topic::ActuatorMotors), m)
            }
            Setpoint::Rates(r) => {
                let w = self
                    .rates
                    .as_ref()
                    .ok_or_else(|| missing(Topic::VehicleRatesSetpoint))?;
                write(w, &self.node.name(Topic::VehicleRatesSetpoint), r)
            }
        }
    }

    pub fn vehicle_command(&self, c: VehicleCommand) -> Result<(), DdsError> {
        write(&self.command, &self.node.name(Topic::VehicleCommand), c)
    }

    /// Goals (`geometry_msgs/PoseStamped`) on the ROS 2 topic `ros_name`, read best effort
    /// (which matches reliable and best-effort goal tools alike).
    pub fn goal_reader(&self, ros_name: &str) -> Result<GoalReader, DdsError> {
        let name = ros_topic_dds_name(ros_name).map_err(|message| DdsError::Topic {
            topic: ros_name.into(),
            message,
        })?;
        let qos = sensor_qos();
        let err = |e: String| DdsError::Topic {
            topic: name.clone(),
            message: e,
        };
        let topic = self
            .node
            .participant
            .create_topic(
                name.clone(),
                "geometry_msgs::msg::dds_::PoseStamped_".into(),
                &qos,
                TopicKind::NoKey,
            )
            .map_err(|e| err(format!("{e:?}")))?;
        let sub = self
            .node
            .participant
            .create_subscriber(&qos)
            .map_err(|e| err(format!("{e:?}")))?;
        let reader = sub
            .create_datareader_no_key_cdr(&topic, Some(qos))
            .map_err(|e| err(format!("{e:?}")))?;
        Ok(GoalReader { reader, refused: 0 })
    }
}

/// What the autopilot end received since the last poll.
#[derive(Debug, Default)]
pub struct AutopilotInbox {
    pub heartbeats: Vec<OffboardControlMode>,
    pub thrust: Vec<VehicleAxisSetpoint>,
    pub torque: Vec<VehicleAxisSetpoint>,
    pub motors: Vec<ActuatorMotors>,
    pub rates: Vec<VehicleRatesSetpoint>,
    pub commands: Vec<VehicleCommand>,
}

/// PX4's end of the link (odometry and status out, cfmpc's outputs in), for the simulator.
pub struct AutopilotLink {
    node: Node,
    odometry: Writer<VehicleOdometry>,
    status16: Option<Writer<VehicleStatusV16>>,
    status15: Option<Writer<VehicleStatusV15>>,
    heartbeat: Reader<OffboardControlMode>,
    thrust: Reader<VehicleAxisSetpoint>,
    torque: Reader<VehicleAxisSetpoint>,
    motors: Reader<ActuatorMotors>,
    rates: Reader<VehicleRatesSetpoint>,
    command: Reader<VehicleCommand>,
    pub refused: u64,
}

impl AutopilotLink {
    pub fn open(domain: u16, release: Release, namespace: &str) -> Result<Self, DdsError> {
        let node = Node::open(domain, release, namespace)?;
        let v15 = release == Release::V1_15;
        // PX4's own writers are best effort; its readers take what cfmpc offers.
        Ok(Self {
            odometry: node.writer(Topic::VehicleOdometry, sensor_qos())?,
            status16: (!v15)
                .then(|| node.writer(Topic::VehicleStatus, sensor_qos()))
                .transpose()?,
            status15: v15
                .then(|| node.writer(Topic::VehicleStatus, sensor_qos()))
                .transpose()?,
            heartbeat: node.reader(Topic::OffboardControlMode, sensor_qos())?,
            thrust: node.reader(Topic::VehicleThrustSetpoint, sensor_qos())?,
            torque: node.reader(Topic::VehicleTorqueSetpoint, sensor_qos())?,
            motors: node.reader(Topic::ActuatorMotors, sensor_qos())?,
            rates: node.reader(Topic::VehicleRatesSetpoint, sensor_qos())?,
            command: node.reader(Topic::VehicleCommand, sensor_qos())?,
            node,
            refused: 0,
        })
    }

    pub fn publish_odometry(&self, o: VehicleOdometry) -> Result<(), DdsError> {
        write(&self.odometry, &self.node.name(Topic::VehicleOdometry), o)
    }

    /// A status with the arming and navigation state (other fields zero).
    pub fn publish_status(&self, v: VehicleStatusView) -> Result<(), DdsError> {
        let topic = self.node.name(Topic::VehicleStatus);
        if let Some(w) = &self.status16 {
            write(w, &topic, VehicleStatusV16::from(v))
        } else if let Some(w) = &self.status15 {
            write(w, &topic, VehicleStatusV15::from(v))
        } else {
            Ok(())
        }
    }

    pub fn poll(&mut self) -> AutopilotInbox {
        let r = &mut self.refused;
        AutopilotInbox {
            heartbeats: drain(&mut self.heartbeat, r),
            thrust: drain(&mut self.thrust, r),
            torque: drain(&mut self.torque, r),
            motors: drain(&mut self.motors, r),
            rates: drain(&mut self.rates, r),
            commands: drain(&mut self.command, r),
        }
    }
}

impl std::fmt::Debug for CompanionLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CompanionLink")
            .field("release", &self.node.release)
            .field("namespace", &self.node.namespace)
            .field("refused", &self.refused)
            .finish_non_exhaustive()
    }
}

impl std::fmt::Debug for AutopilotLink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AutopilotLink")
            .field("release", &self.node.release)
            .field("namespace", &self.node.namespace)
            .field("refused", &self.refused)
            .finish_non_exhaustive()
    }
}
