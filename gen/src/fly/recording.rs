//! `fly --record DIR`: each flight written as a sequence of the dataset format (RGB, exact
//! depth, labels, state, motors, IMU), so the states a model's own mistakes lead to come back
//! with exact labels (on-policy data, DAgger: issue #32 lever 1). `DIR/manifest.json` lists
//! them like a generated dataset; its config records the fly config, the perception that flew
//! and the world seeds.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use depthgen_datasets::image::{PngLevel, encode_png_rgb};
use depthgen_datasets::manifest::{SEQUENCE_METADATA, SequenceRecord, SequenceStats, Shard};
use depthgen_datasets::writer::{CameraFrame, Transform};
use depthgen_datasets::{
    DroneState, Imu, Labels, Manifest, Motors, SequenceEntry, SequenceWriter, WriterOptions,
};
use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::{CollisionModel, camera_pitch, depth_bins};
use nalgebra::Vector3;
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::{FlightResult, FlyConfig, Outcome, PerceptionMode};
use crate::GenError;
use crate::controller::BodyState;

/// Seeds below this fly the evaluation worlds (`fly --seed 0`, the docs/results.md); recorded
/// flights train models, so they must fly tuning worlds (this and above).
pub const TUNING_SEED_MIN: u64 = 1_000_000;

/// What a set of recorded flights was made with: the manifest's `config`, hashed into every
/// sequence's `config_hash`.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingIdentity {
    /// Always `"depthgen fly --record"`: tells recorded datasets from generated ones.
    pub recorded_by: &'static str,
    pub fly: FlyConfig,
    pub seed: u64,
    pub worlds: u32,
    /// The perception modes recorded (those with a camera: not `none`), in sequence order:
    /// the k-th flies sequences k * worlds .. (k + 1) * worlds.
    pub perception: Vec<String>,
}

impl RecordingIdentity {
    /// The identity of `modes` flying `worlds` worlds of `seed`; refuses evaluation worlds.
    pub fn new(
        fly: &FlyConfig,
        seed: u64,
        worlds: u32,
        modes: &[PerceptionMode],
    ) -> Result<Self, GenError> {
        if seed < TUNING_SEED_MIN {
            return Err(GenError::Plan(format!(
                "--record with --seed {seed}: recorded flights train models, so they fly tuning worlds only (--seed {TUNING_SEED_MIN} or above), never the evaluation worlds"
            )));
        }
        Ok(Self {
            recorded_by: "depthgen fly --record",
            fly: fly.clone(),
            seed,
            worlds,
            perception: modes
                .iter()
                .filter(|m| **m != PerceptionMode::None)
                .map(PerceptionMode::name)
                .collect(),
        })
    }

    /// The sequence index of `mode` flying world `world` (None for a mode without a camera).
    pub fn index(&self, mode: &PerceptionMode, world: u32) -> Option<u32> {
        let k = self.perception.iter().position(|p| *p == mode.name())?;
        Some(k as u32 * self.worlds + world)
    }

    /// The config as the manifest stores it.
    pub fn config(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("the identity serialises")
    }

    /// SHA-256 of the config's JSON.
    pub fn hash(&self) -> String {
        let json = serde_json::to_vec(&self.config()).expect("a Value serialises");
        depthgen_datasets::fsio::hex(&Sha256::digest(&json))
    }

    /// Sequences of the set: one per (mode, world).
    pub fn total_sequences(&self) -> u32 {
        self.worlds.saturating_mul(self.perception.len() as u32)
    }
}

/// Where one flight's sequence goes and what it is part of.
#[derive(Debug, Clone, Copy)]
pub struct RecordTarget<'a> {
    /// The sequence file (`DIR/seq-NNNNN.mcap`).
    pub path: &'a Path,
    /// The sequence index ([`RecordingIdentity::index`]).
    pub index: u32,
    pub identity: &'a RecordingIdentity,
    pub hash: &'a str,
}

/// The recording stage of one flight: frames, motors and IMU into a [`SequenceWriter`].
pub(super) struct FlightRecorder<'a> {
    target: RecordTarget<'a>,
    writer: SequenceWriter,
    camera: PinholeCamera,
    labels_model: CollisionModel,
    camera_offset: Vector3<f64>,
    body_from_camera: Transform,
    stats: SequenceStats,
    png: Vec<u8>,
    frames: u32,
    rate_hz: f64,
}

/// The drone's state at one camera frame, with the reference it was flying to.
pub(super) struct FrameState<'s> {
    pub(super) time_ns: u64,
    pub(super) body: &'s BodyState,
    pub(super) reference: ([f64; 3], [f64; 3]),
    /// The reference heading, rad.
    pub(super) reference_yaw_rad: f64,
    /// Distance from the camera to the nearest surface, m.
    pub(super) camera_clearance_m: f64,
}

impl<'a> FlightRecorder<'a> {
    /// Opens the sequence file (under a temporary name until [`FlightRecorder::finish`]).
    pub(super) fn create(
        target: RecordTarget<'a>,
        cfg: &FlyConfig,
        camera: PinholeCamera,
    ) -> Result<Self, GenError> {
        let writer = SequenceWriter::create(target.path, &WriterOptions::default())?;
        Ok(Self {
            target,
            writer,
            camera,
            labels_model: cfg.nmpc.collision.model,
            camera_offset: Vector3::from(cfg.camera.position_m),
            body_from_camera: super::body_from_camera(cfg),
            stats: SequenceStats::new(),
            png: Vec::with_capacity(1 << 20),
            frames: 0,
            rate_hz: cfg.camera.rate_hz,
        })
    }

    /// The camera position of `body`, for its clearance.
    pub(super) fn camera_in_world(&self, body: &BodyState) -> [f64; 3] {
        (body.p + body.world_from_body * self.camera_offset).into()
    }

    /// One camera frame: the PNG, the exact depth, labels made from it as the generator makes
    /// them, the state and the transforms.
    pub(super) fn frame(
        &mut self,
        at: &FrameState<'_>,
        rgb: &[u8],
        depth: &[f32],
    ) -> Result<(), GenError> {
        let body = at.body;
        let forward = body.world_from_body * Vector3::x();
        let pitch = camera_pitch(forward.into());
        let labels = Labels::from_depth(
            &self.labels_model,
            &self.camera,
            depth,
            pitch,
            body.v.dot(&forward),
        );
        self.add_stats(at, depth, &labels);
        let (w, h) = (self.camera.width, self.camera.height);
        encode_png_rgb(rgb, w, h, PngLevel::Fast, &mut self.png)
            .map_err(|e| GenError::Encode(e.to_string()))?;
        let q = body.world_from_body.quaternion();
        let q = [q.w, q.i, q.j, q.k];
        let state = DroneState {
            p: body.p.into(),
            v: body.v.into(),
            q,
            w: body.w.into(),
            p_ref: at.reference.0,
            v_ref: at.reference.1,
            yaw_ref: at.reference_yaw_rad,
            camera_clearance_m: at.camera_clearance_m,
            segment: 0,
        };
        self.writer.write_camera_frame(&CameraFrame {
            time_ns: at.time_ns,
            png: &self.png,
            depth,
            camera: &self.camera,
            state: &state,
            labels: &labels,
            world_from_body: Transform {
                translation: body.p.into(),
                rotation: q,
            },
            body_from_camera: self.body_from_camera,
        })?;
        self.frames += 1;
        Ok(())
    }

    /// The rotor command of one control step and what the rotors do.
    pub(super) fn motors(&mut self, time_ns: u64, motors: &Motors) -> Result<(), GenError> {
        Ok(self.writer.write_motors(time_ns, motors)?)
    }

    /// The IMU at one control step.
    pub(super) fn imu(&mut self, time_ns: u64, imu: &Imu) -> Result<(), GenError> {
        Ok(self.writer.write_imu(time_ns, imu)?)
    }

    fn add_stats(&mut self, at: &FrameState<'_>, depth: &[f32], labels: &Labels) {
        let stats = &mut self.stats;
        let speed = at.body.v.norm();
        let min_depth = depthgen_deploy::collision::min_depth(depth);
        stats.clearance_m.add(at.camera_clearance_m);
        stats.clearance_min_m = stats.clearance_min_m.min(at.camera_clearance_m);
        stats.min_depth_m.add(f64::from(min_depth));
        stats.speed_mps.add(speed);
        stats.speed_max_mps = stats.speed_max_mps.max(speed);
        stats.add_labels(labels.d_m, labels.c);
    }

    /// Completes the sequence with its record (the flight's outcome) and metadata, syncs it and
    /// renames it into place; a flight without a camera frame writes nothing (None).
    pub(super) fn finish(
        self,
        result: &FlightResult,
        world_mjcf: String,
    ) -> Result<Option<PathBuf>, GenError> {
        if self.frames == 0 {
            return Ok(None);
        }
        let collided = result.outcome == Outcome::Collision;
        let record = SequenceRecord {
            index: self.target.index,
            world_seed: result.world_seed,
            family: self.target.identity.fly.family.name().to_string(),
            frames: self.frames,
            duration_s: f64::from(self.frames) / self.rate_hz,
            ended_by_contact: collided,
            contact_time_s: collided.then_some(result.time_s),
            contact_geom: result.contact_geom.clone(),
            stats: self.stats,
            config_hash: self.target.hash.to_string(),
            augmentation: None,
            import: None,
        };
        let identity = self.target.identity;
        let metadata = BTreeMap::from([
            ("record".to_string(), to_json(&record)),
            ("config".to_string(), to_json(&identity.config())),
            ("seed".to_string(), identity.seed.to_string()),
            ("versions".to_string(), to_json(&crate::dataset::versions())),
            ("flight".to_string(), to_json(result)),
            ("world_mjcf".to_string(), world_mjcf),
        ]);
        Ok(Some(self.writer.finish(SEQUENCE_METADATA, metadata)?))
    }
}

fn to_json(value: &impl Serialize) -> String {
    serde_json::to_string(value).expect("plain data serialises")
}

/// The manifest file of a recording: `manifest.json`, or a shard's `manifest.shard-I-of-N.json`
/// (which `depthgen merge` joins like `gen`'s shards).
pub fn recorded_manifest_name(shard: Option<Shard>) -> String {
    match shard {
        None => "manifest.json".into(),
        Some(s) => format!("manifest.shard-{}-of-{}.json", s.index, s.count),
    }
}

/// `DIR/manifest.json` of the recorded flights in `files` (sequence files in `dir`, read back
/// and hashed): the dataset the trainer, `stats`, `inspect` and `features` read; for a shard of
/// the flights, its shard manifest.
pub fn write_recorded_manifest(
    dir: &Path,
    identity: &RecordingIdentity,
    files: &[PathBuf],
    shard: Option<Shard>,
) -> Result<Manifest, GenError> {
    let model = identity.fly.nmpc.collision.model;
    let camera = &identity.fly.camera;
    let mut manifest = Manifest {
        format_version: depthgen_datasets::FORMAT_VERSION,
        versions: crate::dataset::versions(),
        seed: identity.seed,
        config: identity.config(),
        config_hash: identity.hash(),
        camera: PinholeCamera::from_fovy(camera.width, camera.height, camera.fovy_deg),
        collision_model: model,
        bins_m: depth_bins(8, model.min_depth_m, model.max_depth_m),
        shard,
        total_sequences: identity.total_sequences(),
        sequences: Vec::with_capacity(files.len()),
        splits: Default::default(),
        stats: Default::default(),
        augmentation: None,
    };
    for path in files {
        manifest
            .sequences
            .push(SequenceEntry::from_file(path, identity.total_sequences())?);
    }
    // A shard may hold no camera flight (more tasks than worlds): its merge has the others'.
    if manifest.sequences.is_empty() && shard.is_none() {
        return Err(GenError::Plan(format!(
            "--record {}: no flight took a camera frame (perception none renders none)",
            dir.display()
        )));
    }
    manifest.finalize();
    manifest.write(&dir.join(recorded_manifest_name(shard)))?;
    Ok(manifest)
}
