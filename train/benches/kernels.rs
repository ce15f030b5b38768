//! The decoder's depthwise convolution and batch norm (batch 16, the depthwise decoder's widest
//! layers) and the dense 3x3 convolution (the vanilla and pool decoders' stems), forward and
//! backward, against burn's stock operations on the same shapes:
//! `cargo bench -p depthgen-train --bench kernels`.

use burn::tensor::module::{batch_norm_train, conv2d};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use depthgen_train::kernels;

// The allocator of the `depthgen` binary.
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn bench(c: &mut Criterion) {
    let device = Device::flex().autodiff();
    // Block 1's depthwise layer (256 channels, 19 x 34, stride 2) and block 2's (384, 10 x 17).
    for (channels, h, w, stride) in [(256, 19, 34, 2), (384, 10, 17, 1)] {
        let x0 = Tensor::<4>::random(
            [16, channels, h, w],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let w0 = Tensor::<4>::random([channels, 1, 3, 3], Distribution::Normal(0.0, 1.0), &device);
        let g0 = Tensor::<1>::ones([channels], &device);
        let b0 = Tensor::<1>::zeros([channels], &device);
        let mut group = c.benchmark_group(format!("kernels/{channels}x{h}x{w}"));
        group.sample_size(20);
        for custom in [true, false] {
            let name = if custom { "ours" } else { "burn" };
            group.bench_function(format!("depthwise_s{stride}_fwd_bwd/{name}"), |b| {
                b.iter(|| {
                    let x = x0.clone().detach().require_grad();
                    let weight = w0.clone().detach().require_grad();
                    let y = if custom {
                        kernels::depthwise3x3(x, weight, stride)
                    } else {
                        let options = ConvOptions::new([stride; 2], [1, 1], [1, 1], channels);
                        conv2d(x, weight, None, options)
                    };
                    y.sum().backward()
                });
            });
            group.bench_function(format!("batch_norm_relu6_fwd_bwd/{name}"), |b| {
                b.iter(|| {
                    let x = x0.clone().detach().require_grad();
                    let (gamma, beta) = (g0.clone().require_grad(), b0.clone().require_grad());
                    let y = if custom {
                        kernels::batch_norm_train(x, gamma, beta, 1e-5, true).0
                    } else {
                        burn::tensor::activation::relu(
                            batch_norm_train(x, gamma, beta, 1e-5).output,
                        )
                        .clamp_max(6.0)
                    };
                    y.sum().backward()
                });
            });
        }
        group.finish();
    }
    // The pool decoder's second stem layer (256 -> 256 at 9 x 17 after pooling, input gradient
    // wanted) at batch 16, the first layer of both stems (4 x 384 history channels -> 256 at
    // 19 x 34, frozen input) at batch 4, the vanilla stem's second layer (stride 2) at 16, and
    // the scratch encoder's first two layers (RGB at 152 x 272, stride 2) at 16.
    for (batch, channels, h, w, out, stride, x_grad) in [
        (16, 256, 9, 17, 256, 1, true),
        (4, 1536, 19, 34, 256, 1, false),
        (16, 256, 19, 34, 256, 2, true),
        (16, 3, 152, 272, 16, 2, false),
        (16, 16, 76, 136, 32, 2, true),
    ] {
        let x0 = Tensor::<4>::random(
            [batch, channels, h, w],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let w0 = Tensor::<4>::random(
            [out, channels, 3, 3],
            Distribution::Normal(0.0, 0.1),
            &device,
        );
        let mut group = c.benchmark_group(format!(
            "kernels/conv3x3_{batch}x{channels}x{h}x{w}_to{out}_stride{stride}"
        ));
        group.sample_size(10);
        for custom in [true, false] {
            let name = if custom { "ours" } else { "burn" };
            group.bench_function(format!("fwd_bwd/{name}"), |b| {
                b.iter(|| {
                    let x = if x_grad {
                        x0.clone().detach().require_grad()
                    } else {
                        x0.clone().detach()
                    };
                    let weight = w0.clone().detach().require_grad();
                    let y = if custom {
                        kernels::conv3x3(x, weight, stride)
                    } else {
                        let options = ConvOptions::new([stride, stride], [1, 1], [1, 1], 1);
                        conv2d(x, weight, None, options)
                    };
                    y.sum().backward()
                });
            });
        }
        group.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
