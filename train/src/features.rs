//! The feature cache: every frame encoded once by the frozen encoder, one safetensors file per
//! sequence under `DIR/features/<encoder-id>/`. The id hashes the weights, the input size, the
//! layers, the version, the position interpolation and the preprocessing version, so a changed
//! setting never reuses stale features. Files are streamed (memory bounded by the batch), written
//! under a temporary name and renamed; a rerun keeps files whose recorded source checksum and
//! shape match.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use depthgen_datasets::{Manifest, SequenceReader};
use sha2::{Digest, Sha256};

use crate::encoder::{Compute, Encoder, EncoderConfig, EncoderError, Ops};
use crate::preprocess::{PREPROCESS_VERSION, preprocess};
use crate::safetensors_header::{self, Entry};

/// Which intermediate layers are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layers {
    /// The one nearest the output (the thesis' choice): tensor `features`.
    Last,
    /// All four: tensors `layer0`..`layer3`.
    All,
}

/// Storage precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F16,
    F32,
}

/// How to build the cache.
pub struct FeatureOptions {
    pub input: (usize, usize),
    pub layers: Layers,
    pub precision: Precision,
    /// Arithmetic of the encoder's matrix products (f16 for GPUs).
    pub compute: Compute,
    pub batch: usize,
    /// Only sequences with index % count == shard.
    pub shard: Option<(u32, u32)>,
    pub progress: Box<dyn Fn(u64) + Send + Sync>,
}

impl std::fmt::Debug for FeatureOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeatureOptions")
            .field("input", &self.input)
            .field("batch", &self.batch)
            .finish_non_exhaustive()
    }
}

/// Errors of the cache.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    #[error(transparent)]
    Encoder(#[from] EncoderError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error(transparent)]
    Dataset(#[from] depthgen_datasets::DatasetError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{0}")]
    Invalid(String),
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> FeatureError + '_ {
    move |source| FeatureError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The cache key: SHA-256 over the weight bytes and every setting that changes the features.
pub fn encoder_id(
    weights: &Path,
    cfg: &EncoderConfig,
    opts: &FeatureOptions,
) -> Result<String, FeatureError> {
    let mut hasher = Sha256::new();
    let mut file = File::open(weights).map_err(io(weights))?;
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf).map_err(io(weights))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    let settings = format!(
        "input={}x{} layers={:?} dtype={:?} version={:?} pos={:?} preprocess={PREPROCESS_VERSION}",
        opts.input.0, opts.input.1, opts.layers, opts.precision, cfg.version, cfg.pos_interp
    );
    hasher.update(settings.as_bytes());
    // f32 products add nothing, so caches made before the switch existed keep their ids.
    if opts.compute == Compute::F16 {
        hasher.update(b" compute=f16");
    }
    let digest = hasher.finalize();
    Ok(depthgen_datasets::fsio::hex(&digest[..8]))
}

/// What was written or kept.
#[derive(Debug, Clone, Default)]
pub struct FeatureReport {
    pub dir: PathBuf,
    pub encoder_id: String,
    pub written: usize,
    pub kept: usize,
    pub frames: u64,
}

/// Encodes every (shard's) sequence of the dataset in `dir`.
pub fn build_cache(
    dir: &Path,
    weights: &Path,
    cfg: EncoderConfig,
    opts: &FeatureOptions,
    device: &Device,
) -> Result<FeatureReport, FeatureError> {
    let manifest = Manifest::read(&dir.join("manifest.json"))?;
    let ops = Ops::for_device(device, opts.compute);
    let encoder = Encoder::load_with_ops(weights, cfg, device, ops)?;
    let id = encoder_id(weights, &cfg, opts)?;
    let out_dir = dir.join("features").join(&id);
    std::fs::create_dir_all(&out_dir).map_err(io(&out_dir))?;
    let _lock = depthgen_datasets::fsio::FolderLock::acquire(&out_dir)?;
    let mut report = FeatureReport {
        dir: out_dir.clone(),
        encoder_id: id.clone(),
        ..Default::default()
    };
    for entry in &manifest.sequences {
        let index = entry.record.index;
        if opts.shard.is_some_and(|(i, n)| index % n != i) {
            continue;
        }
        let path = out_dir.join(format!("seq-{index:05}.safetensors"));
        if cached_matches(&path, &entry.sha256, entry.record.frames) {
            report.kept += 1;
            (opts.progress)(u64::from(entry.record.frames));
            continue;
        }
        let mut reader = entry.open_verified(dir)?;
        let augmentation = entry
            .record
            .augmentation
            .as_ref()
            .map(|a| {
                format!(
                    "{}:{}:{}",
                    a.policy["op"].as_str().unwrap_or("?"),
                    a.copy,
                    a.source_index
                )
            })
            .unwrap_or_else(|| "none".into());
        let origin = FeatureOrigin {
            source_sha256: &entry.sha256,
            id: &id,
            augmentation: &augmentation,
        };
        encode_sequence(&encoder, &mut reader, &path, origin, opts, device)?;
        report.written += 1;
        report.frames += u64::from(entry.record.frames);
    }
    Ok(report)
}

/// True when `path` is a complete cache file for the source with this checksum and frame count.
fn cached_matches(path: &Path, source_sha256: &str, frames: u32) -> bool {
    let Ok(bytes) = std::fs::read(path) else {
        return false;
    };
    let Ok((_, meta)) = safetensors::SafeTensors::read_metadata(&bytes) else {
        return false;
    };
    let ok_meta = meta
        .metadata()
        .as_ref()
        .is_some_and(|m| m.get("source_sha256").map(String::as_str) == Some(source_sha256));
    let ok_shape = meta
        .tensors()
        .get("timestamps_ns")
        .is_some_and(|t| t.shape == vec![frames as usize]);
    ok_meta && ok_shape && safetensors::SafeTensors::deserialize(&bytes).is_ok()
}

/// Removes the files it holds when dropped, unless [`Temporaries::keep`] was called: a failed
/// (or panicking) sequence leaves no `.tmp` or `.part` file for a later run to trip over.
struct Temporaries {
    paths: Vec<PathBuf>,
}

impl Temporaries {
    fn keep(mut self) {
        self.paths.clear();
    }
}

impl Drop for Temporaries {
    fn drop(&mut self) {
        for p in &self.paths {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// Where a sequence's features come from: its source hash, the encoder id, the augmentation.
struct FeatureOrigin<'a> {
    source_sha256: &'a str,
    id: &'a str,
    augmentation: &'a str,
}

/// Encodes every frame of `reader` into the features file `path`: the safetensors header (shapes
/// known from the frame count), the time stamps, then the feature data streamed batch by batch;
/// written under a temporary name renamed into place.
fn encode_sequence(
    encoder: &Encoder,
    reader: &mut SequenceReader,
    path: &Path,
    origin: FeatureOrigin<'_>,
    opts: &FeatureOptions,
    device: &Device,
) -> Result<(), FeatureError> {
    let frames = reader.len();
    let names: Vec<String> = match opts.layers {
        Layers::Last => vec!["features".into()],
        Layers::All => (0..4).map(|i| format!("layer{i}")).collect(),
    };
    let head = features_header(encoder.dim(), frames, &names, &origin, opts);
    let tmp = depthgen_datasets::fsio::temp_path(path);
    let mut temporaries = Temporaries {
        paths: vec![tmp.clone()],
    };
    let file = depthgen_datasets::fsio::create_temp(&tmp).map_err(io(&tmp))?;
    let mut out = BufWriter::with_capacity(1 << 22, file);
    out.write_all(&head).map_err(io(&tmp))?;
    for t in reader.frame_times_ns() {
        out.write_all(&(t as i64).to_le_bytes()).map_err(io(&tmp))?;
    }
    // One data region per layer: with several layers, encode once per layer region is wasteful,
    // so features of all layers are buffered per batch and appended to per-layer temp files.
    let mut layer_files: Vec<(PathBuf, BufWriter<File>)> = Vec::new();
    for name in names.iter().skip(1) {
        let p = tmp.with_extension(format!("{name}.part"));
        temporaries.paths.push(p.clone());
        let f = depthgen_datasets::fsio::create_temp(&p).map_err(io(&p))?;
        layer_files.push((p, BufWriter::new(f)));
    }
    encode_batches(
        encoder,
        reader,
        opts,
        device,
        (&tmp, &mut out),
        &mut layer_files,
    )?;
    for (p, mut f) in layer_files {
        f.flush().map_err(io(&p))?;
        drop(f);
        let mut src = File::open(&p).map_err(io(&p))?;
        std::io::copy(&mut src, &mut out).map_err(io(&tmp))?;
        std::fs::remove_file(&p).map_err(io(&p))?;
    }
    out.flush().map_err(io(&tmp))?;
    out.into_inner()
        .map_err(|e| FeatureError::Io {
            path: tmp.clone(),
            source: e.into_error(),
        })?
        .sync_all()
        .map_err(io(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io(path))?;
    temporaries.keep();
    Ok(())
}

/// The safetensors header of a features file: time stamps, then one (frames, c, h, w) tensor
/// per layer, with the encoder id, source hash and settings as metadata.
fn features_header(
    c: usize,
    frames: usize,
    names: &[String],
    origin: &FeatureOrigin<'_>,
    opts: &FeatureOptions,
) -> Vec<u8> {
    let (ih, iw) = opts.input;
    let (h, w) = (ih / 14, iw / 14);
    let (dtype, width) = match opts.precision {
        Precision::F16 => ("F16", 2),
        Precision::F32 => ("F32", 4),
    };
    let per_frame = c * h * w * width;
    let mut entries = vec![Entry {
        name: "timestamps_ns",
        dtype: "I64",
        shape: vec![frames],
        bytes: frames * 8,
    }];
    entries.extend(names.iter().map(|name| Entry {
        name,
        dtype,
        shape: vec![frames, c, h, w],
        bytes: frames * per_frame,
    }));
    safetensors_header::encode(
        &entries,
        serde_json::json!({
            "encoder_id": origin.id,
            "source_sha256": origin.source_sha256,
            "augmentation": origin.augmentation,
            "input": format!("{ih}x{iw}"),
            "layers": names.join(","),
            "compute": opts.compute,
        }),
    )
}

/// Runs the encoder over every batch: a second thread reads, decodes and resizes the next batch
/// while the encoder runs this one. The first layer goes to `out`, the others to `layer_files`.
fn encode_batches(
    encoder: &Encoder,
    reader: &mut SequenceReader,
    opts: &FeatureOptions,
    device: &Device,
    (tmp, out): (&Path, &mut BufWriter<File>),
    layer_files: &mut [(PathBuf, BufWriter<File>)],
) -> Result<(), FeatureError> {
    let frames = reader.len();
    let layer_index: Vec<usize> = match opts.layers {
        Layers::Last => vec![3],
        Layers::All => vec![0, 1, 2, 3],
    };
    let step = opts.batch.max(1);
    let input = opts.input;
    std::thread::scope(|scope| -> Result<(), FeatureError> {
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<Tensor, FeatureError>>(1);
        scope.spawn(move || {
            for start in (0..frames).step_by(step) {
                let batch = read_batch(reader, start..(start + step).min(frames), input, device);
                let failed = batch.is_err();
                // A closed channel means the encoder side stopped: nothing more to read.
                if tx.send(batch).is_err() || failed {
                    return;
                }
            }
        });
        for batch in rx {
            let batch = batch?;
            let n = batch.dim(0)?;
            let layers = encoder.forward(&batch)?;
            for (slot, &li) in layer_index.iter().enumerate() {
                let bytes = tensor_bytes(&layers[li], opts.precision)?;
                if slot == 0 {
                    out.write_all(&bytes).map_err(io(tmp))?;
                } else {
                    layer_files[slot - 1].1.write_all(&bytes).map_err(io(tmp))?;
                }
            }
            (opts.progress)(n as u64);
        }
        Ok(())
    })
}

/// Frames `range` of `reader` as one preprocessed encoder batch (N, 3, h, w).
fn read_batch(
    reader: &mut SequenceReader,
    range: std::ops::Range<usize>,
    input: (usize, usize),
    device: &Device,
) -> Result<Tensor, FeatureError> {
    let inputs = range
        .map(|k| {
            let (width, height, rgb) = reader.image(k)?;
            Ok(preprocess(
                &rgb,
                (height as usize, width as usize),
                input,
                device,
            )?)
        })
        .collect::<Result<Vec<_>, FeatureError>>()?;
    Ok(Tensor::cat(&inputs, 0)?)
}

/// The little-endian bytes of a feature map; a non-finite value (NaN weights, an f16 overflow)
/// is an error rather than a cache that trains to NaN.
fn tensor_bytes(t: &Tensor, precision: Precision) -> Result<Vec<u8>, FeatureError> {
    let flat = t.flatten_all()?;
    let values = flat.to_vec1::<f32>()?;
    let limit = match precision {
        Precision::F32 => f32::MAX,
        Precision::F16 => f32::from(half::f16::MAX),
    };
    if let Some(v) = values.iter().find(|v| v.is_nan() || v.abs() > limit) {
        return Err(FeatureError::Invalid(format!(
            "the encoder produced {v}, not a finite {precision:?} feature value (check the weights; --dtype f32 if features exceed the f16 range)"
        )));
    }
    Ok(match precision {
        Precision::F32 => values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        Precision::F16 => flat
            .to_dtype(DType::F16)?
            .to_vec1::<half::f16>()?
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect(),
    })
}
