use depthgen_deploy::PinholeCamera;
use depthgen_gen::config::GenConfig;
use depthgen_gen::drone::names;
use depthgen_gen::render::CameraRenderer;
use depthgen_gen::sequence::SequencePlan;
use depthgen_gen::world::{Family, ZNEAR_M};
use mujoco_rs::prelude::*;
use nalgebra::UnitQuaternion;

/// Rendered depth equals mj_ray's distance along each sampled pixel's ray (the ray
/// direction has optical z = 1, so mj_ray returns z-depth). Rays that hit a cylinder are
/// skipped: the renderer draws cylinders as tessellated prisms, mj_ray intersects the exact
/// surface, and they differ by up to r (1 - cos(pi / slices)). Within 20 m the error must stay
/// under 1 mm; farther, the depth buffer's resolution z^2 / (znear 2^24) (1.1 mm at 30 m with
/// znear = 5 cm) sets the bound.
#[test]
fn rendered_depth_matches_mj_ray_within_1mm() {
    let mut cfg = GenConfig::default();
    cfg.camera.width = 320;
    cfg.camera.height = 192;
    let camera = PinholeCamera::from_fovy(cfg.camera.width, cfg.camera.height, cfg.camera.fovy_deg);
    let mut checked = 0;
    let mut worst: f64 = 0.0;
    for (index, family) in Family::ALL.into_iter().enumerate() {
        cfg.world.families = vec![family];
        let plan = SequencePlan::new(&cfg, index as u32).expect("a plan");
        let model = MjModel::from_xml_string(&plan.scene_mjcf(&cfg)).expect("the scene loads");
        let mut data = MjData::new(&model);
        let cam = model
            .name_to_id(MjtObjBase::mjOBJ_CAMERA, names::CAMERA)
            .expect("fpv camera");
        let drone = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, names::BODY)
            .expect("drone body");
        let mut renderer = CameraRenderer::new(&model, cam, cfg.camera.width, cfg.camera.height)
            .expect("EGL renderer");
        for pose in 0..3 {
            let t = plan.flight.duration() * f64::from(pose) / 3.0;
            let (r, _) = plan.flight.sample(t);
            let q = UnitQuaternion::from_euler_angles(0.05 * f64::from(pose), -0.1, r.yaw);
            crate::set_pose(&mut data, r.p, q);
            let (mut rgb, mut depth) = (Vec::new(), Vec::new());
            renderer
                .render(&mut data, &mut rgb, &mut depth)
                .expect("render");
            let origin = data.cam_xpos()[cam];
            let m = data.cam_xmat()[cam];
            for row in (3..camera.height).step_by(17) {
                for col in (5..camera.width).step_by(23) {
                    let (_, dir) = crate::pixel_ray(&camera, &m, col, row);
                    let (geom, dist) = data.ray(&origin, &dir, None, true, Some(drone), None);
                    let rendered = f64::from(depth[(row * camera.width + col) as usize]);
                    let Some(geom) = geom else {
                        assert!(rendered.is_infinite(), "no hit but depth {rendered}");
                        continue;
                    };
                    if matches!(model.geom_type()[geom], MjtGeomBase::mjGEOM_CYLINDER) {
                        continue;
                    }
                    let err = (rendered - dist).abs();
                    let resolution = dist * dist / (ZNEAR_M * f64::from(1u32 << 24));
                    let tolerance = if dist <= 20.0 { 1e-3 } else { 2.0 * resolution };
                    if dist <= 20.0 {
                        worst = worst.max(err);
                    }
                    assert!(
                        err < tolerance,
                        "{family:?} pixel ({col},{row}): rendered {rendered} vs mj_ray {dist}"
                    );
                    checked += 1;
                }
            }
        }
    }
    assert!(checked > 500, "only {checked} pixels checked");
    eprintln!("depth vs mj_ray: {checked} pixels, worst {worst:.2e} m within 20 m");
}
