//! `depthgen convert DATASET --to rosbag2 --out DIR`: every sequence of a dataset as a rosbag2
//! bag (MCAP storage, `ros2` profile, `metadata.yaml`), so `ros2 bag play` feeds a ROS 2 graph:
//! colour and depth as `sensor_msgs/Image` on the realsense-ros 4.x topics, `CameraInfo`, `/tf`
//! and `/tf_static`, `nav_msgs/Odometry` and the labels as JSON. One bag per sequence (each is
//! its own recording, with its own clock); the bytes depend only on the dataset and the options.

pub mod msgs;

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use depthgen_deploy::PinholeCamera;
use foxglove::messages::FrameTransforms;
use mcap::records::MessageHeader;
use prost::Message as _;

use crate::messages::{frames, topics as dataset_topics};
use crate::reader::Frame;
use crate::{DatasetError, Manifest, SequenceReader};
use msgs::{
    CameraInfo, Covariance, Header, Image, Odometry, Pose, PoseWithCovariance, Quaternion,
    RegionOfInterest, StringMsg, TfMessage, Time, Transform, TransformStamped, Twist,
    TwistWithCovariance, Vector3,
};

/// The bag's topics: realsense-ros 4.x names for the camera, so a pipeline written for a
/// RealSense reads a converted dataset unchanged.
pub mod topics {
    pub const COLOR: &str = "/camera/camera/color/image_raw";
    pub const DEPTH: &str = "/camera/camera/aligned_depth_to_color/image_raw";
    pub const CAMERA_INFO: &str = "/camera/camera/color/camera_info";
    pub const TF: &str = "/tf";
    pub const TF_STATIC: &str = "/tf_static";
    pub const ODOMETRY: &str = "/odom";
    pub const LABELS: &str = "/depthgen/labels";
    /// The drone's IMU in base_link (specific force and body rates, no orientation): raw data.
    pub const IMU: &str = "/imu/data_raw";
}

/// rosbag2's QoS profile of a latched topic (`/tf_static`: keep last 1, reliable,
/// transient local), in metadata.yaml version 9's words, so `ros2 bag play` republishes it
/// latched and a node started later still gets the mount. Lines, unindented.
const LATCHED_QOS: [&str; 14] = [
    "- history: keep_last",
    "  depth: 1",
    "  reliability: reliable",
    "  durability: transient_local",
    "  deadline:",
    "    sec: 9223372036",
    "    nsec: 854775807",
    "  lifespan:",
    "    sec: 9223372036",
    "    nsec: 854775807",
    "  liveliness: automatic",
    "  liveliness_lease_duration:",
    "    sec: 9223372036",
    "    nsec: 854775807",
];

/// The QoS profiles of `topic` as rosbag2 stores them (YAML; empty: the player's defaults).
fn offered_qos(topic: &str) -> Option<String> {
    (topic == topics::TF_STATIC).then(|| {
        let mut lines = LATCHED_QOS.to_vec();
        lines.push("  avoid_ros_namespace_conventions: false");
        lines.join("\n")
    })
}

/// How depth is published.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DepthEncoding {
    /// `16UC1` in millimetres, 0 = no depth (as a RealSense publishes it); depth beyond
    /// 65.535 m is no depth too.
    Mono16Mm,
    /// `32FC1` in metres, +inf where nothing was hit (REP 118: too far).
    Float32M,
}

impl DepthEncoding {
    fn name(self) -> &'static str {
        match self {
            DepthEncoding::Mono16Mm => "16UC1",
            DepthEncoding::Float32M => "32FC1",
        }
    }
}

/// What `convert` wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertSummary {
    /// The bag folders, one per sequence, in manifest order.
    pub bags: Vec<PathBuf>,
    pub messages: u64,
}

fn bag_error(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::invalid(path, format!("writing the bag: {e}"))
}

/// Converts every sequence of the dataset in `dataset` into a bag folder in `out` (new or
/// empty): written under `OUT.partial` and renamed into place when complete.
pub fn convert_dataset(
    dataset: &Path,
    out: &Path,
    depth: DepthEncoding,
) -> Result<ConvertSummary, DatasetError> {
    let manifest = Manifest::read(&dataset.join("manifest.json"))?;
    if out.exists() {
        let mut entries = std::fs::read_dir(out).map_err(|e| DatasetError::io(out, e))?;
        if entries.next().is_some() {
            return Err(DatasetError::invalid(
                out,
                "exists and is not empty: choose a new --out (bags are never overwritten)",
            ));
        }
        std::fs::remove_dir(out).map_err(|e| DatasetError::io(out, e))?;
    }
    let mut partial = out.as_os_str().to_os_string();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    if std::fs::symlink_metadata(&partial).is_ok() {
        std::fs::remove_dir_all(&partial).map_err(|e| DatasetError::io(&partial, e))?;
    }
    std::fs::create_dir_all(&partial).map_err(|e| DatasetError::io(&partial, e))?;
    let result = (|| {
        let mut summary = ConvertSummary {
            bags: Vec::new(),
            messages: 0,
        };
        for entry in &manifest.sequences {
            let mut reader = entry.open_verified(dataset)?;
            let name = entry.file.trim_end_matches(".mcap").to_string();
            summary.messages += write_bag(&mut reader, &partial.join(&name), &name, depth)?;
            summary.bags.push(out.join(&name));
        }
        std::fs::rename(&partial, out).map_err(|e| DatasetError::io(out, e))?;
        Ok(summary)
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&partial);
    }
    result
}

/// The channels of one bag and their message counts.
struct BagChannels {
    ids: BTreeMap<&'static str, u16>,
    counts: BTreeMap<&'static str, u64>,
    types: BTreeMap<&'static str, &'static str>,
}

fn add_channels(mcap: &mut mcap::Writer<BufWriter<File>>) -> Result<BagChannels, mcap::McapError> {
    let mut schema_ids = BTreeMap::new();
    for (name, text) in msgs::schemas() {
        schema_ids.insert(name, mcap.add_schema(name, "ros2msg", text.as_bytes())?);
    }
    let mut channels = BagChannels {
        ids: BTreeMap::new(),
        counts: BTreeMap::new(),
        types: BTreeMap::new(),
    };
    for (topic, ty) in [
        (topics::TF_STATIC, msgs::TF_MESSAGE),
        (topics::TF, msgs::TF_MESSAGE),
        (topics::CAMERA_INFO, msgs::CAMERA_INFO),
        (topics::COLOR, msgs::IMAGE),
        (topics::DEPTH, msgs::IMAGE),
        (topics::ODOMETRY, msgs::ODOMETRY),
        (topics::LABELS, msgs::STRING),
        (topics::IMU, msgs::IMU),
    ] {
        let profiles = offered_qos(topic).unwrap_or_else(|| "[]".into());
        let qos = BTreeMap::from([("offered_qos_profiles".to_string(), profiles)]);
        let id = mcap.add_channel(schema_ids[ty], topic, "cdr", &qos)?;
        channels.ids.insert(topic, id);
        channels.counts.insert(topic, 0);
        channels.types.insert(topic, ty);
    }
    Ok(channels)
}

/// One sequence as the bag folder `dir` (`metadata.yaml` + `NAME_0.mcap`); the message count.
fn write_bag(
    reader: &mut SequenceReader,
    dir: &Path,
    name: &str,
    depth: DepthEncoding,
) -> Result<u64, DatasetError> {
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let file_name = format!("{name}_0.mcap");
    let path = dir.join(&file_name);
    let camera = reader.camera()?;
    let body_from_camera = body_from_camera(reader)?;
    let file = crate::fsio::create_temp(&path).map_err(|e| DatasetError::io(&path, e))?;
    let mut mcap = mcap::WriteOptions::new()
        .profile("ros2")
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .create(BufWriter::with_capacity(1 << 20, file))
        .map_err(|e| bag_error(&path, e))?;
    let mut channels = add_channels(&mut mcap).map_err(|e| bag_error(&path, e))?;
    let mut bag = BagWriter {
        mcap: &mut mcap,
        channels: &mut channels,
        sequence: 0,
        path: &path,
    };
    let imu = if reader.has_topic(dataset_topics::IMU) {
        reader.imu()?
    } else {
        Vec::new()
    };
    let mut imu = imu.iter().peekable();
    let (mut first, mut last) = (None, 0u64);
    for index in 0..reader.len() {
        let frame = reader.frame(index)?;
        while let Some((t, sample)) = imu.next_if(|(t, _)| *t <= frame.time_ns) {
            bag.write(topics::IMU, *t, &imu_message(*t, sample))?;
        }
        if first.is_none() {
            bag.write(
                topics::TF_STATIC,
                frame.time_ns,
                &static_tf(&frame, body_from_camera),
            )?;
        }
        write_frame(&mut bag, &frame, &camera, depth)?;
        first.get_or_insert(frame.time_ns);
        last = frame.time_ns;
    }
    for (t, sample) in imu {
        bag.write(topics::IMU, *t, &imu_message(*t, sample))?;
    }
    let total = bag.sequence;
    mcap.finish().map_err(|e| bag_error(&path, e))?;
    drop(mcap);
    let start = first.unwrap_or(0);
    let yaml = metadata_yaml(&file_name, start, last - start, &channels);
    crate::fsio::write_atomic(&dir.join("metadata.yaml"), yaml.as_bytes())?;
    Ok(u64::from(total))
}

struct BagWriter<'a> {
    mcap: &'a mut mcap::Writer<BufWriter<File>>,
    channels: &'a mut BagChannels,
    sequence: u32,
    path: &'a Path,
}

impl BagWriter<'_> {
    fn write<T: serde::Serialize>(
        &mut self,
        topic: &'static str,
        time_ns: u64,
        msg: &T,
    ) -> Result<(), DatasetError> {
        let data = msgs::to_cdr(msg).map_err(|e| bag_error(self.path, e))?;
        let header = MessageHeader {
            channel_id: self.channels.ids[topic],
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.sequence += 1;
        *self.channels.counts.entry(topic).or_default() += 1;
        self.mcap
            .write_to_known_channel(&header, &data)
            .map_err(|e| bag_error(self.path, e))
    }
}

/// The camera mount from the sequence's own `/tf` (`base_link` -> `camera_optical`).
fn body_from_camera(reader: &SequenceReader) -> Result<Transform, DatasetError> {
    let tf = reader.raw_messages(dataset_topics::TF)?;
    let no_mount = || {
        DatasetError::corrupt(
            reader.path(),
            format!(
                "/tf holds no {} -> {} transform",
                frames::BODY,
                frames::CAMERA
            ),
        )
    };
    let (_, bytes) = tf.first().ok_or_else(no_mount)?;
    let transforms = FrameTransforms::decode(bytes.as_slice())
        .map_err(|e| DatasetError::corrupt(reader.path(), format!("/tf: {e}")))?;
    let t = transforms
        .transforms
        .iter()
        .find(|t| t.parent_frame_id == frames::BODY && t.child_frame_id == frames::CAMERA)
        .ok_or_else(no_mount)?;
    let (p, q) = (
        t.translation.unwrap_or_default(),
        t.rotation.unwrap_or_default(),
    );
    Ok(Transform {
        translation: Vector3 {
            x: p.x,
            y: p.y,
            z: p.z,
        },
        rotation: Quaternion {
            x: q.x,
            y: q.y,
            z: q.z,
            w: q.w,
        },
    })
}

fn header(time_ns: u64, frame_id: &str) -> Header {
    Header {
        stamp: Time::from_ns(time_ns),
        frame_id: frame_id.to_string(),
    }
}

fn static_tf(frame: &Frame, body_from_camera: Transform) -> TfMessage {
    TfMessage {
        transforms: vec![TransformStamped {
            header: header(frame.time_ns, frames::BODY),
            child_frame_id: frames::CAMERA.to_string(),
            transform: body_from_camera,
        }],
    }
}

/// The drone's pose (world_from_body) at a frame.
fn world_from_body(frame: &Frame) -> Transform {
    let (p, q) = (frame.state.p, frame.state.q);
    Transform {
        translation: Vector3 {
            x: p[0],
            y: p[1],
            z: p[2],
        },
        rotation: Quaternion {
            x: q[1],
            y: q[2],
            z: q[3],
            w: q[0],
        },
    }
}

/// One camera frame's messages: tf, camera info, colour, depth, odometry, labels.
fn write_frame(
    bag: &mut BagWriter<'_>,
    frame: &Frame,
    camera: &PinholeCamera,
    depth: DepthEncoding,
) -> Result<(), DatasetError> {
    let t = frame.time_ns;
    let pose = world_from_body(frame);
    let tf = TfMessage {
        transforms: vec![TransformStamped {
            header: header(t, frames::WORLD),
            child_frame_id: frames::BODY.to_string(),
            transform: pose,
        }],
    };
    bag.write(topics::TF, t, &tf)?;
    bag.write(topics::CAMERA_INFO, t, &camera_info(t, camera))?;
    let color = Image {
        header: header(t, frames::CAMERA),
        height: frame.height,
        width: frame.width,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: frame.width * 3,
        data: frame.rgb.clone(),
    };
    bag.write(topics::COLOR, t, &color)?;
    bag.write(topics::DEPTH, t, &depth_image(frame, depth))?;
    bag.write(topics::ODOMETRY, t, &odometry(frame, pose))?;
    let labels = serde_json::to_string(&frame.labels).map_err(|e| bag_error(bag.path, e))?;
    bag.write(topics::LABELS, t, &StringMsg { data: labels })
}

/// A dataset IMU sample as `sensor_msgs/Imu` in base_link, without orientation.
fn imu_message(time_ns: u64, s: &crate::messages::Imu) -> msgs::Imu {
    let v = |a: [f64; 3]| Vector3 {
        x: a[0],
        y: a[1],
        z: a[2],
    };
    let mut no_orientation = [0.0; 9];
    no_orientation[0] = -1.0;
    msgs::Imu {
        header: header(time_ns, frames::BODY),
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        },
        orientation_covariance: no_orientation,
        angular_velocity: v(s.gyro),
        angular_velocity_covariance: [0.0; 9],
        linear_acceleration: v(s.accel),
        linear_acceleration_covariance: [0.0; 9],
    }
}

/// `sensor_msgs/CameraInfo` of an ideal pinhole (plumb_bob with zero distortion).
fn camera_info(time_ns: u64, c: &PinholeCamera) -> CameraInfo {
    CameraInfo {
        header: header(time_ns, frames::CAMERA),
        height: c.height,
        width: c.width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [c.fx, 0.0, c.cx, 0.0, c.fy, c.cy, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [
            c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
        binning_x: 0,
        binning_y: 0,
        roi: RegionOfInterest::default(),
    }
}

/// Metres as the depth image's encoding; for 16UC1, +inf and depth past 65.535 m are 0.
fn depth_image(frame: &Frame, encoding: DepthEncoding) -> Image {
    let data: Vec<u8> = match encoding {
        DepthEncoding::Mono16Mm => frame
            .depth
            .iter()
            .flat_map(|&d| {
                let mm = (f64::from(d) * 1000.0).round();
                let v = if mm.is_finite() && (1.0..=65535.0).contains(&mm) {
                    mm as u16
                } else {
                    0
                };
                v.to_le_bytes()
            })
            .collect(),
        DepthEncoding::Float32M => frame.depth.iter().flat_map(|d| d.to_le_bytes()).collect(),
    };
    let bytes_per_pixel = if encoding == DepthEncoding::Mono16Mm {
        2
    } else {
        4
    };
    Image {
        header: header(frame.time_ns, frames::CAMERA),
        height: frame.height,
        width: frame.width,
        encoding: encoding.name().into(),
        is_bigendian: 0,
        step: frame.width * bytes_per_pixel,
        data,
    }
}

/// `nav_msgs/Odometry`: the pose in the world, the twist in the body frame (REP 105: the twist
/// of an odometry message is in its child frame).
fn odometry(frame: &Frame, pose: Transform) -> Odometry {
    let s = &frame.state;
    let q = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        s.q[0], s.q[1], s.q[2], s.q[3],
    ));
    let v_body = q.inverse_transform_vector(&nalgebra::Vector3::new(s.v[0], s.v[1], s.v[2]));
    Odometry {
        header: header(frame.time_ns, frames::WORLD),
        child_frame_id: frames::BODY.into(),
        pose: PoseWithCovariance {
            pose: Pose {
                position: pose.translation,
                orientation: pose.rotation,
            },
            covariance: Covariance([0.0; 36]),
        },
        twist: TwistWithCovariance {
            twist: Twist {
                linear: Vector3 {
                    x: v_body.x,
                    y: v_body.y,
                    z: v_body.z,
                },
                angular: Vector3 {
                    x: s.w[0],
                    y: s.w[1],
                    z: s.w[2],
                },
            },
            covariance: Covariance([0.0; 36]),
        },
    }
}

/// rosbag2's `metadata.yaml` (version 9) for one MCAP file.
fn metadata_yaml(file: &str, start_ns: u64, duration_ns: u64, channels: &BagChannels) -> String {
    let total: u64 = channels.counts.values().sum();
    let mut topics = String::new();
    for (topic, count) in &channels.counts {
        let qos = match offered_qos(topic) {
            Some(yaml) => {
                let pad = "\n        ";
                format!("{pad}{}", yaml.replace('\n', pad))
            }
            None => " []".into(),
        };
        topics.push_str(&format!(
            "  - message_count: {count}\n    topic_metadata:\n      name: {topic}\n      offered_qos_profiles:{qos}\n      serialization_format: cdr\n      type: {}\n      type_description_hash: ''\n",
            channels.types[topic]
        ));
    }
    format!(
        "rosbag2_bagfile_information:\n  compression_format: ''\n  compression_mode: ''\n  custom_data:\n    recorded_by: depthgen convert\n  duration:\n    nanoseconds: {duration_ns}\n  files:\n  - duration:\n      nanoseconds: {duration_ns}\n    message_count: {total}\n    path: {file}\n    starting_time:\n      nanoseconds_since_epoch: {start_ns}\n  message_count: {total}\n  relative_file_paths:\n  - {file}\n  ros_distro: depthgen\n  starting_time:\n    nanoseconds_since_epoch: {start_ns}\n  storage_identifier: mcap\n  topics_with_message_count:\n{topics}  version: 9\n"
    )
}
