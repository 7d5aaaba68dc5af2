//! The client's typed errors, one enum per operation.

use s2m2_core::plan::fmt_bytes;
use s2m2_schemas::{Reason, Status};

/// Why [`Client::connect`](crate::Client::connect) failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ConnectError {
    /// No daemon has created the service (or it is gone and no client keeps it).
    #[error("no s2m2 daemon serves {service:?} (ipc prefix {prefix:?}); start s2m2d first")]
    NoDaemon { service: String, prefix: String },
    /// The service exists with other header types or settings.
    #[error("the service {service:?} does not speak this client's protocol: {detail}")]
    ProtocolMismatch { service: String, detail: String },
    /// The daemon admits no more clients.
    #[error("the daemon serving {service:?} admits no more clients")]
    TooManyClients { service: String },
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
    /// No bridge for the service answered at the remote endpoints.
    #[error(
        "no s2m2 bridge for {service:?} answered within {timeout:?}; is s2m2-bridge running and listening there?"
    )]
    NoBridge {
        service: String,
        timeout: std::time::Duration,
    },
    /// The network session to a remote bridge failed.
    #[error("remote: {detail}")]
    Remote { detail: String },
}

/// Why loaning or submitting a frame failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SubmitError {
    /// No daemon is serving right now (it may be restarting).
    #[error("no s2m2 daemon is serving {service:?}")]
    NoDaemon { service: String },
    /// The frame geometry cannot be expressed (zero or overflowing size).
    #[error("invalid frame: {0}")]
    InvalidFrame(String),
    /// An image slice given to [`Client::submit_copy`](crate::Client::submit_copy)
    /// has the wrong length.
    #[error("{which} image has {len} bytes; {width}x{height} {format} needs {expected}")]
    ImageSize {
        which: &'static str,
        len: usize,
        width: u32,
        height: u32,
        format: &'static str,
        expected: usize,
    },
    /// A [`SubmitOptions`](crate::SubmitOptions) field cannot be put on the wire.
    #[error("invalid option {option}: {detail}")]
    InvalidOption {
        option: &'static str,
        detail: String,
    },
    /// The client already has as many requests outstanding as the daemon allows.
    #[error("too many requests in flight; wait for one first")]
    TooManyInFlight,
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
    /// The query could not be sent to the remote bridge.
    #[error("remote: {detail}")]
    Remote { detail: String },
}

/// Why waiting for a result failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WaitError {
    /// No response within the timeout (the daemon may be busy, or gone).
    #[error("no response within {0:?}")]
    Timeout(std::time::Duration),
    /// The daemon let go of the request without answering (it stopped or crashed).
    #[error("the daemon dropped the request without answering (it stopped or crashed)")]
    Disconnected,
    /// The daemon answered without a result.
    #[error("request {request_id} was answered {status}{}", reason.map(|r| format!(" ({r})")).unwrap_or_default())]
    Rejected {
        request_id: u64,
        status: Status,
        reason: Option<Reason>,
    },
    /// The daemon's planner found no plan within the memory budget (the
    /// request's or the daemon's): an `invalid-request` answer with reason
    /// `budget-too-small`. `minimum_bytes` is the least budget this frame needs.
    #[error(
        "request {request_id}: the memory budget is too small; this frame needs at least {} ({minimum_bytes} bytes)",
        fmt_bytes(*minimum_bytes)
    )]
    BudgetTooSmall { request_id: u64, minimum_bytes: u64 },
    /// The request's final answer has already been returned: nothing more
    /// comes on it.
    #[error("request {request_id} has already had its final answer")]
    Finished { request_id: u64 },
    /// The previous response of this request is still held and the service
    /// lends one response per request at a time: drop the preview before
    /// receiving the final answer.
    #[error(
        "request {request_id}: a response of it is still held; drop the preview before receiving the next answer"
    )]
    ResponseHeld { request_id: u64 },
    /// The response does not follow the protocol (version, status, layout).
    #[error("malformed response: {0}")]
    ProtocolMismatch(String),
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
    /// The remote bridge answered with an error instead of a response
    /// (a message it cannot read, no daemon behind it).
    #[error("the remote bridge refused the request: {detail}")]
    Remote { detail: String },
}
