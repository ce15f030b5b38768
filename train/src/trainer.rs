//! The training loop and the run folder.
//!
//! `runs/NAME/` holds `config.json` (the run's config, dataset identity, versions),
//! `weights.safetensors` (the model, names in [`crate::model`]; metadata: config, epoch),
//! `checkpoint.safetensors` (weights plus AdamW moments `m.<name>` / `v.<name>` and step: what
//! `--resume` reads), `metrics.jsonl` (one line per epoch) and `curves.png`. Every file is
//! written under a temporary name and renamed. Shuffling is drawn from (seed, epoch) alone, so
//! a resumed run repeats an uninterrupted one exactly.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::activation::{log_softmax, relu};
use burn::tensor::{Device, Int, Tensor, TensorData};
use depthgen_datasets::{Split, fsio};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use crate::data::{self, HistoryWindow, Sample, TrainData};
use crate::metrics::{BANDS_M, GridMetrics, MetricsAccumulator, cells_in_box};
use crate::model::{
    DecoderKind, DepthModel, EncoderKind, ModelShape, SCRATCH_CHANNELS, bins_tensor, expected_depth,
};
use crate::optim::{self, AdamW, AdamWConfig, NamedTensor, Schedule};
use crate::safetensors_header::{self, Entry};
use depthgen_plot::{self as plot, Axis, LineChart, Panel, Series};

/// Training losses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossKind {
    /// L1 on the grid (thesis).
    L1,
    /// L1 weighted by the inverse frequency of the target's distance band (thesis' imbalance remedy).
    WeightedL1,
    /// Cross-entropy on the target's nearest bin plus L1.
    CeL1,
    /// Safety-weighted L1: an over-estimate (the missed obstacle) costs [`SAFE_OVER_WEIGHT`]
    /// times an under-estimate, and cells nearer than [`SAFE_NEAR_M`] count
    /// [`SAFE_NEAR_WEIGHT`] times (see [`safe_l1`]).
    SafeL1,
    /// L1 on the log depth, |ln p - ln t|: the relative error, so a near cell read 3x too far
    /// costs as much as a far one (plain L1 weighs a metre at 8 m as a metre at 0.5 m, and the
    /// missed-obstacle count is relative).
    LogL1,
}

/// `safe-l1`: the cost of predicting a depth beyond the truth, per metre, relative to short of it.
pub const SAFE_OVER_WEIGHT: f32 = 4.0;
/// `safe-l1`: the weight of a cell whose true depth is below [`SAFE_NEAR_M`].
pub const SAFE_NEAR_WEIGHT: f32 = 2.0;
/// `safe-l1`: what counts as near, m.
pub const SAFE_NEAR_M: f32 = 3.0;

impl std::str::FromStr for LossKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "l1" => Ok(Self::L1),
            "weighted-l1" => Ok(Self::WeightedL1),
            "ce-l1" => Ok(Self::CeL1),
            "safe-l1" => Ok(Self::SafeL1),
            "log-l1" => Ok(Self::LogL1),
            other => Err(format!(
                "unknown loss {other:?}: expected l1, weighted-l1, ce-l1, safe-l1 or log-l1"
            )),
        }
    }
}

/// Everything a run is made with; stored in `config.json` and in the weights' metadata.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub encoder: EncoderKind,
    /// Feature cache id under `DIR/features/` (cached encoder only; None: the only one).
    pub features: Option<String>,
    /// Feature grid h x w for the scratch encoder (266x476 input / 14 = 19 x 34).
    pub scratch_feature_hw: (usize, usize),
    pub decoder: DecoderKind,
    pub history: usize,
    pub stride: usize,
    /// The time between the history's frames, s: each sequence's stride is this times its frame
    /// rate (generated data at 60 Hz and recorded flights at 30 Hz then span the same time, and
    /// the flying camera's rate sets the ring's); None: `stride` frames everywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub history_spacing_s: Option<f64>,
    /// Scratch encoder: the history's frames stacked on the input channels and encoded together
    /// ([`ModelShape::fused_history`]).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fuse_history: bool,
    /// Scratch encoder: its output channels ([`ModelShape::scratch_channels`]); the capacity
    /// lever beside the input's resolution.
    #[serde(
        default = "crate::model::default_scratch_channels",
        skip_serializing_if = "crate::model::is_default_scratch_channels"
    )]
    pub scratch_channels: usize,
    pub bins: usize,
    pub loss: LossKind,
    pub lr: f64,
    pub adamw: AdamWConfig,
    pub schedule: Schedule,
    pub warmup_steps: u64,
    /// Clip the global gradient norm to this value.
    pub clip_norm: Option<f64>,
    pub batch: usize,
    pub epochs: usize,
    pub seed: u64,
    /// Use at most this many training samples per epoch (a fixed, seeded subset); None: all.
    pub max_train_samples: Option<usize>,
    /// The share of that subset drawn from windows whose target frame's corridor distance is
    /// under `near_m` (as many as there are); None: a uniform draw. The recipe's own flights
    /// hold few near frames (4-7% under 1 m against the generator's 29%), and the near
    /// obstacle is the one a missed cell crashes into.
    #[serde(default)]
    pub near_share: Option<f64>,
    /// The corridor distance under which a window counts as near, m.
    #[serde(default = "default_near_m")]
    pub near_m: f64,
}

/// The default `near_m`: the "within 1 m" band of missed cells.
pub const DEFAULT_NEAR_M: f64 = 1.0;

fn default_near_m() -> f64 {
    DEFAULT_NEAR_M
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            encoder: EncoderKind::Cached,
            features: None,
            scratch_feature_hw: (19, 34),
            decoder: DecoderKind::Depthwise,
            history: 4,
            stride: 1,
            history_spacing_s: None,
            fuse_history: false,
            scratch_channels: SCRATCH_CHANNELS,
            bins: 8,
            loss: LossKind::L1,
            lr: 3e-4,
            adamw: AdamWConfig::default(),
            schedule: Schedule::Constant,
            warmup_steps: 0,
            clip_norm: None,
            batch: 16,
            epochs: 10,
            seed: 0,
            max_train_samples: None,
            near_share: None,
            near_m: DEFAULT_NEAR_M,
        }
    }
}

/// Errors of training and evaluation.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error(transparent)]
    Dataset(#[from] depthgen_datasets::DatasetError),
    #[error(transparent)]
    Plot(#[from] depthgen_plot::PlotError),
    #[error("{path}: {message}")]
    Run { path: PathBuf, message: String },
    #[error("invalid setting: {0}")]
    Config(String),
}

fn run_error(path: &Path, message: impl Into<String>) -> TrainError {
    TrainError::Run {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// One line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub step: u64,
    pub lr: f64,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    pub val_mae_m: Option<f64>,
    /// MAE of the constant-mean baseline on the same validation samples.
    pub val_baseline_mae_m: Option<f64>,
    pub train_samples_per_s: f64,
    pub seconds: f64,
}

/// Progress events of [`train`].
#[derive(Debug, Clone, Copy)]
pub enum Progress {
    Epoch {
        epoch: usize,
        steps: u64,
    },
    Step {
        loss: f64,
    },
    EpochDone {
        epoch: usize,
        train_loss: f64,
        val_loss: Option<f64>,
    },
}

/// Options of one [`train`] call that are not part of the run's identity.
#[derive(Debug, Clone, Default)]
pub struct TrainOptions {
    pub resume: bool,
    /// Train (and validate) on the GPU: burn's wgpu backend, needs the `wgpu` feature.
    pub gpu: bool,
    /// Stop after this many epochs of this call (tests interrupt a run with it).
    pub stop_after_epochs: Option<usize>,
    /// Start from this run's weights instead of the seeded ones (fine-tuning, e.g. a DAgger
    /// round on recorded flights); its model shape and bins must equal this run's.
    pub init: Option<PathBuf>,
}

/// The result of a training call.
#[derive(Debug, Clone)]
pub struct TrainReport {
    pub run_dir: PathBuf,
    pub epochs_done: usize,
    pub history: Vec<EpochMetrics>,
    pub parameters: usize,
}

/// The model's shape for `cfg` on `data`.
pub fn model_shape(cfg: &TrainConfig, data: &TrainData) -> ModelShape {
    let (c, h, w) = data.frame_shape;
    let feature_hw = match cfg.encoder {
        EncoderKind::Cached => (h, w),
        EncoderKind::Scratch => cfg.scratch_feature_hw,
    };
    ModelShape {
        decoder: cfg.decoder,
        encoder: cfg.encoder,
        history: cfg.history,
        feature_channels: c,
        feature_hw,
        bins: cfg.bins,
        grid: data.grid,
        fused_history: cfg.fuse_history,
        scratch_channels: cfg.scratch_channels,
    }
}

/// Where `load_data` reads inputs for `cfg`.
pub fn data_source(cfg: &TrainConfig, dir: &Path) -> Result<data::Source, TrainError> {
    Ok(match cfg.encoder {
        EncoderKind::Cached => {
            data::Source::Features(data::feature_dir(dir, cfg.features.as_deref())?)
        }
        EncoderKind::Scratch => data::Source::Rgb {
            feature_hw: cfg.scratch_feature_hw,
        },
    })
}

/// The longest time between the history's frames, s (a 4-frame window then reaches 6 s back).
pub const MAX_HISTORY_SPACING_S: f64 = 2.0;

impl TrainConfig {
    /// The history window the run's samples and its ring in flight use.
    pub fn history_window(&self) -> HistoryWindow {
        HistoryWindow {
            frames: self.history,
            stride: self.stride,
            spacing_s: self.history_spacing_s,
        }
    }
}

/// The bins b_k over the label range of the dataset (ARCHITECTURE.md "Model": 0.01 .. 10 m).
pub fn bins_m(cfg: &TrainConfig, data: &TrainData) -> Vec<f64> {
    let m = &data.collision_model;
    depthgen_deploy::collision::depth_bins(cfg.bins, m.min_depth_m, m.max_depth_m)
}

/// Range-checks every setting before any data is read.
pub fn validate(cfg: &TrainConfig) -> Result<(), TrainError> {
    let bad = |m: &str| Err(TrainError::Config(m.to_string()));
    if cfg.history == 0 {
        return bad("--history must be at least 1");
    }
    if cfg.stride == 0 {
        return bad("--stride must be at least 1");
    }
    if cfg
        .history_spacing_s
        .is_some_and(|s| !(s > 0.0 && s <= MAX_HISTORY_SPACING_S))
    {
        return bad("--history-spacing: expected (0, 2] s between the history's frames");
    }
    if cfg.bins < 2 {
        return bad("--bins must be at least 2");
    }
    if cfg.fuse_history && cfg.encoder != EncoderKind::Scratch {
        return bad(
            "--fuse-history needs --encoder scratch (cached features come one frame at a time)",
        );
    }
    if !crate::model::scratch_channels_ok(cfg.scratch_channels) {
        return bad("--scratch-channels: expected a multiple of 4 in 16..=512");
    }
    if cfg.scratch_channels != SCRATCH_CHANNELS && cfg.encoder != EncoderKind::Scratch {
        return bad("--scratch-channels needs --encoder scratch");
    }
    if !(1..=65_536).contains(&cfg.batch) {
        return bad("--batch: expected 1..=65536 windows");
    }
    if !(cfg.lr > 0.0 && cfg.lr.is_finite()) {
        return bad("--lr must be a positive number");
    }
    if cfg.clip_norm.is_some_and(|c| !(c > 0.0 && c.is_finite())) {
        return bad("--clip-norm must be a positive number");
    }
    if cfg.epochs == 0 {
        return bad("--epochs must be at least 1");
    }
    if cfg.max_train_samples == Some(0) {
        return bad("--max-train-samples must be at least 1 (leave it out to use every window)");
    }
    if let Some(share) = cfg.near_share {
        if !(0.0..=1.0).contains(&share) {
            return bad("--near-share must be in 0..=1");
        }
        if cfg.max_train_samples.is_none() {
            return bad("--near-share needs --max-train-samples (the subset it shapes)");
        }
    }
    if !(cfg.near_m > 0.0 && cfg.near_m <= 100.0) {
        return bad("--near-m must be in (0, 100] m");
    }
    if !(cfg.adamw.weight_decay >= 0.0 && cfg.adamw.weight_decay.is_finite()) {
        return bad("--weight-decay must be a finite number >= 0");
    }
    if !(cfg.adamw.eps > 0.0 && cfg.adamw.eps.is_finite()) {
        return bad("--eps must be a positive number");
    }
    // The update runs in f32: a learning rate or eps that is 0 there does nothing.
    if (cfg.lr as f32) == 0.0 || (cfg.adamw.eps as f32) == 0.0 {
        return bad("--lr and --eps must be representable in f32 (>= 1e-38)");
    }
    Ok(())
}

/// Per-cell mean of the measured training targets: the constant-mean baseline (a cell never
/// measured takes the mean of all its targets).
pub fn constant_baseline(data: &TrainData, samples: &[Sample]) -> Vec<f32> {
    let cells = data.grid.0 * data.grid.1;
    let (mut sum, mut all) = (vec![0.0f64; cells], vec![0.0f64; cells]);
    let mut n = vec![0u64; cells];
    for s in samples {
        let seq = &data.sequences[s.sequence];
        let g = &seq.grids[s.frame * cells..][..cells];
        let measured = &seq.measured[s.frame * cells..][..cells];
        for c in 0..cells {
            all[c] += f64::from(g[c]);
            if measured[c] {
                sum[c] += f64::from(g[c]);
                n[c] += 1;
            }
        }
    }
    let total = samples.len().max(1) as f64;
    (0..cells)
        .map(|c| match n[c] {
            0 => (all[c] / total) as f32,
            k => (sum[c] / k as f64) as f32,
        })
        .collect()
}

/// Inverse-frequency weights of the distance bands over the training targets (mean weight 1).
pub fn band_weights(data: &TrainData, samples: &[Sample]) -> [f32; 4] {
    let cells = data.grid.0 * data.grid.1;
    let mut counts = [0u64; 4];
    for s in samples {
        let seq = &data.sequences[s.sequence];
        let measured = &seq.measured[s.frame * cells..][..cells];
        for (&t, _) in seq.grids[s.frame * cells..][..cells]
            .iter()
            .zip(measured)
            .filter(|(_, m)| **m)
        {
            counts[band_of(t)] += 1;
        }
    }
    let total: u64 = counts.iter().sum();
    let present = counts.iter().filter(|&&c| c > 0).count().max(1);
    let mut w = [0.0f32; 4];
    for b in 0..4 {
        if counts[b] > 0 {
            w[b] = (total as f64 / (present as f64 * counts[b] as f64)) as f32;
        }
    }
    w
}

fn band_of(t: f32) -> usize {
    BANDS_M
        .iter()
        .position(|&(lo, hi)| t >= lo && t < hi)
        .unwrap_or(BANDS_M.len() - 1)
}

/// Index of the bin nearest to `t` in log space.
pub fn nearest_bin(t: f32, bins_m: &[f64]) -> usize {
    let lt = f64::from(t.max(1e-6)).ln();
    let mut best = (0, f64::INFINITY);
    for (k, &b) in bins_m.iter().enumerate() {
        let d = (b.ln() - lt).abs();
        if d < best.1 {
            best = (k, d);
        }
    }
    best.0
}

/// Builds the model's input tensor (B, H*C, h, w) on `device`.
pub fn input_tensor(
    data: &TrainData,
    x: Vec<f32>,
    batch: usize,
    history: usize,
    device: &Device,
) -> Tensor<4> {
    let (c, h, w) = data.frame_shape;
    Tensor::from_data(TensorData::new(x, [batch, history * c, h, w]), device)
}

/// What the loss needs besides predictions and targets.
#[derive(Debug, Clone, Copy)]
pub struct LossInputs<'a> {
    pub kind: LossKind,
    /// The bins on the device the loss runs on.
    pub bins: &'a Tensor<1>,
    pub bins_m: &'a [f64],
    pub band_weights: [f32; 4],
}

/// One optimisation step on `batch`: forward, loss, backward, clipping, AdamW. Returns the
/// updated model and the batch loss.
#[allow(clippy::too_many_arguments)]
pub fn train_step(
    model: DepthModel,
    adamw: &mut AdamW,
    data: &TrainData,
    batch: &[Sample],
    cfg: &TrainConfig,
    li: &LossInputs<'_>,
    lr: f64,
    device: &Device,
) -> Result<(DepthModel, f64), TrainError> {
    let (x, y) = data::assemble(data, batch, &cfg.history_window());
    let input = input_tensor(data, x, batch.len(), cfg.history, device);
    let mask = loss_mask(data, batch, device);
    let (loss, _) = batch_loss(&model, input, &y, mask.as_ref(), li, device);
    let loss_value = f64::from(loss.clone().into_scalar::<f32>());
    if !loss_value.is_finite() {
        return Err(TrainError::Config(format!(
            "loss became {loss_value} at step {}: lower --lr or set --clip-norm",
            adamw.step
        )));
    }
    let mut grads = GradientsParams::from_grads(loss.backward(), &model);
    let scale = match cfg.clip_norm {
        Some(max) => {
            let norm = optim::grad_norm(&model, &grads);
            if norm > max { max / (norm + 1e-6) } else { 1.0 }
        }
        None => 1.0,
    };
    Ok((adamw.step(model, &mut grads, lr, scale), loss_value))
}

/// The cells of a batch the loss counts (1) and leaves out (0: not measured, an import's
/// `grid_valid`), with their count; `None` when every cell counts (every generated frame), so
/// those losses stay a plain mean, bit for bit.
fn loss_mask(data: &TrainData, batch: &[Sample], device: &Device) -> Option<(Tensor<3>, f32)> {
    let (rows, cols) = data.grid;
    let cells = rows * cols;
    let mut mask = Vec::with_capacity(batch.len() * cells);
    for s in batch {
        let seq = &data.sequences[s.sequence];
        mask.extend(
            seq.measured[s.frame * cells..][..cells]
                .iter()
                .map(|&m| f32::from(u8::from(m))),
        );
    }
    let counted = mask.iter().sum::<f32>();
    (counted < mask.len() as f32).then(|| {
        let m = Tensor::<3>::from_data(TensorData::new(mask, [batch.len(), rows, cols]), device);
        (m, counted.max(1.0))
    })
}

/// The mean of per-cell losses over the counted cells ([`loss_mask`]).
fn masked_mean(per_cell: Tensor<3>, mask: Option<&(Tensor<3>, f32)>) -> Tensor<1> {
    match mask {
        None => per_cell.mean(),
        Some((m, counted)) => (per_cell * m.clone()).sum().div_scalar(*counted),
    }
}

/// The batch loss over the measured cells and the predicted grid.
fn batch_loss(
    model: &DepthModel,
    input: Tensor<4>,
    target: &[f32],
    mask: Option<&(Tensor<3>, f32)>,
    li: &LossInputs<'_>,
    device: &Device,
) -> (Tensor<1>, Tensor<3>) {
    let logits = model.logits(input);
    let [b, k, rows, cols] = logits.dims();
    let pred = expected_depth(logits.clone(), li.bins);
    let t = Tensor::<3>::from_data(TensorData::new(target.to_vec(), [b, rows, cols]), device);
    let abs = (pred.clone() - t).abs();
    let loss = match li.kind {
        LossKind::L1 => masked_mean(abs, mask),
        LossKind::WeightedL1 => {
            let w: Vec<f32> = target
                .iter()
                .map(|&v| li.band_weights[band_of(v)])
                .collect();
            let w = Tensor::<3>::from_data(TensorData::new(w, [b, rows, cols]), device);
            masked_mean(abs * w, mask)
        }
        LossKind::CeL1 => {
            let idx: Vec<i64> = target
                .iter()
                .map(|&v| nearest_bin(v, li.bins_m) as i64)
                .collect();
            let idx = Tensor::<4, Int>::from_data(TensorData::new(idx, [b, 1, rows, cols]), device);
            let logp = log_softmax(logits, 1);
            let ce: Tensor<3> = logp.gather(1, idx).neg().reshape([b, rows, cols]);
            let _ = k;
            masked_mean(abs, mask) + masked_mean(ce, mask)
        }
        LossKind::SafeL1 => masked_mean(safe_l1_per_cell(pred.clone(), target, device), mask),
        LossKind::LogL1 => masked_mean(log_l1_per_cell(pred.clone(), target, device), mask),
    };
    (loss, pred)
}

/// The safety-weighted L1 over a (B, rows, cols) grid: the mean of
/// w_near(t) (k relu(p - t) + relu(t - p)), k = [`SAFE_OVER_WEIGHT`], w_near(t) =
/// [`SAFE_NEAR_WEIGHT`] for t < [`SAFE_NEAR_M`], else 1. Piecewise linear in p; its gradient is
/// w_near k above the truth and -w_near below it.
pub fn safe_l1(pred: Tensor<3>, target: &[f32], device: &Device) -> Tensor<1> {
    safe_l1_per_cell(pred, target, device).mean()
}

/// [`safe_l1`] per cell, before the mean.
fn safe_l1_per_cell(pred: Tensor<3>, target: &[f32], device: &Device) -> Tensor<3> {
    let dims = pred.dims();
    let t = Tensor::<3>::from_data(TensorData::new(target.to_vec(), dims), device);
    let near: Vec<f32> = target
        .iter()
        .map(|&v| {
            if v < SAFE_NEAR_M {
                SAFE_NEAR_WEIGHT
            } else {
                1.0
            }
        })
        .collect();
    let near = Tensor::<3>::from_data(TensorData::new(near, dims), device);
    let over = relu(pred.clone() - t.clone()).mul_scalar(SAFE_OVER_WEIGHT);
    let under = relu(t - pred);
    (over + under) * near
}

/// The log-depth L1 over a (B, rows, cols) grid: the mean of |ln p - ln t|. The expected depth p
/// is a convex combination of positive bins and the labels are clipped to the bins' range, so
/// both logs are finite.
pub fn log_l1(pred: Tensor<3>, target: &[f32], device: &Device) -> Tensor<1> {
    log_l1_per_cell(pred, target, device).mean()
}

/// [`log_l1`] per cell, before the mean.
fn log_l1_per_cell(pred: Tensor<3>, target: &[f32], device: &Device) -> Tensor<3> {
    let dims = pred.dims();
    let log_t: Vec<f32> = target
        .iter()
        .map(|&v| v.max(f32::MIN_POSITIVE).ln())
        .collect();
    let log_t = Tensor::<3>::from_data(TensorData::new(log_t, dims), device);
    (pred.clamp_min(f32::MIN_POSITIVE).log() - log_t).abs()
}

fn tensor_values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("f32 after convert")
}

/// Loss, metrics and baseline metrics of `model` over `samples` (eval mode).
#[derive(Debug, Clone)]
pub struct Evaluation {
    pub loss: f64,
    pub metrics: GridMetrics,
    pub baseline: GridMetrics,
    /// Predicted grids, sample-major.
    pub predictions: Vec<f32>,
}

#[allow(clippy::too_many_arguments)]
fn evaluate_samples(
    model: &DepthModel,
    data: &TrainData,
    samples: &[Sample],
    cfg: &TrainConfig,
    li: &LossInputs<'_>,
    baseline: &[f32],
    device: &Device,
) -> Evaluation {
    let cells = data.grid.0 * data.grid.1;
    let camera = &data.camera;
    let mut acc = MetricsAccumulator::new(cells);
    let mut base = MetricsAccumulator::new(cells);
    let mut loss_sum = 0.0;
    let mut predictions = Vec::with_capacity(samples.len() * cells);
    for chunk in samples.chunks(cfg.batch.max(1)) {
        let (x, y) = data::assemble(data, chunk, &cfg.history_window());
        let input = input_tensor(data, x, chunk.len(), cfg.history, device);
        let mask = loss_mask(data, chunk, device);
        let (loss, pred) = batch_loss(model, input, &y, mask.as_ref(), li, device);
        loss_sum += f64::from(loss.into_scalar::<f32>()) * chunk.len() as f64;
        let pred = tensor_values(pred);
        for (i, s) in chunk.iter().enumerate() {
            let seq = &data.sequences[s.sequence];
            let box_cells = cells_in_box(
                seq.boxes_px[s.frame],
                data.grid,
                (camera.width, camera.height),
            );
            let p = &pred[i * cells..][..cells];
            let t = &y[i * cells..][..cells];
            let measured = &seq.measured[s.frame * cells..][..cells];
            acc.add_measured(p, t, measured, seq.d_m[s.frame], &box_cells);
            base.add_measured(baseline, t, measured, seq.d_m[s.frame], &box_cells);
        }
        predictions.extend_from_slice(&pred);
    }
    Evaluation {
        loss: loss_sum / samples.len().max(1) as f64,
        metrics: acc.finish(),
        baseline: base.finish(),
        predictions,
    }
}

/// Versions recorded in every artefact.
pub fn versions() -> BTreeMap<String, String> {
    BTreeMap::from([
        (
            "depthgen".to_string(),
            env!("CARGO_PKG_VERSION").to_string(),
        ),
        ("burn".to_string(), "0.22.1".to_string()),
    ])
}

/// Writes F32 tensors as safetensors with a sorted header (tensors by name, metadata by key), so
/// equal weights give equal bytes.
pub fn write_safetensors(
    path: &Path,
    tensors: &BTreeMap<String, NamedTensor>,
    metadata: &BTreeMap<String, String>,
) -> Result<(), TrainError> {
    let entries: Vec<Entry<'_>> = tensors
        .iter()
        .map(|(name, t)| Entry {
            name,
            dtype: "F32",
            shape: t.shape.clone(),
            bytes: 4 * t.values.len(),
        })
        .collect();
    let mut out = safetensors_header::encode(&entries, serde_json::json!(metadata));
    for t in tensors.values() {
        out.extend(t.values.iter().flat_map(|v| v.to_le_bytes()));
    }
    fsio::write_atomic(path, &out)?;
    Ok(())
}

/// Tensors by name.
pub type NamedTensors = BTreeMap<String, NamedTensor>;

/// Reads every F32 tensor and the metadata of a safetensors file.
pub fn read_safetensors(
    path: &Path,
) -> Result<(NamedTensors, BTreeMap<String, String>), TrainError> {
    let bytes = std::fs::read(path).map_err(|e| run_error(path, format!("reading: {e}")))?;
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| run_error(path, format!("not a safetensors file: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| run_error(path, format!("bad header: {e}")))?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != safetensors::Dtype::F32 {
            return Err(run_error(
                path,
                format!("tensor {name} is {:?}, expected F32", view.dtype()),
            ));
        }
        out.insert(
            name,
            NamedTensor {
                shape: view.shape().to_vec(),
                values: view
                    .data()
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            },
        );
    }
    let metadata = meta
        .metadata()
        .as_ref()
        .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect())
        .unwrap_or_default();
    Ok((out, metadata))
}

/// `config.json` of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunConfig {
    pub config: TrainConfig,
    pub shape: ModelShape,
    pub bins_m: Vec<f64>,
    pub data_dir: String,
    /// The dataset's generator seed and config hash: a run is tied to the data it saw.
    pub data_seed: u64,
    pub data_config_hash: String,
    /// Datasets trained on beside `data_dir` (`train --data A --data B`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub extra_data: Vec<data::DataIdentity>,
    /// The run whose weights this one started from (`train --init RUN`, fine-tuning).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init: Option<InitFrom>,
    pub parameters: usize,
    pub versions: BTreeMap<String, String>,
    /// The baseline is named in every output.
    pub baseline: bool,
}

/// The weights a fine-tuned run started from: the run folder and its weights' SHA-256.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitFrom {
    pub run: String,
    pub weights_sha256: String,
}

/// Loads a run's model (eval mode) from `weights.safetensors`.
pub fn load_run(run_dir: &Path, device: &Device) -> Result<(RunConfig, DepthModel), TrainError> {
    let cfg_path = run_dir.join("config.json");
    let text = std::fs::read_to_string(&cfg_path)
        .map_err(|e| run_error(&cfg_path, format!("reading run config: {e}")))?;
    let rc: RunConfig = serde_json::from_str(&text)
        .map_err(|e| run_error(&cfg_path, format!("not a run config: {e}")))?;
    rc.shape.check().map_err(|e| run_error(&cfg_path, e))?;
    let weights = run_dir.join("weights.safetensors");
    let (tensors, _) = read_safetensors(&weights)?;
    let model = DepthModel::new(device, &rc.shape);
    let model = optim::load_named(model, &tensors).map_err(|e| run_error(&weights, e))?;
    Ok((rc, model.valid()))
}

/// The device training runs on: burn Flex (CPU), or wgpu's default adapter (the high-power GPU;
/// `CUBECL_WGPU_DEFAULT_DEVICE` overrides it, e.g. `Cpu` for Mesa's lavapipe).
pub fn training_device(gpu: bool) -> Result<Device, TrainError> {
    if !gpu {
        return Ok(Device::flex());
    }
    #[cfg(feature = "wgpu")]
    {
        Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
    }
    #[cfg(not(feature = "wgpu"))]
    {
        Err(TrainError::Config(
            "--device gpu: this binary was built without GPU training; rebuild with `--features wgpu`"
                .into(),
        ))
    }
}

/// Trains (or resumes) the run in `run_dir` on the dataset in `data_dir`: set-up (samples,
/// bins, loss inputs, the fresh or resumed state), then one epoch at a time, each ending in a
/// checkpoint.
pub fn train(
    cfg: &TrainConfig,
    data_dir: &Path,
    data: &TrainData,
    run_dir: &Path,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<TrainReport, TrainError> {
    validate(cfg)?;
    let device = training_device(opts.gpu)?;
    let ad = device.clone().autodiff();
    let shape = model_shape(cfg, data);
    let bins_m = bins_m(cfg, data);
    let bins = bins_tensor(&bins_m, &ad);
    let bins_eval = bins_tensor(&bins_m, &device);
    let train_samples = training_samples(cfg, data)?;
    let val_samples = data::samples(data, Split::Val, &cfg.history_window());
    let baseline = constant_baseline(data, &train_samples);
    let li = LossInputs {
        kind: cfg.loss,
        bins: &bins,
        bins_m: &bins_m,
        band_weights: band_weights(data, &train_samples),
    };
    std::fs::create_dir_all(run_dir)
        .map_err(|e| run_error(run_dir, format!("creating run folder: {e}")))?;
    let model = DepthModel::seeded(&ad, &shape, cfg.seed);
    let parameters = optim::trainable_count(&model);
    let mut run_config = new_run_config(cfg, (data_dir, data), shape, &bins_m, parameters);
    let model = match &opts.init {
        Some(init) => {
            let (model, from) = init_from_run(model, init, &run_config)?;
            run_config.init = Some(from);
            model
        }
        None => model,
    };
    let (mut model, mut adamw, mut history, start_epoch) =
        fresh_or_resumed(cfg, run_dir, opts.resume, &run_config, model, &device)?;
    fsio::write_atomic(
        &run_dir.join("config.json"),
        &serde_json::to_vec_pretty(&run_config).expect("config serialises"),
    )?;
    let steps_per_epoch = train_samples.len().div_ceil(cfg.batch) as u64;
    let ctx = EpochContext {
        cfg,
        data,
        train_samples: &train_samples,
        val_samples: &val_samples,
        li: &li,
        li_eval: &LossInputs {
            bins: &bins_eval,
            ..li
        },
        baseline: &baseline,
        device: &device,
        ad: &ad,
        steps_per_epoch,
        total_steps: steps_per_epoch * cfg.epochs as u64,
    };
    let saved = SavedRun {
        run_dir,
        run_config: &run_config,
    };
    let epochs = (start_epoch, &mut history);
    model = train_epochs(&ctx, model, &mut adamw, epochs, &saved, opts, progress)?;
    // A finished run resumed: its files are written again from the checkpoint (the same
    // bytes), so a damaged weights.safetensors is repaired, never left as it is.
    if start_epoch >= cfg.epochs && start_epoch > 0 {
        save_checkpoint(run_dir, &run_config, &model, &adamw, start_epoch, &history)?;
    }
    Ok(TrainReport {
        run_dir: run_dir.to_path_buf(),
        epochs_done: history.len(),
        history,
        parameters,
    })
}

/// Where a run's checkpoints go and the config they record.
struct SavedRun<'a> {
    run_dir: &'a Path,
    run_config: &'a RunConfig,
}

/// The epochs from `start_epoch` to the config's count (or `opts.stop_after_epochs` of them),
/// each checkpointed and appended to `history`.
fn train_epochs(
    ctx: &EpochContext<'_>,
    mut model: DepthModel,
    adamw: &mut AdamW,
    (start_epoch, history): (usize, &mut Vec<EpochMetrics>),
    saved: &SavedRun<'_>,
    opts: &TrainOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<DepthModel, TrainError> {
    for (epochs_this_call, epoch) in (start_epoch..ctx.cfg.epochs).enumerate() {
        if opts
            .stop_after_epochs
            .is_some_and(|n| epochs_this_call >= n)
        {
            break;
        }
        let line;
        (model, line) = run_epoch(ctx, model, adamw, epoch, progress)?;
        let (train_loss, val_loss) = (line.train_loss, line.val_loss);
        history.push(line);
        save_checkpoint(
            saved.run_dir,
            saved.run_config,
            &model,
            adamw,
            epoch + 1,
            history,
        )?;
        progress(Progress::EpochDone {
            epoch,
            train_loss,
            val_loss,
        });
    }
    Ok(model)
}

/// `model` with the weights of the run in `init`, whose shape and bins must equal `run`'s.
fn init_from_run(
    model: DepthModel,
    init: &Path,
    run: &RunConfig,
) -> Result<(DepthModel, InitFrom), TrainError> {
    let cfg_path = init.join("config.json");
    let text = std::fs::read_to_string(&cfg_path)
        .map_err(|e| run_error(&cfg_path, format!("--init: reading the run config: {e}")))?;
    let old: RunConfig = serde_json::from_str(&text)
        .map_err(|e| run_error(&cfg_path, format!("--init: not a run config: {e}")))?;
    if old.shape != run.shape || old.bins_m != run.bins_m {
        let as_json = |c: &RunConfig| serde_json::json!({"shape": c.shape, "bins_m": c.bins_m});
        let differences =
            depthgen_datasets::manifest::json_differences(&as_json(&old), &as_json(run), 8);
        return Err(run_error(
            &cfg_path,
            format!(
                "--init: that run's model differs from this one ({}); fine-tune with the same encoder, decoder, history and bins",
                differences.join(", ")
            ),
        ));
    }
    let weights = init.join("weights.safetensors");
    let (tensors, _) = read_safetensors(&weights)?;
    let model = optim::load_named(model, &tensors).map_err(|e| run_error(&weights, e))?;
    let from = InitFrom {
        run: init.display().to_string(),
        weights_sha256: fsio::sha256_file(&weights)?,
    };
    Ok((model, from))
}

/// The run's `config.json`: settings, model shape, bins, the dataset it trains on, versions.
fn new_run_config(
    cfg: &TrainConfig,
    (data_dir, data): (&Path, &TrainData),
    shape: ModelShape,
    bins_m: &[f64],
    parameters: usize,
) -> RunConfig {
    RunConfig {
        config: cfg.clone(),
        shape,
        bins_m: bins_m.to_vec(),
        data_dir: data_dir.display().to_string(),
        data_seed: data.data_seed,
        data_config_hash: data.data_config_hash.clone(),
        extra_data: data.extra_data.clone(),
        init: None,
        parameters,
        versions: versions(),
        baseline: cfg.encoder == EncoderKind::Scratch,
    }
}

/// The training windows, at most `max_train_samples` of them (a seeded subset, in order).
fn training_samples(cfg: &TrainConfig, data: &TrainData) -> Result<Vec<Sample>, TrainError> {
    let mut train_samples = data::samples(data, Split::Train, &cfg.history_window());
    if train_samples.is_empty() {
        return Err(TrainError::Config(format!(
            "no training windows: the train split has no sequence longer than its history window ({} frames, {})",
            cfg.history,
            match cfg.history_spacing_s {
                Some(s) => format!("{s} s apart"),
                None => format!("{} apart", cfg.stride),
            }
        )));
    }
    if let Some(max) = cfg.max_train_samples
        && max < train_samples.len()
    {
        let mut rng =
            rand_chacha::ChaCha8Rng::seed_from_u64(depthgen_datasets::mix_seed(cfg.seed, 0x5a3b));
        train_samples.shuffle(&mut rng);
        train_samples = match cfg.near_share {
            Some(share) => near_first_subset(train_samples, max, share, |s| {
                data.sequences[s.sequence]
                    .d_m
                    .get(s.frame)
                    .is_some_and(|&d| d < cfg.near_m as f32)
            }),
            None => train_samples.into_iter().take(max).collect(),
        };
        train_samples.sort_by_key(|s| (s.sequence, s.frame));
    }
    Ok(train_samples)
}

/// `max` of the shuffled `samples`: round(`share` x `max`) of those `is_near` (all of them when
/// fewer), the rest from the others (topped up with near ones when those run short), each part
/// in the shuffled order.
fn near_first_subset(
    samples: Vec<Sample>,
    max: usize,
    share: f64,
    is_near: impl Fn(&Sample) -> bool,
) -> Vec<Sample> {
    let (near, far): (Vec<Sample>, Vec<Sample>) = samples.into_iter().partition(|s| is_near(s));
    let near_wanted = ((share * max as f64).round() as usize).min(near.len());
    let far_taken = (max - near_wanted).min(far.len());
    let near_taken = (max - far_taken).min(near.len());
    near.into_iter()
        .take(near_taken)
        .chain(far.into_iter().take(far_taken))
        .collect()
}

/// The fresh state (`model`, a new optimiser, epoch 0), or with `resume` the run's checkpoint,
/// which must have been made with the same settings. A checkpoint without `resume` is refused.
fn fresh_or_resumed(
    cfg: &TrainConfig,
    run_dir: &Path,
    resume: bool,
    run_config: &RunConfig,
    model: DepthModel,
    device: &Device,
) -> Result<(DepthModel, AdamW, Vec<EpochMetrics>, usize), TrainError> {
    let ckpt_path = run_dir.join("checkpoint.safetensors");
    if !ckpt_path.exists() {
        return Ok((model, AdamW::new(cfg.adamw), Vec::new(), 0));
    }
    if !resume {
        return Err(run_error(
            run_dir,
            "holds a run already: pass --resume to continue it, or choose another --out",
        ));
    }
    check_same_settings(&run_dir.join("config.json"), run_config)?;
    let (tensors, meta) = read_safetensors(&ckpt_path)?;
    let epoch: usize = meta
        .get("epoch")
        .and_then(|e| e.parse().ok())
        .ok_or_else(|| run_error(&ckpt_path, "checkpoint has no epoch"))?;
    let step: u64 = meta
        .get("step")
        .and_then(|e| e.parse().ok())
        .ok_or_else(|| run_error(&ckpt_path, "checkpoint has no step"))?;
    let (weights, moments): (BTreeMap<_, _>, BTreeMap<_, _>) = tensors
        .into_iter()
        .partition(|(n, _)| n.starts_with("model."));
    let weights: BTreeMap<String, NamedTensor> = weights
        .into_iter()
        .map(|(n, t)| (n["model.".len()..].to_string(), t))
        .collect();
    let model = optim::load_named(model, &weights).map_err(|e| run_error(&ckpt_path, e))?;
    let adamw =
        AdamW::import(cfg.adamw, step, &moments, device).map_err(|e| run_error(&ckpt_path, e))?;
    let mut history = read_metrics(&run_dir.join("metrics.jsonl"))?;
    history.truncate(epoch);
    Ok((model, adamw, history, epoch))
}

/// Every setting, the epoch count included (it shapes the learning-rate schedule), must match
/// the run's `config.json`: a resumed run repeats an uninterrupted one exactly.
fn check_same_settings(config_path: &Path, run_config: &RunConfig) -> Result<(), TrainError> {
    let text = std::fs::read_to_string(config_path)
        .map_err(|e| run_error(config_path, format!("reading: {e}")))?;
    let old: RunConfig = serde_json::from_str(&text)
        .map_err(|e| run_error(config_path, format!("not a run config: {e}")))?;
    fn same(c: &RunConfig) -> (&TrainConfig, &ModelShape, Option<&String>, Vec<&str>) {
        let extra = c
            .extra_data
            .iter()
            .map(|d| d.config_hash.as_str())
            .collect();
        (
            &c.config,
            &c.shape,
            c.init.as_ref().map(|i| &i.weights_sha256),
            extra,
        )
    }
    if same(&old) == same(run_config) {
        return Ok(());
    }
    let as_json = |c: &RunConfig| serde_json::json!({"config": c.config, "shape": c.shape, "init": c.init, "extra_data": c.extra_data});
    let differences =
        depthgen_datasets::manifest::json_differences(&as_json(&old), &as_json(run_config), 8)
            .join(", ");
    Err(run_error(
        config_path,
        format!(
            "--resume with other settings than the run was started with ({differences}); resume with the run's own settings, or train into another --out"
        ),
    ))
}

/// What every epoch reads: settings, data and samples, the loss inputs, devices, step counts.
struct EpochContext<'a> {
    cfg: &'a TrainConfig,
    data: &'a TrainData,
    train_samples: &'a [Sample],
    val_samples: &'a [Sample],
    li: &'a LossInputs<'a>,
    li_eval: &'a LossInputs<'a>,
    baseline: &'a [f32],
    device: &'a Device,
    ad: &'a Device,
    steps_per_epoch: u64,
    total_steps: u64,
}

/// One epoch: the seeded shuffle, a step per batch, then the validation metrics.
fn run_epoch(
    ctx: &EpochContext<'_>,
    mut model: DepthModel,
    adamw: &mut AdamW,
    epoch: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<(DepthModel, EpochMetrics), TrainError> {
    let cfg = ctx.cfg;
    let started = Instant::now();
    progress(Progress::Epoch {
        epoch,
        steps: ctx.steps_per_epoch,
    });
    let mut order = ctx.train_samples.to_vec();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(depthgen_datasets::mix_seed(
        cfg.seed,
        epoch as u64 + 1,
    ));
    order.shuffle(&mut rng);
    let mut loss_sum = 0.0;
    let mut lr = cfg.lr;
    for chunk in order.chunks(cfg.batch) {
        lr = optim::learning_rate(
            cfg.schedule,
            cfg.lr,
            adamw.step,
            ctx.total_steps,
            cfg.warmup_steps,
        );
        let loss_value;
        (model, loss_value) = train_step(model, adamw, ctx.data, chunk, cfg, ctx.li, lr, ctx.ad)?;
        loss_sum += loss_value * chunk.len() as f64;
        progress(Progress::Step { loss: loss_value });
    }
    let n = ctx.train_samples.len() as f64;
    let train_loss = loss_sum / n;
    let train_seconds = started.elapsed().as_secs_f64();
    let (val_loss, val_mae, val_base) = if ctx.val_samples.is_empty() {
        (None, None, None)
    } else {
        let ev = evaluate_samples(
            &model.valid(),
            ctx.data,
            ctx.val_samples,
            cfg,
            ctx.li_eval,
            ctx.baseline,
            ctx.device,
        );
        (
            Some(ev.loss),
            Some(ev.metrics.mae_m),
            Some(ev.baseline.mae_m),
        )
    };
    let line = EpochMetrics {
        epoch: epoch + 1,
        step: adamw.step,
        lr,
        train_loss,
        val_loss,
        val_mae_m: val_mae,
        val_baseline_mae_m: val_base,
        train_samples_per_s: n / train_seconds,
        seconds: started.elapsed().as_secs_f64(),
    };
    Ok((model, line))
}

fn read_metrics(path: &Path) -> Result<Vec<EpochMetrics>, TrainError> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(Vec::new());
    };
    text.lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            serde_json::from_str(l).map_err(|e| run_error(path, format!("bad metrics line: {e}")))
        })
        .collect()
}

fn save_checkpoint(
    run_dir: &Path,
    rc: &RunConfig,
    model: &DepthModel,
    adamw: &AdamW,
    epoch: usize,
    history: &[EpochMetrics],
) -> Result<(), TrainError> {
    let weights = optim::named_tensors(model);
    let mut meta = BTreeMap::new();
    meta.insert(
        "config".to_string(),
        serde_json::to_string(rc).expect("config serialises"),
    );
    meta.insert("epoch".to_string(), epoch.to_string());
    meta.insert("step".to_string(), adamw.step.to_string());
    write_safetensors(&run_dir.join("weights.safetensors"), &weights, &meta)?;
    let mut all: BTreeMap<String, NamedTensor> = weights
        .into_iter()
        .map(|(n, t)| (format!("model.{n}"), t))
        .collect();
    all.extend(adamw.export());
    // The checkpoint is renamed last: a crash before it resumes from the previous epoch.
    let mut lines = String::new();
    for h in history {
        lines.push_str(&serde_json::to_string(h).expect("metrics serialise"));
        lines.push('\n');
    }
    fsio::write_atomic(&run_dir.join("metrics.jsonl"), lines.as_bytes())?;
    save_curves(&run_dir.join("curves.png"), history, rc.baseline)?;
    write_safetensors(&run_dir.join("checkpoint.safetensors"), &all, &meta)?;
    Ok(())
}

/// `curves.png`: train / val loss and val MAE against the constant baseline, per epoch.
pub fn save_curves(
    path: &Path,
    history: &[EpochMetrics],
    baseline_run: bool,
) -> Result<(), TrainError> {
    let pts = |f: &dyn Fn(&EpochMetrics) -> Option<f64>| -> Vec<(f64, f64)> {
        history
            .iter()
            .filter_map(|h| f(h).map(|v| (h.epoch as f64, v)))
            .collect()
    };
    let tag = if baseline_run {
        " (scratch baseline)"
    } else {
        ""
    };
    let epochs = |mut chart: LineChart| {
        chart.x_axis = Axis::Integer;
        Panel::Line(chart)
    };
    let charts = [
        epochs(LineChart::new(
            format!("loss per epoch{tag}"),
            "epoch",
            "loss",
            vec![
                Series::line("train", plot::BLUE, pts(&|h| Some(h.train_loss))),
                Series::line("val", plot::RED, pts(&|h| h.val_loss)),
            ],
        )),
        epochs(LineChart::new(
            format!("validation MAE of the grid{tag}"),
            "epoch",
            "MAE (m)",
            vec![
                Series::line("model", plot::BLUE, pts(&|h| h.val_mae_m)),
                Series::dashed("constant mean", plot::GREY, pts(&|h| h.val_baseline_mae_m)),
            ],
        )),
    ];
    plot::save_png(path, &charts, &plot::Layout::column())?;
    Ok(())
}

/// Evaluates a trained run on `split` of `data`: loss, metrics, baseline metrics, predictions.
pub fn evaluate(
    rc: &RunConfig,
    model: &DepthModel,
    data: &TrainData,
    split: Split,
) -> Result<(Vec<Sample>, Evaluation), TrainError> {
    let device = Device::flex();
    let cfg = &rc.config;
    let train_samples = data::samples(data, Split::Train, &cfg.history_window());
    let baseline = constant_baseline(data, &train_samples);
    let bins = bins_tensor(&rc.bins_m, &device);
    let li = LossInputs {
        kind: cfg.loss,
        bins: &bins,
        bins_m: &rc.bins_m,
        band_weights: band_weights(data, &train_samples),
    };
    let samples = data::samples(data, split, &cfg.history_window());
    if samples.is_empty() {
        return Err(TrainError::Config(format!(
            "the {split:?} split has no windows"
        )));
    }
    let ev = evaluate_samples(model, data, &samples, cfg, &li, &baseline, &device);
    Ok((samples, ev))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Samples 0..n of one sequence; frame f is near when f % 10 < near_per_ten.
    fn subset(n: usize, near_per_ten: usize, max: usize, share: f64) -> (usize, Vec<Sample>) {
        let samples: Vec<Sample> = (0..n).map(|frame| Sample { sequence: 0, frame }).collect();
        let is_near = |s: &Sample| s.frame % 10 < near_per_ten;
        let picked = near_first_subset(samples, max, share, is_near);
        (picked.iter().filter(|s| is_near(s)).count(), picked)
    }

    fn distinct(picked: &[Sample]) -> bool {
        let frames: std::collections::BTreeSet<usize> = picked.iter().map(|s| s.frame).collect();
        frames.len() == picked.len()
    }

    #[test]
    fn the_near_share_sets_how_many_near_windows_the_subset_holds() {
        // 1000 windows, 10% near: a uniform draw of 200 would hold ~20 near ones.
        let (near, picked) = subset(1000, 1, 200, 0.3);
        assert_eq!((picked.len(), near), (200, 60));
        assert!(distinct(&picked));
        // Fewer near windows than the share asks: all of them, the rest far.
        let (near, picked) = subset(1000, 1, 500, 0.5);
        assert_eq!((picked.len(), near), (500, 100));
        // Too few far windows: topped up with near ones, still max in all and no repeats.
        let (near, picked) = subset(100, 9, 50, 0.0);
        assert_eq!((picked.len(), near), (50, 40));
        assert!(distinct(&picked));
        // Share 1: near only while they last.
        let (near, picked) = subset(1000, 5, 300, 1.0);
        assert_eq!((picked.len(), near), (300, 300));
    }

    #[test]
    fn a_near_share_without_a_subset_or_out_of_range_is_refused_by_name() {
        let with = |share: Option<f64>, max: Option<usize>, near_m: f64| TrainConfig {
            near_share: share,
            max_train_samples: max,
            near_m,
            ..TrainConfig::default()
        };
        let message = |cfg: &TrainConfig| validate(cfg).err().map(|e| e.to_string());
        assert!(validate(&with(Some(0.3), Some(100), 1.0)).is_ok());
        assert!(message(&with(Some(0.3), None, 1.0)).is_some_and(|m| m.contains("--near-share")));
        assert!(message(&with(Some(1.5), Some(100), 1.0)).is_some_and(|m| m.contains("0..=1")));
        assert!(message(&with(None, None, 0.0)).is_some_and(|m| m.contains("--near-m")));
    }

    /// A 4-frame scratch model on 64 x 112 frames (an 8 x 14 feature grid).
    fn scratch_shape(fused_history: bool, scratch_channels: usize) -> ModelShape {
        ModelShape {
            decoder: DecoderKind::Depthwise,
            encoder: EncoderKind::Scratch,
            history: 4,
            feature_channels: 3,
            feature_hw: (8, 14),
            bins: 8,
            grid: (4, 7),
            fused_history,
            scratch_channels,
        }
    }

    #[test]
    fn a_wider_scratch_encoder_widens_every_layer_and_a_loaded_shape_is_bounded() {
        let wide = |encoder, scratch_channels| TrainConfig {
            encoder,
            scratch_channels,
            ..TrainConfig::default()
        };
        let message = |cfg: &TrainConfig| validate(cfg).err().map(|e| e.to_string());
        assert_eq!(message(&wide(EncoderKind::Scratch, 128)), None);
        for bad in [0, 12, 66, 516, 1 << 30] {
            let m = message(&wide(EncoderKind::Scratch, bad));
            assert!(m.is_some_and(|m| m.contains("--scratch-channels")), "{bad}");
        }
        let cached = message(&wide(EncoderKind::Cached, 128));
        assert!(cached.is_some_and(|m| m.contains("--encoder scratch")));
        let shape = scratch_shape(true, 128);
        let widths: Vec<(usize, usize)> = shape
            .scratch_layout()
            .iter()
            .map(|c| (c.cin, c.cout))
            .collect();
        assert_eq!(widths, [(12, 32), (32, 64), (64, 128)]);
        assert_eq!(shape.decoder_input_channels(), 128);
        let unfused = ModelShape {
            fused_history: false,
            ..shape
        };
        assert_eq!(unfused.decoder_input_channels(), 512);
        let device = Device::flex();
        let model = DepthModel::seeded(&device, &shape, 3);
        let x = Tensor::<4>::zeros([1, 12, 64, 112], &device);
        assert_eq!(model.scratch[0].forward(x).dims(), [1, 128, 8, 14]);
        // A shape read from a file is bounded before anything is allocated for it.
        assert_eq!(shape.check(), Ok(()));
        let huge = |f: fn(&mut ModelShape)| {
            let mut s = shape;
            f(&mut s);
            s.check().unwrap_err()
        };
        assert!(huge(|s| s.scratch_channels = 1 << 30).contains("shape.scratch_channels"));
        assert!(huge(|s| s.scratch_channels = 66).contains("multiple of 4"));
        assert!(huge(|s| s.bins = 1 << 40).contains("shape.bins"));
        assert!(huge(|s| s.history = 0).contains("shape.history"));
        assert!(huge(|s| s.feature_hw = (8, 1 << 20)).contains("shape.feature_hw.1"));
        assert!(huge(|s| s.grid = (1 << 20, 7)).contains("shape.grid.0"));
    }

    #[test]
    fn a_fused_history_needs_the_scratch_encoder_and_widens_its_first_convolution_only() {
        let fused = |encoder| TrainConfig {
            encoder,
            fuse_history: true,
            ..TrainConfig::default()
        };
        let cached = validate(&fused(EncoderKind::Cached))
            .unwrap_err()
            .to_string();
        assert!(cached.contains("--fuse-history"), "{cached}");
        assert!(validate(&fused(EncoderKind::Scratch)).is_ok());
        let shape = |fused_history| scratch_shape(fused_history, SCRATCH_CHANNELS);
        assert_eq!(shape(true).scratch_input_channels(), 12);
        assert_eq!(shape(true).decoder_input_channels(), 64);
        assert_eq!(shape(false).scratch_input_channels(), 3);
        assert_eq!(shape(false).decoder_input_channels(), 256);
        // The fused model sees every frame: changing only the oldest moves its grid.
        let device = Device::flex();
        let model = DepthModel::seeded(&device, &shape(true), 3);
        let bins = bins_tensor(
            &depthgen_deploy::collision::depth_bins(8, 0.01, 10.0),
            &device,
        );
        // Textured frames (batch norm in training mode removes a constant plane's offset).
        let frames = |oldest_seed: u32| {
            let x: Vec<f32> = (0..12 * 64 * 112u32)
                .map(|i| {
                    let seed = if i < 3 * 64 * 112 { oldest_seed } else { 1 };
                    let h = (i ^ seed.wrapping_mul(0x9e37_79b9)).wrapping_mul(2_654_435_761);
                    (h >> 16) as f32 / 65_536.0 - 0.5
                })
                .collect();
            Tensor::<4>::from_data(TensorData::new(x, [1, 12, 64, 112]), &device)
        };
        assert_eq!(tensor_values(model.forward(frames(1), &bins)).len(), 28);
        let features = |t| tensor_values(model.scratch[0].forward(t));
        let (a, b) = (features(frames(1)), features(frames(7)));
        assert_eq!(a.len(), 64 * 8 * 14);
        let moved = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(
            moved > 1e-2,
            "the oldest frame moves the features by {moved}"
        );
    }
}
