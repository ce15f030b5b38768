//! Integration tests of the generator: rendering against mj_ray, determinism, resume,
//! shards + merge, and the errors users see. Small image sizes keep them quick.

mod depth;
mod labels;
mod replay;
mod runs;

use depthgen_deploy::PinholeCamera;
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::traits::ModelType;
use nalgebra::UnitQuaternion;

/// Puts the drone's free joint at `p` with attitude `q` and recomputes the kinematics.
pub fn set_pose<M: ModelType>(data: &mut MjData<M>, p: [f64; 3], q: UnitQuaternion<f64>) {
    let qpos = data.qpos_mut();
    qpos[..3].copy_from_slice(&p);
    let q = q.quaternion();
    qpos[3..7].copy_from_slice(&[q.w, q.i, q.j, q.k]);
    data.forward();
}

/// The ray of pixel (col, row): its optical-frame direction (X/Z, Y/Z, 1) and that direction in
/// the world, from MuJoCo's camera rotation `cam_xmat` (camera x right, y up, looking down -z).
pub fn pixel_ray(
    camera: &PinholeCamera,
    cam_xmat: &[f64; 9],
    col: u32,
    row: u32,
) -> ([f64; 3], [f64; 3]) {
    let [u, v] = PinholeCamera::pixel_centre(col, row);
    let optical = [
        (u - camera.cx) / camera.fx,
        (v - camera.cy) / camera.fy,
        1.0,
    ];
    let local = [optical[0], -optical[1], -optical[2]];
    let world = std::array::from_fn(|i| (0..3).map(|j| cam_xmat[3 * i + j] * local[j]).sum());
    (optical, world)
}
