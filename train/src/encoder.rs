//! ViT-S/14 (DINOv2) as Depth-Anything uses it, written on candle-core/candle-nn: patch embedding,
//! cls token, bicubically interpolated position embeddings (cached per input size), pre-norm
//! blocks with LayerScale and exact GELU (LayerNorm eps 1e-6), and the four intermediate layers,
//! final-normed, as (B, C, h/14, w/14).

use std::collections::{BTreeSet, HashMap};
use std::path::Path;
use std::sync::Mutex;

use candle_core::{D, DType, Device, IndexOp, Module, Tensor};
use candle_nn::{LayerNorm, Linear};
use serde::{Deserialize, Serialize};

use crate::bicubic::resample_hwc;

/// Errors of the encoder, naming the file or the tensors at fault.
#[derive(Debug, thiserror::Error)]
pub enum EncoderError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {message}")]
    Weights { path: String, message: String },
    #[error("{0}")]
    Input(String),
}

/// Which Depth-Anything release: decides the intermediate blocks taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Version {
    /// Blocks 8, 9, 10, 11.
    V1,
    /// Blocks 2, 5, 8, 11.
    V2,
}

impl Version {
    pub fn blocks(self) -> [usize; 4] {
        match self {
            Version::V1 => [8, 9, 10, 11],
            Version::V2 => [2, 5, 8, 11],
        }
    }
}

/// How the 37 x 37 position grid is resized to the input's patch grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PosInterp {
    /// Depth-Anything's vendored DINOv2: scale_factor = (n + 0.1) / 37 per axis (what the
    /// weights were trained with).
    Official,
    /// transformers: resize to the target size.
    Transformers,
}

/// Settings the weights do not carry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EncoderConfig {
    pub version: Version,
    pub pos_interp: PosInterp,
    /// Attention heads; `None` = embedding width / 64 (6 for ViT-S).
    pub heads: Option<usize>,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            version: Version::V2,
            pos_interp: PosInterp::Official,
            heads: None,
        }
    }
}

const PATCH: usize = 14;
const LN_EPS: f64 = 1e-6;

/// y = x W' + b with W' stored transposed and contiguous (candle's Linear multiplies by a
/// strided transpose, about 1.7x slower on the CPU here).
#[derive(Debug)]
struct Dense {
    weight_t: Tensor,
    bias: Tensor,
}

impl Dense {
    fn new(linear: &Linear) -> Result<Self, EncoderError> {
        let weight_t = linear.weight().t()?.contiguous()?;
        let bias = match linear.bias() {
            Some(b) => b.clone(),
            None => Tensor::zeros(weight_t.dim(1)?, DType::F32, weight_t.device())?,
        };
        Ok(Self { weight_t, bias })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor, EncoderError> {
        Ok(x.broadcast_matmul(&self.weight_t)?
            .broadcast_add(&self.bias)?)
    }
}

#[derive(Debug)]
struct Block {
    norm1: LayerNorm,
    qkv: Dense,
    proj: Dense,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Dense,
    fc2: Dense,
    ls2: Tensor,
}

/// Exact (erf) GELU. candle evaluates it on one thread on the CPU; this runs on all cores with
/// an erf accurate to 1.5e-7 (Abramowitz and Stegun 7.1.26), vectorised (see [`exp_f32`]).
fn gelu(x: &Tensor) -> Result<Tensor, EncoderError> {
    if !x.device().is_cpu() {
        return Ok(x.gelu_erf()?);
    }
    use rayon::prelude::*;
    let shape = x.shape().clone();
    let mut v: Vec<f32> = x.flatten_all()?.to_vec1()?;
    v.par_chunks_mut(16 * 1024).for_each(gelu_in_place);
    Ok(Tensor::from_vec(v, shape, x.device())?)
}

/// Softmax over the last dimension, rows on all cores (CPU); candle's elsewhere.
fn softmax_last(x: &Tensor) -> Result<Tensor, EncoderError> {
    if !x.device().is_cpu() {
        return Ok(candle_nn::ops::softmax_last_dim(x)?);
    }
    use rayon::prelude::*;
    let n = x.dim(D::Minus1)?;
    let shape = x.shape().clone();
    let mut v: Vec<f32> = x.flatten_all()?.to_vec1()?;
    v.par_chunks_mut(n * 64).for_each(|rows| {
        for row in rows.chunks_mut(n) {
            softmax_in_place(row);
        }
    });
    Ok(Tensor::from_vec(v, shape, x.device())?)
}

/// Runs `kernel` compiled for AVX2 + FMA where the CPU has them: the default x86-64 target (SSE2)
/// cannot vectorise `floor` and the float-to-int conversions of [`exp_f32`].
macro_rules! dispatch_avx2 {
    ($name:ident, $avx2:ident, $kernel:ident) => {
        fn $name(v: &mut [f32]) {
            #[cfg(target_arch = "x86_64")]
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                #[allow(unsafe_code)]
                // SAFETY: the CPU supports AVX2 and FMA (checked above); the kernel is safe code.
                unsafe {
                    $avx2(v);
                }
                return;
            }
            $kernel(v);
        }

        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        fn $avx2(v: &mut [f32]) {
            $kernel(v);
        }
    };
}

dispatch_avx2!(gelu_in_place, gelu_avx2, gelu_kernel);
dispatch_avx2!(softmax_in_place, softmax_avx2, softmax_kernel);

#[inline(always)]
fn gelu_kernel(v: &mut [f32]) {
    for a in v {
        *a = 0.5 * *a * (1.0 + erf(*a * std::f32::consts::FRAC_1_SQRT_2));
    }
}

#[inline(always)]
fn softmax_kernel(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    // Eight partial sums so the reduction vectorises.
    let mut lanes = [0.0f32; 8];
    let mut chunks = row.chunks_exact_mut(8);
    for c in &mut chunks {
        for (l, a) in lanes.iter_mut().zip(c.iter_mut()) {
            *a = exp_f32(*a - max);
            *l += *a;
        }
    }
    let mut sum: f32 = lanes.iter().sum();
    for a in chunks.into_remainder() {
        *a = exp_f32(*a - max);
        sum += *a;
    }
    let inv = 1.0 / sum;
    for a in row.iter_mut() {
        *a *= inv;
    }
}

#[inline(always)]
fn erf(x: f32) -> f32 {
    let t = 1.0 / (1.0 + 0.327_591_1 * x.abs());
    let poly = ((((1.061_405_4 * t - 1.453_152) * t + 1.421_413_8) * t - 0.284_496_74) * t
        + 0.254_829_6)
        * t;
    let y = 1.0 - poly * exp_f32(-x * x);
    if x >= 0.0 { y } else { -y }
}

/// e^x in f32 as Cephes' `expf` (reduction by ln 2 in two parts, degree-6 polynomial; within
/// 2 ulp of libm on [-87, 88]), branch-free so loops over it vectorise. Inputs are clamped to
/// [-87, 88] (e^-87 = 1.6e-38 stands in for smaller results).
#[inline(always)]
fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 + n * 2.121_944_4e-4;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5;
    let y = p * r * r + r + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[cfg(test)]
mod tests {
    use super::exp_f32;

    #[test]
    fn exp_f32_matches_libm_within_two_ulp() {
        let mut x = -87.0f32;
        while x < 88.0 {
            let (a, b) = (exp_f32(x), x.exp());
            let ulp = (i64::from(b.to_bits()) - i64::from(a.to_bits())).abs();
            assert!(ulp <= 2, "x = {x}: {a} vs {b} ({ulp} ulp)");
            x += 0.0137;
        }
    }
}

/// The frozen encoder.
#[derive(Debug)]
pub struct Encoder {
    cfg: EncoderConfig,
    dim: usize,
    heads: usize,
    grid: usize,
    patch_weight: Tensor,
    patch_bias: Tensor,
    cls: Tensor,
    cls_pos: Tensor,
    /// The position grid on the CPU, (grid, grid, dim) row-major, for interpolation.
    pos_grid: Vec<f32>,
    blocks: Vec<Block>,
    norm: LayerNorm,
    pos_cache: Mutex<HashMap<(usize, usize), Tensor>>,
    device: Device,
}

/// Names of one layout, so a wrong file can be told apart by what is missing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `pretrained.*` (Depth-Anything v1/v2 `.pth`), fused qkv.
    Official,
    /// `backbone.*` (transformers' DepthAnythingForDepthEstimation), separate q, k, v.
    Transformers,
}

struct Weights {
    tensors: HashMap<String, Tensor>,
    used: BTreeSet<String>,
    missing: Vec<String>,
}

impl Weights {
    fn take(&mut self, name: &str) -> Option<Tensor> {
        match self.tensors.get(name) {
            Some(t) => {
                self.used.insert(name.to_string());
                Some(t.clone())
            }
            None => {
                self.missing.push(name.to_string());
                None
            }
        }
    }
}

fn read_tensors(path: &Path, device: &Device) -> Result<HashMap<String, Tensor>, EncoderError> {
    let err = |message: String| EncoderError::Weights {
        path: path.display().to_string(),
        message,
    };
    let is_safetensors = path.extension().is_some_and(|e| e == "safetensors");
    let tensors: HashMap<String, Tensor> = if is_safetensors {
        candle_core::safetensors::load(path, device).map_err(|e| err(e.to_string()))?
    } else {
        candle_core::pickle::read_all(path)
            .map_err(|e| err(format!("not a PyTorch checkpoint or safetensors file: {e}")))?
            .into_iter()
            .map(|(k, t)| Ok((k, t.to_device(device)?)))
            .collect::<Result<_, candle_core::Error>>()?
    };
    // Keep float32 throughout (checkpoints may be f16).
    tensors
        .into_iter()
        .map(|(k, t)| Ok((k, t.to_dtype(DType::F32)?)))
        .collect()
}

/// Decides the layout from the tensor names.
pub fn detect_layout(names: impl Iterator<Item = String>) -> Option<Layout> {
    let mut layout = None;
    for n in names {
        if n.starts_with("pretrained.") {
            layout = Some(Layout::Official);
        } else if n.starts_with("backbone.embeddings") {
            return Some(Layout::Transformers);
        }
    }
    layout
}

impl Encoder {
    /// Loads weights from `.pth` (PyTorch zip pickle) or `.safetensors`, detecting the layout.
    /// A file that does not hold the encoder is an error listing missing and unexpected tensors.
    pub fn load(path: &Path, cfg: EncoderConfig, device: &Device) -> Result<Self, EncoderError> {
        let tensors = read_tensors(path, device)?;
        let err = |message: String| EncoderError::Weights {
            path: path.display().to_string(),
            message,
        };
        let layout = detect_layout(tensors.keys().cloned()).ok_or_else(|| {
            let mut names: Vec<_> = tensors.keys().take(8).cloned().collect();
            names.sort();
            err(format!(
                "no Depth-Anything encoder tensors (expected `pretrained.*` or `backbone.embeddings.*`); found e.g. {names:?}"
            ))
        })?;
        let mut w = Weights {
            tensors,
            used: BTreeSet::new(),
            missing: Vec::new(),
        };
        let encoder = Self::from_weights(&mut w, layout, cfg, device);
        // Heads of the full model are expected extras; anything else inside the encoder prefix is not.
        let prefix = match layout {
            Layout::Official => "pretrained.",
            Layout::Transformers => "backbone.",
        };
        let unexpected: Vec<String> = w
            .tensors
            .keys()
            .filter(|k| k.starts_with(prefix) && !w.used.contains(*k) && !k.ends_with("mask_token"))
            .cloned()
            .collect::<BTreeSet<_>>()
            .into_iter()
            .collect();
        if !w.missing.is_empty() || !unexpected.is_empty() {
            return Err(err(format!(
                "{layout:?} layout: missing tensors {:?}; unexpected tensors {unexpected:?}",
                w.missing
            )));
        }
        encoder?.ok_or_else(|| err("incomplete weights".into()))
    }

    fn from_weights(
        w: &mut Weights,
        layout: Layout,
        cfg: EncoderConfig,
        device: &Device,
    ) -> Result<Option<Self>, EncoderError> {
        let (emb, block_prefix, norm_prefix) = match layout {
            Layout::Official => ("pretrained.", "pretrained.blocks.", "pretrained.norm"),
            Layout::Transformers => (
                "backbone.embeddings.",
                "backbone.encoder.layer.",
                "backbone.layernorm",
            ),
        };
        let names = match layout {
            Layout::Official => [
                "cls_token",
                "pos_embed",
                "patch_embed.proj.weight",
                "patch_embed.proj.bias",
            ],
            Layout::Transformers => [
                "cls_token",
                "position_embeddings",
                "patch_embeddings.projection.weight",
                "patch_embeddings.projection.bias",
            ],
        };
        let [cls, pos, pw, pb] = names.map(|n| w.take(&format!("{emb}{n}")));
        let norm_w = w.take(&format!("{norm_prefix}.weight"));
        let norm_b = w.take(&format!("{norm_prefix}.bias"));
        let mut blocks = Vec::new();
        for i in 0.. {
            let p = format!("{block_prefix}{i}.");
            if !w.tensors.contains_key(&format!("{p}norm1.weight")) {
                break;
            }
            let mut t = |n: &str| w.take(&format!("{p}{n}"));
            let lin = |wt: Option<Tensor>, b: Option<Tensor>| {
                wt.zip(b).map(|(a, b)| Linear::new(a, Some(b)))
            };
            let ln = |wt: Option<Tensor>, b: Option<Tensor>| {
                wt.zip(b).map(|(a, b)| LayerNorm::new(a, b, LN_EPS))
            };
            let norm1 = ln(t("norm1.weight"), t("norm1.bias"));
            let norm2 = ln(t("norm2.weight"), t("norm2.bias"));
            let fc1 = lin(t("mlp.fc1.weight"), t("mlp.fc1.bias"));
            let fc2 = lin(t("mlp.fc2.weight"), t("mlp.fc2.bias"));
            let (qkv, proj, ls1, ls2) = match layout {
                Layout::Official => (
                    lin(t("attn.qkv.weight"), t("attn.qkv.bias")),
                    lin(t("attn.proj.weight"), t("attn.proj.bias")),
                    t("ls1.gamma"),
                    t("ls2.gamma"),
                ),
                Layout::Transformers => {
                    let q = (
                        t("attention.attention.query.weight"),
                        t("attention.attention.query.bias"),
                    );
                    let k = (
                        t("attention.attention.key.weight"),
                        t("attention.attention.key.bias"),
                    );
                    let v = (
                        t("attention.attention.value.weight"),
                        t("attention.attention.value.bias"),
                    );
                    let fused = match (q, k, v) {
                        ((Some(qw), Some(qb)), (Some(kw), Some(kb)), (Some(vw), Some(vb))) => {
                            Some(Linear::new(
                                Tensor::cat(&[qw, kw, vw], 0)?,
                                Some(Tensor::cat(&[qb, kb, vb], 0)?),
                            ))
                        }
                        _ => None,
                    };
                    (
                        fused,
                        lin(
                            t("attention.output.dense.weight"),
                            t("attention.output.dense.bias"),
                        ),
                        t("layer_scale1.lambda1"),
                        t("layer_scale2.lambda1"),
                    )
                }
            };
            if let (
                Some(norm1),
                Some(qkv),
                Some(proj),
                Some(ls1),
                Some(norm2),
                Some(fc1),
                Some(fc2),
                Some(ls2),
            ) = (norm1, qkv, proj, ls1, norm2, fc1, fc2, ls2)
            {
                blocks.push(Block {
                    norm1,
                    qkv: Dense::new(&qkv)?,
                    proj: Dense::new(&proj)?,
                    ls1,
                    norm2,
                    fc1: Dense::new(&fc1)?,
                    fc2: Dense::new(&fc2)?,
                    ls2,
                });
            }
        }
        let needed = cfg.version.blocks().iter().copied().max().unwrap_or(0) + 1;
        if blocks.len() < needed {
            w.missing.push(format!(
                "{block_prefix}{} (only {} blocks found, {needed} needed)",
                blocks.len(),
                blocks.len()
            ));
        }
        let (Some(cls), Some(pos), Some(pw), Some(pb), Some(nw), Some(nb)) =
            (cls, pos, pw, pb, norm_w, norm_b)
        else {
            return Ok(None);
        };
        let dim = cls.dim(D::Minus1)?;
        let positions = pos.dim(1)? - 1;
        let grid = (positions as f64).sqrt().round() as usize;
        if grid * grid != positions {
            return Err(EncoderError::Input(format!(
                "position embedding has {positions} patches, not a square grid"
            )));
        }
        let heads = cfg.heads.unwrap_or((dim / 64).max(1));
        let cls = cls.reshape((1, 1, dim))?;
        let pos = pos.reshape((1 + positions, dim))?;
        let cls_pos = pos.i(0..1)?.reshape((1, 1, dim))?;
        let pos_grid: Vec<f32> = pos.i(1..)?.flatten_all()?.to_vec1()?;
        Ok(Some(Self {
            cfg,
            dim,
            heads,
            grid,
            patch_weight: pw,
            patch_bias: pb.reshape((1, dim, 1, 1))?,
            cls,
            cls_pos,
            pos_grid,
            blocks,
            norm: LayerNorm::new(nw, nb, LN_EPS),
            pos_cache: Mutex::new(HashMap::new()),
            device: device.clone(),
        }))
    }

    /// Embedding width (384 for ViT-S).
    pub fn dim(&self) -> usize {
        self.dim
    }

    pub fn config(&self) -> &EncoderConfig {
        &self.cfg
    }

    /// Patch position embeddings for an h x w patch grid, (1, h w, dim); cached per size.
    fn position_embedding(&self, h: usize, w: usize) -> Result<Tensor, EncoderError> {
        let mut cache = self
            .pos_cache
            .lock()
            .expect("no panics while holding the cache");
        if let Some(t) = cache.get(&(h, w)) {
            return Ok(t.clone());
        }
        let g = self.grid;
        let data = if h == g && w == g {
            self.pos_grid.clone()
        } else {
            let scale = match self.cfg.pos_interp {
                // scale_factor = (n + 0.1) / sqrt(N); PyTorch maps with 1 / scale_factor.
                PosInterp::Official => (
                    (1.0 / ((h as f64 + 0.1) / g as f64)) as f32,
                    (1.0 / ((w as f64 + 0.1) / g as f64)) as f32,
                ),
                PosInterp::Transformers => (g as f32 / h as f32, g as f32 / w as f32),
            };
            resample_hwc(&self.pos_grid, (g, g, self.dim), (h, w), scale)
        };
        let t = Tensor::from_vec(data, (1, h * w, self.dim), &self.device)?;
        cache.insert((h, w), t.clone());
        Ok(t)
    }

    fn attention(&self, block: &Block, x: &Tensor) -> Result<Tensor, EncoderError> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let qkv = block
            .qkv
            .forward(x)?
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        // Scaling q (N x d) rather than the scores (N x N): the same product, fewer operations.
        let scale = 1.0 / (hd as f64).sqrt();
        let (q, k, v) = (
            (qkv.i(0)? * scale)?.contiguous()?,
            qkv.i(1)?.contiguous()?,
            qkv.i(2)?.contiguous()?,
        );
        let att = softmax_last(&q.matmul(&k.t()?)?)?;
        let out = att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?;
        block.proj.forward(&out)
    }

    /// The four intermediate layers of the configured version for a normalised (B, 3, H, W)
    /// batch, H and W multiples of 14: each (B, dim, H/14, W/14).
    pub fn forward(&self, x: &Tensor) -> Result<Vec<Tensor>, EncoderError> {
        let (b, c, height, width) = x.dims4()?;
        if c != 3 || height % PATCH != 0 || width % PATCH != 0 {
            return Err(EncoderError::Input(format!(
                "encoder input {c}x{height}x{width}: expected 3 channels and sides that are multiples of 14"
            )));
        }
        let (h, w) = (height / PATCH, width / PATCH);
        let patches = x
            .conv2d(&self.patch_weight, 0, PATCH, 1, 1)?
            .broadcast_add(&self.patch_bias)?;
        let tokens = patches.flatten_from(2)?.transpose(1, 2)?;
        let tokens = tokens.broadcast_add(&self.position_embedding(h, w)?)?;
        let cls = self
            .cls
            .broadcast_add(&self.cls_pos)?
            .broadcast_as((b, 1, self.dim))?;
        let mut x = Tensor::cat(&[&cls, &tokens], 1)?;
        let wanted = self.cfg.version.blocks();
        let last = wanted.iter().copied().max().unwrap_or(0);
        let mut outputs = Vec::with_capacity(4);
        for (i, block) in self.blocks.iter().enumerate().take(last + 1) {
            let a = self.attention(block, &block.norm1.forward(&x)?)?;
            x = (&x + a.broadcast_mul(&block.ls1)?)?;
            let m = block
                .fc2
                .forward(&gelu(&block.fc1.forward(&block.norm2.forward(&x)?)?)?)?;
            x = (&x + m.broadcast_mul(&block.ls2)?)?;
            if wanted.contains(&i) {
                let normed = self.norm.forward(&x)?.i((.., 1..))?;
                outputs.push(
                    normed
                        .transpose(1, 2)?
                        .reshape((b, self.dim, h, w))?
                        .contiguous()?,
                );
            }
        }
        Ok(outputs)
    }
}
