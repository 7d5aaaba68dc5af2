//! The wgpu backend: device-resident tensors, the command recorder that
//! batches kernel dispatches into few submissions, transfers, and per-stage
//! timestamps. The operations themselves are in `ops.rs`.

use std::sync::{Arc, Mutex};
use std::thread::ThreadId;
use std::time::{Duration, Instant};

use super::device::{AdapterChoice, GpuContext, GpuError};
use super::kernels::{Bind, F16, Kernel, Kernels, PARAM_WORDS, Params};
use crate::backend::{BackendError, DeviceSpan};
use crate::tensor::HostTensor;

/// Dispatches recorded before a submission (bounds the work in flight
/// behind one command buffer).
const PASSES_PER_SUBMIT: usize = 128;

/// Timestamp slots: two per stage mark, enough for every stage of a frame.
const TIMESTAMP_SLOTS: u32 = 64;

pub(crate) const TENSOR_USAGE: wgpu::BufferUsages = wgpu::BufferUsages::STORAGE
    .union(wgpu::BufferUsages::COPY_SRC)
    .union(wgpu::BufferUsages::COPY_DST);

impl From<GpuError> for BackendError {
    fn from(e: GpuError) -> Self {
        match e {
            GpuError::Shape(s) => BackendError::Shape(s),
            other => BackendError::Device(other.to_string()),
        }
    }
}

/// A pooled device buffer, returned to the pool when dropped.
#[derive(Debug)]
pub(crate) struct PooledBuffer {
    buffer: Option<wgpu::Buffer>,
    ctx: Arc<GpuContext>,
}

impl PooledBuffer {
    pub(crate) fn get(&self) -> &wgpu::Buffer {
        // Only `drop` takes the buffer out.
        self.buffer.as_ref().unwrap_or_else(|| unreachable!())
    }
}

impl Drop for PooledBuffer {
    fn drop(&mut self) {
        if let (Some(b), Ok(mut pool)) = (self.buffer.take(), self.ctx.pool.lock()) {
            pool.give(b);
        }
    }
}

/// An NCHW activation in device memory.
#[derive(Debug)]
pub struct GpuTensor {
    pub(crate) shape: [usize; 4],
    pub(crate) buf: PooledBuffer,
}

impl GpuTensor {
    pub(crate) fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub(crate) fn bytes(&self) -> u64 {
        (self.len() * 4) as u64
    }
    pub(crate) fn buffer(&self) -> &wgpu::Buffer {
        self.buf.get()
    }
}

/// A parameter tensor in device memory (uploaded once at load).
#[derive(Debug)]
pub struct GpuWeight {
    pub(crate) shape: Vec<usize>,
    pub(crate) len: usize,
    pub(crate) buf: wgpu::Buffer,
}

/// How to open the wgpu backend.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GpuOptions {
    /// Bind at most this many bytes at once (default: the device's limit);
    /// tests lower it to exercise the split paths.
    pub binding_limit: Option<u64>,
    /// Convolutions and linear layers multiply in half precision (f16
    /// operands, sums of 16 products in f16, running totals in f32); needs
    /// `SHADER_F16`. Off by default: see the README for its error.
    pub f16: bool,
}

/// Pending commands: one encoder that dispatches are appended to.
#[derive(Debug, Default)]
struct Recorder {
    encoder: Option<wgpu::CommandEncoder>,
    passes: usize,
}

/// Stage timestamps of the current frame.
///
/// Frames may overlap when the daemon switches between requests at work
/// units, each on its own thread. The device's clock then cannot tell whose
/// work ran between two marks, so only a frame that ran alone from its
/// start to its end reports device times; the others get none (and their
/// host times stand).
#[derive(Debug)]
struct Timestamps {
    set: wgpu::QuerySet,
    resolve: wgpu::Buffer,
    read: wgpu::Buffer,
    names: Vec<&'static str>,
    /// The frame whose marks are being recorded.
    recording: Option<ThreadId>,
    /// Frames begun and not ended, and whether another frame overlapped
    /// each.
    open: Vec<(ThreadId, bool)>,
}

/// The wgpu backend on one adapter.
#[derive(Debug)]
pub struct GpuBackend {
    pub(crate) ctx: Arc<GpuContext>,
    pub(crate) kernels: Kernels,
    recorder: Mutex<Recorder>,
    timestamps: Option<Mutex<Timestamps>>,
    /// Bound where a kernel's optional input is absent.
    pub(crate) dummy: wgpu::Buffer,
    /// The rigs' remap tables on the device.
    pub(crate) remaps: super::remap::RemapCache,
}

impl GpuBackend {
    /// Opens the adapter `choice` (see [`AdapterChoice`]).
    pub fn new(choice: &AdapterChoice) -> Result<GpuBackend, GpuError> {
        Self::with_binding_limit(choice, None)
    }

    /// As [`GpuBackend::new`], never binding more than `limit` bytes (tests
    /// of the split paths).
    pub fn with_binding_limit(
        choice: &AdapterChoice,
        limit: Option<u64>,
    ) -> Result<GpuBackend, GpuError> {
        Self::with_options(
            choice,
            &GpuOptions {
                binding_limit: limit,
                f16: false,
            },
        )
    }

    /// Opens `choice` with `options`.
    pub fn with_options(
        choice: &AdapterChoice,
        options: &GpuOptions,
    ) -> Result<GpuBackend, GpuError> {
        let ctx = Arc::new(GpuContext::open(
            choice,
            options.binding_limit,
            options.f16,
        )?);
        let dev = &ctx.device;
        let dummy = dev.create_buffer(&wgpu::BufferDescriptor {
            label: Some("s2m2-dummy"),
            size: 256,
            usage: TENSOR_USAGE,
            mapped_at_creation: false,
        });
        let timestamps = ctx.timestamps.then(|| {
            let bytes = u64::from(TIMESTAMP_SLOTS) * 8;
            Mutex::new(Timestamps {
                set: dev.create_query_set(&wgpu::QuerySetDescriptor {
                    label: Some("s2m2-stages"),
                    ty: wgpu::QueryType::Timestamp,
                    count: TIMESTAMP_SLOTS,
                }),
                resolve: dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("s2m2-stages-resolve"),
                    size: bytes,
                    usage: wgpu::BufferUsages::QUERY_RESOLVE | wgpu::BufferUsages::COPY_SRC,
                    mapped_at_creation: false,
                }),
                read: dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("s2m2-stages-read"),
                    size: bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                names: Vec::new(),
                recording: None,
                open: Vec::new(),
            })
        });
        Ok(GpuBackend {
            ctx,
            kernels: Kernels::default(),
            recorder: Mutex::new(Recorder::default()),
            timestamps,
            dummy,
            remaps: Default::default(),
        })
    }

    /// The constants that select the precision of the matrix products.
    pub(crate) fn product_constants(&self) -> &'static [(&'static str, u32)] {
        if self.ctx.f16 { &[(F16, 1)] } else { &[] }
    }

    /// Whether the matrix products run in half precision.
    pub fn half_precision(&self) -> bool {
        self.ctx.f16
    }

    /// See [`GpuContext::splits`].
    pub fn splits(&self) -> u64 {
        self.ctx.splits()
    }

    pub(crate) fn count_split(&self) {
        self.ctx
            .splits
            .fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    }

    /// The binding for an absent optional input.
    pub(crate) fn dummy_bind(&self) -> Bind<'_> {
        Bind::start(&self.dummy, 4)
    }

    /// Largest binding, bytes.
    pub(crate) fn limit(&self) -> u64 {
        self.ctx.binding_limit
    }

    /// A window of `count` elements of `t` from element `first`: the
    /// binding starts at the aligned offset at or below, and the element
    /// delta is what the kernel adds to its indices.
    pub(crate) fn window<'a>(
        &self,
        t: &'a GpuTensor,
        first: usize,
        count: usize,
    ) -> (Bind<'a>, usize) {
        let align = self.ctx.offset_alignment;
        let start = (first as u64 * 4) / align * align;
        let end = (first + count) as u64 * 4;
        (
            Bind {
                buffer: t.buffer(),
                offset: start,
                size: end - start,
            },
            first - (start / 4) as usize,
        )
    }

    /// Elements per chunk of a flat split: a multiple of the offset
    /// alignment, so every chunk starts aligned.
    pub(crate) fn chunk_elems(&self) -> usize {
        (self.ctx.binding_limit / 4) as usize
    }

    /// The device context (adapter, pool statistics).
    pub fn context(&self) -> &GpuContext {
        &self.ctx
    }

    /// A shared handle to the context, for reading its counters from
    /// another thread.
    pub fn context_handle(&self) -> Arc<GpuContext> {
        Arc::clone(&self.ctx)
    }

    fn recorder(&self) -> Result<std::sync::MutexGuard<'_, Recorder>, GpuError> {
        self.recorder
            .lock()
            .map_err(|_| GpuError::Operation("command recorder poisoned".into()))
    }

    /// Runs `f` on the pending encoder (created on demand).
    pub(crate) fn encode(&self, f: impl FnOnce(&mut wgpu::CommandEncoder)) -> Result<(), GpuError> {
        let mut rec = self.recorder()?;
        let encoder = rec.encoder.get_or_insert_with(|| {
            self.ctx
                .device
                .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                    label: Some("s2m2"),
                })
        });
        f(encoder);
        rec.passes += 1;
        if rec.passes >= PASSES_PER_SUBMIT {
            Self::submit(&self.ctx, &mut rec);
        }
        Ok(())
    }

    fn submit(ctx: &GpuContext, rec: &mut Recorder) {
        if let Some(encoder) = rec.encoder.take() {
            ctx.queue.submit([encoder.finish()]);
        }
        rec.passes = 0;
    }

    /// Submits what is recorded. Queue writes must come after it: a pooled
    /// buffer may still be read by recorded commands.
    pub(crate) fn flush(&self) -> Result<(), GpuError> {
        let mut rec = self.recorder()?;
        Self::submit(&self.ctx, &mut rec);
        Ok(())
    }

    /// Submits and waits for everything recorded.
    pub fn sync(&self) -> Result<(), GpuError> {
        self.flush()?;
        self.ctx.wait()
    }

    /// A tensor of `shape` (uninitialised) from the pool.
    pub(crate) fn alloc(&self, shape: [usize; 4]) -> Result<GpuTensor, GpuError> {
        let bytes = (shape.iter().product::<usize>() * 4) as u64;
        // The kernels index elements with u32.
        let max = self
            .ctx
            .adapter()
            .max_buffer_size
            .min(4 * u64::from(u32::MAX));
        if bytes > max {
            return Err(GpuError::TooLarge {
                what: "tensor",
                bytes,
                limit: max,
            });
        }
        let buffer = self
            .ctx
            .pool
            .lock()
            .map_err(|_| GpuError::Operation("buffer pool poisoned".into()))?
            .take(&self.ctx.device, bytes, TENSOR_USAGE);
        Ok(GpuTensor {
            shape,
            buf: PooledBuffer {
                buffer: Some(buffer),
                ctx: Arc::clone(&self.ctx),
            },
        })
    }

    /// A zero-filled tensor.
    pub(crate) fn alloc_zeroed(&self, shape: [usize; 4]) -> Result<GpuTensor, GpuError> {
        let t = self.alloc(shape)?;
        let bytes = t.bytes();
        if bytes > 0 {
            self.encode(|e| e.clear_buffer(t.buffer(), 0, Some(bytes)))?;
        }
        Ok(t)
    }

    /// A tensor holding `data`.
    pub(crate) fn upload_slice(
        &self,
        shape: [usize; 4],
        data: &[f32],
    ) -> Result<GpuTensor, GpuError> {
        if shape.iter().product::<usize>() != data.len() {
            return Err(GpuError::Shape(format!(
                "upload of {} values as {shape:?}",
                data.len()
            )));
        }
        let t = self.alloc(shape)?;
        if !data.is_empty() {
            self.flush()?;
            self.ctx
                .queue
                .write_buffer(t.buffer(), 0, bytemuck::cast_slice(data));
        }
        Ok(t)
    }

    /// A pooled buffer holding `bytes` (padded to a multiple of 4): one
    /// copy from the caller's memory into the queue's staging.
    pub(crate) fn upload_bytes(&self, bytes: &[u8]) -> Result<PooledBuffer, GpuError> {
        let padded = bytes.len().next_multiple_of(4).max(4);
        let buffer = self
            .ctx
            .pool
            .lock()
            .map_err(|_| GpuError::Operation("buffer pool poisoned".into()))?
            .take(&self.ctx.device, padded as u64, TENSOR_USAGE);
        self.flush()?;
        let whole = bytes.len() / 4 * 4;
        if whole > 0 {
            self.ctx.queue.write_buffer(&buffer, 0, &bytes[..whole]);
        }
        if whole < bytes.len() {
            let mut tail = [0u8; 4];
            tail[..bytes.len() - whole].copy_from_slice(&bytes[whole..]);
            self.ctx.queue.write_buffer(&buffer, whole as u64, &tail);
        }
        Ok(PooledBuffer {
            buffer: Some(buffer),
            ctx: Arc::clone(&self.ctx),
        })
    }

    /// A device buffer of `data` that is not pooled (weights, tables).
    pub(crate) fn constant<T: bytemuck::Pod>(&self, data: &[T]) -> Result<wgpu::Buffer, GpuError> {
        let data: &[u8] = bytemuck::cast_slice(data);
        let bytes = data.len().max(4) as u64;
        if bytes > self.ctx.binding_limit {
            return Err(GpuError::TooLarge {
                what: "parameter tensor",
                bytes,
                limit: self.ctx.binding_limit,
            });
        }
        let buffer = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("s2m2-constant"),
            size: bytes.next_multiple_of(4),
            usage: TENSOR_USAGE,
            mapped_at_creation: true,
        });
        {
            let mut view = buffer
                .slice(..)
                .get_mapped_range_mut()
                .map_err(|e| GpuError::Operation(format!("mapping a new buffer: {e}")))?;
            view.slice(..data.len()).copy_from_slice(data);
        }
        buffer.unmap();
        Ok(buffer)
    }

    /// Copies `t` to a mappable buffer and hands its values to `f`.
    pub(crate) fn read_back(
        &self,
        t: &GpuTensor,
        f: &mut dyn FnMut(&[f32]),
    ) -> Result<(), GpuError> {
        let bytes = t.bytes();
        if bytes == 0 {
            f(&[]);
            return Ok(());
        }
        let read = self
            .ctx
            .pool
            .lock()
            .map_err(|_| GpuError::Operation("buffer pool poisoned".into()))?
            .take(
                &self.ctx.device,
                bytes,
                wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            );
        self.encode(|e| e.copy_buffer_to_buffer(t.buffer(), 0, &read, 0, bytes))?;
        self.flush()?;
        read.slice(..bytes).map_async(wgpu::MapMode::Read, |_| {});
        let result = self.ctx.wait().and_then(|()| {
            let view = read
                .slice(..bytes)
                .get_mapped_range()
                .map_err(|e| GpuError::Operation(format!("reading back: {e}")))?;
            f(bytemuck::cast_slice(&view));
            Ok(())
        });
        read.unmap();
        if let Ok(mut pool) = self.ctx.pool.lock() {
            pool.give(read);
        }
        result
    }

    /// Downloads a tensor into host memory.
    pub(crate) fn to_host(&self, t: &GpuTensor) -> Result<HostTensor, GpuError> {
        let mut data = Vec::new();
        self.read_back(t, &mut |v| data.extend_from_slice(v))?;
        Ok(HostTensor {
            shape: t.shape.to_vec(),
            data,
        })
    }

    /// Records one dispatch of `kernel`: `buffers` are its storage bindings
    /// in order, `groups` the workgroup counts.
    pub(crate) fn dispatch(
        &self,
        kernel: Kernel,
        constants: &[(&'static str, u32)],
        buffers: &[Bind<'_>],
        params: Params,
        groups: (u32, u32, u32),
    ) -> Result<(), GpuError> {
        if buffers.len() != (kernel.reads + kernel.writes) as usize || params.0.len() > PARAM_WORDS
        {
            return Err(GpuError::Operation(format!(
                "kernel {} given {} buffers and {} parameters",
                kernel.name,
                buffers.len(),
                params.0.len()
            )));
        }
        for b in buffers {
            if b.size > self.ctx.binding_limit {
                return Err(GpuError::TooLarge {
                    what: "storage binding",
                    bytes: b.size,
                    limit: self.ctx.binding_limit,
                });
            }
            if b.offset % self.ctx.offset_alignment != 0
                || b.offset + b.size.max(4) > b.buffer.size()
            {
                return Err(GpuError::Operation(format!(
                    "kernel {}: binding of {} bytes at {} in a buffer of {}",
                    kernel.name,
                    b.size,
                    b.offset,
                    b.buffer.size()
                )));
            }
        }
        let max = self.ctx.adapter().max_compute_workgroups_per_dimension;
        if groups.0 > max || groups.1 > max || groups.2 > max {
            return Err(GpuError::Operation(format!(
                "kernel {}: {groups:?} workgroups exceed the limit of {max} per dimension",
                kernel.name
            )));
        }
        if groups.0 == 0 || groups.1 == 0 || groups.2 == 0 {
            return Ok(());
        }
        let compiled = self.kernels.get(&self.ctx.device, kernel, constants)?;
        let mut words = params.0;
        words.resize(PARAM_WORDS, 0);
        let uniform = self.ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("s2m2-params"),
            size: (PARAM_WORDS * 4) as u64,
            usage: wgpu::BufferUsages::UNIFORM,
            mapped_at_creation: true,
        });
        uniform
            .slice(..)
            .get_mapped_range_mut()
            .map_err(|e| GpuError::Operation(format!("mapping parameters: {e}")))?
            .copy_from_slice(bytemuck::cast_slice(&words));
        uniform.unmap();
        let mut entries: Vec<wgpu::BindGroupEntry<'_>> = buffers
            .iter()
            .enumerate()
            .map(|(i, b)| wgpu::BindGroupEntry {
                binding: i as u32,
                resource: b.resource(),
            })
            .collect();
        entries.push(wgpu::BindGroupEntry {
            binding: buffers.len() as u32,
            resource: uniform.as_entire_binding(),
        });
        let group = self
            .ctx
            .device
            .create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some(kernel.name),
                layout: &compiled.layout,
                entries: &entries,
            });
        self.encode(|e| {
            let mut pass = e.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some(kernel.name),
                timestamp_writes: None,
            });
            pass.set_pipeline(&compiled.pipeline);
            pass.set_bind_group(0, &group, &[]);
            pass.dispatch_workgroups(groups.0, groups.1, groups.2);
        })
    }

    /// Starts a frame: ages the idle pooled buffers and forgets earlier
    /// timing marks.
    pub(crate) fn begin_frame(&self) {
        if let Ok(mut pool) = self.ctx.pool.lock() {
            pool.next_frame();
        }
        let me = std::thread::current().id();
        if let Some(Ok(mut ts)) = self.timestamps.as_ref().map(Mutex::lock) {
            ts.open.retain(|(t, _)| *t != me);
            let alone = ts.open.is_empty();
            for (_, overlapped) in &mut ts.open {
                *overlapped = true;
            }
            ts.open.push((me, !alone));
            ts.names.clear();
            ts.recording = alone.then_some(me);
        }
        self.mark("start");
    }

    /// Ends the frame begun on this thread.
    pub(crate) fn end_frame(&self) {
        let me = std::thread::current().id();
        if let Some(Ok(mut ts)) = self.timestamps.as_ref().map(Mutex::lock) {
            ts.open.retain(|(t, _)| *t != me);
            if ts.recording == Some(me) {
                ts.recording = None;
            }
        }
    }

    /// Records a timestamp after everything recorded so far, named for the
    /// stage that ends here.
    pub(crate) fn mark(&self, name: &'static str) {
        let Some(Ok(mut ts)) = self.timestamps.as_ref().map(Mutex::lock) else {
            return;
        };
        if ts.recording != Some(std::thread::current().id()) {
            return;
        }
        let index = ts.names.len() as u32;
        if index >= TIMESTAMP_SLOTS {
            return;
        }
        ts.names.push(name);
        let set = &ts.set;
        let _ = self.encode(|e| {
            let _pass = e.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("s2m2-stage-mark"),
                timestamp_writes: Some(wgpu::ComputePassTimestampWrites {
                    query_set: set,
                    beginning_of_pass_write_index: Some(index),
                    end_of_pass_write_index: None,
                }),
            });
        });
    }

    /// The device's spans between consecutive marks since
    /// [`GpuBackend::begin_frame`], named by the later mark and placed on the
    /// host's clock (see [`DeviceSpan`]); empty without timestamp queries.
    pub(crate) fn stage_spans(&self) -> Result<Vec<DeviceSpan>, GpuError> {
        let Some(Ok(ts)) = self.timestamps.as_ref().map(Mutex::lock) else {
            return Ok(Vec::new());
        };
        let me = std::thread::current().id();
        let overlapped = ts.open.iter().any(|&(t, o)| t == me && o);
        if ts.recording != Some(me) || overlapped {
            return Ok(Vec::new());
        }
        let count = ts.names.len() as u32;
        if count < 2 {
            return Ok(Vec::new());
        }
        let bytes = u64::from(count) * 8;
        self.encode(|e| {
            e.resolve_query_set(&ts.set, 0..count, &ts.resolve, 0);
            e.copy_buffer_to_buffer(&ts.resolve, 0, &ts.read, 0, bytes);
        })?;
        self.flush()?;
        ts.read
            .slice(..bytes)
            .map_async(wgpu::MapMode::Read, |_| {});
        let period = f64::from(self.ctx.queue.get_timestamp_period());
        let result = self.ctx.wait().and_then(|()| {
            let view = ts
                .read
                .slice(..bytes)
                .get_mapped_range()
                .map_err(|e| GpuError::Operation(format!("reading timestamps: {e}")))?;
            // The host saw the device finish just now: the last mark is
            // placed here and the others before it by the device's clock.
            let seen = Instant::now();
            let ticks: &[u64] = bytemuck::cast_slice(&view);
            let last = ticks.last().copied().unwrap_or_default();
            let at = |tick: u64| {
                let before = last.saturating_sub(tick) as f64 * period;
                seen.checked_sub(Duration::from_nanos(before as u64))
                    .unwrap_or(seen)
            };
            Ok(ticks
                .windows(2)
                .zip(&ts.names[1..])
                .map(|(w, &stage)| DeviceSpan {
                    stage,
                    // A later mark never reads earlier than the one before.
                    start: at(w[0].min(w[1])),
                    end: at(w[1]),
                })
                .collect())
        });
        ts.read.unmap();
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Device stage times are reported only for a frame that ran alone:
    /// one that overlapped another frame (another thread, as the daemon's
    /// requests in progress are) gets none, and so does the other.
    #[test]
    fn a_frame_that_overlapped_another_reports_no_device_times() {
        let Ok(be) = GpuBackend::new(&AdapterChoice::Any) else {
            eprintln!("skipped: no GPU adapter");
            return;
        };
        if !be.ctx.timestamps {
            eprintln!("skipped: the adapter has no timestamp queries");
            return;
        }
        let names = |t: Vec<DeviceSpan>| t.into_iter().map(|s| s.stage).collect::<Vec<_>>();
        let before = Instant::now();
        be.begin_frame();
        be.mark("a");
        be.mark("b");
        let spans = be.stage_spans().expect("times");
        let after = Instant::now();
        assert_eq!(names(spans.clone()), ["a", "b"]);
        // Consecutive, in order, and within the host's view of the frame.
        assert_eq!(spans[0].end, spans[1].start);
        assert!(spans.iter().all(|s| s.start <= s.end));
        assert!(spans[0].start >= before && spans[1].end <= after);
        be.end_frame();

        be.begin_frame();
        be.mark("a");
        std::thread::scope(|s| {
            s.spawn(|| {
                be.begin_frame();
                be.mark("x");
                assert!(be.stage_spans().expect("times").is_empty());
                be.end_frame();
            })
            .join()
            .expect("other frame");
        });
        be.mark("b");
        assert!(be.stage_spans().expect("times").is_empty());
        be.end_frame();

        // Both ended: the next frame runs alone again.
        be.begin_frame();
        be.mark("a");
        assert_eq!(names(be.stage_spans().expect("times")), ["a"]);
        be.end_frame();
    }
}
