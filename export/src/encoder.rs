//! `encoder.onnx`: one frame -> the feature map the decoder reads (the last intermediate layer,
//! final-normed, (1, dim, h, w)). The position embeddings are interpolated at export time and
//! baked as a constant; LayerNorm is decomposed into primitive ops and GELU goes through Erf, so
//! the graph stays inside TensorRT 8.5's ONNX operator set.
//!
//! Two inputs are offered. `Camera`: (1, H, W, 3) float32 pixel values 0..255 at the camera size,
//! with the bicubic resize (two MatMuls with fixed interpolation matrices: TensorRT 8.5's Resize
//! has no cubic mode) and the ImageNet normalisation inside the graph; float32 because TensorRT
//! 8.5 has no UINT8 tensors. `Normalized`: (1, 3, h, w) float32 at the encoder size, already
//! normalised as `depthgen features` does.

use depthgen_train::EncoderWeights;
use depthgen_train::FusedBlock;
use depthgen_train::bicubic::axis_weights;
use depthgen_train::preprocess::{IMAGENET_MEAN, IMAGENET_STD};
use serde::{Deserialize, Serialize};

use crate::ExportError;
use crate::graph::{Attr, Elem, ExportedGraph, GraphBuilder};

/// Input binding of the encoder graph.
pub const IMAGE_INPUT: &str = "image";
/// Output binding of the encoder graph.
pub const FEATURES_OUTPUT: &str = "features";

/// What the encoder graph takes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum EncoderInput {
    /// (1, height, width, 3) float32 RGB pixel values in 0..255; resize and normalisation inside.
    Camera { height: usize, width: usize },
    /// (1, 3, h, w) float32 at the encoder size, ImageNet-normalised.
    Normalized,
}

/// The (out, in) matrix of the bicubic resize along one axis ([`axis_weights`], the code the
/// feature cache's preprocessing uses), so the in-graph resize is the same linear map.
pub fn resize_matrix(input: usize, output: usize) -> Vec<f32> {
    let scale = input as f32 / output as f32;
    let mut m = vec![0f32; output * input];
    for (o, (taps, weights)) in axis_weights(input, output, scale).into_iter().enumerate() {
        for (t, w) in taps.into_iter().zip(weights) {
            m[o * input + t] += w;
        }
    }
    m
}

fn check_len(what: &str, values: &[f32], expected: usize) -> Result<(), ExportError> {
    if values.len() == expected {
        Ok(())
    } else {
        Err(ExportError::Weights(format!(
            "{what}: expected {expected} values, found {}",
            values.len()
        )))
    }
}

/// The encoder graph for an `(input_h, input_w)` encoder input (multiples of the patch side).
/// `position` is the interpolated position embedding for that size, (h w, dim). Built in order:
/// input (with the in-graph preprocessing), token embedding, the blocks up to the feature
/// block, the final norm and the patch tokens as a feature map.
pub fn encoder_graph(
    weights: &EncoderWeights,
    position: &[f32],
    (input_h, input_w): (usize, usize),
    input: EncoderInput,
) -> Result<ExportedGraph, ExportError> {
    check_encoder_weights(weights, position, (input_h, input_w))?;
    let (dim, heads, patch) = (weights.dim, weights.heads, weights.patch);
    let (h, w) = (input_h / patch, input_w / patch);
    let mut g = GraphBuilder::new("depthgen_encoder");
    let image = image_input(&mut g, (input_h, input_w), input)?;
    let mut x = embed_tokens(&mut g, weights, position, &image, (h, w))?;
    let attention = AttentionConstants::new(&mut g, dim / heads)?;
    for (i, b) in weights
        .blocks
        .iter()
        .enumerate()
        .take(weights.feature_block + 1)
    {
        let shape = TokenShape {
            tokens: 1 + h * w,
            dim,
            heads,
        };
        x = encoder_block(
            &mut g,
            &format!("blocks.{i}"),
            b,
            &x,
            (shape, &attention),
            weights.ln_eps,
        )?;
    }
    feature_map(&mut g, weights, &x, (h, w))?;
    Ok(g.finish(&format!(
        "Depth-Anything ViT encoder (width {dim}, {heads} heads, {} blocks), input {input_h}x{input_w}, features after block {}",
        weights.feature_block + 1,
        weights.feature_block
    )))
}

/// The input size against the patch side, the heads against the width, and every length the
/// embedding and norm use.
fn check_encoder_weights(
    weights: &EncoderWeights,
    position: &[f32],
    (input_h, input_w): (usize, usize),
) -> Result<(), ExportError> {
    let (dim, heads, patch) = (weights.dim, weights.heads, weights.patch);
    if patch == 0 || input_h == 0 || input_w == 0 || input_h % patch != 0 || input_w % patch != 0 {
        return Err(ExportError::Shape(format!(
            "encoder input {input_h}x{input_w} is not a positive multiple of the patch side {patch}"
        )));
    }
    if heads == 0 || dim % heads != 0 {
        return Err(ExportError::Shape(format!(
            "{heads} heads do not divide the width {dim}"
        )));
    }
    if weights.feature_block >= weights.blocks.len() {
        return Err(ExportError::Weights(format!(
            "features are taken after block {}, the weights hold {} blocks",
            weights.feature_block,
            weights.blocks.len()
        )));
    }
    let (h, w) = (input_h / patch, input_w / patch);
    check_len("position embedding", position, h * w * dim)?;
    check_len(
        "patch embedding",
        &weights.patch_weight,
        dim * 3 * patch * patch,
    )?;
    check_len("patch bias", &weights.patch_bias, dim)?;
    check_len("cls token", &weights.cls_with_position, dim)?;
    check_len("norm.weight", &weights.norm.0, dim)?;
    check_len("norm.bias", &weights.norm.1, dim)
}

/// The graph's input and, for camera frames, the bicubic resize and ImageNet normalisation.
fn image_input(
    g: &mut GraphBuilder,
    (input_h, input_w): (usize, usize),
    input: EncoderInput,
) -> Result<String, ExportError> {
    let (height, width) = match input {
        EncoderInput::Normalized => {
            return Ok(g.input(IMAGE_INPUT, Elem::F32, &[1, 3, input_h, input_w]));
        }
        EncoderInput::Camera { height, width } => (height, width),
    };
    if height == 0 || width == 0 {
        return Err(ExportError::Shape(format!(
            "camera size {height}x{width} must be positive"
        )));
    }
    let x = g.input(IMAGE_INPUT, Elem::F32, &[1, height, width, 3]);
    let mut x = g.transpose("preprocess.nchw", &x, &[0, 3, 1, 2]);
    if (height, width) != (input_h, input_w) {
        let rows = g.constant(
            "preprocess.resize_rows",
            &[input_h, height],
            &resize_matrix(height, input_h),
            false,
        )?;
        x = g.op("MatMul", "preprocess.resize_h", &[&rows, &x], &[]);
        // (width, input_w): the column matrix transposed.
        let cols = resize_matrix(width, input_w);
        let mut cols_t = vec![0f32; width * input_w];
        for o in 0..input_w {
            for i in 0..width {
                cols_t[i * input_w + o] = cols[o * width + i];
            }
        }
        let cols = g.constant("preprocess.resize_cols", &[width, input_w], &cols_t, false)?;
        x = g.op("MatMul", "preprocess.resize_w", &[&x, &cols], &[]);
    }
    // (x / 255 - mean) / std = x / (255 std) - mean / std: the resize preserves constants.
    let scale: Vec<f32> = IMAGENET_STD.iter().map(|s| 1.0 / (255.0 * s)).collect();
    let shift: Vec<f32> = IMAGENET_MEAN
        .iter()
        .zip(IMAGENET_STD)
        .map(|(m, s)| -m / s)
        .collect();
    let scale = g.constant("preprocess.scale", &[1, 3, 1, 1], &scale, false)?;
    let shift = g.constant("preprocess.shift", &[1, 3, 1, 1], &shift, false)?;
    let x = g.op("Mul", "preprocess.scaled", &[&x, &scale], &[]);
    Ok(g.op("Add", "preprocess", &[&x, &shift], &[]))
}

/// Patch embedding, tokens, the baked position embedding and the cls token in front.
fn embed_tokens(
    g: &mut GraphBuilder,
    weights: &EncoderWeights,
    position: &[f32],
    image: &str,
    (h, w): (usize, usize),
) -> Result<String, ExportError> {
    let (dim, patch) = (weights.dim, weights.patch);
    let patches = g.conv(
        "patch_embed",
        image,
        &weights.patch_weight,
        [dim, 3, patch, patch],
        &weights.patch_bias,
        patch,
        1,
        0,
    )?;
    let flat = g.reshape("tokens.flatten", &patches, &[1, dim as i64, (h * w) as i64]);
    let tokens = g.transpose("tokens.transpose", &flat, &[0, 2, 1]);
    let pos = g.constant("pos_embed", &[1, h * w, dim], position, false)?;
    let tokens = g.op("Add", "tokens.pos", &[&tokens, &pos], &[]);
    let cls = g.constant("cls_token", &[1, 1, dim], &weights.cls_with_position, true)?;
    Ok(g.op(
        "Concat",
        "tokens",
        &[&cls, &tokens],
        &[("axis", Attr::Int(1))],
    ))
}

/// Constants every block's attention shares: the q/k/v indices and 1 / sqrt(head dim).
struct AttentionConstants {
    qkv_index: Vec<String>,
    scale: String,
}

impl AttentionConstants {
    fn new(g: &mut GraphBuilder, head_dim: usize) -> Result<Self, ExportError> {
        let qkv_index: Vec<String> = (0..3)
            .map(|i| g.constant_i64(&format!("attn.index{i}"), &[], &[i]))
            .collect();
        let scale = g.scalar("attn.scale", 1.0 / (head_dim as f32).sqrt())?;
        Ok(Self { qkv_index, scale })
    }
}

/// The token sequence's shape: tokens (cls + patches), width, heads.
#[derive(Debug, Clone, Copy)]
struct TokenShape {
    tokens: usize,
    dim: usize,
    heads: usize,
}

/// One pre-norm transformer block with layer scale: attention, then MLP, each residual.
fn encoder_block(
    g: &mut GraphBuilder,
    p: &str,
    b: &FusedBlock,
    x: &str,
    (shape, attention): (TokenShape, &AttentionConstants),
    eps: f32,
) -> Result<String, ExportError> {
    let dim = shape.dim;
    let hidden = b.fc1_b.len();
    for (what, values, expected) in [
        ("norm1.weight", &b.norm1.0, dim),
        ("norm1.bias", &b.norm1.1, dim),
        ("attn.qkv.weight", &b.qkv_w, dim * 3 * dim),
        ("attn.qkv.bias", &b.qkv_b, 3 * dim),
        ("attn.proj.weight", &b.proj_w, dim * dim),
        ("attn.proj.bias", &b.proj_b, dim),
        ("ls1", &b.ls1, dim),
        ("norm2.weight", &b.norm2.0, dim),
        ("norm2.bias", &b.norm2.1, dim),
        ("mlp.fc1.weight", &b.fc1_w, dim * hidden),
        ("mlp.fc2.weight", &b.fc2_w, hidden * dim),
        ("mlp.fc2.bias", &b.fc2_b, dim),
        ("ls2", &b.ls2, dim),
    ] {
        check_len(&format!("{p}.{what}"), values, expected)?;
    }
    let x = attention_residual(g, p, b, x, (shape, attention), eps)?;
    // MLP.
    let xn = g.layer_norm(&format!("{p}.norm2"), &x, &b.norm2.0, &b.norm2.1, eps)?;
    let hdn = g.linear(&format!("{p}.mlp.fc1"), &xn, &b.fc1_w, &b.fc1_b)?;
    let hdn = g.gelu(&format!("{p}.mlp.gelu"), &hdn)?;
    let m = g.linear(&format!("{p}.mlp.fc2"), &hdn, &b.fc2_w, &b.fc2_b)?;
    let ls2 = g.constant(&format!("{p}.ls2"), &[dim], &b.ls2, true)?;
    let m = g.op("Mul", &format!("{p}.ls2.mul"), &[&m, &ls2], &[]);
    Ok(g.op("Add", &format!("{p}.mlp.residual"), &[&x, &m], &[]))
}

/// x + ls1 * proj(softmax(q k^T / sqrt(d)) v) over the heads of norm1(x).
fn attention_residual(
    g: &mut GraphBuilder,
    p: &str,
    b: &FusedBlock,
    x: &str,
    (shape, attention): (TokenShape, &AttentionConstants),
    eps: f32,
) -> Result<String, ExportError> {
    let TokenShape {
        tokens: n,
        dim,
        heads,
    } = shape;
    let hd = dim / heads;
    let xn = g.layer_norm(&format!("{p}.norm1"), x, &b.norm1.0, &b.norm1.1, eps)?;
    let qkv = g.linear(&format!("{p}.attn.qkv"), &xn, &b.qkv_w, &b.qkv_b)?;
    let qkv = g.reshape(
        &format!("{p}.attn.split"),
        &qkv,
        &[1, n as i64, 3, heads as i64, hd as i64],
    );
    let qkv = g.transpose(&format!("{p}.attn.heads"), &qkv, &[2, 0, 3, 1, 4]);
    let gather = |g: &mut GraphBuilder, name: &str, idx: &str| {
        g.op(
            "Gather",
            &format!("{p}.attn.{name}"),
            &[&qkv, idx],
            &[("axis", Attr::Int(0))],
        )
    };
    let q = gather(g, "q", &attention.qkv_index[0]);
    let k = gather(g, "k", &attention.qkv_index[1]);
    let v = gather(g, "v", &attention.qkv_index[2]);
    let q = g.op(
        "Mul",
        &format!("{p}.attn.q_scaled"),
        &[&q, &attention.scale],
        &[],
    );
    let kt = g.transpose(&format!("{p}.attn.k_t"), &k, &[0, 1, 3, 2]);
    let scores = g.op("MatMul", &format!("{p}.attn.scores"), &[&q, &kt], &[]);
    let att = g.op(
        "Softmax",
        &format!("{p}.attn.softmax"),
        &[&scores],
        &[("axis", Attr::Int(-1))],
    );
    let o = g.op("MatMul", &format!("{p}.attn.mix"), &[&att, &v], &[]);
    let o = g.transpose(&format!("{p}.attn.merge_t"), &o, &[0, 2, 1, 3]);
    let o = g.reshape(&format!("{p}.attn.merge"), &o, &[1, n as i64, dim as i64]);
    let o = g.linear(&format!("{p}.attn.proj"), &o, &b.proj_w, &b.proj_b)?;
    let ls1 = g.constant(&format!("{p}.ls1"), &[dim], &b.ls1, true)?;
    let o = g.op("Mul", &format!("{p}.ls1.mul"), &[&o, &ls1], &[]);
    Ok(g.op("Add", &format!("{p}.attn.residual"), &[x, &o], &[]))
}

/// The final norm, the patch tokens without cls, as the (1, dim, h, w) output.
fn feature_map(
    g: &mut GraphBuilder,
    weights: &EncoderWeights,
    x: &str,
    (h, w): (usize, usize),
) -> Result<(), ExportError> {
    let (dim, n) = (weights.dim, 1 + h * w);
    let normed = g.layer_norm("norm", x, &weights.norm.0, &weights.norm.1, weights.ln_eps)?;
    let starts = g.constant_i64("patch_tokens.starts", &[1], &[1]);
    let ends = g.constant_i64("patch_tokens.ends", &[1], &[n as i64]);
    let axes = g.constant_i64("patch_tokens.axes", &[1], &[1]);
    let patch_tokens = g.op(
        "Slice",
        "patch_tokens",
        &[&normed, &starts, &ends, &axes],
        &[],
    );
    let chw = g.transpose("features.transpose", &patch_tokens, &[0, 2, 1]);
    let features = g.reshape(FEATURES_OUTPUT, &chw, &[1, dim as i64, h as i64, w as i64]);
    g.output(&features, Elem::F32, &[1, dim, h, w]);
    Ok(())
}
