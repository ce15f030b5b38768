//! The encoder's input: RGB resized to a multiple of 14 (default 266 x 476), bicubic, then
//! ImageNet mean/std, as Depth-Anything's transform (cv2 INTER_CUBIC on [0, 1] floats). One
//! function, reused by export.

use candle_core::{Device, Tensor};

use crate::bicubic::resample_hwc;
use crate::encoder::EncoderError;

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Version of this preprocessing; part of the feature-cache key.
pub const PREPROCESS_VERSION: u32 = 1;

/// (1, 3, out_h, out_w) float tensor from row-major RGB bytes; no resize when sizes match.
pub fn preprocess(
    rgb: &[u8],
    (height, width): (usize, usize),
    (out_h, out_w): (usize, usize),
    device: &Device,
) -> Result<Tensor, EncoderError> {
    if out_h % 14 != 0 || out_w % 14 != 0 || out_h == 0 || out_w == 0 {
        return Err(EncoderError::Input(format!(
            "encoder input {out_h}x{out_w} is not a positive multiple of 14"
        )));
    }
    if rgb.len() != height * width * 3 {
        return Err(EncoderError::Input(format!(
            "image has {} bytes, expected {height}x{width}x3",
            rgb.len()
        )));
    }
    let unit: Vec<f32> = rgb.iter().map(|&v| f32::from(v) / 255.0).collect();
    let resized = if (height, width) == (out_h, out_w) {
        unit
    } else {
        let scale = (height as f32 / out_h as f32, width as f32 / out_w as f32);
        resample_hwc(&unit, (height, width, 3), (out_h, out_w), scale)
    };
    let mut chw = vec![0f32; 3 * out_h * out_w];
    for (i, px) in resized.chunks_exact(3).enumerate() {
        for c in 0..3 {
            chw[c * out_h * out_w + i] = (px[c] - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
        }
    }
    Ok(Tensor::from_vec(chw, (1, 3, out_h, out_w), device)?)
}
