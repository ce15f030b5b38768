//! Property harness over the importers: a fast-depth `.h5` and a NYU labeled `.mat` whose
//! datasets are removed, replaced by ones of another type or shape (huge declared sizes in
//! unwritten chunks included) or given attributes, and a `splits.mat` of hostile indices. Each open and frame read
//! must give a named error or a frame of the declared size, never a panic or an allocation from
//! a declared size. 32 cases per importer in the default suite; `fuzz_long` runs 1024.

use std::path::Path;

use depthgen_datasets::import::FrameSource;
use depthgen_datasets::import::folders::{FolderSource, Layout};
use depthgen_datasets::import::nyu::{NyuDepth, NyuLabeled};
use depthgen_datasets::import::testdata::{
    LabeledFrames, synthetic_frame, write_fast_depth_h5, write_labeled_mat, write_v5_mat,
};
use proptest::prelude::*;

/// The element types a replaced dataset can hold.
#[derive(Debug, Clone, Copy)]
enum Dtype {
    U8,
    U16,
    I16,
    F32,
    F64,
}

/// A dataset's replacement: its type and shape; `unwritten` leaves its chunks unwritten, so a
/// declared shape of billions of elements costs a few bytes of file.
#[derive(Debug, Clone)]
struct Replacement {
    dtype: Dtype,
    shape: Vec<usize>,
    unwritten: bool,
}

/// One edit of a dataset named `0`-th, `1`-st, ... of the importer's list: removed, replaced,
/// or given an attribute (MATLAB's own names among others).
#[derive(Debug, Clone)]
enum DatasetEdit {
    Remove(usize),
    Replace(usize, Replacement),
    Attribute(usize, &'static str, Replacement),
}

fn dtype() -> impl Strategy<Value = Dtype> {
    prop_oneof![
        Just(Dtype::U8),
        Just(Dtype::U16),
        Just(Dtype::I16),
        Just(Dtype::F32),
        Just(Dtype::F64),
    ]
}

/// Shapes near the real ones (small sides, zero sides, the wrong rank) and huge declared ones.
fn shape() -> impl Strategy<Value = (Vec<usize>, bool)> {
    let side = prop_oneof![Just(0usize), Just(1), Just(3), 1usize..9];
    let huge = prop_oneof![Just(60_000usize), Just(1 << 30), Just(usize::MAX >> 34)];
    prop_oneof![
        3 => prop::collection::vec(side, 1..5).prop_map(|s| (s, false)),
        1 => (prop::collection::vec(1usize..9, 1..4), huge, any::<usize>()).prop_map(
            |(mut s, big, at)| {
                let i = at % (s.len() + 1);
                s.insert(i, big);
                (s, true)
            }
        ),
    ]
}

fn dataset_edits() -> impl Strategy<Value = Vec<DatasetEdit>> {
    prop::collection::vec(
        prop_oneof![
            1 => any::<usize>().prop_map(DatasetEdit::Remove),
            4 => (any::<usize>(), dtype(), shape()).prop_map(|(i, dtype, (shape, unwritten))| {
                DatasetEdit::Replace(i, Replacement { dtype, shape, unwritten })
            }),
            1 => (
                any::<usize>(),
                prop::sample::select(&["MATLAB_class", "MATLAB_int_decode", "H5PATH", "units"][..]),
                dtype(),
                prop::collection::vec(0usize..4, 0..3),
            )
                .prop_map(|(i, name, dtype, shape)| {
                    DatasetEdit::Attribute(i, name, Replacement { dtype, shape, unwritten: false })
                }),
        ],
        0..3,
    )
}

/// Runs `$body` with the type `$t` standing for `$dtype`'s element type.
macro_rules! with_dtype {
    ($dtype:expr, $t:ident => $body:expr) => {
        match $dtype {
            Dtype::U8 => {
                type $t = u8;
                $body
            }
            Dtype::U16 => {
                type $t = u16;
                $body
            }
            Dtype::I16 => {
                type $t = i16;
                $body
            }
            Dtype::F32 => {
                type $t = f32;
                $body
            }
            Dtype::F64 => {
                type $t = f64;
                $body
            }
        }
    };
}

/// `n` values 0, 1, ..., 99, 0, ... of `T`.
fn ramp<T: From<u8>>(n: usize) -> Vec<T> {
    (0..n).map(|i| T::from((i % 100) as u8)).collect()
}

/// Writes `r` as dataset `name` of `file` (filled with a ramp unless unwritten).
fn write_replacement(file: &hdf5::File, name: &str, r: &Replacement) -> hdf5::Result<()> {
    let n: usize = r.shape.iter().product();
    with_dtype!(r.dtype, T => {
        let builder = file.new_dataset::<T>();
        let ds = match r.unwritten {
            true => {
                let chunk: Vec<usize> = r.shape.iter().map(|&d| d.clamp(1, 4)).collect();
                builder.chunk(chunk).shape(r.shape.clone()).create(name)?
            }
            false => builder.shape(r.shape.clone()).create(name)?,
        };
        if !r.unwritten && n > 0 {
            ds.write_raw(&ramp::<T>(n))?;
        }
    });
    Ok(())
}

/// Writes `r` as attribute `name` of the dataset `ds`.
fn write_attribute(ds: &hdf5::Dataset, name: &str, r: &Replacement) -> hdf5::Result<()> {
    let n: usize = r.shape.iter().product();
    with_dtype!(r.dtype, T => {
        let attr = ds.new_attr::<T>().shape(r.shape.clone()).create(name)?;
        if n > 0 {
            attr.write_raw(&ramp::<T>(n))?;
        }
    });
    Ok(())
}

/// Applies `edits` to the datasets `names` of the HDF5 file at `path`; false when HDF5 itself
/// refuses to write the edit (a shape it cannot hold), so the case is skipped.
fn edit_h5(path: &Path, names: &[&str], edits: &[DatasetEdit]) -> bool {
    let Ok(file) = hdf5::File::with_options()
        .with_fapl(|p| p.file_locking(false))
        .open_rw(path)
    else {
        return false;
    };
    for edit in edits {
        let (i, replacement) = match edit {
            DatasetEdit::Remove(i) => (*i, None),
            DatasetEdit::Replace(i, r) => (*i, Some(r)),
            DatasetEdit::Attribute(i, attr, r) => {
                let Ok(ds) = file.dataset(names[i % names.len()]) else {
                    return false;
                };
                if ds.attr(attr).is_ok() && ds.delete_attr(attr).is_err() {
                    return false;
                }
                if write_attribute(&ds, attr, r).is_err() {
                    return false;
                }
                continue;
            }
        };
        let name = names[i % names.len()];
        if file.link_exists(name) && file.unlink(name).is_err() {
            return false;
        }
        if let Some(r) = replacement
            && write_replacement(&file, name, r).is_err()
        {
            return false;
        }
    }
    true
}

/// An accepted frame holds exactly its declared pixels, RGB and depth.
fn check_frame(width: usize, height: usize, rgb: &[u8], depth: &[f32]) -> Result<(), String> {
    let pixels = width * height;
    if pixels == 0 || rgb.len() != 3 * pixels || depth.len() != pixels {
        return Err(format!(
            "a {width} x {height} frame with {} RGB bytes and {} depths",
            rgb.len(),
            depth.len()
        ));
    }
    if depth.iter().any(|d| d.is_nan() || *d < 0.0) {
        return Err("a depth that is NaN or negative".into());
    }
    Ok(())
}

fn fast_depth_property(dir: &Path, edits: &[DatasetEdit]) -> Result<(), TestCaseError> {
    let (w, h) = (8, 6);
    let (rgb, depth) = synthetic_frame(w, h, 1, false);
    let path = dir.join("00001.h5");
    write_fast_depth_h5(&path, (w, h), &rgb, &depth).unwrap();
    prop_assume!(edit_h5(&path, &["rgb", "depth"], edits));
    match FolderSource::open(dir, Layout::FastDepth, None, None) {
        Ok(source) => {
            for &i in source.scenes().iter().flat_map(|s| &s.frames) {
                if let Ok((f, _)) = source.read(i) {
                    prop_assert_eq!(check_frame(f.width, f.height, &f.rgb, &f.depth), Ok(()));
                }
            }
        }
        Err(e) => {
            let message = e.to_string();
            prop_assert!(message.contains("00001.h5"), "{}", message);
        }
    }
    Ok(())
}

/// Index values a `splits.mat` can hold: in and out of range, fractional, not finite.
fn split_index() -> impl Strategy<Value = f64> {
    prop_oneof![
        4 => (1u32..=4).prop_map(f64::from),
        1 => prop_oneof![
            Just(0.0),
            Just(-1.0),
            Just(5.0),
            Just(1.5),
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(1e300),
            Just(4_294_967_297.0),
        ],
    ]
}

fn labeled_set(dir: &Path) -> std::path::PathBuf {
    let (w, h, n) = (8, 6, 4);
    let frames: Vec<(Vec<u8>, Vec<f32>)> =
        (0..n).map(|i| synthetic_frame(w, h, i, false)).collect();
    let set = LabeledFrames {
        width: w,
        height: h,
        rgb: frames.iter().map(|f| f.0.clone()).collect(),
        depths: frames.iter().map(|f| f.1.clone()).collect(),
        raw_depths: (0..n).map(|i| synthetic_frame(w, h, i, true).1).collect(),
        scenes: (0..n).map(|i| format!("room_{}", i / 2)).collect(),
    };
    let mat = dir.join("nyu_depth_v2_labeled.mat");
    write_labeled_mat(&mat, &set, false).unwrap();
    mat
}

fn nyu_property(
    dir: &Path,
    edits: &[DatasetEdit],
    (train, test): (&[f64], &[f64]),
) -> Result<(), TestCaseError> {
    let mat = labeled_set(dir);
    let names = ["images", "depths", "rawDepths", "scenes"];
    prop_assume!(edit_h5(&mat, &names, edits));
    let splits = dir.join("splits.mat");
    write_v5_mat(&splits, &[("trainNdxs", train), ("testNdxs", test)]).unwrap();
    match NyuLabeled::open(&mat, &splits, NyuDepth::Raw) {
        Ok(source) => {
            prop_assert!(source.len() <= depthgen_datasets::import::nyu::MAX_FRAMES);
            for i in 0..source.len() {
                if let Ok(f) = source.frame(i) {
                    prop_assert_eq!(check_frame(f.width, f.height, &f.rgb, &f.depth), Ok(()));
                }
            }
        }
        Err(e) => {
            let message = e.to_string();
            prop_assert!(
                message.contains("nyu_depth_v2_labeled.mat") || message.contains("splits.mat"),
                "{}",
                message
            );
        }
    }
    Ok(())
}

macro_rules! harness {
    ($cases:expr, $($attr:meta)?) => {
        proptest! {
            #![proptest_config(ProptestConfig { cases: $cases, failure_persistence: None, ..ProptestConfig::default() })]

            $(#[$attr])?
            #[test]
            fn fast_depth_files(e in dataset_edits()) {
                let dir = tempfile::tempdir().unwrap();
                fast_depth_property(dir.path(), &e)?;
            }

            $(#[$attr])?
            #[test]
            fn nyu_labeled_files(
                e in dataset_edits(),
                train in prop::collection::vec(split_index(), 0..4),
                test in prop::collection::vec(split_index(), 0..3),
            ) {
                let dir = tempfile::tempdir().unwrap();
                nyu_property(dir.path(), &e, (&train, &test))?;
            }
        }
    };
}

mod fuzz_short {
    use super::*;
    harness!(32,);
}

mod fuzz_long {
    use super::*;
    harness!(
        1024,
        ignore = "long fuzz run: cargo test --test cli fuzz_long -- --ignored"
    );
}
