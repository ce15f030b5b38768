//! cfmpc: the collision-aware NMPC of the drone as a UDP service (protocol: deploy/PROTOCOL.md).
//! Each state estimate is answered with rotor commands from one SQP-RTI step; grids with their
//! camera pose stamps update the obstacles; a mission or trajectory sets the reference. Without a
//! state for `state_timeout_s` it sends hover commands flagged STALE_STATE to the last sender.

use std::io::Write as _;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use clap::Parser;
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::px4::Release;
use depthgen_deploy::px4::bridge::CommandMode;
use depthgen_deploy::runtime::protocol::{self, Message};
use depthgen_deploy::runtime::{Controller, ControllerConfig};

#[path = "cfmpc/px4.rs"]
mod px4_mode;

/// The collision-aware NMPC at the control rate, over UDP.
#[derive(Debug, Parser)]
#[command(
    name = "cfmpc",
    version,
    after_help = "Examples:\n  cfmpc --config bundle/cfmpc.json --listen 0.0.0.0:47800\n  ROS_DOMAIN_ID=0 cfmpc --config bundle/cfmpc.json --px4 1.16 --px4-command thrust-torque   # PX4 over uXRCE-DDS\n\nPX4: docs/drone.md (parameters, topics, frames, safety)."
)]
struct Args {
    /// Controller config (JSON: nmpc, camera, memory, timeouts; `cfmpc.json` of a bundle)
    /// [default: the shipped settings].
    #[arg(long)]
    config: Option<PathBuf>,
    /// Address to listen on (port 0: any free port; the address is printed first on stdout).
    #[arg(long, default_value = "127.0.0.1:47800")]
    listen: SocketAddr,
    /// Send commands here [default: the sender of the latest state].
    #[arg(long)]
    reply_to: Option<SocketAddr>,
    /// Exit after this many seconds without a datagram, printing the timing summary (0..=86400).
    #[arg(long, value_parser = idle_seconds)]
    exit_when_idle: Option<f64>,
    /// Print the effective config as JSON and exit.
    #[arg(long)]
    print_config: bool,
    /// Fly a PX4 autopilot over uXRCE-DDS, speaking the topics of this PX4 release (1.15, 1.16,
    /// 1.17): odometry in, heartbeat and setpoints out; UDP still takes grids and missions.
    #[arg(long, value_name = "RELEASE")]
    px4: Option<Release>,
    /// PX4's `UXRCE_DDS_NS` (the topics' namespace; empty: none).
    #[arg(long, default_value = "", requires = "px4")]
    px4_namespace: String,
    /// What the NMPC's first input becomes: thrust-torque, motors or rates.
    #[arg(long, default_value = "thrust-torque", requires = "px4")]
    px4_command: CommandMode,
    /// Send the arm command once odometry has streamed `px4.engage_after_s`, until PX4 confirms
    /// it once (never otherwise; never after the pilot or a failsafe took the vehicle).
    #[arg(long, requires = "px4")]
    arm: bool,
    /// Send the switch to offboard mode once odometry has streamed `px4.engage_after_s`, until
    /// PX4 confirms it once (never after the pilot or a failsafe took the vehicle).
    #[arg(long, requires = "px4")]
    engage: bool,
    /// A line mission from the first odometry position to X,Y,Z (z-up world, m).
    #[arg(long, value_name = "X,Y,Z", value_parser = point, requires = "px4")]
    mission_to: Option<Point>,
    /// Missions from goals on this ROS 2 topic (`geometry_msgs/PoseStamped`, e.g. rviz2's and
    /// Foxglove's `/goal_pose`): from the drone's position to the goal's x, y at its altitude.
    #[arg(long, value_name = "TOPIC", requires = "px4")]
    mission_topic: Option<String>,
    /// The mission's speed, m/s (0.1..=20).
    #[arg(long, default_value_t = 1.0, value_parser = mission_speed, requires = "px4")]
    mission_speed: f64,
    /// Hold at the start this long before the mission flies, s (0..=600).
    #[arg(long, default_value_t = 2.0, value_parser = mission_hold, requires = "mission_to")]
    mission_hold: f64,
}

/// A point in the world, m (clap needs a named type for a parsed array).
#[derive(Debug, Clone, Copy)]
struct Point([f64; 3]);

/// `--mission-to`: three finite coordinates within 10 km.
fn point(s: &str) -> Result<Point, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| format!("'{s}': expected X,Y,Z in metres"))?;
    match v.as_slice() {
        [x, y, z] if v.iter().all(|c| c.is_finite() && c.abs() <= 10_000.0) => {
            Ok(Point([*x, *y, *z]))
        }
        _ => Err(format!(
            "'{s}': expected three finite coordinates X,Y,Z within 10 km"
        )),
    }
}

fn bounded(s: &str, lo: f64, hi: f64, unit: &str) -> Result<f64, String> {
    let v: f64 = s.parse().map_err(|_| format!("'{s}' is not a number"))?;
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v}: expected {lo}..={hi} {unit}"))
    }
}

fn mission_speed(s: &str) -> Result<f64, String> {
    bounded(s, 0.1, 20.0, "m/s")
}

fn mission_hold(s: &str) -> Result<f64, String> {
    bounded(s, 0.0, 600.0, "s")
}

fn load_config(args: &Args) -> Result<ControllerConfig, String> {
    let Some(path) = &args.config else {
        return Ok(ControllerConfig::default());
    };
    let text = read_bounded(path).map_err(|e| format!("--config {}: {e}", path.display()))?;
    let not_config = |e: String| format!("--config {}: not a cfmpc config: {e}", path.display());
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| not_config(e.to_string()))?;
    // serde reads a struct from an array too: `[]` (or `"px4": []`) would be every default,
    // silently. Every section the defaults hold as an object must be one.
    let defaults = serde_json::to_value(ControllerConfig {
        px4: Some(Default::default()),
        planner: depthgen_deploy::runtime::planner::PlannerConfig::on(),
        ..ControllerConfig::default()
    })
    .map_err(|e| not_config(e.to_string()))?;
    sections_are_objects(&value, &defaults, "").map_err(not_config)?;
    serde_json::from_value(value).map_err(|e| not_config(e.to_string()))
}

/// A config file, read up to 16 MiB (`--config /dev/zero` must not read forever).
fn read_bounded(path: &std::path::Path) -> Result<String, String> {
    use std::io::Read as _;
    const MAX: u64 = 16 << 20;
    let mut text = String::new();
    std::fs::File::open(path)
        .and_then(|f| f.take(MAX + 1).read_to_string(&mut text))
        .map_err(|e| e.to_string())?;
    if text.len() as u64 > MAX {
        return Err(format!("larger than {MAX} bytes: not a config"));
    }
    Ok(text)
}

/// `value` is an object wherever `defaults` is one, recursively; the error names the key.
fn sections_are_objects(
    value: &serde_json::Value,
    defaults: &serde_json::Value,
    path: &str,
) -> Result<(), String> {
    let (Some(fields), Some(known)) = (value.as_object(), defaults.as_object()) else {
        // null: an optional section left out.
        return if defaults.is_object() && !value.is_object() && !value.is_null() {
            let key = if path.is_empty() { "the file" } else { path };
            Err(format!("{key}: expected a JSON object of settings"))
        } else {
            Ok(())
        };
    };
    for (key, v) in fields {
        if let Some(d) = known.get(key) {
            let sub = if path.is_empty() {
                key.clone()
            } else {
                format!("{path}.{key}")
            };
            sections_are_objects(v, d, &sub)?;
        }
    }
    Ok(())
}

/// Median, 99th percentile and maximum of solve times (µs).
fn summary(solve_us: &mut [f32]) -> String {
    if solve_us.is_empty() {
        return "no control steps".into();
    }
    solve_us.sort_by(f32::total_cmp);
    let at = |q: f64| solve_us[((solve_us.len() - 1) as f64 * q).round() as usize];
    format!(
        "{} steps, solve median {:.0} us, p99 {:.0} us, max {:.0} us",
        solve_us.len(),
        at(0.5),
        at(0.99),
        at(1.0)
    )
}

fn run(args: &Args) -> Result<(), String> {
    let cfg = load_config(args)?;
    if args.print_config {
        let text = serde_json::to_string_pretty(&cfg).map_err(|e| e.to_string())?;
        let _ = writeln!(std::io::stdout(), "{text}");
        return Ok(());
    }
    let mut service = Service::open(args, cfg)?;
    if let Some(release) = args.px4 {
        let px4 = px4_mode::Px4Args {
            release,
            namespace: args.px4_namespace.clone(),
            command: args.px4_command,
            arm: args.arm,
            engage: args.engage,
            mission_to: args.mission_to.map(|p| p.0),
            mission_speed_mps: args.mission_speed,
            mission_hold_s: args.mission_hold,
            mission_topic: args.mission_topic.clone(),
            exit_when_idle: args.exit_when_idle,
        };
        return px4_mode::run(&px4, service.controller, service.socket);
    }
    let mut buf = vec![0u8; 65536];
    let mut last_rx = Instant::now();
    loop {
        match service.socket.recv_from(&mut buf) {
            Ok((n, from)) => {
                last_rx = Instant::now();
                service.handle(&buf[..n], from);
            }
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) => {}
            Err(e) => return Err(format!("receiving on {}: {e}", service.local)),
        }
        service.hover_if_stale();
        if let Some(idle) = args.exit_when_idle
            && last_rx.elapsed().as_secs_f64() > idle
        {
            break;
        }
    }
    eprintln_quiet(&format!(
        "cfmpc: {}; {} datagrams refused",
        summary(&mut service.solve_us),
        service.refused
    ));
    Ok(())
}

/// The controller behind its socket: who to answer, what was refused, how long solves took.
struct Service {
    socket: UdpSocket,
    local: SocketAddr,
    controller: Controller,
    state_timeout: Duration,
    /// `--reply-to`, fixed; otherwise the sender of the latest state.
    reply_to: Option<SocketAddr>,
    peer: Option<SocketAddr>,
    probe_reply: String,
    out: Vec<u8>,
    solve_us: Vec<f32>,
    refused: u64,
    /// When, and the seq and stamp of the latest state (stale hovers echo them).
    last_state: Option<(Instant, u32, u64)>,
    last_stale_sent: Instant,
}

/// `--exit-when-idle`: a finite number of seconds in 0..=86400.
fn idle_seconds(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .parse()
        .map_err(|_| format!("'{s}' is not a number of seconds"))?;
    if (0.0..=86_400.0).contains(&v) {
        Ok(v)
    } else {
        Err(format!("{v}: expected 0..=86400 s"))
    }
}

impl Service {
    /// The controller from `cfg` and the socket on `--listen` (its address printed on stdout).
    fn open(args: &Args, cfg: ControllerConfig) -> Result<Self, String> {
        let mut x0 = State::zeros();
        x0[6] = 1.0;
        // The controller checks the config first: state_timeout_s is then finite and > 0.
        let controller = Controller::new(cfg, &x0).map_err(|e| format!("config: {e}"))?;
        let state_timeout = Duration::from_secs_f64(controller.config().state_timeout_s);
        let socket =
            UdpSocket::bind(args.listen).map_err(|e| format!("--listen {}: {e}", args.listen))?;
        let local = socket.local_addr().map_err(|e| e.to_string())?;
        socket
            .set_read_timeout(Some(state_timeout))
            .map_err(|e| e.to_string())?;
        {
            let mut out = std::io::stdout();
            let _ = writeln!(out, "cfmpc listening on {local}");
            let _ = out.flush();
        }
        let probe_reply = serde_json::json!({
            "protocol": protocol::VERSION,
            "cfmpc": env!("CARGO_PKG_VERSION"),
            "config": controller.config(),
        })
        .to_string();
        Ok(Self {
            socket,
            local,
            controller,
            state_timeout,
            reply_to: args.reply_to,
            peer: args.reply_to,
            probe_reply,
            out: Vec::with_capacity(512),
            solve_us: Vec::new(),
            refused: 0,
            last_state: None,
            last_stale_sent: Instant::now(),
        })
    }

    /// One datagram from `from`: checked, then answered or applied; refusals counted.
    fn handle(&mut self, datagram: &[u8], from: SocketAddr) {
        match protocol::decode(datagram) {
            Ok((h, Message::State(s))) => self.on_state(h, &s, from),
            Ok((h, Message::Grid(g))) => {
                if let Err(e) = self.controller.on_grid(h.stamp_ns, &g) {
                    self.refused += 1;
                    eprintln_quiet(&format!("cfmpc: grid {} from {from}: {e}", h.seq));
                }
            }
            Ok((h, Message::Mission(m))) => self.controller.set_mission(h.stamp_ns, m),
            Ok((h, Message::Trajectory(t))) => self.controller.set_trajectory(h.stamp_ns, t),
            Ok((h, Message::Probe)) => {
                let reply = Message::ProbeReply(self.probe_reply.clone());
                protocol::encode(h.seq, h.stamp_ns, &reply, &mut self.out);
                let _ = self.socket.send_to(&self.out, from);
            }
            Ok((h, other)) => {
                self.refused += 1;
                eprintln_quiet(&format!(
                    "cfmpc: ignoring {:?} {} from {from}",
                    other.kind(),
                    h.seq
                ));
            }
            Err(e) => {
                self.refused += 1;
                if self.refused <= 10 {
                    eprintln_quiet(&format!("cfmpc: datagram from {from}: {e}"));
                }
            }
        }
    }

    /// A state estimate: one SQP-RTI step, its command back to the peer.
    fn on_state(&mut self, h: protocol::Header, s: &protocol::StateMsg, from: SocketAddr) {
        if self.reply_to.is_none() {
            self.peer = Some(from);
        }
        let cmd = self.controller.on_state(h.stamp_ns, s);
        if cmd.status & protocol::status::SOLVED != 0 {
            self.solve_us.push(cmd.solve_us);
        }
        protocol::encode(h.seq, h.stamp_ns, &Message::Command(cmd), &mut self.out);
        if let Some(to) = self.peer {
            let _ = self.socket.send_to(&self.out, to);
        }
        self.last_state = Some((Instant::now(), h.seq, h.stamp_ns));
    }

    /// Stale state: hover commands at the timeout's rate until states come back.
    fn hover_if_stale(&mut self) {
        if let (Some((at, seq, stamp)), Some(to)) = (self.last_state, self.peer)
            && at.elapsed() > self.state_timeout
            && self.last_stale_sent.elapsed() > self.state_timeout
        {
            let cmd = self.controller.stale_state_command();
            protocol::encode(seq, stamp, &Message::Command(cmd), &mut self.out);
            let _ = self.socket.send_to(&self.out, to);
            self.last_stale_sent = Instant::now();
        }
    }
}

/// Writes a line to stderr, ignoring a closed stream.
fn eprintln_quiet(line: &str) {
    let _ = writeln!(std::io::stderr(), "{line}");
}

fn main() {
    let args = Args::parse();
    if let Err(e) = run(&args) {
        eprintln_quiet(&format!("cfmpc: {e}"));
        std::process::exit(2);
    }
}
