//! Reuse of device buffers between operations and frames.
//!
//! Buffers are kept by size class (the next power of two, at least 256
//! bytes) and usage; a released buffer goes back to its class and the next
//! request of that class takes it instead of allocating. The high-water mark
//! is the most bytes ever allocated at once (in use plus idle in the pool).
//!
//! Frames age the idle buffers: one that no frame has taken for
//! [`IDLE_FRAMES`] frames is freed, so a long-running service that moves to
//! another frame size gives the old size's memory back, while a steady
//! stream of one size reuses every buffer and allocates nothing.

use std::collections::HashMap;

/// Counters of a [`BufferPool`].
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PoolStats {
    /// Bytes of every buffer the pool owns or has handed out.
    pub allocated_bytes: u64,
    /// The largest `allocated_bytes` seen.
    pub high_water_bytes: u64,
    /// Buffers created.
    pub allocations: u64,
    /// Requests served from the pool without allocating.
    pub reuses: u64,
    /// Idle buffers freed after [`IDLE_FRAMES`] frames without use.
    pub frees: u64,
}

/// Frames an idle buffer is kept for before it is freed.
pub const IDLE_FRAMES: u64 = 8;

/// Idle buffers by (size class, usage), each with the frame it went idle in.
#[derive(Debug, Default)]
pub struct BufferPool {
    idle: HashMap<(u64, u32), Vec<(wgpu::Buffer, u64)>>,
    frame: u64,
    stats: PoolStats,
}

/// The size class of a request: the next power of two, at least 256 bytes.
pub fn size_class(bytes: u64) -> u64 {
    bytes.max(256).next_power_of_two()
}

impl BufferPool {
    /// A buffer of at least `bytes` with `usage`, reused when one is idle.
    pub fn take(
        &mut self,
        device: &wgpu::Device,
        bytes: u64,
        usage: wgpu::BufferUsages,
    ) -> wgpu::Buffer {
        let class = size_class(bytes);
        // The most recently returned first: older ones are left to age out.
        if let Some((buffer, _)) = self.idle.get_mut(&(class, usage.bits())).and_then(Vec::pop) {
            self.stats.reuses += 1;
            return buffer;
        }
        self.stats.allocations += 1;
        self.stats.allocated_bytes += class;
        self.stats.high_water_bytes = self.stats.high_water_bytes.max(self.stats.allocated_bytes);
        device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("s2m2-pool"),
            size: class,
            usage,
            mapped_at_creation: false,
        })
    }

    /// Returns a buffer from [`BufferPool::take`] for reuse.
    pub fn give(&mut self, buffer: wgpu::Buffer) {
        self.idle
            .entry((buffer.size(), buffer.usage().bits()))
            .or_default()
            .push((buffer, self.frame));
    }

    /// Starts a frame: frees the buffers idle for more than [`IDLE_FRAMES`]
    /// frames.
    pub fn next_frame(&mut self) {
        self.frame += 1;
        let oldest_kept = self.frame.saturating_sub(IDLE_FRAMES);
        let stats = &mut self.stats;
        self.idle.retain(|_, list| {
            list.retain(|(buffer, since)| {
                let keep = *since >= oldest_kept;
                if !keep {
                    // Dropped, not destroyed: wgpu frees the memory once no
                    // recorded or running command refers to it.
                    stats.allocated_bytes -= buffer.size();
                    stats.frees += 1;
                }
                keep
            });
            !list.is_empty()
        });
    }

    pub fn stats(&self) -> PoolStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn size_classes() {
        assert_eq!(size_class(0), 256);
        assert_eq!(size_class(256), 256);
        assert_eq!(size_class(257), 512);
        assert_eq!(size_class(3 << 20), 4 << 20);
    }
}
