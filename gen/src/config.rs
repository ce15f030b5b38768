use std::path::Path;

use depthgen_datasets::image::PngLevel;
use depthgen_datasets::{ChunkCompression, DepthStorage, WriterOptions};
use depthgen_deploy::{CollisionModel, QuadrotorParams};
use serde::{Deserialize, Serialize};

use crate::world::Family;

/// A config value outside its range, or a config file that does not parse; names the key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("invalid config: {key} = {value}: {expected}")]
    OutOfRange {
        key: String,
        value: String,
        expected: String,
    },
    #[error("{path}: {message}")]
    Parse { path: String, message: String },
}

/// Camera settings (ARCHITECTURE.md "Conventions": 544 x 960, fovy 60 deg, 60 Hz).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    pub width: u32,
    pub height: u32,
    pub fovy_deg: f64,
    pub rate_hz: f64,
    /// Camera position in the body frame, m (forward, left, up).
    pub position_m: [f64; 3],
}

impl Default for CameraConfig {
    fn default() -> Self {
        Self {
            width: 960,
            height: 544,
            fovy_deg: 60.0,
            rate_hz: 60.0,
            position_m: [0.12, 0.0, 0.0],
        }
    }
}

/// Procedural world settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldConfig {
    /// Families to draw from (uniformly, per sequence).
    pub families: Vec<Family>,
    /// Range of the world's longer side, m.
    pub size_min_m: f64,
    pub size_max_m: f64,
    /// Multiplier on the number of obstacles per floor area (1 = the family's default).
    pub clutter: f64,
}

impl Default for WorldConfig {
    fn default() -> Self {
        Self {
            families: vec![Family::Corridor, Family::Room, Family::Warehouse],
            size_min_m: 5.0,
            size_max_m: 30.0,
            clutter: 1.0,
        }
    }
}

/// Reference flight settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FlightConfig {
    /// Peak speed of a segment is drawn log-uniformly from [min, max], m/s.
    pub min_speed_mps: f64,
    pub max_speed_mps: f64,
    /// Probability that a segment is an approach toward an obstacle.
    pub approach_probability: f64,
    /// Range of camera-to-surface distance at the end of an approach, m.
    pub approach_min_m: f64,
    pub approach_max_m: f64,
    /// Clearance kept between the body centre and any surface along a planned path, m.
    pub path_margin_m: f64,
    /// Yaw rate limit of turns, rad/s.
    pub max_yaw_rate: f64,
    /// Plan approaches so the label d spreads log-uniformly over [0.3, 10] m (the thesis' model
    /// failed on data piled at the 10 m maximum, ch. 2.4).
    pub balance_distance: bool,
}

impl Default for FlightConfig {
    fn default() -> Self {
        Self {
            min_speed_mps: 0.5,
            max_speed_mps: 3.0,
            approach_probability: 0.5,
            approach_min_m: 0.3,
            approach_max_m: 1.5,
            path_margin_m: 0.4,
            max_yaw_rate: 2.5,
            balance_distance: false,
        }
    }
}

/// Physics and sensor rates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SimConfig {
    pub physics_dt_s: f64,
    pub control_hz: f64,
    pub imu_hz: f64,
}

impl Default for SimConfig {
    fn default() -> Self {
        Self {
            physics_dt_s: 0.002,
            control_hz: 100.0,
            imu_hz: 100.0,
        }
    }
}

/// How sequences are stored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OutputConfig {
    pub png: PngLevel,
    pub compression: ChunkCompression,
    pub compression_level: i32,
    pub chunk_size_bytes: u64,
    /// `coded`: exact depth losslessly coded + a 16-bit mm preview; `raw32`: plain 32FC1.
    pub depth: DepthStorage,
}

impl Default for OutputConfig {
    fn default() -> Self {
        let w = WriterOptions::default();
        Self {
            png: PngLevel::Fast,
            compression: w.compression,
            compression_level: w.compression_level,
            chunk_size_bytes: w.chunk_size,
            depth: w.depth,
        }
    }
}

impl OutputConfig {
    /// The MCAP writer options.
    pub fn writer_options(&self) -> WriterOptions {
        WriterOptions {
            compression: self.compression,
            compression_level: self.compression_level,
            chunk_size: self.chunk_size_bytes,
            depth: self.depth,
        }
    }
}

/// Everything that determines a dataset's bytes. Run options (threads, shard, quiet) are not
/// here: they never change the output.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GenConfig {
    pub seed: u64,
    pub sequences: u32,
    /// Camera frames per sequence; when 0, `duration_s` decides.
    pub frames: u32,
    pub duration_s: f64,
    pub camera: CameraConfig,
    pub world: WorldConfig,
    pub flight: FlightConfig,
    pub sim: SimConfig,
    pub quadrotor: QuadrotorParams,
    /// Corridor and collision probability of the labels (shared with the NMPC).
    pub labels: CollisionModel,
    pub output: OutputConfig,
}

impl Default for GenConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            sequences: 4,
            frames: 0,
            duration_s: 5.0,
            camera: CameraConfig::default(),
            world: WorldConfig::default(),
            flight: FlightConfig::default(),
            sim: SimConfig::default(),
            quadrotor: QuadrotorParams::default(),
            labels: CollisionModel::default(),
            output: OutputConfig::default(),
        }
    }
}

fn check<T: std::fmt::Display>(
    key: &'static str,
    value: T,
    ok: bool,
    expected: impl Into<String>,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange {
            key: key.to_string(),
            value: value.to_string(),
            expected: expected.into(),
        })
    }
}

/// True when `period_s` is a whole number of `dt_s` steps.
fn is_multiple(period_s: f64, dt_s: f64) -> bool {
    let n = period_s / dt_s;
    n >= 1.0 && (n - n.round()).abs() < 1e-6
}

impl GenConfig {
    /// Reads a TOML config; unknown keys are errors that name the key.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Parse {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        toml::from_str(&text).map_err(|e| ConfigError::Parse {
            path: path.display().to_string(),
            message: e.to_string().trim_end().to_string(),
        })
    }

    /// Checks every value against its range before any work starts, one section at a time.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_run()?;
        self.validate_camera()?;
        self.validate_world()?;
        self.validate_flight()?;
        self.validate_sim()?;
        self.validate_quadrotor()?;
        self.validate_labels()?;
        self.validate_output()
    }

    /// Sequences and their length.
    fn validate_run(&self) -> Result<(), ConfigError> {
        check(
            "sequences",
            self.sequences,
            (1..=1_000_000).contains(&self.sequences),
            "1..=1000000",
        )?;
        check(
            "frames",
            self.frames,
            self.frames <= 1_000_000,
            "0..=1000000 (0: use duration_s)",
        )?;
        if self.frames == 0 {
            check(
                "duration_s",
                self.duration_s,
                self.duration_s > 0.0 && self.duration_s <= 3600.0,
                "in (0, 3600] s",
            )?;
        }
        Ok(())
    }

    /// `[camera]`: size, field of view, rate, mount.
    fn validate_camera(&self) -> Result<(), ConfigError> {
        let c = &self.camera;
        check(
            "camera.width",
            c.width,
            (16..=4096).contains(&c.width),
            "16..=4096",
        )?;
        check(
            "camera.height",
            c.height,
            (16..=4096).contains(&c.height),
            "16..=4096",
        )?;
        check(
            "camera.fovy_deg",
            c.fovy_deg,
            c.fovy_deg > 10.0 && c.fovy_deg < 150.0,
            "in (10, 150) deg",
        )?;
        check(
            "camera.rate_hz",
            c.rate_hz,
            c.rate_hz > 0.0 && c.rate_hz <= 1000.0,
            "in (0, 1000] Hz",
        )?;
        check(
            "camera.position_m",
            format!("{:?}", c.position_m),
            c.position_m.iter().all(|v| v.abs() <= 0.5),
            "each within 0.5 m of the body origin",
        )?;
        Ok(())
    }

    /// `[world]`: families, size, clutter.
    fn validate_world(&self) -> Result<(), ConfigError> {
        let w = &self.world;
        check(
            "world.families",
            format!("{:?}", w.families),
            !w.families.is_empty(),
            "at least one family",
        )?;
        check(
            "world.size_min_m",
            w.size_min_m,
            w.size_min_m >= 5.0 && w.size_min_m <= 30.0,
            "in [5, 30] m",
        )?;
        check(
            "world.size_max_m",
            w.size_max_m,
            w.size_max_m >= w.size_min_m && w.size_max_m <= 30.0,
            "in [size_min_m, 30] m",
        )?;
        check(
            "world.clutter",
            w.clutter,
            (0.0..=4.0).contains(&w.clutter),
            "in [0, 4]",
        )?;
        Ok(())
    }

    /// `[flight]`: speeds, approaches, margins, yaw rate.
    fn validate_flight(&self) -> Result<(), ConfigError> {
        let f = &self.flight;
        check(
            "flight.min_speed_mps",
            f.min_speed_mps,
            f.min_speed_mps > 0.0 && f.min_speed_mps <= 10.0,
            "in (0, 10] m/s",
        )?;
        check(
            "flight.max_speed_mps",
            f.max_speed_mps,
            f.max_speed_mps >= f.min_speed_mps && f.max_speed_mps <= 10.0,
            "in [min_speed_mps, 10] m/s",
        )?;
        check(
            "flight.approach_probability",
            f.approach_probability,
            (0.0..=1.0).contains(&f.approach_probability),
            "in [0, 1]",
        )?;
        check(
            "flight.approach_min_m",
            f.approach_min_m,
            f.approach_min_m >= 0.15 && f.approach_min_m <= 5.0,
            "in [0.15, 5] m",
        )?;
        check(
            "flight.approach_max_m",
            f.approach_max_m,
            f.approach_max_m >= f.approach_min_m && f.approach_max_m <= 10.0,
            "in [approach_min_m, 10] m",
        )?;
        check(
            "flight.path_margin_m",
            f.path_margin_m,
            (0.3..=2.0).contains(&f.path_margin_m),
            "in [0.3, 2] m (the drone reaches 0.30 m from its centre)",
        )?;
        check(
            "flight.max_yaw_rate",
            f.max_yaw_rate,
            f.max_yaw_rate > 0.0 && f.max_yaw_rate <= 6.0,
            "in (0, 6] rad/s",
        )?;
        Ok(())
    }

    /// `[sim]`: the physics step and the rates on it.
    fn validate_sim(&self) -> Result<(), ConfigError> {
        let s = &self.sim;
        check(
            "sim.physics_dt_s",
            s.physics_dt_s,
            s.physics_dt_s >= 1e-4
                && s.physics_dt_s <= 0.01
                && (s.physics_dt_s * 1e9 - (s.physics_dt_s * 1e9).round()).abs() < 1e-3,
            "in [0.0001, 0.01] s, a whole number of ns",
        )?;
        check(
            "sim.control_hz",
            s.control_hz,
            s.control_hz > 0.0 && is_multiple(1.0 / s.control_hz, s.physics_dt_s),
            "a rate whose period is a whole number of physics steps",
        )?;
        check(
            "sim.imu_hz",
            s.imu_hz,
            s.imu_hz > 0.0 && is_multiple(1.0 / s.imu_hz, s.physics_dt_s),
            "a rate whose period is a whole number of physics steps",
        )?;
        Ok(())
    }

    /// `[quadrotor]`: mass, inertia, arms, rotor coefficients, motor lag.
    fn validate_quadrotor(&self) -> Result<(), ConfigError> {
        let q = &self.quadrotor;
        check(
            "quadrotor.mass_kg",
            q.mass_kg,
            q.mass_kg > 0.1 && q.mass_kg < 20.0,
            "in (0.1, 20) kg",
        )?;
        check(
            "quadrotor.inertia",
            format!("{:?}", q.inertia),
            q.inertia.iter().all(|&i| i > 0.0 && i < 1.0),
            "each in (0, 1) kg m^2",
        )?;
        check(
            "quadrotor.arm_m",
            q.arm_m,
            q.arm_m > 0.05 && q.arm_m < 0.5,
            "in (0.05, 0.5) m",
        )?;
        check(
            "quadrotor.kf",
            q.kf,
            q.kf > 0.0
                && 4.0 * q.rotor_thrust_max()
                    > 1.2 * q.mass_kg * depthgen_deploy::quadrotor::GRAVITY,
            "> 0 and with full thrust at least 1.2 x weight",
        )?;
        check("quadrotor.ktau", q.ktau, q.ktau > 0.0, "> 0")?;
        check(
            "quadrotor.rotor_krpm_max",
            q.rotor_krpm_max,
            q.rotor_krpm_max > 0.0,
            "> 0",
        )?;
        check(
            "quadrotor.motor_tau_s",
            q.motor_tau_s,
            (0.0..=0.2).contains(&q.motor_tau_s),
            "in [0, 0.2] s",
        )?;
        Ok(())
    }

    /// `[labels]`: the collision model, its errors keyed under `labels.`.
    fn validate_labels(&self) -> Result<(), ConfigError> {
        self.labels
            .validate()
            .map_err(|e| ConfigError::OutOfRange {
                key: format!("labels.{}", e.field),
                value: e.value.to_string(),
                expected: e.expected.to_string(),
            })?;
        Ok(())
    }

    /// `[output]`: chunk size and compression level.
    fn validate_output(&self) -> Result<(), ConfigError> {
        let o = &self.output;
        check(
            "output.chunk_size_bytes",
            o.chunk_size_bytes,
            (1 << 16..=1 << 30).contains(&o.chunk_size_bytes),
            "in [65536, 1073741824]",
        )?;
        if let Some(levels) = o.compression.levels() {
            check(
                "output.compression_level",
                o.compression_level,
                levels.contains(&o.compression_level),
                format!(
                    "{}..={} for {:?}",
                    levels.start(),
                    levels.end(),
                    o.compression
                ),
            )?;
        }
        Ok(())
    }

    /// Camera frames per sequence.
    pub fn frames_per_sequence(&self) -> u32 {
        if self.frames > 0 {
            self.frames
        } else {
            ((self.duration_s * self.camera.rate_hz).round() as u32).max(1)
        }
    }

    /// SHA-256 of the canonical JSON of this config: sequences made under another hash are stale.
    pub fn hash(&self) -> String {
        use sha2::{Digest, Sha256};
        let json = serde_json::to_vec(&self.sequence_identity()).expect("a Value serialises");
        depthgen_datasets::fsio::hex(&Sha256::digest(&json))
    }

    /// The settings a sequence depends on: everything but the sequence count (sequence i is a
    /// function of the seed, i and these), so growing a dataset keeps the sequences it has.
    pub fn sequence_identity(&self) -> serde_json::Value {
        // Invariant: every field is a plain number, string, bool, list or table.
        let mut value = serde_json::to_value(self).expect("the config serialises");
        if let Some(map) = value.as_object_mut() {
            map.remove("sequences");
        }
        value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid() {
        GenConfig::default().validate().expect("defaults validate");
        assert_eq!(GenConfig::default().frames_per_sequence(), 300);
    }

    #[test]
    fn out_of_range_value_names_its_key() {
        let mut c = GenConfig::default();
        c.camera.height = 0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("camera.height"), "{e}");
        let mut c = GenConfig::default();
        c.sim.control_hz = 33.0;
        assert!(
            c.validate()
                .unwrap_err()
                .to_string()
                .contains("sim.control_hz")
        );
    }

    #[test]
    fn compression_levels_follow_the_compressor() {
        let with = |compression, level| {
            let mut c = GenConfig::default();
            c.output.compression = compression;
            c.output.compression_level = level;
            c.validate().map_err(|e| e.to_string())
        };
        // zstd's fast levels; no compressor ignores the level.
        assert!(with(ChunkCompression::Zstd, -7).is_ok());
        assert!(with(ChunkCompression::None, 5).is_ok());
        for (compression, level, range) in [
            (ChunkCompression::Zstd, -8, "-7..=19"),
            (ChunkCompression::Zstd, 20, "-7..=19"),
            (ChunkCompression::Lz4, -1, "0..=12"),
        ] {
            let e = with(compression, level).unwrap_err();
            assert!(
                e.contains("output.compression_level") && e.contains(range),
                "{e}"
            );
        }
    }

    #[test]
    fn unknown_key_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gen.toml");
        std::fs::write(&path, "[camera]\nwidht = 10\n").unwrap();
        let e = GenConfig::from_toml_file(&path).unwrap_err().to_string();
        assert!(e.contains("widht") && e.contains("gen.toml"), "{e}");
    }
}
