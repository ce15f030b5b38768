//! The learning half of depthgen: the frozen Depth-Anything-S encoder (ViT-S/14 DINOv2) in
//! candle with its official and transformers weight layouts, its image preprocessing and feature
//! cache, and the bin-softmax decoder trained on the cache in burn.

/// Ablation grids as thesis table 2.3.
pub mod ablate;
/// Bicubic resampling with PyTorch's `upsample_bicubic2d` arithmetic.
pub mod bicubic;
/// Training data: cached features or RGB, grid targets, history windows, batches.
pub mod data;
/// The ViT-S/14 encoder: weights, position-embedding interpolation, intermediate features.
pub mod encoder;
/// The encoder's transformer blocks as fused CPU kernels (gemm on strided views, AVX-512/AVX2).
pub mod encoder_cpu;
/// The per-sequence feature cache (safetensors), keyed by an encoder id.
pub mod features;
/// Depthwise convolution and batch norm kernels with their own backward (burn extension).
pub mod kernels;
mod matmul;
/// Grid metrics: MAE, min/mean/max errors, AbsRel, RMSE, delta, corridor d, distance bands.
pub mod metrics;
/// The bin-softmax decoder (vanilla / pool / depthwise) and the scratch baseline encoder (burn).
pub mod model;
/// Named parameters, AdamW with PyTorch semantics, clipping, learning-rate schedules.
pub mod optim;
/// This CPU's f32 FMA peak, the ceiling of the matrix products.
pub mod peak;
/// A trained run as the closed loop's perception: frames in, grid out, a ring of frames.
pub mod perception;
/// Image preprocessing for the encoder (resize, ImageNet normalisation).
pub mod preprocess;
/// Evaluation pictures: fig. 2.20/2.21 panels and fig. 2.11 curves.
pub mod report;
/// The safetensors header, for files streamed or written with sorted metadata.
pub mod safetensors_header;
/// The training loop, run folders, checkpoints and evaluation.
pub mod trainer;
/// Encoder weights from a path or a Hugging Face model id (local HF cache, hf-hub download).
pub mod weights;

pub use encoder::{Compute, Encoder, EncoderConfig, EncoderWeights, Ops, PosInterp, Version};
pub use encoder_cpu::FusedBlock;
