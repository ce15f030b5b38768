//! `--engage` / `--arm`: cfmpc's claim to the vehicle. Each request goes to PX4 once a second
//! until `vehicle_status` confirms it once, then never again; after `command_tries` tries
//! without a confirmation cfmpc gives up. A pilot's mode change or disarm after a confirmation,
//! a failsafe, or an odometry gap after the first command end the claim: nothing is sent again in
//! that run, so cfmpc never takes a vehicle back from its pilot or out of PX4's failsafe.

use super::msgs::VehicleStatusView;

/// Seconds between two tries of a pending request (and the wait for PX4's confirmation).
pub const RETRY_S: f64 = 1.0;

/// What cfmpc can ask PX4 for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Request {
    /// `DO_SET_MODE` offboard (`--engage`); confirmed by `nav_state` offboard.
    Offboard,
    /// `COMPONENT_ARM_DISARM` arm (`--arm`); confirmed by `arming_state` armed.
    Arm,
}

impl Request {
    fn name(self) -> &'static str {
        match self {
            Request::Offboard => "offboard mode",
            Request::Arm => "arming",
        }
    }

    fn shown_by(self, s: &VehicleStatusView) -> bool {
        match self {
            Request::Offboard => s.offboard(),
            Request::Arm => s.armed(),
        }
    }
}

/// Where one request stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Progress {
    /// Not asked for (no flag).
    NotAsked,
    /// Sent `tries` times, not confirmed yet.
    Pending { tries: u32 },
    /// PX4 showed it done once: never sent again.
    Confirmed,
    /// No confirmation after the last try: never sent again.
    GaveUp,
    /// The claim ended (pilot, failsafe, odometry gap, the other request given up) before PX4
    /// confirmed it.
    Withdrawn,
}

/// The claim: both requests, their tries and why the claim ended.
#[derive(Debug, Clone)]
pub struct Claim {
    offboard: Progress,
    arm: Progress,
    max_tries: u32,
    last_try_s: Option<f64>,
    ended: bool,
    notes: Vec<String>,
}

impl Claim {
    /// The claim of `--engage` (`offboard`) and `--arm`, giving up after `max_tries` tries.
    pub fn new(offboard: bool, arm: bool, max_tries: u32) -> Self {
        let asked = |on: bool| {
            if on {
                Progress::Pending { tries: 0 }
            } else {
                Progress::NotAsked
            }
        };
        Self {
            offboard: asked(offboard),
            arm: asked(arm),
            max_tries,
            last_try_s: None,
            ended: !offboard && !arm,
            notes: Vec::new(),
        }
    }

    pub fn progress(&self, r: Request) -> Progress {
        match r {
            Request::Offboard => self.offboard,
            Request::Arm => self.arm,
        }
    }

    /// Whether nothing will be sent again in this run.
    pub fn ended(&self) -> bool {
        self.ended
    }

    /// What happened since the last call, one line each (confirmations, the end of the claim).
    pub fn take_notes(&mut self) -> Vec<String> {
        std::mem::take(&mut self.notes)
    }

    fn slot(&mut self, r: Request) -> &mut Progress {
        match r {
            Request::Offboard => &mut self.offboard,
            Request::Arm => &mut self.arm,
        }
    }

    fn any_sent(&self) -> bool {
        [self.offboard, self.arm].iter().any(|p| {
            matches!(p, Progress::Confirmed)
                || matches!(p, Progress::Pending { tries } if *tries > 0)
        })
    }

    /// Ends the claim: pending requests are withdrawn, nothing is sent again.
    fn end(&mut self, why: String) {
        for r in [Request::Offboard, Request::Arm] {
            if matches!(self.progress(r), Progress::Pending { .. }) {
                *self.slot(r) = Progress::Withdrawn;
            }
        }
        self.ended = true;
        self.notes.push(format!(
            "{why}: cfmpc will not arm or switch modes again in this run (heartbeat and setpoints go on while odometry is fresh; PX4 follows them only in offboard)"
        ));
    }

    /// A `vehicle_status` sample: confirms pending requests; a confirmed request undone (the
    /// pilot switched modes or disarmed) or a failsafe ends the claim.
    pub fn on_status(&mut self, s: &VehicleStatusView) {
        if self.ended {
            return;
        }
        for r in [Request::Offboard, Request::Arm] {
            if matches!(self.progress(r), Progress::Pending { .. }) && r.shown_by(s) {
                *self.slot(r) = Progress::Confirmed;
                self.notes
                    .push(format!("PX4 confirmed {}; never sent again", r.name()));
            }
        }
        let undone = [Request::Offboard, Request::Arm]
            .into_iter()
            .find(|r| self.progress(*r) == Progress::Confirmed && !r.shown_by(s));
        if s.failsafe {
            self.end(format!(
                "PX4 reports a failsafe (nav_state {}, arming_state {})",
                s.nav_state, s.arming_state
            ));
        } else if let Some(r) = undone {
            self.end(format!(
                "{} was undone, by the pilot or PX4 (nav_state {}, arming_state {})",
                r.name(),
                s.nav_state,
                s.arming_state
            ));
        }
    }

    /// Odometry went stale: once a command has gone out, the claim ends (when odometry returns
    /// the heartbeat and setpoints resume, the commands do not); before, nothing changes.
    pub fn on_odometry_lost(&mut self) {
        if !self.ended && self.any_sent() {
            self.end("odometry was lost".to_string());
        }
    }

    /// The requests to send at `now_s` (the caller checks that odometry streams): each pending
    /// one, at most once per [`RETRY_S`]; a request still unconfirmed [`RETRY_S`] after its last
    /// try is given up, which ends the claim.
    pub fn due(&mut self, now_s: f64) -> Vec<Request> {
        if self.ended || self.last_try_s.is_some_and(|t| now_s - t < RETRY_S) {
            return Vec::new();
        }
        let out_of_tries = [Request::Offboard, Request::Arm].into_iter().find(
            |r| matches!(self.progress(*r), Progress::Pending { tries } if tries >= self.max_tries),
        );
        if let Some(r) = out_of_tries {
            *self.slot(r) = Progress::GaveUp;
            let why = format!(
                "PX4 did not confirm {} after {} tries (no vehicle_status showing it)",
                r.name(),
                self.max_tries
            );
            self.end(why);
            return Vec::new();
        }
        let mut due = Vec::new();
        for r in [Request::Offboard, Request::Arm] {
            if let Progress::Pending { tries } = self.slot(r) {
                *tries += 1;
                due.push(r);
            }
        }
        if !due.is_empty() {
            self.last_try_s = Some(now_s);
        }
        due
    }
}
