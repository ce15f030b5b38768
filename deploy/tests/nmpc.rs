use std::path::Path;

use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::nmpc::scenario::{Scenario, parse_csv, run};

fn fixture(name: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/nmpc")
        .join(name);
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Closed-loop positions equal acados' (SQP-RTI, HPIPM) within 1e-5 m at every step.
fn matches_acados(name: &str) -> f64 {
    let scenario = Scenario::from_json(&fixture(&format!("{name}.json")), name).unwrap();
    let rows = run(&NmpcConfig::default(), &scenario).unwrap();
    let reference = parse_csv(&fixture(&format!("{name}.acados.csv"))).unwrap();
    assert_eq!(rows.len(), reference.len());
    let mut worst: f64 = 0.0;
    for (row, r) in rows.iter().zip(&reference) {
        assert!((row.t - r[0]).abs() < 1e-9);
        let err = (0..3)
            .map(|i| (row.x[i] - r[1 + i]).powi(2))
            .sum::<f64>()
            .sqrt();
        worst = worst.max(err);
        assert!(
            err <= 1e-5,
            "{name}: t = {}: position differs from acados by {err:.3e} m",
            row.t
        );
    }
    eprintln!("{name}: max position error vs acados {worst:.3e} m");
    worst
}

#[test]
fn step_matches_acados() {
    matches_acados("step");
}

#[test]
fn ramp_matches_acados() {
    matches_acados("ramp");
}
