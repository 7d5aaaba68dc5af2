//! Where work comes from and where its answers go: a client's request
//! (request-response) or a camera stream's frame (publish-subscribe).
//!
//! The scheduler, the planner and the engine see only a [`Source`]'s header
//! and payload and a [`Loan`]'s payload, so a stream is one more lane beside
//! the clients' and gets the same fairness, deadlines and fallback.

use std::mem::MaybeUninit;

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::identifiers::UniqueClientId;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::response_mut_uninit::ResponseMutUninit;
use iceoryx2::sample::Sample;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use s2m2_schemas::{
    Counters, DepthEventService, DepthService, FramesService, RequestHeader, ResponseHeader,
    StreamResults, StreamServiceError, StreamStamp,
};

type Svc = ipc::Service;
pub(crate) type Active = ActiveRequest<Svc, [u8], RequestHeader, [u8], ResponseHeader>;
type ResponseLoan = ResponseMutUninit<Svc, [MaybeUninit<u8>], ResponseHeader>;
type FrameSample = Sample<Svc, [u8], RequestHeader>;
type DepthLoan = SampleMutUninit<Svc, [MaybeUninit<u8>], ResponseHeader>;

/// Whose lane a request waits in: a client port's, or a configured
/// stream's (its index in the configuration).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub(crate) enum LaneId {
    Client(UniqueClientId),
    Stream(usize),
}

/// A request, or a frame of a stream.
#[derive(Debug)]
pub(crate) enum Source {
    Request(Active),
    /// The frame stays borrowed from the camera's segment until its job ends.
    Stream(FrameSample),
}

impl Source {
    pub fn header(&self) -> &RequestHeader {
        match self {
            Source::Request(a) => a.user_header(),
            Source::Stream(s) => s.user_header(),
        }
    }

    pub fn payload(&self) -> &[u8] {
        match self {
            Source::Request(a) => a.payload(),
            Source::Stream(s) => s.payload(),
        }
    }

    /// Whether anyone still waits for the answer. A stream's results go to
    /// whoever subscribes, so a stream frame always counts as wanted.
    pub fn is_connected(&self) -> bool {
        match self {
            Source::Request(a) => a.is_connected(),
            Source::Stream(_) => true,
        }
    }
}

/// An answer being written in place: a response to a request, or a sample
/// of a stream's depth service.
pub(crate) enum Loan {
    Response(ResponseLoan),
    Depth(DepthLoan),
}

impl std::fmt::Debug for Loan {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Loan::Response(_) => "Loan::Response",
            Loan::Depth(_) => "Loan::Depth",
        })
    }
}

impl Loan {
    pub fn payload_mut(&mut self) -> &mut [MaybeUninit<u8>] {
        match self {
            Loan::Response(r) => r.payload_mut(),
            Loan::Depth(s) => s.payload_mut(),
        }
    }

    pub fn user_header_mut(&mut self) -> &mut ResponseHeader {
        match self {
            Loan::Response(r) => r.user_header_mut(),
            Loan::Depth(s) => s.user_header_mut(),
        }
    }

    /// Writes a stream's stamp before the planes (a payload shorter than
    /// the stamp, an answer without planes, gets none).
    pub fn write_stamp(&mut self, stamp: &StreamStamp) {
        let bytes = bytemuck::bytes_of(stamp);
        if let Some(head) = self.payload_mut().get_mut(..bytes.len()) {
            for (d, &b) in head.iter_mut().zip(bytes) {
                d.write(b);
            }
        }
    }

    /// Sends (publishes) it.
    ///
    /// # Safety
    /// Every byte of the payload must be initialised.
    pub unsafe fn send(self) -> Result<(), String> {
        match self {
            // SAFETY: the caller initialised the payload.
            Loan::Response(r) => unsafe { r.assume_init() }
                .send()
                .map_err(|e| format!("{e:?}")),
            // SAFETY: as above.
            Loan::Depth(s) => unsafe { s.assume_init() }
                .send()
                .map(|_| ())
                .map_err(|e| format!("{e:?}")),
        }
    }
}

/// A configured stream's ports and counters.
pub(crate) struct StreamPorts {
    pub name: String,
    /// Kept so the services live as long as their ports.
    _frames: FramesService,
    _depth: DepthService,
    _preview: DepthService,
    _event: DepthEventService,
    subscriber: Subscriber<Svc, [u8], RequestHeader>,
    publisher: Publisher<Svc, [u8], ResponseHeader>,
    preview_publisher: Publisher<Svc, [u8], ResponseHeader>,
    notifier: Notifier<Svc>,
    pub counters: Counters,
    /// The last frame's sequence number, to count the ones never seen.
    last_sequence: Option<u64>,
}

impl std::fmt::Debug for StreamPorts {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamPorts")
            .field("name", &self.name)
            .finish_non_exhaustive()
    }
}

/// Frames taken from a stream per wake-up at most.
const FRAMES_PER_WAKE: usize = 64;

/// Starting size of a depth loan: the segment grows to the first frame's
/// planes (and again for a larger frame), so an idle stream holds little.
const DEPTH_INITIAL_BYTES: usize = 4096;

impl StreamPorts {
    /// Opens stream `name`'s services under `base` and the daemon's ports.
    pub fn open(
        node: &Node<Svc>,
        base: &str,
        name: &str,
        max_subscribers: usize,
    ) -> Result<StreamPorts, StreamServiceError> {
        let ipc = |what| {
            move |detail: String| StreamServiceError::Ipc {
                what,
                stream: name.to_owned(),
                detail,
            }
        };
        let frames = s2m2_schemas::open_frames_service(node, base, name)?;
        let (depth, preview, event) =
            s2m2_schemas::create_depth_services(node, base, name, max_subscribers)?;
        let subscriber = frames
            .subscriber_builder()
            .buffer_size(1)
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc("creating the frames subscriber"))?;
        let results = |service: &DepthService, what| {
            service
                .publisher_builder()
                .initial_max_slice_len(DEPTH_INITIAL_BYTES)
                .allocation_strategy(AllocationStrategy::PowerOfTwo)
                // A result being written, and an answer without planes meanwhile.
                .max_loaned_samples(2)
                .create()
                .map_err(|e| format!("{e:?}"))
                .map_err(ipc(what))
        };
        let publisher = results(&depth, "creating the depth publisher")?;
        let preview_publisher = results(&preview, "creating the preview publisher")?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc("creating the depth notifier"))?;
        Ok(StreamPorts {
            name: name.to_owned(),
            _frames: frames,
            _depth: depth,
            _preview: preview,
            _event: event,
            subscriber,
            publisher,
            preview_publisher,
            notifier,
            counters: Counters::default(),
            last_sequence: None,
        })
    }

    /// Takes every frame waiting and returns the newest. The others, and
    /// the sequence numbers the subscriber's one-frame buffer never held
    /// (overwritten by a newer frame before the daemon looked), count as
    /// received and dropped.
    pub fn newest(&mut self) -> Option<FrameSample> {
        let mut newest: Option<FrameSample> = None;
        // Bounded, so a camera publishing faster than this drains cannot keep
        // the IPC thread here; the rest waits for the next wake-up.
        for _ in 0..FRAMES_PER_WAKE {
            match self.subscriber.receive() {
                Ok(Some(sample)) => {
                    let seq = sample.user_header().request_id;
                    let unseen = self
                        .last_sequence
                        .map_or(0, |last| seq.saturating_sub(last).saturating_sub(1));
                    self.last_sequence = Some(seq);
                    self.counters.dropped += unseen;
                    self.counters.received += unseen;
                    if newest.replace(sample).is_some() {
                        self.counters.received += 1;
                        self.counters.dropped += 1;
                    }
                }
                Ok(None) => return newest,
                Err(e) => {
                    tracing::warn!(stream = %self.name, "receiving a frame failed: {e:?}");
                    return newest;
                }
            }
        }
        newest
    }

    /// A sample of `len` payload bytes on the final or preview results.
    pub fn loan(&self, len: usize, which: StreamResults) -> Result<Loan, String> {
        let publisher = match which {
            StreamResults::Final => &self.publisher,
            StreamResults::Preview => &self.preview_publisher,
        };
        publisher
            .loan_slice_uninit(len)
            .map(Loan::Depth)
            .map_err(|e| format!("{e:?}"))
    }

    /// Wakes the depth subscribers.
    pub fn notify(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::warn!(stream = %self.name, "notifying the depth subscribers failed: {e:?}");
        }
    }
}

/// A loan of `len` bytes for `source`'s answer (final or preview): from
/// the request, or from the stream's publisher of that kind.
pub(crate) fn loan_for(
    source: &Source,
    streams: &[StreamPorts],
    lane: LaneId,
    len: usize,
    which: StreamResults,
) -> Result<Loan, String> {
    match (source, lane) {
        (Source::Request(a), _) => a
            .loan_slice_uninit(len)
            .map(Loan::Response)
            .map_err(|e| format!("{e:?}")),
        (Source::Stream(_), LaneId::Stream(i)) => match streams.get(i) {
            Some(s) => s.loan(len, which),
            None => Err(format!("no stream {i}")),
        },
        (Source::Stream(_), LaneId::Client(_)) => Err("a stream frame in a client's lane".into()),
    }
}
