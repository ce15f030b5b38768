//! `cfmpc --px4 RELEASE`: the controller flying a PX4 autopilot over uXRCE-DDS. Odometry from
//! `/fmu/out/vehicle_odometry` drives one SQP-RTI step per sample; the command goes out in the
//! chosen form with the offboard heartbeat; grids, missions and trajectories still arrive over
//! the UDP protocol (the perception sends GRID messages as before).

use std::net::UdpSocket;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use depthgen_deploy::px4::bridge::{Bridge, CommandMode, Odometry};
use depthgen_deploy::px4::dds::{self, CompanionLink, GoalReader};
use depthgen_deploy::px4::{Release, Topic};
use depthgen_deploy::runtime::Controller;
use depthgen_deploy::runtime::protocol::{self, Message, MissionMsg};

use super::eprintln_quiet;

/// The PX4 flags of cfmpc.
#[derive(Debug, Clone)]
pub struct Px4Args {
    pub release: Release,
    pub namespace: String,
    pub command: CommandMode,
    pub arm: bool,
    pub engage: bool,
    /// A line mission from the first odometry position to this goal (z-up world, m).
    pub mission_to: Option<[f64; 3]>,
    pub mission_speed_mps: f64,
    pub mission_hold_s: f64,
    /// A ROS 2 topic of `geometry_msgs/PoseStamped` goals: each starts a line mission from the
    /// drone's position to the goal's x, y at the drone's altitude.
    pub mission_topic: Option<String>,
    pub exit_when_idle: Option<f64>,
}

/// A goal pose as a mission goal: x, y of the pose at the drone's altitude `z`; refused when
/// not finite or beyond 10 km.
fn goal_point(goal: &depthgen_deploy::px4::msgs::PoseStamped, z: f64) -> Result<[f64; 3], String> {
    let p = goal.pose.position;
    if [p.x, p.y]
        .iter()
        .all(|v| v.is_finite() && v.abs() <= 10_000.0)
    {
        Ok([p.x, p.y, z])
    } else {
        Err(format!(
            "goal ({}, {}) refused: expected finite x, y within 10 km",
            p.x, p.y
        ))
    }
}

/// The companion computer's clock in µs (ROS time: with `UXRCE_DDS_SYNCT`, PX4's stamps are
/// converted to it by the uXRCE-DDS client).
fn ros_time_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

/// Log a line, at most `limit` times per kind.
struct Log {
    lines: std::collections::HashMap<&'static str, u64>,
}

impl Log {
    fn line(&mut self, kind: &'static str, limit: u64, text: &str) {
        let n = self.lines.entry(kind).or_insert(0);
        *n += 1;
        if *n <= limit {
            eprintln_quiet(&format!("cfmpc px4: {text}"));
        } else if *n == limit + 1 {
            eprintln_quiet(&format!("cfmpc px4: further '{kind}' events only counted"));
        }
    }
}

/// The PX4 loop's state: the controller, the offboard policy, the DDS link and what it logs.
struct Px4Loop<'a> {
    args: &'a Px4Args,
    controller: Controller,
    bridge: Bridge,
    link: CompanionLink,
    goals: Option<GoalReader>,
    log: Log,
    mission_pending: Option<[f64; 3]>,
    latest: Option<Odometry>,
    solve_us: Vec<f32>,
}

/// Runs the PX4 loop until idle (`--exit-when-idle`) or killed.
pub fn run(args: &Px4Args, controller: Controller, socket: UdpSocket) -> Result<(), String> {
    let domain = dds::domain_from_env().map_err(|e| e.to_string())?;
    let px4_cfg = controller.config().px4.clone().unwrap_or_default();
    let quad = controller.config().nmpc.quadrotor.clone();
    let bridge = Bridge::new(args.command, px4_cfg, quad, args.engage, args.arm)
        .map_err(|e| format!("config: {e}"))?;
    let link = CompanionLink::open(domain, args.release, &args.namespace, args.command)
        .map_err(|e| e.to_string())?;
    let goals = match &args.mission_topic {
        Some(t) => Some(
            link.goal_reader(t)
                .map_err(|e| format!("--mission-topic: {e}"))?,
        ),
        None => None,
    };
    announce(args, domain);
    socket
        .set_read_timeout(Some(Duration::from_millis(1)))
        .map_err(|e| e.to_string())?;
    let mut state = Px4Loop {
        args,
        controller,
        bridge,
        link,
        goals,
        log: Log {
            lines: Default::default(),
        },
        mission_pending: args.mission_to,
        latest: None,
        solve_us: Vec::new(),
    };
    let start = Instant::now();
    let mut last_activity = Instant::now();
    let mut buf = vec![0u8; 65536];
    loop {
        let now_s = start.elapsed().as_secs_f64();
        let (newest, received) = state.read_px4(now_s);
        if received {
            last_activity = Instant::now();
        }
        state.take_goals(newest);
        if let Some(odo) = newest {
            state.latest = Some(odo);
            state.control_step(&odo);
        }
        state.keep_offboard(now_s);
        // Grids, missions, trajectories over UDP.
        if let Ok((n, from)) = socket.recv_from(&mut buf) {
            last_activity = Instant::now();
            handle_datagram(
                &mut state.controller,
                &buf[..n],
                &mut state.log,
                &from.to_string(),
            );
        }
        if let Some(idle) = args.exit_when_idle
            && last_activity.elapsed().as_secs_f64() > idle
        {
            break;
        }
    }
    state.finish()
}

impl Px4Loop<'_> {
    /// Stage 1: PX4's status and odometry; the newest accepted odometry sample, and whether any
    /// odometry came at all.
    fn read_px4(&mut self, now_s: f64) -> (Option<Odometry>, bool) {
        for s in self.link.status() {
            self.bridge.on_status(s);
        }
        let mut newest = None;
        let samples = self.link.odometry();
        let received = !samples.is_empty();
        for o in samples {
            match self.bridge.on_odometry(&o, now_s, ros_time_us()) {
                Ok(odo) => newest = Some(odo),
                Err(e) => self.log.line("odometry", 10, &e),
            }
        }
        (newest, received)
    }

    /// Stage 2: goals from `--mission-topic`, each a line mission from the drone's position.
    fn take_goals(&mut self, newest: Option<Odometry>) {
        let (Some(reader), Some(odo)) = (self.goals.as_mut(), newest.or(self.latest)) else {
            return;
        };
        for goal in reader.poll() {
            match goal_point(&goal, odo.state.p[2]) {
                Ok(g) => {
                    let mission = MissionMsg {
                        start: odo.state.p,
                        goal: g,
                        speed_mps: self.args.mission_speed_mps,
                        hold_s: 0.0,
                    };
                    self.controller.set_mission(odo.stamp_ns, mission);
                    let text = format!(
                        "goal from the topic: mission from {:?} to {g:?}",
                        odo.state.p
                    );
                    self.log.line("mission", 100, &text);
                }
                Err(e) => self.log.line("goal", 10, &e),
            }
        }
    }

    /// `--mission-to` at the first odometry; otherwise, without any reference, a hold of the
    /// first position in closed loop. (Without a reference the controller answers with the
    /// open-loop hover command, which in the thrust-torque and motors modes leaves a real drone
    /// without attitude control.)
    fn ensure_reference(&mut self, odo: &Odometry) {
        let p = odo.state.p;
        let (goal, hold_s, text) = if let Some(goal) = self.mission_pending.take() {
            let text = format!(
                "mission from {p:?} to {goal:?} at {} m/s",
                self.args.mission_speed_mps
            );
            (goal, self.args.mission_hold_s, text)
        } else if !self.controller.has_reference() {
            (
                p,
                0.0,
                format!("no mission yet: holding {p:?} (facing world +x)"),
            )
        } else {
            return;
        };
        let mission = MissionMsg {
            start: p,
            goal,
            speed_mps: self.args.mission_speed_mps,
            hold_s,
        };
        self.controller.set_mission(odo.stamp_ns, mission);
        self.log.line("mission", 1, &text);
    }

    /// Stage 3: one SQP-RTI step on the newest state, its command to PX4.
    fn control_step(&mut self, odo: &Odometry) {
        self.ensure_reference(odo);
        let cmd = self.controller.on_state(odo.stamp_ns, &odo.state);
        if cmd.status & protocol::status::SOLVED != 0 {
            self.solve_us.push(cmd.solve_us);
        }
        if cmd.status & protocol::status::HOVER_FALLBACK != 0 {
            let text = format!("hover fallback (status bits {:#x})", cmd.status);
            self.log.line("hover", 10, &text);
        }
        let next_rates = self
            .controller
            .nmpc()
            .predicted_states()
            .get(1)
            .map(|x| [x[10], x[11], x[12]]);
        if let Some(sp) = self
            .bridge
            .setpoint(&cmd, next_rates, ros_time_us(), odo.stamp_ns / 1000)
            && let Err(e) = self.link.setpoint(sp)
        {
            self.log.line("write", 10, &e.to_string());
        }
    }

    /// Stage 4: staleness, the heartbeat, the vehicle commands asked for and the claim's news.
    fn keep_offboard(&mut self, now_s: f64) {
        if let Some(text) = self.bridge.check_stale(now_s) {
            self.log.line("stale", 100, &text);
        }
        if let Some(hb) = self.bridge.heartbeat_due(now_s, ros_time_us())
            && let Err(e) = self.link.heartbeat(hb)
        {
            self.log.line("write", 10, &e.to_string());
        }
        for c in self.bridge.vehicle_commands_due(now_s, ros_time_us()) {
            let text = format!(
                "vehicle_command {} (param1 {}, param2 {}) to system {}",
                c.command, c.param1, c.param2, c.target_system
            );
            self.log.line("command", 100, &text);
            if let Err(e) = self.link.vehicle_command(c) {
                self.log.line("write", 10, &e.to_string());
            }
        }
        for note in self.bridge.take_notes() {
            self.log.line("claim", 100, &note);
        }
    }

    /// The timing summary and the event counters, on stderr.
    fn finish(mut self) -> Result<(), String> {
        self.bridge.counters.odometry_refused += self.link.refused;
        let counters = serde_json::to_string(&self.bridge.counters).map_err(|e| e.to_string())?;
        eprintln_quiet(&format!(
            "cfmpc px4: {}; events {counters}",
            super::summary(&mut self.solve_us)
        ));
        Ok(())
    }
}

fn announce(args: &Px4Args, domain: u16) {
    use std::io::Write as _;
    let names: Vec<String> = Topic::ALL
        .iter()
        .map(|t| t.dds_name(args.release, &args.namespace))
        .collect();
    let mut out = std::io::stdout();
    let _ = writeln!(
        out,
        "cfmpc px4 {} on ROS_DOMAIN_ID {domain}, command {}, topics {}",
        args.release,
        args.command.name(),
        names.join(" ")
    );
    let _ = out.flush();
}

/// A UDP datagram in PX4 mode: grids, missions, trajectories; states come from PX4 only.
fn handle_datagram(controller: &mut Controller, datagram: &[u8], log: &mut Log, from: &str) {
    match protocol::decode(datagram) {
        Ok((h, Message::Grid(g))) => {
            if let Err(e) = controller.on_grid(h.stamp_ns, &g) {
                log.line("grid", 10, &format!("grid {} from {from}: {e}", h.seq));
            }
        }
        Ok((h, Message::Mission(m))) => controller.set_mission(h.stamp_ns, m),
        Ok((h, Message::Trajectory(t))) => controller.set_trajectory(h.stamp_ns, t),
        Ok((h, other)) => log.line(
            "datagram",
            10,
            &format!(
                "ignoring {:?} {} from {from} (states come from PX4)",
                other.kind(),
                h.seq
            ),
        ),
        Err(e) => log.line("datagram", 10, &format!("datagram from {from}: {e}")),
    }
}
