use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::camera_pitch;
use depthgen_gen::config::GenConfig;
use depthgen_gen::controller::BodyState;
use depthgen_gen::dataset::camera_of;
use depthgen_gen::drone::names;
use depthgen_gen::render::CameraRenderer;
use depthgen_gen::sequence::{SequencePlan, frame_labels};
use depthgen_gen::trajectory::Segment;
use depthgen_gen::world::Family;
use mujoco_rs::prelude::*;
use nalgebra::{UnitQuaternion, Vector3};

/// The label d from the rendered depth equals d found by casting every pixel's ray with mj_ray
/// (independent of the depth image) and keeping the hits inside the corridor, within 1 cm.
#[test]
fn corridor_distance_matches_mj_ray_within_1cm() {
    let mut cfg = GenConfig::default();
    cfg.camera.width = 240;
    cfg.camera.height = 136;
    cfg.duration_s = 40.0;
    let camera: PinholeCamera = camera_of(&cfg);
    let mut compared = 0;
    let mut near = 0;
    for (index, family) in Family::ALL.into_iter().enumerate() {
        cfg.world.families = vec![family];
        let plan = SequencePlan::new(&cfg, 10 + index as u32).expect("a plan");
        let model = MjModel::from_xml_string(&plan.scene_mjcf(&cfg)).expect("the scene loads");
        let mut data = MjData::new(&model);
        let cam = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, names::CAMERA)
            .expect("camera");
        let drone = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, names::BODY)
            .expect("drone");
        let mut renderer =
            CameraRenderer::new(&model, cam, camera.width, camera.height).expect("EGL");
        // Poses at the end of each move (approaches end close to a surface), pitched nose down.
        let poses: Vec<([f64; 3], f64)> = plan
            .flight
            .segments
            .iter()
            .filter_map(|s| match *s {
                Segment::Move { p1, yaw, .. } => Some((p1, yaw)),
                _ => None,
            })
            .take(4)
            .collect();
        for (k, (p, yaw)) in poses.into_iter().enumerate() {
            let pitch_down = 0.05 * k as f64;
            let q = UnitQuaternion::from_euler_angles(0.0, pitch_down, yaw);
            crate::set_pose(&mut data, p, q);
            let (mut rgb, mut depth) = (Vec::new(), Vec::new());
            renderer
                .render(&mut data, &mut rgb, &mut depth)
                .expect("render");
            let state = BodyState {
                p: Vector3::from(p),
                v: q * Vector3::new(1.0, 0.0, 0.0),
                world_from_body: q,
                w: Vector3::zeros(),
            };
            let labels = frame_labels(&cfg, &camera, &depth, &state);
            let pitch = camera_pitch((q * Vector3::x()).into());
            assert!((labels.pitch_rad - pitch).abs() < 1e-12);
            assert!(pitch < 0.0 || k == 0, "nose down is negative pitch");

            let origin = data.cam_xpos()[cam];
            let m = data.cam_xmat()[cam];
            let mut d_ray = f64::INFINITY;
            for row in 0..camera.height {
                for col in 0..camera.width {
                    let ([a, b, _], dir) = crate::pixel_ray(&camera, &m, col, row);
                    let (hit, z) = data.ray(&origin, &dir, None, true, Some(drone), None);
                    if hit.is_some() && cfg.labels.in_corridor([a * z, b * z, z], pitch) {
                        d_ray = d_ray.min(z);
                    }
                }
            }
            let d_ray = cfg.labels.clip(d_ray);
            assert!(
                (labels.d_m - d_ray).abs() < 0.01,
                "{family:?} pose {k}: d from depth {} vs mj_ray {d_ray}",
                labels.d_m
            );
            compared += 1;
            if d_ray < 3.0 {
                near += 1;
            }
        }
    }
    assert!(
        compared >= 9 && near >= 3,
        "{compared} poses, {near} near an obstacle"
    );
}
