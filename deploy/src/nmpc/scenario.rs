//! Closed-loop scenarios in the acados reference's format (shared/anchors/nmpc/README.md):
//! scenario JSON, reference trajectories, the RK4 plant and the CSV it writes.

use std::fmt::Write as _;

use serde::Deserialize;

use super::model::{Input, NX, State, rk4};
use super::{Nmpc, NmpcConfig, NmpcError};
use crate::collision::smooth::WorldPatch;

/// A scenario that does not follow the schema; names the key.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct ScenarioError(pub String);

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialState {
    pub p: [f64; 3],
    pub v: [f64; 3],
    /// (w, x, y, z), unit norm within 1e-6.
    pub q: [f64; 4],
    pub w: [f64; 3],
}

/// Reference position (and velocity) as a function of time.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Reference {
    /// Constant position, zero velocity.
    Step { p: [f64; 3] },
    /// p = p0 + v t.
    Ramp { p0: [f64; 3], v: [f64; 3] },
    /// p = center + r [cos(2 pi t / T) - 1, sin(2 pi t / T), 0].
    Circle {
        center: [f64; 3],
        radius: f64,
        period: f64,
    },
    /// Piecewise linear in time; holds the first point before t0 and the last after the end.
    Waypoints { t: Vec<f64>, p: Vec<[f64; 3]> },
}

impl Reference {
    /// True when every number of the reference is finite.
    pub fn is_finite(&self) -> bool {
        let all = |v: &[f64]| v.iter().all(|x| x.is_finite());
        match self {
            Reference::Step { p } => all(p),
            Reference::Ramp { p0, v } => all(p0) && all(v),
            Reference::Circle {
                center,
                radius,
                period,
            } => all(center) && all(&[*radius, *period]),
            Reference::Waypoints { t, p } => all(t) && p.iter().all(|q| all(q)),
        }
    }

    /// Position and velocity at time `t` (as reference.py's `ref_pos_vel`).
    pub fn at(&self, t: f64) -> ([f64; 3], [f64; 3]) {
        match self {
            Reference::Step { p } => (*p, [0.0; 3]),
            Reference::Ramp { p0, v } => (std::array::from_fn(|i| p0[i] + v[i] * t), *v),
            Reference::Circle {
                center,
                radius,
                period,
            } => {
                let om = 2.0 * std::f64::consts::PI / period;
                let (s, c) = (om * t).sin_cos();
                (
                    [
                        center[0] + radius * (c - 1.0),
                        center[1] + radius * s,
                        center[2],
                    ],
                    [-radius * om * s, radius * om * c, 0.0],
                )
            }
            Reference::Waypoints { t: times, p } => {
                if t < times[0] {
                    return (p[0], [0.0; 3]);
                }
                let last = times.len() - 1;
                if t >= times[last] {
                    return (p[last], [0.0; 3]);
                }
                let i = times.partition_point(|&ti| ti <= t) - 1;
                let span = times[i + 1] - times[i];
                let a = (t - times[i]) / span;
                (
                    std::array::from_fn(|k| p[i][k] + a * (p[i + 1][k] - p[i][k])),
                    std::array::from_fn(|k| (p[i + 1][k] - p[i][k]) / span),
                )
            }
        }
    }
}

/// A closed-loop scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    pub steps: usize,
    #[serde(default = "default_plant_dt")]
    pub plant_dt: f64,
    pub x0: InitialState,
    pub reference: Reference,
    /// Obstacles for the collision term, fixed in the world (depthgen's extension; the acados
    /// anchor has none).
    #[serde(default)]
    pub obstacles: Vec<Obstacle>,
}

/// An obstacle of a scenario.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Obstacle {
    /// A wall facing the camera: the plane x = `x` between `y` and `z` bounds, sampled every
    /// `spacing` m as points.
    Wall {
        x: f64,
        y: [f64; 2],
        z: [f64; 2],
        spacing: f64,
    },
    /// One patch (a point when both half extents are 0).
    Patch {
        p: [f64; 3],
        #[serde(default)]
        half_x_m: f64,
        #[serde(default)]
        half_y_m: f64,
    },
}

impl Scenario {
    /// The obstacles as world patches.
    pub fn obstacle_patches(&self) -> Vec<WorldPatch> {
        let mut out = Vec::new();
        for o in &self.obstacles {
            match *o {
                Obstacle::Wall { x, y, z, spacing } => {
                    let ny = ((y[1] - y[0]) / spacing).floor() as usize;
                    let nz = ((z[1] - z[0]) / spacing).floor() as usize;
                    for i in 0..=ny {
                        for k in 0..=nz {
                            out.push(WorldPatch {
                                centre_in_world: [
                                    x,
                                    y[0] + i as f64 * spacing,
                                    z[0] + k as f64 * spacing,
                                ],
                                half_x_m: 0.0,
                                half_y_m: 0.0,
                            });
                        }
                    }
                }
                Obstacle::Patch {
                    p,
                    half_x_m,
                    half_y_m,
                } => out.push(WorldPatch {
                    centre_in_world: p,
                    half_x_m,
                    half_y_m,
                }),
            }
        }
        out
    }
}

fn default_plant_dt() -> f64 {
    0.01
}

/// Closed-loop steps a scenario may ask for (a day at 100 Hz): the rows are kept in memory.
pub const MAX_STEPS: usize = 10_000_000;

impl Scenario {
    /// Parses and checks a scenario; `source` names it in errors.
    pub fn from_json(text: &str, source: &str) -> Result<Self, ScenarioError> {
        let s: Scenario =
            serde_json::from_str(text).map_err(|e| ScenarioError(format!("{source}: {e}")))?;
        let fail = |m: String| Err(ScenarioError(format!("{source}: {m}")));
        if s.name.is_empty() {
            return fail("name: expected a non-empty string".into());
        }
        if !(1..=MAX_STEPS).contains(&s.steps) {
            return fail(format!("steps: expected 1..={MAX_STEPS}, got {}", s.steps));
        }
        let x0 = &s.x0;
        if !x0
            .p
            .iter()
            .chain(&x0.v)
            .chain(&x0.q)
            .chain(&x0.w)
            .all(|v| v.is_finite())
        {
            return fail("x0: every value must be finite".into());
        }
        if !(s.plant_dt > 0.0 && s.plant_dt.is_finite()) {
            return fail(format!("plant_dt must be > 0, got {}", s.plant_dt));
        }
        let norm = s.x0.q.iter().map(|v| v * v).sum::<f64>().sqrt();
        if (norm - 1.0).abs() > 1e-6 {
            return fail(format!(
                "x0.q must be a unit quaternion (w,x,y,z), |q| = {norm}"
            ));
        }
        if !s.reference.is_finite() {
            return fail("reference: every number must be finite".into());
        }
        match &s.reference {
            Reference::Circle { period, .. } if !(*period > 0.0 && period.is_finite()) => {
                return fail("reference.period must be finite and > 0".into());
            }
            Reference::Waypoints { t, p } => {
                if t.is_empty() {
                    return fail("reference.t: expected a non-empty list".into());
                }
                if t.windows(2).any(|w| w[1] <= w[0]) {
                    return fail("reference.t must be strictly increasing".into());
                }
                if p.len() != t.len() {
                    return fail(format!(
                        "reference.p: expected {} points (one per entry of t)",
                        t.len()
                    ));
                }
            }
            _ => {}
        }
        for (i, o) in s.obstacles.iter().enumerate() {
            let ok = match o {
                Obstacle::Wall { x, y, z, spacing } => {
                    x.is_finite()
                        && y[0] <= y[1]
                        && z[0] <= z[1]
                        && spacing.is_finite()
                        && *spacing >= 0.01
                        && ((y[1] - y[0]) / spacing) * ((z[1] - z[0]) / spacing) <= 1e5
                }
                Obstacle::Patch {
                    p,
                    half_x_m,
                    half_y_m,
                } => p.iter().all(|v| v.is_finite()) && *half_x_m >= 0.0 && *half_y_m >= 0.0,
            };
            if !ok {
                return fail(format!(
                    "obstacles[{i}]: expected finite coordinates, ordered bounds, spacing >= 0.01 m and at most 1e5 points"
                ));
            }
        }
        Ok(s)
    }

    /// The initial state vector (quaternion normalised).
    pub fn initial_state(&self) -> State {
        let x0 = &self.x0;
        let n = x0.q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let mut x = State::zeros();
        x.fixed_rows_mut::<3>(0).copy_from_slice(&x0.p);
        x.fixed_rows_mut::<3>(3).copy_from_slice(&x0.v);
        for i in 0..4 {
            x[6 + i] = x0.q[i] / n;
        }
        x.fixed_rows_mut::<3>(10).copy_from_slice(&x0.w);
        x
    }
}

/// Fills `out` (N + 1 nodes) with the reference states at t + j dt: position and velocity from
/// the scenario, identity attitude, zero rates.
pub fn reference_nodes(reference: &Reference, t: f64, dt: f64, out: &mut [State]) {
    for (j, node) in out.iter_mut().enumerate() {
        let (p, v) = reference.at(t + j as f64 * dt);
        *node = State::zeros();
        node.fixed_rows_mut::<3>(0).copy_from_slice(&p);
        node.fixed_rows_mut::<3>(3).copy_from_slice(&v);
        node[6] = 1.0;
    }
}

/// One plant step: clip u to the rotor bounds, RK4 over `dt`, renormalise the quaternion.
pub fn plant_step(cfg: &NmpcConfig, x: &State, u: &Input, dt: f64) -> (State, Input) {
    let u = u.map(|v| v.clamp(0.0, cfg.quadrotor.rotor_krpm_max));
    let mut next = rk4(&cfg.quadrotor, x, &u, dt);
    let norm = next.fixed_rows::<4>(6).norm();
    for i in 6..10 {
        next[i] /= norm;
    }
    (next, u)
}

/// One row of the closed loop: time after the step, state, applied input, solver time.
#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub t: f64,
    pub x: State,
    pub u: Input,
    pub solve_us: f64,
    pub qp_iterations: usize,
    /// Largest smooth c_i over the horizon at this step.
    pub c_max: f64,
}

/// Runs the closed loop of reference.py: at step k (t = k plant_dt) one NMPC step, its first
/// input applied for one plant step.
pub fn run(cfg: &NmpcConfig, scenario: &Scenario) -> Result<Vec<Row>, NmpcError> {
    let mut x = scenario.initial_state();
    Nmpc::validate(cfg)?;
    let mut nmpc = Nmpc::new(cfg.clone(), &x);
    nmpc.set_obstacles(&scenario.obstacle_patches())?;
    let mut x_ref = vec![State::zeros(); cfg.horizon + 1];
    let u_ref = nmpc.hover_command();
    let mut rows = Vec::with_capacity(scenario.steps);
    for k in 0..scenario.steps {
        let t = k as f64 * scenario.plant_dt;
        reference_nodes(&scenario.reference, t, cfg.dt_s, &mut x_ref);
        let start = std::time::Instant::now();
        let info = nmpc
            .step(&x, &x_ref, &u_ref)
            .map_err(|e| NmpcError::AtStep {
                step: k,
                t_s: t,
                error: Box::new(e),
            })?;
        let solve_us = start.elapsed().as_secs_f64() * 1e6;
        let (next, u) = plant_step(cfg, &x, &info.u0, scenario.plant_dt);
        x = next;
        rows.push(Row {
            t: t + scenario.plant_dt,
            x,
            u,
            solve_us,
            qp_iterations: info.qp_iterations,
            c_max: nmpc
                .collision_probabilities()
                .iter()
                .copied()
                .fold(0.0, f64::max),
        });
    }
    Ok(rows)
}

/// The CSV of reference.py: `t,px,...,qz,wx,wy,wz,u0..u3,solve_us`, 17 significant digits.
pub fn to_csv(rows: &[Row]) -> String {
    let mut s = String::from("t,px,py,pz,vx,vy,vz,qw,qx,qy,qz,wx,wy,wz,u0,u1,u2,u3,solve_us\n");
    for r in rows {
        let _ = write!(s, "{:.17e}", r.t);
        for i in 0..NX {
            let _ = write!(s, ",{:.17e}", r.x[i]);
        }
        for i in 0..4 {
            let _ = write!(s, ",{:.17e}", r.u[i]);
        }
        let _ = writeln!(s, ",{:.3}", r.solve_us);
    }
    s
}

/// Parses a CSV written by [`to_csv`] or reference.py into rows of numbers.
pub fn parse_csv(text: &str) -> Result<Vec<Vec<f64>>, ScenarioError> {
    let mut lines = text.lines();
    let header = lines
        .next()
        .ok_or_else(|| ScenarioError("empty CSV".into()))?;
    if header.trim() != "t,px,py,pz,vx,vy,vz,qw,qx,qy,qz,wx,wy,wz,u0,u1,u2,u3,solve_us" {
        return Err(ScenarioError(format!("unexpected CSV header {header}")));
    }
    lines
        .filter(|l| !l.trim().is_empty())
        .enumerate()
        .map(|(i, l)| {
            l.split(',')
                .map(|v| {
                    v.trim()
                        .parse::<f64>()
                        .map_err(|e| ScenarioError(format!("CSV line {}: {e}", i + 2)))
                })
                .collect()
        })
        .collect()
}
