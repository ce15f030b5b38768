//! Matrix products on strided views of f32 slices through the `gemm` crate, checked: the one
//! place its raw-pointer API is called (the encoder's blocks and the decoder's convolutions).

/// A matrix inside a slice: element (i, j) at `offset + i * rs + j * cs`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Strided {
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub rs: usize,
    pub cs: usize,
}

impl Strided {
    /// A contiguous row-major `rows x cols` matrix starting at `offset`.
    pub fn row_major(offset: usize, rows: usize, cols: usize) -> Self {
        Self {
            offset,
            rows,
            cols,
            rs: cols,
            cs: 1,
        }
    }

    /// The same elements, rows and columns swapped.
    pub fn transposed(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
            ..self
        }
    }

    /// Index of the last element; the view fits a slice longer than this.
    fn last(&self) -> usize {
        self.offset + (self.rows - 1) * self.rs + (self.cols - 1) * self.cs
    }
}

/// `dst = scale lhs rhs`, or `dst += scale lhs rhs` when `accumulate`, on `threads` threads (1:
/// this one). Every view is checked to lie in its slice, and `dst`'s rows or columns not to
/// overlap, so each destination element is written by one (row, column) only.
pub(crate) fn gemm_strided(
    dst: &mut [f32],
    dst_view: Strided,
    accumulate: bool,
    lhs: (&[f32], Strided),
    rhs: (&[f32], Strided),
    scale: f32,
    threads: usize,
) {
    let ((l, lv), (r, rv)) = (lhs, rhs);
    let (m, k, n) = (lv.rows, lv.cols, rv.cols);
    assert!(m > 0 && k > 0 && n > 0, "gemm on an empty matrix");
    assert_eq!(k, rv.rows, "inner dimensions differ");
    assert_eq!((dst_view.rows, dst_view.cols), (m, n), "destination shape");
    assert!(
        lv.last() < l.len() && rv.last() < r.len(),
        "operand view out of bounds"
    );
    assert!(
        dst_view.last() < dst.len(),
        "destination view out of bounds"
    );
    let (rs, cs) = (dst_view.rs, dst_view.cs);
    assert!(
        (cs >= 1 && rs >= n * cs) || (rs >= 1 && cs >= m * rs),
        "destination rows and columns overlap"
    );
    let parallelism = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    #[allow(unsafe_code)]
    // SAFETY: every element gemm reads lies inside `l` / `r` and every element it writes inside
    // `dst` (the views are checked above against their slices); distinct (row, column) pairs of
    // `dst` are distinct elements (checked above); `dst` is borrowed mutably, so it aliases
    // neither operand.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(dst_view.offset),
            cs as isize,
            rs as isize,
            accumulate,
            l.as_ptr().add(lv.offset),
            lv.cs as isize,
            lv.rs as isize,
            r.as_ptr().add(rv.offset),
            rv.cs as isize,
            rv.rs as isize,
            // dst = 1 dst + scale lhs rhs when read (accumulate), else scale lhs rhs.
            1.0,
            scale,
            false,
            false,
            false,
            parallelism,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_on_strided_views_by_hand() {
        // lhs [[1, 2], [3, 4]] stored column-major at offset 1; rhs [[5], [6]] row-major.
        let l = [9.0, 1.0, 3.0, 2.0, 4.0];
        let lv = Strided {
            offset: 1,
            rows: 2,
            cols: 2,
            rs: 1,
            cs: 2,
        };
        let r = [5.0, 6.0];
        let mut dst = [10.0, -1.0, 20.0];
        // Rows two apart: dst[0] and dst[2]; dst[1] untouched.
        let dv = Strided {
            offset: 0,
            rows: 2,
            cols: 1,
            rs: 2,
            cs: 1,
        };
        gemm_strided(
            &mut dst,
            dv,
            true,
            (&l, lv),
            (&r, Strided::row_major(0, 2, 1)),
            0.5,
            1,
        );
        assert_eq!(dst, [10.0 + 8.5, -1.0, 20.0 + 19.5]);
        gemm_strided(
            &mut dst,
            dv,
            false,
            (&l, lv),
            (&r, Strided::row_major(0, 2, 1)),
            1.0,
            2,
        );
        assert_eq!(dst, [17.0, -1.0, 39.0]);
    }
}
