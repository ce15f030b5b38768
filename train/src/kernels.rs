//! The decoder's layers as burn backend extensions with their own backward: the 3x3 depthwise
//! convolution (MobileNetV2, thesis fig. 2.5), the dense 3x3 convolution of the vanilla and pool
//! decoders and the scratch encoder, and training-mode batch norm fused with the ReLU6 after it.
//!
//! Burn Flex runs a depthwise convolution's weight gradient as one small convolution per channel
//! (256-512 of them a layer), batch norm through transposing copies and about fifteen
//! element-wise passes, and ReLU6 as two more passes forward and two masks backward. Here each
//! layer is one pass over NCHW planes for the output and one or two for the gradients, parallel
//! over planes or channels (rayon), f32 with f64 channel sums. A dense 3x3 convolution in burn
//! Flex builds its im2col matrix (9x the input) forward and backward and multiplies 9 C products an
//! output; here it is Winograd's F(2x2, 3x3) at stride 1 (16 GEMMs over transformed 4 x 4 tiles,
//! 4 C products an output, forward and for both gradients) and nine GEMMs over the input's
//! polyphase planes at larger strides. Other backends (wgpu) and dtypes take burn's stock
//! operations, which the tests use as the reference.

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

use crate::matmul::{Strided, gemm_strided};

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

    /// Dense 3x3 convolution, padding 1, `weight` (O, C, 3, 3), no bias.
    fn conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        stock_conv3x3::<Self>(x, weight, stride)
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

    /// Gradients of [`DecoderOps::conv3x3`] for its input (when `x_grad`) and weight.
    fn conv3x3_backward(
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

fn stock_conv3x3<B: Backend>(
    x: FloatTensor<B>,
    weight: FloatTensor<B>,
    stride: usize,
) -> FloatTensor<B> {
    let options = ConvOptions::new([stride, stride], [1, 1], [1, 1], 1);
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

/// Dense 3x3 convolution, padding 1, no bias: `x` (B, C, H, W), `weight` (O, C, 3, 3).
pub fn conv3x3(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let channels = x.dims()[1];
    let [_, cin, kh, kw] = weight.dims();
    assert_eq!(
        [cin, kh, kw],
        [channels, 3, 3],
        "3x3 convolution weight shape"
    );
    assert!(stride >= 1, "3x3 convolution stride is at least 1");
    Tensor::from_dispatch(<Dispatch as DecoderOps>::conv3x3(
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

/// The dense 3x3 convolution as Winograd's minimal filtering F(2x2, 3x3) (Lavin and Gray, "Fast
/// Algorithms for Convolutional Neural Networks", 2016). Each 2 x 2 output tile is
/// `A^T [(G g G^T) . (B^T d B)] A` for its 4 x 4 tile `d` of the zero-bordered input (tiles 2
/// apart), so the sums over channels become 16 GEMMs, one per transformed position, with 2.25x
/// fewer multiplications than the direct convolution. The backward takes the same identity's
/// other two derivatives: `dW = G^T [sum over tiles (A dY A^T) . (B^T d B)] G` and
/// `dd = B [(A dY A^T) . (G g G^T)] B^T`, added into the overlapping input tiles. The transforms'
/// coefficients are 0, +-1 and +-1/2.
#[derive(Debug, Clone, Copy)]
struct Winograd {
    b: usize,
    c: usize,
    o: usize,
    h: usize,
    w: usize,
    /// Batch elements whose tiles one pass transforms and multiplies together.
    g: usize,
}

/// Positions of a 4 x 4 transformed tile.
const XI: usize = 16;

/// Tiles (columns of the transformed matrices) a group of batch elements aims for: the GEMMs'
/// packing costs little against their products from about this width.
const GROUP_COLUMNS: usize = 512;

impl Winograd {
    fn new(x: &FlexTensor, weight: &FlexTensor) -> Self {
        let [b, c, h, w] = x.shape().dims();
        let o = weight.shape().dims::<4>()[0];
        Self {
            b,
            c,
            o,
            h,
            w,
            g: 1,
        }
    }
    /// The same convolution on a group of `g` batch elements.
    fn group(self, g: usize) -> Self {
        Self { g, ..self }
    }
    /// Batch elements a group holds: enough for GEMMs at least `GROUP_COLUMNS` tiles wide.
    fn group_size(&self) -> usize {
        GROUP_COLUMNS.div_ceil(self.tiles()).clamp(1, self.b.max(1))
    }
    /// Tiles of a group: the transformed matrices' columns.
    fn cols(&self) -> usize {
        self.g * self.tiles()
    }
    /// Tile columns (2 outputs each).
    fn tw(&self) -> usize {
        self.w.div_ceil(2)
    }
    /// Tiles of one plane.
    fn tiles(&self) -> usize {
        self.h.div_ceil(2) * self.tw()
    }
    /// Width of the zero-bordered plane the tiles read: 2 tw + 2.
    fn pw(&self) -> usize {
        2 * self.tw() + 2
    }
    /// The zero-bordered plane: 2 th + 2 rows of `pw`.
    fn plane(&self) -> usize {
        (2 * self.h.div_ceil(2) + 2) * self.pw()
    }
    /// Element (r, s) of tile `t` in the bordered plane.
    fn at(&self, t: usize, r: usize, s: usize) -> usize {
        let (ty, tx) = (t / self.tw(), t % self.tw());
        (2 * ty + r) * self.pw() + 2 * tx + s
    }
    /// Transformed weights `U`, laid out (O, 16, C): position `xi`'s (O, C) matrix.
    fn u(&self, xi: usize) -> Strided {
        Strided {
            offset: xi * self.c,
            rows: self.o,
            cols: self.c,
            rs: XI * self.c,
            cs: 1,
        }
    }
    /// Transformed tiles of `rows` planes, laid out (rows, 16, T): position `xi`'s (rows, T)
    /// matrix. The input's (`V`, C rows) and the output gradient's (`Z`, O rows).
    fn tiles_of(&self, rows: usize, xi: usize) -> Strided {
        Strided {
            offset: xi * self.cols(),
            rows,
            cols: self.cols(),
            rs: XI * self.cols(),
            cs: 1,
        }
    }
}

/// `B v` on four values.
#[inline(always)]
fn b4(v: [f32; 4]) -> [f32; 4] {
    [v[0], v[1] - v[2] + v[3], v[2] + v[1] - v[0], -v[3]]
}
/// `G g` on a 3-tap kernel.
#[inline(always)]
fn g3(g: [f32; 3]) -> [f32; 4] {
    [
        g[0],
        0.5 * (g[0] + g[1] + g[2]),
        0.5 * (g[0] - g[1] + g[2]),
        g[2],
    ]
}
/// `G^T s` back to 3 taps.
#[inline(always)]
fn gt4(s: [f32; 4]) -> [f32; 3] {
    [
        s[0] + 0.5 * (s[1] + s[2]),
        0.5 * (s[1] - s[2]),
        0.5 * (s[1] + s[2]) + s[3],
    ]
}
/// `A^T m` to the two outputs.
#[inline(always)]
fn at4(m: [f32; 4]) -> [f32; 2] {
    [m[0] + m[1] + m[2], m[1] - m[2] - m[3]]
}
/// `A y` from the two outputs' gradient.
#[inline(always)]
fn a2(y: [f32; 2]) -> [f32; 4] {
    [y[0], y[0] + y[1], y[0] - y[1], -y[1]]
}

/// `F t F^T` for the 1D transform `f` (`v -> F v`) on a square tile.
#[inline(always)]
fn transform2d<const R: usize, const S: usize>(
    tile: [[f32; R]; R],
    f: impl Fn([f32; R]) -> [f32; S],
) -> [[f32; S]; S] {
    // cols[j] = F (column j of t) = column j of F t.
    let cols: [[f32; S]; R] = std::array::from_fn(|j| f(std::array::from_fn(|r| tile[r][j])));
    std::array::from_fn(|i| f(std::array::from_fn(|j| cols[j][i])))
}

/// `U = G g G^T` of every (O, C) kernel of `weight` (O, C, 3, 3), laid out (O, 16, C).
fn winograd_weights(weight: &[f32], d: Winograd) -> Vec<f32> {
    let mut u = vec![0.0f32; d.o * XI * d.c];
    u.par_chunks_mut(XI * d.c)
        .zip(weight.par_chunks(9 * d.c))
        .for_each(|(u_o, w_o)| {
            for (ci, g) in w_o.chunks_exact(9).enumerate() {
                let g = std::array::from_fn(|r| [g[3 * r], g[3 * r + 1], g[3 * r + 2]]);
                for (xi, v) in transform2d(g, g3).as_flattened().iter().enumerate() {
                    u_o[xi * d.c + ci] = *v;
                }
            }
        });
    u
}

/// `V = B^T d B` (`B^T d = [d0 - d2, d1 + d2, d2 - d1, d1 - d3]`) of every tile of batch
/// elements `b0 .. b0 + g`'s planes of `xs`, into `v` (C, 16, g T). Row-wise, so that every pass
/// is over contiguous slices: the bordered plane split into its even and odd columns (tile `tx`
/// reads columns `2 tx .. 2 tx + 4`: even `tx, tx + 1` and odd `tx, tx + 1`), `B^T` down each
/// tile row's four rows, then across.
fn winograd_input(xs: &[f32], d: Winograd, b0: usize, v: &mut [f32]) {
    let (hw, t_n, tw, cols) = (d.h * d.w, d.tiles(), d.tw(), d.cols());
    let (n, rows) = (tw + 1, 2 * d.h.div_ceil(2) + 2);
    v[..d.c * XI * cols]
        .par_chunks_mut(XI * cols)
        .enumerate()
        .for_each_init(
            || vec![0.0f32; 2 * rows * n + 8 * n],
            |buffer, (ci, v_c)| {
                for gi in 0..d.g {
                    let plane = &xs[((b0 + gi) * d.c + ci) * hw..][..hw];
                    let (even, rest) = buffer.split_at_mut(rows * n);
                    let (odd, q) = rest.split_at_mut(rows * n);
                    even.fill(0.0);
                    odd.fill(0.0);
                    // Bordered column s = x + 1: even columns hold odd x, odd columns even x.
                    for (y, row) in plane.chunks_exact(d.w).enumerate() {
                        let (e, o) = (&mut even[(y + 1) * n..][..n], &mut odd[(y + 1) * n..][..n]);
                        for (k, pair) in row.chunks(2).enumerate() {
                            o[k] = pair[0];
                            if let Some(&x) = pair.get(1) {
                                e[k + 1] = x;
                            }
                        }
                    }
                    for ty in 0..t_n / tw {
                        for (p, parity) in [&*even, &*odd].into_iter().enumerate() {
                            let r = |k: usize| &parity[(2 * ty + k) * n..][..n];
                            let (r0, r1, r2, r3) = (r(0), r(1), r(2), r(3));
                            let qs = &mut q[4 * p * n..][..4 * n];
                            let (q0, rest) = qs.split_at_mut(n);
                            let (q1, rest) = rest.split_at_mut(n);
                            let (q2, q3) = rest.split_at_mut(n);
                            for k in 0..n {
                                q0[k] = r0[k] - r2[k];
                                q1[k] = r1[k] + r2[k];
                                q2[k] = r2[k] - r1[k];
                                q3[k] = r1[k] - r3[k];
                            }
                        }
                        for i in 0..4 {
                            let (qe, qo) = (&q[i * n..][..n], &q[(4 + i) * n..][..n]);
                            let at = |j: usize| (4 * i + j) * cols + gi * t_n + ty * tw;
                            combine(&mut v_c[at(0)..][..tw], qe, &qe[1..], |a, b| a - b);
                            combine(&mut v_c[at(1)..][..tw], qo, &qe[1..], |a, b| a + b);
                            combine(&mut v_c[at(2)..][..tw], &qe[1..], qo, |a, b| a - b);
                            combine(&mut v_c[at(3)..][..tw], qo, &qo[1..], |a, b| a - b);
                        }
                    }
                }
            },
        );
}

/// `dst[k] = f(a[k], b[k])`, one vectorisable pass.
#[inline(always)]
fn combine(dst: &mut [f32], a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) {
    for (x, (&a, &b)) in dst.iter_mut().zip(a.iter().zip(b)) {
        *x = f(a, b);
    }
}

/// `A^T m A` of every tile of `m` (16, O, g T) into the group's output planes `out` (g, O, h,
/// w), the tiles' parts past the plane's edge dropped.
fn winograd_output(m: &[f32], d: Winograd, out: &mut [f32]) {
    let (t_n, tw, cols) = (d.tiles(), d.tw(), d.cols());
    out.par_chunks_mut(d.h * d.w)
        .enumerate()
        .for_each(|(plane_index, plane)| {
            let (gi, oi) = (plane_index / d.o, plane_index % d.o);
            for t in 0..t_n {
                let at = |xi: usize| m[(xi * d.o + oi) * cols + gi * t_n + t];
                let tile = std::array::from_fn(|i| std::array::from_fn(|j| at(4 * i + j)));
                let y = transform2d(tile, at4);
                let (y0, x0) = (2 * (t / tw), 2 * (t % tw));
                for (p, row) in y.iter().enumerate().filter(|(p, _)| y0 + p < d.h) {
                    for (q, &v) in row.iter().enumerate().filter(|(q, _)| x0 + q < d.w) {
                        plane[(y0 + p) * d.w + x0 + q] = v;
                    }
                }
            }
        });
}

/// `Z = A dY A^T` of every 2 x 2 tile of batch elements `b0 .. b0 + g`'s output gradient planes
/// (zero past the edge), into `z` (O, 16, g T).
fn winograd_grad(gs: &[f32], d: Winograd, b0: usize, z: &mut [f32]) {
    let (hw, t_n, tw, cols) = (d.h * d.w, d.tiles(), d.tw(), d.cols());
    z[..d.o * XI * cols]
        .par_chunks_mut(XI * cols)
        .enumerate()
        .for_each(|(oi, z_o)| {
            for gi in 0..d.g {
                let plane = &gs[((b0 + gi) * d.o + oi) * hw..][..hw];
                for t in 0..t_n {
                    let (y0, x0) = (2 * (t / tw), 2 * (t % tw));
                    let dy = |p: usize, q: usize| {
                        if y0 + p < d.h && x0 + q < d.w {
                            plane[(y0 + p) * d.w + x0 + q]
                        } else {
                            0.0
                        }
                    };
                    let tile = [[dy(0, 0), dy(0, 1)], [dy(1, 0), dy(1, 1)]];
                    for (xi, v) in transform2d(tile, a2).as_flattened().iter().enumerate() {
                        z_o[xi * cols + gi * t_n + t] = *v;
                    }
                }
            }
        });
}

/// `dW = G^T s G` of the transformed weight gradient `s` (16, O, C) into (O, C, 3, 3).
fn winograd_weight_grad(s: &[f32], d: Winograd) -> Vec<f32> {
    let oc = d.o * d.c;
    let mut dw = vec![0.0f32; 9 * oc];
    dw.par_chunks_mut(9 * d.c)
        .enumerate()
        .for_each(|(oi, dw_o)| {
            for (ci, k) in dw_o.chunks_exact_mut(9).enumerate() {
                let at = |xi: usize| s[xi * oc + oi * d.c + ci];
                let tile = std::array::from_fn(|i| std::array::from_fn(|j| at(4 * i + j)));
                k.copy_from_slice(transform2d(tile, gt4).as_flattened());
            }
        });
    dw
}

/// `B dv B^T` of every tile of the transformed input gradient `dv` (16, C, g T), added into the
/// overlapping tiles of a bordered plane and cropped into the group's planes `dx` (g, C, h, w).
fn winograd_input_grad(dv: &[f32], d: Winograd, dx: &mut [f32]) {
    let (t_n, pw, cols) = (d.tiles(), d.pw(), d.cols());
    dx.par_chunks_mut(d.h * d.w).enumerate().for_each_init(
        || vec![0.0f32; d.plane()],
        |padded, (plane_index, dx_c)| {
            let (gi, ci) = (plane_index / d.c, plane_index % d.c);
            padded.fill(0.0);
            for t in 0..t_n {
                let at = |xi: usize| dv[(xi * d.c + ci) * cols + gi * t_n + t];
                let tile = std::array::from_fn(|i| std::array::from_fn(|j| at(4 * i + j)));
                for (r, row) in transform2d(tile, b4).iter().enumerate() {
                    for (s, &v) in row.iter().enumerate() {
                        padded[d.at(t, r, s)] += v;
                    }
                }
            }
            for (y, row) in dx_c.chunks_exact_mut(d.w).enumerate() {
                row.copy_from_slice(&padded[(y + 1) * pw + 1..][..d.w]);
            }
        },
    );
}

/// The 16 transformed positions' GEMMs in parallel: `dst[xi] (+)= lhs(xi) rhs(xi)`, `dst` holding
/// one contiguous (rows, cols) matrix per position.
fn winograd_products(
    dst: &mut [f32],
    (rows, cols): (usize, usize),
    accumulate: bool,
    lhs: (&[f32], &(dyn Fn(usize) -> Strided + Sync)),
    rhs: (&[f32], &(dyn Fn(usize) -> Strided + Sync)),
) {
    dst[..XI * rows * cols]
        .par_chunks_mut(rows * cols)
        .enumerate()
        .for_each(|(xi, d)| {
            gemm_strided(
                d,
                Strided::row_major(0, rows, cols),
                accumulate,
                (lhs.0, lhs.1(xi)),
                (rhs.0, rhs.1(xi)),
                1.0,
                1,
            );
        });
}

/// Batch elements in groups of `d.group_size()`, the last one possibly smaller: (first, count).
fn winograd_groups(d: Winograd) -> impl Iterator<Item = (usize, usize)> {
    let g = d.group_size();
    (0..d.b).step_by(g).map(move |b0| (b0, g.min(d.b - b0)))
}

fn flex_conv3x3(x: FlexTensor, weight: FlexTensor) -> FlexTensor {
    let d = Winograd::new(&x, &weight);
    let xs = values(&x);
    let u = winograd_weights(&values(&weight), d);
    let hw = d.h * d.w;
    let cols = d.group(d.group_size()).cols();
    let mut v = vec![0.0f32; d.c * XI * cols];
    let mut m = vec![0.0f32; XI * d.o * cols];
    let mut out = vec![0.0f32; d.b * d.o * hw];
    for (b0, g) in winograd_groups(d) {
        let dg = d.group(g);
        winograd_input(&xs, dg, b0, &mut v);
        winograd_products(
            &mut m,
            (d.o, dg.cols()),
            false,
            (&u, &|xi| d.u(xi)),
            (&v, &|xi| dg.tiles_of(d.c, xi)),
        );
        winograd_output(&m, dg, &mut out[b0 * d.o * hw..][..g * d.o * hw]);
    }
    flex_tensor(out, [d.b, d.o, d.h, d.w])
}

/// Weight gradient (the transformed products summed over the batch, then `G^T . G`) and, when
/// `x_grad`, input gradient (per group, `B . B^T` of the transformed products).
fn flex_conv3x3_backward(
    x: FlexTensor,
    weight: FlexTensor,
    output_grad: FlexTensor,
    x_grad: bool,
) -> (Option<FlexTensor>, FlexTensor) {
    let d = Winograd::new(&x, &weight);
    let (xs, gs) = (values(&x), values(&output_grad));
    let hw = d.h * d.w;
    let cols = d.group(d.group_size()).cols();
    let u = x_grad.then(|| winograd_weights(&values(&weight), d));
    let mut v = vec![0.0f32; d.c * XI * cols];
    let mut z = vec![0.0f32; d.o * XI * cols];
    let mut s = vec![0.0f32; XI * d.o * d.c];
    let mut dv = vec![0.0f32; if x_grad { XI * d.c * cols } else { 0 }];
    let mut dx = vec![0.0f32; if x_grad { d.b * d.c * hw } else { 0 }];
    for (b0, g) in winograd_groups(d) {
        let dg = d.group(g);
        winograd_input(&xs, dg, b0, &mut v);
        winograd_grad(&gs, dg, b0, &mut z);
        winograd_products(
            &mut s,
            (d.o, d.c),
            b0 > 0,
            (&z, &|xi| dg.tiles_of(d.o, xi)),
            (&v, &|xi| dg.tiles_of(d.c, xi).transposed()),
        );
        if let Some(u) = &u {
            winograd_products(
                &mut dv,
                (d.c, dg.cols()),
                false,
                (u, &|xi| d.u(xi).transposed()),
                (&z, &|xi| dg.tiles_of(d.o, xi)),
            );
            winograd_input_grad(&dv, dg, &mut dx[b0 * d.c * hw..][..g * d.c * hw]);
        }
    }
    let dw = winograd_weight_grad(&s, d);
    let dx = x_grad.then(|| flex_tensor(dx, [d.b, d.c, d.h, d.w]));
    (dx, flex_tensor(dw, [d.o, d.c, 3, 3]))
}

/// A dense 3x3 convolution at stride `s >= 2` as nine GEMMs over shifted views of the input's
/// polyphase planes: phase (p, q) of the zero-bordered input holds its pixels (s a + p, s b + q),
/// so tap (u, v) of every output (i, j) reads phase (u % s, v % s) at (i + u / s, j + v / s), one
/// constant offset. Outputs are computed on rows `pw` wide (the columns past `wo` unused): no
/// im2col matrix (9x the output's inputs), the products of the direct convolution.
#[derive(Debug, Clone, Copy)]
struct Phased {
    b: usize,
    c: usize,
    o: usize,
    h: usize,
    w: usize,
    s: usize,
}

impl Phased {
    fn new(x: &FlexTensor, weight: &FlexTensor, s: usize) -> Self {
        let [b, c, h, w] = x.shape().dims();
        let o = weight.shape().dims::<4>()[0];
        Self { b, c, o, h, w, s }
    }
    /// Output rows and columns (padding 1).
    fn out_hw(&self) -> (usize, usize) {
        ((self.h - 1) / self.s + 1, (self.w - 1) / self.s + 1)
    }
    /// How far (in phase pixels) the last tap reaches: 2 / s.
    fn reach(&self) -> usize {
        2 / self.s
    }
    /// Width of a phase plane and of the rows the GEMMs compute.
    fn pw(&self) -> usize {
        self.out_hw().1 + self.reach()
    }
    fn plane(&self) -> usize {
        (self.out_hw().0 + self.reach()) * self.pw()
    }
    /// A channel's phase planes.
    fn channel(&self) -> usize {
        self.s * self.s * self.plane()
    }
    /// Output positions a row of the GEMMs spans (ho rows of pw).
    fn n(&self) -> usize {
        self.out_hw().0 * self.pw()
    }
    /// A batch element's phase planes and the few zeros the last tap's unused columns read.
    fn phased_len(&self) -> usize {
        self.c * self.channel() + self.reach() + 1
    }
    /// Tap `tap` of the tap-major weight ([`taps_major`]), or of its gradient: (O, C).
    fn tap_matrix(&self, tap: usize) -> Strided {
        Strided::row_major(tap * self.o * self.c, self.o, self.c)
    }
    /// Outputs (or their gradient) on the pw-wide rows: (O, n).
    fn wide(&self) -> Strided {
        Strided::row_major(0, self.o, self.n())
    }
    /// The phase planes shifted to `tap`: (C, n), rows one channel apart.
    fn shifted(&self, tap: usize) -> Strided {
        let (u, v, s) = (tap / 3, tap % 3, self.s);
        Strided {
            offset: ((u % s) * s + v % s) * self.plane() + (u / s) * self.pw() + v / s,
            rows: self.c,
            cols: self.n(),
            rs: self.channel(),
            cs: 1,
        }
    }
    /// Where input pixel (y, x) lies in a channel's phase planes; `None` for a pixel no output
    /// reads (the last rows or columns at strides above 2).
    fn phased_index(&self, y: usize, x: usize) -> Option<usize> {
        let (yy, xx, s) = (y + 1, x + 1, self.s);
        let (a, b) = (yy / s, xx / s);
        (a < self.out_hw().0 + self.reach() && b < self.pw())
            .then(|| ((yy % s) * s + xx % s) * self.plane() + a * self.pw() + b)
    }
}

/// The weight (O, C, 3, 3) as nine contiguous (O, C) matrices, tap-major.
fn taps_major(weight: &[f32], o: usize, c: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; 9 * o * c];
    for (oc, kernel) in weight.chunks_exact(9).enumerate() {
        for (tap, &v) in kernel.iter().enumerate() {
            out[tap * o * c + oc] = v;
        }
    }
    out
}

/// Batch element `bi`'s planes of `xs` into their phase planes (zero elsewhere).
fn phase_input(xs: &[f32], d: Phased, bi: usize, phased: &mut [f32]) {
    let hw = d.h * d.w;
    phased.fill(0.0);
    for ch in 0..d.c {
        let src = &xs[(bi * d.c + ch) * hw..][..hw];
        let dst = &mut phased[ch * d.channel()..][..d.channel()];
        for (y, row) in src.chunks_exact(d.w).enumerate() {
            for (x, &v) in row.iter().enumerate() {
                if let Some(i) = d.phased_index(y, x) {
                    dst[i] = v;
                }
            }
        }
    }
}

/// Batch element `bi`'s output gradient on the pw-wide rows, zero in the unused columns.
fn widen_grad(gs: &[f32], d: Phased, bi: usize, wide: &mut [f32]) {
    let ((ho, wo), pw) = (d.out_hw(), d.pw());
    for (oc, dst) in wide.chunks_exact_mut(d.n()).enumerate() {
        let src = &gs[(bi * d.o + oc) * ho * wo..][..ho * wo];
        for (drow, srow) in dst.chunks_exact_mut(pw).zip(src.chunks_exact(wo)) {
            drow[..wo].copy_from_slice(srow);
            drow[wo..].fill(0.0);
        }
    }
}

/// Batch elements run in parallel, each GEMM on one thread; a batch smaller than the thread
/// pool (inference on one sample) runs its GEMMs on all threads instead.
fn inner_threads(batch: usize) -> usize {
    let threads = rayon::current_num_threads();
    if batch >= threads { 1 } else { threads }
}

fn flex_conv3x3_strided(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
    let d = Phased::new(&x, &weight, stride);
    let threads = inner_threads(d.b);
    let (xs, wt) = (values(&x), taps_major(&values(&weight), d.o, d.c));
    let ((ho, wo), n, pw) = (d.out_hw(), d.n(), d.pw());
    let mut out = vec![0.0f32; d.b * d.o * ho * wo];
    out.par_chunks_mut(d.o * ho * wo).enumerate().for_each_init(
        || (vec![0.0f32; d.phased_len()], vec![0.0f32; d.o * n]),
        |(phased, wide), (bi, dst)| {
            phase_input(&xs, d, bi, phased);
            for tap in 0..9 {
                gemm_strided(
                    wide,
                    d.wide(),
                    tap > 0,
                    (&wt, d.tap_matrix(tap)),
                    (phased, d.shifted(tap)),
                    1.0,
                    threads,
                );
            }
            for (orow, wrow) in dst.chunks_exact_mut(wo).zip(wide.chunks_exact(pw)) {
                orow.copy_from_slice(&wrow[..wo]);
            }
        },
    );
    flex_tensor(out, [d.b, d.o, ho, wo])
}

/// Weight gradient (per tap: output gradient times the shifted phase planes, transposed; the
/// batch summed in per-thread partials) and, when `x_grad`, input gradient (per tap: the
/// transposed weight times the output gradient, added into the shifted phase planes).
fn flex_conv3x3_strided_backward(
    x: FlexTensor,
    weight: FlexTensor,
    output_grad: FlexTensor,
    stride: usize,
    x_grad: bool,
) -> (Option<FlexTensor>, FlexTensor) {
    let d = Phased::new(&x, &weight, stride);
    let threads = inner_threads(d.b);
    let (xs, gs) = (values(&x), values(&output_grad));
    let (hw, n, oc) = (d.h * d.w, d.n(), d.o * d.c);
    let wide_grad = |bi: usize, wide: &mut [f32]| widen_grad(&gs, d, bi, wide);
    // One partial weight gradient per thread, not per batch element.
    let per_thread = d.b.div_ceil(rayon::current_num_threads());
    let dwt = (0..d.b)
        .into_par_iter()
        .with_min_len(per_thread)
        .fold(
            || {
                (
                    vec![0.0f32; 9 * oc],
                    vec![0.0f32; d.phased_len()],
                    vec![0.0f32; d.o * n],
                )
            },
            |(mut dwt, mut phased, mut wide), bi| {
                phase_input(&xs, d, bi, &mut phased);
                wide_grad(bi, &mut wide);
                for tap in 0..9 {
                    gemm_strided(
                        &mut dwt,
                        d.tap_matrix(tap),
                        true,
                        (&wide, d.wide()),
                        (&phased, d.shifted(tap).transposed()),
                        1.0,
                        threads,
                    );
                }
                (dwt, phased, wide)
            },
        )
        .map(|(dwt, _, _)| dwt)
        .reduce_with(|mut a, b| {
            for (x, y) in a.iter_mut().zip(&b) {
                *x += y;
            }
            a
        })
        .unwrap_or_else(|| vec![0.0f32; 9 * oc]);
    let mut dw = vec![0.0f32; 9 * oc];
    for (tap, matrix) in dwt.chunks_exact(oc).enumerate() {
        for (i, &v) in matrix.iter().enumerate() {
            dw[i * 9 + tap] = v;
        }
    }
    let dx = x_grad.then(|| {
        let wt = taps_major(&values(&weight), d.o, d.c);
        let mut dx = vec![0.0f32; d.b * d.c * hw];
        dx.par_chunks_mut(d.c * hw).enumerate().for_each_init(
            || (vec![0.0f32; d.phased_len()], vec![0.0f32; d.o * n]),
            |(dphased, wide), (bi, dst)| {
                dphased.fill(0.0);
                wide_grad(bi, wide);
                for tap in 0..9 {
                    gemm_strided(
                        dphased,
                        d.shifted(tap),
                        true,
                        (&wt, d.tap_matrix(tap).transposed()),
                        (wide, d.wide()),
                        1.0,
                        threads,
                    );
                }
                for (ch, dplane) in dst.chunks_exact_mut(hw).enumerate() {
                    let src = &dphased[ch * d.channel()..][..d.channel()];
                    for (y, drow) in dplane.chunks_exact_mut(d.w).enumerate() {
                        for (x, v) in drow.iter_mut().enumerate() {
                            *v = d.phased_index(y, x).map_or(0.0, |i| src[i]);
                        }
                    }
                }
            },
        );
        flex_tensor(dx, [d.b, d.c, d.h, d.w])
    });
    (dx, flex_tensor(dw, [d.o, d.c, 3, 3]))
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

    fn conv3x3(x: FlexTensor, weight: FlexTensor, stride: usize) -> FlexTensor {
        // Empty tensors (no batch, channel or pixel) take burn's own convolution.
        let empty = x.shape().num_elements() == 0 || weight.shape().num_elements() == 0;
        if empty || !all_f32::<Self>(&[&x, &weight]) {
            stock_conv3x3::<Self>(x, weight, stride)
        } else if stride == 1 {
            flex_conv3x3(x, weight)
        } else {
            flex_conv3x3_strided(x, weight, stride)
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

    fn conv3x3_backward(
        x: FlexTensor,
        weight: FlexTensor,
        output_grad: FlexTensor,
        stride: usize,
        x_grad: bool,
    ) -> (Option<FlexTensor>, FlexTensor) {
        if x.shape().num_elements() == 0 || weight.shape().num_elements() == 0 {
            let zeros =
                |t: &FlexTensor| flex_tensor(vec![0.0; t.shape().num_elements()], t.shape());
            (x_grad.then(|| zeros(&x)), zeros(&weight))
        } else if stride == 1 {
            flex_conv3x3_backward(x, weight, output_grad, x_grad)
        } else {
            flex_conv3x3_strided_backward(x, weight, output_grad, stride, x_grad)
        }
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

/// A convolution's gradients for its input (when asked) and weight, from the input, the weight,
/// the output gradient and the stride: [`DecoderGrads::depthwise3x3_backward`] or
/// [`DecoderGrads::conv3x3_backward`].
type ConvGrads<B> = fn(
    FloatTensor<B>,
    FloatTensor<B>,
    FloatTensor<B>,
    usize,
    bool,
) -> (Option<FloatTensor<B>>, FloatTensor<B>);

/// The backward of a convolution (depthwise or dense) whose parents are its input and weight.
struct ConvBackward<B: Backend>(ConvGrads<B>);

impl<B: Backend> std::fmt::Debug for ConvBackward<B> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ConvBackward")
    }
}

impl<B: Backend> Backward<B, 2> for ConvBackward<B> {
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
        let (dx, dw) = (self.0)(x, weight, grad, stride, node_x.is_some());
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

/// `forward` of a convolution on the inner backend, recorded for `backward` when the input or
/// the weight is tracked (both checkpointed, with the stride beside them).
fn tracked_conv<B, C>(
    backward: ConvBackward<B>,
    x: FloatTensor<Autodiff<B, C>>,
    weight: FloatTensor<Autodiff<B, C>>,
    stride: usize,
    forward: impl FnOnce(FloatTensor<B>, FloatTensor<B>) -> FloatTensor<B>,
) -> FloatTensor<Autodiff<B, C>>
where
    B: Backend,
    C: CheckpointStrategy,
{
    match backward
        .prepare::<C>([x.node(), weight.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(mut prep) => {
            let x_state = prep.checkpoint(&x);
            let weight_state = prep.checkpoint(&weight);
            let y = forward(x.into_primitive(), weight.into_primitive());
            prep.finish((x_state, weight_state, stride), y)
        }
        OpsKind::UnTracked(prep) => {
            prep.finish(forward(x.into_primitive(), weight.into_primitive()))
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
        tracked_conv::<B, C>(
            ConvBackward(B::depthwise3x3_backward),
            x,
            weight,
            stride,
            |x, weight| B::depthwise3x3(x, weight, stride),
        )
    }

    fn conv3x3(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        stride: usize,
    ) -> FloatTensor<Self> {
        if !all_f32::<Self>(&[&x, &weight]) {
            return stock_conv3x3::<Self>(x, weight, stride);
        }
        tracked_conv::<B, C>(
            ConvBackward(B::conv3x3_backward),
            x,
            weight,
            stride,
            |x, weight| B::conv3x3(x, weight, stride),
        )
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
