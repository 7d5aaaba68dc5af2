//! Request traces: the events the daemon and traced clients publish on
//! `"{base}/trace"` while someone records (`s2m2 trace`).
//!
//! Events are Chrome trace events (the JSON trace-event format that
//! ui.perfetto.dev and chrome://tracing open), with timestamps on
//! `CLOCK_MONOTONIC` in microseconds, so the events of every process on the
//! host fall on one timeline. The service is publish-subscribe with a `[u8]`
//! payload holding one [`TraceBatch`] as UTF-8 JSON.
//!
//! A request's events in every process carry the same flow id,
//! [`flow_id`]`(client, request_id)`, which links them across processes.

use std::collections::BTreeMap;

use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use serde::{Deserialize, Serialize};

type Svc = ipc::Service;

/// The trace service.
pub type TraceService = PubSubFactory<Svc, [u8], ()>;
/// A process's publisher on it.
pub type TracePublisher = Publisher<Svc, [u8], ()>;

/// Processes that may publish traces at once: the daemon (and a
/// restarting one) and traced clients.
pub const MAX_TRACE_PUBLISHERS: usize = 64;
/// Recorders (`s2m2 trace`) at once.
pub const MAX_TRACE_RECORDERS: usize = 2;
/// Batches a recorder's buffer holds; a recorder that falls further behind
/// loses the oldest (the publishers never block).
pub const TRACE_RECORDER_BUFFER: usize = 64;
/// Loan size a publisher starts with (it grows for larger batches).
const TRACE_INITIAL_BYTES: usize = 32 << 10;

/// Why the trace service could not be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TraceServiceError {
    /// No daemon created it.
    #[error("no daemon publishes traces on {0:?}")]
    NotServed(String),
    /// iceoryx2 refused.
    #[error("{what}: {detail}")]
    Ipc { what: &'static str, detail: String },
}

/// Opens the trace service of the daemon whose base is `base`; `create`
/// (the daemon, traced clients) makes it when it does not exist yet.
pub fn open_trace_service(
    node: &Node<Svc>,
    base: &str,
    create: bool,
) -> Result<TraceService, TraceServiceError> {
    let full = trace_service_name(base);
    let name = ServiceName::new(&full).map_err(|e| TraceServiceError::Ipc {
        what: "the trace service name",
        detail: format!("{e:?}"),
    })?;
    let builder = node
        .service_builder(&name)
        .publish_subscribe::<[u8]>()
        .max_publishers(MAX_TRACE_PUBLISHERS)
        .max_subscribers(MAX_TRACE_RECORDERS)
        .max_nodes(MAX_TRACE_PUBLISHERS + MAX_TRACE_RECORDERS + 2)
        .history_size(0)
        .subscriber_max_buffer_size(TRACE_RECORDER_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true);
    let opened = if create {
        builder.open_or_create().map_err(|e| format!("{e:?}"))
    } else {
        builder.open().map_err(|e| format!("{e:?}"))
    };
    opened.map_err(|detail| {
        if detail.contains("DoesNotExist") {
            TraceServiceError::NotServed(full)
        } else {
            TraceServiceError::Ipc {
                what: "opening the trace service",
                detail,
            }
        }
    })
}

/// A publisher on the trace service.
pub fn trace_publisher(service: &TraceService) -> Result<TracePublisher, TraceServiceError> {
    service
        .publisher_builder()
        .initial_max_slice_len(TRACE_INITIAL_BYTES)
        .allocation_strategy(AllocationStrategy::PowerOfTwo)
        .max_loaned_samples(1)
        .create()
        .map_err(|e| TraceServiceError::Ipc {
            what: "creating the trace publisher",
            detail: format!("{e:?}"),
        })
}

/// Whether anyone records: publishers record only then.
pub fn trace_recorders(service: &TraceService) -> usize {
    service.dynamic_config().number_of_subscribers()
}

/// Loans a sample of `bytes.len()`, copies `bytes` in and sends it (the
/// status report and trace batches: small JSON documents).
pub fn publish_bytes(publisher: &Publisher<Svc, [u8], ()>, bytes: &[u8]) -> Result<(), String> {
    publisher
        .loan_slice_uninit(bytes.len())
        .map_err(|e| format!("{e:?}"))
        .and_then(|s| {
            s.write_from_slice(bytes)
                .send()
                .map_err(|e| format!("{e:?}"))
        })
        .map(|_| ())
}

/// Which daemon's trace service a publisher sends to (the iceoryx2 prefix
/// and the service base): what [`publish_trace`] numbers batches by.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TraceKey(String);

impl TraceKey {
    /// The key of the trace service of `base` as `node` (its prefix) sees it.
    pub fn new(node: &Node<Svc>, base: &str) -> TraceKey {
        TraceKey(format!("{}\u{0}{base}", node.config().global.prefix))
    }
}

/// Publishes `events` on the service of `key` through `publisher` in batches of at
/// most [`MAX_BATCH_EVENTS`] (one batch, empty, when there are none: a
/// recorder that waits for this process's latest sees it).
///
/// Batches are numbered per process and service, so that a recorder sees
/// a gap only where it lost one, even in a process with clients of
/// several daemons. (The events are the process's, whichever service
/// takes them: such a process traces one daemon at a time.)
pub fn publish_trace(
    key: &TraceKey,
    publisher: &TracePublisher,
    mut events: Vec<TraceEvent>,
    dropped: u64,
) -> Result<(), TraceServiceError> {
    let send = |batch: &TraceBatch| {
        publish_bytes(publisher, &batch.to_json()).map_err(|detail| TraceServiceError::Ipc {
            what: "publishing trace events",
            detail,
        })
    };
    static SEQ: std::sync::Mutex<BTreeMap<String, u64>> = std::sync::Mutex::new(BTreeMap::new());
    let next_seq = || {
        let mut seqs = SEQ
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = seqs.entry(key.0.clone()).or_insert(0);
        *n += 1;
        *n - 1
    };
    let pid = std::process::id();
    let mut dropped = dropped;
    loop {
        let rest = events.split_off(events.len().min(MAX_BATCH_EVENTS));
        let last = rest.is_empty();
        send(&TraceBatch {
            pid,
            published_ns: crate::monotonic_now_ns(),
            dropped,
            seq: next_seq(),
            events,
        })?;
        dropped = 0;
        if last {
            return Ok(());
        }
        events = rest;
    }
}

/// The trace service of the daemon whose service base is `base`.
pub fn trace_service_name(base: &str) -> String {
    format!("{base}/trace")
}

/// Most events one published batch holds (a publisher splits what it has).
pub const MAX_BATCH_EVENTS: usize = 4096;

/// One Chrome trace event.
///
/// `ph` is the phase: `"X"` a complete slice (`ts` + `dur`), `"b"`/`"e"` an
/// async slice's begin and end (by `cat` and `id`), `"s"`/`"t"`/`"f"` a
/// flow's start, step and end (by `id`, bound to the enclosing slice), `"M"`
/// metadata (`process_name`, `thread_name` with `args.name`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceEvent {
    pub name: String,
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub cat: String,
    pub ph: String,
    /// Microseconds on `CLOCK_MONOTONIC`.
    #[serde(default)]
    pub ts: f64,
    /// Duration of an `"X"` slice, microseconds.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dur: Option<f64>,
    pub pid: u32,
    /// The track (a thread, or a named track such as the engine's).
    #[serde(default)]
    pub tid: u64,
    /// Async-slice and flow id.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<u64>,
    /// Flow binding point: `"e"` = the enclosing slice.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bp: Option<String>,
    #[serde(default, skip_serializing_if = "serde_json::Map::is_empty")]
    pub args: serde_json::Map<String, serde_json::Value>,
}

/// What one process publishes at a time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct TraceBatch {
    /// The publishing process.
    pub pid: u32,
    /// When it published, ns on `CLOCK_MONOTONIC`: a recorder that asked to
    /// stop keeps reading until every publisher sent a batch newer than that.
    pub published_ns: u64,
    /// Events the process dropped because its buffer was full since its
    /// last batch.
    #[serde(default)]
    pub dropped: u64,
    /// The process's batch number (0, 1, 2, … over all its publishers): a
    /// recorder that fell behind and lost batches sees the gap.
    #[serde(default)]
    pub seq: u64,
    pub events: Vec<TraceEvent>,
}

impl TraceBatch {
    /// The JSON bytes published on the service.
    pub fn to_json(&self) -> Vec<u8> {
        // Plain structs of numbers and strings (and finite floats) serialise.
        serde_json::to_vec(self).unwrap_or_default()
    }

    /// Parses a published payload.
    pub fn from_json(bytes: &[u8]) -> Result<TraceBatch, serde_json::Error> {
        serde_json::from_slice(bytes)
    }
}

/// The flow id that links a request's events across processes: FNV-1a of
/// the client port's name and the request id. Never 0.
pub fn flow_id(client: &str, request_id: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in client.bytes().chain(request_id.to_le_bytes()) {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    // Chrome's JSON importer reads ids as doubles: keep them exact.
    (h & ((1 << 53) - 1)).max(1)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn batches_round_trip_and_skip_empty_fields() {
        let e = TraceEvent {
            name: "unit".into(),
            cat: String::new(),
            ph: "X".into(),
            ts: 12.5,
            dur: Some(3.0),
            pid: 7,
            tid: 2,
            id: None,
            bp: None,
            args: serde_json::Map::new(),
        };
        let b = TraceBatch {
            pid: 7,
            published_ns: 99,
            dropped: 0,
            seq: 3,
            events: vec![e],
        };
        let text = String::from_utf8(b.to_json()).unwrap();
        assert!(
            !text.contains("\"cat\"") && !text.contains("\"id\""),
            "{text}"
        );
        assert_eq!(TraceBatch::from_json(text.as_bytes()).unwrap(), b);
    }

    #[test]
    fn flow_ids_tell_requests_and_clients_apart() {
        let a = flow_id("c1-0", 1);
        assert_eq!(a, flow_id("c1-0", 1));
        assert_ne!(a, flow_id("c1-0", 2));
        assert_ne!(a, flow_id("c1-1", 1));
        assert!(a < (1 << 53) && a > 0);
    }
}
