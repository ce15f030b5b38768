//! End-to-end tests of the `depthgen` CLI on tiny settings.

mod cli;
mod hardening;
mod import;
mod rosbag;
mod slurm;
