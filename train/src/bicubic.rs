//! Bicubic resampling as PyTorch's `upsample_bicubic2d` (align_corners = False, A = -0.75,
//! border indices clamped), in float32 like ATen's CPU kernel.

const A: f32 = -0.75;

fn cubic1(x: f32) -> f32 {
    ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0
}

fn cubic2(x: f32) -> f32 {
    ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A
}

/// Taps (clamped input indices) and weights of each output index along one axis.
/// `scale` is input/output: PyTorch uses 1 / scale_factor when a scale factor is given, else
/// input_size / output_size.
pub fn axis_weights(input: usize, output: usize, scale: f32) -> Vec<([usize; 4], [f32; 4])> {
    (0..output)
        .map(|o| {
            let real = scale * (o as f32 + 0.5) - 0.5;
            let index = (real.floor() as i64).min(input as i64 - 1);
            let t = (real - index as f32).clamp(0.0, 1.0);
            let weights = [cubic2(t + 1.0), cubic1(t), cubic1(1.0 - t), cubic2(2.0 - t)];
            let taps =
                std::array::from_fn(|j| (index - 1 + j as i64).clamp(0, input as i64 - 1) as usize);
            (taps, weights)
        })
        .collect()
}

/// Resamples a row-major (height, width, channels) grid to (out_h, out_w, channels).
pub fn resample_hwc(
    src: &[f32],
    (height, width, channels): (usize, usize, usize),
    (out_h, out_w): (usize, usize),
    (scale_h, scale_w): (f32, f32),
) -> Vec<f32> {
    let wy = axis_weights(height, out_h, scale_h);
    let wx = axis_weights(width, out_w, scale_w);
    let mut out = vec![0f32; out_h * out_w * channels];
    for (oy, (ty, cy)) in wy.iter().enumerate() {
        for (ox, (tx, cx)) in wx.iter().enumerate() {
            let o = &mut out[(oy * out_w + ox) * channels..][..channels];
            for i in 0..4 {
                let mut row = vec![0f32; 0];
                row.resize(channels, 0.0);
                for j in 0..4 {
                    let s = &src[(ty[i] * width + tx[j]) * channels..][..channels];
                    for (r, v) in row.iter_mut().zip(s) {
                        *r += v * cx[j];
                    }
                }
                for (ov, r) in o.iter_mut().zip(&row) {
                    *ov += r * cy[i];
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_sum_to_one_and_identity_scale_copies() {
        for (_, w) in axis_weights(37, 19, 37.0 / 19.0) {
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        let src: Vec<f32> = (0..5 * 4 * 2).map(|i| i as f32).collect();
        let same = resample_hwc(&src, (5, 4, 2), (5, 4), (1.0, 1.0));
        assert_eq!(same, src);
    }
}
