//! The two user headers of the request-response service.
//!
//! Both are `#[repr(C)]`, 8-byte aligned, have no implicit padding (the
//! `bytemuck::Pod` derive refuses to compile otherwise) and store every enum as a
//! plain integer, so any bit pattern is a valid header: decoding and validation
//! happen in [`validate_request`](crate::validate_request) and the accessors.
//! The size and offset assertions below are the byte tables of `README.md`.

use core::mem::{align_of, offset_of, size_of};

use iceoryx2::prelude::ZeroCopySend;

use crate::codes::{
    BackendKind, Engine, Outputs, PixelFormat, Reason, STAGE_COUNT, Stage, Status, UnknownCode,
};
use crate::{PROTOCOL_MAGIC, PROTOCOL_VERSION};

/// `refinement_iterations` value meaning "use the daemon's configured default".
pub const ITERATIONS_SERVER_DEFAULT: u8 = 255;
/// Largest explicit `refinement_iterations` value.
pub const MAX_REFINEMENT_ITERATIONS: u8 = 3;
/// `tiling` value meaning "let the daemon's planner decide".
pub const TILING_AUTO: u8 = 0;
/// Largest `tiling` value (number of horizontal strips) accepted.
pub const MAX_TILING_STRIPS: u8 = 64;
/// `engine` value meaning "the daemon's default engine" (S²M² when the
/// daemon has a checkpoint, else the classical engine).
pub const ENGINE_DAEMON_DEFAULT: u8 = 0;
/// `max_disparity` value meaning "the default maximum"
/// ([`default_max_disparity`](crate::default_max_disparity)).
pub const MAX_DISPARITY_DEFAULT: i16 = 0;
/// `preview_scale` value meaning "the default scale", [`PREVIEW_SCALE_DEFAULT`].
pub const PREVIEW_SCALE_AUTO: u8 = 0;
/// The preview scale used when `preview_scale` is [`PREVIEW_SCALE_AUTO`].
pub const PREVIEW_SCALE_DEFAULT: u32 = 4;
/// `memory_budget_mib` value meaning "use the daemon's budget".
pub const MEMORY_BUDGET_DAEMON: u32 = 0;

/// Header of every request: the frame's geometry, where the two images lie in
/// the payload, and the options. Filled by the client in the loaned request.
///
/// Time stamps are nanoseconds of `CLOCK_MONOTONIC` (system-wide on Linux, so
/// comparable between the client and the daemon).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("S2m2RequestHeader")]
#[repr(C)]
pub struct RequestHeader {
    /// [`PROTOCOL_MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// Chosen by the client, echoed in every response to this request.
    pub request_id: u64,
    /// When the frame was captured (`CLOCK_MONOTONIC` ns); informational, for
    /// end-to-end latency. 0 if unknown.
    pub capture_timestamp_ns: u64,
    /// Absolute `CLOCK_MONOTONIC` time in ns after which the result is useless:
    /// a request not started by then is answered [`Status::Expired`]. 0 = none.
    pub deadline_ns: u64,
    /// Image width in pixels (both images).
    pub width: u32,
    /// Image height in pixels (both images).
    pub height: u32,
    /// Bytes from the start of one row to the start of the next (both images).
    pub row_stride: u32,
    /// A [`PixelFormat`] value. (Versions 3 and 4 have a `u32` at bytes
    /// 44..48; see [`RequestHeader::pixel_format_v4`].)
    pub pixel_format: u16,
    /// 0 = the pair is rectified already and no depth is wanted; otherwise
    /// the id of a rig of the daemon's configuration (`[[rig]] id`): the
    /// daemon rectifies the pair with its calibration when it is a raw one,
    /// and can answer with a depth plane. Version 5.
    pub rig: u16,
    /// Byte offset of the left image's first row in the payload.
    pub left_offset: u64,
    /// Byte offset of the right image's first row in the payload.
    pub right_offset: u64,
    /// [`TILING_AUTO`] (0), or force that many full-width horizontal strips
    /// (1 = the whole frame in one pass), at most [`MAX_TILING_STRIPS`].
    /// (Protocol 3 had a `u32` here; see [`RequestHeader::tiling_v3`].)
    pub tiling: u8,
    /// 1 = when the network cannot meet `deadline_ns`, answer with the
    /// classical engine instead of [`Status::Expired`]; 0 = don't.
    pub fallback: u8,
    /// Smallest disparity the classical engine searches (may be negative).
    pub min_disparity: i16,
    /// [`Outputs`] bits: 1 disparity, 2 confidence, 4 occlusion; non-zero.
    pub outputs: u8,
    /// 1 = also send an early coarse [`Status::Preview`] response, 0 = don't.
    pub preview: u8,
    /// 1 = allow negative disparities, 0 = don't (the authors' default).
    pub allow_negative_disparity: u8,
    /// 0..=3 local refinement iterations, or [`ITERATIONS_SERVER_DEFAULT`] (255).
    pub refinement_iterations: u8,
    /// [`MEMORY_BUDGET_DAEMON`] (0) = use the daemon's budget; otherwise this
    /// request's working-memory budget in MiB (1 MiB = 2^20 bytes), at most the
    /// daemon's own budget.
    pub memory_budget_mib: u32,
    /// [`PREVIEW_SCALE_AUTO`] (0) = the default scale
    /// ([`PREVIEW_SCALE_DEFAULT`], 4) when `preview` is 1; otherwise 2 or 4:
    /// the preview pass runs on the frame downscaled by this factor.
    pub preview_scale: u8,
    /// [`ENGINE_DAEMON_DEFAULT`] (0), or an [`Engine`] value: 1 the S²M²
    /// network, 2 the classical engine.
    pub engine: u8,
    /// The classical engine searches `min_disparity ≤ d < max_disparity`;
    /// [`MAX_DISPARITY_DEFAULT`] (0) = the default maximum.
    pub max_disparity: i16,
}

/// Size of [`RequestHeader`] in bytes.
pub const REQUEST_HEADER_SIZE: usize = 80;
/// Alignment of both headers in bytes.
pub const HEADER_ALIGN: usize = 8;

const _: () = assert!(size_of::<RequestHeader>() == REQUEST_HEADER_SIZE);
const _: () = assert!(align_of::<RequestHeader>() == HEADER_ALIGN);
const _: () = {
    assert!(offset_of!(RequestHeader, magic) == 0);
    assert!(offset_of!(RequestHeader, version) == 4);
    assert!(offset_of!(RequestHeader, request_id) == 8);
    assert!(offset_of!(RequestHeader, capture_timestamp_ns) == 16);
    assert!(offset_of!(RequestHeader, deadline_ns) == 24);
    assert!(offset_of!(RequestHeader, width) == 32);
    assert!(offset_of!(RequestHeader, height) == 36);
    assert!(offset_of!(RequestHeader, row_stride) == 40);
    assert!(offset_of!(RequestHeader, pixel_format) == 44);
    assert!(offset_of!(RequestHeader, rig) == 46);
    assert!(offset_of!(RequestHeader, left_offset) == 48);
    assert!(offset_of!(RequestHeader, right_offset) == 56);
    assert!(offset_of!(RequestHeader, tiling) == 64);
    assert!(offset_of!(RequestHeader, fallback) == 65);
    assert!(offset_of!(RequestHeader, min_disparity) == 66);
    assert!(offset_of!(RequestHeader, outputs) == 68);
    assert!(offset_of!(RequestHeader, preview) == 69);
    assert!(offset_of!(RequestHeader, allow_negative_disparity) == 70);
    assert!(offset_of!(RequestHeader, refinement_iterations) == 71);
    assert!(offset_of!(RequestHeader, memory_budget_mib) == 72);
    assert!(offset_of!(RequestHeader, preview_scale) == 76);
    assert!(offset_of!(RequestHeader, engine) == 77);
    assert!(offset_of!(RequestHeader, max_disparity) == 78);
};

impl Default for RequestHeader {
    /// Magic and version set, all three outputs, the server's default
    /// iterations, automatic tiling, the daemon's memory budget, the default
    /// preview scale, the daemon's default engine, no fallback, the default
    /// disparity range; everything else 0 (so still invalid until the
    /// geometry is filled in).
    fn default() -> Self {
        RequestHeader {
            magic: PROTOCOL_MAGIC,
            version: PROTOCOL_VERSION,
            outputs: Outputs::ALL.bits(),
            refinement_iterations: ITERATIONS_SERVER_DEFAULT,
            tiling: TILING_AUTO,
            memory_budget_mib: MEMORY_BUDGET_DAEMON,
            preview_scale: PREVIEW_SCALE_AUTO,
            engine: ENGINE_DAEMON_DEFAULT,
            fallback: 0,
            min_disparity: 0,
            max_disparity: MAX_DISPARITY_DEFAULT,
            ..bytemuck::Zeroable::zeroed()
        }
    }
}

impl RequestHeader {
    /// The pixel format field, decoded (in the layout of the header's
    /// version: bytes 44..48 as a `u32` below version 5).
    pub fn pixel_format(&self) -> Result<PixelFormat, UnknownCode> {
        if self.version < 5 {
            PixelFormat::try_from(self.pixel_format_v4())
        } else {
            PixelFormat::try_from(u32::from(self.pixel_format))
        }
    }

    /// Bytes 44..48 read as versions 3 and 4's `pixel_format: u32` (native
    /// byte order). On a little-endian host a valid version-4 request
    /// reads the same in the version-5 layout, with `rig` 0.
    pub fn pixel_format_v4(&self) -> u32 {
        let b = bytemuck::bytes_of(self);
        u32::from_ne_bytes([b[44], b[45], b[46], b[47]])
    }

    /// The `rig` field in the header's version: `None` for 0 and below
    /// version 5.
    pub fn rig(&self) -> Option<u16> {
        (self.version >= 5 && self.rig != 0).then_some(self.rig)
    }

    /// Bytes 64..68 read as protocol 3's `tiling: u32` (native byte order).
    /// A version-3 request is decoded with this, and bytes 77..80 (its
    /// `reserved`, see [`RequestHeader::reserved_v3`]) must be zero; on a
    /// little-endian host every valid version-3 request reads the same in
    /// the version-4 layout (its `fallback`, `min_disparity`, `engine` and
    /// `max_disparity` bytes are zero).
    pub fn tiling_v3(&self) -> u32 {
        let b = bytemuck::bytes_of(self);
        u32::from_ne_bytes([b[64], b[65], b[66], b[67]])
    }

    /// Bytes 77..80: protocol 3's `reserved`.
    pub fn reserved_v3(&self) -> [u8; 3] {
        let b = bytemuck::bytes_of(self);
        [b[77], b[78], b[79]]
    }

    /// The `engine` field, decoded: `Ok(None)` for the daemon's default.
    pub fn engine(&self) -> Result<Option<Engine>, UnknownCode> {
        match self.engine {
            ENGINE_DAEMON_DEFAULT => Ok(None),
            v => Engine::try_from(u32::from(v)).map(Some),
        }
    }
}

/// Nanosecond timings of one response. A slot the daemon did not measure (or a
/// stage that did not run) is 0.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable,
)]
#[type_name("S2m2Timings")]
#[repr(C)]
pub struct Timings {
    /// From receipt by the daemon to the start of work.
    pub queue_wait_ns: u64,
    /// Copying the images to the device (0 on the CPU backend).
    pub upload_ns: u64,
    /// One slot per network stage, indexed by [`Stage`], summed over tiles.
    pub stages_ns: [u64; STAGE_COUNT],
    /// Not a time: the byte offset of the depth plane in the payload, 0 =
    /// absent (version 5). Versions 3 and 4 call this slot
    /// `tiling_merge_ns`, always 0 there: the planner cuts a frame into work
    /// units of one exact pass, so no tiles are merged.
    pub depth_offset: u64,
    /// Copying the results from the device into the response.
    pub download_ns: u64,
    /// From receipt by the daemon to sending the response.
    pub total_ns: u64,
}

/// Size of [`Timings`] in bytes.
pub const TIMINGS_SIZE: usize = 104;
const _: () = assert!(size_of::<Timings>() == TIMINGS_SIZE);
const _: () = {
    assert!(offset_of!(Timings, queue_wait_ns) == 0);
    assert!(offset_of!(Timings, upload_ns) == 8);
    assert!(offset_of!(Timings, stages_ns) == 16);
    assert!(offset_of!(Timings, depth_offset) == 80);
    assert!(offset_of!(Timings, download_ns) == 88);
    assert!(offset_of!(Timings, total_ns) == 96);
};

impl Timings {
    /// The time of one stage.
    pub fn stage(&self, stage: Stage) -> u64 {
        self.stages_ns[stage.index()]
    }

    /// Mutable access to one stage's slot.
    pub fn stage_mut(&mut self, stage: Stage) -> &mut u64 {
        &mut self.stages_ns[stage.index()]
    }
}

/// Header of every response, written by the daemon.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend, bytemuck::Pod, bytemuck::Zeroable)]
#[type_name("S2m2ResponseHeader")]
#[repr(C)]
pub struct ResponseHeader {
    /// [`PROTOCOL_MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`].
    pub version: u32,
    /// The request's `request_id`.
    pub request_id: u64,
    /// A [`Status`] value.
    pub status: u32,
    /// A [`Reason`] value when `status` is [`Status::InvalidRequest`], else 0.
    pub reason: u32,
    /// Width of every plane in this response, in pixels (0 when there are none).
    pub width: u32,
    /// Height of every plane in this response, in pixels (0 when there are none).
    pub height: u32,
    /// Byte offset of the disparity plane in the payload; 0 = absent.
    pub disparity_offset: u64,
    /// Byte offset of the confidence plane in the payload; 0 = absent.
    pub confidence_offset: u64,
    /// Byte offset of the occlusion plane in the payload; 0 = absent.
    pub occlusion_offset: u64,
    /// Feature channels `C` of the model that answered (0 if none ran).
    pub model_channels: u32,
    /// Transformer blocks `N` of the model that answered (0 if none ran).
    pub model_blocks: u32,
    /// A [`BackendKind`] value, 0 if no engine ran.
    pub backend: u32,
    /// The factor the planes are downscaled by relative to the request: 1 for
    /// a final answer with planes, 2 or 4 for a [`Status::Preview`] response
    /// (planes of `ceil(width / scale)` × `ceil(height / scale)`, disparities
    /// in the preview's own pixels), 0 for responses without planes.
    pub scale: u32,
    /// Where the time went.
    pub timings: Timings,
    /// The device that computed the answer, UTF-8, NUL-padded (all 0 if no
    /// engine ran): `cpu (N threads)` or `wgpu (adapter, backend, driver)`,
    /// cut at [`DEVICE_FIELD_SIZE`] bytes on a character boundary.
    pub device: [u8; DEVICE_FIELD_SIZE],
    /// For [`Status::Ok`] and [`Status::Preview`] answers: the planner's
    /// predicted peak working memory of that pass, bytes. For
    /// [`Status::InvalidRequest`] with [`Reason::BudgetTooSmall`]: the minimum
    /// budget in bytes this frame needs. 0 otherwise.
    pub memory_bytes: u64,
    /// The number of work units the pass ran as (0 when none ran).
    pub units: u32,
    /// The [`Engine`] that computed the planes (1 S²M², 2 classical); 0 when
    /// no engine ran (no planes). Version 4.
    pub engine: u8,
    /// 1 = the classical engine answered because the network could not meet
    /// the request's deadline and the request allowed a fallback; else 0.
    /// Version 4.
    pub fallback: u8,
    /// 1 = the daemon rectified the pair with the request's rig (a raw
    /// calibration) before matching, so the planes are in the rectified
    /// left image; 0 = the pair was matched as it came. Version 5.
    pub rectified: u8,
    /// Reserved, 0.
    pub reserved1: u8,
}

/// Bytes of [`ResponseHeader::device`].
pub const DEVICE_FIELD_SIZE: usize = 64;

/// Size of [`ResponseHeader`] in bytes.
pub const RESPONSE_HEADER_SIZE: usize = 256;

const _: () = assert!(size_of::<ResponseHeader>() == RESPONSE_HEADER_SIZE);
const _: () = assert!(align_of::<ResponseHeader>() == HEADER_ALIGN);
const _: () = {
    assert!(offset_of!(ResponseHeader, magic) == 0);
    assert!(offset_of!(ResponseHeader, version) == 4);
    assert!(offset_of!(ResponseHeader, request_id) == 8);
    assert!(offset_of!(ResponseHeader, status) == 16);
    assert!(offset_of!(ResponseHeader, reason) == 20);
    assert!(offset_of!(ResponseHeader, width) == 24);
    assert!(offset_of!(ResponseHeader, height) == 28);
    assert!(offset_of!(ResponseHeader, disparity_offset) == 32);
    assert!(offset_of!(ResponseHeader, confidence_offset) == 40);
    assert!(offset_of!(ResponseHeader, occlusion_offset) == 48);
    assert!(offset_of!(ResponseHeader, model_channels) == 56);
    assert!(offset_of!(ResponseHeader, model_blocks) == 60);
    assert!(offset_of!(ResponseHeader, backend) == 64);
    assert!(offset_of!(ResponseHeader, scale) == 68);
    assert!(offset_of!(ResponseHeader, timings) == 72);
    assert!(offset_of!(ResponseHeader, device) == 176);
    assert!(offset_of!(ResponseHeader, memory_bytes) == 240);
    assert!(offset_of!(ResponseHeader, units) == 248);
    assert!(offset_of!(ResponseHeader, engine) == 252);
    assert!(offset_of!(ResponseHeader, fallback) == 253);
    assert!(offset_of!(ResponseHeader, rectified) == 254);
    assert!(offset_of!(ResponseHeader, reserved1) == 255);
};

impl Default for ResponseHeader {
    /// Magic and version set, everything else 0 (status 0 is not a valid status).
    fn default() -> Self {
        ResponseHeader {
            magic: PROTOCOL_MAGIC,
            version: PROTOCOL_VERSION,
            ..bytemuck::Zeroable::zeroed()
        }
    }
}

impl ResponseHeader {
    /// A header answering `request_id` with `status`; no planes, no timings.
    pub fn new(request_id: u64, status: Status) -> Self {
        ResponseHeader {
            request_id,
            status: status as u32,
            ..Self::default()
        }
    }

    /// A [`Status::InvalidRequest`] answer with its reason.
    pub fn rejected(request_id: u64, reason: Reason) -> Self {
        ResponseHeader {
            reason: reason as u32,
            ..Self::new(request_id, Status::InvalidRequest)
        }
    }

    /// A [`Status::InvalidRequest`] answer with [`Reason::BudgetTooSmall`]:
    /// the memory budget is below the `minimum_bytes` the planner can reach
    /// for this frame, which `memory_bytes` carries.
    pub fn budget_too_small(request_id: u64, minimum_bytes: u64) -> Self {
        ResponseHeader {
            memory_bytes: minimum_bytes,
            ..Self::rejected(request_id, Reason::BudgetTooSmall)
        }
    }

    /// This header as the answer to a request of protocol `version`: a
    /// version-3 or 4 request is answered in its own version (version 3:
    /// bytes 252..256, the `engine` and `fallback` of version 4, zeroed;
    /// both: `rectified` and the depth offset, of version 5, zeroed), any
    /// other with [`PROTOCOL_VERSION`].
    pub fn for_request_version(mut self, version: u32) -> Self {
        if (crate::MIN_PROTOCOL_VERSION..PROTOCOL_VERSION).contains(&version) {
            self.version = version;
            self.rectified = 0;
            self.reserved1 = 0;
            self.timings.depth_offset = 0;
            if version == crate::MIN_PROTOCOL_VERSION {
                self.engine = 0;
                self.fallback = 0;
            }
        } else {
            self.version = PROTOCOL_VERSION;
        }
        self
    }

    /// The offset field of `plane` (0 = absent).
    pub fn plane_offset(&self, plane: crate::Plane) -> u64 {
        match plane {
            crate::Plane::Disparity => self.disparity_offset,
            crate::Plane::Confidence => self.confidence_offset,
            crate::Plane::Occlusion => self.occlusion_offset,
            crate::Plane::Depth => self.timings.depth_offset,
        }
    }

    /// Whether the daemon rectified the pair before matching (`rectified` = 1).
    pub fn is_rectified(&self) -> bool {
        self.rectified == 1
    }

    /// The depth plane's offset, `None` when absent (version 5; the slot
    /// is `timings.tiling_merge_ns`, always 0, below).
    pub fn depth_offset(&self) -> Option<u64> {
        (self.timings.depth_offset != 0).then_some(self.timings.depth_offset)
    }

    /// The status field, decoded.
    pub fn status(&self) -> Result<Status, UnknownCode> {
        Status::try_from(self.status)
    }

    /// The reason field, decoded; `None` for 0.
    pub fn reason(&self) -> Result<Option<Reason>, UnknownCode> {
        match self.reason {
            0 => Ok(None),
            v => Reason::try_from(v).map(Some),
        }
    }

    /// The backend field, decoded; `None` for 0.
    pub fn backend(&self) -> Result<Option<BackendKind>, UnknownCode> {
        match self.backend {
            0 => Ok(None),
            v => BackendKind::try_from(v).map(Some),
        }
    }

    /// The engine field, decoded; `None` for 0 (no engine ran).
    pub fn engine(&self) -> Result<Option<Engine>, UnknownCode> {
        match self.engine {
            0 => Ok(None),
            v => Engine::try_from(u32::from(v)).map(Some),
        }
    }

    /// Whether the classical engine answered in place of the network, which
    /// could not meet the deadline (`fallback` = 1).
    pub fn is_fallback(&self) -> bool {
        self.fallback == 1
    }

    /// The device field up to its first NUL; invalid UTF-8 is cut at the
    /// first bad byte.
    pub fn device(&self) -> &str {
        let end = self
            .device
            .iter()
            .position(|&b| b == 0)
            .unwrap_or(DEVICE_FIELD_SIZE);
        let bytes = &self.device[..end];
        match std::str::from_utf8(bytes) {
            Ok(s) => s,
            // The prefix up to `valid_up_to` is valid UTF-8 by definition.
            Err(e) => std::str::from_utf8(&bytes[..e.valid_up_to()]).unwrap_or_default(),
        }
    }

    /// Sets the device field, cut to fit on a character boundary.
    pub fn set_device(&mut self, device: &str) {
        let mut end = device.len().min(DEVICE_FIELD_SIZE);
        while !device.is_char_boundary(end) {
            end -= 1;
        }
        self.device = [0; DEVICE_FIELD_SIZE];
        self.device[..end].copy_from_slice(&device.as_bytes()[..end]);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn sample_request() -> RequestHeader {
        RequestHeader {
            request_id: 0x0102_0304_0506_0708,
            capture_timestamp_ns: 11,
            deadline_ns: 22,
            width: 640,
            height: 480,
            row_stride: 1920,
            pixel_format: PixelFormat::Rgb8 as u16,
            left_offset: 0,
            right_offset: 1920 * 480,
            tiling: 2,
            outputs: 5,
            preview: 1,
            allow_negative_disparity: 1,
            refinement_iterations: 2,
            memory_budget_mib: 0x0A0B_0C0D,
            preview_scale: 2,
            engine: Engine::Classical as u8,
            fallback: 1,
            min_disparity: -0x0102,
            max_disparity: 0x0304,
            ..RequestHeader::default()
        }
    }

    #[test]
    fn request_round_trips_through_bytes() {
        let h = sample_request();
        let bytes = bytemuck::bytes_of(&h);
        assert_eq!(bytes.len(), REQUEST_HEADER_SIZE);
        let back: RequestHeader = *bytemuck::from_bytes(bytes);
        assert_eq!(back, h);
        // Little-endian hosts: the magic reads "S2M2" in memory.
        #[cfg(target_endian = "little")]
        {
            assert_eq!(&bytes[0..4], b"S2M2");
            assert_eq!(&bytes[8..16], &0x0102_0304_0506_0708u64.to_le_bytes());
            assert_eq!(bytes[64..66], [2, 1]);
            assert_eq!(&bytes[66..68], &(-0x0102i16).to_le_bytes());
            assert_eq!(bytes[68..72], [5, 1, 1, 2]);
            assert_eq!(&bytes[72..76], &0x0A0B_0C0Du32.to_le_bytes());
            assert_eq!(bytes[76..78], [2, 2]);
            assert_eq!(&bytes[78..80], &0x0304i16.to_le_bytes());
        }
    }

    #[test]
    fn version_3_fields_read_from_the_same_bytes() {
        // A protocol-3 client wrote `tiling: u32` at 64 and `reserved: [u8; 3]`
        // at 77 (zero in every valid request).
        let mut bytes = [0u8; REQUEST_HEADER_SIZE];
        bytes[64..68].copy_from_slice(&37u32.to_ne_bytes());
        let h: RequestHeader = bytemuck::pod_read_unaligned(&bytes);
        assert_eq!(h.tiling_v3(), 37);
        assert_eq!(h.reserved_v3(), [0; 3]);
        #[cfg(target_endian = "little")]
        assert_eq!(
            (
                h.tiling,
                h.fallback,
                h.min_disparity,
                h.engine,
                h.max_disparity
            ),
            (37, 0, 0, 0, 0),
            "a valid version-3 request reads the same in the version-4 layout"
        );
        bytes[77..80].copy_from_slice(&[0, 9, 0]);
        let h: RequestHeader = bytemuck::pod_read_unaligned(&bytes);
        assert_eq!(h.reserved_v3(), [0, 9, 0]);
    }

    #[test]
    fn response_round_trips_through_bytes() {
        let mut h = ResponseHeader::new(42, Status::Ok);
        h.width = 640;
        h.height = 480;
        h.disparity_offset = 64;
        h.backend = BackendKind::Wgpu as u32;
        h.model_channels = 128;
        h.model_blocks = 1;
        h.scale = 1;
        h.memory_bytes = 0x1122_3344_5566_7788;
        h.units = 12;
        h.engine = Engine::Classical as u8;
        h.fallback = 1;
        for (i, s) in Stage::ALL.into_iter().enumerate() {
            *h.timings.stage_mut(s) = 1000 + i as u64;
        }
        h.timings.total_ns = 99;
        h.set_device("wgpu (NVIDIA H100, Vulkan, NVIDIA)");
        let bytes = bytemuck::bytes_of(&h);
        assert_eq!(bytes.len(), RESPONSE_HEADER_SIZE);
        let back: ResponseHeader = bytemuck::pod_read_unaligned(bytes);
        assert_eq!(back, h);
        assert_eq!(back.timings.stage(Stage::LocalRefinement), 1005);
        assert_eq!(back.device(), "wgpu (NVIDIA H100, Vulkan, NVIDIA)");
        assert_eq!(back.engine(), Ok(Some(Engine::Classical)));
        assert!(back.is_fallback());
        #[cfg(target_endian = "little")]
        {
            // status at 16, backend at 64, stage slot k at 88 + 8k, total at 168.
            assert_eq!(&bytes[16..20], &1u32.to_le_bytes());
            assert_eq!(&bytes[64..68], &2u32.to_le_bytes());
            assert_eq!(&bytes[68..72], &1u32.to_le_bytes());
            assert_eq!(&bytes[88 + 5 * 8..96 + 5 * 8], &1005u64.to_le_bytes());
            assert_eq!(&bytes[168..176], &99u64.to_le_bytes());
            assert_eq!(&bytes[176..180], b"wgpu");
            assert_eq!(&bytes[240..248], &0x1122_3344_5566_7788u64.to_le_bytes());
            assert_eq!(&bytes[248..252], &12u32.to_le_bytes());
            assert_eq!(&bytes[252..256], &[2, 1, 0, 0]);
        }
    }

    #[test]
    fn device_is_cut_on_a_character_boundary() {
        let mut h = ResponseHeader::default();
        assert_eq!(h.device(), "");
        // 63 ASCII bytes then a 2-byte character: it does not fit whole.
        let long = format!("{}é and more", "a".repeat(63));
        h.set_device(&long);
        assert_eq!(h.device(), "a".repeat(63));
        h.set_device("short");
        assert_eq!(h.device(), "short", "a shorter name clears the rest");
        // Bytes from an untrusted writer: invalid UTF-8 is cut, not a panic.
        h.device[2] = 0xff;
        assert_eq!(h.device(), "sh");
    }

    #[test]
    fn defaults_and_accessors() {
        let r = RequestHeader::default();
        assert_eq!(r.magic, PROTOCOL_MAGIC);
        assert_eq!(r.version, PROTOCOL_VERSION);
        assert_eq!(r.outputs, 7);
        assert_eq!(r.refinement_iterations, ITERATIONS_SERVER_DEFAULT);
        assert_eq!((r.memory_budget_mib, r.preview_scale), (0, 0));
        assert_eq!(
            (r.engine, r.fallback, r.min_disparity, r.max_disparity),
            (0, 0, 0, 0)
        );
        assert_eq!(r.engine(), Ok(None));
        assert_eq!(sample_request().engine(), Ok(Some(Engine::Classical)));
        assert!(RequestHeader { engine: 7, ..r }.engine().is_err());
        assert!(r.pixel_format().is_err());
        assert_eq!(sample_request().pixel_format(), Ok(PixelFormat::Rgb8));

        let ok = ResponseHeader::new(7, Status::Ok);
        assert_eq!(ok.status(), Ok(Status::Ok));
        assert_eq!(ok.reason(), Ok(None));
        assert_eq!(ok.backend(), Ok(None));
        let bad = ResponseHeader::rejected(7, Reason::ImagesOverlap);
        assert_eq!(bad.request_id, 7);
        assert_eq!(bad.status(), Ok(Status::InvalidRequest));
        assert_eq!(bad.reason(), Ok(Some(Reason::ImagesOverlap)));
        assert_eq!((bad.scale, bad.memory_bytes, bad.units), (0, 0, 0));
        let small = ResponseHeader::budget_too_small(8, 3 << 30);
        assert_eq!(small.request_id, 8);
        assert_eq!(small.status(), Ok(Status::InvalidRequest));
        assert_eq!(small.reason(), Ok(Some(Reason::BudgetTooSmall)));
        assert_eq!(small.memory_bytes, 3 << 30);
        assert_eq!((small.scale, small.units, small.reserved1), (0, 0, 0));
        assert_eq!((ok.engine(), ok.is_fallback()), (Ok(None), false));
        let classical = ResponseHeader {
            engine: Engine::Classical as u8,
            fallback: 1,
            ..ok
        };
        let v3 = classical.for_request_version(3);
        assert_eq!((v3.version, v3.engine, v3.fallback), (3, 0, 0));
        let v4 = classical.for_request_version(4);
        assert_eq!((v4.version, v4.engine, v4.fallback), (4, 2, 1));
        assert_eq!(classical.for_request_version(99).version, PROTOCOL_VERSION);
        assert_eq!(small.width, 0);
        let garbage = ResponseHeader {
            status: 77,
            reason: 99,
            backend: 9,
            engine: 3,
            ..ok
        };
        assert!(garbage.engine().is_err());
        assert!(garbage.status().is_err());
        assert!(garbage.reason().is_err());
        assert!(garbage.backend().is_err());
        assert!(ResponseHeader::default().status().is_err());
    }

    #[test]
    fn pinned_type_names() {
        // SAFETY (of the call, not of memory): `type_name` is an unsafe trait fn
        // only because implementors must keep layouts in sync across languages.
        unsafe {
            assert_eq!(
                <RequestHeader as ZeroCopySend>::type_name(),
                "S2m2RequestHeader"
            );
            assert_eq!(
                <ResponseHeader as ZeroCopySend>::type_name(),
                "S2m2ResponseHeader"
            );
            assert_eq!(<Timings as ZeroCopySend>::type_name(), "S2m2Timings");
        }
    }
}
