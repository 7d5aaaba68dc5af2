//! The engine: it owns the model (when the daemon has a checkpoint) and
//! computes requests unit by unit — with the S²M² network or the classical
//! engine (`s2m2_core::sgm`, always on the CPU) — reading each request's
//! pixels in place from shared memory and writing the planes straight into
//! the loaned responses.
//!
//! The IPC thread keeps every iceoryx2 object (ports are `!Send`) and hands
//! the engine only [`Job`]s: raw views of the shared-memory payloads, which
//! stay mapped while the IPC thread holds the request and the loans. Each
//! job runs on a thread of its own; the [`UnitScheduler`] lets one of them
//! compute at a time and switches between them at work-unit boundaries.
//! Previews and finished jobs go back as [`EngineEvent`]s over a channel,
//! with a wake-up through the request event service.

use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam::channel::{Receiver, Sender};
use iceoryx2::prelude::*;
use s2m2_core::backend::{Backend, BackendError, DeviceSpan};
use s2m2_core::depth::rectify::{RemapTable, RemappedImage};
use s2m2_core::input::downscale;
use s2m2_core::network::band::UnitGate;
use s2m2_core::sgm::{self, SgmParams, SgmPlan};
use s2m2_core::{ImageView, InferOptions, Model, OutputPlanes, PixelOrder};
use s2m2_schemas::recorder::{self as trace, FlowPoint};
use s2m2_schemas::{FrameLayout, PixelFormat, Plane, ResponseLayout, STAGE_COUNT, Stage};

use crate::rigs::Rig;
use crate::units::{Cut, UnitScheduler};

/// Event id the worker notifies the request event service with.
pub const ENGINE_EVENT_ID: usize = 2;

/// Read-only view of a request payload in shared memory.
#[derive(Debug, Clone, Copy)]
pub struct SharedInput {
    ptr: *const u8,
    len: usize,
}

/// Writable view of a loaned response payload in shared memory (possibly
/// uninitialised; the worker initialises every byte).
#[derive(Debug, Clone, Copy)]
pub struct SharedOutput {
    ptr: *mut u8,
    len: usize,
}

impl SharedInput {
    /// # Safety
    /// The slice must stay valid and unmodified until the job's [`Done`] has
    /// been received.
    pub unsafe fn new(payload: &[u8]) -> Self {
        SharedInput {
            ptr: payload.as_ptr(),
            len: payload.len(),
        }
    }

    /// Start address (for the zero-copy log line).
    pub fn addr(&self) -> usize {
        self.ptr as usize
    }
}

impl SharedOutput {
    /// # Safety
    /// The memory must stay valid, and must not be touched by anyone else,
    /// until the job's [`Done`] has been received.
    pub unsafe fn new(payload: &mut [core::mem::MaybeUninit<u8>]) -> Self {
        SharedOutput {
            ptr: payload.as_mut_ptr().cast(),
            len: payload.len(),
        }
    }

    /// Start address (for the zero-copy log line).
    pub fn addr(&self) -> usize {
        self.ptr as usize
    }
}

/// One pass of a job: where its planes go and how it runs.
#[derive(Debug)]
pub struct PassJob {
    pub output: SharedOutput,
    /// Where the planes go in the response payload.
    pub layout: ResponseLayout,
    /// Which engine computes it, with its settings.
    pub engine: PassEngine,
}

/// The engine of one pass and its plan.
#[derive(Debug, Clone)]
pub enum PassEngine {
    /// The S²M² network.
    Network {
        /// Executor settings (the plan's) and iterations.
        options: InferOptions,
        /// Predicted GFLOP of each of the pass's work units (the plan's).
        unit_gflop: Vec<f64>,
    },
    /// The classical engine, with its parameters and its strip plan.
    Classical { params: SgmParams, plan: SgmPlan },
}

impl PassEngine {
    /// The predicted cost of each work unit, GFLOP of the network planner's
    /// count: 0 for the classical engine, whose units therefore neither feed
    /// the measured speed of the network nor count in deadline predictions.
    pub fn unit_gflop(&self) -> Vec<f64> {
        match self {
            PassEngine::Network { unit_gflop, .. } => unit_gflop.clone(),
            PassEngine::Classical { plan, .. } => vec![0.0; plan.units()],
        }
    }
}

/// The response's `Stage` slot of each classical stage: the census in
/// `features`, the aggregation (with the selection and the left-right
/// check) in `global_matching`, the post-processing in `global_refinement`.
pub const CLASSICAL_STAGE_SLOTS: [(&str, Stage); 3] = [
    ("census", Stage::Features),
    ("aggregate", Stage::GlobalMatching),
    ("refine", Stage::GlobalRefinement),
];

/// One request for the engine: the full pass, and optionally a preview pass
/// on the pair downscaled by `preview.0`, answered first.
#[derive(Debug)]
pub struct Job {
    /// Chosen by the IPC thread, echoed in every event of the job.
    pub token: u64,
    /// The client's lane (fair share is per lane).
    pub lane: u64,
    /// `CLOCK_MONOTONIC` deadline the unit scheduler cuts the job by, 0 =
    /// none (classical jobs: they are judged only before they start).
    pub deadline_ns: u64,
    pub input: SharedInput,
    /// The validated geometry of the request.
    pub frame: FrameLayout,
    pub preview: Option<(usize, PassJob)>,
    pub full: PassJob,
    /// Set while the daemon records a trace: the job's units become slices.
    pub trace: Option<JobTrace>,
    /// The rig the request names: its pair is rectified first when the
    /// rig's calibration is a raw one, and depth planes come from its
    /// geometry.
    pub rig: Option<Arc<Rig>>,
}

/// What a traced job's unit slices say about it.
#[derive(Debug, Clone)]
pub struct JobTrace {
    pub request_id: u64,
    /// The request's flow id ([`s2m2_schemas::flow_id`]).
    pub flow: u64,
    /// The client port's name (or `stream/{name}`).
    pub client: String,
    pub engine: &'static str,
    pub backend: &'static str,
    pub device: String,
}

// SAFETY: the pointers refer to shared-memory mappings that the IPC thread
// keeps alive and leaves untouched until it has received the job's `Done`
// (see `SharedInput::new` / `SharedOutput::new`); the job's thread is the
// only writer of the outputs meanwhile.
unsafe impl Send for Job {}

/// Nanoseconds spent in each part of one pass.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineTimes {
    /// Input conversion and padding (the "upload" to the CPU backend's tensors).
    pub upload_ns: u64,
    /// Network stages in [`Stage`] slot order: engine time only, without
    /// the time the request was suspended while others ran.
    pub stages_ns: [u64; STAGE_COUNT],
    /// Cropping the planes into the response, including initialising it.
    pub download_ns: u64,
    /// Time suspended between units while other requests held the engine.
    pub suspended_ns: u64,
    /// Work units run.
    pub units: u32,
}

/// Why a job failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EngineFailure {
    /// The engine reported an error.
    Failed(String),
    /// The scheduler stopped it between units.
    Cut(Cut),
}

impl fmt::Display for EngineFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            EngineFailure::Failed(e) => f.write_str(e),
            EngineFailure::Cut(c) => write!(f, "stopped between work units: {}", c.as_str()),
        }
    }
}

/// What the engine tells the IPC thread.
#[derive(Debug)]
pub enum EngineEvent {
    /// The preview pass of a job is written (or failed); the full pass goes on.
    Preview {
        token: u64,
        result: Result<EngineTimes, EngineFailure>,
    },
    /// The job is finished; its payloads may be sent or dropped.
    Done(Done),
}

/// A finished job.
#[derive(Debug)]
pub struct Done {
    pub token: u64,
    /// When its thread started and finished it.
    pub started: Instant,
    pub finished: Instant,
    pub result: Result<EngineTimes, EngineFailure>,
}

/// The engine has stopped and takes no more jobs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the engine worker has stopped")]
pub struct EngineStopped;

/// How the engine runs its jobs, beyond the model.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct EngineOptions {
    /// Skip both engines and answer zero planes (for measuring the
    /// shared-memory transport on its own, `s2m2 bench`).
    pub transport_only: bool,
    /// Testing aid (`s2m2d --test-hold-dir`): a job that has the engine
    /// waits, before it computes anything, while the file
    /// [`HOLD_FILE_NAME`] exists in this folder. Tests use it to keep the
    /// engine busy for exactly as long as they need, instead of relying on
    /// a frame taking long enough. A request cut while it waits (its client
    /// gone) stops waiting and is answered as cut.
    pub test_hold_dir: Option<PathBuf>,
}

/// The file in [`EngineOptions::test_hold_dir`] whose presence holds the engine.
pub const HOLD_FILE_NAME: &str = "hold";

/// How often a held job looks for the hold file and for a cut.
const HOLD_POLL: Duration = Duration::from_millis(2);

/// Waits while `dir`'s hold file exists; `Err` when `token` is cut meanwhile.
fn wait_for_hold(dir: &Path, scheduler: &UnitScheduler, token: u64) -> Result<(), Cut> {
    let file = dir.join(HOLD_FILE_NAME);
    let mut said = false;
    while file.exists() {
        if let Some(cut) = scheduler.cut_of(token) {
            return Err(cut);
        }
        if !said {
            tracing::debug!(token, file = %file.display(), "test hold: waiting for the file to go");
            said = true;
        }
        std::thread::sleep(HOLD_POLL);
    }
    Ok(())
}

/// The engine's dispatcher thread: it starts a thread per job, whose units
/// the [`UnitScheduler`] interleaves, and relays their events to the IPC
/// thread (waking it through the request event service).
#[derive(Debug)]
pub struct EngineWorker {
    jobs: Option<Sender<Job>>,
    thread: Option<JoinHandle<()>>,
    scheduler: Arc<UnitScheduler>,
}

/// Why the worker could not start.
#[derive(Debug, thiserror::Error)]
pub enum EngineStartError {
    #[error("cannot start the engine thread: {0}")]
    Spawn(std::io::Error),
    #[error("engine thread cannot open the wake-up event service: {0}")]
    Wakeup(String),
}

impl EngineWorker {
    /// Starts the engine with `model` (`None`: no checkpoint, classical
    /// jobs only; a network job then fails). It wakes the IPC thread by
    /// notifying `wake_service` (the request event service) under
    /// `ipc_config`. `options` says how jobs run (see [`EngineOptions`]).
    pub fn start<B: Backend + Send + Sync + 'static>(
        model: Option<Model<B>>,
        options: EngineOptions,
        scheduler: Arc<UnitScheduler>,
        ipc_config: iceoryx2::config::Config,
        wake_service: ServiceName,
        events: Sender<EngineEvent>,
    ) -> Result<EngineWorker, EngineStartError>
    where
        Model<B>: Send + Sync,
    {
        let (jobs_tx, jobs_rx) = crossbeam::channel::unbounded::<Job>();
        let (ready_tx, ready_rx) = crossbeam::channel::bounded::<Result<(), String>>(1);
        let model = Arc::new(model);
        let sched = Arc::clone(&scheduler);
        let thread = std::thread::Builder::new()
            .name("s2m2d-engine".into())
            .spawn(move || {
                dispatcher(
                    model,
                    options,
                    sched,
                    ipc_config,
                    wake_service,
                    jobs_rx,
                    events,
                    ready_tx,
                )
            })
            .map_err(EngineStartError::Spawn)?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(EngineWorker {
                jobs: Some(jobs_tx),
                thread: Some(thread),
                scheduler,
            }),
            Ok(Err(e)) => Err(EngineStartError::Wakeup(e)),
            Err(_) => Err(EngineStartError::Wakeup(
                "the engine thread ended while starting".into(),
            )),
        }
    }

    /// Hands a job to the engine. Fails, dropping the job, if it has stopped.
    pub fn submit(&self, job: Job) -> Result<(), EngineStopped> {
        match &self.jobs {
            Some(tx) => tx.send(job).map_err(|_| EngineStopped),
            None => Err(EngineStopped),
        }
    }

    /// The unit scheduler the jobs run under.
    pub fn scheduler(&self) -> &Arc<UnitScheduler> {
        &self.scheduler
    }

    /// Stops taking jobs, waits for those in progress, and stops.
    pub fn stop(mut self) {
        self.shutdown();
    }

    fn shutdown(&mut self) {
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for EngineWorker {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[allow(clippy::too_many_arguments)]
fn dispatcher<B: Backend + Send + Sync + 'static>(
    model: Arc<Option<Model<B>>>,
    options: EngineOptions,
    scheduler: Arc<UnitScheduler>,
    ipc_config: iceoryx2::config::Config,
    wake_service: ServiceName,
    jobs: Receiver<Job>,
    events: Sender<EngineEvent>,
    ready: Sender<Result<(), String>>,
) where
    Model<B>: Send + Sync,
{
    let notifier = match open_wakeup(&ipc_config, &wake_service) {
        Ok(n) => n,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let _ = ready.send(Ok(()));
    let (_node, notifier) = notifier;
    let options = Arc::new(options);
    let (relay_tx, relay_rx) = crossbeam::channel::unbounded::<EngineEvent>();
    let mut threads: Vec<JoinHandle<()>> = Vec::new();
    // Jobs started whose `Done` has not been relayed yet.
    let mut open = 0usize;
    let mut jobs_open = true;
    // Blocks on the two channels: an idle engine uses no CPU.
    while jobs_open || open > 0 {
        threads.retain(|t| !t.is_finished());
        crossbeam::channel::select! {
            recv(jobs) -> job => match job {
                Ok(job) => {
                    let (m, s, tx) = (Arc::clone(&model), Arc::clone(&scheduler), relay_tx.clone());
                    let o = Arc::clone(&options);
                    let token = job.token;
                    let spawned = std::thread::Builder::new()
                        .name(format!("s2m2d-job-{token}"))
                        .spawn(move || {
                            // A panic must still hand the engine on and answer.
                            let run = std::panic::AssertUnwindSafe(|| {
                                run_job(m.as_ref().as_ref(), &s, job, &o, &tx)
                            });
                            if std::panic::catch_unwind(run).is_err() {
                                s.release(token);
                                let now = Instant::now();
                                let _ = tx.send(EngineEvent::Done(Done {
                                    token,
                                    started: now,
                                    finished: now,
                                    result: Err(EngineFailure::Failed("the engine panicked".into())),
                                }));
                            }
                        });
                    match spawned {
                        Ok(t) => {
                            threads.push(t);
                            open += 1;
                        }
                        Err(e) => {
                            tracing::error!("cannot start a job thread: {e}");
                            let now = Instant::now();
                            forward(&events, &notifier, EngineEvent::Done(Done {
                                token,
                                started: now,
                                finished: now,
                                result: Err(EngineFailure::Failed(format!("cannot start a job thread: {e}"))),
                            }));
                        }
                    }
                }
                Err(_) => jobs_open = false,
            },
            recv(relay_rx) -> ev => {
                if let Ok(ev) = ev {
                    if matches!(ev, EngineEvent::Done(_)) {
                        open = open.saturating_sub(1);
                    }
                    forward(&events, &notifier, ev);
                }
            },
        }
    }
    for t in threads {
        let _ = t.join();
    }
}

fn forward(
    events: &Sender<EngineEvent>,
    notifier: &iceoryx2::port::notifier::Notifier<ipc::Service>,
    ev: EngineEvent,
) {
    if events.send(ev).is_err() {
        return;
    }
    if let Err(e) = notifier.notify_with_custom_event_id(EventId::new(ENGINE_EVENT_ID)) {
        tracing::error!("engine cannot wake the IPC thread: {e:?}");
    }
}

/// The gate of one job: accounts each unit's engine time to its stage and
/// hands the engine over between units.
struct JobGate<'a> {
    scheduler: &'a UnitScheduler,
    token: u64,
    trace: Option<&'a JobTrace>,
    clock: Mutex<GateClock>,
    /// Waits for the device at each unit's end (with preemption): the
    /// unit's time is then the device's, and a request switched to starts
    /// on an idle device instead of behind queued work of this one.
    device: &'a (dyn Fn() -> Result<(), BackendError> + Sync),
}

#[derive(Debug)]
struct GateClock {
    unit_started: Instant,
    suspended: Duration,
    stages_ns: [u64; STAGE_COUNT],
    units: u32,
    cut: Option<Cut>,
    /// Which pass runs (for the trace), and the units of each stage so far
    /// in it: a unit's index in its stage is its band.
    pass: &'static str,
    stage_units: Vec<(&'static str, u32)>,
}

impl GateClock {
    fn new() -> Self {
        Self {
            unit_started: Instant::now(),
            suspended: Duration::ZERO,
            stages_ns: [0; STAGE_COUNT],
            units: 0,
            cut: None,
            pass: "full",
            stage_units: Vec::new(),
        }
    }
}

impl JobGate<'_> {
    fn lock(&self) -> std::sync::MutexGuard<'_, GateClock> {
        self.clock.lock().unwrap_or_else(|p| p.into_inner())
    }
    /// Starts a pass: fresh stage times, the clock from now.
    fn begin_pass(&self, pass: &'static str) {
        let mut c = self.lock();
        c.stages_ns = [0; STAGE_COUNT];
        c.pass = pass;
        c.stage_units.clear();
        c.units = 0;
        c.suspended = Duration::ZERO;
        c.unit_started = Instant::now();
    }
}

/// The timing slot of a unit of `name`: a network stage by its own name, a
/// classical one by [`CLASSICAL_STAGE_SLOTS`].
fn stage_slot(name: &str) -> Option<usize> {
    CLASSICAL_STAGE_SLOTS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, s)| *s)
        .or_else(|| Stage::ALL.iter().copied().find(|s| s.name() == name))
        .map(Stage::index)
}

impl UnitGate for JobGate<'_> {
    fn unit_done(&self, stage: &'static str) -> Result<(), BackendError> {
        if self.scheduler.preemption() {
            (self.device)()?;
        }
        let spent = {
            let mut c = self.lock();
            let now = Instant::now();
            let spent = now - c.unit_started;
            if let Some(i) = stage_slot(stage) {
                c.stages_ns[i] += ns(spent);
            }
            c.units += 1;
            if let Some(t) = self.trace {
                trace_unit(t, &mut c, stage, now);
            }
            spent
        };
        let turn = self.scheduler.unit_done(self.token, spent);
        let mut c = self.lock();
        let now = Instant::now();
        // Whatever passed since the unit ended was spent waiting for a turn.
        let ended = c.unit_started + spent;
        c.suspended += now.saturating_duration_since(ended);
        c.unit_started = now;
        match turn {
            Ok(()) => Ok(()),
            Err(cut) => {
                c.cut = Some(cut);
                Err(BackendError::Device(format!(
                    "stopped between work units: {}",
                    cut.as_str()
                )))
            }
        }
    }

    fn device_spans(&self, spans: &[DeviceSpan]) {
        if let Some(t) = self.trace {
            let pass = self.lock().pass;
            trace_device(t, pass, spans);
        }
    }
}

/// A unit's slice on the engine track, the request's flow through it.
fn trace_unit(t: &JobTrace, c: &mut GateClock, stage: &'static str, end: Instant) {
    let band = match c.stage_units.iter_mut().find(|(s, _)| *s == stage) {
        Some((_, n)) => {
            *n += 1;
            *n - 1
        }
        None => {
            c.stage_units.push((stage, 1));
            0
        }
    };
    let track = trace::track("engine");
    let start = c.unit_started;
    trace::slice(track, stage, start, end, |a| {
        a.insert("request_id".into(), t.request_id.into());
        a.insert("client".into(), t.client.clone().into());
        a.insert("pass".into(), c.pass.into());
        a.insert("unit".into(), (c.units - 1).into());
        a.insert("band".into(), band.into());
        a.insert("engine".into(), t.engine.into());
        a.insert("backend".into(), t.backend.into());
        a.insert("device".into(), t.device.clone().into());
    });
    trace::flow(track, t.flow, FlowPoint::Step, start);
}

/// The pass's stages as the device ran them, on the device's own track
/// (GPU timestamps; only a pass that ran alone on the device has them).
fn trace_device(t: &JobTrace, pass: &'static str, spans: &[DeviceSpan]) {
    let track = trace::track(&format!("device: {}", t.device));
    for s in spans {
        trace::slice(track, s.stage, s.start, s.end, |a| {
            a.insert("request_id".into(), t.request_id.into());
            a.insert("client".into(), t.client.clone().into());
            a.insert("pass".into(), pass.into());
            a.insert("clock".into(), "gpu timestamps".into());
        });
    }
    if let Some(first) = spans.first() {
        trace::flow(track, t.flow, FlowPoint::Step, first.start);
    }
}

fn ns(d: Duration) -> u64 {
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

/// One job on its own thread: waits for the engine, runs the preview pass
/// (answered at once) and the full pass, unit by unit.
fn run_job<B: Backend>(
    model: Option<&Model<B>>,
    scheduler: &UnitScheduler,
    job: Job,
    options: &EngineOptions,
    events: &Sender<EngineEvent>,
) {
    let transport_only = options.transport_only;
    let token = job.token;
    let started = Instant::now();
    let mut units: Vec<f64> = job
        .preview
        .as_ref()
        .map(|(_, p)| p.engine.unit_gflop())
        .unwrap_or_default();
    units.extend(job.full.engine.unit_gflop());
    scheduler.register(token, job.lane, job.deadline_ns, units);
    let device = || model.map_or(Ok(()), |m| m.backend().synchronize());
    let gate = JobGate {
        scheduler,
        token,
        trace: job.trace.as_ref(),
        clock: Mutex::new(GateClock::new()),
        device: &device,
    };
    let held = |()| match &options.test_hold_dir {
        Some(dir) => wait_for_hold(dir, scheduler, token),
        None => Ok(()),
    };
    let result = match scheduler.acquire(token).and_then(held) {
        Err(cut) => Err(EngineFailure::Cut(cut)),
        Ok(()) => {
            let waited = started.elapsed();
            let rectify_started = Instant::now();
            let on_device = remaps_on_device(model, &job);
            let rectified = match rectify_job(&job, transport_only || on_device.is_some()) {
                Ok(r) => r,
                Err(e) => {
                    scheduler.release(token);
                    let _ = events.send(EngineEvent::Done(Done {
                        token,
                        started,
                        finished: Instant::now(),
                        result: Err(e),
                    }));
                    return;
                }
            };
            let rectify_ns = ns(rectify_started.elapsed());
            let images = rectified.as_ref();
            let mut result = Ok(EngineTimes::default());
            if let Some((scale, pass)) = &job.preview {
                gate.begin_pass("preview");
                let r = run_pass(
                    model,
                    &job,
                    images,
                    None,
                    Some(*scale),
                    pass,
                    transport_only,
                    &gate,
                );
                let failed = r.is_err();
                let _ = events.send(EngineEvent::Preview {
                    token,
                    result: r.clone(),
                });
                if failed {
                    result = r;
                }
            }
            if result.is_ok() {
                gate.begin_pass("full");
                result = run_pass(
                    model,
                    &job,
                    images,
                    on_device,
                    None,
                    &job.full,
                    transport_only,
                    &gate,
                );
            }
            result.map(|mut t| {
                t.suspended_ns += ns(waited);
                // The final answer's input step includes the rectification.
                t.upload_ns += rectify_ns;
                t
            })
        }
    };
    // The engine goes on to the next request before this one is answered.
    scheduler.release(token);
    let _ = events.send(EngineEvent::Done(Done {
        token,
        started,
        finished: Instant::now(),
        result,
    }));
}

fn pixel_order(format: PixelFormat) -> PixelOrder {
    match format {
        PixelFormat::Rgb8 => PixelOrder::Rgb,
        PixelFormat::Bgr8 => PixelOrder::Bgr,
        PixelFormat::Gray8 => PixelOrder::Gray,
    }
}

/// The rig's remap tables when the network rectifies the job's pair where
/// it builds its input, on the device: a raw rig, a backend that remaps on
/// the device, and no preview (which needs the rectified pixels on the host).
fn remaps_on_device<'a, B: Backend>(
    model: Option<&Model<B>>,
    job: &'a Job,
) -> Option<[&'a Arc<RemapTable>; 2]> {
    let on_device = model.is_some_and(|m| m.backend().remaps_on_device())
        && job.preview.is_none()
        && matches!(job.full.engine, PassEngine::Network { .. });
    let [l, r] = job.rig.as_ref()?.maps.as_ref()?;
    on_device.then_some([l, r])
}

/// The job's pair rectified on the host with its rig, when the rig's
/// calibration is a raw one (`None` otherwise, and when `skip`: only the
/// transport is measured, or the device rectifies).
fn rectify_job(
    job: &Job,
    skip: bool,
) -> Result<Option<(RemappedImage, RemappedImage)>, EngineFailure> {
    let Some(rig) = job.rig.as_ref().filter(|r| r.rectifies() && !skip) else {
        return Ok(None);
    };
    let (left, right) = request_views(job)?;
    rig.rectify(left, right)
        .map_err(|e| EngineFailure::Failed(format!("rectifying with rig {}: {e}", rig.name)))
}

/// The two images of the job's request, in place in shared memory.
fn request_views(job: &Job) -> Result<(ImageView<'_>, ImageView<'_>), EngineFailure> {
    // SAFETY: see `SharedInput::new`; the IPC thread keeps the request alive
    // (and unmodified) for as long as the job, which this borrow cannot outlive.
    let input = unsafe { std::slice::from_raw_parts(job.input.ptr, job.input.len) };
    let f = &job.frame;
    let view = |offset: usize| -> Result<ImageView<'_>, EngineFailure> {
        Ok(ImageView {
            width: f.width as usize,
            height: f.height as usize,
            row_stride: f.stride,
            format: pixel_order(f.format),
            data: input
                .get(offset..)
                .ok_or_else(|| EngineFailure::Failed("image offset past the payload".into()))?,
        })
    };
    Ok((view(f.left_offset)?, view(f.right_offset)?))
}

/// One pass into its output: the full frame, or (with `preview`) the pair
/// downscaled by that factor; the pair the host rectified when there is
/// one, else the request's pair rectified through `remap` by the network
/// when there is that.
#[allow(clippy::too_many_arguments)]
fn run_pass<B: Backend>(
    model: Option<&Model<B>>,
    job: &Job,
    rectified: Option<&(RemappedImage, RemappedImage)>,
    remap: Option<[&Arc<RemapTable>; 2]>,
    preview: Option<usize>,
    pass: &PassJob,
    transport_only: bool,
    gate: &JobGate<'_>,
) -> Result<EngineTimes, EngineFailure> {
    let fail = |what: &str| EngineFailure::Failed(what.to_owned());
    let zero_started = Instant::now();
    let output = {
        // SAFETY: see `SharedOutput::new`: valid for `len` bytes and ours alone
        // until `Done`. Zeroing first makes every byte initialised, so the
        // `&mut [u8]` below is sound (and the reserved and padding bytes are 0).
        unsafe {
            std::ptr::write_bytes(pass.output.ptr, 0, pass.output.len);
            std::slice::from_raw_parts_mut(pass.output.ptr, pass.output.len)
        }
    };
    let zero_ns = ns(zero_started.elapsed());
    let (left, right) = match rectified {
        Some((l, r)) => (l.view(), r.view()),
        None => request_views(job)?,
    };
    let (mut planes, depth) = split_planes(output, &pass.layout)?;
    if transport_only {
        return Ok(EngineTimes {
            download_ns: zero_ns,
            ..EngineTimes::default()
        });
    }
    let small;
    let (left, right) = match preview {
        None => (left, right),
        Some(scale) => {
            let down = |v| downscale(v, scale).map_err(|e| EngineFailure::Failed(e.to_string()));
            small = (down(left)?, down(right)?);
            (ImageView::from(&small.0), ImageView::from(&small.1))
        }
    };
    let failure = |e: String| match gate.lock().cut {
        Some(cut) => EngineFailure::Cut(cut),
        None => EngineFailure::Failed(e),
    };
    // Depth is computed from the disparity (gated by the confidence): an
    // answer with depth but without those planes computes them aside.
    let rig = job.rig.as_deref().filter(|_| depth.is_some());
    let n = pass.layout.plane_len / size_of::<f32>();
    let need_disparity = rig.is_some() && planes.disparity.is_none();
    let need_confidence =
        rig.is_some_and(|r| r.min_confidence > 0.0) && planes.confidence.is_none();
    let mut aside_disparity = vec![0f32; if need_disparity { n } else { 0 }];
    let mut aside_confidence = vec![0f32; if need_confidence { n } else { 0 }];
    if need_disparity {
        planes.disparity = Some(&mut aside_disparity);
    }
    if need_confidence {
        planes.confidence = Some(&mut aside_confidence);
    }
    let OutputPlanes {
        mut disparity,
        mut confidence,
        occlusion,
    } = planes;
    // Reborrowed, so that the depth below can read what the engine wrote.
    let planes = OutputPlanes {
        disparity: disparity.as_deref_mut(),
        confidence: confidence.as_deref_mut(),
        occlusion,
    };
    let stage_times = match &pass.engine {
        PassEngine::Network { options, .. } => {
            let model = model.ok_or_else(|| fail("no network is loaded (no checkpoint)"))?;
            match (remap, &job.rig) {
                (Some(maps), Some(rig)) => {
                    let t = model
                        .infer_remapped_into_gated(left, right, maps, options, planes, Some(gate))
                        .map_err(|e| failure(e.to_string()))?;
                    rig.rectified_on_device.fetch_add(1, Ordering::Relaxed);
                    t
                }
                _ => model
                    .infer_into_gated(left, right, options, planes, gate)
                    .map_err(|e| failure(e.to_string()))?,
            }
        }
        PassEngine::Classical { params, plan } => {
            sgm::match_into(left, right, params, plan, planes, Some(gate))
                .map_err(|e| failure(e.to_string()))?
        }
    };
    let clock = gate.lock();
    let mut times = EngineTimes {
        stages_ns: clock.stages_ns,
        suspended_ns: ns(clock.suspended),
        // The pass ends at its last boundary.
        units: clock.units,
        ..EngineTimes::default()
    };
    drop(clock);
    for (name, d) in stage_times {
        match name {
            "padding" => times.upload_ns += ns(d),
            "output" => times.download_ns += ns(d),
            _ => {}
        }
    }
    // The network's first unit's time includes the padding (it runs before
    // the first boundary); it is reported as the upload. (The classical
    // engine reports no padding: 0.)
    if let Some(i) = stage_slot("features") {
        times.stages_ns[i] = times.stages_ns[i].saturating_sub(times.upload_ns);
    }
    if let (Some(rig), Some(depth), Some(disparity)) = (rig, depth, disparity.as_deref()) {
        let depth_started = Instant::now();
        let scale = preview.unwrap_or(1) as f32;
        rig.depth_into(disparity, confidence.as_deref(), scale, depth);
        times.download_ns += ns(depth_started.elapsed());
    }
    times.download_ns += zero_ns;
    Ok(times)
}

fn open_wakeup(
    config: &iceoryx2::config::Config,
    service: &ServiceName,
) -> Result<
    (
        Node<ipc::Service>,
        iceoryx2::port::notifier::Notifier<ipc::Service>,
    ),
    String,
> {
    let node = NodeBuilder::new()
        .config(config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("{e:?}"))?;
    let notifier = node
        .service_builder(service)
        .event()
        .open()
        .map_err(|e| format!("{e:?}"))?
        .notifier_builder()
        .create()
        .map_err(|e| format!("{e:?}"))?;
    Ok((node, notifier))
}

/// The requested planes of a response payload as `f32` slices: the
/// engine's, and the depth plane.
fn split_planes<'a>(
    mut bytes: &'a mut [u8],
    layout: &ResponseLayout,
) -> Result<(OutputPlanes<'a>, Option<&'a mut [f32]>), EngineFailure> {
    let bad = || EngineFailure::Failed("response payload does not match its layout".into());
    let mut planes = OutputPlanes::default();
    let mut depth = None;
    let mut consumed = 0usize;
    for plane in Plane::ALL {
        let Some(range) = layout.range(plane) else {
            continue;
        };
        let skip = range.start.checked_sub(consumed).ok_or_else(bad)?;
        if bytes.len() < skip + layout.plane_len {
            return Err(bad());
        }
        let (_, rest) = std::mem::take(&mut bytes).split_at_mut(skip);
        let (this, rest) = rest.split_at_mut(layout.plane_len);
        bytes = rest;
        consumed = range.end;
        let floats: &mut [f32] = bytemuck::try_cast_slice_mut(this).map_err(|_| bad())?;
        match plane {
            Plane::Disparity => planes.disparity = Some(floats),
            Plane::Confidence => planes.confidence = Some(floats),
            Plane::Occlusion => planes.occlusion = Some(floats),
            Plane::Depth => depth = Some(floats),
        }
    }
    Ok((planes, depth))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;
    use s2m2_schemas::{Outputs, response_layout};

    #[test]
    fn planes_land_at_their_offsets() {
        let layout = response_layout(5, 3, Outputs::DISPARITY | Outputs::OCCLUSION).unwrap();
        // u64 storage gives the 8-byte alignment f32 casts need.
        let mut storage = vec![0u64; layout.total_len / 8];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut storage);
        {
            let (planes, depth) = split_planes(bytes, &layout).unwrap();
            assert!(depth.is_none());
            assert!(planes.confidence.is_none());
            planes.disparity.unwrap().fill(1.0);
            planes.occlusion.unwrap().fill(2.0);
        }
        let floats: &[f32] = bytemuck::cast_slice(bytemuck::cast_slice::<u64, u8>(&storage));
        let at = |off: usize| floats[off / 4];
        assert_eq!(at(0), 0.0);
        assert_eq!(at(64), 1.0);
        assert_eq!(at(64 + 56), 1.0);
        assert_eq!(at(64 + 60), 0.0); // padding after the 60-byte plane
        assert_eq!(at(128), 2.0);
        assert_eq!(at(128 + 56), 2.0);
    }

    #[test]
    fn classical_stages_have_their_timing_slots() {
        assert_eq!(stage_slot("census"), Some(Stage::Features.index()));
        assert_eq!(stage_slot("aggregate"), Some(Stage::GlobalMatching.index()));
        assert_eq!(stage_slot("refine"), Some(Stage::GlobalRefinement.index()));
        // The network's stages keep their own slots; the rest have none.
        assert_eq!(stage_slot("features"), Some(0));
        assert_eq!(stage_slot("upsampling"), Some(Stage::Upsampling.index()));
        assert_eq!(stage_slot("padding"), None);
    }

    #[test]
    fn classical_units_cost_nothing_in_gflop() {
        let params = SgmParams::default();
        let plan = sgm::plan(64, 40, &params, None).unwrap();
        let pass = PassEngine::Classical { params, plan };
        let units = pass.unit_gflop();
        assert_eq!(units.len(), plan.units());
        assert!(units.iter().all(|&g| g == 0.0));
    }

    #[test]
    fn short_payload_is_an_error() {
        let layout = response_layout(5, 3, Outputs::ALL).unwrap();
        let mut storage = vec![0u64; layout.total_len / 8 - 2];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut storage);
        assert!(split_planes(bytes, &layout).is_err());
    }
}
