//! PX4 played by a simulator: the odometry of the simulated state goes out over DDS, cfmpc's
//! setpoint for that sample comes back and is applied the way PX4 would (the allocator's
//! inverse of the normalisation, or the motor commands themselves) as rotor speeds of the
//! simulated quadrotor. Lock-step: one setpoint per odometry sample.

use std::time::{Duration, Instant};

use super::Release;
use super::bridge::CommandMode;
use super::dds::{AutopilotLink, DdsError};
use super::frames;
use super::motors::{Allocation, MotorModel, MotorModelError};
use crate::quadrotor::QuadrotorParams;
use crate::runtime::protocol::StateMsg;

/// PX4's clock runs this far ahead of the simulator's, so link set-up samples precede the
/// flight's first one, µs.
pub const CLOCK_OFFSET_US: u64 = 1_000_000;

/// The span of the set-up samples' stamps, just below [`CLOCK_OFFSET_US`] (at 50 ms a try,
/// longer than any set-up timeout).
const SETUP_STAMPS_US: u64 = 10_000;

/// Why the simulated autopilot cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum AutopilotError {
    #[error(transparent)]
    Dds(#[from] DdsError),
    #[error(transparent)]
    Motors(#[from] MotorModelError),
    #[error("simulated PX4: {0}")]
    Link(String),
}

/// Where and how the simulated PX4 talks: the DDS domain, release and namespace cfmpc uses, the
/// command mode, and the airframe.
#[derive(Debug, Clone, Copy)]
pub struct AutopilotSetup<'a> {
    pub domain: u16,
    pub release: Release,
    pub namespace: &'a str,
    pub mode: CommandMode,
    pub motors: &'a MotorModel,
    pub quad: &'a QuadrotorParams,
}

/// The simulator's PX4: its DDS end and the motor model it applies setpoints through.
#[derive(Debug)]
pub struct SimulatedAutopilot {
    link: AutopilotLink,
    mode: CommandMode,
    quad: QuadrotorParams,
    allocation: Allocation,
    effectiveness: nalgebra::DMatrix<f64>,
    reply_timeout: Duration,
    /// Heartbeats seen (PX4 would leave offboard without them).
    pub heartbeats: u64,
}

impl SimulatedAutopilot {
    /// Opens PX4's end on `namespace` and waits (up to `setup_timeout`) until cfmpc answers:
    /// its heartbeat arrives, then a set-up odometry sample (stamped before the flight) gets
    /// its setpoint back.
    pub fn open(
        setup: &AutopilotSetup<'_>,
        hover: &StateMsg,
        setup_timeout: Duration,
    ) -> Result<Self, AutopilotError> {
        let AutopilotSetup {
            domain,
            release,
            namespace,
            mode,
            motors,
            quad,
        } = *setup;
        if mode == CommandMode::Rates {
            return Err(AutopilotError::Link(
                "the rates mode needs PX4's rate controller, which the simulator does not have: use thrust-torque or motors".into(),
            ));
        }
        let mut ap = Self {
            link: AutopilotLink::open(domain, release, namespace)?,
            mode,
            quad: quad.clone(),
            allocation: Allocation::new(motors)?,
            effectiveness: motors.effectiveness(),
            reply_timeout: setup_timeout,
            heartbeats: 0,
        };
        let start = Instant::now();
        while ap.heartbeats == 0 {
            ap.heartbeats += ap.link.poll().heartbeats.len() as u64;
            if start.elapsed() > setup_timeout {
                return Err(AutopilotError::Link(format!(
                    "no heartbeat from cfmpc within {:.1} s",
                    setup_timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        // Set-up samples a microsecond apart just below CLOCK_OFFSET_US until one is answered
        // (both directions matched): the first flight sample follows the last one closely, as
        // cfmpc's stamp check wants of a free-running clock.
        let mut k = CLOCK_OFFSET_US - SETUP_STAMPS_US;
        loop {
            if ap.exchange(hover, k, Duration::from_millis(50)).is_ok() {
                break;
            }
            k += 1;
            if start.elapsed() > setup_timeout || k >= CLOCK_OFFSET_US {
                return Err(AutopilotError::Link(format!(
                    "cfmpc answered no odometry within {:.1} s",
                    setup_timeout.as_secs_f64()
                )));
            }
        }
        ap.reply_timeout = Duration::from_secs(5);
        Ok(ap)
    }

    /// The rotor speeds (krpm) PX4 would apply for the state at simulator time `sim_us`.
    pub fn step(&mut self, state: &StateMsg, sim_us: u64) -> Result<[f64; 4], AutopilotError> {
        self.exchange(state, sim_us + CLOCK_OFFSET_US, self.reply_timeout)
    }

    fn exchange(
        &mut self,
        state: &StateMsg,
        sample_us: u64,
        timeout: Duration,
    ) -> Result<[f64; 4], AutopilotError> {
        self.link
            .publish_odometry(frames::odometry_from_state(state, sample_us))?;
        let start = Instant::now();
        // Thrust and torque are two topics: they may arrive in different polls.
        let (mut thrust, mut torque) = (None, None);
        loop {
            let inbox = self.link.poll();
            self.heartbeats += inbox.heartbeats.len() as u64;
            let of_sample = |v: &[super::msgs::VehicleAxisSetpoint]| {
                v.iter()
                    .rev()
                    .find(|s| s.timestamp_sample == sample_us)
                    .map(|s| s.xyz)
            };
            thrust = thrust.or(of_sample(&inbox.thrust));
            torque = torque.or(of_sample(&inbox.torque));
            let wrench = match self.mode {
                CommandMode::ThrustTorque => match (thrust, torque) {
                    (Some(t), Some(q)) => Some(self.allocation.wrench_of_normalised(t, q)),
                    _ => None,
                },
                CommandMode::Motors => inbox
                    .motors
                    .iter()
                    .rev()
                    .find(|m| m.timestamp_sample == sample_us)
                    .map(|m| {
                        self.allocation
                            .wrench_of_motors(&self.effectiveness, &m.control)
                    }),
                CommandMode::Rates => None,
            };
            if let Some((thrust_n, torque)) = wrench {
                return Ok(self.quad.allocate(thrust_n, torque));
            }
            if start.elapsed() > timeout {
                return Err(AutopilotError::Link(format!(
                    "no setpoint for odometry sample {sample_us} us within {:.2} s",
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_micros(100));
        }
    }
}
