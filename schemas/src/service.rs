//! Names of the iceoryx2 services that make up the depth service.
//!
//! Every name is derived from one base (default [`DEFAULT_SERVICE_BASE`]), so
//! several daemons can run side by side under different bases. The functions
//! only build strings; turning one into an `iceoryx2` `ServiceName` (which can
//! fail for an over-long base) is the caller's job.

/// The default service base name.
pub const DEFAULT_SERVICE_BASE: &str = "s2m2";

/// Payload alignment, in bytes, of both directions of the request-response
/// service (`request_payload_alignment` / `response_payload_alignment`). The
/// payload start is aligned to it, so float32 planes at 64-byte offsets can be
/// read as `&[f32]` in place.
pub const PAYLOAD_ALIGNMENT: usize = 64;

/// The request-response service, `"{base}/depth"`: `[u8]` payloads with
/// [`RequestHeader`](crate::RequestHeader) / [`ResponseHeader`](crate::ResponseHeader).
pub fn request_service_name(base: &str) -> String {
    format!("{base}/depth")
}

/// The event service clients notify after sending a request, `"{base}/depth/request-event"`.
pub fn request_event_service_name(base: &str) -> String {
    format!("{base}/depth/request-event")
}

/// The event service the daemon notifies after sending a response,
/// `"{base}/depth/response-event"`.
pub fn response_event_service_name(base: &str) -> String {
    format!("{base}/depth/response-event")
}

/// The status publish-subscribe service (history 1), `"{base}/status"`.
pub fn status_service_name(base: &str) -> String {
    format!("{base}/status")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_for_default_and_custom_base() {
        assert_eq!(request_service_name(DEFAULT_SERVICE_BASE), "s2m2/depth");
        assert_eq!(
            request_event_service_name(DEFAULT_SERVICE_BASE),
            "s2m2/depth/request-event"
        );
        assert_eq!(
            response_event_service_name(DEFAULT_SERVICE_BASE),
            "s2m2/depth/response-event"
        );
        assert_eq!(status_service_name(DEFAULT_SERVICE_BASE), "s2m2/status");
        assert_eq!(request_service_name("lab/cam0"), "lab/cam0/depth");
    }
}
