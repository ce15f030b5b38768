//! Integration tests of depthgen-deploy: NMPC equivalence with acados and its robustness; the
//! cfmpc runtime and protocol; PX4 over uXRCE-DDS against rosbags and Cyclone DDS; cfmpc's
//! vendored source built offline as the Jetson builds it.

mod nmpc;
mod px4;
mod runtime;
mod source;
