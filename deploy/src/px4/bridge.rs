//! The offboard policy between the controller and PX4, without transport: odometry in (checked,
//! converted), the NMPC's command out in the chosen form, the heartbeat while odometry is fresh,
//! the vehicle commands only when asked and only until PX4 confirms them ([`Claim`]), and a
//! count of every event. `cfmpc --px4` drives it
//! from DDS; tests drive it with a clock of their own.

use serde::{Deserialize, Serialize};

use super::claim::{Claim, Progress, Request};
use super::frames::{self, OdometryError};
use super::motors::{self, Allocation, MotorModel, MotorModelError};
use super::msgs::{
    ActuatorMotors, OffboardControlMode, VehicleAxisSetpoint, VehicleCommand, VehicleOdometry,
    VehicleRatesSetpoint, VehicleStatusView,
};
use crate::quadrotor::QuadrotorParams;
use crate::runtime::protocol::{CommandMsg, StateMsg, status};

/// What cfmpc sends PX4 as the NMPC's first input (`--px4-command`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CommandMode {
    /// `vehicle_thrust_setpoint` + `vehicle_torque_setpoint`, PX4's allocator maps them to motors.
    ThrustTorque,
    /// `actuator_motors`: per-motor commands, PX4 only outputs them.
    Motors,
    /// `vehicle_rates_setpoint`: the NMPC's next body rates and collective thrust; PX4's rate
    /// loop closes.
    Rates,
}

impl CommandMode {
    pub const ALL: [CommandMode; 3] = [
        CommandMode::ThrustTorque,
        CommandMode::Motors,
        CommandMode::Rates,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CommandMode::ThrustTorque => "thrust-torque",
            CommandMode::Motors => "motors",
            CommandMode::Rates => "rates",
        }
    }

    /// The heartbeat that tells PX4 which setpoint to follow.
    pub fn heartbeat(self, timestamp_us: u64) -> OffboardControlMode {
        OffboardControlMode {
            timestamp: timestamp_us,
            body_rate: self == CommandMode::Rates,
            thrust_and_torque: self == CommandMode::ThrustTorque,
            direct_actuator: self == CommandMode::Motors,
            ..OffboardControlMode::default()
        }
    }
}

impl std::str::FromStr for CommandMode {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        CommandMode::ALL
            .into_iter()
            .find(|m| m.name() == s)
            .ok_or_else(|| {
                format!("'{s}' is not a PX4 command mode (expected thrust-torque, motors or rates)")
            })
    }
}

/// The clock PX4's odometry stamps are on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum StampClock {
    /// ROS time, the companion's system clock (PX4's `UXRCE_DDS_SYNCT` = 1, its default): a
    /// stamp is checked against cfmpc's own clock.
    RosTime,
    /// A clock of PX4's own (PX4's boot time without `UXRCE_DDS_SYNCT`, a simulator's time):
    /// a stamp may run ahead of the previous accepted one by no more than the time between
    /// their arrivals plus `odometry_timeout_s` (a late sample, then a fresh one) plus
    /// `stamp_ahead_s`.
    FreeRunning,
}

/// The `px4` section of cfmpc's config: the motor model and the offboard timing.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Px4Config {
    /// The airframe's rotors as PX4's `CA_ROTORn_*` [default: the NMPC's quadrotor in PX4's
    /// quad-X order].
    pub motors: Option<MotorModel>,
    /// Odometry older than this on cfmpc's clock stops the heartbeat and the setpoints, so
    /// PX4's offboard-loss failsafe (`COM_OF_LOSS_T`) takes over, s.
    pub odometry_timeout_s: f64,
    /// Heartbeat (`offboard_control_mode`) rate, Hz (PX4 needs >= 2; >= 10 recommended).
    pub heartbeat_hz: f64,
    /// Streaming this long before `--engage` / `--arm` send their commands, s.
    pub engage_after_s: f64,
    /// Tries of each of `--engage` / `--arm` (one a second) before cfmpc gives up on PX4's
    /// confirmation and ends its claim.
    pub command_tries: u32,
    /// The clock of the odometry stamps (`timestamp_sample`).
    pub stamp_clock: StampClock,
    /// How far a stamp may run ahead of cfmpc's clock (ros-time) or of the previous stamp
    /// (free-running, see [`StampClock`]), s. A sample further ahead is refused and never
    /// becomes the reference later samples are ordered by.
    pub stamp_ahead_s: f64,
}

impl Default for Px4Config {
    fn default() -> Self {
        Self {
            motors: None,
            odometry_timeout_s: 0.1,
            heartbeat_hz: 20.0,
            engage_after_s: 1.0,
            command_tries: 5,
            stamp_clock: StampClock::RosTime,
            stamp_ahead_s: 0.05,
        }
    }
}

impl Px4Config {
    pub fn validate(&self) -> Result<(), String> {
        let range = |name: &str, v: f64, lo: f64, hi: f64| {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(format!("px4.{name} = {v}: expected {lo}..={hi}"))
            }
        };
        range("odometry_timeout_s", self.odometry_timeout_s, 0.005, 5.0)?;
        range("heartbeat_hz", self.heartbeat_hz, 10.0, 1000.0)?;
        range("engage_after_s", self.engage_after_s, 0.0, 60.0)?;
        range("stamp_ahead_s", self.stamp_ahead_s, 0.001, 5.0)?;
        if !(1..=60).contains(&self.command_tries) {
            return Err(format!(
                "px4.command_tries = {}: expected 1..=60",
                self.command_tries
            ));
        }
        if let Some(m) = &self.motors {
            m.validate().map_err(|e| e.to_string())?;
        }
        Ok(())
    }

    /// The motor model in use.
    pub fn motor_model(&self, quad: &QuadrotorParams) -> MotorModel {
        self.motors
            .clone()
            .unwrap_or_else(|| MotorModel::quad_x(quad))
    }
}

/// Every event of the PX4 link, counted (printed at exit, logged as they happen).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counters {
    pub odometry: u64,
    pub odometry_refused: u64,
    pub odometry_out_of_order: u64,
    /// Odometry whose stamp is outside the window around cfmpc's clock or jumps ahead.
    pub odometry_stamp_refused: u64,
    pub setpoints: u64,
    pub heartbeats: u64,
    pub hover_fallbacks: u64,
    pub stale_stops: u64,
    pub vehicle_commands: u64,
    /// `--engage` / `--arm` given up: PX4 did not confirm them in `command_tries` tries.
    pub commands_given_up: u64,
    /// 1 once the claim ended (pilot, failsafe, odometry gap, given up).
    pub claim_ended: u64,
    pub status_refused: u64,
}

/// One command for PX4, in the form of the command mode.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Setpoint {
    ThrustTorque {
        thrust: VehicleAxisSetpoint,
        torque: VehicleAxisSetpoint,
    },
    Motors(ActuatorMotors),
    Rates(VehicleRatesSetpoint),
}

/// A checked odometry sample: the state, its stamp (ns, PX4's `timestamp_sample`) and when
/// cfmpc received it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Odometry {
    pub state: StateMsg,
    pub stamp_ns: u64,
}

/// The link's policy and counters.
#[derive(Debug)]
pub struct Bridge {
    mode: CommandMode,
    cfg: Px4Config,
    quad: QuadrotorParams,
    allocation: Allocation,
    claim: Claim,
    pub counters: Counters,
    last_sample_us: Option<u64>,
    /// cfmpc clock (s) of the newest odometry (its arrival).
    last_odometry_s: Option<f64>,
    streaming_since_s: Option<f64>,
    stale: bool,
    last_heartbeat_s: Option<f64>,
    status: Option<VehicleStatusView>,
}

impl Bridge {
    pub fn new(
        mode: CommandMode,
        cfg: Px4Config,
        quad: QuadrotorParams,
        engage: bool,
        arm: bool,
    ) -> Result<Self, MotorModelError> {
        let allocation = Allocation::new(&cfg.motor_model(&quad))?;
        let claim = Claim::new(engage, arm, cfg.command_tries);
        Ok(Self {
            mode,
            cfg,
            quad,
            allocation,
            claim,
            counters: Counters::default(),
            last_sample_us: None,
            last_odometry_s: None,
            streaming_since_s: None,
            stale: false,
            last_heartbeat_s: None,
            status: None,
        })
    }

    pub fn mode(&self) -> CommandMode {
        self.mode
    }

    /// An odometry sample received at `now_s` (cfmpc's monotonic clock) when the system clock
    /// reads `clock_us` (ROS time): the state estimate, or why it is refused (unknown frame,
    /// non-finite, not a unit quaternion, a stamp outside the window, older than the newest).
    pub fn on_odometry(
        &mut self,
        o: &VehicleOdometry,
        now_s: f64,
        clock_us: u64,
    ) -> Result<Odometry, String> {
        let state = frames::state_from_odometry(o).map_err(|e: OdometryError| {
            self.counters.odometry_refused += 1;
            format!("odometry refused: {e}")
        })?;
        if let Err(e) = self.check_stamp(o.timestamp_sample, now_s, clock_us) {
            self.counters.odometry_stamp_refused += 1;
            return Err(format!("odometry refused: {e}"));
        }
        if let Some(last) = self.last_sample_us
            && o.timestamp_sample <= last
        {
            self.counters.odometry_out_of_order += 1;
            return Err(format!(
                "odometry refused: timestamp_sample {} us is not after the previous {last} us",
                o.timestamp_sample
            ));
        }
        self.counters.odometry += 1;
        self.last_sample_us = Some(o.timestamp_sample);
        self.last_odometry_s = Some(now_s);
        if self.stale {
            self.stale = false;
            self.streaming_since_s = None;
        }
        self.streaming_since_s.get_or_insert(now_s);
        Ok(Odometry {
            state,
            stamp_ns: o.timestamp_sample.saturating_mul(1000),
        })
    }

    /// The stamp window: with ros-time, not more than `stamp_ahead_s` ahead of `clock_us` and
    /// not older than `odometry_timeout_s` (stale by its stamp, not only by its arrival); with
    /// a free-running clock, no jump ahead of the previous accepted stamp (see [`StampClock`]).
    fn check_stamp(&self, sample_us: u64, now_s: f64, clock_us: u64) -> Result<(), String> {
        if self.cfg.stamp_clock == StampClock::RosTime {
            return self.check_against_clock(sample_us, clock_us);
        }
        let ahead_us = self.cfg.stamp_ahead_s * 1e6;
        if let (Some(last_us), Some(last_s)) = (self.last_sample_us, self.last_odometry_s) {
            let jump_us = sample_us as f64 - last_us as f64;
            let allowed_us =
                ((now_s - last_s).max(0.0) + self.cfg.odometry_timeout_s) * 1e6 + ahead_us;
            if jump_us > allowed_us {
                return Err(format!(
                    "timestamp_sample {sample_us} us jumps {:.3} s past the previous sample, which arrived {:.3} s earlier",
                    jump_us * 1e-6,
                    now_s - last_s
                ));
            }
        }
        Ok(())
    }

    /// ros-time: within `stamp_ahead_s` ahead of and `odometry_timeout_s` behind `clock_us`.
    fn check_against_clock(&self, sample_us: u64, clock_us: u64) -> Result<(), String> {
        let offset_s = (sample_us as f64 - clock_us as f64) * 1e-6;
        if offset_s > self.cfg.stamp_ahead_s {
            return Err(format!(
                "timestamp_sample {sample_us} us is {offset_s:.3} s ahead of this computer's clock (px4.stamp_ahead_s = {}; PX4 needs UXRCE_DDS_SYNCT, or set px4.stamp_clock = \"free-running\")",
                self.cfg.stamp_ahead_s
            ));
        }
        if -offset_s > self.cfg.odometry_timeout_s {
            return Err(format!(
                "timestamp_sample {sample_us} us is {:.3} s old (px4.odometry_timeout_s = {})",
                -offset_s, self.cfg.odometry_timeout_s
            ));
        }
        Ok(())
    }

    /// A `vehicle_status` sample (arming and navigation state, the system id commands target):
    /// confirms `--engage` / `--arm`, or ends the claim (the pilot's mode change or disarm, a
    /// failsafe).
    pub fn on_status(&mut self, s: VehicleStatusView) {
        self.status = Some(s);
        self.claim.on_status(&s);
        self.count_claim();
    }

    /// The claim of `--engage` / `--arm`.
    pub fn claim(&self) -> &Claim {
        &self.claim
    }

    /// The claim's news since the last call (confirmations, its end), one line each.
    pub fn take_notes(&mut self) -> Vec<String> {
        self.claim.take_notes()
    }

    fn count_claim(&mut self) {
        self.counters.claim_ended = u64::from(self.claim.ended() && self.claim_was_asked());
        self.counters.commands_given_up = [Request::Offboard, Request::Arm]
            .into_iter()
            .filter(|r| self.claim.progress(*r) == Progress::GaveUp)
            .count() as u64;
    }

    fn claim_was_asked(&self) -> bool {
        [Request::Offboard, Request::Arm]
            .into_iter()
            .any(|r| self.claim.progress(r) != Progress::NotAsked)
    }

    pub fn status(&self) -> Option<&VehicleStatusView> {
        self.status.as_ref()
    }

    /// Whether odometry is fresh at `now_s`; the first time it is not, the stop is counted and
    /// `Some(message)` says so once.
    pub fn check_stale(&mut self, now_s: f64) -> Option<String> {
        let last = self.last_odometry_s?;
        let age = now_s - last;
        if age > self.cfg.odometry_timeout_s && !self.stale {
            self.stale = true;
            self.counters.stale_stops += 1;
            self.claim.on_odometry_lost();
            self.count_claim();
            return Some(format!(
                "no odometry for {age:.3} s (> {} s): heartbeat and setpoints stopped, PX4's offboard-loss failsafe takes over",
                self.cfg.odometry_timeout_s
            ));
        }
        None
    }

    /// Setpoints may go out: odometry has come and is not stale.
    pub fn streaming(&self) -> bool {
        self.last_odometry_s.is_some() && !self.stale
    }

    /// The heartbeat due at `now_s`, if any: at `heartbeat_hz` from start-up until odometry
    /// first goes stale, then only while it is fresh.
    pub fn heartbeat_due(&mut self, now_s: f64, timestamp_us: u64) -> Option<OffboardControlMode> {
        if self.stale {
            return None;
        }
        let period = 1.0 / self.cfg.heartbeat_hz;
        if self.last_heartbeat_s.is_some_and(|t| now_s - t < period) {
            return None;
        }
        // Keep the phase: a late tick does not shift the next one.
        self.last_heartbeat_s = Some(match self.last_heartbeat_s {
            Some(t) if now_s - t < 2.0 * period => t + period,
            _ => now_s,
        });
        self.counters.heartbeats += 1;
        Some(self.mode.heartbeat(timestamp_us))
    }

    /// The setpoint for the controller's command (`next_rates_flu`: the NMPC's body rates at
    /// the next node, for the rates mode), stamped with the state's sample time.
    pub fn setpoint(
        &mut self,
        cmd: &CommandMsg,
        next_rates_flu: Option<[f64; 3]>,
        timestamp_us: u64,
        sample_us: u64,
    ) -> Option<Setpoint> {
        if !self.streaming() {
            return None;
        }
        if cmd.status & status::HOVER_FALLBACK != 0 {
            self.counters.hover_fallbacks += 1;
        }
        self.counters.setpoints += 1;
        let (thrust_n, torque) = motors::wrench_from_rotor_krpm(&self.quad, cmd.rotor_krpm);
        let solved = cmd.status & status::SOLVED != 0;
        Some(match self.mode {
            CommandMode::ThrustTorque => {
                let n = self.allocation.normalise(thrust_n, torque);
                let axis = |xyz| VehicleAxisSetpoint {
                    timestamp: timestamp_us,
                    timestamp_sample: sample_us,
                    xyz,
                };
                Setpoint::ThrustTorque {
                    thrust: axis(n.thrust),
                    torque: axis(n.torque),
                }
            }
            CommandMode::Motors => {
                let mut control = [f32::NAN; ActuatorMotors::NUM_CONTROLS];
                for (c, u) in control
                    .iter_mut()
                    .zip(self.allocation.motor_commands(thrust_n, torque))
                {
                    *c = u;
                }
                Setpoint::Motors(ActuatorMotors {
                    timestamp: timestamp_us,
                    timestamp_sample: sample_us,
                    reversible_flags: 0,
                    control,
                })
            }
            CommandMode::Rates => {
                let n = self.allocation.normalise(thrust_n, [0.0; 3]);
                let rates = match next_rates_flu {
                    Some(w) if solved && w.iter().all(|v| v.is_finite()) => frames::frd_to_flu(w),
                    _ => [0.0; 3],
                };
                Setpoint::Rates(VehicleRatesSetpoint {
                    timestamp: timestamp_us,
                    roll: rates[0] as f32,
                    pitch: rates[1] as f32,
                    yaw: rates[2] as f32,
                    thrust_body: n.thrust,
                    reset_integral: false,
                })
            }
        })
    }

    /// The vehicle commands due at `now_s`: only with `--engage` / `--arm`, only after
    /// `engage_after_s` of streaming, each once a second until PX4 confirms it once ([`Claim`]).
    pub fn vehicle_commands_due(&mut self, now_s: f64, timestamp_us: u64) -> Vec<VehicleCommand> {
        let Some(since) = self.streaming_since_s else {
            return Vec::new();
        };
        if !self.streaming() || now_s - since < self.cfg.engage_after_s {
            return Vec::new();
        }
        let due = self.claim.due(now_s);
        self.count_claim();
        let target = self.status.map_or(1, |s| s.system_id.max(1));
        let command = |command, param1, param2| VehicleCommand {
            timestamp: timestamp_us,
            param1,
            param2,
            command,
            target_system: target,
            target_component: 1,
            source_system: 1,
            source_component: 1,
            from_external: true,
            ..VehicleCommand::default()
        };
        let out: Vec<VehicleCommand> = due
            .into_iter()
            .map(|r| match r {
                Request::Offboard => command(
                    VehicleCommand::DO_SET_MODE,
                    1.0,
                    VehicleCommand::PX4_CUSTOM_MAIN_MODE_OFFBOARD,
                ),
                Request::Arm => command(VehicleCommand::COMPONENT_ARM_DISARM, 1.0, 0.0),
            })
            .collect();
        self.counters.vehicle_commands += out.len() as u64;
        out
    }

    /// The hover value of the command mode's thrust (normalised, FRD z): what PX4 receives when
    /// the NMPC hovers.
    pub fn hover_thrust(&self) -> f32 {
        self.allocation
            .normalise(self.quad.mass_kg * crate::quadrotor::GRAVITY, [0.0; 3])
            .thrust[2]
    }
}
