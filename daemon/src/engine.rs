//! The engine worker: one thread that owns the model and computes one request
//! at a time, reading the request's pixels in place from shared memory and
//! writing the planes straight into the loaned response.
//!
//! The IPC thread keeps every iceoryx2 object (ports are `!Send`) and hands
//! the worker only a [`Job`]: raw views of the two shared-memory payloads,
//! which stay mapped while the IPC thread holds the request and the loan.
//! When a job is done the worker sends [`Done`] back over a channel and wakes
//! the IPC thread through the request event service.

use std::fmt;
use std::thread::JoinHandle;
use std::time::Instant;

use crossbeam::channel::{Receiver, Sender};
use iceoryx2::prelude::*;
use s2m2_core::backend::Backend;
use s2m2_core::{ImageView, InferOptions, Model, OutputPlanes, PixelOrder};
use s2m2_schemas::{FrameLayout, PixelFormat, Plane, ResponseLayout, STAGE_COUNT, Stage};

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

/// One request for the worker.
#[derive(Debug)]
pub struct Job {
    /// Chosen by the IPC thread, echoed in [`Done`].
    pub token: u64,
    pub input: SharedInput,
    pub output: SharedOutput,
    /// The validated geometry of the request.
    pub frame: FrameLayout,
    /// Where the planes go in the response payload.
    pub layout: ResponseLayout,
    pub options: InferOptions,
}

// SAFETY: the pointers refer to shared-memory mappings that the IPC thread
// keeps alive and leaves untouched until it has received the job's `Done`
// (see `SharedInput::new` / `SharedOutput::new`); the worker is the only
// writer of the output meanwhile.
unsafe impl Send for Job {}

/// Nanoseconds spent in each part of one job.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EngineTimes {
    /// Input conversion and padding (the "upload" to the CPU backend's tensors).
    pub upload_ns: u64,
    /// Network stages in [`Stage`] slot order.
    pub stages_ns: [u64; STAGE_COUNT],
    /// Cropping the planes into the response, including initialising it.
    pub download_ns: u64,
}

/// Why a job failed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EngineFailure(pub String);

impl fmt::Display for EngineFailure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

/// A finished job.
#[derive(Debug)]
pub struct Done {
    pub token: u64,
    /// When the worker started and finished it.
    pub started: Instant,
    pub finished: Instant,
    pub result: Result<EngineTimes, EngineFailure>,
}

/// The engine worker has stopped and takes no more jobs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("the engine worker has stopped")]
pub struct EngineStopped;

/// The worker thread's handle.
#[derive(Debug)]
pub struct EngineWorker {
    jobs: Option<Sender<Job>>,
    thread: Option<JoinHandle<()>>,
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
    /// Starts the worker with `model`. It wakes the IPC thread by notifying
    /// `wake_service` (the request event service) under `ipc_config`.
    /// With `transport_only`, jobs skip the network and answer zero planes
    /// (for measuring the shared-memory transport on its own).
    pub fn start<B: Backend + Send + 'static>(
        model: Model<B>,
        transport_only: bool,
        ipc_config: iceoryx2::config::Config,
        wake_service: ServiceName,
        done: Sender<Done>,
    ) -> Result<EngineWorker, EngineStartError>
    where
        Model<B>: Send,
    {
        let (jobs_tx, jobs_rx) = crossbeam::channel::bounded::<Job>(1);
        let (ready_tx, ready_rx) = crossbeam::channel::bounded::<Result<(), String>>(1);
        let thread = std::thread::Builder::new()
            .name("s2m2d-engine".into())
            .spawn(move || {
                worker(
                    model,
                    transport_only,
                    ipc_config,
                    wake_service,
                    jobs_rx,
                    done,
                    ready_tx,
                )
            })
            .map_err(EngineStartError::Spawn)?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(EngineWorker {
                jobs: Some(jobs_tx),
                thread: Some(thread),
            }),
            Ok(Err(e)) => Err(EngineStartError::Wakeup(e)),
            Err(_) => Err(EngineStartError::Wakeup(
                "the engine thread ended while starting".into(),
            )),
        }
    }

    /// Hands a job to the worker (which takes one at a time). Fails, dropping
    /// the job, if the worker has stopped.
    pub fn submit(&self, job: Job) -> Result<(), EngineStopped> {
        match &self.jobs {
            Some(tx) => tx.send(job).map_err(|_| EngineStopped),
            None => Err(EngineStopped),
        }
    }

    /// Stops the worker after its current job and waits for it.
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

fn worker<B: Backend>(
    model: Model<B>,
    transport_only: bool,
    ipc_config: iceoryx2::config::Config,
    wake_service: ServiceName,
    jobs: Receiver<Job>,
    done: Sender<Done>,
    ready: Sender<Result<(), String>>,
) {
    let notifier = match open_wakeup(&ipc_config, &wake_service) {
        Ok(n) => n,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    let _ = ready.send(Ok(()));
    let (_node, notifier) = notifier;
    for job in jobs.iter() {
        let started = Instant::now();
        let token = job.token;
        let result = run_job(&model, job, transport_only);
        let finished = Instant::now();
        if done
            .send(Done {
                token,
                started,
                finished,
                result,
            })
            .is_err()
        {
            return;
        }
        if let Err(e) = notifier.notify_with_custom_event_id(EventId::new(ENGINE_EVENT_ID)) {
            tracing::error!("engine cannot wake the IPC thread: {e:?}");
        }
    }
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

fn pixel_order(format: PixelFormat) -> PixelOrder {
    match format {
        PixelFormat::Rgb8 => PixelOrder::Rgb,
        PixelFormat::Bgr8 => PixelOrder::Bgr,
        PixelFormat::Gray8 => PixelOrder::Gray,
    }
}

fn run_job<B: Backend>(
    model: &Model<B>,
    job: Job,
    transport_only: bool,
) -> Result<EngineTimes, EngineFailure> {
    let fail = |what: &str| EngineFailure(what.to_owned());
    // SAFETY: see `SharedInput::new`; the IPC thread keeps the request alive.
    let input = unsafe { std::slice::from_raw_parts(job.input.ptr, job.input.len) };
    let zero_started = Instant::now();
    let output = {
        // SAFETY: see `SharedOutput::new`: valid for `len` bytes and ours alone
        // until `Done`. Zeroing first makes every byte initialised, so the
        // `&mut [u8]` below is sound (and the reserved and padding bytes are 0).
        unsafe {
            std::ptr::write_bytes(job.output.ptr, 0, job.output.len);
            std::slice::from_raw_parts_mut(job.output.ptr, job.output.len)
        }
    };
    let zero_ns = u64::try_from(zero_started.elapsed().as_nanos()).unwrap_or(u64::MAX);
    let f = &job.frame;
    let view = |offset: usize| -> Result<ImageView<'_>, EngineFailure> {
        Ok(ImageView {
            width: f.width as usize,
            height: f.height as usize,
            row_stride: f.stride,
            format: pixel_order(f.format),
            data: input
                .get(offset..)
                .ok_or_else(|| fail("image offset past the payload"))?,
        })
    };
    let (left, right) = (view(f.left_offset)?, view(f.right_offset)?);
    let planes = split_planes(output, &job.layout)?;
    if transport_only {
        return Ok(EngineTimes {
            download_ns: zero_ns,
            ..EngineTimes::default()
        });
    }
    let stage_times = model
        .infer_into(left, right, &job.options, planes)
        .map_err(|e| EngineFailure(e.to_string()))?;
    let mut times = EngineTimes::default();
    for (name, d) in stage_times {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        match name {
            "padding" => times.upload_ns += ns,
            "output" => times.download_ns += ns,
            _ => {
                if let Some(s) = Stage::ALL.iter().find(|s| s.name() == name) {
                    times.stages_ns[s.index()] += ns;
                }
            }
        }
    }
    times.download_ns += zero_ns;
    Ok(times)
}

/// The requested planes of a response payload as `f32` slices.
fn split_planes<'a>(
    mut bytes: &'a mut [u8],
    layout: &ResponseLayout,
) -> Result<OutputPlanes<'a>, EngineFailure> {
    let bad = || EngineFailure("response payload does not match its layout".into());
    let mut planes = OutputPlanes::default();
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
        }
    }
    Ok(planes)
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
            let planes = split_planes(bytes, &layout).unwrap();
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
    fn short_payload_is_an_error() {
        let layout = response_layout(5, 3, Outputs::ALL).unwrap();
        let mut storage = vec![0u64; layout.total_len / 8 - 2];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut storage);
        assert!(split_planes(bytes, &layout).is_err());
    }
}
