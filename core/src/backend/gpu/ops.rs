//! `Backend` for [`GpuBackend`]: the shared shape checks on the host
//! (`backend::checks`), then one or a few kernel dispatches per operation.

use std::sync::Arc;

use super::backend::{GpuBackend, GpuTensor, GpuWeight};
use super::device::GpuError;
use super::kernels::{self, Bind, GROUP, Params, grid_1d};
use crate::backend::checks::{self, ConvTranspose, WeightDims};
use crate::backend::{
    Activation, AttentionLayout, AttentionWeights, Backend, BackendError, LocalStep, MatchResult,
};
use crate::depth::rectify::RemapTable;
use crate::model::{ImageView, PixelOrder};
use crate::network::position::PositionTables;
use crate::padding::{BorderCells, PaddedLayout, upsample_scale};
use crate::tensor::HostTensor;

/// Output columns of one GEMM/convolution workgroup.
const TILE: usize = 64;
/// Workgroups per dispatch dimension (the WebGPU default limit, which every
/// adapter meets).
const MAX_GROUPS: usize = 65535;
/// Largest score matrix block of the global matching, per chunk of rows.
const MATCH_CHUNK_BYTES: u64 = 256 << 20;
/// The activation code of "none" in the kernels' `activate`.
const ACT_NONE: u32 = 0;

fn act_code(act: Activation) -> u32 {
    match act {
        Activation::None => ACT_NONE,
        Activation::Gelu => 1,
        Activation::Relu => 2,
        Activation::Sigmoid => 3,
        Activation::Tanh => 4,
    }
}

impl WeightDims for GpuWeight {
    fn dims(&self) -> &[usize] {
        &self.shape
    }

    fn values(&self) -> usize {
        self.len
    }
}

fn bind(t: &GpuTensor) -> Bind<'_> {
    Bind::start(t.buffer(), t.bytes())
}

fn bind_w(w: &GpuWeight) -> Bind<'_> {
    Bind::start(&w.buf, (w.len * 4) as u64)
}

pub(super) fn groups_for(len: usize) -> (u32, u32, u32) {
    let (x, y) = grid_1d(len.div_ceil(GROUP as usize) as u64);
    (x, y, 1)
}

/// The pixels [`GpuBackend::prepare_image`] reads: 8-bit rows on the device.
pub(super) struct PrepareSource<'a> {
    pub pixels: Bind<'a>,
    pub width: usize,
    pub height: usize,
    pub stride: usize,
    pub order: PixelOrder,
}

pub(super) fn order_code(order: PixelOrder) -> usize {
    match order {
        PixelOrder::Rgb => 0,
        PixelOrder::Bgr => 1,
        PixelOrder::Gray => 2,
    }
}

impl GpuBackend {
    /// One image of the network input (`out`: its `3 × Hp × Wp` window)
    /// from its pixels and its border's `cells` (`ny × nx` per channel).
    pub(super) fn prepare_image(
        &self,
        src: PrepareSource<'_>,
        cells: Bind<'_>,
        (ny, nx): (usize, usize),
        out: Bind<'_>,
        layout: &PaddedLayout,
    ) -> Result<(), GpuError> {
        let (wp, hp) = (layout.padded_width, layout.padded_height);
        self.dispatch(
            kernels::PREPARE,
            &[],
            &[src.pixels, cells, out],
            Params::new()
                .u(src.width)
                .u(src.height)
                .u(src.stride)
                .u(order_code(src.order))
                .u(wp)
                .u(hp)
                .u(layout.left)
                .u(layout.top)
                .u(ny)
                .u(nx)
                .f(upsample_scale(ny, hp))
                .f(upsample_scale(nx, wp)),
            groups_for(3 * hp * wp),
        )
    }

    fn bias_of<'a>(
        &'a self,
        b: Option<&'a GpuWeight>,
        n: usize,
        what: &str,
    ) -> Result<(Bind<'a>, bool), BackendError> {
        checks::bias(b, n, what)?;
        Ok(match b {
            Some(b) => (bind_w(b), true),
            None => (self.dummy_bind(), false),
        })
    }

    /// Strided batched product through the GEMM kernel (see gemm.wgsl).
    #[allow(clippy::too_many_arguments)]
    fn gemm(
        &self,
        a: Bind<'_>,
        b: Bind<'_>,
        bias: (Bind<'_>, u32),
        c: Bind<'_>,
        (batch, m, n, k): (usize, usize, usize, usize),
        strides: [usize; 12],
        act: u32,
        half: bool,
    ) -> Result<(), BackendError> {
        if batch > MAX_GROUPS || m.div_ceil(TILE) > MAX_GROUPS {
            return Err(BackendError::Device(format!(
                "matrix product of {batch}x{m}x{n} exceeds the dispatch limits"
            )));
        }
        let (bias_buf, bias_mode) = bias;
        let col_groups = n.div_ceil(TILE);
        for first in (0..col_groups).step_by(MAX_GROUPS) {
            let count = (col_groups - first).min(MAX_GROUPS);
            let mut p = Params::new().u(m).u(n).u(k).u(act as usize);
            for s in strides {
                p = p.u(s);
            }
            let p = p.u(bias_mode as usize).u(first * TILE);
            self.dispatch(
                kernels::GEMM,
                if half { self.product_constants() } else { &[] },
                &[a, b, bias_buf, c],
                p,
                (count as u32, m.div_ceil(TILE) as u32, batch as u32),
            )?;
        }
        Ok(())
    }

    /// Convolution (`transposed`: a stride-1 transposed one, see
    /// conv2d.wgsl). When the input or output exceeds a binding, the output
    /// is computed in row bands from row slices of the input.
    #[allow(clippy::too_many_arguments)]
    fn conv(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        b: Option<&GpuWeight>,
        co: usize,
        (kh, kw): (usize, usize),
        stride: usize,
        pad: (usize, usize),
        act: Activation,
        transposed: bool,
    ) -> Result<GpuTensor, BackendError> {
        let [n, ci, h, wd] = x.shape;
        let (bias, has_bias) = self.bias_of(b, co, "conv2d")?;
        let (ho, wo) = checks::conv_output((h, wd), (kh, kw), stride, pad)?;
        if n > MAX_GROUPS || co.div_ceil(TILE) > MAX_GROUPS {
            return Err(BackendError::Device(format!(
                "convolution of {:?} exceeds the dispatch limits",
                x.shape
            )));
        }
        let mut out = self.alloc([n, co, ho, wo])?;
        let limit = self.limit();
        if n > 1 && !self.fits(&[x, &out]) {
            // One image at a time first: its rows are then shorter.
            self.count_split();
            let per_out = co * ho * wo;
            for img in 0..n {
                let one = self.batch_item(x, img)?;
                let y = self.conv(&one, w, b, co, (kh, kw), stride, pad, act, transposed)?;
                self.copy_planes(&y, &out, 1, per_out, (0, 0), (img * per_out, 0))?;
            }
            return Ok(out);
        }
        // Bytes per output row, and per output row of the input slice.
        let out_row = (n * co * wo * 4) as u64;
        let in_row = (n * ci * wd * 4 * stride) as u64;
        let halo = (n * ci * wd * 4 * kh) as u64;
        let rows = if x.bytes() <= limit && out.bytes() <= limit {
            ho
        } else {
            self.count_split();
            let r = limit.saturating_sub(halo) / out_row.max(in_row).max(1);
            usize::try_from(r).unwrap_or(usize::MAX).clamp(1, ho.max(1))
        };
        let mut oy0 = 0;
        while oy0 < ho {
            let oy1 = (oy0 + rows).min(ho);
            let (iy0, iy1) = if rows >= ho {
                (0, h)
            } else {
                let lo = (oy0 * stride).saturating_sub(pad.0).min(h);
                let hi = ((oy1 - 1) * stride + kh).saturating_sub(pad.0).min(h);
                (lo, hi.max(lo))
            };
            let slice;
            let (input, band) = if rows >= ho {
                (x, None)
            } else {
                slice = self.slice_rows(x, iy0, iy1)?;
                (&slice, Some(self.alloc([n, co, oy1 - oy0, wo])?))
            };
            let target = band.as_ref().unwrap_or(&out);
            let npix = (oy1 - oy0) * wo;
            let col_groups = npix.div_ceil(TILE);
            for first in (0..col_groups).step_by(MAX_GROUPS) {
                let count = (col_groups - first).min(MAX_GROUPS);
                let p = Params::new()
                    .u(co)
                    .u(ci)
                    .u(h)
                    .u(wd)
                    .u(kh)
                    .u(kw)
                    .u(stride)
                    .u(pad.0)
                    .u(pad.1)
                    .u(oy1 - oy0)
                    .u(wo)
                    .u(usize::from(has_bias))
                    .u(act_code(act) as usize)
                    .u(usize::from(transposed))
                    .u(first * TILE)
                    .u(iy1 - iy0)
                    .u(iy0)
                    .u(oy0);
                self.dispatch(
                    kernels::CONV2D,
                    self.product_constants(),
                    &[bind(input), bind_w(w), bias, bind(target)],
                    p,
                    (count as u32, co.div_ceil(TILE) as u32, n as u32),
                )?;
            }
            if let Some(band) = band {
                self.write_rows(&mut out, &band, 0, oy0)?;
            }
            oy0 = oy1;
        }
        Ok(out)
    }

    /// `y = act(x·scale)` into a new tensor.
    fn unary(&self, x: &GpuTensor, act: Activation, scale: f32) -> Result<GpuTensor, BackendError> {
        let out = self.alloc(x.shape)?;
        for (first, len) in self.flat_chunks(x.len()) {
            self.dispatch(
                kernels::UNARY,
                &[],
                &[
                    self.window(x, first, len).0,
                    self.window(&out, first, len).0,
                ],
                Params::new().u(len).u(act_code(act) as usize).f(scale),
                groups_for(len),
            )?;
        }
        Ok(out)
    }

    /// `(first, len)` pieces of `0..total` that each fit a binding; every
    /// piece starts at an aligned offset.
    fn flat_chunks(&self, total: usize) -> Vec<(usize, usize)> {
        let step = self.chunk_elems().max(1);
        if total > step {
            self.count_split();
        }
        (0..total.max(1))
            .step_by(step)
            .map(|first| (first, step.min(total - first.min(total))))
            .collect()
    }

    /// Pieces of `0..planes` whose planes of `per` elements fit a binding
    /// with the alignment slack of an unaligned start.
    fn plane_chunks(&self, planes: usize, per: usize) -> Result<Vec<(usize, usize)>, BackendError> {
        let slack = (self.ctx.offset_alignment / 4) as usize;
        let fit = self.chunk_elems().saturating_sub(slack) / per.max(1);
        if fit == 0 && planes > 0 {
            return Err(BackendError::Device(format!(
                "one plane of {per} values exceeds the binding limit of {} bytes",
                self.limit()
            )));
        }
        if planes > fit {
            self.count_split();
        }
        Ok((0..planes)
            .step_by(fit.max(1))
            .map(|q0| (q0, fit.min(planes - q0)))
            .collect())
    }

    /// A plane-to-plane kernel (pooling, upsampling) on pieces of planes
    /// that fit a binding; `(h, w)` is the input plane.
    fn per_planes(
        &self,
        kernel: kernels::Kernel,
        x: &GpuTensor,
        out: &GpuTensor,
        (h, w): (usize, usize),
        planes: usize,
    ) -> Result<(), BackendError> {
        let (pin, pout) = (h * w, out.len() / planes.max(1));
        for (q0, count) in self.plane_chunks(planes, pin.max(pout))? {
            let (x_bind, x_off) = self.window(x, q0 * pin, count * pin);
            let (y_bind, y_off) = self.window(out, q0 * pout, count * pout);
            self.dispatch(
                kernel,
                &[],
                &[x_bind, y_bind],
                Params::new().u(count).u(h).u(w).u(x_off).u(y_off),
                groups_for(count * pout),
            )?;
        }
        Ok(())
    }

    /// `mix.wgsl` on `o` in place, piece by piece.
    fn mix(
        &self,
        o: &GpuTensor,
        gate: &GpuTensor,
        a: &GpuTensor,
        b: &GpuTensor,
        op: usize,
    ) -> Result<(), BackendError> {
        for (first, len) in self.flat_chunks(o.len()) {
            self.dispatch(
                kernels::MIX,
                &[],
                &[
                    self.window(gate, first, len).0,
                    self.window(a, first, len).0,
                    self.window(b, first, len).0,
                    self.window(o, first, len).0,
                ],
                Params::new().u(len).u(op),
                groups_for(len),
            )?;
        }
        Ok(())
    }

    /// `a += b` (op 0) or `a *= b` (op 1), piece by piece.
    fn binary(&self, a: &GpuTensor, b: &GpuTensor, op: usize) -> Result<(), BackendError> {
        for (first, len) in self.flat_chunks(a.len()) {
            self.dispatch(
                kernels::BINARY,
                &[],
                &[self.window(b, first, len).0, self.window(a, first, len).0],
                Params::new().u(len).u(op),
                groups_for(len),
            )?;
        }
        Ok(())
    }

    /// Runs `f` on row bands of `rows` rows (`f(lo, hi)` returns rows
    /// `lo..hi` of the result) and assembles them into a tensor of `shape`.
    fn by_rows(
        &self,
        shape: [usize; 4],
        rows: usize,
        mut f: impl FnMut(usize, usize) -> Result<GpuTensor, BackendError>,
    ) -> Result<GpuTensor, BackendError> {
        let h = shape[2];
        self.count_split();
        let mut out = self.alloc(shape)?;
        let mut lo = 0;
        while lo < h {
            let hi = (lo + rows.max(1)).min(h);
            let band = f(lo, hi)?;
            self.write_rows(&mut out, &band, 0, lo)?;
            lo = hi;
        }
        Ok(out)
    }

    /// Rows per band so that `bytes_per_row` times the rows fits a binding
    /// (with half the limit to spare for what the band computes on).
    fn rows_within(&self, bytes_per_row: usize, total: usize) -> usize {
        let fit = (self.limit() / 2) as usize / bytes_per_row.max(1);
        fit.clamp(1, total.max(1))
    }

    /// Whether every tensor fits a binding.
    fn fits(&self, tensors: &[&GpuTensor]) -> bool {
        tensors.iter().all(|t| t.bytes() <= self.limit())
    }

    /// `dst[dst_off + q·dst_stride + i] = src[src_off + q·src_stride + i]`.
    #[allow(clippy::too_many_arguments)]
    fn copy_planes(
        &self,
        src: &GpuTensor,
        dst: &GpuTensor,
        planes: usize,
        len: usize,
        (src_off, src_stride): (usize, usize),
        (dst_off, dst_stride): (usize, usize),
    ) -> Result<(), BackendError> {
        if planes == 0 || len == 0 {
            return Ok(());
        }
        if planes == 1 || (src_stride == len && dst_stride == len) {
            // One contiguous run: a buffer copy, free of binding limits.
            let bytes = (planes * len * 4) as u64;
            self.encode(|e| {
                e.copy_buffer_to_buffer(
                    src.buffer(),
                    (src_off * 4) as u64,
                    dst.buffer(),
                    (dst_off * 4) as u64,
                    bytes,
                )
            })?;
            return Ok(());
        }
        // Pieces of planes whose source and destination spans fit a binding.
        let slack = (self.ctx.offset_alignment / 4) as usize;
        let room = self.chunk_elems().saturating_sub(slack);
        let stride = src_stride.max(dst_stride).max(len);
        let fit = if room >= len {
            1 + (room - len) / stride
        } else {
            0
        };
        if fit == 0 {
            return Err(BackendError::Device(format!(
                "a run of {len} values exceeds the binding limit of {} bytes",
                self.limit()
            )));
        }
        if planes > fit {
            self.count_split();
        }
        for q0 in (0..planes).step_by(fit) {
            let count = fit.min(planes - q0);
            let span = |stride: usize| (count - 1) * stride + len;
            let (src_bind, src_delta) =
                self.window(src, src_off + q0 * src_stride, span(src_stride));
            let (dst_bind, dst_delta) =
                self.window(dst, dst_off + q0 * dst_stride, span(dst_stride));
            self.dispatch(
                kernels::COPY_PLANES,
                &[],
                &[src_bind, dst_bind],
                Params::new()
                    .u(count)
                    .u(len)
                    .u(src_delta)
                    .u(src_stride)
                    .u(dst_delta)
                    .u(dst_stride),
                groups_for(count * len),
            )?;
        }
        Ok(())
    }

    /// Head-size constants of the attention kernels: the key tile keeps
    /// both staged tiles within 16 KiB of workgroup memory.
    fn attention_constants(hd: usize) -> [(&'static str, u32); 2] {
        let kt = (2048 / hd.max(1)).clamp(1, 32);
        [("HD", hd as u32), ("KT", kt as u32)]
    }
}

/// The problem an attention dispatch solves.
#[derive(Clone, Copy, Debug)]
struct Heads {
    n: usize,
    d: usize,
    h: usize,
    w: usize,
    heads: usize,
    layout: AttentionLayout,
    cross: bool,
}

impl GpuBackend {
    /// Softmax attention of projected `q`, `k`, `v` into `out` (before
    /// `proj`), with the relative-position term when `position` is given.
    fn attend(
        &self,
        q: &GpuTensor,
        k: &GpuTensor,
        v: &GpuTensor,
        out: &GpuTensor,
        p: Heads,
        position: Option<(&GpuWeight, &GpuWeight)>,
    ) -> Result<(), BackendError> {
        let hd = p.d / p.heads;
        let hw = p.h * p.w;
        let (seq_len, seqs) = match p.layout {
            AttentionLayout::Row => (p.w, p.h),
            AttentionLayout::Grid => (hw, 1),
        };
        let tasks = p.n * seqs * p.heads;
        if tasks > MAX_GROUPS || seq_len.div_ceil(64) > MAX_GROUPS {
            return Err(BackendError::Device(format!(
                "attention over {:?} exceeds the dispatch limits",
                q.shape
            )));
        }
        let stats = self.alloc([1, 1, tasks * seq_len, 2])?;
        let scale = (hd as f32).powf(-0.5);
        let constants = Self::attention_constants(hd);
        self.dispatch(
            kernels::ATTENTION,
            &constants,
            &[bind(q), bind(k), bind(v), bind(out), bind(&stats)],
            Params::new()
                .u(p.d)
                .u(hw)
                .u(seq_len)
                .u(seqs)
                .u(p.heads)
                .u(usize::from(p.cross))
                .f(scale),
            (seq_len.div_ceil(64) as u32, tasks as u32, 1),
        )?;
        if let Some((pw, pb)) = position {
            let t = PositionTables::new(p.h, p.w);
            let tx = self.constant(&t.x)?;
            let ty = self.constant(&t.y)?;
            self.dispatch(
                kernels::ATTENTION_POSITION,
                &constants[..1],
                &[
                    bind(q),
                    bind(k),
                    bind(&stats),
                    Bind::start(&tx, (t.x.len() * 4) as u64),
                    Bind::start(&ty, (t.y.len() * 4) as u64),
                    bind_w(pw),
                    bind_w(pb),
                    bind(out),
                ],
                Params::new().u(p.d).u(hw).u(p.w).u(p.h).u(p.heads).f(scale),
                (hw.div_ceil(64) as u32, tasks as u32, 1),
            )?;
        }
        Ok(())
    }
}

impl Backend for GpuBackend {
    type Tensor = GpuTensor;
    type Weight = GpuWeight;

    fn describe(&self) -> String {
        let a = self.ctx.adapter();
        format!("wgpu ({}, {}, {})", a.name, a.backend, a.driver)
    }

    fn weight(&self, t: HostTensor) -> Result<GpuWeight, BackendError> {
        let buf = self.constant(&t.data)?;
        Ok(GpuWeight {
            len: t.data.len(),
            shape: t.shape,
            buf,
        })
    }

    fn weight_shape<'a>(&self, w: &'a GpuWeight) -> &'a [usize] {
        &w.shape
    }

    fn upload(&self, shape: [usize; 4], data: Vec<f32>) -> Result<GpuTensor, BackendError> {
        Ok(self.upload_slice(shape, &data)?)
    }

    fn download(&self, t: &GpuTensor) -> Result<HostTensor, BackendError> {
        Ok(self.to_host(t)?)
    }

    fn read_plane(&self, t: &GpuTensor, f: &mut dyn FnMut(&[f32])) -> Result<(), BackendError> {
        Ok(self.read_back(t, f)?)
    }

    fn shape(&self, t: &GpuTensor) -> [usize; 4] {
        t.shape
    }

    fn prepare_input(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        layout: &PaddedLayout,
    ) -> Result<GpuTensor, BackendError> {
        let (wp, hp) = (layout.padded_width, layout.padded_height);
        let out = self.alloc([2, 3, hp, wp])?;
        let per_image = 3 * hp * wp;
        for (img, view) in [left, right].into_iter().enumerate() {
            let bpp = view.format.bytes_per_pixel();
            let used = (view.height - 1) * view.row_stride + view.width * bpp;
            let raw = view.data.get(..used).ok_or_else(|| {
                BackendError::Shape(format!("image of {} bytes, {used} needed", view.data.len()))
            })?;
            let (out_bind, out_off) = self.window(&out, img * per_image, per_image);
            if raw.len() as u64 > self.limit() || out_off != 0 || out_bind.size > self.limit() {
                // Beyond a binding: the host builds this image.
                let host = crate::input::host_image(view, layout);
                let t = self.upload_slice([1, 3, hp, wp], &host)?;
                self.copy_planes(&t, &out, 1, per_image, (0, 0), (img * per_image, 0))?;
                continue;
            }
            let bytes = self.upload_bytes(raw)?;
            let cells = if layout.is_identity() {
                BorderCells {
                    ny: 1,
                    nx: 1,
                    cells: vec![0.0; 3],
                }
            } else {
                BorderCells::new(layout, |x, y| view.pixel(x, y))
            };
            let cell_buf = self.constant(&cells.cells)?;
            self.prepare_image(
                PrepareSource {
                    pixels: Bind::start(bytes.get(), (raw.len().next_multiple_of(4)) as u64),
                    width: view.width,
                    height: view.height,
                    stride: view.row_stride,
                    order: view.format,
                },
                Bind::start(&cell_buf, (cells.cells.len() * 4) as u64),
                (cells.ny, cells.nx),
                out_bind,
                layout,
            )?;
        }
        Ok(out)
    }

    fn prepare_remapped_input(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        maps: [&Arc<RemapTable>; 2],
        layout: &PaddedLayout,
    ) -> Result<GpuTensor, BackendError> {
        match self.remapped_input(left, right, maps, layout)? {
            Some(t) => Ok(t),
            // Beyond a binding: the host remaps.
            None => crate::backend::remapped_on_host(self, left, right, maps, layout),
        }
    }

    fn remaps_on_device(&self) -> bool {
        true
    }

    fn begin_frame(&self) {
        GpuBackend::begin_frame(self);
    }

    fn end_frame(&self) {
        GpuBackend::end_frame(self);
    }

    fn synchronize(&self) -> Result<(), BackendError> {
        Ok(self.sync()?)
    }

    fn stage_boundary(&self, name: &'static str) {
        self.mark(name);
    }

    fn device_stage_spans(&self) -> Result<Vec<crate::backend::DeviceSpan>, BackendError> {
        Ok(self.stage_spans()?)
    }

    fn conv2d(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        b: Option<&GpuWeight>,
        stride: usize,
        pad: (usize, usize),
        act: Activation,
    ) -> Result<GpuTensor, BackendError> {
        checks::conv2d(x.shape, w)?;
        self.conv(
            x,
            w,
            b,
            w.shape[0],
            (w.shape[2], w.shape[3]),
            stride,
            pad,
            act,
            false,
        )
    }

    fn conv_transpose2d(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        b: Option<&GpuWeight>,
        stride: usize,
        pad: usize,
        act: Activation,
    ) -> Result<GpuTensor, BackendError> {
        let kind = checks::conv_transpose2d(x.shape, w, stride, pad)?;
        let [n, ci, h, wd] = x.shape;
        let (co, kh, kw) = (w.shape[1], w.shape[2], w.shape[3]);
        if kind == ConvTranspose::AsConvolution {
            return self.conv(
                x,
                w,
                b,
                co,
                (kh, kw),
                1,
                (kh - 1 - pad, kw - 1 - pad),
                act,
                true,
            );
        }
        let (bias, has_bias) = self.bias_of(b, co, "conv_transpose2d")?;
        let out_row = n * co * wd * stride * stride * 4;
        let rows = self.rows_within(out_row.max(n * ci * wd * 4), h);
        if (!self.fits(&[x]) || (out_row * h) as u64 > self.limit()) && rows < h {
            // Input rows lo..hi paint output rows lo·s..hi·s.
            self.count_split();
            let mut out = self.alloc([n, co, h * stride, wd * stride])?;
            let mut lo = 0;
            while lo < h {
                let hi = (lo + rows).min(h);
                let band =
                    self.conv_transpose2d(&self.slice_rows(x, lo, hi)?, w, b, stride, pad, act)?;
                self.write_rows(&mut out, &band, 0, lo * stride)?;
                lo = hi;
            }
            return Ok(out);
        }
        let out = self.alloc([n, co, h * stride, wd * stride])?;
        self.dispatch(
            kernels::CONV_T_BLOCK,
            &[],
            &[bind(x), bind_w(w), bias, bind(&out)],
            Params::new()
                .u(n)
                .u(ci)
                .u(co)
                .u(h)
                .u(wd)
                .u(stride)
                .u(usize::from(has_bias))
                .u(act_code(act) as usize),
            groups_for(out.len()),
        )?;
        Ok(out)
    }

    fn linear(
        &self,
        x: &GpuTensor,
        w: &GpuWeight,
        b: Option<&GpuWeight>,
        act: Activation,
    ) -> Result<GpuTensor, BackendError> {
        let co = checks::linear(x.shape, w, b)?;
        let [n, ci, h, wd] = x.shape;
        let (bias, has_bias) = self.bias_of(b, co, "linear")?;
        let rows = self.rows_within(n * ci.max(co) * wd * 4, h);
        if (!self.fits(&[x]) || (n * co * h * wd * 4) as u64 > self.limit()) && rows < h {
            return self.by_rows([n, co, h, wd], rows, |lo, hi| {
                self.linear(&self.slice_rows(x, lo, hi)?, w, b, act)
            });
        }
        let hw = h * wd;
        let out = self.alloc([n, co, h, wd])?;
        self.gemm(
            bind_w(w),
            bind(x),
            (bias, u32::from(has_bias)),
            bind(&out),
            (n, co, hw, ci),
            [0, 0, ci, 1, 0, ci * hw, hw, 1, 0, co * hw, hw, 1],
            act_code(act),
            true,
        )?;
        Ok(out)
    }

    fn activation(&self, x: GpuTensor, act: Activation) -> Result<GpuTensor, BackendError> {
        if act == Activation::None {
            return Ok(x);
        }
        self.unary(&x, act, 1.0)
    }

    fn add(&self, a: GpuTensor, b: &GpuTensor) -> Result<GpuTensor, BackendError> {
        checks::same_shape(a.shape, b.shape, "add")?;
        self.binary(&a, b, 0)?;
        Ok(a)
    }

    fn mul(&self, a: GpuTensor, b: &GpuTensor) -> Result<GpuTensor, BackendError> {
        checks::same_shape(a.shape, b.shape, "mul")?;
        self.binary(&a, b, 1)?;
        Ok(a)
    }

    fn scale(&self, x: &GpuTensor, s: f32) -> Result<GpuTensor, BackendError> {
        self.unary(x, Activation::None, s)
    }

    fn concat(&self, parts: &[&GpuTensor]) -> Result<GpuTensor, BackendError> {
        let shapes: Vec<_> = parts.iter().map(|p| p.shape).collect();
        let [n, c, h, w] = checks::concat(&shapes)?;
        let out = self.alloc([n, c, h, w])?;
        let hw = h * w;
        let mut c0 = 0;
        for p in parts {
            let per = p.shape[1] * hw;
            for img in 0..n {
                self.copy_planes(p, &out, 1, per, (img * per, 0), ((img * c + c0) * hw, 0))?;
            }
            c0 += p.shape[1];
        }
        Ok(out)
    }

    fn zeros(&self, shape: [usize; 4]) -> Result<GpuTensor, BackendError> {
        Ok(self.alloc_zeroed(shape)?)
    }

    fn slice_rows(
        &self,
        x: &GpuTensor,
        start: usize,
        end: usize,
    ) -> Result<GpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::rows(start, end, h)?;
        let rows = end - start;
        let out = self.alloc([n, c, rows, w])?;
        self.copy_planes(x, &out, n * c, rows * w, (start * w, h * w), (0, rows * w))?;
        Ok(out)
    }

    fn write_rows(
        &self,
        dst: &mut GpuTensor,
        src: &GpuTensor,
        batch: usize,
        row0: usize,
    ) -> Result<(), BackendError> {
        let same_batch = checks::write_rows(dst.shape, src.shape, batch, row0)?;
        let [n, c, h, w] = dst.shape;
        let sh = src.shape[2];
        let images = if same_batch { n } else { 1 };
        for img in 0..images {
            let target = if same_batch { img } else { batch };
            self.copy_planes(
                src,
                dst,
                c,
                sh * w,
                (img * c * sh * w, sh * w),
                ((target * c * h + row0) * w, h * w),
            )?;
        }
        Ok(())
    }

    fn slice_channels(
        &self,
        x: &GpuTensor,
        start: usize,
        len: usize,
    ) -> Result<GpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::channels(start, len, c)?;
        let plane = h * w;
        let out = self.alloc([n, len, h, w])?;
        for img in 0..n {
            self.copy_planes(
                x,
                &out,
                1,
                len * plane,
                ((img * c + start) * plane, 0),
                (img * len * plane, 0),
            )?;
        }
        Ok(out)
    }

    fn batch_item(&self, x: &GpuTensor, index: usize) -> Result<GpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::batch_item(index, n)?;
        let per = c * h * w;
        let out = self.alloc([1, c, h, w])?;
        self.copy_planes(x, &out, 1, per, (index * per, 0), (0, 0))?;
        Ok(out)
    }

    fn group_norm(
        &self,
        x: GpuTensor,
        groups: usize,
        w: &GpuWeight,
        b: &GpuWeight,
    ) -> Result<GpuTensor, BackendError> {
        checks::group_norm(x.shape, groups, w, b)?;
        let [n, c, h, wd] = x.shape;
        let total = n * groups;
        let per = c / groups * h * wd;
        let stats = self.alloc([1, 1, total, 2])?;
        for (g0, count) in self.plane_chunks(total, per)? {
            let (x_bind, x_off) = self.window(&x, g0 * per, count * per);
            let (gx, gy) = grid_1d(count as u64);
            self.dispatch(
                kernels::GROUP_STATS,
                &[],
                &[x_bind, bind(&stats)],
                Params::new().u(per).f(1e-5).u(count).u(g0).u(x_off),
                (gx, gy, 1),
            )?;
        }
        let out = self.alloc(x.shape)?;
        for (first, len) in self.flat_chunks(x.len()) {
            self.dispatch(
                kernels::GROUP_APPLY,
                &[],
                &[
                    self.window(&x, first, len).0,
                    bind(&stats),
                    bind_w(w),
                    bind_w(b),
                    self.window(&out, first, len).0,
                ],
                Params::new().u(len).u(h * wd).u(c).u(c / groups).u(first),
                groups_for(len),
            )?;
        }
        Ok(out)
    }

    fn layer_norm(
        &self,
        x: &GpuTensor,
        affine: Option<(&GpuWeight, &GpuWeight)>,
    ) -> Result<GpuTensor, BackendError> {
        checks::layer_norm(x.shape, affine)?;
        let [n, c, h, w] = x.shape;
        let rows = self.rows_within(n * c * w * 4, h);
        if !self.fits(&[x]) && rows < h {
            return self.by_rows(x.shape, rows, |lo, hi| {
                self.layer_norm(&self.slice_rows(x, lo, hi)?, affine)
            });
        }
        let out = self.alloc(x.shape)?;
        let (g, b) = match affine {
            Some((g, b)) => (bind_w(g), bind_w(b)),
            None => (self.dummy_bind(), self.dummy_bind()),
        };
        self.dispatch(
            kernels::LAYER_NORM,
            &[],
            &[bind(x), g, b, bind(&out)],
            Params::new()
                .u(n)
                .u(c)
                .u(h * w)
                .u(usize::from(affine.is_some()))
                .f(1e-5),
            groups_for(n * h * w),
        )?;
        Ok(out)
    }

    fn avg_pool2(&self, x: &GpuTensor) -> Result<GpuTensor, BackendError> {
        checks::avg_pool2(x.shape)?;
        let [n, c, h, w] = x.shape;
        let out = self.alloc([n, c, h / 2, w / 2])?;
        self.per_planes(kernels::AVG_POOL2, x, &out, (h, w), n * c)?;
        Ok(out)
    }

    fn upsample2(&self, x: &GpuTensor) -> Result<GpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        let out = self.alloc([n, c, 2 * h, 2 * w])?;
        if x.len() == 0 {
            return Ok(out);
        }
        self.per_planes(kernels::UPSAMPLE2, x, &out, (h, w), n * c)?;
        Ok(out)
    }

    fn gate_mix(
        &self,
        out: GpuTensor,
        gate: &GpuTensor,
        a: &GpuTensor,
        b: &GpuTensor,
    ) -> Result<GpuTensor, BackendError> {
        checks::same_shape(out.shape, gate.shape, "gate_mix")?;
        checks::same_shape(out.shape, a.shape, "gate_mix")?;
        checks::same_shape(out.shape, b.shape, "gate_mix")?;
        self.mix(&out, gate, a, b, 0)?;
        Ok(out)
    }

    fn gru_mix(
        &self,
        h: GpuTensor,
        z: &GpuTensor,
        q: &GpuTensor,
    ) -> Result<GpuTensor, BackendError> {
        checks::same_shape(h.shape, z.shape, "gru_mix")?;
        checks::same_shape(h.shape, q.shape, "gru_mix")?;
        self.mix(&h, z, q, q, 1)?;
        Ok(h)
    }

    fn attention(
        &self,
        x: &GpuTensor,
        w: &AttentionWeights<GpuWeight>,
        layout: AttentionLayout,
        cross: bool,
    ) -> Result<GpuTensor, BackendError> {
        let hd = checks::attention(x.shape, w, layout, cross)?;
        let [n, d, h, wd] = x.shape;
        let hw = h * wd;
        let seqs = match layout {
            AttentionLayout::Row => h,
            AttentionLayout::Grid => 1,
        };
        let rows = self
            .rows_within(n * d * wd * 4, h)
            .min((MAX_GROUPS / (n * w.heads).max(1)).max(1));
        if layout == AttentionLayout::Row && rows < h {
            // Rows attend independently: bands of rows are whole problems.
            return self.by_rows(x.shape, rows, |lo, hi| {
                self.attention(&self.slice_rows(x, lo, hi)?, w, layout, cross)
            });
        }
        let q = self.linear(x, &w.q, None, Activation::None)?;
        let k = self.linear(x, &w.k, None, Activation::None)?;
        let v = self.linear(x, &w.v, Some(&w.v_bias), Activation::None)?;
        let out = self.alloc(x.shape)?;
        let position = w.position.as_ref().map(|(pw, pb)| (pw, pb));
        if self.fits(&[&q]) && n * seqs * w.heads <= MAX_GROUPS {
            let heads = Heads {
                n,
                d,
                h,
                w: wd,
                heads: w.heads,
                layout,
                cross,
            };
            self.attend(&q, &k, &v, &out, heads, position)?;
        } else {
            // Grid attention beyond a binding: one head of one image at a
            // time, its channel block copied out (contiguous in NCHW).
            self.count_split();
            let block = hd * hw;
            for img in 0..n {
                let kv_img = if cross { 1 - img } else { img };
                for head in 0..w.heads {
                    let copy = |t: &GpuTensor, image: usize| -> Result<GpuTensor, BackendError> {
                        let one = self.alloc([1, hd, h, wd])?;
                        self.copy_planes(
                            t,
                            &one,
                            1,
                            block,
                            ((image * d + head * hd) * hw, 0),
                            (0, 0),
                        )?;
                        Ok(one)
                    };
                    let (qh, kh, vh) = (copy(&q, img)?, copy(&k, kv_img)?, copy(&v, kv_img)?);
                    let oh = self.alloc([1, hd, h, wd])?;
                    let heads = Heads {
                        n: 1,
                        d: hd,
                        h,
                        w: wd,
                        heads: 1,
                        layout,
                        cross: false,
                    };
                    self.attend(&qh, &kh, &vh, &oh, heads, position)?;
                    self.copy_planes(&oh, &out, 1, block, (0, 0), ((img * d + head * hd) * hw, 0))?;
                }
            }
        }
        drop((q, k, v));
        self.linear(&out, &w.proj, None, Activation::None)
    }

    fn global_matching(
        &self,
        left: &GpuTensor,
        right: &GpuTensor,
        allow_negative: bool,
        keep_probability: bool,
        pinned: &[(usize, usize)],
    ) -> Result<(MatchResult<GpuTensor>, Option<GpuTensor>), BackendError> {
        checks::global_matching(left.shape, right.shape)?;
        let [_, c, h, w] = left.shape;
        let hw = h * w;
        let disp = self.alloc([1, 1, h, w])?;
        let conf = self.alloc([1, 1, h, w])?;
        let occ = self.alloc([1, 1, h, w])?;
        let prob = if keep_probability {
            Some(self.alloc([1, h, w, w])?)
        } else {
            None
        };
        let result = |disp, conf, occ, prob| {
            Ok((
                MatchResult {
                    disparity: disp,
                    confidence: conf,
                    occlusion: occ,
                },
                prob,
            ))
        };
        if hw == 0 {
            return result(disp, conf, occ, prob);
        }
        let m = w + 1;
        let log_mu = (1.0f32 / (2 * w) as f32).ln();
        let log_bin = (w as f32 / (2 * w) as f32).ln();
        let log_norm = ((2 * w) as f32).ln();
        let row_bytes = (m * m * 4) as u64;
        let budget = MATCH_CHUNK_BYTES.min(self.ctx.binding_limit);
        if row_bytes > budget {
            return Err(BackendError::Device(format!(
                "global matching: one row's {m}x{m} score matrix exceeds {budget} bytes"
            )));
        }
        let mut chunk = ((budget / row_bytes) as usize).clamp(1, h.min(MAX_GROUPS));
        // Features beyond a binding: each chunk's rows are sliced out first.
        let sliced = !self.fits(&[left, right]);
        if sliced {
            self.count_split();
            chunk = chunk.min(self.rows_within(c * w * 4, h));
        }
        let scores = self.alloc([1, chunk, m, m])?;
        let uv = self.alloc([1, 1, chunk, 2 * m])?;
        let pins: Vec<u32> = pinned
            .iter()
            .flat_map(|&(px, col)| {
                [
                    u32::try_from(px).unwrap_or(u32::MAX),
                    u32::try_from(col).unwrap_or(u32::MAX),
                ]
            })
            .collect();
        let pins = self.constant(&pins)?;
        let prob_bind = match &prob {
            Some(p) => bind(p),
            None => self.dummy_bind(),
        };
        for row0 in (0..h).step_by(chunk) {
            let rows = chunk.min(h - row0);
            let s_bytes = (rows * m * m * 4) as u64;
            self.encode(|e| e.clear_buffer(scores.buffer(), 0, Some(s_bytes)))?;
            let slices;
            let (l, r, base, plane) = if sliced {
                slices = (
                    self.slice_rows(left, row0, row0 + rows)?,
                    self.slice_rows(right, row0, row0 + rows)?,
                );
                (&slices.0, &slices.1, 0, rows * w)
            } else {
                (left, right, row0 * w, hw)
            };
            self.gemm(
                bind(l),
                bind(r),
                (self.dummy_bind(), 0),
                Bind::start(scores.buffer(), s_bytes),
                (rows, w, w, c),
                [base, w, 1, plane, base, w, plane, 1, 0, m * m, m, 1],
                ACT_NONE,
                // The matching scores stay in f32: Sinkhorn exponentiates them.
                false,
            )?;
            self.dispatch(
                kernels::SINKHORN,
                &[],
                &[
                    Bind::start(scores.buffer(), s_bytes),
                    Bind::start(uv.buffer(), (rows * 2 * m * 4) as u64),
                ],
                Params::new()
                    .u(w)
                    .u(usize::from(allow_negative))
                    .f(log_mu)
                    .f(log_bin),
                (rows as u32, 1, 1),
            )?;
            self.dispatch(
                kernels::MATCH_OUTPUT,
                &[],
                &[
                    Bind::start(scores.buffer(), s_bytes),
                    Bind::start(uv.buffer(), (rows * 2 * m * 4) as u64),
                    Bind::start(&pins, (pinned.len() * 8).max(4) as u64),
                    bind(&disp),
                    bind(&conf),
                    bind(&occ),
                    prob_bind,
                ],
                Params::new()
                    .u(w)
                    .u(row0)
                    .u(rows)
                    .u(usize::from(allow_negative))
                    .f(log_norm)
                    .u(pinned.len())
                    .u(usize::from(keep_probability)),
                groups_for(rows * w),
            )?;
        }
        result(disp, conf, occ, prob)
    }

    fn correlation(
        &self,
        left: &GpuTensor,
        right: &GpuTensor,
        disparity: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor), BackendError> {
        checks::correlation(left.shape, right.shape, disparity.shape)?;
        let [_, c, h, w] = left.shape;
        let rows = self.rows_within(c.max(9) * w * 4, h);
        if (!self.fits(&[left, right]) || (9 * h * w * 4) as u64 > self.limit()) && rows < h {
            // Each row looks up its own row only: bands of rows are whole problems.
            self.count_split();
            let (mut c1, mut c2) = (self.alloc([1, 9, h, w])?, self.alloc([1, 9, h, w])?);
            let mut lo = 0;
            while lo < h {
                let hi = (lo + rows).min(h);
                let (b1, b2) = self.correlation(
                    &self.slice_rows(left, lo, hi)?,
                    &self.slice_rows(right, lo, hi)?,
                    &self.slice_rows(disparity, lo, hi)?,
                )?;
                self.write_rows(&mut c1, &b1, 0, lo)?;
                self.write_rows(&mut c2, &b2, 0, lo)?;
                lo = hi;
            }
            return Ok((c1, c2));
        }
        let c1 = self.alloc([1, 9, h, w])?;
        let c2 = self.alloc([1, 9, h, w])?;
        self.dispatch(
            kernels::CORRELATION,
            &[],
            &[
                bind(left),
                bind(right),
                bind(disparity),
                bind(&c1),
                bind(&c2),
            ],
            Params::new().u(c).u(h).u(w),
            groups_for(h * w),
        )?;
        Ok((c1, c2))
    }

    fn global_refine_input(
        &self,
        disparity: &GpuTensor,
        confidence: &GpuTensor,
    ) -> Result<(GpuTensor, GpuTensor), BackendError> {
        let [h, w] = checks::single_channel(disparity.shape, "global refine")?;
        checks::same_shape(disparity.shape, confidence.shape, "global refine")?;
        let input = self.alloc([1, 2, h, w])?;
        let mask = self.alloc([1, 1, h, w])?;
        self.dispatch(
            kernels::REFINE_INPUT,
            &[],
            &[bind(disparity), bind(confidence), bind(&input), bind(&mask)],
            Params::new().u(h * w),
            groups_for(h * w),
        )?;
        Ok((input, mask))
    }

    fn global_refine_merge(
        &self,
        disparity: &GpuTensor,
        confidence: &GpuTensor,
        update: &GpuTensor,
        clamp: bool,
    ) -> Result<(GpuTensor, GpuTensor), BackendError> {
        checks::single_channel(disparity.shape, "global merge")?;
        checks::same_shape(disparity.shape, confidence.shape, "global merge")?;
        checks::same_shape(disparity.shape, update.shape, "global merge")?;
        let raw = self.alloc(disparity.shape)?;
        let out = self.alloc(disparity.shape)?;
        let len = disparity.len();
        self.dispatch(
            kernels::REFINE_MERGE,
            &[],
            &[
                bind(disparity),
                bind(confidence),
                bind(update),
                bind(&raw),
                bind(&out),
            ],
            Params::new().u(len).u(usize::from(clamp)),
            groups_for(len),
        )?;
        Ok((raw, out))
    }

    fn confidence_logits(
        &self,
        confidence: &GpuTensor,
        occlusion: &GpuTensor,
    ) -> Result<GpuTensor, BackendError> {
        let [h, w] = checks::single_channel(confidence.shape, "confidence logits")?;
        checks::same_shape(confidence.shape, occlusion.shape, "confidence logits")?;
        let out = self.alloc([1, 2, h, w])?;
        self.dispatch(
            kernels::CONF_LOGITS,
            &[],
            &[bind(confidence), bind(occlusion), bind(&out)],
            Params::new().u(h * w),
            groups_for(h * w),
        )?;
        Ok(out)
    }

    fn local_update(
        &self,
        disparity: &GpuTensor,
        delta: &GpuTensor,
        conf_occ_update: &GpuTensor,
        logits: &GpuTensor,
        clamp: bool,
    ) -> Result<LocalStep<GpuTensor>, BackendError> {
        let [h, w] = checks::local_update(
            disparity.shape,
            delta.shape,
            conf_occ_update.shape,
            logits.shape,
        )?;
        let step = LocalStep {
            disparity_raw: self.alloc([1, 1, h, w])?,
            disparity: self.alloc([1, 1, h, w])?,
            confidence: self.alloc([1, 1, h, w])?,
            occlusion_raw: self.alloc([1, 1, h, w])?,
            occlusion: self.alloc([1, 1, h, w])?,
        };
        self.dispatch(
            kernels::LOCAL_UPDATE,
            &[],
            &[
                bind(disparity),
                bind(delta),
                bind(conf_occ_update),
                bind(logits),
                bind(&step.disparity_raw),
                bind(&step.disparity),
                bind(&step.confidence),
                bind(&step.occlusion_raw),
                bind(&step.occlusion),
            ],
            Params::new().u(h * w).u(w).u(usize::from(clamp)),
            groups_for(h * w),
        )?;
        Ok(step)
    }

    fn convex_combine(
        &self,
        values: &[&GpuTensor],
        scales: &[f32],
        mask: &GpuTensor,
        factor: usize,
    ) -> Result<Vec<GpuTensor>, BackendError> {
        let shapes: Vec<_> = values.iter().map(|v| v.shape).collect();
        let [h, w] = checks::convex_combine(&shapes, scales.len(), mask.shape, factor)?;
        let [_, _, mh, mw] = mask.shape;
        // Bands of output rows, the mask sliced to them, when it exceeds a
        // binding (the source maps are a factor² smaller).
        let rows = if self.fits(&[mask]) {
            mh
        } else {
            self.count_split();
            self.rows_within(9 * mw * 4, mh)
        };
        let mut outs = values
            .iter()
            .map(|_| self.alloc([1, 1, mh, mw]))
            .collect::<Result<Vec<_>, _>>()?;
        let mut lo = 0;
        while lo < mh.max(1) {
            let hi = (lo + rows).min(mh);
            let slice;
            let band_mask = if rows >= mh {
                mask
            } else {
                slice = self.slice_rows(mask, lo, hi)?;
                &slice
            };
            for ((v, &scale), out) in values.iter().zip(scales).zip(outs.iter_mut()) {
                let band = if rows >= mh {
                    None
                } else {
                    Some(self.alloc([1, 1, hi - lo, mw])?)
                };
                self.dispatch(
                    kernels::CONVEX,
                    &[],
                    &[bind(v), bind(band_mask), bind(band.as_ref().unwrap_or(out))],
                    Params::new().u(h).u(w).u(factor).f(scale).u(lo).u(hi - lo),
                    groups_for((hi - lo) * mw),
                )?;
                if let Some(band) = band {
                    self.write_rows(out, &band, 0, lo)?;
                }
            }
            if mh == 0 {
                break;
            }
            lo = hi;
        }
        Ok(outs)
    }
}
