//! What a flight measures of itself (speeds, path, c, clearance) and the judge of its outcome.

use super::pictures::PathSample;
use super::sensing::GridCheck;
use super::{FlightResult, FlyConfig, Outcome};
use crate::controller::BodyState;
use depthgen_deploy::collision::risk::GridRisk;

/// Running figures of one flight, at the physics step (clearance) and control rate (the rest).
#[derive(Debug)]
pub(super) struct FlightLog {
    pub(super) path: Vec<PathSample>,
    pub(super) min_clearance_m: f64,
    path_length_m: f64,
    max_speed: f64,
    speed_sum: f64,
    speed_n: u64,
    c_sum: f64,
    c_n: u64,
    c_max: f64,
    /// A control step whose c the link did not carry.
    c_unknown: bool,
    last_p: [f64; 3],
}

impl FlightLog {
    pub(super) fn new(start: [f64; 3]) -> Self {
        Self {
            path: Vec::new(),
            min_clearance_m: f64::INFINITY,
            path_length_m: 0.0,
            max_speed: 0.0,
            speed_sum: 0.0,
            speed_n: 0,
            c_sum: 0.0,
            c_n: 0,
            c_max: 0.0,
            c_unknown: false,
            last_p: start,
        }
    }

    /// The distance to the nearest surface at this physics step, m.
    pub(super) fn clearance(&mut self, sdf_m: f64) {
        self.min_clearance_m = self.min_clearance_m.min(sdf_m);
    }

    /// One control step's c (`None`: the link does not carry it), speed and path; every other
    /// step also a picture sample.
    pub(super) fn control_step(
        &mut self,
        time_ns: u64,
        state: &BodyState,
        p_ref: [f64; 3],
        c: Option<f64>,
        sample: bool,
    ) {
        let p: [f64; 3] = state.p.into();
        match c {
            Some(c) => {
                self.c_sum += c;
                self.c_n += 1;
                self.c_max = self.c_max.max(c);
            }
            None => self.c_unknown = true,
        }
        let speed = state.v.norm();
        self.max_speed = self.max_speed.max(speed);
        self.speed_sum += speed;
        self.speed_n += 1;
        self.path_length_m += (0..3)
            .map(|i| (p[i] - self.last_p[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        self.last_p = p;
        if sample {
            let t = time_ns as f64 * 1e-9;
            // Without c (PX4) the path is drawn at c = 0; the title says n/a.
            self.path.push(PathSample {
                t,
                p,
                p_ref,
                c: c.unwrap_or(0.0),
            });
        }
    }

    /// The flight's result from its figures.
    pub(super) fn result(
        &self,
        verdict: Verdict,
        grid: GridCheck,
        learned_grid: Option<GridRisk>,
    ) -> FlightResult {
        let mean = |sum: f64, n: u64| if n > 0 { sum / n as f64 } else { 0.0 };
        FlightResult {
            world: verdict.world,
            world_seed: verdict.world_seed,
            perception: verdict.perception,
            outcome: verdict.outcome,
            contact_geom: verdict.contact_geom,
            time_s: verdict.time_s,
            path_length_m: self.path_length_m,
            mean_speed_mps: mean(self.speed_sum, self.speed_n),
            max_speed_mps: self.max_speed,
            min_clearance_m: self.min_clearance_m,
            mean_c: (!self.c_unknown).then(|| mean(self.c_sum, self.c_n)),
            max_c: (!self.c_unknown).then_some(self.c_max),
            grid_short_frames: grid.short_frames,
            grid_frames: grid.frames,
            grid_short_mean_m: grid.short_mean_m(),
            learned_grid,
        }
    }
}

/// How and when a flight ended, and which flight it was.
#[derive(Debug)]
pub(super) struct Verdict {
    pub(super) world: u32,
    pub(super) world_seed: u64,
    pub(super) perception: String,
    pub(super) outcome: Outcome,
    pub(super) contact_geom: Option<String>,
    pub(super) time_s: f64,
}

/// Success inside the goal radius; timeout on no progress for `stall_s` or past the time limit.
#[derive(Debug)]
pub(super) struct Judge {
    goal: [f64; 3],
    goal_radius_m: f64,
    stall_s: f64,
    time_limit_s: f64,
    best_goal_m: f64,
    best_goal_t: f64,
}

impl Judge {
    pub(super) fn new(cfg: &FlyConfig, start: [f64; 3], goal: [f64; 3]) -> Self {
        let len = (0..3)
            .map(|i| (goal[i] - start[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        Self {
            goal,
            goal_radius_m: cfg.goal_radius_m,
            stall_s: cfg.stall_s,
            time_limit_s: 0.5 + len / cfg.speed_mps + cfg.extra_time_s,
            best_goal_m: f64::INFINITY,
            best_goal_t: 0.0,
        }
    }

    /// The outcome if the flight ends at position `p`, time `t`; None while it goes on.
    pub(super) fn judge(&mut self, p: [f64; 3], t: f64) -> Option<Outcome> {
        let to_goal = (0..3)
            .map(|i| (self.goal[i] - p[i]).powi(2))
            .sum::<f64>()
            .sqrt();
        if to_goal < self.goal_radius_m {
            return Some(Outcome::Success);
        }
        if to_goal < self.best_goal_m - 0.1 {
            self.best_goal_m = to_goal;
            self.best_goal_t = t;
        }
        if t - self.best_goal_t > self.stall_s || t > self.time_limit_s {
            return Some(Outcome::Timeout);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn judge() -> Judge {
        let cfg = FlyConfig {
            goal_radius_m: 1.0,
            stall_s: 5.0,
            speed_mps: 2.0,
            extra_time_s: 4.0,
            ..FlyConfig::default()
        };
        Judge::new(&cfg, [0.0; 3], [10.0, 0.0, 0.0])
    }

    #[test]
    fn judge_ends_in_the_goal_radius_on_a_stall_and_at_the_time_limit() {
        let mut j = judge();
        assert_eq!(j.judge([0.0; 3], 0.0), None);
        assert_eq!(j.judge([9.2, 0.5, 0.0], 1.0), Some(Outcome::Success));
        // Progress of less than 0.1 m for over 5 s is a stall.
        let mut j = judge();
        assert_eq!(j.judge([1.0, 0.0, 0.0], 0.0), None);
        assert_eq!(j.judge([1.05, 0.0, 0.0], 5.0), None);
        assert_eq!(j.judge([1.08, 0.0, 0.0], 5.01), Some(Outcome::Timeout));
        // Limit: 0.5 s hold + 10 m / 2 m/s + 4 s = 9.5 s, even while making progress.
        let mut j = judge();
        for k in 0..=19 {
            let t = f64::from(k) * 0.5;
            assert_eq!(j.judge([f64::from(k) * 0.4, 0.0, 0.0], t), None, "t {t}");
        }
        assert_eq!(j.judge([8.5, 0.0, 0.0], 9.51), Some(Outcome::Timeout));
    }

    #[test]
    fn log_sums_the_path_and_means_and_samples_every_other_step() {
        let mut log = FlightLog::new([0.0; 3]);
        let state = |x: f64, vx: f64| BodyState {
            p: Vector3::new(x, 0.0, 0.0),
            v: Vector3::new(vx, 0.0, 0.0),
            world_from_body: UnitQuaternion::identity(),
            w: Vector3::zeros(),
        };
        log.clearance(2.0);
        log.control_step(0, &state(3.0, 1.0), [0.0; 3], Some(0.2), true);
        log.clearance(0.5);
        log.control_step(10_000_000, &state(3.0, 3.0), [0.0; 3], Some(0.4), false);
        log.control_step(20_000_000, &state(7.0, 2.0), [0.0; 3], Some(0.0), true);
        let verdict = Verdict {
            world: 3,
            world_seed: 9,
            perception: "oracle".into(),
            outcome: Outcome::Success,
            contact_geom: None,
            time_s: 0.02,
        };
        let grid = GridCheck {
            frames: 4,
            short_frames: 2,
            short_sum_m: 0.5,
        };
        let r = log.result(verdict, grid, None);
        assert_eq!(r.path_length_m, 7.0);
        assert_eq!(r.mean_speed_mps, 2.0);
        assert_eq!(r.max_speed_mps, 3.0);
        assert!((r.mean_c.unwrap() - 0.2).abs() < 1e-12);
        assert_eq!(r.max_c, Some(0.4));
        assert_eq!(r.min_clearance_m, 0.5);
        assert_eq!((r.grid_frames, r.grid_short_frames), (4, 2));
        assert_eq!(r.grid_short_mean_m, 0.25);
        assert_eq!(log.path.len(), 2);
        assert_eq!(log.path[1].t, 0.02);
    }
}
