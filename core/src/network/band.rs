//! Row-banded evaluation: a chain of local operations is run on horizontal
//! bands with a halo, so full-size intermediates never exist at once.
//!
//! Each band's chain sees a slice of its inputs and pads at the slice edges as
//! if they were image borders; rows within `halo` of an interior edge are
//! therefore wrong and are cropped away. At real image borders the slice edge
//! is the border, so the chain's own padding is exactly right.

use crate::backend::{Backend, BackendError, DeviceSpan};

/// Called by the executor after every work unit (one band of a banded
/// chain, or the rest of a stage): the boundary where a scheduler may run
/// another request's units, or stop this pass. `Err` ends the pass with that
/// error; nothing is left half-written that a later unit would read.
pub trait UnitGate: Sync {
    /// One unit of `stage` is done.
    fn unit_done(&self, stage: &'static str) -> Result<(), BackendError>;
    /// The pass's stages as the device ran them, once at its end, where
    /// the backend timed them on the device ([`DeviceSpan`]).
    fn device_spans(&self, _spans: &[DeviceSpan]) {}
}

/// Marks a unit boundary on `gate`, if any.
pub fn unit_done(gate: Option<&dyn UnitGate>, stage: &'static str) -> Result<(), BackendError> {
    match gate {
        Some(g) => g.unit_done(stage),
        None => Ok(()),
    }
}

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
#[derive(Clone, Copy)]
pub struct Bands<'g> {
    /// Floats per band intermediate.
    pub floats: usize,
    /// One band for everything (recording wants whole tensors).
    pub single: bool,
    /// Told after every band (a work unit).
    pub gate: Option<&'g dyn UnitGate>,
    /// The stage the bands belong to (for the gate).
    pub stage: &'static str,
}

impl std::fmt::Debug for Bands<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Bands")
            .field("floats", &self.floats)
            .field("single", &self.single)
            .field("gated", &self.gate.is_some())
            .field("stage", &self.stage)
            .finish()
    }
}

impl<'g> Bands<'g> {
    /// The same banding for another stage.
    pub fn in_stage(self, stage: &'static str) -> Self {
        Self { stage, ..self }
    }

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
        banded(be, self.gate, self.stage, out_shape, h, band, halo, 1, 1, f)
    }

    /// A same-shape chain over the rows of `z` that consumes `z`: as
    /// [`Bands::run`], but each band's result is written back into `z` once
    /// the next band has read the rows it reaches (the `halo` rows above its
    /// start), so the output needs no second full-size tensor. `f(z, lo, hi)`
    /// reads rows `lo..hi` of `z`, which are still the input there.
    pub fn run_in_place<B: Backend>(
        &self,
        be: &B,
        mut z: B::Tensor,
        channels: usize,
        halo: usize,
        mut f: impl FnMut(&B::Tensor, usize, usize) -> Result<B::Tensor, BackendError>,
    ) -> Result<B::Tensor, BackendError> {
        let [n, _, h, w] = be.shape(&z);
        let band = self.rows(channels * n, w, 1, h).max(halo.max(1));
        if band >= h {
            let out = f(&z, 0, h)?;
            unit_done(self.gate, self.stage)?;
            return Ok(out);
        }
        // The finished band not yet written back, and its first row.
        let mut pending: Option<(B::Tensor, usize)> = None;
        let mut a = 0;
        while a < h {
            let b = (a + band).min(h);
            let lo = a.saturating_sub(halo);
            let hi = (b + halo).min(h);
            let t = f(&z, lo, hi)?;
            let out = be.slice_rows(&t, a - lo, b - lo)?;
            drop(t);
            // This band has read rows ≥ a − halo ≥ the pending band's start
            // + band − halo; the pending band ends at a, and nothing later
            // reads above a − halo, so rows before `a` may now be replaced.
            if let Some((done, row)) = pending.take() {
                be.write_rows(&mut z, &done, 0, row)?;
            }
            pending = Some((out, a));
            a = b;
            if a < h {
                unit_done(self.gate, self.stage)?;
            }
        }
        if let Some((done, row)) = pending {
            be.write_rows(&mut z, &done, 0, row)?;
        }
        unit_done(self.gate, self.stage)?;
        Ok(z)
    }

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
            let out = f(0, h, z)?;
            unit_done(self.gate, self.stage)?;
            return Ok(out);
        }
        let mut a = 0;
        while a < h {
            let b = (a + band).min(h);
            let out = f(a, b, be.slice_rows(&z, a, b)?)?;
            be.write_rows(&mut z, &out, 0, a)?;
            drop(out);
            a = b;
            unit_done(self.gate, self.stage)?;
        }
        Ok(z)
    }
}

/// Output of `f` over all unit rows `0..total`, assembled band by band.
///
/// `f(lo, hi)` computes the chain for unit rows `lo..hi` and returns a tensor
/// of `(hi − lo)·up` rows (and the batch of `out_shape`); `lo` and `hi` are multiples of `align`
/// (or `total`). `out_shape` is the shape of the assembled result. `gate`
/// hears of every band, the last too: the ops between two chains then form a
/// unit of their own instead of lengthening a band's.
#[allow(clippy::too_many_arguments)]
pub fn banded<B: Backend>(
    be: &B,
    gate: Option<&dyn UnitGate>,
    stage: &'static str,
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
        let out = f(0, total)?;
        unit_done(gate, stage)?;
        return Ok(out);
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
        drop(crop);
        a = b;
        unit_done(gate, stage)?;
    }
    Ok(out)
}
