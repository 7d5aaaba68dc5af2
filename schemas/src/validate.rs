//! The one check of an untrusted request header against its payload.
//!
//! Everything in a [`RequestHeader`] comes from another process. Before the
//! daemon reads a single pixel it calls [`validate_request`], which uses checked
//! arithmetic only and answers either a [`FrameLayout`] — whose every row lies
//! inside the payload — or a [`RequestError`] whose [`reason`](RequestError::reason)
//! goes back to the client in the response header.

use core::fmt;

use crate::codes::{Engine, Outputs, PixelFormat, Reason};
use crate::header::{
    ENGINE_DAEMON_DEFAULT, ITERATIONS_SERVER_DEFAULT, MAX_DISPARITY_DEFAULT,
    MAX_REFINEMENT_ITERATIONS, MAX_TILING_STRIPS, MEMORY_BUDGET_DAEMON, PREVIEW_SCALE_AUTO,
    PREVIEW_SCALE_DEFAULT, RequestHeader, TILING_AUTO,
};
use crate::{MIN_PROTOCOL_VERSION, PROTOCOL_MAGIC, PROTOCOL_VERSION};

const _: () = assert!(usize::BITS >= 32);

/// What the daemon accepts at most.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest accepted image width in pixels.
    pub max_width: u32,
    /// Largest accepted image height in pixels.
    pub max_height: u32,
    /// Largest accepted request payload in bytes.
    pub max_payload_bytes: usize,
    /// The daemon's working-memory budget in bytes, the most a request's
    /// `memory_budget_mib` may ask for; `None` = no daemon budget, any request
    /// budget is accepted.
    pub max_memory_budget: Option<u64>,
    /// Whether the daemon serves the S²M² network (it has a checkpoint); a
    /// request that asks for it otherwise is [`Reason::EngineUnavailable`].
    pub network: bool,
}

impl Limits {
    /// Limits for frames up to `max_width` × `max_height`, allowing a payload of
    /// two images of up to 4 bytes per pixel (3-byte pixels plus room for
    /// padded row strides): `2 · max_width · max_height · 4`, saturating; no
    /// memory budget; the network served.
    pub fn for_max_frame(max_width: u32, max_height: u32) -> Limits {
        let per_image = u64::from(max_width)
            .saturating_mul(u64::from(max_height))
            .saturating_mul(4);
        let bytes = per_image.saturating_mul(2);
        Limits {
            max_width,
            max_height,
            max_payload_bytes: usize::try_from(bytes).unwrap_or(usize::MAX),
            max_memory_budget: None,
            network: true,
        }
    }
}

/// Widest disparity range the classical engine searches (`max − min`).
pub const MAX_DISPARITY_SPAN: i32 = 4096;

/// The disparities the classical engine searches: `min ≤ d < max`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DisparityRange {
    /// Smallest disparity searched.
    pub min: i32,
    /// One past the largest disparity searched.
    pub max: i32,
}

impl DisparityRange {
    /// How many disparities are searched (`max − min`, ≥ 1 when valid).
    pub fn count(&self) -> u32 {
        u32::try_from(i64::from(self.max) - i64::from(self.min)).unwrap_or(0)
    }
}

/// The `max_disparity` a request with `max_disparity` = 0 gets for a frame
/// `width` pixels wide and its `min_disparity`: a quarter of the width
/// rounded up to a multiple of 16, at least `min + 16`, at most the width
/// and at most `min + 4096` ([`MAX_DISPARITY_SPAN`]). With `min` = 0 it is
/// always a valid range.
pub fn default_max_disparity(width: u32, min: i32) -> i32 {
    let quarter = i64::from(width.div_ceil(4).div_ceil(16).max(1)) * 16;
    let min = i64::from(min);
    let max = quarter
        .max(min + 16)
        .min(i64::from(width))
        .min(min + i64::from(MAX_DISPARITY_SPAN));
    // Between min − … and width ≤ u32::MAX: clamp into i32 (a value that
    // does not fit cannot be a valid range anyway).
    i32::try_from(max.clamp(i64::from(i32::MIN), i64::from(i32::MAX))).unwrap_or(i32::MAX)
}

/// Which of the two images.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Eye {
    /// The left (reference) image.
    Left,
    /// The right image.
    Right,
}

impl fmt::Display for Eye {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Eye::Left => "left",
            Eye::Right => "right",
        })
    }
}

/// The request's options, decoded and range-checked.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RequestOptions {
    /// Which planes to return.
    pub outputs: Outputs,
    /// Send an early coarse preview response too.
    pub preview: bool,
    /// Allow negative disparities.
    pub allow_negative_disparity: bool,
    /// Local refinement iterations, `None` = the daemon's default.
    pub refinement_iterations: Option<u8>,
    /// Forced number of horizontal strips, `None` = the planner decides.
    pub tiling_strips: Option<u32>,
    /// This request's working-memory budget in bytes (`memory_budget_mib`
    /// · 2^20), `None` = the daemon's budget (the field was 0).
    pub memory_budget: Option<u64>,
    /// The effective preview scale: [`PREVIEW_SCALE_DEFAULT`] (4) when the
    /// field is 0, else 2 or 4. Meaningful only when `preview` is set.
    pub preview_scale: u32,
    /// The engine asked for; `None` = the daemon's default.
    pub engine: Option<Engine>,
    /// Answer with the classical engine when the network cannot meet the
    /// deadline (instead of `Expired`).
    pub fallback: bool,
    /// The request's `min_disparity`.
    pub min_disparity: i32,
    /// The request's `max_disparity`, `None` for 0 (the default).
    pub max_disparity: Option<i32>,
    /// The range the classical engine searches, with the default maximum
    /// resolved ([`default_max_disparity`]); valid for the frame.
    pub disparity_range: DisparityRange,
    /// The rig the request names (version 5), `None` = none. Whether the
    /// daemon has it, and for this frame size, is the daemon's check.
    pub rig: Option<u16>,
}

/// Where the two images of a validated request lie in its payload.
///
/// Invariant (established by [`validate_request`] for the payload length it was
/// given): for both images, every row `y < height` occupies
/// `offset + y·stride .. offset + y·stride + width·bytes_per_pixel`, inside the
/// payload, and no byte belongs to a row of both images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameLayout {
    /// Width in pixels (≥ 1).
    pub width: u32,
    /// Height in pixels (≥ 1).
    pub height: u32,
    /// Row stride in bytes (≥ width · bytes per pixel).
    pub stride: usize,
    /// Pixel format of both images.
    pub format: PixelFormat,
    /// Byte offset of the left image.
    pub left_offset: usize,
    /// Byte offset of the right image.
    pub right_offset: usize,
    /// The request's protocol version ([`MIN_PROTOCOL_VERSION`] ..=
    /// [`PROTOCOL_VERSION`]): the daemon answers in the same version.
    pub version: u32,
    /// The decoded options.
    pub options: RequestOptions,
}

impl FrameLayout {
    /// Bytes of pixel data in one row: width · bytes per pixel.
    pub fn row_bytes(&self) -> usize {
        // Cannot overflow: validation computed it with checked arithmetic and
        // it is at most the stride.
        self.width as usize * self.format.bytes_per_pixel() as usize
    }

    /// Byte offset of one image.
    pub fn offset(&self, eye: Eye) -> usize {
        match eye {
            Eye::Left => self.left_offset,
            Eye::Right => self.right_offset,
        }
    }

    /// The pixel bytes of row `y` of one image, `None` when `y` is out of range
    /// or the row is not inside `payload` (a payload other than the validated one).
    pub fn row<'a>(&self, payload: &'a [u8], eye: Eye, y: u32) -> Option<&'a [u8]> {
        if y >= self.height {
            return None;
        }
        let start = (y as usize)
            .checked_mul(self.stride)?
            .checked_add(self.offset(eye))?;
        payload.get(start..start.checked_add(self.row_bytes())?)
    }
}

/// Why a request was rejected. [`RequestError::reason`] gives the wire code.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum RequestError {
    /// Wrong `magic`.
    #[error("bad magic {found:#010x}, expected {expected:#010x}")]
    BadMagic {
        /// The value found.
        found: u32,
        /// [`PROTOCOL_MAGIC`].
        expected: u32,
    },
    /// Wrong `version`.
    #[error("protocol version {found} is not supported, expected {oldest}..={newest}")]
    BadVersion {
        /// The value found.
        found: u32,
        /// [`MIN_PROTOCOL_VERSION`].
        oldest: u32,
        /// [`PROTOCOL_VERSION`].
        newest: u32,
    },
    /// Width or height is zero.
    #[error("frame size {width}x{height} is empty")]
    ZeroSize {
        /// Width found.
        width: u32,
        /// Height found.
        height: u32,
    },
    /// `pixel_format` is not known.
    #[error("unknown pixel format {value}")]
    UnknownPixelFormat {
        /// The value found.
        value: u32,
    },
    /// Width or height exceed the limits.
    #[error("frame size {width}x{height} exceeds the limit {max_width}x{max_height}")]
    FrameTooLarge {
        /// Width found.
        width: u32,
        /// Height found.
        height: u32,
        /// [`Limits::max_width`].
        max_width: u32,
        /// [`Limits::max_height`].
        max_height: u32,
    },
    /// The payload is larger than the limits allow.
    #[error("payload of {len} bytes exceeds the limit of {max} bytes")]
    PayloadTooLarge {
        /// Payload length.
        len: usize,
        /// [`Limits::max_payload_bytes`].
        max: usize,
    },
    /// The row stride is smaller than one row of pixels.
    #[error("row stride {stride} is smaller than width x bytes per pixel = {min}")]
    StrideTooSmall {
        /// Stride found.
        stride: u32,
        /// width · bytes per pixel.
        min: u64,
    },
    /// An image offset is at or past the end of the payload.
    #[error("{eye} image offset {offset} is outside the payload of {payload_len} bytes")]
    OffsetOutOfRange {
        /// Which image.
        eye: Eye,
        /// Offset found.
        offset: u64,
        /// Payload length.
        payload_len: usize,
    },
    /// An image's last row ends past the payload.
    #[error(
        "{eye} image at offset {offset} spans {extent} bytes, past the payload of {payload_len} bytes"
    )]
    PayloadTooShort {
        /// Which image.
        eye: Eye,
        /// Offset found.
        offset: u64,
        /// stride · (height − 1) + width · bytes per pixel.
        extent: u64,
        /// Payload length.
        payload_len: usize,
    },
    /// An image's extent does not even fit in 64 bits.
    #[error("{eye} image at offset {offset} with stride {stride} and height {height} overflows")]
    ExtentOverflow {
        /// Which image.
        eye: Eye,
        /// Offset found.
        offset: u64,
        /// Stride found.
        stride: u32,
        /// Height found.
        height: u32,
    },
    /// A row of the left image shares bytes with a row of the right image.
    #[error(
        "left image at {left_offset} and right image at {right_offset} overlap \
         (stride {stride}, {row_bytes} pixel bytes per row)"
    )]
    ImagesOverlap {
        /// Left offset found.
        left_offset: u64,
        /// Right offset found.
        right_offset: u64,
        /// Stride found.
        stride: u32,
        /// width · bytes per pixel.
        row_bytes: u64,
    },
    /// `outputs` is 0.
    #[error("no outputs requested (outputs = 0)")]
    NoOutputs,
    /// `outputs` asks for depth without naming a rig.
    #[error("the depth plane (outputs bit 8) needs a rig: rig = 0")]
    DepthWithoutRig,
    /// `outputs` has bits this version does not know.
    #[error("outputs {bits:#04x} has unknown bits (known: {known:#04x})")]
    UnknownOutputBits {
        /// The byte found.
        bits: u8,
        /// [`Outputs::KNOWN_BITS`] ([`Outputs::KNOWN_BITS_V4`] below version 5).
        known: u8,
    },
    /// A 0/1 flag holds something else.
    #[error("option {field} = {value}, expected 0 or 1")]
    BadFlag {
        /// Field name.
        field: &'static str,
        /// The byte found.
        value: u8,
    },
    /// `refinement_iterations` out of range.
    #[error("refinement_iterations = {value}, expected 0..=3 or 255 (server default)")]
    BadIterations {
        /// The byte found.
        value: u8,
    },
    /// `tiling` out of range.
    #[error("tiling = {value}, expected 0 (auto) or 1..={max} strips")]
    BadTiling {
        /// The value found (a `u32` in version 3, a `u8` since).
        value: u32,
        /// [`MAX_TILING_STRIPS`].
        max: u32,
    },
    /// `preview_scale` is not 0, 2 or 4.
    #[error("preview_scale = {value}, expected 0 (default), 2 or 4")]
    BadPreviewScale {
        /// The byte found.
        value: u8,
    },
    /// A `reserved` byte of a version-3 request (bytes 77..80) is not zero.
    #[error("reserved bytes {bytes:?} of the request header are not zero")]
    ReservedNotZero {
        /// The bytes found.
        bytes: [u8; 3],
    },
    /// `engine` is not 0, 1 or 2.
    #[error("engine = {value}, expected 0 (the daemon's default), 1 (s2m2) or 2 (classical)")]
    UnknownEngine {
        /// The byte found.
        value: u8,
    },
    /// `engine` names an engine the daemon does not serve.
    #[error("engine {engine} is not served by this daemon (it has no checkpoint)")]
    EngineUnavailable {
        /// The engine asked for.
        engine: Engine,
    },
    /// The classical engine's disparity range does not fit the frame.
    #[error(
        "disparity range {min}..{max} is not valid for a frame {width} pixels wide \
         (need min < max, max − min ≤ 4096, max ≤ width, min > −width)"
    )]
    BadDisparityRange {
        /// `min_disparity`.
        min: i32,
        /// `max_disparity`, with the default resolved.
        max: i32,
        /// The frame's width.
        width: u32,
    },
    /// `memory_budget_mib` asks for more than the daemon's budget.
    #[error("memory_budget_mib = {mib} ({bytes} bytes) exceeds the daemon's budget of {max} bytes")]
    BudgetAboveLimit {
        /// The field found, MiB.
        mib: u32,
        /// The same in bytes.
        bytes: u64,
        /// [`Limits::max_memory_budget`].
        max: u64,
    },
}

impl RequestError {
    /// The reason code sent back in [`ResponseHeader::reason`](crate::ResponseHeader::reason).
    pub fn reason(&self) -> Reason {
        match self {
            RequestError::BadMagic { .. } => Reason::BadMagic,
            RequestError::BadVersion { .. } => Reason::BadVersion,
            RequestError::ZeroSize { .. } => Reason::ZeroSize,
            RequestError::UnknownPixelFormat { .. } => Reason::UnknownPixelFormat,
            RequestError::FrameTooLarge { .. } | RequestError::PayloadTooLarge { .. } => {
                Reason::FrameTooLarge
            }
            RequestError::StrideTooSmall { .. } => Reason::StrideTooSmall,
            RequestError::OffsetOutOfRange { .. } => Reason::OffsetOutOfRange,
            RequestError::PayloadTooShort { .. } | RequestError::ExtentOverflow { .. } => {
                Reason::PayloadTooShort
            }
            RequestError::ImagesOverlap { .. } => Reason::ImagesOverlap,
            RequestError::NoOutputs
            | RequestError::UnknownOutputBits { .. }
            | RequestError::BadFlag { .. }
            | RequestError::BadIterations { .. }
            | RequestError::BadTiling { .. }
            | RequestError::BadPreviewScale { .. }
            | RequestError::ReservedNotZero { .. } => Reason::BadOptions,
            RequestError::BudgetAboveLimit { .. } => Reason::BudgetAboveLimit,
            RequestError::UnknownEngine { .. } => Reason::UnknownEngine,
            RequestError::EngineUnavailable { .. } => Reason::EngineUnavailable,
            RequestError::BadDisparityRange { .. } => Reason::BadDisparityRange,
            RequestError::DepthWithoutRig => Reason::DepthWithoutRig,
        }
    }
}

impl From<RequestError> for Reason {
    fn from(e: RequestError) -> Reason {
        e.reason()
    }
}

/// Checks a request header against the length of its payload and the daemon's
/// limits. On success every pixel row of both images is inside the payload and
/// the two images share no byte; nothing in `h` is trusted before that.
///
/// Checks, in this order: magic, version ([`MIN_PROTOCOL_VERSION`] ..=
/// [`PROTOCOL_VERSION`]), non-zero size, pixel format, size and payload
/// limits, stride ≥ width · bytes per pixel, each image inside the payload
/// (left, then right), no overlap, options (outputs, flags, iterations,
/// tiling, preview scale; in version 3 the reserved bytes; in version 5 that
/// a depth plane comes with a rig), the memory budget
/// against [`Limits::max_memory_budget`], then (version 4) the engine code,
/// whether that engine is served ([`Limits::network`]), and the classical
/// engine's disparity range (checked whichever engine runs). Whether the
/// budget is large enough for the frame ([`Reason::BudgetTooSmall`]) is the
/// daemon planner's call, not checked here.
///
/// A version-3 request is read in the version-3 layout: `tiling` is the
/// `u32` at bytes 64..68 ([`RequestHeader::tiling_v3`]), bytes 77..80 must be
/// zero, and the version-4 options take their defaults. Below version 5,
/// `pixel_format` is the `u32` at bytes 44..48
/// ([`RequestHeader::pixel_format_v4`]), there is no rig and no depth bit.
pub fn validate_request(
    h: &RequestHeader,
    payload_len: usize,
    limits: &Limits,
) -> Result<FrameLayout, RequestError> {
    if h.magic != PROTOCOL_MAGIC {
        return Err(RequestError::BadMagic {
            found: h.magic,
            expected: PROTOCOL_MAGIC,
        });
    }
    if !(MIN_PROTOCOL_VERSION..=PROTOCOL_VERSION).contains(&h.version) {
        return Err(RequestError::BadVersion {
            found: h.version,
            oldest: MIN_PROTOCOL_VERSION,
            newest: PROTOCOL_VERSION,
        });
    }
    let (width, height) = (h.width, h.height);
    if width == 0 || height == 0 {
        return Err(RequestError::ZeroSize { width, height });
    }
    let format = h
        .pixel_format()
        .map_err(|e| RequestError::UnknownPixelFormat { value: e.value })?;
    if width > limits.max_width || height > limits.max_height {
        return Err(RequestError::FrameTooLarge {
            width,
            height,
            max_width: limits.max_width,
            max_height: limits.max_height,
        });
    }
    if payload_len > limits.max_payload_bytes {
        return Err(RequestError::PayloadTooLarge {
            len: payload_len,
            max: limits.max_payload_bytes,
        });
    }

    // u32 · (1..=3) always fits in u64.
    let row_bytes = u64::from(width) * u64::from(format.bytes_per_pixel());
    let stride = u64::from(h.row_stride);
    if stride < row_bytes {
        return Err(RequestError::StrideTooSmall {
            stride: h.row_stride,
            min: row_bytes,
        });
    }

    let left = check_image(h, Eye::Left, h.left_offset, row_bytes, payload_len)?;
    let right = check_image(h, Eye::Right, h.right_offset, row_bytes, payload_len)?;
    if rows_overlap(
        h.left_offset,
        h.right_offset,
        stride,
        row_bytes,
        u64::from(height),
    ) {
        return Err(RequestError::ImagesOverlap {
            left_offset: h.left_offset,
            right_offset: h.right_offset,
            stride: h.row_stride,
            row_bytes,
        });
    }
    let options = check_options(h, limits)?;

    // u32 → usize is lossless on every target this crate builds for (asserted below).
    let stride = h.row_stride as usize;
    Ok(FrameLayout {
        width,
        height,
        stride,
        format,
        left_offset: left,
        right_offset: right,
        version: h.version,
        options,
    })
}

/// Checks that one image lies inside the payload; returns its offset as `usize`.
fn check_image(
    h: &RequestHeader,
    eye: Eye,
    offset: u64,
    row_bytes: u64,
    payload_len: usize,
) -> Result<usize, RequestError> {
    let out_of_range = RequestError::OffsetOutOfRange {
        eye,
        offset,
        payload_len,
    };
    let offset_usize = usize::try_from(offset).map_err(|_| out_of_range)?;
    if offset_usize >= payload_len {
        return Err(out_of_range);
    }
    let overflow = RequestError::ExtentOverflow {
        eye,
        offset,
        stride: h.row_stride,
        height: h.height,
    };
    // extent = stride · (height − 1) + row_bytes; height ≥ 1 was checked.
    let extent = u64::from(h.row_stride)
        .checked_mul(u64::from(h.height) - 1)
        .and_then(|v| v.checked_add(row_bytes))
        .ok_or(overflow)?;
    let end = offset.checked_add(extent).ok_or(overflow)?;
    let fits = usize::try_from(end).is_ok_and(|end| end <= payload_len);
    if !fits {
        return Err(RequestError::PayloadTooShort {
            eye,
            offset,
            extent,
            payload_len,
        });
    }
    Ok(offset_usize)
}

/// Whether some row of the image at `a` shares a byte with some row of the
/// image at `b`, both `height` rows of `row_bytes` bytes, `stride` apart
/// (`1 ≤ row_bytes ≤ stride`, `height ≥ 1`).
///
/// With `d = |a − b|`, row `i` of the lower image and row `j` of the upper one
/// overlap iff `|d − k·stride| < row_bytes` for `k = i − j`, `|k| < height`.
/// Only `k = ⌊d/stride⌋` and `k + 1` can come that close (and `k ≤ 0` only
/// matters for `k = 0`, which is the first candidate when `d < stride`).
/// So images may interleave rows — e.g. the two halves of one side-by-side
/// frame — as long as no pixel byte is shared.
fn rows_overlap(a: u64, b: u64, stride: u64, row_bytes: u64, height: u64) -> bool {
    let d = a.abs_diff(b);
    let (q, m) = (d / stride, d % stride);
    let last = height - 1;
    (q <= last && m < row_bytes) || (q < last && stride - m < row_bytes)
}

fn check_options(h: &RequestHeader, limits: &Limits) -> Result<RequestOptions, RequestError> {
    let v3 = h.version == MIN_PROTOCOL_VERSION;
    let known = if h.version < PROTOCOL_VERSION {
        Outputs::KNOWN_BITS_V4
    } else {
        Outputs::KNOWN_BITS
    };
    let outputs = Outputs::from_bits(h.outputs)
        .filter(|o| o.bits() & !known == 0)
        .ok_or(if h.outputs == 0 {
            RequestError::NoOutputs
        } else {
            RequestError::UnknownOutputBits {
                bits: h.outputs,
                known,
            }
        })?;
    let rig = h.rig();
    if outputs.contains(Outputs::DEPTH) && rig.is_none() {
        return Err(RequestError::DepthWithoutRig);
    }
    let flag = |field: &'static str, value: u8| match value {
        0 => Ok(false),
        1 => Ok(true),
        _ => Err(RequestError::BadFlag { field, value }),
    };
    let preview = flag("preview", h.preview)?;
    let allow_negative_disparity = flag("allow_negative_disparity", h.allow_negative_disparity)?;
    let fallback = if v3 {
        false
    } else {
        flag("fallback", h.fallback)?
    };
    let refinement_iterations = match h.refinement_iterations {
        ITERATIONS_SERVER_DEFAULT => None,
        n if n <= MAX_REFINEMENT_ITERATIONS => Some(n),
        value => return Err(RequestError::BadIterations { value }),
    };
    let tiling = if v3 {
        h.tiling_v3()
    } else {
        u32::from(h.tiling)
    };
    let tiling_strips = match tiling {
        t if t == u32::from(TILING_AUTO) => None,
        n if n <= u32::from(MAX_TILING_STRIPS) => Some(n),
        value => {
            return Err(RequestError::BadTiling {
                value,
                max: u32::from(MAX_TILING_STRIPS),
            });
        }
    };
    let preview_scale = match h.preview_scale {
        PREVIEW_SCALE_AUTO => PREVIEW_SCALE_DEFAULT,
        n @ (2 | 4) => u32::from(n),
        value => return Err(RequestError::BadPreviewScale { value }),
    };
    if v3 && h.reserved_v3() != [0; 3] {
        return Err(RequestError::ReservedNotZero {
            bytes: h.reserved_v3(),
        });
    }
    let memory_budget = match h.memory_budget_mib {
        MEMORY_BUDGET_DAEMON => None,
        mib => {
            // u32 · 2^20 always fits in u64.
            let bytes = u64::from(mib) << 20;
            if let Some(max) = limits.max_memory_budget
                && bytes > max
            {
                return Err(RequestError::BudgetAboveLimit { mib, bytes, max });
            }
            Some(bytes)
        }
    };
    let (engine_byte, min_disparity, max_byte) = if v3 {
        (ENGINE_DAEMON_DEFAULT, 0, MAX_DISPARITY_DEFAULT)
    } else {
        (h.engine, i32::from(h.min_disparity), h.max_disparity)
    };
    let engine = match engine_byte {
        ENGINE_DAEMON_DEFAULT => None,
        v => Some(
            Engine::try_from(u32::from(v)).map_err(|_| RequestError::UnknownEngine { value: v })?,
        ),
    };
    if engine == Some(Engine::S2m2) && !limits.network {
        return Err(RequestError::EngineUnavailable {
            engine: Engine::S2m2,
        });
    }
    let max_disparity = (max_byte != MAX_DISPARITY_DEFAULT).then_some(i32::from(max_byte));
    let disparity_range = check_disparity_range(h.width, min_disparity, max_disparity)?;
    Ok(RequestOptions {
        outputs,
        preview,
        allow_negative_disparity,
        refinement_iterations,
        tiling_strips,
        memory_budget,
        preview_scale,
        engine,
        fallback,
        min_disparity,
        max_disparity,
        disparity_range,
        rig,
    })
}

/// The classical engine's range for a frame `width` pixels wide: `min <
/// max`, `max − min ≤ 4096`, `max ≤ width`, `min > −width`, with `None` for
/// the maximum resolved by [`default_max_disparity`].
fn check_disparity_range(
    width: u32,
    min: i32,
    max: Option<i32>,
) -> Result<DisparityRange, RequestError> {
    let max = max.unwrap_or_else(|| default_max_disparity(width, min));
    let (lo, hi, w) = (i64::from(min), i64::from(max), i64::from(width));
    if hi <= lo || hi - lo > i64::from(MAX_DISPARITY_SPAN) || hi > w || lo <= -w {
        return Err(RequestError::BadDisparityRange { min, max, width });
    }
    Ok(DisparityRange { min, max })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests;
