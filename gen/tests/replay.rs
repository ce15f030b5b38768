//! A flight's MCAP replays in Foxglove: every declared channel carries messages, the world is a
//! scene of the flight's poles and boxes, `/tf` chains world -> drone -> camera, the camera
//! frames (JPEG) arrive at the perception rate with the oracle's and the model's grid on them.

use std::collections::BTreeMap;

use depthgen_gen::fly::{
    ControllerChoice, FlightOutputs, FlyConfig, Perception, PerceptionMode, flight_topics,
    flight_world, fly_one,
};
use foxglove::messages::{CompressedImage, FrameTransforms, ImageAnnotations, SceneUpdate};
use prost::Message as _;

/// A model that sees a wall at 1.5 m in every cell.
struct NearWall;

impl Perception for NearWall {
    fn grid(&mut self, _: &[u8], _: u32, _: u32) -> Result<[f32; 28], String> {
        Ok([1.5; 28])
    }
}

fn tiny_fly() -> FlyConfig {
    serde_json::from_str(
        r#"{"forest": {"length_m": 12.0, "width_m": 6.0, "clear_start_m": 3.0},
        "camera": {"width": 64, "height": 36, "fovy_deg": 60.0, "rate_hz": 15.0, "position_m": [0.12, 0.0, 0.0]},
        "latency_s": 0.0667, "extra_time_s": 4.0}"#,
    )
    .unwrap()
}

/// Messages per topic, and every topic the summary declares.
fn read_topics(bytes: &[u8]) -> (BTreeMap<String, Vec<Vec<u8>>>, Vec<String>) {
    let mut by_topic: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
    for m in mcap::MessageStream::new(bytes).unwrap() {
        let m = m.unwrap();
        by_topic
            .entry(m.channel.topic.clone())
            .or_default()
            .push(m.data.into_owned());
    }
    let summary = mcap::Summary::read(bytes).unwrap().unwrap();
    let declared = summary.channels.values().map(|c| c.topic.clone()).collect();
    (by_topic, declared)
}

#[test]
fn a_flight_mcap_replays_the_world_the_camera_and_both_grids() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = tiny_fly();
    let path = dir.path().join("flight.mcap");
    let mode = PerceptionMode::Run("near-wall".into());
    let mut model = NearWall;
    let outputs = FlightOutputs {
        mcap: Some(&path),
        png: None,
        record: None,
    };
    let (result, _) = fly_one(
        &cfg,
        0,
        0,
        &mode,
        Some(&mut model),
        outputs,
        &BTreeMap::new(),
        &ControllerChoice::InProcess,
    )
    .unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let (topics, declared) = read_topics(&bytes);
    for topic in &declared {
        assert!(topics.contains_key(topic), "{topic} is declared but empty");
    }
    for topic in [
        "/tf",
        "/drone/state",
        "/camera/image",
        "/camera/calibration",
        flight_topics::WORLD,
        flight_topics::PLAN,
        flight_topics::PLAN_LINE,
        flight_topics::REFERENCE_LINE,
        flight_topics::COLLISION,
        flight_topics::GRID_ORACLE,
        flight_topics::GRID_MODEL,
    ] {
        assert!(
            topics.contains_key(topic),
            "no {topic}: {:?}",
            topics.keys()
        );
    }

    // The world: one scene entity with the world's poles as cylinders and boxes as cubes.
    let world = flight_world(&cfg, 0, 0);
    let scene = SceneUpdate::decode(topics[flight_topics::WORLD][0].as_slice()).unwrap();
    let entity = &scene.entities[0];
    let poles = world
        .obstacles
        .iter()
        .filter(|o| matches!(o.shape, depthgen_gen::world::Shape::Cylinder { .. }))
        .count();
    assert!(poles > 0);
    assert_eq!(entity.cylinders.len(), poles);
    assert_eq!(entity.frame_id, "world");

    // Control at 100 Hz: a transform pair per step, world -> base_link -> camera_optical.
    let steps = (result.time_s * 100.0).round() as usize;
    let tf = &topics["/tf"];
    assert!(
        tf.len().abs_diff(steps) <= 1,
        "{} transforms for {steps} steps",
        tf.len()
    );
    let first = FrameTransforms::decode(tf[0].as_slice()).unwrap();
    let chain: Vec<(&str, &str)> = first
        .transforms
        .iter()
        .map(|t| (t.parent_frame_id.as_str(), t.child_frame_id.as_str()))
        .collect();
    assert_eq!(
        chain,
        [("world", "base_link"), ("base_link", "camera_optical")]
    );

    // Camera frames at 15 Hz as JPEG, each with both grids (28 cells, the model's at 1.5 m).
    let frames = &topics["/camera/image"];
    let expected = (result.time_s * 15.0).ceil() as usize;
    assert!(
        frames.len().abs_diff(expected) <= 1,
        "{} frames, expected {expected}",
        frames.len()
    );
    let image = CompressedImage::decode(frames[0].as_slice()).unwrap();
    assert_eq!(image.format, "jpeg");
    let decoded = image::load_from_memory(&image.data).unwrap();
    assert_eq!((decoded.width(), decoded.height()), (64, 36));
    for topic in [flight_topics::GRID_ORACLE, flight_topics::GRID_MODEL] {
        assert_eq!(topics[topic].len(), frames.len(), "{topic}");
        let a = ImageAnnotations::decode(topics[topic][0].as_slice()).unwrap();
        assert_eq!(a.points.len(), 28);
        assert_eq!(a.texts.len(), 28);
    }
    let model = ImageAnnotations::decode(topics[flight_topics::GRID_MODEL][0].as_slice()).unwrap();
    assert!(
        model.texts.iter().all(|t| t.text == "m 1.5"),
        "{:?}",
        model.texts[0].text
    );
    // The plan line carries one colour (c) per node.
    let plan = SceneUpdate::decode(topics[flight_topics::PLAN_LINE][0].as_slice()).unwrap();
    let line = &plan.entities[0].lines[0];
    assert_eq!(line.points.len(), 21);
    assert_eq!(line.colors.len(), line.points.len());
}

#[test]
fn a_flight_without_a_camera_declares_no_camera_topic() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flight.mcap");
    let outputs = FlightOutputs {
        mcap: Some(&path),
        png: None,
        record: None,
    };
    fly_one(
        &tiny_fly(),
        0,
        1,
        &PerceptionMode::None,
        None,
        outputs,
        &BTreeMap::new(),
        &ControllerChoice::InProcess,
    )
    .unwrap();
    let (topics, declared) = read_topics(&std::fs::read(&path).unwrap());
    assert!(
        !declared
            .iter()
            .any(|t| t.starts_with("/camera") || t.starts_with("/perception"))
    );
    for topic in &declared {
        assert!(topics.contains_key(topic), "{topic} is declared but empty");
    }
}

/// `/drone/state` carries the reference heading the controller flew to: 0 for the thesis'
/// world-x reference, and with `reference_yaw = velocity` the velocity's heading off the line
/// (clamped to 60 deg) whenever the drone moves faster than the fade-in's 0.8 m/s.
#[test]
fn the_replayed_reference_heading_is_the_controllers() {
    use depthgen_deploy::runtime::ReferenceYaw;
    let headings = |yaw: ReferenceYaw| -> Vec<(f64, [f64; 3])> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("flight.mcap");
        let mut cfg = tiny_fly();
        cfg.reference_yaw = yaw;
        let outputs = FlightOutputs {
            mcap: Some(&path),
            png: None,
            record: None,
        };
        let mode = PerceptionMode::Oracle;
        fly_one(
            &cfg,
            0,
            2,
            &mode,
            None,
            outputs,
            &BTreeMap::new(),
            &ControllerChoice::InProcess,
        )
        .unwrap();
        let (topics, _) = read_topics(&std::fs::read(&path).unwrap());
        topics["/drone/state"]
            .iter()
            .map(|m| {
                let s: serde_json::Value = serde_json::from_slice(m).unwrap();
                let v: Vec<f64> = serde_json::from_value(s["v"].clone()).unwrap();
                (s["yaw_ref"].as_f64().unwrap(), [v[0], v[1], v[2]])
            })
            .collect()
    };
    assert!(
        headings(ReferenceYaw::WorldX)
            .iter()
            .all(|(yaw, _)| *yaw == 0.0)
    );
    let limit = 60f64.to_radians();
    let mut turned = 0;
    for (yaw, v) in headings(ReferenceYaw::Velocity) {
        assert!(yaw.abs() <= limit + 1e-9, "{yaw}");
        if v[0].hypot(v[1]) > 0.8 {
            let expected = v[1].atan2(v[0]).clamp(-limit, limit);
            assert!((yaw - expected).abs() < 1e-9, "{yaw} for {v:?}");
            turned += usize::from(yaw.abs() > 0.01);
        }
    }
    assert!(turned > 0, "the flight never turned off the line");
}
