//! NYU Depth V2's labeled set: `nyu_depth_v2_labeled.mat` is MATLAB v7.3, an HDF5 file (read
//! with the HDF5 library through `hdf5-metno`) whose arrays are stored column-major, so HDF5
//! shows them with reversed axes: `images` is (N, 3, W, H) uint8, `depths` and `rawDepths` are
//! (N, W, H) in metres, `scenes` is (1, N) object references to UTF-16 scene names. The official
//! split `splits.mat` is MATLAB v5 (read with `matfile`): `trainNdxs` (795) and `testNdxs` (654),
//! 1-based frame indices.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use depthgen_deploy::PinholeCamera;
use hdf5::types::{FloatSize, IntSize, TypeDescriptor};
use hdf5::{Dataset, File, ObjectReference1, ReferencedObject};
use ndarray::{Ix2, Ix3, s};

use super::chunks::ChunkedDataset;
use super::{FrameSource, NYU_CAMERA, RgbdFrame, Scene, SourceFile, sensor_depth};
use crate::fsio::{file_name, sha256_file};
use crate::{DatasetError, Split};

/// The HDF5 library's version, for the records.
pub fn hdf5_version() -> String {
    let (a, b, c) = hdf5::library_version();
    format!("{a}.{b}.{c}")
}

/// Which depth of the labeled set to import.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NyuDepth {
    /// `rawDepths`: the Kinect's projected depth, 0 where it saw nothing (what BTS extracts).
    Raw,
    /// `depths`: NYU's colourisation-inpainted depth, no holes.
    Filled,
}

impl NyuDepth {
    fn dataset(self) -> &'static str {
        match self {
            Self::Raw => "rawDepths",
            Self::Filled => "depths",
        }
    }
}

/// The labeled set opened for import.
#[derive(Debug)]
pub struct NyuLabeled {
    path: PathBuf,
    file_name: String,
    images: Dataset,
    depths: Dataset,
    /// The same datasets read chunk by chunk outside HDF5's lock, where their layout allows.
    images_chunks: Option<ChunkedDataset>,
    depths_chunks: Option<ChunkedDataset>,
    depth: NyuDepth,
    /// Frames in the file.
    count: usize,
    width: usize,
    height: usize,
    scenes: Vec<Scene>,
    sources: Vec<SourceFile>,
}

fn err(path: &Path, what: impl Into<String>) -> DatasetError {
    DatasetError::invalid(path, what)
}

/// Opens dataset `name` of `file` or names what is missing.
fn dataset(file: &File, path: &Path, name: &str, what: &str) -> Result<Dataset, DatasetError> {
    file.dataset(name).map_err(|_| {
        err(
            path,
            format!("no dataset `{name}` ({what}): not NYU Depth V2's nyu_depth_v2_labeled.mat"),
        )
    })
}

/// Reads the scene names behind the `scenes` references.
fn scene_names(file: &File, path: &Path, count: usize) -> Result<Vec<String>, DatasetError> {
    let ds = dataset(file, path, "scenes", "the scene name of every frame")?;
    if ds.size() != count {
        return Err(err(
            path,
            format!(
                "`scenes` holds {} entries, `images` {count} frames",
                ds.size()
            ),
        ));
    }
    let refs: Vec<ObjectReference1> = ds.read_raw().map_err(|e| {
        err(
            path,
            format!("`scenes`: expected object references to scene names: {e}"),
        )
    })?;
    refs.iter()
        .enumerate()
        .map(|(i, r)| {
            let object = file
                .dereference(r)
                .map_err(|e| err(path, format!("`scenes`[{i}]: a dangling reference: {e}")))?;
            let ReferencedObject::Dataset(name) = object else {
                return Err(err(
                    path,
                    format!("`scenes`[{i}]: expected a character array"),
                ));
            };
            let chars: Vec<u16> = name.read_raw().map_err(|e| {
                err(
                    path,
                    format!("`scenes`[{i}]: expected UTF-16 characters: {e}"),
                )
            })?;
            let name = String::from_utf16(&chars)
                .map_err(|_| err(path, format!("`scenes`[{i}]: not UTF-16 text")))?;
            if name.is_empty() || name.contains(['/', '\\', '\0']) {
                return Err(err(
                    path,
                    format!("`scenes`[{i}] = {name:?}: expected a plain scene name"),
                ));
            }
            Ok(name)
        })
        .collect()
}

/// The 1-based frame indices of `name` in a MATLAB v5 file.
fn split_indices(
    mat: &matfile::MatFile,
    path: &Path,
    name: &str,
    count: usize,
) -> Result<Vec<usize>, DatasetError> {
    let array = mat
        .find_by_name(name)
        .ok_or_else(|| err(path, format!("no variable `{name}`: not NYU's splits.mat")))?;
    use matfile::NumericData as N;
    let values: Vec<f64> = match array.data() {
        N::Double { real, .. } => real.clone(),
        N::Single { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt16 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::Int32 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        N::UInt32 { real, .. } => real.iter().map(|&v| f64::from(v)).collect(),
        _ => {
            return Err(err(
                path,
                format!("`{name}`: expected a numeric array of frame indices"),
            ));
        }
    };
    values
        .iter()
        .map(|&v| {
            if v.fract() == 0.0 && v >= 1.0 && v <= count as f64 {
                Ok(v as usize)
            } else {
                Err(err(
                    path,
                    format!("`{name}` holds {v}: expected 1-based frame indices in 1..={count}"),
                ))
            }
        })
        .collect()
}

/// The split of every frame (None: in neither list) from `splits.mat`.
fn read_splits(path: &Path, count: usize) -> Result<Vec<Option<Split>>, DatasetError> {
    let file = std::fs::File::open(path).map_err(|e| DatasetError::Io {
        path: path.to_path_buf(),
        source: e,
    })?;
    let mat = matfile::MatFile::parse(std::io::BufReader::new(file))
        .map_err(|e| err(path, format!("not a MATLAB v5 .mat file: {e}")))?;
    let mut split = vec![None; count];
    for (name, which) in [("trainNdxs", Split::Train), ("testNdxs", Split::Test)] {
        for i in split_indices(&mat, path, name, count)? {
            if let Some(other) = split[i - 1] {
                return Err(err(
                    path,
                    format!("frame {i} is in `{name}` and already in the {other:?} split"),
                ));
            }
            split[i - 1] = Some(which);
        }
    }
    Ok(split)
}

impl NyuLabeled {
    /// Opens the labeled set `mat` with the split file `splits`: checks the datasets' names,
    /// types and shapes, reads the scene names and the split, hashes both files.
    pub fn open(mat: &Path, splits: &Path, depth: NyuDepth) -> Result<Self, DatasetError> {
        if !mat.is_file() {
            return Err(err(mat, "no such file (expected nyu_depth_v2_labeled.mat)"));
        }
        std::thread::scope(|scope| Self::open_in(scope, mat, splits, depth))
    }

    /// [`NyuLabeled::open`], hashing `mat` on a thread of `scope` once its layout is checked.
    fn open_in<'s>(
        scope: &'s std::thread::Scope<'s, '_>,
        mat: &'s Path,
        splits: &Path,
        depth: NyuDepth,
    ) -> Result<Self, DatasetError> {
        let file = open_unlocked(mat).map_err(|e| {
            err(
                mat,
                format!("not a MATLAB v7.3 (HDF5) file: {}", first_line(&e)),
            )
        })?;
        let images = dataset(&file, mat, "images", "RGB frames, uint8 (N, 3, W, H)")?;
        let depths = dataset(&file, mat, depth.dataset(), "depth in metres, (N, W, H)")?;
        let (count, width, height) = check_layout(mat, &images, &depths, depth)?;
        // Hashing the 2.8 GB file takes seconds: it runs beside the scene names, the split
        // and the chunk index.
        let mat_hash = scope.spawn(|| sha256_file(mat));
        let names = scene_names(&file, mat, count)?;
        let split = read_splits(splits, count)?;
        let scenes = group_scenes(&names, &split);
        let is_f32 = depths
            .dtype()
            .and_then(|t| t.to_descriptor())
            .is_ok_and(|d| d == TypeDescriptor::Float(FloatSize::U4));
        let images_chunks = ChunkedDataset::new(&images, 1);
        let depths_chunks = is_f32.then(|| ChunkedDataset::new(&depths, 4)).flatten();
        let mat_hash = mat_hash
            .join()
            .unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        let sources = vec![
            source_file(mat, mat_hash)?,
            source_file(splits, sha256_file(splits)?)?,
        ];
        Ok(Self {
            path: mat.to_path_buf(),
            file_name: file_name(mat),
            images_chunks,
            depths_chunks,
            images,
            depths,
            depth,
            count,
            width,
            height,
            scenes,
            sources,
        })
    }

    /// Frames in the file (listed in a split or not).
    pub fn len(&self) -> usize {
        self.count
    }

    /// True for a file without frames.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Frame `i` (0-based): RGB transposed from (3, W, H) to H x W x 3, depth from (W, H) to
    /// H x W, missing depth as +inf.
    pub fn frame(&self, i: usize) -> Result<RgbdFrame, DatasetError> {
        let (w, h) = (self.width, self.height);
        let mut rgb = vec![0u8; w * h * 3];
        interleave_columns(&self.planes(i)?, (w, h), &mut rgb);
        let mut depth = vec![0f32; w * h];
        match self.depth_columns(i)? {
            DepthColumns::Bytes(bytes) => {
                let (values, _) = bytes.as_chunks::<4>();
                transpose_columns(values, (w, h), &mut depth, |b| {
                    sensor_depth(f32::from_le_bytes(b))
                });
            }
            DepthColumns::Floats(values) => {
                transpose_columns(&values, (w, h), &mut depth, sensor_depth);
            }
        }
        Ok(RgbdFrame {
            width: w,
            height: h,
            rgb,
            depth,
            motion: None,
        })
    }

    /// Frame `i`'s colour planes (3, W, H), column-major as stored.
    fn planes(&self, i: usize) -> Result<Arc<Vec<u8>>, DatasetError> {
        let what = |e: String| err(&self.path, format!("`images` frame {}: {e}", i + 1));
        if let Some(chunks) = &self.images_chunks {
            return chunks.read(i).map_err(what);
        }
        let planes = self
            .images
            .read_slice::<u8, _, Ix3>(s![i, .., .., ..])
            .map_err(|e| what(e.to_string()))?;
        Ok(Arc::new(
            planes.as_standard_layout().iter().copied().collect(),
        ))
    }

    /// Frame `i`'s depth (W, H) in metres, column-major as stored.
    fn depth_columns(&self, i: usize) -> Result<DepthColumns, DatasetError> {
        let what = |e: String| {
            err(
                &self.path,
                format!("`{}` frame {}: {e}", self.depth.dataset(), i + 1),
            )
        };
        if let Some(chunks) = &self.depths_chunks {
            return chunks.read(i).map(DepthColumns::Bytes).map_err(what);
        }
        let d = self
            .depths
            .read_slice::<f32, _, Ix2>(s![i, .., ..])
            .map_err(|e| what(e.to_string()))?;
        Ok(DepthColumns::Floats(
            d.as_standard_layout().iter().copied().collect(),
        ))
    }
}

/// One frame's depth columns as read: little-endian f32 bytes from the chunk reader, or values
/// from HDF5's own reader.
enum DepthColumns {
    Bytes(Arc<Vec<u8>>),
    Floats(Vec<f32>),
}

/// Side of the square blocks the transposes below work in.
const BLOCK: usize = 8;

/// Column-major planes (3, W, H) to interleaved rows H x W x 3 in `out`. Each plane is
/// transposed in 8 x 8 byte blocks held in eight u64 words (three rounds of masked swaps), then
/// the three blocks are interleaved row by row; the edges left over go pixel by pixel.
fn interleave_columns(planes: &[u8], (w, h): (usize, usize), out: &mut [u8]) {
    let n = w * h;
    let plane = |c: usize| &planes[c * n..(c + 1) * n];
    let (wb, hb) = (w - w % BLOCK, h - h % BLOCK);
    for x0 in (0..wb).step_by(BLOCK) {
        for y0 in (0..hb).step_by(BLOCK) {
            // rows[c][k]: row y0 + k of channel c, pixels x0 .. x0 + 8 in its bytes.
            let rows = [0, 1, 2].map(|c| {
                let p = plane(c);
                transpose_8x8(std::array::from_fn(|k| {
                    let at = (x0 + k) * h + y0;
                    u64::from_le_bytes(p[at..at + BLOCK].try_into().expect("8 bytes"))
                }))
            });
            for k in 0..BLOCK {
                let at = ((y0 + k) * w + x0) * 3;
                let [r, g, b] = [0, 1, 2].map(|c| rows[c][k].to_le_bytes());
                for (j, px) in out[at..at + 3 * BLOCK].chunks_exact_mut(3).enumerate() {
                    px.copy_from_slice(&[r[j], g[j], b[j]]);
                }
            }
        }
    }
    // The right and bottom edges outside whole blocks.
    let edge = (0..h).flat_map(|y| {
        let xs = if y < hb { wb..w } else { 0..w };
        xs.map(move |x| (x, y))
    });
    for (x, y) in edge {
        for c in 0..3 {
            out[(y * w + x) * 3 + c] = planes[c * n + x * h + y];
        }
    }
}

/// Transposes the 8 x 8 byte matrix whose row k is word k (byte j = column j, little-endian):
/// swaps of 1-, 2- and 4-byte blocks (Hacker's Delight, sec. 7-3).
fn transpose_8x8(mut m: [u64; 8]) -> [u64; 8] {
    const ROUNDS: [(usize, u32, u64); 3] = [
        (1, 8, 0x00ff_00ff_00ff_00ff),
        (2, 16, 0x0000_ffff_0000_ffff),
        (4, 32, 0x0000_0000_ffff_ffff),
    ];
    for (stride, shift, mask) in ROUNDS {
        for a in (0..8).filter(|a| a & stride == 0) {
            let b = a + stride;
            let t = ((m[a] >> shift) ^ m[b]) & mask;
            m[b] ^= t;
            m[a] ^= t << shift;
        }
    }
    m
}

/// Writes the column-major `w x h` image `columns` (column x at `x * h`) row-major into `out`
/// through `f`, in 8 x 8 blocks: eight contiguous column runs in, eight row runs out.
fn transpose_columns<T: Copy, U: Copy>(
    columns: &[T],
    (w, h): (usize, usize),
    out: &mut [U],
    f: impl Fn(T) -> U,
) {
    let (wb, hb) = (w - w % BLOCK, h - h % BLOCK);
    for x0 in (0..wb).step_by(BLOCK) {
        for y0 in (0..hb).step_by(BLOCK) {
            let block: [[T; BLOCK]; BLOCK] = std::array::from_fn(|k| {
                let at = (x0 + k) * h + y0;
                columns[at..at + BLOCK].try_into().expect("8 values")
            });
            for k in 0..BLOCK {
                let at = (y0 + k) * w + x0;
                for (j, v) in out[at..at + BLOCK].iter_mut().enumerate() {
                    *v = f(block[j][k]);
                }
            }
        }
    }
    for y in 0..h {
        let xs = if y < hb { wb..w } else { 0..w };
        for x in xs {
            out[y * w + x] = f(columns[x * h + y]);
        }
    }
}

/// The most frames a labeled file may declare (NYU Depth v2's has 1449): the scene list and the
/// split are allocated per frame, and unwritten HDF5 chunks let a tiny file declare billions.
pub const MAX_FRAMES: usize = 100_000;

/// Opens an HDF5 file read-only without HDF5's file lock: reading needs none, locks fail on
/// some network filesystems, and a lock held through a descriptor a child process inherited
/// would make the file unreadable to everyone else while that child runs.
pub fn open_unlocked(path: &Path) -> hdf5::Result<File> {
    File::with_options()
        .with_fapl(|p| p.file_locking(false))
        .open(path)
}

/// The first line of an HDF5 error (its full text is a stack of library frames).
fn first_line(e: &hdf5::Error) -> String {
    e.to_string().lines().next().unwrap_or_default().to_string()
}

impl FrameSource for NyuLabeled {
    fn format(&self) -> &'static str {
        "nyu-labeled"
    }

    fn camera(&self) -> PinholeCamera {
        PinholeCamera {
            width: self.width as u32,
            height: self.height as u32,
            ..NYU_CAMERA
        }
    }

    fn croppable(&self) -> bool {
        (self.width, self.height) == (640, 480)
    }

    fn scenes(&self) -> &[Scene] {
        &self.scenes
    }

    fn read(&self, frame: usize) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError> {
        Ok((self.frame(frame)?, Vec::new()))
    }

    fn frame_name(&self, frame: usize) -> String {
        format!("{}#{}", self.file_name, frame + 1)
    }

    fn shared_sources(&self) -> Vec<SourceFile> {
        self.sources.clone()
    }

    fn identity(&self) -> serde_json::Value {
        serde_json::json!({ "depth": self.depth })
    }
}

/// `images` as uint8 (N, 3, W, H) and the depth as floating-point (N, W, H) of the same N, W, H;
/// returns (N, W, H).
fn check_layout(
    mat: &Path,
    images: &hdf5::Dataset,
    depths: &hdf5::Dataset,
    depth: NyuDepth,
) -> Result<(usize, usize, usize), DatasetError> {
    let &[count, 3, width, height] = images.shape().as_slice() else {
        return Err(err(
            mat,
            format!(
                "`images` has shape {:?}, expected (N, 3, W, H) (MATLAB's H x W x 3 x N)",
                images.shape()
            ),
        ));
    };
    super::check_frame_size(mat, "`images`", (width, height))?;
    if count == 0 || count > MAX_FRAMES {
        return Err(err(
            mat,
            format!("`images` declares {count} frames, expected 1 to {MAX_FRAMES}"),
        ));
    }
    let is_u8 = images
        .dtype()
        .and_then(|t| t.to_descriptor())
        .is_ok_and(|d| d == TypeDescriptor::Unsigned(IntSize::U1));
    if !is_u8 {
        return Err(err(mat, "`images`: expected uint8 pixels"));
    }
    if depths.shape() != [count, width, height] {
        return Err(err(
            mat,
            format!(
                "`{}` has shape {:?}, expected [{count}, {width}, {height}] like `images`",
                depth.dataset(),
                depths.shape()
            ),
        ));
    }
    let is_float = depths
        .dtype()
        .and_then(|t| t.to_descriptor())
        .is_ok_and(|d| matches!(d, TypeDescriptor::Float(_)));
    if !is_float {
        return Err(err(
            mat,
            format!("`{}`: expected floating-point metres", depth.dataset()),
        ));
    }
    Ok((count, width, height))
}

/// One scene per (name, split), in order of first appearance; frames in no split are left out.
fn group_scenes(names: &[String], split: &[Option<Split>]) -> Vec<Scene> {
    let mut order: Vec<(String, Split)> = Vec::new();
    let mut frames: BTreeMap<(String, Split), Vec<usize>> = BTreeMap::new();
    for (i, (name, split)) in names.iter().zip(split).enumerate() {
        let Some(split) = *split else { continue };
        let key = (name.clone(), split);
        frames
            .entry(key.clone())
            .or_insert_with(|| {
                order.push(key);
                Vec::new()
            })
            .push(i);
    }
    order
        .into_iter()
        .map(|key| Scene {
            frames: frames.remove(&key).unwrap_or_default(),
            name: key.0,
            split: key.1,
        })
        .collect()
}

/// A source file as the manifest records it: name, hash and size.
fn source_file(p: &Path, sha256: String) -> Result<SourceFile, DatasetError> {
    Ok(SourceFile {
        name: file_name(p),
        sha256,
        bytes: std::fs::metadata(p)
            .map_err(|e| DatasetError::io(p, e))?
            .len(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Sizes with whole blocks only, edges on one side, on both, and smaller than one block.
    const SIZES: [(usize, usize); 5] = [(16, 8), (21, 8), (16, 13), (23, 19), (5, 3)];

    #[test]
    fn interleave_matches_the_definition() {
        for (w, h) in SIZES {
            let planes: Vec<u8> = (0..3 * w * h).map(|k| (k * 37 % 251) as u8).collect();
            let mut out = vec![0u8; w * h * 3];
            interleave_columns(&planes, (w, h), &mut out);
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        assert_eq!(
                            out[(y * w + x) * 3 + c],
                            planes[c * w * h + x * h + y],
                            "{w} x {h}: pixel ({x}, {y}) channel {c}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn transpose_matches_the_definition() {
        for (w, h) in SIZES {
            let columns: Vec<u32> = (0..(w * h) as u32).collect();
            let mut out = vec![0u64; w * h];
            transpose_columns(&columns, (w, h), &mut out, |v| u64::from(v) + 1);
            for y in 0..h {
                for x in 0..w {
                    assert_eq!(
                        out[y * w + x],
                        u64::from(columns[x * h + y]) + 1,
                        "{w} x {h}"
                    );
                }
            }
        }
    }

    #[test]
    fn an_8x8_byte_transpose_swaps_rows_and_columns() {
        let m: [u64; 8] =
            std::array::from_fn(|i| u64::from_le_bytes(std::array::from_fn(|j| (i * 8 + j) as u8)));
        let t = transpose_8x8(m);
        for (i, word) in t.iter().enumerate() {
            assert_eq!(
                word.to_le_bytes(),
                std::array::from_fn(|j| (j * 8 + i) as u8)
            );
        }
    }
}
