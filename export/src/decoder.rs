//! `decoder.onnx`: the ring of the last H feature maps (oldest first) -> bin probabilities and
//! the 4 x 7 grid (m). Batch norm is folded into the convolutions, ReLU6 is Clip, the adaptive
//! average pool is a MatMul with its (fixed) pooling matrix. The scratch baseline takes the ring
//! of normalised RGB frames instead and runs its encoder inside the graph.

use std::collections::BTreeMap;

use depthgen_train::model::{
    BN_EPS, ConvSpec, DecoderLayout, EncoderKind, ModelShape, SCRATCH_STRIDE, decoder_layout,
};
use depthgen_train::optim::NamedTensor;
use depthgen_train::trainer::RunConfig;

use crate::ExportError;
use crate::graph::{Elem, ExportedGraph, GraphBuilder};

/// Input binding of the decoder graph.
pub const FEATURES_INPUT: &str = "features";
/// Input binding of the scratch baseline's graph.
pub const FRAMES_INPUT: &str = "frames";
/// Output bindings.
pub const GRID_OUTPUT: &str = "grid";
pub const PROBABILITIES_OUTPUT: &str = "probabilities";

fn tensor<'a>(
    tensors: &'a BTreeMap<String, NamedTensor>,
    name: &str,
    shape: &[usize],
) -> Result<&'a [f32], ExportError> {
    let t = tensors
        .get(name)
        .ok_or_else(|| ExportError::Weights(format!("missing tensor {name}")))?;
    if t.shape != shape {
        return Err(ExportError::Weights(format!(
            "tensor {name}: expected shape {shape:?}, found {:?}",
            t.shape
        )));
    }
    Ok(&t.values)
}

/// Weight, its (out, in / groups, k, k) shape, and bias.
type FoldedConv = (Vec<f32>, [usize; 4], Vec<f32>);

/// Convolution weight and bias with the batch norm `prefix.bn.*` folded in:
/// W' = W gamma / sqrt(var + eps), b' = beta - mean gamma / sqrt(var + eps).
fn folded_conv(
    tensors: &BTreeMap<String, NamedTensor>,
    prefix: &str,
    spec: &ConvSpec,
) -> Result<FoldedConv, ExportError> {
    let cin_g = spec.cin / spec.groups;
    let dims = [spec.cout, cin_g, spec.kernel, spec.kernel];
    let weight = tensors
        .get(&format!("{prefix}.weight"))
        .ok_or_else(|| ExportError::Weights(format!("missing tensor {prefix}.weight")))?;
    // 1x1 convolutions may be stored (out, in).
    let expected_4d = dims.to_vec();
    let expected_2d = vec![spec.cout, cin_g];
    if weight.shape != expected_4d && !(spec.kernel == 1 && weight.shape == expected_2d) {
        return Err(ExportError::Weights(format!(
            "tensor {prefix}.weight: expected shape {expected_4d:?}, found {:?}",
            weight.shape
        )));
    }
    let c = [spec.cout];
    let gamma = tensor(tensors, &format!("{prefix}.bn.gamma"), &c)?;
    let beta = tensor(tensors, &format!("{prefix}.bn.beta"), &c)?;
    let mean = tensor(tensors, &format!("{prefix}.bn.running_mean"), &c)?;
    let var = tensor(tensors, &format!("{prefix}.bn.running_var"), &c)?;
    let per_out = cin_g * spec.kernel * spec.kernel;
    let mut w = weight.values.clone();
    let mut b = vec![0f32; spec.cout];
    for o in 0..spec.cout {
        if var[o].is_nan() || var[o] < 0.0 {
            return Err(ExportError::Weights(format!(
                "tensor {prefix}.bn.running_var[{o}] = {}: a variance must be >= 0",
                var[o]
            )));
        }
        let scale = f64::from(gamma[o]) / (f64::from(var[o]) + BN_EPS).sqrt();
        for v in &mut w[o * per_out..(o + 1) * per_out] {
            *v = (f64::from(*v) * scale) as f32;
        }
        b[o] = (f64::from(beta[o]) - f64::from(mean[o]) * scale) as f32;
    }
    Ok((w, dims, b))
}

fn conv_bn(
    g: &mut GraphBuilder,
    tensors: &BTreeMap<String, NamedTensor>,
    prefix: &str,
    spec: &ConvSpec,
    x: &str,
) -> Result<String, ExportError> {
    let (w, dims, b) = folded_conv(tensors, prefix, spec)?;
    let mut y = g.conv(
        prefix,
        x,
        &w,
        dims,
        &b,
        spec.stride,
        spec.groups,
        spec.kernel / 2,
    )?;
    if spec.relu6 {
        y = g.relu6(&format!("{prefix}.relu6"), &y)?;
    }
    if spec.pool {
        use crate::graph::Attr;
        y = g.op(
            "MaxPool",
            &format!("{prefix}.pool"),
            &[&y],
            &[
                ("kernel_shape", Attr::Ints(vec![2, 2])),
                ("strides", Attr::Ints(vec![2, 2])),
            ],
        );
    }
    Ok(y)
}

/// PyTorch's adaptive average pooling from (h, w) to (rows, cols) as an (h w, rows cols) matrix:
/// cell (r, c) averages rows floor(r h / rows) .. ceil((r + 1) h / rows), and columns alike.
pub fn adaptive_pool_matrix((h, w): (usize, usize), (rows, cols): (usize, usize)) -> Vec<f32> {
    let range = |i: usize, n_in: usize, n_out: usize| {
        let start = (i * n_in) / n_out;
        let end = ((i + 1) * n_in).div_ceil(n_out);
        start..end
    };
    let mut m = vec![0f32; h * w * rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let (ry, rx) = (range(r, h, rows), range(c, w, cols));
            let area = (ry.len() * rx.len()) as f32;
            for y in ry {
                for x in rx.clone() {
                    m[(y * w + x) * rows * cols + r * cols + c] = 1.0 / area;
                }
            }
        }
    }
    m
}

/// The decoder graph of a trained run, from its config and named weights (`weights.safetensors`),
/// in order: the input (with the scratch encoder for baseline runs), the stacked history, the
/// stem and inverted-residual blocks, the pool to the grid, and the bin-softmax head.
pub fn decoder_graph(
    run: &RunConfig,
    tensors: &BTreeMap<String, NamedTensor>,
) -> Result<ExportedGraph, ExportError> {
    let shape = &run.shape;
    let history = shape.history;
    let (h, w) = shape.feature_hw;
    let (rows, cols) = shape.grid;
    let k = shape.bins;
    if history == 0 || h == 0 || w == 0 || rows == 0 || cols == 0 || k < 2 {
        return Err(ExportError::Shape(format!(
            "run shape {shape:?}: history, feature grid, output grid and bins must be positive (bins >= 2)"
        )));
    }
    if run.bins_m.len() != k {
        return Err(ExportError::Shape(format!(
            "run has {} bin centres for {k} bins",
            run.bins_m.len()
        )));
    }
    let mut g = GraphBuilder::new("depthgen_decoder");
    let input = decoder_input(&mut g, shape, tensors)?;
    let cin = shape.decoder_input_channels();
    let x = g.reshape("stack", &input, &[1, cin as i64, h as i64, w as i64]);
    let layout: DecoderLayout = decoder_layout(shape.decoder, cin);
    let x = decoder_body(&mut g, tensors, &layout, x)?;
    let (oh, ow) = (layout.out_size(h), layout.out_size(w));
    let width = layout.width;
    // Adaptive average pool to the grid: (1, C, oh ow) x (oh ow, rows cols).
    let flat = g.reshape("pool.flatten", &x, &[1, width as i64, (oh * ow) as i64]);
    let pool = g.constant(
        "pool.matrix",
        &[oh * ow, rows * cols],
        &adaptive_pool_matrix((oh, ow), (rows, cols)),
        false,
    )?;
    let pooled = g.op("MatMul", "pool.matmul", &[&flat, &pool], &[]);
    let pooled = g.reshape(
        "pool",
        &pooled,
        &[1, width as i64, rows as i64, cols as i64],
    );
    bin_softmax_head(&mut g, run, tensors, &pooled, width)?;
    Ok(g.finish(&format!(
        "depthgen {} decoder ({:?} encoder), history {history}, grid {rows}x{cols}, {k} bins",
        shape.decoder, shape.encoder
    )))
}

/// The graph's input: cached features, or frames through the scratch encoder (each frame alone,
/// or the history stacked on channels first when it is fused).
fn decoder_input(
    g: &mut GraphBuilder,
    shape: &ModelShape,
    tensors: &BTreeMap<String, NamedTensor>,
) -> Result<String, ExportError> {
    let (history, (h, w)) = (shape.history, shape.feature_hw);
    match shape.encoder {
        EncoderKind::Cached => {
            let c = shape.feature_channels;
            Ok(g.input(FEATURES_INPUT, Elem::F32, &[history, c, h, w]))
        }
        EncoderKind::Scratch => {
            let (ih, iw) = (h * SCRATCH_STRIDE, w * SCRATCH_STRIDE);
            let mut x = g.input(FRAMES_INPUT, Elem::F32, &[history, 3, ih, iw]);
            let cin = shape.scratch_input_channels();
            if shape.fused_history {
                x = g.reshape("frames.fused", &x, &[1, cin as i64, ih as i64, iw as i64]);
            }
            let mut side = (ih, iw);
            for (i, spec) in shape.scratch_layout().iter().enumerate() {
                x = conv_bn(g, tensors, &format!("scratch.0.layers.{i}"), spec, &x)?;
                side = (spec.out_size(side.0), spec.out_size(side.1));
            }
            if side != (h, w) {
                return Err(ExportError::Shape(format!(
                    "scratch encoder maps {ih}x{iw} to {}x{}, the run expects {h}x{w}",
                    side.0, side.1
                )));
            }
            Ok(x)
        }
    }
}

/// The stem, then the inverted-residual blocks (expand, depthwise, project; residual where the
/// shapes allow).
fn decoder_body(
    g: &mut GraphBuilder,
    tensors: &BTreeMap<String, NamedTensor>,
    layout: &DecoderLayout,
    mut x: String,
) -> Result<String, ExportError> {
    for (i, spec) in layout.stem.iter().enumerate() {
        x = conv_bn(g, tensors, &format!("decoder.stem.{i}"), spec, &x)?;
    }
    for (j, block) in layout.blocks.iter().enumerate() {
        let [e, d, p] = block.convs();
        let prefix = format!("decoder.blocks.{j}");
        let mut y = conv_bn(g, tensors, &format!("{prefix}.expand"), &e, &x)?;
        y = conv_bn(g, tensors, &format!("{prefix}.depthwise"), &d, &y)?;
        y = conv_bn(g, tensors, &format!("{prefix}.project"), &p, &y)?;
        x = if block.residual() {
            g.op("Add", &format!("{prefix}.residual"), &[&x, &y], &[])
        } else {
            y
        };
    }
    Ok(x)
}

/// The 1x1 head to K logits per cell, the softmax over bins and the grid as sum_k p_k b_k
/// (thesis fig. 2.6); both are outputs.
fn bin_softmax_head(
    g: &mut GraphBuilder,
    run: &RunConfig,
    tensors: &BTreeMap<String, NamedTensor>,
    pooled: &str,
    width: usize,
) -> Result<(), ExportError> {
    use crate::graph::Attr;
    let (k, (rows, cols)) = (run.shape.bins, run.shape.grid);
    let head_w = tensor(tensors, "decoder.head.weight", &[k, width])?;
    let head_b = tensor(tensors, "decoder.head.bias", &[k])?;
    let logits = g.conv("head", pooled, head_w, [k, width, 1, 1], head_b, 1, 1, 0)?;
    let p = g.op(
        "Softmax",
        PROBABILITIES_OUTPUT,
        &[&logits],
        &[("axis", Attr::Int(1))],
    );
    let bins: Vec<f32> = run.bins_m.iter().map(|&b| b as f32).collect();
    let bins = g.constant("bins", &[1, k, 1, 1], &bins, false)?;
    let weighted = g.op("Mul", "grid.weighted", &[&p, &bins], &[]);
    let axes = g.constant_i64("grid.axes", &[1], &[1]);
    let grid = g.op(
        "ReduceSum",
        GRID_OUTPUT,
        &[&weighted, &axes],
        &[("keepdims", Attr::Int(0))],
    );
    g.output(&p, Elem::F32, &[1, k, rows, cols]);
    g.output(&grid, Elem::F32, &[1, rows, cols]);
    Ok(())
}
