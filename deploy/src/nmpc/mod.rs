//! The tracking NMPC of the deployment binary (thesis ch. 4), built to be equivalent to acados:
//! multiple shooting over N RK4 intervals, Gauss-Newton SQP with one QP per control step
//! (SQP-RTI), stage costs scaled by dt, Levenberg-Marquardt regularisation, full condensing and an
//! exact dense QP solve. Every buffer is allocated in [`Nmpc::new`]; [`Nmpc::step`] allocates
//! nothing.

/// Quadrotor ODE, RK4 and exact sensitivities.
pub mod model;
/// Dense Goldfarb-Idnani QP solver.
pub mod qp;
/// Closed-loop scenarios in the format of the acados reference (shared/anchors/nmpc).
pub mod scenario;

use serde::{Deserialize, Serialize};

use crate::collision::clearance::{ClearanceBox, ClearanceCost};
use crate::collision::smooth::{CameraMount, Pose, SCRATCH_PER_PATCH, Smoothing, WorldPatch};
use crate::collision::view::ViewCost;
use crate::{CollisionModel, QuadrotorParams};
use model::{Input, InputJacobian, NU, NX, State, StateJacobian, rk4_with_jacobians};
use qp::{DenseQp, QpError};

/// The OCP: horizon, weights and bounds (ARCHITECTURE.md "Deployment"; anchors/nmpc/model.py).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NmpcConfig {
    /// Shooting intervals.
    pub horizon: usize,
    /// Interval length, s.
    pub dt_s: f64,
    pub q_position: [f64; 3],
    pub q_velocity: [f64; 3],
    /// Weights on (qw, qx, qy, qz).
    pub q_attitude: [f64; 4],
    pub q_rate: [f64; 3],
    pub q_input: [f64; 4],
    /// Levenberg-Marquardt term added to the Hessian diagonal (times dt on stages).
    pub levenberg_marquardt: f64,
    pub v_max_mps: f64,
    pub w_max_radps: f64,
    pub qp_max_iterations: usize,
    pub quadrotor: QuadrotorParams,
    /// The collision residual (thesis eq. 4.1, 4.4); inactive while no obstacles are set.
    pub collision: CollisionCost,
    /// The view residual: motion kept inside the camera's view (not in the thesis); inactive
    /// while no obstacles are set.
    pub view: ViewCost,
    /// The clearance residual: a distance kept from every patch (not in the thesis); inactive
    /// while no obstacles are set.
    pub clearance: ClearanceCost,
}

/// How c_i enters the OCP.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum CollisionMode {
    /// Residual sqrt(Q_c) c_i on every node (the thesis).
    Cost,
    /// The cost plus a soft constraint c_i <= bound with a slack penalised by
    /// `l2` s^2 + `l1` s (as acados' soft constraints; with s eliminated, the penalty
    /// l2 max(0, c - bound)^2 + l1 max(0, c - bound)).
    SoftConstraint { bound: f64, l2: f64, l1: f64 },
}

/// Weight, smoothing and geometry of the collision term.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionCost {
    /// Q_c (thesis: 1). Stage-scaled by dt like the other stage costs, on nodes 1..=N.
    pub weight: f64,
    pub mode: CollisionMode,
    pub smoothing: Smoothing,
    pub model: CollisionModel,
    pub mount: CameraMount,
    /// Capacity of the obstacle buffer (allocated once).
    pub max_patches: usize,
    /// Differentiate c through the attitude too. Off by default: c is evaluated at the predicted
    /// attitude, but with its gradient the cheapest way to lower c is to turn the camera away
    /// (yaw), which hides an obstacle without avoiding it; without it the NMPC can only brake or
    /// move.
    pub attitude_gradient: bool,
    /// Differentiate c through the height too. Off by default: the camera sees +-30 degrees
    /// vertically and a 0.3 m tall corridor, so leaving it up or down looks cheapest to the
    /// optimiser, but obstacles that reach floor and ceiling (a forest, walls) never clear
    /// that way; measured in `fly`, the oracle's remaining collisions were metre-high dives and
    /// climbs into poles. Without it the NMPC brakes or goes round in the horizontal plane;
    /// c itself still counts at the predicted height.
    pub vertical_gradient: bool,
}

/// Q_c of the thesis (ch. 4.2.3).
pub const THESIS_COLLISION_WEIGHT: f64 = 1.0;

impl Default for CollisionCost {
    fn default() -> Self {
        Self {
            weight: TUNED_COLLISION_WEIGHT,
            mode: CollisionMode::Cost,
            smoothing: Smoothing::default(),
            model: CollisionModel::default(),
            mount: CameraMount::default(),
            max_patches: 4096,
            attitude_gradient: false,
            vertical_gradient: false,
        }
    }
}

/// The default Q_c, chosen by `depthgen fly --sweep` on the tuning worlds (docs/tuning-notes.md).
pub const TUNED_COLLISION_WEIGHT: f64 = 1e4;

/// Largest collision weight Q_c accepted.
pub const MAX_COLLISION_WEIGHT: f64 = 1e9;

/// The default Q_v of the view residual, chosen by `depthgen fly --sweep qv=...` on 24 tuning
/// worlds at 2 m spacing (0: 6 successes, 1e2: 9, 1e3: 12, 3e3: 15, 1e4: 13, 3e4: 9) and at
/// 2.5 m (0: 23, 3e2: 23, 1e3: 24, 3e3: 19): the most successes over both (docs/tuning-notes.md).
pub const TUNED_VIEW_WEIGHT: f64 = 1e3;

/// The default Q_d of the clearance residual, chosen by `depthgen fly --sweep qd=...` on 24
/// tuning worlds at 2 m spacing with 0.5 s of clearance memory (0: 12 successes, 3e2: 20,
/// 1e3: 21, 3e3: 18, 1e4: 15; docs/tuning-notes.md).
pub const TUNED_CLEARANCE_WEIGHT: f64 = 1e3;

impl Default for NmpcConfig {
    fn default() -> Self {
        Self {
            horizon: 20,
            dt_s: 0.05,
            q_position: [200.0, 200.0, 300.0],
            q_velocity: [10.0; 3],
            q_attitude: [1.0, 150.0, 150.0, 200.0],
            q_rate: [10.0; 3],
            q_input: [5.0; 4],
            levenberg_marquardt: 1e-2,
            v_max_mps: 20.0,
            // The thesis' bound, 3.14 rad/s, not pi.
            #[allow(clippy::approx_constant)]
            w_max_radps: 3.14,
            qp_max_iterations: 1000,
            quadrotor: QuadrotorParams::default(),
            collision: CollisionCost::default(),
            view: ViewCost {
                weight: TUNED_VIEW_WEIGHT,
                ..ViewCost::default()
            },
            clearance: ClearanceCost {
                weight: TUNED_CLEARANCE_WEIGHT,
                ..ClearanceCost::default()
            },
        }
    }
}

impl NmpcConfig {
    /// Diagonal of the state weight Q (13).
    pub fn q_state(&self) -> [f64; NX] {
        let mut q = [0.0; NX];
        q[0..3].copy_from_slice(&self.q_position);
        q[3..6].copy_from_slice(&self.q_velocity);
        q[6..10].copy_from_slice(&self.q_attitude);
        q[10..13].copy_from_slice(&self.q_rate);
        q
    }
}

/// Why a control step produced no new command.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NmpcError {
    #[error("non-finite {what}; use the hover command")]
    NonFinite { what: &'static str },
    #[error("reference has {got} nodes, the horizon needs {expected}")]
    ReferenceLength { got: usize, expected: usize },
    #[error("QP: {0} ({hint})", hint = .0.hint())]
    Qp(#[from] QpError),
    #[error("{got} obstacle patches, the buffer holds {capacity} (collision.max_patches)")]
    TooManyPatches { got: usize, capacity: usize },
    #[error("invalid NMPC config: {0}")]
    Config(String),
    /// An error of one closed-loop step, with the step it happened at.
    #[error("control step {step} (t = {t_s:.3} s): {error}")]
    AtStep {
        step: usize,
        t_s: f64,
        error: Box<NmpcError>,
    },
}

/// What one control step did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// The first input of the new solution, krpm.
    pub u0: Input,
    pub qp_iterations: usize,
    pub active_constraints: usize,
}

/// (diag(d) + sum w j j') * m: a stage Hessian (diagonal tracking part plus the Gauss-Newton
/// rank-one parts of the collision, view and clearance residuals) times a sensitivity block.
/// The gradients are sparse (the clearance term's has two entries, the view term's three), so
/// only their non-zero rows are visited.
fn hess_times(d: &State, terms: [(f64, &State); 3], m: &InputJacobian) -> InputJacobian {
    let mut out = InputJacobian::from_fn(|r, c| d[r] * m[(r, c)]);
    for (w, j) in terms {
        if w == 0.0 {
            continue;
        }
        let mut jm = [0.0; NU];
        for r in (0..NX).filter(|&r| j[r] != 0.0) {
            for (c, v) in jm.iter_mut().enumerate() {
                *v += j[r] * m[(r, c)];
            }
        }
        for r in (0..NX).filter(|&r| j[r] != 0.0) {
            let wj = w * j[r];
            for (c, v) in jm.iter().enumerate() {
                out[(r, c)] += wj * v;
            }
        }
    }
    out
}

/// Patches the buffer of `capacity` can take, every coordinate and extent finite.
fn check_patches(patches: &[WorldPatch], capacity: usize) -> Result<(), NmpcError> {
    check_capacity(patches.len(), capacity)?;
    if patches.iter().all(WorldPatch::is_finite) {
        Ok(())
    } else {
        Err(NmpcError::NonFinite {
            what: "obstacle patch",
        })
    }
}

/// At most `capacity` obstacles (the buffers never grow).
fn check_capacity(got: usize, capacity: usize) -> Result<(), NmpcError> {
    if got > capacity {
        return Err(NmpcError::TooManyPatches { got, capacity });
    }
    Ok(())
}

/// Boxes the buffer of `capacity` can take: their patches as [`check_patches`], every reach
/// finite and >= 0.
fn check_boxes(boxes: &[ClearanceBox], capacity: usize) -> Result<(), NmpcError> {
    check_capacity(boxes.len(), capacity)?;
    for b in boxes {
        check_patches(std::slice::from_ref(&b.patch), 1)?;
        if !(b.reach_m.is_finite() && b.reach_m >= 0.0) {
            return Err(NmpcError::NonFinite {
                what: "or negative clearance box reach",
            });
        }
    }
    Ok(())
}

fn soft_weight(mode: &CollisionMode) -> f64 {
    match *mode {
        CollisionMode::Cost => 0.0,
        CollisionMode::SoftConstraint { l2, l1, .. } => l2 + l1,
    }
}

/// Indices of the bounded state components (velocity, body rates).
const BOUNDED: [usize; 6] = [3, 4, 5, 10, 11, 12];

/// The NMPC and its preallocated workspace.
#[derive(Debug, Clone)]
pub struct Nmpc {
    cfg: NmpcConfig,
    /// Current iterate: states at nodes 0..=N, inputs at stages 0..N.
    xs: Vec<State>,
    us: Vec<Input>,
    a: Vec<StateJacobian>,
    b: Vec<InputJacobian>,
    /// Free response of the linearised dynamics (dx with du = 0).
    free: Vec<State>,
    /// gamma[k * N + j] = d x_k / d u_j for j < k.
    gamma: Vec<InputJacobian>,
    /// Diagonal of the stage Hessians and the state gradients of the QP, per node.
    hess: Vec<State>,
    grad: Vec<State>,
    qp: DenseQp,
    q_state: [f64; NX],
    /// Obstacles fixed in the world (capacity `collision.max_patches`).
    patches: Vec<WorldPatch>,
    /// The clearance term's obstacles: `patches`' boxes, or what
    /// [`Nmpc::set_clearance_obstacles`] set after them (same capacity).
    clearance_patches: Vec<ClearanceBox>,
    /// Per node: c_i, its gradient J_i (w.r.t. the state), the Gauss-Newton Hessian weight and
    /// the gradient coefficient of the collision terms.
    collision_c: Vec<f64>,
    collision_j: Vec<State>,
    collision_w: Vec<f64>,
    collision_g: Vec<f64>,
    /// The smooth c's per-patch values ([`SCRATCH_PER_PATCH`] per patch, `collision.max_patches`).
    collision_scratch: Vec<f64>,
    /// Per node: the view residual's gradient, Hessian weight and gradient coefficient.
    view_j: Vec<State>,
    view_w: Vec<f64>,
    view_g: Vec<f64>,
    /// Per node: the clearance residual's gradient, Hessian weight and gradient coefficient.
    clearance_j: Vec<State>,
    /// The clearance obstacles near enough to the iterate's positions to count this step.
    clearance_near: Vec<ClearanceBox>,
    clearance_w: Vec<f64>,
    clearance_g: Vec<f64>,
}

impl Nmpc {
    /// A solver whose first guess is `x0` at every node and hover at every stage.
    pub fn new(cfg: NmpcConfig, x0: &State) -> Self {
        let n = cfg.horizon;
        let hover = Input::repeat(cfg.quadrotor.hover_krpm());
        let q_state = cfg.q_state();
        Self {
            xs: vec![*x0; n + 1],
            us: vec![hover; n],
            a: vec![StateJacobian::zeros(); n],
            b: vec![InputJacobian::zeros(); n],
            free: vec![State::zeros(); n + 1],
            gamma: vec![InputJacobian::zeros(); (n + 1) * n],
            hess: vec![State::zeros(); n + 1],
            grad: vec![State::zeros(); n + 1],
            qp: {
                let mut qp = DenseQp::new(n * NU, n * BOUNDED.len());
                qp.max_iterations = cfg.qp_max_iterations;
                qp
            },
            q_state,
            patches: Vec::with_capacity(cfg.collision.max_patches),
            clearance_patches: Vec::with_capacity(cfg.collision.max_patches),
            collision_c: vec![0.0; n + 1],
            collision_j: vec![State::zeros(); n + 1],
            collision_w: vec![0.0; n + 1],
            collision_g: vec![0.0; n + 1],
            collision_scratch: vec![0.0; cfg.collision.max_patches * SCRATCH_PER_PATCH],
            view_j: vec![State::zeros(); n + 1],
            view_w: vec![0.0; n + 1],
            view_g: vec![0.0; n + 1],
            clearance_j: vec![State::zeros(); n + 1],
            clearance_near: Vec::with_capacity(cfg.collision.max_patches),
            clearance_w: vec![0.0; n + 1],
            clearance_g: vec![0.0; n + 1],
            cfg,
        }
    }

    /// Checks ranges before any buffer is sized from the config: horizon, quadrotor, weights
    /// and bounds, then the collision term.
    pub fn validate(cfg: &NmpcConfig) -> Result<(), NmpcError> {
        let bad = |what: String| Err(NmpcError::Config(what));
        if !(1..=200).contains(&cfg.horizon) {
            return bad(format!("horizon = {}: expected 1..=200", cfg.horizon));
        }
        if !(cfg.dt_s > 0.0 && cfg.dt_s <= 1.0) {
            return bad(format!("dt_s = {}: expected (0, 1]", cfg.dt_s));
        }
        validate_quadrotor(&cfg.quadrotor)?;
        let weights = cfg
            .q_position
            .iter()
            .chain(&cfg.q_velocity)
            .chain(&cfg.q_attitude)
            .chain(&cfg.q_rate)
            .chain(&cfg.q_input)
            .chain(std::iter::once(&cfg.levenberg_marquardt));
        for w in weights {
            if !(w.is_finite() && (0.0..=1e12).contains(w)) {
                return bad(format!(
                    "weight {w}: every q_*, q_input and levenberg_marquardt must be finite, in [0, 1e12]"
                ));
            }
        }
        for (name, v) in [
            ("v_max_mps", cfg.v_max_mps),
            ("w_max_radps", cfg.w_max_radps),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return bad(format!("{name} = {v}: expected finite and > 0"));
            }
        }
        if !(1..=100_000).contains(&cfg.qp_max_iterations) {
            return bad(format!(
                "qp_max_iterations = {}: expected 1..=100000",
                cfg.qp_max_iterations
            ));
        }
        validate_collision(&cfg.collision)?;
        cfg.view.check().or_else(|(field, value, expected)| {
            bad(format!("view.{field} = {value}: expected {expected}"))
        })?;
        cfg.clearance.check().or_else(|(field, value, expected)| {
            bad(format!("clearance.{field} = {value}: expected {expected}"))
        })
    }

    /// Replaces the obstacles (fixed in the world) the collision term sees, and the clearance
    /// term's too; no allocation.
    pub fn set_obstacles(&mut self, patches: &[WorldPatch]) -> Result<(), NmpcError> {
        check_patches(patches, self.patches.capacity())?;
        self.patches.clear();
        self.patches.extend_from_slice(patches);
        self.clearance_patches.clear();
        self.clearance_patches
            .extend(patches.iter().map(|&p| ClearanceBox::from(p)));
        Ok(())
    }

    /// Replaces the clearance term's obstacles only (after [`Self::set_obstacles`]: a longer,
    /// merged memory for the distance than for c); no allocation.
    pub fn set_clearance_obstacles(&mut self, boxes: &[ClearanceBox]) -> Result<(), NmpcError> {
        let capacity = self.clearance_patches.capacity();
        check_boxes(boxes, capacity)?;
        self.clearance_patches.clear();
        self.clearance_patches.extend_from_slice(boxes);
        Ok(())
    }

    /// Sets the per-axis speed bound of nodes 1..=N (`v_max_mps`), m/s: a line mission's
    /// bound ([`crate::runtime::ControllerConfig::speed_bound_ratio`]); a value that is not
    /// finite and positive is refused and the bound stays.
    pub fn set_v_max(&mut self, v_max_mps: f64) -> Result<(), NmpcError> {
        if !(v_max_mps.is_finite() && v_max_mps > 0.0) {
            return Err(NmpcError::Config(format!(
                "v_max_mps = {v_max_mps}: expected finite and > 0"
            )));
        }
        self.cfg.v_max_mps = v_max_mps;
        Ok(())
    }

    /// The obstacles in use.
    pub fn obstacles(&self) -> &[WorldPatch] {
        &self.patches
    }

    /// The clearance term's obstacles in use.
    pub fn clearance_obstacles(&self) -> &[ClearanceBox] {
        &self.clearance_patches
    }

    /// Smooth c_i of the current iterate's nodes 0..=N (as linearised in the last step).
    pub fn collision_probabilities(&self) -> &[f64] {
        &self.collision_c
    }

    pub fn config(&self) -> &NmpcConfig {
        &self.cfg
    }

    /// The hover command: the safe fallback when a step fails.
    pub fn hover_command(&self) -> Input {
        Input::repeat(self.cfg.quadrotor.hover_krpm())
    }

    /// Predicted states of the current solution.
    pub fn predicted_states(&self) -> &[State] {
        &self.xs
    }

    /// Inputs of the current solution.
    pub fn predicted_inputs(&self) -> &[Input] {
        &self.us
    }

    /// One SQP-RTI iteration from the measured state `x0` toward `x_ref` (N + 1 node references)
    /// and `u_ref`; returns the first input of the new iterate.
    pub fn step(
        &mut self,
        x0: &State,
        x_ref: &[State],
        u_ref: &Input,
    ) -> Result<StepInfo, NmpcError> {
        let n = self.cfg.horizon;
        if x_ref.len() != n + 1 {
            return Err(NmpcError::ReferenceLength {
                got: x_ref.len(),
                expected: n + 1,
            });
        }
        if !x0.iter().all(|v| v.is_finite()) {
            return Err(NmpcError::NonFinite { what: "state" });
        }
        if !x_ref.iter().all(|x| x.iter().all(|v| v.is_finite()))
            || !u_ref.iter().all(|v| v.is_finite())
        {
            return Err(NmpcError::NonFinite { what: "reference" });
        }
        self.linearise(x0);
        self.linearise_collision();
        self.linearise_view();
        self.linearise_clearance();
        self.condense(x_ref, u_ref);
        let info = self.qp.solve()?;
        self.update();
        Ok(StepInfo {
            u0: self.us[0],
            qp_iterations: info.iterations,
            active_constraints: info.active,
        })
    }

    /// Dynamics, Jacobians and the free response at the current iterate.
    fn linearise(&mut self, x0: &State) {
        let n = self.cfg.horizon;
        let h = self.cfg.dt_s;
        self.free[0] = x0 - self.xs[0];
        for k in 0..n {
            let (next, a, b) = rk4_with_jacobians(&self.cfg.quadrotor, &self.xs[k], &self.us[k], h);
            let defect = next - self.xs[k + 1];
            self.a[k] = a;
            self.b[k] = b;
            self.free[k + 1] = a * self.free[k] + defect;
        }
        for k in 1..=n {
            self.gamma[k * n + k - 1] = self.b[k - 1];
            for j in 0..k - 1 {
                self.gamma[k * n + j] = self.a[k - 1] * self.gamma[(k - 1) * n + j];
            }
        }
    }

    /// c_i and its gradient at every node of the iterate, and their Gauss-Newton weights.
    fn linearise_collision(&mut self) {
        let cc = &self.cfg.collision;
        let active = !self.patches.is_empty() && cc.weight + soft_weight(&cc.mode) > 0.0;
        for k in 0..=self.cfg.horizon {
            self.collision_c[k] = 0.0;
            self.collision_w[k] = 0.0;
            self.collision_g[k] = 0.0;
            if !active {
                continue;
            }
            let x = &self.xs[k];
            let pose = Pose {
                p: [x[0], x[1], x[2]],
                v: [x[3], x[4], x[5]],
                q: [x[6], x[7], x[8], x[9]],
            };
            let g = cc.model.smooth_pose_probability_in(
                &cc.smoothing,
                &self.patches,
                &cc.mount,
                &pose,
                &mut self.collision_scratch,
            );
            let j = &mut self.collision_j[k];
            j.fill(0.0);
            for i in 0..3 {
                j[i] = g.dc_dp[i];
                j[3 + i] = g.dc_dv[i];
            }
            if !cc.vertical_gradient {
                j[2] = 0.0;
            }
            if cc.attitude_gradient {
                for i in 0..4 {
                    j[6 + i] = g.dc_dq[i];
                }
            }
            self.collision_c[k] = g.c;
            if k == 0 {
                continue;
            }
            // Stage scaling by dt on every node (the terminal node too: c_N is a stage term).
            let dt = self.cfg.dt_s;
            let mut w = 2.0 * cc.weight * dt;
            let mut gc = 2.0 * cc.weight * dt * g.c;
            if let CollisionMode::SoftConstraint { bound, l2, l1 } = cc.mode {
                let excess = g.c - bound;
                if excess > 0.0 {
                    w += 2.0 * l2 * dt;
                    gc += (2.0 * l2 * excess + l1) * dt;
                }
            }
            self.collision_w[k] = w;
            self.collision_g[k] = gc;
        }
    }

    /// The view residual r_i, its velocity gradient and Gauss-Newton weights at nodes 1..=N
    /// (stage-scaled by dt as the collision term); zero while off or without obstacles.
    fn linearise_view(&mut self) {
        let view = self.cfg.view;
        let active = !self.patches.is_empty() && view.weight > 0.0;
        let dt = self.cfg.dt_s;
        for k in 0..=self.cfg.horizon {
            self.view_w[k] = 0.0;
            self.view_g[k] = 0.0;
            if !active || k == 0 {
                continue;
            }
            let x = &self.xs[k];
            let g = view.residual(&[x[6], x[7], x[8], x[9]], &[x[3], x[4], x[5]]);
            let j = &mut self.view_j[k];
            j.fill(0.0);
            for i in 0..3 {
                j[3 + i] = g.dr_dv[i];
            }
            self.view_w[k] = 2.0 * view.weight * dt;
            self.view_g[k] = 2.0 * view.weight * dt * g.r;
        }
    }

    /// The clearance obstacles that can count at some node 1..=N of the iterate (the others
    /// add exactly nothing: [`ClearanceCost::near_boxes`]).
    fn select_near_clearance(&mut self) {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for x in &self.xs[1..] {
            for i in 0..3 {
                lo[i] = lo[i].min(x[i]);
                hi[i] = hi[i].max(x[i]);
            }
        }
        self.clearance_near.clear();
        let cost = &self.cfg.clearance;
        cost.near_boxes(&self.clearance_patches, (lo, hi), &mut self.clearance_near);
    }

    /// The clearance residual, its position gradient and Gauss-Newton weights at nodes 1..=N
    /// (stage-scaled by dt); zero while off or without obstacles.
    fn linearise_clearance(&mut self) {
        let clearance = self.cfg.clearance;
        let active = !self.clearance_patches.is_empty() && clearance.weight > 0.0;
        if active {
            self.select_near_clearance();
        }
        let dt = self.cfg.dt_s;
        for k in 0..=self.cfg.horizon {
            self.clearance_w[k] = 0.0;
            self.clearance_g[k] = 0.0;
            if !active || k == 0 {
                continue;
            }
            let x = &self.xs[k];
            let g = clearance.residual(
                &self.clearance_near,
                &[x[0], x[1], x[2]],
                &[x[6], x[7], x[8], x[9]],
            );
            if g.r <= 0.0 {
                continue;
            }
            let j = &mut self.clearance_j[k];
            j.fill(0.0);
            for i in 0..3 {
                j[i] = g.dr_dp[i];
            }
            self.clearance_w[k] = 2.0 * clearance.weight * dt;
            self.clearance_g[k] = 2.0 * clearance.weight * dt * g.r;
        }
    }

    /// The rank-one Gauss-Newton terms of node k: (weight, gradient) of c_k, of the view
    /// residual and of the clearance residual.
    fn rank_one_terms(&self, k: usize) -> [(f64, &State); 3] {
        [
            (self.collision_w[k], &self.collision_j[k]),
            (self.view_w[k], &self.view_j[k]),
            (self.clearance_w[k], &self.clearance_j[k]),
        ]
    }

    /// Stage Hessian diagonal (acados: W = 2Q times dt, plus LM times dt; terminal unscaled).
    fn stage_weight(&self, k: usize) -> (f64, f64) {
        let scale = if k == self.cfg.horizon {
            1.0
        } else {
            self.cfg.dt_s
        };
        (scale, self.cfg.levenberg_marquardt * scale)
    }

    /// Builds the condensed QP in the input increments.
    fn condense(&mut self, x_ref: &[State], u_ref: &Input) {
        let n = self.cfg.horizon;
        let nv = n * NU;
        let (dt, lm) = (self.cfg.dt_s, self.cfg.levenberg_marquardt);
        // Reverse (adjoint) condensing: with the stage Hessians H_k (diagonal) and
        // Lambda_{m,j} = H_m gamma_{m,j} + A_m' Lambda_{m+1,j}, block (i, j) of the condensed
        // Hessian is B_i' Lambda_{i+1,j} and the gradient is B_i' lambda_{i+1}, lambda_k =
        // H_k free_k + q_k + A_k' lambda_{k+1}. O(N^2 nx^2 nu) instead of O(N^3 nx nu^2).
        for k in 1..=n {
            let (scale, reg) = self.stage_weight(k);
            for i in 0..NX {
                self.hess[k][i] = 2.0 * self.q_state[i] * scale + reg;
                self.grad[k][i] = self.hess[k][i] * self.free[k][i]
                    + 2.0 * self.q_state[i] * scale * (self.xs[k][i] - x_ref[k][i]);
            }
            for (w, gc, j) in [
                (
                    self.collision_w[k],
                    self.collision_g[k],
                    self.collision_j[k],
                ),
                (self.view_w[k], self.view_g[k], self.view_j[k]),
                (
                    self.clearance_w[k],
                    self.clearance_g[k],
                    self.clearance_j[k],
                ),
            ] {
                if w != 0.0 || gc != 0.0 {
                    let jf = j.dot(&self.free[k]);
                    self.grad[k] += j * (w * jf + gc);
                }
            }
        }
        self.qp.g.fill(0.0);
        let mut lambda = self.grad[n];
        for i in (0..n).rev() {
            let gi = self.b[i].transpose() * lambda;
            for c in 0..NU {
                self.qp.g[i * NU + c] = gi[c];
            }
            if i > 0 {
                lambda = self.grad[i] + self.a[i].transpose() * lambda;
            }
        }
        for j in 0..n {
            let mut lam = hess_times(
                &self.hess[n],
                self.rank_one_terms(n),
                &self.gamma[n * n + j],
            );
            for i in (j..n).rev() {
                let block = self.b[i].transpose() * lam;
                for r in 0..NU {
                    for c in 0..NU {
                        self.qp.h[(i * NU + r) * nv + j * NU + c] = block[(r, c)];
                        self.qp.h[(j * NU + c) * nv + i * NU + r] = block[(r, c)];
                    }
                }
                if i > j {
                    lam = hess_times(
                        &self.hess[i],
                        self.rank_one_terms(i),
                        &self.gamma[i * n + j],
                    ) + self.a[i].transpose() * lam;
                }
            }
        }
        for j in 0..n {
            for c in 0..NU {
                let qu = 2.0 * self.cfg.q_input[c] * dt;
                self.qp.h[(j * NU + c) * nv + j * NU + c] += qu + lm * dt;
                self.qp.g[j * NU + c] += qu * (self.us[j][c] - u_ref[c]);
                let u = self.us[j][c];
                self.qp.lb[j * NU + c] = -u;
                self.qp.ub[j * NU + c] = self.cfg.quadrotor.rotor_krpm_max - u;
            }
        }
        self.condense_state_bounds();
    }

    /// The velocity and rate bounds of nodes 1..=N as QP rows in the input increments: row
    /// (k, idx) of x_k = x + free + sum_j gamma du_j.
    fn condense_state_bounds(&mut self) {
        let n = self.cfg.horizon;
        let nv = n * NU;
        self.qp.c.fill(0.0);
        for k in 1..=n {
            for (r, &idx) in BOUNDED.iter().enumerate() {
                let row = (k - 1) * BOUNDED.len() + r;
                for j in 0..k {
                    for c in 0..NU {
                        self.qp.c[row * nv + j * NU + c] = self.gamma[k * n + j][(idx, c)];
                    }
                }
                let limit = if idx < 6 {
                    self.cfg.v_max_mps
                } else {
                    self.cfg.w_max_radps
                };
                let offset = self.xs[k][idx] + self.free[k][idx];
                self.qp.cl[row] = -limit - offset;
                self.qp.cu[row] = limit - offset;
            }
        }
    }

    /// Full step: x += free + gamma du, u += du.
    fn update(&mut self) {
        let n = self.cfg.horizon;
        for j in 0..n {
            for c in 0..NU {
                self.us[j][c] += self.qp.x[j * NU + c];
            }
        }
        self.xs[0] += self.free[0];
        for k in 1..=n {
            let mut dx = self.free[k];
            for j in 0..k {
                let du = Input::from_column_slice(&self.qp.x[j * NU..(j + 1) * NU]);
                dx += self.gamma[k * n + j] * du;
            }
            self.xs[k] += dx;
        }
    }
}

/// Mass, arm, rotor coefficients and inertia finite and > 0, the motor lag in [0, 1] s, and a
/// hover speed below the rotors' maximum.
fn validate_quadrotor(q: &QuadrotorParams) -> Result<(), NmpcError> {
    let bad = |what: String| Err(NmpcError::Config(what));
    let positive = [
        q.mass_kg,
        q.arm_m,
        q.kf,
        q.ktau,
        q.rotor_krpm_max,
        q.inertia[0],
        q.inertia[1],
        q.inertia[2],
    ];
    if !positive.iter().all(|v| *v > 0.0 && v.is_finite()) || !(0.0..=1.0).contains(&q.motor_tau_s)
    {
        return bad(format!(
            "quadrotor {q:?}: mass, arm, kf, ktau, rotor_krpm_max and inertia must be finite and > 0, motor_tau_s in [0, 1] s"
        ));
    }
    let hover = q.hover_krpm();
    if !(hover.is_finite() && hover > 0.0) {
        return bad(format!(
            "quadrotor: hover needs {hover} krpm (mass_kg {} and kf {} out of any physical range)",
            q.mass_kg, q.kf
        ));
    }
    if q.hover_krpm() >= q.rotor_krpm_max {
        return bad(format!(
            "quadrotor: hover needs {:.2} krpm, above rotor_krpm_max {}",
            q.hover_krpm(),
            q.rotor_krpm_max
        ));
    }
    Ok(())
}

/// Largest smoothing scale of the collision term (m for depth and corridor, m/s for speed).
pub const MAX_SMOOTHING: f64 = 10.0;

/// The collision model, a weight >= 0, positive smoothing scales, a bounded patch count and a
/// soft constraint's bound and weights.
fn validate_collision(c: &CollisionCost) -> Result<(), NmpcError> {
    let bad = |what: String| Err(NmpcError::Config(what));
    if let Err(e) = c.model.validate() {
        return bad(format!("collision.model.{e}"));
    }
    // Beyond 1e9 (1e5 times the tuned weight) the collision term's Hessian swamps every other
    // term by more than the QP's precision.
    if !(0.0..=MAX_COLLISION_WEIGHT).contains(&c.weight) {
        return bad(format!(
            "collision.weight = {:e}: expected 0..={MAX_COLLISION_WEIGHT:e}",
            c.weight
        ));
    }
    let sm = &c.smoothing;
    // The scales soften metres of depth and corridor and m/s of speed: beyond 10 the collision
    // term has no shape left (a 1e308 m corridor overflows the sigmoid's argument).
    if ![sm.depth_m, sm.corridor_m, sm.speed_mps]
        .iter()
        .all(|v| *v > 0.0 && *v <= MAX_SMOOTHING)
    {
        return bad(format!(
            "collision.smoothing = {sm:?}: every scale must be in (0, {MAX_SMOOTHING}]"
        ));
    }
    if c.max_patches > 1 << 20 {
        return bad(format!(
            "collision.max_patches = {}: expected <= 2^20",
            c.max_patches
        ));
    }
    if let CollisionMode::SoftConstraint { bound, l2, l1 } = c.mode
        && !((0.0..=1.0).contains(&bound)
            && l2.is_finite()
            && l2 >= 0.0
            && l1.is_finite()
            && l1 >= 0.0)
    {
        return bad(format!(
            "collision.mode soft_constraint bound {bound}, l2 {l2}, l1 {l1}: expected bound in [0, 1], weights >= 0"
        ));
    }
    Ok(())
}
