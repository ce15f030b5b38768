use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};

use depthgen_deploy::PinholeCamera;
use foxglove::messages::{CameraCalibration, CompressedImage, RawImage};
use mcap::Summary;
use prost::Message as _;
use serde::de::DeserializeOwned;

use crate::depth_codec;
use crate::image::decode_png_rgb;
use crate::messages::topics;
use crate::{DatasetError, DroneState, Imu, Labels, Motors};

/// One decoded camera frame.
#[derive(Debug, Clone)]
pub struct Frame {
    pub index: usize,
    pub time_ns: u64,
    pub width: u32,
    pub height: u32,
    /// Row-major RGB, 3 bytes a pixel.
    pub rgb: Vec<u8>,
    /// Metric depth along the optical axis, +inf where nothing was hit.
    pub depth: Vec<f32>,
    pub state: DroneState,
    pub labels: Labels,
}

/// Where a message lives: chunk number and log time (unique per topic).
#[derive(Debug, Clone, Copy)]
struct Location {
    chunk: usize,
    log_time: u64,
}

#[derive(Debug, Clone, Copy)]
struct FrameLocation {
    time_ns: u64,
    image: Location,
    /// The exact depth: `/camera/depth_exact` (format 2) or a 32FC1 `/camera/depth` (format 1).
    depth: (u16, Location),
    state: Location,
    labels: Location,
}

/// Decompressed messages of one chunk: (channel id, log time) -> payload.
type ChunkMessages = HashMap<(u16, u64), Vec<u8>>;

/// Random-access reader of one sequence. Opening validates the summary and builds the frame
/// index from the MCAP message indexes; reading a frame decompresses only its chunk.
pub struct SequenceReader {
    path: PathBuf,
    mmap: memmap2::Mmap,
    summary: Summary,
    channel_ids: BTreeMap<String, u16>,
    frames: Vec<FrameLocation>,
    cached_chunk: Option<(usize, ChunkMessages)>,
}

impl std::fmt::Debug for SequenceReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SequenceReader")
            .field("path", &self.path)
            .field("frames", &self.frames.len())
            .finish_non_exhaustive()
    }
}

impl SequenceReader {
    /// Opens `path`; a truncated or corrupt file is an error naming it.
    pub fn open(path: &Path) -> Result<Self, DatasetError> {
        let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
        // SAFETY: dataset files are immutable once renamed into place; nothing truncates them
        // while a reader holds the map.
        #[allow(unsafe_code)]
        let mmap = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| DatasetError::io(path, e))?;
        let summary = Summary::read(&mmap)
            .map_err(|e| DatasetError::corrupt(path, e))?
            .ok_or_else(|| DatasetError::corrupt(path, "no summary section"))?;
        let channel_ids: BTreeMap<String, u16> = summary
            .channels
            .values()
            .map(|c| (c.topic.clone(), c.id))
            .collect();
        let mut reader = Self {
            path: path.to_path_buf(),
            mmap,
            summary,
            channel_ids,
            frames: Vec::new(),
            cached_chunk: None,
        };
        reader.frames = reader.index_frames()?;
        Ok(reader)
    }

    fn index_frames(&self) -> Result<Vec<FrameLocation>, DatasetError> {
        let mut by_topic: BTreeMap<u16, BTreeMap<u64, Location>> = BTreeMap::new();
        for (chunk, chunk_index) in self.summary.chunk_indexes.iter().enumerate() {
            let indexes = self
                .summary
                .read_message_indexes(&self.mmap, chunk_index)
                .map_err(|e| DatasetError::corrupt(&self.path, e))?;
            for (channel, entries) in indexes {
                let slot = by_topic.entry(channel.id).or_default();
                for entry in entries {
                    slot.insert(
                        entry.log_time,
                        Location {
                            chunk,
                            log_time: entry.log_time,
                        },
                    );
                }
            }
        }
        static EMPTY_INDEX: BTreeMap<u64, Location> = BTreeMap::new();
        let lookup = |topic: &str| -> Result<&BTreeMap<u64, Location>, DatasetError> {
            let id = self.channel_id(topic)?;
            Ok(by_topic.get(&id).unwrap_or(&EMPTY_INDEX))
        };
        let (images, depths, states, labels) = (
            lookup(topics::IMAGE)?,
            lookup(topics::DEPTH)?,
            lookup(topics::STATE)?,
            lookup(topics::LABELS)?,
        );
        let depth_id = self.channel_id(topics::DEPTH)?;
        let exact = self
            .channel_ids
            .get(topics::DEPTH_EXACT)
            .map(|&id| (id, by_topic.get(&id).unwrap_or(&EMPTY_INDEX)));
        images
            .values()
            .map(|&image| {
                let t = image.log_time;
                let missing = |topic: &str| {
                    DatasetError::corrupt(&self.path, format!("no {topic} at t={t} ns"))
                };
                Ok(FrameLocation {
                    time_ns: t,
                    image,
                    depth: match exact.and_then(|(id, e)| Some((id, *e.get(&t)?))) {
                        Some(found) => found,
                        None => (
                            depth_id,
                            *depths.get(&t).ok_or_else(|| missing(topics::DEPTH))?,
                        ),
                    },
                    state: *states.get(&t).ok_or_else(|| missing(topics::STATE))?,
                    labels: *labels.get(&t).ok_or_else(|| missing(topics::LABELS))?,
                })
            })
            .collect()
    }

    fn channel_id(&self, topic: &str) -> Result<u16, DatasetError> {
        self.channel_ids
            .get(topic)
            .copied()
            .ok_or_else(|| DatasetError::corrupt(&self.path, format!("no channel {topic}")))
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Number of camera frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// True when the sequence holds no camera frame.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Timestamps of all camera frames, ns of sim time.
    pub fn frame_times_ns(&self) -> Vec<u64> {
        self.frames.iter().map(|f| f.time_ns).collect()
    }

    /// The metadata record `name` (e.g. "depthgen"), if present.
    pub fn metadata(&self, name: &str) -> Result<Option<BTreeMap<String, String>>, DatasetError> {
        for index in &self.summary.metadata_indexes {
            if index.name == name {
                let record = mcap::read::metadata(&self.mmap, index)
                    .map_err(|e| DatasetError::corrupt(&self.path, e))?;
                return Ok(Some(record.metadata));
            }
        }
        Ok(None)
    }

    fn message(&mut self, channel: u16, at: Location) -> Result<&[u8], DatasetError> {
        if self.cached_chunk.as_ref().map(|(c, _)| *c) != Some(at.chunk) {
            let chunk_index = &self.summary.chunk_indexes[at.chunk];
            let mut messages = HashMap::new();
            let stream = self
                .summary
                .stream_chunk(&self.mmap, chunk_index)
                .map_err(|e| DatasetError::corrupt(&self.path, e))?;
            for message in stream {
                let message = message.map_err(|e| DatasetError::corrupt(&self.path, e))?;
                messages.insert(
                    (message.channel.id, message.log_time),
                    message.data.into_owned(),
                );
            }
            self.cached_chunk = Some((at.chunk, messages));
        }
        let (_, messages) = self.cached_chunk.as_ref().expect("filled above");
        messages
            .get(&(channel, at.log_time))
            .map(Vec::as_slice)
            .ok_or_else(|| {
                DatasetError::corrupt(
                    &self.path,
                    format!("message index points at nothing (t={})", at.log_time),
                )
            })
    }

    fn location(&self, index: usize) -> Result<FrameLocation, DatasetError> {
        self.frames
            .get(index)
            .copied()
            .ok_or(DatasetError::FrameOutOfRange {
                path: self.path.clone(),
                index,
                frames: self.frames.len(),
            })
    }

    /// Decodes frame `index`: RGB, depth and state.
    pub fn frame(&mut self, index: usize) -> Result<Frame, DatasetError> {
        let at = self.location(index)?;
        let (image_id, state_id, labels_id) = (
            self.channel_id(topics::IMAGE)?,
            self.channel_id(topics::STATE)?,
            self.channel_id(topics::LABELS)?,
        );
        let path = self.path.clone();
        let image = CompressedImage::decode(self.message(image_id, at.image)?)
            .map_err(|e| DatasetError::corrupt(&path, e))?;
        let (width, height, rgb) =
            decode_png_rgb(&image.data).map_err(|e| DatasetError::corrupt(&path, e))?;
        let depth_msg = RawImage::decode(self.message(at.depth.0, at.depth.1)?)
            .map_err(|e| DatasetError::corrupt(&path, e))?;
        let depth = decode_depth(&path, &depth_msg, width, height)?;
        let state: DroneState = parse_json(&path, self.message(state_id, at.state)?)?;
        let labels: Labels = parse_json(&path, self.message(labels_id, at.labels)?)?;
        Ok(Frame {
            index,
            time_ns: at.time_ns,
            width,
            height,
            rgb,
            depth,
            state,
            labels,
        })
    }

    /// Decodes only the RGB image of frame `index` (width, height, row-major RGB): what the
    /// encoder and the scratch baseline read, without the depth, state and labels.
    pub fn image(&mut self, index: usize) -> Result<(u32, u32, Vec<u8>), DatasetError> {
        let at = self.location(index)?;
        let image_id = self.channel_id(topics::IMAGE)?;
        let path = self.path.clone();
        let image = CompressedImage::decode(self.message(image_id, at.image)?)
            .map_err(|e| DatasetError::corrupt(&path, e))?;
        decode_png_rgb(&image.data).map_err(|e| DatasetError::corrupt(&path, e))
    }

    /// Iterates over all frames in order.
    pub fn frames(&mut self) -> impl Iterator<Item = Result<Frame, DatasetError>> + '_ {
        (0..self.len()).map(move |i| self.frame(i))
    }

    /// Calls `f(topic, log_time, payload)` for every message in file order (= time order for
    /// files written by [`crate::SequenceWriter`]).
    pub fn for_each_message(
        &self,
        mut f: impl FnMut(&str, u64, &[u8]) -> Result<(), DatasetError>,
    ) -> Result<(), DatasetError> {
        let stream = mcap::MessageStream::new(&self.mmap)
            .map_err(|e| DatasetError::corrupt(&self.path, e))?;
        for message in stream {
            let m = message.map_err(|e| DatasetError::corrupt(&self.path, e))?;
            f(&m.channel.topic, m.log_time, &m.data)?;
        }
        Ok(())
    }

    /// All payloads of `topic` in log-time order, with their log times.
    pub fn raw_messages(&self, topic: &str) -> Result<Vec<(u64, Vec<u8>)>, DatasetError> {
        let id = self.channel_id(topic)?;
        let mut out = Vec::new();
        for chunk_index in &self.summary.chunk_indexes {
            let stream = self
                .summary
                .stream_chunk(&self.mmap, chunk_index)
                .map_err(|e| DatasetError::corrupt(&self.path, e))?;
            for message in stream {
                let message = message.map_err(|e| DatasetError::corrupt(&self.path, e))?;
                if message.channel.id == id {
                    out.push((message.log_time, message.data.into_owned()));
                }
            }
        }
        out.sort_by_key(|(t, _)| *t);
        Ok(out)
    }

    fn json_messages<T: DeserializeOwned>(
        &self,
        topic: &str,
    ) -> Result<Vec<(u64, T)>, DatasetError> {
        self.raw_messages(topic)?
            .into_iter()
            .map(|(t, data)| Ok((t, parse_json(&self.path, &data)?)))
            .collect()
    }

    /// Whether the sequence has a channel on `topic` (IMU and motors are absent from imports).
    pub fn has_topic(&self, topic: &str) -> bool {
        self.channel_ids.contains_key(topic)
    }

    /// All IMU samples.
    pub fn imu(&self) -> Result<Vec<(u64, Imu)>, DatasetError> {
        self.json_messages(topics::IMU)
    }

    /// All motor samples.
    pub fn motors(&self) -> Result<Vec<(u64, Motors)>, DatasetError> {
        self.json_messages(topics::MOTORS)
    }

    /// All labels (one per camera frame).
    pub fn labels(&self) -> Result<Vec<(u64, Labels)>, DatasetError> {
        self.json_messages(topics::LABELS)
    }

    /// All drone states (one per camera frame).
    pub fn states(&self) -> Result<Vec<(u64, DroneState)>, DatasetError> {
        self.json_messages(topics::STATE)
    }

    /// The camera intrinsics from the first `/camera/calibration` message.
    pub fn camera(&self) -> Result<PinholeCamera, DatasetError> {
        let messages = self.raw_messages(topics::CALIBRATION)?;
        let (_, data) = messages
            .first()
            .ok_or_else(|| DatasetError::corrupt(&self.path, "no calibration message"))?;
        let c = CameraCalibration::decode(data.as_slice())
            .map_err(|e| DatasetError::corrupt(&self.path, e))?;
        if c.k.len() != 9 {
            return Err(DatasetError::corrupt(
                &self.path,
                "calibration K is not 3x3",
            ));
        }
        Ok(PinholeCamera {
            width: c.width,
            height: c.height,
            fx: c.k[0],
            fy: c.k[4],
            cx: c.k[2],
            cy: c.k[5],
        })
    }

    /// Checks the whole file: the data-section CRC in its DataEnd record over every byte before
    /// it, then every message; returns the message count.
    pub fn verify(path: &Path) -> Result<u64, DatasetError> {
        let reader = Self::open(path)?;
        reader.check_data_section_crc()?;
        let mut count = 0;
        for message in
            mcap::MessageStream::new(&reader.mmap).map_err(|e| DatasetError::corrupt(path, e))?
        {
            message.map_err(|e| DatasetError::corrupt(path, e))?;
            count += 1;
        }
        let expected: u64 = reader
            .summary
            .stats
            .as_ref()
            .map(|s| s.message_count)
            .ok_or_else(|| DatasetError::corrupt(path, "no statistics record"))?;
        if count != expected {
            return Err(DatasetError::corrupt(
                path,
                format!("{count} messages, statistics say {expected}"),
            ));
        }
        Ok(count)
    }
}

impl SequenceReader {
    fn check_data_section_crc(&self) -> Result<(), DatasetError> {
        const DATA_END_LEN: usize = 1 + 8 + 4;
        let footer =
            mcap::read::footer(&self.mmap).map_err(|e| DatasetError::corrupt(&self.path, e))?;
        let data_end = usize::try_from(footer.summary_start)
            .ok()
            .and_then(|s| s.checked_sub(DATA_END_LEN))
            .filter(|&d| d + DATA_END_LEN <= self.mmap.len())
            .ok_or_else(|| DatasetError::corrupt(&self.path, "summary offset out of range"))?;
        let record = &self.mmap[data_end..data_end + DATA_END_LEN];
        if record[0] != 0x0F || record[1..9] != 4u64.to_le_bytes() {
            return Err(DatasetError::corrupt(
                &self.path,
                "no DataEnd record before the summary",
            ));
        }
        let stored = u32::from_le_bytes([record[9], record[10], record[11], record[12]]);
        let actual = crc32fast::hash(&self.mmap[..data_end]);
        if stored != 0 && stored != actual {
            return Err(DatasetError::corrupt(
                &self.path,
                format!("data section CRC {actual:08x}, expected {stored:08x}"),
            ));
        }
        Ok(())
    }
}

fn parse_json<T: DeserializeOwned>(path: &Path, data: &[u8]) -> Result<T, DatasetError> {
    serde_json::from_slice(data).map_err(|source| DatasetError::Json {
        path: path.to_path_buf(),
        source,
    })
}

/// The exact depth of a `RawImage`: plain 32FC1 or coded ([`depth_codec::ENCODING`]).
fn decode_depth(
    path: &Path,
    msg: &RawImage,
    width: u32,
    height: u32,
) -> Result<Vec<f32>, DatasetError> {
    let known = msg.encoding == "32FC1" || msg.encoding == depth_codec::ENCODING;
    let step = u64::from(width) * 4;
    if !known || msg.width != width || msg.height != height || u64::from(msg.step) != step {
        return Err(DatasetError::corrupt(
            path,
            format!(
                "depth is {} {}x{} step {}, expected 32FC1 or {} {width}x{height} step {}",
                msg.encoding,
                msg.width,
                msg.height,
                msg.step,
                depth_codec::ENCODING,
                step
            ),
        ));
    }
    if msg.encoding == depth_codec::ENCODING {
        return depth_codec::decode(&msg.data, width as usize, height as usize)
            .map_err(|e| DatasetError::corrupt(path, e));
    }
    if msg.data.len() as u64 != step * u64::from(height) {
        return Err(DatasetError::corrupt(
            path,
            "depth data has the wrong length",
        ));
    }
    Ok(msg
        .data
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect())
}
