//! The decoder's memory-bound layers as burn backend extensions with their own backward: the
//! 3x3 depthwise convolution (MobileNetV2, thesis fig. 2.5) and training-mode batch norm fused
//! with the ReLU6 after it.
//!
//! Burn Flex runs a depthwise convolution's weight gradient as one small convolution per channel
//! (256-512 of them a layer), batch norm through transposing copies and about fifteen
//! element-wise passes, and ReLU6 as two more passes forward and two masks backward. Here each
//! layer is one pass over NCHW planes for the output and one or two for the gradients, parallel
//! over planes or channels (rayon), f32 with f64 channel sums. Other backends (wgpu) and dtypes
//! take burn's stock operations, which the tests use as the reference.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::{Autodiff, NodeId};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, DispatchDevice, ExtensionType, Flex, TensorMetadata};
use burn::backend::{Scalar, backend_extension};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{DType, Shape, Tensor, TensorData};
use rayon::prelude::*;

/// Whether `device` (autodiff or not) runs on burn Flex, where the kernels here apply.
pub fn is_flex(device: &burn::tensor::Device) -> bool {
    matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    )
}

/// A training-mode batch norm's output, batch mean and biased variance (C).
#[derive(Debug, ExtensionType)]
pub struct BatchNormOut<B: Backend> {
    /// The normalised (and, with ReLU6, clamped) activations, shaped as the input.
    pub output: FloatTensor<B>,
    /// Batch mean per channel.
    pub mean: FloatTensor<B>,
    /// Biased batch variance per channel.
    pub variance: FloatTensor<B>,
}

/// Forward operations the decoder needs beyond burn's; the default bodies are burn's stock ones.
#[backend_extension(Flex, Autodiff)]
pub trait DecoderOps: Backend {
    /// 3x3 depthwise convolution, padding 1, `weight` (C, 1, 3, 3), no bias.
    fn depthwise3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        stock_depthwise::<Self>(x, weight, stride)
    }

    /// Training-mode batch norm over (B, C, ...), then ReLU6 when `relu6`.
    fn batch_norm_relu6(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
    ) -> BatchNormOut<Self> {
        stock_batch_norm::<Self>(x, gamma, beta, epsilon, relu6)
    }

    /// Inference-mode batch norm with the running statistics, then ReLU6 when `relu6`.
    fn batch_norm_eval_relu6(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        running_mean: FloatTensor<Self>,
        running_var: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
    ) -> FloatTensor<Self> {
        let stats = [gamma, beta, running_mean, running_var];
        stock_batch_norm_eval::<Self>(x, stats, epsilon, relu6)
    }
}

/// The f32 backward passes of [`DecoderOps`] on an execution backend, for its autodiff.
pub trait DecoderGrads: Backend {
    /// Gradients of [`DecoderOps::depthwise3x3`] for its input (when `x_grad`) and weight.
    fn depthwise3x3_backward(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        stride: usize,
        x_grad: bool,
    ) -> (Option<FloatTensor<Self>>, FloatTensor<Self>);

    /// Gradients of [`DecoderOps::batch_norm_relu6`] for x, gamma and beta, from its inputs
    /// and the statistics it returned.
    #[allow(clippy::too_many_arguments)]
    fn batch_norm_relu6_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        variance: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
        output_grad: FloatTensor<Self>,
    ) -> [FloatTensor<Self>; 3];
}

fn stock_depthwise<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    stride: usize,
) -> FloatTensor<B> {
    let channels = weight.shape()[0];
    let options = ConvOptions::new([stride, stride], [1, 1], [1, 1], channels);
    B::conv2d(x, weight, None, options)
}

fn stock_batch_norm<B: Backend>(
    x: FloatTensor<B>,
    gamma: FloatTensor<B>,
    beta: FloatTensor<B>,
    epsilon: f64,
    relu6: bool,
) -> BatchNormOut<B> {
    let r = B::batch_norm_train(x, gamma, beta, epsilon);
    let output = if relu6 {
        B::float_clamp_max(B::relu(r.output), Scalar::Float(6.0))
    } else {
        r.output
    };
    BatchNormOut {
        output,
        mean: r.mean,
        variance: r.variance,
    }
}

fn stock_batch_norm_eval<B: Backend>(
    x: FloatTensor<B>,
    [gamma, beta, mean, var]: [FloatTensor<B>; 4],
    epsilon: f64,
    relu6: bool,
) -> FloatTensor<B> {
    let y = B::batch_norm(x, gamma, beta, mean, var, epsilon);
    if relu6 {
        B::float_clamp_max(B::relu(y), Scalar::Float(6.0))
    } else {
        y
    }
}

/// 3x3 depthwise convolution (padding 1): `x` (B, C, H, W), `weight` (C, 1, 3, 3).
pub fn depthwise3x3(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let channels = x.dims()[1];
    assert_eq!(weight.dims(), [channels, 1, 3, 3], "depthwise weight shape");
    assert!(stride >= 1, "depthwise stride is at least 1");
    Tensor::from_dispatch(<Dispatch as DecoderOps>::depthwise3x3(
        x.into_dispatch(),
        weight.into_dispatch(),
        stride,
    ))
}

/// Training-mode batch norm of (B, C, H, W), then ReLU6 when `relu6`: output, batch mean and
/// biased variance (what the running statistics take).
pub fn batch_norm_train(
    x: Tensor<4>,
    gamma: Tensor<1>,
    beta: Tensor<1>,
    epsilon: f64,
    relu6: bool,
) -> (Tensor<4>, Tensor<1>, Tensor<1>) {
    let channels = x.dims()[1];
    assert_eq!(gamma.dims(), [channels], "batch norm gamma shape");
    assert_eq!(beta.dims(), [channels], "batch norm beta shape");
    let out = <Dispatch as DecoderOps>::batch_norm_relu6(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        epsilon,
        relu6,
    );
    (
        Tensor::from_dispatch(out.output),
        Tensor::from_dispatch(out.mean),
        Tensor::from_dispatch(out.variance),
    )
}

/// Inference-mode batch norm of (B, C, H, W) with running statistics, then ReLU6 when `relu6`.
pub fn batch_norm_eval(
    x: Tensor<4>,
    [gamma, beta, running_mean, running_var]: [Tensor<1>; 4],
    epsilon: f64,
    relu6: bool,
) -> Tensor<4> {
    let channels = x.dims()[1];
    for (t, name) in [
        (&gamma, "gamma"),
        (&beta, "beta"),
        (&running_mean, "mean"),
        (&running_var, "variance"),
    ] {
        assert_eq!(t.dims(), [channels], "batch norm {name} shape");
    }
    Tensor::from_dispatch(<Dispatch as DecoderOps>::batch_norm_eval_relu6(
        x.into_dispatch(),
        gamma.into_dispatch(),
        beta.into_dispatch(),
        running_mean.into_dispatch(),
        running_var.into_dispatch(),
        epsilon,
        relu6,
    ))
}

// ---- Flex kernels -------------------------------------------------------------------------

type FlexTensor = FloatTensor<Flex>;

/// Contiguous f32 values of a Flex f32 tensor (copied only when strided).
fn values(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => std::borrow::Cow::Owned(
            t.to_contiguous()
                .as_slice::<f32>()
                .map(<[f32]>::to_vec)
                .unwrap_or_default(),
        ),
    }
}

fn flex_tensor(values: Vec<f32>, shape: impl Into<Shape>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape.into()))
}

/// Whether the kernels here take these tensors: all f32 and none empty (an empty one has no
/// planes to split the work into; burn's operations handle it).
fn all_f32<B: Backend>(tensors: &[&FloatTensor<B>]) -> bool {
    tensors
        .iter()
        .all(|t| t.dtype() == DType::F32 && t.shape().num_elements() > 0)
}

/// Sum of `a[i] * b[i]` in eight lanes (vectorises; plain f32 folding would not).
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for l in 0..8 {
            lanes[l] += x[l] * y[l];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// `dst[i] += k * src[i]`.
fn axpy(dst: &mut [f32], k: f32, src: &[f32]) {
    for (d, s) in dst.iter_mut().zip(src) {
        *d += k * s;
    }
}

/// Output side of a 3x3, padding 1 convolution with `stride`.
fn out_side(n: usize, stride: usize) -> usize {
    (n - 1) / stride + 1
}

/// Copies the `h x w` plane into the zero-bordered `(h + 2) x (w + 2)` buffer `padded`.
fn pad_plane(plane: &[f32], h: usize, w: usize, padded: &mut [f32]) {
    let pw = w + 2;
    padded[..pw].fill(0.0);
    padded[(h + 1) * pw..].fill(0.0);
    for (y, row) in plane.chunks_exact(w).enumerate() {
        let dst = &mut padded[(y + 1) * pw..(y + 2) * pw];
        dst[0] = 0.0;
        dst[1..=w].copy_from_slice(row);
        dst[w + 1] = 0.0;
    }
}

/// The `wo` inputs that tap `kx` of a padded row meets: `row[ox * stride + kx]`; a sub-slice at
/// stride 1, gathered into `scratch` otherwise.
fn taps<'a>(
    row: &'a [f32],
    kx: usize,
    stride: usize,
    wo: usize,
    scratch: &'a mut [f32],
) -> &'a [f32] {
    if stride == 1 {
        return &row[kx..kx + wo];
    }
    for (ox, s) in scratch[..wo].iter_mut().enumerate() {
        *s = row[ox * stride + kx];
    }
    &scratch[..wo]
}

fn kernel_of(weight: &[f32], c: usize) -> [f32; 9] {
    let mut k = [0.0; 9];
    k.copy_from_slice(&weight[9 * c..9 * c + 9]);
    k
}

/// Per-thread buffers of the depthwise kernels.
struct Scratch {
    padded: Vec<f32>,
    taps: Vec<f32>,
}

impl Scratch {
    fn new(h: usize, w: usize, wo: usize) -> Self {
        Self {
            padded: vec![0.0; (h + 2) * (w + 2)],
            taps: vec![0.0; wo],
        }
    }
}

fn flex_depthwise(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
    let [b, c, h, w] = x.shape().dims();
    let (ho, wo) = (out_side(h, stride), out_side(w, stride));
    let (xs, ws) = (values(&x), values(&weight));
    let pw = w + 2;
    let mut out = vec![0.0f32; b * c * ho * wo];
    out.par_chunks_mut(ho * wo).enumerate().for_each_init(
        || Scratch::new(h, w, wo),
        |s, (plane, out)| {
            pad_plane(&xs[plane * h * w..(plane + 1) * h * w], h, w, &mut s.padded);
            let k = kernel_of(&ws, plane % c);
            for (oy, orow) in out.chunks_exact_mut(wo).enumerate() {
                for ky in 0..3 {
                    let row = &s.padded[(oy * stride + ky) * pw..][..pw];
                    for kx in 0..3 {
                        axpy(orow, k[3 * ky + kx], taps(row, kx, stride, wo, &mut s.taps));
                    }
                }
            }
        },
    );
    flex_tensor(out, [b, c, ho, wo])
}

/// (batch, channels, plane size) of a (B, C, ...) tensor.
fn bn_dims(shape: &Shape) -> (usize, usize, usize) {
    let (b, c) = (shape[0], shape[1]);
    (b, c, shape.num_elements() / (b * c).max(1))
}

/// Per-channel `scale = gamma / sqrt(var + eps)`, `shift = beta - mean * scale`: forward and
/// backward both take them from here, so the backward's ReLU6 mask is the forward's bit for bit.
fn affine(gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32], epsilon: f64) -> Vec<(f32, f32)> {
    (0..gamma.len())
        .map(|ch| {
            let scale = f64::from(gamma[ch]) / (f64::from(var[ch]) + epsilon).sqrt();
            (
                scale as f32,
                (f64::from(beta[ch]) - f64::from(mean[ch]) * scale) as f32,
            )
        })
        .collect()
}

/// `activate(v * scale + shift)` over (B, C, p) values, `coef` per channel, one plane a task.
fn normalise(xs: &[f32], coef: &[(f32, f32)], p: usize, relu6: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; xs.len()];
    out.par_chunks_mut(p).enumerate().for_each(|(plane, dst)| {
        let (scale, shift) = coef[plane % coef.len()];
        for (d, &v) in dst.iter_mut().zip(&xs[plane * p..][..p]) {
            *d = activate(v * scale + shift, relu6);
        }
    });
    out
}

/// The layer's output from its pre-activation `v * scale + shift`.
fn activate(pre: f32, relu6: bool) -> f32 {
    if relu6 { pre.clamp(0.0, 6.0) } else { pre }
}

/// The output gradient passed back through ReLU6 (zero where it clamped).
fn through_relu6(dy: f32, pre: f32, relu6: bool) -> f32 {
    if relu6 && !(pre > 0.0 && pre < 6.0) {
        0.0
    } else {
        dy
    }
}

fn flex_batch_norm(
    x: FlexTensor,
    gamma: FlexTensor,
    beta: FlexTensor,
    epsilon: f64,
    relu6: bool,
) -> BatchNormOut<Flex> {
    let shape = x.shape();
    let (b, c, p) = bn_dims(&shape);
    let xs = values(&x);
    let count = (b * p) as f64;
    let stats: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let planes = (0..b).map(|n| &xs[(n * c + ch) * p..][..p]);
            let sum: f64 = planes
                .clone()
                .map(|v| f64::from(v.iter().sum::<f32>()))
                .sum();
            let mean = (sum / count) as f32;
            let sq: f64 = planes
                .map(|v| f64::from(v.iter().map(|&x| (x - mean) * (x - mean)).sum::<f32>()))
                .sum();
            (mean, (sq / count) as f32)
        })
        .collect();
    let (mean, var): (Vec<f32>, Vec<f32>) = stats.into_iter().unzip();
    let coef = affine(&values(&gamma), &values(&beta), &mean, &var, epsilon);
    let out = normalise(&xs, &coef, p, relu6);
    BatchNormOut {
        output: flex_tensor(out, shape),
        mean: flex_tensor(mean, [c]),
        variance: flex_tensor(var, [c]),
    }
}

fn flex_batch_norm_eval(
    x: FlexTensor,
    stats: [&FlexTensor; 4],
    epsilon: f64,
    relu6: bool,
) -> FlexTensor {
    let shape = x.shape();
    let (_, _, p) = bn_dims(&shape);
    let xs = values(&x);
    let [gamma, beta, mean, var] = stats.map(values);
    let coef = affine(&gamma, &beta, &mean, &var, epsilon);
    let out = normalise(&xs, &coef, p, relu6);
    flex_tensor(out, shape)
}

impl DecoderOps for Flex {
    fn depthwise3x3(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
        if all_f32::<Self>(&[&x, &weight]) {
            flex_depthwise(x, weight, stride)
        } else {
            stock_depthwise::<Self>(x, weight, stride)
        }
    }

    fn batch_norm_relu6(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        epsilon: f64,
        relu6: bool,
    ) -> BatchNormOut<Self> {
        if all_f32::<Self>(&[&x, &gamma, &beta]) {
            flex_batch_norm(x, gamma, beta, epsilon, relu6)
        } else {
            stock_batch_norm::<Self>(x, gamma, beta, epsilon, relu6)
        }
    }

    fn batch_norm_eval_relu6(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        running_mean: FlexTensor,
        running_var: FlexTensor,
        epsilon: f64,
        relu6: bool,
    ) -> FlexTensor {
        let stats = [&gamma, &beta, &running_mean, &running_var];
        if all_f32::<Self>(&[&x, stats[0], stats[1], stats[2], stats[3]]) {
            return flex_batch_norm_eval(x, stats, epsilon, relu6);
        }
        stock_batch_norm_eval::<Self>(x, [gamma, beta, running_mean, running_var], epsilon, relu6)
    }
}

impl DecoderGrads for Flex {
    /// Input gradient (the transposed convolution of `output_grad`, plane-parallel) and weight
    /// gradient (channel-parallel, the batch summed inside a task) of the depthwise convolution.
    fn depthwise3x3_backward(
        x: FlexTensor,
        weight: FlexTensor,
        output_grad: FlexTensor,
        stride: usize,
        x_grad: bool,
    ) -> (Option<FlexTensor>, FlexTensor) {
        let [b, c, h, w] = x.shape().dims();
        let [_, _, ho, wo] = output_grad.shape().dims();
        let (ws, gs) = (values(&weight), values(&output_grad));
        let pw = w + 2;
        let (plane_in, plane_out) = (h * w, ho * wo);
        let dx = x_grad.then(|| {
            let mut dx = vec![0.0f32; b * c * plane_in];
            dx.par_chunks_mut(plane_in).enumerate().for_each_init(
                || vec![0.0f32; (h + 2) * pw],
                |dpadded, (plane, dst)| {
                    dpadded.fill(0.0);
                    let k = kernel_of(&ws, plane % c);
                    let g = &gs[plane * plane_out..(plane + 1) * plane_out];
                    for (oy, grow) in g.chunks_exact(wo).enumerate() {
                        for ky in 0..3 {
                            let row = &mut dpadded[(oy * stride + ky) * pw..][..pw];
                            for kx in 0..3 {
                                let kv = k[3 * ky + kx];
                                if stride == 1 {
                                    axpy(&mut row[kx..kx + wo], kv, grow);
                                } else {
                                    for (ox, gv) in grow.iter().enumerate() {
                                        row[ox * stride + kx] += kv * gv;
                                    }
                                }
                            }
                        }
                    }
                    for (y, drow) in dst.chunks_exact_mut(w).enumerate() {
                        drow.copy_from_slice(&dpadded[(y + 1) * pw + 1..][..w]);
                    }
                },
            );
            flex_tensor(dx, [b, c, h, w])
        });
        let xs = values(&x);
        let dw: Vec<[f32; 9]> = (0..c)
            .into_par_iter()
            .map_init(
                || Scratch::new(h, w, wo),
                |s, ch| {
                    let mut dk = [0.0f64; 9];
                    for n in 0..b {
                        let plane = n * c + ch;
                        pad_plane(&xs[plane * plane_in..][..plane_in], h, w, &mut s.padded);
                        let g = &gs[plane * plane_out..][..plane_out];
                        let mut tap = [0.0f32; 9];
                        for (oy, grow) in g.chunks_exact(wo).enumerate() {
                            for ky in 0..3 {
                                let row = &s.padded[(oy * stride + ky) * pw..][..pw];
                                for kx in 0..3 {
                                    tap[3 * ky + kx] +=
                                        dot(grow, taps(row, kx, stride, wo, &mut s.taps));
                                }
                            }
                        }
                        for (d, t) in dk.iter_mut().zip(tap) {
                            *d += f64::from(t);
                        }
                    }
                    dk.map(|v| v as f32)
                },
            )
            .collect();
        (dx, flex_tensor(dw.concat(), [c, 1, 3, 3]))
    }

    fn batch_norm_relu6_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        mean: FlexTensor,
        variance: FlexTensor,
        epsilon: f64,
        relu6: bool,
        output_grad: FlexTensor,
    ) -> [FlexTensor; 3] {
        let shape = x.shape();
        let (b, c, p) = bn_dims(&shape);
        let (xs, gs, ms, vs, dys) = (
            values(&x),
            values(&gamma),
            values(&mean),
            values(&variance),
            values(&output_grad),
        );
        let count = (b * p) as f64;
        let coef = affine(&gs, &values(&beta), &ms, &vs, epsilon);
        // Per channel, with g the gradient behind ReLU6: sum(g) (beta's gradient) and
        // sum(g (x - mean)), which times inv_std is sum(g x_hat) (gamma's gradient).
        let sums: Vec<[f64; 2]> = (0..c)
            .into_par_iter()
            .map(|ch| {
                let ((scale, shift), m) = (coef[ch], ms[ch]);
                let mut total = [0.0f64; 2];
                for n in 0..b {
                    let o = (n * c + ch) * p;
                    let (mut sum_g, mut sum_gxc) = (0.0f32, 0.0f32);
                    for (&dy, &v) in dys[o..o + p].iter().zip(&xs[o..o + p]) {
                        let g = through_relu6(dy, v * scale + shift, relu6);
                        sum_g += g;
                        sum_gxc += g * (v - m);
                    }
                    total[0] += f64::from(sum_g);
                    total[1] += f64::from(sum_gxc);
                }
                total
            })
            .collect();
        let inv_std: Vec<f64> = vs
            .iter()
            .map(|&v| 1.0 / (f64::from(v) + epsilon).sqrt())
            .collect();
        // dx = gamma inv_std (g - mean(g) - x_hat mean(g x_hat))
        //    = k g - k mean(g) - k inv_std^2 mean(g (x - mean)) (x - mean).
        let dx_coef: Vec<[f32; 3]> = (0..c)
            .map(|ch| {
                let k = f64::from(gs[ch]) * inv_std[ch];
                let [sum_g, sum_gxc] = sums[ch];
                [
                    k as f32,
                    (k * sum_g / count) as f32,
                    (k * inv_std[ch] * inv_std[ch] * sum_gxc / count) as f32,
                ]
            })
            .collect();
        let mut dx = vec![0.0f32; xs.len()];
        dx.par_chunks_mut(p).enumerate().for_each(|(plane, dst)| {
            let ch = plane % c;
            let ([k, offset, slope], (scale, shift), m) = (dx_coef[ch], coef[ch], ms[ch]);
            let src = plane * p..(plane + 1) * p;
            for ((d, &dy), &v) in dst.iter_mut().zip(&dys[src.clone()]).zip(&xs[src]) {
                let g = through_relu6(dy, v * scale + shift, relu6);
                *d = k * g - offset - slope * (v - m);
            }
        });
        let dgamma = sums
            .iter()
            .zip(&inv_std)
            .map(|(s, is)| (s[1] * is) as f32)
            .collect();
        let dbeta = sums.iter().map(|s| s[0] as f32).collect();
        [
            flex_tensor(dx, shape),
            flex_tensor(dgamma, [c]),
            flex_tensor(dbeta, [c]),
        ]
    }
}

// ---- Autodiff: f32 through the inner backend's kernels, other dtypes through burn's ops -------

#[derive(Debug)]
struct DepthwiseBackward;

impl<B: Backend + DecoderGrads> Backward<B, 2> for DepthwiseBackward {
    type State = (NodeId, NodeId, usize);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, stride) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        let (dx, dw) = B::depthwise3x3_backward(x, weight, grad, stride, node_x.is_some());
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(node.id, dw);
        }
    }
}

#[derive(Debug)]
struct BatchNormBackward;

impl<B: Backend + DecoderGrads> Backward<B, 3> for BatchNormBackward {
    type State = ([NodeId; 3], FloatTensor<B>, FloatTensor<B>, f64, bool);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let grad = grads.consume::<B>(&ops.node);
        let ([x, gamma, beta], mean, variance, epsilon, relu6) = ops.state;
        let [x, gamma, beta] = [x, gamma, beta]
            .map(|state| checkpointer.retrieve_node_output::<FloatTensor<B>>(state));
        let gradients =
            B::batch_norm_relu6_backward(x, gamma, beta, mean, variance, epsilon, relu6, grad);
        for (node, g) in ops.parents.into_iter().zip(gradients) {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + DecoderOps + DecoderGrads, C: CheckpointStrategy> DecoderOps for Autodiff<B, C> {
    fn depthwise3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        if !all_f32::<Self>(&[&x, &weight]) {
            return stock_depthwise::<Self>(x, weight, stride);
        }
        match DepthwiseBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let y = B::depthwise3x3(x.into_primitive(), weight.into_primitive(), stride);
                prep.finish((x_state, weight_state, stride), y)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::depthwise3x3(
                x.into_primitive(),
                weight.into_primitive(),
                stride,
            )),
        }
    }

    fn batch_norm_relu6(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        epsilon: f64,
        relu6: bool,
    ) -> BatchNormOut<Self> {
        type Untracked<B> = FloatTensor<Autodiff<B>>;
        if !all_f32::<Self>(&[&x, &gamma, &beta]) {
            return stock_batch_norm::<Self>(x, gamma, beta, epsilon, relu6);
        }
        match BatchNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let states = [&x, &gamma, &beta].map(|t| prep.checkpoint(t));
                let out = B::batch_norm_relu6(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                    relu6,
                );
                let state = (
                    states,
                    out.mean.clone(),
                    out.variance.clone(),
                    epsilon,
                    relu6,
                );
                BatchNormOut {
                    output: prep.finish(state, out.output),
                    mean: Untracked::<B>::new(out.mean),
                    variance: Untracked::<B>::new(out.variance),
                }
            }
            OpsKind::UnTracked(prep) => {
                let out = B::batch_norm_relu6(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    epsilon,
                    relu6,
                );
                BatchNormOut {
                    output: prep.finish(out.output),
                    mean: Untracked::<B>::new(out.mean),
                    variance: Untracked::<B>::new(out.variance),
                }
            }
        }
    }
}
