//! The s2m2 wire contract: what a client puts into shared memory for the
//! depth-service daemon `s2m2d`, and what it gets back.
//!
//! * [`RequestHeader`] / [`ResponseHeader`]: the `#[repr(C)]` user headers of
//!   the request-response service, with pinned iceoryx2 type names
//!   (`"S2m2RequestHeader"`, `"S2m2ResponseHeader"`).
//! * [`PixelFormat`], [`Status`], [`Reason`], [`BackendKind`], [`Engine`],
//!   [`Stage`], [`Outputs`]: the codes those headers carry as plain integers.
//! * [`validate_request`]: the one check of an untrusted request against its
//!   payload, giving a [`FrameLayout`] that is safe to read pixels with.
//! * [`response_layout`]: where the float32 planes go in a response payload.
//! * [`request_service_name`] and friends: the service names.
//! * [`StatusReport`]: the JSON document of the status service.
//! * [`TraceBatch`]: the trace events published while `s2m2 trace` records;
//!   [`recorder`]: the process's recorder that makes them.
//! * [`encode_request`], [`decode_reply`] and friends: the same headers and
//!   planes as bytes for peers on other hosts (the Zenoh bridge).
//!
//! This crate knows nothing of the network or of `s2m2-core`; `README.md` has
//! the byte layout for producers in other languages.

mod codes;
mod header;
pub mod perfetto;
pub mod recorder;
mod remote;
mod response;
mod service;
mod status;
mod stream;
mod trace;
mod validate;

pub use codes::{
    BackendKind, Engine, Outputs, PixelFormat, Reason, STAGE_COUNT, Stage, Status, UnknownCode,
};
pub use header::{
    DEVICE_FIELD_SIZE, ENGINE_DAEMON_DEFAULT, HEADER_ALIGN, ITERATIONS_SERVER_DEFAULT,
    MAX_DISPARITY_DEFAULT, MAX_REFINEMENT_ITERATIONS, MAX_TILING_STRIPS, MEMORY_BUDGET_DAEMON,
    PREVIEW_SCALE_AUTO, PREVIEW_SCALE_DEFAULT, REQUEST_HEADER_SIZE, RESPONSE_HEADER_SIZE,
    RequestHeader, ResponseHeader, TILING_AUTO, TIMINGS_SIZE, Timings,
};
pub use perfetto::perfetto_trace;
pub use remote::{
    PlaneEncoding, REMOTE_ENVELOPE_SIZE, REMOTE_MAGIC, REMOTE_VERSION, RemoteEnvelope, RemoteError,
    RemoteReply, decode_reply, decode_request, encode_reply, encode_request, remote_bridge_key,
    remote_depth_key, remote_infer_key, remote_preview_key,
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
    AdapterStatus, ClientStatus, Counters, EnginesStatus, InProgressStatus, LimitsStatus,
    ModelStatus, RECENT_LATENCY_SAMPLES, RecentStatus, RigStatus, SchedulingStatus, StatusReport,
};
pub use stream::{
    DEPTH_BORROWED, DepthEventService, DepthService, FRAMES_BORROWED, FramesService, MAX_CAMERAS,
    MAX_STREAM_NAME, STREAM_STAMP_MAGIC, STREAM_STAMP_SIZE, StreamResults, StreamServiceError,
    StreamStamp, create_depth_services, open_depth_services, open_frames_service,
    stream_depth_event_service_name, stream_depth_service_name, stream_frames_service_name,
    stream_preview_service_name, valid_stream_name,
};
pub use trace::{
    MAX_BATCH_EVENTS, MAX_TRACE_PUBLISHERS, MAX_TRACE_RECORDERS, TRACE_RECORDER_BUFFER, TraceBatch,
    TraceEvent, TraceKey, TracePublisher, TraceService, TraceServiceError, flow_id,
    open_trace_service, publish_bytes, publish_trace, trace_publisher, trace_recorders,
    trace_service_name,
};
pub use validate::{
    DisparityRange, Eye, FrameLayout, Limits, MAX_DISPARITY_SPAN, RequestError, RequestOptions,
    default_max_disparity, validate_request,
};

/// First field of both headers: the bytes `"S2M2"` read as a little-endian `u32`
/// (`0x324D_3253`).
pub const PROTOCOL_MAGIC: u32 = u32::from_le_bytes(*b"S2M2");

/// Second field of both headers. Bumped on any change to either header or to
/// the payload layout. 4 added the engine choice, the deadline fallback and
/// the classical engine's disparity range to the request, and the engine
/// that answered to the response; 5 added the request's `rig` (narrowing
/// `pixel_format` to 16 bits), the depth plane (`outputs` bit 8, its offset
/// in the response's old `timings.tiling_merge_ns` slot) and the response's
/// `rectified`.
pub const PROTOCOL_VERSION: u32 = 5;

/// The oldest request version the daemon still accepts. A version-3 request
/// is read in the version-3 layout (its new fields at their defaults) and
/// answered with version 3 (the response's `engine` and `fallback` bytes 0);
/// a version-4 one likewise in the version-4 layout, answered with version 4.
pub const MIN_PROTOCOL_VERSION: u32 = 3;

const _: () = assert!(PROTOCOL_MAGIC == 0x324D_3253);
