//! The public entry point: load a checkpoint, run stereo pairs of any size.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::backend::cpu::CpuBackend;
use crate::backend::{Backend, BackendError};
use crate::checkpoint::{self, CheckpointError, LoadProgress, TensorMap};
use crate::depth::rectify::{RectifyError, RemapTable};
use crate::input::normalise;
pub use crate::input::{ImageView, PixelOrder, ViewError};
use crate::network::band::BAND_FLOATS;
use crate::network::band::UnitGate;
use crate::network::params::{MissingParam, ParamSource};
use crate::network::{ForwardOptions, HOLD_LEFT_2X_FLOATS, Network, NetworkConfig, Pins, Tap};
use crate::padding::{PaddedLayout, pad_image};

/// Refinement iterations the released models are trained with.
pub const MAX_ITERATIONS: usize = 3;

/// Errors of [`Model::load`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoadError {
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("moving weights to the backend: {0}")]
    Backend(#[from] BackendError),
    #[error(transparent)]
    Param(#[from] MissingParam),
}

/// Errors of [`Model::infer`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum InferError {
    #[error("left image is {left_w}x{left_h} but right image is {right_w}x{right_h}")]
    SizeMismatch {
        left_w: usize,
        left_h: usize,
        right_w: usize,
        right_h: usize,
    },
    #[error("image of {width}x{height} pixels: both sides must be at least 1")]
    Empty { width: usize, height: usize },
    #[error(
        "image buffer of {len} bytes is too short for {width}x{height} pixels with row stride {stride}"
    )]
    ShortBuffer {
        len: usize,
        width: usize,
        height: usize,
        stride: usize,
    },
    #[error("stopped between work units: {0}")]
    Stopped(String),
    #[error("output plane of {len} values does not hold {width}x{height}")]
    OutputSize {
        len: usize,
        width: usize,
        height: usize,
    },
    #[error("{iterations} refinement iterations requested; 0 to {MAX_ITERATIONS} are supported")]
    Iterations { iterations: usize },
    #[error("network: {0}")]
    Backend(#[from] BackendError),
    #[error("rectifying the pair: {0}")]
    Remap(RectifyError),
    #[error("a remapped pair's intermediates cannot be recorded")]
    RemapRecorded,
}

impl From<ViewError> for InferError {
    fn from(e: ViewError) -> Self {
        match e {
            ViewError::Empty { width, height } => InferError::Empty { width, height },
            ViewError::ShortBuffer {
                len,
                width,
                height,
                stride,
            } => InferError::ShortBuffer {
                len,
                width,
                height,
                stride,
            },
        }
    }
}

/// Options of one inference.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InferOptions {
    /// Local refinement iterations, 0 to 3.
    pub iterations: usize,
    /// Allow negative disparities: no `j > i` mask, no `max(·, 0)` clamps.
    pub allow_negative: bool,
    /// Floats per intermediate of the row-banded stages (stem, upsampling):
    /// smaller saves memory on large frames at the cost of recomputed halos.
    pub band_floats: usize,
    /// Floats per intermediate of the upsampling's bands (taller bands
    /// recompute fewer halo rows of the left 1/2-scale features).
    pub upsample_band_floats: usize,
    /// Largest left 1/2-scale feature map (C·H/2·W/2 floats) kept from the
    /// stem to the upsampling; a larger one is computed again there, which
    /// lowers the peak memory of large frames for a few percent more time.
    pub hold_left_2x_floats: usize,
    /// Gather the stem's GroupNorm statistics band by band and compute the
    /// pre-norm features again instead of holding them (CPU backend only;
    /// same values, less memory, more time). The planner sets it.
    pub stem_two_pass: bool,
    /// Rows of 1/4 scale per work unit of the global matching (0: one unit).
    pub match_band_rows: usize,
}

impl Default for InferOptions {
    fn default() -> Self {
        Self {
            iterations: MAX_ITERATIONS,
            allow_negative: false,
            band_floats: BAND_FLOATS,
            upsample_band_floats: BAND_FLOATS,
            hold_left_2x_floats: HOLD_LEFT_2X_FLOATS,
            stem_two_pass: false,
            match_band_rows: 0,
        }
    }
}

/// Caller-owned destinations of [`Model::infer_into`]: each present slice
/// receives one full-resolution plane (`width · height` values, row-major).
#[derive(Debug, Default)]
pub struct OutputPlanes<'a> {
    pub disparity: Option<&'a mut [f32]>,
    pub confidence: Option<&'a mut [f32]>,
    pub occlusion: Option<&'a mut [f32]>,
}

/// Full-resolution results, row-major, `width × height` each.
#[derive(Clone, Debug)]
pub struct DepthMaps {
    pub width: usize,
    pub height: usize,
    /// Disparity in pixels of the left image.
    pub disparity: Vec<f32>,
    /// Probability that the disparity error is below 4 px.
    pub confidence: Vec<f32>,
    /// ≈ 1 where the pixel is visible in the right image, ≈ 0 where occluded.
    pub occlusion: Vec<f32>,
    /// Wall time per stage, in order (`padding`, the network stages, `output`).
    pub stage_times: Vec<(&'static str, Duration)>,
}

/// A loaded S²M² network on a backend.
#[derive(Debug)]
pub struct Model<B: Backend = CpuBackend> {
    backend: B,
    network: Network<B::Weight>,
}

/// Moves checkpoint tensors onto the backend as the network asks for them.
struct CheckpointSource<'a, B: Backend> {
    backend: &'a B,
    tensors: TensorMap,
}

impl<B: Backend> ParamSource for CheckpointSource<'_, B> {
    type Param = B::Weight;
    fn param(&mut self, name: &str, shape: &[usize]) -> Result<B::Weight, MissingParam> {
        let missing = |reason: String| MissingParam {
            name: name.to_string(),
            shape: shape.to_vec(),
            reason,
        };
        let t = self
            .tensors
            .remove(name)
            .ok_or_else(|| missing("not in the checkpoint".into()))?;
        self.backend.weight(t).map_err(|e| missing(e.to_string()))
    }
}

impl Model<CpuBackend> {
    /// Loads a `.pth` or `.safetensors` checkpoint onto the CPU backend.
    pub fn load(path: &Path) -> Result<Self, LoadError> {
        Self::load_with(CpuBackend, path, &mut |_| {})
    }
}

impl<B: Backend> Model<B> {
    /// Loads a checkpoint onto `backend`, reporting progress.
    pub fn load_with(
        backend: B,
        path: &Path,
        progress: &mut dyn FnMut(LoadProgress),
    ) -> Result<Self, LoadError> {
        let tensors = checkpoint::load_tensors(path, progress)?;
        Self::from_tensors(backend, tensors)
    }

    /// Builds the model from named tensors, checking names and shapes first.
    pub fn from_tensors(backend: B, tensors: TensorMap) -> Result<Self, LoadError> {
        let (channels, blocks) = checkpoint::detect_config(&tensors)?;
        let config = NetworkConfig { channels, blocks };
        checkpoint::validate(&tensors, &config.expected_parameters())?;
        let mut source = CheckpointSource {
            backend: &backend,
            tensors,
        };
        let network = Network::load(&mut source, config)?;
        Ok(Self { backend, network })
    }

    pub fn config(&self) -> NetworkConfig {
        self.network.config
    }

    pub fn backend(&self) -> &B {
        &self.backend
    }

    /// Disparity, confidence and occlusion for a rectified pair of any size.
    pub fn infer<'a>(
        &self,
        left: impl Into<ImageView<'a>>,
        right: impl Into<ImageView<'a>>,
        opts: &InferOptions,
    ) -> Result<DepthMaps, InferError> {
        self.infer_recorded(left.into(), right.into(), opts, None, &Pins::default())
    }

    /// As [`Model::infer`], writing the planes into the caller's slices (for
    /// instance a shared-memory response) instead of allocating them; planes
    /// left `None` are not written. Returns the per-stage wall times.
    pub fn infer_into(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        planes: OutputPlanes<'_>,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        self.run(
            left,
            right,
            None,
            opts,
            None,
            &Pins::default(),
            planes,
            None,
        )
    }

    /// As [`Model::infer_into`], telling `gate` of every work unit's end:
    /// a scheduler runs other requests there, and an error from the gate
    /// stops this pass (its error is returned).
    pub fn infer_into_gated(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        planes: OutputPlanes<'_>,
        gate: &dyn UnitGate,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        self.run(
            left,
            right,
            None,
            opts,
            None,
            &Pins::default(),
            planes,
            Some(gate),
        )
    }

    /// As [`Model::infer_into_gated`] for a raw pair that `maps` (left,
    /// right) rectify first: the planes are the rectified size's. The
    /// backend remaps where it builds the network input (on the device for
    /// wgpu), and the time is the `padding` stage's.
    pub fn infer_remapped_into_gated(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        maps: [&Arc<RemapTable>; 2],
        opts: &InferOptions,
        planes: OutputPlanes<'_>,
        gate: Option<&dyn UnitGate>,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        self.run(
            left,
            right,
            Some(maps),
            opts,
            None,
            &Pins::default(),
            planes,
            gate,
        )
    }

    /// As [`Model::infer`], telling `gate` of every work unit's end (an
    /// error from the gate stops the pass).
    pub fn infer_gated(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        gate: &dyn UnitGate,
    ) -> Result<DepthMaps, InferError> {
        self.run_into_maps(left, right, opts, None, &Pins::default(), Some(gate))
    }

    /// As [`Model::infer`], handing every named intermediate to `tap` and
    /// taking the decisions in `pins` as given (the golden check).
    pub fn infer_recorded(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        tap: Tap<'_, B::Tensor>,
        pins: &Pins<'_>,
    ) -> Result<DepthMaps, InferError> {
        self.run_into_maps(left, right, opts, tap, pins, None)
    }

    /// [`Model::run`] into newly allocated planes.
    fn run_into_maps(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        opts: &InferOptions,
        tap: Tap<'_, B::Tensor>,
        pins: &Pins<'_>,
        gate: Option<&dyn UnitGate>,
    ) -> Result<DepthMaps, InferError> {
        let n = left.width * left.height;
        let (mut disparity, mut confidence, mut occlusion) =
            (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
        let planes = OutputPlanes {
            disparity: Some(&mut disparity),
            confidence: Some(&mut confidence),
            occlusion: Some(&mut occlusion),
        };
        let stage_times = self.run(left, right, None, opts, tap, pins, planes, gate)?;
        Ok(DepthMaps {
            width: left.width,
            height: left.height,
            disparity,
            confidence,
            occlusion,
            stage_times,
        })
    }

    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        left: ImageView<'_>,
        right: ImageView<'_>,
        remap: Option<[&Arc<RemapTable>; 2]>,
        opts: &InferOptions,
        tap: Tap<'_, B::Tensor>,
        pins: &Pins<'_>,
        planes: OutputPlanes<'_>,
        gate: Option<&dyn UnitGate>,
    ) -> Result<Vec<(&'static str, Duration)>, InferError> {
        left.check()?;
        right.check()?;
        if (left.width, left.height) != (right.width, right.height) {
            return Err(InferError::SizeMismatch {
                left_w: left.width,
                left_h: left.height,
                right_w: right.width,
                right_h: right.height,
            });
        }
        if opts.iterations > MAX_ITERATIONS {
            return Err(InferError::Iterations {
                iterations: opts.iterations,
            });
        }
        let (width, height) = match remap {
            None => (left.width, left.height),
            Some([l, r]) => {
                if (l.width, l.height) != (r.width, r.height) {
                    return Err(InferError::Remap(RectifyError::PairSize {
                        left: (l.width, l.height),
                        right: (r.width, r.height),
                    }));
                }
                (l.width, l.height)
            }
        };
        for plane in [&planes.disparity, &planes.confidence, &planes.occlusion]
            .into_iter()
            .flatten()
        {
            if plane.len() != width * height {
                return Err(InferError::OutputSize {
                    len: plane.len(),
                    width,
                    height,
                });
            }
        }
        let started = Instant::now();
        let layout = PaddedLayout::new(width, height);
        let (hp, wp) = (layout.padded_height, layout.padded_width);
        let mut tap = tap;
        let images = match (tap.as_mut(), remap) {
            (None, Some(maps)) => self
                .backend
                .prepare_remapped_input(left, right, maps, &layout)?,
            (Some(_), Some(_)) => {
                return Err(InferError::RemapRecorded);
            }
            // Recording: the padded images are stages of their own.
            (Some(f), None) => {
                let mut input = Vec::with_capacity(2 * 3 * hp * wp);
                for (view, name) in [(left, "pad.left"), (right, "pad.right")] {
                    let padded = pad_image(&layout, |x, y| view.pixel(x, y));
                    f(name, &self.backend.upload([1, 3, hp, wp], padded.clone())?);
                    input.extend(padded.into_iter().map(normalise));
                }
                self.backend.upload([2, 3, hp, wp], input)?
            }
            (None, None) => self.backend.prepare_input(left, right, &layout)?,
        };
        let mut stage_times = vec![("padding", started.elapsed())];
        let out = self.network.forward(
            &self.backend,
            images,
            ForwardOptions {
                iterations: opts.iterations,
                allow_negative: opts.allow_negative,
                pinned_matches: pins.matches,
                pinned_mask: pins.mask,
                pinned_visible: pins.visible,
                band_floats: opts.band_floats,
                upsample_band_floats: opts.upsample_band_floats,
                hold_left_2x_floats: opts.hold_left_2x_floats,
                match_band_rows: opts.match_band_rows,
                stem_two_pass: opts.stem_two_pass,
                gate,
            },
            tap,
        )?;
        stage_times.extend(out.stage_times);
        let started = Instant::now();
        for (tensor, dst) in [
            (&out.disparity, planes.disparity),
            (&out.confidence, planes.confidence),
            (&out.occlusion, planes.occlusion),
        ] {
            if let Some(dst) = dst {
                self.backend
                    .read_plane(tensor, &mut |padded| layout.crop_into(padded, dst))?;
            }
        }
        stage_times.push(("output", started.elapsed()));
        Ok(stage_times)
    }
}
