//! NMPC control-step time per scenario: each iteration runs the scenario's whole closed loop
//! (warm-started SQP-RTI steps plus the RK4 plant), reported per control step.
//! `cargo bench -p depthgen-deploy --bench nmpc`; compare with acados via
//! `python3 ../shared/anchors/nmpc/reference.py --scenario ...` (median_solve_us) in the same session.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::nmpc::scenario::{Scenario, run};

fn nmpc(c: &mut Criterion) {
    let cfg = NmpcConfig::default();
    let mut group = c.benchmark_group("nmpc_closed_loop");
    group.sample_size(10);
    for name in ["step", "ramp", "circle", "waypoints", "tilted"] {
        let path = format!(
            "{}/tests/fixtures/nmpc/{name}.json",
            env!("CARGO_MANIFEST_DIR")
        );
        let text = std::fs::read_to_string(&path).expect("fixture exists");
        let scenario = Scenario::from_json(&text, name).expect("fixture is valid");
        group.throughput(Throughput::Elements(scenario.steps as u64));
        group.bench_function(name, |b| b.iter(|| run(&cfg, &scenario).expect("solves")));
    }
    group.finish();
}

criterion_group!(benches, nmpc);
criterion_main!(benches, steps, planner);

/// One warm-started control step at 2 m/s toward 28 grid-cell patches (a 4 x 7 grid of a wall
/// 3 m ahead seen by the 240 x 136 fly camera) beside the same step with no obstacles
/// (tracking only), in one run: the ratio of the two is the collision term's cost; the same
/// with a full clearance memory, raw and merged, and the merge itself.
fn nmpc_collision_step(c: &mut Criterion) {
    use depthgen_deploy::PinholeCamera;
    use depthgen_deploy::collision::clearance::ClearanceBox;
    use depthgen_deploy::collision::merge::merge_boxes;
    use depthgen_deploy::collision::smooth::{CameraMount, camera_pose, patches_in_world};
    use depthgen_deploy::nmpc::Nmpc;
    use depthgen_deploy::nmpc::model::State;
    use depthgen_deploy::nmpc::scenario::{Reference, reference_nodes};

    let cfg = NmpcConfig::default();
    let mut x = State::zeros();
    x[2] = 1.5;
    x[3] = 2.0;
    x[6] = 1.0;
    let camera = PinholeCamera::from_fovy(240, 136, 60.0);
    let grid = [3.0f32; 28];
    let mut cells = Vec::new();
    cfg.collision.model.grid_patches(&grid, &camera, &mut cells);
    let (pc, qc) = camera_pose(
        [0.0, 0.0, 1.5],
        [1.0, 0.0, 0.0, 0.0],
        &CameraMount::default(),
    );
    let mut patches = Vec::new();
    patches_in_world(&cells, pc, qc, &mut patches);
    let reference = Reference::Ramp {
        p0: [0.0, 0.0, 1.5],
        v: [2.0, 0.0, 0.0],
    };
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    reference_nodes(&reference, 0.0, cfg.dt_s, &mut x_ref);
    // A full clearance memory (0.5 s at 30 Hz): the wall's 28 patches from 15 frames, each
    // seen 0.07 m further along, raw and merged per 0.2 m voxel.
    let remembered: Vec<ClearanceBox> = (1..=15)
        .flat_map(|f| {
            patches.iter().map(move |p| {
                let mut p = *p;
                p.centre_in_world[0] += 0.07 * f64::from(f);
                ClearanceBox::from(p)
            })
        })
        .collect();
    let fresh: Vec<ClearanceBox> = patches.iter().map(|&p| p.into()).collect();
    let mut raw = fresh.clone();
    raw.extend_from_slice(&remembered);
    let mut merged = fresh;
    merge_boxes(&remembered, 0.2, &mut merged);
    let mut group = c.benchmark_group("nmpc_step");
    group.throughput(Throughput::Elements(1));
    for (name, obstacles, clearance) in [
        ("tracking_only", &[][..], None),
        ("collision_28_cells", &patches[..], None),
        ("collision_28_cells_memory_raw", &patches[..], Some(&raw)),
        (
            "collision_28_cells_memory_merged",
            &patches[..],
            Some(&merged),
        ),
    ] {
        let mut nmpc = Nmpc::new(cfg.clone(), &x);
        nmpc.set_obstacles(obstacles).expect("fits the buffer");
        if let Some(boxes) = clearance {
            nmpc.set_clearance_obstacles(boxes)
                .expect("fits the buffer");
        }
        let u_ref = nmpc.hover_command();
        group.bench_function(name, |b| {
            b.iter(|| nmpc.step(&x, &x_ref, &u_ref).expect("solves"));
        });
    }
    group.finish();
    let mut out = Vec::with_capacity(remembered.len());
    c.bench_function("merge_boxes_420", |b| {
        b.iter(|| {
            out.clear();
            merge_boxes(&remembered, 0.2, &mut out);
        });
    });
}

criterion_group!(steps, nmpc_collision_step);

/// One frame of the gap planner (`fly --planner`: the map update and A* on its 160 x 160 cells)
/// before a 4 x 7 grid of a wall 3 m ahead with its two left columns open, the map kept from
/// frame to frame as in flight; it must stay well inside a camera frame (33 ms at 30 Hz).
fn planner_frame(c: &mut Criterion) {
    use depthgen_deploy::PinholeCamera;
    use depthgen_deploy::collision::CollisionModel;
    use depthgen_deploy::collision::smooth::{CameraMount, camera_pose, grid_patches_in_world};
    use depthgen_deploy::runtime::planner::{Planner, PlannerConfig};
    use depthgen_deploy::runtime::protocol::MissionMsg;

    let camera = PinholeCamera::from_fovy(240, 136, 60.0);
    let model = CollisionModel::default();
    let grid: Vec<f32> = (0..28)
        .map(|i| if i % 7 < 2 { 10.0 } else { 3.0 })
        .collect();
    let pose = camera_pose(
        [0.0, 0.0, 1.5],
        [1.0, 0.0, 0.0, 0.0],
        &CameraMount::default(),
    );
    let patches = grid_patches_in_world(&model, &grid, &camera, pose, &mut Vec::new());
    let mission = MissionMsg {
        start: [0.0, 0.0, 1.5],
        goal: [30.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.5,
    };
    let cfg = PlannerConfig::on();
    let tan_half_fovx = f64::from(camera.width) / 2.0 / camera.fx;
    let arcs = PlannerConfig { arcs: true, ..cfg };
    for (name, cfg) in [
        ("planner_frame_wall_with_gap", cfg),
        ("planner_frame_arcs_wall_with_gap", arcs),
    ] {
        let mut planner = Planner::default();
        c.bench_function(name, |b| {
            b.iter(|| {
                let velocity = [2.0, 0.0, 0.0];
                planner.on_frame(
                    &cfg,
                    &model,
                    &patches,
                    pose,
                    tan_half_fovx,
                    velocity,
                    &mission,
                );
                planner.path().len()
            });
        });
    }
}

criterion_group!(planner, planner_frame);
