//! `depthgen import rosbag BAG --out DIR`: a recorded flight (rosbag2 in MCAP or sqlite3
//! storage: a bag folder with `metadata.yaml`, or one `.mcap` / `.db3`) as a labelled dataset. Colour and depth
//! `sensor_msgs/Image`, `CameraInfo`, `nav_msgs/Odometry` and the camera mount from `/tf_static`;
//! each colour frame is paired with the depth frame nearest in stamp and the pose interpolated at
//! its stamp, then labelled by the same collision model as `gen` with the camera's real attitude
//! and velocity. Frames without depth or pose in tolerance are skipped and counted by reason.
//!
//! MCAP is read with the `mcap` crate (summary, chunk indexes), sqlite3 with `rusqlite` (its
//! bundled SQLite: no system library), CDR with `cdr-encoding`; the
//! message layouts are written here (`sensor_msgs`, `nav_msgs`, `tf2_msgs`, as the ROS 2
//! interface definitions give them).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use depthgen_deploy::PinholeCamera;
use mcap::read::Summary;
use serde::Deserialize;

use super::{FrameMotion, FrameSource, RgbdFrame, Scene, SourceFile, source_file};
use crate::rosbag::msgs::{Header, Odometry, Quaternion, TfMessage, Time, TransformStamped};
use crate::{DatasetError, Split};

mod decode;
pub mod sample;
use decode::{CompressedImage, Image, ImageMsg};

/// Which topics to read and how to pair them.
#[derive(Debug, Clone, PartialEq)]
pub struct RosbagOptions {
    pub color: Option<String>,
    pub depth: Option<String>,
    pub camera_info: Option<String>,
    pub odometry: Option<String>,
    /// 16UC1 depth units in metres (RealSense 0.001; D405 0.0001 is 0.01 mm).
    pub depth_scale: f64,
    /// Largest stamp difference between a colour frame and its depth frame, s.
    pub pair_tolerance_s: f64,
    /// Largest gap between the two odometry samples a frame's pose is interpolated from, s.
    pub pose_gap_s: f64,
    /// A gap between colour frames longer than this starts a new sequence, s.
    pub split_gap_s: f64,
    /// Accept a distortion model with non-zero coefficients (the frames are used as they are).
    pub ignore_distortion: bool,
    /// The frame the odometry poses (the tf chain's start) [default: the Odometry's
    /// child_frame_id; base_link for PX4's VehicleOdometry].
    pub body_frame: Option<String>,
    /// The camera's optical frame (the tf chain's end) [default: the colour image's frame_id].
    pub camera_frame: Option<String>,
    /// Where zstd-compressed bag files (`.zstd`) are inflated (the caller's, under its output).
    pub scratch: Option<PathBuf>,
}

impl Default for RosbagOptions {
    fn default() -> Self {
        Self {
            color: None,
            depth: None,
            camera_info: None,
            odometry: None,
            depth_scale: 0.001,
            pair_tolerance_s: 0.010,
            pose_gap_s: 0.1,
            split_gap_s: 0.5,
            ignore_distortion: false,
            body_frame: None,
            camera_frame: None,
            scratch: None,
        }
    }
}

/// Default topics, first found wins: realsense-ros 4.x, 3.x, ZED; raw before their
/// image_transport `compressed` / `compressedDepth` republications.
const COLOR_TOPICS: [&str; 6] = [
    "/camera/camera/color/image_raw",
    "/camera/color/image_raw",
    "/zed/zed_node/rgb/image_rect_color",
    "/camera/camera/color/image_raw/compressed",
    "/camera/color/image_raw/compressed",
    "/zed/zed_node/rgb/image_rect_color/compressed",
];
const DEPTH_TOPICS: [&str; 6] = [
    "/camera/camera/aligned_depth_to_color/image_raw",
    "/camera/aligned_depth_to_color/image_raw",
    "/zed/zed_node/depth/depth_registered",
    "/camera/camera/aligned_depth_to_color/image_raw/compressedDepth",
    "/camera/aligned_depth_to_color/image_raw/compressedDepth",
    "/zed/zed_node/depth/depth_registered/compressedDepth",
];
const INFO_TOPICS: [&str; 3] = [
    "/camera/camera/color/camera_info",
    "/camera/color/camera_info",
    "/zed/zed_node/rgb/camera_info",
];
/// PX4's odometry as the uXRCE-DDS bridge publishes it.
const ODOMETRY_TOPICS: [&str; 1] = ["/fmu/out/vehicle_odometry"];

const IMAGE: &str = "sensor_msgs/msg/Image";
const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
const CAMERA_INFO: &str = "sensor_msgs/msg/CameraInfo";
const ODOMETRY: &str = "nav_msgs/msg/Odometry";
const PX4_ODOMETRY: &str = "px4_msgs/msg/VehicleOdometry";

/// The prefix of `sensor_msgs/msg/CameraInfo` the import reads (CDR is read field by field, so
/// the rest of the message is left unread).
#[derive(Debug, Deserialize)]
struct CameraInfo {
    header: Header,
    height: u32,
    width: u32,
    distortion_model: String,
    d: Vec<f64>,
    k: [f64; 9],
}

/// The first bytes of an Image: enough for its stamp.
#[derive(Debug, Deserialize)]
struct ImageHead {
    header: Header,
}

fn stamp_ns(t: &Time) -> Option<u64> {
    (t.sec >= 0 && t.nanosec < 1_000_000_000)
        .then(|| t.sec as u64 * 1_000_000_000 + u64::from(t.nanosec))
}

/// A serialized ROS 2 message (CDR_LE header, then the body) as `T`.
fn from_cdr<T: serde::de::DeserializeOwned>(bytes: &[u8]) -> Result<T, String> {
    if bytes.len() < 4 || bytes[..2] != [0, 1] {
        return Err("not little-endian plain CDR".into());
    }
    cdr_encoding::from_bytes::<T, byteorder::LittleEndian>(&bytes[4..])
        .map(|(m, _)| m)
        .map_err(|e| e.to_string())
}

fn bag_error(path: &Path, what: impl std::fmt::Display) -> DatasetError {
    DatasetError::invalid(path, what.to_string())
}

/// The MCAP files of a bag: a `.mcap` itself, or a bag folder's `metadata.yaml`
/// `relative_file_paths` (plain names only), or else every `.mcap` in the folder.
fn bag_files(bag: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    if bag.is_file() {
        return Ok(vec![bag.to_path_buf()]);
    }
    // (A single .db3 is opened as sqlite3, anything else as MCAP.)
    let metadata = bag.join("metadata.yaml");
    let mut names: Vec<String> = Vec::new();
    if let Ok(text) = std::fs::read_to_string(&metadata) {
        let mut in_list = false;
        for line in text.lines() {
            let t = line.trim();
            if t.starts_with("relative_file_paths:") {
                in_list = true;
            } else if in_list && let Some(name) = t.strip_prefix("- ") {
                names.push(name.trim().trim_matches(['\'', '"']).to_string());
            } else if in_list {
                in_list = false;
            }
        }
    } else {
        let entries = std::fs::read_dir(bag).map_err(|e| DatasetError::io(bag, e))?;
        names = entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| is_bag_file_name(n))
            .collect();
        names.sort();
    }
    if names.is_empty() {
        return Err(bag_error(
            bag,
            "no bag files (expected a metadata.yaml, .mcap or .db3 files)",
        ));
    }
    names
        .into_iter()
        .map(|name| {
            if !crate::fsio::is_plain_file_name(&name) {
                return Err(bag_error(
                    &metadata,
                    format!(
                        "relative_file_paths names {name:?}: expected a file in the bag folder"
                    ),
                ));
            }
            if !is_bag_file_name(&name) {
                return Err(bag_error(
                    &bag.join(&name),
                    "expected an MCAP (.mcap) or sqlite3 (.db3) file, or one of them zstd-compressed by rosbag2 (.zstd)",
                ));
            }
            Ok(bag.join(name))
        })
        .collect()
}

/// `.mcap` / `.db3`, or either with rosbag2's file compression (`.zstd`).
fn is_bag_file_name(name: &str) -> bool {
    let inner = name.strip_suffix(".zstd").unwrap_or(name);
    inner.ends_with(".mcap") || inner.ends_with(".db3")
}

/// A file-compressed bag file inflates to at most this many times its size (and never past
/// [`MAX_INFLATED_BYTES`]): a camera recording deflates a few times, a zstd bomb thousands.
const MAX_INFLATE_RATIO: u64 = 256;
const MAX_INFLATED_BYTES: u64 = 1 << 38;

/// `path` itself, or for a `.zstd` file its inflated copy in `scratch` (streamed, bounded by
/// [`MAX_INFLATE_RATIO`]; written to a temporary name, then renamed).
fn inflated(path: &Path, scratch: Option<&Path>) -> Result<PathBuf, DatasetError> {
    let name = crate::fsio::file_name(path);
    let Some(inner) = name.strip_suffix(".zstd") else {
        return Ok(path.to_path_buf());
    };
    let scratch = scratch.ok_or_else(|| {
        bag_error(
            path,
            "a zstd-compressed bag file needs a scratch folder to inflate into",
        )
    })?;
    std::fs::create_dir_all(scratch).map_err(|e| DatasetError::io(scratch, e))?;
    let size = std::fs::metadata(path)
        .map_err(|e| DatasetError::io(path, e))?
        .len();
    let limit = size
        .saturating_mul(MAX_INFLATE_RATIO)
        .clamp(1 << 30, MAX_INFLATED_BYTES);
    inflate_within(path, &scratch.join(inner), limit)
}

/// Streams the zstd file `path` into `out` (temporary name, then renamed), refusing it past
/// `limit` bytes.
fn inflate_within(path: &Path, out: &Path, limit: u64) -> Result<PathBuf, DatasetError> {
    let tmp = crate::fsio::temp_path(out);
    let result = (|| {
        let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
        let decoder = zstd::Decoder::new(file).map_err(|e| DatasetError::corrupt(path, e))?;
        let mut sink = crate::fsio::create_temp(&tmp).map_err(|e| DatasetError::io(&tmp, e))?;
        let copied = std::io::copy(&mut std::io::Read::take(decoder, limit + 1), &mut sink)
            .map_err(|e| DatasetError::corrupt(path, format!("zstd: {e}")))?;
        if copied > limit {
            return Err(DatasetError::corrupt(
                path,
                format!(
                    "inflates past {limit} bytes (at most {MAX_INFLATE_RATIO} x its size): a zstd bomb?"
                ),
            ));
        }
        std::fs::rename(&tmp, out).map_err(|e| DatasetError::io(out, e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map(|()| out.to_path_buf())
}

/// Largest chunk inflated: a chunk declares its inflated size, which must not become an
/// allocation of any size (a compression bomb).
const MAX_CHUNK_BYTES: u64 = 1 << 29;

/// `index`, checked against [`MAX_CHUNK_BYTES`] before it is inflated.
fn bounded_chunk<'a>(
    path: &Path,
    index: &'a mcap::records::ChunkIndex,
) -> Result<&'a mcap::records::ChunkIndex, DatasetError> {
    if index.uncompressed_size > MAX_CHUNK_BYTES {
        return Err(DatasetError::corrupt(
            path,
            format!(
                "a chunk declares {} bytes inflated (at most {MAX_CHUNK_BYTES})",
                index.uncompressed_size
            ),
        ));
    }
    Ok(index)
}

/// Where a message lives: an MCAP chunk, channel and log time, or a sqlite3 row.
#[derive(Debug, Clone, Copy)]
enum Locator {
    Mcap {
        chunk: usize,
        channel: u16,
        log_time: u64,
    },
    Sqlite {
        row: i64,
    },
}

/// What a message walk calls for each message: its channel, where it lives, its log (receive)
/// time in ns, its bytes.
type EachMessage<'a> = dyn FnMut(u16, Locator, u64, &[u8]) + 'a;

/// One file of the bag: MCAP or sqlite3 storage.
enum BagFile {
    Mcap(McapFile),
    Sqlite(SqliteFile),
}

impl BagFile {
    fn open(path: &Path) -> Result<Self, DatasetError> {
        if path.extension().is_some_and(|e| e == "db3") {
            SqliteFile::open(path).map(Self::Sqlite)
        } else {
            McapFile::open(path).map(Self::Mcap)
        }
    }

    fn path(&self) -> &Path {
        match self {
            Self::Mcap(f) => &f.path,
            Self::Sqlite(f) => &f.path,
        }
    }

    /// topic -> (channel id, message type).
    fn channels(&self) -> Result<BTreeMap<String, (u16, String)>, DatasetError> {
        match self {
            Self::Mcap(f) => Ok(f.channels()),
            Self::Sqlite(f) => f.channels(),
        }
    }

    /// Every message in order: its channel, where it lives, its log (receive) time in ns, its bytes.
    fn for_each(&self, each: &mut EachMessage<'_>) -> Result<(), DatasetError> {
        match self {
            Self::Mcap(f) => f.for_each(each),
            Self::Sqlite(f) => f.for_each(each),
        }
    }

    fn message(&self, at: Locator) -> Result<Vec<u8>, DatasetError> {
        match (self, at) {
            (
                Self::Mcap(f),
                Locator::Mcap {
                    chunk,
                    channel,
                    log_time,
                },
            ) => f.message(chunk, channel, log_time),
            (Self::Sqlite(f), Locator::Sqlite { row }) => f.message(row),
            _ => Err(DatasetError::corrupt(
                self.path(),
                "a message locator of another storage",
            )),
        }
    }
}

/// A sqlite3 (`.db3`) bag file: rosbag2's `topics` and `messages` tables, read only.
struct SqliteFile {
    path: PathBuf,
    conn: std::sync::Mutex<rusqlite::Connection>,
}

impl SqliteFile {
    fn open(path: &Path) -> Result<Self, DatasetError> {
        let conn =
            rusqlite::Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
                .map_err(|e| DatasetError::corrupt(path, format!("sqlite3: {e}")))?;
        Ok(Self {
            path: path.to_path_buf(),
            conn: std::sync::Mutex::new(conn),
        })
    }

    fn err(&self, e: impl std::fmt::Display) -> DatasetError {
        DatasetError::corrupt(&self.path, format!("sqlite3: {e}"))
    }

    fn conn(&self) -> Result<std::sync::MutexGuard<'_, rusqlite::Connection>, DatasetError> {
        self.conn
            .lock()
            .map_err(|_| self.err("a reader thread panicked"))
    }

    fn channels(&self) -> Result<BTreeMap<String, (u16, String)>, DatasetError> {
        let conn = self.conn()?;
        let mut q = conn
            .prepare("SELECT id, name, type FROM topics")
            .map_err(|e| self.err(e))?;
        let rows = q
            .query_map([], |r| {
                Ok((
                    r.get::<_, i64>(0)?,
                    r.get::<_, String>(1)?,
                    r.get::<_, String>(2)?,
                ))
            })
            .map_err(|e| self.err(e))?;
        let mut out = BTreeMap::new();
        for row in rows {
            let (id, name, ty) = row.map_err(|e| self.err(e))?;
            let id = u16::try_from(id)
                .map_err(|_| self.err(format!("topic id {id}: expected 0..65535")))?;
            out.insert(name, (id, ty));
        }
        Ok(out)
    }

    fn for_each(&self, each: &mut EachMessage<'_>) -> Result<(), DatasetError> {
        let conn = self.conn()?;
        let mut q = conn
            .prepare("SELECT id, topic_id, timestamp, data FROM messages ORDER BY timestamp, id")
            .map_err(|e| self.err(e))?;
        let mut rows = q.query([]).map_err(|e| self.err(e))?;
        while let Some(r) = rows.next().map_err(|e| self.err(e))? {
            let row: i64 = r.get(0).map_err(|e| self.err(e))?;
            let topic: i64 = r.get(1).map_err(|e| self.err(e))?;
            let log_time: i64 = r.get(2).map_err(|e| self.err(e))?;
            let data = r
                .get_ref(3)
                .map_err(|e| self.err(e))?
                .as_blob()
                .map_err(|e| self.err(e))?;
            if let (Ok(topic), Ok(log_time)) = (u16::try_from(topic), u64::try_from(log_time)) {
                each(topic, Locator::Sqlite { row }, log_time, data);
            }
        }
        Ok(())
    }

    fn message(&self, row: i64) -> Result<Vec<u8>, DatasetError> {
        let conn = self.conn()?;
        conn.query_row("SELECT data FROM messages WHERE id = ?1", [row], |r| {
            r.get::<_, Vec<u8>>(0)
        })
        .map_err(|e| self.err(e))
    }
}

/// One MCAP file of the bag, mapped, with its summary.
struct McapFile {
    path: PathBuf,
    mmap: memmap2::Mmap,
    summary: Summary,
}

impl McapFile {
    fn open(path: &Path) -> Result<Self, DatasetError> {
        let file = std::fs::File::open(path).map_err(|e| DatasetError::io(path, e))?;
        // SAFETY: the bag is read only; a file changed while mapped gives wrong bytes, which
        // every decode below checks, never undefined behaviour in safe code reading a slice.
        #[allow(unsafe_code)]
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DatasetError::io(path, e))?;
        let summary = Summary::read(&mmap)
            .map_err(|e| DatasetError::corrupt(path, e))?
            .ok_or_else(|| {
                DatasetError::corrupt(
                    path,
                    "no MCAP summary (a bag whose recording was cut: `mcap recover` it)",
                )
            })?;
        Ok(Self {
            path: path.to_path_buf(),
            mmap,
            summary,
        })
    }

    /// topic -> (channel id, message type).
    fn channels(&self) -> BTreeMap<String, (u16, String)> {
        self.summary
            .channels
            .values()
            .map(|c| {
                let ty = c
                    .schema
                    .as_ref()
                    .map(|s| s.name.clone())
                    .unwrap_or_default();
                (c.topic.clone(), (c.id, ty))
            })
            .collect()
    }

    fn for_each(&self, each: &mut EachMessage<'_>) -> Result<(), DatasetError> {
        for (chunk, ci) in self.summary.chunk_indexes.iter().enumerate() {
            let ci = bounded_chunk(&self.path, ci)?;
            let messages = self
                .summary
                .stream_chunk(&self.mmap, ci)
                .map_err(|e| DatasetError::corrupt(&self.path, e))?;
            for m in messages {
                let m = m.map_err(|e| DatasetError::corrupt(&self.path, e))?;
                let at = Locator::Mcap {
                    chunk,
                    channel: m.channel.id,
                    log_time: m.log_time,
                };
                each(m.channel.id, at, m.log_time, &m.data);
            }
        }
        Ok(())
    }

    /// The payload of the message on `channel` at `log_time` in chunk `chunk`.
    fn message(&self, chunk: usize, channel: u16, log_time: u64) -> Result<Vec<u8>, DatasetError> {
        let index = bounded_chunk(&self.path, &self.summary.chunk_indexes[chunk])?;
        for m in self
            .summary
            .stream_chunk(&self.mmap, index)
            .map_err(|e| DatasetError::corrupt(&self.path, e))?
        {
            let m = m.map_err(|e| DatasetError::corrupt(&self.path, e))?;
            if m.channel.id == channel && m.log_time == log_time {
                return Ok(m.data.into_owned());
            }
        }
        Err(DatasetError::corrupt(
            &self.path,
            format!("message of channel {channel} at {log_time} ns not in chunk {chunk}"),
        ))
    }
}

/// Where one image message lives, and its header stamp.
#[derive(Debug, Clone, Copy)]
struct ImageRef {
    file: usize,
    at: Locator,
    stamp: u64,
    /// A `sensor_msgs/CompressedImage` (else a raw `Image`).
    compressed: bool,
}

/// An odometry sample in the z-up world: pose, world velocity, body rates.
#[derive(Debug, Clone, Copy)]
struct OdoSample {
    stamp: u64,
    p: [f64; 3],
    q: [f64; 4],
    v: [f64; 3],
    w: [f64; 3],
}

/// The chosen topic of a kind: the flag's, or the first default present, or the only one of
/// the types; refused listing the candidates when ambiguous.
fn choose_topic(
    kind: &str,
    flag: Option<&String>,
    defaults: &[&str],
    types: &[&str],
    channels: &BTreeMap<String, String>,
    bag: &Path,
) -> Result<String, DatasetError> {
    let fits = |t: &String| types.contains(&t.as_str());
    let of_type: Vec<&String> = channels
        .iter()
        .filter(|(_, t)| fits(t))
        .map(|(n, _)| n)
        .collect();
    let wanted = types.join(" or ");
    if let Some(t) = flag {
        return match channels.get(t) {
            Some(found) if fits(found) => Ok(t.clone()),
            Some(found) => Err(bag_error(
                bag,
                format!("--{kind} {t}: a {found} topic, expected {wanted}"),
            )),
            None => Err(bag_error(
                bag,
                format!("--{kind} {t}: no such topic (the {wanted} topics: {of_type:?})"),
            )),
        };
    }
    if let Some(t) = defaults
        .iter()
        .find(|t| channels.get(**t).is_some_and(fits))
    {
        return Ok((*t).to_string());
    }
    match of_type.as_slice() {
        [only] if kind == "odometry" || kind == "camera-info" => Ok((*only).clone()),
        [] => Err(bag_error(
            bag,
            format!("no {wanted} topic for the {kind} (give --{kind} TOPIC)"),
        )),
        many => Err(bag_error(
            bag,
            format!("which {wanted} topic is the {kind}? candidates {many:?}: give --{kind} TOPIC"),
        )),
    }
}

fn q_wxyz(q: &Quaternion) -> [f64; 4] {
    [q.w, q.x, q.y, q.z]
}

/// (w, x, y, z) as nalgebra's unit quaternion (the caller checked the norm).
fn unit(q: [f64; 4]) -> nalgebra::UnitQuaternion<f64> {
    nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]))
}

fn wxyz(q: nalgebra::UnitQuaternion<f64>) -> [f64; 4] {
    [q.w, q.i, q.j, q.k]
}

fn q_mul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    wxyz(unit(a) * unit(b))
}

fn normalised(q: [f64; 4]) -> Option<[f64; 4]> {
    let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
    (n.is_finite() && (n - 1.0).abs() < 1e-2).then(|| q.map(|c| c / n))
}

/// The attitude a fraction `t` of the way from `a` to `b`, along the shorter arc.
fn slerp(a: [f64; 4], b: [f64; 4], t: f64) -> [f64; 4] {
    let (qa, mut qb) = (unit(a), unit(b));
    if qa.coords.dot(&qb.coords) < 0.0 {
        qb = nalgebra::UnitQuaternion::new_unchecked(-qb.into_inner());
    }
    wxyz(qa.try_slerp(&qb, t, 1e-12).unwrap_or(qa))
}

fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    std::array::from_fn(|i| a[i] + t * (b[i] - a[i]))
}

/// The odometry sample of a message in the z-up world (ROS's ENU / FLU, REP 103), checked.
fn odo_sample(o: &Odometry) -> Option<OdoSample> {
    let stamp = stamp_ns(&o.header.stamp)?;
    let q = normalised(q_wxyz(&o.pose.pose.orientation))?;
    let (p, lin, ang) = (
        o.pose.pose.position,
        o.twist.twist.linear,
        o.twist.twist.angular,
    );
    let p = [p.x, p.y, p.z];
    let v = super::rotate(q, [lin.x, lin.y, lin.z]);
    let w = [ang.x, ang.y, ang.z];
    p.iter()
        .chain(&v)
        .chain(&w)
        .all(|x| x.is_finite())
        .then_some(OdoSample { stamp, p, q, v, w })
}

/// The pose at `stamp`, interpolated between the two samples around it (at most `gap_s` apart).
fn pose_at(odo: &[OdoSample], stamp: u64, gap_s: f64) -> Option<OdoSample> {
    let i = odo.partition_point(|s| s.stamp <= stamp);
    let (a, b) = (
        odo.get(i.checked_sub(1)?)?,
        odo.get(i).or_else(|| odo.get(i - 1))?,
    );
    if a.stamp == stamp {
        return Some(*a);
    }
    if b.stamp <= a.stamp || (b.stamp - a.stamp) as f64 * 1e-9 > gap_s {
        return None;
    }
    let t = (stamp - a.stamp) as f64 / (b.stamp - a.stamp) as f64;
    Some(OdoSample {
        stamp,
        p: lerp3(a.p, b.p, t),
        q: slerp(a.q, b.q, t),
        v: lerp3(a.v, b.v, t),
        w: lerp3(a.w, b.w, t),
    })
}

/// The camera mount (body_from_camera) from `/tf_static`: the chain from the odometry's child
/// frame down to the colour image's frame, composed.
fn mount_from_tf(
    tf: &[TransformStamped],
    body: &str,
    camera: &str,
    bag: &Path,
) -> Result<([f64; 3], [f64; 4]), DatasetError> {
    let parent_of: BTreeMap<&str, &TransformStamped> =
        tf.iter().map(|t| (t.child_frame_id.as_str(), t)).collect();
    let mut chain = Vec::new();
    let mut frame = camera;
    while frame != body {
        let Some(t) = parent_of.get(frame) else {
            return Err(bag_error(
                bag,
                format!(
                    "/tf_static has no chain from {body:?} (the odometry's child frame) to {camera:?} (the colour image's frame)"
                ),
            ));
        };
        chain.push(*t);
        frame = t.header.frame_id.as_str();
        if chain.len() > 64 {
            return Err(bag_error(bag, "/tf_static: a loop in the frame tree"));
        }
    }
    // body_from_camera = T(body <- f1) * ... * T(fn <- camera), applied from the body end.
    let (mut p, mut q) = ([0.0; 3], [1.0, 0.0, 0.0, 0.0]);
    for t in chain.iter().rev() {
        let tr = &t.transform.translation;
        let r = normalised(q_wxyz(&t.transform.rotation)).ok_or_else(|| {
            bag_error(
                bag,
                format!("/tf_static {}: not a unit quaternion", t.child_frame_id),
            )
        })?;
        if ![tr.x, tr.y, tr.z]
            .iter()
            .all(|v| v.is_finite() && v.abs() <= 100.0)
        {
            return Err(bag_error(
                bag,
                format!(
                    "/tf_static {}: translation not finite or beyond 100 m",
                    t.child_frame_id
                ),
            ));
        }
        let step = super::rotate(q, [tr.x, tr.y, tr.z]);
        p = [p[0] + step[0], p[1] + step[1], p[2] + step[2]];
        q = q_mul(q, r);
    }
    Ok((p, q))
}

/// A colour frame paired with its depth frame and pose.
#[derive(Debug, Clone, Copy)]
struct Paired {
    color: ImageRef,
    depth: ImageRef,
    motion: FrameMotion,
}

/// A bag as frames: its files, topics, camera, the paired frames and their scenes.
pub struct RosbagSource {
    files: Vec<BagFile>,
    names: Vec<String>,
    topics: [String; 4],
    /// The colour and depth topics' message types.
    kinds: [String; 2],
    /// The tf chain's ends: (body, camera optical frame).
    frames_used: (String, String),
    camera: PinholeCamera,
    frames: Vec<Paired>,
    scenes: Vec<Scene>,
    /// Colour frames left out, by reason.
    pub skipped: BTreeMap<&'static str, u64>,
    sources: Vec<SourceFile>,
    options: RosbagOptions,
}

impl std::fmt::Debug for RosbagSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RosbagSource")
            .field("files", &self.names)
            .field("topics", &self.topics)
            .field("frames", &self.frames.len())
            .field("skipped", &self.skipped)
            .finish_non_exhaustive()
    }
}

/// The colour, depth, camera-info and odometry topics ([`choose_topic`] each).
fn choose_topics(
    options: &RosbagOptions,
    types: &BTreeMap<String, String>,
    bag: &Path,
) -> Result<[String; 4], DatasetError> {
    let images = [IMAGE, COMPRESSED_IMAGE];
    let o = options;
    Ok([
        choose_topic(
            "color",
            o.color.as_ref(),
            &COLOR_TOPICS,
            &images,
            types,
            bag,
        )?,
        choose_topic(
            "depth",
            o.depth.as_ref(),
            &DEPTH_TOPICS,
            &images,
            types,
            bag,
        )?,
        choose_topic(
            "camera-info",
            o.camera_info.as_ref(),
            &INFO_TOPICS,
            &[CAMERA_INFO],
            types,
            bag,
        )?,
        choose_topic(
            "odometry",
            o.odometry.as_ref(),
            &ODOMETRY_TOPICS,
            &[ODOMETRY, PX4_ODOMETRY],
            types,
            bag,
        )?,
    ])
}

/// The bag's files (and its metadata.yaml) with their SHA-256, for the dataset's records.
fn hashed_sources(
    paths: &[PathBuf],
    names: &[String],
    bag: &Path,
) -> Result<Vec<SourceFile>, DatasetError> {
    let mut sources = Vec::new();
    for (path, name) in paths.iter().zip(names) {
        sources.push(SourceFile {
            name: name.clone(),
            sha256: crate::fsio::sha256_file(path)?,
            bytes: std::fs::metadata(path)
                .map_err(|e| DatasetError::io(path, e))?
                .len(),
        });
    }
    if let Ok(bytes) = std::fs::read(bag.join("metadata.yaml")) {
        sources.push(source_file("metadata.yaml".into(), &bytes));
    }
    Ok(sources)
}

/// Each frame's time from the start of its scene (its recording).
fn times_from_scene_start(frames: &mut [Paired], scenes: &[Scene]) {
    for scene in scenes {
        let t0 = scene.frames.first().map_or(0, |&i| frames[i].color.stamp);
        for &i in &scene.frames {
            frames[i].motion.time_ns = frames[i].color.stamp - t0;
        }
    }
}

/// What one pass over a bag's chunks collects.
#[derive(Default)]
struct Index {
    colors: Vec<ImageRef>,
    depths: Vec<ImageRef>,
    info: Option<CameraInfo>,
    odo: Vec<OdoSample>,
    odo_child: Option<String>,
    color_frame: Option<String>,
    tf: Vec<TransformStamped>,
    refused: BTreeMap<&'static str, u64>,
}

impl RosbagSource {
    /// Opens the bag at `bag` (folder or `.mcap`), indexes its messages and pairs its frames.
    pub fn open(bag: &Path, options: &RosbagOptions) -> Result<Self, DatasetError> {
        if !(options.depth_scale.is_finite()
            && options.depth_scale > 0.0
            && options.depth_scale <= 1.0)
        {
            return Err(bag_error(
                bag,
                format!(
                    "--depth-scale {}: expected metres per unit in (0, 1]",
                    options.depth_scale
                ),
            ));
        }
        let paths = bag_files(bag)?;
        let files: Vec<BagFile> = paths
            .iter()
            .map(|p| BagFile::open(&inflated(p, options.scratch.as_deref())?))
            .collect::<Result<_, _>>()?;
        let mut types = BTreeMap::new();
        for f in &files {
            types.extend(f.channels()?.into_iter().map(|(t, (_, ty))| (t, ty)));
        }
        let topics = choose_topics(options, &types, bag)?;
        let mut index = Index::default();
        for (k, f) in files.iter().enumerate() {
            index_file(k, f, &topics, &mut index)?;
        }
        let camera = camera_of(index.info.as_ref(), options, bag)?;
        index.odo.sort_by_key(|s| s.stamp);
        index.depths.sort_by_key(|d| d.stamp);
        index.colors.sort_by_key(|c| c.stamp);
        let body = options
            .body_frame
            .clone()
            .or_else(|| index.odo_child.clone())
            .unwrap_or_else(|| "base_link".into());
        let camera_frame = options
            .camera_frame
            .clone()
            .or_else(|| index.color_frame.clone())
            .unwrap_or_default();
        let mount = mount_from_tf(&index.tf, &body, &camera_frame, bag)?;
        let kinds = [0, 1].map(|i| types.get(&topics[i]).cloned().unwrap_or_default());
        let mut skipped = std::mem::take(&mut index.refused);
        let frames = pair(&index, mount, options, &mut skipped);
        let names: Vec<String> = paths.iter().map(|p| crate::fsio::file_name(p)).collect();
        let scenes = split_scenes(&frames, options.split_gap_s, &bag_name(bag));
        let sources = hashed_sources(&paths, &names, bag)?;
        let mut frames = frames;
        times_from_scene_start(&mut frames, &scenes);
        Ok(Self {
            files,
            names,
            topics,
            kinds,
            frames_used: (body, camera_frame),
            camera,
            frames,
            scenes,
            skipped,
            sources,
            options: options.clone(),
        })
    }

    /// The topics and frames chosen, one line for the user to check.
    pub fn topic_summary(&self) -> String {
        format!(
            "topics: colour {} ({}), depth {} ({}), camera info {}, odometry {}; mount {} <- {}",
            self.topics[0],
            self.kinds[0],
            self.topics[1],
            self.kinds[1],
            self.topics[2],
            self.topics[3],
            self.frames_used.0,
            self.frames_used.1
        )
    }

    /// How many colour frames were paired into the dataset.
    pub fn frame_count(&self) -> usize {
        self.frames.len()
    }

    /// The image message at `r` on `topic`, deserialized (not yet decoded).
    fn image(&self, r: &ImageRef, topic: &str) -> Result<ImageMsg, DatasetError> {
        let f = &self.files[r.file];
        let bytes = f.message(r.at)?;
        let msg = if r.compressed {
            from_cdr::<CompressedImage>(&bytes).map(ImageMsg::Compressed)
        } else {
            from_cdr::<Image>(&bytes).map(ImageMsg::Raw)
        };
        msg.map_err(|e| {
            bag_error(
                f.path(),
                format!("{topic}: the message stamped {} ns: {e}", r.stamp),
            )
        })
    }
}

fn bag_name(bag: &Path) -> String {
    let name = crate::fsio::file_name(bag);
    name.trim_end_matches(".mcap").to_string()
}

/// One pass over a file's chunks: image stamps and locations, camera info, odometry, tf_static.
fn index_file(
    k: usize,
    f: &BagFile,
    topics: &[String; 4],
    index: &mut Index,
) -> Result<(), DatasetError> {
    let channels = f.channels()?;
    let id = |t: &str| channels.get(t).map(|c| c.0);
    let is = |t: &str, ty: &str| channels.get(t).is_some_and(|c| c.1 == ty);
    let (color, depth, info, odo) = (
        id(&topics[0]),
        id(&topics[1]),
        id(&topics[2]),
        id(&topics[3]),
    );
    let compressed = [
        is(&topics[0], COMPRESSED_IMAGE),
        is(&topics[1], COMPRESSED_IMAGE),
    ];
    let px4 = is(&topics[3], PX4_ODOMETRY);
    let tf_static = id("/tf_static");
    f.for_each(&mut |channel, at, log_time, data| {
        let ch = Some(channel);
        if ch == color || ch == depth {
            let slot = usize::from(ch != color);
            index_image(index, data, k, at, compressed[slot], slot == 0);
        } else if ch == info && index.info.is_none() {
            index.info = from_cdr::<CameraInfo>(data).ok();
        } else if ch == odo {
            let sample = if px4 {
                px4_sample(data, log_time)
            } else {
                from_cdr::<Odometry>(data).ok().and_then(|o| {
                    index
                        .odo_child
                        .get_or_insert_with(|| o.child_frame_id.clone());
                    odo_sample(&o)
                })
            };
            match sample {
                Some(s) => index.odo.push(s),
                None => *index.refused.entry("odometry not usable").or_default() += 1,
            }
        } else if ch == tf_static
            && let Ok(tf) = from_cdr::<TfMessage>(data)
        {
            index.tf.extend(tf.transforms);
        }
    })
}

/// A colour or depth message's stamp and location in the index (its header read, no pixels).
fn index_image(
    index: &mut Index,
    data: &[u8],
    file: usize,
    at: Locator,
    compressed: bool,
    color: bool,
) {
    let Ok(head) = from_cdr::<ImageHead>(data) else {
        *index.refused.entry("image not readable").or_default() += 1;
        return;
    };
    let Some(stamp) = stamp_ns(&head.header.stamp) else {
        *index.refused.entry("bad header stamp").or_default() += 1;
        return;
    };
    let r = ImageRef {
        file,
        at,
        stamp,
        compressed,
    };
    if color {
        index.color_frame.get_or_insert(head.header.frame_id);
        index.colors.push(r);
    } else {
        index.depths.push(r);
    }
}

/// A PX4 `VehicleOdometry` as a z-up sample (the frames code cfmpc flies with), stamped with
/// its log time: PX4's `timestamp_sample` counts from the autopilot's boot, not the camera's
/// clock, and the bag's receive time is the one both share.
fn px4_sample(data: &[u8], log_time: u64) -> Option<OdoSample> {
    use depthgen_deploy::px4::{frames, msgs};
    let o = msgs::from_cdr::<msgs::VehicleOdometry>(data).ok()?;
    let s = frames::state_from_odometry(&o).ok()?;
    Some(OdoSample {
        stamp: log_time,
        p: s.p,
        q: s.q,
        v: s.v,
        w: s.w,
    })
}

/// The camera of the colour frames, from CameraInfo; a distortion model with non-zero
/// coefficients is refused unless `ignore_distortion`.
fn camera_of(
    info: Option<&CameraInfo>,
    options: &RosbagOptions,
    bag: &Path,
) -> Result<PinholeCamera, DatasetError> {
    let info =
        info.ok_or_else(|| bag_error(bag, "no readable CameraInfo on the camera-info topic"))?;
    let distorted = info.d.iter().any(|c| *c != 0.0);
    if distorted && !options.ignore_distortion {
        return Err(bag_error(
            bag,
            format!(
                "CameraInfo: {} distortion {:?}: the frames are not rectified (record the rectified image, or pass --ignore-distortion)",
                info.distortion_model, info.d
            ),
        ));
    }
    let camera = PinholeCamera {
        width: info.width,
        height: info.height,
        fx: info.k[0],
        fy: info.k[4],
        cx: info.k[2],
        cy: info.k[5],
    };
    let pixels = u64::from(camera.width) * u64::from(camera.height);
    if !camera.has_valid_intrinsics() || pixels > crate::image::MAX_IMAGE_PIXELS {
        return Err(bag_error(
            bag,
            format!(
                "CameraInfo of frame {:?}: {}x{}, K {:?}: expected a positive size up to 2^25 pixels and finite fx, fy > 0",
                info.header.frame_id, camera.width, camera.height, info.k
            ),
        ));
    }
    Ok(camera)
}

/// Each colour frame with the depth frame nearest in stamp and the pose at its stamp; the
/// frames left out counted by reason.
fn pair(
    index: &Index,
    mount: ([f64; 3], [f64; 4]),
    o: &RosbagOptions,
    skipped: &mut BTreeMap<&'static str, u64>,
) -> Vec<Paired> {
    let tol = (o.pair_tolerance_s * 1e9) as u64;
    let mut out = Vec::new();
    for c in &index.colors {
        let i = index.depths.partition_point(|d| d.stamp < c.stamp);
        let near = [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| index.depths.get(j))
            .min_by_key(|d| d.stamp.abs_diff(c.stamp));
        let Some(d) = near.filter(|d| d.stamp.abs_diff(c.stamp) <= tol) else {
            *skipped
                .entry("no depth frame within the pair tolerance")
                .or_default() += 1;
            continue;
        };
        let Some(s) = pose_at(&index.odo, c.stamp, o.pose_gap_s) else {
            *skipped.entry("no odometry around the frame").or_default() += 1;
            continue;
        };
        out.push(Paired {
            color: *c,
            depth: *d,
            motion: FrameMotion {
                time_ns: 0,
                p: s.p,
                q: s.q,
                v: s.v,
                w: s.w,
                mount,
            },
        });
    }
    out
}

/// Consecutive frames in one scene; a gap longer than `gap_s` starts the next.
fn split_scenes(frames: &[Paired], gap_s: f64, name: &str) -> Vec<Scene> {
    let gap = (gap_s * 1e9) as u64;
    let mut scenes: Vec<Scene> = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let new = match scenes.last() {
            None => true,
            Some(s) => s
                .frames
                .last()
                .is_none_or(|&j| f.color.stamp - frames[j].color.stamp > gap),
        };
        if new {
            scenes.push(Scene {
                name: format!("{name}-{:03}", scenes.len()),
                split: Split::Train,
                frames: Vec::new(),
            });
        }
        if let Some(s) = scenes.last_mut() {
            s.frames.push(i);
        }
    }
    scenes
}

impl FrameSource for RosbagSource {
    fn format(&self) -> &'static str {
        "rosbag"
    }

    fn camera(&self) -> PinholeCamera {
        self.camera
    }

    fn croppable(&self) -> bool {
        false
    }

    fn scenes(&self) -> &[Scene] {
        &self.scenes
    }

    fn read(&self, frame: usize) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError> {
        let f = &self.frames[frame];
        let name = PathBuf::from(self.frame_name(frame));
        let size = (self.camera.width, self.camera.height);
        let color = self.image(&f.color, &self.topics[0])?;
        let rgb = decode::color_rgb(&color, size)
            .map_err(|e| bag_error(&name, format!("{}: {e}", self.topics[0])))?;
        let depth = self.image(&f.depth, &self.topics[1])?;
        let depth = decode::depth_m(&depth, self.options.depth_scale, size)
            .map_err(|e| bag_error(&name, format!("{}: {e}", self.topics[1])))?;
        Ok((
            RgbdFrame {
                width: size.0 as usize,
                height: size.1 as usize,
                rgb,
                depth,
                motion: Some(f.motion),
            },
            Vec::new(),
        ))
    }

    fn frame_name(&self, frame: usize) -> String {
        let f = &self.frames[frame];
        format!(
            "{}#{}@{}",
            self.names[f.color.file], self.topics[0], f.color.stamp
        )
    }

    fn shared_sources(&self) -> Vec<SourceFile> {
        self.sources.clone()
    }

    fn identity(&self) -> serde_json::Value {
        let o = &self.options;
        serde_json::json!({
            "topics": {"color": self.topics[0], "depth": self.topics[1], "camera_info": self.topics[2], "odometry": self.topics[3]},
            "depth_scale": o.depth_scale,
            "pair_tolerance_s": o.pair_tolerance_s,
            "pose_gap_s": o.pose_gap_s,
            "split_gap_s": o.split_gap_s,
            "ignore_distortion": o.ignore_distortion,
            "mount_frames": {"body": self.frames_used.0, "camera": self.frames_used.1},
            "sources": self.sources,
        })
    }
}

#[cfg(test)]
mod hostile_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rosbag::msgs::{Transform, Vector3};

    fn sample(stamp: u64, p: [f64; 3], yaw_deg: f64) -> OdoSample {
        let h = yaw_deg.to_radians() / 2.0;
        OdoSample {
            stamp,
            p,
            q: [h.cos(), 0.0, 0.0, h.sin()],
            v: p,
            w: [0.0; 3],
        }
    }

    #[test]
    fn poses_are_interpolated_between_the_samples_around_a_stamp() {
        let odo = [
            sample(0, [0.0; 3], 0.0),
            sample(100_000_000, [1.0, 2.0, 0.0], 90.0),
        ];
        let mid = pose_at(&odo, 50_000_000, 0.1).unwrap();
        assert_eq!(mid.p, [0.5, 1.0, 0.0]);
        let h = 45f64.to_radians() / 2.0;
        for (got, want) in mid.q.iter().zip([h.cos(), 0.0, 0.0, h.sin()]) {
            assert!((got - want).abs() < 1e-12, "{:?}", mid.q);
        }
        // The shorter arc: -q is the same attitude.
        let flipped = [
            odo[0],
            OdoSample {
                q: odo[1].q.map(|c| -c),
                ..odo[1]
            },
        ];
        let m2 = pose_at(&flipped, 50_000_000, 0.1).unwrap();
        assert!((m2.q[0].abs() - h.cos()).abs() < 1e-12 && (m2.q[3].abs() - h.sin()).abs() < 1e-12);
        // Outside the samples, or between samples further apart than the gap: no pose.
        assert!(pose_at(&odo, 100_000_001, 0.1).is_none());
        assert!(pose_at(&odo, 50_000_000, 0.05).is_none());
        assert_eq!(pose_at(&odo, 0, 0.1).unwrap().p, [0.0; 3]);
    }

    #[test]
    fn the_mount_composes_the_tf_static_chain_from_the_body() {
        let t = |parent: &str, child: &str, xyz: [f64; 3], q: [f64; 4]| TransformStamped {
            header: Header {
                stamp: Time { sec: 0, nanosec: 0 },
                frame_id: parent.into(),
            },
            child_frame_id: child.into(),
            transform: Transform {
                translation: Vector3 {
                    x: xyz[0],
                    y: xyz[1],
                    z: xyz[2],
                },
                rotation: Quaternion {
                    w: q[0],
                    x: q[1],
                    y: q[2],
                    z: q[3],
                },
            },
        };
        let s = 0.5f64.sqrt();
        // base_link -> camera_link 0.1 m ahead, yawed 90 deg; camera_link -> optical 0.02 m to
        // its left (its y), the optical rotation.
        let tf = [
            t(
                "base_link",
                "camera_link",
                [0.1, 0.0, 0.0],
                [s, 0.0, 0.0, s],
            ),
            t(
                "camera_link",
                "optical",
                [0.0, 0.02, 0.0],
                [0.5, -0.5, 0.5, -0.5],
            ),
        ];
        let (p, q) = mount_from_tf(&tf, "base_link", "optical", Path::new("bag")).unwrap();
        // camera_link's y is the body's -x after the 90 deg yaw.
        for (got, want) in p.iter().zip([0.08, 0.0, 0.0]) {
            assert!((got - want).abs() < 1e-12, "{p:?}");
        }
        let want = q_mul([s, 0.0, 0.0, s], [0.5, -0.5, 0.5, -0.5]);
        for (got, w) in q.iter().zip(want) {
            assert!((got - w).abs() < 1e-12);
        }
        let err = mount_from_tf(&tf, "base_link", "elsewhere", Path::new("bag")).unwrap_err();
        assert!(err.to_string().contains("no chain"), "{err}");
        let bad = [t(
            "base_link",
            "optical",
            [f64::NAN, 0.0, 0.0],
            [1.0, 0.0, 0.0, 0.0],
        )];
        let err = mount_from_tf(&bad, "base_link", "optical", Path::new("bag")).unwrap_err();
        assert!(err.to_string().contains("not finite"), "{err}");
    }
}
