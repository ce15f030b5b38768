//! Simulated flight datasets: procedural MuJoCo worlds, a 1.3 kg quadrotor flown by an SE(3)
//! controller along minimum-jerk flights, offscreen RGB + exact depth, written as MCAP.

/// Generator config (TOML), validated before any work, with errors naming the key.
pub mod config;
/// SE(3) geometric tracking controller.
pub mod controller;
/// Dataset generation: parallel sequences, resume, shards, manifest; and shard merging.
pub mod dataset;
/// The quadrotor's MJCF and camera mounting.
pub mod drone;
/// Closed-loop flights: MuJoCo plant, camera, perception, collision-aware NMPC; outcomes.
pub mod fly;
/// Pictures of a dataset: frames with labels, depth, histograms, world maps.
pub mod inspect;
/// Joining shard manifests into one dataset.
pub mod merge;
/// Whether a world can be flown at all: a grid search at flight altitude.
pub mod passage;
/// The simulated plant: MuJoCo stepped in halves, rotors with their lag, contacts, camera.
mod plant;
/// Offscreen RGB + depth rendering of the drone camera.
pub mod render;
/// One sequence: its world and flight from the seed, and the simulation loop.
pub mod sequence;
/// Minimum-jerk reference flights through free space.
pub mod trajectory;
/// Procedural indoor worlds as MJCF, with exact signed distances for planning.
pub mod world;

pub use config::GenConfig;
pub use dataset::{GenReport, RunOptions, generate};
pub use world::{Family, World};

use std::path::PathBuf;

/// Errors of the generator.
#[derive(Debug, thiserror::Error)]
pub enum GenError {
    #[error(transparent)]
    Config(#[from] config::ConfigError),
    #[error(transparent)]
    Dataset(#[from] depthgen_datasets::DatasetError),
    #[error("MuJoCo: {0}")]
    Mujoco(String),
    #[error("rendering: {0}")]
    Render(String),
    #[error("encoding: {0}")]
    Encode(String),
    #[error("planning: {0}")]
    Plan(String),
    #[error("merge: {0}")]
    Merge(String),
    #[error(transparent)]
    Plot(#[from] depthgen_plot::PlotError),
    #[error("the writer thread stopped")]
    WriterGone,
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

impl GenError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
}
