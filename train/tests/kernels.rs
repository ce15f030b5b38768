//! The depthwise and dense 3x3 convolutions and the batch-norm kernels against hand-derived
//! values and against burn's stock operations (forward and gradients), on contiguous and strided
//! inputs.

use burn::tensor::activation::relu;
use burn::tensor::module::{batch_norm_train, conv2d};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor, TensorData};
use depthgen_train::kernels;

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

fn assert_close(got: &[f32], want: &[f32], tol: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    let scale = want.iter().fold(1.0f32, |m, v| m.max(v.abs()));
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * scale,
            "{what}[{i}]: {g} vs {w} (scale {scale})"
        );
    }
}

/// A random (B, C, H, W) input; `strided`: a transposed (B, C, W, H) one, so the kernels see a
/// non-contiguous view.
fn random_input(
    shape: [usize; 4],
    strided: bool,
    mean: f64,
    std: f64,
    device: &Device,
) -> Tensor<4> {
    let [b, c, h, w] = shape;
    let dist = Distribution::Normal(mean, std);
    if strided {
        Tensor::<4>::random([b, c, w, h], dist, device).swap_dims(2, 3)
    } else {
        Tensor::<4>::random(shape, dist, device)
    }
}

fn stock_depthwise(x: Tensor<4>, weight: Tensor<4>, stride: usize) -> Tensor<4> {
    let channels = weight.dims()[0];
    conv2d(
        x,
        weight,
        None,
        ConvOptions::new([stride, stride], [1, 1], [1, 1], channels),
    )
}

#[test]
fn depthwise_by_hand() {
    let device = Device::flex();
    // A 3x3 plane of ones under an all-ones kernel: each output counts its in-image taps.
    let x = Tensor::<4>::ones([1, 1, 3, 3], &device);
    let w = Tensor::<4>::ones([1, 1, 3, 3], &device);
    let y = values(kernels::depthwise3x3(x.clone(), w.clone(), 1));
    assert_eq!(y, [4.0, 6.0, 4.0, 6.0, 9.0, 6.0, 4.0, 6.0, 4.0]);
    // Stride 2 keeps rows and columns 0 and 2.
    let y = values(kernels::depthwise3x3(x, w, 2));
    assert_eq!(y, [4.0, 4.0, 4.0, 4.0]);
    // A centre-only kernel per channel scales each channel.
    let x = Tensor::<4>::from_data(
        TensorData::new((0..8).map(|v| v as f32).collect::<Vec<_>>(), [1, 2, 2, 2]),
        &device,
    );
    let mut k = vec![0.0f32; 18];
    k[4] = 2.0;
    k[13] = -1.0;
    let w = Tensor::<4>::from_data(TensorData::new(k, [2, 1, 3, 3]), &device);
    let y = values(kernels::depthwise3x3(x, w, 1));
    assert_eq!(y, [0.0, 2.0, 4.0, 6.0, -4.0, -5.0, -6.0, -7.0]);
}

/// Forward, input and weight gradients of the kernel against burn's grouped conv2d.
fn check_depthwise(shape: [usize; 4], stride: usize, strided_input: bool) {
    let device = Device::flex().autodiff();
    let c = shape[1];
    let x0 = random_input(shape, strided_input, 0.0, 1.0, &device);
    let w0 = Tensor::<4>::random([c, 1, 3, 3], Distribution::Normal(0.0, 1.0), &device);
    let run = |custom: bool| {
        let x = x0.clone().detach().require_grad();
        let weight = w0.clone().detach().require_grad();
        let y = if custom {
            kernels::depthwise3x3(x.clone(), weight.clone(), stride)
        } else {
            stock_depthwise(x.clone(), weight.clone(), stride)
        };
        // A loss whose gradient differs per output element.
        let r = Tensor::<4>::arange_like(&y);
        let grads = (y.clone() * r).sum().backward();
        (
            values(y),
            values(x.grad(&grads).unwrap()),
            values(weight.grad(&grads).unwrap()),
        )
    };
    let (y, dx, dw) = run(true);
    let (y_ref, dx_ref, dw_ref) = run(false);
    let what = format!("{shape:?} stride {stride}");
    assert_close(&y, &y_ref, 1e-5, &format!("{what} output"));
    assert_close(&dx, &dx_ref, 1e-5, &format!("{what} input gradient"));
    assert_close(&dw, &dw_ref, 1e-4, &format!("{what} weight gradient"));
}

/// `arange` shaped like `t`, scaled to about 1.
trait ArangeLike {
    fn arange_like(t: &Self) -> Self;
}

impl ArangeLike for Tensor<4> {
    fn arange_like(t: &Self) -> Self {
        let dims = t.dims();
        let n: usize = dims.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919) % 101) as f32 / 50.0 - 1.0)
            .collect();
        Tensor::from_data(TensorData::new(v, dims), &t.device())
    }
}

#[test]
fn depthwise_matches_burn_forward_and_gradients() {
    check_depthwise([2, 3, 7, 9], 1, false);
    check_depthwise([2, 3, 7, 9], 2, false);
    check_depthwise([3, 4, 8, 6], 2, false);
    check_depthwise([1, 5, 1, 4], 1, false);
    check_depthwise([2, 3, 5, 6], 1, true);
    check_depthwise([2, 3, 5, 6], 2, true);
}

#[test]
fn conv3x3_by_hand() {
    let device = Device::flex();
    // Two input channels of ones, one output channel summing both under all-ones kernels: each
    // output counts its in-image taps twice.
    let x = Tensor::<4>::ones([1, 2, 3, 3], &device);
    let w = Tensor::<4>::ones([1, 2, 3, 3], &device);
    let y = values(kernels::conv3x3(x, w, 1));
    assert_eq!(y, [8.0, 12.0, 8.0, 12.0, 18.0, 12.0, 8.0, 12.0, 8.0]);
    // Output channel 0 takes the centre of input 1, output 1 the left neighbour (tap (1, 0)) of
    // input 0: a shift right by one column, zero in column 0.
    let x = Tensor::<4>::from_data(
        TensorData::new((0..12).map(|v| v as f32).collect::<Vec<_>>(), [1, 2, 2, 3]),
        &device,
    );
    let mut k = vec![0.0f32; 36];
    k[9 + 4] = 1.0;
    k[18 + 3] = 1.0;
    let w = Tensor::<4>::from_data(TensorData::new(k, [2, 2, 3, 3]), &device);
    let y = values(kernels::conv3x3(x, w, 1));
    assert_eq!(
        y,
        [6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 0.0, 0.0, 1.0, 0.0, 3.0, 4.0]
    );
}

/// Forward, input and weight gradients of the dense kernel against burn's conv2d.
fn check_conv3x3(shape: [usize; 4], out_channels: usize, strided_input: bool, x_grad: bool) {
    check_conv3x3_stride(shape, out_channels, 1, strided_input, x_grad);
}

/// [`check_conv3x3`] at `stride`.
fn check_conv3x3_stride(
    shape: [usize; 4],
    out_channels: usize,
    stride: usize,
    strided_input: bool,
    x_grad: bool,
) {
    let device = Device::flex().autodiff();
    let c = shape[1];
    let x0 = random_input(shape, strided_input, 0.0, 1.0, &device);
    let w0 = Tensor::<4>::random(
        [out_channels, c, 3, 3],
        Distribution::Normal(0.0, 1.0),
        &device,
    );
    let run = |custom: bool| {
        let x = if x_grad {
            x0.clone().detach().require_grad()
        } else {
            x0.clone().detach()
        };
        let weight = w0.clone().detach().require_grad();
        let y = if custom {
            kernels::conv3x3(x.clone(), weight.clone(), stride)
        } else {
            conv2d(
                x.clone(),
                weight.clone(),
                None,
                ConvOptions::new([stride, stride], [1, 1], [1, 1], 1),
            )
        };
        let r = Tensor::<4>::arange_like(&y);
        let grads = (y.clone() * r).sum().backward();
        (
            values(y),
            x.grad(&grads).map(values),
            values(weight.grad(&grads).unwrap()),
        )
    };
    let (y, dx, dw) = run(true);
    let (y_ref, dx_ref, dw_ref) = run(false);
    let what = format!("{shape:?} -> {out_channels} at stride {stride}");
    assert_close(&y, &y_ref, 1e-5, &format!("{what} output"));
    assert_close(&dw, &dw_ref, 1e-4, &format!("{what} weight gradient"));
    assert_eq!(
        dx.is_some(),
        x_grad,
        "{what}: an input gradient only when asked"
    );
    if let (Some(dx), Some(dx_ref)) = (dx, dx_ref) {
        assert_close(&dx, &dx_ref, 1e-5, &format!("{what} input gradient"));
    }
}

#[test]
fn conv3x3_matches_burn_forward_and_gradients() {
    check_conv3x3([2, 3, 7, 9], 4, false, true);
    check_conv3x3([3, 5, 4, 6], 2, false, true);
    check_conv3x3([1, 2, 1, 5], 3, false, true);
    check_conv3x3([2, 4, 6, 1], 3, false, true);
    check_conv3x3([2, 3, 5, 6], 4, true, true);
    check_conv3x3([5, 6, 6, 7], 8, false, false);
    // Sums over many channels, odd and even planes: the decoders' shapes, smaller.
    check_conv3x3([2, 96, 9, 17], 20, false, true);
    check_conv3x3([1, 48, 19, 34], 8, true, false);
    // 289 tiles a plane: groups of two batch elements, the last one alone.
    check_conv3x3([3, 4, 34, 33], 3, false, true);
}

#[test]
fn conv3x3_on_an_empty_batch_is_empty() {
    let device = Device::flex().autodiff();
    for stride in [1, 2] {
        let x = Tensor::<4>::zeros([0, 3, 5, 6], &device).require_grad();
        let w = Tensor::<4>::ones([4, 3, 3, 3], &device).require_grad();
        let y = kernels::conv3x3(x.clone(), w.clone(), stride);
        let side = |n: usize| (n - 1) / stride + 1;
        assert_eq!(y.dims(), [0, 4, side(5), side(6)], "stride {stride}");
        let grads = y.sum().backward();
        assert_eq!(values(w.grad(&grads).unwrap()), vec![0.0; 4 * 27]);
    }
}

#[test]
fn strided_conv3x3_matches_burn_forward_and_gradients() {
    // Odd and even sides (the last row read or not), one-pixel planes, a strided view, and the
    // vanilla stem's second layer, smaller.
    check_conv3x3_stride([2, 3, 7, 9], 4, 2, false, true);
    check_conv3x3_stride([3, 5, 4, 6], 2, 2, false, true);
    check_conv3x3_stride([1, 2, 1, 5], 3, 2, false, true);
    check_conv3x3_stride([2, 4, 6, 1], 3, 2, true, true);
    check_conv3x3_stride([2, 64, 19, 34], 16, 2, false, true);
    check_conv3x3_stride([1, 8, 10, 17], 5, 2, false, false);
    // Strides above 2: taps never reach the next phase pixel; pixels no output reads.
    check_conv3x3_stride([2, 3, 9, 10], 4, 3, false, true);
    check_conv3x3_stride([1, 2, 8, 7], 3, 4, true, true);
}

#[test]
fn batch_norm_by_hand() {
    let device = Device::flex().autodiff();
    // Channel 0 holds 1, 2, 3, 4 over two samples; channel 1 is constant 5.
    let x = Tensor::<4>::from_data(
        TensorData::new(
            vec![1.0f32, 2.0, 5.0, 5.0, 3.0, 4.0, 5.0, 5.0],
            [2, 2, 1, 2],
        ),
        &device,
    );
    let gamma = Tensor::<1>::from_data(TensorData::new(vec![2.0f32, 1.0], [2]), &device);
    let beta = Tensor::<1>::from_data(TensorData::new(vec![0.5f32, -1.0], [2]), &device);
    let (y, mean, var) = kernels::batch_norm_train(x, gamma, beta, 0.0, false);
    assert_eq!(values(mean), [2.5, 5.0]);
    assert_eq!(values(var), [1.25, 0.0]);
    // (x - 2.5) / sqrt(1.25) * 2 + 0.5; channel 1 is 0 / 0 at epsilon 0, so only channel 0.
    let y = values(y);
    let s = 2.0 / 1.25f32.sqrt();
    assert_close(
        &[y[0], y[1], y[4], y[5]],
        &[0.5 - 1.5 * s, 0.5 - 0.5 * s, 0.5 + 0.5 * s, 0.5 + 1.5 * s],
        1e-6,
        "normalised channel 0",
    );
}

fn check_batch_norm(shape: [usize; 4], strided_input: bool, relu6: bool) {
    let device = Device::flex().autodiff();
    let c = shape[1];
    let x0 = random_input(shape, strided_input, 3.0, 2.0, &device);
    let g0 = Tensor::<1>::random([c], Distribution::Uniform(0.5, 2.5), &device);
    let b0 = Tensor::<1>::random([c], Distribution::Normal(1.0, 2.0), &device);
    let run = |custom: bool| {
        let x = x0.clone().detach().require_grad();
        let gamma = g0.clone().detach().require_grad();
        let beta = b0.clone().detach().require_grad();
        let (y, mean, var) = if custom {
            kernels::batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5, relu6)
        } else {
            let r = batch_norm_train(x.clone(), gamma.clone(), beta.clone(), 1e-5);
            let y = if relu6 {
                relu(r.output).clamp_max(6.0)
            } else {
                r.output
            };
            (y, r.mean, r.variance)
        };
        let r = Tensor::<4>::arange_like(&y);
        let grads = (y.clone() * r).sum().backward();
        [
            values(y),
            values(mean),
            values(var),
            values(x.grad(&grads).unwrap()),
            values(gamma.grad(&grads).unwrap()),
            values(beta.grad(&grads).unwrap()),
        ]
    };
    let got = run(true);
    let want = run(false);
    for (i, name) in [
        "output",
        "mean",
        "variance",
        "x grad",
        "gamma grad",
        "beta grad",
    ]
    .iter()
    .enumerate()
    {
        assert_close(
            &got[i],
            &want[i],
            2e-5,
            &format!("{shape:?} relu6 {relu6} {name}"),
        );
    }
}

#[test]
fn batch_norm_matches_burn_forward_and_gradients() {
    for relu6 in [false, true] {
        check_batch_norm([4, 3, 5, 7], false, relu6);
        check_batch_norm([16, 8, 2, 3], false, relu6);
        check_batch_norm([1, 2, 4, 4], false, relu6);
        check_batch_norm([3, 4, 5, 2], true, relu6);
    }
}

#[test]
fn batch_norm_eval_matches_burn() {
    let device = Device::flex();
    for (shape, relu6, strided) in [
        ([2, 5, 4, 3], true, false),
        ([1, 3, 7, 7], false, false),
        ([3, 4, 2, 5], true, true),
    ] {
        let c = shape[1];
        let x = random_input(shape, strided, 1.0, 3.0, &device);
        let stat = |lo, hi| Tensor::<1>::random([c], Distribution::Uniform(lo, hi), &device);
        let stats = [
            stat(0.5, 2.5),
            stat(-1.0, 3.0),
            stat(-1.0, 1.0),
            stat(0.2, 4.0),
        ];
        let got = values(kernels::batch_norm_eval(
            x.clone(),
            stats.clone(),
            1e-5,
            relu6,
        ));
        let [gamma, beta, mean, var] = stats;
        let y = burn::tensor::module::batch_norm(x, gamma, beta, mean, var, 1e-5);
        let want = values(if relu6 { relu(y).clamp_max(6.0) } else { y });
        assert_close(&got, &want, 1e-5, &format!("{shape:?} relu6 {relu6}"));
        if relu6 {
            assert!(want.contains(&0.0) && want.contains(&6.0));
        }
    }
}

#[test]
fn empty_batches_pass_through() {
    let device = Device::flex();
    let x = Tensor::<4>::zeros([0, 2, 3, 3], &device);
    let w = Tensor::<4>::ones([2, 1, 3, 3], &device);
    assert_eq!(kernels::depthwise3x3(x.clone(), w, 2).dims(), [0, 2, 2, 2]);
    let stats = [1.0, 0.0, 0.0, 1.0].map(|v| Tensor::<1>::full([2], v, &device));
    assert_eq!(
        kernels::batch_norm_eval(x, stats, 1e-5, true).dims(),
        [0, 2, 3, 3]
    );
}

/// The gradient of `loss_at` at `p0` by central differences of step `h`, one cell at a time.
fn central_differences(loss_at: &dyn Fn(&[f32]) -> f32, p0: &[f32], h: f32) -> Vec<f32> {
    (0..p0.len())
        .map(|i| {
            let (mut up, mut down) = (p0.to_vec(), p0.to_vec());
            up[i] += h;
            down[i] -= h;
            (loss_at(&up) - loss_at(&down)) / (2.0 * h)
        })
        .collect()
}

/// The safety-weighted L1's gradient (burn's autodiff) against central differences of the loss
/// itself, on cells above and below the truth, near and far.
#[test]
fn safe_l1_gradient_matches_central_differences() {
    use depthgen_train::trainer::{SAFE_NEAR_WEIGHT, SAFE_OVER_WEIGHT, safe_l1};
    let device = Device::flex().autodiff();
    // Targets near (< 3 m) and far; predictions above and below them, never at a kink.
    let target = [0.8f32, 2.5, 4.0, 7.0, 1.2, 6.0];
    let pred0 = [1.3f32, 2.0, 5.5, 6.1, 0.7, 6.4];
    let dims = [1, 2, 3];
    let loss_at = |p: &[f32]| {
        let p = Tensor::<3>::from_data(TensorData::new(p.to_vec(), dims), &device);
        values(safe_l1(p, &target, &device))[0]
    };
    let p = Tensor::<3>::from_data(TensorData::new(pred0.to_vec(), dims), &device).require_grad();
    let grads = safe_l1(p.clone(), &target, &device).backward();
    let grad = values(p.grad(&grads).unwrap());
    let numeric = central_differences(&loss_at, &pred0, 1e-2);
    assert_close(&grad, &numeric, 1e-3, "safe-l1 gradient");
    // Hand-derived: cell 0 is near and above its truth: k w_near / n.
    let n = pred0.len() as f32;
    assert!((grad[0] - SAFE_OVER_WEIGHT * SAFE_NEAR_WEIGHT / n).abs() < 1e-6);
    // Cell 3 is far and below: -1 / n.
    assert!((grad[3] + 1.0 / n).abs() < 1e-6);
}

/// The log-depth L1's value and gradient (burn's autodiff) against hand-derived values and
/// central differences: d/dp |ln p - ln t| = sign(p - t) / p, so a near cell's error weighs more.
#[test]
fn log_l1_gradient_matches_central_differences() {
    use depthgen_train::trainer::log_l1;
    let device = Device::flex().autodiff();
    let target = [0.5f32, 2.5, 8.0, 1.0];
    let pred0 = [1.5f32, 2.0, 5.0, 1.0f32.exp()];
    let dims = [1, 2, 2];
    let loss_at = |p: &[f32]| {
        let p = Tensor::<3>::from_data(TensorData::new(p.to_vec(), dims), &device);
        values(log_l1(p, &target, &device))[0]
    };
    let n = pred0.len() as f32;
    let expected: f32 = target
        .iter()
        .zip(&pred0)
        .map(|(t, p)| (p / t).ln().abs())
        .sum::<f32>()
        / n;
    assert!((loss_at(&pred0) - expected).abs() < 1e-6);
    let p = Tensor::<3>::from_data(TensorData::new(pred0.to_vec(), dims), &device).require_grad();
    let grads = log_l1(p.clone(), &target, &device).backward();
    let grad = values(p.grad(&grads).unwrap());
    let numeric = central_differences(&loss_at, &pred0, 1e-3);
    assert_close(&grad, &numeric, 1e-3, "log-l1 gradient");
    // The near cell read 3x too far (0.5 m as 1.5 m) pulls 1 / (1.5 n); the far one read short
    // (8 m as 5 m) pushes -1 / (5 n); e m against a 1 m truth: 1 / (e n).
    assert!((grad[0] - 1.0 / (1.5 * n)).abs() < 1e-6);
    assert!((grad[2] + 1.0 / (5.0 * n)).abs() < 1e-6);
    assert!((grad[3] - 1.0 / (1.0f32.exp() * n)).abs() < 1e-6);
}
