//! Camera streams: publish-subscribe beside the request-response service.
//!
//! A camera publishes frames on `"{base}/stream/{name}/frames"`: the user
//! header is a [`RequestHeader`] (its `request_id` is the frame's sequence
//! number, its `capture_timestamp_ns` the capture time) and the payload the pair, laid
//! out and validated exactly as a request's. The daemon publishes each
//! result on `"{base}/stream/{name}/depth"`: a [`ResponseHeader`] (the
//! frame's sequence number as `request_id`, engine, timings) and the planes
//! as in a response, one shared sample that every subscriber reads in place.
//! A frame that asks for a preview gets it first on
//! `"{base}/stream/{name}/preview"` (same layout, status `Preview`). After
//! each result it notifies `"{base}/stream/{name}/depth-event"`.
//!
//! Both sides open the services with the functions here, so their quality
//! of service agrees. It is chosen so that nobody waits for anybody:
//! * frames: the daemon's subscriber keeps only the newest frame (buffer 1,
//!   safe overflow): a stream never builds a backlog, and the sequence
//!   numbers it skipped count as dropped;
//! * depth: each subscriber's buffer holds the newest result only and the
//!   publisher overwrites it (safe overflow), so a slow or stalled
//!   subscriber misses results instead of slowing the daemon or the other
//!   subscribers; history 1 gives a late joiner the last result.

use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;

use crate::{RequestHeader, ResponseHeader};

type Svc = ipc::Service;

/// The frames service of a camera stream.
pub type FramesService = PubSubFactory<Svc, [u8], RequestHeader>;
/// The depth service of a camera stream.
pub type DepthService = PubSubFactory<Svc, [u8], ResponseHeader>;
/// The event service the daemon notifies after each depth result.
pub type DepthEventService = EventFactory<Svc>;

/// Longest stream name.
pub const MAX_STREAM_NAME: usize = 64;

/// Frames a subscriber of the frames service may hold at once: the daemon
/// holds one computing, one waiting for its turn, one waiting for memory or
/// for its classical fallback, and two while it takes the newest of those
/// that arrived.
pub const FRAMES_BORROWED: usize = 5;

/// Results a depth subscriber may hold at once.
pub const DEPTH_BORROWED: usize = 2;

/// Cameras that may publish on one stream at once (one, and a spare for a
/// camera process that restarts before its old port is cleaned up).
pub const MAX_CAMERAS: usize = 2;

/// First field of a [`StreamStamp`]: the bytes `"STRM"` as a little-endian `u32`.
pub const STREAM_STAMP_MAGIC: u32 = u32::from_le_bytes(*b"STRM");

/// What a stream's depth sample carries besides the response header, in the
/// first 64 bytes of its payload (before the planes, which start at
/// [`PLANES_START`](crate::PLANES_START); responses to requests leave them
/// zero). Times are `CLOCK_MONOTONIC` nanoseconds, as in the headers.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct StreamStamp {
    /// [`STREAM_STAMP_MAGIC`].
    pub magic: u32,
    /// 1.
    pub version: u32,
    /// The frame's sequence number (also the header's `request_id`).
    pub sequence: u64,
    /// The frame's `capture_timestamp_ns` as the camera set it.
    pub capture_ns: u64,
    /// When the daemon published this result.
    pub published_ns: u64,
    /// Frames of this stream the daemon dropped so far (superseded or never
    /// seen), this one's predecessors included.
    pub dropped_total: u64,
    /// Reserved, 0.
    pub reserved: [u64; 3],
}

/// Bytes of a [`StreamStamp`].
pub const STREAM_STAMP_SIZE: usize = 64;
const _: () = assert!(std::mem::size_of::<StreamStamp>() == STREAM_STAMP_SIZE);
const _: () = assert!(STREAM_STAMP_SIZE <= crate::PLANES_START);

impl StreamStamp {
    /// The stamp at the start of a depth sample's payload, if it has one.
    pub fn read(payload: &[u8]) -> Option<StreamStamp> {
        let bytes = payload.get(..STREAM_STAMP_SIZE)?;
        let stamp: StreamStamp = bytemuck::pod_read_unaligned(bytes);
        (stamp.magic == STREAM_STAMP_MAGIC && stamp.version == 1).then_some(stamp)
    }
}

/// `"{base}/stream/{name}/frames"`.
pub fn stream_frames_service_name(base: &str, name: &str) -> String {
    format!("{base}/stream/{name}/frames")
}

/// `"{base}/stream/{name}/depth"`.
pub fn stream_depth_service_name(base: &str, name: &str) -> String {
    format!("{base}/stream/{name}/depth")
}

/// `"{base}/stream/{name}/preview"`.
pub fn stream_preview_service_name(base: &str, name: &str) -> String {
    format!("{base}/stream/{name}/preview")
}

/// `"{base}/stream/{name}/depth-event"`.
pub fn stream_depth_event_service_name(base: &str, name: &str) -> String {
    format!("{base}/stream/{name}/depth-event")
}

/// A stream name: 1 to [`MAX_STREAM_NAME`] of `A-Z a-z 0-9 _ - .`.
pub fn valid_stream_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= MAX_STREAM_NAME
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_-.".contains(&b))
}

/// Why a stream service could not be opened.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum StreamServiceError {
    /// The name is not a valid stream name (see [`valid_stream_name`]).
    #[error("stream name {0:?} is not valid: use 1 to 64 of A-Z a-z 0-9 _ - .")]
    BadName(String),
    /// No daemon serves the stream (its depth service does not exist).
    #[error("no daemon serves stream {0:?}")]
    NotServed(String),
    /// iceoryx2 refused (another version's layout, limits, ...).
    #[error("{what} of stream {stream:?}: {detail}")]
    Ipc {
        /// What was being done.
        what: &'static str,
        /// The stream.
        stream: String,
        /// iceoryx2's error.
        detail: String,
    },
}

fn service_name(name: &str, full: String) -> Result<ServiceName, StreamServiceError> {
    if !valid_stream_name(name) {
        return Err(StreamServiceError::BadName(name.to_owned()));
    }
    ServiceName::new(&full).map_err(|e| StreamServiceError::Ipc {
        what: "the service name",
        stream: name.to_owned(),
        detail: format!("{e:?}"),
    })
}

/// Opens (or creates) the frames service of stream `name`: cameras and the
/// daemon both call this, in either order.
pub fn open_frames_service(
    node: &Node<Svc>,
    base: &str,
    name: &str,
) -> Result<FramesService, StreamServiceError> {
    let service = service_name(name, stream_frames_service_name(base, name))?;
    node.service_builder(&service)
        .publish_subscribe::<[u8]>()
        .user_header::<RequestHeader>()
        .payload_alignment(payload_alignment(name)?)
        .max_publishers(MAX_CAMERAS)
        // The daemon, and a spare for a restarting one.
        .max_subscribers(2)
        .max_nodes(MAX_CAMERAS + 3)
        .history_size(0)
        .subscriber_max_buffer_size(1)
        .subscriber_max_borrowed_samples(FRAMES_BORROWED)
        .enable_safe_overflow(true)
        .open_or_create()
        .map_err(|e| StreamServiceError::Ipc {
            what: "opening the frames service",
            stream: name.to_owned(),
            detail: format!("{e:?}"),
        })
}

/// Which results of a stream a service carries: the final ones
/// (`…/depth`) or the previews (`…/preview`) of frames that ask for one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StreamResults {
    Final,
    Preview,
}

fn results_service_name(base: &str, name: &str, which: StreamResults) -> String {
    match which {
        StreamResults::Final => stream_depth_service_name(base, name),
        StreamResults::Preview => stream_preview_service_name(base, name),
    }
}

/// Creates (daemon) the final and preview results services of stream
/// `name` for at most `max_subscribers` subscribers each, and the event
/// service both share.
pub fn create_depth_services(
    node: &Node<Svc>,
    base: &str,
    name: &str,
    max_subscribers: usize,
) -> Result<(DepthService, DepthService, DepthEventService), StreamServiceError> {
    let ipc = |what| {
        move |e: String| StreamServiceError::Ipc {
            what,
            stream: name.to_owned(),
            detail: e,
        }
    };
    let results = |which| -> Result<DepthService, StreamServiceError> {
        let service = service_name(name, results_service_name(base, name, which))?;
        node.service_builder(&service)
            .publish_subscribe::<[u8]>()
            .user_header::<ResponseHeader>()
            .payload_alignment(payload_alignment(name)?)
            // The daemon, and a spare for a restarting one.
            .max_publishers(2)
            .max_subscribers(max_subscribers)
            .max_nodes(max_subscribers + 3)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(DEPTH_BORROWED)
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc("opening a results service"))
    };
    let depth = results(StreamResults::Final)?;
    let preview = results(StreamResults::Preview)?;
    let event = service_name(name, stream_depth_event_service_name(base, name))?;
    let event = node
        .service_builder(&event)
        .event()
        // Final and preview subscribers each listen.
        .max_listeners(2 * max_subscribers)
        .max_notifiers(2)
        .max_nodes(2 * max_subscribers + 3)
        .open_or_create()
        .map_err(|e| format!("{e:?}"))
        .map_err(ipc("opening the depth event service"))?;
    Ok((depth, preview, event))
}

/// Opens (subscriber) the final or preview results service of stream
/// `name` and the event service: [`StreamServiceError::NotServed`] when no
/// daemon made them.
pub fn open_depth_services(
    node: &Node<Svc>,
    base: &str,
    name: &str,
    which: StreamResults,
) -> Result<(DepthService, DepthEventService), StreamServiceError> {
    let depth = service_name(name, results_service_name(base, name, which))?;
    let event = service_name(name, stream_depth_event_service_name(base, name))?;
    let opened = |e: String, what| {
        if e.contains("DoesNotExist") {
            StreamServiceError::NotServed(name.to_owned())
        } else {
            StreamServiceError::Ipc {
                what,
                stream: name.to_owned(),
                detail: e,
            }
        }
    };
    let depth = node
        .service_builder(&depth)
        .publish_subscribe::<[u8]>()
        .user_header::<ResponseHeader>()
        .payload_alignment(payload_alignment(name)?)
        .open()
        .map_err(|e| opened(format!("{e:?}"), "opening a results service"))?;
    let event = node
        .service_builder(&event)
        .event()
        .open()
        .map_err(|e| opened(format!("{e:?}"), "opening the depth event service"))?;
    Ok((depth, event))
}

fn payload_alignment(name: &str) -> Result<Alignment, StreamServiceError> {
    Alignment::new(crate::PAYLOAD_ALIGNMENT).ok_or_else(|| StreamServiceError::Ipc {
        what: "the payload alignment",
        stream: name.to_owned(),
        detail: "not a power of two".into(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_names_and_services() {
        assert_eq!(
            stream_frames_service_name("s2m2", "front"),
            "s2m2/stream/front/frames"
        );
        assert_eq!(
            stream_depth_service_name("s2m2", "front"),
            "s2m2/stream/front/depth"
        );
        assert_eq!(
            stream_preview_service_name("s2m2", "front"),
            "s2m2/stream/front/preview"
        );
        assert_eq!(
            stream_depth_event_service_name("s2m2", "front"),
            "s2m2/stream/front/depth-event"
        );
        for good in ["front", "cam_0", "a.b-c", &"x".repeat(64)] {
            assert!(valid_stream_name(good), "{good}");
        }
        for bad in ["", "a/b", "sp ace", "é", &"x".repeat(65)] {
            assert!(!valid_stream_name(bad), "{bad}");
        }
        assert!(Alignment::new(crate::PAYLOAD_ALIGNMENT).is_some());
    }

    #[test]
    fn a_stamp_reads_back_and_zeros_are_no_stamp() {
        let stamp = StreamStamp {
            magic: STREAM_STAMP_MAGIC,
            version: 1,
            sequence: 7,
            capture_ns: 11,
            published_ns: 13,
            dropped_total: 2,
            reserved: [0; 3],
        };
        let mut payload = vec![0u8; 200];
        payload[..STREAM_STAMP_SIZE].copy_from_slice(bytemuck::bytes_of(&stamp));
        assert_eq!(StreamStamp::read(&payload), Some(stamp));
        assert_eq!(StreamStamp::read(&[0u8; 200]), None, "a response's zeros");
        assert_eq!(StreamStamp::read(&payload[..10]), None, "too short");
    }
}
