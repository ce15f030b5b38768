//! A flight's MCAP, made to replay in Foxglove: `/world` (floor, poles, boxes as a
//! `SceneUpdate`), `/tf` (world -> drone -> camera), the NMPC's plan and reference as JSON and as
//! line strips (the plan coloured by c per node), `/nmpc/collision`, and at the perception rate
//! the camera image (JPEG) with its calibration and the oracle and (run: modes) the model's
//! grid drawn on it. A channel is declared when its first message is written: no topic is empty.

use std::collections::BTreeMap;
use std::path::Path;

use depthgen_datasets::messages::{frames, schemas, topics};
use depthgen_datasets::writer::{
    SequenceWriter, Transform, camera_calibration, frame_transform, timestamp,
};
use depthgen_datasets::{DroneState, WriterOptions};
use depthgen_deploy::PinholeCamera;
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};
use depthgen_deploy::nmpc::Nmpc;
use depthgen_deploy::nmpc::model::State;
use depthgen_deploy::runtime::protocol::CommandMsg;
use foxglove::Encode;
use foxglove::messages::points_annotation::Type as PointsType;
use foxglove::messages::{
    Color, CompressedImage, CubePrimitive, CylinderPrimitive, FrameTransforms, ImageAnnotations,
    LinePrimitive, Point2, Point3, PointsAnnotation, Pose, Quaternion, SceneEntity, SceneUpdate,
    SpherePrimitive, TextAnnotation, Vector3,
};
use serde::Serialize;

use crate::GenError;
use crate::controller::BodyState;
use crate::world::{Shape, World};

/// Topics of a flight's MCAP beside the dataset's `/drone/state`, `/tf`, `/camera/*`.
pub mod flight_topics {
    pub const WORLD: &str = "/world";
    pub const PLAN: &str = "/nmpc/plan";
    pub const PLAN_LINE: &str = "/nmpc/plan/line";
    pub const REFERENCE: &str = "/nmpc/reference";
    pub const REFERENCE_LINE: &str = "/nmpc/reference/line";
    pub const COLLISION: &str = "/nmpc/collision";
    pub const GRID: &str = "/perception/grid";
    pub const GRID_ORACLE: &str = "/perception/grid/oracle";
    pub const GRID_MODEL: &str = "/perception/grid/model";
}
use flight_topics as ft;

/// JPEG quality of the replayed camera frames (a 240 x 136 frame is about 6 KB).
const JPEG_QUALITY: u8 = 85;

/// The controller's view and the drone's state as MCAP.
pub(super) struct FlightWriter {
    inner: SequenceWriter,
    /// Channels declared so far, by topic.
    channels: BTreeMap<&'static str, u16>,
    body_from_camera: Transform,
    jpeg: Vec<u8>,
}

/// `/nmpc/plan`: the predicted path of the current solution.
#[derive(Serialize)]
struct PlanMessage<'a> {
    p: &'a [[f64; 3]],
    v: &'a [[f64; 3]],
}

/// `/nmpc/collision`: smooth c_i per node, obstacles in use, clearance.
#[derive(Serialize)]
struct CollisionMessage<'a> {
    c: &'a [f64],
    c0: f64,
    obstacles: usize,
    min_clearance_m: f64,
}

/// One camera frame as the flight's MCAP shows it.
pub(super) struct FrameView<'a> {
    pub(super) rgb: &'a [u8],
    pub(super) camera: &'a PinholeCamera,
    /// The oracle grid of the frame (row-major 4 x 7, m).
    pub(super) oracle: &'a [f32],
    /// The model's grid (run: modes).
    pub(super) predicted: Option<&'a [f32]>,
    pub(super) d_exact_m: f64,
}

const PLAN_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcPlan","type":"object","properties":{"p":{"type":"array","description":"predicted positions at the N+1 nodes, m"},"v":{"type":"array","description":"predicted velocities, m/s"}}}"#;
const COLLISION_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.NmpcCollision","type":"object","properties":{"c":{"type":"array","items":{"type":"number"},"description":"smooth collision probability per node"},"c0":{"type":"number"},"obstacles":{"type":"integer"},"min_clearance_m":{"type":"number"}}}"#;
const GRID_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"depthgen.FlightGrid","type":"object","properties":{"grid_m":{"type":"array","items":{"type":"number"},"description":"oracle 4x7 grid of the frame, m"},"predicted_m":{"type":["array","null"],"items":{"type":"number"},"description":"the model's 4x7 grid of the frame (run: modes), m"},"d_exact_m":{"type":"number","description":"exact corridor distance of the frame, m"}}}"#;

impl FlightWriter {
    /// Opens the MCAP and writes the world at time 0.
    pub(super) fn create(
        path: &Path,
        world: &World,
        (start, goal): ([f64; 3], [f64; 3]),
        body_from_camera: Transform,
    ) -> Result<Self, GenError> {
        let inner = SequenceWriter::create_bare(path, &WriterOptions::default())?;
        let mut w = Self {
            inner,
            channels: BTreeMap::new(),
            body_from_camera,
            jpeg: Vec::new(),
        };
        let scene = world_scene(world, start, goal);
        let channel = w.proto_channel::<SceneUpdate>(ft::WORLD)?;
        w.inner.write_proto(channel, 0, &scene)?;
        Ok(w)
    }

    fn json_channel(
        &mut self,
        topic: &'static str,
        name: &str,
        schema: &str,
    ) -> Result<u16, GenError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let id = self.inner.add_json_channel(topic, name, schema)?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    fn proto_channel<T: Encode>(&mut self, topic: &'static str) -> Result<u16, GenError> {
        if let Some(&id) = self.channels.get(topic) {
            return Ok(id);
        }
        let id = self.inner.add_proto_channel::<T>(topic)?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    /// One camera frame: the grids as JSON, the image (JPEG) with its calibration, and the
    /// oracle and the model's grid as image annotations.
    pub(super) fn write_frame(
        &mut self,
        time_ns: u64,
        frame: &FrameView<'_>,
    ) -> Result<(), GenError> {
        let grid = self.json_channel(ft::GRID, "depthgen.FlightGrid", GRID_SCHEMA)?;
        let msg = serde_json::json!({
            "grid_m": frame.oracle,
            "predicted_m": frame.predicted,
            "d_exact_m": frame.d_exact_m,
        });
        self.inner.write_json(grid, time_ns, &msg)?;
        let cam = frame.camera;
        self.jpeg.clear();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut self.jpeg, JPEG_QUALITY)
            .encode(
                frame.rgb,
                cam.width,
                cam.height,
                image::ExtendedColorType::Rgb8,
            )
            .map_err(|e| GenError::Encode(format!("JPEG of the flight's camera frame: {e}")))?;
        let image = self.proto_channel::<CompressedImage>(topics::IMAGE)?;
        let jpeg = std::mem::take(&mut self.jpeg);
        let written = self
            .inner
            .write_compressed_image(image, time_ns, &jpeg, "jpeg");
        self.jpeg = jpeg;
        written?;
        let stamp = Some(timestamp(time_ns));
        let calibration =
            self.proto_channel::<foxglove::messages::CameraCalibration>(topics::CALIBRATION)?;
        self.inner
            .write_proto(calibration, time_ns, &camera_calibration(stamp, cam))?;
        let oracle = self.proto_channel::<ImageAnnotations>(ft::GRID_ORACLE)?;
        let drawn = grid_annotations(time_ns, cam, frame.oracle, GridStyle::Oracle);
        self.inner.write_proto(oracle, time_ns, &drawn)?;
        if let Some(predicted) = frame.predicted {
            let model = self.proto_channel::<ImageAnnotations>(ft::GRID_MODEL)?;
            let drawn = grid_annotations(time_ns, cam, predicted, GridStyle::Model);
            self.inner.write_proto(model, time_ns, &drawn)?;
        }
        Ok(())
    }

    /// One control step: state and transforms, the plan (where the solver runs in this
    /// process), the reference and c.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn write_control(
        &mut self,
        time_ns: u64,
        state: &BodyState,
        q: [f64; 4],
        (p_ref, v_ref): ([f64; 3], [f64; 3]),
        (nmpc, cmd): (Option<&Nmpc>, &CommandMsg),
        x_ref: &[State],
        min_clearance: f64,
    ) -> Result<(), GenError> {
        // The reference's heading is its first node's attitude (level: a turn about z).
        let yaw_ref = x_ref
            .first()
            .map_or(0.0, |x| super::pilot::yaw_of([x[6], x[7], x[8], x[9]]));
        self.write_state(time_ns, state, q, (p_ref, v_ref, yaw_ref), min_clearance)?;
        let c = nmpc.map_or(&[][..], Nmpc::collision_probabilities);
        if let Some(nmpc) = nmpc {
            let xs = nmpc.predicted_states();
            let plan = self.json_channel(ft::PLAN, "depthgen.NmpcPlan", PLAN_SCHEMA)?;
            self.write_path(plan, ft::PLAN_LINE, time_ns, xs, c)?;
        }
        let reference = self.json_channel(ft::REFERENCE, "depthgen.NmpcPlan", PLAN_SCHEMA)?;
        self.write_path(reference, ft::REFERENCE_LINE, time_ns, x_ref, &[])?;
        let msg = CollisionMessage {
            c,
            c0: f64::from(cmd.collision_probability),
            obstacles: cmd.obstacles as usize,
            min_clearance_m: min_clearance,
        };
        let collision =
            self.json_channel(ft::COLLISION, "depthgen.NmpcCollision", COLLISION_SCHEMA)?;
        Ok(self.inner.write_json(collision, time_ns, &msg)?)
    }

    /// `/drone/state` and `/tf` (world -> base_link -> camera_optical).
    fn write_state(
        &mut self,
        time_ns: u64,
        state: &BodyState,
        q: [f64; 4],
        (p_ref, v_ref, yaw_ref): ([f64; 3], [f64; 3], f64),
        min_clearance: f64,
    ) -> Result<(), GenError> {
        let drone_state = DroneState {
            p: state.p.into(),
            v: state.v.into(),
            q,
            w: state.w.into(),
            p_ref,
            v_ref,
            yaw_ref,
            camera_clearance_m: min_clearance,
            segment: 0,
        };
        let channel =
            self.json_channel(topics::STATE, "depthgen.DroneState", schemas::DRONE_STATE)?;
        self.inner.write_json(channel, time_ns, &drone_state)?;
        let stamp = Some(timestamp(time_ns));
        let world_from_body = Transform {
            translation: state.p.into(),
            rotation: q,
        };
        let tf = FrameTransforms {
            transforms: vec![
                frame_transform(stamp, frames::WORLD, frames::BODY, world_from_body),
                frame_transform(stamp, frames::BODY, frames::CAMERA, self.body_from_camera),
            ],
        };
        let channel = self.proto_channel::<FrameTransforms>(topics::TF)?;
        Ok(self.inner.write_proto(channel, time_ns, &tf)?)
    }

    /// A path of NMPC nodes as JSON on `channel` and as a line strip on `line_topic`, coloured
    /// by `c` per node when given (green 0 -> red 1), else white.
    fn write_path(
        &mut self,
        channel: u16,
        line_topic: &'static str,
        time_ns: u64,
        xs: &[State],
        c: &[f64],
    ) -> Result<(), GenError> {
        let p: Vec<[f64; 3]> = xs.iter().map(|x| [x[0], x[1], x[2]]).collect();
        let v: Vec<[f64; 3]> = xs.iter().map(|x| [x[3], x[4], x[5]]).collect();
        self.inner
            .write_json(channel, time_ns, &PlanMessage { p: &p, v: &v })?;
        let line = LinePrimitive {
            r#type: foxglove::messages::line_primitive::Type::LineStrip as i32,
            pose: Some(identity_pose()),
            thickness: 0.04,
            scale_invariant: false,
            points: p.iter().map(|&[x, y, z]| Point3 { x, y, z }).collect(),
            color: Some(rgba(1.0, 1.0, 1.0, 0.9)),
            colors: c.iter().map(|&c| c_colour(c)).collect(),
            indices: Vec::new(),
        };
        let entity = SceneEntity {
            timestamp: Some(timestamp(time_ns)),
            frame_id: frames::WORLD.into(),
            id: line_topic.into(),
            lines: vec![line],
            ..Default::default()
        };
        let scene = SceneUpdate {
            deletions: Vec::new(),
            entities: vec![entity],
        };
        let line_channel = self.proto_channel::<SceneUpdate>(line_topic)?;
        Ok(self.inner.write_proto(line_channel, time_ns, &scene)?)
    }

    pub(super) fn finish(self, metadata: BTreeMap<String, String>) -> Result<(), GenError> {
        self.inner.finish("depthgen.fly", metadata)?;
        Ok(())
    }
}

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

fn identity_pose() -> Pose {
    pose([0.0; 3])
}

fn pose([x, y, z]: [f64; 3]) -> Pose {
    Pose {
        position: Some(Vector3 { x, y, z }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

/// c in 0..1 from green through yellow to red.
fn c_colour(c: f64) -> Color {
    let c = c.clamp(0.0, 1.0);
    rgba((2.0 * c).min(1.0), (2.0 * (1.0 - c)).min(1.0), 0.1, 1.0)
}

/// A depth's colour: red below 1 m, orange below 2 m, yellow below 3 m, green beyond.
fn depth_colour(d: f64) -> Color {
    match d {
        d if d < 1.0 => rgba(1.0, 0.15, 0.1, 1.0),
        d if d < 2.0 => rgba(1.0, 0.55, 0.1, 1.0),
        d if d < 3.0 => rgba(1.0, 0.9, 0.1, 1.0),
        _ => rgba(0.2, 1.0, 0.3, 1.0),
    }
}

/// The world as one scene entity: the floor, every pole and box (walls translucent, the
/// ceiling left out so the 3D panel sees in), start and goal.
fn world_scene(world: &World, start: [f64; 3], goal: [f64; 3]) -> SceneUpdate {
    let [lx, ly, _] = world.size;
    let mut entity = SceneEntity {
        timestamp: Some(timestamp(0)),
        frame_id: frames::WORLD.into(),
        id: "world".into(),
        ..Default::default()
    };
    entity.cubes.push(CubePrimitive {
        pose: Some(pose([lx / 2.0, ly / 2.0, -0.01])),
        size: Some(Vector3 {
            x: lx,
            y: ly,
            z: 0.02,
        }),
        color: Some(rgba(0.35, 0.35, 0.35, 1.0)),
    });
    for obstacle in &world.obstacles {
        if obstacle.name.starts_with("ceiling") {
            continue;
        }
        let [r, g, b] = world
            .materials
            .get(obstacle.material)
            .map_or([0.6, 0.5, 0.4], |m| m.rgb1);
        let alpha = if obstacle.name.starts_with("wall") {
            0.25
        } else {
            1.0
        };
        match obstacle.shape {
            Shape::Box { center, half } => entity.cubes.push(CubePrimitive {
                pose: Some(pose(center)),
                size: Some(Vector3 {
                    x: 2.0 * half[0],
                    y: 2.0 * half[1],
                    z: 2.0 * half[2],
                }),
                color: Some(rgba(r, g, b, alpha)),
            }),
            Shape::Cylinder {
                center,
                radius,
                z_min,
                z_max,
            } => entity.cylinders.push(CylinderPrimitive {
                pose: Some(pose([center[0], center[1], (z_min + z_max) / 2.0])),
                size: Some(Vector3 {
                    x: 2.0 * radius,
                    y: 2.0 * radius,
                    z: z_max - z_min,
                }),
                bottom_scale: 1.0,
                top_scale: 1.0,
                color: Some(rgba(r, g, b, alpha)),
            }),
        }
    }
    for (p, colour) in [
        (start, rgba(0.2, 0.5, 1.0, 0.8)),
        (goal, rgba(0.2, 1.0, 0.3, 0.8)),
    ] {
        entity.spheres.push(SpherePrimitive {
            pose: Some(pose(p)),
            size: Some(Vector3 {
                x: 0.3,
                y: 0.3,
                z: 0.3,
            }),
            color: Some(colour),
        });
    }
    SceneUpdate {
        deletions: Vec::new(),
        entities: vec![entity],
    }
}

/// Which grid an annotation draws: the oracle's cells with their depth at the top left, the
/// model's cells inset by 2 px with theirs at the bottom left.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum GridStyle {
    Oracle,
    Model,
}

/// The 4 x 7 grid over the image: each cell outlined in its depth's colour, with its depth.
fn grid_annotations(
    time_ns: u64,
    cam: &PinholeCamera,
    grid: &[f32],
    style: GridStyle,
) -> ImageAnnotations {
    let stamp = Some(timestamp(time_ns));
    let (w, h) = (cam.width as usize, cam.height as usize);
    let inset = if style == GridStyle::Model { 2.0 } else { 0.0 };
    let font = (h as f64 / 14.0).clamp(7.0, 28.0);
    let mut out = ImageAnnotations {
        timestamp: stamp,
        ..Default::default()
    };
    for (i, &d) in grid.iter().enumerate().take(GRID_ROWS * GRID_COLS) {
        let (r, c) = (i / GRID_COLS, i % GRID_COLS);
        let u0 = (c * w / GRID_COLS) as f64 + inset;
        let u1 = ((c + 1) * w / GRID_COLS) as f64 - inset;
        let v0 = (r * h / GRID_ROWS) as f64 + inset;
        let v1 = ((r + 1) * h / GRID_ROWS) as f64 - inset;
        let colour = depth_colour(f64::from(d));
        out.points.push(PointsAnnotation {
            timestamp: stamp,
            r#type: PointsType::LineLoop as i32,
            points: vec![
                Point2 { x: u0, y: v0 },
                Point2 { x: u1, y: v0 },
                Point2 { x: u1, y: v1 },
                Point2 { x: u0, y: v1 },
            ],
            outline_color: Some(colour),
            thickness: 1.0,
            ..Default::default()
        });
        let (label, y) = match style {
            GridStyle::Oracle => (format!("o {d:.1}"), v0 + font + 1.0),
            GridStyle::Model => (format!("m {d:.1}"), v1 - 2.0),
        };
        out.texts.push(TextAnnotation {
            timestamp: stamp,
            position: Some(Point2 { x: u0 + 2.0, y }),
            text: label,
            font_size: font,
            text_color: Some(colour),
            background_color: Some(rgba(0.0, 0.0, 0.0, 0.5)),
            ..Default::default()
        });
    }
    out
}
