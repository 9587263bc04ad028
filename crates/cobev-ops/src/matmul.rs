//! The one GEMM every CPU kernel goes through (the convolutions, the deformable convolution):
//! `C (+)= A · B` on strided row/column views.
//!
//! Backed by the `gemm` crate (the one candle itself uses) with its `x86-v4` feature, which adds
//! AVX-512 micro-kernels chosen at run time (machines without AVX-512 keep the AVX2/FMA ones).
//! Measured on the 2-core AVX-512 development machine, single-threaded, against Debian's
//! OpenBLAS 0.3.21 (`cblas_sgemm`, 1 thread): the conv shapes ran at 134–168 GFLOP/s with
//! `x86-v4` against 118–148 for OpenBLAS (OpenBLAS 0.85–0.91× the speed), and at 82–100 without
//! the feature (OpenBLAS 1.2–1.7× faster). So the pure-Rust GEMM wins and the project needs no
//! system BLAS (docs/performance.md, "Convolutions").
//!
//! [`gemm`] is single-threaded: the convolution kernels parallelise over tiles with rayon
//! themselves, one GEMM per core, so nothing oversubscribes the cores. [`gemm_parallel`] splits
//! one GEMM over candle's threads (the deformable convolution, whose GEMMs run one at a time).

use crate::kernel::Real;

/// A read-only `rows × cols` matrix inside a slice: element `(i, j)` is `data[i·rs + j·cs]`.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
}

/// A writable `rows × cols` matrix, same addressing as [`MatRef`]. It holds a raw pointer so
/// that parallel conv tiles can write disjoint, interleaved column ranges of one output
/// ([`MatMut::from_raw`]); the safe constructor borrows a slice.
#[derive(Debug)]
pub struct MatMut<'a, T> {
    ptr: *mut T,
    rows: usize,
    cols: usize,
    rs: usize,
    cs: usize,
    _borrow: std::marker::PhantomData<&'a mut T>,
}

/// Index of the last element a strided view touches (`None` for an empty view).
fn last_index(rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        None
    } else {
        Some((rows - 1) * rs + (cols - 1) * cs)
    }
}

impl<'a, T> MatRef<'a, T> {
    /// Panics if the view does not fit in `data` (a bug in the caller, never bad user input).
    pub fn new(data: &'a [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        if let Some(last) = last_index(rows, cols, rs, cs) {
            assert!(
                last < data.len(),
                "matrix view {rows}x{cols} (strides {rs}, {cs}) overruns a slice of {}",
                data.len()
            );
        }
        MatRef {
            data,
            rows,
            cols,
            rs,
            cs,
        }
    }
    /// Row-major `rows × cols` with rows `ld` apart.
    pub fn row_major(data: &'a [T], rows: usize, cols: usize, ld: usize) -> Self {
        Self::new(data, rows, cols, ld, 1)
    }
    /// The transposed view (no copy).
    pub fn t(self) -> Self {
        MatRef {
            data: self.data,
            rows: self.cols,
            cols: self.rows,
            rs: self.cs,
            cs: self.rs,
        }
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
}

impl<'a, T> MatMut<'a, T> {
    /// Panics if the view does not fit in `data` (a bug in the caller, never bad user input).
    pub fn new(data: &'a mut [T], rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        if let Some(last) = last_index(rows, cols, rs, cs) {
            assert!(
                last < data.len(),
                "matrix view {rows}x{cols} (strides {rs}, {cs}) overruns a slice of {}",
                data.len()
            );
        }
        MatMut {
            ptr: data.as_mut_ptr(),
            rows,
            cols,
            rs,
            cs,
            _borrow: std::marker::PhantomData,
        }
    }
    /// Row-major `rows × cols` with rows `ld` apart.
    pub fn row_major(data: &'a mut [T], rows: usize, cols: usize, ld: usize) -> Self {
        Self::new(data, rows, cols, ld, 1)
    }
    /// A view from a raw pointer.
    ///
    /// # Safety
    /// Every element `ptr + i·rs + j·cs` must be valid for writes for `'a`, and no other live
    /// reference or view may access those elements while this view exists.
    pub unsafe fn from_raw(ptr: *mut T, rows: usize, cols: usize, rs: usize, cs: usize) -> Self {
        MatMut {
            ptr,
            rows,
            cols,
            rs,
            cs,
            _borrow: std::marker::PhantomData,
        }
    }
}

/// `c = a · b` (`accumulate = false`) or `c += a · b` (`accumulate = true`), single-threaded.
///
/// Panics on mismatched dimensions (a caller bug). The views may have any strides, including
/// transposed ones; the GEMM packs its operands, so a transposed view costs little.
pub fn gemm<T: Real>(c: MatMut<'_, T>, accumulate: bool, a: MatRef<'_, T>, b: MatRef<'_, T>) {
    gemm_with(c, accumulate, a, b, gemm::Parallelism::None)
}

/// [`gemm`] split over candle's threads (`candle_core::utils::get_num_threads`).
pub fn gemm_parallel<T: Real>(
    c: MatMut<'_, T>,
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
) {
    let threads = candle_core::utils::get_num_threads();
    let par = if threads > 1 {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    gemm_with(c, accumulate, a, b, par)
}

fn gemm_with<T: Real>(
    c: MatMut<'_, T>,
    accumulate: bool,
    a: MatRef<'_, T>,
    b: MatRef<'_, T>,
    par: gemm::Parallelism,
) {
    let (m, n, k) = (c.rows, c.cols, a.cols);
    assert!(
        a.rows == m && b.rows == k && b.cols == n,
        "gemm: {}x{} · {}x{} into {}x{}",
        a.rows,
        a.cols,
        b.rows,
        b.cols,
        m,
        n
    );
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                for j in 0..n {
                    // SAFETY: inside the view, see the constructors.
                    unsafe { *c.ptr.add(i * c.rs + j * c.cs) = T::ZERO };
                }
            }
        }
        return;
    }
    // SAFETY: the constructors checked (or, for `from_raw`, the caller guarantees) that every
    // addressed element is valid; `c` is an exclusive view, so it aliases neither `a` nor `b`. gemm computes
    // dst = alpha·dst + beta·lhs·rhs and does not read dst when `read_dst` is false.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.ptr,
            c.cs as isize,
            c.rs as isize,
            accumulate,
            a.data.as_ptr(),
            a.cs as isize,
            a.rs as isize,
            b.data.as_ptr(),
            b.cs as isize,
            b.rs as isize,
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            par,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: &[f64], b: &[f64]) -> Vec<f64> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                for p in 0..k {
                    c[i * n + j] += a[i * k + p] * b[p * n + j];
                }
            }
        }
        c
    }

    #[test]
    fn matches_naive_with_transposes_and_accumulation() {
        let (m, n, k) = (7, 5, 9);
        let a: Vec<f64> = (0..m * k).map(|i| (i as f64 * 0.37).sin()).collect();
        let b: Vec<f64> = (0..k * n).map(|i| (i as f64 * 0.11).cos()).collect();
        let want = naive(m, n, k, &a, &b);
        // Plain row-major.
        let mut c = vec![0.0; m * n];
        gemm(
            MatMut::row_major(&mut c, m, n, n),
            false,
            MatRef::row_major(&a, m, k, k),
            MatRef::row_major(&b, k, n, n),
        );
        for (x, y) in c.iter().zip(&want) {
            assert!((x - y).abs() < 1e-12);
        }
        // a given transposed (stored k × m), b given transposed (stored n × k), accumulate.
        let at: Vec<f64> = (0..k * m).map(|i| a[(i % m) * k + i / m]).collect();
        let bt: Vec<f64> = (0..n * k).map(|i| b[(i % k) * n + i / k]).collect();
        gemm(
            MatMut::row_major(&mut c, m, n, n),
            true,
            MatRef::row_major(&at, k, m, m).t(),
            MatRef::row_major(&bt, n, k, k).t(),
        );
        for (x, y) in c.iter().zip(&want) {
            assert!((x - 2.0 * y).abs() < 1e-12);
        }
    }

    #[test]
    fn empty_inner_dimension_clears_or_keeps() {
        let mut c = vec![3.0f32; 4];
        let e: [f32; 0] = [];
        gemm(
            MatMut::row_major(&mut c, 2, 2, 2),
            true,
            MatRef::row_major(&e, 2, 0, 0),
            MatRef::row_major(&e, 0, 2, 2),
        );
        assert_eq!(c, vec![3.0; 4]);
        gemm(
            MatMut::row_major(&mut c, 2, 2, 2),
            false,
            MatRef::row_major(&e, 2, 0, 0),
            MatRef::row_major(&e, 0, 2, 2),
        );
        assert_eq!(c, vec![0.0; 4]);
    }

    #[test]
    #[should_panic(expected = "overruns")]
    fn rejects_a_view_past_the_slice() {
        let d = [0.0f32; 5];
        let _ = MatRef::row_major(&d, 2, 3, 3);
    }
}
