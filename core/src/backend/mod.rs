//! The operations the network graph is written against, and their backends.
//!
//! The graph (`crate::network`) is plain code over [`Backend`]; each backend
//! implements every operation. Shapes are `[batch, channels, height, width]`.

mod checks;
pub mod cpu;
pub mod gpu;

use std::sync::Arc;

use crate::depth::rectify::{RemapTable, remap_pair};
use crate::input::ImageView;
use crate::padding::PaddedLayout;
use crate::tensor::HostTensor;

/// Activation fused into the epilogue of a convolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activation {
    None,
    /// Exact (erf) GELU.
    Gelu,
    Relu,
    Sigmoid,
    Tanh,
}

/// Which tokens attend to each other.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AttentionLayout {
    /// 1-D: the pixels of one image row.
    Row,
    /// 2-D: all pixels of the image, row-major.
    Grid,
}

/// Parameters of one attention layer (`attn.{q,k,v,proj}` and optionally `pe_proj`).
#[derive(Debug)]
pub struct AttentionWeights<W> {
    pub heads: usize,
    pub q: W,
    pub k: W,
    pub v: W,
    pub v_bias: W,
    pub proj: W,
    /// `pe_proj` weight `[head_dim, 32]` and bias: the relative-position term.
    pub position: Option<(W, W)>,
}

/// Output of the global matching at 1/4 resolution, `[1, 1, h, w]` each.
#[derive(Debug)]
pub struct MatchResult<T> {
    pub disparity: T,
    pub confidence: T,
    pub occlusion: T,
}

/// State after one local refinement step (NETWORK.md §6).
#[derive(Debug)]
pub struct LocalStep<T> {
    /// Disparity before the `max(·, 0)` clamp.
    pub disparity_raw: T,
    pub disparity: T,
    pub confidence: T,
    /// Occlusion before the in-image test.
    pub occlusion_raw: T,
    pub occlusion: T,
}

/// GroupNorm statistics gathered row by row: `(Σx, Σx²)` in f64 for every
/// channel and row of a batch-1 tensor, so that bands of rows add up to the
/// whole frame's statistics, reduced in one fixed order whatever the bands.
#[derive(Clone, Debug, PartialEq)]
pub struct RowMoments {
    pub channels: usize,
    pub rows: usize,
    pub width: usize,
    /// `[channel · rows + row]`.
    pub sums: Vec<[f64; 2]>,
}

impl RowMoments {
    pub fn new(channels: usize, rows: usize, width: usize) -> Self {
        Self {
            channels,
            rows,
            width,
            sums: vec![[0.0; 2]; channels * rows],
        }
    }

    /// `(mean, 1/sqrt(var + eps))` of each of `groups` channel groups, the
    /// sums taken channel by channel, row by row.
    pub fn group_stats(&self, groups: usize, eps: f64) -> Vec<(f64, f64)> {
        let per = self.channels / groups.max(1);
        let count = (per * self.rows * self.width).max(1) as f64;
        (0..groups)
            .map(|g| {
                let (mut s, mut q) = (0.0f64, 0.0f64);
                for ch in g * per..(g + 1) * per {
                    for m in &self.sums[ch * self.rows..(ch + 1) * self.rows] {
                        s += m[0];
                        q += m[1];
                    }
                }
                let mean = s / count;
                let var = (q / count - mean * mean).max(0.0);
                (mean, 1.0 / (var + eps).sqrt())
            })
            .collect()
    }
}

/// Errors of backend operations.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum BackendError {
    #[error("shape mismatch: {0}")]
    Shape(String),
    #[error("unsupported operation: {0}")]
    Unsupported(String),
    #[error("device error: {0}")]
    Device(String),
    #[error("rectifying the pair: {0}")]
    Remap(#[from] crate::depth::rectify::RectifyError),
}

/// [`Backend::prepare_remapped_input`] on the host: both views remapped,
/// then [`Backend::prepare_input`].
pub(crate) fn remapped_on_host<B: Backend + ?Sized>(
    backend: &B,
    left: ImageView<'_>,
    right: ImageView<'_>,
    maps: [&Arc<RemapTable>; 2],
    layout: &PaddedLayout,
) -> Result<B::Tensor, BackendError> {
    let (l, r) = remap_pair(left, right, [maps[0], maps[1]])?;
    backend.prepare_input(l.view(), r.view(), layout)
}

/// One stage as the device ran it, from its GPU timestamps, placed on the
/// host's clock: the device's clock is not the host's, so the spans are
/// shifted to end when the host saw the device finish the frame (late by
/// at most the wake-up); their lengths and gaps are the device's own.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DeviceSpan {
    /// The stage that ended at `end`.
    pub stage: &'static str,
    pub start: std::time::Instant,
    pub end: std::time::Instant,
}

/// Every operation the S²M² graph needs. Methods that take a tensor by value
/// may reuse its storage for the result.
pub trait Backend: Send + Sync {
    type Tensor: Send + Sync;
    type Weight: Send + Sync;

    /// Human-readable backend and device, e.g. `cpu (2 threads)`.
    fn describe(&self) -> String;
    /// Takes ownership of a parameter tensor (no copy on the CPU).
    fn weight(&self, t: HostTensor) -> Result<Self::Weight, BackendError>;
    fn weight_shape<'a>(&self, w: &'a Self::Weight) -> &'a [usize];
    /// A 4-D activation from host data.
    fn upload(&self, shape: [usize; 4], data: Vec<f32>) -> Result<Self::Tensor, BackendError>;
    fn download(&self, t: &Self::Tensor) -> Result<HostTensor, BackendError>;
    /// Hands the tensor's values (row-major) to `f`: in place where the data
    /// already lives on the host, through one download otherwise.
    fn read_plane(&self, t: &Self::Tensor, f: &mut dyn FnMut(&[f32])) -> Result<(), BackendError> {
        f(&self.download(t)?.data);
        Ok(())
    }
    fn shape(&self, t: &Self::Tensor) -> [usize; 4];

    /// The network input `[2, 3, Hp, Wp]` from a checked pair of views:
    /// padded as `layout` says and normalised to [-1, 1]. The default builds
    /// it on the host and uploads it; a device backend may upload the raw
    /// pixels (one copy, straight from the views) and convert them there.
    fn prepare_input(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        layout: &PaddedLayout,
    ) -> Result<Self::Tensor, BackendError> {
        let data = crate::input::host_input(left, right, layout);
        self.upload([2, 3, layout.padded_height, layout.padded_width], data)
    }

    /// As [`Backend::prepare_input`] for a raw pair that `maps` (left,
    /// right) rectify first; `layout` is the rectified size's. The default
    /// remaps on the host ([`remap_pair`](crate::depth::rectify::remap_pair));
    /// a device backend may upload the raw pixels and remap them there.
    fn prepare_remapped_input(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        maps: [&Arc<RemapTable>; 2],
        layout: &PaddedLayout,
    ) -> Result<Self::Tensor, BackendError> {
        remapped_on_host(self, left, right, maps, layout)
    }

    /// Whether [`Backend::prepare_remapped_input`] remaps on the device
    /// (else a caller may as well remap on the host itself, once, for all
    /// its passes).
    fn remaps_on_device(&self) -> bool {
        false
    }

    /// A frame starts: device-side stage timing (where there is any)
    /// begins here.
    fn begin_frame(&self) {}
    /// The frame begun on this thread is over (finished or stopped).
    fn end_frame(&self) {}
    /// Waits until the device has finished all the work issued so far (a
    /// no-op where the backend computes as it is called). At a work-unit
    /// boundary it makes the unit's time the device's, and leaves the
    /// device idle for whichever request computes next.
    fn synchronize(&self) -> Result<(), BackendError> {
        Ok(())
    }
    /// The stage `name` ends after the work issued so far.
    fn stage_boundary(&self, _name: &'static str) {}
    /// Each stage since [`Backend::begin_frame`] as the device ran it (GPU
    /// timestamp queries), in order; empty where the backend has none, and
    /// then the host's wall-clock times are the stage times.
    fn device_stage_spans(&self) -> Result<Vec<DeviceSpan>, BackendError> {
        Ok(Vec::new())
    }

    /// Convolution, weight `[co, ci, kh, kw]`, zero padding `(ph, pw)`.
    fn conv2d(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Weight>,
        stride: usize,
        pad: (usize, usize),
        act: Activation,
    ) -> Result<Self::Tensor, BackendError>;
    /// Transposed convolution, weight `[ci, co, kh, kw]`.
    fn conv_transpose2d(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Weight>,
        stride: usize,
        pad: usize,
        act: Activation,
    ) -> Result<Self::Tensor, BackendError>;
    /// `W·x + b` over channels, weight `[out, in]` (a token-wise Linear).
    fn linear(
        &self,
        x: &Self::Tensor,
        w: &Self::Weight,
        b: Option<&Self::Weight>,
        act: Activation,
    ) -> Result<Self::Tensor, BackendError>;
    fn activation(&self, x: Self::Tensor, act: Activation) -> Result<Self::Tensor, BackendError>;
    fn add(&self, a: Self::Tensor, b: &Self::Tensor) -> Result<Self::Tensor, BackendError>;
    fn mul(&self, a: Self::Tensor, b: &Self::Tensor) -> Result<Self::Tensor, BackendError>;
    fn scale(&self, x: &Self::Tensor, s: f32) -> Result<Self::Tensor, BackendError>;
    fn concat(&self, parts: &[&Self::Tensor]) -> Result<Self::Tensor, BackendError>;
    /// A zero tensor.
    fn zeros(&self, shape: [usize; 4]) -> Result<Self::Tensor, BackendError>;
    /// Rows `start..end` of every image and channel.
    fn slice_rows(
        &self,
        x: &Self::Tensor,
        start: usize,
        end: usize,
    ) -> Result<Self::Tensor, BackendError>;
    /// Writes the rows of `src` into `dst` from row `row0` on: a batch-1
    /// `src` into image `batch`, or (with `batch` 0) a `src` of `dst`'s batch
    /// into every image. Banded computation assembles its results so.
    fn write_rows(
        &self,
        dst: &mut Self::Tensor,
        src: &Self::Tensor,
        batch: usize,
        row0: usize,
    ) -> Result<(), BackendError>;
    fn slice_channels(
        &self,
        x: &Self::Tensor,
        start: usize,
        len: usize,
    ) -> Result<Self::Tensor, BackendError>;
    /// One image of a batch, as a batch of 1.
    fn batch_item(&self, x: &Self::Tensor, index: usize) -> Result<Self::Tensor, BackendError>;
    fn group_norm(
        &self,
        x: Self::Tensor,
        groups: usize,
        w: &Self::Weight,
        b: &Self::Weight,
    ) -> Result<Self::Tensor, BackendError>;
    /// Whether [`Backend::add_row_moments`] and [`Backend::group_norm_with`]
    /// give exactly what [`Backend::group_norm`] computes (so GroupNorm
    /// statistics may be gathered band by band, or kept to normalise rows
    /// again later).
    fn gathers_row_moments(&self) -> bool {
        false
    }
    /// Adds the rows of batch-1 `x` to `into` as rows `row0..` (GroupNorm
    /// statistics gathered band by band).
    fn add_row_moments(
        &self,
        _x: &Self::Tensor,
        _row0: usize,
        _into: &mut RowMoments,
    ) -> Result<(), BackendError> {
        Err(BackendError::Unsupported(format!(
            "GroupNorm statistics gathered by bands on {}",
            self.describe()
        )))
    }
    /// GroupNorm (eps 1e-5) of `x` with statistics gathered beforehand.
    fn group_norm_with(
        &self,
        _x: Self::Tensor,
        _groups: usize,
        _moments: &RowMoments,
        _w: &Self::Weight,
        _b: &Self::Weight,
    ) -> Result<Self::Tensor, BackendError> {
        Err(BackendError::Unsupported(format!(
            "GroupNorm with gathered statistics on {}",
            self.describe()
        )))
    }
    /// LayerNorm over channels (eps 1e-5), optionally affine.
    fn layer_norm(
        &self,
        x: &Self::Tensor,
        affine: Option<(&Self::Weight, &Self::Weight)>,
    ) -> Result<Self::Tensor, BackendError>;
    fn avg_pool2(&self, x: &Self::Tensor) -> Result<Self::Tensor, BackendError>;
    /// Bilinear ×2, align_corners = false.
    fn upsample2(&self, x: &Self::Tensor) -> Result<Self::Tensor, BackendError>;
    /// `out + g·a + (1−g)·b` with `g` clamped to [0.01, 0.99] (FeatureFusion).
    fn gate_mix(
        &self,
        out: Self::Tensor,
        gate: &Self::Tensor,
        a: &Self::Tensor,
        b: &Self::Tensor,
    ) -> Result<Self::Tensor, BackendError>;
    /// `(1−z)·h + z·q` (the GRU update).
    fn gru_mix(
        &self,
        h: Self::Tensor,
        z: &Self::Tensor,
        q: &Self::Tensor,
    ) -> Result<Self::Tensor, BackendError>;
    /// `proj(attention(x))` for an already normalised `x`.
    fn attention(
        &self,
        x: &Self::Tensor,
        w: &AttentionWeights<Self::Weight>,
        layout: AttentionLayout,
        cross: bool,
    ) -> Result<Self::Tensor, BackendError>;
    /// Global matching; also returns the probability volume `[1, h, w, w]`
    /// when `keep_probability` (the golden check only). `pinned` lists
    /// `(pixel, column)` pairs whose argmax is taken as given: the golden
    /// check pins near-ties to the reference's choice.
    #[allow(clippy::type_complexity)]
    fn global_matching(
        &self,
        left: &Self::Tensor,
        right: &Self::Tensor,
        allow_negative: bool,
        keep_probability: bool,
        pinned: &[(usize, usize)],
    ) -> Result<(MatchResult<Self::Tensor>, Option<Self::Tensor>), BackendError>;
    /// Correlation lookups of radius 4 at full and half width (two `[1, 9, h, w]`).
    fn correlation(
        &self,
        left: &Self::Tensor,
        right: &Self::Tensor,
        disparity: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor), BackendError>;
    /// `([disp/100·mask, logit(mask·conf, 0.1)], mask)` with `mask = conf > 0.2`.
    fn global_refine_input(
        &self,
        disparity: &Self::Tensor,
        confidence: &Self::Tensor,
    ) -> Result<(Self::Tensor, Self::Tensor), BackendError>;
    /// `(raw, clamped)` of `mask·disp + (1−mask)·update`.
    fn global_refine_merge(
        &self,
        disparity: &Self::Tensor,
        confidence: &Self::Tensor,
        update: &Self::Tensor,
        clamp: bool,
    ) -> Result<(Self::Tensor, Self::Tensor), BackendError>;
    /// `[logit(conf, 0.01), logit(occ, 0.01)]`.
    fn confidence_logits(
        &self,
        confidence: &Self::Tensor,
        occlusion: &Self::Tensor,
    ) -> Result<Self::Tensor, BackendError>;
    /// Applies one refinement update: `disp + delta`, `σ(dc + cl)`, `σ(do + ol)`,
    /// then the clamp (if `clamp`) and the in-image occlusion test.
    fn local_update(
        &self,
        disparity: &Self::Tensor,
        delta: &Self::Tensor,
        conf_occ_update: &Self::Tensor,
        logits: &Self::Tensor,
        clamp: bool,
    ) -> Result<LocalStep<Self::Tensor>, BackendError>;
    /// Convex 3×3 combination of single-channel maps at the mask's resolution
    /// (`factor` = mask size / map size), each map scaled by `scales[i]` first.
    fn convex_combine(
        &self,
        values: &[&Self::Tensor],
        scales: &[f32],
        mask: &Self::Tensor,
        factor: usize,
    ) -> Result<Vec<Self::Tensor>, BackendError>;
}
