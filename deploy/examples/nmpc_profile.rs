//! Where a control step's time goes: `cargo run --release -p depthgen-deploy --example nmpc_profile`.

use std::time::Instant;

use depthgen_deploy::nmpc::model::{State, rk4_with_jacobians};
use depthgen_deploy::nmpc::qp::DenseQp;
use depthgen_deploy::nmpc::scenario::{Scenario, reference_nodes};
use depthgen_deploy::nmpc::{Nmpc, NmpcConfig};

fn main() {
    let text = std::fs::read_to_string("deploy/tests/fixtures/nmpc/ramp.json").expect("run from the repository root");
    let scenario = Scenario::from_json(&text, "ramp").expect("valid");
    let cfg = NmpcConfig::default();
    let x = scenario.initial_state();
    let mut nmpc = Nmpc::new(cfg.clone(), &x);
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    reference_nodes(&scenario.reference, 0.0, cfg.dt_s, &mut x_ref);
    let u_ref = nmpc.hover_command();
    let reps = 2000;
    let t = Instant::now();
    for _ in 0..reps {
        let _ = nmpc.step(&x, &x_ref, &u_ref);
    }
    println!("step: {:.1} us", t.elapsed().as_secs_f64() * 1e6 / reps as f64);
    let t = Instant::now();
    for _ in 0..reps {
        for k in 0..20 {
            std::hint::black_box(rk4_with_jacobians(&cfg.quadrotor, &x, &u_ref, 0.05));
            let _ = k;
        }
    }
    println!("20 x rk4 with jacobians: {:.1} us", t.elapsed().as_secs_f64() * 1e6 / reps as f64);
    let mut qp = DenseQp::new(80, 120);
    for i in 0..80 {
        qp.h[i * 80 + i] = 2.0;
        if i > 0 {
            qp.h[i * 80 + i - 1] = 0.5;
            qp.h[(i - 1) * 80 + i] = 0.5;
        }
    }
    let t = Instant::now();
    for _ in 0..reps {
        qp.solve().expect("solves");
    }
    println!("qp 80x80 unconstrained (factor + J): {:.1} us", t.elapsed().as_secs_f64() * 1e6 / reps as f64);
}
