//! Importers of real RGB-D data into the dataset format: the NYU Depth V2 labeled set
//! (MATLAB v7.3 `.mat` with the official `splits.mat`), BTS-style and fast-depth folders, and a
//! generic folder of RGB images with 16-bit depth PNGs. Every importer yields scenes of frames
//! (RGB + metric depth, +inf where the sensor saw nothing); [`import`] turns each scene into one
//! sequence with the same topics and labels as a simulated flight.
//!
//! Real frames do not move, so the labels use a virtual forward speed and pitch (the settings):
//! TTC = d / speed and c by thesis eq. 4.4 tell how threatening the scene would be to a drone
//! flying into it at that speed.

/// BTS, fast-depth and generic RGB-D folders.
/// Direct chunk reads of HDF5 datasets, inflated outside HDF5's lock.
mod chunks;
pub mod folders;
/// The NYU Depth V2 labeled set (`nyu_depth_v2_labeled.mat`, HDF5) and `splits.mat` (MATLAB v5).
pub mod nyu;
/// Recorded flights: rosbag2 bags (MCAP storage) from a RealSense or ZED and odometry.
pub mod resample;
pub mod rosbag;
/// Writers of small files in every import format (tests, benchmark, samples).
pub mod testdata;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use depthgen_deploy::collision::depth_bins;
use depthgen_deploy::{CollisionModel, PinholeCamera};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::fsio::{FolderLock, hex};
use crate::image::{PngLevel, encode_png_rgb};
use crate::manifest::{
    SEQUENCE_METADATA, SequenceEntry, SequenceRecord, SequenceStats, Shard, json_differences,
};
use crate::messages::measured_cells;
use crate::writer::{BackgroundCommits, CameraFrame, Transform};
use crate::{DatasetError, DroneState, Labels, Manifest, SequenceWriter, Split, WriterOptions};

/// NYU Depth V2's RGB camera (the toolbox's `camera_params.m`) at 640 x 480, as every NYU tool
/// quotes it.
pub const NYU_CAMERA: PinholeCamera = PinholeCamera {
    width: 640,
    height: 480,
    fx: 518.857_901,
    fy: 519.469_611,
    cx: 325.582_449,
    cy: 253.736_166,
};

/// Imported frames are independent stills, stamped this far apart (1 s: Foxglove plays a
/// scene one frame a second).
pub const FRAME_PERIOD_NS: u64 = 1_000_000_000;

/// A crop of NYU's 640 x 480 frames, applied to RGB and depth alike (the intrinsics' principal
/// point moves with it).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Crop {
    /// The full frame.
    None,
    /// Eigen et al.'s evaluation crop: rows 45..471, columns 41..601 (560 x 426).
    Eigen,
    /// Inside the labeled set's white border: rows 7..474, columns 7..632 (625 x 467).
    Border,
}

impl Crop {
    /// Rows and columns kept, half-open, of a 640 x 480 frame; None for the full frame.
    pub fn window(self) -> Option<((usize, usize), (usize, usize))> {
        match self {
            Self::None => None,
            Self::Eigen => Some(((45, 471), (41, 601))),
            Self::Border => Some(((7, 474), (7, 632))),
        }
    }

    /// The camera after the crop.
    pub fn camera(self, camera: &PinholeCamera) -> PinholeCamera {
        match self.window() {
            None => *camera,
            Some(((r0, r1), (c0, c1))) => PinholeCamera {
                width: (c1 - c0) as u32,
                height: (r1 - r0) as u32,
                cx: camera.cx - c0 as f64,
                cy: camera.cy - r0 as f64,
                ..*camera
            },
        }
    }
}

/// How frames become sequences: the labels' virtual motion, the split carving, the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportSettings {
    /// Virtual speed along the optical axis for TTC and c, m/s (static data has no motion).
    pub forward_speed_mps: f64,
    /// Virtual camera pitch, degrees, positive nose up (moves the corridor in the image).
    pub pitch_deg: f64,
    /// Corridor and collision-probability parameters of the labels.
    pub collision_model: CollisionModel,
    /// Share of the training scenes moved into val (chosen by scene, seeded).
    pub val_fraction: f64,
    /// Seed of the val carving.
    pub seed: u64,
    /// The crop (NYU formats only).
    pub crop: Crop,
    /// PNG setting of `/camera/image`.
    pub png: PngLevel,
    /// MCAP layout.
    pub writer: WriterOptions,
    /// Resample every frame (after the crop) to this camera: the same optical centre and axes,
    /// another size and focal length (a generated dataset's, so the two train together).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub resample_to: Option<PinholeCamera>,
}

impl Default for ImportSettings {
    fn default() -> Self {
        Self {
            forward_speed_mps: 1.0,
            pitch_deg: 0.0,
            collision_model: CollisionModel::default(),
            val_fraction: 0.1,
            seed: 0,
            crop: Crop::None,
            resample_to: None,
            png: PngLevel::Fast,
            // Sensor depth is noisy per pixel: the gradient coding makes it larger, not smaller
            // (1.44 vs 1.15 MB a 640 x 480 frame in `import bench`), so imports keep plain 32FC1.
            // zstd's fast level -1 skips the Huffman pass over literals, which noisy sensor
            // depth barely pays for: `import bench` gave 1.18 vs 1.15 MB a frame at level 1.
            writer: WriterOptions {
                depth: crate::DepthStorage::Raw32,
                compression_level: -1,
                ..WriterOptions::default()
            },
        }
    }
}

impl ImportSettings {
    /// Checks every setting, naming the one out of range.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.forward_speed_mps.is_finite() && self.forward_speed_mps >= 0.0) {
            return Err(format!(
                "forward speed {} m/s: expected a finite speed >= 0",
                self.forward_speed_mps
            ));
        }
        if !(self.pitch_deg.is_finite() && self.pitch_deg.abs() < 80.0) {
            return Err(format!(
                "pitch {} deg: expected a finite angle within (-80, 80)",
                self.pitch_deg
            ));
        }
        if !(self.val_fraction.is_finite() && (0.0..1.0).contains(&self.val_fraction)) {
            return Err(format!(
                "val fraction {}: expected a share in [0, 1)",
                self.val_fraction
            ));
        }
        self.writer.validate()?;
        self.collision_model
            .validate()
            .map_err(|e| format!("collision model: {e}"))
    }
}

/// A source file of the import, recorded with its checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceFile {
    /// Path relative to the import's input (a record only: never opened from a manifest).
    pub name: String,
    pub sha256: String,
    pub bytes: u64,
}

/// Where an imported sequence came from (the `import` field of its record).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImportRecord {
    /// `nyu-labeled`, `bts`, `fast-depth`, `rgbd` or `rosbag`.
    pub format: String,
    /// The scene (NYU scene name, or the folder relative to the input).
    pub scene: String,
    /// The official split (val: carved from train by scene).
    pub split: Split,
    /// Each frame's source, in frame order (labeled set: `FILE#INDEX`, 1-based; folders: the
    /// RGB file relative to the input).
    pub frames: Vec<String>,
    /// The files the frames were read from, with their SHA-256.
    pub sources: Vec<SourceFile>,
    /// The share of pixels without depth (NaN, <= 0 or no return) per frame, in frame order
    /// (absent in sets imported before it was recorded).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub missing_depth: Vec<f32>,
}

impl ImportRecord {
    /// The mean share of pixels without depth over the scene's frames (0 when unrecorded).
    pub fn missing_depth_mean(&self) -> f64 {
        if self.missing_depth.is_empty() {
            return 0.0;
        }
        let sum: f64 = self.missing_depth.iter().map(|&s| f64::from(s)).sum();
        sum / self.missing_depth.len() as f64
    }
}

/// The share of `depth`'s pixels without depth (+inf after [`sensor_depth`]); a frame with no
/// pixel of depth is refused naming it, since it holds no label at all (a variable of the
/// wrong units or sign reads this way: `rawDepths` of negatives, NaN everywhere).
fn missing_depth_share(depth: &[f32], frame: &str) -> Result<f32, DatasetError> {
    let missing = depth.iter().filter(|d| !d.is_finite()).count();
    if missing == depth.len() {
        return Err(DatasetError::invalid(
            PathBuf::from(frame),
            format!(
                "none of its {} pixels has depth (all NaN, <= 0 or no return): expected metric \
                 depth, > 0 m where the sensor saw something",
                depth.len()
            ),
        ));
    }
    Ok(missing as f32 / depth.len() as f32)
}

/// One frame as read from its source: interleaved 8-bit RGB and metric depth (+inf = missing),
/// both `width x height`, row-major; with `motion` for a moving camera (a recorded flight),
/// else a still frame labelled with the settings' virtual motion.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbdFrame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
    pub depth: Vec<f32>,
    pub motion: Option<FrameMotion>,
}

/// Where a moving camera was at a frame: the time from its recording's start, the body's pose
/// and velocity (z-up world, FLU body) and the camera mount.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameMotion {
    pub time_ns: u64,
    pub p: [f64; 3],
    /// world_from_body, (w, x, y, z).
    pub q: [f64; 4],
    /// Velocity in the world frame, m/s.
    pub v: [f64; 3],
    /// Angular velocity in the body frame, rad/s.
    pub w: [f64; 3],
    /// body_from_camera_optical: translation, rotation (w, x, y, z).
    pub mount: ([f64; 3], [f64; 4]),
}

/// `q` (w, x, y, z) applied to `v`.
fn rotate(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let q =
        nalgebra::UnitQuaternion::new_normalize(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
    (q * nalgebra::Vector3::new(v[0], v[1], v[2])).into()
}

impl FrameMotion {
    /// The camera's optical axis in the world, the camera pitch and the speed along the axis:
    /// what the labels of a moving camera are computed from (as `gen`'s).
    fn pitch_and_speed(&self) -> (f64, f64) {
        let forward = rotate(self.q, rotate(self.mount.1, [0.0, 0.0, 1.0]));
        let pitch = depthgen_deploy::collision::camera_pitch(forward);
        let speed = forward.iter().zip(&self.v).map(|(f, v)| f * v).sum();
        (pitch, speed)
    }

    fn state(&self, clearance_m: f64) -> DroneState {
        DroneState {
            p: self.p,
            v: self.v,
            q: self.q,
            w: self.w,
            p_ref: self.p,
            v_ref: self.v,
            yaw_ref: 0.0,
            camera_clearance_m: clearance_m,
            segment: 0,
        }
    }
}

impl RgbdFrame {
    /// The frame inside `crop` (which must fit).
    pub fn cropped(&self, crop: Crop) -> Self {
        let Some(((r0, r1), (c0, c1))) = crop.window() else {
            return self.clone();
        };
        let (w, cw) = (self.width, c1 - c0);
        let mut rgb = Vec::with_capacity((r1 - r0) * cw * 3);
        let mut depth = Vec::with_capacity((r1 - r0) * cw);
        for r in r0..r1 {
            rgb.extend_from_slice(&self.rgb[(r * w + c0) * 3..(r * w + c1) * 3]);
            depth.extend_from_slice(&self.depth[r * w + c0..r * w + c1]);
        }
        Self {
            width: cw,
            height: r1 - r0,
            rgb,
            depth,
            motion: self.motion,
        }
    }
}

/// Metric depth from a sensor value: non-finite or non-positive values (0 is the Kinect's
/// "no return") become +inf, the dataset's "nothing seen".
pub fn sensor_depth(metres: f32) -> f32 {
    if metres.is_finite() && metres > 0.0 {
        metres
    } else {
        f32::INFINITY
    }
}

/// One scene of a source: its frames and split.
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    pub name: String,
    pub split: Split,
    /// Source-specific frame handles (indices into the source's own list).
    pub frames: Vec<usize>,
}

/// A source of RGB-D frames grouped into scenes.
pub trait FrameSource: Sync {
    /// The format's name in records (`nyu-labeled`, ...).
    fn format(&self) -> &'static str;
    /// The camera of the frames, before any crop.
    fn camera(&self) -> PinholeCamera;
    /// Whether `Crop` applies (NYU's 640 x 480 frames only).
    fn croppable(&self) -> bool;
    /// The scenes, in a fixed order.
    fn scenes(&self) -> &[Scene];
    /// Frame `frame` (a handle from [`Scene::frames`]) and the source files it was read from.
    fn read(&self, frame: usize) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError>;
    /// The record name of frame `frame`.
    fn frame_name(&self, frame: usize) -> String;
    /// Source files every scene shares (the labeled set's .mat files), already hashed.
    fn shared_sources(&self) -> Vec<SourceFile> {
        Vec::new()
    }
    /// What the source adds to the settings' identity (dataset variant, depth scale, ...).
    fn identity(&self) -> serde_json::Value;
}

/// SHA-256 of bytes, as a [`SourceFile`] of `name`.
pub fn source_file(name: String, bytes: &[u8]) -> SourceFile {
    SourceFile {
        name,
        sha256: crate::fsio::sha256_hex(bytes),
        bytes: bytes.len() as u64,
    }
}

/// Moves `val_fraction` of the training scenes (at least one when there are three or more and
/// the share is positive) into val, picked by a seeded hash of the scene name, so the choice
/// does not depend on the order scenes are listed in.
pub fn carve_val(scenes: &mut [Scene], val_fraction: f64, seed: u64) {
    let mut train: Vec<(u64, usize)> = scenes
        .iter()
        .enumerate()
        .filter(|(_, s)| s.split == Split::Train)
        .map(|(i, s)| {
            let h = Sha256::digest(s.name.as_bytes());
            let salt = u64::from_le_bytes(h[..8].try_into().expect("8 bytes"));
            (crate::mix_seed(seed, salt), i)
        })
        .collect();
    if val_fraction <= 0.0 || train.is_empty() {
        return;
    }
    let mut count = (train.len() as f64 * val_fraction).round() as usize;
    if count == 0 && train.len() >= 3 {
        count = 1;
    }
    count = count.min(train.len().saturating_sub(1));
    train.sort_unstable();
    for &(_, i) in &train[..count] {
        scenes[i].split = Split::Val;
    }
}

/// Progress of an import, in frames.
pub type Progress<'a> = &'a (dyn Fn(u64) + Sync);

/// Seconds spent per stage, summed over the worker threads.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct StageTimes {
    /// Reading and decoding the source (HDF5 inflate, JPEG / PNG decode, transposes).
    pub read_s: f64,
    /// Labels: grid, corridor distance, measured cells, clearance.
    pub label_s: f64,
    /// PNG encoding of `/camera/image`.
    pub png_s: f64,
    /// MCAP serialisation and chunk compression.
    pub write_s: f64,
}

impl StageTimes {
    fn add(&mut self, other: &Self) {
        self.read_s += other.read_s;
        self.label_s += other.label_s;
        self.png_s += other.png_s;
        self.write_s += other.write_s;
    }
}

/// The config stored in the manifest and every sequence: the settings plus the source's identity.
fn import_config(source: &dyn FrameSource, settings: &ImportSettings) -> serde_json::Value {
    serde_json::json!({
        "import": {
            "format": source.format(),
            "source": source.identity(),
            "sources": source.shared_sources(),
        },
        "settings": settings,
    })
}

fn config_hash(config: &serde_json::Value) -> String {
    hex(&Sha256::digest(
        serde_json::to_vec(config).expect("a Value serialises"),
    ))
}

fn versions() -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            "depthgen".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("format".to_string(), crate::FORMAT_VERSION.to_string()),
        ("hdf5".to_string(), nyu::hdf5_version()),
    ])
}

/// The drone's state for a still frame: at the origin, pitched by `pitch`, moving forward at
/// `speed`; the clearance is the nearest measured point's distance.
fn still_state(pitch: f64, speed: f64, clearance_m: f64) -> DroneState {
    let forward = [pitch.cos(), 0.0, pitch.sin()];
    let v = forward.map(|f| f * speed);
    // Nose up by `pitch` is a rotation of -pitch about the body y axis (z up).
    let (s, c) = (-pitch / 2.0).sin_cos();
    DroneState {
        p: [0.0; 3],
        v,
        q: [c, 0.0, s, 0.0],
        w: [0.0; 3],
        p_ref: [0.0; 3],
        v_ref: v,
        yaw_ref: 0.0,
        camera_clearance_m: clearance_m,
        segment: 0,
    }
}

/// Distance from the camera centre to the nearest measured point, m (`fallback` when none):
/// the minimum over pixels of z * sqrt(1 + a^2 + b^2), a and b the pixel centre's normalised
/// coordinates, taken over squares so the square root is drawn once.
fn nearest_point_m(depth: &[f32], camera: &PinholeCamera, fallback: f64) -> f64 {
    const LANES: usize = 8;
    let width = camera.width as usize;
    let a2: Vec<f64> = (0..width)
        .map(|col| ((col as f64 + 0.5 - camera.cx) / camera.fx).powi(2))
        .collect();
    let square = |z: f32, ray2: f64| {
        let z = f64::from(z);
        if z.is_finite() {
            z * z * ray2
        } else {
            f64::INFINITY
        }
    };
    let mut best2 = [f64::INFINITY; LANES];
    for (row, line) in depth.chunks_exact(width).enumerate() {
        let b2 = 1.0 + ((row as f64 + 0.5 - camera.cy) / camera.fy).powi(2);
        // Eight running minima the compiler can keep in vector registers.
        let (zs, z_rest) = line.as_chunks::<LANES>();
        let (as_, a_rest) = a2.as_chunks::<LANES>();
        for (z, a) in zs.iter().zip(as_) {
            for k in 0..LANES {
                best2[k] = best2[k].min(square(z[k], b2 + a[k]));
            }
        }
        for (&z, &a) in z_rest.iter().zip(a_rest) {
            best2[0] = best2[0].min(square(z, b2 + a));
        }
    }
    let best = best2.iter().copied().fold(f64::INFINITY, f64::min).sqrt();
    if best.is_finite() { best } else { fallback }
}

/// The rotation `base_link_from_camera_optical` (optical z = body x, x = -body y, y = -body z).
const BODY_FROM_CAMERA: [f64; 4] = [0.5, -0.5, 0.5, -0.5];

/// What every scene of one import shares.
struct Job<'a> {
    source: &'a dyn FrameSource,
    settings: &'a ImportSettings,
    /// The config stored in every sequence, and its hash.
    config: &'a serde_json::Value,
    hash: &'a str,
    progress: Progress<'a>,
    /// Syncs and renames the finished sequence files off the worker threads.
    commits: &'a BackgroundCommits,
}

/// What every frame of one scene shares while it is written.
struct SceneFrames<'a> {
    source: &'a dyn FrameSource,
    settings: &'a ImportSettings,
    crop: Crop,
    source_camera: PinholeCamera,
    camera: PinholeCamera,
    path: &'a Path,
}

/// Writes scene `index` as one sequence file; returns its entry.
fn write_scene(
    job: &Job<'_>,
    scene: &Scene,
    index: u32,
    path: &Path,
    times: &mut StageTimes,
) -> Result<SequenceEntry, DatasetError> {
    use std::time::Instant;
    let (source, settings) = (job.source, job.settings);
    let crop = if source.croppable() {
        settings.crop
    } else {
        Crop::None
    };
    let source_camera = source.camera();
    let frames_of = SceneFrames {
        source,
        settings,
        crop,
        source_camera,
        camera: output_camera(crop, &source_camera, settings),
        path,
    };
    let mut writer = SequenceWriter::create(path, &settings.writer)?;
    let mut stats = SequenceStats::new();
    let mut sources = source.shared_sources();
    let mut names = Vec::with_capacity(scene.frames.len());
    let mut missing_depth = Vec::with_capacity(scene.frames.len());
    let mut png = Vec::new();
    for (k, &frame) in scene.frames.iter().enumerate() {
        let out = (&mut writer, &mut stats, &mut png);
        let (name, files, missing) = frames_of.write_frame(k, frame, out, times)?;
        names.push(name);
        sources.extend(files);
        missing_depth.push(missing);
        (job.progress)(1);
    }
    let frames = SceneFrameRecords {
        names,
        sources,
        missing_depth,
    };
    let record = scene_record(job, scene, index, stats, frames);
    let metadata = sequence_metadata(job, &record);
    let t = Instant::now();
    let unsynced = writer.finish_unsynced(SEQUENCE_METADATA, metadata)?;
    let entry = SequenceEntry::written(crate::fsio::file_name(path), &unsynced, record, 0);
    // The sync and rename run on the commit thread; this one goes on to the next scene.
    job.commits.push(unsynced);
    times.write_s += t.elapsed().as_secs_f64();
    Ok(entry)
}

impl SceneFrames<'_> {
    /// Reads, crops, labels, encodes and writes frame `k` (source frame `frame`); returns its
    /// name and the source files it came from.
    fn write_frame(
        &self,
        k: usize,
        frame: usize,
        (writer, stats, png): (&mut SequenceWriter, &mut SequenceStats, &mut Vec<u8>),
        times: &mut StageTimes,
    ) -> Result<(String, Vec<SourceFile>, f32), DatasetError> {
        use std::time::Instant;
        let (source, settings, camera) = (self.source, self.settings, &self.camera);
        let t0 = Instant::now();
        let (raw, files) = source.read(frame)?;
        let name = source.frame_name(frame);
        let expected = (
            self.source_camera.width as usize,
            self.source_camera.height as usize,
        );
        if (raw.width, raw.height) != expected {
            return Err(DatasetError::invalid(
                PathBuf::from(&name),
                format!(
                    "{} x {} pixels, expected {} x {} like the rest of the source",
                    raw.width, raw.height, self.source_camera.width, self.source_camera.height
                ),
            ));
        }
        let mut f = raw.cropped(self.crop);
        if let Some(target) = &settings.resample_to {
            f = resample::resample(&f, &self.crop.camera(&self.source_camera), target);
        }
        let missing = missing_depth_share(&f.depth, &name)?;
        let t1 = Instant::now();
        let (pitch, speed) = match &f.motion {
            Some(m) => m.pitch_and_speed(),
            None => (settings.pitch_deg.to_radians(), settings.forward_speed_mps),
        };
        let model = &settings.collision_model;
        let mut labels = Labels::from_depth(model, camera, &f.depth, pitch, speed);
        labels.grid_valid = Some(measured_cells(&f.depth, f.width));
        let clearance = nearest_point_m(&f.depth, camera, model.max_depth_m);
        let state = match &f.motion {
            Some(m) => m.state(clearance),
            None => still_state(pitch, speed, clearance),
        };
        let (time_ns, world_from_body, body_from_camera) = frame_pose(f.motion.as_ref(), &state, k);
        add_frame_stats(stats, &f.depth, (speed, clearance), &labels);
        let t2 = Instant::now();
        encode_png_rgb(&f.rgb, camera.width, camera.height, settings.png, png)
            .map_err(|e| DatasetError::invalid(self.path, e.to_string()))?;
        let t3 = Instant::now();
        writer.write_camera_frame(&CameraFrame {
            time_ns,
            png,
            depth: &f.depth,
            camera,
            state: &state,
            labels: &labels,
            world_from_body,
            body_from_camera,
        })?;
        times.read_s += (t1 - t0).as_secs_f64();
        times.label_s += (t2 - t1).as_secs_f64();
        times.png_s += (t3 - t2).as_secs_f64();
        times.write_s += t3.elapsed().as_secs_f64();
        Ok((name, files, missing))
    }
}

/// Frame `k`'s time and transforms: the recorded motion's, or a still frame's (at the origin,
/// one frame period apart, the camera looking along the body's x).
fn frame_pose(
    motion: Option<&FrameMotion>,
    state: &DroneState,
    k: usize,
) -> (u64, Transform, Transform) {
    match motion {
        Some(m) => (
            m.time_ns,
            Transform {
                translation: m.p,
                rotation: m.q,
            },
            Transform {
                translation: m.mount.0,
                rotation: m.mount.1,
            },
        ),
        None => (
            k as u64 * FRAME_PERIOD_NS,
            Transform {
                translation: [0.0; 3],
                rotation: state.q,
            },
            Transform {
                translation: [0.0; 3],
                rotation: BODY_FROM_CAMERA,
            },
        ),
    }
}

/// One frame's depth, speed, clearance and labels into the sequence's statistics.
fn add_frame_stats(
    stats: &mut SequenceStats,
    depth: &[f32],
    (speed, clearance): (f64, f64),
    labels: &Labels,
) {
    let min_depth = depthgen_deploy::collision::min_depth(depth);
    stats.min_depth_m.add(f64::from(min_depth));
    stats.speed_mps.add(speed);
    stats.speed_max_mps = stats.speed_max_mps.max(speed);
    stats.clearance_m.add(clearance);
    stats.clearance_min_m = stats.clearance_min_m.min(clearance);
    stats.add_labels(labels.d_m, labels.c);
}

/// What a scene's frames leave for its record, in frame order.
struct SceneFrameRecords {
    names: Vec<String>,
    sources: Vec<SourceFile>,
    missing_depth: Vec<f32>,
}

/// The sequence record of an imported scene: its frames by name, the files they came from and
/// their share of missing depth.
fn scene_record(
    job: &Job<'_>,
    scene: &Scene,
    index: u32,
    stats: SequenceStats,
    frames_of: SceneFrameRecords,
) -> SequenceRecord {
    let frames = scene.frames.len() as u32;
    SequenceRecord {
        index,
        world_seed: 0,
        family: job.source.format().to_string(),
        frames,
        duration_s: f64::from(frames) * FRAME_PERIOD_NS as f64 * 1e-9,
        ended_by_contact: false,
        contact_time_s: None,
        contact_geom: None,
        stats,
        config_hash: job.hash.to_string(),
        augmentation: None,
        import: Some(ImportRecord {
            format: job.source.format().to_string(),
            scene: scene.name.clone(),
            split: scene.split,
            frames: frames_of.names,
            sources: frames_of.sources,
            missing_depth: frames_of.missing_depth,
        }),
    }
}

/// The sequence file's metadata: record, import config, seed and versions.
fn sequence_metadata(job: &Job<'_>, record: &SequenceRecord) -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            "record".to_string(),
            serde_json::to_string(record).expect("the record serialises"),
        ),
        (
            "config".to_string(),
            serde_json::to_string(job.config).expect("a Value serialises"),
        ),
        ("seed".to_string(), job.settings.seed.to_string()),
        (
            "versions".to_string(),
            serde_json::to_string(&versions()).expect("versions serialise"),
        ),
    ])
}

/// An existing sequence file that is complete and was made from the same scene's frames (by
/// name) under the same config (an interrupted import resumes with it).
fn reusable(
    path: &Path,
    hash: &str,
    scene: &Scene,
    source: &dyn FrameSource,
) -> Option<SequenceEntry> {
    if !path.exists() {
        return None;
    }
    let entry = crate::SequenceReader::verify(path)
        .and_then(|_| SequenceEntry::from_file(path, 0))
        .ok()?;
    let import = entry.record.import.as_ref()?;
    (entry.record.config_hash == hash
        && import.scene == scene.name
        && import.split == scene.split
        && import.frames.len() == scene.frames.len()
        && import
            .frames
            .iter()
            .zip(&scene.frames)
            .all(|(name, &frame)| *name == source.frame_name(frame)))
    .then_some(entry)
}

/// What [`import`] did.
#[derive(Debug, Clone)]
pub struct ImportSummary {
    pub manifest: Manifest,
    /// Sequences kept from an interrupted earlier run.
    pub reused: usize,
    /// Where the time went (sequences written this run).
    pub times: StageTimes,
}

/// Imports every scene of `source` into the dataset folder `out` (one sequence per scene, in the
/// source's scene order), with the val split carved from train by scene. Scenes are written in
/// parallel; each file appears only when complete, and a rerun keeps the finished ones. A
/// folder holding a dataset made under other settings is refused unless `force`.
pub fn import(
    source: &dyn FrameSource,
    settings: &ImportSettings,
    out: &Path,
    force: bool,
    progress: Progress<'_>,
) -> Result<ImportSummary, DatasetError> {
    use rayon::prelude::*;
    settings
        .validate()
        .map_err(|what| DatasetError::invalid(out, what))?;
    if settings.crop != Crop::None && !source.croppable() {
        return Err(DatasetError::invalid(
            out,
            "--crop applies to NYU's 640 x 480 frames only (nyu-labeled, bts, fast-depth)",
        ));
    }
    check_resample(source, settings, out)?;
    let mut scenes = source.scenes().to_vec();
    if scenes.is_empty() || scenes.iter().all(|s| s.frames.is_empty()) {
        return Err(DatasetError::invalid(out, "the source holds no frames"));
    }
    scenes.retain(|s| !s.frames.is_empty());
    carve_val(&mut scenes, settings.val_fraction, settings.seed);
    std::fs::create_dir_all(out).map_err(|e| DatasetError::io(out, e))?;
    let _lock = FolderLock::acquire(out)?;
    let config = import_config(source, settings);
    let hash = config_hash(&config);
    let manifest_path = out.join("manifest.json");
    if !force {
        check_same_import(out, &config, &hash)?;
    }
    let total = scenes.len() as u32;
    let commits = BackgroundCommits::start();
    let job = Job {
        source,
        settings,
        config: &config,
        hash: &hash,
        progress,
        commits: &commits,
    };
    let results: Vec<Result<(SequenceEntry, bool, StageTimes), DatasetError>> = scenes
        .par_iter()
        .enumerate()
        .map(|(i, scene)| {
            let index = i as u32;
            let path = out.join(crate::sequence_file_name(index));
            if let Some(entry) = reusable(&path, &hash, scene, source) {
                progress(scene.frames.len() as u64);
                return Ok((entry, true, StageTimes::default()));
            }
            let mut times = StageTimes::default();
            write_scene(&job, scene, index, &path, &mut times).map(|e| (e, false, times))
        })
        .collect();
    // Every file is synced and in place before the manifest names it.
    commits.finish()?;
    let mut sequences = Vec::with_capacity(results.len());
    let mut reused = 0;
    let mut times = StageTimes::default();
    for r in results {
        let (entry, kept, t) = r?;
        reused += usize::from(kept);
        times.add(&t);
        sequences.push(entry);
    }
    // Files of a larger earlier import under the same settings would linger unlisted: remove them.
    remove_extra_sequences(out, total)?;
    let mut manifest = import_manifest(source, settings, (config, hash), total, sequences);
    manifest.finalize();
    manifest.write(&manifest_path)?;
    Ok(ImportSummary {
        manifest,
        reused,
        times,
    })
}

/// An existing dataset in the folder must have been made with the same import settings.
fn check_same_import(
    out: &Path,
    config: &serde_json::Value,
    hash: &str,
) -> Result<(), DatasetError> {
    let manifest_path = out.join("manifest.json");
    if !manifest_path.exists() {
        return Ok(());
    }
    let old = Manifest::read(&manifest_path)?;
    if old.config_hash == hash {
        return Ok(());
    }
    let changes = json_differences(&old.config, config, 8);
    Err(DatasetError::invalid(
        out,
        format!(
            "holds a dataset made with other import settings or sources ({}); choose another --out or pass --force to replace it",
            changes.join("; ")
        ),
    ))
}

/// The manifest of an import (before `finalize`): camera after the crop, the collision model and
/// its bins, the sequences written or kept.
fn import_manifest(
    source: &dyn FrameSource,
    settings: &ImportSettings,
    (config, config_hash): (serde_json::Value, String),
    total: u32,
    sequences: Vec<SequenceEntry>,
) -> Manifest {
    let model = settings.collision_model;
    let crop = if source.croppable() {
        settings.crop
    } else {
        Crop::None
    };
    Manifest {
        format_version: crate::FORMAT_VERSION,
        versions: versions(),
        seed: settings.seed,
        config,
        config_hash,
        camera: output_camera(crop, &source.camera(), settings),
        collision_model: model,
        bins_m: depth_bins(8, model.min_depth_m, model.max_depth_m),
        shard: None::<Shard>,
        total_sequences: total,
        sequences,
        splits: Default::default(),
        stats: SequenceStats::new(),
        augmentation: None,
    }
}

/// A camera to resample to must be valid and see only what the source sees.
fn check_resample(
    source: &dyn FrameSource,
    settings: &ImportSettings,
    out: &Path,
) -> Result<(), DatasetError> {
    let Some(target) = &settings.resample_to else {
        return Ok(());
    };
    let crop = if source.croppable() {
        settings.crop
    } else {
        Crop::None
    };
    let from = crop.camera(&source.camera());
    let pixels = u64::from(target.width) * u64::from(target.height);
    if !target.has_valid_intrinsics() || pixels > crate::image::MAX_IMAGE_PIXELS {
        return Err(DatasetError::invalid(
            out,
            format!("the camera to resample to ({target:?}) is not a valid pinhole camera"),
        ));
    }
    if !resample::covers(&from, target) {
        return Err(DatasetError::invalid(
            out,
            format!(
                "the camera to resample to sees past the source's field of view (source {}x{} fx {:.1}, fy {:.1}; target {}x{} fx {:.1}, fy {:.1}): generate the dataset with a narrower field of view",
                from.width,
                from.height,
                from.fx,
                from.fy,
                target.width,
                target.height,
                target.fx,
                target.fy
            ),
        ));
    }
    Ok(())
}

/// The camera of the written frames: the source's after the crop, or the one resampled to.
fn output_camera(crop: Crop, source: &PinholeCamera, settings: &ImportSettings) -> PinholeCamera {
    settings.resample_to.unwrap_or_else(|| crop.camera(source))
}

/// Deletes `seq-NNNNN.mcap` files with an index >= `total` and stale temporaries.
fn remove_extra_sequences(out: &Path, total: u32) -> Result<(), DatasetError> {
    let entries = std::fs::read_dir(out).map_err(|e| DatasetError::io(out, e))?;
    for entry in entries.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        let index = name
            .strip_prefix("seq-")
            .and_then(|n| n.strip_suffix(".mcap"))
            .and_then(|n| n.parse::<u32>().ok());
        let stale = index.is_some_and(|i| i >= total)
            || (name.starts_with("seq-") && name.ends_with(".tmp"));
        if stale {
            std::fs::remove_file(entry.path()).map_err(|e| DatasetError::io(entry.path(), e))?;
        }
    }
    Ok(())
}

/// A frame size read from a file's header: 1 to [`crate::image::MAX_IMAGE_PIXELS`] pixels, checked
/// before anything of that size is allocated.
pub(crate) fn check_frame_size(
    path: &Path,
    what: &str,
    (w, h): (usize, usize),
) -> Result<(), DatasetError> {
    let pixels = (w as u64).saturating_mul(h as u64);
    if pixels == 0 || pixels > crate::image::MAX_IMAGE_PIXELS {
        return Err(DatasetError::invalid(
            path,
            format!(
                "{what}: {w} x {h} frames, expected 1 to {} pixels",
                crate::image::MAX_IMAGE_PIXELS
            ),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(name: &str) -> Scene {
        Scene {
            name: name.into(),
            split: Split::Train,
            frames: vec![0],
        }
    }

    #[test]
    fn val_is_carved_by_scene_whatever_the_order() {
        let mut a: Vec<Scene> = (0..20).map(|i| scene(&format!("room_{i:04}"))).collect();
        a.push(Scene {
            split: Split::Test,
            ..scene("test_room")
        });
        let mut b = a.clone();
        b.reverse();
        carve_val(&mut a, 0.1, 7);
        carve_val(&mut b, 0.1, 7);
        let val = |s: &[Scene]| {
            let mut v: Vec<String> = s
                .iter()
                .filter(|s| s.split == Split::Val)
                .map(|s| s.name.clone())
                .collect();
            v.sort();
            v
        };
        assert_eq!(val(&a).len(), 2);
        assert_eq!(val(&a), val(&b));
        assert!(a.iter().any(|s| s.split == Split::Test));
        let mut c: Vec<Scene> = (0..3).map(|i| scene(&format!("s{i}"))).collect();
        carve_val(&mut c, 0.1, 0);
        assert_eq!(c.iter().filter(|s| s.split == Split::Val).count(), 1);
        let mut d = vec![scene("only")];
        carve_val(&mut d, 0.5, 0);
        assert_eq!(d[0].split, Split::Train, "the last train scene stays train");
    }

    #[test]
    fn crops_move_the_principal_point() {
        let c = Crop::Eigen.camera(&NYU_CAMERA);
        assert_eq!((c.width, c.height), (560, 426));
        assert!((c.cx - (325.582_449 - 41.0)).abs() < 1e-12);
        assert!((c.cy - (253.736_166 - 45.0)).abs() < 1e-12);
        let b = Crop::Border.camera(&NYU_CAMERA);
        assert_eq!((b.width, b.height), (625, 467));
        let frame = RgbdFrame {
            width: 640,
            height: 480,
            rgb: (0..640 * 480 * 3).map(|i| (i % 251) as u8).collect(),
            depth: (0..640 * 480).map(|i| i as f32).collect(),
            motion: None,
        };
        let e = frame.cropped(Crop::Eigen);
        assert_eq!(e.depth[0], (45 * 640 + 41) as f32);
        assert_eq!(e.depth[560 * 426 - 1], (470 * 640 + 600) as f32);
        assert_eq!(e.rgb[0], frame.rgb[(45 * 640 + 41) * 3]);
    }

    #[test]
    fn the_nearest_point_is_the_shortest_ray_not_the_smallest_depth() {
        // 10 x 3 pixels, fx = fy = 1, centre at pixel (0.5, 1.5): the ray through pixel
        // (col, row) has a = col, b = row - 1, length z * sqrt(1 + a^2 + b^2).
        let camera = PinholeCamera {
            width: 10,
            height: 3,
            fx: 1.0,
            fy: 1.0,
            cx: 0.5,
            cy: 1.5,
        };
        let mut depth = vec![f32::INFINITY; 30];
        assert_eq!(nearest_point_m(&depth, &camera, 7.0), 7.0);
        depth[2 * 10 + 9] = 1.0; // a = 9, b = 1: sqrt(83) = 9.11 m
        depth[10 + 3] = 3.0; // a = 3, b = 0: 3 * sqrt(10) = 9.487 m
        depth[4] = f32::NAN;
        assert!((nearest_point_m(&depth, &camera, 7.0) - 83f64.sqrt()).abs() < 1e-12);
        depth[10] = 9.5; // on the axis: 9.5 m
        depth[1] = 6.4; // a = 1, b = -1: 6.4 * sqrt(3) = 11.09 m
        assert!((nearest_point_m(&depth, &camera, 7.0) - 83f64.sqrt()).abs() < 1e-12);
        depth[10 + 8] = 0.5; // a = 8, b = 0: 0.5 * sqrt(65) = 4.03 m, in the odd tail lanes
        assert!((nearest_point_m(&depth, &camera, 7.0) - 0.5 * 65f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn a_still_state_points_the_camera_at_the_pitch() {
        let pitch = 0.2f64;
        let s = still_state(pitch, 2.0, 1.0);
        let [w, x, y, z] = s.q;
        // The body x axis in the world: first column of the rotation matrix.
        let fwd = [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ];
        assert!((fwd[2].atan2(fwd[0]) - pitch).abs() < 1e-12);
        assert!((s.v[2] - 2.0 * pitch.sin()).abs() < 1e-12);
    }
}
