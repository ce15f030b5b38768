//! Integration tests of depthgen-deploy: NMPC equivalence with acados and its robustness.

mod nmpc;
