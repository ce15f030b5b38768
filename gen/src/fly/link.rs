//! The controller of a flight: the deployment controller in this process, or a `cfmpc` process
//! over the UDP protocol; and what a camera frame hands it.

use depthgen_deploy::collision::smooth::WorldPatch;
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
use depthgen_deploy::nmpc::Nmpc;
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::px4::Release;
use depthgen_deploy::px4::autopilot::{AutopilotSetup, CLOCK_OFFSET_US, SimulatedAutopilot};
use depthgen_deploy::px4::bridge::{CommandMode, Px4Config, StampClock};
use depthgen_deploy::runtime::client::CfmpcClient;
use depthgen_deploy::runtime::protocol::{CommandMsg, GridMsg, MissionMsg, StateMsg};
use depthgen_deploy::runtime::{Controller, ControllerConfig};

use crate::GenError;

/// One frame's obstacles on their way to the NMPC, with the camera pose they were seen from.
#[derive(Debug)]
pub(super) struct Delivery {
    pub(super) due_step: u64,
    pub(super) frame_ns: u64,
    pub(super) camera_in_world: [f64; 3],
    pub(super) world_from_camera: [f64; 4],
    pub(super) obstacles: FrameObstacles,
}

/// What a frame tells the controller.
#[derive(Debug)]
pub(super) enum FrameObstacles {
    /// The 4 x 7 grid (oracle, run:DIR): the deployment path, also over the cfmpc protocol.
    Grid(Vec<f32>),
    /// Patches already in the world (depth mode; in process only).
    Patches(Vec<WorldPatch>),
}

/// Which controller closes the loop.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ControllerChoice {
    /// The deployment controller in this process.
    InProcess,
    /// A `cfmpc` process started per flight, over the UDP protocol on loopback.
    Cfmpc { binary: std::path::PathBuf },
    /// A `cfmpc --px4` process per flight, with the simulator playing PX4 over DDS (odometry
    /// in NED out, the setpoints applied through the motor model); grids and the mission go
    /// over UDP as on the drone.
    Px4 {
        binary: std::path::PathBuf,
        release: Release,
        command: CommandMode,
    },
}

/// The controller of one flight: in process, or a cfmpc process (with its config file).
pub(super) enum ControlLink {
    Local(Box<Controller>),
    Remote {
        client: CfmpcClient,
        _config: tempfile::NamedTempFile,
    },
    Px4 {
        client: CfmpcClient,
        autopilot: Box<SimulatedAutopilot>,
        _config: tempfile::NamedTempFile,
    },
}

/// A namespace no other flight uses (flights run in parallel, test processes too).
fn flight_namespace() -> String {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let k = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("depthgen_fly_{}_{k}", std::process::id())
}

fn config_file(cfg: &ControllerConfig) -> Result<tempfile::NamedTempFile, GenError> {
    let mut file =
        tempfile::NamedTempFile::new().map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
    serde_json::to_writer(&mut file, cfg)
        .map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
    Ok(file)
}

impl ControlLink {
    pub(super) fn open(
        choice: &ControllerChoice,
        cfg: ControllerConfig,
        x0: &State,
    ) -> Result<Self, GenError> {
        match choice {
            ControllerChoice::InProcess => Ok(ControlLink::Local(Box::new(
                Controller::new(cfg, x0).map_err(|e| GenError::Plan(e.to_string()))?,
            ))),
            ControllerChoice::Px4 {
                binary,
                release,
                command,
            } => Self::open_px4(binary, *release, *command, cfg, x0),
            ControllerChoice::Cfmpc { binary } => {
                let file = config_file(&cfg)?;
                let client =
                    CfmpcClient::spawn(binary, file.path(), std::time::Duration::from_secs(5))
                        .map_err(|e| GenError::Plan(e.to_string()))?;
                Ok(ControlLink::Remote {
                    client,
                    _config: file,
                })
            }
        }
    }

    /// cfmpc --px4 and the simulated PX4 on a namespace of the flight's own; cfmpc's state
    /// timeout is the simulator's pace, not PX4's (the simulator may run slower than real time).
    fn open_px4(
        binary: &std::path::Path,
        release: Release,
        command: CommandMode,
        mut cfg: ControllerConfig,
        x0: &State,
    ) -> Result<Self, GenError> {
        let err = |e: String| GenError::Plan(format!("--controller px4: {e}"));
        // The simulator's clock is its own (stamps in simulated time, lockstep).
        cfg.px4 = Some(Px4Config {
            odometry_timeout_s: 5.0,
            stamp_clock: StampClock::FreeRunning,
            ..Px4Config::default()
        });
        let quad = cfg.nmpc.quadrotor.clone();
        let motors = cfg
            .px4
            .as_ref()
            .map(|p| p.motor_model(&quad))
            .ok_or_else(|| err("no px4 config".into()))?;
        let file = config_file(&cfg)?;
        let namespace = flight_namespace();
        let args: Vec<String> = [
            "--px4",
            release.name(),
            "--px4-namespace",
            &namespace,
            "--px4-command",
            command.name(),
        ]
        .map(String::from)
        .to_vec();
        let client = CfmpcClient::spawn_with(
            None,
            binary,
            file.path(),
            &args,
            std::time::Duration::from_secs(5),
        )
        .map_err(|e| err(e.to_string()))?;
        let domain =
            depthgen_deploy::px4::dds::domain_from_env().map_err(|e| err(e.to_string()))?;
        let setup = AutopilotSetup {
            domain,
            release,
            namespace: &namespace,
            mode: command,
            motors: &motors,
            quad: &quad,
        };
        let hover = StateMsg {
            p: [x0[0], x0[1], x0[2]],
            v: [0.0; 3],
            q: [x0[6], x0[7], x0[8], x0[9]],
            w: [0.0; 3],
        };
        let autopilot =
            SimulatedAutopilot::open(&setup, &hover, std::time::Duration::from_secs(20))
                .map_err(|e| err(e.to_string()))?;
        Ok(ControlLink::Px4 {
            client,
            autopilot: Box::new(autopilot),
            _config: file,
        })
    }

    pub(super) fn mission(&mut self, stamp_ns: u64, m: MissionMsg) -> Result<(), GenError> {
        match self {
            ControlLink::Local(c) => {
                c.set_mission(stamp_ns, m);
                Ok(())
            }
            ControlLink::Remote { client, .. } => client
                .mission(stamp_ns, m)
                .map_err(|e| GenError::Plan(e.to_string())),
            // PX4's clock (the state stamps cfmpc sees) runs CLOCK_OFFSET_US ahead.
            ControlLink::Px4 { client, .. } => client
                .mission(stamp_ns + CLOCK_OFFSET_US * 1000, m)
                .map_err(|e| GenError::Plan(e.to_string())),
        }
    }

    pub(super) fn deliver(&mut self, d: Delivery) -> Result<(), GenError> {
        let err = |e: String| GenError::Plan(format!("obstacles: {e}"));
        let (frame_ns, pc, qc) = (d.frame_ns, d.camera_in_world, d.world_from_camera);
        match (self, d.obstacles) {
            (ControlLink::Local(c), FrameObstacles::Grid(depth_m)) => c
                .on_grid(frame_ns, &grid_msg(pc, qc, depth_m))
                .map_err(|e| err(e.to_string())),
            (ControlLink::Local(c), FrameObstacles::Patches(p)) => c
                .on_patches(frame_ns, pc, qc, p)
                .map_err(|e| err(e.to_string())),
            (ControlLink::Remote { client, .. }, FrameObstacles::Grid(depth_m)) => client
                .grid(frame_ns, &grid_msg(pc, qc, depth_m))
                .map_err(|e| err(e.to_string())),
            (ControlLink::Px4 { client, .. }, FrameObstacles::Grid(depth_m)) => client
                .grid(
                    frame_ns + CLOCK_OFFSET_US * 1000,
                    &grid_msg(pc, qc, depth_m),
                )
                .map_err(|e| err(e.to_string())),
            (ControlLink::Remote { .. } | ControlLink::Px4 { .. }, FrameObstacles::Patches(_)) => {
                Err(err(
                    "cfmpc takes grids: the depth mode runs in process only".into(),
                ))
            }
        }
    }

    pub(super) fn state(&mut self, stamp_ns: u64, s: &StateMsg) -> Result<CommandMsg, GenError> {
        match self {
            ControlLink::Local(c) => Ok(c.on_state(stamp_ns, s)),
            ControlLink::Remote { client, .. } => client
                .state(stamp_ns, s)
                .map_err(|e| GenError::Plan(e.to_string())),
            ControlLink::Px4 { autopilot, .. } => {
                let rotor_krpm = autopilot
                    .step(s, stamp_ns / 1000)
                    .map_err(|e| GenError::Plan(e.to_string()))?;
                // PX4 reports no solver status: only the command comes back.
                Ok(CommandMsg {
                    rotor_krpm,
                    status: 0,
                    qp_iterations: 0,
                    solve_us: 0.0,
                    collision_probability: 0.0,
                    obstacles: 0,
                })
            }
        }
    }

    /// Whether the commands carry the controller's collision probability c (PX4 returns only
    /// the motor command).
    pub(super) fn carries_c(&self) -> bool {
        !matches!(self, ControlLink::Px4 { .. })
    }

    /// The controller, where it runs in this process.
    pub(super) fn controller(&self) -> Option<&Controller> {
        match self {
            ControlLink::Local(c) => Some(c.as_ref()),
            ControlLink::Remote { .. } | ControlLink::Px4 { .. } => None,
        }
    }

    /// The solver, where it runs in this process (its plan goes into the flight's MCAP).
    pub(super) fn nmpc(&self) -> Option<&Nmpc> {
        self.controller().map(Controller::nmpc)
    }
}

fn grid_msg(camera_in_world: [f64; 3], world_from_camera: [f64; 4], depth_m: Vec<f32>) -> GridMsg {
    GridMsg {
        camera_in_world,
        world_from_camera,
        rows: GRID_ROWS as u16,
        cols: GRID_COLS as u16,
        depth_m,
    }
}
