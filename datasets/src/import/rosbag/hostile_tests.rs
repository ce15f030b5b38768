//! Hostile bags: each a named error (file, topic, message stamp), no panic, nothing allocated
//! from a declared size. The bags are written here message by message with the `mcap` crate, so
//! any field can lie.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::{FrameSource, RosbagOptions, RosbagSource};
use crate::rosbag::msgs as m;

const W: u32 = 8;
const H: u32 = 6;
const COLOR: &str = "/camera/camera/color/image_raw";
const DEPTH: &str = "/camera/camera/aligned_depth_to_color/image_raw";
const INFO: &str = "/camera/camera/color/camera_info";

fn header(ms: u64, frame: &str) -> m::Header {
    m::Header {
        stamp: m::Time::from_ns(ms * 1_000_000),
        frame_id: frame.into(),
    }
}

fn image(encoding: &str, width: u32, height: u32, step: u32, data: Vec<u8>) -> Vec<u8> {
    m::to_cdr(&m::Image {
        header: header(50, "camera_optical"),
        height,
        width,
        encoding: encoding.into(),
        is_bigendian: 0,
        step,
        data,
    })
    .unwrap()
}

fn camera_info(width: u32, height: u32) -> Vec<u8> {
    m::to_cdr(&m::CameraInfo {
        header: header(50, "camera_optical"),
        height,
        width,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: [4.0, 0.0, 4.0, 0.0, 4.0, 3.0, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [0.0; 12],
        binning_x: 0,
        binning_y: 0,
        roi: m::RegionOfInterest::default(),
    })
    .unwrap()
}

fn odometry(ms: u64) -> Vec<u8> {
    let v = |x, y, z| m::Vector3 { x, y, z };
    m::to_cdr(&m::Odometry {
        header: header(ms, "odom"),
        child_frame_id: "base_link".into(),
        pose: m::PoseWithCovariance {
            pose: m::Pose {
                position: v(ms as f64 * 1e-3, 0.0, 1.0),
                orientation: m::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: 0.0,
                    w: 1.0,
                },
            },
            covariance: m::Covariance([0.0; 36]),
        },
        twist: m::TwistWithCovariance {
            twist: m::Twist {
                linear: v(1.0, 0.0, 0.0),
                angular: v(0.0, 0.0, 0.0),
            },
            covariance: m::Covariance([0.0; 36]),
        },
    })
    .unwrap()
}

fn tf_static() -> Vec<u8> {
    // camera_optical in base_link: z forward, x right, y down.
    m::to_cdr(&m::TfMessage {
        transforms: vec![m::TransformStamped {
            header: header(0, "base_link"),
            child_frame_id: "camera_optical".into(),
            transform: m::Transform {
                translation: m::Vector3::default(),
                rotation: m::Quaternion {
                    x: -0.5,
                    y: 0.5,
                    z: -0.5,
                    w: 0.5,
                },
            },
        }],
    })
    .unwrap()
}

/// A bag's messages by topic: (type, payload) per topic, in this order.
struct Bag {
    topics: BTreeMap<&'static str, (&'static str, Vec<Vec<u8>>)>,
}

impl Bag {
    /// One 8 x 6 frame at 50 ms between odometry at 0 and 100 ms: a bag that imports.
    fn good() -> Self {
        let rgb = vec![100u8; (W * H * 3) as usize];
        let depth: Vec<u8> = (0..W * H).flat_map(|_| 1500u16.to_le_bytes()).collect();
        let topics = BTreeMap::from([
            (COLOR, (m::IMAGE, vec![image("rgb8", W, H, W * 3, rgb)])),
            (DEPTH, (m::IMAGE, vec![image("16UC1", W, H, W * 2, depth)])),
            (INFO, (m::CAMERA_INFO, vec![camera_info(W, H)])),
            ("/odom", (m::ODOMETRY, vec![odometry(0), odometry(100)])),
            ("/tf_static", (m::TF_MESSAGE, vec![tf_static()])),
        ]);
        Self { topics }
    }

    fn with(mut self, topic: &'static str, ty: &'static str, payload: Vec<u8>) -> Self {
        self.topics.insert(topic, (ty, vec![payload]));
        self
    }

    /// The bag as one MCAP file (zstd chunks of at most `chunk` bytes).
    fn write(&self, path: &Path, chunk: u64) -> PathBuf {
        let file = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(chunk))
            .create(file)
            .unwrap();
        let mut sequence = 0;
        for (topic, (ty, payloads)) in &self.topics {
            let schema = w.add_schema(ty, "ros2msg", b"").unwrap();
            let channel = w
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .unwrap();
            for (k, data) in payloads.iter().enumerate() {
                let t = 50_000_000 * k as u64 + 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time: t,
                    publish_time: t,
                };
                sequence += 1;
                w.write_to_known_channel(&header, data).unwrap();
            }
        }
        w.finish().unwrap();
        path.to_path_buf()
    }
}

/// The error of opening `bag` and reading its one frame.
fn import_error(bag: &Path) -> String {
    match RosbagSource::open(bag, &RosbagOptions::default()) {
        Err(e) => e.to_string(),
        Ok(source) => match source.read(0) {
            Err(e) => e.to_string(),
            Ok(_) => panic!("{} imported", bag.display()),
        },
    }
}

fn expect_error(bag: &Bag, name: &str, wanted: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let path = bag.write(&dir.path().join(name), 1 << 20);
    let err = import_error(&path);
    for w in wanted.iter().chain([&name]) {
        assert!(err.contains(w), "{name}: {err:?} does not name {w:?}");
    }
}

#[test]
fn the_well_formed_bag_imports() {
    let dir = tempfile::tempdir().unwrap();
    let path = Bag::good().write(&dir.path().join("good.mcap"), 1 << 20);
    let source = RosbagSource::open(&path, &RosbagOptions::default()).unwrap();
    let (frame, _) = source.read(0).unwrap();
    assert_eq!((frame.width, frame.height), (W as usize, H as usize));
    assert!(frame.depth.iter().all(|z| (z - 1.5).abs() < 1e-6));
}

#[test]
fn a_payload_shorter_than_its_declared_sizes_is_named() {
    let mut short = image("rgb8", W, H, W * 3, vec![7; (W * H * 3) as usize]);
    short.truncate(short.len() / 2);
    let bag = Bag::good().with(COLOR, m::IMAGE, short);
    expect_error(&bag, "short.mcap", &[COLOR, "stamped 50000000 ns"]);
}

#[test]
fn an_image_whose_rows_exceed_its_data_is_named() {
    let bag = Bag::good().with(COLOR, m::IMAGE, image("rgb8", W, H, W * 3, vec![1; 10]));
    expect_error(&bag, "rows.mcap", &[COLOR, "step 24 / 10 bytes"]);
}

#[test]
fn sides_of_two_to_the_31_are_refused_before_any_allocation() {
    let huge = 1u32 << 31;
    let bag = Bag::good().with(COLOR, m::IMAGE, image("rgb8", huge, huge, u32::MAX, vec![]));
    expect_error(&bag, "image-sides.mcap", &[COLOR, "2147483648x2147483648"]);
    let bag = Bag::good().with(INFO, m::CAMERA_INFO, camera_info(huge, huge));
    expect_error(
        &bag,
        "info-sides.mcap",
        &["CameraInfo", "2147483648x2147483648"],
    );
    // A PNG whose header declares 2^31 x 2^31 pixels, on a compressedDepth topic.
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = b"IHDR".to_vec();
    ihdr.extend(huge.to_be_bytes());
    ihdr.extend(huge.to_be_bytes());
    ihdr.extend([16, 0, 0, 0, 0]);
    png.extend(13u32.to_be_bytes());
    png.extend(&ihdr);
    png.extend(crc32(&ihdr).to_be_bytes());
    let data = [vec![0; 12], png].concat();
    let compressed = m::to_cdr(&(
        header(50, "camera_optical"),
        "16UC1; compressedDepth png",
        serde_bytes::ByteBuf::from(data),
    ))
    .unwrap();
    let bag = Bag::good().with(DEPTH, "sensor_msgs/msg/CompressedImage", compressed);
    expect_error(&bag, "png-sides.mcap", &[DEPTH, "expected 8x6"]);
}

#[test]
fn an_unknown_encoding_is_named() {
    let bag = Bag::good().with(COLOR, m::IMAGE, image("yuv422", W, H, W * 2, vec![0; 96]));
    expect_error(&bag, "yuv.mcap", &[COLOR, "\"yuv422\"", "expected rgb8"]);
}

#[test]
fn a_chunk_declaring_more_than_the_bound_is_refused_before_it_is_inflated() {
    // 600 MiB of zeros: a ~20 KiB zstd chunk (a compression bomb), honest about its size.
    let bomb = image("rgb8", W, H, W * 3, vec![0; 600 << 20]);
    let bag = Bag::good().with(COLOR, m::IMAGE, bomb);
    let dir = tempfile::tempdir().unwrap();
    let path = bag.write(&dir.path().join("bomb.mcap"), 1 << 31);
    assert!(std::fs::metadata(&path).unwrap().len() < 1 << 20);
    let err = import_error(&path);
    assert!(
        err.contains("bomb.mcap") && err.contains("bytes inflated"),
        "{err}"
    );
}

#[test]
fn a_file_compressed_bag_that_inflates_past_its_bound_is_refused_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bomb = dir.path().join("bomb.mcap.zstd");
    let zeros = vec![0u8; 16 << 20];
    std::fs::write(&bomb, zstd::bulk::compress(&zeros, 19).unwrap()).unwrap();
    assert!(std::fs::metadata(&bomb).unwrap().len() < 4096);
    let out = dir.path().join("scratch/bomb.mcap");
    std::fs::create_dir(dir.path().join("scratch")).unwrap();
    let err = super::inflate_within(&bomb, &out, 1 << 20)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("bomb.mcap.zstd") && err.contains("zstd bomb"),
        "{err}"
    );
    assert_eq!(
        std::fs::read_dir(dir.path().join("scratch"))
            .unwrap()
            .count(),
        0
    );
    // Within the bound it inflates byte for byte; without a scratch folder it is refused.
    let back = super::inflate_within(&bomb, &out, 32 << 20).unwrap();
    assert_eq!(std::fs::read(back).unwrap(), zeros);
    let err = super::inflated(&bomb, None).unwrap_err().to_string();
    assert!(err.contains("scratch folder"), "{err}");
}

#[test]
fn truncated_files_and_foreign_files_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = Bag::good().write(&dir.path().join("cut.mcap"), 1 << 20);
    let bytes = std::fs::read(&path).unwrap();
    for keep in [bytes.len() / 2, bytes.len() - 9, 8, 0] {
        std::fs::write(&path, &bytes[..keep]).unwrap();
        let err = import_error(&path);
        assert!(err.contains("cut.mcap"), "{keep} bytes: {err}");
    }
    let not_sqlite = dir.path().join("text.db3");
    std::fs::write(&not_sqlite, b"not a database, just text").unwrap();
    let err = import_error(&not_sqlite);
    assert!(err.contains("text.db3") && err.contains("sqlite3"), "{err}");
}

#[test]
fn a_metadata_yaml_naming_files_outside_the_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    Bag::good().write(&dir.path().join("outside.mcap"), 1 << 20);
    let bag = dir.path().join("bag");
    std::fs::create_dir(&bag).unwrap();
    for name in ["../outside.mcap", "/etc/passwd", "sub/x.mcap"] {
        let yaml = format!("rosbag2_bagfile_information:\n  relative_file_paths:\n  - {name}\n");
        std::fs::write(bag.join("metadata.yaml"), yaml).unwrap();
        let err = import_error(&bag);
        assert!(
            err.contains("metadata.yaml") && err.contains(name),
            "{name}: {err}"
        );
    }
}

/// CRC-32 (ISO-HDLC, PNG's): bitwise, for the hand-made chunk above.
fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 != 0 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}
