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

/// iceoryx2's default file prefix, used by `s2m2d` and the clients unless
/// told otherwise.
pub const DEFAULT_IPC_PREFIX: &str = "iox2_";

/// An iceoryx2 prefix that is not a valid file-name start.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("ipc prefix {prefix:?} is not valid: use 1 to 64 of A-Z a-z 0-9 . _ -")]
pub struct InvalidPrefix {
    /// The prefix given.
    pub prefix: String,
}

/// The iceoryx2 configuration daemon and clients use: iceoryx2's defaults
/// (no configuration file is read) with `prefix` in front of every file, so
/// that only processes with the same prefix see each other.
pub fn iceoryx2_config(prefix: &str) -> Result<iceoryx2::config::Config, InvalidPrefix> {
    let bad = || InvalidPrefix {
        prefix: prefix.to_owned(),
    };
    let valid = !prefix.is_empty()
        && prefix.len() <= 64
        && prefix
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b));
    if !valid {
        return Err(bad());
    }
    let mut config = iceoryx2::config::Config::default();
    config.global.prefix =
        <iceoryx2::prelude::FileName as iceoryx2::prelude::SemanticString<_>>::new(
            prefix.as_bytes(),
        )
        .map_err(|_| bad())?;
    Ok(config)
}

/// Now on `CLOCK_MONOTONIC`, in nanoseconds: the clock of the headers' time
/// stamps and deadlines (system-wide, so comparable between processes).
pub fn monotonic_now_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    if rc != 0 {
        return 0;
    }
    (ts.tv_sec as u64)
        .saturating_mul(1_000_000_000)
        .saturating_add(ts.tv_nsec as u64)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use iceoryx2::prelude::SemanticString;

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

    #[test]
    fn prefixes_are_checked() {
        let c = iceoryx2_config("t_42.x-").expect("valid prefix");
        assert_eq!(c.global.prefix.as_bytes(), b"t_42.x-");
        for bad in ["", "a/b", "sp ace", &"x".repeat(65)] {
            assert_eq!(iceoryx2_config(bad).unwrap_err().prefix, bad);
        }
    }

    #[test]
    fn monotonic_clock_advances() {
        let a = monotonic_now_ns();
        std::thread::sleep(std::time::Duration::from_millis(2));
        let b = monotonic_now_ns();
        assert!(a > 0 && b >= a + 1_000_000, "{a} {b}");
    }
}
