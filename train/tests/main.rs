//! Integration tests of depthgen-train.

mod decoder;
mod encoder;
mod kernels;
