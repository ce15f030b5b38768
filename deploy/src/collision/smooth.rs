//! The collision probability of one predicted pose against obstacles fixed in the world (thesis
//! ch. 4.2.3, eq. 4.4), exact and smooth. The NMPC's Gauss-Newton step needs a differentiable
//! c(p, v, q); the exact c is piecewise constant in position (the corridor membership and the
//! minimum jump), so the smooth form replaces
//! - the minimum over the corridor by a soft-min (log-sum-exp at a temperature tau in m) over the
//!   patches and the "nothing seen" depth `max_depth_m`, each patch weighted by its soft corridor
//!   membership m_j (a product of sigmoids of the signed margins at a width s in m): a patch
//!   outside the corridor by delta counts as if it were (tau / s) delta further away,
//! - the lower depth clip by a softplus,
//! - the forward speed's positive part by a softplus (softness in m/s),
//!
//! and tends to the exact value as tau and the speed width go to 0 with s / tau -> 0 too
//! (property-tested with s = tau^2).
//!
//! Obstacles are [`WorldPatch`]es: fronto-parallel rectangles seen by the camera at the time of
//! their frame. A grid cell stands for the patch at its minimum depth spanning the cell's pixels
//! (the minimum lies somewhere in the cell, so the whole patch is taken as occupied: conservative);
//! a point of a point cloud is a patch with zero extents. A patch is in the corridor when it
//! intersects it: its centre lies in the corridor grown by the patch's half extents (a Minkowski
//! sum). The extents stay those of the frame's camera axes at every predicted pose: exact for
//! the translations along the horizon, a small-angle approximation for its rotations.

use serde::{Deserialize, Serialize};

use super::{CollisionModel, GRID_COLS, GRID_ROWS};
use crate::PinholeCamera;

/// An obstacle patch fixed in the world: its centre and its half extents along the image axes of
/// the camera that saw it (camera x: right, camera y: down).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldPatch {
    pub centre_in_world: [f64; 3],
    pub half_x_m: f64,
    pub half_y_m: f64,
}

impl WorldPatch {
    /// Every value finite (what the NMPC requires before it takes a patch).
    pub fn is_finite(&self) -> bool {
        self.centre_in_world.iter().all(|v| v.is_finite())
            && self.half_x_m.is_finite()
            && self.half_y_m.is_finite()
    }
}

/// A patch in the frame's camera (optical frame): centre and half extents.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CameraPatch {
    pub centre_in_camera: [f64; 3],
    pub half_x_m: f64,
    pub half_y_m: f64,
}

/// Where the camera sits on the body: the optical frame's origin in the body frame. Its axes are
/// fixed: optical x = -body y, y = -body z, z = body x (a forward camera, ARCHITECTURE.md "Conventions").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraMount {
    pub position_in_body_m: [f64; 3],
}

impl Default for CameraMount {
    fn default() -> Self {
        Self {
            position_in_body_m: [0.12, 0.0, 0.0],
        }
    }
}

/// The smoothing scales; all three > 0. Smaller is closer to the exact c and less smooth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Smoothing {
    /// Soft-min temperature over depths, m.
    pub depth_m: f64,
    /// Sigmoid width of the corridor's edges, m.
    pub corridor_m: f64,
    /// Softplus width of the forward speed's positive part, m/s.
    pub speed_mps: f64,
}

impl Default for Smoothing {
    /// Tuned for control, not for closeness to the exact c: a corridor edge 0.2 m wide gives the
    /// NMPC a lateral gradient across the whole corridor (with 0.01 m it only brakes in front of
    /// an obstacle, never steers round it: `deploy/tests/nmpc.rs`), and tau / s = 2.5 lets an
    /// obstacle 0.4 m beside the corridor weigh as if 1 m further away.
    fn default() -> Self {
        Self {
            depth_m: 0.5,
            corridor_m: 0.2,
            speed_mps: 0.1,
        }
    }
}

/// A predicted pose: position and velocity in the world, world_from_body quaternion (w, x, y, z)
/// as the NMPC's state holds it (not necessarily of unit norm; R(q) is the unit-quaternion
/// polynomial, as in the dynamics).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub p: [f64; 3],
    pub v: [f64; 3],
    pub q: [f64; 4],
}

/// c and its gradient with respect to the pose.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ProbabilityGradient {
    pub c: f64,
    /// Minimum depth in the corridor, m (smooth).
    pub d_m: f64,
    /// Forward speed, m/s (exact).
    pub forward_speed_mps: f64,
    pub dc_dp: [f64; 3],
    pub dc_dv: [f64; 3],
    pub dc_dq: [f64; 4],
}

type Mat3 = [[f64; 3]; 3];

/// R(q) for q = (w, x, y, z) (Hamilton, world_from_body).
fn rotation(q: &[f64; 4]) -> Mat3 {
    let [w, x, y, z] = *q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// dR/dq_m for m = w, x, y, z.
fn rotation_derivatives(q: &[f64; 4]) -> [Mat3; 4] {
    let [w, x, y, z] = q.map(|c| 2.0 * c);
    [
        [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]],
        [[0.0, y, z], [y, -2.0 * x, -w], [z, w, -2.0 * x]],
        [[-2.0 * y, x, w], [x, 0.0, z], [-w, z, -2.0 * y]],
        [[-2.0 * z, -w, x], [w, -2.0 * z, y], [x, y, 0.0]],
    ]
}

/// The patch centre in the predicted camera frame: camera_from_body (body_from_world (P - p) - t).
fn in_camera(r: &Mat3, pose: &Pose, mount: &CameraMount, centre: &[f64; 3]) -> [f64; 3] {
    let u: [f64; 3] = std::array::from_fn(|i| centre[i] - pose.p[i]);
    let t = mount.position_in_body_m;
    let b: [f64; 3] =
        std::array::from_fn(|i| r[0][i] * u[0] + r[1][i] * u[1] + r[2][i] * u[2] - t[i]);
    [-b[1], -b[2], b[0]]
}

/// The speed toward the corridor's obstacles: the horizontal velocity along the heading (f = R e_x
/// projected on the ground plane), the axis of the pitch-compensated corridor. The camera-axis
/// speed f . v would let the optimiser zero the TTC by pitching the nose down while it climbs
/// into an obstacle (measured in `fly`); along the heading, pitching changes nothing.
/// Returns v_fwd and d v_fwd / d f (d v_fwd / d v is (f_x, f_y, 0) / |f_xy|).
fn heading_speed(f: &[f64; 3], v: &[f64; 3]) -> (f64, [f64; 3]) {
    let h = f[0].hypot(f[1]).max(1e-12);
    let a = f[0] * v[0] + f[1] * v[1];
    let v_fwd = a / h;
    let h3 = h * h * h;
    (
        v_fwd,
        [v[0] / h - a * f[0] / h3, v[1] / h - a * f[1] / h3, 0.0],
    )
}

/// tan(pitch) of the camera's forward axis f = R e_x: f_z / |f_xy|.
fn tan_pitch(f: &[f64; 3]) -> f64 {
    f[2] / f[0].hypot(f[1]).max(1e-12)
}

/// 1 / (1 + e^-x), stable for either sign.
pub(crate) fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

/// log(1 + e^x), stable.
pub(crate) fn softplus(x: f64) -> f64 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

impl CollisionModel {
    /// True when the patch intersects the pitch-compensated corridor (the exact test).
    pub fn patch_in_corridor(&self, p_in_camera: [f64; 3], half: [f64; 2], pitch: f64) -> bool {
        let [x, y, z] = p_in_camera;
        z > 0.0
            && x.abs() <= self.width_m / 2.0 + half[0]
            && (y - z * pitch.tan()).abs() <= self.height_m / 2.0 + half[1]
    }

    /// The patches of a coarse grid seen by `camera` (the camera of the image the grid was made
    /// from): cell (r, c) at its depth z spans the cell's pixels; cells at `max_depth_m` (nothing
    /// within range) give none. Appends to `out`.
    pub fn grid_patches(&self, grid: &[f32], camera: &PinholeCamera, out: &mut Vec<CameraPatch>) {
        let (w, h) = (camera.width as usize, camera.height as usize);
        for r in 0..GRID_ROWS {
            for c in 0..GRID_COLS {
                let Some(&z) = grid.get(r * GRID_COLS + c) else {
                    return;
                };
                let z = self.clip(f64::from(z));
                if z >= self.max_depth_m {
                    continue;
                }
                let (u0, u1) = ((c * w / GRID_COLS) as f64, ((c + 1) * w / GRID_COLS) as f64);
                let (v0, v1) = ((r * h / GRID_ROWS) as f64, ((r + 1) * h / GRID_ROWS) as f64);
                out.push(CameraPatch {
                    centre_in_camera: camera.unproject([(u0 + u1) / 2.0, (v0 + v1) / 2.0], z),
                    half_x_m: (u1 - u0) / 2.0 / camera.fx * z,
                    half_y_m: (v1 - v0) / 2.0 / camera.fy * z,
                });
            }
        }
    }

    /// The exact c of `pose` against `patches`: d = clipped minimum depth of the patches in the
    /// corridor (`max_depth_m` when none), TTC = d / v_fwd, c by eq. 4.4.
    pub fn pose_probability(
        &self,
        patches: &[WorldPatch],
        mount: &CameraMount,
        pose: &Pose,
    ) -> f64 {
        let r = rotation(&pose.q);
        let f = [r[0][0], r[1][0], r[2][0]];
        let pitch = tan_pitch(&f).atan();
        let mut best = f64::INFINITY;
        for patch in patches {
            let p = in_camera(&r, pose, mount, &patch.centre_in_world);
            if p[2] < best && self.patch_in_corridor(p, [patch.half_x_m, patch.half_y_m], pitch) {
                best = p[2];
            }
        }
        let d = if best.is_finite() {
            self.clip(best)
        } else {
            self.max_depth_m
        };
        let (v_fwd, _) = heading_speed(&f, &pose.v);
        self.collision_probability(self.ttc(d, v_fwd))
    }

    /// The smooth c of `pose` against `patches` and its exact gradient (see the module docs).
    /// Allocates: [`Self::smooth_pose_probability_in`] is the allocation-free form.
    pub fn smooth_pose_probability(
        &self,
        smoothing: &Smoothing,
        patches: &[WorldPatch],
        mount: &CameraMount,
        pose: &Pose,
    ) -> ProbabilityGradient {
        let mut scratch = vec![0.0; patches.len() * SCRATCH_PER_PATCH];
        self.smooth_pose_probability_in(smoothing, patches, mount, pose, &mut scratch)
    }

    /// [`Self::smooth_pose_probability`] with a caller's buffer of [`SCRATCH_PER_PATCH`] values
    /// per patch (`scratch.len() >= SCRATCH_PER_PATCH * patches.len()`; patches beyond it are
    /// ignored). One pass computes the log-weights and keeps what the gradient needs; the
    /// gradient pass visits only patches whose soft-min weight exceeds e^-40.
    pub fn smooth_pose_probability_in(
        &self,
        smoothing: &Smoothing,
        patches: &[WorldPatch],
        mount: &CameraMount,
        pose: &Pose,
        scratch: &mut [f64],
    ) -> ProbabilityGradient {
        let patches = &patches[..patches.len().min(scratch.len() / SCRATCH_PER_PATCH)];
        let r = rotation(&pose.q);
        let f = [r[0][0], r[1][0], r[2][0]];
        let soft = SoftMin {
            tau: smoothing.depth_m,
            s: smoothing.corridor_m,
            half: [self.width_m / 2.0, self.height_m / 2.0],
            tp: tan_pitch(&f),
            max_depth_m: self.max_depth_m,
        };
        let (lse, weight_sum) = soft.log_sum_exp(patches, (&r, pose, mount), scratch);
        let tau = soft.tau;
        let nu = smoothing.speed_mps;
        // d = dmin + tau softplus((dmax - tau lse - dmin) / tau)
        let d_raw = self.max_depth_m - tau * lse;
        let clip_arg = (d_raw - self.min_depth_m) / tau;
        let d = self.min_depth_m + tau * softplus(clip_arg);
        let dd_dlse = -tau * sigmoid(clip_arg);
        let (v_fwd, dvfwd_df) = heading_speed(&f, &pose.v);
        let v_pos = nu * softplus(v_fwd / nu);
        let ttc = if v_pos > 0.0 {
            d / v_pos
        } else {
            f64::INFINITY
        };
        let c = self.collision_probability(ttc);
        let mut out = ProbabilityGradient {
            c,
            d_m: d,
            forward_speed_mps: v_fwd,
            ..ProbabilityGradient::default()
        };
        if c <= 0.0 || c >= 1.0 || !ttc.is_finite() {
            return out;
        }
        let g = soft.lse_gradient(patches, pose, scratch, weight_sum);
        let dc_dttc = -c * (1.0 - c) / self.s;
        let dc_dlse = dc_dttc / v_pos * dd_dlse;
        let dc_dvfwd = -dc_dttc * d / (v_pos * v_pos) * sigmoid(v_fwd / nu);
        // lse depends on p through b_j = R^T (P_j - p) - t: d/dp = -R g_sum.
        let h = f[0].hypot(f[1]).max(1e-12);
        let heading = [f[0] / h, f[1] / h, 0.0];
        for i in 0..3 {
            let rg = r[i][0] * g.sum[0] + r[i][1] * g.sum[1] + r[i][2] * g.sum[2];
            out.dc_dp[i] = -dc_dlse * rg;
            out.dc_dv[i] = dc_dvfwd * heading[i];
        }
        out.dc_dq = attitude_gradient(&pose.q, &f, &g, (dc_dlse, dc_dvfwd), &dvfwd_df);
        out
    }
}

/// Values per patch in the smooth c's scratch buffer: the soft-min weight exp(t_j - u_max)
/// (`SoftMin::log_sum_exp`), the five margins' sigmoid(-x_k) (their exponentials shared with
/// the softplus), the patch centre in the predicted camera and prod_k (1 + e_k), so the
/// gradient pass recomputes none of them.
pub const SCRATCH_PER_PATCH: usize = 10;

/// e^-40: a patch whose soft-min weight is below this share of the sum adds nothing the
/// gradient can feel.
const NEGLIGIBLE_WEIGHT: f64 = 4.248354255291589e-18;

/// The soft-min over patch depths of the smooth c: d = dmax - tau lse, lse = log(1 + sum_j
/// exp(t_j)) over the patches' log-weights t_j = (dmax - Z_j) / tau + log m_j, m_j the soft
/// corridor membership (a product of sigmoids of the signed margins over s), and the "nothing
/// seen" term t = 0. A patch outside by delta weighs as if it were (tau / s) delta further away.
struct SoftMin {
    tau: f64,
    s: f64,
    /// The corridor's half width and half height, m.
    half: [f64; 2],
    /// tan(pitch) of the predicted heading.
    tp: f64,
    max_depth_m: f64,
}

/// The gradients of lse with respect to each patch's body-frame offset b_j, summed (for p) and
/// as sum_j u_j g_j^T (for q), and d lse / d tan(pitch).
struct LseGradient {
    sum: [f64; 3],
    outer: Mat3,
    dtp: f64,
}

/// The predicted camera: R(q), the pose and the camera's mount.
type PredictedCamera<'a> = (&'a Mat3, &'a Pose, &'a CameraMount);

impl SoftMin {
    /// The signed corridor margins over s of a patch centred at camera point `p`: w - X,
    /// w + X, h - e, h + e, Z with e = Y - Z tan(pitch) and w, h grown by the patch's extents.
    fn margins(&self, p: &[f64; 3], patch: &WorldPatch) -> [f64; 5] {
        let [x, y, z] = *p;
        let e = y - z * self.tp;
        let (ax, ay) = (self.half[0] + patch.half_x_m, self.half[1] + patch.half_y_m);
        let s = self.s;
        [
            (ax - x) / s,
            (ax + x) / s,
            (ay - e) / s,
            (ay + e) / s,
            z / s,
        ]
    }

    /// The log-weight t_j = u_j - ln P_j as its two parts, and sigmoid(-x_k) of each margin
    /// into `sig`, all from one exp(-|x_k|) = e_k per margin: log sigmoid(x) = -softplus(-x),
    /// and the five softplus sum to sum_k max(-x_k, 0) + ln P_j with P_j = prod_k (1 + e_k) in
    /// [1, 32]. u_j = (dmax - Z_j) / tau - sum_k max(-x_k, 0) bounds t_j from above by at most
    /// ln 32.
    fn log_weight(&self, p: &[f64; 3], patch: &WorldPatch, sig: &mut [f64]) -> (f64, f64) {
        let x = self.margins(p, patch);
        let (mut hinge, mut product) = (0.0, 1.0);
        for k in 0..5 {
            let e = (-x[k].abs()).exp();
            hinge += (-x[k]).max(0.0);
            product *= 1.0 + e;
            sig[k] = if x[k] <= 0.0 {
                1.0 / (1.0 + e)
            } else {
                e / (1.0 + e)
            };
        }
        ((self.max_depth_m - p[2]) / self.tau - hinge, product)
    }

    /// Pass 1: lse, the weights' sum exp(lse - u_max), and every patch's weight exp(t_j -
    /// u_max) into `scratch`, u_max = max(0, u_j): exp(t_j - u_max) = exp(u_j - u_max) / P_j,
    /// so lse = u_max + ln(exp(-u_max) + sum_j exp(t_j - u_max)) takes one exponential per patch
    /// and one logarithm in all (the sum is at least 1/32: no underflow).
    fn log_sum_exp(
        &self,
        patches: &[WorldPatch],
        (r, pose, mount): PredictedCamera,
        scratch: &mut [f64],
    ) -> (f64, f64) {
        let mut u_max = 0.0f64;
        for (patch, cache) in patches
            .iter()
            .zip(scratch.chunks_exact_mut(SCRATCH_PER_PATCH))
        {
            let p = in_camera(r, pose, mount, &patch.centre_in_world);
            let (u, product) = self.log_weight(&p, patch, &mut cache[1..6]);
            cache[0] = u;
            cache[6..9].copy_from_slice(&p);
            cache[9] = product;
            u_max = u_max.max(u);
        }
        let mut sum = (-u_max).exp();
        for cache in scratch
            .chunks_exact_mut(SCRATCH_PER_PATCH)
            .take(patches.len())
        {
            cache[0] = (cache[0] - u_max).exp() / cache[9];
            sum += cache[0];
        }
        (u_max + sum.ln(), sum)
    }

    /// Pass 2 over the patches whose weight exp(t_j - lse) exceeds e^-40 (pass 1's weights
    /// over their sum `weight_sum`).
    fn lse_gradient(
        &self,
        patches: &[WorldPatch],
        pose: &Pose,
        scratch: &[f64],
        weight_sum: f64,
    ) -> LseGradient {
        let mut g_sum = [0.0f64; 3];
        let mut outer = [[0.0f64; 3]; 3];
        let mut dlse_dtp = 0.0;
        for (patch, cache) in patches.iter().zip(scratch.chunks_exact(SCRATCH_PER_PATCH)) {
            let omega = cache[0] / weight_sum;
            if omega < NEGLIGIBLE_WEIGHT {
                continue;
            }
            let p = [cache[6], cache[7], cache[8]];
            // d log sigmoid(x_k) / d margin_k = sigmoid(-x_k) / s.
            let k: [f64; 5] = std::array::from_fn(|i| cache[1 + i] / self.s);
            let dt_dx = omega * (-k[0] + k[1]);
            let dt_de = omega * (-k[2] + k[3]);
            let dt_dz = omega * (-1.0 / self.tau + k[4]) - dt_de * self.tp;
            dlse_dtp += -dt_de * p[2];
            // Camera (X, Y, Z) = (-b_y, -b_z, b_x).
            let g = [dt_dz, -dt_dx, -dt_de];
            let u: [f64; 3] = std::array::from_fn(|i| patch.centre_in_world[i] - pose.p[i]);
            for i in 0..3 {
                g_sum[i] += g[i];
                for k in 0..3 {
                    outer[i][k] += u[i] * g[k];
                }
            }
        }
        LseGradient {
            sum: g_sum,
            outer,
            dtp: dlse_dtp,
        }
    }
}

/// dc/dq: d lse / dq_m = <dR/dq_m, sum_j u_j g_j^T> + d lse / d tp * d tp / d f . dR/dq_m e_x,
/// with tan(pitch) = f_z / h, h = |f_xy|, and v_fwd's dependence on the heading f.
fn attitude_gradient(
    q: &[f64; 4],
    f: &[f64; 3],
    g: &LseGradient,
    (dc_dlse, dc_dvfwd): (f64, f64),
    dvfwd_df: &[f64; 3],
) -> [f64; 4] {
    let h = f[0].hypot(f[1]).max(1e-12);
    let dtp_df = [
        -f[2] * f[0] / (h * h * h),
        -f[2] * f[1] / (h * h * h),
        1.0 / h,
    ];
    let mut dc_dq = [0.0; 4];
    for (m, dr) in rotation_derivatives(q).iter().enumerate() {
        let mut frob = 0.0;
        for i in 0..3 {
            for k in 0..3 {
                frob += dr[i][k] * g.outer[i][k];
            }
        }
        let df = [dr[0][0], dr[1][0], dr[2][0]];
        let dtp = dtp_df[0] * df[0] + dtp_df[1] * df[1] + dtp_df[2] * df[2];
        let dvfwd = dvfwd_df[0] * df[0] + dvfwd_df[1] * df[1];
        dc_dq[m] = dc_dlse * (frob + g.dtp * dtp) + dc_dvfwd * dvfwd;
    }
    dc_dq
}

/// A grid's patches in the world: [`CollisionModel::grid_patches`] seen by `camera` at
/// `camera_in_world` with attitude `world_from_camera`, through [`patches_in_world`]; `cells`
/// is the caller's buffer for the camera patches.
pub fn grid_patches_in_world(
    model: &CollisionModel,
    grid: &[f32],
    camera: &PinholeCamera,
    (camera_in_world, world_from_camera): ([f64; 3], [f64; 4]),
    cells: &mut Vec<CameraPatch>,
) -> Vec<WorldPatch> {
    cells.clear();
    model.grid_patches(grid, camera, cells);
    let mut world = Vec::with_capacity(cells.len());
    patches_in_world(cells, camera_in_world, world_from_camera, &mut world);
    world
}

/// Moves camera patches seen from `world_from_camera` (translation, rotation (w, x, y, z)) into
/// the world; the half extents are kept.
pub fn patches_in_world(
    patches: &[CameraPatch],
    camera_in_world: [f64; 3],
    world_from_camera: [f64; 4],
    out: &mut Vec<WorldPatch>,
) {
    let r = rotation(&world_from_camera);
    for patch in patches {
        let c = patch.centre_in_camera;
        out.push(WorldPatch {
            centre_in_world: std::array::from_fn(|i| {
                camera_in_world[i] + r[i][0] * c[0] + r[i][1] * c[1] + r[i][2] * c[2]
            }),
            half_x_m: patch.half_x_m,
            half_y_m: patch.half_y_m,
        });
    }
}

/// world_from_camera of a body pose: the body's rotation times the fixed optical rotation, and
/// the camera's position; (translation, quaternion (w, x, y, z)).
pub fn camera_pose(
    p_body: [f64; 3],
    world_from_body: [f64; 4],
    mount: &CameraMount,
) -> ([f64; 3], [f64; 4]) {
    let r = rotation(&world_from_body);
    let t = mount.position_in_body_m;
    let p = std::array::from_fn(|i| p_body[i] + r[i][0] * t[0] + r[i][1] * t[1] + r[i][2] * t[2]);
    // body_from_camera = (w, x, y, z) = (0.5, -0.5, 0.5, -0.5): columns (-y, -z, x) of the body.
    let b = [0.5, -0.5, 0.5, -0.5];
    let a = world_from_body;
    let q = [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ];
    (p, q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn level_pose(v: [f64; 3]) -> Pose {
        Pose {
            p: [0.0, 0.0, 1.5],
            v,
            q: [1.0, 0.0, 0.0, 0.0],
        }
    }

    fn point(x: f64, y: f64, z: f64) -> WorldPatch {
        WorldPatch {
            centre_in_world: [x, y, z],
            half_x_m: 0.0,
            half_y_m: 0.0,
        }
    }

    #[test]
    fn camera_pose_matches_the_mount_axes() {
        let mount = CameraMount::default();
        let (p, q) = camera_pose([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0], &mount);
        assert!((p[0] - 1.12).abs() < 1e-12 && p[1] == 2.0 && p[2] == 3.0);
        let r = rotation(&q);
        // optical z = body x, x = -body y, y = -body z
        let cols: [[f64; 3]; 3] = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]];
        for (k, col) in cols.iter().enumerate() {
            for i in 0..3 {
                assert!((r[i][k] - col[i]).abs() < 1e-12, "column {k}");
            }
        }
        // Round trip: a camera patch moved into the world lands where in_camera puts it back.
        let mut world = Vec::new();
        let patch = CameraPatch {
            centre_in_camera: [0.3, -0.2, 4.0],
            half_x_m: 0.1,
            half_y_m: 0.2,
        };
        let yawed = [0.9f64.cos(), 0.0, 0.0, 0.9f64.sin()];
        let (pc, qc) = camera_pose([1.0, 2.0, 3.0], yawed, &mount);
        patches_in_world(&[patch], pc, qc, &mut world);
        let pose = Pose {
            p: [1.0, 2.0, 3.0],
            v: [0.0; 3],
            q: yawed,
        };
        let back = in_camera(&rotation(&yawed), &pose, &mount, &world[0].centre_in_world);
        for i in 0..3 {
            assert!((back[i] - patch.centre_in_camera[i]).abs() < 1e-12);
        }
    }

    #[test]
    fn pitching_does_not_hide_an_obstacle() {
        // Nose down 46 degrees while climbing at 2.4 m/s and closing at 1.8 m/s: the camera-axis
        // speed is negative (the flight that found this hit the box), the heading speed 1.8.
        let m = CollisionModel::default();
        let mount = CameraMount::default();
        let half = 23f64.to_radians();
        let pose = Pose {
            p: [0.0, 0.0, 1.5],
            v: [1.8, 0.0, 2.4],
            q: [half.cos(), 0.0, half.sin(), 0.0],
        };
        let f = [rotation(&pose.q)[0][0], 0.0, rotation(&pose.q)[2][0]];
        assert!(f[0] * pose.v[0] + f[2] * pose.v[2] < 0.0);
        let (v_fwd, _) = heading_speed(&f, &pose.v);
        assert!((v_fwd - 1.8).abs() < 1e-12, "{v_fwd}");
        // A patch at depth 1.2 m on the horizontal path (the pitch-compensated corridor).
        let (pc, qc) = camera_pose(pose.p, pose.q, &mount);
        let mut world = Vec::new();
        let patch = CameraPatch {
            centre_in_camera: [0.0, 1.2 * tan_pitch(&f), 1.2],
            half_x_m: 0.5,
            half_y_m: 0.2,
        };
        patches_in_world(&[patch], pc, qc, &mut world);
        let c = m.pose_probability(&world, &mount, &pose);
        let expected = m.collision_probability(m.ttc(1.2, 1.8));
        assert!((c - expected).abs() < 1e-12, "{c} vs {expected}");
        assert!(c > 0.1);
    }

    #[test]
    fn the_negligible_weight_is_e_to_the_minus_40() {
        assert_eq!(NEGLIGIBLE_WEIGHT, (-40.0f64).exp());
    }

    #[test]
    fn wall_ahead_by_hand() {
        // A point 4.12 m ahead of the body = 4 m ahead of the camera, flying at 2 m/s:
        // TTC 2 s, c = 1 - 1 / (1 + 10^-2).
        let m = CollisionModel::default();
        let mount = CameraMount::default();
        let patches = [point(4.12, 0.0, 1.5)];
        let c = m.pose_probability(&patches, &mount, &level_pose([2.0, 0.0, 0.0]));
        assert!((c - (1.0 - 1.0 / 1.01)).abs() < 1e-12, "{c}");
        // Beside the corridor (0.35 m left > 0.3 m half width): nothing seen.
        let beside = [point(4.12, 0.35, 1.5)];
        assert_eq!(
            m.pose_probability(&beside, &mount, &level_pose([2.0, 0.0, 0.0])),
            m.collision_probability(10.0 / 2.0)
        );
        // A patch 0.1 m wide reaches into the corridor again.
        let wide = [WorldPatch {
            half_x_m: 0.1,
            ..beside[0]
        }];
        assert!(
            (m.pose_probability(&wide, &mount, &level_pose([2.0, 0.0, 0.0])) - c).abs() < 1e-12
        );
        let smooth = Smoothing {
            depth_m: 1e-3,
            corridor_m: 1e-6,
            speed_mps: 1e-3,
        };
        let g = m.smooth_pose_probability(&smooth, &patches, &mount, &level_pose([2.0, 0.0, 0.0]));
        assert!((g.c - c).abs() < 1e-5, "{} vs {c}", g.c);
        assert!((g.d_m - 4.0).abs() < 1e-3);
        // Closer is more dangerous: c grows as the drone moves forward.
        assert!(g.dc_dp[0] > 0.0 && g.dc_dv[0] > 0.0);
    }

    #[test]
    fn grid_patch_spans_its_cell() {
        let m = CollisionModel::default();
        let cam = PinholeCamera::from_fovy(70, 40, 60.0);
        let mut grid = [10.0f32; 28];
        grid[GRID_COLS + 3] = 2.0;
        let mut out = Vec::new();
        m.grid_patches(&grid, &cam, &mut out);
        assert_eq!(out.len(), 1, "cells at the maximum depth give no patch");
        let p = out[0];
        // Cell (1, 3) covers u in [30, 40], v in [10, 20]: centre (35, 15) = the image centre
        // column, 5 px above the centre row.
        assert!((p.centre_in_camera[0]).abs() < 1e-12);
        assert!((p.centre_in_camera[1] + 5.0 / cam.fy * 2.0).abs() < 1e-12);
        assert!((p.half_x_m - 5.0 / cam.fx * 2.0).abs() < 1e-12);
        assert!((p.half_y_m - 5.0 / cam.fy * 2.0).abs() < 1e-12);
    }

    fn pose_strategy() -> impl Strategy<Value = Pose> {
        (
            proptest::array::uniform3(-0.5f64..0.5),
            (-1.0f64..5.0, -1.5f64..1.5, -1.0f64..1.0),
            (-0.4f64..0.4, -0.3f64..0.3, -0.6f64..0.6),
        )
            .prop_map(|(p, (vx, vy, vz), (roll, pitch, yaw))| {
                let q = nalgebra::UnitQuaternion::from_euler_angles(roll, pitch, yaw);
                let q = q.quaternion();
                Pose {
                    p: [p[0], p[1], 1.5 + p[2]],
                    v: [vx, vy, vz],
                    q: [q.w, q.i, q.j, q.k],
                }
            })
    }

    fn patches_strategy() -> impl Strategy<Value = Vec<WorldPatch>> {
        proptest::collection::vec(
            (
                0.3f64..12.0,
                -1.5f64..1.5,
                0.8f64..2.2,
                0.0f64..0.4,
                0.0f64..0.3,
            )
                .prop_map(|(x, y, z, hx, hy)| WorldPatch {
                    centre_in_world: [x, y, z],
                    half_x_m: hx,
                    half_y_m: hy,
                }),
            0..30,
        )
    }

    /// The smallest distance of any patch to a corridor edge, and the forward speed's: the
    /// exact c jumps there, so convergence is checked away from them.
    fn distance_to_jumps(m: &CollisionModel, patches: &[WorldPatch], pose: &Pose) -> f64 {
        let mount = CameraMount::default();
        let r = rotation(&pose.q);
        let f = [r[0][0], r[1][0], r[2][0]];
        let tp = tan_pitch(&f);
        let (v_fwd, _) = heading_speed(&f, &pose.v);
        let mut gap = v_fwd.abs();
        for patch in patches {
            let [x, y, z] = in_camera(&r, pose, &mount, &patch.centre_in_world);
            let e = y - z * tp;
            gap = gap
                .min((x.abs() - m.width_m / 2.0 - patch.half_x_m).abs())
                .min((e.abs() - m.height_m / 2.0 - patch.half_y_m).abs())
                .min(z.abs());
        }
        gap
    }

    proptest! {
        #[test]
        fn smooth_tends_to_exact(patches in patches_strategy(), pose in pose_strategy()) {
            let m = CollisionModel::default();
            let mount = CameraMount::default();
            prop_assume!(distance_to_jumps(&m, &patches, &pose) > 0.02);
            let exact = m.pose_probability(&patches, &mount, &pose);
            let mut errors = Vec::new();
            for scale in [1e-2, 1e-3, 1e-4] {
                let smooth = Smoothing { depth_m: scale, corridor_m: scale * scale, speed_mps: scale };
                let g = m.smooth_pose_probability(&smooth, &patches, &mount, &pose);
                prop_assert!(g.c.is_finite() && (0.0..=1.0).contains(&g.c));
                errors.push((g.c - exact).abs());
            }
            // |c'| <= 0.58 / s per second of TTC; TTC moves by ~ scale log(n) / v.
            prop_assert!(errors[2] < 2e-3, "errors {errors:?}, exact {exact}");
            prop_assert!(errors[2] <= errors[0] + 1e-9, "errors {errors:?}");
        }

        /// The log-weight's two parts give what the five softplus give, and the five sigmoids
        /// are exactly [`sigmoid`]'s.
        #[test]
        fn log_weight_equals_the_sum_of_softplus(
            p in (-3.0..3.0f64, -3.0..3.0f64, -1.0..12.0f64),
            half in (0.0..0.6f64, 0.0..0.6f64),
            (tau, s, tp) in (0.05..1.0f64, 0.01..0.5f64, -0.5..0.5f64),
        ) {
            let soft = SoftMin { tau, s, half: [0.4, 0.3], tp, max_depth_m: 10.0 };
            let patch = WorldPatch { centre_in_world: [0.0; 3], half_x_m: half.0, half_y_m: half.1 };
            let p = [p.0, p.1, p.2];
            let mut sig = [0.0; 5];
            let (u, product) = soft.log_weight(&p, &patch, &mut sig);
            prop_assert!((1.0..=32.0).contains(&product));
            let t = u - product.ln();
            let x = soft.margins(&p, &patch);
            let by_softplus = (10.0 - p[2]) / tau - x.iter().map(|&x| softplus(-x)).sum::<f64>();
            prop_assert!((t - by_softplus).abs() <= 1e-12 * (1.0 + by_softplus.abs()), "{t} vs {by_softplus}");
            for k in 0..5 {
                prop_assert_eq!(sig[k], sigmoid(-x[k]));
            }
        }

        #[test]
        fn gradient_matches_central_differences(patches in patches_strategy(), pose in pose_strategy()) {
            let m = CollisionModel::default();
            let mount = CameraMount::default();
            let smooth = Smoothing { depth_m: 0.2, corridor_m: 0.05, speed_mps: 0.1 };
            let g = m.smooth_pose_probability(&smooth, &patches, &mount, &pose);
            let eval = |pose: &Pose| m.smooth_pose_probability(&smooth, &patches, &mount, pose).c;
            let e = 1e-6;
            for i in 0..10 {
                let mut plus = pose;
                let mut minus = pose;
                let (a, b, analytic) = match i {
                    0..=2 => (&mut plus.p[i], &mut minus.p[i], g.dc_dp[i]),
                    3..=5 => (&mut plus.v[i - 3], &mut minus.v[i - 3], g.dc_dv[i - 3]),
                    _ => (&mut plus.q[i - 6], &mut minus.q[i - 6], g.dc_dq[i - 6]),
                };
                *a += e;
                *b -= e;
                let numeric = (eval(&plus) - eval(&minus)) / (2.0 * e);
                prop_assert!(
                    (numeric - analytic).abs() < 1e-6 * (1.0 + numeric.abs()),
                    "component {i}: numeric {numeric}, analytic {analytic}"
                );
            }
        }
    }
}
