//! Folder layouts of RGB-D frames:
//! - BTS (`sync_depth_NNNNN.png`, uint16 millimetres, beside `rgb_NNNNN.jpg`, one folder per
//!   scene, as BTS's NYU extraction writes them);
//! - fast-depth (one `.h5` per frame with `rgb` (3, H, W) uint8 and `depth` (H, W) metres);
//! - generic: `rgb/NAME.{png,jpg}` with `depth/NAME.png` (16-bit), a depth scale and intrinsics.
//!
//! A scene is a folder (its path relative to the input). The split comes from `--split`, or from
//! a path component named `train` / `test` (fast-depth's `val` folder is NYU's official test set,
//! so it imports as test), or is train.

use std::path::{Path, PathBuf};

use depthgen_deploy::PinholeCamera;
use ndarray::{Ix2, Ix3};

use super::{FrameSource, NYU_CAMERA, RgbdFrame, Scene, SourceFile, sensor_depth, source_file};
use crate::fsio::file_name;
use crate::{DatasetError, Split};

/// The layout of a folder import.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    Bts,
    FastDepth,
    Rgbd,
}

impl Layout {
    fn name(self) -> &'static str {
        match self {
            Self::Bts => "bts",
            Self::FastDepth => "fast-depth",
            Self::Rgbd => "rgbd",
        }
    }
}

/// Settings of a generic RGB-D folder.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RgbdOptions {
    /// Metres per depth-PNG unit (0.001 for millimetres).
    pub depth_scale_m: f64,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl RgbdOptions {
    fn validate(&self, input: &Path) -> Result<(), DatasetError> {
        let ok = [self.depth_scale_m, self.fx, self.fy]
            .iter()
            .all(|v| v.is_finite() && *v > 0.0)
            && self.cx.is_finite()
            && self.cy.is_finite();
        if ok {
            Ok(())
        } else {
            Err(DatasetError::invalid(
                input,
                format!(
                    "depth scale {} m and intrinsics fx {} fy {} cx {} cy {}: expected a positive scale and focal lengths, finite principal point",
                    self.depth_scale_m, self.fx, self.fy, self.cx, self.cy
                ),
            ))
        }
    }
}

/// The files of one frame.
#[derive(Debug, Clone)]
struct FrameFiles {
    rgb: PathBuf,
    /// The depth PNG; None for fast-depth (both in `rgb`'s .h5).
    depth: Option<PathBuf>,
}

/// A folder of frames opened for import.
#[derive(Debug)]
pub struct FolderSource {
    root: PathBuf,
    layout: Layout,
    rgbd: Option<RgbdOptions>,
    frames: Vec<FrameFiles>,
    scenes: Vec<Scene>,
    camera: PinholeCamera,
}

fn err(path: &Path, what: impl Into<String>) -> DatasetError {
    DatasetError::invalid(path, what)
}

fn io(path: &Path, source: std::io::Error) -> DatasetError {
    DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Sub-folders of `dir` (not following links, hidden ones skipped), sorted, and its files.
fn list(dir: &Path) -> Result<(Vec<PathBuf>, Vec<PathBuf>), DatasetError> {
    let mut dirs = Vec::new();
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| io(dir, e))? {
        let entry = entry.map_err(|e| io(dir, e))?;
        if entry.file_name().to_string_lossy().starts_with('.') {
            continue;
        }
        let kind = entry.file_type().map_err(|e| io(&entry.path(), e))?;
        if kind.is_dir() {
            dirs.push(entry.path());
        } else if kind.is_file() {
            files.push(entry.path());
        }
    }
    dirs.sort();
    files.sort();
    Ok((dirs, files))
}

/// Folders under `root` (itself included) to a depth of 6, sorted, each with its files.
fn walk(root: &Path) -> Result<Vec<(PathBuf, Vec<PathBuf>)>, DatasetError> {
    let mut out = Vec::new();
    let mut stack = vec![(root.to_path_buf(), 0)];
    while let Some((dir, depth)) = stack.pop() {
        let (dirs, files) = list(&dir)?;
        out.push((dir, files));
        if depth < 6 {
            stack.extend(dirs.into_iter().rev().map(|d| (d, depth + 1)));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// The split a folder's path implies in `layout`, if any.
fn split_of_path(layout: Layout, relative: &Path) -> Option<Split> {
    relative.components().find_map(
        |c| match (layout, c.as_os_str().to_string_lossy().as_ref()) {
            (_, "train") => Some(Split::Train),
            (_, "test") => Some(Split::Test),
            (Layout::FastDepth, "val") => Some(Split::Test),
            _ => None,
        },
    )
}

fn relative_name(root: &Path, path: &Path) -> String {
    let rel = path.strip_prefix(root).unwrap_or(path);
    let name = rel.to_string_lossy().replace('\\', "/");
    if name.is_empty() { ".".into() } else { name }
}

/// The BTS frames of one folder: `rgb_X.jpg` (or .png) with `sync_depth_X.png`.
fn bts_frames(files: &[PathBuf]) -> Result<Vec<FrameFiles>, DatasetError> {
    let names: std::collections::BTreeSet<String> = files.iter().map(|f| file_name(f)).collect();
    let mut out = Vec::new();
    for f in files {
        let name = file_name(f);
        if let Some(stem) = name
            .strip_prefix("rgb_")
            .and_then(|n| n.strip_suffix(".jpg").or_else(|| n.strip_suffix(".png")))
        {
            let depth = format!("sync_depth_{stem}.png");
            if !names.contains(&depth) {
                return Err(err(
                    f,
                    format!("no depth partner {depth} beside it (BTS layout)"),
                ));
            }
            out.push(FrameFiles {
                rgb: f.clone(),
                depth: Some(f.with_file_name(depth)),
            });
        } else if let Some(stem) = name
            .strip_prefix("sync_depth_")
            .and_then(|n| n.strip_suffix(".png"))
            && !names.contains(&format!("rgb_{stem}.jpg"))
            && !names.contains(&format!("rgb_{stem}.png"))
        {
            return Err(err(
                f,
                format!("no RGB partner rgb_{stem}.jpg beside it (BTS layout)"),
            ));
        }
    }
    Ok(out)
}

fn stem(p: &Path) -> String {
    p.file_stem()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn is_image(p: &Path) -> bool {
    p.extension().is_some_and(|e| {
        let e = e.to_string_lossy().to_ascii_lowercase();
        e == "png" || e == "jpg" || e == "jpeg"
    })
}

/// Refuses two images of one name (`a.png` beside `a.jpg`): which frame is meant is unknown.
fn one_image_per_stem(images: &[PathBuf]) -> Result<(), DatasetError> {
    let mut seen: std::collections::HashMap<String, &PathBuf> = std::collections::HashMap::new();
    for b in images {
        if let Some(a) = seen.insert(stem(b), b) {
            return Err(err(
                a,
                format!(
                    "{} is the same frame by name: keep one of the two",
                    b.display()
                ),
            ));
        }
    }
    Ok(())
}

/// The generic frames of a scene folder with `rgb/` and `depth/`, paired by file stem.
fn rgbd_frames(scene: &Path) -> Result<Vec<FrameFiles>, DatasetError> {
    let (_, rgb) = list(&scene.join("rgb"))?;
    let (_, depth) = list(&scene.join("depth"))?;
    let rgb: Vec<PathBuf> = rgb.into_iter().filter(|p| is_image(p)).collect();
    let depth: Vec<PathBuf> = depth.into_iter().filter(|p| is_image(p)).collect();
    one_image_per_stem(&rgb)?;
    one_image_per_stem(&depth)?;
    let mut out = Vec::new();
    for r in &rgb {
        let s = stem(r);
        let Some(d) = depth.iter().find(|d| stem(d) == s) else {
            return Err(err(
                r,
                format!(
                    "no depth partner depth/{s}.png for it (generic RGB-D layout: rgb/ and depth/ paired by name)"
                ),
            ));
        };
        out.push(FrameFiles {
            rgb: r.clone(),
            depth: Some(d.clone()),
        });
    }
    if let Some(d) = depth
        .iter()
        .find(|d| !rgb.iter().any(|r| stem(r) == stem(d)))
    {
        return Err(err(
            d,
            format!(
                "no RGB partner rgb/{}.png or .jpg for it (generic RGB-D layout)",
                stem(d)
            ),
        ));
    }
    Ok(out)
}

/// Every folder under `root` with frames of `layout`, as scenes (in walk order) over one list of
/// frames; `split` overrides the split every scene gets.
fn scenes_of(
    root: &Path,
    layout: Layout,
    split: Option<Split>,
) -> Result<(Vec<FrameFiles>, Vec<Scene>), DatasetError> {
    let mut frames = Vec::new();
    let mut scenes = Vec::new();
    for (dir, files) in walk(root)? {
        let found = match layout {
            Layout::Bts => bts_frames(&files)?,
            Layout::FastDepth => files
                .iter()
                .filter(|f| f.extension().is_some_and(|e| e == "h5"))
                .map(|f| FrameFiles {
                    rgb: f.clone(),
                    depth: None,
                })
                .collect(),
            Layout::Rgbd if dir.join("rgb").is_dir() || dir.join("depth").is_dir() => {
                rgbd_frames(&dir)?
            }
            Layout::Rgbd => Vec::new(),
        };
        if found.is_empty() {
            continue;
        }
        let rel = dir.strip_prefix(root).unwrap_or(&dir).to_path_buf();
        let start = frames.len();
        frames.extend(found);
        scenes.push(Scene {
            name: relative_name(root, &dir),
            split: split
                .or_else(|| split_of_path(layout, &rel))
                .unwrap_or(Split::Train),
            frames: (start..frames.len()).collect(),
        });
    }
    Ok((frames, scenes))
}

impl FolderSource {
    /// Opens `root` in `layout`; `split` overrides the split every scene gets; `rgbd` holds the
    /// generic layout's scale and intrinsics (required for it, ignored otherwise).
    pub fn open(
        root: &Path,
        layout: Layout,
        split: Option<Split>,
        rgbd: Option<RgbdOptions>,
    ) -> Result<Self, DatasetError> {
        if !root.is_dir() {
            return Err(err(root, "no such folder"));
        }
        if layout == Layout::Rgbd {
            rgbd.ok_or_else(|| {
                err(
                    root,
                    "the generic layout needs a depth scale and intrinsics",
                )
            })?
            .validate(root)?;
        }
        let (frames, scenes) = scenes_of(root, layout, split)?;
        if frames.is_empty() {
            let expected = match layout {
                Layout::Bts => "rgb_NNNNN.jpg with sync_depth_NNNNN.png",
                Layout::FastDepth => ".h5 files with `rgb` and `depth`",
                Layout::Rgbd => "rgb/ and depth/ folders",
            };
            return Err(err(root, format!("no frames found (expected {expected})")));
        }
        let mut source = Self {
            root: root.to_path_buf(),
            layout,
            rgbd,
            frames,
            scenes,
            camera: NYU_CAMERA,
        };
        // The frame size comes from the first frame; every other must match it.
        let (first, _) = source.read(0)?;
        source.camera = match rgbd {
            Some(o) if layout == Layout::Rgbd => PinholeCamera {
                width: first.width as u32,
                height: first.height as u32,
                fx: o.fx,
                fy: o.fy,
                cx: o.cx,
                cy: o.cy,
            },
            _ => PinholeCamera {
                width: first.width as u32,
                height: first.height as u32,
                ..NYU_CAMERA
            },
        };
        Ok(source)
    }

    fn depth_scale_m(&self) -> f64 {
        match self.layout {
            Layout::Rgbd => self.rgbd.map_or(0.001, |o| o.depth_scale_m),
            _ => 0.001,
        }
    }

    fn read_png_frame(
        &self,
        files: &FrameFiles,
        depth_path: &Path,
    ) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError> {
        let rgb_bytes = std::fs::read(&files.rgb).map_err(|e| io(&files.rgb, e))?;
        let depth_bytes = std::fs::read(depth_path).map_err(|e| io(depth_path, e))?;
        let rgb = image::load_from_memory(&rgb_bytes)
            .map_err(|e| err(&files.rgb, format!("not a readable RGB image: {e}")))?
            .to_rgb8();
        let depth_image = image::load_from_memory(&depth_bytes)
            .map_err(|e| err(depth_path, format!("not a readable PNG: {e}")))?;
        let image::DynamicImage::ImageLuma16(depth_image) = depth_image else {
            return Err(err(
                depth_path,
                format!(
                    "{:?} pixels: expected a 16-bit single-channel depth PNG",
                    depth_image.color()
                ),
            ));
        };
        if rgb.dimensions() != depth_image.dimensions() {
            return Err(err(
                depth_path,
                format!(
                    "{} x {} depth beside a {} x {} RGB image {}",
                    depth_image.width(),
                    depth_image.height(),
                    rgb.width(),
                    rgb.height(),
                    files.rgb.display()
                ),
            ));
        }
        let scale = self.depth_scale_m();
        let depth = depth_image
            .as_raw()
            .iter()
            .map(|&v| sensor_depth((f64::from(v) * scale) as f32))
            .collect();
        let frame = RgbdFrame {
            width: rgb.width() as usize,
            height: rgb.height() as usize,
            rgb: rgb.into_raw(),
            depth,
            motion: None,
        };
        let sources = vec![
            source_file(relative_name(&self.root, &files.rgb), &rgb_bytes),
            source_file(relative_name(&self.root, depth_path), &depth_bytes),
        ];
        Ok((frame, sources))
    }

    fn read_h5_frame(&self, path: &Path) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError> {
        let bytes = std::fs::read(path).map_err(|e| io(path, e))?;
        let file = super::nyu::open_unlocked(path).map_err(|_| {
            err(
                path,
                "not an HDF5 file (fast-depth layout: one .h5 per frame)",
            )
        })?;
        let rgb = file
            .dataset("rgb")
            .map_err(|_| err(path, "no dataset `rgb` (3, H, W) uint8 (fast-depth layout)"))?;
        let depth = file
            .dataset("depth")
            .map_err(|_| err(path, "no dataset `depth` (H, W) metres (fast-depth layout)"))?;
        let &[3, h, w] = rgb.shape().as_slice() else {
            return Err(err(
                path,
                format!("`rgb` has shape {:?}, expected (3, H, W)", rgb.shape()),
            ));
        };
        if depth.shape() != [h, w] {
            return Err(err(
                path,
                format!(
                    "`depth` has shape {:?}, expected [{h}, {w}] like `rgb`",
                    depth.shape()
                ),
            ));
        }
        super::check_frame_size(path, "`rgb`", (w, h))?;
        check_fast_depth_types(path, &rgb, &depth)?;
        let planes = rgb
            .read::<u8, Ix3>()
            .map_err(|e| err(path, format!("`rgb`: expected uint8 pixels: {e}")))?;
        let planes = planes.as_standard_layout();
        let planes = planes.as_slice().expect("standard layout");
        let mut pixels = vec![0u8; w * h * 3];
        for c in 0..3 {
            for (i, &v) in planes[c * w * h..(c + 1) * w * h].iter().enumerate() {
                pixels[i * 3 + c] = v;
            }
        }
        let d = depth
            .read::<f32, Ix2>()
            .map_err(|e| err(path, format!("`depth`: expected metres: {e}")))?;
        let d = d.as_standard_layout();
        let frame = RgbdFrame {
            width: w,
            height: h,
            rgb: pixels,
            depth: d
                .as_slice()
                .expect("standard layout")
                .iter()
                .map(|&v| sensor_depth(v))
                .collect(),
            motion: None,
        };
        Ok((
            frame,
            vec![source_file(relative_name(&self.root, path), &bytes)],
        ))
    }
}

impl FrameSource for FolderSource {
    fn format(&self) -> &'static str {
        self.layout.name()
    }

    fn camera(&self) -> PinholeCamera {
        self.camera
    }

    fn croppable(&self) -> bool {
        self.layout != Layout::Rgbd && (self.camera.width, self.camera.height) == (640, 480)
    }

    fn scenes(&self) -> &[Scene] {
        &self.scenes
    }

    fn read(&self, frame: usize) -> Result<(RgbdFrame, Vec<SourceFile>), DatasetError> {
        let files = &self.frames[frame];
        match &files.depth {
            Some(depth) => self.read_png_frame(files, depth),
            None => self.read_h5_frame(&files.rgb),
        }
    }

    fn frame_name(&self, frame: usize) -> String {
        relative_name(&self.root, &self.frames[frame].rgb)
    }

    fn identity(&self) -> serde_json::Value {
        serde_json::json!({ "layout": self.layout, "rgbd": self.rgbd })
    }
}

/// fast-depth's documented types: `rgb` uint8 (0..255), `depth` float metres. Anything else
/// (float RGB in 0..1, 16-bit RGB, integer millimetres) would be converted silently into wrong
/// data, so it is refused by name.
fn check_fast_depth_types(
    path: &Path,
    rgb: &hdf5::Dataset,
    depth: &hdf5::Dataset,
) -> Result<(), DatasetError> {
    use hdf5::types::{IntSize, TypeDescriptor};
    let rgb_type = rgb.dtype().and_then(|t| t.to_descriptor()).ok();
    if rgb_type != Some(TypeDescriptor::Unsigned(IntSize::U1)) {
        return Err(err(
            path,
            format!("`rgb` holds {rgb_type:?}: expected uint8 pixels (0..255)"),
        ));
    }
    let depth_type = depth.dtype().and_then(|t| t.to_descriptor()).ok();
    if !matches!(depth_type, Some(TypeDescriptor::Float(_))) {
        return Err(err(
            path,
            format!("`depth` holds {depth_type:?}: expected floating-point metres"),
        ));
    }
    Ok(())
}
