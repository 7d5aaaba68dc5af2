//! Tiled matrix multiply on the device, split into row blocks so that no
//! binding exceeds the context's binding limit.

use std::num::NonZeroU64;

use super::device::{GpuContext, GpuError};

/// Tile edge of the kernel (its workgroup is TILE × TILE).
const TILE: usize = 16;

/// The compiled kernels of a context.
#[derive(Debug)]
pub(crate) struct Pipelines {
    matmul: wgpu::ComputePipeline,
}

impl Pipelines {
    pub(crate) fn new(device: &wgpu::Device) -> Pipelines {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("matmul"),
            source: wgpu::ShaderSource::Wgsl(include_str!("matmul.wgsl").into()),
        });
        let matmul = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("matmul"),
            layout: None,
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        Pipelines { matmul }
    }
}

fn binding(buffer: &wgpu::Buffer, bytes: u64) -> wgpu::BindingResource<'_> {
    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
        buffer,
        offset: 0,
        size: NonZeroU64::new(bytes.max(4)),
    })
}

impl GpuContext {
    /// `a[m×k] · b[k×n] (+ bias[n])`, row-major. `b` must fit in one binding;
    /// `a` and the result are processed in blocks of rows that do.
    pub fn matmul(
        &self,
        a: &[f32],
        b: &[f32],
        bias: Option<&[f32]>,
        (m, k, n): (usize, usize, usize),
    ) -> Result<Vec<f32>, GpuError> {
        let shape = |what: &str, len: usize, want: usize| {
            GpuError::Shape(format!("{what} has {len} values, {m}x{k}x{n} needs {want}"))
        };
        if a.len() != m * k {
            return Err(shape("a", a.len(), m * k));
        }
        if b.len() != k * n {
            return Err(shape("b", b.len(), k * n));
        }
        if let Some(bias) = bias
            && bias.len() != n
        {
            return Err(shape("bias", bias.len(), n));
        }
        if m == 0 || n == 0 {
            return Ok(Vec::new());
        }
        let limit = self.binding_limit;
        let b_bytes = (k * n * 4) as u64;
        if b_bytes > limit {
            return Err(GpuError::TooLarge {
                what: "matrix b",
                bytes: b_bytes,
                limit,
            });
        }
        // Rows per block: A's and C's rows of a block must each fit a binding,
        // and the grid is at most 65535 workgroups high.
        let row_bytes = (k.max(n) * 4) as u64;
        let max_rows = usize::try_from(limit / row_bytes.max(1)).unwrap_or(usize::MAX);
        let max_rows = max_rows.min(65535 * TILE).min(m);
        if max_rows == 0 {
            return Err(GpuError::TooLarge {
                what: "one row",
                bytes: row_bytes,
                limit,
            });
        }

        use wgpu::BufferUsages as U;
        let dev = &self.device;
        let mut pool = self
            .pool
            .lock()
            .map_err(|_| GpuError::Operation("buffer pool poisoned".into()))?;
        let b_buf = pool.take(dev, b_bytes.max(4), U::STORAGE | U::COPY_DST);
        self.queue.write_buffer(&b_buf, 0, bytemuck::cast_slice(b));
        let bias_bytes = (bias.map_or(1, <[f32]>::len) * 4) as u64;
        let bias_buf = pool.take(dev, bias_bytes, U::STORAGE | U::COPY_DST);
        if let Some(bias) = bias {
            self.queue
                .write_buffer(&bias_buf, 0, bytemuck::cast_slice(bias));
        }
        let layout = self.pipelines.matmul.get_bind_group_layout(0);
        let mut out = Vec::with_capacity(m * n);
        let mut result = Ok(());
        for row0 in (0..m).step_by(max_rows) {
            let rows = max_rows.min(m - row0);
            let a_bytes = (rows * k * 4) as u64;
            let c_bytes = (rows * n * 4) as u64;
            let a_buf = pool.take(dev, a_bytes.max(4), U::STORAGE | U::COPY_DST);
            let c_buf = pool.take(dev, c_bytes, U::STORAGE | U::COPY_SRC);
            let read = pool.take(dev, c_bytes, U::MAP_READ | U::COPY_DST);
            let dims_buf = pool.take(dev, 16, U::UNIFORM | U::COPY_DST);
            if k > 0 {
                self.queue.write_buffer(
                    &a_buf,
                    0,
                    bytemuck::cast_slice(&a[row0 * k..(row0 + rows) * k]),
                );
            }
            let dims = [rows as u32, n as u32, k as u32, u32::from(bias.is_some())];
            self.queue
                .write_buffer(&dims_buf, 0, bytemuck::cast_slice(&dims));
            let group = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("matmul"),
                layout: &layout,
                entries: &[
                    wgpu::BindGroupEntry {
                        binding: 0,
                        resource: binding(&a_buf, a_bytes),
                    },
                    wgpu::BindGroupEntry {
                        binding: 1,
                        resource: binding(&b_buf, b_bytes),
                    },
                    wgpu::BindGroupEntry {
                        binding: 2,
                        resource: binding(&bias_buf, bias_bytes),
                    },
                    wgpu::BindGroupEntry {
                        binding: 3,
                        resource: binding(&c_buf, c_bytes),
                    },
                    wgpu::BindGroupEntry {
                        binding: 4,
                        resource: binding(&dims_buf, 16),
                    },
                ],
            });
            let mut encoder = dev.create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("matmul"),
            });
            {
                let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor::default());
                pass.set_pipeline(&self.pipelines.matmul);
                pass.set_bind_group(0, &group, &[]);
                pass.dispatch_workgroups(n.div_ceil(TILE) as u32, rows.div_ceil(TILE) as u32, 1);
            }
            encoder.copy_buffer_to_buffer(&c_buf, 0, &read, 0, c_bytes);
            self.queue.submit([encoder.finish()]);
            read.slice(..c_bytes).map_async(wgpu::MapMode::Read, |_| {});
            result = self.wait().and_then(|()| {
                let view = read
                    .slice(..c_bytes)
                    .get_mapped_range()
                    .map_err(|e| GpuError::Operation(format!("reading the result back: {e}")))?;
                out.extend_from_slice(bytemuck::cast_slice(&view));
                Ok(())
            });
            read.unmap();
            for buf in [a_buf, c_buf, read, dims_buf] {
                pool.give(buf);
            }
            if result.is_err() {
                break;
            }
        }
        pool.give(b_buf);
        pool.give(bias_buf);
        result.map(|()| out)
    }
}
