use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::{CollisionModel, GRID_COLS, GRID_ROWS};
use serde::{Deserialize, Serialize};

/// Topic names of a sequence (documented field by field in datasets/README.md).
pub mod topics {
    pub const IMAGE: &str = "/camera/image";
    /// Foxglove's view of the depth: 16UC1 mm (format 2) or the exact 32FC1 (format 1, `raw32`).
    pub const DEPTH: &str = "/camera/depth";
    /// The exact f32 depth, losslessly coded (`depthgen_datasets::depth_codec`).
    pub const DEPTH_EXACT: &str = "/camera/depth_exact";
    pub const CALIBRATION: &str = "/camera/calibration";
    pub const TF: &str = "/tf";
    pub const STATE: &str = "/drone/state";
    pub const IMU: &str = "/drone/imu";
    pub const MOTORS: &str = "/drone/motors";
    pub const LABELS: &str = "/labels";
    pub const COLLISION_BOX: &str = "/camera/collision_box";
}

/// Frame ids used in the Foxglove messages.
pub mod frames {
    pub const WORLD: &str = "world";
    pub const BODY: &str = "base_link";
    pub const CAMERA: &str = "camera_optical";
}

/// The drone's state at a camera frame (JSON on `/drone/state`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DroneState {
    /// Position of the body origin in the world, m.
    pub p: [f64; 3],
    /// Velocity in the world frame, m/s.
    pub v: [f64; 3],
    /// Orientation world_from_body, (w, x, y, z).
    pub q: [f64; 4],
    /// Angular velocity in the body frame, rad/s.
    pub w: [f64; 3],
    /// Reference position the controller tracks, m.
    pub p_ref: [f64; 3],
    /// Reference velocity, m/s.
    pub v_ref: [f64; 3],
    /// Reference yaw, rad.
    pub yaw_ref: f64,
    /// Exact distance from the camera centre to the nearest obstacle surface, m.
    pub camera_clearance_m: f64,
    /// Index of the flight segment being flown.
    pub segment: u32,
}

/// One IMU sample (JSON on `/drone/imu`): MuJoCo accelerometer and gyro at the IMU site.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Imu {
    /// Specific force in the body frame, m/s^2 (reads +9.81 on z at hover).
    pub accel: [f64; 3],
    /// Angular velocity in the body frame, rad/s.
    pub gyro: [f64; 3],
}

/// Rotor commands and rotor speeds (JSON on `/drone/motors`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Motors {
    /// Commanded rotor speeds, krpm.
    pub command_krpm: [f64; 4],
    /// Rotor speeds after the first-order motor lag, krpm.
    pub rotor_krpm: [f64; 4],
    /// Thrust of each rotor, N.
    pub thrust_n: [f64; 4],
}

/// The per-frame collision labels (JSON on `/labels`; thesis ch. 2.4, 3.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Labels {
    /// Coarse grid of minimum depths, row-major `grid_rows x grid_cols`, clipped to the model's range, m.
    pub grid_m: Vec<f32>,
    pub grid_rows: u32,
    pub grid_cols: u32,
    /// Minimum depth inside the pitch-compensated corridor, m (the range maximum when empty).
    pub d_m: f64,
    /// Time to collision d / v_fwd, s; null when not approaching.
    pub ttc_s: Option<f64>,
    /// Collision probability from the TTC (thesis eq. 4.4 by default).
    pub c: f64,
    /// Camera pitch, rad, positive nose up.
    pub pitch_rad: f64,
    /// Velocity along the camera's forward axis, m/s.
    pub forward_speed_mps: f64,
    /// The corridor's rectangle in the image at depth d: [u_min, v_min, u_max, v_max], px.
    pub box_px: [f64; 4],
    /// Per cell (row-major), whether it holds at least one measured depth pixel. Written only for
    /// imported real data, where missing depth (+inf) is no measurement rather than "far"; absent
    /// on simulated data, where every cell is measured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid_valid: Option<Vec<bool>>,
}

impl Labels {
    /// The labels of one depth map (row-major `camera.width x camera.height`, metric z, +inf
    /// where nothing was seen) for a camera at `pitch_rad` moving forward at `forward_speed_mps`:
    /// the coarse grid, the corridor distance d, TTC and c (thesis eq. 4.4), and the box at d.
    /// Simulated and imported frames both go through here, so their labels mean the same.
    pub fn from_depth(
        model: &CollisionModel,
        camera: &PinholeCamera,
        depth: &[f32],
        pitch_rad: f64,
        forward_speed_mps: f64,
    ) -> Self {
        let d = model.min_distance(depth, camera, pitch_rad);
        let ttc = model.ttc(d, forward_speed_mps);
        let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
        model.coarse_grid(depth, camera.width as usize, &mut grid);
        Self {
            grid_m: grid.to_vec(),
            grid_rows: GRID_ROWS as u32,
            grid_cols: GRID_COLS as u32,
            d_m: d,
            ttc_s: ttc.is_finite().then_some(ttc),
            c: model.collision_probability(ttc),
            pitch_rad,
            forward_speed_mps,
            box_px: model.corridor_box(camera, d, pitch_rad),
            grid_valid: None,
        }
    }
}

/// Least share of a cell's pixels with depth for its minimum to be a measurement: below it the
/// nearest surface may well be among the holes (a depth camera loses returns on near, dark and
/// shiny surfaces), so the cell is neither near nor far and is left out of losses and metrics.
pub const MIN_MEASURED_SHARE: f64 = 0.25;

/// Per grid cell (cell bounds as in `CollisionModel::coarse_grid`), whether at least
/// [`MIN_MEASURED_SHARE`] of its depth pixels are finite and positive: a measured cell.
pub fn measured_cells(depth: &[f32], width: usize) -> Vec<bool> {
    let height = depth.len().checked_div(width).unwrap_or(0);
    let mut out = vec![false; GRID_ROWS * GRID_COLS];
    for r in 0..GRID_ROWS {
        for c in 0..GRID_COLS {
            let (c0, c1) = (c * width / GRID_COLS, (c + 1) * width / GRID_COLS);
            let rows = r * height / GRID_ROWS..(r + 1) * height / GRID_ROWS;
            let pixels = rows.len() * (c1 - c0);
            let measured: usize = rows
                .map(|row| {
                    depth[row * width + c0..row * width + c1]
                        .iter()
                        .filter(|z| z.is_finite() && **z > 0.0)
                        .count()
                })
                .sum();
            out[r * GRID_COLS + c] =
                pixels > 0 && measured as f64 >= MIN_MEASURED_SHARE * pixels as f64;
        }
    }
    out
}

/// JSON Schemas (draft 2020-12) of the custom topics, stored in the MCAP so Foxglove shows fields.
pub mod schemas {
    pub const DRONE_STATE: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.DroneState","type":"object","properties":{"p":{"type":"array","items":{"type":"number"},"description":"position in world, m"},"v":{"type":"array","items":{"type":"number"},"description":"velocity in world, m/s"},"q":{"type":"array","items":{"type":"number"},"description":"world_from_body quaternion (w,x,y,z)"},"w":{"type":"array","items":{"type":"number"},"description":"body angular velocity, rad/s"},"p_ref":{"type":"array","items":{"type":"number"}},"v_ref":{"type":"array","items":{"type":"number"}},"yaw_ref":{"type":"number"},"camera_clearance_m":{"type":"number","description":"distance camera to nearest obstacle surface, m"},"segment":{"type":"integer"}}}"#;
    pub const IMU: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.Imu","type":"object","properties":{"accel":{"type":"array","items":{"type":"number"},"description":"specific force in body frame, m/s^2"},"gyro":{"type":"array","items":{"type":"number"},"description":"body angular velocity, rad/s"}}}"#;
    pub const LABELS: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.Labels","type":"object","properties":{"grid_m":{"type":"array","items":{"type":"number"},"description":"row-major coarse grid of minimum depth, m"},"grid_rows":{"type":"integer"},"grid_cols":{"type":"integer"},"d_m":{"type":"number","description":"minimum depth in the corridor, m"},"ttc_s":{"type":["number","null"],"description":"time to collision, s"},"c":{"type":"number","description":"collision probability"},"pitch_rad":{"type":"number"},"forward_speed_mps":{"type":"number"},"box_px":{"type":"array","items":{"type":"number"},"description":"corridor box at depth d: u_min v_min u_max v_max"}}}"#;
    pub const MOTORS: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.Motors","type":"object","properties":{"command_krpm":{"type":"array","items":{"type":"number"}},"rotor_krpm":{"type":"array","items":{"type":"number"}},"thrust_n":{"type":"array","items":{"type":"number"}}}}"#;
}
