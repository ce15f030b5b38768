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
use depthgen_deploy::runtime::protocol::{self, Message};
use depthgen_deploy::runtime::{Controller, ControllerConfig};

/// The collision-aware NMPC at the control rate, over UDP.
#[derive(Debug, Parser)]
#[command(
    name = "cfmpc",
    version,
    after_help = "Example:\n  cfmpc --config bundle/cfmpc.json --listen 0.0.0.0:47800"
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
}

fn load_config(args: &Args) -> Result<ControllerConfig, String> {
    let Some(path) = &args.config else {
        return Ok(ControllerConfig::default());
    };
    let text =
        std::fs::read_to_string(path).map_err(|e| format!("--config {}: {e}", path.display()))?;
    let not_config = |e: String| format!("--config {}: not a cfmpc config: {e}", path.display());
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| not_config(e.to_string()))?;
    // serde reads a struct from an array too: `[]` would be every default, silently.
    if !value.is_object() {
        return Err(not_config("expected a JSON object of settings".into()));
    }
    serde_json::from_value(value).map_err(|e| not_config(e.to_string()))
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
