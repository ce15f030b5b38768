use serde::{Deserialize, Serialize};

/// A pinhole camera in the OpenCV optical frame (x right, y down, z forward), square pixels,
/// pixel centres at +0.5 (pixel (0, 0) covers u in [0, 1)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PinholeCamera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl PinholeCamera {
    /// A positive size and finite intrinsics with fx, fy > 0: what every reader of a camera from
    /// a file (dataset or bundle manifest) requires before projecting with it.
    pub fn has_valid_intrinsics(&self) -> bool {
        self.width > 0
            && self.height > 0
            && [self.fx, self.fy].iter().all(|v| v.is_finite() && *v > 0.0)
            && [self.cx, self.cy].iter().all(|v| v.is_finite())
    }

    /// Intrinsics of an ideal camera: fx = fy = (H/2) / tan(fovy/2), cx = W/2, cy = H/2 (ARCHITECTURE.md "Conventions").
    pub fn from_fovy(width: u32, height: u32, fovy_deg: f64) -> Self {
        let fy = f64::from(height) / 2.0 / (fovy_deg.to_radians() / 2.0).tan();
        Self {
            width,
            height,
            fx: fy,
            fy,
            cx: f64::from(width) / 2.0,
            cy: f64::from(height) / 2.0,
        }
    }

    /// Pixel coordinates (u, v) of a point in the optical frame; `None` behind the camera.
    pub fn project(&self, p_in_camera: [f64; 3]) -> Option<[f64; 2]> {
        let [x, y, z] = p_in_camera;
        (z > 0.0).then(|| [self.fx * x / z + self.cx, self.fy * y / z + self.cy])
    }

    /// The point at optical-axis depth `z` seen through pixel coordinates (u, v).
    pub fn unproject(&self, uv: [f64; 2], z: f64) -> [f64; 3] {
        [
            (uv[0] - self.cx) / self.fx * z,
            (uv[1] - self.cy) / self.fy * z,
            z,
        ]
    }

    /// The centre of pixel (column, row).
    pub fn pixel_centre(column: u32, row: u32) -> [f64; 2] {
        [f64::from(column) + 0.5, f64::from(row) + 0.5]
    }

    /// Horizontal field of view in degrees.
    pub fn fovx_deg(&self) -> f64 {
        2.0 * (f64::from(self.width) / 2.0 / self.fx).atan().to_degrees()
    }

    /// Row-major 3x3 intrinsic matrix K.
    pub fn k(&self) -> [f64; 9] {
        [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intrinsics_of_thesis_camera() {
        let cam = PinholeCamera::from_fovy(960, 544, 60.0);
        // (544/2) / tan(30 deg) = 272 * sqrt(3)
        assert!((cam.fy - 272.0 * 3f64.sqrt()).abs() < 1e-9);
        assert_eq!(cam.fx, cam.fy);
        assert_eq!((cam.cx, cam.cy), (480.0, 272.0));
    }

    #[test]
    fn project_unproject_round_trip() {
        let cam = PinholeCamera::from_fovy(960, 544, 60.0);
        let p = [0.3, -0.2, 2.5];
        let uv = cam.project(p).expect("in front");
        let q = cam.unproject(uv, p[2]);
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-12);
        }
        assert!(cam.project([0.0, 0.0, -1.0]).is_none());
    }

    #[test]
    fn image_edge_is_half_fov() {
        let cam = PinholeCamera::from_fovy(960, 544, 60.0);
        // The top edge of the image (v = 0) is 30 deg above the axis.
        let p = cam.unproject([cam.cx, 0.0], 1.0);
        assert!(((-p[1]).atan().to_degrees() - 30.0).abs() < 1e-9);
    }
}
