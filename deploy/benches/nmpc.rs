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
criterion_main!(benches);
