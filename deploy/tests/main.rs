//! Integration tests of depthgen-deploy: NMPC equivalence with acados and its robustness; the
//! cfmpc runtime and protocol.

mod nmpc;
mod runtime;
