//! The deployment runtime: protocol round trips and refusals, the controller's fallbacks, and
//! the cfmpc process over UDP on loopback giving bit-identical commands to the in-process
//! controller in a closed loop (the quadrotor model as the plant, a wall seen through grids).

use std::time::Duration;

use depthgen_deploy::collision::clearance::ClearanceBox;
use depthgen_deploy::collision::smooth::camera_pose;
use depthgen_deploy::nmpc::model::{Input, State, rk4};
use depthgen_deploy::runtime::client::CfmpcClient;
use depthgen_deploy::runtime::escape::EscapeConfig;
use depthgen_deploy::runtime::planner::PlannerConfig;
use depthgen_deploy::runtime::protocol::{
    self, CommandMsg, GridMsg, Message, MissionMsg, ProtocolError, StateMsg, TrajectoryMsg, status,
};
use depthgen_deploy::runtime::{Controller, ControllerConfig, ReferenceGovernor, line_reference};
use proptest::prelude::*;

fn state_msg(x: &State) -> StateMsg {
    StateMsg {
        p: std::array::from_fn(|i| x[i]),
        v: std::array::from_fn(|i| x[3 + i]),
        q: std::array::from_fn(|i| x[6 + i]),
        w: std::array::from_fn(|i| x[10 + i]),
    }
}

fn hover_at(p: [f64; 3]) -> State {
    let mut x = State::zeros();
    x.fixed_rows_mut::<3>(0).copy_from_slice(&p);
    x[6] = 1.0;
    x
}

/// The grid a camera at `x` sees of a wall filling the view at x = `wall_x` (level flight).
fn wall_grid(cfg: &ControllerConfig, x: &State, wall_x: f64) -> GridMsg {
    let q = [x[6], x[7], x[8], x[9]];
    let (pc, qc) = camera_pose([x[0], x[1], x[2]], q, &cfg.nmpc.collision.mount);
    let d = (wall_x - pc[0]).clamp(0.05, 10.0) as f32;
    GridMsg {
        camera_in_world: pc,
        world_from_camera: qc,
        rows: 4,
        cols: 7,
        depth_m: vec![d; 28],
    }
}

fn round_trip(m: &Message) -> Message {
    let mut buf = Vec::new();
    protocol::encode(7, 123_456_789, m, &mut buf);
    let (h, back) = protocol::decode(&buf).unwrap();
    assert_eq!((h.seq, h.stamp_ns, h.kind), (7, 123_456_789, m.kind()));
    back
}

#[test]
fn every_message_round_trips_with_the_documented_sizes() {
    let x = hover_at([1.0, -2.0, 1.5]);
    let cfg = ControllerConfig::default();
    let messages = [
        (Message::State(state_msg(&x)), 128),
        (Message::Grid(wall_grid(&cfg, &x, 4.0)), 200),
        (
            Message::Mission(MissionMsg {
                start: [0.0, 0.0, 1.5],
                goal: [20.0, 1.0, 1.5],
                speed_mps: 2.0,
                hold_s: 0.5,
            }),
            88,
        ),
        (
            Message::Trajectory(TrajectoryMsg {
                dt_s: 0.1,
                points: vec![([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]); 3],
            }),
            40 + 48 * 3,
        ),
        (
            Message::Command(CommandMsg {
                rotor_krpm: [7.0, 7.1, 7.2, 7.3],
                status: status::SOLVED | status::NO_PERCEPTION,
                qp_iterations: 12,
                solve_us: 420.5,
                collision_probability: 0.25,
                obstacles: 28,
            }),
            80,
        ),
        (Message::Probe, 24),
        (Message::ProbeReply("{\"protocol\":1}".into()), 24 + 14),
    ];
    for (m, size) in &messages {
        let mut buf = Vec::new();
        protocol::encode(1, 0, m, &mut buf);
        assert_eq!(buf.len(), *size, "{:?}", m.kind());
        assert_eq!(&round_trip(m), m);
    }
}

#[test]
fn malformed_datagrams_are_refused_by_reason() {
    let x = hover_at([0.0, 0.0, 1.0]);
    let mut buf = Vec::new();
    protocol::encode(1, 0, &Message::State(state_msg(&x)), &mut buf);
    assert_eq!(protocol::decode(&buf[..10]), Err(ProtocolError::Short(10)));
    let mut bad = buf.clone();
    bad[0] = b'X';
    assert!(matches!(
        protocol::decode(&bad),
        Err(ProtocolError::Magic(_))
    ));
    let mut bad = buf.clone();
    bad[4] = 2;
    assert_eq!(protocol::decode(&bad), Err(ProtocolError::Version(2)));
    let mut bad = buf.clone();
    bad[6] = 99;
    assert_eq!(protocol::decode(&bad), Err(ProtocolError::Kind(99)));
    assert!(matches!(
        protocol::decode(&buf[..buf.len() - 8]),
        Err(ProtocolError::Length {
            got: 96,
            expected: 104,
            ..
        })
    ));
    let cfg = ControllerConfig::default();
    let mut grid = wall_grid(&cfg, &x, 3.0);
    grid.depth_m[5] = f32::NAN;
    protocol::encode(2, 0, &Message::Grid(grid), &mut buf);
    let e = protocol::decode(&buf).unwrap_err();
    assert!(e.to_string().contains("cell 5"), "{e}");
}

proptest! {
    /// No byte string panics the decoder; a valid header over random bytes is refused or decoded.
    #[test]
    fn decoding_arbitrary_bytes_never_panics(body in proptest::collection::vec(any::<u8>(), 0..400), kind in 0u16..10) {
        let mut bytes = b"CFMP".to_vec();
        bytes.extend_from_slice(&1u16.to_le_bytes());
        bytes.extend_from_slice(&kind.to_le_bytes());
        bytes.extend_from_slice(&[0; 16]);
        bytes.extend_from_slice(&body);
        let _ = protocol::decode(&bytes);
        let _ = protocol::decode(&body);
    }
}

#[test]
fn the_line_reference_holds_moves_and_stops() {
    let m = MissionMsg {
        start: [0.0, 0.0, 1.5],
        goal: [10.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.5,
    };
    assert_eq!(line_reference(&m, 0.2), (m.start, [0.0; 3]));
    let (p, v) = line_reference(&m, 2.5);
    assert!((p[0] - 4.0).abs() < 1e-12 && v == [2.0, 0.0, 0.0]);
    assert_eq!(line_reference(&m, 60.0), (m.goal, [0.0; 3]));
}

#[test]
fn the_governed_mission_clock_waits_for_a_held_back_drone() {
    let m = MissionMsg {
        start: [0.0, 0.0, 1.5],
        goal: [20.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.5,
    };
    let ms = 10_000_000u64;
    // Off: the mission time is the time since the start, whatever the drone does.
    let mut off = ReferenceGovernor::new(0.0);
    assert_eq!(off.advance(&m, 0, 300 * ms, m.start), 3.0);
    // A mission at speed 0 never moves: the clock is the time since its start, finite.
    let still = MissionMsg {
        speed_mps: 0.0,
        ..m
    };
    let mut g = ReferenceGovernor::new(0.5);
    assert_eq!(g.advance(&still, 0, 0, m.start), 0.0);
    assert_eq!(g.advance(&still, 0, 300 * ms, m.start), 3.0);
    // A drone that tracks the reference exactly is never held back.
    let mut g = ReferenceGovernor::new(0.5);
    for k in 0..=300u64 {
        let t = k as f64 * 0.01;
        let (p, _) = line_reference(&m, t);
        assert!((g.advance(&m, 0, k * ms, p) - t).abs() < 1e-9, "step {k}");
    }
    // A drone stopped at x = 4 m (mission time 2.5 s): the clock stops at hold + 4 / 2 + lead
    // = 3.0 s, the reference 1 m (0.5 s x 2 m/s) ahead of it, and never runs backwards.
    let mut g = ReferenceGovernor::new(0.5);
    let stopped = [4.0, 0.3, 1.5];
    let mut t = 0.0;
    for k in 0..=800u64 {
        let p = if k <= 250 {
            line_reference(&m, k as f64 * 0.01).0
        } else {
            stopped
        };
        t = g.advance(&m, 0, k * ms, p);
    }
    assert!((t - 3.0).abs() < 1e-9, "{t}");
    let (p_ref, _) = line_reference(&m, t);
    assert!((p_ref[0] - 5.0).abs() < 1e-9);
    assert_eq!(g.advance(&m, 0, 801 * ms, [1.0, 0.0, 1.5]), t);
    // Released, it runs on at the mission's rate (no jump to the wall-clock time).
    let t2 = g.advance(&m, 0, 811 * ms, [8.0, 0.0, 1.5]);
    assert!((t2 - (t + 0.1)).abs() < 1e-9, "{t2}");
}

#[test]
fn the_controller_falls_back_to_hover_and_flags_why() {
    let cfg = ControllerConfig::default();
    let hover = cfg.nmpc.quadrotor.hover_krpm();
    let x = hover_at([0.0, 0.0, 1.5]);
    let mut c = Controller::new(cfg.clone(), &x).unwrap();
    // No mission yet: hover, flagged.
    let cmd = c.on_state(0, &state_msg(&x));
    assert_eq!(cmd.rotor_krpm, [hover; 4]);
    assert_eq!(cmd.status, status::NO_REFERENCE | status::NO_PERCEPTION);
    c.set_mission(
        0,
        MissionMsg {
            start: [0.0, 0.0, 1.5],
            goal: [10.0, 0.0, 1.5],
            speed_mps: 2.0,
            hold_s: 0.0,
        },
    );
    let cmd = c.on_state(10_000_000, &state_msg(&x));
    assert_eq!(cmd.status, status::SOLVED | status::NO_PERCEPTION);
    // A grid: 28 patches, no flag while fresh.
    c.on_grid(20_000_000, &wall_grid(&cfg, &x, 3.0)).unwrap();
    let cmd = c.on_state(30_000_000, &state_msg(&x));
    assert_eq!(cmd.status, status::SOLVED);
    assert_eq!(cmd.obstacles, 28);
    assert!(cmd.collision_probability > 0.0);
    // Stale perception: no collision term, flagged.
    let late = 20_000_000 + (cfg.perception_timeout_s * 1e9) as u64 + 1_000_000;
    let cmd = c.on_state(late, &state_msg(&x));
    assert_eq!(cmd.status, status::SOLVED | status::PERCEPTION_STALE);
    assert_eq!(cmd.obstacles, 0);
    assert!(c.nmpc().obstacles().is_empty());
    // NaN in the state: hover.
    let mut nan = state_msg(&x);
    nan.v[1] = f64::NAN;
    let cmd = c.on_state(late + 10_000_000, &nan);
    assert_eq!(cmd.rotor_krpm, [hover; 4]);
    assert_ne!(cmd.status & status::INVALID_STATE, 0);
    assert_ne!(cmd.status & status::HOVER_FALLBACK, 0);
    // A grid of the wrong size is an error, not a panic.
    let mut g = wall_grid(&cfg, &x, 3.0);
    g.rows = 2;
    g.depth_m.truncate(14);
    assert!(c.on_grid(late, &g).is_err());
    // Stale state (cfmpc's timer): hover.
    assert_eq!(c.stale_state_command().rotor_krpm, [hover; 4]);
}

/// The closed loop through a cfmpc process (`launcher binary`) equals the in-process controller
/// step for step, bit for bit; the wall ahead makes the collision term work.
/// `tolerance_krpm` 0: bit for bit (the same build); a cross build may differ in the last bits
/// of libm's exp and log (glibc picks FMA variants on x86_64).
fn closed_loop_through_cfmpc_equals_in_process(
    cfg: ControllerConfig,
    launcher: Option<&std::path::Path>,
    binary: &std::path::Path,
    tolerance_krpm: f64,
) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("cfmpc.json");
    std::fs::write(&config, serde_json::to_string(&cfg).unwrap()).unwrap();
    let mut remote =
        CfmpcClient::spawn_via(launcher, binary, &config, Duration::from_secs(30)).unwrap();
    let probe = remote.probe().unwrap();
    let probe: serde_json::Value = serde_json::from_str(&probe).unwrap();
    assert_eq!(probe["protocol"], 1);
    assert_eq!(probe["config"]["nmpc"]["horizon"], cfg.nmpc.horizon);

    let start = [0.0, 0.0, 1.5];
    let mission = MissionMsg {
        start,
        goal: [12.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.5,
    };
    let mut x = hover_at(start);
    let mut local = Controller::new(cfg.clone(), &x).unwrap();
    local.set_mission(0, mission);
    remote.mission(0, mission).unwrap();
    let wall_x = 5.0;
    let (mut max_c, mut min_gap, mut worst) = (0.0f32, f64::INFINITY, 0.0f64);
    for step in 0..300u64 {
        let stamp = step * 10_000_000;
        if step % 3 == 0 {
            let g = wall_grid(&cfg, &x, wall_x);
            local.on_grid(stamp, &g).unwrap();
            remote.grid(stamp, &g).unwrap();
        }
        let s = state_msg(&x);
        let a = local.on_state(stamp, &s);
        let b = remote.state(stamp, &s).unwrap();
        let diff = (0..4)
            .map(|i| (a.rotor_krpm[i] - b.rotor_krpm[i]).abs())
            .fold(0.0, f64::max);
        worst = worst.max(diff);
        if tolerance_krpm == 0.0 {
            assert_eq!(a.rotor_krpm, b.rotor_krpm, "step {step}");
            assert_eq!(
                (a.qp_iterations, a.collision_probability),
                (b.qp_iterations, b.collision_probability),
                "step {step}"
            );
        } else {
            assert!(
                diff <= tolerance_krpm,
                "step {step}: commands differ by {diff} krpm"
            );
        }
        assert_eq!(
            (a.status, a.obstacles),
            (b.status, b.obstacles),
            "step {step}"
        );
        max_c = max_c.max(b.collision_probability);
        let u = Input::from_column_slice(&b.rotor_krpm);
        x = rk4(&cfg.nmpc.quadrotor, &x, &u, 0.01);
        min_gap = min_gap.min(wall_x - x[0]);
    }
    assert!(
        max_c > 0.05,
        "the wall entered the collision term (max c {max_c})"
    );
    assert!(
        min_gap > 0.3,
        "the drone kept clear of the wall ({min_gap} m)"
    );
    worst
}

#[test]
fn cfmpc_over_udp_on_loopback_equals_the_in_process_controller() {
    let worst = closed_loop_through_cfmpc_equals_in_process(
        ControllerConfig::default(),
        None,
        std::path::Path::new(env!("CARGO_BIN_EXE_cfmpc")),
        0.0,
    );
    assert_eq!(worst, 0.0);
    // With the escape direction on (a wall filling the view: it steers to the freest heading).
    let escape = ControllerConfig {
        escape: EscapeConfig::on(),
        ..ControllerConfig::default()
    };
    let worst = closed_loop_through_cfmpc_equals_in_process(
        escape,
        None,
        std::path::Path::new(env!("CARGO_BIN_EXE_cfmpc")),
        0.0,
    );
    assert_eq!(worst, 0.0);
    // With the gap planner on (its map and path built in the cfmpc process from the grids).
    let planner = ControllerConfig {
        planner: PlannerConfig::on(),
        ..ControllerConfig::default()
    };
    let worst = closed_loop_through_cfmpc_equals_in_process(
        planner,
        None,
        std::path::Path::new(env!("CARGO_BIN_EXE_cfmpc")),
        0.0,
    );
    assert_eq!(worst, 0.0);
    // And with its arcs (which start along the last state's velocity).
    let arcs = ControllerConfig {
        planner: PlannerConfig {
            arcs: true,
            ..PlannerConfig::on()
        },
        ..ControllerConfig::default()
    };
    let worst = closed_loop_through_cfmpc_equals_in_process(
        arcs,
        None,
        std::path::Path::new(env!("CARGO_BIN_EXE_cfmpc")),
        0.0,
    );
    assert_eq!(worst, 0.0);
}

/// A wall 3 m ahead across the view but for its two left columns (world +y): the planner's
/// path and the reference nodes head into the gap, where the line reference runs at the wall.
#[test]
fn the_planner_leads_the_reference_into_the_gap_of_a_wall() {
    let cfg = ControllerConfig {
        planner: PlannerConfig::on(),
        ..ControllerConfig::default()
    };
    let x = hover_at([0.0, 0.0, 1.5]);
    let mut controller = Controller::new(cfg.clone(), &x).unwrap();
    let mission = MissionMsg {
        start: [0.0, 0.0, 1.5],
        goal: [30.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.0,
    };
    controller.set_mission(0, mission);
    let mut grid = wall_grid(&cfg, &x, 3.0);
    for row in 0..4 {
        grid.depth_m[row * 7] = 10.0;
        grid.depth_m[row * 7 + 1] = 10.0;
    }
    controller.on_grid(0, &grid).unwrap();
    let path = controller.planner().path().to_vec();
    assert!(path.len() >= 2, "{path:?}");
    // Through the wall's plane: left of its edge (the two free columns of a 90 deg view start
    // tan(45 deg) x 3 x 3 / 7 = 1.29 m left of the line) by the clearance.
    let w = path
        .windows(2)
        .find(|w| w[0][0] <= 3.0 && w[1][0] > 3.0)
        .expect("crosses x = 3");
    let y = w[0][1] + (3.0 - w[0][0]) / (w[1][0] - w[0][0]) * (w[1][1] - w[0][1]);
    let edge = 3.0 * (f64::from(cfg.camera.width) / 2.0 / cfg.camera.fx) * 3.0 / 7.0;
    assert!(
        y > edge + PlannerConfig::on().clearance_m - 0.15,
        "y {y} against the edge {edge}"
    );
    let _ = controller.on_state(1_000_000, &state_msg(&x));
    let last = controller.reference_nodes().last().unwrap();
    assert!(
        last[1] > 0.5,
        "the last node heads left into the gap: {last:?}"
    );
    // The same wall without the planner: the line reference stays on the line.
    let mut line = Controller::new(ControllerConfig::default(), &x).unwrap();
    line.set_mission(0, mission);
    line.on_grid(0, &grid).unwrap();
    let _ = line.on_state(1_000_000, &state_msg(&x));
    assert!(line.reference_nodes().last().unwrap()[1].abs() < 1e-9);
}

/// The cross-built cfmpc (`make bundle`: CFMPC_CROSS_BIN, run through CFMPC_CROSS_LAUNCHER, e.g.
/// qemu-aarch64) gives the host build's commands bit for bit.
#[test]
#[ignore = "needs a cross-built cfmpc: run by `make bundle`"]
fn cross_built_cfmpc_equals_the_host_controller() {
    let binary =
        std::env::var_os("CFMPC_CROSS_BIN").expect("CFMPC_CROSS_BIN: the cross-built cfmpc");
    let launcher = std::env::var_os("CFMPC_CROSS_LAUNCHER");
    let worst = closed_loop_through_cfmpc_equals_in_process(
        ControllerConfig::default(),
        launcher.as_deref().map(std::path::Path::new),
        std::path::Path::new(&binary),
        1e-6,
    );
    println!("cross-built cfmpc: largest command difference {worst:e} krpm over 300 steps");
}

#[test]
fn cfmpc_sends_flagged_hover_when_states_stop() {
    let cfg = ControllerConfig {
        state_timeout_s: 0.05,
        ..ControllerConfig::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("cfmpc.json");
    std::fs::write(&config, serde_json::to_string(&cfg).unwrap()).unwrap();
    let mut client = CfmpcClient::spawn(
        std::path::Path::new(env!("CARGO_BIN_EXE_cfmpc")),
        &config,
        Duration::from_secs(10),
    )
    .unwrap();
    let x = hover_at([0.0, 0.0, 1.5]);
    let first = client.state(0, &state_msg(&x)).unwrap();
    assert_ne!(first.status & status::NO_REFERENCE, 0);
    let stale = client.next_command().unwrap();
    assert_eq!(
        stale.status,
        status::STALE_STATE | status::HOVER_FALLBACK,
        "no state for longer than the timeout"
    );
    assert_eq!(stale.rotor_krpm, [cfg.nmpc.quadrotor.hover_krpm(); 4]);
}

/// Whether process `pid` is gone (or a zombie waiting for a reaper that never comes).
fn process_is_gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
    }
}

#[test]
fn a_spawned_cfmpc_that_never_answers_is_killed_with_what_it_forked() {
    let dir = tempfile::tempdir().unwrap();
    let pid_file = dir.path().join("grandchild.pid");
    let script = dir.path().join("cfmpc");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\nsleep 600 &\necho $! > {}.tmp\nmv {0}.tmp {0}\nexec sleep 600\n",
            pid_file.display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt as _;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let config = dir.path().join("cfmpc.json");
    std::fs::write(&config, "{}").unwrap();
    let err = CfmpcClient::spawn(&script, &config, Duration::from_millis(500)).unwrap_err();
    assert!(err.to_string().contains("killed"), "{err}");
    let pid: u32 = std::fs::read_to_string(&pid_file)
        .unwrap()
        .trim()
        .parse()
        .unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    while !process_is_gone(pid) && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(20));
    }
    assert!(
        process_is_gone(pid),
        "the forked sleep {pid} outlived cfmpc"
    );
}

/// A config key's name and a change that puts it out of range.
type Spoil = (&'static str, fn(&mut ControllerConfig));

#[test]
fn controller_config_refuses_each_key_out_of_range_by_name() {
    let x = hover_at([0.0, 0.0, 1.5]);
    let bad: [Spoil; 15] = [
        ("escape.open_m", |c| c.escape.open_m = -1.0),
        ("speed_bound_ratio", |c| c.speed_bound_ratio = -0.5),
        ("speed_bound_ratio", |c| c.speed_bound_ratio = f64::NAN),
        ("clearance_memory_s", |c| c.clearance_memory_s = -1.0),
        ("clearance_merge_m", |c| c.clearance_merge_m = f64::NAN),
        ("clearance_merge_m", |c| c.clearance_merge_m = 2.5),
        ("clearance.radius_m", |c| c.nmpc.clearance.radius_m = 0.0),
        ("state_timeout_s", |c| c.state_timeout_s = 1e300),
        ("state_timeout_s", |c| c.state_timeout_s = 1e-300),
        ("perception_timeout_s", |c| {
            c.perception_timeout_s = f64::NAN;
        }),
        ("memory_range_m", |c| c.memory_range_m = -1.0),
        ("camera width x height", |c| c.camera.width = u32::MAX),
        ("camera width x height", |c| c.camera.height = 0),
        ("camera fx, fy", |c| c.camera.fx = 1e-300),
        ("camera cx, cy", |c| c.camera.cy = f64::INFINITY),
    ];
    for (key, spoil) in bad {
        let mut cfg = ControllerConfig::default();
        spoil(&mut cfg);
        let err = Controller::new(cfg, &x).err().map(|e| e.to_string());
        assert!(
            err.as_deref().is_some_and(|e| e.contains(key)),
            "{key}: {err:?}"
        );
    }
    assert!(Controller::new(ControllerConfig::default(), &x).is_ok());
}

#[test]
fn cfmpc_refuses_a_nan_idle_time_naming_the_flag() {
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--exit-when-idle", "NaN"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--exit-when-idle"));
}

#[test]
fn cfmpc_refuses_a_config_that_is_not_an_object() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cfmpc.json");
    std::fs::write(&path, "[]").unwrap();
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_cfmpc"))
        .args(["--config", path.to_str().unwrap(), "--print-config"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("cfmpc.json") && err.contains("JSON object"),
        "{err}"
    );
}

/// `velocity` yaw on hand-made velocities: along the mission's heading when slow, toward the
/// horizontal velocity when fast (faded in between), never more than 60 deg off the line.
#[test]
fn velocity_yaw_turns_toward_the_motion_within_sixty_degrees() {
    use depthgen_deploy::runtime::ReferenceYaw;
    let yaw_of = |q: [f64; 4]| {
        assert!(q[1] == 0.0 && q[2] == 0.0, "level: {q:?}");
        assert!(((q[0] * q[0] + q[3] * q[3]) - 1.0).abs() < 1e-12);
        (2.0 * q[3].atan2(q[0])).to_degrees()
    };
    let along_x = ([0.0, 0.0, 1.5], [20.0, 0.0, 1.5]);
    let along_y = ([0.0, 0.0, 1.5], [0.0, 20.0, 1.5]);
    let cases = [
        (along_x, [2.0, 0.0, 0.0], 0.0),
        (along_x, [2.0, 2.0, -1.0], 45.0), // the vertical part does not count
        (along_x, [0.0, 2.0, 0.0], 60.0),  // clamped
        (along_x, [-2.0, -0.1, 0.0], -60.0), // backwards: clamped on its side
        (
            along_x,
            [0.3, 0.3, 0.0],
            45.0 * (0.3f64.hypot(0.3) - 0.4) / 0.4,
        ), // barely faded in
        (along_x, [0.0, 0.6, 0.0], 30.0),  // halfway between 0.4 and 0.8 m/s: half of 60
        (along_x, [0.0, 0.2, 0.0], 0.0),   // hovering: the mission's heading
        (along_y, [2.0, 0.0, 0.0], 30.0),  // 90 deg mission, 60 deg turn toward +x
        (along_y, [0.0, f64::NAN, 0.0], 90.0), // a bad velocity turns nothing
    ];
    for ((start, goal), v, want) in cases {
        let got = yaw_of(ReferenceYaw::Velocity.attitude_toward(start, goal, v));
        assert!(
            (got - want).abs() < 1e-9,
            "{v:?}: {got} deg, expected {want}"
        );
    }
    // The other headings ignore the velocity.
    for v in [[0.0, 3.0, 0.0], [1.0, -1.0, 0.0]] {
        assert_eq!(
            yaw_of(ReferenceYaw::WorldX.attitude_toward(along_y.0, along_y.1, v)),
            0.0
        );
        let mission = yaw_of(ReferenceYaw::Mission.attitude_toward(along_y.0, along_y.1, v));
        assert!((mission - 90.0).abs() < 1e-9);
    }
}

/// The lateral slack on hand-made positions: no shift within the slack of the line, beyond it
/// the reference follows the drone to `slack` of it, on either side, for a line in any direction.
#[test]
fn lateral_slack_keeps_the_reference_within_the_slack_of_the_drone() {
    use depthgen_deploy::runtime::lateral_slack_offset;
    let mission = |goal: [f64; 3]| MissionMsg {
        start: [1.0, 5.0, 1.5],
        goal,
        speed_mps: 2.0,
        hold_s: 0.5,
    };
    let along_x = mission([21.0, 5.0, 1.5]);
    let close = |a: [f64; 3], b: [f64; 3]| (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12);
    let cases = [
        ([4.0, 5.3, 1.5], [0.0; 3]),          // within 0.5 m: on the line
        ([4.0, 6.25, 1.0], [0.0, 0.75, 0.0]), // 1.25 m left: 0.75 m, never vertical
        ([4.0, 3.0, 2.0], [0.0, -1.5, 0.0]),  // 2 m right
        ([-3.0, 5.5, 1.5], [0.0; 3]),         // behind the start, on the slack's edge
    ];
    for (p, want) in cases {
        let got = lateral_slack_offset(&along_x, p, 0.5);
        assert!(close(got, want), "{p:?}: {got:?}, expected {want:?}");
    }
    // A diagonal line: the shift is perpendicular to it.
    let diagonal = mission([11.0, 15.0, 1.5]);
    let got = lateral_slack_offset(&diagonal, [1.0, 7.0, 1.5], 0.5);
    let (off, n) = (2.0 / 2f64.sqrt(), [-(0.5f64.sqrt()), 0.5f64.sqrt()]);
    let want = [(off - 0.5) * n[0], (off - 0.5) * n[1], 0.0];
    assert!(close(got, want), "{got:?} vs {want:?}");
    // Off (0), a vertical line or a non-finite position: nothing moves.
    assert_eq!(
        lateral_slack_offset(&along_x, [4.0, 9.0, 1.5], 0.0),
        [0.0; 3]
    );
    assert_eq!(
        lateral_slack_offset(&mission([1.0, 5.0, 5.0]), [4.0, 9.0, 1.5], 0.5),
        [0.0; 3]
    );
    assert_eq!(
        lateral_slack_offset(&along_x, [f64::NAN, 9.0, 1.5], 0.5),
        [0.0; 3]
    );
}

/// The largest speed along any axis the NMPC plans for a drone held at the start of a 2 m/s
/// mission along x while its (ungoverned) reference runs 4 m ahead, with `speed_bound_ratio`.
fn planned_top_speed_behind_the_reference(ratio: f64) -> f64 {
    let cfg = ControllerConfig {
        reference_lead_s: 0.0,
        speed_bound_ratio: ratio,
        ..ControllerConfig::default()
    };
    let start = [0.0, 0.0, 1.5];
    let x = hover_at(start);
    let mut c = Controller::new(cfg, &x).unwrap();
    c.set_mission(
        0,
        MissionMsg {
            start,
            goal: [30.0, 0.0, 1.5],
            speed_mps: 2.0,
            hold_s: 0.0,
        },
    );
    // Nothing within the camera's 10 m: no collision term to slow it.
    let open = wall_grid(&ControllerConfig::default(), &x, 20.0);
    let mut top: f64 = 0.0;
    for step in 0..200u64 {
        if step % 3 == 0 {
            c.on_grid(step * 10_000_000, &open).unwrap();
        }
        c.on_state(step * 10_000_000, &state_msg(&x));
        for node in c.nmpc().predicted_states() {
            top = (3..6).map(|i| node[i].abs()).fold(top, f64::max);
        }
    }
    top
}

#[test]
fn the_speed_bound_keeps_a_drone_behind_its_reference_near_the_mission_speed() {
    let unbounded = planned_top_speed_behind_the_reference(0.0);
    let bounded = planned_top_speed_behind_the_reference(1.25);
    // 4 m behind at 2 m/s: the tracking cost alone plans a catch-up sprint well past 2.5 m/s.
    assert!(unbounded > 3.0, "unbounded {unbounded} m/s");
    assert!(bounded <= 2.5 + 1e-6, "bounded {bounded} m/s");
    assert!(bounded > 2.0, "bounded {bounded} m/s: it still catches up");
}

/// The y the NMPC plans to reach at the horizon's end for a drone hovering at the start of a
/// mission along x, in front of a wall 2 m ahead whose two right-hand columns are open.
fn planned_y_before_a_wall_open_on_the_right(escape: EscapeConfig) -> f64 {
    let cfg = ControllerConfig {
        escape,
        ..ControllerConfig::default()
    };
    let start = [0.0, 0.0, 1.5];
    let x = hover_at(start);
    let mut c = Controller::new(cfg.clone(), &x).unwrap();
    let mission = MissionMsg {
        start,
        goal: [20.0, 0.0, 1.5],
        speed_mps: 2.0,
        hold_s: 0.0,
    };
    c.set_mission(0, mission);
    let mut grid = wall_grid(&cfg, &x, 2.0);
    for (i, d) in grid.depth_m.iter_mut().enumerate() {
        if matches!(i % 7, 4 | 5) {
            *d = 10.0;
        }
    }
    c.on_grid(0, &grid).unwrap();
    for step in 0..20u64 {
        c.on_state(step * 10_000_000, &state_msg(&x));
    }
    c.nmpc().predicted_states().last().unwrap()[1]
}

#[test]
fn the_escape_direction_steers_the_plan_into_the_open_side() {
    let with = planned_y_before_a_wall_open_on_the_right(EscapeConfig::on());
    let without = planned_y_before_a_wall_open_on_the_right(EscapeConfig::default());
    // Right is -y. The target lies 2 m along a heading 16.5-20 deg right (escape.rs tests), so
    // the plan ends right of where the collision term alone takes it.
    assert!(with < without - 0.2, "with {with} m, without {without} m");
    assert!(with < -0.3, "with {with} m");
}

/// The clearance memory keeps a patch that has left the camera's view for the distance term
/// only: c sees the newest frame's patches, the clearance term those plus the one now behind
/// the camera; past `clearance_memory_s` it is gone from both, and with the memory off both
/// terms see the same patches.
#[test]
fn the_clearance_memory_keeps_what_left_the_view_for_the_distance_term_only() {
    use depthgen_deploy::collision::smooth::WorldPatch;
    let pole = |x: f64| WorldPatch {
        centre_in_world: [x, 0.0, 1.5],
        half_x_m: 0.2,
        half_y_m: 1.0,
    };
    let mut cfg = ControllerConfig {
        clearance_memory_s: 0.5,
        ..ControllerConfig::default()
    };
    cfg.nmpc.clearance.weight = 1e3;
    let mount = cfg.nmpc.collision.mount;
    let frame = |c: &mut Controller, ns: u64, body_x: f64, seen: WorldPatch| {
        let (pc, qc) = camera_pose([body_x, 0.0, 1.5], [1.0, 0.0, 0.0, 0.0], &mount);
        c.on_patches(ns, pc, qc, vec![seen]).unwrap();
    };
    let mut c = Controller::new(cfg.clone(), &hover_at([0.0, 0.0, 1.5])).unwrap();
    frame(&mut c, 0, 0.0, pole(2.0));
    // 0.3 s later the drone is past the first pole (1 m behind the camera), a second ahead.
    frame(&mut c, 300_000_000, 3.0, pole(5.0));
    assert_eq!(c.nmpc().obstacles(), &[pole(5.0)]);
    assert_eq!(
        c.nmpc().clearance_obstacles(),
        &[pole(5.0).into(), pole(2.0).into()]
    );
    // 0.6 s after the first frame it is forgotten.
    frame(&mut c, 600_000_000, 3.2, pole(5.0));
    assert_eq!(c.nmpc().clearance_obstacles(), &[pole(5.0).into()]);
    // Memory off: the clearance term sees c's patches.
    cfg.clearance_memory_s = 0.0;
    let mut c = Controller::new(cfg, &hover_at([0.0, 0.0, 1.5])).unwrap();
    frame(&mut c, 0, 0.0, pole(2.0));
    frame(&mut c, 300_000_000, 3.0, pole(5.0));
    let boxes: Vec<ClearanceBox> = c.nmpc().obstacles().iter().map(|&p| p.into()).collect();
    assert_eq!(c.nmpc().clearance_obstacles(), &boxes[..]);
}

/// Ten frames that saw the same pole a little apart leave ten copies in the clearance memory;
/// merged per 0.5 m voxel they are one box, the newest frame's patch untouched, and that box is
/// nowhere farther from the drone than the nearest copy (at any heading).
#[test]
fn the_clearance_memory_merges_the_copies_of_a_pole_into_one_box_that_is_never_farther() {
    use depthgen_deploy::collision::clearance::ClearanceCost;
    use depthgen_deploy::collision::smooth::WorldPatch;
    let pole = |x: f64, y: f64| WorldPatch {
        centre_in_world: [x, y, 1.5],
        half_x_m: 0.15,
        half_y_m: 1.0,
    };
    let mount = ControllerConfig::default().nmpc.collision.mount;
    let fly_past = |merge_m: f64| {
        let mut cfg = ControllerConfig {
            clearance_memory_s: 0.5,
            clearance_merge_m: merge_m,
            ..ControllerConfig::default()
        };
        cfg.nmpc.clearance.weight = 1e3;
        let mut c = Controller::new(cfg, &hover_at([0.0, 0.0, 1.5])).unwrap();
        for i in 0..10u32 {
            let (pc, qc) = camera_pose([0.0, 0.0, 1.5], [1.0, 0.0, 0.0, 0.0], &mount);
            let seen = pole(2.1 + 0.02 * f64::from(i), 0.1 + 0.01 * f64::from(i));
            c.on_patches(u64::from(i) * 33_000_000, pc, qc, vec![seen])
                .unwrap();
        }
        // Past the pole: it is behind the camera, a new one ahead.
        let (pc, qc) = camera_pose([3.0, 0.0, 1.5], [1.0, 0.0, 0.0, 0.0], &mount);
        c.on_patches(400_000_000, pc, qc, vec![pole(5.0, 0.0)])
            .unwrap();
        c.nmpc().clearance_obstacles().to_vec()
    };
    let raw = fly_past(0.0);
    let merged = fly_past(0.5);
    assert_eq!(raw.len(), 11);
    assert_eq!(merged.len(), 2);
    assert_eq!(merged[0], pole(5.0, 0.0).into());
    let cost = ClearanceCost::default();
    for p in [
        [3.0, 0.0, 1.5],
        [2.2, 0.6, 1.5],
        [1.5, -0.2, 2.0],
        [2.3, 0.2, 1.5],
    ] {
        for yaw in [0.0f64, 0.7, 1.6, -2.4] {
            let h = [yaw.cos(), yaw.sin()];
            let nearest = |boxes: &[ClearanceBox]| {
                boxes[1..]
                    .iter()
                    .map(|b| cost.distance(b, &p, h).0)
                    .fold(f64::INFINITY, f64::min)
            };
            assert!(nearest(&merged) <= nearest(&raw) + 1e-12, "{p:?} {yaw}");
        }
    }
}

/// The nearest obstacle's distance ahead of the camera after a wall at `first_x` and, 100 ms
/// later, one at `second_x`, with the grid's rise limit at `rate_mps`.
fn wall_ahead_after(first_x: f64, second_x: f64, rate_mps: f64) -> f64 {
    let cfg = ControllerConfig {
        grid_rise_mps: rate_mps,
        ..ControllerConfig::default()
    };
    let x = hover_at([0.0, 0.0, 1.5]);
    let mut c = Controller::new(cfg.clone(), &x).unwrap();
    c.on_grid(1_000_000_000, &wall_grid(&cfg, &x, first_x))
        .unwrap();
    let second = wall_grid(&cfg, &x, second_x);
    c.on_grid(1_100_000_000, &second).unwrap();
    c.nmpc()
        .obstacles()
        .iter()
        .map(|p| p.centre_in_world[0] - second.camera_in_world[0])
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn the_grid_rise_limit_holds_a_wall_read_far_for_a_frame_and_is_off_by_default() {
    let close = |a: f64, b: f64| (a - b).abs() < 1e-6;
    // Off: the far frame is what counts.
    let off = wall_ahead_after(2.0, 8.0, 0.0);
    assert!(close(off, wall_ahead_after(8.0, 8.0, 0.0)), "{off}");
    // 4 m/s: 0.4 m above the near frame's wall after 0.1 s.
    let limited = wall_ahead_after(2.0, 8.0, 4.0);
    let held = wall_ahead_after(2.4, 2.4, 0.0);
    assert!(
        close(limited, held) && limited < off - 5.0,
        "{limited} against {held}"
    );
    // A nearer frame passes at once.
    assert!(close(
        wall_ahead_after(8.0, 2.0, 4.0),
        wall_ahead_after(2.0, 2.0, 0.0)
    ));
    let bad = ControllerConfig {
        grid_rise_mps: -1.0,
        ..ControllerConfig::default()
    };
    let err = Controller::new(bad, &hover_at([0.0, 0.0, 1.5])).unwrap_err();
    assert!(err.to_string().contains("grid_rise_mps"), "{err}");
}
