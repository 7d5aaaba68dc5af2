//! Connecting, loaning frames, submitting and waiting.

use std::cell::Cell;
use std::rc::Rc;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::pending_response::PendingResponse;
use iceoryx2::port::ReceiveError;
use iceoryx2::port::client::Client as ClientPort;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::request_mut::RequestMut;
use iceoryx2::service::port_factory::request_response::PortFactory as RequestResponseFactory;
use s2m2_schemas::{
    DEFAULT_IPC_PREFIX, DEFAULT_SERVICE_BASE, ENGINE_DAEMON_DEFAULT, Engine,
    ITERATIONS_SERVER_DEFAULT, MEMORY_BUDGET_DAEMON, Outputs, PAYLOAD_ALIGNMENT,
    PREVIEW_SCALE_AUTO, PixelFormat, RequestHeader, ResponseHeader, Status, TILING_AUTO,
    iceoryx2_config, monotonic_now_ns, request_event_service_name, request_service_name,
    response_event_service_name,
};

use crate::error::{ConnectError, SubmitError, WaitError};
use crate::result::{Answer, DepthResult, RawResponse, Relayed};
use crate::trace::{ClientTrace, ResultTrace};

pub(crate) type Svc = ipc::Service;
type RawPending = PendingResponse<Svc, [u8], RequestHeader, [u8], ResponseHeader>;
type RawRequest = RequestMut<Svc, [u8], RequestHeader, [u8], ResponseHeader>;

/// Longest single sleep while waiting: a response is found even if its
/// wake-up was lost (for instance when the daemon died between the two).
const MAX_SLEEP: Duration = Duration::from_millis(100);

/// Where the daemon is.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ClientOptions {
    /// Base of the service names (the daemon's `service_name`).
    pub service: String,
    /// iceoryx2 prefix (the daemon's `ipc_prefix`).
    pub ipc_prefix: String,
    /// Size of the first request segment; it grows (by powers of two) for
    /// larger frames.
    pub initial_request_bytes: usize,
    /// Add this client's slices to the traces `s2m2 trace` records
    /// (default: `S2M2_TRACE` set to anything but `0`). Costs nothing while
    /// nobody records.
    pub trace: bool,
}

impl Default for ClientOptions {
    /// `S2M2_SERVICE` and `S2M2_IPC_PREFIX` from the environment, else the defaults.
    fn default() -> Self {
        ClientOptions {
            service: std::env::var("S2M2_SERVICE")
                .unwrap_or_else(|_| DEFAULT_SERVICE_BASE.to_owned()),
            ipc_prefix: std::env::var("S2M2_IPC_PREFIX")
                .unwrap_or_else(|_| DEFAULT_IPC_PREFIX.to_owned()),
            initial_request_bytes: 4 << 20,
            trace: std::env::var_os("S2M2_TRACE").is_some_and(|v| !v.is_empty() && v != "0"),
        }
    }
}

/// Which engine a request asks for ([`SubmitOptions::engine`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum EngineChoice {
    /// The daemon's default: the S²M² network when it has a checkpoint,
    /// else the classical engine.
    #[default]
    Default,
    /// The S²M² network; refused (`engine-unavailable`) by a daemon without
    /// a checkpoint.
    S2m2,
    /// The classical engine (census + semi-global matching, on the CPU).
    Classical,
}

impl EngineChoice {
    /// The request header's `engine` byte.
    pub fn wire(self) -> u8 {
        match self {
            EngineChoice::Default => ENGINE_DAEMON_DEFAULT,
            EngineChoice::S2m2 => Engine::S2m2 as u8,
            EngineChoice::Classical => Engine::Classical as u8,
        }
    }

    /// `"default"`, `"s2m2"` or `"classical"`.
    pub fn name(self) -> &'static str {
        match self {
            EngineChoice::Default => "default",
            EngineChoice::S2m2 => Engine::S2m2.name(),
            EngineChoice::Classical => Engine::Classical.name(),
        }
    }
}

impl From<Engine> for EngineChoice {
    fn from(e: Engine) -> Self {
        match e {
            Engine::S2m2 => EngineChoice::S2m2,
            Engine::Classical => EngineChoice::Classical,
        }
    }
}

impl std::fmt::Display for EngineChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// An engine name that is not one of `default`, `s2m2` (or `network`),
/// `classical` (or `sgm`).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown engine {0:?}: expected default, s2m2 or classical")]
pub struct UnknownEngineName(pub String);

impl std::str::FromStr for EngineChoice {
    type Err = UnknownEngineName;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim().to_ascii_lowercase().as_str() {
            "default" | "auto" => Ok(EngineChoice::Default),
            "s2m2" | "network" => Ok(EngineChoice::S2m2),
            "classical" | "sgm" => Ok(EngineChoice::Classical),
            _ => Err(UnknownEngineName(s.to_owned())),
        }
    }
}

/// Per-request options.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SubmitOptions {
    /// Which planes to compute.
    pub outputs: Outputs,
    /// Refinement iterations 0..=3; `None` = the daemon's default.
    pub iterations: Option<u8>,
    /// Allow negative disparities.
    pub allow_negative: bool,
    /// Give up on the request if it has not started within this time.
    pub deadline: Option<Duration>,
    /// Capture time of the frame (`CLOCK_MONOTONIC` ns), 0 if unknown.
    pub capture_timestamp_ns: u64,
    /// Working-memory budget of this request in bytes, rounded up to whole
    /// MiB on the wire; `None` = the daemon's budget. It may not exceed the
    /// daemon's (`budget-above-limit`); below the frame's minimum the answer
    /// is [`WaitError::BudgetTooSmall`] with that minimum.
    pub memory_budget: Option<u64>,
    /// Also send an early coarse answer computed on the frame downscaled by
    /// 2 or 4 (`Some(0)`: the daemon's default, 4); `None` = no preview. See
    /// [`Pending::next`].
    pub preview: Option<u8>,
    /// Force this many bands (0 = the planner decides; at most 64).
    pub tiling: u32,
    /// The engine to compute with (default: the daemon's default).
    pub engine: EngineChoice,
    /// With a [`deadline`](Self::deadline): when the network cannot meet
    /// it, answer with the classical engine instead of `expired`
    /// ([`DepthResult::is_fallback`](crate::DepthResult::is_fallback)).
    pub fallback: bool,
    /// The classical engine's smallest disparity, pixels (may be negative).
    pub min_disparity: i32,
    /// The classical engine searches `min_disparity ≤ d < max_disparity`;
    /// 0 = the default (a quarter of the width rounded up to 16, at least
    /// `min_disparity + 16`, at most the width). Both must fit in 16 bits;
    /// a range that does not fit the frame is `bad-disparity-range`.
    pub max_disparity: i32,
    /// The id of a rig of the daemon's configuration (`[[rig]] id`, listed
    /// by `s2m2 status`), `None` = the pair is rectified and no depth is
    /// wanted. With a raw calibration the daemon rectifies the pair first
    /// ([`DepthResult::is_rectified`](crate::DepthResult::is_rectified));
    /// with any rig, [`Outputs::DEPTH`] in `outputs` asks for a depth plane.
    pub rig: Option<u16>,
}

impl Default for SubmitOptions {
    fn default() -> Self {
        SubmitOptions {
            outputs: Outputs::ALL,
            iterations: None,
            allow_negative: false,
            deadline: None,
            capture_timestamp_ns: 0,
            memory_budget: None,
            preview: None,
            tiling: u32::from(TILING_AUTO),
            engine: EngineChoice::Default,
            fallback: false,
            min_disparity: 0,
            max_disparity: 0,
            rig: None,
        }
    }
}

/// A header field that is narrower on the wire than in [`SubmitOptions`].
fn narrow<T: TryFrom<i64>>(option: &'static str, value: i64) -> Result<T, SubmitError> {
    T::try_from(value).map_err(|_| SubmitError::InvalidOption {
        option,
        detail: format!(
            "{value} does not fit the request header's {}-bit field",
            8 * std::mem::size_of::<T>()
        ),
    })
}

/// `memory_budget_mib` for a budget of `bytes`: whole MiB, rounded up.
pub(crate) fn budget_mib(bytes: Option<u64>) -> Result<u32, SubmitError> {
    let invalid = |detail: String| SubmitError::InvalidOption {
        option: "memory_budget",
        detail,
    };
    match bytes {
        None => Ok(MEMORY_BUDGET_DAEMON),
        Some(0) => Err(invalid(
            "a budget of 0 bytes (use None for the daemon's budget)".into(),
        )),
        Some(b) => u32::try_from(b.div_ceil(1 << 20)).map_err(|_| {
            invalid(format!(
                "{b} bytes is more than the {} MiB a request can ask for",
                u32::MAX
            ))
        }),
    }
}

/// Numbers the client ports of this process.
static PORT_COUNTER: AtomicU32 = AtomicU32::new(0);

/// A connection to the depth service. Not `Send` (iceoryx2 ports are bound
/// to their thread); open one per thread.
pub struct Client {
    node: Node<Svc>,
    service: RequestResponseFactory<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    port: ClientPort<Svc, [u8], RequestHeader, [u8], ResponseHeader>,
    notifier: Notifier<Svc>,
    listener: Listener<Svc>,
    name: String,
    service_name: String,
    next_request_id: Cell<u64>,
    trace: Option<Rc<ClientTrace>>,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("name", &self.name)
            .field("service", &self.service_name)
            .finish_non_exhaustive()
    }
}

pub(crate) fn dbg(e: impl std::fmt::Debug) -> String {
    format!("{e:?}")
}

/// A node in `prefix` that leaves SIGINT/SIGTERM to the application; on
/// error, what failed and why.
pub(crate) fn client_node(prefix: &str) -> Result<Node<Svc>, (&'static str, String)> {
    let config = iceoryx2_config(prefix).map_err(|e| ("configuration", e.to_string()))?;
    NodeBuilder::new()
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| {
            let detail = match foreign_owner_hint() {
                Some(hint) => format!("{} ({hint})", dbg(e)),
                None => dbg(e),
            };
            ("creating the node", detail)
        })
}

/// Why creating a node may have failed, where it can be seen: the host's
/// iceoryx2 folders (iceoryx2's default root, which the services keep)
/// belong to another user — whose daemon made them owner-only.
fn foreign_owner_hint() -> Option<String> {
    use iceoryx2::prelude::SemanticString;
    use std::os::unix::fs::MetadataExt;
    let me = std::fs::metadata("/proc/self").ok()?.uid();
    // iceoryx2's own directories, where its configuration puts them.
    let global = iceoryx2::config::Config::default().global;
    let text = |p: &[u8]| String::from_utf8_lossy(p).into_owned();
    [
        text(global.node_dir().as_bytes()),
        text(global.root_path().as_bytes()),
    ]
    .iter()
    .find_map(|dir| {
        let owner = std::fs::metadata(dir).ok()?.uid();
        (owner != me).then(|| {
            format!(
                "{dir} belongs to uid {owner}, this process runs as uid {me}: the daemon \
                     runs as another user, and only that user's processes can connect"
            )
        })
    })
}

impl Drop for Client {
    /// What this client recorded for a trace goes out before it leaves.
    fn drop(&mut self) {
        if let Some(t) = &self.trace {
            t.flush();
        }
    }
}

impl Client {
    /// Opens the daemon's services. Fails with [`ConnectError::NoDaemon`]
    /// when no daemon serves them.
    pub fn connect(options: &ClientOptions) -> Result<Client, ConnectError> {
        let service_name = request_service_name(&options.service);
        let ipc = |what| move |detail| ConnectError::Ipc { what, detail };
        let node = client_node(&options.ipc_prefix)
            .map_err(|(what, detail)| ConnectError::Ipc { what, detail })?;
        let no_daemon = || ConnectError::NoDaemon {
            service: service_name.clone(),
            prefix: options.ipc_prefix.clone(),
        };
        let name_of = |s: &str| {
            ServiceName::new(s)
                .map_err(dbg)
                .map_err(ipc("service name"))
        };
        let alignment = Alignment::new(PAYLOAD_ALIGNMENT).ok_or(ConnectError::Ipc {
            what: "alignment",
            detail: "not a power of two".into(),
        })?;
        let service = node
            .service_builder(&name_of(&service_name)?)
            .request_response::<[u8], [u8]>()
            .request_user_header::<RequestHeader>()
            .response_user_header::<ResponseHeader>()
            .request_payload_alignment(alignment)
            .response_payload_alignment(alignment)
            .open()
            .map_err(|e| {
                let detail = dbg(e);
                if detail.contains("DoesNotExist") {
                    no_daemon()
                } else if detail.contains("Incompatible") {
                    ConnectError::ProtocolMismatch {
                        service: service_name.clone(),
                        detail,
                    }
                } else {
                    ConnectError::Ipc {
                        what: "opening the service",
                        detail,
                    }
                }
            })?;
        if service.dynamic_config().number_of_servers() == 0 {
            return Err(no_daemon());
        }
        let name = format!(
            "c{}-{}",
            std::process::id(),
            PORT_COUNTER.fetch_add(1, Ordering::Relaxed)
        );
        let port_name = PortName::new(&name)
            .map_err(dbg)
            .map_err(ipc("port name"))?;
        let port = service
            .client_builder()
            .name(&port_name)
            .initial_max_slice_len(options.initial_request_bytes.max(1))
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .create()
            .map_err(|e| {
                let detail = dbg(e);
                if detail.contains("ExceedsMaxSupportedClients") {
                    ConnectError::TooManyClients {
                        service: service_name.clone(),
                    }
                } else {
                    ConnectError::Ipc {
                        what: "creating the client port",
                        detail,
                    }
                }
            })?;
        let open_event = |name: String| {
            node.service_builder(&name_of(&name)?)
                .event()
                .open()
                .map_err(|e| {
                    if dbg(e).contains("DoesNotExist") {
                        no_daemon()
                    } else {
                        ConnectError::Ipc {
                            what: "opening an event service",
                            detail: dbg(e),
                        }
                    }
                })
        };
        let notifier = open_event(request_event_service_name(&options.service))?
            .notifier_builder()
            .create()
            .map_err(dbg)
            .map_err(ipc("creating the notifier"))?;
        let listener = open_event(response_event_service_name(&options.service))?
            .listener_builder()
            .name(&port_name)
            .create()
            .map_err(dbg)
            .map_err(ipc("creating the listener"))?;
        let trace = if options.trace {
            ClientTrace::open(&node, &options.service, &format!("client {name}"))
        } else {
            None
        };
        Ok(Client {
            node,
            service,
            port,
            notifier,
            listener,
            name,
            service_name,
            next_request_id: Cell::new(1),
            trace,
        })
    }

    /// The client port's name (`c<pid>-<n>`), as the daemon's status shows it.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Whether a daemon serves the service right now (as far as iceoryx2
    /// knows; a crashed daemon counts until its resources are cleaned up).
    pub fn daemon_present(&self) -> bool {
        self.service.dynamic_config().number_of_servers() > 0
    }

    /// Blocks until the daemon signals a response to this client (for any
    /// request) or `timeout` passes; then poll [`Pending::try_receive`]. For
    /// callers with several requests in flight.
    pub fn wait_for_event(&self, timeout: Duration) -> Result<(), WaitError> {
        self.listener
            .timed_wait(|_| {}, timeout)
            .map(|_| ())
            .map_err(|e| WaitError::Ipc {
                what: "waiting for a response",
                detail: dbg(e),
            })
    }

    /// Removes what crashed processes (a daemon, say) left behind, so that a
    /// restarted daemon is reached. [`Pending::wait`] does this after a timeout.
    pub fn cleanup_dead(&self) {
        let _ = self.node.try_cleanup_dead_nodes();
    }

    fn next_id(&self) -> u64 {
        let id = self.next_request_id.get();
        self.next_request_id.set(id.wrapping_add(1));
        id
    }

    /// Loans a request of `payload_len` bytes (zeroed) with a default header
    /// and no geometry: the caller fills [`Frame::header_mut`] itself. For
    /// producers with their own layout (padded strides, images elsewhere).
    pub fn loan_custom(&self, payload_len: usize) -> Result<Frame<'_>, SubmitError> {
        if !self.daemon_present() {
            return Err(SubmitError::NoDaemon {
                service: self.service_name.clone(),
            });
        }
        let mut request = self.port.loan_slice(payload_len).map_err(|e| {
            let detail = dbg(e);
            if detail.contains("ExceedsMaxLoans") || detail.contains("ExceedsMaxActive") {
                SubmitError::TooManyInFlight
            } else {
                SubmitError::Ipc {
                    what: "loaning a request",
                    detail,
                }
            }
        })?;
        *request.user_header_mut() = RequestHeader {
            request_id: self.next_id(),
            ..RequestHeader::default()
        };
        Ok(Frame {
            client: self,
            request,
            left: 0..0,
            right: 0..0,
            loaned: Instant::now(),
        })
    }

    /// Loans a frame for two `width` × `height` images in `format`, rows
    /// packed, the right image starting at the next 64-byte boundary.
    pub fn loan_frame(
        &self,
        width: u32,
        height: u32,
        format: PixelFormat,
    ) -> Result<Frame<'_>, SubmitError> {
        let (stride, image, right, total) = packed_layout(width, height, format)?;
        let mut frame = self.loan_custom(total)?;
        set_geometry(frame.header_mut(), width, height, format, stride, right);
        frame.left = 0..image;
        frame.right = right..total;
        Ok(frame)
    }

    /// Copies two packed images into a new frame and submits it.
    pub fn submit_copy(
        &self,
        left: &[u8],
        right: &[u8],
        width: u32,
        height: u32,
        format: PixelFormat,
        options: &SubmitOptions,
    ) -> Result<Pending<'_>, SubmitError> {
        let expected = width as usize * height as usize * format.bytes_per_pixel() as usize;
        check_image_sizes(left, right, width, height, format, expected)?;
        let mut frame = self.loan_frame(width, height, format)?;
        let (l, r) = frame.images_mut();
        l.copy_from_slice(left);
        r.copy_from_slice(right);
        frame.submit(options)
    }
}

/// A loaned request in shared memory: write the pixels, then [`Frame::submit`].
#[derive(Debug)]
pub struct Frame<'c> {
    client: &'c Client,
    request: RawRequest,
    left: std::ops::Range<usize>,
    right: std::ops::Range<usize>,
    /// For the trace's `fill` slice.
    loaned: Instant,
}

impl<'c> Frame<'c> {
    /// Both images' bytes, in place in shared memory (empty for a
    /// [`Client::loan_custom`] frame: use [`Frame::payload_mut`]).
    pub fn images_mut(&mut self) -> (&mut [u8], &mut [u8]) {
        let (left, right) = (self.left.clone(), self.right.clone());
        let payload = self.request.payload_mut();
        let (head, tail) = payload.split_at_mut(right.start);
        (&mut head[left], &mut tail[..right.len()])
    }

    /// The whole request payload.
    pub fn payload_mut(&mut self) -> &mut [u8] {
        self.request.payload_mut()
    }

    /// The request header (geometry, options), for callers that lay out the
    /// payload themselves. Everything in it is checked by the daemon.
    pub fn header_mut(&mut self) -> &mut RequestHeader {
        self.request.user_header_mut()
    }

    /// The request id this frame will carry.
    pub fn request_id(&self) -> u64 {
        self.request.user_header().request_id
    }

    /// Start address and length of the payload (for checks that it lies in
    /// shared memory).
    pub fn payload_span(&self) -> (usize, usize) {
        let p = self.request.payload();
        (p.as_ptr() as usize, p.len())
    }

    /// Applies `options` and sends the frame, then wakes the daemon.
    pub fn submit(mut self, options: &SubmitOptions) -> Result<Pending<'c>, SubmitError> {
        apply_options(self.request.user_header_mut(), options)?;
        self.send()
    }

    /// Sends the frame with its header exactly as it is.
    pub fn send(self) -> Result<Pending<'c>, SubmitError> {
        let client = self.client;
        let request_id = self.request_id();
        let loaned = self.loaned;
        let sent_at = Instant::now();
        let inner = self.request.send().map_err(|e| {
            let detail = dbg(e);
            if detail.contains("ExceedsMaxActiveRequests") {
                SubmitError::TooManyInFlight
            } else {
                SubmitError::Ipc {
                    what: "sending the request",
                    detail,
                }
            }
        })?;
        if let Err(e) = client.notifier.notify() {
            tracing::debug!("waking the daemon failed: {e:?}");
        }
        let trace_flow = match &client.trace {
            Some(t) if t.active() => {
                let flow = s2m2_schemas::flow_id(&client.name, request_id);
                t.sent(flow, request_id, loaned, sent_at, Instant::now());
                flow
            }
            _ => 0,
        };
        Ok(Pending {
            client,
            inner,
            request_id,
            sent_at,
            finished: Cell::new(false),
            trace_flow,
        })
    }
}

/// Both packed images of a `submit_copy` must hold `expected` bytes.
pub(crate) fn check_image_sizes(
    left: &[u8],
    right: &[u8],
    width: u32,
    height: u32,
    format: PixelFormat,
    expected: usize,
) -> Result<(), SubmitError> {
    for (which, img) in [("left", left), ("right", right)] {
        if img.len() != expected {
            return Err(SubmitError::ImageSize {
                which,
                len: img.len(),
                width,
                height,
                format: format.name(),
                expected,
            });
        }
    }
    Ok(())
}

/// Writes `options` into a request header (a frame's geometry is left as
/// it is).
pub(crate) fn apply_options(
    h: &mut RequestHeader,
    options: &SubmitOptions,
) -> Result<(), SubmitError> {
    let memory_budget_mib = budget_mib(options.memory_budget)?;
    let tiling: u8 = narrow("tiling", i64::from(options.tiling))?;
    let min_disparity: i16 = narrow("min_disparity", i64::from(options.min_disparity))?;
    let max_disparity: i16 = narrow("max_disparity", i64::from(options.max_disparity))?;
    h.memory_budget_mib = memory_budget_mib;
    h.preview = u8::from(options.preview.is_some());
    h.preview_scale = options.preview.unwrap_or(PREVIEW_SCALE_AUTO);
    h.tiling = tiling;
    h.engine = options.engine.wire();
    h.fallback = u8::from(options.fallback);
    h.min_disparity = min_disparity;
    h.max_disparity = max_disparity;
    h.outputs = options.outputs.bits();
    h.rig = options.rig.unwrap_or(0);
    h.refinement_iterations = options.iterations.unwrap_or(ITERATIONS_SERVER_DEFAULT);
    h.allow_negative_disparity = u8::from(options.allow_negative);
    h.capture_timestamp_ns = options.capture_timestamp_ns;
    h.deadline_ns = options.deadline.map_or(0, |d| {
        monotonic_now_ns().saturating_add(u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
    });
    Ok(())
}

/// The packed layout of two `width` × `height` images in `format`: the
/// row stride, each image's bytes, where the right image starts (the next
/// 64-byte boundary) and the payload's length.
pub(crate) fn packed_layout(
    width: u32,
    height: u32,
    format: PixelFormat,
) -> Result<(u32, usize, usize, usize), SubmitError> {
    let invalid = || SubmitError::InvalidFrame(format!("{width}x{height} {format}"));
    if width == 0 || height == 0 {
        return Err(invalid());
    }
    let stride = (width as usize)
        .checked_mul(format.bytes_per_pixel() as usize)
        .ok_or_else(invalid)?;
    let image = stride.checked_mul(height as usize).ok_or_else(invalid)?;
    let right = image
        .checked_next_multiple_of(PAYLOAD_ALIGNMENT)
        .ok_or_else(invalid)?;
    let total = right.checked_add(image).ok_or_else(invalid)?;
    let stride = u32::try_from(stride).map_err(|_| invalid())?;
    Ok((stride, image, right, total))
}

/// Sets a header's geometry for [`packed_layout`].
pub(crate) fn set_geometry(
    h: &mut RequestHeader,
    width: u32,
    height: u32,
    format: PixelFormat,
    stride: u32,
    right: usize,
) {
    h.width = width;
    h.height = height;
    h.row_stride = stride;
    h.pixel_format = format as u16;
    h.left_offset = 0;
    h.right_offset = right as u64;
}

/// A submitted request. Dropping it abandons the request (the daemon skips
/// it if it has not started).
///
/// A request asked for with a preview gets two answers, in this order: the
/// preview, then the final answer. [`Pending::next`] returns each;
/// [`Pending::wait`] and [`Pending::try_receive`] return the final one and
/// drop the preview.
#[derive(Debug)]
pub struct Pending<'c> {
    client: &'c Client,
    inner: RawPending,
    request_id: u64,
    sent_at: Instant,
    /// The final answer (or a final error) has been returned.
    finished: Cell<bool>,
    /// The request's trace flow (0: not traced).
    trace_flow: u64,
}

impl Pending<'_> {
    /// The request id.
    pub fn request_id(&self) -> u64 {
        self.request_id
    }

    /// Whether the daemon still holds the request (false once it stopped,
    /// crashed or finished with it).
    pub fn is_connected(&self) -> bool {
        self.inner.is_connected()
    }

    /// The next response as it came, marking the request finished on
    /// anything but a preview.
    fn receive_raw(&self) -> Result<Option<RawResponse>, WaitError> {
        if self.finished.get() {
            return Err(WaitError::Finished {
                request_id: self.request_id,
            });
        }
        let response = match self.inner.receive() {
            Ok(Some(r)) => r,
            Ok(None) => return Ok(None),
            Err(ReceiveError::ExceedsMaxBorrows) => {
                return Err(WaitError::ResponseHeld {
                    request_id: self.request_id,
                });
            }
            Err(e) => {
                return Err(WaitError::Ipc {
                    what: "receiving the response",
                    detail: dbg(e),
                });
            }
        };
        // Anything but a preview ends the request, an error included.
        self.finished
            .set(response.user_header().status != Status::Preview as u32);
        Ok(Some(response))
    }

    /// The next answer if it is there, without waiting: a preview or the
    /// final answer. After the final answer: [`WaitError::Finished`].
    pub fn try_next(&self) -> Result<Option<Answer>, WaitError> {
        let Some(response) = self.receive_raw()? else {
            return Ok(None);
        };
        let preview = response.user_header().status == Status::Preview as u32;
        let request = self.inner.user_header();
        let received = Instant::now();
        let traced = self.client.trace.as_ref().filter(|_| self.trace_flow != 0);
        let trace_of = |out: &Rc<ClientTrace>| ResultTrace {
            out: Rc::clone(out),
            flow: self.trace_flow,
            request_id: self.request_id,
            preview,
            sent: Some(self.sent_at),
            received,
        };
        let checked = DepthResult::new(
            response,
            self.sent_at.elapsed(),
            (request.width, request.height),
        );
        let mut result = match (checked, traced) {
            (Ok(r), _) => r,
            (Err(e), Some(out)) => {
                // A refusal (expired, dropped, …) is read at once: the
                // request's flow ends here all the same.
                out.read(&trace_of(out), Instant::now());
                return Err(e);
            }
            (Err(e), None) => return Err(e),
        };
        if let Some(out) = traced {
            result.set_trace(trace_of(out));
        }
        Ok(Some(if preview {
            Answer::Preview(result)
        } else {
            Answer::Final(result)
        }))
    }

    /// The next response exactly as the daemon sent it, whatever its
    /// status, unchecked: for relays that pass answers on (the bridge
    /// across hosts), whose receivers check them. After the final
    /// response: [`WaitError::Finished`].
    pub fn try_next_relayed(&self) -> Result<Option<Relayed>, WaitError> {
        Ok(self.receive_raw()?.map(Relayed::response))
    }

    /// Waits up to `timeout` for [`Pending::try_next_relayed`].
    pub fn next_relayed(&self, timeout: Duration) -> Result<Relayed, WaitError> {
        self.wait_for(timeout, || self.try_next_relayed())
    }

    /// Waits up to `timeout` for the next answer: the preview, if one was
    /// asked for and has not been returned yet, else the final answer. Final
    /// answers other than `ok` are errors, as with [`Pending::wait`]; after
    /// the final answer, [`WaitError::Finished`].
    ///
    /// A preview borrows the daemon's response memory while it lives. The
    /// daemon lends two responses per request, so it may be held while the
    /// final answer is received; a service that lends one makes this fail
    /// with [`WaitError::ResponseHeld`] until the preview is dropped.
    pub fn next(&self, timeout: Duration) -> Result<Answer, WaitError> {
        self.wait_for(timeout, || self.try_next())
    }

    /// Polls `poll` until it gives something, sleeping on the client's
    /// wake-ups in between, for up to `timeout`.
    fn wait_for<T>(
        &self,
        timeout: Duration,
        mut poll: impl FnMut() -> Result<Option<T>, WaitError>,
    ) -> Result<T, WaitError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(a) = poll()? {
                return Ok(a);
            }
            if !self.inner.is_connected() {
                // The daemon let go of the request: a response sent just before
                // is still in the buffer; otherwise it is gone for good.
                if let Some(a) = poll()? {
                    return Ok(a);
                }
                let _ = self.client.node.try_cleanup_dead_nodes();
                return Err(WaitError::Disconnected);
            }
            let now = Instant::now();
            if now >= deadline {
                let _ = self.client.node.try_cleanup_dead_nodes();
                return Err(WaitError::Timeout(timeout));
            }
            let sleep = (deadline - now).min(MAX_SLEEP);
            if let Err(e) = self.client.listener.timed_wait(|_| {}, sleep) {
                return Err(WaitError::Ipc {
                    what: "waiting for the response",
                    detail: dbg(e),
                });
            }
        }
    }

    /// The final answer if it is there, without waiting; a preview that has
    /// arrived is dropped.
    pub fn try_receive(&self) -> Result<Option<DepthResult>, WaitError> {
        loop {
            match self.try_next()? {
                None => return Ok(None),
                Some(Answer::Preview(_)) => continue,
                Some(Answer::Final(r)) => return Ok(Some(r)),
            }
        }
    }

    /// Waits up to `timeout` for the final answer, dropping a preview on
    /// the way. Answers other than `ok` are [`WaitError::Rejected`] with the
    /// status and reason ([`WaitError::BudgetTooSmall`] with the minimum for
    /// a budget too small). After a timeout the client removes what a crashed
    /// daemon left, so that the next request reaches a restarted one.
    pub fn wait(&self, timeout: Duration) -> Result<DepthResult, WaitError> {
        wait_final(timeout, |left| self.next(left))
    }
}

/// The final answer of `next` within `timeout`, previews dropped on the way
/// (the timeout reported is the whole one).
pub(crate) fn wait_final(
    timeout: Duration,
    mut next: impl FnMut(Duration) -> Result<Answer, WaitError>,
) -> Result<DepthResult, WaitError> {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        match next(left) {
            Ok(Answer::Preview(_)) => continue,
            Ok(Answer::Final(r)) => return Ok(r),
            Err(WaitError::Timeout(_)) => return Err(WaitError::Timeout(timeout)),
            Err(e) => return Err(e),
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn budgets_round_up_to_whole_mib() {
        assert_eq!(budget_mib(None).unwrap(), MEMORY_BUDGET_DAEMON);
        assert_eq!(budget_mib(Some(1)).unwrap(), 1);
        assert_eq!(budget_mib(Some(1 << 20)).unwrap(), 1);
        assert_eq!(budget_mib(Some((1 << 20) + 1)).unwrap(), 2);
        assert_eq!(budget_mib(Some(3 << 30)).unwrap(), 3072);
        assert_eq!(
            budget_mib(Some(u64::from(u32::MAX) << 20)).unwrap(),
            u32::MAX
        );
        for bad in [0, (u64::from(u32::MAX) << 20) + 1, u64::MAX] {
            let e = budget_mib(Some(bad)).unwrap_err();
            assert!(
                matches!(
                    e,
                    SubmitError::InvalidOption {
                        option: "memory_budget",
                        ..
                    }
                ),
                "{bad}: {e}"
            );
        }
    }

    #[test]
    fn default_options_ask_for_nothing_new() {
        let o = SubmitOptions::default();
        assert_eq!((o.memory_budget, o.preview, o.tiling), (None, None, 0));
        assert_eq!(
            (o.engine, o.fallback, o.min_disparity, o.max_disparity),
            (EngineChoice::Default, false, 0, 0)
        );
        assert_eq!(o.engine.wire(), 0);
    }

    #[test]
    fn engine_names_and_codes() {
        for (name, e, wire) in [
            ("default", EngineChoice::Default, 0),
            ("s2m2", EngineChoice::S2m2, 1),
            ("classical", EngineChoice::Classical, 2),
        ] {
            assert_eq!(name.parse::<EngineChoice>(), Ok(e));
            assert_eq!(e.to_string(), name);
            assert_eq!(e.wire(), wire);
        }
        assert_eq!("SGM".parse::<EngineChoice>(), Ok(EngineChoice::Classical));
        assert_eq!("network".parse::<EngineChoice>(), Ok(EngineChoice::S2m2));
        assert!("census".parse::<EngineChoice>().is_err());
        assert_eq!(
            EngineChoice::from(Engine::Classical),
            EngineChoice::Classical
        );
    }

    #[test]
    fn narrow_fields_refuse_what_does_not_fit() {
        assert_eq!(narrow::<i16>("min_disparity", -32768).unwrap(), i16::MIN);
        assert_eq!(narrow::<u8>("tiling", 64).unwrap(), 64);
        let e = narrow::<i16>("max_disparity", 40_000).unwrap_err();
        assert!(
            matches!(
                e,
                SubmitError::InvalidOption {
                    option: "max_disparity",
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("40000"), "{e}");
        assert!(narrow::<u8>("tiling", 256).is_err());
    }
}
