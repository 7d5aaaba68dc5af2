//! The s2m2 wire contract: what a client puts into shared memory for the
//! depth-service daemon `s2m2d`, and what it gets back.
//!
//! * [`RequestHeader`] / [`ResponseHeader`]: the `#[repr(C)]` user headers of
//!   the request-response service, with pinned iceoryx2 type names
//!   (`"S2m2RequestHeader"`, `"S2m2ResponseHeader"`).
//! * [`PixelFormat`], [`Status`], [`Reason`], [`BackendKind`], [`Stage`],
//!   [`Outputs`]: the codes those headers carry as plain integers.
//! * [`validate_request`]: the one check of an untrusted request against its
//!   payload, giving a [`FrameLayout`] that is safe to read pixels with.
//! * [`response_layout`]: where the float32 planes go in a response payload.
//! * [`request_service_name`] and friends: the service names.
//! * [`StatusReport`]: the JSON document of the status service.
//!
//! This crate knows nothing of the network or of `s2m2-core`; `README.md` has
//! the byte layout for producers in other languages.

mod codes;
mod header;
mod response;
mod service;
mod status;
mod validate;

pub use codes::{
    BackendKind, Outputs, PixelFormat, Reason, STAGE_COUNT, Stage, Status, UnknownCode,
};
pub use header::{
    DEVICE_FIELD_SIZE, HEADER_ALIGN, ITERATIONS_SERVER_DEFAULT, MAX_REFINEMENT_ITERATIONS,
    MAX_TILING_STRIPS, MEMORY_BUDGET_DAEMON, PREVIEW_SCALE_AUTO, PREVIEW_SCALE_DEFAULT,
    REQUEST_HEADER_SIZE, RESPONSE_HEADER_SIZE, RequestHeader, ResponseHeader, TILING_AUTO,
    TIMINGS_SIZE, Timings,
};
pub use response::{
    PLANE_ALIGN, PLANES_START, Plane, ResponseLayout, ResponseLayoutError, response_layout,
};
pub use service::{
    DEFAULT_IPC_PREFIX, DEFAULT_SERVICE_BASE, InvalidPrefix, PAYLOAD_ALIGNMENT, iceoryx2_config,
    monotonic_now_ns, request_event_service_name, request_service_name,
    response_event_service_name, status_service_name,
};
pub use status::{
    AdapterStatus, ClientStatus, Counters, InProgressStatus, LimitsStatus, ModelStatus,
    SchedulingStatus, StatusReport,
};
pub use validate::{Eye, FrameLayout, Limits, RequestError, RequestOptions, validate_request};

/// First field of both headers: the bytes `"S2M2"` read as a little-endian `u32`
/// (`0x324D_3253`).
pub const PROTOCOL_MAGIC: u32 = u32::from_le_bytes(*b"S2M2");

/// Second field of both headers. Bumped on any change to either header or to
/// the payload layout.
pub const PROTOCOL_VERSION: u32 = 3;

const _: () = assert!(PROTOCOL_MAGIC == 0x324D_3253);
