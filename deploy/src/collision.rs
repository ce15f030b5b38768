//! The collision model shared by the label generator and the NMPC (thesis ch. 2.4, 3.2, 4.2.3):
//! the drone's corridor seen from the camera, the minimum distance d inside it, time to
//! collision and collision probability, and the coarse depth grid the network predicts.
//! Pure functions over slices; nothing allocates.

use serde::{Deserialize, Serialize};

use crate::PinholeCamera;

/// c of a predicted pose against obstacle patches fixed in the world, exact and smooth (the
/// NMPC's collision residual, thesis ch. 4.2.3).
pub mod smooth;

/// Missed obstacles and phantoms of a predicted grid against the true one, by distance band.
pub mod risk;

/// A grid read off the bin distribution: the expectation or a lower quantile.
pub mod readout;

/// The residual that keeps the direction of motion inside the camera's view.
pub mod view;

/// The residual that keeps the drone's centre a distance from every patch.
pub mod clearance;

/// Merging remembered clearance boxes per voxel, conservatively for every heading.
pub mod merge;

/// A residual's setting out of range: (field, value, what was expected).
pub type SettingError = (&'static str, f64, &'static str);

/// Ok when `ok`, else the setting's [`SettingError`].
pub(crate) fn require_setting(
    field: &'static str,
    value: f64,
    ok: bool,
    expected: &'static str,
) -> Result<(), SettingError> {
    if ok {
        Ok(())
    } else {
        Err((field, value, expected))
    }
}

/// A residual's weight: finite, in [0, 1e12].
pub(crate) fn check_weight(w: f64) -> Result<(), SettingError> {
    require_setting(
        "weight",
        w,
        w.is_finite() && (0.0..=1e12).contains(&w),
        "finite, in [0, 1e12]",
    )
}

/// Poses the residuals' tests share.
#[cfg(test)]
pub(crate) mod test_poses {
    /// Level, facing world x.
    pub const LEVEL: [f64; 4] = [1.0, 0.0, 0.0, 0.0];

    /// Level, yawed by `yaw` rad (w, x, y, z).
    pub fn yawed(yaw: f64) -> [f64; 4] {
        [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()]
    }
}

/// Depth bins as every reader of them requires: at least one, positive, finite, increasing.
pub fn bins_are_valid(bins_m: &[f64]) -> bool {
    !bins_m.is_empty()
        && bins_m.iter().all(|b| b.is_finite() && *b > 0.0)
        && bins_m.windows(2).all(|w| w[0] < w[1])
}

/// Rows and columns of the coarse depth grid (thesis: 4 x 7).
pub const GRID_ROWS: usize = 4;
pub const GRID_COLS: usize = 7;

/// The decoder's fixed exponential depth bins b_k = d_min (d_max / d_min)^(k / (K - 1)),
/// k = 0..K-1 (ARCHITECTURE.md "Model"; K = 8 in the thesis' best model).
pub fn depth_bins(count: usize, min_depth_m: f64, max_depth_m: f64) -> Vec<f64> {
    match count {
        0 => Vec::new(),
        1 => vec![min_depth_m],
        _ => (0..count)
            .map(|k| min_depth_m * (max_depth_m / min_depth_m).powf(k as f64 / (count - 1) as f64))
            .collect(),
    }
}

/// Parameters of the corridor and of the collision probability.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CollisionModel {
    /// Width of the drone's rectangle incl. margin, m (camera x).
    pub width_m: f64,
    /// Height of the drone's rectangle incl. margin, m (camera y).
    pub height_m: f64,
    /// Depths are clipped to [min_depth_m, max_depth_m]; d = max_depth_m when the corridor is empty.
    pub min_depth_m: f64,
    pub max_depth_m: f64,
    /// c = 1 - 1 / (1 + k exp(-(ttc - ttc0) / s)).
    pub k: f64,
    pub ttc0_s: f64,
    pub s: f64,
}

impl Default for CollisionModel {
    /// 0.6 x 0.3 m corridor, depths in [0.01, 10] m; k = 1, TTC0 = 0, s = 1 / ln 10, which is
    /// thesis eq. 4.4: c = 1 - 1 / (1 + 10^(-ttc)).
    fn default() -> Self {
        Self {
            width_m: 0.6,
            height_m: 0.3,
            min_depth_m: 0.01,
            max_depth_m: 10.0,
            k: 1.0,
            ttc0_s: 0.0,
            s: 1.0 / std::f64::consts::LN_10,
        }
    }
}

/// Camera pitch in radians, positive nose up (forward axis above the horizon). A drone
/// accelerating forward pitches nose down (negative), and its horizontal path appears above the
/// image centre: the corridor moves up by fy tan(-pitch) pixels.
pub fn camera_pitch(forward_in_world: [f64; 3]) -> f64 {
    let [x, y, z] = forward_in_world;
    z.atan2(x.hypot(y))
}

/// A [`CollisionModel`] parameter outside its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field} = {value}: expected {expected}")]
pub struct CollisionModelError {
    pub field: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl CollisionModel {
    /// Checks every parameter (finite, in range) in the order a reader fixes them: the depth
    /// range's upper end before the lower one that is checked against it.
    pub fn validate(&self) -> Result<(), CollisionModelError> {
        let check = |field, value: f64, ok: bool, expected| {
            if ok && value.is_finite() {
                Ok(())
            } else {
                Err(CollisionModelError {
                    field,
                    value,
                    expected,
                })
            }
        };
        check(
            "width_m",
            self.width_m,
            self.width_m > 0.0 && self.width_m <= 5.0,
            "in (0, 5] m",
        )?;
        check(
            "height_m",
            self.height_m,
            self.height_m > 0.0 && self.height_m <= 5.0,
            "in (0, 5] m",
        )?;
        check(
            "max_depth_m",
            self.max_depth_m,
            self.max_depth_m > 0.0 && self.max_depth_m <= 100.0,
            "in (0, 100] m",
        )?;
        check(
            "min_depth_m",
            self.min_depth_m,
            self.min_depth_m > 0.0 && self.min_depth_m < self.max_depth_m,
            "in (0, max_depth_m) m",
        )?;
        check("k", self.k, self.k > 0.0, "finite and > 0")?;
        check("ttc0_s", self.ttc0_s, true, "a finite time in s")?;
        check("s", self.s, self.s > 0.0, "finite and > 0 s")
    }

    /// True when a camera point lies in the drone's corridor: |X| <= w/2 and
    /// |Y - Z tan(pitch)| <= h/2 (pitch compensation, ARCHITECTURE.md "Labels").
    pub fn in_corridor(&self, p_in_camera: [f64; 3], pitch: f64) -> bool {
        let [x, y, z] = p_in_camera;
        z > 0.0
            && x.abs() <= self.width_m / 2.0
            && (y - z * pitch.tan()).abs() <= self.height_m / 2.0
    }

    /// Clips a depth to [min, max]; NaN and +inf become max (nothing seen).
    pub fn clip(&self, depth: f64) -> f64 {
        if depth.is_nan() {
            return self.max_depth_m;
        }
        depth.clamp(self.min_depth_m, self.max_depth_m)
    }

    /// Minimum depth of the depth-map pixels whose back-projected point is in the corridor, clipped;
    /// `max_depth_m` when none is. `depth` is row-major `camera.width x camera.height`, metric
    /// z along the optical axis.
    pub fn min_distance(&self, depth: &[f32], camera: &PinholeCamera, pitch: f64) -> f64 {
        // A pixel's point (X, Y, Z) = (a Z, b Z, Z) is in the corridor iff |a| Z <= w/2 and
        // |b - tan p| Z <= h/2: two multiplications per pixel, no division.
        let (half_w, half_h) = (self.width_m / 2.0, self.height_m / 2.0);
        let tan_p = pitch.tan();
        let width = camera.width as usize;
        if width == 0 {
            // A 0-wide image has no pixel in the corridor (and no rows to walk).
            return self.max_depth_m;
        }
        let mut best = f64::INFINITY;
        for (row, line) in depth.chunks_exact(width).enumerate() {
            let b = (row as f64 + 0.5 - camera.cy) / camera.fy - tan_p;
            let row_limit = if b == 0.0 {
                f64::INFINITY
            } else {
                half_h / b.abs()
            };
            for (col, &z) in line.iter().enumerate() {
                let z = f64::from(z);
                // NaN fails every comparison and is skipped like +inf.
                if z.is_nan() || z <= 0.0 || z >= best || z > row_limit {
                    continue;
                }
                let a = (col as f64 + 0.5 - camera.cx) / camera.fx;
                if a.abs() * z <= half_w {
                    best = z;
                }
            }
        }
        if best.is_finite() {
            self.clip(best)
        } else {
            self.max_depth_m
        }
    }

    /// Time to collision, s: d / v_fwd when approaching, +inf otherwise.
    pub fn ttc(&self, distance_m: f64, forward_speed_mps: f64) -> f64 {
        if forward_speed_mps > 0.0 {
            distance_m / forward_speed_mps
        } else {
            f64::INFINITY
        }
    }

    /// Collision probability c = 1 - 1 / (1 + k exp(-(ttc - ttc0) / s)) (thesis eq. 4.4 with the
    /// defaults); 0 for an infinite TTC, decreasing in TTC.
    pub fn collision_probability(&self, ttc_s: f64) -> f64 {
        if ttc_s.is_infinite() && ttc_s > 0.0 {
            return 0.0;
        }
        let e = self.k * (-(ttc_s - self.ttc0_s) / self.s).exp();
        // 1 - 1/(1+e) = e / (1+e), stable for large e.
        if e.is_infinite() { 1.0 } else { e / (1.0 + e) }
    }

    /// The corridor's rectangle in the image at depth `distance_m`:
    /// [u_min, v_min, u_max, v_max] = [cx -+ fx w/(2d), cy' -+ fy h/(2d)], cy' = cy + fy tan(pitch).
    pub fn corridor_box(&self, camera: &PinholeCamera, distance_m: f64, pitch: f64) -> [f64; 4] {
        let half_u = camera.fx * self.width_m / (2.0 * distance_m);
        let half_v = camera.fy * self.height_m / (2.0 * distance_m);
        let cy = camera.cy + camera.fy * pitch.tan();
        [
            camera.cx - half_u,
            cy - half_v,
            camera.cx + half_u,
            cy + half_v,
        ]
    }

    /// The coarse grid: each of `GRID_ROWS x GRID_COLS` cells is the minimum depth of its pixels,
    /// clipped. Cell (r, c) covers rows [r H / 4, (r+1) H / 4) and columns [c W / 7, (c+1) W / 7).
    pub fn coarse_grid(
        &self,
        depth: &[f32],
        width: usize,
        grid: &mut [f32; GRID_ROWS * GRID_COLS],
    ) {
        let height = depth.len().checked_div(width).unwrap_or(0);
        for r in 0..GRID_ROWS {
            for c in 0..GRID_COLS {
                let (c0, c1) = (c * width / GRID_COLS, (c + 1) * width / GRID_COLS);
                let m = (r * height / GRID_ROWS..(r + 1) * height / GRID_ROWS)
                    .map(|row| min_depth(&depth[row * width + c0..row * width + c1]))
                    .fold(f32::INFINITY, f32::min);
                grid[r * GRID_COLS + c] = self.clip(f64::from(m)) as f32;
            }
        }
    }
}

/// Lanes of [`min_depth`]'s accumulators: independent lanes let the compiler vectorise the
/// compare-and-select (a single running minimum is a serial dependency chain).
const LANES: usize = 8;

/// Smallest value of `values`, NaN skipped; +inf when empty or all NaN. The same as folding
/// with `f32::min`, several times faster on a depth map.
pub fn min_depth(values: &[f32]) -> f32 {
    // `z < m` is false for NaN, so NaN never replaces the running minimum.
    let pick = |m: f32, z: f32| if z < m { z } else { m };
    let (chunks, rest) = values.as_chunks::<LANES>();
    let mut m = [f32::INFINITY; LANES];
    for z in chunks {
        for i in 0..LANES {
            m[i] = pick(m[i], z[i]);
        }
    }
    let tail = rest.iter().fold(f32::INFINITY, |m, &z| pick(m, z));
    m.into_iter().fold(tail, f32::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn camera() -> PinholeCamera {
        PinholeCamera::from_fovy(960, 544, 60.0)
    }

    /// Depth of a fronto-parallel wall at `z` seen by `cam`.
    fn wall(cam: &PinholeCamera, z: f32) -> Vec<f32> {
        vec![z; (cam.width * cam.height) as usize]
    }

    #[test]
    fn an_empty_image_sees_nothing_and_does_not_panic() {
        let model = CollisionModel::default();
        let empty = PinholeCamera {
            width: 0,
            height: 0,
            ..camera()
        };
        assert_eq!(model.min_distance(&[], &empty, 0.0), model.max_depth_m);
        let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
        model.coarse_grid(&[], 0, &mut grid);
        assert!(grid.iter().all(|&g| f64::from(g) == model.max_depth_m));
    }

    #[test]
    fn coarse_grid_matches_a_plain_scan_with_nan_and_inf() {
        let model = CollisionModel::default();
        // xorshift64: a fixed pseudo-random depth map with NaN, +inf and negative pixels.
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        for (w, h) in [(7, 4), (13, 9), (61, 35), (960, 544)] {
            let depth: Vec<f32> = (0..w * h)
                .map(|_| match next() % 20 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => -1.0,
                    _ => 0.05 + (next() % 20_000) as f32 * 1e-3,
                })
                .collect();
            let mut grid = [0.0; GRID_ROWS * GRID_COLS];
            model.coarse_grid(&depth, w, &mut grid);
            for r in 0..GRID_ROWS {
                for c in 0..GRID_COLS {
                    let mut m = f32::INFINITY;
                    for row in r * h / GRID_ROWS..(r + 1) * h / GRID_ROWS {
                        for col in c * w / GRID_COLS..(c + 1) * w / GRID_COLS {
                            let z = depth[row * w + col];
                            if z < m {
                                m = z;
                            }
                        }
                    }
                    let expected = model.clip(f64::from(m)) as f32;
                    assert_eq!(grid[r * GRID_COLS + c], expected, "{w}x{h} cell ({r}, {c})");
                }
            }
            let plain = depth.iter().copied().fold(f32::INFINITY, f32::min);
            assert_eq!(min_depth(&depth), plain, "{w}x{h}");
        }
        assert_eq!(min_depth(&[]), f32::INFINITY);
        assert_eq!(min_depth(&[f32::NAN; 9]), f32::INFINITY);
    }

    #[test]
    fn bins_are_exponential_from_1cm_to_10m() {
        let b = depth_bins(8, 0.01, 10.0);
        assert_eq!(b.len(), 8);
        assert!((b[0] - 0.01).abs() < 1e-15 && (b[7] - 10.0).abs() < 1e-12);
        for k in 1..8 {
            assert!((b[k] / b[k - 1] - 1000f64.powf(1.0 / 7.0)).abs() < 1e-12);
        }
    }

    #[test]
    fn wall_at_two_metres() {
        let (m, cam) = (CollisionModel::default(), camera());
        let depth = wall(&cam, 2.0);
        let mut grid = [0.0; 28];
        m.coarse_grid(&depth, cam.width as usize, &mut grid);
        assert!(grid.iter().all(|&g| g == 2.0));
        assert_eq!(m.min_distance(&depth, &cam, 0.0), 2.0);
    }

    #[test]
    fn pole_inside_exactly_when_within_half_width() {
        let (m, cam) = (CollisionModel::default(), camera());
        let z = 3.0;
        // A thin pole at lateral offset x covers one pixel column: u = cx + fx x / z.
        for (x, inside) in [(0.29, true), (0.31, false), (-0.29, true), (-0.31, false)] {
            let mut depth = vec![f32::INFINITY; (cam.width * cam.height) as usize];
            let u = (cam.cx + cam.fx * x / z).floor() as usize;
            // Place the pole at the pixel centre's exact lateral offset.
            let x_centre = (u as f64 + 0.5 - cam.cx) / cam.fx * z;
            assert_eq!(x_centre.abs() <= 0.3, inside, "test set-up at x = {x}");
            for row in 0..cam.height as usize {
                depth[row * cam.width as usize + u] = z as f32;
            }
            let d = m.min_distance(&depth, &cam, 0.0);
            assert_eq!(d == z, inside, "pole at x = {x}: d = {d}");
            assert_eq!(m.in_corridor([x_centre, 0.0, z], 0.0), inside);
        }
    }

    #[test]
    fn box_moves_up_by_fy_tan_pitch_when_pitching_forward() {
        let (m, cam) = (CollisionModel::default(), camera());
        let level = m.corridor_box(&cam, 2.0, 0.0);
        let pitch = -10f64.to_radians();
        let pitched = m.corridor_box(&cam, 2.0, pitch);
        let shift = level[1] - pitched[1];
        assert!(
            (shift - cam.fy * 10f64.to_radians().tan()).abs() < 1e-9,
            "{shift}"
        );
        assert_eq!(level[0], pitched[0]);
        // Box size from the formula: w fx / d wide.
        assert!((level[2] - level[0] - 0.6 * cam.fx / 2.0).abs() < 1e-9);
    }

    #[test]
    fn pitch_sign_follows_nose() {
        assert!(camera_pitch([1.0, 0.0, -0.2]) < 0.0);
        assert!((camera_pitch([1.0, 0.0, 1.0]) - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
    }

    #[test]
    fn ttc_and_probability_by_hand() {
        let m = CollisionModel::default();
        assert_eq!(m.ttc(2.0, 4.0), 0.5);
        assert_eq!(m.ttc(2.0, 0.0), f64::INFINITY);
        assert_eq!(m.ttc(2.0, -1.0), f64::INFINITY);
        assert!((m.collision_probability(0.0) - 0.5).abs() < 1e-12);
        // eq. 4.4: c = 1 - 1/(1 + 10^-ttc)
        for ttc in [0.1, 0.5, 1.0, 2.0] {
            let expected = 1.0 - 1.0 / (1.0 + 10f64.powf(-ttc));
            assert!((m.collision_probability(ttc) - expected).abs() < 1e-12);
        }
        assert_eq!(m.collision_probability(f64::INFINITY), 0.0);
        let mut last = 1.0;
        for i in 0..100 {
            let c = m.collision_probability(f64::from(i) * 0.1);
            assert!(c < last);
            last = c;
        }
    }

    mod properties {
        use super::*;
        use proptest::prelude::*;

        fn depth_value() -> impl Strategy<Value = f32> {
            prop_oneof![
                6 => 0.001f32..15.0,
                1 => Just(f32::INFINITY),
                1 => Just(f32::NAN),
            ]
        }

        fn scene() -> impl Strategy<Value = (PinholeCamera, Vec<f32>, f64)> {
            (7u32..40, 4u32..30, 20.0f64..120.0, -0.6f64..0.6).prop_flat_map(
                |(w, h, fovy, pitch)| {
                    let cam = PinholeCamera::from_fovy(w, h, fovy);
                    (
                        Just(cam),
                        proptest::collection::vec(depth_value(), (w * h) as usize),
                        Just(pitch),
                    )
                },
            )
        }

        proptest! {
            #[test]
            fn min_distance_equals_brute_force((cam, depth, pitch) in scene(), width in 0.1f64..2.0, height in 0.1f64..2.0) {
                let m = CollisionModel { width_m: width, height_m: height, ..CollisionModel::default() };
                let mut brute = f64::INFINITY;
                for row in 0..cam.height {
                    for col in 0..cam.width {
                        let z = f64::from(depth[(row * cam.width + col) as usize]);
                        if z.is_finite() && m.in_corridor(cam.unproject(PinholeCamera::pixel_centre(col, row), z), pitch) {
                            brute = brute.min(z);
                        }
                    }
                }
                let expected = if brute.is_finite() { brute.clamp(0.01, 10.0) } else { 10.0 };
                let d = m.min_distance(&depth, &cam, pitch);
                prop_assert!(!d.is_nan());
                prop_assert!((0.01..=10.0).contains(&d));
                prop_assert!((d - expected).abs() < 1e-9, "d = {d}, brute force {expected}");
            }

            #[test]
            fn grid_equals_brute_force_cell_minimum((cam, depth, _pitch) in scene()) {
                let m = CollisionModel::default();
                let mut grid = [0.0; GRID_ROWS * GRID_COLS];
                m.coarse_grid(&depth, cam.width as usize, &mut grid);
                let (w, h) = (cam.width as usize, cam.height as usize);
                for r in 0..GRID_ROWS {
                    for c in 0..GRID_COLS {
                        let mut brute = f32::INFINITY;
                        for row in 0..h {
                            for col in 0..w {
                                let in_cell = (r * h / GRID_ROWS..(r + 1) * h / GRID_ROWS).contains(&row)
                                    && (c * w / GRID_COLS..(c + 1) * w / GRID_COLS).contains(&col);
                                let z = depth[row * w + col];
                                if in_cell && z < brute {
                                    brute = z;
                                }
                            }
                        }
                        let expected = if brute.is_finite() { brute.clamp(0.01, 10.0) } else { 10.0 };
                        let g = grid[r * GRID_COLS + c];
                        prop_assert!(!g.is_nan() && (0.01..=10.0).contains(&g));
                        prop_assert_eq!(g, expected);
                    }
                }
            }

            #[test]
            fn probability_is_monotone_and_bounded(a in 0.0f64..50.0, b in 0.0f64..50.0) {
                let m = CollisionModel::default();
                let (ca, cb) = (m.collision_probability(a), m.collision_probability(b));
                prop_assert!((0.0..=0.5).contains(&ca));
                if a < b { prop_assert!(ca >= cb); }
            }
        }
    }
}
