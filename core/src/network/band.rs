//! Row-banded evaluation: a chain of local operations is run on horizontal
//! bands with a halo, so full-size intermediates never exist at once.
//!
//! Each band's chain sees a slice of its inputs and pads at the slice edges as
//! if they were image borders; rows within `halo` of an interior edge are
//! therefore wrong and are cropped away. At real image borders the slice edge
//! is the border, so the chain's own padding is exactly right.

use crate::backend::{Backend, BackendError};

/// Default floats per band intermediate (≈ 32 MiB).
pub const BAND_FLOATS: usize = 8 << 20;

/// Rows per band for a chain whose widest intermediate has `channels × width`
/// floats per row, within `budget` floats, rounded to `align`; `single`
/// means one band (recording wants whole tensors).
pub fn band_rows(
    channels: usize,
    width: usize,
    align: usize,
    total: usize,
    budget: usize,
    single: bool,
) -> usize {
    if single {
        return total;
    }
    let rows = (budget / (channels * width).max(1)).max(align);
    (rows / align * align).clamp(align, total.max(align))
}

/// How a forward pass bands its local chains.
#[derive(Clone, Copy, Debug)]
pub struct Bands {
    /// Floats per band intermediate.
    pub floats: usize,
    /// One band for everything (recording wants whole tensors).
    pub single: bool,
}

impl Bands {
    /// Rows per band for a chain with `channels × width` floats per row.
    pub fn rows(&self, channels: usize, width: usize, align: usize, total: usize) -> usize {
        band_rows(channels, width, align, total, self.floats, self.single)
    }

    /// A same-scale chain `f(lo, hi)` over the rows of `out_shape`, with `halo` rows.
    pub fn run<B: Backend>(
        &self,
        be: &B,
        out_shape: [usize; 4],
        channels: usize,
        halo: usize,
        f: impl FnMut(usize, usize) -> Result<B::Tensor, BackendError>,
    ) -> Result<B::Tensor, BackendError> {
        let [n, _, h, w] = out_shape;
        let band = self.rows(channels * n, w, 1, h);
        banded(be, out_shape, h, band, halo, 1, 1, f)
    }
}

impl Bands {
    /// Replaces `z` band by band with `f(lo, hi, rows)`, for chains that only mix
    /// pixels within a row (no halo): each band's input is read before its
    /// rows are overwritten, so no second full-size tensor exists.
    pub fn map_rows_in_place<B: Backend>(
        &self,
        be: &B,
        mut z: B::Tensor,
        channels: usize,
        mut f: impl FnMut(usize, usize, B::Tensor) -> Result<B::Tensor, BackendError>,
    ) -> Result<B::Tensor, BackendError> {
        let [n, _, h, w] = be.shape(&z);
        let band = self.rows(channels * n, w, 1, h);
        if band >= h {
            return f(0, h, z);
        }
        let mut a = 0;
        while a < h {
            let b = (a + band).min(h);
            let out = f(a, b, be.slice_rows(&z, a, b)?)?;
            be.write_rows(&mut z, &out, 0, a)?;
            a = b;
        }
        Ok(z)
    }
}

/// Output of `f` over all unit rows `0..total`, assembled band by band.
///
/// `f(lo, hi)` computes the chain for unit rows `lo..hi` and returns a tensor
/// of `(hi − lo)·up` rows (and the batch of `out_shape`); `lo` and `hi` are multiples of `align`
/// (or `total`). `out_shape` is the shape of the assembled result.
#[allow(clippy::too_many_arguments)]
pub fn banded<B: Backend>(
    be: &B,
    out_shape: [usize; 4],
    total: usize,
    band: usize,
    halo: usize,
    align: usize,
    up: usize,
    mut f: impl FnMut(usize, usize) -> Result<B::Tensor, BackendError>,
) -> Result<B::Tensor, BackendError> {
    let band = band.max(1);
    if band >= total {
        return f(0, total);
    }
    let mut out = be.zeros(out_shape)?;
    let mut a = 0;
    while a < total {
        let b = (a + band).min(total);
        let lo = a.saturating_sub(halo) / align * align;
        let hi = (b + halo).div_ceil(align).saturating_mul(align).min(total);
        let t = f(lo, hi)?;
        let crop = be.slice_rows(&t, (a - lo) * up, (b - lo) * up)?;
        drop(t);
        be.write_rows(&mut out, &crop, 0, a * up)?;
        a = b;
    }
    Ok(out)
}
