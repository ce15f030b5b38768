//! Offline expansion of a dataset with augmentations (thesis ch. 2.3.3): the originals plus, for
//! each op, `copies` augmented sequences whose images are re-drawn and whose every other topic
//! (depth, labels, state, ...) is carried over byte for byte; each augmented frame records its
//! parameters on `/augment`, and each manifest entry points back to its source.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use depthgen_augment::{AugmentParams, Policy, RgbImage};
use foxglove::messages::CompressedImage;
use prost::Message as _;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::fsio::sha256_file;
use crate::image::{PngLevel, decode_png_rgb, encode_png_rgb};
use crate::manifest::{AugmentationRecord, SEQUENCE_METADATA, SequenceRecord};
use crate::messages::topics;
use crate::{
    DatasetError, Manifest, SequenceEntry, SequenceReader, SequenceWriter, WriterOptions,
    sequence_file_name,
};

/// Topic of the per-frame augmentation parameters.
pub const AUGMENT_TOPIC: &str = "/augment";
const AUGMENT_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.AugmentParams","type":"object","description":"the op and the parameters this frame's image was made with","properties":{"op":{"type":"string"}}}"#;

/// When augmentation parameters are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Draw {
    /// Fresh parameters for every frame (the thesis).
    PerFrame,
    /// One draw for the whole sequence (a frame history sees one consistent augmentation).
    PerSequence,
}

impl Draw {
    fn name(self) -> &'static str {
        match self {
            Draw::PerFrame => "frame",
            Draw::PerSequence => "sequence",
        }
    }
}

/// What to expand with.
pub struct ExpandOptions {
    pub policies: Vec<Policy>,
    pub copies: u32,
    pub seed: u64,
    pub draw: Draw,
    pub png: PngLevel,
    pub writer: WriterOptions,
    /// Called with the number of newly written frames.
    pub progress: Box<dyn Fn(u64) + Send + Sync>,
}

impl std::fmt::Debug for ExpandOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ExpandOptions")
            .field("policies", &self.policies)
            .field("copies", &self.copies)
            .field("seed", &self.seed)
            .finish_non_exhaustive()
    }
}

/// Expands `src` into `out` (a new dataset folder); resumes from complete, matching files.
pub fn expand(src: &Path, out: &Path, opts: &ExpandOptions) -> Result<Manifest, DatasetError> {
    let source_manifest_path = src.join("manifest.json");
    let source = Manifest::read(&source_manifest_path)?;
    if source.augmentation.is_some() {
        return Err(DatasetError::invalid(
            &source_manifest_path,
            "already an augmented dataset: expand the original",
        ));
    }
    if opts.policies.is_empty() || opts.copies == 0 {
        return Err(DatasetError::invalid(
            out,
            "nothing to do: give at least one op and copies >= 1",
        ));
    }
    let same_folder = match (src.canonicalize(), out.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    };
    if same_folder {
        return Err(DatasetError::invalid(
            out,
            "--out is the source dataset: augmenting in place would replace its manifest; choose a new folder",
        ));
    }
    std::fs::create_dir_all(out).map_err(|e| DatasetError::io(out, e))?;
    let _lock = crate::fsio::FolderLock::acquire(out)?;
    let total_src = source.total_sequences;
    let per_source = opts.policies.len() as u32 * opts.copies;
    let mut entries = Vec::new();
    for entry in &source.sequences {
        let src_path = copy_original(src, out, entry)?;
        (opts.progress)(u64::from(entry.record.frames));
        entries.push(SequenceEntry::from_file(&out.join(&entry.file), total_src)?);
        for (p, policy) in opts.policies.iter().enumerate() {
            for copy in 0..opts.copies {
                let index =
                    total_src + entry.record.index * per_source + p as u32 * opts.copies + copy;
                let path = out.join(sequence_file_name(index));
                let copy_of = AugmentedCopy {
                    src_path: &src_path,
                    entry,
                    index,
                    record: augmentation_record(entry, policy, copy, opts),
                };
                copy_of.write_unless_done(&path, total_src, policy, opts)?;
                entries.push(SequenceEntry::from_file(&path, total_src)?);
            }
        }
    }
    let mut manifest = source.clone();
    manifest.sequences = entries;
    manifest.total_sequences = total_src * (1 + per_source);
    manifest.augmentation = Some(serde_json::json!({
        "policies": opts.policies,
        "copies": opts.copies,
        "seed": opts.seed,
        "draw": opts.draw.name(),
        "source_dataset": src.display().to_string(),
        "source_manifest_sha256": sha256_file(&source_manifest_path)?,
    }));
    manifest.finalize();
    manifest.write(&out.join("manifest.json"))?;
    Ok(manifest)
}

/// The original sequence `entry`, verified against its manifest, copied unchanged into `out`
/// unless an identical copy is there; returns the source's path.
fn copy_original(src: &Path, out: &Path, entry: &SequenceEntry) -> Result<PathBuf, DatasetError> {
    let src_path = src.join(&entry.file);
    let dst_path = out.join(&entry.file);
    // The source must be the file its manifest describes (size, hash, frames) before
    // anything is copied or augmented from it.
    drop(entry.open_verified(src)?);
    if !(dst_path.exists() && sha256_file(&dst_path)? == entry.sha256) {
        crate::fsio::copy_atomic(&src_path, &dst_path)?;
    }
    Ok(src_path)
}

/// What an augmented copy records of its making.
fn augmentation_record(
    entry: &SequenceEntry,
    policy: &Policy,
    copy: u32,
    opts: &ExpandOptions,
) -> AugmentationRecord {
    AugmentationRecord {
        policy: serde_json::to_value(policy).expect("policies serialise"),
        copy,
        seed: opts.seed,
        draw: opts.draw.name().to_string(),
        source_index: entry.record.index,
        source_file: entry.file.clone(),
        source_sha256: entry.sha256.clone(),
        source_split: entry.split,
    }
}

/// One augmented copy of a source sequence, with the record it must carry.
struct AugmentedCopy<'a> {
    src_path: &'a Path,
    entry: &'a SequenceEntry,
    index: u32,
    record: AugmentationRecord,
}

impl AugmentedCopy<'_> {
    /// Writes the copy to `path` unless a complete file with the same record is there.
    fn write_unless_done(
        &self,
        path: &Path,
        total_src: u32,
        policy: &Policy,
        opts: &ExpandOptions,
    ) -> Result<(), DatasetError> {
        let done = path.exists()
            && SequenceReader::verify(path).is_ok()
            && SequenceEntry::from_file(path, total_src).is_ok_and(|e| {
                e.record.augmentation.as_ref() == Some(&self.record) && e.record.index == self.index
            });
        if done {
            (opts.progress)(u64::from(self.entry.record.frames));
            return Ok(());
        }
        augment_sequence(
            self.src_path,
            path,
            &self.entry.record,
            self.index,
            policy,
            &self.record,
            opts,
        )
    }
}

/// Writes one augmented copy of `src_path`.
fn augment_sequence(
    src_path: &Path,
    path: &Path,
    source: &SequenceRecord,
    index: u32,
    policy: &Policy,
    augmentation: &AugmentationRecord,
    opts: &ExpandOptions,
) -> Result<(), DatasetError> {
    let reader = SequenceReader::open(src_path)?;
    let camera = reader.camera()?;
    let mut writer = SequenceWriter::create(path, &opts.writer)?;
    let augment_channel =
        writer.add_json_channel(AUGMENT_TOPIC, "depthgen.AugmentParams", AUGMENT_SCHEMA)?;
    let mut rng = ChaCha8Rng::seed_from_u64(crate::mix_seed(opts.seed, u64::from(index)));
    let once = policy.sample(&mut rng, camera.width, camera.height);
    let mut png = Vec::new();
    reader.for_each_message(|topic, time_ns, data| {
        if topic != topics::IMAGE {
            let channel = writer.channel_for_topic(topic).ok_or_else(|| {
                DatasetError::corrupt(src_path, format!("unexpected topic {topic}"))
            })?;
            return writer.write_raw(channel, time_ns, data);
        }
        let image =
            CompressedImage::decode(data).map_err(|e| DatasetError::corrupt(src_path, e))?;
        let (w, h, rgb) =
            decode_png_rgb(&image.data).map_err(|e| DatasetError::corrupt(src_path, e))?;
        let img = RgbImage::new(w, h, rgb).map_err(|e| DatasetError::corrupt(src_path, e))?;
        let params: AugmentParams = match opts.draw {
            Draw::PerFrame => policy.sample(&mut rng, w, h),
            Draw::PerSequence => once.clone(),
        };
        let out = params
            .apply(&img)
            .map_err(|e| DatasetError::invalid(src_path, e.to_string()))?;
        encode_png_rgb(&out.data, w, h, opts.png, &mut png)
            .map_err(|e| DatasetError::invalid(path, e.to_string()))?;
        writer.write_image(time_ns, &png)?;
        writer.write_json(augment_channel, time_ns, &params)?;
        (opts.progress)(1);
        Ok(())
    })?;
    let mut record = source.clone();
    record.index = index;
    record.augmentation = Some(augmentation.clone());
    // The source's metadata (config, seed, versions, scene) with the new record.
    let mut metadata: BTreeMap<String, String> =
        reader.metadata(SEQUENCE_METADATA)?.unwrap_or_default();
    metadata.insert(
        "record".to_string(),
        serde_json::to_string(&record).expect("records serialise"),
    );
    writer.finish(SEQUENCE_METADATA, metadata)?;
    Ok(())
}
