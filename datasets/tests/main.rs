//! Round trips through the writer and reader, and the errors a damaged file gives.

mod import;

use std::collections::BTreeMap;
use std::path::Path;

use depthgen_datasets::image::{PngLevel, encode_png_rgb};
use depthgen_datasets::writer::{CameraFrame, Transform};
use depthgen_datasets::{
    BackgroundCommits, ChunkCompression, DatasetError, DepthStorage, DroneState, Imu, Labels,
    Motors, SequenceReader, SequenceWriter, UnsyncedFile, WriterOptions,
};
use depthgen_deploy::PinholeCamera;

const W: u32 = 33;
const H: u32 = 17;

fn state(k: usize) -> DroneState {
    DroneState {
        p: [k as f64, 0.5, 1.0],
        v: [1.0, 0.0, -0.25],
        q: [1.0, 0.0, 0.0, 0.0],
        w: [0.0, 0.1, 0.0],
        p_ref: [k as f64, 0.5, 1.0],
        v_ref: [1.0, 0.0, 0.0],
        yaw_ref: 0.3,
        camera_clearance_m: 2.0 - k as f64 * 0.1,
        segment: k as u32 / 3,
    }
}

fn labels(k: usize) -> Labels {
    Labels {
        grid_m: (0..28).map(|i| 0.5 + i as f32 * 0.25 + k as f32).collect(),
        grid_rows: 4,
        grid_cols: 7,
        d_m: 1.5,
        ttc_s: k.is_multiple_of(2).then_some(0.75),
        c: 0.2,
        pitch_rad: -0.1,
        forward_speed_mps: 2.0,
        box_px: [10.0, 5.0, 20.0, 9.0],
        grid_valid: None,
    }
}

fn image(k: usize) -> (Vec<u8>, Vec<f32>) {
    let rgb = (0..W * H * 3)
        .map(|i| (i as usize * 7 + k * 13) as u8)
        .collect();
    let depth = (0..W * H)
        .map(|i| {
            if i % 11 == 0 {
                f32::INFINITY
            } else {
                0.5 + i as f32 * 0.01 + k as f32
            }
        })
        .collect();
    (rgb, depth)
}

fn write_sequence(path: &Path, frames: usize, compression: ChunkCompression) {
    write_sequence_with(path, frames, compression, DepthStorage::Coded);
}

fn write_sequence_with(
    path: &Path,
    frames: usize,
    compression: ChunkCompression,
    depth: DepthStorage,
) {
    let options = WriterOptions {
        compression,
        compression_level: 0,
        chunk_size: 1 << 16,
        depth,
    };
    write_sequence_opts(path, frames, &options);
}

fn write_sequence_opts(path: &Path, frames: usize, options: &WriterOptions) {
    let camera = PinholeCamera::from_fovy(W, H, 60.0);
    let mut writer = SequenceWriter::create(path, options).unwrap();
    let tf = Transform {
        translation: [0.1, 0.0, 0.0],
        rotation: [0.5, -0.5, 0.5, -0.5],
    };
    let mut png = Vec::new();
    for k in 0..frames {
        let t = k as u64 * 16_666_667;
        writer
            .write_imu(
                t,
                &Imu {
                    accel: [0.0, 0.0, 9.81],
                    gyro: [k as f64, 0.0, 0.0],
                },
            )
            .unwrap();
        writer
            .write_motors(
                t,
                &Motors {
                    command_krpm: [7.0; 4],
                    rotor_krpm: [7.1; 4],
                    thrust_n: [3.2; 4],
                },
            )
            .unwrap();
        let (rgb, depth) = image(k);
        encode_png_rgb(&rgb, W, H, PngLevel::Fast, &mut png).unwrap();
        let s = state(k);
        let l = labels(k);
        writer
            .write_camera_frame(&CameraFrame {
                time_ns: t,
                png: &png,
                depth: &depth,
                camera: &camera,
                state: &s,
                labels: &l,
                world_from_body: tf,
                body_from_camera: tf,
            })
            .unwrap();
    }
    writer
        .finish("test", BTreeMap::from([("seed".into(), "7".into())]))
        .unwrap();
}

#[test]
fn frames_round_trip_in_order_and_by_random_access() {
    let cases = [
        (ChunkCompression::Zstd, DepthStorage::Coded),
        (ChunkCompression::Lz4, DepthStorage::Coded),
        (ChunkCompression::None, DepthStorage::Coded),
        (ChunkCompression::Zstd, DepthStorage::Raw32),
    ];
    for (compression, storage) in cases {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("seq-00000.mcap");
        write_sequence_with(&path, 40, compression, storage);
        assert!(!dir.path().join("seq-00000.mcap.tmp").exists());
        let mut reader = SequenceReader::open(&path).unwrap();
        assert_eq!(reader.len(), 40);
        for k in [39, 0, 17, 18, 3] {
            let frame = reader.frame(k).unwrap();
            let (rgb, depth) = image(k);
            assert_eq!(frame.rgb, rgb);
            assert_eq!(reader.image(k).unwrap(), (W, H, rgb.clone()));
            let bits = |d: &[f32]| d.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&frame.depth), bits(&depth), "{storage:?}");
            assert_eq!(frame.state, state(k));
            assert_eq!(frame.labels, labels(k));
            assert_eq!(frame.time_ns, k as u64 * 16_666_667);
        }
        let sequential: Vec<_> = reader.frames().map(|f| f.unwrap().index).collect();
        assert_eq!(sequential, (0..40).collect::<Vec<_>>());
        assert_eq!(reader.imu().unwrap().len(), 40);
        assert_eq!(reader.imu().unwrap()[5].1.gyro[0], 5.0);
        assert_eq!(reader.motors().unwrap()[0].1.rotor_krpm, [7.1; 4]);
        assert_eq!(
            reader.camera().unwrap(),
            PinholeCamera::from_fovy(W, H, 60.0)
        );
        assert_eq!(reader.metadata("test").unwrap().unwrap()["seed"], "7");
        let per_frame = match storage {
            DepthStorage::Coded => 10,
            DepthStorage::Raw32 => 9,
        };
        assert_eq!(SequenceReader::verify(&path).unwrap(), 40 * per_frame);
        assert!(matches!(
            reader.frame(40),
            Err(DatasetError::FrameOutOfRange { .. })
        ));
    }
}

#[test]
fn negative_zstd_levels_reach_zstd() {
    // mcap takes the level as a u32 and casts it back to i32 for zstd: a fast level must
    // arrive as itself (a clamp to 0 would give zstd's default 3, smaller than level 1).
    let dir = tempfile::tempdir().unwrap();
    let size_at = |level: i32| {
        let path = dir.path().join(format!("seq-{}.mcap", level + 10));
        let options = WriterOptions {
            compression_level: level,
            ..WriterOptions::default()
        };
        write_sequence_opts(&path, 40, &options);
        let mut reader = SequenceReader::open(&path).unwrap();
        assert_eq!(reader.frame(17).unwrap().rgb, image(17).0, "level {level}");
        std::fs::metadata(&path).unwrap().len()
    };
    let (fast, one, three) = (size_at(-5), size_at(1), size_at(3));
    assert!(fast > one, "level -5 gave {fast} bytes, level 1 {one}");
    assert!(one > three, "level 1 gave {one} bytes, level 3 {three}");
}

#[test]
fn levels_outside_the_compressors_range_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq-00000.mcap");
    for (compression, level) in [
        (ChunkCompression::Lz4, -1),
        (ChunkCompression::Zstd, 20),
        (ChunkCompression::Zstd, -8),
    ] {
        let options = WriterOptions {
            compression,
            compression_level: level,
            ..WriterOptions::default()
        };
        let e = SequenceWriter::create(&path, &options)
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("compression level {level}")), "{e}");
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
}

#[test]
fn the_hash_taken_while_writing_is_the_files() {
    let dir = tempfile::tempdir().unwrap();
    for compression in [ChunkCompression::Zstd, ChunkCompression::None] {
        let path = dir.path().join("seq-00000.mcap");
        let mut writer = SequenceWriter::create(
            &path,
            &WriterOptions {
                compression,
                chunk_size: 1 << 16,
                ..WriterOptions::default()
            },
        )
        .unwrap();
        // Several chunks' worth, so chunks are written out while the file grows.
        for k in 0..400 {
            let imu = Imu {
                accel: [k as f64, 0.0, 9.81],
                gyro: [0.0; 3],
            };
            writer.write_imu(k * 1_000_000, &imu).unwrap();
        }
        let file = writer.finish_unsynced("test", BTreeMap::new()).unwrap();
        let bytes = std::fs::read(file.tmp_path()).unwrap();
        assert_eq!(file.bytes(), bytes.len() as u64);
        assert_eq!(file.sha256(), depthgen_datasets::fsio::sha256_hex(&bytes));
        let path = file.commit().unwrap();
        let reader = SequenceReader::open(&path).unwrap();
        assert_eq!(reader.imu().unwrap().len(), 400);
        assert_eq!(reader.imu().unwrap()[399].1.accel[0], 399.0);
    }
}

#[test]
fn the_depth_preview_is_16_bit_millimetres_foxglove_reads() {
    use foxglove::messages::RawImage;
    use prost::Message as _;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq-00000.mcap");
    write_sequence(&path, 3, ChunkCompression::Zstd);
    let reader = SequenceReader::open(&path).unwrap();
    let previews = reader.raw_messages("/camera/depth").unwrap();
    assert_eq!(previews.len(), 3);
    let msg = RawImage::decode(previews[2].1.as_slice()).unwrap();
    assert_eq!(
        (msg.encoding.as_str(), msg.width, msg.height),
        ("16UC1", W, H)
    );
    assert_eq!(msg.step, W * 2);
    let (_, depth) = image(2);
    for (i, d) in depth.iter().enumerate() {
        let mm = u16::from_le_bytes([msg.data[2 * i], msg.data[2 * i + 1]]);
        // 0 is no return; otherwise the nearest millimetre.
        let expected = if d.is_finite() {
            (d * 1e3).round() as u16
        } else {
            0
        };
        assert_eq!(mm, expected, "pixel {i}");
    }
    let exact = reader.raw_messages("/camera/depth_exact").unwrap();
    let msg = RawImage::decode(exact[0].1.as_slice()).unwrap();
    assert_eq!(msg.encoding, depthgen_datasets::depth_codec::ENCODING);
    assert_eq!(msg.data.len(), (W * H * 4) as usize);
}

#[test]
fn truncated_file_is_reported_by_name() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq-00003.mcap");
    write_sequence(&path, 10, ChunkCompression::Zstd);
    let bytes = std::fs::read(&path).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 10] {
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let e = SequenceReader::open(&path).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("seq-00003.mcap") && msg.contains("corrupt"),
            "{msg}"
        );
    }
}

#[test]
fn flipped_byte_inside_a_chunk_fails_verification() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq-00004.mcap");
    write_sequence(&path, 10, ChunkCompression::None);
    let mut bytes = std::fs::read(&path).unwrap();
    // Inside the first chunk's records (after magic and header), where the summary does not look.
    let at = 400;
    bytes[at] ^= 0x55;
    std::fs::write(&path, &bytes).unwrap();
    let verified = SequenceReader::verify(&path);
    assert!(verified.is_err(), "a flipped byte went unnoticed");
    assert!(verified.unwrap_err().to_string().contains("seq-00004.mcap"));
}

#[test]
fn dropped_writer_leaves_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("seq-00000.mcap");
    {
        let _writer = writer_with_one_sample(&path);
        assert!(dir.path().join("seq-00000.mcap.tmp").exists());
    }
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
}

/// A writer at `path` holding one IMU sample.
fn writer_with_one_sample(path: &Path) -> SequenceWriter {
    let mut writer = SequenceWriter::create(path, &WriterOptions::default()).unwrap();
    writer
        .write_imu(
            0,
            &Imu {
                accel: [0.0; 3],
                gyro: [0.0; 3],
            },
        )
        .unwrap();
    writer
}

/// A writer with one IMU sample, finished but not yet committed.
fn unsynced(path: &Path) -> UnsyncedFile {
    writer_with_one_sample(path)
        .finish_unsynced("test", BTreeMap::new())
        .unwrap()
}

#[test]
fn background_commits_put_whole_files_in_place_and_report_failures() {
    let dir = tempfile::tempdir().unwrap();
    // More files than the queue holds: the pushes past it wait for the commit thread.
    let names: Vec<String> = (0..40).map(|i| format!("seq-{i:05}.mcap")).collect();
    let commits = BackgroundCommits::start();
    for name in &names {
        let file = unsynced(&dir.path().join(name));
        // Until the commit, the bytes are only under the temporary name.
        assert!(file.tmp_path().exists() && !file.path().exists());
        commits.push(file);
    }
    commits.finish().unwrap();
    let mut left: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    left.sort();
    assert_eq!(left, names);
    for name in &names {
        let reader = SequenceReader::open(&dir.path().join(name)).unwrap();
        assert!(reader.metadata("test").unwrap().is_some(), "{name}");
    }

    // A file that cannot be renamed into place (its folder is gone) is an error naming it;
    // the files after it are dropped, their temporaries removed.
    let gone = dir.path().join("gone");
    std::fs::create_dir(&gone).unwrap();
    let doomed = unsynced(&gone.join("seq-00000.mcap"));
    let later = unsynced(&dir.path().join("seq-00099.mcap"));
    let later_tmp = later.tmp_path().to_path_buf();
    std::fs::rename(&gone, dir.path().join("moved")).unwrap();
    let commits = BackgroundCommits::start();
    commits.push(doomed);
    commits.push(later);
    let error = commits.finish().unwrap_err().to_string();
    assert!(error.contains("seq-00000.mcap"), "{error}");
    assert!(!later_tmp.exists() && !dir.path().join("seq-00099.mcap").exists());

    // Dropped uncommitted: nothing is left behind.
    let dropped = unsynced(&dir.path().join("seq-00077.mcap"));
    let tmp = dropped.tmp_path().to_path_buf();
    drop(dropped);
    assert!(!tmp.exists() && !dir.path().join("seq-00077.mcap").exists());
}

/// A link planted at a temporary name (or at the target) is never written through: the write
/// lands in the folder, the file the link points at keeps its bytes.
#[test]
fn atomic_writes_never_follow_a_planted_link() {
    use depthgen_datasets::fsio::{copy_atomic, temp_path, write_atomic};
    use std::os::unix::fs::symlink;
    let dir = tempfile::tempdir().unwrap();
    let victim = dir.path().join("victim.txt");
    std::fs::write(&victim, b"precious").unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();

    let target = out.join("fly.json");
    symlink(&victim, temp_path(&target)).unwrap();
    write_atomic(&target, b"{}").unwrap();
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    assert_eq!(std::fs::read(&target).unwrap(), b"{}");
    assert!(!temp_path(&target).exists() && std::fs::symlink_metadata(temp_path(&target)).is_err());

    // A link at the target itself is replaced, not followed.
    let linked = out.join("manifest.json");
    symlink(&victim, &linked).unwrap();
    write_atomic(&linked, b"new").unwrap();
    assert!(
        !std::fs::symlink_metadata(&linked)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");

    // The copy path (augment, merge) the same way.
    let copied = out.join("seq-00000.mcap");
    symlink(&victim, temp_path(&copied)).unwrap();
    copy_atomic(&target, &copied).unwrap();
    assert_eq!(std::fs::read(&copied).unwrap(), b"{}");
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");

    // A folder in the way of the temporary is an error naming the target, nothing is written.
    let blocked = out.join("blocked.json");
    std::fs::create_dir(temp_path(&blocked)).unwrap();
    let e = write_atomic(&blocked, b"x").unwrap_err().to_string();
    assert!(e.contains("blocked.json"), "{e}");
    assert!(!blocked.exists());
}
