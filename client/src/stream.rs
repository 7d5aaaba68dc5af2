//! Camera streams: a camera publishes frames once, any number of processes
//! read the depth the daemon publishes for them (see `schemas/README.md`,
//! "Camera streams").
//!
//! [`StreamPublisher`] is the camera side: loan a frame in shared memory,
//! write the pixels in place, publish. [`DepthSubscriber`] reads each result
//! in place from the one sample all subscribers share.

use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::sample_mut::SampleMut;
use s2m2_schemas::{
    DepthEventService, DepthService, FramesService, PixelFormat, RequestHeader, ResponseHeader,
    StreamResults, StreamServiceError, monotonic_now_ns, request_event_service_name,
};

use crate::client::{ClientOptions, SubmitOptions, apply_options, client_node, dbg};
use crate::client::{packed_layout, set_geometry};
use crate::error::{SubmitError, WaitError};
use crate::result::{DepthResult, Relayed};
use crate::trace::{ClientTrace, ResultTrace};

type Svc = ipc::Service;

/// Why a stream port could not be opened or a frame published.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    /// The stream's services (bad name, not served, iceoryx2 refused).
    #[error(transparent)]
    Service(#[from] StreamServiceError),
    /// The frame or its options cannot be put on the wire.
    #[error(transparent)]
    Frame(#[from] SubmitError),
    /// Any other iceoryx2 failure.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
}

fn ipc(what: &'static str) -> impl FnOnce(String) -> StreamError {
    move |detail| StreamError::Ipc { what, detail }
}

/// Starting size of a frame loan; the segment grows to the first frame.
const FRAME_INITIAL_BYTES: usize = 4096;

/// The camera side of stream `name`: publishes frames for the daemon.
pub struct StreamPublisher {
    base: String,
    node: Node<Svc>,
    service: FramesService,
    publisher: Publisher<Svc, [u8], RequestHeader>,
    /// Wakes the daemon; opened once the daemon's event service exists.
    wake: Option<Notifier<Svc>>,
    next_sequence: u64,
    /// The daemon's name for this stream's lane (`stream/{name}`), which
    /// its frames' trace flows are named by.
    lane: String,
    trace: Option<Rc<ClientTrace>>,
}

impl std::fmt::Debug for StreamPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamPublisher")
            .field("next_sequence", &self.next_sequence)
            .finish_non_exhaustive()
    }
}

impl StreamPublisher {
    /// Opens (or creates: a camera may start before the daemon) the frames
    /// service of stream `name`.
    pub fn open(options: &ClientOptions, name: &str) -> Result<Self, StreamError> {
        let node = client_node(&options.ipc_prefix)
            .map_err(|(what, detail)| StreamError::Ipc { what, detail })?;
        // A camera that crashed and restarts frees its old publisher slot.
        let _ = node.try_cleanup_dead_nodes();
        let service = s2m2_schemas::open_frames_service(&node, &options.service, name)?;
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(FRAME_INITIAL_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(dbg)
            .map_err(ipc("creating the frames publisher"))?;
        let trace = if options.trace {
            ClientTrace::open(&node, &options.service, &format!("camera {name}"))
        } else {
            None
        };
        let mut p = StreamPublisher {
            base: options.service.clone(),
            node,
            service,
            publisher,
            wake: None,
            next_sequence: 1,
            lane: format!("stream/{name}"),
            trace,
        };
        p.open_wake();
        Ok(p)
    }

    fn open_wake(&mut self) {
        if self.wake.is_some() {
            return;
        }
        let Ok(name) = ServiceName::new(&request_event_service_name(&self.base)) else {
            return;
        };
        // Absent until a daemon runs; the daemon also looks on its own tick.
        if let Ok(event) = self.node.service_builder(&name).event().open() {
            self.wake = event.notifier_builder().create().ok();
        }
    }

    /// Whether a daemon subscribes to this stream right now.
    pub fn daemon_present(&self) -> bool {
        self.service.dynamic_config().number_of_subscribers() > 0
    }

    /// Loans a frame for two packed `width` × `height` images in `format`
    /// (the right one at the next 64-byte boundary), zeroed, with the next
    /// sequence number.
    pub fn loan_frame(
        &mut self,
        width: u32,
        height: u32,
        format: PixelFormat,
    ) -> Result<StreamFrame<'_>, StreamError> {
        let loaned = Instant::now();
        let (stride, image, right, total) = packed_layout(width, height, format)?;
        let mut sample = self
            .publisher
            .loan_slice(total)
            .map_err(dbg)
            .map_err(ipc("loaning a frame"))?;
        let h = sample.user_header_mut();
        *h = RequestHeader {
            request_id: self.next_sequence,
            ..RequestHeader::default()
        };
        set_geometry(h, width, height, format, stride, right);
        self.next_sequence += 1;
        Ok(StreamFrame {
            publisher: self,
            sample,
            left: 0..image,
            right: right..total,
            loaned,
        })
    }
}

/// A loaned stream frame: write the pixels, then [`StreamFrame::publish`].
pub struct StreamFrame<'p> {
    publisher: &'p mut StreamPublisher,
    sample: SampleMut<Svc, [u8], RequestHeader>,
    left: std::ops::Range<usize>,
    right: std::ops::Range<usize>,
    /// For the trace's `fill` slice.
    loaned: Instant,
}

impl std::fmt::Debug for StreamFrame<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamFrame")
            .field("sequence", &self.sequence())
            .finish_non_exhaustive()
    }
}

impl StreamFrame<'_> {
    /// Both images' bytes, in place in shared memory.
    pub fn images_mut(&mut self) -> (&mut [u8], &mut [u8]) {
        let (left, right) = (self.left.clone(), self.right.clone());
        let payload = self.sample.payload_mut();
        let (head, tail) = payload.split_at_mut(right.start);
        (&mut head[left], &mut tail[..right.len()])
    }

    /// The frame's header (geometry, options), for cameras that lay out the
    /// payload themselves. Everything in it is checked by the daemon.
    pub fn header_mut(&mut self) -> &mut RequestHeader {
        self.sample.user_header_mut()
    }

    /// The whole payload.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.sample.payload_mut()
    }

    /// The frame's sequence number (its results carry it as `request_id`).
    pub fn sequence(&self) -> u64 {
        self.sample.user_header().request_id
    }

    /// Applies `options` (a deadline is taken from now; the capture time is
    /// now unless set) and publishes the frame, then wakes the daemon.
    /// Returns the sequence number.
    pub fn publish(mut self, options: &SubmitOptions) -> Result<u64, StreamError> {
        let h = self.sample.user_header_mut();
        apply_options(h, options)?;
        if h.capture_timestamp_ns == 0 {
            h.capture_timestamp_ns = monotonic_now_ns();
        }
        let sequence = h.request_id;
        let sending = Instant::now();
        self.sample
            .send()
            .map_err(dbg)
            .map_err(ipc("publishing the frame"))?;
        self.publisher.open_wake();
        if let Some(wake) = &self.publisher.wake {
            let _ = wake.notify();
        }
        if let Some(t) = self.publisher.trace.as_ref().filter(|t| t.active()) {
            // A camera reads no answer: its slices go out with each frame.
            let flow = s2m2_schemas::flow_id(&self.publisher.lane, sequence);
            t.sent(flow, sequence, self.loaned, sending, Instant::now());
            t.flush();
        }
        Ok(sequence)
    }
}

/// A reader of stream `name`'s depth results.
pub struct DepthSubscriber {
    _node: Node<Svc>,
    _depth: DepthService,
    _event: DepthEventService,
    subscriber: Subscriber<Svc, [u8], ResponseHeader>,
    listener: Listener<Svc>,
    /// The stream's lane name, which its frames' trace flows are named by.
    lane: String,
    trace: Option<Rc<ClientTrace>>,
}

impl std::fmt::Debug for DepthSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthSubscriber").finish_non_exhaustive()
    }
}

/// Longest single sleep while waiting: a result is found even if its
/// wake-up was lost.
const MAX_SLEEP: Duration = Duration::from_millis(100);

impl DepthSubscriber {
    /// Subscribes to stream `name`'s final results:
    /// [`StreamServiceError::NotServed`] when no daemon serves it.
    pub fn open(options: &ClientOptions, name: &str) -> Result<Self, StreamError> {
        Self::open_results(options, name, StreamResults::Final)
    }

    /// Subscribes to stream `name`'s previews (status `Preview`, planes
    /// `scale` times smaller) of the frames that ask for one
    /// ([`SubmitOptions::preview`]).
    pub fn open_previews(options: &ClientOptions, name: &str) -> Result<Self, StreamError> {
        Self::open_results(options, name, StreamResults::Preview)
    }

    fn open_results(
        options: &ClientOptions,
        name: &str,
        which: StreamResults,
    ) -> Result<Self, StreamError> {
        let node = client_node(&options.ipc_prefix)
            .map_err(|(what, detail)| StreamError::Ipc { what, detail })?;
        // Subscribers that crashed free their slots.
        let _ = node.try_cleanup_dead_nodes();
        let (depth, event) =
            s2m2_schemas::open_depth_services(&node, &options.service, name, which)?;
        let subscriber = depth
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| {
                let detail = dbg(e);
                if detail.contains("ExceedsMaxSupportedSubscribers") {
                    StreamError::Ipc {
                        what: "subscribing: the stream has as many subscribers as it allows",
                        detail,
                    }
                } else {
                    StreamError::Ipc {
                        what: "subscribing to the depth service",
                        detail,
                    }
                }
            })?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(dbg)
            .map_err(ipc("creating the depth listener"))?;
        let trace = if options.trace {
            let track = format!("depth subscriber {name} (pid {})", std::process::id());
            ClientTrace::open(&node, &options.service, &track)
        } else {
            None
        };
        Ok(DepthSubscriber {
            _node: node,
            _depth: depth,
            _event: event,
            subscriber,
            listener,
            lane: format!("stream/{name}"),
            trace,
        })
    }

    /// The newest result, if one arrived since the last call. A result
    /// without planes (the frame was refused, expired, …) is its error
    /// (refusals come on the final results only).
    pub fn try_next(&self) -> Result<Option<DepthResult>, WaitError> {
        let sample = self.subscriber.receive().map_err(|e| WaitError::Ipc {
            what: "receiving a depth result",
            detail: dbg(e),
        })?;
        let Some(sample) = sample else {
            return Ok(None);
        };
        let received = Instant::now();
        let mut result = DepthResult::from_sample(sample, Duration::ZERO)?;
        if let Some(t) = self.trace.as_ref().filter(|t| t.active()) {
            let h = result.header();
            let request_id = h.request_id;
            let preview = h.status == s2m2_schemas::Status::Preview as u32;
            result.set_trace(ResultTrace {
                out: Rc::clone(t),
                flow: s2m2_schemas::flow_id(&self.lane, request_id),
                request_id,
                preview,
                sent: None,
                received,
            });
        }
        Ok(Some(result))
    }

    /// The newest sample as the daemon published it, whatever its status,
    /// unchecked: for relays (the bridge across hosts), whose receivers
    /// check it.
    pub fn try_next_relayed(&self) -> Result<Option<Relayed>, WaitError> {
        let sample = self.subscriber.receive().map_err(|e| WaitError::Ipc {
            what: "receiving a depth result",
            detail: dbg(e),
        })?;
        Ok(sample.map(Relayed::sample))
    }

    /// Waits up to `timeout` for [`DepthSubscriber::try_next_relayed`].
    pub fn next_relayed(&self, timeout: Duration) -> Result<Relayed, WaitError> {
        self.wait_for(timeout, || self.try_next_relayed())
    }

    /// Waits up to `timeout` for the next result.
    pub fn next(&self, timeout: Duration) -> Result<DepthResult, WaitError> {
        self.wait_for(timeout, || self.try_next())
    }

    fn wait_for<T>(
        &self,
        timeout: Duration,
        mut poll: impl FnMut() -> Result<Option<T>, WaitError>,
    ) -> Result<T, WaitError> {
        let start = std::time::Instant::now();
        loop {
            if let Some(r) = poll()? {
                return Ok(r);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(WaitError::Timeout(timeout));
            }
            self.listener
                .timed_wait(|_| {}, left.min(MAX_SLEEP))
                .map_err(|e| WaitError::Ipc {
                    what: "waiting for a depth result",
                    detail: dbg(e),
                })?;
        }
    }
}
