use std::time::Instant;
use burn::tensor::module::{conv2d, batch_norm_train, adaptive_avg_pool2d};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};

fn time<F: FnMut() -> ()>(name: &str, mut f: F) {
    f();
    let t0 = Instant::now();
    for _ in 0..5 { f(); }
    println!("{name}: {:.2} ms", t0.elapsed().as_secs_f64() * 1e3 / 5.0);
}

fn my_bn(x: Tensor<4>, g: Tensor<1>, b: Tensor<1>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let x3 = x.reshape([n, c, h * w]);
    let count = (n * h * w) as f64;
    let mean = x3.clone().sum_dim(2).sum_dim(0).div_scalar(count); // [1, c, 1]
    let centered = x3 - mean;
    let var = centered.clone().square().sum_dim(2).sum_dim(0).div_scalar(count);
    let scale = var.add_scalar(1e-5).sqrt().recip() * g.reshape([1, c, 1]);
    (centered * scale + b.reshape([1, c, 1])).reshape([n, c, h, w])
}

fn my_bn2(x: Tensor<4>, g: Tensor<1>, b: Tensor<1>) -> Tensor<4> {
    let [n, c, h, w] = x.dims();
    let x3 = x.reshape([n, c, h * w]);
    let count = (n * h * w) as f64;
    let s1 = x3.clone().sum_dim(2).sum_dim(0);
    let s2 = x3.clone().square().sum_dim(2).sum_dim(0);
    let mean = s1.div_scalar(count);
    let var = s2.div_scalar(count) - mean.clone().square();
    let scale = var.add_scalar(1e-5).sqrt().recip() * g.reshape([1, c, 1]);
    let shift = b.reshape([1, c, 1]) - mean * scale.clone();
    (x3 * scale + shift).reshape([n, c, h, w])
}

fn cm_bn(x: Tensor<2>, g: Tensor<1>, b: Tensor<1>) -> Tensor<2> {
    let [c, m] = x.dims();
    let mean = x.clone().mean_dim(1);
    let centered = x - mean;
    let var = centered.clone().square().mean_dim(1);
    let scale = var.add_scalar(1e-5).sqrt().recip() * g.reshape([c, 1]);
    let _ = m;
    centered * scale + b.reshape([c, 1])
}

fn main() {
    for dev in [Device::flex(), Device::flex().autodiff()] {
        println!("autodiff {}", dev.is_autodiff());
        let x = Tensor::<4>::random([16, 384, 19, 34], Distribution::Default, &dev);
        let w = Tensor::<4>::random([384, 1, 3, 3], Distribution::Default, &dev);
        let g = Tensor::<1>::ones([384], &dev);
        let b = Tensor::<1>::zeros([384], &dev);
        time("dwconv s1", || { let _ = conv2d(x.clone(), w.clone(), None, ConvOptions::new([1,1],[1,1],[1,1],384)).into_data(); });
        time("dwconv s2", || { let _ = conv2d(x.clone(), w.clone(), None, ConvOptions::new([2,2],[1,1],[1,1],384)).into_data(); });
        time("bn train", || { let _ = batch_norm_train(x.clone(), g.clone(), b.clone(), 1e-5).output.into_data(); });
        time("clamp", || { let _ = x.clone().clamp(0.0, 6.0).into_data(); });
        time("add", || { let _ = (x.clone() + x.clone()).into_data(); });
        time("adaptive pool 5x9->4x7", || { let _ = adaptive_avg_pool2d(Tensor::<4>::random([16,160,5,9], Distribution::Default, &dev), [4,7]).into_data(); });
        let wm = Tensor::<3>::random([1, 384, 96], Distribution::Default, &dev);
        let xm = Tensor::<3>::random([16, 96, 646], Distribution::Default, &dev);
        time("expand matmul", || { let _ = wm.clone().matmul(xm.clone()).into_data(); });
        if dev.is_autodiff() {
            let w = w.clone().require_grad(); let g = g.clone().require_grad(); let b = b.clone().require_grad(); let wm = wm.clone().require_grad();
            time("dwconv s1 fwd+bwd", || { let y = conv2d(x.clone(), w.clone(), None, ConvOptions::new([1,1],[1,1],[1,1],384)); let _ = y.sum().backward(); });
            time("bn fwd+bwd", || { let y = batch_norm_train(x.clone().require_grad(), g.clone(), b.clone(), 1e-5).output; let _ = y.sum().backward(); });
            let x3 = Tensor::<3>::random([16, 384, 646], Distribution::Default, &dev);
            let m1 = Tensor::<3>::random([1, 384, 1], Distribution::Default, &dev);
            time("sum_dim2", || { let _ = x3.clone().sum_dim(2).into_data(); });
            time("sum_dim2 fwd+bwd", || { let _ = x3.clone().require_grad().sum_dim(2).sum().backward(); });
            time("bcast sub fwd", || { let _ = (x3.clone() - m1.clone()).into_data(); });
            time("bcast mul fwd+bwd", || { let _ = (x3.clone().require_grad() * m1.clone().require_grad()).sum().backward(); });
            let xc = Tensor::<2>::random([384, 16 * 646], Distribution::Default, &dev);
            let mc = Tensor::<2>::random([384, 1], Distribution::Default, &dev);
            time("cm bcast mul fwd+bwd", || { let _ = (xc.clone().require_grad() * mc.clone().require_grad()).sum().backward(); });
            time("cm bn fwd+bwd", || { let y = cm_bn(xc.clone().require_grad(), g.clone(), b.clone()); let _ = y.sum().backward(); });
            time("cm bn fwd", || { let _ = cm_bn(xc.clone().require_grad(), g.clone(), b.clone()).into_data(); });
            time("sum_dim0", || { let _ = x3.clone().sum_dim(0).into_data(); });
            time("swap01", || { let _ = x.clone().swap_dims(0, 1).reshape([384 * 16, 646]).into_data(); });
            time("swap01 fwd+bwd", || { let _ = (x.clone().require_grad().swap_dims(0, 1).reshape([384 * 16, 646]) * 2.0).sum().backward(); });
            let wc = Tensor::<2>::random([96, 384], Distribution::Default, &dev).require_grad();
            time("cm project matmul fwd+bwd", || { let _ = wc.clone().matmul(xc.clone().require_grad()).sum().backward(); });
            time("my bn2 fwd+bwd", || { let y = my_bn2(x.clone().require_grad(), g.clone(), b.clone()); let _ = y.sum().backward(); });
            time("my bn fwd+bwd", || { let y = my_bn(x.clone().require_grad(), g.clone(), b.clone()); let _ = y.sum().backward(); });
            time("my bn fwd", || { let _ = my_bn(x.clone().require_grad(), g.clone(), b.clone()).into_data(); });
            time("clamp fwd+bwd", || { let y = x.clone().require_grad().clamp(0.0, 6.0); let _ = y.sum().backward(); });
            time("relu6 fwd+bwd", || { let y = burn::tensor::activation::relu(x.clone().require_grad()).clamp_max(6.0); let _ = y.sum().backward(); });
            time("expand matmul fwd+bwd", || { let y = wm.clone().matmul(xm.clone()); let _ = y.sum().backward(); });
        }
    }
}
