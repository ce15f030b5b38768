//! The bin-softmax decoder (thesis ch. 2.2.5, fig. 2.6) in burn, its three variants (table 2.2),
//! and the `scratch` baseline encoder.
//!
//! Tensor names of a saved model are the module paths joined by `.`, for example
//! `decoder.stem.0.weight`, `decoder.blocks.2.depthwise.weight`, `decoder.blocks.2.project.bn.gamma`,
//! `decoder.head.weight` (K x C), `decoder.head.bias` (K); batch-norm layers store `gamma`, `beta`,
//! `running_mean`, `running_var`. Convolution weights are (out, in / groups, k, k); a 1x1
//! convolution stores (out, in). Export reads these names.

use burn::module::{Module, Param};
use burn::nn::{BatchNorm, BatchNormConfig};
use burn::tensor::activation::{relu, softmax};
use burn::tensor::module::{adaptive_avg_pool2d, conv2d, max_pool2d};
use burn::tensor::ops::{ConvOptions, MaxPoolOptions};
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::kernels;

/// The decoder variants of thesis table 2.2.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DecoderKind {
    /// Plain 3x3 convolutions, downsampling by stride.
    Vanilla,
    /// 3x3 convolutions followed by 2x2 max pooling.
    Pool,
    /// MobileNetV2 inverted residual blocks (the thesis' choice).
    Depthwise,
}

impl std::str::FromStr for DecoderKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "vanilla" => Ok(Self::Vanilla),
            "pool" => Ok(Self::Pool),
            "depthwise" => Ok(Self::Depthwise),
            other => Err(format!(
                "unknown decoder {other:?}: expected vanilla, pool or depthwise"
            )),
        }
    }
}

impl std::fmt::Display for DecoderKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Vanilla => "vanilla",
            Self::Pool => "pool",
            Self::Depthwise => "depthwise",
        })
    }
}

/// Where the decoder's input comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EncoderKind {
    /// Cached features of the frozen Depth-Anything encoder.
    Cached,
    /// Baseline: a small CNN trained end to end on the RGB frames.
    Scratch,
}

/// Everything that fixes the network's shapes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct ModelShape {
    pub decoder: DecoderKind,
    pub encoder: EncoderKind,
    /// Frames stacked on channels.
    pub history: usize,
    /// Channels of one frame's features (384 for ViT-S; the scratch encoder's output width).
    pub feature_channels: usize,
    /// Feature grid, h x w (input / 14).
    pub feature_hw: (usize, usize),
    /// Depth bins K.
    pub bins: usize,
    /// Output grid rows x cols (4 x 7).
    pub grid: (usize, usize),
    /// Scratch encoder only: the history's frames stacked on the input's channels (3 H) and
    /// encoded together, so the first convolutions see a face loom between frames at full
    /// resolution; false: each frame encoded alone, the decoder's stem mixes them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub fused_history: bool,
    /// Scratch encoder only: its output channels C (its three convolutions are C/4, C/2 and C
    /// wide); runs written before the setting existed are the baseline's 64.
    #[serde(
        default = "default_scratch_channels",
        skip_serializing_if = "is_default_scratch_channels"
    )]
    pub scratch_channels: usize,
}

/// Whether `c` is a scratch width `--scratch-channels` accepts (train and recipe).
pub fn scratch_channels_ok(c: usize) -> bool {
    SCRATCH_CHANNELS_RANGE.contains(&c) && c.is_multiple_of(4)
}

/// The scratch encoder's width for a run or shape written without one.
pub fn default_scratch_channels() -> usize {
    SCRATCH_CHANNELS
}

/// Whether serde may leave the width out (older readers then read the same run).
pub fn is_default_scratch_channels(c: &usize) -> bool {
    *c == SCRATCH_CHANNELS
}

impl ModelShape {
    /// The scratch encoder's input channels: 3, or 3 H with the history fused.
    pub fn scratch_input_channels(&self) -> usize {
        if self.fused_history {
            3 * self.history
        } else {
            3
        }
    }

    /// Every size within what a real model of this family uses, so a run's config.json cannot
    /// make loading allocate without bound; the error names the field and the range.
    pub fn check(&self) -> Result<(), String> {
        let within = |name: &str, v: usize, range: std::ops::RangeInclusive<usize>| {
            if range.contains(&v) {
                Ok(())
            } else {
                Err(format!("shape.{name} is {v}, expected {range:?}"))
            }
        };
        within("history", self.history, 1..=MAX_SHAPE_HISTORY)?;
        within("feature_channels", self.feature_channels, 1..=4096)?;
        within("feature_hw.0", self.feature_hw.0, 1..=MAX_SHAPE_SIDE)?;
        within("feature_hw.1", self.feature_hw.1, 1..=MAX_SHAPE_SIDE)?;
        within("bins", self.bins, 2..=MAX_SHAPE_BINS)?;
        within("grid.0", self.grid.0, 1..=MAX_SHAPE_SIDE)?;
        within("grid.1", self.grid.1, 1..=MAX_SHAPE_SIDE)?;
        within(
            "scratch_channels",
            self.scratch_channels,
            SCRATCH_CHANNELS_RANGE,
        )?;
        if !self.scratch_channels.is_multiple_of(4) {
            return Err(format!(
                "shape.scratch_channels is {}, expected a multiple of 4",
                self.scratch_channels
            ));
        }
        Ok(())
    }

    /// The scratch encoder's layers for this shape's input and output channels.
    pub fn scratch_layout(&self) -> [ConvSpec; 3] {
        scratch_layout(self.scratch_input_channels(), self.scratch_channels)
    }

    /// The decoder's input channels: one feature map per frame, or the fused encoder's one map.
    pub fn decoder_input_channels(&self) -> usize {
        match (self.encoder, self.fused_history) {
            (EncoderKind::Scratch, true) => self.scratch_channels,
            (EncoderKind::Scratch, false) => self.scratch_channels * self.history,
            (EncoderKind::Cached, _) => self.feature_channels * self.history,
        }
    }
}

/// The most frames of history a loaded shape may declare.
pub const MAX_SHAPE_HISTORY: usize = 64;
/// The longest side (feature grid or output grid) a loaded shape may declare.
pub const MAX_SHAPE_SIDE: usize = 512;
/// The most depth bins a loaded shape may declare.
pub const MAX_SHAPE_BINS: usize = 1024;
/// Channels the scratch encoder produces per frame by default (the baseline's width).
pub const SCRATCH_CHANNELS: usize = 64;
/// The widths `--scratch-channels` accepts: a multiple of 4 (the first layer is a quarter of it).
pub const SCRATCH_CHANNELS_RANGE: std::ops::RangeInclusive<usize> = 16..=512;
/// The scratch encoder downsamples by 8: its RGB input is 8h x 8w for an h x w feature grid.
pub const SCRATCH_STRIDE: usize = 8;

/// One convolution + batch norm layer of the architecture: what training builds and export
/// writes, from the same table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvSpec {
    pub cin: usize,
    pub cout: usize,
    pub kernel: usize,
    pub stride: usize,
    pub groups: usize,
    pub relu6: bool,
    /// 2x2 max pooling (stride 2) after the activation.
    pub pool: bool,
}

impl ConvSpec {
    /// Output side for an input side `n` (padding kernel / 2, pooling floors).
    pub fn out_size(&self, n: usize) -> usize {
        let pad = self.kernel / 2;
        let conv = (n + 2 * pad).saturating_sub(self.kernel) / self.stride + 1;
        if self.pool { conv / 2 } else { conv }
    }
}

/// One inverted residual block: expansion, stride and widths.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BlockSpec {
    pub cin: usize,
    pub cout: usize,
    pub stride: usize,
    pub expansion: usize,
}

impl BlockSpec {
    /// 1x1 expand (ReLU6), 3x3 depthwise (ReLU6, the block's stride), 1x1 linear projection.
    pub fn convs(&self) -> [ConvSpec; 3] {
        let hidden = self.cin * self.expansion;
        let conv = |cin, cout, kernel, stride, groups, relu6| ConvSpec {
            cin,
            cout,
            kernel,
            stride,
            groups,
            relu6,
            pool: false,
        };
        [
            conv(self.cin, hidden, 1, 1, 1, true),
            conv(hidden, hidden, 3, self.stride, hidden, true),
            conv(hidden, self.cout, 1, 1, 1, false),
        ]
    }

    /// The skip connection exists when the block keeps the resolution and the width.
    pub fn residual(&self) -> bool {
        self.stride == 1 && self.cin == self.cout
    }
}

/// A decoder variant's layers: stem convolutions, inverted residual blocks, the head's width.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DecoderLayout {
    pub stem: Vec<ConvSpec>,
    pub blocks: Vec<BlockSpec>,
    pub width: usize,
}

impl DecoderLayout {
    /// Feature side after the stem and blocks for an input side `n`.
    pub fn out_size(&self, n: usize) -> usize {
        let n = self.stem.iter().fold(n, |n, c| c.out_size(n));
        self.blocks
            .iter()
            .fold(n, |n, b| b.convs().iter().fold(n, |n, c| c.out_size(n)))
    }
}

/// The layers of each variant of thesis table 2.2 for `cin` stacked input channels.
pub fn decoder_layout(kind: DecoderKind, cin: usize) -> DecoderLayout {
    let conv = |cin, cout, kernel, stride, pool| ConvSpec {
        cin,
        cout,
        kernel,
        stride,
        groups: 1,
        relu6: true,
        pool,
    };
    let block = |cin, cout, stride| BlockSpec {
        cin,
        cout,
        stride,
        expansion: 4,
    };
    match kind {
        DecoderKind::Vanilla => DecoderLayout {
            stem: vec![
                conv(cin, 256, 3, 1, false),
                conv(256, 256, 3, 2, false),
                conv(256, 256, 3, 2, false),
            ],
            blocks: Vec::new(),
            width: 256,
        },
        DecoderKind::Pool => DecoderLayout {
            stem: vec![conv(cin, 256, 3, 1, true), conv(256, 256, 3, 1, true)],
            blocks: Vec::new(),
            width: 256,
        },
        // The stem squeezes the stacked history to 64 channels at full resolution; the
        // expanded blocks run after the first stride 2, where activations are 4x smaller.
        DecoderKind::Depthwise => DecoderLayout {
            stem: vec![conv(cin, 64, 1, 1, false)],
            blocks: vec![
                block(64, 96, 2),
                block(96, 96, 1),
                block(96, 128, 2),
                block(128, 128, 1),
                block(128, 160, 1),
            ],
            width: 160,
        },
    }
}

/// The scratch baseline encoder: three 3x3 stride-2 convolutions, `cin` channels (RGB, or the
/// fused history's 3 H) to `cout / 4`, `cout / 2` and `cout` (64 for the baseline).
pub fn scratch_layout(cin: usize, cout: usize) -> [ConvSpec; 3] {
    let conv = |cin, cout| ConvSpec {
        cin,
        cout,
        kernel: 3,
        stride: 2,
        groups: 1,
        relu6: true,
        pool: false,
    };
    [
        conv(cin, cout / 4),
        conv(cout / 4, cout / 2),
        conv(cout / 2, cout),
    ]
}

/// Batch-norm epsilon of every ConvBn (burn's default, as PyTorch's).
pub const BN_EPS: f64 = 1e-5;

/// Convolution (any kernel, stride, groups; 1x1 as a batched matmul), batch norm, optional ReLU6
/// and 2x2 max pooling.
#[derive(Module, Debug)]
pub struct ConvBn {
    pub weight: Param<Tensor<4>>,
    pub bn: BatchNorm,
    stride: usize,
    groups: usize,
    relu6: bool,
    pool: bool,
}

impl ConvBn {
    #[allow(clippy::too_many_arguments)]
    fn new(
        device: &Device,
        cin: usize,
        cout: usize,
        kernel: usize,
        stride: usize,
        groups: usize,
        relu6: bool,
        pool: bool,
    ) -> Self {
        // PyTorch's default conv init (kaiming uniform, a = sqrt 5): U(-1/sqrt(fan_in), ..).
        let fan_in = (cin / groups) * kernel * kernel;
        let bound = 1.0 / (fan_in as f64).sqrt();
        let weight = Tensor::random(
            [cout, cin / groups, kernel, kernel],
            Distribution::Uniform(-bound, bound),
            device,
        );
        Self {
            weight: Param::from_tensor(weight),
            bn: BatchNormConfig::new(cout).with_epsilon(BN_EPS).init(device),
            stride,
            groups,
            relu6,
            pool,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [cout, cin_g, k, _] = self.weight.dims();
        let y = if k == 1 && self.groups == 1 && self.stride == 1 {
            pointwise(x, self.weight.val().reshape([cout, cin_g]))
        } else if k == 3 && self.groups == cout && cin_g == 1 && kernels::is_flex(&x.device()) {
            kernels::depthwise3x3(x, self.weight.val(), self.stride)
        } else if k == 3 && self.groups == 1 && kernels::is_flex(&x.device()) {
            kernels::conv3x3(x, self.weight.val(), self.stride)
        } else {
            let pad = k / 2;
            conv2d(
                x,
                self.weight.val(),
                None,
                ConvOptions::new([self.stride, self.stride], [pad, pad], [1, 1], self.groups),
            )
        };
        let mut y = batch_norm_relu6(&self.bn, y, self.relu6);
        if self.pool {
            y = max_pool2d(y, MaxPoolOptions::new([2, 2]));
        }
        y
    }
}

/// `bn` on `y`, then ReLU6 when `relu6`. On Flex, inference takes the fused
/// [`kernels::batch_norm_eval`], and training the fused [`kernels::batch_norm_train`], updating
/// the running statistics as burn's `BatchNorm` does; elsewhere burn's `BatchNorm`, `relu` and
/// `clamp_max`.
fn batch_norm_relu6(bn: &BatchNorm, y: Tensor<4>, relu6: bool) -> Tensor<4> {
    let device = y.device();
    match (kernels::is_flex(&device), device.is_autodiff()) {
        (true, false) => {
            let stats = [
                bn.gamma.val(),
                bn.beta.val(),
                bn.running_mean.value(),
                bn.running_var.value(),
            ];
            kernels::batch_norm_eval(y, stats, bn.epsilon, relu6)
        }
        (true, true) if bn.training.is_enabled() => flex_batch_norm_train(bn, y, relu6),
        _ => {
            let y = bn.forward(y);
            // relu then clamp_max: Flex's two-sided clamp backward is about twice as slow.
            if relu6 { relu(y).clamp_max(6.0) } else { y }
        }
    }
}

/// Training on Flex: the fused [`kernels::batch_norm_train`], then the running statistics
/// updated with `bn.momentum` as burn's `BatchNorm` updates them.
fn flex_batch_norm_train(bn: &BatchNorm, y: Tensor<4>, relu6: bool) -> Tensor<4> {
    let device = y.device();
    let (y, mean, var) =
        kernels::batch_norm_train(y, bn.gamma.val(), bn.beta.val(), bn.epsilon, relu6);
    let momentum = bn.momentum;
    let update = |running: &burn::module::RunningState<Tensor<1>>, batch: Tensor<1>| {
        let value = running.value_sync().to_device(&device);
        running.update(
            value
                .mul_scalar(1.0 - momentum)
                .add(batch.detach().mul_scalar(momentum))
                .detach(),
        );
    };
    update(&bn.running_mean, mean);
    update(&bn.running_var, var);
    y
}

/// A 1x1 convolution as one batched matmul: (Cout, Cin) x (B, Cin, HW). Flex's stock 1x1
/// convolution has a slow weight gradient.
fn pointwise(x: Tensor<4>, weight: Tensor<2>) -> Tensor<4> {
    let [b, c, h, w] = x.dims();
    let [cout, _] = weight.dims();
    let y = weight.unsqueeze::<3>().matmul(x.reshape([b, c, h * w]));
    y.reshape([b, cout, h, w])
}

/// MobileNetV2 inverted residual (thesis fig. 2.5): 1x1 expand, 3x3 depthwise, 1x1 linear
/// projection, each with batch norm; residual when the stride is 1 and the width is kept.
#[derive(Module, Debug)]
pub struct InvertedResidual {
    pub expand: ConvBn,
    pub depthwise: ConvBn,
    pub project: ConvBn,
    residual: bool,
}

impl InvertedResidual {
    fn new(device: &Device, cin: usize, cout: usize, stride: usize, expansion: usize) -> Self {
        let spec = BlockSpec {
            cin,
            cout,
            stride,
            expansion,
        };
        let [e, d, p] = spec.convs().map(|c| {
            ConvBn::new(
                device, c.cin, c.cout, c.kernel, c.stride, c.groups, c.relu6, c.pool,
            )
        });
        Self {
            expand: e,
            depthwise: d,
            project: p,
            residual: spec.residual(),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = self
            .project
            .forward(self.depthwise.forward(self.expand.forward(x.clone())));
        if self.residual { x + y } else { y }
    }
}

/// The 1x1 head from the pooled grid to the K bin logits.
#[derive(Module, Debug)]
pub struct Head {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

/// Decoder: stem convolutions, inverted residual blocks, adaptive average pool to the grid,
/// 1x1 head to bin logits.
#[derive(Module, Debug)]
pub struct Decoder {
    pub stem: Vec<ConvBn>,
    pub blocks: Vec<InvertedResidual>,
    pub head: Head,
    grid_rows: usize,
    grid_cols: usize,
}

impl Decoder {
    /// Builds a decoder for `cin` input channels.
    pub fn new(
        device: &Device,
        kind: DecoderKind,
        cin: usize,
        bins: usize,
        grid: (usize, usize),
    ) -> Self {
        let layout = decoder_layout(kind, cin);
        let conv = |c: &ConvSpec| {
            ConvBn::new(
                device, c.cin, c.cout, c.kernel, c.stride, c.groups, c.relu6, c.pool,
            )
        };
        let stem = layout.stem.iter().map(conv).collect();
        let blocks = layout
            .blocks
            .iter()
            .map(|b| InvertedResidual::new(device, b.cin, b.cout, b.stride, b.expansion))
            .collect();
        let width = layout.width;
        let bound = 1.0 / (width as f64).sqrt();
        let head = Head {
            weight: Param::from_tensor(Tensor::random(
                [bins, width],
                Distribution::Uniform(-bound, bound),
                device,
            )),
            bias: Param::from_tensor(Tensor::random(
                [bins],
                Distribution::Uniform(-bound, bound),
                device,
            )),
        };
        Self {
            stem,
            blocks,
            head,
            grid_rows: grid.0,
            grid_cols: grid.1,
        }
    }

    /// Bin logits (B, K, rows, cols) from stacked features (B, C, h, w).
    pub fn logits(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for layer in &self.stem {
            x = layer.forward(x);
        }
        for block in &self.blocks {
            x = block.forward(x);
        }
        let x = adaptive_avg_pool2d(x, [self.grid_rows, self.grid_cols]);
        let [k] = self.head.bias.dims();
        pointwise(x, self.head.weight.val()) + self.head.bias.val().reshape([1, k, 1, 1])
    }
}

/// Baseline encoder trained from scratch: three 3x3 stride-2 convolutions with batch norm and
/// ReLU6, RGB (8h x 8w) to the shape's `scratch_channels` at h x w.
#[derive(Module, Debug)]
pub struct ScratchEncoder {
    pub layers: Vec<ConvBn>,
}

impl ScratchEncoder {
    fn new(device: &Device, shape: &ModelShape) -> Self {
        Self {
            layers: shape
                .scratch_layout()
                .iter()
                .map(|c| {
                    ConvBn::new(
                        device, c.cin, c.cout, c.kernel, c.stride, c.groups, c.relu6, c.pool,
                    )
                })
                .collect(),
        }
    }

    /// Features (B, C, h, w) of the input (B, cin, 8h, 8w).
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut x = x;
        for layer in &self.layers {
            x = layer.forward(x);
        }
        x
    }
}

/// The whole trainable network: optional scratch encoder, decoder, and the fixed bins.
#[derive(Module, Debug)]
pub struct DepthModel {
    pub scratch: Vec<ScratchEncoder>,
    pub decoder: Decoder,
    history: usize,
    fused_history: bool,
}

/// burn draws initial weights from one RNG per device, shared by the whole process: two models
/// initialised at once (parallel tests, an ablation grid) would interleave their draws. Every
/// initialisation holds this lock, so a seeded model's weights depend on its seed alone.
static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

impl DepthModel {
    /// A freshly initialised model with weights drawn from the device RNG as it stands.
    pub fn new(device: &Device, shape: &ModelShape) -> Self {
        let _init = INIT_LOCK
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        Self::build(device, shape)
    }

    /// A freshly initialised model whose weights are a function of `seed` (and the shape).
    pub fn seeded(device: &Device, shape: &ModelShape, seed: u64) -> Self {
        let _init = INIT_LOCK
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        device.seed(seed);
        Self::build(device, shape)
    }

    fn build(device: &Device, shape: &ModelShape) -> Self {
        let scratch = match shape.encoder {
            EncoderKind::Cached => Vec::new(),
            EncoderKind::Scratch => {
                vec![ScratchEncoder::new(device, shape)]
            }
        };
        Self {
            scratch,
            decoder: Decoder::new(
                device,
                shape.decoder,
                shape.decoder_input_channels(),
                shape.bins,
                shape.grid,
            ),
            history: shape.history,
            fused_history: shape.fused_history && shape.encoder == EncoderKind::Scratch,
        }
    }

    /// Bin logits (B, K, rows, cols). `input` is (B, H*C, h, w) of cached features, or
    /// (B, H*3, 8h, 8w) of normalised RGB for the scratch encoder (frames oldest first).
    pub fn logits(&self, input: Tensor<4>) -> Tensor<4> {
        let features = match self.scratch.first() {
            None => input,
            Some(encoder) if self.fused_history => encoder.forward(input),
            Some(encoder) => {
                let [b, hc, ih, iw] = input.dims();
                let frames = input.reshape([b * self.history, hc / self.history, ih, iw]);
                let f = encoder.forward(frames);
                let [_, c, h, w] = f.dims();
                f.reshape([b, self.history * c, h, w])
            }
        };
        self.decoder.logits(features)
    }

    /// Grid depth (B, rows, cols) = sum_k softmax(logits)_k b_k (thesis fig. 2.6).
    pub fn forward(&self, input: Tensor<4>, bins: &Tensor<1>) -> Tensor<3> {
        expected_depth(self.logits(input), bins)
    }
}

/// sum_k softmax(logits)_k b_k over the bin axis of (B, K, rows, cols).
pub fn expected_depth(logits: Tensor<4>, bins: &Tensor<1>) -> Tensor<3> {
    let [k] = bins.dims();
    let p = softmax(logits, 1);
    (p * bins.clone().reshape([1, k, 1, 1]))
        .sum_dim(1)
        .squeeze_dim(1)
}

/// The fixed depth bins as a tensor on `device` (thesis: b_k = 0.01 (10 / 0.01)^(k/(K-1))).
pub fn bins_tensor(bins_m: &[f64], device: &Device) -> Tensor<1> {
    let data: Vec<f32> = bins_m.iter().map(|&b| b as f32).collect();
    Tensor::from_data(TensorData::new(data, [bins_m.len()]), device)
}

/// Number of trainable scalars (batch-norm running statistics excluded).
pub fn parameter_count(model: &DepthModel) -> usize {
    model.num_params()
}
