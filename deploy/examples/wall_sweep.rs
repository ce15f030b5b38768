use depthgen_deploy::nmpc::NmpcConfig;
use depthgen_deploy::nmpc::scenario::{Scenario, run};
fn main() {
    let text = std::fs::read_to_string("deploy/tests/fixtures/nmpc/wall.json").unwrap();
    let scenario = Scenario::from_json(&text, "wall").unwrap();
    let args: Vec<f64> = std::env::args().skip(1).map(|a| a.parse().unwrap()).collect();
    for &w in &args {
        let mut cfg = NmpcConfig::default();
        cfg.collision.weight = w;
        let rows = run(&cfg, &scenario).unwrap();
        for r in rows.iter().step_by(25) {
            println!("w {w} t {:.2} x {:.3} v {:.3} pitch-ish qy {:.3} cmax {:.3} solve {:.0}", r.t, r.x[0], r.x[3], r.x[8], r.c_max, r.solve_us);
        }
    }
}
