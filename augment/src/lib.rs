//! Image augmentations with the semantics of `torchvision.transforms.v2.functional` on uint8 RGB
//! tensors (thesis ch. 2.3.3: blur, random erasing, colour jitter, grayscale), and seeded random
//! policies that return the parameters they drew. Images in, images out: no dataset knowledge.

/// Deterministic ops: each a function of explicit parameters.
pub mod ops;
/// Random policies with torchvision's parameter distributions.
pub mod policy;

pub use ops::RgbImage;
pub use policy::{AugmentParams, Policy};

/// A parameter outside what the op accepts.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AugmentError {
    #[error("{param} = {value}: {expected}")]
    InvalidParameter {
        param: &'static str,
        value: String,
        expected: &'static str,
    },
    #[error("image has {got} bytes, expected {expected} for {width}x{height} RGB")]
    BadImage {
        got: usize,
        expected: usize,
        width: u32,
        height: u32,
    },
}
