//! The GPU side, on wgpu: adapter discovery, the device context, a buffer
//! pool that reuses allocations, and compute kernels.
//!
//! This is the foundation of the wgpu backend; the `Backend` trait is not
//! implemented on it yet (see the crate README), so the network still runs on
//! the CPU backend only. What is here is complete and tested on its own:
//! [`list_adapters`] (what `s2m2 devices` prints), [`GpuContext`], [`BufferPool`]
//! and the tiled matrix multiply [`GpuContext::matmul`].

mod device;
mod matmul;
mod pool;

pub use device::{AdapterChoice, AdapterSummary, GpuContext, GpuError, list_adapters};
pub use pool::{BufferPool, PoolStats};
