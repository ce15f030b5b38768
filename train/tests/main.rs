//! Integration tests of depthgen-train.

mod encoder;
