//! Keeping the direction of motion inside the camera's view. The camera looks along the heading
//! and c (thesis eq. 4.4) looks along it too: its corridor and its TTC are the heading's. A
//! drone that slides sideways more steeply than the view's half angle flies into space no grid
//! has shown it, and c cannot tell (in the 2 m forests the oracle's typical collision is a pole
//! 60-70 degrees off the heading, met sideways after a swerve). The view residual
//!
//!   r = s softplus(e / s),  e = |v_lat|_s - tan(alpha) v_fwd,
//!
//! with v_fwd and v_lat the horizontal velocity along and across the heading (f = R e_x on the
//! ground plane) and |x|_s = sqrt(x^2 + s^2) - s, rises once the velocity leaves the cone of
//! half angle alpha about the heading, and is flat inside it. The thesis has no such term;
//! ClearNav's cost on the angle between velocity and optical axis is the same idea.

use serde::{Deserialize, Serialize};

use super::smooth::{sigmoid, softplus};
use super::{SettingError, check_weight, require_setting};

/// Weight and shape of the view residual (`nmpc.view` in the config).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ViewCost {
    /// Q_v on r^2 (stage-scaled by dt like the other stage costs); 0 = off. Active only while
    /// obstacles are set, like the collision term.
    pub weight: f64,
    /// alpha: the half angle between velocity and heading beyond which r rises, deg.
    pub half_angle_deg: f64,
    /// s: the softplus and |.| width, m/s.
    pub softness_mps: f64,
}

impl Default for ViewCost {
    /// Off (the thesis' cost); `fly` and cfmpc set the tuned weight (see `DEFAULT_VIEW_WEIGHT`).
    fn default() -> Self {
        Self {
            weight: 0.0,
            half_angle_deg: 35.0,
            softness_mps: 0.1,
        }
    }
}

/// r and its gradient with respect to the velocity (the attitude enters only through the
/// heading, held fixed in the gradient as the collision term's attitude is).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ViewResidual {
    pub r: f64,
    pub dr_dv: [f64; 3],
}

/// The horizontal unit heading (f = R(q) e_x on the ground plane) of a (w, x, y, z)
/// quaternion; world x where the nose points straight up or down.
pub fn horizontal_heading(q: &[f64; 4]) -> [f64; 2] {
    let [w, x, y, z] = *q;
    let f = [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + w * z)];
    let n = f[0].hypot(f[1]);
    if n > 1e-9 && n.is_finite() {
        [f[0] / n, f[1] / n]
    } else {
        [1.0, 0.0]
    }
}

impl ViewCost {
    /// tan(alpha).
    fn tan_half_angle(&self) -> f64 {
        self.half_angle_deg.to_radians().tan()
    }

    /// r at velocity `v` for heading `q` (see the module docs), and dr/dv.
    pub fn residual(&self, q: &[f64; 4], v: &[f64; 3]) -> ViewResidual {
        let h = horizontal_heading(q);
        let l = [-h[1], h[0]];
        let s = self.softness_mps;
        let v_fwd = h[0] * v[0] + h[1] * v[1];
        let v_lat = l[0] * v[0] + l[1] * v[1];
        let root = v_lat.hypot(s);
        let e = root - s - self.tan_half_angle() * v_fwd;
        let x = e / s;
        let r = s * softplus(x);
        let de = sigmoid(x);
        let d_lat = v_lat / root;
        let k = self.tan_half_angle();
        ViewResidual {
            r,
            dr_dv: [
                de * (d_lat * l[0] - k * h[0]),
                de * (d_lat * l[1] - k * h[1]),
                0.0,
            ],
        }
    }

    /// The ranges every reader relies on: weight finite >= 0, alpha in (0, 89] deg, s in
    /// (0, 10] m/s. Returns the first bad field's name, value and what was expected.
    pub fn check(&self) -> Result<(), SettingError> {
        check_weight(self.weight)?;
        let a = self.half_angle_deg;
        require_setting("half_angle_deg", a, a > 0.0 && a <= 89.0, "in (0, 89] deg")?;
        let s = self.softness_mps;
        require_setting("softness_mps", s, s > 0.0 && s <= 10.0, "in (0, 10] m/s")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::collision::test_poses::{LEVEL, yawed};

    #[test]
    fn flat_inside_the_cone_and_rising_outside() {
        let cost = ViewCost::default();
        // Straight ahead at 2 m/s: deep inside, r ~ 0.
        assert!(cost.residual(&LEVEL, &[2.0, 0.0, 0.0]).r < 1e-6);
        // 30 deg off at 2 m/s (inside 35 deg): still small.
        let inside = [
            2.0 * 30f64.to_radians().cos(),
            2.0 * 30f64.to_radians().sin(),
            0.0,
        ];
        assert!(cost.residual(&LEVEL, &inside).r < 0.02);
        // Straight sideways at 1 m/s: e = (sqrt(1 + s^2) - s) ~ 0.905, r ~ e.
        let side = cost.residual(&LEVEL, &[0.0, -1.0, 0.0]);
        let e = 1.0f64.hypot(0.1) - 0.1;
        assert!((side.r - e).abs() < 1e-4, "{}", side.r);
        // Symmetric in the side, and the vertical speed does not count.
        let left = cost.residual(&LEVEL, &[0.0, 1.0, 0.7]);
        assert!((left.r - side.r).abs() < 1e-12);
        assert_eq!(left.dr_dv[2], 0.0);
        // Backwards at 1 m/s is outside any cone: e = tan(35 deg), r ~ e.
        let back = cost.residual(&LEVEL, &[-1.0, 0.0, 0.0]).r;
        assert!((back - 35f64.to_radians().tan()).abs() < 1e-3, "{back}");
    }

    #[test]
    fn follows_the_heading() {
        let cost = ViewCost::default();
        let q = yawed(std::f64::consts::FRAC_PI_2);
        // Heading world y: moving along y is ahead, along x is sideways.
        assert!(cost.residual(&q, &[0.0, 2.0, 0.0]).r < 1e-6);
        assert!(cost.residual(&q, &[1.0, 0.0, 0.0]).r > 0.8);
        let h = horizontal_heading(&q);
        assert!(h[0].abs() < 1e-12 && (h[1] - 1.0).abs() < 1e-12);
        // Nose straight up: world x.
        let up = [0.5f64.sqrt(), 0.0, -(0.5f64.sqrt()), 0.0];
        assert_eq!(horizontal_heading(&up), [1.0, 0.0]);
    }

    #[test]
    fn the_gradient_matches_central_differences() {
        let cost = ViewCost {
            weight: 1.0,
            half_angle_deg: 35.0,
            softness_mps: 0.1,
        };
        let h = 1e-6;
        for (yaw, v) in [
            (0.0, [1.0, 1.2, 0.1]),
            (0.3, [0.5, -2.0, 0.0]),
            (-1.0, [2.0, 0.05, -0.3]),
            (2.5, [-0.4, 0.3, 0.0]),
            (0.0, [1.5, 0.0, 0.0]),
        ] {
            let q = yawed(yaw);
            let g = cost.residual(&q, &v);
            for i in 0..3 {
                let (mut up, mut down) = (v, v);
                up[i] += h;
                down[i] -= h;
                let fd = (cost.residual(&q, &up).r - cost.residual(&q, &down).r) / (2.0 * h);
                assert!(
                    (fd - g.dr_dv[i]).abs() < 1e-6,
                    "yaw {yaw} v {v:?} i {i}: {fd} vs {}",
                    g.dr_dv[i]
                );
            }
        }
    }

    #[test]
    fn refuses_out_of_range_settings_by_name() {
        let ok = ViewCost::default();
        assert!(ok.check().is_ok());
        for (bad, field) in [
            (ViewCost { weight: -1.0, ..ok }, "weight"),
            (
                ViewCost {
                    weight: f64::NAN,
                    ..ok
                },
                "weight",
            ),
            (
                ViewCost {
                    half_angle_deg: 90.0,
                    ..ok
                },
                "half_angle_deg",
            ),
            (
                ViewCost {
                    half_angle_deg: 0.0,
                    ..ok
                },
                "half_angle_deg",
            ),
            (
                ViewCost {
                    softness_mps: 0.0,
                    ..ok
                },
                "softness_mps",
            ),
            (
                ViewCost {
                    softness_mps: f64::INFINITY,
                    ..ok
                },
                "softness_mps",
            ),
        ] {
            assert_eq!(bad.check().unwrap_err().0, field);
        }
    }
}
