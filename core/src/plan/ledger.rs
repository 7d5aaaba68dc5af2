//! A shape-only evaluator of the graph: it implements [`Backend`] on shapes
//! alone — no values, no kernels — and keeps a ledger of the bytes every
//! tensor holds while it lives, each operation's scratch and arithmetic, and
//! the work units the executor's gate calls cut the pass into. The planner
//! runs the real graph code on it, so its units and memory are those of the
//! executor by construction, not a second description that could drift.
//!
//! The scratch figures mirror the CPU backend's kernels (im2col bands,
//! attention projections, per-thread Sinkhorn matrices); a device backend
//! holds its tensors the same way, and its scratch is smaller.

use std::sync::{Arc, Mutex, MutexGuard};

use crate::backend::{
    Activation, AttentionLayout, AttentionWeights, Backend, BackendError, LocalStep, MatchResult,
    RowMoments,
};
use crate::input::ImageView;
use crate::network::band::UnitGate;
use crate::padding::PaddedLayout;
use crate::tensor::HostTensor;

/// Floats of one im2col band of the CPU convolution (its `IM2COL_BUDGET`).
const IM2COL_FLOATS: usize = 4 << 20;

/// One work unit as the ledger saw it.
#[derive(Clone, Debug, PartialEq)]
pub struct LedgerUnit {
    pub stage: &'static str,
    /// Floating-point operations of the unit.
    pub flops: f64,
    /// Most bytes held at once during the unit (tensors and scratch).
    pub peak_bytes: u64,
    /// Bytes held when the unit ended.
    pub live_bytes: u64,
}

#[derive(Debug, Default)]
struct State {
    live: u64,
    peak: u64,
    unit_peak: u64,
    unit_flops: f64,
    units: Vec<LedgerUnit>,
}

impl State {
    fn touch(&mut self, transient: u64) {
        let now = self.live + transient;
        self.peak = self.peak.max(now);
        self.unit_peak = self.unit_peak.max(now);
    }
}

/// What one shape-only pass found.
#[derive(Clone, Debug, PartialEq)]
pub struct LedgerReport {
    pub peak_bytes: u64,
    pub units: Vec<LedgerUnit>,
}

/// The shape-only backend. `threads` sizes the per-thread scratch.
#[derive(Debug)]
pub struct LedgerBackend {
    state: Arc<Mutex<State>>,
    threads: usize,
    /// Stands for a backend that gathers GroupNorm statistics by rows.
    row_moments: bool,
}

/// A tensor of the ledger: a shape, and its bytes while it lives.
#[derive(Debug)]
pub struct LedgerTensor {
    shape: [usize; 4],
    state: Arc<Mutex<State>>,
}

impl Drop for LedgerTensor {
    fn drop(&mut self) {
        let bytes = bytes_of(self.shape);
        let mut s = lock(&self.state);
        s.live = s.live.saturating_sub(bytes);
    }
}

fn lock(state: &Mutex<State>) -> MutexGuard<'_, State> {
    // A poisoned ledger only means a panic elsewhere; its numbers are still whole.
    state.lock().unwrap_or_else(|p| p.into_inner())
}

fn bytes_of(shape: [usize; 4]) -> u64 {
    (shape.iter().product::<usize>() * 4) as u64
}

fn floats_bytes(floats: usize) -> u64 {
    (floats * 4) as u64
}

impl LedgerBackend {
    /// A ledger for a backend with `threads` workers; `row_moments` as
    /// [`Backend::gathers_row_moments`] of the backend planned for.
    pub fn new(threads: usize, row_moments: bool) -> Self {
        Self {
            state: Arc::new(Mutex::new(State::default())),
            threads: threads.max(1),
            row_moments,
        }
    }

    fn state(&self) -> MutexGuard<'_, State> {
        lock(&self.state)
    }

    /// A new tensor of `shape`, with `scratch` bytes held beside it while
    /// the operation runs and `flops` of work.
    fn make(&self, shape: [usize; 4], scratch: u64, flops: f64) -> LedgerTensor {
        let mut s = self.state();
        s.live += bytes_of(shape);
        s.touch(scratch);
        s.unit_flops += flops;
        drop(s);
        LedgerTensor {
            shape,
            state: Arc::clone(&self.state),
        }
    }

    /// `x` reshaped in place (same bytes) after `flops` of work.
    fn reuse(&self, mut x: LedgerTensor, shape: [usize; 4], flops: f64) -> LedgerTensor {
        let mut s = self.state();
        s.live = s.live.saturating_sub(bytes_of(x.shape)) + bytes_of(shape);
        s.touch(0);
        s.unit_flops += flops;
        drop(s);
        x.shape = shape;
        x
    }

    /// Bytes held by the caller outside the graph (the output planes).
    pub fn hold(&self, bytes: u64) {
        let mut s = self.state();
        s.live += bytes;
        s.touch(0);
    }

    /// The pass's figures (it ends at its last gate call: the final stage
    /// boundary).
    pub fn finish(&self) -> LedgerReport {
        let s = self.state();
        LedgerReport {
            peak_bytes: s.peak,
            units: s.units.clone(),
        }
    }
}

impl UnitGate for LedgerBackend {
    fn unit_done(&self, stage: &'static str) -> Result<(), BackendError> {
        let mut s = self.state();
        let unit = LedgerUnit {
            stage,
            flops: s.unit_flops,
            peak_bytes: s.unit_peak,
            live_bytes: s.live,
        };
        s.units.push(unit);
        s.unit_flops = 0.0;
        s.unit_peak = s.live;
        Ok(())
    }
}

fn numel(s: [usize; 4]) -> f64 {
    s.iter().product::<usize>() as f64
}

fn conv_out(
    h: usize,
    w: usize,
    k: (usize, usize),
    stride: usize,
    pad: (usize, usize),
) -> (usize, usize) {
    let ho = (h + 2 * pad.0).saturating_sub(k.0) / stride.max(1) + 1;
    let wo = (w + 2 * pad.1).saturating_sub(k.1) / stride.max(1) + 1;
    (ho, wo)
}

impl LedgerBackend {
    /// The CPU convolution's im2col band for `k = ci·kh·kw` over `ho × wo`.
    fn im2col_bytes(k: usize, ho: usize, wo: usize, pointwise: bool) -> u64 {
        if pointwise {
            return 0;
        }
        let rows = (IM2COL_FLOATS / (k * wo).max(1)).clamp(1, ho.max(1));
        floats_bytes(k * rows * wo)
    }
}

impl Backend for LedgerBackend {
    type Tensor = LedgerTensor;
    type Weight = Vec<usize>;

    fn describe(&self) -> String {
        "ledger (shapes only)".into()
    }
    fn weight(&self, t: HostTensor) -> Result<Vec<usize>, BackendError> {
        Ok(t.shape)
    }
    fn weight_shape<'a>(&self, w: &'a Vec<usize>) -> &'a [usize] {
        w
    }
    fn upload(&self, shape: [usize; 4], _data: Vec<f32>) -> Result<LedgerTensor, BackendError> {
        Ok(self.make(shape, 0, 0.0))
    }
    fn download(&self, _t: &LedgerTensor) -> Result<HostTensor, BackendError> {
        Err(BackendError::Unsupported("download from the ledger".into()))
    }
    fn read_plane(
        &self,
        _t: &LedgerTensor,
        _f: &mut dyn FnMut(&[f32]),
    ) -> Result<(), BackendError> {
        Ok(())
    }
    fn shape(&self, t: &LedgerTensor) -> [usize; 4] {
        t.shape
    }
    fn prepare_input(
        &self,
        _left: ImageView<'_>,
        _right: ImageView<'_>,
        layout: &PaddedLayout,
    ) -> Result<LedgerTensor, BackendError> {
        let shape = [2, 3, layout.padded_height, layout.padded_width];
        // The host builds one image's plane beside the pair's buffer.
        Ok(self.make(shape, bytes_of(shape) / 2, 0.0))
    }

    fn conv2d(
        &self,
        x: &LedgerTensor,
        w: &Vec<usize>,
        _b: Option<&Vec<usize>>,
        stride: usize,
        pad: (usize, usize),
        _act: Activation,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, ci, h, wd] = x.shape;
        let (co, kh, kw) = (w[0], w[2], w[3]);
        let (ho, wo) = conv_out(h, wd, (kh, kw), stride, pad);
        let k = ci * kh * kw;
        let pointwise = kh == 1 && kw == 1 && stride == 1 && pad == (0, 0);
        let flops = 2.0 * (n * co * k * ho * wo) as f64;
        Ok(self.make(
            [n, co, ho, wo],
            Self::im2col_bytes(k, ho, wo, pointwise),
            flops,
        ))
    }
    fn conv_transpose2d(
        &self,
        x: &LedgerTensor,
        w: &Vec<usize>,
        _b: Option<&Vec<usize>>,
        stride: usize,
        pad: usize,
        _act: Activation,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, ci, h, wd] = x.shape;
        let (co, kh, kw) = (w[1], w[2], w[3]);
        let flops = 2.0 * (n * ci * co * kh * kw * h * wd) as f64;
        if stride == 1 {
            // As a convolution with the kernel flipped.
            let (ho, wo) = conv_out(h, wd, (kh, kw), 1, (kh - 1 - pad, kw - 1 - pad));
            let k = ci * kh * kw;
            return Ok(self.make([n, co, ho, wo], Self::im2col_bytes(k, ho, wo, false), flops));
        }
        // Blocks: one product of all taps per input pixel, then painted.
        let scratch = floats_bytes(co * kh * kw * h * wd);
        Ok(self.make([n, co, h * stride, wd * stride], scratch, flops))
    }
    fn linear(
        &self,
        x: &LedgerTensor,
        w: &Vec<usize>,
        _b: Option<&Vec<usize>>,
        _act: Activation,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, ci, h, wd] = x.shape;
        let co = w[0];
        Ok(self.make([n, co, h, wd], 0, 2.0 * (n * co * ci * h * wd) as f64))
    }
    fn activation(&self, x: LedgerTensor, _act: Activation) -> Result<LedgerTensor, BackendError> {
        let s = x.shape;
        Ok(self.reuse(x, s, numel(s)))
    }
    fn add(&self, a: LedgerTensor, _b: &LedgerTensor) -> Result<LedgerTensor, BackendError> {
        let s = a.shape;
        Ok(self.reuse(a, s, numel(s)))
    }
    fn mul(&self, a: LedgerTensor, _b: &LedgerTensor) -> Result<LedgerTensor, BackendError> {
        let s = a.shape;
        Ok(self.reuse(a, s, numel(s)))
    }
    fn scale(&self, x: &LedgerTensor, _s: f32) -> Result<LedgerTensor, BackendError> {
        Ok(self.make(x.shape, 0, numel(x.shape)))
    }
    fn concat(&self, parts: &[&LedgerTensor]) -> Result<LedgerTensor, BackendError> {
        let first = parts
            .first()
            .ok_or_else(|| BackendError::Shape("concat of nothing".into()))?;
        let c = parts.iter().map(|p| p.shape[1]).sum();
        let [n, _, h, w] = first.shape;
        Ok(self.make([n, c, h, w], 0, 0.0))
    }
    fn zeros(&self, shape: [usize; 4]) -> Result<LedgerTensor, BackendError> {
        Ok(self.make(shape, 0, 0.0))
    }
    fn slice_rows(
        &self,
        x: &LedgerTensor,
        start: usize,
        end: usize,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, c, _, w] = x.shape;
        Ok(self.make([n, c, end.saturating_sub(start), w], 0, 0.0))
    }
    fn write_rows(
        &self,
        _dst: &mut LedgerTensor,
        _src: &LedgerTensor,
        _batch: usize,
        _row0: usize,
    ) -> Result<(), BackendError> {
        Ok(())
    }
    fn slice_channels(
        &self,
        x: &LedgerTensor,
        _start: usize,
        len: usize,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, _, h, w] = x.shape;
        Ok(self.make([n, len, h, w], 0, 0.0))
    }
    fn batch_item(&self, x: &LedgerTensor, _index: usize) -> Result<LedgerTensor, BackendError> {
        let [_, c, h, w] = x.shape;
        Ok(self.make([1, c, h, w], 0, 0.0))
    }
    fn group_norm(
        &self,
        x: LedgerTensor,
        _groups: usize,
        _w: &Vec<usize>,
        _b: &Vec<usize>,
    ) -> Result<LedgerTensor, BackendError> {
        let s = x.shape;
        Ok(self.reuse(x, s, 4.0 * numel(s)))
    }
    fn gathers_row_moments(&self) -> bool {
        self.row_moments
    }
    fn add_row_moments(
        &self,
        x: &LedgerTensor,
        _row0: usize,
        _into: &mut RowMoments,
    ) -> Result<(), BackendError> {
        let mut s = self.state();
        s.unit_flops += 2.0 * numel(x.shape);
        Ok(())
    }
    fn group_norm_with(
        &self,
        x: LedgerTensor,
        _groups: usize,
        _moments: &RowMoments,
        _w: &Vec<usize>,
        _b: &Vec<usize>,
    ) -> Result<LedgerTensor, BackendError> {
        let s = x.shape;
        Ok(self.reuse(x, s, 2.0 * numel(s)))
    }
    fn layer_norm(
        &self,
        x: &LedgerTensor,
        _affine: Option<(&Vec<usize>, &Vec<usize>)>,
    ) -> Result<LedgerTensor, BackendError> {
        Ok(self.make(x.shape, 0, 5.0 * numel(x.shape)))
    }
    fn avg_pool2(&self, x: &LedgerTensor) -> Result<LedgerTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        Ok(self.make([n, c, h / 2, w / 2], 0, numel(x.shape)))
    }
    fn upsample2(&self, x: &LedgerTensor) -> Result<LedgerTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        Ok(self.make([n, c, 2 * h, 2 * w], 0, 8.0 * numel(x.shape)))
    }
    fn gate_mix(
        &self,
        out: LedgerTensor,
        _gate: &LedgerTensor,
        _a: &LedgerTensor,
        _b: &LedgerTensor,
    ) -> Result<LedgerTensor, BackendError> {
        let s = out.shape;
        Ok(self.reuse(out, s, 4.0 * numel(s)))
    }
    fn gru_mix(
        &self,
        h: LedgerTensor,
        _z: &LedgerTensor,
        _q: &LedgerTensor,
    ) -> Result<LedgerTensor, BackendError> {
        let s = h.shape;
        Ok(self.reuse(h, s, 3.0 * numel(s)))
    }
    fn attention(
        &self,
        x: &LedgerTensor,
        w: &AttentionWeights<Vec<usize>>,
        layout: AttentionLayout,
        _cross: bool,
    ) -> Result<LedgerTensor, BackendError> {
        let [n, d, h, wd] = x.shape;
        let seq = match layout {
            AttentionLayout::Row => wd,
            AttentionLayout::Grid => h * wd,
        };
        let tokens = (n * h * wd) as f64;
        // q, k, v projections and the output projection, then scores and
        // weighted values over each sequence.
        let flops = 8.0 * tokens * (d * d) as f64 + 4.0 * tokens * (seq * d) as f64;
        // q, k, v and the attended values are held while the op runs.
        let _ = w;
        let scratch = 4 * bytes_of(x.shape) + floats_bytes(self.threads * (1 << 18));
        Ok(self.make(x.shape, scratch, flops))
    }
    fn global_matching(
        &self,
        left: &LedgerTensor,
        _right: &LedgerTensor,
        _allow_negative: bool,
        keep_probability: bool,
        _pinned: &[(usize, usize)],
    ) -> Result<(MatchResult<LedgerTensor>, Option<LedgerTensor>), BackendError> {
        let [_, c, h, w] = left.shape;
        let m = w + 1;
        // Scores, then three Sinkhorn rounds of exp/log over the (w+1)² matrix.
        let flops = 2.0 * (h * w * w * c) as f64 + 30.0 * (h * m * m) as f64;
        let scratch = floats_bytes(self.threads.min(h.max(1)) * m * m);
        let plane = [1, 1, h, w];
        let disparity = self.make(plane, scratch, flops);
        let confidence = self.make(plane, 0, 0.0);
        let occlusion = self.make(plane, 0, 0.0);
        let prob = keep_probability.then(|| self.make([1, h, w, w], 0, 0.0));
        Ok((
            MatchResult {
                disparity,
                confidence,
                occlusion,
            },
            prob,
        ))
    }
    fn correlation(
        &self,
        left: &LedgerTensor,
        _right: &LedgerTensor,
        _disparity: &LedgerTensor,
    ) -> Result<(LedgerTensor, LedgerTensor), BackendError> {
        let [_, c, h, w] = left.shape;
        let flops = 2.0 * 18.0 * (c * h * w) as f64 * 2.0;
        let scratch = floats_bytes(self.threads * 3 * w * c);
        let a = self.make([1, 9, h, w], scratch, flops);
        let b = self.make([1, 9, h, w], 0, 0.0);
        Ok((a, b))
    }
    fn global_refine_input(
        &self,
        disparity: &LedgerTensor,
        _confidence: &LedgerTensor,
    ) -> Result<(LedgerTensor, LedgerTensor), BackendError> {
        let [_, _, h, w] = disparity.shape;
        Ok((
            self.make([1, 2, h, w], 0, 0.0),
            self.make([1, 1, h, w], 0, 0.0),
        ))
    }
    fn global_refine_merge(
        &self,
        disparity: &LedgerTensor,
        _confidence: &LedgerTensor,
        _update: &LedgerTensor,
        _clamp: bool,
    ) -> Result<(LedgerTensor, LedgerTensor), BackendError> {
        let s = disparity.shape;
        Ok((self.make(s, 0, 0.0), self.make(s, 0, 0.0)))
    }
    fn confidence_logits(
        &self,
        confidence: &LedgerTensor,
        _occlusion: &LedgerTensor,
    ) -> Result<LedgerTensor, BackendError> {
        let [_, _, h, w] = confidence.shape;
        Ok(self.make([1, 2, h, w], 0, 0.0))
    }
    fn local_update(
        &self,
        disparity: &LedgerTensor,
        _delta: &LedgerTensor,
        _conf_occ_update: &LedgerTensor,
        _logits: &LedgerTensor,
        _clamp: bool,
    ) -> Result<LocalStep<LedgerTensor>, BackendError> {
        let s = disparity.shape;
        Ok(LocalStep {
            disparity_raw: self.make(s, 0, 0.0),
            disparity: self.make(s, 0, 0.0),
            confidence: self.make(s, 0, 0.0),
            occlusion_raw: self.make(s, 0, 0.0),
            occlusion: self.make(s, 0, 0.0),
        })
    }
    fn convex_combine(
        &self,
        values: &[&LedgerTensor],
        _scales: &[f32],
        mask: &LedgerTensor,
        _factor: usize,
    ) -> Result<Vec<LedgerTensor>, BackendError> {
        let [_, _, h, w] = mask.shape;
        let flops = 18.0 * (h * w * values.len()) as f64;
        Ok(values
            .iter()
            .enumerate()
            .map(|(i, _)| self.make([1, 1, h, w], 0, if i == 0 { flops } else { 0.0 }))
            .collect())
    }
}
