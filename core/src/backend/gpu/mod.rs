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

pub use backend::{GpuBackend, GpuTensor, GpuWeight};
pub use device::{AdapterChoice, AdapterSummary, GpuContext, GpuError, list_adapters};
pub use pool::{BufferPool, PoolStats};
