//! depthgen's on-disk dataset format: `manifest.json` plus one MCAP file per flight.
//! The writer and reader here are the only code that touches the bytes; every later stage
//! (labels, augmentation, features, training) reads sequences through [`SequenceReader`].

/// Lossless coding of the exact f32 depth (gradient prediction, byte planes).
/// `--shard auto`: a task's shard from its cluster engine's array index.
pub mod cluster;
pub mod depth_codec;
/// Errors with the file they concern.
pub mod error;
/// Offline dataset expansion with augmentations (the thesis scheme: originals + one copy per op).
pub mod expand;
/// Atomic file writes (temp file, fsync, rename).
pub mod fsio;
/// PNG encoding and decoding of RGB frames.
pub mod image;
/// Importers of real RGB-D data: NYU Depth V2 (labeled .mat, BTS, fast-depth) and RGB-D folders.
pub mod import;
/// `manifest.json`: config, seed, versions, per-sequence entries, splits by world.
pub mod manifest;
/// The custom (JSON) message types and the topic names.
pub mod messages;
/// Random-access reader of one sequence through the MCAP summary and message indexes.
pub mod reader;
/// Datasets as rosbag2 bags (`depthgen convert --to rosbag2`).
pub mod rosbag;
/// A small RGB canvas with a bitmap font and colour maps, for inspection pictures.
pub mod viz;
/// Writer of one sequence: Foxglove schemas, chunked and compressed, renamed when complete.
pub mod writer;

pub use error::DatasetError;
pub use manifest::{Manifest, SequenceEntry, Split};
pub use messages::{DroneState, Imu, Labels, Motors};
pub use reader::{Frame, SequenceReader};
pub use writer::{
    BackgroundCommits, ChunkCompression, DepthStorage, SequenceWriter, UnsyncedFile, WriterOptions,
};

/// Version of the dataset layout; bumped on any incompatible change. 2: the exact depth moved to
/// `/camera/depth_exact` (coded), `/camera/depth` became a 16UC1 preview.
pub const FORMAT_VERSION: u32 = 2;

/// The oldest layout the reader still reads (format 1: exact 32FC1 on `/camera/depth`).
pub const MIN_FORMAT_VERSION: u32 = 1;

/// File name of sequence `index` inside a dataset folder.
pub fn sequence_file_name(index: u32) -> String {
    format!("seq-{index:05}.mcap")
}

/// SplitMix64 finaliser: decorrelates seeds derived from (seed, index) for the generator and the
/// augmentation expansion alike.
pub fn mix_seed(seed: u64, salt: u64) -> u64 {
    let mut z = seed ^ salt.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}
