//! What runs on the drone: the pinhole camera, the quadrotor model, the collision model, the
//! collision-aware NMPC and the `cfmpc` runtime. Lean on purpose: no MuJoCo, no ML, builds for
//! aarch64.

/// Pinhole camera intrinsics from image size and vertical field of view.
pub mod camera;
/// Corridor, minimum distance, TTC, collision probability and the coarse grid (thesis ch. 2.4, 3.2).
pub mod collision;
/// Tracking NMPC equivalent to acados SQP-RTI (thesis ch. 4).
pub mod nmpc;
/// PX4 over uXRCE-DDS: px4_msgs, frames, motor model, offboard policy, DDS participant.
pub mod px4;
/// Physical constants of the 1.3 kg quadrotor and its rotor mixer (thesis eq. 4.2-4.3).
pub mod quadrotor;
/// The deployment runtime: controller with fallbacks and the cfmpc UDP protocol.
pub mod runtime;

pub use camera::PinholeCamera;
pub use collision::CollisionModel;
pub use quadrotor::QuadrotorParams;
