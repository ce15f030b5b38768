//! The perception stage: the camera rendered at its rate, each frame turned into obstacles
//! (oracle grid, pooled depth, or the model's grid), held for the latency, then delivered.

use std::collections::VecDeque;

use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::risk::{GridRisk, cells_in_box};
use depthgen_deploy::collision::smooth::{CameraMount, CameraPatch, camera_pose, patches_in_world};
use depthgen_deploy::collision::{CollisionModel, GRID_COLS, GRID_ROWS, camera_pitch};
use nalgebra::Vector3;

use super::link::{Delivery, FrameObstacles};
use super::pictures::{GRID_PICTURE_FRAMES, GridSnapshot};
use super::writer::{FlightWriter, FrameView};
use super::{FlyConfig, Perception, PerceptionMode};
use crate::GenError;
use crate::controller::BodyState;
use crate::plant::Plant;
use crate::sequence::frame_step;

/// How often, and by how much, the oracle grid's corridor distance fell short of the exact one.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct GridCheck {
    pub(super) frames: u32,
    pub(super) short_frames: u32,
    pub(super) short_sum_m: f64,
}

impl GridCheck {
    /// Mean shortfall over the short frames, m (0 when none).
    pub(super) fn short_mean_m(&self) -> f64 {
        if self.short_frames > 0 {
            self.short_sum_m / f64::from(self.short_frames)
        } else {
            0.0
        }
    }
}

/// Frames on their way from the camera to the controller.
pub(super) struct Sensing<'p> {
    mode: PerceptionMode,
    perception: Option<&'p mut dyn Perception>,
    camera: PinholeCamera,
    mount: CameraMount,
    model_c: CollisionModel,
    rate_hz: f64,
    dt_s: f64,
    depth_block_px: u32,
    latency_steps: u64,
    next_frame: u64,
    pending: VecDeque<Delivery>,
    rgb: Vec<u8>,
    depth: Vec<f32>,
    camera_patches: Vec<CameraPatch>,
    pub(super) check: GridCheck,
    /// The model's grid against the oracle grid of the same frame (`run:` modes only).
    pub(super) risk: Option<GridRisk>,
    /// The last frames of a `run:` flight with both grids, for its grid picture (None: off).
    snapshots: Option<VecDeque<GridSnapshot>>,
    /// `run:` modes: the model's wall time per frame, µs (timing only, never in the results).
    pub(super) perception_us: Vec<f64>,
}

/// Frames a `run:` flight keeps for its grid picture (0.5 s at 30 Hz).
const SNAPSHOT_FRAMES: usize = 16;

impl<'p> Sensing<'p> {
    /// The schedule of `mode`; `run:DIR` needs the caller's model.
    pub(super) fn new(
        cfg: &FlyConfig,
        mode: &PerceptionMode,
        perception: Option<&'p mut dyn Perception>,
        camera: PinholeCamera,
        mount: CameraMount,
    ) -> Result<Self, GenError> {
        if matches!(mode, PerceptionMode::Run(_)) && perception.is_none() {
            return Err(GenError::Plan(
                "perception run:DIR needs a model (the CLI loads it)".into(),
            ));
        }
        Ok(Self {
            mode: mode.clone(),
            perception,
            camera,
            mount,
            model_c: cfg.nmpc.collision.model,
            rate_hz: cfg.camera.rate_hz,
            dt_s: cfg.physics_dt_s,
            depth_block_px: cfg.depth_block_px,
            latency_steps: (cfg.latency_s / cfg.physics_dt_s).round() as u64,
            next_frame: 0,
            pending: VecDeque::new(),
            rgb: Vec::new(),
            depth: Vec::new(),
            camera_patches: Vec::new(),
            check: GridCheck::default(),
            risk: matches!(mode, PerceptionMode::Run(_)).then(GridRisk::default),
            snapshots: None,
            perception_us: Vec::new(),
        })
    }

    /// Keeps the last frames with both grids (`run:` modes), for [`Sensing::grid_picture_frames`].
    pub(super) fn keep_snapshots(mut self) -> Self {
        if matches!(self.mode, PerceptionMode::Run(_)) {
            self.snapshots = Some(VecDeque::with_capacity(SNAPSHOT_FRAMES));
        }
        self
    }

    /// Up to [`GRID_PICTURE_FRAMES`] of the kept frames, evenly spaced, ending at the last one.
    pub(super) fn grid_picture_frames(&self) -> Vec<GridSnapshot> {
        let Some(kept) = &self.snapshots else {
            return Vec::new();
        };
        let n = kept.len();
        let step = (SNAPSHOT_FRAMES / GRID_PICTURE_FRAMES).max(1);
        let mut picked: Vec<GridSnapshot> = (0..GRID_PICTURE_FRAMES)
            .filter_map(|i| n.checked_sub(1 + i * step).map(|k| kept[k].clone()))
            .collect();
        picked.reverse();
        picked
    }

    fn snapshot(&mut self, time_ns: u64, oracle: &[f32], predicted: &[f32]) {
        let Some(kept) = self.snapshots.as_mut() else {
            return;
        };
        if kept.len() == SNAPSHOT_FRAMES {
            kept.pop_front();
        }
        kept.push_back(GridSnapshot {
            time_s: time_ns as f64 * 1e-9,
            rgb: self.rgb.clone(),
            oracle: oracle.to_vec(),
            predicted: predicted.to_vec(),
        });
    }

    /// Whether this mode renders the camera at all.
    pub(super) fn renders(mode: &PerceptionMode) -> bool {
        *mode != PerceptionMode::None
    }

    /// The frame rendered last (RGB, depth), for the recording stage.
    pub(super) fn frame(&self) -> (&[u8], &[f32]) {
        (&self.rgb, &self.depth)
    }

    /// On a camera step: render, check the oracle grid, record it, queue the frame's obstacles;
    /// true when a frame was taken.
    pub(super) fn sense(
        &mut self,
        step: u64,
        time_ns: u64,
        plant: &mut Plant<'_>,
        state: &BodyState,
        writer: Option<&mut FlightWriter>,
    ) -> Result<bool, GenError> {
        if !Self::renders(&self.mode)
            || step != frame_step(self.next_frame, self.rate_hz, self.dt_s)
        {
            return Ok(false);
        }
        plant.render(&mut self.rgb, &mut self.depth)?;
        let forward = state.world_from_body * Vector3::x();
        let pitch = camera_pitch(forward.into());
        let exact_d = self.model_c.min_distance(&self.depth, &self.camera, pitch);
        let mut grid = [0.0f32; GRID_ROWS * GRID_COLS];
        self.model_c
            .coarse_grid(&self.depth, self.camera.width as usize, &mut grid);
        self.check_grid(&grid, exact_d, pitch);
        let q = state.world_from_body.quaternion();
        let (pc, qc) = camera_pose(state.p.into(), [q.w, q.i, q.j, q.k], &self.mount);
        let obstacles = self.obstacles(&grid, pc, qc)?;
        let predicted = match (&self.mode, &obstacles) {
            (PerceptionMode::Run(_), FrameObstacles::Grid(p)) => Some(p.as_slice()),
            _ => None,
        };
        if let Some(predicted) = predicted {
            self.count_risk(predicted, &grid, exact_d, pitch);
            self.snapshot(time_ns, &grid, predicted);
        }
        if let Some(w) = writer {
            let view = FrameView {
                rgb: &self.rgb,
                camera: &self.camera,
                oracle: &grid,
                predicted,
                d_exact_m: exact_d,
            };
            w.write_frame(time_ns, &view)?;
        }
        self.pending.push_back(Delivery {
            due_step: step + self.latency_steps,
            frame_ns: time_ns,
            camera_in_world: pc,
            world_from_camera: qc,
            obstacles,
        });
        self.next_frame += 1;
        Ok(true)
    }

    /// How far the oracle grid's corridor distance falls short of the exact one.
    fn check_grid(&mut self, grid: &[f32], exact_d: f64, pitch: f64) {
        let model_c = &self.model_c;
        let mut cells = Vec::new();
        model_c.grid_patches(grid, &self.camera, &mut cells);
        let grid_d = cells
            .iter()
            .filter(|c| {
                model_c.patch_in_corridor(c.centre_in_camera, [c.half_x_m, c.half_y_m], pitch)
            })
            .map(|c| c.centre_in_camera[2])
            .fold(model_c.max_depth_m, f64::min);
        self.check.frames += 1;
        if grid_d < exact_d - 0.05 {
            self.check.short_frames += 1;
            self.check.short_sum_m += exact_d - grid_d;
        }
    }

    /// Missed obstacles and phantoms of the model's grid in the corridor box's cells at the
    /// exact corridor distance (the cells `eval` counts), against the oracle grid.
    fn count_risk(&mut self, predicted: &[f32], oracle: &[f32], exact_d: f64, pitch: f64) {
        let Some(risk) = self.risk.as_mut() else {
            return;
        };
        let box_px = self.model_c.corridor_box(&self.camera, exact_d, pitch);
        let size = (self.camera.width, self.camera.height);
        let corridor = cells_in_box(box_px, (GRID_ROWS, GRID_COLS), size);
        risk.add(predicted, oracle, &corridor);
    }

    /// What the frame tells the controller, in this mode.
    fn obstacles(
        &mut self,
        grid: &[f32],
        pc: [f64; 3],
        qc: [f64; 4],
    ) -> Result<FrameObstacles, GenError> {
        Ok(match &self.mode {
            PerceptionMode::Oracle => FrameObstacles::Grid(grid.to_vec()),
            PerceptionMode::Depth => {
                self.camera_patches.clear();
                depth_patches(
                    &self.depth,
                    &self.camera,
                    self.depth_block_px,
                    self.model_c.max_depth_m,
                    &mut self.camera_patches,
                );
                let mut world_patches = Vec::with_capacity(self.camera_patches.len());
                patches_in_world(&self.camera_patches, pc, qc, &mut world_patches);
                FrameObstacles::Patches(world_patches)
            }
            PerceptionMode::Run(_) => {
                let model = self.perception.as_mut().ok_or_else(|| {
                    GenError::Plan("perception run:DIR needs a model (the CLI loads it)".into())
                })?;
                let (w, h) = (self.camera.width, self.camera.height);
                let started = std::time::Instant::now();
                let grid = model.grid(&self.rgb, w, h).map_err(GenError::Plan)?;
                self.perception_us
                    .push(started.elapsed().as_secs_f64() * 1e6);
                FrameObstacles::Grid(grid.to_vec())
            }
            PerceptionMode::None => FrameObstacles::Patches(Vec::new()),
        })
    }

    /// Hands the controller every frame whose latency has passed.
    pub(super) fn deliver_due(
        &mut self,
        step: u64,
        mut deliver: impl FnMut(Delivery) -> Result<(), GenError>,
    ) -> Result<(), GenError> {
        while let Some(d) = self.pending.pop_front() {
            if d.due_step > step {
                self.pending.push_front(d);
                break;
            }
            deliver(d)?;
        }
        Ok(())
    }
}

/// Patches of the `depth` mode: the depth min-pooled into `block` px blocks.
fn depth_patches(
    depth: &[f32],
    camera: &PinholeCamera,
    block: u32,
    max_depth: f64,
    out: &mut Vec<CameraPatch>,
) {
    let (w, h) = (camera.width, camera.height);
    for by in (0..h).step_by(block as usize) {
        for bx in (0..w).step_by(block as usize) {
            let (x1, y1) = ((bx + block).min(w), (by + block).min(h));
            let mut z = f32::INFINITY;
            for row in by..y1 {
                for &d in &depth[(row * w + bx) as usize..(row * w + x1) as usize] {
                    if d < z {
                        z = d;
                    }
                }
            }
            let z = f64::from(z);
            if !(z > 0.0 && z < max_depth) {
                continue;
            }
            let (u0, u1, v0, v1) = (f64::from(bx), f64::from(x1), f64::from(by), f64::from(y1));
            out.push(CameraPatch {
                centre_in_camera: camera.unproject([(u0 + u1) / 2.0, (v0 + v1) / 2.0], z),
                half_x_m: (u1 - u0) / 2.0 / camera.fx * z,
                half_y_m: (v1 - v0) / 2.0 / camera.fy * z,
            });
        }
    }
}
