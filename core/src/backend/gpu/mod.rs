//! The wgpu backend: adapter discovery, the device context, a buffer pool
//! that reuses allocations between stages and frames, WGSL compute kernels
//! for every operation of the graph, and [`GpuBackend`], the `Backend` on
//! top of them.

mod backend;
mod device;
mod kernels;
mod matmul;
mod ops;
mod pool;
mod remap;

pub use backend::{GpuBackend, GpuOptions, GpuTensor, GpuWeight};
pub use device::{AdapterChoice, AdapterSummary, GpuContext, GpuError, list_adapters};
pub use pool::{BufferPool, IDLE_FRAMES, PoolStats};

/// Log directives that hold wgpu's and naga's own logs at warnings: at
/// debug level they log every buffer and pipeline (tens of thousands of
/// lines a frame). Appended to a log filter that does not name them.
pub const QUIET_GPU_LOGS: &str = "wgpu_core=warn,wgpu_hal=warn,wgpu=warn,naga=warn";

/// `filter` with [`QUIET_GPU_LOGS`] appended, unless it names wgpu or naga.
pub fn quiet_gpu_logs(filter: &str) -> String {
    if filter.contains("wgpu") || filter.contains("naga") {
        filter.to_owned()
    } else {
        format!("{filter},{QUIET_GPU_LOGS}")
    }
}
