//! The bridge across hosts (`s2m2-bridge`, feature `zenoh`): a local client
//! of the daemon on one side, a Zenoh peer on the other.
//!
//! * Depth queries on `{base}/remote/infer` are copied into loaned requests
//!   and sent to the daemon like any local client's; its answers (a preview,
//!   then the final one) go back as replies. The daemon validates the
//!   request as it validates a local one, so a remote peer gets the same
//!   refusals. The bridge itself checks only what it must before touching
//!   memory: the envelope, the header's length and the payload size.
//! * Each configured stream's results (and previews) are republished on
//!   `{base}/remote/stream/{name}/depth` (`…/preview`).
//!
//! It is its own process rather than part of the daemon: the network stack
//! stays out of the daemon's address space and build, a bridge that fails
//! cannot take the engine down with it, and its remote traffic is one lane
//! of the daemon's scheduler, so remote peers together cannot starve local
//! clients. Payloads are copied onto the network here (no zero copy across
//! hosts).

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use iceoryx2::prelude::{NodeBuilder, ipc};
use s2m2_client::{
    Client, ClientOptions, ConnectError, DepthSubscriber, Pending, Relayed, SubmitError, WaitError,
};
use s2m2_schemas::{
    PlaneEncoding, Reason, RequestHeader, ResponseHeader, decode_request, encode_reply,
    monotonic_now_ns, remote_bridge_key, remote_depth_key, remote_infer_key, remote_preview_key,
    valid_stream_name,
};
use zenoh::Wait;
use zenoh::query::Query;

/// How long the bridge sleeps on the daemon's wake-ups while requests are
/// in flight before it looks for new queries again: answers wake it at
/// once, a new query waits at most this long for admission.
const BUSY_POLL: Duration = Duration::from_millis(5);
/// How long it waits for a query while idle (and how often it checks for
/// a signal then).
const IDLE_WAIT: Duration = Duration::from_millis(200);

/// What the bridge serves and where it listens.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BridgeOptions {
    /// Zenoh endpoints to listen on, e.g. `tcp/0.0.0.0:7447`.
    pub listen: Vec<String>,
    /// Zenoh endpoints (routers or peers) to connect to.
    pub connect: Vec<String>,
    /// Multicast scouting (off: only the endpoints given are reached).
    pub scouting: bool,
    /// The daemon's service base and ipc prefix.
    pub daemon: ClientOptions,
    /// Streams whose results are republished; `None` = every stream the
    /// daemon serves when the bridge connects (from its status).
    pub streams: Option<Vec<String>>,
    /// How the streams' planes travel.
    pub stream_encoding: PlaneEncoding,
    /// Remote requests the bridge keeps in flight at the daemon at once
    /// (at most the daemon's `in_flight_per_client`).
    pub max_in_flight: usize,
    /// Largest remote request accepted, bytes (envelope, header and pair).
    pub max_request_bytes: usize,
}

/// Why the bridge cannot start.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// Nothing to listen on or connect to.
    #[error("nothing to bridge: give at least one --listen or --connect endpoint")]
    NoEndpoints,
    /// A stream name the daemon would refuse.
    #[error("invalid stream name {0:?}")]
    BadStreamName(String),
    /// A limit out of range.
    #[error("invalid option: {0}")]
    BadOption(String),
    /// Zenoh refused the configuration or the session.
    #[error("zenoh: {0}")]
    Zenoh(String),
    /// The bridge's own iceoryx2 node could not be created.
    #[error("iceoryx2: {0}")]
    Ipc(String),
    /// The daemon's client side could not be opened.
    #[error(transparent)]
    Connect(#[from] s2m2_client::ConnectError),
}

fn zenoh_err(what: &str) -> impl FnOnce(zenoh::Error) -> BridgeError + '_ {
    move |e| BridgeError::Zenoh(format!("{what}: {e}"))
}

fn session(options: &BridgeOptions) -> Result<zenoh::Session, BridgeError> {
    let json =
        |v: &[String]| serde_json::to_string(v).map_err(|e| BridgeError::Zenoh(e.to_string()));
    let mut config = zenoh::Config::default();
    let max_message = options.max_request_bytes.saturating_add(1 << 16);
    for (key, value) in [
        ("mode", "\"peer\"".to_owned()),
        ("listen/endpoints", json(&options.listen)?),
        ("connect/endpoints", json(&options.connect)?),
        ("scouting/multicast/enabled", options.scouting.to_string()),
        // A bigger message is dropped by the transport before it is buffered.
        (
            "transport/link/rx/max_message_size",
            max_message.to_string(),
        ),
    ] {
        config
            .insert_json5(key, &value)
            .map_err(|e| BridgeError::Zenoh(format!("config {key}: {e}")))?;
    }
    zenoh::open(config)
        .wait()
        .map_err(zenoh_err("opening the session"))
}

/// Runs the bridge until SIGINT or SIGTERM. `ready` is called once the
/// queryable and the liveliness token are declared.
pub fn run(options: &BridgeOptions, ready: impl FnOnce()) -> Result<(), BridgeError> {
    if options.listen.is_empty() && options.connect.is_empty() {
        return Err(BridgeError::NoEndpoints);
    }
    if let Some(bad) = options
        .streams
        .iter()
        .flatten()
        .find(|n| !valid_stream_name(n))
    {
        return Err(BridgeError::BadStreamName(bad.clone()));
    }
    if options.max_in_flight == 0 || options.max_in_flight > 64 {
        return Err(BridgeError::BadOption(format!(
            "max-in-flight {} (1..=64)",
            options.max_in_flight
        )));
    }
    let header_bytes = s2m2_schemas::REMOTE_ENVELOPE_SIZE + size_of::<RequestHeader>();
    if options.max_request_bytes <= header_bytes {
        return Err(BridgeError::BadOption(format!(
            "max-request-bytes {} leaves no room for a pair",
            options.max_request_bytes
        )));
    }
    let session = session(options)?;
    let base = &options.daemon.service;
    let queryable = session
        .declare_queryable(remote_infer_key(base))
        .wait()
        .map_err(zenoh_err("declaring the depth queryable"))?;
    // A node of its own that handles SIGINT and SIGTERM (the client's
    // nodes leave signals alone).
    let signals = s2m2_schemas::iceoryx2_config(&options.daemon.ipc_prefix)
        .map_err(|e| BridgeError::BadOption(e.to_string()))
        .and_then(|config| {
            NodeBuilder::new()
                .config(&config)
                .create::<ipc::Service>()
                .map_err(|e| BridgeError::Ipc(format!("creating the signal node: {e:?}")))
        })?;
    // The bridge may start before the daemon: wait for it. Once connected,
    // the client outlives daemon restarts.
    let mut told = false;
    let client = loop {
        match Client::connect(&options.daemon) {
            Ok(c) => break c,
            Err(e @ ConnectError::NoDaemon { .. }) => {
                if !told {
                    tracing::warn!("waiting for the daemon: {e}");
                    told = true;
                }
                if signals.wait(IDLE_WAIT).is_err() {
                    return Ok(());
                }
            }
            Err(e) => return Err(e.into()),
        }
    };
    let streams = match &options.streams {
        Some(names) => names.clone(),
        None => served_streams(&options.daemon),
    };
    let stop = Arc::new(AtomicBool::new(false));
    let mut forwarders = Vec::new();
    for name in &streams {
        for preview in [false, true] {
            let fw = Forwarder {
                session: session.clone(),
                daemon: options.daemon.clone(),
                name: name.clone(),
                preview,
                encoding: options.stream_encoding,
                stop: stop.clone(),
            };
            forwarders.push(std::thread::spawn(move || fw.run()));
        }
    }
    let _token = session
        .liveliness()
        .declare_token(remote_bridge_key(base))
        .wait()
        .map_err(zenoh_err("declaring the liveliness token"))?;
    tracing::info!(key = %remote_infer_key(base), listen = ?options.listen, connect = ?options.connect, streams = ?streams, "bridging");
    ready();

    let mut queries = Queries {
        client: &client,
        max_in_flight: options.max_in_flight,
        max_request_bytes: options.max_request_bytes,
        waiting: VecDeque::new(),
        in_flight: Vec::new(),
    };
    while signals.wait(Duration::ZERO).is_ok() {
        // Take what has arrived, up to what may wait here.
        let idle = queries.in_flight.is_empty() && queries.waiting.is_empty();
        let first = if idle {
            match queryable.recv_timeout(IDLE_WAIT) {
                Ok(q) => q,
                Err(_) => break,
            }
        } else {
            None
        };
        queries.waiting.extend(first);
        while queries.waiting.len() < options.max_in_flight {
            match queryable.try_recv() {
                Ok(Some(q)) => queries.waiting.push_back(q),
                Ok(None) => break,
                Err(_) => break,
            }
        }
        queries.admit();
        queries.progress();
        if !queries.in_flight.is_empty() {
            let _ = client.wait_for_event(BUSY_POLL);
        } else if !queries.waiting.is_empty() {
            // The daemon refused room with nothing of ours in flight (its
            // in-flight limit is lower than ours): retry, without spinning.
            std::thread::sleep(BUSY_POLL);
        }
    }
    tracing::info!("signal received: stopping");
    stop.store(true, Ordering::Relaxed);
    for f in forwarders {
        let _ = f.join();
    }
    Ok(())
}

/// The streams the daemon serves: its status lists each as a client
/// `stream/{name}`. None when the status cannot be read.
fn served_streams(daemon: &ClientOptions) -> Vec<String> {
    match s2m2_client::read_status(daemon, Duration::from_secs(5)) {
        Ok(report) => report
            .clients
            .iter()
            .filter_map(|c| c.name.strip_prefix("stream/"))
            .filter(|n| valid_stream_name(n))
            .map(str::to_owned)
            .collect(),
        Err(e) => {
            tracing::warn!("cannot read the daemon's status, no stream bridged: {e}");
            Vec::new()
        }
    }
}

/// A remote request at the daemon.
struct InFlight<'c> {
    query: Query,
    pending: Pending<'c>,
    remote_id: u64,
    encoding: PlaneEncoding,
}

/// What became of a query offered to the daemon.
enum Admission<'c> {
    /// At the daemon.
    Sent(InFlight<'c>),
    /// Answered by the bridge itself (refused).
    Answered,
    /// The daemon has no room: offer it again later.
    Full(Query),
}

struct Queries<'c> {
    client: &'c Client,
    max_in_flight: usize,
    max_request_bytes: usize,
    waiting: VecDeque<Query>,
    in_flight: Vec<InFlight<'c>>,
}

/// Replies with `header` (planes in `payload`) to `query`, `request_id`
/// set to the remote one.
fn reply(
    query: &Query,
    encoding: PlaneEncoding,
    mut header: ResponseHeader,
    payload: &[u8],
    remote_id: u64,
) {
    header.request_id = remote_id;
    let bytes = encode_reply(encoding, &header, payload);
    if let Err(e) = query.reply(query.key_expr().clone(), bytes).wait() {
        // The peer may be gone; the daemon has answered, nothing is lost here.
        tracing::debug!("replying to a remote query failed: {e}");
    }
}

fn reply_err(query: &Query, text: &str) {
    if let Err(e) = query.reply_err(text.to_owned()).wait() {
        tracing::debug!("replying to a remote query failed: {e}");
    }
}

impl<'c> Queries<'c> {
    /// Sends waiting queries to the daemon while there is room.
    fn admit(&mut self) {
        while self.in_flight.len() < self.max_in_flight {
            let Some(query) = self.waiting.pop_front() else {
                return;
            };
            match self.submit(query) {
                Admission::Sent(f) => self.in_flight.push(f),
                Admission::Answered => {}
                Admission::Full(query) => {
                    // The daemon has no room for another: try again later.
                    self.waiting.push_front(query);
                    return;
                }
            }
        }
    }

    /// Sends one query to the daemon, or answers it at once.
    fn submit(&self, query: Query) -> Admission<'c> {
        let bytes = query.payload().map(|p| p.to_bytes()).unwrap_or_default();
        let (encoding, header, payload) = match decode_request(&bytes) {
            Ok(parts) => parts,
            Err(e) => {
                reply_err(&query, &e.to_string());
                return Admission::Answered;
            }
        };
        if bytes.len() > self.max_request_bytes {
            let refusal = ResponseHeader::rejected(header.request_id, Reason::FrameTooLarge);
            reply(&query, encoding, refusal, &[], header.request_id);
            return Admission::Answered;
        }
        let mut frame = match self.client.loan_custom(payload.len()) {
            Ok(f) => f,
            Err(SubmitError::TooManyInFlight) => return Admission::Full(query),
            Err(e) => {
                reply_err(&query, &e.to_string());
                return Admission::Answered;
            }
        };
        frame.payload_mut().copy_from_slice(payload);
        let local_id = frame.request_id();
        let h = frame.header_mut();
        *h = header;
        h.request_id = local_id;
        // Relative over the network (the hosts' clocks differ), absolute here.
        if header.deadline_ns != 0 {
            h.deadline_ns = monotonic_now_ns().saturating_add(header.deadline_ns);
        }
        match frame.send() {
            Ok(pending) => Admission::Sent(InFlight {
                query,
                pending,
                remote_id: header.request_id,
                encoding,
            }),
            Err(SubmitError::TooManyInFlight) => Admission::Full(query),
            Err(e) => {
                reply_err(&query, &e.to_string());
                Admission::Answered
            }
        }
    }

    /// Passes on every answer that has arrived; drops finished requests
    /// (dropping a query closes it at the remote side).
    fn progress(&mut self) {
        self.in_flight.retain(|f| {
            loop {
                match f.pending.try_next_relayed() {
                    Ok(Some(answer)) => {
                        let done = answer.is_final();
                        forward(f, &answer);
                        if done {
                            return false;
                        }
                    }
                    Ok(None) if f.pending.is_connected() => return true,
                    Ok(None) => {
                        // Gone without an answer; one sent just before is still read.
                        if let Ok(Some(answer)) = f.pending.try_next_relayed() {
                            let done = answer.is_final();
                            forward(f, &answer);
                            if !done {
                                reply_err(&f.query, "the daemon stopped before the final answer");
                            }
                        } else {
                            reply_err(&f.query, "the daemon stopped without answering");
                        }
                        return false;
                    }
                    Err(e) => {
                        reply_err(&f.query, &format!("the daemon did not answer: {e}"));
                        return false;
                    }
                }
            }
        });
    }
}

fn forward(f: &InFlight<'_>, answer: &Relayed) {
    reply(
        &f.query,
        f.encoding,
        *answer.header(),
        answer.payload(),
        f.remote_id,
    );
}

/// Republishes one stream's results (or previews) on Zenoh.
struct Forwarder {
    session: zenoh::Session,
    daemon: ClientOptions,
    name: String,
    preview: bool,
    encoding: PlaneEncoding,
    stop: Arc<AtomicBool>,
}

impl Forwarder {
    fn run(self) {
        let base = &self.daemon.service;
        let key = if self.preview {
            remote_preview_key(base, &self.name)
        } else {
            remote_depth_key(base, &self.name)
        };
        let publisher = match self.session.declare_publisher(key.clone()).wait() {
            Ok(p) => p,
            Err(e) => {
                tracing::error!(stream = %self.name, "cannot publish {key}: {e}");
                return;
            }
        };
        let mut warned = false;
        while !self.stop.load(Ordering::Relaxed) {
            // The daemon may start after the bridge, or restart.
            let open = if self.preview {
                DepthSubscriber::open_previews(&self.daemon, &self.name)
            } else {
                DepthSubscriber::open(&self.daemon, &self.name)
            };
            let subscriber = match open {
                Ok(s) => s,
                Err(e) => {
                    if !warned {
                        tracing::warn!(stream = %self.name, "waiting for the daemon's stream: {e}");
                        warned = true;
                    }
                    std::thread::sleep(IDLE_WAIT);
                    continue;
                }
            };
            tracing::info!(stream = %self.name, key = %key, "forwarding");
            while !self.stop.load(Ordering::Relaxed) {
                match subscriber.next_relayed(IDLE_WAIT) {
                    Ok(sample) => {
                        let bytes = encode_reply(self.encoding, sample.header(), sample.payload());
                        drop(sample);
                        if let Err(e) = publisher.put(bytes).wait() {
                            tracing::debug!(stream = %self.name, "publishing failed: {e}");
                        }
                    }
                    Err(WaitError::Timeout(_)) => {}
                    Err(e) => {
                        tracing::warn!(stream = %self.name, "stream subscriber failed: {e}");
                        break;
                    }
                }
            }
        }
    }
}

/// Default [`BridgeOptions::max_request_bytes`]: a 2448×2048 RGBA pair
/// with room to spare.
pub const DEFAULT_MAX_REQUEST_BYTES: usize = 64 << 20;
