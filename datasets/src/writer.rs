use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use depthgen_deploy::PinholeCamera;
use foxglove::Encode;
use foxglove::messages::points_annotation::Type as PointsType;
use foxglove::messages::{
    CameraCalibration, Color, CompressedImage, FrameTransform, FrameTransforms, ImageAnnotations,
    Point2, PointsAnnotation, Quaternion, RawImage, TextAnnotation, Timestamp, Vector3,
};
use mcap::records::{MessageHeader, Metadata};
use serde::{Deserialize, Serialize};

use crate::depth_codec;
use crate::fsio::temp_path;
use crate::messages::{frames, schemas, topics};
use crate::{DatasetError, DroneState, Imu, Labels, Motors};

/// Compression of MCAP chunks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ChunkCompression {
    Zstd,
    Lz4,
    None,
}

impl ChunkCompression {
    /// The compressor levels accepted (0 = the compressor's default); `None` where there is
    /// no compressor and the level is ignored. zstd's negative levels are its fast modes: no
    /// Huffman pass over literals, for data that barely compresses.
    pub fn levels(self) -> Option<std::ops::RangeInclusive<i32>> {
        match self {
            Self::Zstd => Some(-7..=19),
            Self::Lz4 => Some(0..=12),
            Self::None => None,
        }
    }
}

/// How the exact depth of a frame is stored.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DepthStorage {
    /// Exact f32 on `/camera/depth_exact`, coded losslessly ([`crate::depth_codec`]), and a
    /// 16UC1 millimetre preview on `/camera/depth` for Foxglove: about a third of `raw32`'s bytes.
    #[default]
    Coded,
    /// Exact f32 as plain 32FC1 on `/camera/depth` only (the format 1 layout).
    Raw32,
}

/// How sequences are laid out in MCAP.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WriterOptions {
    pub compression: ChunkCompression,
    /// Compressor level in [`ChunkCompression::levels`]; 0 = the compressor's default.
    pub compression_level: i32,
    /// Target uncompressed chunk size in bytes; small chunks make random access cheap. A chunk
    /// is compressed in memory before it is written, so each open writer holds up to this much.
    pub chunk_size: u64,
    /// Exact depth coded beside a preview, or plain 32FC1.
    #[serde(default)]
    pub depth: DepthStorage,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: ChunkCompression::Zstd,
            compression_level: 1,
            chunk_size: 4 << 20,
            depth: DepthStorage::Coded,
        }
    }
}

impl WriterOptions {
    /// Checks the level against the compression; the error says what is accepted.
    pub fn validate(&self) -> Result<(), String> {
        let Some(levels) = self.compression.levels() else {
            return Ok(());
        };
        if levels.contains(&self.compression_level) {
            Ok(())
        } else {
            Err(format!(
                "compression level {} is outside {}..={} for {:?}",
                self.compression_level,
                levels.start(),
                levels.end(),
                self.compression
            ))
        }
    }
}

/// A rigid transform `parent_from_child` as translation and (w, x, y, z) quaternion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transform {
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
}

/// Everything written at one camera frame.
#[derive(Debug, Clone, Copy)]
pub struct CameraFrame<'a> {
    pub time_ns: u64,
    /// PNG bytes of the RGB image.
    pub png: &'a [u8],
    /// Metric depth along the optical axis, row-major, +inf where nothing was hit.
    pub depth: &'a [f32],
    pub camera: &'a PinholeCamera,
    pub state: &'a DroneState,
    pub labels: &'a Labels,
    pub world_from_body: Transform,
    pub body_from_camera: Transform,
}

#[derive(Debug, Clone, Copy)]
struct Channels {
    image: u16,
    depth: u16,
    depth_exact: u16,
    calibration: u16,
    tf: u16,
    state: u16,
    imu: u16,
    motors: u16,
    labels: u16,
    collision_box: u16,
}

/// Writes one flight as MCAP under a temporary name; [`SequenceWriter::finish`] renames it into
/// place, and dropping an unfinished writer deletes the temporary file.
pub struct SequenceWriter {
    mcap: Option<mcap::Writer<McapSink>>,
    path: PathBuf,
    tmp_path: PathBuf,
    /// The dataset's standard channels (None for a bare writer: its caller adds its own).
    channels: Option<Channels>,
    depth_storage: DepthStorage,
    sequence: u32,
    buf: Vec<u8>,
    frames: u32,
}

impl std::fmt::Debug for SequenceWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SequenceWriter")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .finish_non_exhaustive()
    }
}

/// What the MCAP writer writes into: it never seeks (each chunk is compressed in memory, then
/// written once), so every byte reaches the file in order and is hashed on the way.
type McapSink = mcap::write::NoSeek<BufWriter<HashedFile>>;

/// A file that hashes (SHA-256) and counts the bytes written to it: a finished sequence's
/// manifest entry needs no second read of the file.
struct HashedFile {
    file: File,
    hasher: ring::digest::Context,
    bytes: u64,
}

impl Write for HashedFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.hasher.update(&buf[..n]);
        self.bytes += n as u64;
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

/// An MCAP writer's error on `path`: the OS error itself where there is one (a full disk reads
/// "No space left on device", not the mcap crate's "I/O error from writing, or reading a
/// compression stream").
fn mcap_err(path: &Path, e: mcap::McapError) -> DatasetError {
    match e {
        mcap::McapError::Io(io) => DatasetError::io(path, io),
        e => DatasetError::invalid(path, format!("writing MCAP: {e}")),
    }
}

impl SequenceWriter {
    /// Starts `path` (written as `path.tmp` until finished) with the dataset's channels.
    pub fn create(path: &Path, options: &WriterOptions) -> Result<Self, DatasetError> {
        Self::open(path, options, true)
    }

    /// Starts `path` with no channel: the caller adds those it writes (a flight's MCAP, where
    /// Foxglove should list only topics that carry messages).
    pub fn create_bare(path: &Path, options: &WriterOptions) -> Result<Self, DatasetError> {
        Self::open(path, options, false)
    }

    fn open(path: &Path, options: &WriterOptions, standard: bool) -> Result<Self, DatasetError> {
        let tmp_path = temp_path(path);
        options
            .validate()
            .map_err(|what| DatasetError::invalid(path, what))?;
        let file =
            crate::fsio::create_temp(&tmp_path).map_err(|e| DatasetError::io(&tmp_path, e))?;
        let file = HashedFile {
            file,
            hasher: ring::digest::Context::new(&ring::digest::SHA256),
            bytes: 0,
        };
        let compression = match options.compression {
            ChunkCompression::Zstd => Some(mcap::Compression::Zstd),
            ChunkCompression::Lz4 => Some(mcap::Compression::Lz4),
            ChunkCompression::None => None,
        };
        let mut mcap = mcap::WriteOptions::new()
            .compression(compression)
            // mcap takes a u32 and hands zstd `level as i32`: a negative level passes through
            // by its bit pattern (test `negative_zstd_levels_reach_zstd`). Validated above.
            .compression_level(options.compression_level as u32)
            // Single-threaded compression: zstd's multi-threaded output depends on the worker
            // count, which would make the bytes depend on the machine.
            .compression_threads(0)
            .chunk_size(Some(options.chunk_size))
            .profile("")
            .disable_seeking(true)
            .create(mcap::write::NoSeek::new(BufWriter::with_capacity(
                1 << 20,
                file,
            )))
            .map_err(|e| mcap_err(&tmp_path, e))?;
        let channels = standard
            .then(|| add_channels(&mut mcap))
            .transpose()
            .map_err(|e| mcap_err(&tmp_path, e))?;
        Ok(Self {
            mcap: Some(mcap),
            path: path.to_path_buf(),
            tmp_path,
            channels,
            depth_storage: options.depth,
            sequence: 0,
            buf: Vec::with_capacity(4 << 20),
            frames: 0,
        })
    }

    /// Number of camera frames written so far.
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// The standard channels; an error on a bare writer.
    fn standard(&self) -> Result<Channels, DatasetError> {
        self.channels.ok_or_else(|| {
            DatasetError::invalid(&self.tmp_path, "a bare writer has no dataset channels")
        })
    }

    /// Writes image, depth, calibration, transforms and state at one camera frame.
    pub fn write_camera_frame(&mut self, frame: &CameraFrame<'_>) -> Result<(), DatasetError> {
        let channels = self.standard()?;
        let stamp = Some(timestamp(frame.time_ns));
        let cam = frame.camera;
        self.write_image(frame.time_ns, frame.png)?;

        let expected = cam.width as usize * cam.height as usize;
        if frame.depth.len() != expected {
            return Err(DatasetError::invalid(
                &self.tmp_path,
                format!(
                    "depth has {} pixels, expected {expected}",
                    frame.depth.len()
                ),
            ));
        }
        let (w, h) = (cam.width as usize, cam.height as usize);
        let depth = frame.depth;
        let raw_image = |encoding: &str, bytes_per_pixel: u32| RawImage {
            timestamp: stamp,
            frame_id: frames::CAMERA.into(),
            width: cam.width,
            height: cam.height,
            encoding: encoding.into(),
            step: cam.width * bytes_per_pixel,
            data: Default::default(),
        };
        match self.depth_storage {
            DepthStorage::Coded => {
                self.write_proto_with_payload(
                    channels.depth_exact,
                    frame.time_ns,
                    &raw_image(depth_codec::ENCODING, 4),
                    RAW_IMAGE_DATA_TAG,
                    4 * expected,
                    |out| depth_codec::encode_into(depth, w, h, out),
                )?;
                self.write_proto_with_payload(
                    channels.depth,
                    frame.time_ns,
                    &raw_image("16UC1", 2),
                    RAW_IMAGE_DATA_TAG,
                    2 * expected,
                    |out| depth_codec::millimetres_into(depth, out),
                )?;
            }
            DepthStorage::Raw32 => {
                self.write_proto_with_payload(
                    channels.depth,
                    frame.time_ns,
                    &raw_image("32FC1", 4),
                    RAW_IMAGE_DATA_TAG,
                    4 * expected,
                    |out| {
                        let (bytes, _) = out.as_chunks_mut::<4>();
                        for (b, d) in bytes.iter_mut().zip(depth) {
                            *b = d.to_le_bytes();
                        }
                    },
                )?;
            }
        }

        let calibration = camera_calibration(stamp, cam);
        self.write_proto(channels.calibration, frame.time_ns, &calibration)?;

        let tf = FrameTransforms {
            transforms: vec![
                frame_transform(stamp, frames::WORLD, frames::BODY, frame.world_from_body),
                frame_transform(stamp, frames::BODY, frames::CAMERA, frame.body_from_camera),
            ],
        };
        self.write_proto(channels.tf, frame.time_ns, &tf)?;
        self.write_json(channels.state, frame.time_ns, frame.state)?;
        self.write_json(channels.labels, frame.time_ns, frame.labels)?;
        let annotations = collision_annotations(stamp, cam, frame.labels);
        self.write_proto(channels.collision_box, frame.time_ns, &annotations)?;
        self.frames += 1;
        Ok(())
    }

    /// Writes one IMU sample.
    pub fn write_imu(&mut self, time_ns: u64, imu: &Imu) -> Result<(), DatasetError> {
        let imu_channel = self.standard()?.imu;
        self.write_json(imu_channel, time_ns, imu)
    }

    /// Writes one motor sample.
    pub fn write_motors(&mut self, time_ns: u64, motors: &Motors) -> Result<(), DatasetError> {
        let motors_channel = self.standard()?.motors;
        self.write_json(motors_channel, time_ns, motors)
    }

    /// The channel of one of the standard topics (for copying messages through unchanged).
    pub fn channel_for_topic(&self, topic: &str) -> Option<u16> {
        let c = self.channels.as_ref()?;
        Some(match topic {
            topics::IMAGE => c.image,
            topics::DEPTH => c.depth,
            topics::DEPTH_EXACT => c.depth_exact,
            topics::CALIBRATION => c.calibration,
            topics::TF => c.tf,
            topics::STATE => c.state,
            topics::IMU => c.imu,
            topics::MOTORS => c.motors,
            topics::LABELS => c.labels,
            topics::COLLISION_BOX => c.collision_box,
            _ => return None,
        })
    }

    /// Writes an already-encoded message onto `channel`.
    pub fn write_raw(
        &mut self,
        channel: u16,
        time_ns: u64,
        data: &[u8],
    ) -> Result<(), DatasetError> {
        self.buf.clear();
        self.buf.extend_from_slice(data);
        self.write_buf(channel, time_ns)
    }

    /// Writes a PNG-encoded RGB image onto `/camera/image` (used when re-encoding a frame).
    pub fn write_image(&mut self, time_ns: u64, png: &[u8]) -> Result<(), DatasetError> {
        let channel = self.standard()?.image;
        self.write_compressed_image(channel, time_ns, png, "png")
    }

    /// Writes an encoded image (`format` "png" or "jpeg") as a Foxglove `CompressedImage` of
    /// the camera frame onto `channel`.
    pub fn write_compressed_image(
        &mut self,
        channel: u16,
        time_ns: u64,
        data: &[u8],
        format: &str,
    ) -> Result<(), DatasetError> {
        let image = CompressedImage {
            timestamp: Some(timestamp(time_ns)),
            frame_id: frames::CAMERA.into(),
            data: Default::default(),
            format: format.into(),
        };
        self.write_proto_with_payload(
            channel,
            time_ns,
            &image,
            COMPRESSED_IMAGE_DATA_TAG,
            data.len(),
            |out| out.copy_from_slice(data),
        )
    }

    /// Adds a channel with a JSON schema (for topics defined by later stages, e.g. labels).
    pub fn add_json_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        json_schema: &str,
    ) -> Result<u16, DatasetError> {
        let mcap = self.mcap.as_mut().expect("writer is open until finish");
        add_json(mcap, topic, schema_name, json_schema).map_err(|e| mcap_err(&self.tmp_path, e))
    }

    /// Adds a channel for a Foxglove well-known (protobuf) schema.
    pub fn add_proto_channel<T: Encode>(&mut self, topic: &str) -> Result<u16, DatasetError> {
        let mcap = self.mcap.as_mut().expect("writer is open until finish");
        add_proto::<T>(mcap, topic).map_err(|e| mcap_err(&self.tmp_path, e))
    }

    /// Serialises `message` as JSON onto `channel`.
    pub fn write_json<T: Serialize>(
        &mut self,
        channel: u16,
        time_ns: u64,
        message: &T,
    ) -> Result<(), DatasetError> {
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, message).map_err(|source| DatasetError::Json {
            path: self.tmp_path.clone(),
            source,
        })?;
        self.write_buf(channel, time_ns)
    }

    /// Serialises `message` as protobuf onto `channel`.
    pub fn write_proto<T: Encode>(
        &mut self,
        channel: u16,
        time_ns: u64,
        message: &T,
    ) -> Result<(), DatasetError> {
        self.buf.clear();
        message
            .encode(&mut self.buf)
            .map_err(|e| DatasetError::invalid(&self.tmp_path, format!("protobuf: {e}")))?;
        self.write_buf(channel, time_ns)
    }

    /// Serialises `header` (its bytes field left empty, so not encoded) onto `channel` with the
    /// bytes field `data_tag` appended: `len` bytes that `fill` writes in place, so a large
    /// payload goes into the message once instead of being copied in. Protobuf decoders accept
    /// fields in any order.
    fn write_proto_with_payload<T: Encode>(
        &mut self,
        channel: u16,
        time_ns: u64,
        header: &T,
        data_tag: u32,
        len: usize,
        fill: impl FnOnce(&mut [u8]),
    ) -> Result<(), DatasetError> {
        encode_with_payload(&mut self.buf, header, data_tag, len, fill)
            .map_err(|e| DatasetError::invalid(&self.tmp_path, format!("protobuf: {e}")))?;
        self.write_buf(channel, time_ns)
    }

    fn write_buf(&mut self, channel_id: u16, time_ns: u64) -> Result<(), DatasetError> {
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.sequence += 1;
        let mcap = self.mcap.as_mut().expect("writer is open until finish");
        mcap.write_to_known_channel(&header, &self.buf)
            .map_err(|e| mcap_err(&self.tmp_path, e))
    }

    /// Writes the metadata record `name`, completes the file, syncs it and renames it into place.
    pub fn finish(
        self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<PathBuf, DatasetError> {
        self.finish_unsynced(name, metadata)?.commit()
    }

    /// Writes `metadata` and the summary like [`SequenceWriter::finish`] but leaves the file
    /// under its temporary name, not yet synced: [`UnsyncedFile::commit`] (or a
    /// [`BackgroundCommits`] thread) syncs and renames it, so the writer's thread does not wait
    /// on the disk.
    pub fn finish_unsynced(
        mut self,
        name: &str,
        metadata: BTreeMap<String, String>,
    ) -> Result<UnsyncedFile, DatasetError> {
        let tmp = self.tmp_path.clone();
        // Until the writer is taken out below, an error drops `self`, which deletes the file.
        let mcap = self.mcap.as_mut().expect("finish is called once");
        mcap.write_metadata(&Metadata {
            name: name.into(),
            metadata,
        })
        .map_err(|e| mcap_err(&tmp, e))?;
        mcap.finish().map_err(|e| mcap_err(&tmp, e))?;
        let mcap = self.mcap.take().expect("present above");
        match mcap.into_inner().into_inner().into_inner() {
            Ok(HashedFile {
                file,
                hasher,
                bytes,
            }) => Ok(UnsyncedFile {
                file,
                sha256: crate::fsio::hex(hasher.finish().as_ref()),
                bytes,
                tmp_path: tmp,
                path: self.path.clone(),
                committed: false,
            }),
            Err(e) => {
                let _ = std::fs::remove_file(&tmp);
                Err(DatasetError::io(&tmp, e.into_error()))
            }
        }
    }
}

/// A finished sequence still under its temporary name: [`UnsyncedFile::commit`] syncs it to
/// disk and renames it into place; dropping it uncommitted deletes the temporary file.
#[derive(Debug)]
pub struct UnsyncedFile {
    file: File,
    /// SHA-256 of the bytes written, lowercase hex.
    sha256: String,
    bytes: u64,
    tmp_path: PathBuf,
    path: PathBuf,
    committed: bool,
}

impl UnsyncedFile {
    /// Where the finished bytes are until the commit.
    pub fn tmp_path(&self) -> &Path {
        &self.tmp_path
    }

    /// Where the file goes.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// SHA-256 of the file's bytes, lowercase hex, hashed as they were written.
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// The file's size in bytes.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Syncs the file and renames it into place (a reader sees no file or the whole one).
    pub fn commit(mut self) -> Result<PathBuf, DatasetError> {
        self.file
            .sync_all()
            .map_err(|e| DatasetError::io(&self.tmp_path, e))?;
        std::fs::rename(&self.tmp_path, &self.path).map_err(|e| DatasetError::io(&self.path, e))?;
        self.committed = true;
        Ok(self.path.clone())
    }
}

impl Drop for UnsyncedFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp_path);
        }
    }
}

/// A thread that commits [`UnsyncedFile`]s as they come, so the threads writing them go on
/// computing while the disk catches up. [`BackgroundCommits::finish`] waits for the last one and
/// returns the first error; files after an error are dropped (their temporaries deleted).
#[derive(Debug)]
pub struct BackgroundCommits {
    sender: Option<std::sync::mpsc::SyncSender<UnsyncedFile>>,
    thread: Option<std::thread::JoinHandle<Result<(), DatasetError>>>,
}

impl BackgroundCommits {
    /// Files queued at most: past this the writers wait for the disk (each one holds a file
    /// descriptor, and a disk far slower than the writers would otherwise run out of them).
    const QUEUE: usize = 32;

    /// Starts the committing thread.
    pub fn start() -> Self {
        let (sender, receiver) = std::sync::mpsc::sync_channel::<UnsyncedFile>(Self::QUEUE);
        let thread = std::thread::spawn(move || {
            let mut first_error = None;
            for file in receiver {
                if first_error.is_none()
                    && let Err(e) = file.commit()
                {
                    first_error = Some(e);
                }
            }
            first_error.map_or(Ok(()), Err)
        });
        Self {
            sender: Some(sender),
            thread: Some(thread),
        }
    }

    /// Queues `file` for its sync and rename (waits while the queue is full).
    pub fn push(&self, file: UnsyncedFile) {
        if let Some(sender) = &self.sender {
            // The receiver lives until `finish`: a send cannot fail before it.
            let _ = sender.send(file);
        }
    }

    /// Waits until every queued file is committed; the first error, if any.
    pub fn finish(mut self) -> Result<(), DatasetError> {
        self.wait()
    }

    fn wait(&mut self) -> Result<(), DatasetError> {
        self.sender = None;
        match self.thread.take().map(std::thread::JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(DatasetError::invalid(
                PathBuf::from("."),
                "the thread committing finished sequences panicked",
            )),
            None => Ok(()),
        }
    }
}

impl Drop for BackgroundCommits {
    fn drop(&mut self) {
        // An import that failed still leaves only whole, renamed files behind.
        let _ = self.wait();
    }
}

impl Drop for SequenceWriter {
    fn drop(&mut self) {
        if let Some(mcap) = self.mcap.take() {
            drop(mcap);
            let _ = std::fs::remove_file(&self.tmp_path);
        }
    }
}

/// Field number of `data` in Foxglove's `CompressedImage`.
const COMPRESSED_IMAGE_DATA_TAG: u32 = 2;
/// Field number of `data` in Foxglove's `RawImage`.
const RAW_IMAGE_DATA_TAG: u32 = 6;

/// `header` as protobuf into `buf` (replaced), then the bytes field `data_tag` holding the `len`
/// bytes `fill` writes in place ([`SequenceWriter::write_proto_with_payload`]).
fn encode_with_payload<T: Encode>(
    buf: &mut Vec<u8>,
    header: &T,
    data_tag: u32,
    len: usize,
    fill: impl FnOnce(&mut [u8]),
) -> Result<(), T::Error> {
    buf.clear();
    header.encode(buf)?;
    // Key: field number and wire type 2 (length-delimited), then the length, as varints.
    put_varint(buf, u64::from(data_tag) << 3 | 2);
    put_varint(buf, len as u64);
    let start = buf.len();
    buf.resize(start + len, 0);
    fill(&mut buf[start..]);
    Ok(())
}

/// Appends `value` as a protobuf varint (7 bits a byte, least significant first).
fn put_varint(buf: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        buf.push((value as u8 & 0x7f) | 0x80);
        value >>= 7;
    }
    buf.push(value as u8);
}

/// A pinhole camera's Foxglove calibration (no distortion) in the camera's optical frame.
pub fn camera_calibration(stamp: Option<Timestamp>, cam: &PinholeCamera) -> CameraCalibration {
    CameraCalibration {
        timestamp: stamp,
        frame_id: frames::CAMERA.into(),
        width: cam.width,
        height: cam.height,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: cam.k().to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            cam.fx, 0.0, cam.cx, 0.0, 0.0, cam.fy, cam.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

/// A simulation time stamp as Foxglove's.
pub fn timestamp(time_ns: u64) -> Timestamp {
    let sec = u32::try_from(time_ns / 1_000_000_000).unwrap_or(u32::MAX);
    Timestamp::new(sec, (time_ns % 1_000_000_000) as u32)
}

/// `parent_from_child` as a Foxglove frame transform.
pub fn frame_transform(
    stamp: Option<Timestamp>,
    parent: &str,
    child: &str,
    t: Transform,
) -> FrameTransform {
    let [x, y, z] = t.translation;
    let [qw, qx, qy, qz] = t.rotation;
    FrameTransform {
        timestamp: stamp,
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(Vector3 { x, y, z }),
        rotation: Some(Quaternion {
            x: qx,
            y: qy,
            z: qz,
            w: qw,
        }),
    }
}

fn add_proto<T: Encode>(
    mcap: &mut mcap::Writer<McapSink>,
    topic: &str,
) -> Result<u16, mcap::McapError> {
    let schema = T::get_schema().expect("Foxglove well-known types carry a schema");
    let schema_id = mcap.add_schema(&schema.name, &schema.encoding, &schema.data)?;
    mcap.add_channel(schema_id, topic, "protobuf", &BTreeMap::new())
}

fn add_json(
    mcap: &mut mcap::Writer<McapSink>,
    topic: &str,
    schema_name: &str,
    json_schema: &str,
) -> Result<u16, mcap::McapError> {
    let schema_id = mcap.add_schema(schema_name, "jsonschema", json_schema.as_bytes())?;
    mcap.add_channel(schema_id, topic, "json", &BTreeMap::new())
}

fn add_channels(mcap: &mut mcap::Writer<McapSink>) -> Result<Channels, mcap::McapError> {
    Ok(Channels {
        image: add_proto::<CompressedImage>(mcap, topics::IMAGE)?,
        depth: add_proto::<RawImage>(mcap, topics::DEPTH)?,
        depth_exact: add_proto::<RawImage>(mcap, topics::DEPTH_EXACT)?,
        calibration: add_proto::<CameraCalibration>(mcap, topics::CALIBRATION)?,
        tf: add_proto::<FrameTransforms>(mcap, topics::TF)?,
        state: add_json(
            mcap,
            topics::STATE,
            "depthgen.DroneState",
            schemas::DRONE_STATE,
        )?,
        imu: add_json(mcap, topics::IMU, "depthgen.Imu", schemas::IMU)?,
        motors: add_json(mcap, topics::MOTORS, "depthgen.Motors", schemas::MOTORS)?,
        labels: add_json(mcap, topics::LABELS, "depthgen.Labels", schemas::LABELS)?,
        collision_box: add_proto::<ImageAnnotations>(mcap, topics::COLLISION_BOX)?,
    })
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn point(x: f64, y: f64) -> Point2 {
    Point2 { x, y }
}

/// What Foxglove's image panel draws over `/camera/image`: the corridor box at depth d (red when
/// c > 0.5, yellow when > 0.1, green otherwise), the 4 x 7 grid lines with each cell's depth, and
/// d / TTC / c in the corner.
fn collision_annotations(
    stamp: Option<Timestamp>,
    cam: &PinholeCamera,
    labels: &Labels,
) -> ImageAnnotations {
    let (w, h) = (f64::from(cam.width), f64::from(cam.height));
    let [u0, v0, u1, v1] = labels.box_px;
    let box_color = if labels.c > 0.5 {
        color(1.0, 0.1, 0.1, 1.0)
    } else if labels.c > 0.1 {
        color(1.0, 0.85, 0.1, 1.0)
    } else {
        color(0.1, 1.0, 0.3, 1.0)
    };
    let corridor = PointsAnnotation {
        timestamp: stamp,
        r#type: PointsType::LineLoop as i32,
        points: vec![point(u0, v0), point(u1, v0), point(u1, v1), point(u0, v1)],
        outline_color: Some(box_color),
        thickness: 2.0,
        ..Default::default()
    };
    let (rows, cols) = (labels.grid_rows as usize, labels.grid_cols as usize);
    let mut lines = Vec::new();
    for r in 1..rows {
        let y = (r * cam.height as usize / rows) as f64;
        lines.extend([point(0.0, y), point(w, y)]);
    }
    for c in 1..cols {
        let x = (c * cam.width as usize / cols) as f64;
        lines.extend([point(x, 0.0), point(x, h)]);
    }
    let grid = PointsAnnotation {
        timestamp: stamp,
        r#type: PointsType::LineList as i32,
        points: lines,
        outline_color: Some(color(1.0, 1.0, 1.0, 0.5)),
        thickness: 1.0,
        ..Default::default()
    };
    let font = (h / 30.0).max(8.0);
    let mut texts: Vec<TextAnnotation> = labels
        .grid_m
        .iter()
        .enumerate()
        .map(|(i, g)| {
            let (r, c) = (i / cols.max(1), i % cols.max(1));
            TextAnnotation {
                timestamp: stamp,
                position: Some(point(
                    (c * cam.width as usize / cols) as f64 + 4.0,
                    ((r + 1) * cam.height as usize / rows) as f64 - 4.0,
                )),
                text: format!("{g:.2}"),
                font_size: font,
                text_color: Some(color(1.0, 1.0, 1.0, 1.0)),
                background_color: Some(color(0.0, 0.0, 0.0, 0.5)),
                ..Default::default()
            }
        })
        .collect();
    let ttc = labels
        .ttc_s
        .map_or_else(|| "inf".to_string(), |t| format!("{t:.2} s"));
    texts.push(TextAnnotation {
        timestamp: stamp,
        position: Some(point(4.0, font + 4.0)),
        text: format!("d {:.2} m  TTC {ttc}  c {:.2}", labels.d_m, labels.c),
        font_size: font,
        text_color: Some(box_color),
        background_color: Some(color(0.0, 0.0, 0.0, 0.6)),
        ..Default::default()
    });
    ImageAnnotations {
        timestamp: stamp,
        points: vec![corridor, grid],
        texts,
        ..Default::default()
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_full_disk_is_named_with_the_file() {
        let full = std::io::Error::from_raw_os_error(28);
        let e = super::mcap_err(Path::new("out/seq-00003.mcap"), mcap::McapError::Io(full));
        let msg = e.to_string();
        assert!(msg.starts_with("out/seq-00003.mcap: "), "{msg}");
        assert!(
            msg.to_lowercase().contains("no space left on device"),
            "{msg}"
        );
        assert!(!msg.contains("compression stream"), "{msg}");
    }

    use super::*;
    use prost::Message;

    #[test]
    fn a_payload_appended_after_the_header_decodes_as_the_whole_message() {
        let stamp = Some(timestamp(1_234_567_890_123));
        let data: Vec<u8> = (0..=255u8).cycle().take(70_001).collect();
        let whole = RawImage {
            timestamp: stamp,
            frame_id: frames::CAMERA.into(),
            width: 7,
            height: 3,
            encoding: "16UC1".into(),
            step: 14,
            data: data.clone().into(),
        };
        let header = RawImage {
            data: Default::default(),
            ..whole.clone()
        };
        let mut buf = Vec::new();
        encode_with_payload(&mut buf, &header, RAW_IMAGE_DATA_TAG, data.len(), |out| {
            out.copy_from_slice(&data);
        })
        .unwrap();
        assert_eq!(RawImage::decode(buf.as_slice()).unwrap(), whole);

        let png = CompressedImage {
            timestamp: stamp,
            frame_id: frames::CAMERA.into(),
            data: data[..300].to_vec().into(),
            format: "png".into(),
        };
        let header = CompressedImage {
            data: Default::default(),
            ..png.clone()
        };
        encode_with_payload(&mut buf, &header, COMPRESSED_IMAGE_DATA_TAG, 300, |out| {
            out.copy_from_slice(&data[..300]);
        })
        .unwrap();
        assert_eq!(CompressedImage::decode(buf.as_slice()).unwrap(), png);
        // The same bytes as prost's, but for the field order.
        assert_eq!(buf.len(), Message::encoded_len(&png));
    }

    #[test]
    fn varints_are_little_endian_base_128() {
        for (value, bytes) in [
            (0u64, vec![0u8]),
            (1, vec![1]),
            (127, vec![0x7f]),
            (128, vec![0x80, 0x01]),
            (300, vec![0xac, 0x02]),
            (u64::MAX, [vec![0xff; 9], vec![0x01]].concat()),
        ] {
            let mut buf = Vec::new();
            put_varint(&mut buf, value);
            assert_eq!(buf, bytes, "{value}");
        }
    }
}
