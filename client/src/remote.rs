//! A depth service on another host, through its Zenoh bridge (`s2m2-bridge`).
//!
//! The same requests, answers and errors as a local [`Client`](crate::Client)
//! and [`DepthSubscriber`](crate::DepthSubscriber), with the bytes copied
//! over the network instead of shared (the wire format is in
//! `schemas/README.md`, "Across hosts"). Planes may travel as half floats
//! ([`PlaneEncoding::F16`]); the result still reads as float32.

use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use s2m2_schemas::{
    PixelFormat, PlaneEncoding, RequestHeader, Status, decode_reply, encode_request,
    remote_depth_key, remote_infer_key, remote_preview_key,
};
use zenoh::Wait;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::query::{ConsolidationMode, Reply};
use zenoh::sample::Sample;

use crate::client::{
    SubmitOptions, apply_options, check_image_sizes, packed_layout, set_geometry, wait_final,
};
use crate::error::{ConnectError, SubmitError, WaitError};
use crate::result::{Answer, DepthResult};

/// How long a query stays open on the network (the wait itself is bounded
/// by the timeout given to [`RemotePending::next`]).
const QUERY_LIFETIME: Duration = Duration::from_secs(3600);

/// Where the bridge is and how the planes should travel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RemoteOptions {
    /// Zenoh endpoints of the bridge, e.g. `tcp/10.0.0.2:7447`.
    pub connect: Vec<String>,
    /// Base of the service names (the daemon's and bridge's `service`).
    pub service: String,
    /// How the planes travel back ([`PlaneEncoding::F32`] is exact).
    pub encoding: PlaneEncoding,
    /// How long [`RemoteClient::connect`] waits for the bridge to answer.
    pub connect_timeout: Duration,
}

impl RemoteOptions {
    /// The bridge at `endpoint`, the service from `S2M2_SERVICE` or the
    /// default, float32 planes, 10 s to connect.
    pub fn new(endpoint: &str) -> RemoteOptions {
        RemoteOptions {
            connect: vec![endpoint.to_owned()],
            service: crate::ClientOptions::default().service,
            encoding: PlaneEncoding::F32,
            connect_timeout: Duration::from_secs(10),
        }
    }
}

/// A Zenoh session that listens on nothing, scouts nothing and connects
/// to `connect` only.
fn open_session(connect: &[String]) -> Result<zenoh::Session, ConnectError> {
    let err = |detail: String| ConnectError::Remote { detail };
    if connect.is_empty() {
        return Err(err("no endpoint to connect to".into()));
    }
    let mut config = zenoh::Config::default();
    let endpoints = serde_json::to_string(connect).map_err(|e| err(e.to_string()))?;
    for (key, value) in [
        ("mode", "\"peer\"".to_owned()),
        ("connect/endpoints", endpoints),
        ("listen/endpoints", "[]".to_owned()),
        ("scouting/multicast/enabled", "false".to_owned()),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| err(format!("zenoh config {key}: {e}")))?;
    }
    zenoh::open(config)
        .wait()
        .map_err(|e| err(format!("opening a zenoh session: {e}")))
}

/// Waits until the bridge's liveliness token for `service` is visible.
fn wait_for_bridge(
    session: &zenoh::Session,
    service: &str,
    timeout: Duration,
) -> Result<(), ConnectError> {
    let key = s2m2_schemas::remote_bridge_key(service);
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let replies = session
            .liveliness()
            .get(&key)
            .timeout(left.max(Duration::from_millis(100)))
            .wait()
            .map_err(|e| ConnectError::Remote {
                detail: format!("asking for the bridge: {e}"),
            })?;
        if replies.recv().is_ok() {
            return Ok(());
        }
        if Instant::now() >= deadline {
            return Err(ConnectError::NoBridge {
                service: service.to_owned(),
                timeout,
            });
        }
        // The connection may still be coming up: ask again.
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A client of a depth service on another host.
pub struct RemoteClient {
    session: zenoh::Session,
    infer_key: String,
    encoding: PlaneEncoding,
    next_request_id: AtomicU64,
}

impl std::fmt::Debug for RemoteClient {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteClient")
            .field("infer_key", &self.infer_key)
            .field("encoding", &self.encoding)
            .finish_non_exhaustive()
    }
}

impl RemoteClient {
    /// Connects to the bridge and waits until it is there.
    pub fn connect(options: &RemoteOptions) -> Result<RemoteClient, ConnectError> {
        let session = open_session(&options.connect)?;
        wait_for_bridge(&session, &options.service, options.connect_timeout)?;
        Ok(RemoteClient {
            session,
            infer_key: remote_infer_key(&options.service),
            encoding: options.encoding,
            next_request_id: AtomicU64::new(1),
        })
    }

    /// Sends two packed images (as [`Client::submit_copy`](crate::Client::submit_copy)).
    pub fn submit_copy(
        &self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
        format: PixelFormat,
        options: &SubmitOptions,
    ) -> Result<RemotePending, SubmitError> {
        let (stride, image, right_at, total) = packed_layout(width, height, format)?;
        check_image_sizes(left, right, width, height, format, image)?;
        let mut header = RequestHeader {
            request_id: self.next_request_id.fetch_add(1, Ordering::Relaxed),
            ..RequestHeader::default()
        };
        set_geometry(&mut header, width, height, format, stride, right_at);
        apply_options(&mut header, options)?;
        // Over the network the deadline is relative: the clocks differ.
        header.deadline_ns = options.deadline.map_or(0, |d| {
            u64::try_from(d.as_nanos()).unwrap_or(u64::MAX).max(1)
        });
        // The message is built once, the images copied straight into it.
        let mut bytes = encode_request(self.encoding, &header, &[]);
        let start = bytes.len();
        bytes.resize(start + total, 0);
        bytes[start..start + image].copy_from_slice(left);
        bytes[start + right_at..].copy_from_slice(right);
        self.query(&header, bytes)
    }

    /// Sends `header` and `payload` as they are (the bridge and the daemon
    /// check them as they check a local request; `deadline_ns` is relative).
    pub fn send(
        &self,
        header: &RequestHeader,
        payload: &[u8],
    ) -> Result<RemotePending, SubmitError> {
        self.query(header, encode_request(self.encoding, header, payload))
    }

    /// Sends the encoded request `bytes` for `header`.
    fn query(&self, header: &RequestHeader, bytes: Vec<u8>) -> Result<RemotePending, SubmitError> {
        let sent_at = Instant::now();
        let replies = self
            .session
            .get(&self.infer_key)
            .payload(bytes)
            .consolidation(ConsolidationMode::None)
            .timeout(QUERY_LIFETIME)
            .wait()
            .map_err(|e| SubmitError::Remote {
                detail: e.to_string(),
            })?;
        Ok(RemotePending {
            replies,
            request_id: header.request_id,
            request_size: (header.width, header.height),
            sent_at,
            finished: Cell::new(false),
        })
    }
}

/// A request sent to a remote depth service.
#[derive(Debug)]
pub struct RemotePending {
    replies: FifoChannelHandler<Reply>,
    request_id: u64,
    request_size: (u32, u32),
    sent_at: Instant,
    finished: Cell<bool>,
}

impl RemotePending {
    /// The request id.
    pub fn request_id(&self) -> u64 {
        self.request_id
    }

    /// Waits up to `timeout` for the next answer (the preview, if one was
    /// asked for, then the final answer), as [`Pending::next`](crate::Pending::next).
    pub fn next(&self, timeout: Duration) -> Result<Answer, WaitError> {
        if self.finished.get() {
            return Err(WaitError::Finished {
                request_id: self.request_id,
            });
        }
        let reply = match self.replies.recv_timeout(timeout) {
            Ok(Some(reply)) => reply,
            Ok(None) => return Err(WaitError::Timeout(timeout)),
            // The query ended without a final answer: the bridge went away.
            Err(_) => {
                self.finished.set(true);
                return Err(WaitError::Disconnected);
            }
        };
        let sample = match reply.result() {
            Ok(sample) => sample,
            Err(e) => {
                self.finished.set(true);
                return Err(WaitError::Remote {
                    detail: String::from_utf8_lossy(&e.payload().to_bytes()).into_owned(),
                });
            }
        };
        let decoded = decode_reply(&sample.payload().to_bytes())
            .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
        let preview = decoded.header.status == Status::Preview as u32;
        self.finished.set(!preview);
        let result = DepthResult::from_remote(decoded, self.sent_at.elapsed(), self.request_size)?;
        Ok(if preview {
            Answer::Preview(result)
        } else {
            Answer::Final(result)
        })
    }

    /// Waits up to `timeout` for the final answer, dropping a preview on the
    /// way, as [`Pending::wait`](crate::Pending::wait).
    pub fn wait(&self, timeout: Duration) -> Result<DepthResult, WaitError> {
        wait_final(timeout, |left| self.next(left))
    }
}

/// A subscriber of a stream's results on another host.
pub struct RemoteDepthSubscriber {
    _session: zenoh::Session,
    subscriber: Subscriber<FifoChannelHandler<Sample>>,
}

impl std::fmt::Debug for RemoteDepthSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RemoteDepthSubscriber")
            .field("key", &self.subscriber.key_expr().as_str())
            .finish_non_exhaustive()
    }
}

impl RemoteDepthSubscriber {
    /// Subscribes to stream `name`'s final results through the bridge.
    pub fn open(options: &RemoteOptions, name: &str) -> Result<Self, ConnectError> {
        Self::subscribe(options, name, remote_depth_key)
    }

    /// Subscribes to stream `name`'s previews through the bridge.
    pub fn open_previews(options: &RemoteOptions, name: &str) -> Result<Self, ConnectError> {
        Self::subscribe(options, name, remote_preview_key)
    }

    fn subscribe(
        options: &RemoteOptions,
        name: &str,
        key: fn(&str, &str) -> String,
    ) -> Result<Self, ConnectError> {
        if !s2m2_schemas::valid_stream_name(name) {
            return Err(ConnectError::Remote {
                detail: format!("{name:?} is not a valid stream name"),
            });
        }
        let key = key(&options.service, name);
        let key = key.as_str();
        let session = open_session(&options.connect)?;
        wait_for_bridge(&session, &options.service, options.connect_timeout)?;
        let subscriber =
            session
                .declare_subscriber(key)
                .wait()
                .map_err(|e| ConnectError::Remote {
                    detail: format!("subscribing to {key}: {e}"),
                })?;
        Ok(RemoteDepthSubscriber {
            _session: session,
            subscriber,
        })
    }

    /// Waits up to `timeout` for the next result; its
    /// [`stream_stamp`](DepthResult::stream_stamp) gives the sequence
    /// number and the daemon's drops (gaps in the sequence beyond those
    /// were lost on the way, for a subscriber too slow for the stream).
    /// A result without planes is its error, as locally.
    pub fn next(&self, timeout: Duration) -> Result<DepthResult, WaitError> {
        let sample = match self.subscriber.recv_timeout(timeout) {
            Ok(Some(s)) => s,
            Ok(None) => return Err(WaitError::Timeout(timeout)),
            Err(_) => return Err(WaitError::Disconnected),
        };
        let decoded = decode_reply(&sample.payload().to_bytes())
            .map_err(|e| WaitError::ProtocolMismatch(e.to_string()))?;
        DepthResult::from_remote_sample(decoded, Duration::ZERO)
    }
}
