//! The controller of a flight: the deployment controller in this process, or a `cfmpc` process
//! over the UDP protocol; and what a camera frame hands it.

use depthgen_deploy::collision::smooth::WorldPatch;
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
use depthgen_deploy::nmpc::Nmpc;
use depthgen_deploy::nmpc::model::State;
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
}

/// The controller of one flight: in process, or a cfmpc process (with its config file).
pub(super) enum ControlLink {
    Local(Box<Controller>),
    Remote {
        client: CfmpcClient,
        _config: tempfile::NamedTempFile,
    },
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
            ControllerChoice::Cfmpc { binary } => {
                let mut file = tempfile::NamedTempFile::new()
                    .map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
                serde_json::to_writer(&mut file, &cfg)
                    .map_err(|e| GenError::Plan(format!("cfmpc config: {e}")))?;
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

    pub(super) fn mission(&mut self, stamp_ns: u64, m: MissionMsg) -> Result<(), GenError> {
        match self {
            ControlLink::Local(c) => {
                c.set_mission(stamp_ns, m);
                Ok(())
            }
            ControlLink::Remote { client, .. } => client
                .mission(stamp_ns, m)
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
            (ControlLink::Remote { .. }, FrameObstacles::Patches(_)) => Err(err(
                "cfmpc takes grids: the depth mode runs in process only".into(),
            )),
        }
    }

    pub(super) fn state(&mut self, stamp_ns: u64, s: &StateMsg) -> Result<CommandMsg, GenError> {
        match self {
            ControlLink::Local(c) => Ok(c.on_state(stamp_ns, s)),
            ControlLink::Remote { client, .. } => client
                .state(stamp_ns, s)
                .map_err(|e| GenError::Plan(e.to_string())),
        }
    }

    /// The solver, where it runs in this process (its plan goes into the flight's MCAP).
    pub(super) fn nmpc(&self) -> Option<&Nmpc> {
        match self {
            ControlLink::Local(c) => Some(c.nmpc()),
            ControlLink::Remote { .. } => None,
        }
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
