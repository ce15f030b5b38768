//! The other end of the cfmpc protocol: a UDP client that sends missions, grids and states and
//! waits for each state's command. `depthgen fly --controller cfmpc` drives a spawned `cfmpc`
//! process through it; a perception program on the drone can use it to publish grids.

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use super::protocol::{self, CommandMsg, GridMsg, Message, MissionMsg, StateMsg};

/// Errors of the client.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("cfmpc client: {0}")]
    Io(#[from] std::io::Error),
    #[error("cfmpc client: {0}")]
    Protocol(#[from] protocol::ProtocolError),
    #[error("cfmpc client: {0}")]
    Other(String),
}

/// A UDP connection to a cfmpc, and the process when this client started it.
#[derive(Debug)]
pub struct CfmpcClient {
    socket: UdpSocket,
    server: SocketAddr,
    seq: u32,
    buf: Vec<u8>,
    recv: Vec<u8>,
    child: Option<Child>,
}

impl CfmpcClient {
    /// Connects to a cfmpc listening at `server`; answers wait at most `timeout`.
    pub fn connect(server: SocketAddr, timeout: Duration) -> Result<Self, ClientError> {
        let bind: SocketAddr = if server.is_ipv4() {
            "127.0.0.1:0"
                .parse()
                .map_err(|e| ClientError::Other(format!("{e}")))?
        } else {
            "[::1]:0"
                .parse()
                .map_err(|e| ClientError::Other(format!("{e}")))?
        };
        let socket = UdpSocket::bind(if server.ip().is_loopback() {
            bind
        } else {
            SocketAddr::new(
                if server.is_ipv4() {
                    std::net::Ipv4Addr::UNSPECIFIED.into()
                } else {
                    std::net::Ipv6Addr::UNSPECIFIED.into()
                },
                0,
            )
        })?;
        socket.set_read_timeout(Some(timeout))?;
        Ok(Self {
            socket,
            server,
            seq: 0,
            buf: Vec::with_capacity(512),
            recv: vec![0; 65536],
            child: None,
        })
    }

    /// Starts `binary --listen 127.0.0.1:0 --config CONFIG --exit-when-idle 5` and connects to
    /// the address it prints on its first stdout line.
    pub fn spawn(binary: &Path, config: &Path, timeout: Duration) -> Result<Self, ClientError> {
        Self::spawn_via(None, binary, config, timeout)
    }

    /// [`CfmpcClient::spawn`] through a launcher (`qemu-aarch64` for a cross-built binary).
    pub fn spawn_via(
        launcher: Option<&Path>,
        binary: &Path,
        config: &Path,
        timeout: Duration,
    ) -> Result<Self, ClientError> {
        Self::spawn_with(launcher, binary, config, &[], timeout)
    }

    /// [`CfmpcClient::spawn_via`] with more arguments for cfmpc (e.g. `--px4 1.16`).
    pub fn spawn_with(
        launcher: Option<&Path>,
        binary: &Path,
        config: &Path,
        extra_args: &[String],
        timeout: Duration,
    ) -> Result<Self, ClientError> {
        let mut command = match launcher {
            Some(l) => {
                let mut c = Command::new(l);
                c.arg(binary);
                c
            }
            None => Command::new(binary),
        };
        // Its own process group, so that killing it kills whatever it forked too.
        #[cfg(unix)]
        std::os::unix::process::CommandExt::process_group(&mut command, 0);
        let mut child = command
            .args([
                "--listen",
                "127.0.0.1:0",
                "--exit-when-idle",
                "5",
                "--config",
            ])
            .arg(config)
            .args(extra_args)
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| ClientError::Other(format!("starting {}: {e}", binary.display())))?;
        let stdout = child
            .stdout
            .take()
            .ok_or_else(|| ClientError::Other("cfmpc has no stdout".into()))?;
        let Some(line) = first_line_within(stdout, timeout) else {
            kill_group(&mut child);
            return Err(ClientError::Other(format!(
                "{} printed no address line within {:.1} s: killed",
                binary.display(),
                timeout.as_secs_f64()
            )));
        };
        let addr = line
            .trim()
            .strip_prefix("cfmpc listening on ")
            .and_then(|a| a.parse::<SocketAddr>().ok());
        let Some(addr) = addr else {
            kill_group(&mut child);
            return Err(ClientError::Other(format!(
                "{} did not report its address (printed {line:?})",
                binary.display()
            )));
        };
        let mut client = Self::connect(addr, timeout)?;
        client.child = Some(child);
        Ok(client)
    }

    fn send(&mut self, stamp_ns: u64, message: &Message) -> Result<u32, ClientError> {
        self.seq = self.seq.wrapping_add(1);
        protocol::encode(self.seq, stamp_ns, message, &mut self.buf);
        self.socket.send_to(&self.buf, self.server)?;
        Ok(self.seq)
    }

    pub fn mission(&mut self, stamp_ns: u64, mission: MissionMsg) -> Result<(), ClientError> {
        self.send(stamp_ns, &Message::Mission(mission)).map(|_| ())
    }

    pub fn grid(&mut self, frame_ns: u64, grid: &GridMsg) -> Result<(), ClientError> {
        self.send(frame_ns, &Message::Grid(grid.clone()))
            .map(|_| ())
    }

    /// Sends the state and waits for its command (older commands are skipped).
    pub fn state(&mut self, stamp_ns: u64, state: &StateMsg) -> Result<CommandMsg, ClientError> {
        let seq = self.send(stamp_ns, &Message::State(*state))?;
        loop {
            let (n, _) = self.socket.recv_from(&mut self.recv)?;
            if let (h, Message::Command(c)) = protocol::decode(&self.recv[..n])?
                && h.seq == seq
            {
                return Ok(c);
            }
        }
    }

    /// The next command from the server, whatever it answers (stale-state hovers included).
    pub fn next_command(&mut self) -> Result<CommandMsg, ClientError> {
        loop {
            let (n, _) = self.socket.recv_from(&mut self.recv)?;
            if let (_, Message::Command(c)) = protocol::decode(&self.recv[..n])? {
                return Ok(c);
            }
        }
    }

    /// Asks the server for its versions and settings (JSON).
    pub fn probe(&mut self) -> Result<String, ClientError> {
        self.send(0, &Message::Probe)?;
        loop {
            let (n, _) = self.socket.recv_from(&mut self.recv)?;
            if let (_, Message::ProbeReply(text)) = protocol::decode(&self.recv[..n])? {
                return Ok(text);
            }
        }
    }
}

/// The first line (at most 4 KiB) a child prints on `stdout` within `timeout`, read on a helper
/// thread so a process that never prints cannot hang the caller (None then; the caller kills it,
/// which ends the thread's read).
fn first_line_within(stdout: std::process::ChildStdout, timeout: Duration) -> Option<String> {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let read = BufReader::new(std::io::Read::take(stdout, 4096)).read_line(&mut line);
        let _ = tx.send(read.map(|_| line));
    });
    rx.recv_timeout(timeout).ok()?.ok()
}

/// Kills a child started in its own process group together with everything in that group
/// (what it forked), then reaps it.
fn kill_group(child: &mut Child) {
    #[cfg(unix)]
    if let Ok(pid) = i32::try_from(child.id()) {
        use nix::sys::signal::{Signal, killpg};
        let _ = killpg(nix::unistd::Pid::from_raw(pid), Signal::SIGKILL);
    }
    let _ = child.kill();
    let _ = child.wait();
}

impl Drop for CfmpcClient {
    fn drop(&mut self) {
        if let Some(mut child) = self.child.take() {
            kill_group(&mut child);
        }
    }
}
