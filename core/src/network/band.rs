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
pub fn band_rows(channels: usize, width: usize, align: usize, total: usize, budget: usize, single: bool) -> usize {
    if single {
        return total;
    }
    let rows = (budget / (channels * width).max(1)).max(align);
    (rows / align * align).clamp(align, total.max(align))
}

/// Output of `f` over all unit rows `0..total`, assembled band by band.
///
/// `f(lo, hi)` computes the chain for unit rows `lo..hi` and returns a batch-1
/// tensor of `(hi − lo)·up` rows; `lo` and `hi` are multiples of `align`
/// (or `total`). `out_shape` is the shape of the assembled result.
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
