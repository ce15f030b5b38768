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
use crate::encoder_cpu::{self, FusedBlock};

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

    /// In the weights' dtype (the input is cast to it).
    fn forward(&self, x: &Tensor) -> Result<Tensor, EncoderError> {
        Ok(x.to_dtype(self.weight_t.dtype())?
            .broadcast_matmul(&self.weight_t)?
            .broadcast_add(&self.bias)?)
    }

    fn to_dtype(&self, dtype: DType) -> Result<Self, EncoderError> {
        Ok(Self {
            weight_t: self.weight_t.to_dtype(dtype)?,
            bias: self.bias.to_dtype(dtype)?,
        })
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

/// Arithmetic of the matrix products.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compute {
    F32,
    /// Matrix products (linear layers, attention) in f16, as PyTorch autocast runs them: the
    /// residual stream, LayerNorm, softmax and LayerScale stay f32. For GPUs (tensor cores).
    F16,
}

/// Which implementation runs the transformer blocks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ops {
    /// candle's ops, op by op, on any device (the CUDA path).
    Candle(Compute),
    /// The fused f32 CPU kernels of [`crate::encoder_cpu`] (CPU only; about twice as fast there).
    FusedCpu,
}

impl Ops {
    /// The fastest implementation of `compute` on `device`.
    pub fn for_device(device: &Device, compute: Compute) -> Self {
        if device.is_cpu() && compute == Compute::F32 {
            Ops::FusedCpu
        } else {
            Ops::Candle(compute)
        }
    }
}

/// The blocks' weights in the form their implementation reads.
#[derive(Debug)]
enum Blocks {
    Candle(Vec<Block>),
    FusedCpu {
        blocks: Vec<FusedBlock>,
        /// The final LayerNorm's weight and bias.
        norm: (Vec<f32>, Vec<f32>),
    },
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>, EncoderError> {
    Ok(t.flatten_all()?.to_vec1()?)
}

fn layer_norm_params(ln: &LayerNorm) -> Result<(Vec<f32>, Vec<f32>), EncoderError> {
    let bias = ln
        .bias()
        .ok_or_else(|| EncoderError::Input("LayerNorm without a bias".into()))?;
    Ok((to_vec(ln.weight())?, to_vec(bias)?))
}

impl Block {
    fn to_fused(&self) -> Result<FusedBlock, EncoderError> {
        Ok(FusedBlock {
            norm1: layer_norm_params(&self.norm1)?,
            qkv_w: to_vec(&self.qkv.weight_t)?,
            qkv_b: to_vec(&self.qkv.bias)?,
            proj_w: to_vec(&self.proj.weight_t)?,
            proj_b: to_vec(&self.proj.bias)?,
            ls1: to_vec(&self.ls1)?,
            norm2: layer_norm_params(&self.norm2)?,
            fc1_w: to_vec(&self.fc1.weight_t)?,
            fc1_b: to_vec(&self.fc1.bias)?,
            fc2_w: to_vec(&self.fc2.weight_t)?,
            fc2_b: to_vec(&self.fc2.bias)?,
            ls2: to_vec(&self.ls2)?,
        })
    }
}

/// The encoder's weights for export: everything the forward pass up to the feature layer reads.
#[derive(Debug, Clone)]
pub struct EncoderWeights {
    pub dim: usize,
    pub heads: usize,
    /// Patch side (14).
    pub patch: usize,
    /// (dim, 3, patch, patch).
    pub patch_weight: Vec<f32>,
    pub patch_bias: Vec<f32>,
    /// The cls token with its position embedding added, (dim).
    pub cls_with_position: Vec<f32>,
    /// The block after which the decoder's features are taken (final-normed).
    pub feature_block: usize,
    pub blocks: Vec<FusedBlock>,
    /// The final LayerNorm (weight, bias).
    pub norm: (Vec<f32>, Vec<f32>),
    pub ln_eps: f32,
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
    blocks: Blocks,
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

/// Block `p` (a tensor-name prefix ending in '.') of either layout; None when any of its
/// tensors is missing (each is already recorded by name in `w.missing`).
fn take_block(w: &mut Weights, layout: Layout, p: &str) -> Result<Option<Block>, EncoderError> {
    let mut t = |n: &str| w.take(&format!("{p}{n}"));
    let lin =
        |wt: Option<Tensor>, b: Option<Tensor>| wt.zip(b).map(|(a, b)| Linear::new(a, Some(b)));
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
        Layout::Transformers => (
            transformers_qkv(&mut t)?,
            lin(
                t("attention.output.dense.weight"),
                t("attention.output.dense.bias"),
            ),
            t("layer_scale1.lambda1"),
            t("layer_scale2.lambda1"),
        ),
    };
    let (
        Some(norm1),
        Some(qkv),
        Some(proj),
        Some(ls1),
        Some(norm2),
        Some(fc1),
        Some(fc2),
        Some(ls2),
    ) = (norm1, qkv, proj, ls1, norm2, fc1, fc2, ls2)
    else {
        return Ok(None);
    };
    Ok(Some(Block {
        norm1,
        qkv: Dense::new(&qkv)?,
        proj: Dense::new(&proj)?,
        ls1,
        norm2,
        fc1: Dense::new(&fc1)?,
        fc2: Dense::new(&fc2)?,
        ls2,
    }))
}

/// transformers' separate query, key and value layers fused into one qkv layer (the official
/// layout's), in that order.
fn transformers_qkv(
    t: &mut dyn FnMut(&str) -> Option<Tensor>,
) -> Result<Option<Linear>, EncoderError> {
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
    Ok(match (q, k, v) {
        ((Some(qw), Some(qb)), (Some(kw), Some(kb)), (Some(vw), Some(vb))) => Some(Linear::new(
            Tensor::cat(&[qw, kw, vw], 0)?,
            Some(Tensor::cat(&[qb, kb, vb], 0)?),
        )),
        _ => None,
    })
}

/// Blocks a checkpoint holds: one more than the largest `{prefix}{i}.` index any tensor names.
fn block_count<'a>(names: impl Iterator<Item = &'a String>, prefix: &str) -> usize {
    names
        .filter_map(|n| {
            n.strip_prefix(prefix)?
                .split('.')
                .next()?
                .parse::<usize>()
                .ok()
        })
        .filter(|i| *i < MAX_BLOCKS)
        .map(|i| i + 1)
        .max()
        .unwrap_or(0)
}

/// Block indices beyond this are not a ViT (ViT-g has 40); they are reported as unexpected.
const MAX_BLOCKS: usize = 64;

/// The shape each encoder tensor must have, from the embedding width `dim` (the cls token's) and
/// ViT's MLP ratio of 4 (ViT-S/14: dim 384, hidden 1536, 14x14 RGB patches).
fn expected_shape(name: &str, layout: Layout, dim: usize) -> Option<Vec<usize>> {
    let hidden = 4 * dim;
    let (emb, block_prefix) = match layout {
        Layout::Official => ("pretrained.", "pretrained.blocks."),
        Layout::Transformers => ("backbone.embeddings.", "backbone.encoder.layer."),
    };
    if let Some(rest) = name.strip_prefix(block_prefix) {
        let (_, param) = rest.split_once('.')?;
        let shape = match param {
            "attn.qkv.weight" => vec![3 * dim, dim],
            "attn.qkv.bias" => vec![3 * dim],
            "attention.attention.query.weight"
            | "attention.attention.key.weight"
            | "attention.attention.value.weight"
            | "attn.proj.weight"
            | "attention.output.dense.weight" => vec![dim, dim],
            "mlp.fc1.weight" => vec![hidden, dim],
            "mlp.fc1.bias" => vec![hidden],
            "mlp.fc2.weight" => vec![dim, hidden],
            "norm1.weight"
            | "norm1.bias"
            | "norm2.weight"
            | "norm2.bias"
            | "attn.proj.bias"
            | "attention.output.dense.bias"
            | "attention.attention.query.bias"
            | "attention.attention.key.bias"
            | "attention.attention.value.bias"
            | "mlp.fc2.bias"
            | "ls1.gamma"
            | "ls2.gamma"
            | "layer_scale1.lambda1"
            | "layer_scale2.lambda1" => vec![dim],
            _ => return None, // not an encoder tensor: listed as unexpected
        };
        return Some(shape);
    }
    let rest = name.strip_prefix(emb);
    match rest {
        Some("cls_token") => Some(vec![1, 1, dim]),
        Some("patch_embed.proj.weight" | "patch_embeddings.projection.weight") => {
            Some(vec![dim, 3, 14, 14])
        }
        Some("patch_embed.proj.bias" | "patch_embeddings.projection.bias") => Some(vec![dim]),
        _ => match name {
            "pretrained.norm.weight"
            | "pretrained.norm.bias"
            | "backbone.layernorm.weight"
            | "backbone.layernorm.bias" => Some(vec![dim]),
            _ => None,
        },
    }
}

/// Checks every encoder tensor's shape against the architecture the cls token's width implies,
/// and that every value is finite, before any tensor is used (a wrong shape would otherwise
/// surface as a panic deep in the kernels, a NaN as all-NaN features).
fn check_architecture(tensors: &HashMap<String, Tensor>, layout: Layout) -> Result<(), String> {
    let (cls_name, pos_name) = match layout {
        Layout::Official => ("pretrained.cls_token", "pretrained.pos_embed"),
        Layout::Transformers => (
            "backbone.embeddings.cls_token",
            "backbone.embeddings.position_embeddings",
        ),
    };
    let dim = match tensors.get(cls_name).map(|t| t.dims().to_vec()) {
        Some(d) if d.len() == 3 && d[0] == 1 && d[1] == 1 && d[2] > 0 => d[2],
        Some(d) => {
            return Err(format!(
                "tensor {cls_name}: expected shape [1, 1, dim], found {d:?}"
            ));
        }
        None => return Ok(()), // reported with the other missing tensors
    };
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        let t = &tensors[name];
        let found = t.dims();
        if name == pos_name {
            let square = found.len() == 3 && found[0] == 1 && found[1] > 1 && found[2] == dim && {
                let p = found[1] - 1;
                let g = (p as f64).sqrt().round() as usize;
                g * g == p
            };
            if !square {
                return Err(format!(
                    "tensor {name}: expected shape [1, 1 + g*g, {dim}] (cls + a square patch grid), found {found:?}"
                ));
            }
        } else if let Some(expected) = expected_shape(name, layout, dim) {
            if found != expected.as_slice() {
                return Err(format!(
                    "tensor {name}: expected shape {expected:?} (embedding width {dim} from {cls_name}), found {found:?}"
                ));
            }
        } else {
            continue;
        }
        let values: Vec<f32> = t
            .flatten_all()
            .and_then(|v| v.to_vec1())
            .map_err(|e| format!("tensor {name}: {e}"))?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "tensor {name}: value {} at flat index {i} is not finite",
                values[i]
            ));
        }
    }
    Ok(())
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
    /// Loads weights from `.pth` (PyTorch zip pickle) or `.safetensors`, detecting the layout,
    /// for the fastest implementation on `device` ([`Ops::for_device`]).
    /// A file that does not hold the encoder is an error listing missing and unexpected tensors.
    pub fn load(path: &Path, cfg: EncoderConfig, device: &Device) -> Result<Self, EncoderError> {
        Self::load_with_ops(path, cfg, device, Ops::for_device(device, Compute::F32))
    }

    /// [`Encoder::load`] with the implementation chosen (tests run both on the CPU).
    pub fn load_with_ops(
        path: &Path,
        cfg: EncoderConfig,
        device: &Device,
        ops: Ops,
    ) -> Result<Self, EncoderError> {
        if ops == Ops::FusedCpu && !device.is_cpu() {
            return Err(EncoderError::Input(
                "the fused encoder kernels run on the CPU only".into(),
            ));
        }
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
        check_architecture(&tensors, layout).map_err(err)?;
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
        let encoder = encoder?.ok_or_else(|| err("incomplete weights".into()))?;
        match ops {
            Ops::Candle(Compute::F32) => Ok(encoder),
            Ops::Candle(Compute::F16) => encoder.into_matmul_dtype(DType::F16),
            Ops::FusedCpu => encoder.into_fused(),
        }
    }

    /// Casts the linear layers' weights to `dtype` (LayerNorm and LayerScale stay f32).
    fn into_matmul_dtype(mut self, dtype: DType) -> Result<Self, EncoderError> {
        if let Blocks::Candle(blocks) = &mut self.blocks {
            for b in blocks.iter_mut() {
                b.qkv = b.qkv.to_dtype(dtype)?;
                b.proj = b.proj.to_dtype(dtype)?;
                b.fc1 = b.fc1.to_dtype(dtype)?;
                b.fc2 = b.fc2.to_dtype(dtype)?;
            }
        }
        Ok(self)
    }

    /// Converts the blocks' weights for [`Ops::FusedCpu`].
    fn into_fused(mut self) -> Result<Self, EncoderError> {
        if let Blocks::Candle(blocks) = &self.blocks {
            let fused = blocks
                .iter()
                .map(Block::to_fused)
                .collect::<Result<_, _>>()?;
            self.blocks = Blocks::FusedCpu {
                blocks: fused,
                norm: layer_norm_params(&self.norm)?,
            };
        }
        Ok(self)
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
        // Every block index that any tensor names: a block missing one tensor is reported by
        // that tensor's name, not as a shorter model.
        let present = block_count(w.tensors.keys(), block_prefix);
        for i in 0..present {
            if let Some(block) = take_block(w, layout, &format!("{block_prefix}{i}."))? {
                blocks.push(block);
            }
        }
        let needed = cfg.version.blocks().iter().copied().max().unwrap_or(0) + 1;
        // A block with a missing tensor is already named by that tensor.
        if present < needed {
            w.missing.push(format!(
                "{block_prefix}{present}.* .. {block_prefix}{}.* (the checkpoint has {present} blocks, {needed} are needed)",
                needed - 1
            ));
        }
        let (Some(cls), Some(pos), Some(pw), Some(pb), Some(nw), Some(nb)) =
            (cls, pos, pw, pb, norm_w, norm_b)
        else {
            return Ok(None);
        };
        Self::assemble(cfg, [cls, pos, pw, pb, nw, nb], blocks, device).map(Some)
    }

    /// The encoder from its embedding tensors (cls, pos, patch weight, patch bias, norm weight,
    /// norm bias) and blocks, after checking the position grid and the heads.
    fn assemble(
        cfg: EncoderConfig,
        [cls, pos, pw, pb, nw, nb]: [Tensor; 6],
        blocks: Vec<Block>,
        device: &Device,
    ) -> Result<Self, EncoderError> {
        let dim = cls.dim(D::Minus1)?;
        let positions = pos.dim(1)? - 1;
        let grid = (positions as f64).sqrt().round() as usize;
        if grid * grid != positions {
            return Err(EncoderError::Input(format!(
                "position embedding has {positions} patches, not a square grid"
            )));
        }
        let heads = cfg.heads.unwrap_or((dim / 64).max(1));
        if heads == 0 || dim % heads != 0 {
            return Err(EncoderError::Input(format!(
                "{heads} attention heads do not divide the embedding width {dim}"
            )));
        }
        let cls = cls.reshape((1, 1, dim))?;
        let pos = pos.reshape((1 + positions, dim))?;
        let cls_pos = pos.i(0..1)?.reshape((1, 1, dim))?;
        let pos_grid: Vec<f32> = pos.i(1..)?.flatten_all()?.to_vec1()?;
        Ok(Self {
            cfg,
            dim,
            heads,
            grid,
            patch_weight: pw,
            patch_bias: pb.reshape((1, dim, 1, 1))?,
            cls,
            cls_pos,
            pos_grid,
            blocks: Blocks::Candle(blocks),
            norm: LayerNorm::new(nw, nb, LN_EPS),
            pos_cache: Mutex::new(HashMap::new()),
            device: device.clone(),
        })
    }

    /// The weights as plain row-major arrays (linear layers as (in, out)), for export.
    pub fn export_weights(&self) -> Result<EncoderWeights, EncoderError> {
        let (blocks, norm) = match &self.blocks {
            Blocks::Candle(blocks) => (
                blocks
                    .iter()
                    .map(Block::to_fused)
                    .collect::<Result<Vec<_>, _>>()?,
                layer_norm_params(&self.norm)?,
            ),
            Blocks::FusedCpu { blocks, norm } => (blocks.clone(), norm.clone()),
        };
        let cls = to_vec(&self.cls.broadcast_add(&self.cls_pos)?)?;
        Ok(EncoderWeights {
            dim: self.dim,
            heads: self.heads,
            patch: PATCH,
            patch_weight: to_vec(&self.patch_weight)?,
            patch_bias: to_vec(&self.patch_bias)?,
            cls_with_position: cls,
            feature_block: self.cfg.version.blocks()[3],
            blocks,
            norm,
            ln_eps: LN_EPS as f32,
        })
    }

    /// The patch position embeddings for an h x w patch grid, (h w, dim) row-major: what the
    /// forward pass adds, interpolated once (export bakes them as a constant).
    pub fn position_embedding_values(&self, h: usize, w: usize) -> Result<Vec<f32>, EncoderError> {
        to_vec(&self.position_embedding(h, w)?)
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
        // Softmax in f32 whatever the products' dtype (as autocast).
        let scores = q.matmul(&k.t()?)?;
        let att = candle_nn::ops::softmax_last_dim(&scores.to_dtype(DType::F32)?)?
            .to_dtype(scores.dtype())?;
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
        let x = Tensor::cat(&[&cls, &tokens], 1)?;
        let wanted = self.cfg.version.blocks();
        match &self.blocks {
            Blocks::Candle(blocks) => self.forward_candle(blocks, x, wanted, (h, w)),
            Blocks::FusedCpu { blocks, norm } => {
                self.forward_fused(blocks, norm, &x, wanted, (h, w))
            }
        }
    }

    /// The blocks op by op in candle, from the tokens (B, 1 + h w, dim).
    fn forward_candle(
        &self,
        blocks: &[Block],
        mut x: Tensor,
        wanted: [usize; 4],
        (h, w): (usize, usize),
    ) -> Result<Vec<Tensor>, EncoderError> {
        let b = x.dim(0)?;
        let last = wanted.iter().copied().max().unwrap_or(0);
        let mut outputs = Vec::with_capacity(4);
        for (i, block) in blocks.iter().enumerate().take(last + 1) {
            // The residual stream stays f32; the products run in the weights' dtype.
            let a = self.attention(block, &block.norm1.forward(&x)?)?;
            x = (&x + a.to_dtype(DType::F32)?.broadcast_mul(&block.ls1)?)?;
            let hidden = block.fc1.forward(&block.norm2.forward(&x)?)?.gelu_erf()?;
            let m = block.fc2.forward(&hidden)?.to_dtype(DType::F32)?;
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

    /// The blocks with the fused CPU kernels, in place on one token buffer.
    fn forward_fused(
        &self,
        blocks: &[FusedBlock],
        (norm_w, norm_b): &(Vec<f32>, Vec<f32>),
        tokens: &Tensor,
        wanted: [usize; 4],
        (h, w): (usize, usize),
    ) -> Result<Vec<Tensor>, EncoderError> {
        let (batch, n, dim) = tokens.dims3()?;
        let shape = encoder_cpu::Shape {
            batch,
            tokens: n,
            dim,
            heads: self.heads,
        };
        let mut x: Vec<f32> = tokens.flatten_all()?.to_vec1()?;
        let mut scratch = encoder_cpu::Scratch::default();
        let mut normed = vec![0.0f32; x.len()];
        let last = wanted.iter().copied().max().unwrap_or(0);
        let mut outputs = Vec::with_capacity(4);
        for (i, block) in blocks.iter().enumerate().take(last + 1) {
            block.forward(&mut x, shape, &mut scratch);
            if wanted.contains(&i) {
                encoder_cpu::layer_norm(&x, norm_w, norm_b, &mut normed);
                let map = encoder_cpu::patch_tokens_to_chw(&normed, shape);
                outputs.push(Tensor::from_vec(map, (batch, dim, h, w), &self.device)?);
            }
        }
        Ok(outputs)
    }
}

/// Writes a ViT-S/14 checkpoint with random weights (N(0, 0.02), unit final norm) under the
/// official Depth-Anything tensor names to `path`: what the benchmarks load where the real
/// weights cannot be downloaded.
pub fn write_random_vits(path: &std::path::Path) -> candle_core::Result<()> {
    use candle_core::{DType, Device, Tensor};
    let dev = Device::Cpu;
    let (c, hidden) = (384usize, 1536usize);
    let r = |shape: &[usize]| Tensor::randn(0f32, 0.02, shape, &dev);
    let mut t: HashMap<String, Tensor> = HashMap::new();
    t.insert("pretrained.cls_token".into(), r(&[1, 1, c])?);
    t.insert("pretrained.pos_embed".into(), r(&[1, 1 + 37 * 37, c])?);
    t.insert(
        "pretrained.patch_embed.proj.weight".into(),
        r(&[c, 3, 14, 14])?,
    );
    t.insert("pretrained.patch_embed.proj.bias".into(), r(&[c])?);
    for i in 0..12 {
        let p = format!("pretrained.blocks.{i}.");
        for (n, shape) in [
            ("norm1.weight", vec![c]),
            ("norm1.bias", vec![c]),
            ("attn.qkv.weight", vec![3 * c, c]),
            ("attn.qkv.bias", vec![3 * c]),
            ("attn.proj.weight", vec![c, c]),
            ("attn.proj.bias", vec![c]),
            ("ls1.gamma", vec![c]),
            ("norm2.weight", vec![c]),
            ("norm2.bias", vec![c]),
            ("mlp.fc1.weight", vec![hidden, c]),
            ("mlp.fc1.bias", vec![hidden]),
            ("mlp.fc2.weight", vec![c, hidden]),
            ("mlp.fc2.bias", vec![c]),
            ("ls2.gamma", vec![c]),
        ] {
            t.insert(format!("{p}{n}"), r(&shape)?);
        }
    }
    t.insert(
        "pretrained.norm.weight".into(),
        Tensor::ones(c, DType::F32, &dev)?,
    );
    t.insert(
        "pretrained.norm.bias".into(),
        Tensor::zeros(c, DType::F32, &dev)?,
    );
    candle_core::safetensors::save(&t, path)
}
