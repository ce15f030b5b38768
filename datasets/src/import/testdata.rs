//! Writers of small files in every import format, with the real datasets' names and layouts, for
//! the tests, the import benchmark and users who want a sample to try the importers on: a MATLAB
//! v7.3 labeled set (HDF5 behind MATLAB's 512-byte header), a MATLAB v5 `splits.mat` (written
//! here byte by byte: 128-byte header, one miMATRIX element per variable), BTS and fast-depth
//! folders and a generic RGB-D folder.

use std::io::Write;
use std::path::Path;

use hdf5::{File, ObjectReference1};

use crate::DatasetError;

fn h5(path: &Path, e: hdf5::Error) -> DatasetError {
    DatasetError::invalid(path, format!("writing HDF5: {e}"))
}

fn io(path: &Path, e: std::io::Error) -> DatasetError {
    DatasetError::Io {
        path: path.to_path_buf(),
        source: e,
    }
}

/// The frames of a labeled set to write: RGB H x W x 3 and depths H x W (m), row-major.
#[derive(Debug, Clone)]
pub struct LabeledFrames {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<Vec<u8>>,
    pub depths: Vec<Vec<f32>>,
    pub raw_depths: Vec<Vec<f32>>,
    pub scenes: Vec<String>,
}

/// MATLAB's 128-byte header of a v7.3 file (text, subsystem offset, version 0x0200, "IM").
fn matlab_header(version: u16, text: &str) -> [u8; 128] {
    let mut h = [b' '; 128];
    let t = text.as_bytes();
    h[..t.len().min(116)].copy_from_slice(&t[..t.len().min(116)]);
    h[116..124].fill(0);
    h[124..126].copy_from_slice(&version.to_le_bytes());
    h[126..128].copy_from_slice(b"IM");
    h
}

/// Writes `frames` as `nyu_depth_v2_labeled.mat` does: column-major arrays, so HDF5 holds
/// `images` (N, 3, W, H), `depths` / `rawDepths` (N, W, H) f32, and `scenes` (1, N) object
/// references to UTF-16 names under `#refs#`. `compressed`: one deflate chunk per frame, as
/// MATLAB's `save -v7.3` compresses.
pub fn write_labeled_mat(
    path: &Path,
    frames: &LabeledFrames,
    compressed: bool,
) -> Result<(), DatasetError> {
    write_labeled_mat_with(
        path,
        (frames.width, frames.height),
        &frames.scenes,
        compressed,
        |i| {
            (
                frames.rgb[i].clone(),
                frames.depths[i].clone(),
                frames.raw_depths[i].clone(),
            )
        },
    )
}

/// [`write_labeled_mat`] with frame `i` = (RGB, depths, rawDepths) made by `frame(i)` one at a
/// time (a full-size synthetic set does not fit in memory), `scenes.len()` frames.
pub fn write_labeled_mat_with(
    path: &Path,
    (w, h): (usize, usize),
    scenes: &[String],
    compressed: bool,
    frame: impl Fn(usize) -> (Vec<u8>, Vec<f32>, Vec<f32>),
) -> Result<(), DatasetError> {
    let n = scenes.len();
    {
        // No HDF5 file lock: a child process spawned meanwhile would inherit it.
        let file = File::with_options()
            .with_fcpl(|p| p.userblock(512))
            .with_fapl(|p| p.file_locking(false))
            .create(path)
            .map_err(|e| h5(path, e))?;
        let builder = file.new_dataset::<u8>().chunk([1, 3, w, h]);
        let builder = if compressed {
            builder.deflate(3)
        } else {
            builder
        };
        let images = builder
            .shape([n, 3, w, h])
            .create("images")
            .map_err(|e| h5(path, e))?;
        let mut depth_sets = Vec::new();
        for name in ["depths", "rawDepths"] {
            let builder = file.new_dataset::<f32>().chunk([1, w, h]);
            let builder = if compressed {
                builder.deflate(3)
            } else {
                builder
            };
            depth_sets.push(
                builder
                    .shape([n, w, h])
                    .create(name)
                    .map_err(|e| h5(path, e))?,
            );
        }
        let mut planes = vec![0u8; 3 * w * h];
        let mut columns = vec![0f32; w * h];
        for i in 0..n {
            let (rgb, depths, raw) = frame(i);
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        planes[(c * w + x) * h + y] = rgb[(y * w + x) * 3 + c];
                    }
                }
            }
            let view = ndarray::ArrayView3::from_shape((3, w, h), &planes)
                .expect("the buffer has the frame's size");
            images
                .write_slice(view, ndarray::s![i, .., .., ..])
                .map_err(|e| h5(path, e))?;
            for (set, map) in depth_sets.iter().zip([&depths, &raw]) {
                for y in 0..h {
                    for x in 0..w {
                        columns[x * h + y] = map[y * w + x];
                    }
                }
                let view = ndarray::ArrayView2::from_shape((w, h), &columns)
                    .expect("the buffer has the frame's size");
                set.write_slice(view, ndarray::s![i, .., ..])
                    .map_err(|e| h5(path, e))?;
            }
        }
        let refs = file.create_group("#refs#").map_err(|e| h5(path, e))?;
        let mut scene_refs = Vec::with_capacity(n);
        for (i, scene) in scenes.iter().enumerate() {
            let chars: Vec<u16> = scene.encode_utf16().collect();
            let name = format!("s{i}");
            refs.new_dataset::<u16>()
                .shape([chars.len(), 1])
                .create(name.as_str())
                .and_then(|d| d.write_raw(&chars))
                .map_err(|e| h5(path, e))?;
            scene_refs.push(
                file.reference::<ObjectReference1>(&format!("/#refs#/{name}"))
                    .map_err(|e| h5(path, e))?,
            );
        }
        file.new_dataset::<ObjectReference1>()
            .shape([1, n])
            .create("scenes")
            .and_then(|d| d.write_raw(&scene_refs))
            .map_err(|e| h5(path, e))?;
    }
    // MATLAB's header in the user block, as `save -v7.3` writes it.
    let header = matlab_header(
        0x0200,
        "MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Jan  1 00:00:00 1970 HDF5 schema 1.00 .",
    );
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .map_err(|e| io(path, e))?;
    f.write_all(&header).map_err(|e| io(path, e))
}

/// Appends one 8-byte-aligned data element (type, byte count, payload, padding).
fn element(out: &mut Vec<u8>, data_type: u32, payload: &[u8]) {
    out.extend_from_slice(&data_type.to_le_bytes());
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(payload);
    out.resize(out.len().next_multiple_of(8), 0);
}

/// Writes a MATLAB v5 file of double column vectors `name -> values` (as `splits.mat` holds
/// `trainNdxs` and `testNdxs`).
pub fn write_v5_mat(path: &Path, variables: &[(&str, &[f64])]) -> Result<(), DatasetError> {
    write_mat(path, variables, false)
}

/// [`write_v5_mat`] as MATLAB's default `save` (v7) writes it: each variable's miMATRIX element
/// zlib-compressed inside a miCOMPRESSED element.
pub fn write_v7_mat(path: &Path, variables: &[(&str, &[f64])]) -> Result<(), DatasetError> {
    write_mat(path, variables, true)
}

fn write_mat(
    path: &Path,
    variables: &[(&str, &[f64])],
    compressed: bool,
) -> Result<(), DatasetError> {
    const MI_COMPRESSED: u32 = 15;
    const MI_INT8: u32 = 1;
    const MI_INT32: u32 = 5;
    const MI_UINT32: u32 = 6;
    const MI_DOUBLE: u32 = 9;
    const MI_MATRIX: u32 = 14;
    const MX_DOUBLE_CLASS: u32 = 6;
    let mut out = matlab_header(
        0x0100,
        "MATLAB 5.0 MAT-file, Platform: GLNXA64, Created on: Thu Jan  1 00:00:00 1970",
    )
    .to_vec();
    for (name, values) in variables {
        let mut matrix = Vec::new();
        let flags = [MX_DOUBLE_CLASS.to_le_bytes(), 0u32.to_le_bytes()].concat();
        element(&mut matrix, MI_UINT32, &flags);
        let dims = [(values.len() as i32).to_le_bytes(), 1i32.to_le_bytes()].concat();
        element(&mut matrix, MI_INT32, &dims);
        element(&mut matrix, MI_INT8, name.as_bytes());
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        element(&mut matrix, MI_DOUBLE, &data);
        if compressed {
            let mut whole = Vec::new();
            element(&mut whole, MI_MATRIX, &matrix);
            let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
            z.write_all(&whole).map_err(|e| io(path, e))?;
            let zipped = z.finish().map_err(|e| io(path, e))?;
            // Compressed elements are not padded.
            out.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
            out.extend_from_slice(&(zipped.len() as u32).to_le_bytes());
            out.extend_from_slice(&zipped);
        } else {
            element(&mut out, MI_MATRIX, &matrix);
        }
    }
    std::fs::write(path, out).map_err(|e| io(path, e))
}

/// Writes one fast-depth frame: `rgb` (3, H, W) uint8 and `depth` (H, W) f32 metres.
pub fn write_fast_depth_h5(
    path: &Path,
    (width, height): (usize, usize),
    rgb: &[u8],
    depth: &[f32],
) -> Result<(), DatasetError> {
    let file = File::with_options()
        .with_fapl(|p| p.file_locking(false))
        .create(path)
        .map_err(|e| h5(path, e))?;
    let mut planes = vec![0u8; 3 * width * height];
    for i in 0..width * height {
        for c in 0..3 {
            planes[c * width * height + i] = rgb[i * 3 + c];
        }
    }
    file.new_dataset::<u8>()
        .shape([3, height, width])
        .create("rgb")
        .and_then(|d| d.write_raw(&planes))
        .map_err(|e| h5(path, e))?;
    file.new_dataset::<f32>()
        .shape([height, width])
        .create("depth")
        .and_then(|d| d.write_raw(depth))
        .map_err(|e| h5(path, e))?;
    Ok(())
}

/// Writes a 16-bit grayscale PNG (a depth map in sensor units).
pub fn write_depth_png(
    path: &Path,
    (width, height): (usize, usize),
    values: &[u16],
) -> Result<(), DatasetError> {
    let image = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(
        width as u32,
        height as u32,
        values.to_vec(),
    )
    .ok_or_else(|| DatasetError::invalid(path, "depth values do not fill the image"))?;
    image
        .save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| DatasetError::invalid(path, e.to_string()))
}

/// Writes an RGB image; JPEG (quality 100) when the name ends in `.jpg`, PNG otherwise.
pub fn write_rgb_image(
    path: &Path,
    (width, height): (usize, usize),
    rgb: &[u8],
) -> Result<(), DatasetError> {
    let image = image::RgbImage::from_raw(width as u32, height as u32, rgb.to_vec())
        .ok_or_else(|| DatasetError::invalid(path, "pixels do not fill the image"))?;
    let jpeg = path.extension().is_some_and(|e| e == "jpg");
    let result = if jpeg {
        let file = std::fs::File::create(path).map_err(|e| io(path, e))?;
        image::codecs::jpeg::JpegEncoder::new_with_quality(std::io::BufWriter::new(file), 100)
            .encode_image(&image)
    } else {
        image.save_with_format(path, image::ImageFormat::Png)
    };
    result.map_err(|e| DatasetError::invalid(path, e.to_string()))
}

/// A smooth synthetic RGB-D frame (a textured room: floor, walls, a box), for benchmarks:
/// compressible like a photograph, depth 0.5-8 m with holes (0) where `holes`.
pub fn synthetic_frame(
    width: usize,
    height: usize,
    seed: usize,
    holes: bool,
) -> (Vec<u8>, Vec<f32>) {
    let mut rgb = vec![0u8; width * height * 3];
    let mut depth = vec![0f32; width * height];
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            let v = y as f32 / height as f32;
            let u = x as f32 / width as f32;
            let wall = 2.0 + 4.0 * (u - 0.5).abs() + seed as f32 % 3.0;
            let floor = if v > 0.55 {
                0.9 / (v - 0.5)
            } else {
                f32::INFINITY
            };
            let object = if (0.3..0.5).contains(&u) && (0.4..0.8).contains(&v) {
                1.0 + 0.3 * (seed % 5) as f32
            } else {
                f32::INFINITY
            };
            // Sensor noise (a few grey levels, a few mm) makes it compress like a photograph.
            let noise = crate::mix_seed(seed as u64, i as u64);
            // Depth in whole millimetres, as the Kinect's quantised depth comes.
            let z = ((wall.min(floor).min(object).min(8.0) + (noise % 8) as f32 * 1e-3) * 1e3)
                .round()
                * 1e-3;
            let hole = holes && (x * 7 + y * 13 + seed).is_multiple_of(97);
            depth[i] = if hole { 0.0 } else { z };
            let shade = (255.0 / (1.0 + 0.3 * z)) as u8;
            let n = |k: u32| ((noise >> k) % 12) as u8;
            rgb[i * 3] = shade.wrapping_add((x / 8) as u8).wrapping_add(n(8));
            rgb[i * 3 + 1] = shade.wrapping_add((y / 8) as u8).wrapping_add(n(16));
            rgb[i * 3 + 2] = (shade / 2 + (seed % 64) as u8).wrapping_add(n(24));
        }
    }
    (rgb, depth)
}

/// The synthetic NYU labeled set of `depthgen import bench`: 640 x 480 frames, 3 a scene, 80 %
/// train, compressed like MATLAB's unless told otherwise; `synthetic.json` beside the files
/// records what they were written with, so a kept folder holding the same set is reused.
#[derive(Debug, Clone)]
pub struct SyntheticLabeledSet {
    pub mat: std::path::PathBuf,
    pub splits: std::path::PathBuf,
    marker: std::path::PathBuf,
    frames: usize,
    deflate: bool,
}

impl SyntheticLabeledSet {
    /// The set of `frames` frames in `dir` (nothing is written yet).
    pub fn in_folder(dir: &Path, frames: usize, deflate: bool) -> Self {
        Self {
            mat: dir.join("nyu_depth_v2_labeled.mat"),
            splits: dir.join("splits.mat"),
            marker: dir.join("synthetic.json"),
            frames,
            deflate,
        }
    }

    fn written_with(&self) -> String {
        serde_json::json!({
            "frames": self.frames,
            "size": [640, 480],
            "source_deflate": self.deflate,
            "generator": env!("CARGO_PKG_VERSION"),
        })
        .to_string()
    }

    /// Writes the files unless the folder already holds this set; with `keep`, records them for
    /// the next run. Returns whether the existing files were reused.
    pub fn write(&self, keep: bool) -> Result<bool, DatasetError> {
        let written_with = self.written_with();
        let reusable = std::fs::read_to_string(&self.marker).is_ok_and(|s| s == written_with)
            && self.mat.is_file()
            && self.splits.is_file();
        if reusable {
            return Ok(true);
        }
        // A marker from an earlier run must not outlive the files it describes.
        if self.marker.exists() {
            std::fs::remove_file(&self.marker).map_err(|e| DatasetError::io(&self.marker, e))?;
        }
        let n = self.frames;
        let scenes: Vec<String> = (0..n).map(|i| format!("scene_{:04}", i / 3)).collect();
        write_labeled_mat_with(&self.mat, (640, 480), &scenes, self.deflate, |i| {
            let (rgb, depth) = synthetic_frame(640, 480, i, false);
            let (_, raw) = synthetic_frame(640, 480, i, true);
            (rgb, depth, raw)
        })?;
        let (train, test): (Vec<f64>, Vec<f64>) = (1..=n)
            .map(|i| i as f64)
            .partition(|&i| ((i as usize - 1) / 3) % 5 != 4);
        write_v5_mat(&self.splits, &[("trainNdxs", &train), ("testNdxs", &test)])?;
        if keep {
            crate::fsio::write_atomic(&self.marker, written_with.as_bytes())?;
        }
        Ok(false)
    }
}
