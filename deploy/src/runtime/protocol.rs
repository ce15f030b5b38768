//! The cfmpc UDP protocol, version 1 (specified in `deploy/PROTOCOL.md`): little-endian fixed
//! layouts behind a 24-byte header (magic, version, kind, sequence number, stamp). One datagram
//! holds one message. Decoding checks the magic, version, kind and exact length, and refuses
//! non-finite numbers, so a malformed datagram is an error, never a panic.

/// `b"CFMP"`.
pub const MAGIC: [u8; 4] = *b"CFMP";
/// Protocol version carried by every message.
pub const VERSION: u16 = 1;
/// Header bytes: magic (4), version (2), kind (2), seq (4), reserved (4), stamp_ns (8).
pub const HEADER_BYTES: usize = 24;
/// Largest reference trajectory a message may carry.
pub const MAX_TRAJECTORY_POINTS: usize = 256;
/// Largest grid a message may carry (rows x cols).
pub const MAX_GRID_CELLS: usize = 1024;

/// Status bits of a command.
pub mod status {
    /// The NMPC solved this step; the rotor speeds are its first input.
    pub const SOLVED: u32 = 1 << 0;
    /// Hover command: the solve failed or produced NaN (the solver restarts from the state).
    pub const HOVER_FALLBACK: u32 = 1 << 1;
    /// Hover command sent because no state arrived within the state timeout.
    pub const STALE_STATE: u32 = 1 << 2;
    /// The latest grid is older than the perception timeout: no collision term this step.
    pub const PERCEPTION_STALE: u32 = 1 << 3;
    /// No grid has arrived yet: no collision term.
    pub const NO_PERCEPTION: u32 = 1 << 4;
    /// No mission or reference yet: hover.
    pub const NO_REFERENCE: u32 = 1 << 5;
    /// The state held NaN or infinity: hover.
    pub const INVALID_STATE: u32 = 1 << 6;
}

/// Message kinds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
pub enum Kind {
    State = 1,
    Grid = 2,
    Mission = 3,
    Command = 4,
    Probe = 5,
    ProbeReply = 6,
    Trajectory = 7,
}

impl Kind {
    fn from_u16(v: u16) -> Option<Self> {
        Some(match v {
            1 => Kind::State,
            2 => Kind::Grid,
            3 => Kind::Mission,
            4 => Kind::Command,
            5 => Kind::Probe,
            6 => Kind::ProbeReply,
            7 => Kind::Trajectory,
            _ => return None,
        })
    }
}

/// Errors of decoding a datagram.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProtocolError {
    #[error("datagram of {0} bytes is shorter than the {HEADER_BYTES}-byte header")]
    Short(usize),
    #[error("bad magic {0:?} (expected \"CFMP\")")]
    Magic([u8; 4]),
    #[error("protocol version {0} (this build speaks {VERSION})")]
    Version(u16),
    #[error("unknown message kind {0}")]
    Kind(u16),
    #[error("{kind:?} message of {got} bytes, expected {expected}")]
    Length {
        kind: Kind,
        got: usize,
        expected: usize,
    },
    #[error("{kind:?} message: {what}")]
    Invalid { kind: Kind, what: String },
}

/// The common header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub kind: Kind,
    /// Per-sender message counter (wraps).
    pub seq: u32,
    /// The sender's clock, ns (state: estimate time; grid: newest frame's capture time).
    pub stamp_ns: u64,
}

/// The state estimate: world position, velocity, attitude (w, x, y, z; world_from_body), body rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateMsg {
    pub p: [f64; 3],
    pub v: [f64; 3],
    pub q: [f64; 4],
    pub w: [f64; 3],
}

/// A perception grid (minimum depth per cell, m, row-major) with the camera pose at its frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GridMsg {
    pub camera_in_world: [f64; 3],
    /// world_from_camera (optical frame), (w, x, y, z).
    pub world_from_camera: [f64; 4],
    pub rows: u16,
    pub cols: u16,
    pub depth_m: Vec<f32>,
}

/// A straight-line mission: hold at `start` for `hold_s`, then fly to `goal` at `speed_mps`;
/// times count from the header's stamp.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MissionMsg {
    pub start: [f64; 3],
    pub goal: [f64; 3],
    pub speed_mps: f64,
    pub hold_s: f64,
}

/// A reference trajectory: positions and velocities every `dt_s` from the header's stamp.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryMsg {
    pub dt_s: f64,
    pub points: Vec<([f64; 3], [f64; 3])>,
}

/// The controller's answer to a state (seq and stamp echo the state's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CommandMsg {
    pub rotor_krpm: [f64; 4],
    pub status: u32,
    pub qp_iterations: u32,
    pub solve_us: f32,
    /// Collision probability at the first node.
    pub collision_probability: f32,
    pub obstacles: u32,
}

/// Every message.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    State(StateMsg),
    Grid(GridMsg),
    Mission(MissionMsg),
    Trajectory(TrajectoryMsg),
    Command(CommandMsg),
    Probe,
    /// UTF-8 JSON: versions and the controller's settings.
    ProbeReply(String),
}

impl Message {
    pub fn kind(&self) -> Kind {
        match self {
            Message::State(_) => Kind::State,
            Message::Grid(_) => Kind::Grid,
            Message::Mission(_) => Kind::Mission,
            Message::Trajectory(_) => Kind::Trajectory,
            Message::Command(_) => Kind::Command,
            Message::Probe => Kind::Probe,
            Message::ProbeReply(_) => Kind::ProbeReply,
        }
    }
}

struct Writer(Vec<u8>);

impl Writer {
    fn f64s(&mut self, v: &[f64]) {
        for x in v {
            self.0.extend_from_slice(&x.to_le_bytes());
        }
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
}

/// Encodes `message` with its header into `out` (cleared first).
pub fn encode(seq: u32, stamp_ns: u64, message: &Message, out: &mut Vec<u8>) {
    out.clear();
    let mut w = Writer(std::mem::take(out));
    w.0.extend_from_slice(&MAGIC);
    w.u16(VERSION);
    w.u16(message.kind() as u16);
    w.u32(seq);
    w.u32(0);
    w.0.extend_from_slice(&stamp_ns.to_le_bytes());
    match message {
        Message::State(s) => {
            w.f64s(&s.p);
            w.f64s(&s.v);
            w.f64s(&s.q);
            w.f64s(&s.w);
        }
        Message::Grid(g) => {
            w.f64s(&g.camera_in_world);
            w.f64s(&g.world_from_camera);
            w.u16(g.rows);
            w.u16(g.cols);
            w.u32(0);
            for &d in &g.depth_m {
                w.f32(d);
            }
        }
        Message::Mission(m) => {
            w.f64s(&m.start);
            w.f64s(&m.goal);
            w.f64s(&[m.speed_mps, m.hold_s]);
        }
        Message::Trajectory(t) => {
            w.u32(t.points.len() as u32);
            w.u32(0);
            w.f64s(&[t.dt_s]);
            for (p, v) in &t.points {
                w.f64s(p);
                w.f64s(v);
            }
        }
        Message::Command(c) => {
            w.f64s(&c.rotor_krpm);
            w.u32(c.status);
            w.u32(c.qp_iterations);
            w.f32(c.solve_us);
            w.f32(c.collision_probability);
            w.u32(c.obstacles);
            w.u32(0);
        }
        Message::Probe => {}
        Message::ProbeReply(text) => w.0.extend_from_slice(text.as_bytes()),
    }
    *out = w.0;
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut b = [0u8; N];
        b.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        b
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
    fn f64s<const N: usize>(&mut self) -> [f64; N] {
        std::array::from_fn(|_| self.f64())
    }
    fn u16(&mut self) -> u16 {
        u16::from_le_bytes(self.take())
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
}

fn exact(kind: Kind, got: usize, expected: usize) -> Result<(), ProtocolError> {
    if got == expected {
        Ok(())
    } else {
        Err(ProtocolError::Length {
            kind,
            got,
            expected,
        })
    }
}

fn finite(kind: Kind, what: &str, values: &[f64]) -> Result<(), ProtocolError> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(ProtocolError::Invalid {
            kind,
            what: format!("{what} is not finite"),
        })
    }
}

/// Decodes one datagram: the header, then the body of its kind, each checked before use.
pub fn decode(bytes: &[u8]) -> Result<(Header, Message), ProtocolError> {
    let n = bytes.len();
    if n < HEADER_BYTES {
        return Err(ProtocolError::Short(n));
    }
    let mut r = Reader { bytes, at: 0 };
    let header = decode_header(&mut r)?;
    let kind = header.kind;
    let body = n - HEADER_BYTES;
    let message = match kind {
        Kind::State => {
            exact(kind, body, 13 * 8)?;
            // A non-finite state is passed on: the controller answers it with a flagged hover.
            Message::State(StateMsg {
                p: r.f64s(),
                v: r.f64s(),
                q: r.f64s(),
                w: r.f64s(),
            })
        }
        Kind::Grid => Message::Grid(decode_grid(&mut r, body)?),
        Kind::Mission => Message::Mission(decode_mission(&mut r, body)?),
        Kind::Trajectory => Message::Trajectory(decode_trajectory(&mut r, body)?),
        Kind::Command => {
            exact(kind, body, 4 * 8 + 6 * 4)?;
            Message::Command(CommandMsg {
                rotor_krpm: r.f64s(),
                status: r.u32(),
                qp_iterations: r.u32(),
                solve_us: r.f32(),
                collision_probability: r.f32(),
                obstacles: r.u32(),
            })
        }
        Kind::Probe => {
            exact(kind, body, 0)?;
            Message::Probe
        }
        Kind::ProbeReply => {
            Message::ProbeReply(String::from_utf8(bytes[HEADER_BYTES..].to_vec()).map_err(
                |_| ProtocolError::Invalid {
                    kind,
                    what: "reply is not UTF-8".into(),
                },
            )?)
        }
    };
    Ok((header, message))
}

/// Magic, version, kind, sequence number and stamp (the caller has checked the length).
fn decode_header(r: &mut Reader<'_>) -> Result<Header, ProtocolError> {
    let magic: [u8; 4] = r.take();
    if magic != MAGIC {
        return Err(ProtocolError::Magic(magic));
    }
    let version = r.u16();
    if version != VERSION {
        return Err(ProtocolError::Version(version));
    }
    let raw_kind = r.u16();
    let kind = Kind::from_u16(raw_kind).ok_or(ProtocolError::Kind(raw_kind))?;
    let seq = r.u32();
    let _reserved = r.u32();
    let stamp_ns = u64::from_le_bytes(r.take());
    Ok(Header {
        kind,
        seq,
        stamp_ns,
    })
}

/// A GRID body of `body` bytes: the camera pose, the size (1..=MAX_GRID_CELLS cells), then the
/// depths, each finite and > 0.
fn decode_grid(r: &mut Reader<'_>, body: usize) -> Result<GridMsg, ProtocolError> {
    let kind = Kind::Grid;
    if body < 7 * 8 + 8 {
        return Err(ProtocolError::Length {
            kind,
            got: body,
            expected: 7 * 8 + 8,
        });
    }
    let camera_in_world = r.f64s();
    let world_from_camera = r.f64s();
    let rows = r.u16();
    let cols = r.u16();
    let _pad = r.u32();
    let cells = usize::from(rows) * usize::from(cols);
    if cells == 0 || cells > MAX_GRID_CELLS {
        return Err(ProtocolError::Invalid {
            kind,
            what: format!("grid of {rows} x {cols} cells (1..={MAX_GRID_CELLS})"),
        });
    }
    exact(kind, body, 7 * 8 + 8 + 4 * cells)?;
    finite(kind, "camera pose", &camera_in_world)?;
    finite(kind, "camera attitude", &world_from_camera)?;
    let depth_m: Vec<f32> = (0..cells).map(|_| r.f32()).collect();
    if let Some(bad) = depth_m.iter().position(|d| !d.is_finite() || *d <= 0.0) {
        return Err(ProtocolError::Invalid {
            kind,
            what: format!("cell {bad} depth {} (must be finite and > 0)", depth_m[bad]),
        });
    }
    Ok(GridMsg {
        camera_in_world,
        world_from_camera,
        rows,
        cols,
        depth_m,
    })
}

/// A MISSION body: finite start and goal, speed and hold time finite and >= 0.
fn decode_mission(r: &mut Reader<'_>, body: usize) -> Result<MissionMsg, ProtocolError> {
    let kind = Kind::Mission;
    exact(kind, body, 8 * 8)?;
    let m = MissionMsg {
        start: r.f64s(),
        goal: r.f64s(),
        speed_mps: r.f64(),
        hold_s: r.f64(),
    };
    finite(kind, "mission", &[m.start, m.goal].concat())?;
    if !(m.speed_mps.is_finite() && m.speed_mps >= 0.0 && m.hold_s.is_finite() && m.hold_s >= 0.0) {
        return Err(ProtocolError::Invalid {
            kind,
            what: "speed and hold time must be finite and >= 0".into(),
        });
    }
    Ok(m)
}

/// A TRAJECTORY body: 1..=MAX_TRAJECTORY_POINTS finite (p, v) points at a step dt > 0.
fn decode_trajectory(r: &mut Reader<'_>, body: usize) -> Result<TrajectoryMsg, ProtocolError> {
    let kind = Kind::Trajectory;
    if body < 16 {
        return Err(ProtocolError::Length {
            kind,
            got: body,
            expected: 16,
        });
    }
    let count = r.u32() as usize;
    let _pad = r.u32();
    let dt_s = r.f64();
    if count == 0 || count > MAX_TRAJECTORY_POINTS {
        return Err(ProtocolError::Invalid {
            kind,
            what: format!("{count} points (1..={MAX_TRAJECTORY_POINTS})"),
        });
    }
    exact(kind, body, 16 + count * 48)?;
    if !(dt_s.is_finite() && dt_s > 0.0) {
        return Err(ProtocolError::Invalid {
            kind,
            what: format!("dt {dt_s} s (must be > 0)"),
        });
    }
    let points: Vec<([f64; 3], [f64; 3])> = (0..count).map(|_| (r.f64s(), r.f64s())).collect();
    let flat: Vec<f64> = points
        .iter()
        .flat_map(|(p, v)| p.iter().chain(v))
        .copied()
        .collect();
    finite(kind, "trajectory", &flat)?;
    Ok(TrajectoryMsg { dt_s, points })
}
