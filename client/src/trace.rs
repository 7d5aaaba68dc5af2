//! A traced client's side of a request (`S2M2_TRACE=1`, or
//! [`ClientOptions::trace`](crate::ClientOptions::trace)): its slices go to
//! the daemon's trace service while `s2m2 trace` records, on the client's
//! own track and linked to the daemon's by the request's flow.
//!
//! Slices: `fill` (loan to send: writing the pixels), `submit` (the send
//! and the daemon's wake-up), `in flight` (async, send to answer received),
//! `read` / `preview read` (answer received to the result dropped). A
//! camera's stream publisher records `fill` and `submit` on its `camera`
//! track, a depth subscriber its `read`s on its own (no `in flight`: the
//! frame was sent by another process).

use std::rc::Rc;
use std::time::Instant;

use iceoryx2::prelude::*;
use s2m2_schemas::recorder::{self as trace, FlowPoint, Track};
use s2m2_schemas::{TraceKey, TracePublisher, TraceService};

/// A client's trace ports and track.
pub(crate) struct ClientTrace {
    service: TraceService,
    key: TraceKey,
    publisher: TracePublisher,
    track: Track,
}

impl std::fmt::Debug for ClientTrace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ClientTrace").finish_non_exhaustive()
    }
}

impl ClientTrace {
    /// Opens the trace service, recording on the track `track` (`client
    /// {port}`, `camera {stream}`, …); `None` (with a debug log) when it
    /// cannot be: tracing is never worth failing for.
    pub(crate) fn open(
        node: &Node<ipc::Service>,
        base: &str,
        track: &str,
    ) -> Option<Rc<ClientTrace>> {
        let opened = s2m2_schemas::open_trace_service(node, base, true)
            .and_then(|service| Ok((s2m2_schemas::trace_publisher(&service)?, service)));
        match opened {
            Ok((publisher, service)) => {
                trace::set_process_name(&process_name());
                Some(Rc::new(ClientTrace {
                    service,
                    key: TraceKey::new(node, base),
                    publisher,
                    track: trace::track(track),
                }))
            }
            Err(e) => {
                tracing::debug!("tracing this client is off: {e}");
                None
            }
        }
    }

    /// Records while someone does; true then.
    pub(crate) fn active(&self) -> bool {
        let on = s2m2_schemas::trace_recorders(&self.service) > 0;
        trace::set_on(on);
        on
    }

    /// A frame sent: `fill` from its loan to the send, `submit` for the
    /// send itself, and the request's flow starting there.
    pub(crate) fn sent(
        &self,
        flow: u64,
        request_id: u64,
        loaned: Instant,
        sending: Instant,
        sent: Instant,
    ) {
        let id = |a: &mut trace::Args| {
            a.insert("request_id".into(), request_id.into());
        };
        trace::slice(self.track, "fill", loaned, sending, id);
        trace::slice(self.track, "submit", sending, sent, id);
        trace::flow(self.track, flow, FlowPoint::Start, sending);
    }

    /// An answer read and dropped: its `read` slice, the flow ending there
    /// (or passing, for a preview), then everything recorded goes out.
    pub(crate) fn read(&self, t: &ResultTrace, dropped: Instant) {
        let name = if t.preview { "preview read" } else { "read" };
        trace::slice(self.track, name, t.received, dropped, |a| {
            a.insert("request_id".into(), t.request_id.into());
        });
        let point = if t.preview {
            FlowPoint::Step
        } else {
            if let Some(sent) = t.sent {
                trace::request_slice(t.flow, "in flight", sent, t.received, |_| {});
            }
            FlowPoint::End
        };
        trace::flow(self.track, t.flow, point, t.received);
        self.flush();
    }

    /// Publishes what this process recorded.
    pub(crate) fn flush(&self) {
        if !trace::is_on() {
            return;
        }
        let (events, dropped) = trace::drain();
        if let Err(e) = s2m2_schemas::publish_trace(&self.key, &self.publisher, events, dropped) {
            tracing::debug!("{e}");
        }
    }
}

/// The process's name in traces: its executable and arguments' first word.
fn process_name() -> String {
    let mut args = std::env::args();
    let exe = args
        .next()
        .and_then(|a| {
            std::path::Path::new(&a)
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
        })
        .unwrap_or_else(|| "client".into());
    match args.next() {
        Some(sub) if !sub.starts_with('-') => format!("{exe} {sub}"),
        _ => exe,
    }
}

/// What a traced result records when it is dropped.
#[derive(Debug)]
pub(crate) struct ResultTrace {
    pub(crate) out: Rc<ClientTrace>,
    pub(crate) flow: u64,
    pub(crate) request_id: u64,
    pub(crate) preview: bool,
    /// When this process sent the request (`None`: another one did, as a
    /// camera does for a depth subscriber).
    pub(crate) sent: Option<Instant>,
    pub(crate) received: Instant,
}
