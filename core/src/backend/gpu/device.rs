//! Adapters and the device context.

use std::sync::{Arc, Mutex};

use super::pool::BufferPool;

/// Errors of the GPU side.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum GpuError {
    #[error("no GPU adapter found (wgpu saw {seen} adapter(s); {wanted})")]
    NoAdapter { seen: usize, wanted: String },
    #[error("cannot open a device on {adapter}: {reason}")]
    Device { adapter: String, reason: String },
    #[error("GPU operation failed: {0}")]
    Operation(String),
    #[error("shape error: {0}")]
    Shape(String),
    #[error("{what} of {bytes} bytes exceeds the device's limit of {limit} bytes")]
    TooLarge {
        what: &'static str,
        bytes: u64,
        limit: u64,
    },
}

/// Which adapter to open.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum AdapterChoice {
    /// The first hardware adapter (discrete, then integrated, then virtual);
    /// software rasterisers (lavapipe, llvmpipe) are not taken.
    #[default]
    Hardware,
    /// Any adapter, software ones included (hardware first).
    Any,
    /// The first adapter whose name contains this text (case-insensitive).
    Named(String),
}

/// What `s2m2 devices` prints about one adapter.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct AdapterSummary {
    pub name: String,
    pub backend: String,
    pub device_type: String,
    pub driver: String,
    pub driver_info: String,
    /// Whether it is a software implementation (device type CPU).
    pub software: bool,
    pub max_storage_buffer_binding_size: u64,
    pub max_buffer_size: u64,
    pub max_compute_workgroup_storage_size: u32,
    pub max_compute_invocations_per_workgroup: u32,
    pub max_compute_workgroups_per_dimension: u32,
    pub max_storage_buffers_per_shader_stage: u32,
    pub shader_f16: bool,
    pub timestamp_query: bool,
    pub subgroup: bool,
}

/// Vulkan, Metal and DX12 (`WGPU_BACKEND` overrides): OpenGL adds nothing for
/// compute here and its software driver is noisy.
fn backends() -> wgpu::Backends {
    wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY)
}

fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = backends();
    wgpu::Instance::new(desc)
}

fn summary(adapter: &wgpu::Adapter) -> AdapterSummary {
    let info = adapter.get_info();
    let limits = adapter.limits();
    let features = adapter.features();
    AdapterSummary {
        name: info.name,
        backend: format!("{:?}", info.backend),
        device_type: format!("{:?}", info.device_type),
        driver: info.driver,
        driver_info: info.driver_info,
        software: info.device_type == wgpu::DeviceType::Cpu,
        max_storage_buffer_binding_size: limits.max_storage_buffer_binding_size,
        max_buffer_size: limits.max_buffer_size,
        max_compute_workgroup_storage_size: limits.max_compute_workgroup_storage_size,
        max_compute_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
        max_compute_workgroups_per_dimension: limits.max_compute_workgroups_per_dimension,
        max_storage_buffers_per_shader_stage: limits.max_storage_buffers_per_shader_stage,
        shader_f16: features.contains(wgpu::Features::SHADER_F16),
        timestamp_query: features.contains(wgpu::Features::TIMESTAMP_QUERY),
        subgroup: features.contains(wgpu::Features::SUBGROUP),
    }
}

/// Rank for picking: lower is better.
fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

fn adapters() -> Vec<wgpu::Adapter> {
    let mut list = pollster::block_on(instance().enumerate_adapters(backends()));
    list.sort_by_key(|a| rank(a.get_info().device_type));
    list
}

/// Every adapter wgpu finds, hardware first.
pub fn list_adapters() -> Vec<AdapterSummary> {
    adapters().iter().map(summary).collect()
}

/// An open device with its queue and buffer pool.
#[derive(Debug)]
pub struct GpuContext {
    pub(crate) device: wgpu::Device,
    pub(crate) queue: wgpu::Queue,
    summary: AdapterSummary,
    pub(crate) pool: Mutex<BufferPool>,
    pub(crate) pipelines: super::matmul::Pipelines,
    /// Largest storage binding this context uses (the device's, or less for tests).
    pub(crate) binding_limit: u64,
    /// Required alignment of a binding's offset, bytes.
    pub(crate) offset_alignment: u64,
    /// The first device error wgpu reported outside an error scope since the
    /// last check (instead of its default, a panic); waits check it.
    pub(crate) device_error: Arc<Mutex<Option<String>>>,
    /// Whether the device was opened with timestamp queries.
    pub(crate) timestamps: bool,
    /// Whether the matrix products run in half precision.
    pub(crate) f16: bool,
    /// Operations split because a tensor exceeded the binding limit.
    pub(crate) splits: std::sync::atomic::AtomicU64,
}

impl GpuContext {
    /// Opens `choice` with the adapter's own limits.
    pub fn new(choice: &AdapterChoice) -> Result<GpuContext, GpuError> {
        Self::with_binding_limit(choice, None)
    }

    /// As [`GpuContext::new`], but never binding more than `limit` bytes at
    /// once (to exercise the split paths on small shapes).
    pub fn with_binding_limit(
        choice: &AdapterChoice,
        limit: Option<u64>,
    ) -> Result<GpuContext, GpuError> {
        Self::open(choice, limit, false)
    }

    /// Opens `choice`, binding at most `limit` bytes, with `SHADER_F16`
    /// enabled when `f16` (an error if the adapter lacks it).
    pub fn open(
        choice: &AdapterChoice,
        limit: Option<u64>,
        f16: bool,
    ) -> Result<GpuContext, GpuError> {
        let all = adapters();
        let seen = all.len();
        let adapter = all
            .into_iter()
            .find(|a| {
                let info = a.get_info();
                match choice {
                    AdapterChoice::Hardware => info.device_type != wgpu::DeviceType::Cpu,
                    AdapterChoice::Any => true,
                    AdapterChoice::Named(n) => info.name.to_lowercase().contains(&n.to_lowercase()),
                }
            })
            .ok_or_else(|| GpuError::NoAdapter {
                seen,
                wanted: match choice {
                    AdapterChoice::Hardware => "wanted a hardware one".into(),
                    AdapterChoice::Any => "wanted any".into(),
                    AdapterChoice::Named(n) => format!("wanted one named like {n:?}"),
                },
            })?;
        let summary = summary(&adapter);
        if f16 && !summary.shader_f16 {
            return Err(GpuError::Device {
                adapter: summary.name.clone(),
                reason: "half precision was asked for but the adapter has no SHADER_F16".into(),
            });
        }
        let mut features = adapter.features() & wgpu::Features::TIMESTAMP_QUERY;
        if f16 {
            features |= wgpu::Features::SHADER_F16;
        }
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("s2m2"),
            required_features: features,
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device {
            adapter: summary.name.clone(),
            reason: e.to_string(),
        })?;
        let device_limit = summary.max_storage_buffer_binding_size;
        let offset_alignment =
            u64::from(adapter.limits().min_storage_buffer_offset_alignment).max(4);
        // A multiple of the offset alignment, so that windows tile a buffer.
        let binding_limit = limit.map_or(device_limit, |l| l.min(device_limit));
        let binding_limit =
            (binding_limit / offset_alignment * offset_alignment).max(offset_alignment);
        let device_error = Arc::new(Mutex::new(None));
        let sink = Arc::clone(&device_error);
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            tracing::error!("wgpu device error: {e}");
            if let Ok(mut slot) = sink.lock() {
                slot.get_or_insert_with(|| e.to_string());
            }
        }));
        let pipelines = super::matmul::Pipelines::new(&device);
        Ok(GpuContext {
            device,
            queue,
            summary,
            pool: Mutex::new(BufferPool::default()),
            pipelines,
            binding_limit,
            offset_alignment,
            device_error,
            timestamps: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            f16,
            splits: std::sync::atomic::AtomicU64::new(0),
        })
    }

    /// The adapter this context runs on.
    pub fn adapter(&self) -> &AdapterSummary {
        &self.summary
    }

    /// Allocation statistics of the buffer pool.
    pub fn pool_stats(&self) -> super::PoolStats {
        self.pool.lock().map(|p| p.stats()).unwrap_or_default()
    }

    /// How many times an operation was split into pieces (windows, row
    /// bands, images, heads) because a tensor exceeded the binding limit.
    pub fn splits(&self) -> u64 {
        self.splits.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The largest storage binding operations use.
    pub fn binding_limit(&self) -> u64 {
        self.binding_limit
    }

    /// Waits for submitted work; errors (and device errors reported since
    /// the last wait) become [`GpuError::Operation`].
    pub(crate) fn wait(&self) -> Result<(), GpuError> {
        self.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Operation(e.to_string()))?;
        self.check_errors()
    }

    /// The device error reported since the last check, if any. It is
    /// reported once: the operation that waited fails, and later work (the
    /// next frame) may run again, as after an out-of-memory.
    pub(crate) fn check_errors(&self) -> Result<(), GpuError> {
        match self.device_error.lock() {
            Ok(mut slot) => match slot.take() {
                Some(e) => Err(GpuError::Operation(format!("device error: {e}"))),
                None => Ok(()),
            },
            Err(_) => Err(GpuError::Operation("device error state poisoned".into())),
        }
    }
}
