//! The IPC thread: the iceoryx2 services, the WaitSet loop, validation,
//! scheduling and answering.
//!
//! Everything iceoryx2 lives on this one thread (its ports are `!Send`); the
//! engine worker gets raw views of the shared-memory payloads (see
//! [`crate::engine`]) and reports back over a channel plus a wake-up event.

use std::collections::{HashMap, VecDeque};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use crossbeam::channel::Receiver;
use iceoryx2::identifiers::{UniqueClientId, UniqueNodeId};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::server::Server;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::request_response::PortFactory as RequestResponseFactory;
use iceoryx2::waitset::WaitSetRunResult;
use s2m2_core::InferOptions;
use s2m2_core::NetworkConfig;
use s2m2_core::backend::gpu::GpuContext;
use s2m2_core::plan::{self, PassPlan, Plan, PlanBackend, PlanError, PlanRequest};
use s2m2_core::sgm::{self, SgmError, SgmParams, SgmPaths, SgmPlan};
use s2m2_schemas::{
    AdapterStatus, BackendKind, ClientStatus, Counters, DisparityRange, Engine, EnginesStatus,
    FrameLayout, InProgressStatus, LimitsStatus, ModelStatus, Outputs, PAYLOAD_ALIGNMENT,
    PROTOCOL_VERSION, Reason, RecentStatus, RequestHeader, ResponseHeader, ResponseLayout,
    STREAM_STAMP_MAGIC, SchedulingStatus, Stage, Status, StatusReport, StreamResults, StreamStamp,
    Timings, monotonic_now_ns, response_layout,
};

use crate::config::DaemonConfig;
use crate::config::QueuePolicy;
use crate::engine::{
    Done, EngineEvent, EngineFailure, EngineTimes, EngineWorker, Job, JobTrace, PassEngine,
    PassJob, SharedInput, SharedOutput,
};
use crate::recent::{RECENT_WINDOW, RecentAnswers};
use crate::rigs::{Rig, Rigs};
use crate::scheduler::{Admission, Scheduler};
use crate::shm::{ServiceNames, ShmBudget};
use crate::source::{Active, LaneId, Loan, Source, StreamPorts, loan_for};
use crate::units::Cut;
use s2m2_schemas::recorder::{self as trace, FlowPoint};
use s2m2_schemas::{TracePublisher, TraceService};

type Svc = ipc::Service;

/// Event id of the lifecycle event "a notifier died", on both event services.
pub const NOTIFIER_DEAD_EVENT_ID: usize = 1003;
/// Largest event id in use.
const EVENT_ID_MAX: usize = 1023;
/// Subscribers the status service admits.
const MAX_STATUS_SUBSCRIBERS: usize = 16;
/// Starting size of a status report loan (it grows as needed).
const STATUS_INITIAL_BYTES: usize = 16 * 1024;

/// What the model is, for headers and the status report.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// The network; all zeros and an empty checkpoint without one.
    pub status: ModelStatus,
    /// The network's backend (the CPU without a checkpoint).
    pub backend: BackendKind,
    pub device: String,
    /// The GPU context on the wgpu backend: adapter and live memory counters.
    pub gpu: Option<Arc<GpuContext>>,
    /// Whether a network is loaded (the daemon has a checkpoint); without
    /// one every request is answered by the classical engine.
    pub network: bool,
    /// The device the classical engine runs on: `cpu (N threads)`.
    pub classical_device: String,
}

impl ModelInfo {
    /// No checkpoint: the classical engine only, on `classical_device`.
    pub fn classical_only(classical_device: String) -> ModelInfo {
        ModelInfo {
            status: ModelStatus {
                channels: 0,
                blocks: 0,
                parameters: 0,
                size_name: None,
                checkpoint: String::new(),
            },
            backend: BackendKind::Cpu,
            device: classical_device.clone(),
            gpu: None,
            network: false,
            classical_device,
        }
    }

    /// The engine of requests that ask for the daemon's default.
    pub fn default_engine(&self) -> Engine {
        if self.network {
            Engine::S2m2
        } else {
            Engine::Classical
        }
    }

    /// The engines requests may ask for.
    pub fn served(&self) -> Vec<Engine> {
        if self.network {
            vec![Engine::S2m2, Engine::Classical]
        } else {
            vec![Engine::Classical]
        }
    }
}

/// Errors that stop the daemon.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("iceoryx2: {what}: {detail}")]
    Ipc { what: &'static str, detail: String },
    #[error(
        "the service {service:?} exists with settings this daemon cannot open ({detail}); \
         another s2m2d may be running with a different configuration, or clients of an older \
         one are still connected"
    )]
    Incompatible { service: String, detail: String },
    #[error("another s2m2d already serves {service:?}")]
    AlreadyRunning { service: String },
    #[error(transparent)]
    Rig(#[from] crate::rigs::RigError),
}

fn ipc_err(what: &'static str) -> impl FnOnce(String) -> ServeError {
    move |detail| ServeError::Ipc { what, detail }
}

/// A request waiting in its client's lane.
#[derive(Debug)]
struct Queued {
    source: Source,
    header: RequestHeader,
    frame: FrameLayout,
    received: Instant,
    /// When it passed validation and went into its lane.
    validated: Instant,
    /// The network was cut in progress because it could not meet the
    /// deadline, and the request allows a fallback: it goes to the
    /// classical engine (without a preview), whatever its deadline.
    cut_for_fallback: bool,
    /// The rig the request names, checked against its frame at admission.
    rig: Option<Arc<Rig>>,
}

/// How a request will run: the network's plan, or the classical engine's.
#[derive(Debug)]
enum JobPlan {
    Network(Plan),
    Classical(ClassicalPlan),
}

/// The classical engine's plan of a request.
#[derive(Debug)]
struct ClassicalPlan {
    params: SgmParams,
    plan: SgmPlan,
    /// The preview pass: its scale, parameters (the range scaled) and plan.
    preview: Option<(u32, SgmParams, SgmPlan)>,
    /// It answers in place of the network, which cannot meet the deadline.
    fallback: bool,
}

/// Working memory a request's rig adds to its engine's plan: the rectified
/// pair (on the host, or on the device in the network's input step), and
/// the disparity and confidence an answer with depth but without those
/// planes has computed aside.
fn rig_working_bytes(frame: &FrameLayout, rig: Option<&Rig>) -> u64 {
    let Some(rig) = rig else {
        return 0;
    };
    let pixels = u64::from(frame.width) * u64::from(frame.height);
    let mut bytes = 0;
    if rig.rectifies() {
        bytes += 2 * pixels * u64::from(frame.format.bytes_per_pixel());
    }
    let outputs = frame.options.outputs;
    if outputs.contains(Outputs::DEPTH) {
        if !outputs.contains(Outputs::DISPARITY) {
            bytes += 4 * pixels;
        }
        if rig.min_confidence > 0.0 && !outputs.contains(Outputs::CONFIDENCE) {
            bytes += 4 * pixels;
        }
    }
    bytes
}

impl JobPlan {
    /// The predicted peak working memory (the passes run one after the other).
    fn peak_bytes(&self) -> u64 {
        match self {
            JobPlan::Network(p) => p.peak_bytes(),
            JobPlan::Classical(c) => {
                let preview = c.preview.as_ref().map_or(0, |(_, _, p)| p.peak_bytes);
                c.plan.peak_bytes.max(preview)
            }
        }
    }

    /// Work units of both passes.
    fn unit_count(&self) -> usize {
        match self {
            JobPlan::Network(p) => p.unit_count(),
            JobPlan::Classical(c) => {
                c.plan.units() + c.preview.as_ref().map_or(0, |(_, _, p)| p.units())
            }
        }
    }
}

/// The classical engine's range for the preview, in the preview's pixels
/// (`scale` times fewer): the full range divided by the scale, rounded
/// outwards, and kept inside the preview's width; `None` when nothing is
/// left of it.
fn preview_range(range: DisparityRange, scale: u32, preview_width: u32) -> Option<DisparityRange> {
    let s = i64::from(scale.max(1));
    let w = i64::from(preview_width);
    let min = i64::from(range.min).div_euclid(s).max(1 - w);
    let max = (i64::from(range.max) + s - 1).div_euclid(s).min(w);
    (max > min).then(|| DisparityRange {
        min: i32::try_from(min).unwrap_or(0),
        max: i32::try_from(max).unwrap_or(1),
    })
}

/// The classical engine's parameters for a range and path set: the
/// defaults otherwise.
fn sgm_params(range: DisparityRange, paths: SgmPaths) -> SgmParams {
    SgmParams {
        min_disparity: range.min,
        max_disparity: Some(range.max),
        paths,
        ..SgmParams::default()
    }
}

/// What [`Daemon::launch`] needs of a plan: each pass's engine, the
/// preview's scale, size and peak, and how the job is answered.
struct LaunchSpec {
    full: PassEngine,
    full_peak: u64,
    /// Scale, width, height, predicted peak and engine of the preview pass.
    preview: Option<(u32, u32, u32, u64, PassEngine)>,
    engine: Engine,
    fallback: bool,
    /// The deadline the unit scheduler cuts the job by (0 = none).
    deadline_ns: u64,
}

/// Answers each engine gave since the start.
#[derive(Debug, Clone, Copy, Default)]
struct EngineAnswers {
    network: u64,
    classical: u64,
    fallback: u64,
}

/// A request in progress: its loans stay here, untouched, until the
/// engine's `Done` for its token.
#[derive(Debug)]
struct InFlight {
    lane: LaneId,
    source: Source,
    response: Loan,
    /// The preview's loan until it is sent, its layout and scale.
    preview: Option<(Option<Loan>, ResponseLayout, u32)>,
    header: RequestHeader,
    layout: ResponseLayout,
    frame: FrameLayout,
    received: Instant,
    queue_wait: Duration,
    /// When it went to the engine, and its trace flow (0: not traced).
    launched: Instant,
    flow: u64,
    /// The engine computing it, and whether as a fallback.
    engine: Engine,
    fallback: bool,
    /// The plan's predicted peak (reserved from the memory budget), and of
    /// the full pass and the preview.
    reserved_bytes: u64,
    full_peak_bytes: u64,
    preview_peak_bytes: u64,
    width: u32,
    height: u32,
    /// The request's rig: with a raw calibration the engine rectifies the
    /// pair first, and the responses say so.
    rig: Option<Arc<Rig>>,
}

impl InFlight {
    /// The responses' `rectified` byte.
    fn rectified(&self) -> u8 {
        u8::from(self.rig.as_ref().is_some_and(|r| r.rectifies()))
    }
}

/// Unit progress of the requests in progress.
#[derive(Debug, Default)]
struct ProgressSnapshot {
    entries: Vec<crate::units::Progress>,
    longest_unit_ms: f64,
    units_run: u64,
    ms_per_gflop: Option<f64>,
}

/// A request taken from its lane that waits for memory to be free.
#[derive(Debug)]
struct Parked {
    lane: LaneId,
    queued: Queued,
    plan: JobPlan,
}

/// What the daemon knows of one client port.
#[derive(Debug, Clone)]
struct ClientEntry {
    name: String,
    /// The node the client port was created under: its listener is the
    /// one of that node with the port's name (another process may name a
    /// listener alike).
    node: Option<UniqueNodeId>,
    pid: Option<u32>,
    connected: bool,
    counters: Counters,
}

/// The daemon's services and state.
pub struct Daemon {
    config: DaemonConfig,
    /// iceoryx2 configuration (the prefix), shared with the engine's node.
    ipc_config: iceoryx2::config::Config,
    model: ModelInfo,
    node: Node<Svc>,
    service: RequestResponseFactory<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    server: Server<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    request_listener: Option<Listener<Svc>>,
    response_notifier: Notifier<Svc>,
    status_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], ()>,
    status_publisher: Publisher<Svc, [u8], ()>,
    /// Subscribers at the last housekeeping tick.
    status_subscribers: Vec<iceoryx2::identifiers::UniqueSubscriberId>,
    names: ServiceNames,
    budget: ShmBudget,
    scheduler: Scheduler<LaneId, Queued>,
    /// The configured camera streams, each one a lane.
    streams: Vec<StreamPorts>,
    clients: HashMap<UniqueClientId, ClientEntry>,
    /// Counters of clients that left, so the totals stay complete.
    retired: Counters,
    /// Requests in progress, by token.
    in_flight: HashMap<u64, InFlight>,
    /// The next request, waiting until the memory budget has room for it.
    parked: Option<Parked>,
    /// Requests whose network run was cut for its deadline, waiting to be
    /// answered by the classical engine (before any lane).
    fallbacks: VecDeque<(LaneId, Queued)>,
    answers: EngineAnswers,
    /// The unit scheduler's view of the requests in progress, as of the
    /// last event or tick.
    progress: ProgressSnapshot,
    /// A dead process's nodes wait for cleanup until its requests in
    /// progress are dropped.
    cleanup_pending: bool,
    next_token: u64,
    started_unix_ms: u64,
    status_dirty: bool,
    /// Each lane's answers over the last seconds, for the report.
    recent: HashMap<LaneId, RecentAnswers>,
    /// The trace service and the daemon's publisher on it (`None` when it
    /// could not be opened: the daemon serves without traces).
    trace: Option<(TraceService, TracePublisher, s2m2_schemas::TraceKey)>,
    /// When the last trace batch went out.
    trace_heartbeat: Instant,
    /// The calibrated rigs requests may name.
    rigs: Rigs,
}

impl std::fmt::Debug for Daemon {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Daemon")
            .field("service", &self.names.request)
            .finish_non_exhaustive()
    }
}

fn unix_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64)
}

fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// Whether process `pid` still exists (signal 0 probes without sending).
fn process_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return true;
    };
    // SAFETY: kill with signal 0 only checks that the process exists.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() != Some(libc::ESRCH)
}

/// A response header with planes, naming the engine that computed them:
/// the network's model, backend and device, or the classical engine on the
/// CPU (no model), and whether it answered as a fallback.
fn header_for(
    model: &ModelInfo,
    request_id: u64,
    status: Status,
    engine: Engine,
    fallback: bool,
) -> ResponseHeader {
    let mut h = ResponseHeader::new(request_id, status);
    match engine {
        Engine::S2m2 => {
            h.model_channels = model.status.channels;
            h.model_blocks = model.status.blocks;
            h.backend = model.backend as u32;
            h.set_device(&model.device);
        }
        Engine::Classical => {
            h.backend = BackendKind::Cpu as u32;
            h.set_device(&model.classical_device);
        }
    }
    h.engine = engine as u8;
    h.fallback = u8::from(fallback);
    h
}

/// A pass's timings for its response: the time it waited in its lane and
/// suspended between units counts as queue wait; stages are engine time.
fn timings_of(
    times: &EngineTimes,
    layout: &ResponseLayout,
    queue_wait: Duration,
    received: Instant,
) -> Timings {
    Timings {
        queue_wait_ns: ns(queue_wait).saturating_add(times.suspended_ns),
        upload_ns: times.upload_ns,
        stages_ns: times.stages_ns,
        // The slot of the depth plane's offset (not a time).
        depth_offset: layout.depth_offset as u64,
        download_ns: times.download_ns,
        total_ns: ns(received.elapsed()),
    }
}

/// The trace service, or `None` (with a warning) when iceoryx2 refuses it.
fn open_trace(
    node: &Node<Svc>,
    base: &str,
) -> Option<(TraceService, TracePublisher, s2m2_schemas::TraceKey)> {
    let opened = s2m2_schemas::open_trace_service(node, base, true)
        .and_then(|service| Ok((s2m2_schemas::trace_publisher(&service)?, service)));
    match opened {
        Ok((publisher, service)) => {
            trace::set_process_name("s2m2d");
            Some((service, publisher, s2m2_schemas::TraceKey::new(node, base)))
        }
        Err(e) => {
            tracing::warn!("serving without traces: {e}");
            None
        }
    }
}

/// Longest time between two trace batches while recording.
const TRACE_HEARTBEAT: Duration = Duration::from_secs(1);

/// The IPC thread's trace track.
fn ipc_track() -> trace::Track {
    trace::track("ipc")
}

/// A request answered `ok`: its `final response` slice on the IPC track,
/// and its async slices `compute` and `request` (received to answered,
/// the header's `total_ns`). `at` = received, launched, computed, sending,
/// sent.
fn trace_answer(flow: u64, client: String, h: &ResponseHeader, at: [Instant; 5]) {
    let [received, launched, computed, sending, sent] = at;
    let track = ipc_track();
    trace::slice(track, "final response", sending, sent, |a| {
        a.insert("request_id".into(), h.request_id.into());
        a.insert("client".into(), client.into());
    });
    trace::flow(track, flow, FlowPoint::Step, sending);
    trace::request_slice(flow, "compute", launched, computed.max(launched), |_| {});
    trace::request_slice(flow, "request", received, sent, |a| {
        a.insert("request_id".into(), h.request_id.into());
        a.insert("outcome".into(), "ok".into());
        a.insert("total_ms".into(), (h.timings.total_ns as f64 / 1e6).into());
        a.insert(
            "queue_wait_ms".into(),
            (h.timings.queue_wait_ns as f64 / 1e6).into(),
        );
        a.insert("units".into(), h.units.into());
    });
}

/// A traced request (`flow` ≠ 0) that ended without an `ok` answer: its
/// `inner` async slice (`compute` from launch to the pass's end, or `queue
/// wait` for one answered from its lane), its `request` slice from
/// `received` with the `outcome` (`expired`, `engine-error`, `abandoned`,
/// …), and where an answer went out (`answer` = sending, sent) the daemon's
/// `error response`.
fn trace_unanswered(
    flow: u64,
    request_id: u64,
    outcome: &str,
    received: Instant,
    inner: (&'static str, Instant, Instant),
    answer: Option<(Instant, Instant)>,
) {
    if flow == 0 {
        return;
    }
    let ended = answer.map_or_else(Instant::now, |(_, sent)| sent);
    if let Some((sending, sent)) = answer {
        let track = ipc_track();
        trace::slice(track, "error response", sending, sent, |a| {
            a.insert("request_id".into(), request_id.into());
            a.insert("outcome".into(), outcome.into());
        });
        trace::flow(track, flow, FlowPoint::Step, sending);
    }
    let (name, start, end) = inner;
    trace::request_slice(flow, name, start, end.max(start), |_| {});
    trace::request_slice(flow, "request", received, ended.max(received), |a| {
        a.insert("request_id".into(), request_id.into());
        a.insert("outcome".into(), outcome.into());
    });
}

impl Daemon {
    /// Opens (or creates) every service with the limits of `config`.
    pub fn open(config: DaemonConfig, model: ModelInfo) -> Result<Daemon, ServeError> {
        let ipc_config =
            s2m2_schemas::iceoryx2_config(&config.ipc_prefix).map_err(|e| ServeError::Ipc {
                what: "configuration",
                detail: e.to_string(),
            })?;
        let names = ServiceNames::new(&config.service_name).map_err(|e| ServeError::Ipc {
            what: "service name",
            detail: e,
        })?;
        let budget = ShmBudget::for_config(&config);
        let rigs = Rigs::load(&config.rigs)?;
        let node = NodeBuilder::new()
            .name(
                &"s2m2d"
                    .try_into()
                    .map_err(|e| format!("{e:?}"))
                    .map_err(ipc_err("node name"))?,
            )
            .config(&ipc_config)
            .create::<Svc>()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("creating the node"))?;
        // iceoryx2 installs its SIGTERM/SIGINT handler at a node's first
        // wait: have it now, so that a stop signal that comes before the
        // serving loop's first wait (systemd's, right after start) is seen
        // there and stops the daemon in order, instead of killing it with
        // its services open.
        let _ = node.wait(Duration::ZERO);

        let max_clients = config.max_clients as usize;
        let in_flight = config.in_flight_per_client as usize;
        let alignment = Alignment::new(PAYLOAD_ALIGNMENT).ok_or_else(|| ServeError::Ipc {
            what: "alignment",
            detail: "not a power of two".into(),
        })?;
        let incompatible = |service: &ServiceName, detail: String| ServeError::Incompatible {
            service: service.as_str().to_owned(),
            detail,
        };
        let service = node
            .service_builder(&names.request)
            .request_response::<[u8], [u8]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .request_payload_alignment(alignment)
            .response_payload_alignment(alignment)
            .max_clients(max_clients)
            .max_servers(1)
            // Clients, the daemon, and one spare for a restarting daemon.
            .max_nodes(max_clients + 2)
            .max_active_requests_per_client(in_flight)
            .max_loaned_requests(1)
            // A preview and the final answer per request.
            .max_response_buffer_size(2)
            .max_borrowed_responses_per_pending_response(2)
            .enable_fire_and_forget_requests(false)
            // Outstanding requests are already bounded per client; a full
            // response buffer cannot happen with one response per request.
            .enable_safe_overflow_for_requests(true)
            .enable_safe_overflow_for_responses(true)
            .open_or_create()
            .map_err(|e| incompatible(&names.request, format!("{e:?}")))?;
        let server = service
            .server_builder()
            .initial_max_slice_len(budget.max_response_bytes)
            .allocation_strategy(AllocationStrategy::Static)
            .max_loaned_responses_per_request(2)
            .create()
            .map_err(|e| {
                if format!("{e:?}").contains("ExceedsMaxSupportedServers") {
                    ServeError::AlreadyRunning {
                        service: names.request.as_str().to_owned(),
                    }
                } else {
                    ServeError::Ipc {
                        what: "creating the server port",
                        detail: format!("{e:?}"),
                    }
                }
            })?;

        let event = |name: &ServiceName, listeners: usize, notifiers: usize| {
            node.service_builder(name)
                .event()
                .max_listeners(listeners)
                .max_notifiers(notifiers)
                .max_nodes(max_clients + 3)
                .event_id_max_value(EVENT_ID_MAX)
                .notifier_dead_event(EventId::new(NOTIFIER_DEAD_EVENT_ID))
                .open_or_create()
                .map_err(|e| incompatible(name, format!("{e:?}")))
        };
        // Clients plus the engine worker notify the request event; the daemon listens.
        let request_event = event(&names.request_event, 2, max_clients + 2)?;
        // The daemon notifies the response event; one listener per client.
        let response_event = event(&names.response_event, max_clients + 1, 2)?;
        let request_listener = request_event
            .listener_builder()
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("creating the request listener"))?;
        let response_notifier = response_event
            .notifier_builder()
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("creating the response notifier"))?;

        let status_service = node
            .service_builder(&names.status)
            .publish_subscribe::<[u8]>()
            .max_publishers(1)
            .max_subscribers(MAX_STATUS_SUBSCRIBERS)
            .max_nodes(MAX_STATUS_SUBSCRIBERS + 2)
            .history_size(1)
            .subscriber_max_buffer_size(1)
            .subscriber_max_borrowed_samples(1)
            // A slow reader gets the newest report, never blocks the daemon.
            .enable_safe_overflow(true)
            .open_or_create()
            .map_err(|e| incompatible(&names.status, format!("{e:?}")))?;
        let status_publisher = status_service
            .publisher_builder()
            .initial_max_slice_len(STATUS_INITIAL_BYTES)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .create()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("creating the status publisher"))?;

        let mut streams = Vec::with_capacity(config.streams.len());
        for st in &config.streams {
            let ports = StreamPorts::open(
                &node,
                &config.service_name,
                &st.name,
                st.max_subscribers as usize,
            )
            .map_err(|e| ServeError::Ipc {
                what: "opening a camera stream",
                detail: e.to_string(),
            })?;
            streams.push(ports);
        }

        let depth = config.lane_depth as usize;
        let policy = config.queue_policy;
        let trace = open_trace(&node, &config.service_name);
        Ok(Daemon {
            config,
            ipc_config,
            model,
            node,
            service,
            server,
            request_listener: Some(request_listener),
            response_notifier,
            status_service,
            status_publisher,
            status_subscribers: Vec::new(),
            names,
            budget,
            scheduler: Scheduler::new(depth, policy),
            streams,
            clients: HashMap::new(),
            retired: Counters::default(),
            in_flight: HashMap::new(),
            parked: None,
            fallbacks: VecDeque::new(),
            answers: EngineAnswers::default(),
            progress: ProgressSnapshot::default(),
            cleanup_pending: false,
            next_token: 1,
            started_unix_ms: unix_ms(),
            status_dirty: true,
            recent: HashMap::new(),
            trace,
            trace_heartbeat: Instant::now(),
            rigs,
        })
    }

    /// The shared-memory budget the limits imply.
    pub fn budget(&self) -> &ShmBudget {
        &self.budget
    }

    /// The iceoryx2 configuration the daemon's nodes use.
    pub fn ipc_config(&self) -> &iceoryx2::config::Config {
        &self.ipc_config
    }

    /// The iceoryx2 name of the service the engine wakes this thread through.
    pub fn wake_service(&self) -> ServiceName {
        self.names.request_event
    }

    /// Serves until SIGINT or SIGTERM, then shuts down cleanly.
    pub fn serve(
        mut self,
        engine: EngineWorker,
        done: Receiver<EngineEvent>,
    ) -> Result<Counters, ServeError> {
        let listener = self
            .request_listener
            .take()
            .ok_or_else(|| ServeError::Ipc {
                what: "serving",
                detail: "the request listener is gone".into(),
            })?;
        let waitset = WaitSetBuilder::new()
            .create::<Svc>()
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("creating the WaitSet"))?;
        let request_guard = waitset
            .attach_notification(&listener)
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("attaching the request listener"))?;
        let tick_guard = waitset
            .attach_interval(self.config.housekeeping_interval())
            .map_err(|e| format!("{e:?}"))
            .map_err(ipc_err("attaching the housekeeping interval"))?;
        self.publish_status();
        tracing::info!(service = %self.names.request.as_str(), "serving");

        let result = waitset.wait_and_process(|id| {
            if id.has_event_from(&request_guard) {
                self.on_request_event(&listener, &engine, &done);
            } else if id.has_event_from(&tick_guard) {
                self.housekeeping(&engine);
            }
            CallbackProgression::Continue
        });
        drop((request_guard, tick_guard));
        drop(waitset);
        match result {
            Ok(WaitSetRunResult::Interrupt | WaitSetRunResult::TerminationRequest) => {
                tracing::info!("signal received: stopping");
            }
            Ok(other) => tracing::warn!("wait loop ended unexpectedly ({other:?}): stopping"),
            Err(e) => tracing::error!("wait loop failed ({e:?}): stopping"),
        }
        Ok(self.shutdown(engine, &done))
    }

    fn on_request_event(
        &mut self,
        listener: &Listener<Svc>,
        engine: &EngineWorker,
        done: &Receiver<EngineEvent>,
    ) {
        let mut client_died = false;
        // Drain, or the WaitSet fires again at once.
        let _ = listener.try_wait(|e| {
            if e.id.as_value() == NOTIFIER_DEAD_EVENT_ID {
                client_died = true;
            }
        });
        while let Ok(ev) = done.try_recv() {
            self.on_engine_event(ev);
        }
        self.receive_all();
        self.receive_streams();
        if client_died || self.cleanup_pending {
            self.cleanup(engine);
        }
        self.start_next(engine);
        self.refresh_progress(engine);
    }

    fn refresh_progress(&mut self, engine: &EngineWorker) {
        let s = engine.scheduler();
        self.progress = ProgressSnapshot {
            entries: s.progress(),
            longest_unit_ms: s.longest_unit().as_secs_f64() * 1e3,
            units_run: s.units_run(),
            ms_per_gflop: s.ms_per_gflop(),
        };
    }

    fn on_engine_event(&mut self, ev: EngineEvent) {
        match ev {
            EngineEvent::Preview { token, result } => self.send_preview(token, result),
            EngineEvent::Done(d) => self.finish(d),
        }
    }

    fn housekeeping(&mut self, engine: &EngineWorker) {
        self.cleanup(engine);
        // Unit progress of the requests in progress.
        self.status_dirty |= !self.in_flight.is_empty();
        self.refresh_progress(engine);
        // A request may have arrived without a wake-up (a client that died
        // between send and notify).
        self.receive_all();
        self.receive_streams();
        self.start_next(engine);
        self.trace_tick();
        // Answers leaving the rolling window change the report too.
        let now = Instant::now();
        for r in self.recent.values_mut() {
            self.status_dirty |= r.prune(now);
        }
        self.recent.retain(|_, r| !r.is_empty());
        // A new subscriber gets a fresh report (history delivery alone
        // proved unreliable for subscribers that connect between publishes).
        let mut subscribers = Vec::new();
        self.status_service.dynamic_config().list_subscribers(|d| {
            subscribers.push(d.subscriber_id);
            CallbackProgression::Continue
        });
        let newcomer = subscribers
            .iter()
            .any(|id| !self.status_subscribers.contains(id));
        if self.status_dirty || newcomer {
            self.publish_status();
        }
        self.status_subscribers = subscribers;
    }

    /// Removes dead nodes and forgets requests whose client has gone.
    fn cleanup(&mut self, engine: &EngineWorker) {
        let idle = self.service.dynamic_config().number_of_clients() == 0
            && self.scheduler.is_empty()
            && self.in_flight.is_empty()
            && self.parked.is_none()
            && self.fallbacks.is_empty()
            && self.clients.is_empty();
        if idle {
            // Nobody to look after: skip the scan of the node registry, so
            // that an idle daemon really uses no CPU. A client that dies
            // still counts as a client until it is cleaned up.
            return;
        }
        // Requests of processes that died are let go of *before* their nodes
        // are cleaned up: iceoryx2 gives a cleaned-up client's connection to
        // the next client that connects, and a request still held on it
        // would then read as that client's (its answer delivered there, the
        // newcomer's own request seen as disconnected). So the waiting ones
        // are dropped now, the ones in progress are stopped, and the cleanup
        // waits until those have finished and been dropped.
        let dead: Vec<LaneId> = self
            .clients
            .iter()
            .filter(|(_, e)| e.pid.is_some_and(|p| !process_alive(p)))
            .map(|(id, _)| LaneId::Client(*id))
            .collect();
        if !dead.is_empty() {
            for (client, _) in self.scheduler.take_where(|k, _| dead.contains(k)) {
                self.settle(client, |c| c.abandoned += 1);
            }
            if let Some(p) = self.parked.take_if(|p| dead.contains(&p.lane)) {
                self.settle(p.lane, |c| c.abandoned += 1);
            }
            for (client, _) in self.take_fallbacks(|c, _| dead.contains(c)) {
                self.settle(client, |c| c.abandoned += 1);
            }
            for (token, f) in &self.in_flight {
                if dead.contains(&f.lane) {
                    engine.scheduler().cut(*token, Cut::Abandoned);
                }
            }
        }
        let holding_dead = self.in_flight.values().any(|f| dead.contains(&f.lane));
        if holding_dead {
            // Cleaned up once their requests in progress are dropped.
            self.cleanup_pending = true;
        } else {
            self.cleanup_pending = false;
            let state = self.node.try_cleanup_dead_nodes();
            if state.cleanups > 0 {
                tracing::info!(
                    cleanups = state.cleanups,
                    "removed dead processes' resources"
                );
            }
        }
        // The lanes still wanted: connected clients' and every stream's.
        let mut connected: Vec<LaneId> = (0..self.streams.len()).map(LaneId::Stream).collect();
        self.service.dynamic_config().list_clients(|c| {
            connected.push(LaneId::Client(c.client_id));
            CallbackProgression::Continue
        });
        let gone = self
            .scheduler
            .take_where(|k, q| !connected.contains(k) || !q.source.is_connected());
        for (client, _) in gone {
            self.settle(client, |c| c.abandoned += 1);
            tracing::debug!("abandoned: gone from its lane");
        }
        if let Some(p) = self
            .parked
            .take_if(|p| !connected.contains(&p.lane) || !p.queued.source.is_connected())
        {
            self.settle(p.lane, |c| c.abandoned += 1);
            tracing::debug!("abandoned: parked, client gone");
        }
        for (client, _) in
            self.take_fallbacks(|c, q| !connected.contains(c) || !q.source.is_connected())
        {
            self.settle(client, |c| c.abandoned += 1);
            tracing::debug!("abandoned: waiting for its fallback, client gone");
        }
        // A request in progress whose client left stops at its next unit.
        for (token, f) in &self.in_flight {
            if !connected.contains(&f.lane) || !f.source.is_connected() {
                engine.scheduler().cut(*token, Cut::Abandoned);
            }
        }
        self.scheduler.prune_lanes(|k| connected.contains(k));
        let mut changed = false;
        for (id, entry) in self.clients.iter_mut() {
            let now = connected.contains(&LaneId::Client(*id));
            changed |= entry.connected != now;
            entry.connected = now;
        }
        let busy: Vec<LaneId> = self
            .in_flight
            .values()
            .map(|f| f.lane)
            .chain(self.parked.as_ref().map(|p| p.lane))
            .chain(self.fallbacks.iter().map(|(c, _)| *c))
            .collect();
        let scheduler = &self.scheduler;
        let retired = &mut self.retired;
        let recent = &mut self.recent;
        self.clients.retain(|id, e| {
            let lane = LaneId::Client(*id);
            let keep = e.connected || scheduler.queued(&lane) > 0 || busy.contains(&lane);
            if !keep {
                retired.add(&e.counters);
                recent.remove(&lane);
            }
            keep
        });
        self.status_dirty |= changed;
    }

    /// Removes the waiting fallbacks that `pred` selects.
    fn take_fallbacks(
        &mut self,
        mut pred: impl FnMut(&LaneId, &Queued) -> bool,
    ) -> Vec<(LaneId, Queued)> {
        let (taken, kept): (VecDeque<_>, VecDeque<_>) = std::mem::take(&mut self.fallbacks)
            .into_iter()
            .partition(|(c, q)| pred(c, q));
        self.fallbacks = kept;
        taken.into_iter().collect()
    }

    fn receive_all(&mut self) {
        loop {
            match self.server.receive() {
                Ok(Some(active)) => self.admit(active),
                Ok(None) => return,
                Err(e) => {
                    // A receive error concerns one connection (e.g. a corrupt
                    // segment of a crashed client); keep serving the others.
                    tracing::warn!("receiving a request failed: {e:?}");
                    return;
                }
            }
        }
    }

    /// Takes each stream's newest frame into its lane.
    fn receive_streams(&mut self) {
        for i in 0..self.streams.len() {
            let before = self.streams[i].counters;
            let newest = self.streams[i].newest();
            self.status_dirty |= self.streams[i].counters != before;
            if let Some(sample) = newest {
                // One frame waits at most: a newer one takes its place.
                self.admit_source(LaneId::Stream(i), Source::Stream(sample));
            }
        }
    }

    fn client_entry(&mut self, id: UniqueClientId) -> &mut ClientEntry {
        match self.clients.entry(id) {
            std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                let entry = lookup_client(&self.service, id);
                tracing::info!(client = %entry.name, pid = ?entry.pid, "new client");
                v.insert(entry)
            }
        }
    }

    /// A pending request of `lane` reached its final outcome `f`.
    fn settle(&mut self, lane: LaneId, f: impl FnOnce(&mut Counters)) {
        self.count(lane, |c| {
            c.pending -= 1;
            f(c);
        });
    }

    fn count(&mut self, lane: LaneId, f: impl FnOnce(&mut Counters)) {
        match lane {
            LaneId::Client(id) => f(&mut self.client_entry(id).counters),
            LaneId::Stream(i) => {
                if let Some(s) = self.streams.get_mut(i) {
                    f(&mut s.counters);
                }
            }
        }
        self.status_dirty = true;
    }

    /// A stream result's stamp (`None` for a client's lane).
    fn stamp_for(&self, lane: LaneId, header: &RequestHeader) -> Option<StreamStamp> {
        let LaneId::Stream(i) = lane else { return None };
        let st = self.streams.get(i)?;
        Some(StreamStamp {
            magic: STREAM_STAMP_MAGIC,
            version: 1,
            sequence: header.request_id,
            capture_ns: header.capture_timestamp_ns,
            published_ns: monotonic_now_ns(),
            dropped_total: st.counters.dropped,
            reserved: [0; 3],
        })
    }

    /// The name of a lane, for logs and the status.
    fn lane_name(&self, lane: LaneId) -> String {
        match lane {
            LaneId::Client(id) => self
                .clients
                .get(&id)
                .map_or_else(String::new, |e| e.name.clone()),
            LaneId::Stream(i) => self
                .streams
                .get(i)
                .map_or_else(String::new, |s| format!("stream/{}", s.name)),
        }
    }

    /// Validates a new request and queues it, or answers it at once.
    fn admit(&mut self, active: Active) {
        let lane = LaneId::Client(active.origin());
        self.admit_source(lane, Source::Request(active));
    }

    /// Validates a request or a stream frame and queues it in its lane, or
    /// answers it at once.
    fn admit_source(&mut self, lane: LaneId, source: Source) {
        let received = Instant::now();
        let header = *source.header();
        self.count(lane, |c| c.received += 1);
        let frame = match s2m2_schemas::validate_request(
            &header,
            source.payload().len(),
            &self.config.limits(),
        ) {
            Ok(frame) => frame,
            Err(e) => {
                tracing::debug!(lane = %self.lane_name(lane), "invalid request: {e}");
                self.count(lane, |c| c.invalid += 1);
                self.answer(
                    &source,
                    lane,
                    ResponseHeader::rejected(header.request_id, e.reason()),
                );
                return;
            }
        };
        let rig = match self.rigs.for_frame(&frame) {
            Ok(rig) => rig,
            Err(e) => {
                tracing::debug!(lane = %self.lane_name(lane), "invalid request: {e}");
                self.count(lane, |c| c.invalid += 1);
                let answer = ResponseHeader::rejected(header.request_id, e.reason());
                self.answer(&source, lane, answer);
                return;
            }
        };
        let stream = matches!(lane, LaneId::Stream(_));
        self.count(lane, |c| c.pending += 1);
        let validated = Instant::now();
        if trace::is_on() {
            self.trace_receive(lane, &header, &frame, received, validated);
        }
        let queued = Queued {
            source,
            header,
            frame,
            received,
            validated,
            cut_for_fallback: false,
            rig,
        };
        let admission = if stream {
            self.scheduler
                .push_with(lane, queued, 1, QueuePolicy::Latest)
        } else {
            self.scheduler.push(lane, queued)
        };
        match admission {
            Admission::Queued => {}
            Admission::Superseded(old) => {
                self.settle(lane, |c| c.dropped += 1);
                // A stream's superseded frame is only counted: its
                // subscribers want results, not notices.
                if !stream {
                    let sending = Instant::now();
                    self.answer(
                        &old.source,
                        lane,
                        ResponseHeader::new(old.header.request_id, Status::Dropped),
                    );
                    self.trace_unlaunched(lane, &old, Status::Dropped, sending);
                }
            }
            Admission::Rejected(new) => {
                self.settle(lane, |c| c.rejected += 1);
                self.answer(
                    &new.source,
                    lane,
                    ResponseHeader::new(new.header.request_id, Status::Overloaded),
                );
            }
        }
    }

    /// A request's `receive` slice (with `validate` inside) on the IPC track,
    /// its flow passing through it.
    fn trace_receive(
        &self,
        lane: LaneId,
        header: &RequestHeader,
        frame: &FrameLayout,
        received: Instant,
        validated: Instant,
    ) {
        let client = self.lane_name(lane);
        let flow = s2m2_schemas::flow_id(&client, header.request_id);
        let track = ipc_track();
        trace::slice(track, "receive", received, Instant::now(), |a| {
            a.insert("request_id".into(), header.request_id.into());
            a.insert("client".into(), client.into());
            a.insert("width".into(), frame.width.into());
            a.insert("height".into(), frame.height.into());
        });
        trace::slice(track, "validate", received, validated, |_| {});
        trace::flow(track, flow, FlowPoint::Step, received);
    }

    /// Starts waiting requests while there is room: at most
    /// `max_in_progress` at once (1 without preemption), one per client, and
    /// their plans' predicted peaks within the memory budget together.
    /// Requests going to the classical engine after a cut come first.
    fn start_next(&mut self, engine: &EngineWorker) {
        while self.in_flight.len() < self.config.in_progress_limit() {
            let (lane, q, plan) = match self.parked.take() {
                Some(p) => (p.lane, p.queued, p.plan),
                None => {
                    let busy: Vec<LaneId> = self.in_flight.values().map(|f| f.lane).collect();
                    let next = match self.fallbacks.iter().position(|(c, _)| !busy.contains(c)) {
                        Some(i) => self.fallbacks.remove(i),
                        None => self.scheduler.pop_where(|k| !busy.contains(k)),
                    };
                    let Some((lane, q)) = next else {
                        return;
                    };
                    if !q.source.is_connected() {
                        self.settle(lane, |c| c.abandoned += 1);
                        tracing::debug!("abandoned: not connected at its turn");
                        continue;
                    }
                    match self.plan_request(lane, &q, engine) {
                        Some(plan) => (lane, q, plan),
                        None => continue,
                    }
                }
            };
            if let Some(budget) = self.config.memory_budget_bytes() {
                let reserved: u64 = self.in_flight.values().map(|f| f.reserved_bytes).sum();
                let rig = rig_working_bytes(&q.frame, q.rig.as_deref());
                if reserved + plan.peak_bytes() + rig > budget && !self.in_flight.is_empty() {
                    // Waits for the memory the requests in progress hold.
                    self.parked = Some(Parked {
                        lane,
                        queued: q,
                        plan,
                    });
                    return;
                }
            }
            if let Err(reason) = self.launch(engine, lane, q, plan) {
                tracing::error!("cannot start a request: {reason}");
            }
        }
    }

    /// Chooses the engine of a request whose turn has come and plans it, or
    /// answers it (`None`): expired, budget too small, no plan.
    ///
    /// The engine is the one the request asks for, else the daemon's
    /// default. A deadline already past is `expired`; for the network, so is
    /// one its plan would miss at the measured speed and the current share
    /// of the engine — unless the request allows a fallback, which then goes
    /// to the classical engine instead (and is computed to the end, whatever
    /// the deadline).
    fn plan_request(&mut self, lane: LaneId, q: &Queued, engine: &EngineWorker) -> Option<JobPlan> {
        if q.cut_for_fallback {
            return self.classical_or_answer(lane, q, true);
        }
        let opts = q.frame.options;
        let now = monotonic_now_ns();
        let deadline = q.header.deadline_ns;
        let past = deadline != 0 && now > deadline;
        let wanted = opts.engine.unwrap_or(self.model.default_engine());
        if wanted == Engine::Classical || !self.model.network {
            if past {
                self.expire(lane, q);
                return None;
            }
            return self.classical_or_answer(lane, q, false);
        }
        if past {
            if opts.fallback {
                tracing::debug!(
                    request = q.header.request_id,
                    "deadline passed while waiting: the classical engine answers"
                );
                return self.classical_or_answer(lane, q, true);
            }
            self.expire(lane, q);
            return None;
        }
        let rig = rig_working_bytes(&q.frame, q.rig.as_deref());
        let plan = match self.plan_for(&q.frame, engine, rig) {
            Ok(p) => p,
            Err(PlanError::BudgetTooSmall { minimum, .. }) => {
                self.settle(lane, |c| c.invalid += 1);
                self.answer(
                    &q.source,
                    lane,
                    ResponseHeader::budget_too_small(q.header.request_id, minimum + rig),
                );
                return None;
            }
            Err(e) => {
                tracing::error!(request = q.header.request_id, "no plan: {e}");
                self.settle(lane, |c| c.errors += 1);
                self.answer(
                    &q.source,
                    lane,
                    ResponseHeader::new(q.header.request_id, Status::EngineError),
                );
                return None;
            }
        };
        // Admission by prediction, once this device's speed is measured:
        // the plan's work at the current share of the engine must end
        // before the deadline.
        if deadline != 0
            && let Some(rate) = engine.scheduler().ms_per_gflop()
        {
            let share = engine.scheduler().active_lanes() + 1;
            let gflop = plan.full.gflop() + plan.preview.as_ref().map_or(0.0, |(_, p)| p.gflop());
            let ms = gflop * rate * share as f64;
            if now.saturating_add((ms * 1e6) as u64) > deadline {
                if opts.fallback {
                    tracing::debug!(
                        request = q.header.request_id,
                        predicted_ms = ms,
                        "the network cannot meet the deadline: the classical engine answers"
                    );
                    return self.classical_or_answer(lane, q, true);
                }
                self.expire(lane, q);
                return None;
            }
        }
        Some(JobPlan::Network(plan))
    }

    /// The classical engine's plan of a request, or its answer (`None`): a
    /// budget below the frame's minimum is `budget-too-small` (for a
    /// fallback: `expired`, the answer it would have had without one).
    fn classical_or_answer(&mut self, lane: LaneId, q: &Queued, fallback: bool) -> Option<JobPlan> {
        // A request cut in progress already had its preview (or lost it).
        let preview = !q.cut_for_fallback;
        let id = q.header.request_id;
        let rig = rig_working_bytes(&q.frame, q.rig.as_deref());
        match self.classical_plan(&q.frame, fallback, preview, rig) {
            Ok(plan) => Some(plan),
            Err(e) if fallback => {
                tracing::debug!(request = id, "no classical fallback ({e}): expired");
                self.expire(lane, q);
                None
            }
            Err(SgmError::BudgetTooSmall { minimum, .. }) => {
                self.settle(lane, |c| c.invalid += 1);
                self.answer(
                    &q.source,
                    lane,
                    ResponseHeader::budget_too_small(id, minimum + rig),
                );
                None
            }
            Err(SgmError::Range { .. }) => {
                // Validation checks the same rule; kept for safety.
                self.settle(lane, |c| c.invalid += 1);
                self.answer(
                    &q.source,
                    lane,
                    ResponseHeader::rejected(id, Reason::BadDisparityRange),
                );
                None
            }
            Err(e) => {
                tracing::error!(request = id, "no classical plan: {e}");
                self.settle(lane, |c| c.errors += 1);
                self.answer(
                    &q.source,
                    lane,
                    ResponseHeader::new(id, Status::EngineError),
                );
                None
            }
        }
    }

    fn expire(&mut self, lane: LaneId, q: &Queued) {
        self.settle(lane, |c| c.expired += 1);
        let sending = Instant::now();
        self.answer(
            &q.source,
            lane,
            ResponseHeader::new(q.header.request_id, Status::Expired),
        );
        self.trace_unlaunched(lane, q, Status::Expired, sending);
    }

    /// A request answered from its lane without computing (expired,
    /// superseded): its `queue wait`, `error response` and `request`.
    fn trace_unlaunched(&self, lane: LaneId, q: &Queued, status: Status, sending: Instant) {
        if !trace::is_on() {
            return;
        }
        let id = q.header.request_id;
        let flow = s2m2_schemas::flow_id(&self.lane_name(lane), id);
        let queued = ("queue wait", q.validated, sending);
        let answer = Some((sending, Instant::now()));
        trace_unanswered(flow, id, status.name(), q.received, queued, answer);
    }

    /// The working-memory budget of a request: the smaller of its own and
    /// the daemon's.
    fn budget_of(&self, frame: &FrameLayout) -> Option<u64> {
        match (
            frame.options.memory_budget,
            self.config.memory_budget_bytes(),
        ) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// The classical engine's plan of a validated request under its budget,
    /// with a preview pass on the frame downscaled by its `preview_scale`
    /// when it asks for one (and `preview` allows it; none when the range
    /// leaves nothing at that scale, or its plan fails).
    fn classical_plan(
        &self,
        frame: &FrameLayout,
        fallback: bool,
        preview: bool,
        rig_bytes: u64,
    ) -> Result<JobPlan, SgmError> {
        let opts = frame.options;
        let budget = self.budget_of(frame).map(|b| b.saturating_sub(rig_bytes));
        let (w, h) = (frame.width as usize, frame.height as usize);
        let paths = self.config.classical_paths_set().unwrap_or_default();
        let params = sgm_params(opts.disparity_range, paths);
        let plan = sgm::plan(w, h, &params, budget)?;
        let preview = if opts.preview && preview {
            let s = opts.preview_scale;
            let (pw, ph) = (frame.width.div_ceil(s), frame.height.div_ceil(s));
            preview_range(opts.disparity_range, s, pw).and_then(|range| {
                let p = sgm_params(range, paths);
                sgm::plan(pw as usize, ph as usize, &p, budget)
                    .ok()
                    .map(|plan| (s, p, plan))
            })
        } else {
            None
        };
        Ok(JobPlan::Classical(ClassicalPlan {
            params,
            plan,
            preview,
            fallback,
        }))
    }

    /// The network's plan of a validated request under its budget (the
    /// smaller of the request's and the daemon's), less what its rig needs.
    fn plan_for(
        &self,
        frame: &FrameLayout,
        engine: &EngineWorker,
        rig_bytes: u64,
    ) -> Result<Plan, PlanError> {
        let opts = frame.options;
        let iterations = opts
            .refinement_iterations
            .unwrap_or(self.config.refinement_iterations);
        let budget = self.budget_of(frame).map(|b| b.saturating_sub(rig_bytes));
        let backend = match self.model.backend {
            BackendKind::Wgpu => PlanBackend::Wgpu,
            BackendKind::Cpu => PlanBackend::Cpu,
        };
        let gflops = engine
            .scheduler()
            .ms_per_gflop()
            .map(|ms| 1e3 / ms.max(1e-9))
            .unwrap_or(match backend {
                PlanBackend::Cpu => plan::DEFAULT_GFLOPS_CPU,
                PlanBackend::Wgpu => plan::DEFAULT_GFLOPS_GPU,
            });
        let config = NetworkConfig {
            channels: self.model.status.channels as usize,
            blocks: self.model.status.blocks as usize,
        };
        plan::plan(&PlanRequest {
            iterations: usize::from(iterations),
            backend,
            memory_budget: budget,
            bands: opts.tiling_strips.map(|n| n as usize),
            preview_scale: opts.preview.then_some(opts.preview_scale as usize),
            unit_target_ms: self
                .config
                .preemption
                .then_some(f64::from(self.config.unit_target_ms)),
            gflops,
            ..PlanRequest::new(config, frame.width as usize, frame.height as usize)
        })
    }

    fn launch(
        &mut self,
        engine: &EngineWorker,
        lane: LaneId,
        q: Queued,
        plan: JobPlan,
    ) -> Result<(), String> {
        let opts = q.frame.options;
        let engine_error = |this: &mut Self, q: &Queued| {
            this.settle(lane, |c| c.errors += 1);
            this.answer(
                &q.source,
                lane,
                ResponseHeader::new(q.header.request_id, Status::EngineError),
            );
        };
        let iterations = opts
            .refinement_iterations
            .unwrap_or(self.config.refinement_iterations);
        let base = InferOptions {
            iterations: usize::from(iterations),
            allow_negative: opts.allow_negative_disparity,
            ..InferOptions::default()
        };
        let network_pass = |pass: &PassPlan| {
            let mut options = base;
            pass.settings.apply(&mut options);
            PassEngine::Network {
                options,
                unit_gflop: pass.units.iter().map(|u| u.gflop).collect(),
            }
        };
        // Each pass's engine; the preview's scale and size.
        let spec = match &plan {
            JobPlan::Network(p) => LaunchSpec {
                full: network_pass(&p.full),
                full_peak: p.full.peak_bytes,
                preview: p.preview.as_ref().map(|(s, pv)| {
                    (
                        *s as u32,
                        pv.width as u32,
                        pv.height as u32,
                        pv.peak_bytes,
                        network_pass(pv),
                    )
                }),
                engine: Engine::S2m2,
                fallback: false,
                // The network is cut when it falls behind its deadline.
                deadline_ns: q.header.deadline_ns,
            },
            JobPlan::Classical(c) => LaunchSpec {
                full: PassEngine::Classical {
                    params: c.params.clone(),
                    plan: c.plan,
                },
                full_peak: c.plan.peak_bytes,
                preview: c.preview.as_ref().map(|(s, params, pl)| {
                    (
                        *s,
                        pl.width as u32,
                        pl.height as u32,
                        pl.peak_bytes,
                        PassEngine::Classical {
                            params: params.clone(),
                            plan: *pl,
                        },
                    )
                }),
                engine: Engine::Classical,
                fallback: c.fallback,
                // Judged before it starts only: no speed to predict with.
                deadline_ns: 0,
            },
        };
        let layout = match response_layout(q.frame.width, q.frame.height, opts.outputs) {
            Ok(l) => l,
            Err(e) => {
                engine_error(self, &q);
                return Err(e.to_string());
            }
        };
        let preview_layout = match &spec.preview {
            None => None,
            Some((scale, pw, ph, _, _)) => match response_layout(*pw, *ph, opts.outputs) {
                Ok(l) => Some((l, *scale)),
                Err(e) => {
                    engine_error(self, &q);
                    return Err(e.to_string());
                }
            },
        };
        let mut response = match loan_for(
            &q.source,
            &self.streams,
            lane,
            layout.total_len,
            StreamResults::Final,
        ) {
            Ok(r) => r,
            Err(e) => {
                engine_error(self, &q);
                return Err(format!(
                    "loaning a response of {} bytes: {e:?}",
                    layout.total_len
                ));
            }
        };
        let mut preview_loan = match &preview_layout {
            None => None,
            Some((l, _)) => match loan_for(
                &q.source,
                &self.streams,
                lane,
                l.total_len,
                StreamResults::Preview,
            ) {
                Ok(r) => Some(r),
                Err(e) => {
                    drop(response);
                    engine_error(self, &q);
                    return Err(format!("loaning a preview of {} bytes: {e:?}", l.total_len));
                }
            },
        };
        let token = self.next_token;
        self.next_token += 1;
        // SAFETY: `q.source` (the request or frame) and the loans move into
        // `self.in_flight` below and stay there, untouched, until `finish`
        // receives this token's `Done` (a preview's loan is sent only after
        // its `Preview` event, when the engine no longer writes it);
        // shutdown waits for every `Done` too.
        let (input, output) = unsafe {
            (
                SharedInput::new(q.source.payload()),
                SharedOutput::new(response.payload_mut()),
            )
        };
        tracing::debug!(
            request = q.header.request_id,
            engine = spec.engine.name(),
            fallback = spec.fallback,
            request_payload = format_args!("{:#x}+{}", input.addr(), q.source.payload().len()),
            response_payload = format_args!("{:#x}+{}", output.addr(), layout.total_len),
            units = plan.unit_count(),
            peak = plan.peak_bytes(),
            "engine start"
        );
        let LaunchSpec {
            full,
            full_peak,
            preview: preview_spec,
            engine: kind,
            fallback,
            deadline_ns,
        } = spec;
        let mut preview_peak = 0;
        let preview = match (preview_spec, preview_loan.as_mut(), &preview_layout) {
            (Some((scale, _, _, peak, pass)), Some(loan), Some((l, _))) => {
                preview_peak = peak;
                // SAFETY: as above.
                let out = unsafe { SharedOutput::new(loan.payload_mut()) };
                Some((
                    scale as usize,
                    PassJob {
                        output: out,
                        layout: *l,
                        engine: pass,
                    },
                ))
            }
            _ => None,
        };
        let lane_hash = {
            use std::hash::{Hash, Hasher};
            let mut h = std::collections::hash_map::DefaultHasher::new();
            lane.hash(&mut h);
            h.finish()
        };
        let launched = Instant::now();
        let job_trace = trace::is_on().then(|| {
            let client = self.lane_name(lane);
            let request_id = q.header.request_id;
            let flow = s2m2_schemas::flow_id(&client, request_id);
            trace::request_slice(flow, "queue wait", q.validated, launched, |_| {});
            let (backend, device) = match kind {
                Engine::S2m2 => (self.model.backend.name(), self.model.device.clone()),
                Engine::Classical => ("cpu", self.model.classical_device.clone()),
            };
            JobTrace {
                request_id,
                flow,
                client,
                engine: kind.name(),
                backend,
                device,
            }
        });
        let flow = job_trace.as_ref().map_or(0, |t| t.flow);
        let job = Job {
            rig: q.rig.clone(),
            token,
            lane: lane_hash,
            deadline_ns,
            input,
            frame: q.frame,
            trace: job_trace,
            preview,
            full: PassJob {
                output,
                layout,
                engine: full,
            },
        };
        let queue_wait = q.received.elapsed();
        if engine.submit(job).is_err() {
            drop(response);
            drop(preview_loan);
            engine_error(self, &q);
            return Err("the engine worker has stopped".into());
        }
        self.in_flight.insert(
            token,
            InFlight {
                lane,
                source: q.source,
                response,
                preview: preview_layout.map(|(l, scale)| (preview_loan, l, scale)),
                header: q.header,
                layout,
                frame: q.frame,
                received: q.received,
                queue_wait,
                launched,
                flow,
                engine: kind,
                fallback,
                reserved_bytes: plan.peak_bytes() + rig_working_bytes(&q.frame, q.rig.as_deref()),
                full_peak_bytes: full_peak,
                preview_peak_bytes: preview_peak,
                width: q.frame.width,
                height: q.frame.height,
                rig: q.rig,
            },
        );
        self.status_dirty = true;
        Ok(())
    }

    /// Sends a request's preview as soon as its pass is written.
    fn send_preview(&mut self, token: u64, result: Result<EngineTimes, EngineFailure>) {
        let stamp = self
            .in_flight
            .get(&token)
            .and_then(|f| self.stamp_for(f.lane, &f.header));
        let Some(f) = self.in_flight.get_mut(&token) else {
            tracing::error!(token, "preview of a job that is not in flight");
            return;
        };
        let Some((loan, layout, scale)) = f.preview.as_mut() else {
            return;
        };
        let Some(mut loan) = loan.take() else {
            return;
        };
        let Ok(times) = result else {
            // The final answer reports the failure.
            return;
        };
        let (lane, request_id) = (f.lane, f.header.request_id);
        let mut h = header_for(
            &self.model,
            request_id,
            Status::Preview,
            f.engine,
            f.fallback,
        );
        layout.write_to(&mut h);
        h.scale = *scale;
        h.memory_bytes = f.preview_peak_bytes;
        h.units = times.units;
        h.timings = timings_of(&times, layout, f.queue_wait, f.received);
        h.rectified = f.rectified();
        *loan.user_header_mut() = h.for_request_version(f.header.version);
        if !f.source.is_connected() {
            return;
        }
        if let Some(stamp) = &stamp {
            loan.write_stamp(stamp);
        }
        let (flow, sending) = (f.flow, Instant::now());
        // SAFETY: the engine initialised every byte of the preview payload
        // (it zeroes the loan before writing the planes) before its event.
        match unsafe { loan.send() } {
            Ok(_) => {
                if flow != 0 {
                    let (track, client) = (ipc_track(), self.lane_name(lane));
                    trace::slice(track, "preview response", sending, Instant::now(), |a| {
                        a.insert("request_id".into(), request_id.into());
                        a.insert("client".into(), client.into());
                        a.insert("scale".into(), h.scale.into());
                    });
                    trace::flow(track, flow, FlowPoint::Step, sending);
                }
                self.notify(lane);
            }
            Err(e) => tracing::warn!("sending a preview failed: {e:?}"),
        }
    }

    /// Sends the result of a finished job.
    fn finish(&mut self, done: Done) {
        let Some(f) = self.in_flight.remove(&done.token) else {
            tracing::error!(
                token = done.token,
                "engine finished a job that is not in flight"
            );
            return;
        };
        self.status_dirty = true;
        let rectified = f.rectified();
        let InFlight {
            lane,
            source,
            mut response,
            preview,
            header,
            layout,
            frame,
            received,
            queue_wait,
            full_peak_bytes,
            engine,
            fallback,
            launched,
            flow,
            rig,
            ..
        } = f;
        let sending = Instant::now();
        let (request_id, finished) = (header.request_id, done.finished);
        let unanswered = |outcome: &str, answer: Option<(Instant, Instant)>| {
            let computed = ("compute", launched, finished);
            trace_unanswered(flow, request_id, outcome, received, computed, answer);
        };
        match done.result {
            Ok(times) => {
                let mut h =
                    header_for(&self.model, header.request_id, Status::Ok, engine, fallback);
                layout.write_to(&mut h);
                h.scale = 1;
                h.memory_bytes = full_peak_bytes;
                h.units = times.units;
                h.timings = timings_of(&times, &layout, queue_wait, received);
                h.rectified = rectified;
                debug_assert_eq!(h.timings.stage(Stage::Spare), 0);
                *response.user_header_mut() = h.for_request_version(header.version);
                if let Some(stamp) = self.stamp_for(lane, &header) {
                    response.write_stamp(&stamp);
                }
                if !source.is_connected() {
                    self.settle(lane, |c| c.abandoned += 1);
                    tracing::debug!("abandoned: finished, client gone");
                    unanswered("abandoned", None);
                    return;
                }
                // SAFETY: the engine initialised every byte of the payload
                // (it zeroes the whole loan before writing the planes).
                match unsafe { response.send() } {
                    Ok(_) => {
                        self.settle(lane, |c| c.answered += 1);
                        let now = Instant::now();
                        if flow != 0 {
                            let client = self.lane_name(lane);
                            let at = [received, launched, done.finished, sending, now];
                            trace_answer(flow, client, &h, at);
                        }
                        self.recent
                            .entry(lane)
                            .or_insert_with(|| RecentAnswers::new(received))
                            .record(now, h.timings.total_ns);
                        match (engine, fallback) {
                            (Engine::S2m2, _) => self.answers.network += 1,
                            (Engine::Classical, f) => {
                                self.answers.classical += 1;
                                self.answers.fallback += u64::from(f);
                            }
                        }
                        self.notify(lane);
                    }
                    Err(e) => {
                        tracing::warn!("sending a response failed: {e:?}");
                        self.settle(lane, |c| c.abandoned += 1);
                        tracing::debug!("abandoned: send failed");
                        unanswered("send failed", None);
                    }
                }
            }
            Err(EngineFailure::Cut(Cut::Expired))
                if engine == Engine::S2m2 && frame.options.fallback =>
            {
                // The network fell behind its deadline: the classical
                // engine answers instead, as soon as it can start.
                drop(response);
                drop(preview);
                tracing::debug!(
                    request = header.request_id,
                    "cut for its deadline: the classical engine answers"
                );
                self.fallbacks.push_back((
                    lane,
                    Queued {
                        source,
                        header,
                        frame,
                        received,
                        validated: Instant::now(),
                        cut_for_fallback: true,
                        rig,
                    },
                ));
            }
            Err(EngineFailure::Cut(cut)) => {
                drop(response);
                let status = match cut {
                    Cut::Abandoned => {
                        self.settle(lane, |c| c.abandoned += 1);
                        tracing::debug!("abandoned: cut: client gone");
                        unanswered("abandoned", None);
                        return;
                    }
                    Cut::Expired => {
                        self.settle(lane, |c| c.expired += 1);
                        Status::Expired
                    }
                    Cut::ShuttingDown => {
                        self.settle(lane, |c| c.shutting_down += 1);
                        Status::ShuttingDown
                    }
                };
                self.answer(
                    &source,
                    lane,
                    ResponseHeader::new(header.request_id, status),
                );
                unanswered(status.name(), Some((sending, Instant::now())));
            }
            Err(EngineFailure::Failed(e)) => {
                tracing::error!(request = header.request_id, "engine error: {e}");
                drop(response);
                self.settle(lane, |c| c.errors += 1);
                self.answer(
                    &source,
                    lane,
                    ResponseHeader::new(header.request_id, Status::EngineError),
                );
                unanswered(Status::EngineError.name(), Some((sending, Instant::now())));
            }
        }
    }

    /// Sends a response without planes (in the request's protocol version).
    /// A stream's answer without planes is published like its results, so
    /// its subscribers see why a frame has none.
    fn answer(&mut self, source: &Source, lane: LaneId, header: ResponseHeader) {
        let header = header.for_request_version(source.header().version);
        let sent =
            loan_for(source, &self.streams, lane, 0, StreamResults::Final).and_then(|mut r| {
                *r.user_header_mut() = header;
                // SAFETY: a zero-length payload has no bytes to initialise.
                unsafe { r.send() }
            });
        match sent {
            Ok(()) => self.notify(lane),
            Err(e) => tracing::warn!(request = header.request_id, "cannot answer: {e}"),
        }
    }

    /// Wakes whoever waits for the lane's answers: a stream's depth
    /// subscribers, or the client's listener, the one named like its client
    /// port in the client's own node. A listener of another node under the
    /// same name (a client impersonating another) is not woken, and does not
    /// keep the client's own from being woken.
    fn notify(&mut self, lane: LaneId) {
        let client = match lane {
            LaneId::Client(id) => id,
            LaneId::Stream(i) => {
                if let Some(s) = self.streams.get(i) {
                    s.notify();
                }
                return;
            }
        };
        let entry = self.client_entry(client);
        let (name, node) = (entry.name.clone(), entry.node);
        self.response_notifier
            .for_each_listener(|monofier, details| {
                if details.listener_name.as_str() == name
                    && node.is_none_or(|n| n == details.node_id)
                {
                    let _ = monofier.notify();
                }
                CallbackProgression::Continue
            });
    }

    fn recent_status(&self, lane: LaneId, now: Instant) -> RecentStatus {
        self.recent
            .get(&lane)
            .map(|r| r.status(now))
            .unwrap_or_default()
    }

    fn report(&self) -> StatusReport {
        let now = Instant::now();
        let mut totals = self.retired;
        let mut clients: Vec<ClientStatus> = self
            .clients
            .iter()
            .map(|(id, e)| {
                totals.add(&e.counters);
                ClientStatus {
                    name: e.name.clone(),
                    pid: e.pid,
                    connected: e.connected,
                    queued: self.scheduler.queued(&LaneId::Client(*id)) as u32,
                    counters: e.counters,
                    recent: self.recent_status(LaneId::Client(*id), now),
                }
            })
            .collect();
        // Each stream is listed as a client named `stream/{name}`.
        for (i, st) in self.streams.iter().enumerate() {
            totals.add(&st.counters);
            clients.push(ClientStatus {
                name: format!("stream/{}", st.name),
                pid: None,
                connected: true,
                queued: self.scheduler.queued(&LaneId::Stream(i)) as u32,
                counters: st.counters,
                recent: self.recent_status(LaneId::Stream(i), now),
            });
        }
        clients.sort_by(|a, b| a.name.cmp(&b.name));
        StatusReport {
            rigs: self
                .rigs
                .iter()
                .map(|r| s2m2_schemas::RigStatus {
                    id: r.id,
                    name: r.name.clone(),
                    rectifies: r.rectifies(),
                    width: r.size.and_then(|(w, _)| u32::try_from(w).ok()),
                    height: r.size.and_then(|(_, h)| u32::try_from(h).ok()),
                    focal_px: r.depth.focal_px,
                    baseline_m: r.depth.baseline_m,
                    doffs: r.depth.doffs,
                    min_confidence: r.min_confidence,
                    rectified_on_host: r.rectified_on_host.load(Ordering::Relaxed),
                    rectified_on_device: r.rectified_on_device.load(Ordering::Relaxed),
                })
                .collect(),
            protocol_version: PROTOCOL_VERSION,
            daemon_pid: std::process::id(),
            started_unix_ms: self.started_unix_ms,
            published_unix_ms: unix_ms(),
            model: self.model.status.clone(),
            backend: self.model.backend.name().to_owned(),
            device: self.model.device.clone(),
            adapter: self.model.gpu.as_ref().map(|gpu| {
                let a = gpu.adapter();
                let pool = gpu.pool_stats();
                AdapterStatus {
                    name: a.name.clone(),
                    backend: a.backend.clone(),
                    driver: format!("{} {}", a.driver, a.driver_info).trim().to_owned(),
                    device_type: a.device_type.clone(),
                    memory_high_water_bytes: pool.high_water_bytes,
                    memory_held_bytes: pool.allocated_bytes,
                }
            }),
            limits: LimitsStatus {
                max_clients: self.config.max_clients,
                in_flight_per_client: self.config.in_flight_per_client,
                lane_depth: self.config.lane_depth,
                max_frame_width: self.config.max_frame_width,
                max_frame_height: self.config.max_frame_height,
                max_request_bytes: self.budget.max_request_bytes as u64,
                max_response_bytes: self.budget.max_response_bytes as u64,
                queue_policy: self.config.queue_policy.as_str().to_owned(),
                default_refinement_iterations: self.config.refinement_iterations,
            },
            engine_busy: !self.in_flight.is_empty(),
            totals,
            clients,
            scheduling: SchedulingStatus {
                preemption: self.config.preemption,
                unit_target_ms: f64::from(self.config.unit_target_ms),
                memory_budget_bytes: self.config.memory_budget_bytes(),
                memory_reserved_bytes: self.in_flight.values().map(|f| f.reserved_bytes).sum(),
                max_in_progress: self.config.in_progress_limit() as u32,
                longest_unit_ms: self.progress.longest_unit_ms,
                units_run: self.progress.units_run,
                ms_per_gflop: self.progress.ms_per_gflop,
            },
            in_progress: self.in_progress_report(),
            engines: EnginesStatus {
                served: self
                    .model
                    .served()
                    .iter()
                    .map(|e| e.name().to_owned())
                    .collect(),
                default: self.model.default_engine().name().to_owned(),
                network_answers: self.answers.network,
                classical_answers: self.answers.classical,
                fallback_answers: self.answers.fallback,
            },
            recent_window_s: RECENT_WINDOW.as_secs_f64(),
        }
    }

    fn in_progress_report(&self) -> Vec<InProgressStatus> {
        let mut out: Vec<InProgressStatus> = self
            .progress
            .entries
            .iter()
            .filter_map(|p| {
                let f = self.in_flight.get(&p.token)?;
                Some(InProgressStatus {
                    request_id: f.header.request_id,
                    client: self.lane_name(f.lane),
                    width: f.width,
                    height: f.height,
                    units_total: p.units_total,
                    units_done: p.units_done,
                    reserved_bytes: f.reserved_bytes,
                    preview: f.preview.is_some(),
                    running: p.running,
                    engine: f.engine.name().to_owned(),
                })
            })
            .collect();
        out.sort_by_key(|s| s.request_id);
        out
    }

    /// Records while someone does (`s2m2 trace` subscribed), and publishes
    /// what was recorded since the last tick.
    fn trace_tick(&mut self) {
        let Some((service, publisher, key)) = &self.trace else {
            return;
        };
        let on = s2m2_schemas::trace_recorders(service) > 0;
        let was_on = trace::is_on();
        trace::set_on(on);
        if !on {
            return;
        }
        // Events go out at once; a batch without any only when recording
        // starts and then once a second, so that a recorder knows that the
        // daemon records and that everything before a moment is in, without
        // filling its buffer with empty batches.
        let now = Instant::now();
        let heartbeat = !was_on || now.duration_since(self.trace_heartbeat) >= TRACE_HEARTBEAT;
        if trace::buffered() == 0 && !heartbeat {
            return;
        }
        self.trace_heartbeat = now;
        let (events, dropped) = trace::drain();
        if let Err(e) = s2m2_schemas::publish_trace(key, publisher, events, dropped) {
            tracing::warn!("{e}");
        }
    }

    fn publish_status(&mut self) {
        let bytes = self.report().to_json();
        match s2m2_schemas::publish_bytes(&self.status_publisher, &bytes) {
            Ok(_) => self.status_dirty = false,
            Err(e) => tracing::warn!("publishing the status failed: {e}"),
        }
    }

    /// Stops accepting, answers what waits, finishes the running request.
    fn shutdown(mut self, engine: EngineWorker, done: &Receiver<EngineEvent>) -> Counters {
        for (lane, q) in self.scheduler.drain() {
            self.settle(lane, |c| c.shutting_down += 1);
            self.answer(
                &q.source,
                lane,
                ResponseHeader::new(q.header.request_id, Status::ShuttingDown),
            );
        }
        if let Some(p) = self.parked.take() {
            self.settle(p.lane, |c| c.shutting_down += 1);
            self.answer(
                &p.queued.source,
                p.lane,
                ResponseHeader::new(p.queued.header.request_id, Status::ShuttingDown),
            );
        }
        if !self.in_flight.is_empty() {
            tracing::info!(
                requests = self.in_flight.len(),
                "waiting for the requests in progress to finish"
            );
        }
        while !self.in_flight.is_empty() {
            match done.recv() {
                Ok(ev) => self.on_engine_event(ev),
                Err(_) => {
                    tracing::error!("the engine stopped without finishing its requests");
                    break;
                }
            }
        }
        // Cut for their deadlines while stopping: not computed again.
        for (lane, q) in std::mem::take(&mut self.fallbacks) {
            self.settle(lane, |c| c.shutting_down += 1);
            self.answer(
                &q.source,
                lane,
                ResponseHeader::new(q.header.request_id, Status::ShuttingDown),
            );
        }
        // Whatever arrived meanwhile is answered, not computed.
        while let Ok(Some(active)) = self.server.receive() {
            let lane = LaneId::Client(active.origin());
            self.count(lane, |c| {
                c.received += 1;
                c.shutting_down += 1;
            });
            let id = active.user_header().request_id;
            self.answer(
                &Source::Request(active),
                lane,
                ResponseHeader::new(id, Status::ShuttingDown),
            );
        }
        engine.stop();
        self.trace_tick();
        self.publish_status();
        let totals = self.report().totals;
        tracing::info!(?totals, "stopped");
        totals
    }
}

/// Name and process of a client port, from the service's dynamic config.
fn lookup_client(
    service: &RequestResponseFactory<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    id: UniqueClientId,
) -> ClientEntry {
    let mut entry = ClientEntry {
        name: format!("client-{id}"),
        node: None,
        pid: None,
        connected: true,
        counters: Counters::default(),
    };
    service.dynamic_config().list_clients(|c| {
        if c.client_id == id {
            entry.name = c.client_name.as_str().to_owned();
            entry.node = Some(c.node_id);
            entry.pid = c
                .node_id
                .pid::<Svc>()
                .ok()
                .and_then(|p| u32::try_from(p.value()).ok());
            return CallbackProgression::Stop;
        }
        CallbackProgression::Continue
    });
    entry
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn the_preview_range_is_the_range_scaled_outwards_inside_the_preview() {
        let r = |min, max| DisparityRange { min, max };
        // 0..192 at 741 pixels, by 4: 0..48 of 186.
        assert_eq!(preview_range(r(0, 192), 4, 186), Some(r(0, 48)));
        // Rounded outwards.
        assert_eq!(preview_range(r(-7, 9), 4, 100), Some(r(-2, 3)));
        assert_eq!(preview_range(r(5, 6), 2, 100), Some(r(2, 3)));
        // Kept inside the preview: max ≤ width, min > −width.
        assert_eq!(preview_range(r(-60, 8), 4, 2), Some(r(-1, 2)));
        assert_eq!(preview_range(r(0, 8), 4, 2), Some(r(0, 2)));
        // Nothing left: the range lies beyond the preview's width.
        assert_eq!(preview_range(r(7, 8), 4, 1), None);
    }

    #[test]
    fn classical_plans_reserve_the_larger_pass() {
        let params = sgm_params(r(0, 64), SgmPaths::default());
        let plan = sgm::plan(256, 128, &params, None).unwrap();
        let small_params = sgm_params(r(0, 16), SgmPaths::default());
        let small = sgm::plan(64, 32, &small_params, None).unwrap();
        let job = JobPlan::Classical(ClassicalPlan {
            params,
            plan,
            preview: Some((4, small_params, small)),
            fallback: false,
        });
        assert_eq!(job.peak_bytes(), plan.peak_bytes.max(small.peak_bytes));
        assert_eq!(job.unit_count(), plan.units() + small.units());

        fn r(min: i32, max: i32) -> DisparityRange {
            DisparityRange { min, max }
        }
    }
}
