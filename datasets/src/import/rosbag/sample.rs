//! A synthetic recording as a RealSense D435 on a flying drone makes one (realsense-ros 4.x
//! topics, colour rgb8 and aligned depth 16UC1 in mm at 30 Hz, odometry at 100 Hz, the mount on
//! /tf_static), in rosbag2's default MCAP layout (uncompressed chunks): the import benchmark's
//! input and a sample for users to try `import rosbag` on.

use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::DatasetError;
use crate::rosbag::msgs as m;

/// The recording's shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SampleRecording {
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub fps: f64,
    /// Forward speed of the drone, m/s.
    pub speed_mps: f64,
}

impl Default for SampleRecording {
    fn default() -> Self {
        Self {
            frames: 300,
            width: 640,
            height: 480,
            fps: 30.0,
            speed_mps: 2.0,
        }
    }
}

const COLOR: &str = "/camera/camera/color/image_raw";
const DEPTH: &str = "/camera/camera/aligned_depth_to_color/image_raw";
const INFO: &str = "/camera/camera/color/camera_info";
const ODOM: &str = "/odom";
const TF_STATIC: &str = "/tf_static";

fn header(ns: u64, frame: &str) -> m::Header {
    m::Header {
        stamp: m::Time::from_ns(ns),
        frame_id: frame.into(),
    }
}

fn v3(x: f64, y: f64, z: f64) -> m::Vector3 {
    m::Vector3 { x, y, z }
}

/// The sample's MCAP writer: its channels and the running sequence number.
struct SampleWriter<'p> {
    w: mcap::Writer<BufWriter<std::fs::File>>,
    channels: BTreeMap<&'static str, u16>,
    sequence: u32,
    path: &'p Path,
}

impl<'p> SampleWriter<'p> {
    fn err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
        DatasetError::invalid(path, e.to_string())
    }

    /// The writer (ros2 profile, uncompressed chunks as rosbag2 writes by default) with the
    /// sample's five channels and their ros2msg schemas.
    fn create(file: BufWriter<std::fs::File>, path: &'p Path) -> Result<Self, DatasetError> {
        let mut w = mcap::WriteOptions::new()
            .profile("ros2")
            .compression(None)
            .create(file)
            .map_err(|e| Self::err(path, e))?;
        let schemas: BTreeMap<&str, String> = m::schemas().into_iter().collect();
        let mut channels = BTreeMap::new();
        for (topic, ty) in [
            (TF_STATIC, m::TF_MESSAGE),
            (INFO, m::CAMERA_INFO),
            (COLOR, m::IMAGE),
            (DEPTH, m::IMAGE),
            (ODOM, m::ODOMETRY),
        ] {
            let schema = w
                .add_schema(ty, "ros2msg", schemas[ty].as_bytes())
                .map_err(|e| Self::err(path, e))?;
            let id = w
                .add_channel(schema, topic, "cdr", &BTreeMap::new())
                .map_err(|e| Self::err(path, e))?;
            channels.insert(topic, id);
        }
        Ok(Self {
            w,
            channels,
            sequence: 0,
            path,
        })
    }

    /// `msg` as CDR on `topic`, logged and published at `ns`.
    fn put(
        &mut self,
        topic: &str,
        ns: u64,
        msg: &impl serde::Serialize,
    ) -> Result<(), DatasetError> {
        let data = m::to_cdr(msg).map_err(|e| Self::err(self.path, e))?;
        let header = mcap::records::MessageHeader {
            channel_id: self.channels[topic],
            sequence: self.sequence,
            log_time: ns,
            publish_time: ns,
        };
        self.sequence += 1;
        self.w
            .write_to_known_channel(&header, &data)
            .map_err(|e| Self::err(self.path, e))
    }

    fn finish(mut self) -> Result<(), DatasetError> {
        self.w.finish().map_err(|e| Self::err(self.path, e))?;
        Ok(())
    }
}

impl SampleRecording {
    /// Recording length, s.
    pub fn duration_s(&self) -> f64 {
        self.frames as f64 / self.fps
    }

    /// Writes the bag folder `dir` (`metadata.yaml` is not needed: one `.mcap`); its file.
    pub fn write(&self, dir: &Path) -> Result<PathBuf, DatasetError> {
        std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
        let path = dir.join("recording_0.mcap");
        let tmp = crate::fsio::temp_path(&path);
        let file = crate::fsio::create_temp(&tmp).map_err(|e| DatasetError::io(&tmp, e))?;
        let mut out = SampleWriter::create(BufWriter::with_capacity(1 << 20, file), &path)?;
        self.write_messages(&mut out)?;
        out.finish()?;
        std::fs::rename(&tmp, &path).map_err(|e| DatasetError::io(&path, e))?;
        Ok(path)
    }

    /// The mount, then odometry at 100 Hz interleaved in time with the camera at `fps`.
    fn write_messages(&self, out: &mut SampleWriter<'_>) -> Result<(), DatasetError> {
        let t0 = 1_700_000_000_000_000_000u64;
        out.put(TF_STATIC, t0, &self.mount(t0))?;
        let frame_ns = (1e9 / self.fps) as u64;
        let odom_ns = 10_000_000u64;
        let end = t0 + self.frames as u64 * frame_ns;
        let (mut next_frame, mut next_odom) = (t0, t0);
        while next_frame < end || next_odom <= end {
            if next_odom <= next_frame || next_frame >= end {
                out.put(ODOM, next_odom, &self.odometry(next_odom - t0, next_odom))?;
                next_odom += odom_ns;
            } else {
                let k = ((next_frame - t0) / frame_ns) as usize;
                out.put(INFO, next_frame, &self.camera_info(next_frame))?;
                out.put(COLOR, next_frame, &self.color(k, next_frame))?;
                out.put(DEPTH, next_frame, &self.depth(k, next_frame))?;
                next_frame += frame_ns;
            }
        }
        Ok(())
    }

    /// A D435's mount: camera_optical at 10 cm ahead of base_link, z forward, x right, y down.
    fn mount(&self, ns: u64) -> m::TfMessage {
        m::TfMessage {
            transforms: vec![m::TransformStamped {
                header: header(ns, "base_link"),
                child_frame_id: "camera_color_optical_frame".into(),
                transform: m::Transform {
                    translation: v3(0.1, 0.0, 0.0),
                    rotation: m::Quaternion {
                        x: -0.5,
                        y: 0.5,
                        z: -0.5,
                        w: 0.5,
                    },
                },
            }],
        }
    }

    fn camera_info(&self, ns: u64) -> m::CameraInfo {
        let (w, h) = (f64::from(self.width), f64::from(self.height));
        let f = 0.95 * w;
        m::CameraInfo {
            header: header(ns, "camera_color_optical_frame"),
            height: self.height,
            width: self.width,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            k: [f, 0.0, w / 2.0, 0.0, f, h / 2.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                f,
                0.0,
                w / 2.0,
                0.0,
                0.0,
                f,
                h / 2.0,
                0.0,
                0.0,
                0.0,
                1.0,
                0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: m::RegionOfInterest::default(),
        }
    }

    /// Straight and level at `speed_mps` along x, 1.5 m up.
    fn odometry(&self, since_ns: u64, ns: u64) -> m::Odometry {
        let x = self.speed_mps * since_ns as f64 * 1e-9;
        let zero = m::Covariance([0.0; 36]);
        m::Odometry {
            header: header(ns, "odom"),
            child_frame_id: "base_link".into(),
            pose: m::PoseWithCovariance {
                pose: m::Pose {
                    position: v3(x, 0.0, 1.5),
                    orientation: m::Quaternion {
                        x: 0.0,
                        y: 0.0,
                        z: 0.0,
                        w: 1.0,
                    },
                },
                covariance: zero,
            },
            twist: m::TwistWithCovariance {
                twist: m::Twist {
                    linear: v3(self.speed_mps, 0.0, 0.0),
                    angular: v3(0.0, 0.0, 0.0),
                },
                covariance: zero,
            },
        }
    }

    /// A textured scene that moves with the frame number.
    fn color(&self, k: usize, ns: u64) -> m::Image {
        let (w, h) = (self.width as usize, self.height as usize);
        let mut data = Vec::with_capacity(w * h * 3);
        for y in 0..h {
            for x in 0..w {
                let v = (x * 7 + y * 13 + k * 5) as u32;
                data.extend_from_slice(&[
                    (v % 251) as u8,
                    (v * 3 % 241) as u8,
                    ((x ^ y) % 256) as u8,
                ]);
            }
        }
        m::Image {
            header: header(ns, "camera_color_optical_frame"),
            height: self.height,
            width: self.width,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: self.width * 3,
            data,
        }
    }

    /// A wall approaching at the flight speed with a pillar in front, holes where a D435 loses
    /// returns (every 23rd pixel, and 0 past 10 m).
    fn depth(&self, k: usize, ns: u64) -> m::Image {
        let (w, h) = (self.width as usize, self.height as usize);
        let wall_mm = 12_000.0 - self.speed_mps * 1000.0 * k as f64 / self.fps;
        let mut data = Vec::with_capacity(w * h * 2);
        for y in 0..h {
            for x in 0..w {
                let pillar = (x as f64 - w as f64 * 0.6).abs() < w as f64 * 0.05;
                let z = if pillar {
                    wall_mm * 0.5
                } else {
                    wall_mm + y as f64
                };
                let hole = (x + y * w) % 23 == 0 || z > 10_000.0;
                let mm = if hole {
                    0
                } else {
                    z.round().clamp(1.0, 65_535.0) as u16
                };
                data.extend_from_slice(&mm.to_le_bytes());
            }
        }
        m::Image {
            header: header(ns, "camera_color_optical_frame"),
            height: self.height,
            width: self.width,
            encoding: "16UC1".into(),
            is_bigendian: 0,
            step: self.width * 2,
            data,
        }
    }
}
