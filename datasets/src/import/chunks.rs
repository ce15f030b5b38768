//! Direct reads of a chunked HDF5 dataset, one index of its first axis at a time.
//!
//! `Dataset::read_slice` runs HDF5's filter pipeline (zlib) inside the library's global lock, so
//! parallel import threads inflated one frame at a time. Here only the raw chunk bytes are read
//! under the lock (`H5Dread_chunk`); inflating (libdeflate) and unshuffling run on the caller's
//! thread. Datasets outside this path (not chunked, other filters, big-endian data) return
//! `None` from [`ChunkedDataset::new`] and are read through HDF5 as before.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use hdf5::Dataset;
use hdf5::datatype::ByteOrder;
use hdf5::filters::Filter;

/// Where one chunk is and how it was filtered.
#[derive(Debug, Clone, Copy)]
struct ChunkEntry {
    /// Stored (filtered) size in bytes.
    size: usize,
    /// Bit k set: filter k of the pipeline was skipped for this chunk.
    filter_mask: u32,
}

/// The filter pipelines read here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pipeline {
    None,
    Deflate,
    ShuffleDeflate,
}

/// An inflated chunk and its offset in the dataset.
type CachedChunk = (Vec<u64>, Arc<Vec<u8>>);

/// A chunked dataset read by first-axis index, with the chunk last inflated kept for the next
/// index it also covers.
#[derive(Debug)]
pub(crate) struct ChunkedDataset {
    dataset: Dataset,
    dims: Vec<usize>,
    chunk: Vec<usize>,
    element: usize,
    pipeline: Pipeline,
    chunks: HashMap<Vec<u64>, ChunkEntry>,
    last: Mutex<Option<CachedChunk>>,
}

impl ChunkedDataset {
    /// The fast path for `dataset` with `element`-byte values, or `None` where HDF5 must read it.
    pub(crate) fn new(dataset: &Dataset, element: usize) -> Option<Self> {
        let dims = dataset.shape();
        let chunk = dataset.chunk()?;
        if dims.len() < 2 || chunk.len() != dims.len() || chunk.contains(&0) {
            return None;
        }
        let dtype = dataset.dtype().ok()?;
        if dtype.size() != element
            || (element > 1 && dtype.byte_order() != ByteOrder::LittleEndian)
            || cfg!(target_endian = "big")
        {
            return None;
        }
        let pipeline = match dataset.filters().as_slice() {
            [] => Pipeline::None,
            [Filter::Deflate(_)] => Pipeline::Deflate,
            [Filter::Shuffle, Filter::Deflate(_)] => Pipeline::ShuffleDeflate,
            _ => return None,
        };
        // A chunk is inflated whole; larger ones than this are left to HDF5's own chunk cache.
        const MAX_CHUNK_BYTES: usize = 256 << 20;
        if chunk.iter().try_fold(element, |n, &c| n.checked_mul(c))? > MAX_CHUNK_BYTES {
            return None;
        }
        let mut chunks = HashMap::new();
        for k in 0..dataset.num_chunks()? {
            let info = dataset.chunk_info(k)?;
            let size = usize::try_from(info.size).ok()?;
            chunks.insert(
                info.offset,
                ChunkEntry {
                    size,
                    filter_mask: info.filter_mask,
                },
            );
        }
        Some(Self {
            dataset: dataset.clone(),
            dims,
            chunk,
            element,
            pipeline,
            chunks,
            last: Mutex::new(None),
        })
    }

    /// The values at first-axis index `i`, C order over the other axes, as raw little-endian
    /// bytes; an error says what in the file was unexpected. Where one chunk holds exactly that
    /// slab (MATLAB's one chunk a frame), the inflated chunk itself is handed out, uncopied.
    pub(crate) fn read(&self, i: usize) -> Result<Arc<Vec<u8>>, String> {
        if i >= self.dims[0] {
            return Err(format!("index {i} beyond {} entries", self.dims[0]));
        }
        let rest = &self.dims[1..];
        let c_rest = &self.chunk[1..];
        if self.chunk[0] == 1 && c_rest == rest {
            let mut offset = vec![i as u64];
            offset.resize(self.dims.len(), 0);
            return self.chunk_bytes(&offset);
        }
        let n_rest: usize = rest.iter().product();
        let mut out = vec![0u8; n_rest * self.element];
        let first = (i - i % self.chunk[0]) as u64;
        // Every chunk of the slab: corners over the axes after the first.
        let mut corner = vec![0usize; rest.len()];
        loop {
            let mut offset = vec![first];
            offset.extend(corner.iter().map(|&c| c as u64));
            let data = self.chunk_bytes(&offset)?;
            self.copy_slab(&data, i - first as usize, &corner, &mut out);
            if !advance(&mut corner, c_rest, rest) {
                return Ok(Arc::new(out));
            }
        }
    }

    /// Copies the part of chunk `data` (at `corner` of the slab, row `within` of the first axis)
    /// that lies inside the dataset into the slab `out`.
    fn copy_slab(&self, data: &[u8], within: usize, corner: &[usize], out: &mut [u8]) {
        let rest = &self.dims[1..];
        let c_rest = &self.chunk[1..];
        let last = rest.len() - 1;
        let run = c_rest[last].min(rest[last] - corner[last]) * self.element;
        // The chunk's rows (all axes but the last) that lie inside the dataset.
        let rows: Vec<usize> = (0..last)
            .map(|a| c_rest[a].min(rest[a] - corner[a]))
            .collect();
        let (mut row, ones) = (vec![0usize; last], vec![1usize; last]);
        loop {
            let (mut src, mut dst) = (within, 0usize);
            for a in 0..last {
                src = src * c_rest[a] + row[a];
                dst = dst * rest[a] + corner[a] + row[a];
            }
            let src = src * c_rest[last] * self.element;
            let dst = (dst * rest[last] + corner[last]) * self.element;
            out[dst..dst + run].copy_from_slice(&data[src..src + run]);
            if !advance(&mut row, &ones, &rows) {
                return;
            }
        }
    }

    /// The unfiltered bytes of the chunk at `offset` (cached for the next first-axis index).
    fn chunk_bytes(&self, offset: &[u64]) -> Result<Arc<Vec<u8>>, String> {
        if let Ok(last) = self.last.lock()
            && let Some((at, data)) = last.as_ref()
            && at.as_slice() == offset
        {
            return Ok(Arc::clone(data));
        }
        let entry = self
            .chunks
            .get(offset)
            .ok_or_else(|| format!("no stored chunk at {offset:?}"))?;
        let (raw, mask) = self.read_raw(offset, entry)?;
        let expected = self.chunk.iter().product::<usize>() * self.element;
        let skipped = |k: u32| mask & (1 << k) != 0;
        let data = match self.pipeline {
            Pipeline::None => raw,
            Pipeline::Deflate if skipped(0) => raw,
            Pipeline::Deflate => inflate(&raw, expected)?,
            Pipeline::ShuffleDeflate => {
                let inflated = if skipped(1) {
                    raw
                } else {
                    inflate(&raw, expected)?
                };
                if skipped(0) {
                    inflated
                } else {
                    unshuffle(&inflated, self.element)
                }
            }
        };
        if data.len() != expected {
            return Err(format!(
                "chunk at {offset:?} holds {} bytes, expected {expected}",
                data.len()
            ));
        }
        let data = Arc::new(data);
        if let Ok(mut last) = self.last.lock() {
            *last = Some((offset.to_vec(), Arc::clone(&data)));
        }
        Ok(data)
    }

    /// The stored bytes of one chunk and its filter mask, read under HDF5's lock.
    fn read_raw(&self, offset: &[u64], entry: &ChunkEntry) -> Result<(Vec<u8>, u32), String> {
        let mut raw = vec![0u8; entry.size];
        let mut mask = entry.filter_mask;
        let offset: Vec<hdf5_sys::h5::hsize_t> = offset.to_vec();
        let status = hdf5::sync::sync(|| {
            // SAFETY: `offset` has one entry per dimension of the dataset and `raw` holds the
            // chunk's stored size as HDF5 reported it (H5Dget_chunk_info); HDF5 writes at most
            // that many bytes. The global lock is held as for every HDF5 call.
            #[allow(unsafe_code)]
            unsafe {
                hdf5_sys::h5d::H5Dread_chunk(
                    self.dataset.id(),
                    hdf5_sys::h5p::H5P_DEFAULT,
                    offset.as_ptr(),
                    &mut mask,
                    raw.as_mut_ptr().cast(),
                )
            }
        });
        if status < 0 {
            return Err(format!("reading the chunk at {offset:?} failed"));
        }
        Ok((raw, mask))
    }
}

/// Steps the multi-index `index` (last axis fastest) by `step` within `limit`; false once it
/// has wrapped round to all zeros.
fn advance(index: &mut [usize], step: &[usize], limit: &[usize]) -> bool {
    for axis in (0..index.len()).rev() {
        index[axis] += step[axis];
        if index[axis] < limit[axis] {
            return true;
        }
        index[axis] = 0;
    }
    false
}

/// zlib-wrapped deflate (HDF5's deflate filter, adler32 checked) into exactly `expected` bytes,
/// with libdeflate: whole-buffer inflation, about twice zlib's rate on image data.
fn inflate(raw: &[u8], expected: usize) -> Result<Vec<u8>, String> {
    let mut out = vec![0u8; expected];
    let n = libdeflater::Decompressor::new()
        .zlib_decompress(raw, &mut out)
        .map_err(|e| format!("deflate stream does not inflate: {e:?}"))?;
    out.truncate(n);
    Ok(out)
}

/// Undoes HDF5's shuffle filter: byte k of every element was stored in plane k.
fn unshuffle(data: &[u8], element: usize) -> Vec<u8> {
    let n = data.len() / element;
    let mut out = vec![0u8; data.len()];
    for (k, plane) in data.chunks_exact(n).take(element).enumerate() {
        for (j, &b) in plane.iter().enumerate() {
            out[j * element + k] = b;
        }
    }
    // Bytes past the last whole element are stored as they are.
    out[n * element..].copy_from_slice(&data[n * element..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{ArrayD, IxDyn, SliceInfoElem};

    /// Writes `values` as dataset `name` of shape `dims`, chunked `chunk`, with the filters asked.
    fn write<T: hdf5::H5Type + Copy>(
        file: &hdf5::File,
        name: &str,
        dims: &[usize],
        chunk: Option<&[usize]>,
        (shuffle, deflate): (bool, bool),
        values: &[T],
    ) -> Dataset {
        let mut builder = file.new_dataset::<T>();
        if let Some(c) = chunk {
            builder = builder.chunk(c.to_vec());
        }
        if shuffle {
            builder = builder.shuffle();
        }
        if deflate {
            builder = builder.deflate(4);
        }
        let ds = builder.shape(dims.to_vec()).create(name).unwrap();
        let array = ArrayD::from_shape_vec(IxDyn(dims), values.to_vec()).unwrap();
        ds.write(&array).unwrap();
        ds
    }

    /// What HDF5 itself reads at first-axis index `i`, as little-endian bytes.
    fn hdf5_slab<T: hdf5::H5Type + Copy>(
        ds: &Dataset,
        i: usize,
        bytes: fn(T) -> Vec<u8>,
    ) -> Vec<u8> {
        let mut sel = vec![SliceInfoElem::Index(i as isize)];
        sel.extend((1..ds.ndim()).map(|_| SliceInfoElem::Slice {
            start: 0,
            end: None,
            step: 1,
        }));
        let info = ndarray::SliceInfo::<Vec<SliceInfoElem>, IxDyn, IxDyn>::try_from(sel).unwrap();
        let slab: ArrayD<T> = ds.read_slice(info).unwrap();
        slab.as_standard_layout()
            .iter()
            .flat_map(|&v| bytes(v))
            .collect()
    }

    #[test]
    fn chunked_reads_match_hdf5_on_awkward_layouts() {
        let dir = tempfile::tempdir().unwrap();
        let file = hdf5::File::with_options()
            .with_fcpl(|p| p.userblock(512))
            .create(dir.path().join("t.h5"))
            .unwrap();
        let dims = [5usize, 3, 7, 6];
        let n: usize = dims.iter().product();
        let bytes: Vec<u8> = (0..n).map(|k| (k * 37 % 251) as u8).collect();
        let floats: Vec<f32> = (0..5 * 7 * 6).map(|k| k as f32 * 0.37 - 3.0).collect();
        // Chunks that span frames, cut the edges and mix the filter pipelines.
        let layouts: [(&[usize], (bool, bool)); 4] = [
            (&[1, 3, 7, 6], (false, true)),
            (&[2, 2, 4, 5], (true, true)),
            (&[3, 1, 7, 2], (false, false)),
            (&[5, 3, 3, 6], (true, true)),
        ];
        for (k, (chunk, filters)) in layouts.into_iter().enumerate() {
            let ds = write(
                &file,
                &format!("u8_{k}"),
                &dims,
                Some(chunk),
                filters,
                &bytes,
            );
            let fast = ChunkedDataset::new(&ds, 1).expect("a chunked layout of the fast path");
            for i in 0..dims[0] {
                assert_eq!(
                    fast.read(i).unwrap().as_slice(),
                    hdf5_slab(&ds, i, |v: u8| vec![v]),
                    "{chunk:?} frame {i}"
                );
            }
            let f_chunk = [chunk[0], chunk[2], chunk[3]];
            let ds = write(
                &file,
                &format!("f32_{k}"),
                &[5, 7, 6],
                Some(&f_chunk),
                filters,
                &floats,
            );
            let fast = ChunkedDataset::new(&ds, 4).unwrap();
            for i in (0..5).rev() {
                let expected = hdf5_slab(&ds, i, |v: f32| v.to_le_bytes().to_vec());
                assert_eq!(
                    fast.read(i).unwrap().as_slice(),
                    expected,
                    "{f_chunk:?} frame {i}"
                );
            }
            assert!(fast.read(5).is_err());
        }
        // Contiguous storage, another filter, a type of the wrong size: HDF5 reads those.
        let contiguous = write(
            &file,
            "contiguous",
            &[5, 7, 6],
            None,
            (false, false),
            &floats,
        );
        assert!(ChunkedDataset::new(&contiguous, 4).is_none());
        let wrong_size = write(
            &file,
            "f64",
            &[5, 7, 6],
            Some(&[1, 7, 6]),
            (false, true),
            &floats.iter().map(|&v| f64::from(v)).collect::<Vec<_>>(),
        );
        assert!(ChunkedDataset::new(&wrong_size, 4).is_none());
        let fletcher = file
            .new_dataset::<f32>()
            .chunk([1, 7, 6])
            .fletcher32()
            .shape([5, 7, 6])
            .create("fletcher")
            .unwrap();
        assert!(ChunkedDataset::new(&fletcher, 4).is_none());
    }

    #[test]
    fn a_corrupt_deflate_stream_is_an_error_not_a_panic() {
        assert!(inflate(&[0x78, 0x9c, 0xff, 0xff, 0x00], 16).is_err());
        assert!(inflate(&[], 16).is_err());
    }

    #[test]
    fn unshuffle_inverts_hdf5_shuffle() {
        // Elements 0x0403_0201 and 0x0807_0605 shuffled into byte planes, plus a trailing byte.
        let shuffled = [1, 5, 2, 6, 3, 7, 4, 8];
        assert_eq!(unshuffle(&shuffled, 4), [1, 2, 3, 4, 5, 6, 7, 8]);
    }
}
