//! The speed governor of line missions (not in the thesis; on by default, inert at or below its
//! floor of 2 m/s): the reference slows
//! down when an obstacle stands in the corridor ahead, as a pilot eases off in a dense stretch,
//! so the NMPC's 1 s horizon and the drone's thrust have room to swerve. The newest frame's
//! patches give the distance to the nearest one in the corridor along the mission; the speed
//! scale is that distance over the headway's distance at mission speed, never below
//! [`SpeedGovernorConfig::min_speed_mps`] (nor above 1); it drops at once and recovers at
//! [`SpeedGovernorConfig::rise_per_s`]. The floor is a speed, not a fraction: c is built from
//! TTC = d / v, so a drone slowed below the speed the collision weight was tuned at feels the
//! obstacles less and drifts into them (24 tuning worlds at 2 m spacing and 2 m/s flew 23 with
//! the governor off and 16 slowed to 0.8 m/s). A function of the stamped inputs only, so every copy fed
//! the same messages agrees.

use serde::{Deserialize, Serialize};

use super::protocol::MissionMsg;
use crate::collision::smooth::WorldPatch;

/// The governor's settings (`speed_governor` in the controller config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeedGovernorConfig {
    /// Time headway, s: full speed while the nearest obstacle in the corridor is farther than
    /// this at mission speed (0 = off, the thesis' constant-speed reference).
    pub headway_s: f64,
    /// The slowest the reference goes, m/s (a mission at or below it is never slowed).
    pub min_speed_mps: f64,
    /// Half width and half height of the corridor obstacles slow it in, m (from the drone's
    /// path: its radius and a margin).
    pub corridor_half_m: f64,
    /// How fast the scale recovers, per s (it drops at once).
    pub rise_per_s: f64,
}

/// The default headway, chosen by `depthgen fly --sweep headway=0,0.5,0.75,1` on 24 tuning
/// worlds at 3 m spacing (oracle; min speed 2 m/s): at 4 m/s 10, 18, 24, 23 successes, at 5 m/s
/// 4, 13, 23, 23, at 3 m/s 24, 24, 24, 23; inert at or below 2 m/s.
pub const DEFAULT_HEADWAY_S: f64 = 0.75;

impl Default for SpeedGovernorConfig {
    fn default() -> Self {
        Self {
            headway_s: DEFAULT_HEADWAY_S,
            min_speed_mps: 2.0,
            corridor_half_m: 0.5,
            rise_per_s: 0.5,
        }
    }
}

impl SpeedGovernorConfig {
    pub fn is_off(&self) -> bool {
        self.headway_s <= 0.0
    }

    /// Every setting in its range, else the first that is not: (field, value, expected).
    pub fn check(&self) -> Result<(), (&'static str, f64, &'static str)> {
        let within = |v: f64, lo: f64, hi: f64| v >= lo && v <= hi;
        #[rustfmt::skip]
        let ranges = [
            ("headway_s", self.headway_s, 0.0, 10.0, "0..=10 s (0 = off)"),
            ("min_speed_mps", self.min_speed_mps, 0.1, 100.0, "0.1..=100 m/s"),
            ("corridor_half_m", self.corridor_half_m, 0.0, 5.0, "0..=5 m"),
            ("rise_per_s", self.rise_per_s, 0.01, 100.0, "0.01..=100 per s"),
        ];
        for (field, value, lo, hi, expected) in ranges {
            if !within(value, lo, hi) {
                return Err((field, value, expected));
            }
        }
        Ok(())
    }
}

/// The governor's state: the target scale of the newest frame and the scale applied.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedGovernor {
    target: f64,
    scale: f64,
    last_ns: Option<u64>,
}

impl Default for SpeedGovernor {
    fn default() -> Self {
        Self {
            target: 1.0,
            scale: 1.0,
            last_ns: None,
        }
    }
}

/// The distance along the mission's horizontal direction from `camera_in_world` to the nearest
/// patch whose box comes within `half_m` of the corridor's axis (sideways and vertically), m;
/// `None` when nothing ahead is in the corridor.
pub fn nearest_in_corridor(
    patches: &[WorldPatch],
    camera_in_world: [f64; 3],
    mission: &MissionMsg,
    half_m: f64,
) -> Option<f64> {
    let (dx, dy) = (
        mission.goal[0] - mission.start[0],
        mission.goal[1] - mission.start[1],
    );
    let len = dx.hypot(dy);
    if len < 1e-9 {
        return None;
    }
    let (fx, fy) = (dx / len, dy / len);
    patches
        .iter()
        .filter(|p| p.is_finite())
        .filter_map(|p| {
            let r = [
                p.centre_in_world[0] - camera_in_world[0],
                p.centre_in_world[1] - camera_in_world[1],
                p.centre_in_world[2] - camera_in_world[2],
            ];
            let ahead = r[0] * fx + r[1] * fy;
            let side = (-r[0] * fy + r[1] * fx).abs() - p.half_x_m;
            let up = r[2].abs() - p.half_y_m;
            (ahead > 0.0 && side < half_m && up < half_m).then_some(ahead)
        })
        .min_by(f64::total_cmp)
}

impl SpeedGovernor {
    /// A new frame: its nearest corridor obstacle sets the target scale.
    pub fn on_frame(
        &mut self,
        cfg: &SpeedGovernorConfig,
        patches: &[WorldPatch],
        camera_in_world: [f64; 3],
        mission: &MissionMsg,
    ) {
        if cfg.is_off() || mission.speed_mps <= 0.0 {
            return;
        }
        let full = mission.speed_mps * cfg.headway_s;
        let floor = (cfg.min_speed_mps / mission.speed_mps).min(1.0);
        let nearest = nearest_in_corridor(patches, camera_in_world, mission, cfg.corridor_half_m);
        self.target = nearest.map_or(1.0, |d| (d / full).clamp(floor, 1.0));
    }

    /// The scale at the state stamped `stamp_ns`: the target when lower, else rising toward it.
    pub fn scale_at(&mut self, cfg: &SpeedGovernorConfig, stamp_ns: u64) -> f64 {
        if cfg.is_off() {
            return 1.0;
        }
        let dt = self
            .last_ns
            .map_or(0.0, |last| stamp_ns.saturating_sub(last) as f64 * 1e-9);
        self.last_ns = Some(stamp_ns);
        self.scale = if self.target <= self.scale {
            self.target
        } else {
            (self.scale + cfg.rise_per_s * dt).min(self.target)
        };
        self.scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mission() -> MissionMsg {
        MissionMsg {
            start: [0.0, 0.0, 1.5],
            goal: [20.0, 0.0, 1.5],
            speed_mps: 4.0,
            hold_s: 0.0,
        }
    }

    fn patch(x: f64, y: f64, half_x: f64) -> WorldPatch {
        WorldPatch {
            centre_in_world: [x, y, 1.5],
            half_x_m: half_x,
            half_y_m: 1.0,
        }
    }

    #[test]
    fn only_patches_ahead_within_the_corridor_count() {
        let m = mission();
        let at = [1.0, 0.0, 1.5];
        // Ahead 3 m on the axis; ahead 2 m but 1.2 m aside with half width 0.5 (0.7 > 0.5);
        // behind; ahead 2.5 m, 0.8 m aside with half width 0.4 (0.4 < 0.5).
        let patches = [
            patch(4.0, 0.0, 0.2),
            patch(3.0, 1.2, 0.5),
            patch(0.5, 0.0, 0.5),
            patch(3.5, -0.8, 0.4),
        ];
        assert_eq!(nearest_in_corridor(&patches, at, &m, 0.5), Some(2.5));
        assert_eq!(nearest_in_corridor(&patches[1..3], at, &m, 0.5), None);
    }

    #[test]
    fn the_scale_drops_at_once_and_recovers_at_its_rate() {
        let cfg = SpeedGovernorConfig {
            headway_s: 1.0,
            min_speed_mps: 1.0,
            corridor_half_m: 0.5,
            rise_per_s: 0.5,
        };
        let m = mission();
        let mut g = SpeedGovernor::default();
        assert_eq!(g.scale_at(&cfg, 0), 1.0);
        // 2 m ahead at 4 m/s with a 1 s headway: half speed, at once.
        g.on_frame(&cfg, &[patch(3.0, 0.0, 0.2)], [1.0, 0.0, 1.5], &m);
        assert_eq!(g.scale_at(&cfg, 10_000_000), 0.5);
        // 0.5 m ahead: the floor, 1 m/s of 4.
        g.on_frame(&cfg, &[patch(1.5, 0.0, 0.2)], [1.0, 0.0, 1.5], &m);
        assert_eq!(g.scale_at(&cfg, 20_000_000), 0.25);
        // Clear: back up by 0.5 per s, 0.1 s later 0.3.
        g.on_frame(&cfg, &[], [1.0, 0.0, 1.5], &m);
        assert!((g.scale_at(&cfg, 120_000_000) - 0.30).abs() < 1e-12);
        // Off: always 1; a mission no faster than the floor is never slowed.
        let off = SpeedGovernorConfig {
            headway_s: 0.0,
            ..SpeedGovernorConfig::default()
        };
        assert_eq!(SpeedGovernor::default().scale_at(&off, 5), 1.0);
        let slow = MissionMsg {
            speed_mps: 1.0,
            ..m
        };
        let mut g = SpeedGovernor::default();
        g.on_frame(&cfg, &[patch(1.5, 0.0, 0.2)], [1.0, 0.0, 1.5], &slow);
        assert_eq!(g.scale_at(&cfg, 0), 1.0);
    }
}
