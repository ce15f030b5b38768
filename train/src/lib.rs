//! The learning half of depthgen: the frozen Depth-Anything-S encoder (ViT-S/14 DINOv2) in
//! candle with its official and transformers weight layouts, and its image preprocessing.

/// Bicubic resampling with PyTorch's `upsample_bicubic2d` arithmetic.
pub mod bicubic;
/// The ViT-S/14 encoder: weights, position-embedding interpolation, intermediate features.
pub mod encoder;
/// The per-sequence feature cache (safetensors), keyed by an encoder id.
pub mod features;
/// Image preprocessing for the encoder (resize, ImageNet normalisation).
pub mod preprocess;

pub use encoder::{Encoder, EncoderConfig, PosInterp, Version};
