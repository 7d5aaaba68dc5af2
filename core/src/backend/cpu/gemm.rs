//! A safe, bounds-checked front for the `gemm` crate's strided f32 kernel.

use gemm::Parallelism;

/// A strided read-only matrix view into a slice.
#[derive(Clone, Copy, Debug)]
pub struct MatRef<'a> {
    pub data: &'a [f32],
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// A strided mutable matrix view into a slice.
#[derive(Debug)]
pub struct MatMut<'a> {
    pub data: &'a mut [f32],
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

fn last_index(offset: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> usize {
    if rows == 0 || cols == 0 {
        offset
    } else {
        offset + (rows - 1) * rs + (cols - 1) * cs
    }
}

impl<'a> MatRef<'a> {
    /// A contiguous row-major matrix.
    pub fn row_major(data: &'a [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            offset: 0,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }
    pub fn transposed(self) -> Self {
        Self {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || last_index(
                self.offset,
                self.rows,
                self.cols,
                self.row_stride,
                self.col_stride,
            ) < self.data.len()
    }
}

impl<'a> MatMut<'a> {
    pub fn row_major(data: &'a mut [f32], rows: usize, cols: usize) -> Self {
        Self {
            data,
            offset: 0,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }
    fn in_bounds(&self) -> bool {
        self.rows == 0
            || self.cols == 0
            || last_index(
                self.offset,
                self.rows,
                self.cols,
                self.row_stride,
                self.col_stride,
            ) < self.data.len()
    }
}

/// `dst = a·b` (or `dst += a·b` when `accumulate`), using `threads` rayon
/// threads inside the kernel (1 = run on the calling thread).
///
/// Panics on shape or bounds mismatch: those are programming errors of the
/// caller inside this crate, never driven by user input.
/// Fewest output columns sent to the kernel as they are. `gemm` takes other
/// paths for small products (a different split of the inner dimension when
/// both sides are ≤ 64, a direct kernel when m·n ≤ 256), which round
/// differently; a row band of a few pixels would then not give the bits of
/// the whole frame. Narrower products are padded to this many columns, so
/// every column is summed the same way whatever the band.
const MIN_COLS: usize = 65;

/// `matmul` of a product with fewer than [`MIN_COLS`] columns, computed
/// with zero columns added.
fn matmul_padded(a: MatRef<'_>, b: MatRef<'_>, dst: MatMut<'_>, accumulate: bool, threads: usize) {
    let (m, n, k) = (dst.rows, dst.cols, a.cols);
    let mut bp = vec![0.0f32; k * MIN_COLS];
    for r in 0..k {
        for c in 0..n {
            bp[r * MIN_COLS + c] = b.data[b.offset + r * b.row_stride + c * b.col_stride];
        }
    }
    let mut dp = vec![0.0f32; m * MIN_COLS];
    if accumulate {
        for r in 0..m {
            for c in 0..n {
                dp[r * MIN_COLS + c] =
                    dst.data[dst.offset + r * dst.row_stride + c * dst.col_stride];
            }
        }
    }
    matmul(
        a,
        MatRef::row_major(&bp, k, MIN_COLS),
        MatMut::row_major(&mut dp, m, MIN_COLS),
        accumulate,
        threads,
    );
    for r in 0..m {
        for c in 0..n {
            dst.data[dst.offset + r * dst.row_stride + c * dst.col_stride] = dp[r * MIN_COLS + c];
        }
    }
}

pub fn matmul(a: MatRef<'_>, b: MatRef<'_>, dst: MatMut<'_>, accumulate: bool, threads: usize) {
    assert_eq!(a.cols, b.rows, "matmul inner dimensions");
    assert_eq!(a.rows, dst.rows, "matmul rows");
    assert_eq!(b.cols, dst.cols, "matmul cols");
    assert!(
        a.in_bounds() && b.in_bounds() && dst.in_bounds(),
        "matmul view out of bounds"
    );
    if dst.rows == 0 || dst.cols == 0 {
        return;
    }
    if a.cols == 0 {
        if !accumulate {
            for r in 0..dst.rows {
                for c in 0..dst.cols {
                    dst.data[dst.offset + r * dst.row_stride + c * dst.col_stride] = 0.0;
                }
            }
        }
        return;
    }
    if dst.cols < MIN_COLS && dst.rows > 1 {
        return matmul_padded(a, b, dst, accumulate, threads);
    }
    let parallelism = if threads > 1 {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    };
    // SAFETY: every index the kernel touches is `offset + r*rs + c*cs` with
    // r < rows and c < cols, and the checks above bound the largest one by the
    // slice lengths; `dst` is borrowed mutably, so it cannot alias `a` or `b`.
    unsafe {
        gemm::gemm(
            dst.rows,
            dst.cols,
            a.cols,
            dst.data.as_mut_ptr().add(dst.offset),
            dst.col_stride as isize,
            dst.row_stride as isize,
            accumulate,
            a.data.as_ptr().add(a.offset),
            a.col_stride as isize,
            a.row_stride as isize,
            b.data.as_ptr().add(b.offset),
            b.col_stride as isize,
            b.row_stride as isize,
            1.0f32,
            1.0f32,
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

    fn naive(a: &MatRef<'_>, b: &MatRef<'_>) -> Vec<f64> {
        let mut out = vec![0.0f64; a.rows * b.cols];
        for i in 0..a.rows {
            for j in 0..b.cols {
                let mut s = 0.0f64;
                for k in 0..a.cols {
                    let x = a.data[a.offset + i * a.row_stride + k * a.col_stride] as f64;
                    let y = b.data[b.offset + k * b.row_stride + j * b.col_stride] as f64;
                    s += x * y;
                }
                out[i * b.cols + j] = s;
            }
        }
        out
    }

    #[test]
    fn strided_and_transposed_views_match_naive_product() {
        let (m, k, n) = (7, 13, 5);
        let a_data: Vec<f32> = (0..m * k * 2 + 3)
            .map(|i| ((i * 37 % 11) as f32) - 5.0)
            .collect();
        let b_data: Vec<f32> = (0..k * n)
            .map(|i| ((i * 17 % 7) as f32) * 0.5 - 1.0)
            .collect();
        // a: every other column of a wider matrix, starting at offset 3.
        let a = MatRef {
            data: &a_data,
            offset: 3,
            rows: m,
            cols: k,
            row_stride: 2 * k,
            col_stride: 2,
        };
        // b: stored as its transpose.
        let b = MatRef::row_major(&b_data, n, k).transposed();
        for threads in [1, 2] {
            let mut out = vec![1.0f32; m * n];
            matmul(a, b, MatMut::row_major(&mut out, m, n), false, threads);
            let want = naive(&a, &b);
            for (x, y) in out.iter().zip(&want) {
                assert!((*x as f64 - y).abs() < 1e-4, "{x} vs {y}");
            }
            let mut acc = vec![1.0f32; m * n];
            matmul(a, b, MatMut::row_major(&mut acc, m, n), true, threads);
            for (x, y) in acc.iter().zip(&want) {
                assert!((*x as f64 - (y + 1.0)).abs() < 1e-4);
            }
        }
    }
}
