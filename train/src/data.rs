//! Training data: per-sequence inputs (cached features, or downsampled RGB for the scratch
//! baseline) and grid targets, history windows that never cross a sequence start, and batch
//! assembly.

use std::path::{Path, PathBuf};

use depthgen_datasets::{Labels, Manifest, SequenceReader, Split};
use depthgen_deploy::{CollisionModel, PinholeCamera};
use half::f16;
use half::slice::HalfFloatSliceExt;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;

use crate::model::SCRATCH_STRIDE;

/// Errors while loading training data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error(transparent)]
    Dataset(#[from] depthgen_datasets::DatasetError),
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn invalid(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Per-frame inputs of one sequence, frame-major.
#[derive(Debug, Clone)]
pub enum FrameInputs {
    /// Encoder features (T, C, h, w), stored as in the cache.
    F16(Vec<f16>),
    F32(Vec<f32>),
    /// RGB (T, 3, 8h, 8w), area-downsampled from the camera frame.
    Rgb(Vec<u8>),
}

/// One sequence ready for training.
#[derive(Debug, Clone)]
pub struct SequenceData {
    pub index: u32,
    /// The MCAP file, relative to the dataset folder.
    pub file: String,
    pub split: Split,
    pub times_ns: Vec<u64>,
    /// Targets (T, rows * cols), m.
    pub grids: Vec<f32>,
    /// Corridor distance label per frame, m.
    pub d_m: Vec<f32>,
    /// Corridor box per frame, px.
    pub boxes_px: Vec<[f64; 4]>,
    pub inputs: FrameInputs,
    /// Per frame and cell (T, rows * cols), whether the target cell holds a measured depth
    /// (false only on imported real data, for cells whose pixels all lack depth).
    pub measured: Vec<bool>,
    /// The frames are independent stills (imported data), not a flight: a history window
    /// repeats its one frame instead of reaching back in time.
    pub independent_frames: bool,
}

impl SequenceData {
    pub fn frames(&self) -> usize {
        self.times_ns.len()
    }

    /// The sequence's frame rate, Hz: one over the median interval between its frames (`None`
    /// for fewer than two frames or timestamps that do not advance).
    pub fn rate_hz(&self) -> Option<f64> {
        frame_rate_hz(&self.times_ns)
    }

    /// The history stride inside this sequence, frames: 0 (the frame repeated) for independent
    /// stills, else the window's stride at this sequence's frame rate.
    pub fn stride(&self, window: &HistoryWindow) -> usize {
        if self.independent_frames {
            0
        } else {
            window.stride_at(self.rate_hz())
        }
    }
}

/// One over the median interval of `times_ns`, Hz (`None` for fewer than two frames or a median
/// interval of zero).
pub fn frame_rate_hz(times_ns: &[u64]) -> Option<f64> {
    let mut intervals: Vec<u64> = times_ns
        .windows(2)
        .map(|w| w[1].saturating_sub(w[0]))
        .collect();
    if intervals.is_empty() {
        return None;
    }
    let mid = intervals.len() / 2;
    let (_, median, _) = intervals.select_nth_unstable(mid);
    (*median > 0).then(|| 1e9 / *median as f64)
}

/// The frames one sample sees: `frames` of them, oldest first, `stride` frames apart, or
/// `spacing_s` seconds apart at each sequence's (and the camera's) own rate, so recordings at 30
/// and 60 Hz give the model the same span of time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistoryWindow {
    pub frames: usize,
    pub stride: usize,
    pub spacing_s: Option<f64>,
}

impl HistoryWindow {
    /// The stride in frames at `rate_hz`: the spacing times the rate, rounded, at least 1 (the
    /// fixed stride without a spacing or a known rate).
    pub fn stride_at(&self, rate_hz: Option<f64>) -> usize {
        match (self.spacing_s, rate_hz) {
            (Some(spacing), Some(rate)) if (spacing * rate).is_finite() => {
                ((spacing * rate).round() as usize).max(1)
            }
            _ => self.stride,
        }
    }
}

/// The flying camera's ring of prepared frames (newest last): enough to serve one history
/// window, the first frame repeated until it is full. `fly`'s run perception and the bundle's
/// perception share it, so their windows are the training samples' windows.
#[derive(Debug, Clone)]
pub struct HistoryRing {
    frames: usize,
    stride: usize,
    ring: std::collections::VecDeque<Vec<f32>>,
}

impl HistoryRing {
    /// A ring for `frames` entries `stride` camera frames apart.
    pub fn new(frames: usize, stride: usize) -> Self {
        Self {
            frames: frames.max(1),
            stride: stride.max(1),
            ring: std::collections::VecDeque::new(),
        }
    }

    /// Adds the newest prepared frame and returns the window, oldest first, concatenated.
    pub fn push(&mut self, frame: Vec<f32>) -> Vec<f32> {
        let span = (self.frames - 1) * self.stride + 1;
        if self.ring.is_empty() {
            self.ring.extend(std::iter::repeat_n(frame, span));
        } else {
            self.ring.push_back(frame);
            while self.ring.len() > span {
                self.ring.pop_front();
            }
        }
        let mut window = Vec::with_capacity(self.frames * self.ring[0].len());
        for j in 0..self.frames {
            window.extend_from_slice(&self.ring[j * self.stride]);
        }
        window
    }
}

/// Where inputs come from.
#[derive(Debug, Clone)]
pub enum Source {
    /// `DIR/features/<id>/seq-NNNNN.safetensors`, tensor `features`.
    Features(PathBuf),
    /// The camera frames, downsampled to (8h, 8w).
    Rgb { feature_hw: (usize, usize) },
}

/// A loaded dataset: what the labels were made with, sequences, per-frame input shape (C, h, w).
#[derive(Debug, Clone)]
pub struct TrainData {
    pub camera: PinholeCamera,
    pub collision_model: CollisionModel,
    /// The dataset's generator seed and config hash (recorded in runs).
    pub data_seed: u64,
    pub data_config_hash: String,
    pub sequences: Vec<SequenceData>,
    /// Channels, rows, cols of one frame's input.
    pub frame_shape: (usize, usize, usize),
    pub grid: (usize, usize),
    /// Datasets joined after the first ([`join`]), e.g. recorded flights (`fly --record`).
    pub extra_data: Vec<DataIdentity>,
}

/// Which dataset a run also trained on: its folder, generator seed and config hash.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataIdentity {
    pub dir: String,
    pub seed: u64,
    pub config_hash: String,
}

/// Several loaded datasets as one (their sequences in the order given): they must agree on the
/// camera, the label model, the grid and the input shape, or the targets would mean different
/// things. The first one's identity stays the run's `data_*`; the others are `extra_data`.
pub fn join(mut datasets: Vec<(PathBuf, TrainData)>) -> Result<TrainData, DataError> {
    if datasets.is_empty() {
        return Err(invalid(Path::new("--data"), "no dataset given"));
    }
    let (_, mut joined) = datasets.remove(0);
    for (dir, data) in datasets {
        let manifest = dir.join("manifest.json");
        let differs = |what: &str| {
            invalid(
                &manifest,
                format!(
                    "{what} differs from the first --data's: datasets trained together must share it"
                ),
            )
        };
        if data.camera != joined.camera {
            return Err(differs("the camera"));
        }
        if data.collision_model != joined.collision_model {
            return Err(differs("the label model (collision_model)"));
        }
        if data.grid != joined.grid {
            return Err(differs("the grid size"));
        }
        if data.frame_shape != joined.frame_shape {
            return Err(differs("the input shape"));
        }
        joined.extra_data.push(DataIdentity {
            dir: dir.display().to_string(),
            seed: data.data_seed,
            config_hash: data.data_config_hash,
        });
        joined.sequences.extend(data.sequences);
    }
    Ok(joined)
}

/// True when `dir` holds a finished cache file: a folder left by a run that failed before its
/// first sequence is not a cache.
fn holds_cache_file(dir: &Path) -> bool {
    let Ok(files) = std::fs::read_dir(dir) else {
        return false;
    };
    files.flatten().any(|f| {
        let name = f.file_name();
        let name = name.to_string_lossy();
        name.starts_with("seq-") && name.ends_with(".safetensors")
    })
}

/// Finds the feature cache to train on: `id` when given, else the only one under `DIR/features`.
pub fn feature_dir(data: &Path, id: Option<&str>) -> Result<PathBuf, DataError> {
    let root = data.join("features");
    if let Some(id) = id {
        let dir = root.join(id);
        return if dir.is_dir() {
            Ok(dir)
        } else {
            Err(invalid(
                &dir,
                "no such feature cache (run `depthgen features` first)",
            ))
        };
    }
    let entries = std::fs::read_dir(&root).map_err(|_| {
        invalid(
            &root,
            "no feature cache: run `depthgen features DIR --encoder-weights W`, or train with --encoder scratch",
        )
    })?;
    let mut ids: Vec<PathBuf> = entries
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| holds_cache_file(p))
        .collect();
    ids.sort();
    match ids.len() {
        1 => Ok(ids.remove(0)),
        0 => Err(invalid(&root, "no feature cache in this folder")),
        _ => Err(invalid(
            &root,
            format!(
                "several feature caches ({}): pick one with --features ID",
                ids.iter()
                    .filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned()))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        )),
    }
}

/// Loads every sequence of the dataset in `dir` from `source`.
pub fn load(
    dir: &Path,
    source: &Source,
    mut progress: impl FnMut(u64),
) -> Result<TrainData, DataError> {
    let manifest = Manifest::read(&dir.join("manifest.json"))?;
    let mut sequences = Vec::with_capacity(manifest.sequences.len());
    let mut frame_shape = None;
    let mut grid = None;
    for entry in &manifest.sequences {
        let path = dir.join(&entry.file);
        let reader = entry.open_verified(dir)?;
        let labels = reader.labels()?;
        let times_ns: Vec<u64> = reader.frame_times_ns();
        if labels.len() != times_ns.len() {
            return Err(invalid(
                &path,
                format!("{} frames but {} labels", times_ns.len(), labels.len()),
            ));
        }
        let (grids, measured) = label_grids(&path, &labels, &mut grid)?;
        let (inputs, shape) = match source {
            Source::Features(fdir) => {
                let file = fdir.join(format!("seq-{:05}.safetensors", entry.record.index));
                read_features(&file, &entry.sha256, &times_ns)?
            }
            Source::Rgb { feature_hw } => (read_rgb(reader, &path, *feature_hw)?, {
                (
                    3,
                    feature_hw.0 * SCRATCH_STRIDE,
                    feature_hw.1 * SCRATCH_STRIDE,
                )
            }),
        };
        if *frame_shape.get_or_insert(shape) != shape {
            return Err(invalid(
                &path,
                "inputs of different shapes across sequences",
            ));
        }
        progress(times_ns.len() as u64);
        sequences.push(SequenceData {
            index: entry.record.index,
            file: entry.file.clone(),
            split: entry.split,
            d_m: labels.iter().map(|(_, l)| l.d_m as f32).collect(),
            boxes_px: labels.iter().map(|(_, l)| l.box_px).collect(),
            times_ns,
            grids,
            inputs,
            measured,
            independent_frames: entry.record.import.is_some(),
        });
    }
    let frame_shape = frame_shape
        .ok_or_else(|| invalid(&dir.join("manifest.json"), "dataset has no sequences"))?;
    Ok(TrainData {
        camera: manifest.camera,
        collision_model: manifest.collision_model,
        data_seed: manifest.seed,
        data_config_hash: manifest.config_hash,
        sequences,
        frame_shape,
        grid: grid.unwrap_or((4, 7)),
        extra_data: Vec::new(),
    })
}

/// One sequence's label grids and their measured masks, frame after frame (a label without
/// `grid_valid` is measured everywhere). `grid` is the dataset's grid size, set by its first
/// label: every label of every sequence must have it.
fn label_grids(
    path: &Path,
    labels: &[(u64, Labels)],
    grid: &mut Option<(usize, usize)>,
) -> Result<(Vec<f32>, Vec<bool>), DataError> {
    let mut grids = Vec::with_capacity(labels.len() * 28);
    let mut measured = Vec::with_capacity(labels.len() * 28);
    for (_, l) in labels {
        let g = (l.grid_rows as usize, l.grid_cols as usize);
        if *grid.get_or_insert(g) != g || l.grid_m.len() != g.0 * g.1 {
            return Err(invalid(path, "labels with different grid sizes"));
        }
        grids.extend_from_slice(&l.grid_m);
        match &l.grid_valid {
            Some(v) if v.len() == l.grid_m.len() => measured.extend_from_slice(v),
            Some(_) => {
                return Err(invalid(
                    path,
                    "labels whose grid_valid differs in size from grid_m",
                ));
            }
            None => measured.extend(std::iter::repeat_n(true, l.grid_m.len())),
        }
    }
    Ok((grids, measured))
}

fn read_features(
    file: &Path,
    source_sha256: &str,
    times_ns: &[u64],
) -> Result<(FrameInputs, (usize, usize, usize)), DataError> {
    let bytes = std::fs::read(file).map_err(|source| DataError::Io {
        path: file.to_path_buf(),
        source,
    })?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| invalid(file, format!("not a safetensors file: {e}")))?;
    check_feature_source(file, &bytes, &st, source_sha256, times_ns)?;
    let t = st.tensor("features").map_err(|_| {
        invalid(
            file,
            "no tensor `features` (cache made with --layers last?)",
        )
    })?;
    let &[frames, c, h, w] = t.shape() else {
        return Err(invalid(
            file,
            format!("features shape {:?}, expected (T, C, h, w)", t.shape()),
        ));
    };
    if frames != times_ns.len() {
        return Err(invalid(file, "feature count differs from the frame count"));
    }
    let inputs = decode_features(file, &t)?;
    check_finite_features(file, &inputs, c * h * w)?;
    Ok((inputs, (c, h, w)))
}

/// The cache was made from this version of the sequence (its recorded `source_sha256`) and
/// holds one feature per frame at the sequence's timestamps.
fn check_feature_source(
    file: &Path,
    bytes: &[u8],
    st: &safetensors::SafeTensors,
    source_sha256: &str,
    times_ns: &[u64],
) -> Result<(), DataError> {
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| invalid(file, format!("bad header: {e}")))?;
    let recorded = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get("source_sha256").cloned());
    if recorded.as_deref() != Some(source_sha256) {
        return Err(invalid(
            file,
            "features were made from another version of this sequence: rerun `depthgen features`",
        ));
    }
    let ts = st
        .tensor("timestamps_ns")
        .map_err(|_| invalid(file, "no tensor timestamps_ns"))?;
    let stamps: Vec<u64> = ts
        .data()
        .chunks_exact(8)
        .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")) as u64)
        .collect();
    if stamps != times_ns {
        return Err(invalid(file, "frame timestamps differ from the sequence's"));
    }
    Ok(())
}

/// The `features` tensor's values, kept in its dtype (F16 or F32).
fn decode_features(
    file: &Path,
    t: &safetensors::tensor::TensorView<'_>,
) -> Result<FrameInputs, DataError> {
    match t.dtype() {
        safetensors::Dtype::F16 => Ok(FrameInputs::F16(
            t.data()
                .chunks_exact(2)
                .map(|b| f16::from_le_bytes([b[0], b[1]]))
                .collect(),
        )),
        safetensors::Dtype::F32 => Ok(FrameInputs::F32(
            t.data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
        )),
        other => Err(invalid(
            file,
            format!("features dtype {other:?}, expected F16 or F32"),
        )),
    }
}

/// Every feature value finite; the error names the first bad value's frame.
fn check_finite_features(
    file: &Path,
    inputs: &FrameInputs,
    frame_len: usize,
) -> Result<(), DataError> {
    let non_finite = match inputs {
        FrameInputs::F16(v) => v.iter().position(|x| !x.is_finite()),
        FrameInputs::F32(v) => v.iter().position(|x| !x.is_finite()),
        FrameInputs::Rgb(_) => None,
    };
    match non_finite {
        Some(i) => Err(invalid(
            file,
            format!(
                "feature value {i} (frame {}) is not finite: rerun `depthgen features` with good weights",
                i / frame_len.max(1)
            ),
        )),
        None => Ok(()),
    }
}

fn read_rgb(
    mut reader: SequenceReader,
    path: &Path,
    feature_hw: (usize, usize),
) -> Result<FrameInputs, DataError> {
    let (oh, ow) = (feature_hw.0 * SCRATCH_STRIDE, feature_hw.1 * SCRATCH_STRIDE);
    let mut out = Vec::with_capacity(reader.len() * 3 * oh * ow);
    for k in 0..reader.len() {
        let (width, height, rgb) = reader.image(k)?;
        if rgb.len() != (width * height * 3) as usize {
            return Err(invalid(path, "frame size differs from its image"));
        }
        out.extend(resize_area_chw(
            &rgb,
            (height as usize, width as usize),
            (oh, ow),
        ));
    }
    Ok(FrameInputs::Rgb(out))
}

/// Area-average resize of interleaved RGB (h, w, 3) to planar (3, oh, ow), rounded.
pub fn resize_area_chw(rgb: &[u8], (h, w): (usize, usize), (oh, ow): (usize, usize)) -> Vec<u8> {
    let mut out = vec![0u8; 3 * oh * ow];
    let sy = h as f64 / oh as f64;
    let sx = w as f64 / ow as f64;
    // Source pixels and weights per output column, shared by all rows.
    let spans = |scale: f64, n: usize, len: usize| -> Vec<Vec<(usize, f64)>> {
        (0..n)
            .map(|o| {
                let (a, b) = (o as f64 * scale, (o + 1) as f64 * scale);
                let mut s = Vec::new();
                let mut i = a.floor() as usize;
                while (i as f64) < b && i < len {
                    let lo = a.max(i as f64);
                    let hi = b.min((i + 1) as f64);
                    if hi > lo {
                        s.push((i, (hi - lo) / scale));
                    }
                    i += 1;
                }
                s
            })
            .collect()
    };
    let rows = spans(sy, oh, h);
    let cols = spans(sx, ow, w);
    for (oy, rs) in rows.iter().enumerate() {
        for (ox, cs) in cols.iter().enumerate() {
            let mut acc = [0.0f64; 3];
            for &(y, wy) in rs {
                for &(x, wx) in cs {
                    let p = (y * w + x) * 3;
                    for ch in 0..3 {
                        acc[ch] += wy * wx * f64::from(rgb[p + ch]);
                    }
                }
            }
            for ch in 0..3 {
                out[ch * oh * ow + oy * ow + ox] = acc[ch].round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

/// A training sample: sequence slot and the index of its last frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sample {
    pub sequence: usize,
    pub frame: usize,
}

/// Frames of the window ending at `t`, oldest first: t - (H-1) s, ..., t.
pub fn window_frames(t: usize, history: usize, stride: usize) -> impl Iterator<Item = usize> {
    (0..history).map(move |j| t - (history - 1 - j) * stride)
}

/// Every window end of a sequence of `frames` frames: the first is (H-1) s, so no window reaches
/// before the sequence start.
pub fn window_ends(frames: usize, history: usize, stride: usize) -> std::ops::Range<usize> {
    let first = (history.max(1) - 1) * stride;
    first.min(frames)..frames
}

/// The samples of `split`.
pub fn samples(data: &TrainData, split: Split, window: &HistoryWindow) -> Vec<Sample> {
    data.sequences
        .iter()
        .enumerate()
        .filter(|(_, s)| s.split == split)
        .flat_map(|(i, s)| {
            window_ends(s.frames(), window.frames, s.stride(window)).map(move |t| Sample {
                sequence: i,
                frame: t,
            })
        })
        .collect()
}

/// True when `split` holds at least one sequence.
pub fn has_split(data: &TrainData, split: Split) -> bool {
    data.sequences.iter().any(|s| s.split == split)
}

/// ImageNet mean and std (the scratch encoder normalises like the real one).
/// ImageNet normalisation of RGB inputs (the scratch baseline's and the encoder's).
pub(crate) const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub(crate) const STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Inputs (B, H*C, h, w) and targets (B, rows*cols) of `batch`, row-major f32.
pub fn assemble(
    data: &TrainData,
    batch: &[Sample],
    window: &HistoryWindow,
) -> (Vec<f32>, Vec<f32>) {
    let history = window.frames;
    let (c, h, w) = data.frame_shape;
    let per_frame = c * h * w;
    let cells = data.grid.0 * data.grid.1;
    let mut x = vec![0.0f32; batch.len() * history * per_frame];
    // One sample's window a task: a batch of cached ViT-S features is 64 MB to convert or copy.
    x.par_chunks_mut(history * per_frame.max(1))
        .zip(batch)
        .for_each(|(inputs, s)| {
            let seq = &data.sequences[s.sequence];
            let frames = window_frames(s.frame, history, seq.stride(window));
            for (dst, f) in inputs.chunks_exact_mut(per_frame.max(1)).zip(frames) {
                let src = f * per_frame;
                match &seq.inputs {
                    FrameInputs::F16(v) => v[src..src + per_frame].convert_to_f32_slice(dst),
                    FrameInputs::F32(v) => dst.copy_from_slice(&v[src..src + per_frame]),
                    FrameInputs::Rgb(v) => {
                        let plane = h * w;
                        for ch in 0..3 {
                            let (m, sd) = (MEAN[ch], STD[ch]);
                            for (d, &p) in dst[ch * plane..(ch + 1) * plane]
                                .iter_mut()
                                .zip(&v[src + ch * plane..src + (ch + 1) * plane])
                            {
                                *d = (f32::from(p) / 255.0 - m) / sd;
                            }
                        }
                    }
                }
            }
        });
    let mut y = Vec::with_capacity(batch.len() * cells);
    for s in batch {
        let seq = &data.sequences[s.sequence];
        y.extend_from_slice(&seq.grids[s.frame * cells..(s.frame + 1) * cells]);
    }
    (x, y)
}

/// A random data set for benchmarks and tests: `sequences` sequences of `frames` frames with
/// uniform random features (C x h x w) and grids (0.3..9 m); the last sequence is the val split.
pub fn synthetic(
    sequences: usize,
    frames: usize,
    c: usize,
    hw: (usize, usize),
    seed: u64,
) -> TrainData {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let per_frame = c * hw.0 * hw.1;
    let seqs = (0..sequences)
        .map(|i| SequenceData {
            index: i as u32,
            file: format!("seq-{i:05}.mcap"),
            split: if i + 1 == sequences && sequences > 1 {
                Split::Val
            } else {
                Split::Train
            },
            times_ns: (0..frames as u64).map(|t| t * 16_666_667).collect(),
            grids: (0..frames * 28)
                .map(|_| rng.random_range(0.3f32..9.0))
                .collect(),
            d_m: (0..frames).map(|_| rng.random_range(0.3f32..9.0)).collect(),
            boxes_px: vec![[300.0, 150.0, 660.0, 390.0]; frames],
            inputs: FrameInputs::F32(
                (0..frames * per_frame)
                    .map(|_| rng.random_range(-1.0f32..1.0))
                    .collect(),
            ),
            measured: vec![true; frames * 28],
            independent_frames: false,
        })
        .collect();
    TrainData {
        camera: PinholeCamera {
            width: 960,
            height: 544,
            fx: 480.0,
            fy: 480.0,
            cx: 480.0,
            cy: 272.0,
        },
        collision_model: CollisionModel::default(),
        data_seed: seed,
        data_config_hash: "synthetic".into(),
        sequences: seqs,
        frame_shape: (c, hw.0, hw.1),
        grid: (4, 7),
        extra_data: Vec::new(),
    }
}
