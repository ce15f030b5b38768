use std::collections::BTreeMap;
use std::path::Path;

use depthgen_deploy::PinholeCamera;
use serde::{Deserialize, Serialize};

use crate::fsio::{sha256_file, write_atomic};
use crate::{DatasetError, SequenceReader};

/// Name of the MCAP metadata record that holds a sequence's own entry.
pub const SEQUENCE_METADATA: &str = "depthgen.sequence";

/// Which part of the data a sequence (and so its world) belongs to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    /// Split of sequence `index` out of `total`: the last ~10% test, the ~10% before them val
    /// (at least one each from three sequences on). Each sequence flies its own world, so this
    /// splits by world, and it depends only on (index, total), never on sharding.
    pub fn of(index: u32, total: u32) -> Self {
        if total < 3 {
            return Self::Train;
        }
        let tenth = (f64::from(total) * 0.1).round().max(1.0) as u32;
        if index >= total - tenth {
            Self::Test
        } else if index >= total - 2 * tenth {
            Self::Val
        } else {
            Self::Train
        }
    }
}

/// A histogram over fixed lower bin edges: bin i counts [edges[i], edges[i+1]), the last bin
/// counts everything from the last edge up (so no infinity appears in JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Histogram {
    pub edges: Vec<f64>,
    pub counts: Vec<u64>,
}

impl Histogram {
    /// An empty histogram with one bin per lower edge.
    pub fn new(edges: &[f64]) -> Self {
        Self {
            edges: edges.to_vec(),
            counts: vec![0; edges.len()],
        }
    }

    /// Counts `value` (NaN is ignored; below the first edge goes to the first bin).
    pub fn add(&mut self, value: f64) {
        if value.is_nan() || self.counts.is_empty() {
            return;
        }
        let bin = self.edges[1..]
            .iter()
            .position(|&e| value < e)
            .unwrap_or(self.counts.len() - 1);
        self.counts[bin] += 1;
    }

    /// Adds another histogram with the same edges.
    pub fn merge(&mut self, other: &Self) {
        if self.edges == other.edges {
            for (a, b) in self.counts.iter_mut().zip(&other.counts) {
                *a += b;
            }
        }
    }

    /// Total count.
    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// True when the histogram is well formed: one count per edge, finite increasing edges.
    pub fn is_valid(&self) -> bool {
        self.edges.len() == self.counts.len()
            && self.edges.iter().all(|e| e.is_finite())
            && self.edges.windows(2).all(|w| w[0] < w[1])
    }
}

/// Per-sequence statistics used to judge the distance distribution.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceStats {
    /// Exact camera-to-nearest-surface distance per camera frame, m.
    pub clearance_m: Histogram,
    /// Smallest depth in each frame, m.
    pub min_depth_m: Histogram,
    /// Speed per camera frame, m/s.
    pub speed_mps: Histogram,
    /// The label d (minimum depth in the corridor) per frame, m.
    pub distance_m: Histogram,
    /// The label c (collision probability) per frame.
    pub collision_probability: Histogram,
    /// Smallest clearance of the flight, m (f64::MAX before any frame).
    pub clearance_min_m: f64,
    pub speed_max_mps: f64,
    /// Range of the label d, m (f64::MAX / 0 before any frame).
    pub distance_min_m: f64,
    pub distance_max_m: f64,
    /// Largest label c.
    pub collision_probability_max: f64,
}

/// Bin edges of the distance histograms, m.
pub const DISTANCE_EDGES: [f64; 12] =
    [0.0, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 9.99];
/// Bin edges of the collision probability histograms.
pub const PROBABILITY_EDGES: [f64; 10] = [0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45];
/// Bin edges of the speed histograms, m/s.
pub const SPEED_EDGES: [f64; 7] = [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0];

impl SequenceStats {
    /// Empty statistics with the standard edges.
    pub fn new() -> Self {
        Self {
            clearance_m: Histogram::new(&DISTANCE_EDGES),
            min_depth_m: Histogram::new(&DISTANCE_EDGES),
            speed_mps: Histogram::new(&SPEED_EDGES),
            distance_m: Histogram::new(&DISTANCE_EDGES),
            collision_probability: Histogram::new(&PROBABILITY_EDGES),
            clearance_min_m: f64::MAX,
            speed_max_mps: 0.0,
            distance_min_m: f64::MAX,
            distance_max_m: 0.0,
            collision_probability_max: 0.0,
        }
    }

    /// Adds statistics of another sequence.
    pub fn merge(&mut self, other: &Self) {
        self.clearance_m.merge(&other.clearance_m);
        self.min_depth_m.merge(&other.min_depth_m);
        self.speed_mps.merge(&other.speed_mps);
        self.distance_m.merge(&other.distance_m);
        self.collision_probability
            .merge(&other.collision_probability);
        self.clearance_min_m = self.clearance_min_m.min(other.clearance_min_m);
        self.speed_max_mps = self.speed_max_mps.max(other.speed_max_mps);
        self.distance_min_m = self.distance_min_m.min(other.distance_min_m);
        self.distance_max_m = self.distance_max_m.max(other.distance_max_m);
        self.collision_probability_max = self
            .collision_probability_max
            .max(other.collision_probability_max);
    }

    /// Counts one frame's label d and c.
    pub fn add_labels(&mut self, d_m: f64, c: f64) {
        self.distance_m.add(d_m);
        self.collision_probability.add(c);
        self.distance_min_m = self.distance_min_m.min(d_m);
        self.distance_max_m = self.distance_max_m.max(d_m);
        self.collision_probability_max = self.collision_probability_max.max(c);
    }
}

impl SequenceStats {
    /// True when every histogram is well formed.
    pub fn is_valid(&self) -> bool {
        [
            &self.clearance_m,
            &self.min_depth_m,
            &self.speed_mps,
            &self.distance_m,
            &self.collision_probability,
        ]
        .iter()
        .all(|h| h.is_valid())
    }
}

impl Default for SequenceStats {
    fn default() -> Self {
        Self::new()
    }
}

/// What the generator knows about one flight; stored in the MCAP itself (metadata record
/// [`SEQUENCE_METADATA`]) so resume and merge can rebuild the manifest from the files alone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceRecord {
    pub index: u32,
    pub world_seed: u64,
    pub family: String,
    pub frames: u32,
    pub duration_s: f64,
    /// The flight ended when the drone touched something.
    pub ended_by_contact: bool,
    pub contact_time_s: Option<f64>,
    /// Name of the geom the drone touched.
    pub contact_geom: Option<String>,
    pub stats: SequenceStats,
    /// Hash of the generator config the sequence was made with (resume refuses stale files).
    pub config_hash: String,
    /// Present on sequences made by `depthgen augment` from another sequence.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augmentation: Option<AugmentationRecord>,
    /// Present on sequences made by `depthgen import` from real RGB-D data: format, scene,
    /// official split, source frames and files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub import: Option<crate::import::ImportRecord>,
}

/// How an augmented sequence was made, and from what.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentationRecord {
    /// The op (blur, erase, jitter, gray) and its policy parameters.
    pub policy: serde_json::Value,
    /// Which copy of this op (0-based).
    pub copy: u32,
    pub seed: u64,
    /// "frame": parameters drawn per frame (thesis); "sequence": once per sequence.
    pub draw: String,
    pub source_index: u32,
    pub source_file: String,
    pub source_sha256: String,
    /// The source's split: augmented copies stay with their world.
    pub source_split: Split,
}

/// One sequence in the manifest: its record plus file name, size and checksum.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceEntry {
    pub file: String,
    pub sha256: String,
    pub bytes: u64,
    pub split: Split,
    #[serde(flatten)]
    pub record: SequenceRecord,
}

impl SequenceEntry {
    /// Builds the entry of a finished sequence file: reads its record, hashes its bytes.
    pub fn from_file(path: &Path, total_sequences: u32) -> Result<Self, DatasetError> {
        Self::from_file_named(path, crate::fsio::file_name(path), total_sequences)
    }

    /// [`SequenceEntry::from_file`] for bytes still under a temporary name: the entry is for
    /// `file`, the name the bytes at `path` will be renamed to.
    pub fn from_file_named(
        path: &Path,
        file: String,
        total_sequences: u32,
    ) -> Result<Self, DatasetError> {
        let reader = SequenceReader::open(path)?;
        let metadata = reader.metadata(SEQUENCE_METADATA)?.ok_or_else(|| {
            DatasetError::corrupt(path, format!("no {SEQUENCE_METADATA} metadata"))
        })?;
        let json = metadata
            .get("record")
            .ok_or_else(|| DatasetError::corrupt(path, "metadata has no record"))?;
        let record: SequenceRecord =
            serde_json::from_str(json).map_err(|source| DatasetError::Json {
                path: path.to_path_buf(),
                source,
            })?;
        if record.frames as usize != reader.len() {
            return Err(DatasetError::corrupt(
                path,
                format!(
                    "record says {} frames, file holds {}",
                    record.frames,
                    reader.len()
                ),
            ));
        }
        drop(reader);
        let bytes = std::fs::metadata(path)
            .map_err(|e| DatasetError::io(path, e))?
            .len();
        Ok(Self::new(
            file,
            sha256_file(path)?,
            bytes,
            record,
            total_sequences,
        ))
    }

    /// The entry of the sequence `unsynced` holds, to be renamed to `file`: its hash and size
    /// were taken as it was written, so the file is not read again.
    pub fn written(
        file: String,
        unsynced: &crate::UnsyncedFile,
        record: SequenceRecord,
        total_sequences: u32,
    ) -> Self {
        let sha256 = unsynced.sha256().to_string();
        Self::new(file, sha256, unsynced.bytes(), record, total_sequences)
    }

    /// The entry of `file` with its hash and size: the split comes from the record, or from
    /// the index.
    fn new(
        file: String,
        sha256: String,
        bytes: u64,
        record: SequenceRecord,
        total_sequences: u32,
    ) -> Self {
        Self {
            file,
            sha256,
            bytes,
            split: match (&record.augmentation, &record.import) {
                (Some(a), _) => a.source_split,
                (None, Some(i)) => i.split,
                (None, None) => Split::of(record.index, total_sequences),
            },
            record,
        }
    }
}

impl SequenceEntry {
    /// Opens this entry's file in the dataset folder `dir` after checking it is the file the
    /// manifest promises: its size, its SHA-256 (one pass over the bytes) and its frame count.
    /// A sequence swapped for another valid MCAP is an error naming the file.
    pub fn open_verified(&self, dir: &Path) -> Result<SequenceReader, DatasetError> {
        let path = dir.join(&self.file);
        let bytes = std::fs::metadata(&path)
            .map_err(|e| DatasetError::io(&path, e))?
            .len();
        if bytes != self.bytes {
            return Err(DatasetError::invalid(
                &path,
                format!("{bytes} bytes, the manifest says {}", self.bytes),
            ));
        }
        if sha256_file(&path)? != self.sha256 {
            return Err(DatasetError::invalid(
                &path,
                "its SHA-256 differs from the manifest's: not the file the manifest describes",
            ));
        }
        let reader = SequenceReader::open(&path)?;
        if reader.len() != self.record.frames as usize {
            return Err(DatasetError::invalid(
                &path,
                format!(
                    "{} frames, the manifest says {}",
                    reader.len(),
                    self.record.frames
                ),
            ));
        }
        Ok(reader)
    }
}

impl SequenceStats {
    /// The statistics a sequence file itself gives: speed and clearance from `/drone/state`, d
    /// and c from `/labels`, one value per camera frame (the depth maps' minimum is not read,
    /// so `min_depth_m` stays empty).
    pub fn from_sequence(reader: &SequenceReader) -> Result<Self, DatasetError> {
        let mut stats = Self::new();
        for (_, state) in reader.states()? {
            let speed = state.v.iter().map(|v| v * v).sum::<f64>().sqrt();
            stats.speed_mps.add(speed);
            stats.speed_max_mps = stats.speed_max_mps.max(speed);
            stats.clearance_m.add(state.camera_clearance_m);
            stats.clearance_min_m = stats.clearance_min_m.min(state.camera_clearance_m);
        }
        for (_, labels) in reader.labels()? {
            stats.add_labels(labels.d_m, labels.c);
        }
        Ok(stats)
    }
}

/// Which part of a sharded run a manifest covers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    /// True when sequence `index` belongs to this shard (round robin).
    pub fn contains(&self, sequence: u32) -> bool {
        sequence % self.count == self.index
    }

    /// Manifest file name of this shard.
    pub fn manifest_name(&self) -> String {
        format!("manifest.shard-{}-of-{}.json", self.index, self.count)
    }
}

/// Indices of the sequences in each split.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Splits {
    pub train: Vec<u32>,
    pub val: Vec<u32>,
    pub test: Vec<u32>,
}

/// `manifest.json` of a dataset (or of one shard of it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    /// depthgen, MuJoCo and format library versions that made the data.
    pub versions: BTreeMap<String, String>,
    pub seed: u64,
    /// The full, resolved generator config.
    pub config: serde_json::Value,
    pub config_hash: String,
    pub camera: PinholeCamera,
    /// The corridor and collision-probability parameters the labels were made with.
    pub collision_model: depthgen_deploy::CollisionModel,
    /// The decoder's depth bins over the label range (K = 8), m.
    pub bins_m: Vec<f64>,
    /// Present only on a shard's manifest.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub total_sequences: u32,
    pub sequences: Vec<SequenceEntry>,
    pub splits: Splits,
    pub stats: SequenceStats,
    /// Present on datasets made by `depthgen augment`: ops, copies, seed, source dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augmentation: Option<serde_json::Value>,
}

impl Manifest {
    /// Sorts entries and derives splits and totals from them.
    pub fn finalize(&mut self) {
        self.sequences.sort_by_key(|s| s.record.index);
        let mut splits = Splits::default();
        let mut stats = SequenceStats::new();
        for s in &self.sequences {
            match s.split {
                Split::Train => splits.train.push(s.record.index),
                Split::Val => splits.val.push(s.record.index),
                Split::Test => splits.test.push(s.record.index),
            }
            stats.merge(&s.record.stats);
        }
        self.splits = splits;
        self.stats = stats;
    }

    /// Reads a manifest.
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
        let manifest: Self =
            serde_json::from_slice(&bytes).map_err(|source| DatasetError::Json {
                path: path.to_path_buf(),
                source,
            })?;
        if !(crate::MIN_FORMAT_VERSION..=crate::FORMAT_VERSION).contains(&manifest.format_version) {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "format_version {} is not supported (expected {} to {})",
                    manifest.format_version,
                    crate::MIN_FORMAT_VERSION,
                    crate::FORMAT_VERSION
                ),
            ));
        }
        manifest
            .check()
            .map_err(|what| DatasetError::invalid(path, what))?;
        Ok(manifest)
    }

    /// Checks what later code trusts: file names are plain names (no separators, no `..`),
    /// checksums are SHA-256 hex, indices and files are unique, the camera and bins are usable.
    pub fn check(&self) -> Result<(), String> {
        let mut indices = std::collections::BTreeSet::new();
        let mut files = std::collections::BTreeSet::new();
        for (i, s) in self.sequences.iter().enumerate() {
            let entry = format!("sequences[{i}]");
            if !crate::fsio::is_plain_file_name(&s.file) {
                return Err(format!(
                    "{entry}.file = {:?}: expected a plain file name in the dataset folder (no separators, no ..)",
                    s.file
                ));
            }
            if !is_sha256_hex(&s.sha256) {
                return Err(format!(
                    "{entry}.sha256 = {:?}: expected 64 lowercase hex digits",
                    s.sha256
                ));
            }
            if let Some(a) = &s.record.augmentation
                && !crate::fsio::is_plain_file_name(&a.source_file)
            {
                return Err(format!(
                    "{entry}.augmentation.source_file = {:?}: expected a plain file name",
                    a.source_file
                ));
            }
            if !indices.insert(s.record.index) {
                return Err(format!(
                    "{entry}.index = {}: the index appears twice",
                    s.record.index
                ));
            }
            if !files.insert(s.file.as_str()) {
                return Err(format!(
                    "{entry}.file = {:?}: the file appears twice",
                    s.file
                ));
            }
            if !s.record.stats.is_valid() {
                return Err(format!(
                    "{entry}.stats: a histogram whose edges and counts differ in length or whose edges do not increase"
                ));
            }
            if s.record.frames == 0
                || !(s.record.duration_s.is_finite() && s.record.duration_s > 0.0)
            {
                return Err(format!(
                    "{entry}: frames {} and duration_s {}: expected a positive count and a finite positive duration",
                    s.record.frames, s.record.duration_s
                ));
            }
        }
        if !self.stats.is_valid() {
            return Err("stats: a histogram whose edges and counts differ in length or whose edges do not increase".into());
        }
        if let Some(shard) = self.shard
            && (shard.count == 0 || shard.index >= shard.count)
        {
            return Err(format!(
                "shard {}/{}: expected index < count",
                shard.index, shard.count
            ));
        }
        let c = &self.camera;
        if !c.has_valid_intrinsics() {
            return Err(format!(
                "camera {c:?}: expected a positive size and finite intrinsics with fx, fy > 0"
            ));
        }
        let bins_ok = depthgen_deploy::collision::bins_are_valid(&self.bins_m);
        if !bins_ok {
            return Err(format!(
                "bins_m {:?}: expected finite, positive, increasing depths",
                self.bins_m
            ));
        }
        self.collision_model
            .validate()
            .map_err(|e| format!("collision_model: {e}"))
    }

    /// Writes the manifest atomically as pretty JSON.
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let mut bytes = serde_json::to_vec_pretty(self).map_err(|source| DatasetError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        bytes.push(b'\n');
        write_atomic(path, &bytes)
    }
}

/// The settings where two JSON configs differ, as `key.path: old -> new` lines (at most `limit`;
/// a last line says how many more), so a refusal can say which setting changed.
pub fn json_differences(
    old: &serde_json::Value,
    new: &serde_json::Value,
    limit: usize,
) -> Vec<String> {
    fn walk(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
        use serde_json::Value;
        match (a, b) {
            (Value::Object(x), Value::Object(y)) => {
                let keys: std::collections::BTreeSet<&String> = x.keys().chain(y.keys()).collect();
                for k in keys {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    match (x.get(k), y.get(k)) {
                        (Some(va), Some(vb)) => walk(&key, va, vb, out),
                        (Some(va), None) => out.push(format!("{key}: {va} -> (absent)")),
                        (None, Some(vb)) => out.push(format!("{key}: (absent) -> {vb}")),
                        (None, None) => {}
                    }
                }
            }
            _ if a != b => out.push(format!("{prefix}: {a} -> {b}")),
            _ => {}
        }
    }
    let mut out = Vec::new();
    walk("", old, new, &mut out);
    if out.len() > limit {
        let more = out.len() - limit;
        out.truncate(limit);
        out.push(format!("... and {more} more"));
    }
    out
}

/// True for 64 lowercase hex digits.
fn is_sha256_hex(s: &str) -> bool {
    s.len() == 64
        && s.bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_hold_out_the_last_worlds() {
        let splits: Vec<Split> = (0..10).map(|i| Split::of(i, 10)).collect();
        assert_eq!(splits[..8], [Split::Train; 8]);
        assert_eq!(splits[8], Split::Val);
        assert_eq!(splits[9], Split::Test);
        assert_eq!(Split::of(0, 2), Split::Train);
        assert_eq!(Split::of(2, 3), Split::Test);
        assert_eq!(Split::of(1, 3), Split::Val);
    }

    #[test]
    fn histogram_bins_by_edges() {
        let mut h = Histogram::new(&[0.0, 1.0, 2.0]);
        for v in [0.5, 1.0, 1.5, 7.0, f64::INFINITY, f64::NAN, -1.0] {
            h.add(v);
        }
        assert_eq!(h.counts, vec![2, 2, 2]);
    }
}
