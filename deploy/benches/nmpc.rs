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
criterion_main!(benches, steps);

/// One warm-started control step at 2 m/s toward 28 grid-cell patches (a 4 x 7 grid of a wall
/// 3 m ahead seen by the 240 x 136 fly camera) beside the same step with no obstacles
/// (tracking only), in one run: the ratio of the two is the collision term's cost.
fn nmpc_collision_step(c: &mut Criterion) {
    use depthgen_deploy::PinholeCamera;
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
    let mut group = c.benchmark_group("nmpc_step");
    group.throughput(Throughput::Elements(1));
    for (name, obstacles) in [
        ("tracking_only", &[][..]),
        ("collision_28_cells", &patches[..]),
    ] {
        let mut nmpc = Nmpc::new(cfg.clone(), &x);
        nmpc.set_obstacles(obstacles).expect("fits the buffer");
        let u_ref = nmpc.hover_command();
        group.bench_function(name, |b| {
            b.iter(|| nmpc.step(&x, &x_ref, &u_ref).expect("solves"));
        });
    }
    group.finish();
}

criterion_group!(steps, nmpc_collision_step);
