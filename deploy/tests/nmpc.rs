use std::path::Path;

use depthgen_deploy::nmpc::scenario::{Scenario, parse_csv, run};
use depthgen_deploy::nmpc::{CollisionMode, NmpcConfig};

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

mod allocations {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    /// Counts heap allocations made by the current thread while `COUNTING` is set.
    pub struct CountingAllocator;

    thread_local! {
        static COUNTING: Cell<bool> = const { Cell::new(false) };
        static COUNT: Cell<usize> = const { Cell::new(0) };
    }

    // SAFETY: forwards to the system allocator; only adds a thread-local counter.
    #[allow(unsafe_code)]
    unsafe impl GlobalAlloc for CountingAllocator {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            if COUNTING.with(Cell::get) {
                COUNT.with(|c| c.set(c.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            // SAFETY: same contract as the caller's.
            unsafe { System.dealloc(ptr, layout) }
        }
        unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
            if COUNTING.with(Cell::get) {
                COUNT.with(|c| c.set(c.get() + 1));
            }
            // SAFETY: same contract as the caller's.
            unsafe { System.realloc(ptr, layout, new_size) }
        }
    }

    #[global_allocator]
    static ALLOCATOR: CountingAllocator = CountingAllocator;

    /// Heap allocations made by `f` on this thread.
    pub fn count<R>(f: impl FnOnce() -> R) -> (R, usize) {
        COUNT.with(|c| c.set(0));
        COUNTING.with(|c| c.set(true));
        let r = f();
        COUNTING.with(|c| c.set(false));
        (r, COUNT.with(Cell::get))
    }
}

use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::nmpc::qp::QpError;
use depthgen_deploy::nmpc::scenario::reference_nodes;
use depthgen_deploy::nmpc::{Nmpc, NmpcError};

fn step_scenario() -> (NmpcConfig, Scenario) {
    (
        NmpcConfig::default(),
        Scenario::from_json(&fixture("step.json"), "step").unwrap(),
    )
}

#[test]
fn control_step_allocates_nothing() {
    let (cfg, scenario) = step_scenario();
    let x = scenario.initial_state();
    let mut nmpc = Nmpc::new(cfg.clone(), &x);
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    let u_ref = nmpc.hover_command();
    reference_nodes(&scenario.reference, 0.0, cfg.dt_s, &mut x_ref);
    // The first steps saturate rotors (active constraints): the worst case for the QP.
    for _ in 0..5 {
        let (result, allocations) = allocations::count(|| nmpc.step(&x, &x_ref, &u_ref));
        let info = result.unwrap();
        assert_eq!(
            allocations, 0,
            "a control step allocated ({} active constraints)",
            info.active_constraints
        );
    }
    // With obstacles the collision term runs too: still no allocation, in set_obstacles or step.
    let pole = Scenario::from_json(&fixture("pole.json"), "pole").unwrap();
    let patches = pole.obstacle_patches();
    for _ in 0..3 {
        let (result, allocations) = allocations::count(|| {
            nmpc.set_obstacles(&patches)?;
            nmpc.step(&x, &x_ref, &u_ref)
        });
        result.unwrap();
        assert_eq!(allocations, 0, "a control step with obstacles allocated");
    }
    assert!(nmpc.collision_probabilities().iter().any(|&c| c > 0.0));
}

#[test]
fn non_finite_state_or_reference_is_an_error_with_hover_fallback() {
    let (cfg, scenario) = step_scenario();
    let x = scenario.initial_state();
    let mut nmpc = Nmpc::new(cfg.clone(), &x);
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    reference_nodes(&scenario.reference, 0.0, cfg.dt_s, &mut x_ref);
    let u_ref = nmpc.hover_command();
    let mut bad = x;
    bad[4] = f64::NAN;
    assert_eq!(
        nmpc.step(&bad, &x_ref, &u_ref),
        Err(NmpcError::NonFinite { what: "state" })
    );
    let mut bad_ref = x_ref.clone();
    bad_ref[7][0] = f64::INFINITY;
    assert_eq!(
        nmpc.step(&x, &bad_ref, &u_ref),
        Err(NmpcError::NonFinite { what: "reference" })
    );
    let hover = nmpc.hover_command();
    assert!(hover.iter().all(|u| (u - 50f64.sqrt()).abs() < 1e-12));
    // The failed calls left the solver usable.
    assert!(nmpc.step(&x, &x_ref, &u_ref).is_ok());
}

#[test]
fn qp_iteration_cap_is_reported() {
    let (mut cfg, scenario) = step_scenario();
    cfg.qp_max_iterations = 1;
    let x = scenario.initial_state();
    let mut nmpc = Nmpc::new(cfg.clone(), &x);
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    reference_nodes(&scenario.reference, 0.0, cfg.dt_s, &mut x_ref);
    let u_ref = nmpc.hover_command();
    // The step to (2, 1, 1) saturates several rotors: more than one active-set change.
    assert_eq!(
        nmpc.step(&x, &x_ref, &u_ref),
        Err(NmpcError::Qp(QpError::IterationLimit(1)))
    );
}

#[test]
fn scenario_errors_name_the_key() {
    let text = fixture("step.json");
    let unknown = text.replacen("\"steps\"", "\"stpes\"", 1);
    let e = Scenario::from_json(&unknown, "s.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("stpes") && e.contains("s.json"), "{e}");
    let missing = r#"{"name":"a","steps":3,"x0":{"p":[0,0,0],"v":[0,0,0],"q":[1,0,0,0],"w":[0,0,0]},"reference":{"kind":"ramp","p0":[0,0,0]}}"#;
    let e = Scenario::from_json(missing, "m.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing field `v`"), "{e}");
    let bad_q = missing
        .replace("\"q\":[1,0,0,0]", "\"q\":[1,0.1,0,0]")
        .replace("\"p0\":[0,0,0]", "\"p0\":[0,0,0],\"v\":[1,0,0]");
    let e = Scenario::from_json(&bad_q, "q.json")
        .unwrap_err()
        .to_string();
    assert!(e.contains("unit quaternion"), "{e}");
    let kind = missing.replace("ramp", "spiral");
    assert!(
        Scenario::from_json(&kind, "k.json")
            .unwrap_err()
            .to_string()
            .contains("spiral")
    );
}

/// Scenarios made with shared/anchors/nmpc/reference.py (acados) beyond the shared two.
#[test]
fn circle_waypoints_and_tilted_start_match_acados() {
    for name in ["circle", "waypoints", "tilted"] {
        matches_acados(name);
    }
}

/// The wall 4 m ahead of a drone at 2 m/s, the goal 2 m behind it (fixture `wall.json`): with
/// no way round, the bounded cost alone lets the position error push the drone slowly into the
/// wall (front at 4.16 m with the default Q_c); the soft constraint c_i <= 0.05 keeps the front
/// clear, and the tracking-only NMPC flies through the plane x = 4.
#[test]
fn collision_term_keeps_clear_of_a_wall_the_baseline_hits() {
    let scenario = Scenario::from_json(&fixture("wall.json"), "wall").unwrap();
    let radius = 0.3;
    let front = |rows: &[depthgen_deploy::nmpc::scenario::Row]| {
        rows.iter().map(|r| r.x[0]).fold(f64::MIN, f64::max) + radius
    };
    let mut baseline = NmpcConfig::default();
    baseline.collision.weight = 0.0;
    let rows = run(&baseline, &scenario).unwrap();
    assert!(
        front(&rows) > 4.0,
        "baseline front reached {}",
        front(&rows)
    );
    let mut soft = NmpcConfig::default();
    soft.collision.mode = CollisionMode::SoftConstraint {
        bound: 0.05,
        l2: 1e5,
        l1: 1e3,
    };
    let rows = run(&soft, &scenario).unwrap();
    let reached = front(&rows);
    eprintln!("with the collision term the front reached x = {reached:.3} m (wall at 4 m)");
    assert!(reached < 4.0, "front reached {reached}");
    assert!(rows.iter().all(|r| r.x.iter().all(|v| v.is_finite())));
    // The drone braked: it ends slow, and c along the horizon stayed bounded.
    let last = rows.last().unwrap();
    assert!(last.x[3].abs() < 0.5, "final speed {}", last.x[3]);
}

/// A pole of 0.3 m radius 4 m ahead, just off the straight reference (fixture `pole.json`): the
/// collision term steers round it and reaches the goal; the baseline flies into it.
#[test]
fn collision_term_steers_round_a_pole() {
    let scenario = Scenario::from_json(&fixture("pole.json"), "pole").unwrap();
    let clearance = |rows: &[depthgen_deploy::nmpc::scenario::Row]| {
        rows.iter()
            .map(|r| (r.x[0] - 4.0).hypot(r.x[1] - 0.1) - 0.3)
            .fold(f64::MAX, f64::min)
    };
    let mut baseline = NmpcConfig::default();
    baseline.collision.weight = 0.0;
    let rows = run(&baseline, &scenario).unwrap();
    assert!(
        clearance(&rows) < 0.3,
        "baseline clearance {}",
        clearance(&rows)
    );
    let rows = run(&NmpcConfig::default(), &scenario).unwrap();
    let c = clearance(&rows);
    eprintln!("clearance to the pole with the collision term: {c:.3} m");
    assert!(
        c > 0.3,
        "clearance {c}: the drone's 0.3 m radius touches the pole"
    );
    let last = rows.last().unwrap();
    assert!(
        (last.x[0] - 10.0).abs() < 0.5 && last.x[1].abs() < 0.5,
        "ends at {:?}",
        &last.x.as_slice()[..3]
    );
}

/// Configs are range-checked before any buffer is sized from them; errors name the key.
#[test]
fn invalid_configs_are_named_before_any_work() {
    use depthgen_deploy::nmpc::Nmpc;
    let check = |edit: &dyn Fn(&mut NmpcConfig), needle: &str| {
        let mut cfg = NmpcConfig::default();
        edit(&mut cfg);
        let err = Nmpc::validate(&cfg).expect_err(needle).to_string();
        assert!(err.contains(needle), "{err}");
    };
    assert!(Nmpc::validate(&NmpcConfig::default()).is_ok());
    check(&|c| c.horizon = 0, "horizon");
    check(&|c| c.horizon = 1 << 40, "horizon");
    check(&|c| c.quadrotor.mass_kg = 0.0, "quadrotor");
    check(&|c| c.quadrotor.kf = f64::NAN, "quadrotor");
    check(&|c| c.quadrotor.mass_kg = 5.0, "hover");
    check(&|c| c.collision.model.width_m = -1.0, "collision.model");
    check(&|c| c.collision.weight = f64::INFINITY, "collision.weight");
    check(
        &|c| c.collision.smoothing.depth_m = 0.0,
        "collision.smoothing",
    );
}

/// A reference that steps 3 m sideways (pure world y) while an obstacle is set far ahead, so
/// both obstacle terms are active but c stays near 0: the tracking NMPC slides sideways,
/// outside any forward camera's view; the view term keeps the velocity within its cone by
/// moving forward while it moves across, and without obstacles it changes nothing.
#[test]
fn the_view_term_keeps_a_sideways_move_inside_the_cone() {
    let json = r#"{"name": "side", "steps": 500, "plant_dt": 0.01,
        "x0": {"p": [0, 0, 1.5], "v": [0, 0, 0], "q": [1, 0, 0, 0], "w": [0, 0, 0]},
        "reference": {"kind": "waypoints", "t": [0, 2], "p": [[0, 0, 1.5], [0, 3, 1.5]]},
        "obstacles": [{"kind": "patch", "p": [40.0, 0.0, 1.5], "half_x_m": 0.3, "half_y_m": 0.3}]}"#;
    let scenario = Scenario::from_json(json, "side.json").unwrap();
    // The worst excess of the lateral speed over tan(alpha) times the forward speed.
    let excess = |rows: &[depthgen_deploy::nmpc::scenario::Row], tan_alpha: f64| {
        rows.iter()
            .map(|r| r.x[4].abs() - tan_alpha * r.x[3])
            .fold(f64::MIN, f64::max)
    };
    let mut off = NmpcConfig::default();
    off.view.weight = 0.0;
    let on = NmpcConfig::default();
    assert!(on.view.weight > 0.0, "the view term is on by default");
    let tan_alpha = on.view.half_angle_deg.to_radians().tan();
    let free = excess(&run(&off, &scenario).unwrap(), tan_alpha);
    let rows = run(&on, &scenario).unwrap();
    let kept = excess(&rows, tan_alpha);
    eprintln!("lateral speed beyond the cone: {free:.3} m/s without the view term, {kept:.3} with");
    assert!(free > 1.0, "the tracking NMPC slides sideways: {free}");
    assert!(
        kept < 0.5 * free,
        "with the view term: {kept} against {free}"
    );
    let last = rows.last().unwrap();
    assert!(last.x.iter().all(|v| v.is_finite()));
    eprintln!(
        "after 5 s: y = {:.3} m (the reference 3 m across after 2 s)",
        last.x[1]
    );
    // Slower across (it must move forward to move across), but two thirds of the way in 5 s.
    assert!(last.x[1] > 2.0, "still gets across: y = {}", last.x[1]);
    // Without obstacles the view term is inactive: the same trajectory to the bit.
    let mut bare = scenario.clone();
    bare.obstacles.clear();
    let a = run(&off, &bare).unwrap();
    let b = run(&on, &bare).unwrap();
    assert!(a.iter().zip(&b).all(|(a, b)| a.x == b.x && a.u == b.u));
}

/// A line that passes 0.25 m from the side of a pole's patch (c off, so only the clearance
/// term sees it): the tracking NMPC grazes it, the clearance term moves the drone's centre
/// more than 0.1 m further off and still reaches the end; with the pole more than
/// R + 30 s away the term adds nothing, to the bit.
#[test]
fn the_clearance_term_keeps_the_drone_off_a_pole_beside_the_line() {
    use depthgen_deploy::collision::smooth::WorldPatch;
    use depthgen_deploy::collision::view::horizontal_heading;
    // The line along world x at 2 m/s, a 0.4 m wide pole's patch `y` m to its left.
    let pass = |y: f64| {
        let json = format!(
            r#"{{"name": "pass", "steps": 400, "plant_dt": 0.01,
            "x0": {{"p": [0, 0, 1.5], "v": [0, 0, 0], "q": [1, 0, 0, 0], "w": [0, 0, 0]}},
            "reference": {{"kind": "waypoints", "t": [0, 3], "p": [[0, 0, 1.5], [6, 0, 1.5]]}},
            "obstacles": [{{"kind": "patch", "p": [3.0, {y}, 1.5], "half_x_m": 0.2, "half_y_m": 1.0}}]}}"#
        );
        Scenario::from_json(&json, "pass.json").unwrap()
    };
    let scenario = pass(0.45);
    let pole = WorldPatch {
        centre_in_world: [3.0, 0.45, 1.5],
        half_x_m: 0.2,
        half_y_m: 1.0,
    };
    let mut off = NmpcConfig::default();
    off.collision.weight = 0.0;
    off.view.weight = 0.0;
    off.clearance.weight = 0.0;
    let mut on = off.clone();
    on.clearance.weight = 1e3;
    on.clearance.radius_m = 0.5;
    let nearest = |cfg: &NmpcConfig, rows: &[depthgen_deploy::nmpc::scenario::Row]| {
        rows.iter()
            .map(|r| {
                let h = horizontal_heading(&[r.x[6], r.x[7], r.x[8], r.x[9]]);
                cfg.clearance
                    .distance(&pole.into(), &[r.x[0], r.x[1], r.x[2]], h)
                    .0
            })
            .fold(f64::INFINITY, f64::min)
    };
    let grazing = nearest(&on, &run(&off, &scenario).unwrap());
    let rows = run(&on, &scenario).unwrap();
    let kept = nearest(&on, &rows);
    eprintln!("nearest the pole's box: {grazing:.3} m tracking only, {kept:.3} m with clearance");
    assert!(
        grazing < 0.3,
        "the line passes 0.25 m from the box: {grazing}"
    );
    // Against the line's pull (Q_p = 200 on y) Q_d = 1e3 holds about 0.12 m inside R.
    assert!(
        kept > grazing + 0.1,
        "the clearance term keeps its distance: {kept} against {grazing}"
    );
    let last = rows.last().unwrap();
    assert!(
        (last.x[0] - 6.0).abs() < 0.3 && last.x[1].abs() < 0.2,
        "still reaches the end of the line: {:?}",
        &last.x.as_slice()[..3]
    );
    // Far away (the box 2.8 m off the line, beyond R + 30 s = 2 m): the same trajectory.
    let far = pass(3.0);
    let a = run(&off, &far).unwrap();
    let b = run(&on, &far).unwrap();
    assert!(a.iter().zip(&b).all(|(a, b)| a.x == b.x && a.u == b.u));
}
