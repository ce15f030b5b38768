//! What runs on the drone: the pinhole camera, the quadrotor model and (later) the collision model
//! and the NMPC. Lean on purpose: no MuJoCo, no ML, builds for aarch64.

/// Pinhole camera intrinsics from image size and vertical field of view.
pub mod camera;
/// Physical constants of the 1.3 kg quadrotor and its rotor mixer (thesis eq. 4.2-4.3).
pub mod quadrotor;

pub use camera::PinholeCamera;
pub use quadrotor::QuadrotorParams;
