//! The importers on small files of every format written here: pixels, transposes, depth units,
//! splits and labels against `deploy::collision` on the same depth; bad input; resume.

use std::path::{Path, PathBuf};

use depthgen_datasets::import::folders::{FolderSource, Layout, RgbdOptions};
use depthgen_datasets::import::nyu::{NyuDepth, NyuLabeled};
use depthgen_datasets::import::testdata::{
    LabeledFrames, write_depth_png, write_fast_depth_h5, write_labeled_mat, write_rgb_image,
    write_v5_mat, write_v7_mat,
};
use depthgen_datasets::import::{Crop, FrameSource, ImportSettings, NYU_CAMERA, import};
use depthgen_datasets::{Manifest, SequenceReader, Split};
use depthgen_deploy::CollisionModel;
use depthgen_deploy::collision::{GRID_COLS, GRID_ROWS};

const W: usize = 28;
const H: usize = 20;

/// Distinct values per pixel, channel and frame, so a wrong transpose cannot pass.
fn rgb_of(i: usize, w: usize, h: usize) -> Vec<u8> {
    (0..w * h * 3)
        .map(|k| {
            let (p, c) = (k / 3, k % 3);
            let (y, x) = (p / w, p % w);
            (x * 3 + y * 11 + c * 80 + i * 17) as u8
        })
        .collect()
}

fn depth_of(i: usize, w: usize, h: usize) -> Vec<f32> {
    (0..w * h)
        .map(|p| 0.4 + (p % w) as f32 * 0.05 + (p / w) as f32 * 0.1 + i as f32 * 0.25)
        .collect()
}

/// Raw depth: the filled depth with Kinect holes (0) on a diagonal pattern.
fn raw_of(i: usize, w: usize, h: usize) -> Vec<f32> {
    depth_of(i, w, h)
        .into_iter()
        .enumerate()
        .map(|(p, d)| if (p + i).is_multiple_of(5) { 0.0 } else { d })
        .collect()
}

/// Sensor units to metres, 0 (no return) as +inf: what every importer must produce.
fn metres(units: &[u16], scale_m: f64) -> Vec<f32> {
    units
        .iter()
        .map(|&v| {
            if v == 0 {
                f32::INFINITY
            } else {
                (f64::from(v) * scale_m) as f32
            }
        })
        .collect()
}

/// Depth in metres with Kinect holes (0) as +inf.
fn holes_as_inf(depth: Vec<f32>) -> Vec<f32> {
    depth
        .into_iter()
        .map(|d| if d == 0.0 { f32::INFINITY } else { d })
        .collect()
}

fn labeled(n: usize, scenes: &[&str], (w, h): (usize, usize)) -> LabeledFrames {
    LabeledFrames {
        width: w,
        height: h,
        rgb: (0..n).map(|i| rgb_of(i, w, h)).collect(),
        depths: (0..n).map(|i| depth_of(i, w, h)).collect(),
        raw_depths: (0..n).map(|i| raw_of(i, w, h)).collect(),
        scenes: (0..n)
            .map(|i| scenes[i % scenes.len()].to_string())
            .collect(),
    }
}

/// A labeled set of 6 frames in scenes a, b, c (a and b train, c test) and its splits.mat.
fn nyu_files(dir: &Path, compressed: bool) -> (PathBuf, PathBuf) {
    let mat = dir.join("nyu_depth_v2_labeled.mat");
    let frames = labeled(6, &["kitchen_0001", "office_0002", "bedroom_0003"], (W, H));
    write_labeled_mat(&mat, &frames, compressed).unwrap();
    let splits = dir.join("splits.mat");
    // 1-based: frames 1, 4 (kitchen), 2, 5 (office) train; 3, 6 (bedroom) test.
    write_v5_mat(
        &splits,
        &[
            ("trainNdxs", &[1.0, 2.0, 4.0, 5.0]),
            ("testNdxs", &[3.0, 6.0]),
        ],
    )
    .unwrap();
    (mat, splits)
}

fn no_val() -> ImportSettings {
    ImportSettings {
        val_fraction: 0.0,
        ..ImportSettings::default()
    }
}

fn quiet(_: u64) {}

/// One imported frame with its scene, split and the camera of its calibration topic.
struct Imported {
    scene: String,
    split: Split,
    frame: depthgen_datasets::Frame,
    camera: depthgen_deploy::PinholeCamera,
}

/// Every frame of `dir`, sequence by sequence.
fn frames_of(dir: &Path) -> Vec<Imported> {
    let manifest = Manifest::read(&dir.join("manifest.json")).unwrap();
    let mut out = Vec::new();
    for s in &manifest.sequences {
        let import = s.record.import.as_ref().expect("an import record");
        let mut reader = s.open_verified(dir).unwrap();
        let camera = reader.camera().unwrap();
        assert_eq!(
            camera, manifest.camera,
            "calibration topic = manifest camera"
        );
        for k in 0..reader.len() {
            out.push(Imported {
                scene: import.scene.clone(),
                split: s.split,
                frame: reader.frame(k).unwrap(),
                camera,
            });
        }
    }
    out
}

/// The labels `deploy::collision` gives on `depth`, checked field by field.
fn check_labels(
    frame: &depthgen_datasets::Frame,
    camera: &depthgen_deploy::PinholeCamera,
    depth: &[f32],
    speed: f64,
    pitch: f64,
) {
    let model = CollisionModel::default();
    let d = model.min_distance(depth, camera, pitch);
    let mut grid = [0f32; GRID_ROWS * GRID_COLS];
    model.coarse_grid(depth, camera.width as usize, &mut grid);
    let l = &frame.labels;
    assert_eq!(l.grid_m, grid.to_vec());
    assert_eq!(l.d_m, d);
    assert!((l.forward_speed_mps - speed).abs() < 1e-12);
    assert!((l.pitch_rad - pitch).abs() < 1e-12);
    let ttc = d / speed;
    assert!((l.ttc_s.unwrap() - ttc).abs() < 1e-12);
    assert!((l.c - model.collision_probability(ttc)).abs() < 1e-12);
    assert_eq!(l.box_px, model.corridor_box(camera, d, pitch));
}

#[test]
fn the_labeled_set_imports_pixel_for_pixel_with_its_split_and_labels() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, splits) = nyu_files(dir.path(), true);
    let source = NyuLabeled::open(&mat, &splits, NyuDepth::Raw).unwrap();
    assert_eq!(source.len(), 6);
    let out = dir.path().join("out");
    let settings = ImportSettings {
        forward_speed_mps: 2.0,
        pitch_deg: -5.0,
        ..no_val()
    };
    let summary = import(&source, &settings, &out, false, &quiet).unwrap();
    let m = &summary.manifest;
    assert_eq!(m.sequences.len(), 3, "one sequence per scene");
    assert_eq!(m.splits.train.len(), 2);
    assert_eq!(m.splits.test.len(), 1);
    assert_eq!(
        (m.camera.fx, m.camera.fy, m.camera.cx, m.camera.cy),
        (NYU_CAMERA.fx, NYU_CAMERA.fy, NYU_CAMERA.cx, NYU_CAMERA.cy)
    );
    let names: Vec<Vec<String>> = m
        .sequences
        .iter()
        .map(|s| s.record.import.as_ref().unwrap().frames.clone())
        .collect();
    assert_eq!(
        names,
        [
            vec!["nyu_depth_v2_labeled.mat#1", "nyu_depth_v2_labeled.mat#4"],
            vec!["nyu_depth_v2_labeled.mat#2", "nyu_depth_v2_labeled.mat#5"],
            vec!["nyu_depth_v2_labeled.mat#3", "nyu_depth_v2_labeled.mat#6"],
        ]
    );
    let sources = &m.sequences[0].record.import.as_ref().unwrap().sources;
    assert_eq!(sources[0].name, "nyu_depth_v2_labeled.mat");
    assert_eq!(
        sources[0].sha256,
        depthgen_datasets::fsio::sha256_file(&mat).unwrap()
    );
    let frames = frames_of(&out);
    // Frame order: kitchen 1, 4; office 2, 5; bedroom 3, 6 (0-based 0, 3, 1, 4, 2, 5).
    for (
        Imported {
            scene,
            split,
            frame,
            camera,
        },
        i,
    ) in frames.iter().zip([0, 3, 1, 4, 2, 5])
    {
        assert_eq!(
            scene,
            ["kitchen_0001", "office_0002", "bedroom_0003"][i % 3]
        );
        assert_eq!(
            *split,
            if i % 3 == 2 {
                Split::Test
            } else {
                Split::Train
            }
        );
        assert_eq!((frame.width, frame.height), (W as u32, H as u32));
        assert_eq!(
            frame.rgb,
            rgb_of(i, W, H),
            "RGB of frame {i} transposed to H x W x 3"
        );
        let expected = holes_as_inf(raw_of(i, W, H));
        assert_eq!(
            frame.depth, expected,
            "raw depth of frame {i}: 0 becomes +inf"
        );
        check_labels(frame, camera, &expected, 2.0, (-5f64).to_radians());
        let valid = frame.labels.grid_valid.as_ref().unwrap();
        assert!(valid.iter().all(|&v| v), "every cell holds measured pixels");
    }
    let reader = SequenceReader::open(&out.join(&m.sequences[0].file)).unwrap();
    let cal = reader.camera().unwrap();
    assert_eq!((cal.fx, cal.cy), (NYU_CAMERA.fx, NYU_CAMERA.cy));
    let stamps = reader.frame_times_ns();
    assert_eq!(stamps, vec![0, 1_000_000_000]);

    // The filled depth, uncompressed storage: the same frames from `depths`.
    let plain = dir.path().join("plain");
    std::fs::create_dir_all(&plain).unwrap();
    let (mat, splits) = nyu_files(&plain, false);
    let filled = NyuLabeled::open(&mat, &splits, NyuDepth::Filled).unwrap();
    let out2 = dir.path().join("filled");
    import(&filled, &no_val(), &out2, false, &quiet).unwrap();
    let frames = frames_of(&out2);
    assert_eq!(frames[1].frame.depth, depth_of(3, W, H));
}

#[test]
fn double_precision_depths_import_like_single() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, splits) = nyu_files(dir.path(), false);
    {
        // MATLAB saves `double` arrays as f64: the same metres must come out.
        let f = hdf5::File::open_rw(&mat).unwrap();
        f.unlink("rawDepths").unwrap();
        let mut columns = vec![0f64; 6 * W * H];
        for i in 0..6 {
            let raw = raw_of(i, W, H);
            for y in 0..H {
                for x in 0..W {
                    columns[(i * W + x) * H + y] = f64::from(raw[y * W + x]);
                }
            }
        }
        f.new_dataset::<f64>()
            .shape([6, W, H])
            .create("rawDepths")
            .unwrap()
            .write_raw(&columns)
            .unwrap();
    }
    let source = NyuLabeled::open(&mat, &splits, NyuDepth::Raw).unwrap();
    assert_eq!(
        source.frame(4).unwrap().depth,
        holes_as_inf(raw_of(4, W, H))
    );
    // MATLAB's default save format compresses each variable: the same split comes out.
    let v7 = dir.path().join("splits-v7.mat");
    write_v7_mat(
        &v7,
        &[
            ("trainNdxs", &[1.0, 2.0, 4.0, 5.0]),
            ("testNdxs", &[3.0, 6.0]),
        ],
    )
    .unwrap();
    let zipped = NyuLabeled::open(&mat, &v7, NyuDepth::Raw).unwrap();
    assert_eq!(zipped.scenes(), source.scenes());
    assert_eq!(zipped.scenes().len(), 3);
}

#[test]
fn crops_cut_nyu_frames_and_move_the_principal_point() {
    let dir = tempfile::tempdir().unwrap();
    let mat = dir.path().join("nyu_depth_v2_labeled.mat");
    write_labeled_mat(&mat, &labeled(1, &["a"], (640, 480)), true).unwrap();
    let splits = dir.path().join("splits.mat");
    write_v5_mat(&splits, &[("trainNdxs", &[1.0]), ("testNdxs", &[])]).unwrap();
    let source = NyuLabeled::open(&mat, &splits, NyuDepth::Filled).unwrap();
    let out = dir.path().join("eigen");
    let settings = ImportSettings {
        crop: Crop::Eigen,
        ..no_val()
    };
    let m = import(&source, &settings, &out, false, &quiet)
        .unwrap()
        .manifest;
    assert_eq!((m.camera.width, m.camera.height), (560, 426));
    assert!((m.camera.cx - (NYU_CAMERA.cx - 41.0)).abs() < 1e-12);
    let frames = frames_of(&out);
    let Imported { frame, camera, .. } = &frames[0];
    let (rgb, depth) = (rgb_of(0, 640, 480), depth_of(0, 640, 480));
    for (y, x) in [(0, 0), (425, 559), (100, 300)] {
        let (sy, sx) = (y + 45, x + 41);
        assert_eq!(frame.depth[y * 560 + x], depth[sy * 640 + sx]);
        assert_eq!(
            frame.rgb[(y * 560 + x) * 3..][..3],
            rgb[(sy * 640 + sx) * 3..][..3]
        );
    }
    check_labels(frame, camera, &frame.depth, 1.0, 0.0);
}

#[test]
fn a_bad_labeled_set_is_refused_naming_the_file_and_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, splits) = nyu_files(dir.path(), false);
    // A .mat without rawDepths.
    let other = dir.path().join("other.mat");
    {
        let f = hdf5::File::create(&other).unwrap();
        f.new_dataset::<u8>()
            .shape([2, 3, 4, 5])
            .create("images")
            .unwrap();
    }
    let e = NyuLabeled::open(&other, &splits, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(e.contains("other.mat") && e.contains("rawDepths"), "{e}");
    // Not HDF5 at all.
    let text = dir.path().join("notes.mat");
    std::fs::write(&text, "hello").unwrap();
    let e = NyuLabeled::open(&text, &splits, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(e.contains("notes.mat") && e.contains("HDF5"), "{e}");
    // Depth of another size than the images.
    let bad = dir.path().join("bad.mat");
    let mut frames = labeled(2, &["a"], (W, H));
    write_labeled_mat(&bad, &frames, false).unwrap();
    {
        let f = hdf5::File::open_rw(&bad).unwrap();
        f.unlink("rawDepths").unwrap();
        f.new_dataset::<f32>()
            .shape([2, W + 1, H])
            .create("rawDepths")
            .unwrap();
    }
    let e = NyuLabeled::open(&bad, &splits, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("bad.mat") && e.contains("rawDepths") && e.contains("shape"),
        "{e}"
    );
    // A split index outside the file, and a frame in both lists.
    frames.scenes = vec!["a".into(); 2];
    let out_of_range = dir.path().join("range.mat");
    write_v5_mat(
        &out_of_range,
        &[("trainNdxs", &[1.0, 7.0]), ("testNdxs", &[2.0])],
    )
    .unwrap();
    let e = NyuLabeled::open(&mat, &out_of_range, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("range.mat") && e.contains("trainNdxs") && e.contains('7'),
        "{e}"
    );
    let both = dir.path().join("both.mat");
    write_v5_mat(&both, &[("trainNdxs", &[1.0, 2.0]), ("testNdxs", &[2.0])]).unwrap();
    let e = NyuLabeled::open(&mat, &both, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(e.contains("both.mat") && e.contains("frame 2"), "{e}");
    let no_test = dir.path().join("nosplit.mat");
    write_v5_mat(&no_test, &[("trainNdxs", &[1.0])]).unwrap();
    let e = NyuLabeled::open(&mat, &no_test, NyuDepth::Raw)
        .unwrap_err()
        .to_string();
    assert!(e.contains("nosplit.mat") && e.contains("testNdxs"), "{e}");
}

/// A BTS folder: sync/<scene>/rgb_N.jpg + sync_depth_N.png (mm).
fn bts_folder(root: &Path) -> Vec<(String, Vec<u8>, Vec<u16>)> {
    let mut frames = Vec::new();
    for (s, scene) in ["sync/kitchen_0001", "sync/office_0002"].iter().enumerate() {
        let dir = root.join(scene);
        std::fs::create_dir_all(&dir).unwrap();
        for k in 0..2 {
            let i = s * 2 + k;
            let rgb = rgb_of(i, 640, 480);
            let mm: Vec<u16> = raw_of(i, 640, 480)
                .iter()
                .map(|d| (d * 1000.0).round() as u16)
                .collect();
            let name = format!("{:05}", k * 3);
            write_rgb_image(&dir.join(format!("rgb_{name}.jpg")), (640, 480), &rgb).unwrap();
            write_depth_png(&dir.join(format!("sync_depth_{name}.png")), (640, 480), &mm).unwrap();
            frames.push((format!("{scene}/rgb_{name}.jpg"), rgb, mm));
        }
    }
    frames
}

#[test]
fn bts_folders_import_with_millimetre_depth_and_jpeg_rgb() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("bts");
    let written = bts_folder(&root);
    let source = FolderSource::open(&root, Layout::Bts, None, None).unwrap();
    assert_eq!(source.scenes().len(), 2);
    let out = dir.path().join("out");
    import(&source, &no_val(), &out, false, &quiet).unwrap();
    let frames = frames_of(&out);
    assert_eq!(frames.len(), 4);
    for (
        Imported {
            scene,
            split,
            frame,
            camera,
        },
        (name, _, mm),
    ) in frames.iter().zip(&written)
    {
        assert!(name.starts_with(scene.as_str()), "{name} in scene {scene}");
        assert_eq!(*split, Split::Train);
        let jpeg = image::open(root.join(name)).unwrap().to_rgb8().into_raw();
        assert_eq!(frame.rgb, jpeg, "the decoded JPEG, pixel for pixel");
        let metres = metres(mm, 0.001);
        assert_eq!(frame.depth, metres);
        check_labels(frame, camera, &metres, 1.0, 0.0);
    }
    // A depth map without its RGB partner is named.
    std::fs::remove_file(root.join("sync/office_0002/rgb_00003.jpg")).unwrap();
    let e = FolderSource::open(&root, Layout::Bts, None, None)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("sync_depth_00003.png") && e.contains("rgb_00003"),
        "{e}"
    );
}

#[test]
fn fast_depth_h5_frames_import_with_their_folder_split() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("nyudepthv2");
    for (folder, i) in [("train/kitchen_0001", 0), ("val/official", 1)] {
        std::fs::create_dir_all(root.join(folder)).unwrap();
        write_fast_depth_h5(
            &root.join(folder).join("00001.h5"),
            (W, H),
            &rgb_of(i, W, H),
            &raw_of(i, W, H),
        )
        .unwrap();
    }
    let source = FolderSource::open(&root, Layout::FastDepth, None, None).unwrap();
    let out = dir.path().join("out");
    let m = import(&source, &no_val(), &out, false, &quiet)
        .unwrap()
        .manifest;
    assert_eq!(m.splits.train.len(), 1);
    assert_eq!(
        m.splits.test.len(),
        1,
        "fast-depth's val/ is NYU's test set"
    );
    let frames = frames_of(&out);
    for (Imported { frame, .. }, i) in frames.iter().zip([0, 1]) {
        assert_eq!(frame.rgb, rgb_of(i, W, H), "(3, H, W) planes interleaved");
        let expected = holes_as_inf(raw_of(i, W, H));
        assert_eq!(frame.depth, expected);
    }
    // A frame file without `depth`.
    let broken = root.join("train/kitchen_0001/00002.h5");
    hdf5::File::create(&broken)
        .unwrap()
        .new_dataset::<u8>()
        .shape([3, H, W])
        .create("rgb")
        .unwrap();
    let source = FolderSource::open(&root, Layout::FastDepth, None, None).unwrap();
    let out = dir.path().join("broken");
    let e = import(&source, &no_val(), &out, false, &quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("00002.h5") && e.contains("depth"), "{e}");
    assert!(!out.join("manifest.json").exists(), "nothing half-written");
    let leftovers: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    std::fs::remove_file(&broken).unwrap();

    // Silent casts are refused by name: float RGB in 0..1, integer millimetre depth.
    let odd = root.join("train/kitchen_0001/00003.h5");
    let write_odd = |rgb_float: bool| {
        let f = hdf5::File::create(&odd).unwrap();
        if rgb_float {
            let planes = vec![0.5f32; 3 * W * H];
            let d = f
                .new_dataset::<f32>()
                .shape([3, H, W])
                .create("rgb")
                .unwrap();
            d.write_raw(&planes).unwrap();
            let depth = f
                .new_dataset::<f32>()
                .shape([H, W])
                .create("depth")
                .unwrap();
            depth.write_raw(&vec![2.0f32; W * H]).unwrap();
        } else {
            let d = f
                .new_dataset::<u8>()
                .shape([3, H, W])
                .create("rgb")
                .unwrap();
            d.write_raw(&vec![90u8; 3 * W * H]).unwrap();
            let depth = f
                .new_dataset::<i16>()
                .shape([H, W])
                .create("depth")
                .unwrap();
            depth.write_raw(&vec![2000i16; W * H]).unwrap();
        }
    };
    for (rgb_float, what) in [(true, "`rgb`"), (false, "`depth`")] {
        write_odd(rgb_float);
        let source = FolderSource::open(&root, Layout::FastDepth, None, None).unwrap();
        let e = import(&source, &no_val(), &dir.path().join("odd"), false, &quiet)
            .unwrap_err()
            .to_string();
        assert!(e.contains("00003.h5") && e.contains(what), "{e}");
    }
    // A frame declaring 60000 x 60000 pixels (chunked, nothing stored) is refused before any
    // allocation of that size.
    {
        let f = hdf5::File::create(&odd).unwrap();
        f.new_dataset::<u8>()
            .chunk([1, 64, 64])
            .shape([3, 60_000, 60_000])
            .create("rgb")
            .unwrap();
        f.new_dataset::<f32>()
            .chunk([64, 64])
            .shape([60_000, 60_000])
            .create("depth")
            .unwrap();
    }
    let source = FolderSource::open(&root, Layout::FastDepth, None, None).unwrap();
    let e = import(&source, &no_val(), &dir.path().join("huge"), false, &quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("00003.h5") && e.contains("60000 x 60000"), "{e}");
}

fn rgbd_options() -> RgbdOptions {
    RgbdOptions {
        depth_scale_m: 0.0002,
        fx: 300.0,
        fy: 310.0,
        cx: 14.5,
        cy: 9.5,
    }
}

#[test]
fn generic_rgbd_folders_pair_by_name_with_their_scale_and_intrinsics() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("capture");
    std::fs::create_dir_all(root.join("rgb")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let mut raw = Vec::new();
    for (k, name) in ["a", "b"].iter().enumerate() {
        let units: Vec<u16> = (0..W * H)
            .map(|p| ((p * 37 + k * 5) % 60000) as u16)
            .collect();
        write_rgb_image(
            &root.join(format!("rgb/{name}.png")),
            (W, H),
            &rgb_of(k, W, H),
        )
        .unwrap();
        write_depth_png(&root.join(format!("depth/{name}.png")), (W, H), &units).unwrap();
        raw.push(units);
    }
    let source =
        FolderSource::open(&root, Layout::Rgbd, Some(Split::Test), Some(rgbd_options())).unwrap();
    let out = dir.path().join("out");
    let m = import(&source, &no_val(), &out, false, &quiet)
        .unwrap()
        .manifest;
    assert_eq!(
        (m.camera.fx, m.camera.fy, m.camera.cx, m.camera.cy),
        (300.0, 310.0, 14.5, 9.5)
    );
    assert_eq!(m.splits.test, vec![0]);
    let frames = frames_of(&out);
    for (k, Imported { frame, camera, .. }) in frames.iter().enumerate() {
        assert_eq!(frame.rgb, rgb_of(k, W, H));
        let metres = metres(&raw[k], 0.0002);
        assert_eq!(frame.depth, metres);
        check_labels(frame, camera, &metres, 1.0, 0.0);
    }
    // Crops are NYU's only.
    let settings = ImportSettings {
        crop: Crop::Eigen,
        ..no_val()
    };
    let e = import(&source, &settings, &dir.path().join("c"), false, &quiet)
        .unwrap_err()
        .to_string();
    assert!(e.contains("--crop"), "{e}");
    // A depth map of another size than its RGB image.
    write_depth_png(&root.join("depth/b.png"), (W - 1, H), &vec![1; (W - 1) * H]).unwrap();
    let source = FolderSource::open(&root, Layout::Rgbd, None, Some(rgbd_options()));
    let e = match source {
        Err(e) => e.to_string(),
        Ok(s) => import(&s, &no_val(), &dir.path().join("d"), false, &quiet)
            .unwrap_err()
            .to_string(),
    };
    assert!(e.contains("b.png") && e.contains("27 x 20"), "{e}");
    // An RGB image without a depth partner.
    write_rgb_image(&root.join("rgb/c.png"), (W, H), &rgb_of(2, W, H)).unwrap();
    let e = FolderSource::open(&root, Layout::Rgbd, None, Some(rgbd_options()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("c.png") && e.contains("depth/c.png"), "{e}");
}

#[test]
fn an_interrupted_import_resumes_and_other_settings_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let (mat, splits) = nyu_files(dir.path(), false);
    let source = NyuLabeled::open(&mat, &splits, NyuDepth::Raw).unwrap();
    let out = dir.path().join("out");
    let first = import(&source, &no_val(), &out, false, &quiet).unwrap();
    assert_eq!(first.reused, 0);
    let bytes = std::fs::read(out.join("seq-00001.mcap")).unwrap();
    std::fs::remove_file(out.join("seq-00002.mcap")).unwrap();
    let again = import(&source, &no_val(), &out, false, &quiet).unwrap();
    assert_eq!(again.reused, 2);
    assert_eq!(
        again.manifest, first.manifest,
        "the same dataset, byte for byte in the manifest"
    );
    assert_eq!(std::fs::read(out.join("seq-00001.mcap")).unwrap(), bytes);
    let faster = ImportSettings {
        forward_speed_mps: 3.0,
        ..no_val()
    };
    let e = import(&source, &faster, &out, false, &quiet)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("forward_speed_mps") && e.contains("--force"),
        "{e}"
    );
    let forced = import(&source, &faster, &out, true, &quiet).unwrap();
    assert_eq!(forced.reused, 0);
    // Deterministic: a fresh import of the same source gives the same bytes.
    let out2 = dir.path().join("out2");
    import(&source, &faster, &out2, false, &quiet).unwrap();
    for s in &forced.manifest.sequences {
        assert_eq!(
            std::fs::read(out.join(&s.file)).unwrap(),
            std::fs::read(out2.join(&s.file)).unwrap()
        );
    }
}

#[test]
fn two_images_of_one_name_are_refused_naming_both() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("capture");
    std::fs::create_dir_all(root.join("rgb")).unwrap();
    std::fs::create_dir_all(root.join("depth")).unwrap();
    let units = vec![1000u16; W * H];
    write_rgb_image(&root.join("rgb/a.png"), (W, H), &rgb_of(0, W, H)).unwrap();
    std::fs::copy(root.join("rgb/a.png"), root.join("rgb/a.jpg")).unwrap();
    write_depth_png(&root.join("depth/a.png"), (W, H), &units).unwrap();
    let e = match FolderSource::open(&root, Layout::Rgbd, None, Some(rgbd_options())) {
        Err(e) => e.to_string(),
        Ok(source) => import(&source, &no_val(), &dir.path().join("out"), false, &quiet)
            .unwrap_err()
            .to_string(),
    };
    assert!(e.contains("a.png") && e.contains("a.jpg"), "{e}");
    assert!(!dir.path().join("out/manifest.json").exists());
}
