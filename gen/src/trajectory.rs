use rand::Rng;
use rand_chacha::ChaCha8Rng;

use crate::config::FlightConfig;
use crate::drone::DRONE_RADIUS_M;
use crate::world::World;

/// A reference point of the flight: position, velocity, acceleration, yaw and yaw rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reference {
    pub p: [f64; 3],
    pub v: [f64; 3],
    pub a: [f64; 3],
    pub yaw: f64,
    pub yaw_rate: f64,
}

/// One piece of a flight; each starts and ends at rest (minimum-jerk profiles).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Segment {
    /// Turn in place from `yaw0` to `yaw1`.
    Turn {
        p: [f64; 3],
        yaw0: f64,
        yaw1: f64,
        duration: f64,
    },
    /// Fly straight from `p0` to `p1`, turning from `yaw0` to `yaw` during the first `turn`
    /// seconds (while still slow); `approach` marks a flight toward a surface.
    Move {
        p0: [f64; 3],
        p1: [f64; 3],
        yaw0: f64,
        yaw: f64,
        turn: f64,
        duration: f64,
        approach: bool,
    },
    /// Hold position.
    Hover {
        p: [f64; 3],
        yaw: f64,
        duration: f64,
    },
}

impl Segment {
    fn duration(&self) -> f64 {
        match *self {
            Segment::Turn { duration, .. }
            | Segment::Move { duration, .. }
            | Segment::Hover { duration, .. } => duration,
        }
    }

    fn end(&self) -> ([f64; 3], f64) {
        match *self {
            Segment::Turn { p, yaw1, .. } => (p, yaw1),
            Segment::Move { p1, yaw, .. } => (p1, yaw),
            Segment::Hover { p, yaw, .. } => (p, yaw),
        }
    }
}

/// Minimum-jerk rest-to-rest profile s(tau) and its first two time derivatives.
pub fn min_jerk(t: f64, duration: f64) -> (f64, f64, f64) {
    let tau = (t / duration).clamp(0.0, 1.0);
    let (t2, t3) = (tau * tau, tau * tau * tau);
    let s = 10.0 * t3 - 15.0 * t3 * tau + 6.0 * t3 * t2;
    let ds = (30.0 * t2 - 60.0 * t3 + 30.0 * t2 * t2) / duration;
    let dds = (60.0 * tau - 180.0 * t2 + 120.0 * t3) / (duration * duration);
    (s, ds, dds)
}

/// Peak speed of a minimum-jerk move is 1.875 x its mean speed.
const MIN_JERK_PEAK: f64 = 1.875;

/// A planned flight: segments back to back from t = 0.
#[derive(Debug, Clone, PartialEq)]
pub struct FlightPlan {
    pub start: [f64; 3],
    pub start_yaw: f64,
    pub segments: Vec<Segment>,
    starts: Vec<f64>,
}

impl FlightPlan {
    fn new(start: [f64; 3], start_yaw: f64) -> Self {
        Self {
            start,
            start_yaw,
            segments: Vec::new(),
            starts: Vec::new(),
        }
    }

    fn push(&mut self, s: Segment) {
        self.starts.push(self.duration());
        self.segments.push(s);
    }

    fn end(&self) -> ([f64; 3], f64) {
        self.segments
            .last()
            .map_or((self.start, self.start_yaw), Segment::end)
    }

    /// Total duration, s.
    pub fn duration(&self) -> f64 {
        self.starts
            .last()
            .zip(self.segments.last())
            .map_or(0.0, |(t, s)| t + s.duration())
    }

    /// The reference at time `t` and the index of its segment (holds the end after the last).
    pub fn sample(&self, t: f64) -> (Reference, usize) {
        let i = self.starts.partition_point(|&s| s <= t).saturating_sub(1);
        let Some(segment) = self.segments.get(i) else {
            return (hold(self.start, self.start_yaw), 0);
        };
        let local = t - self.starts[i];
        let r = match *segment {
            Segment::Turn {
                p,
                yaw0,
                yaw1,
                duration,
            } => {
                let (s, ds, _) = min_jerk(local, duration);
                Reference {
                    p,
                    v: [0.0; 3],
                    a: [0.0; 3],
                    yaw: yaw0 + s * (yaw1 - yaw0),
                    yaw_rate: ds * (yaw1 - yaw0),
                }
            }
            Segment::Move {
                p0,
                p1,
                yaw0,
                yaw,
                turn,
                duration,
                ..
            } => {
                let (s, ds, dds) = min_jerk(local, duration);
                let (sy, dsy, _) = min_jerk(local, turn);
                let d: [f64; 3] = std::array::from_fn(|k| p1[k] - p0[k]);
                Reference {
                    p: std::array::from_fn(|k| p0[k] + s * d[k]),
                    v: d.map(|x| ds * x),
                    a: d.map(|x| dds * x),
                    yaw: yaw0 + sy * (yaw - yaw0),
                    yaw_rate: dsy * (yaw - yaw0),
                }
            }
            Segment::Hover { p, yaw, .. } => hold(p, yaw),
        };
        (r, i)
    }
}

fn hold(p: [f64; 3], yaw: f64) -> Reference {
    Reference {
        p,
        v: [0.0; 3],
        a: [0.0; 3],
        yaw,
        yaw_rate: 0.0,
    }
}

fn wrap_to(yaw_from: f64, yaw_to: f64) -> f64 {
    let mut d = (yaw_to - yaw_from) % std::f64::consts::TAU;
    if d > std::f64::consts::PI {
        d -= std::f64::consts::TAU;
    } else if d < -std::f64::consts::PI {
        d += std::f64::consts::TAU;
    }
    yaw_from + d
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>().sqrt()
}

/// Flight altitude band, m: above furniture tops often, below the ceiling always.
fn altitude_range(world: &World) -> (f64, f64) {
    (0.6, (world.size[2] - 0.6).min(2.8))
}

fn random_free_point(world: &World, rng: &mut ChaCha8Rng, margin: f64) -> Option<[f64; 3]> {
    let (z0, z1) = altitude_range(world);
    (0..400).find_map(|_| {
        let p = [
            rng.random_range(0.0..world.size[0]),
            rng.random_range(0.0..world.size[1]),
            rng.random_range(z0..z1),
        ];
        (world.sdf(p) >= margin).then_some(p)
    })
}

/// Plans a flight of at least `duration_s` through the world's free space: random waypoints and
/// approaches that end `approach_min_m..approach_max_m` in front of a surface, each move preceded
/// by a turn to face its direction, speeds up to `max_speed_mps`. `camera_ahead_m` is how far
/// the camera sits in front of the body origin.
pub fn plan_flight(
    world: &World,
    cfg: &FlightConfig,
    rng: &mut ChaCha8Rng,
    duration_s: f64,
    camera_ahead_m: f64,
) -> Option<FlightPlan> {
    let start = random_free_point(world, rng, cfg.path_margin_m + 0.4)?;
    let mut plan = FlightPlan::new(
        start,
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI),
    );
    let approach_margin = DRONE_RADIUS_M + 0.03;
    let mut balancer = cfg.balance_distance.then(DistanceBalancer::new);
    let approach_probability = if balancer.is_some() {
        0.9
    } else {
        cfg.approach_probability
    };
    let mut failures = 0;
    let mut observed_until = 0.0;
    while plan.duration() < duration_s + 0.5 && failures < 50 {
        let (p, yaw) = plan.end();
        if let Some(b) = balancer.as_mut() {
            b.observe(&plan, observed_until, world, camera_ahead_m);
            observed_until = plan.duration();
        }
        let target = if rng.random_bool(approach_probability) {
            let end_distance = match balancer.as_ref() {
                Some(b) => b.pick(rng),
                None => log_uniform(rng, cfg.approach_min_m, cfg.approach_max_m),
            };
            plan_approach(world, rng, p, camera_ahead_m, end_distance)
                .map(|t| (t, true, approach_margin))
        } else {
            plan_waypoint(world, cfg, rng, p).map(|t| (t, false, cfg.path_margin_m))
        };
        let Some((p1, approach, margin)) = target else {
            failures += 1;
            continue;
        };
        if !world.segment_is_free(p, p1, margin) {
            failures += 1;
            continue;
        }
        push_move(
            &mut plan,
            cfg,
            rng,
            (p, yaw),
            (p1, approach),
            balancer.is_some(),
        );
    }
    if plan.duration() < duration_s {
        // A cramped world: finish the flight hovering rather than failing.
        let (p, yaw) = plan.end();
        plan.push(Segment::Hover {
            p,
            yaw,
            duration: duration_s - plan.duration() + 0.5,
        });
    }
    Some(plan)
}

/// The move from `p` (facing `yaw`) to `p1` with its turn to face the direction of flight,
/// then sometimes a hover at `p1` (more often after an approach when `balancing`).
fn push_move(
    plan: &mut FlightPlan,
    cfg: &FlightConfig,
    rng: &mut ChaCha8Rng,
    (p, yaw): ([f64; 3], f64),
    (p1, approach): ([f64; 3], bool),
    balancing: bool,
) {
    let heading = wrap_to(yaw, (p1[1] - p[1]).atan2(p1[0] - p[0]));
    let peak = log_uniform(rng, cfg.min_speed_mps, cfg.max_speed_mps);
    let duration = (MIN_JERK_PEAK * dist(p, p1) / peak).max(0.6);
    // The camera should face the flight direction before the drone is fast: turn during the
    // first 30% of the move (speed below 0.6 x peak), in place first when that is too short.
    let turn_time = (MIN_JERK_PEAK * (heading - yaw).abs() / cfg.max_yaw_rate).max(0.2);
    let in_move = 0.3 * duration;
    let mut yaw0 = yaw;
    if turn_time > in_move {
        yaw0 = yaw + (heading - yaw) * (1.0 - in_move / turn_time);
        plan.push(Segment::Turn {
            p,
            yaw0: yaw,
            yaw1: yaw0,
            duration: (turn_time - in_move).max(0.2),
        });
    }
    plan.push(Segment::Move {
        p0: p,
        p1,
        yaw0,
        yaw: heading,
        turn: in_move,
        duration,
        approach,
    });
    if balancing && approach && rng.random_bool(0.6) {
        // Dwell where the balancer wanted frames.
        plan.push(Segment::Hover {
            p: p1,
            yaw: heading,
            duration: rng.random_range(0.3..1.2),
        });
    } else if rng.random_bool(0.15) {
        plan.push(Segment::Hover {
            p: p1,
            yaw: heading,
            duration: rng.random_range(0.1..0.4),
        });
    }
}

fn log_uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    if hi <= lo {
        return lo;
    }
    (rng.random_range(lo.ln()..hi.ln())).exp()
}

fn plan_waypoint(
    world: &World,
    cfg: &FlightConfig,
    rng: &mut ChaCha8Rng,
    p: [f64; 3],
) -> Option<[f64; 3]> {
    let q = random_free_point(world, rng, cfg.path_margin_m + 0.1)?;
    let d = dist(p, q);
    (d > 0.8 && d < 15.0).then_some(q)
}

/// Steers approach end distances toward a log-uniform distribution of the forward distance over
/// [0.3, 10] m: it tracks how much planned time falls in each of 8 log-spaced bins (distance
/// straight ahead of the camera, a proxy for the label d) and asks for the emptiest bin next.
#[derive(Debug, Clone)]
struct DistanceBalancer {
    edges: [f64; 9],
    seconds: [f64; 8],
}

impl DistanceBalancer {
    fn new() -> Self {
        let (lo, hi) = (0.3f64, 10.0f64);
        Self {
            edges: std::array::from_fn(|i| lo * (hi / lo).powf(i as f64 / 8.0)),
            seconds: [0.0; 8],
        }
    }

    fn observe(&mut self, plan: &FlightPlan, from_s: f64, world: &World, camera_ahead_m: f64) {
        let mut t = from_s;
        while t < plan.duration() {
            let (r, _) = plan.sample(t);
            let dir = [r.yaw.cos(), r.yaw.sin(), 0.0];
            let camera: [f64; 3] = std::array::from_fn(|k| r.p[k] + camera_ahead_m * dir[k]);
            let d = world.ray_distance(camera, dir, 10.0);
            let bin = self.edges[1..].iter().position(|&e| d < e).unwrap_or(7);
            self.seconds[bin] += 0.1;
            t += 0.1;
        }
    }

    fn pick(&self, rng: &mut ChaCha8Rng) -> f64 {
        let least = self.seconds.iter().copied().fold(f64::INFINITY, f64::min);
        let candidates: Vec<usize> = (0..8)
            .filter(|&i| self.seconds[i] <= least + 0.05)
            .collect();
        let bin = candidates[rng.random_range(0..candidates.len())];
        log_uniform(rng, self.edges[bin], self.edges[bin + 1])
    }
}

/// A point from which the camera, facing the flight direction, is `d` in front of a surface.
fn plan_approach(
    world: &World,
    rng: &mut ChaCha8Rng,
    p: [f64; 3],
    camera_ahead_m: f64,
    end_distance: f64,
) -> Option<[f64; 3]> {
    // Half the time toward a random obstacle (not the shell), else a random horizontal direction.
    let inner: Vec<_> = world
        .obstacles
        .iter()
        .filter(|o| !o.name.starts_with("wall") && !o.name.starts_with("ceiling"))
        .collect();
    let angle = if !inner.is_empty() && rng.random_bool(0.5) {
        let fp = inner[rng.random_range(0..inner.len())].shape.footprint();
        let c = [(fp[0] + fp[2]) / 2.0, (fp[1] + fp[3]) / 2.0];
        (c[1] - p[1]).atan2(c[0] - p[0])
    } else {
        rng.random_range(-std::f64::consts::PI..std::f64::consts::PI)
    };
    let dir = [angle.cos(), angle.sin(), 0.0];
    let hit = world.ray_distance(p, dir, 40.0);
    let travel = hit - camera_ahead_m - end_distance;
    (travel > 0.5).then(|| std::array::from_fn(|k| p[k] + travel * dir[k]))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::WorldConfig;
    use crate::world::Family;
    use rand::SeedableRng;

    #[test]
    fn min_jerk_is_rest_to_rest_with_peak_speed_1_875() {
        let (s0, v0, a0) = min_jerk(0.0, 2.0);
        let (s1, v1, a1) = min_jerk(2.0, 2.0);
        assert_eq!((s0, v0, a0), (0.0, 0.0, 0.0));
        assert!((s1 - 1.0).abs() < 1e-12 && v1.abs() < 1e-12 && a1.abs() < 1e-12);
        let (_, vmid, _) = min_jerk(1.0, 2.0);
        assert!((vmid * 2.0 - MIN_JERK_PEAK).abs() < 1e-12);
    }

    #[test]
    fn plans_are_collision_free_and_long_enough() {
        let cfg = FlightConfig::default();
        for family in Family::ALL {
            for seed in 0..4 {
                let world = World::generate(seed, family, &WorldConfig::default());
                let mut rng = ChaCha8Rng::seed_from_u64(seed);
                let plan = plan_flight(&world, &cfg, &mut rng, 10.0, 0.12).expect("a start point");
                assert!(plan.duration() >= 10.0);
                for s in &plan.segments {
                    if let Segment::Move { p0, p1, .. } = *s {
                        assert!(
                            world.segment_is_free(p0, p1, DRONE_RADIUS_M),
                            "{family:?} {seed}"
                        );
                    }
                }
                // Sampled positions are continuous.
                let mut last = plan.sample(0.0).0.p;
                for k in 1..1000 {
                    let r = plan.sample(f64::from(k) * 0.01).0;
                    assert!(dist(last, r.p) < 0.1);
                    last = r.p;
                }
            }
        }
    }
}
