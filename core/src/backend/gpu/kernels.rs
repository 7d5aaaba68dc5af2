//! The compute kernels of the wgpu backend: WGSL sources, their binding
//! layouts, compiled pipelines (built on first use and kept) and one
//! dispatch helper.
//!
//! Every kernel is a WGSL file with one entry point `main`. Its bindings are,
//! in order, `reads` read-only storage buffers, `writes` read-write storage
//! buffers, then one uniform block of parameters (at most [`PARAM_WORDS`]
//! 32-bit words). A common prelude (activations, erf, the linear thread id)
//! is prepended to each source; `{{NAME}}` placeholders are replaced by
//! compile-time constants (the attention head size) so a kernel can keep
//! fixed-size arrays in registers. `T` is an alias for the element type of
//! the matrix kernels' products: `f32`, or `f16` with the constant [`F16`].

use std::collections::HashMap;
use std::num::NonZeroU64;
use std::sync::Mutex;

use super::device::GpuError;

/// Words in a kernel's parameter block.
pub(crate) const PARAM_WORDS: usize = 32;

/// The constant that selects half-precision products (`("F16", 1)`) in the
/// matrix kernels; it needs the device feature `SHADER_F16`.
pub(crate) const F16: &str = "F16";

/// Threads per workgroup of the one-dimensional kernels.
pub(crate) const GROUP: u32 = 256;

/// A kernel: its source and binding counts.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Kernel {
    pub name: &'static str,
    pub source: &'static str,
    pub reads: u32,
    pub writes: u32,
}

macro_rules! kernel {
    ($ident:ident, $file:literal, $reads:expr, $writes:expr) => {
        pub(crate) const $ident: Kernel = Kernel {
            name: $file,
            source: include_str!(concat!("shaders/", $file, ".wgsl")),
            reads: $reads,
            writes: $writes,
        };
    };
    // A matrix kernel: the shared tile product first.
    ($ident:ident, $file:literal, $reads:expr, $writes:expr, tiled) => {
        pub(crate) const $ident: Kernel = Kernel {
            name: $file,
            source: concat!(
                include_str!("shaders/tiles.wgsl"),
                include_str!(concat!("shaders/", $file, ".wgsl"))
            ),
            reads: $reads,
            writes: $writes,
        };
    };
}

kernel!(CONV2D, "conv2d", 3, 1, tiled);
kernel!(GEMM, "gemm", 3, 1, tiled);
kernel!(CONV_T_BLOCK, "conv_t_block", 3, 1);
kernel!(UNARY, "unary", 1, 1);
kernel!(BINARY, "binary", 1, 1);
kernel!(MIX, "mix", 3, 1);
kernel!(COPY_PLANES, "copy_planes", 1, 1);
kernel!(GROUP_STATS, "group_stats", 1, 1);
kernel!(GROUP_APPLY, "group_apply", 4, 1);
kernel!(LAYER_NORM, "layer_norm", 3, 1);
kernel!(AVG_POOL2, "avg_pool2", 1, 1);
kernel!(UPSAMPLE2, "upsample2", 1, 1);
kernel!(ATTENTION, "attention", 3, 2);
kernel!(ATTENTION_POSITION, "attention_position", 7, 1);
kernel!(SINKHORN, "sinkhorn", 0, 2);
kernel!(MATCH_OUTPUT, "match_output", 3, 4);
kernel!(CORRELATION, "correlation", 3, 2);
kernel!(REFINE_INPUT, "refine_input", 2, 2);
kernel!(REFINE_MERGE, "refine_merge", 3, 2);
kernel!(CONF_LOGITS, "conf_logits", 2, 1);
kernel!(LOCAL_UPDATE, "local_update", 4, 5);
kernel!(CONVEX, "convex", 2, 1);
kernel!(PREPARE, "prepare", 2, 1);
kernel!(REMAP, "remap", 2, 1);
kernel!(BORDER_CELLS, "border_cells", 2, 1);

const PRELUDE: &str = include_str!("shaders/prelude.wgsl");

/// A kernel's name and the constants substituted into it.
type KernelKey = (&'static str, Vec<(&'static str, u32)>);

/// Pipelines by kernel name and constants.
#[derive(Debug, Default)]
pub(crate) struct Kernels {
    compiled: Mutex<HashMap<KernelKey, Compiled>>,
}

#[derive(Debug, Clone)]
pub(crate) struct Compiled {
    pub pipeline: wgpu::ComputePipeline,
    pub layout: wgpu::BindGroupLayout,
}

impl Kernels {
    /// The pipeline of `kernel` with `constants` substituted, compiled once.
    pub(crate) fn get(
        &self,
        device: &wgpu::Device,
        kernel: Kernel,
        constants: &[(&'static str, u32)],
    ) -> Result<Compiled, GpuError> {
        let key = (kernel.name, constants.to_vec());
        let mut map = self
            .compiled
            .lock()
            .map_err(|_| GpuError::Operation("kernel cache poisoned".into()))?;
        if let Some(c) = map.get(&key) {
            return Ok(c.clone());
        }
        // ("F16", 1) asks for the half-precision variant of the products.
        let half = constants.contains(&(F16, 1));
        let header = if half {
            "enable f16;\nalias T = f16;\n"
        } else {
            "alias T = f32;\n"
        };
        let mut source = format!("{header}{PRELUDE}\n{}", kernel.source);
        for (name, value) in constants {
            source = source.replace(&format!("{{{{{name}}}}}"), &value.to_string());
        }
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(kernel.name),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
        let storage = |binding: u32, read_only: bool| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Storage { read_only },
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let buffers = kernel.reads + kernel.writes;
        let mut entries: Vec<_> = (0..buffers).map(|b| storage(b, b < kernel.reads)).collect();
        entries.push(wgpu::BindGroupLayoutEntry {
            binding: buffers,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        });
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some(kernel.name),
            entries: &entries,
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(kernel.name),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some(kernel.name),
            layout: Some(&pipeline_layout),
            module: &module,
            entry_point: Some("main"),
            compilation_options: Default::default(),
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(GpuError::Operation(format!(
                "compiling kernel {}: {e}",
                kernel.name
            )));
        }
        let compiled = Compiled { pipeline, layout };
        map.insert(key, compiled.clone());
        Ok(compiled)
    }
}

/// A storage binding: `size` bytes of `buffer` from byte `offset`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Bind<'a> {
    pub buffer: &'a wgpu::Buffer,
    pub offset: u64,
    pub size: u64,
}

impl<'a> Bind<'a> {
    /// The first `size` bytes of `buffer`.
    pub(crate) fn start(buffer: &'a wgpu::Buffer, size: u64) -> Self {
        Bind {
            buffer,
            offset: 0,
            size,
        }
    }

    /// The resource (at least 4 bytes: empty tensors still bind something).
    pub(crate) fn resource(&self) -> wgpu::BindingResource<'a> {
        let size = self
            .size
            .max(4)
            .min(self.buffer.size().saturating_sub(self.offset));
        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer: self.buffer,
            offset: self.offset,
            size: NonZeroU64::new(size),
        })
    }
}

/// A parameter block: up to [`PARAM_WORDS`] words, floats by their bits.
#[derive(Clone, Debug, Default)]
pub(crate) struct Params(pub Vec<u32>);

impl Params {
    pub(crate) fn new() -> Self {
        Params(Vec::with_capacity(PARAM_WORDS))
    }
    pub(crate) fn u(mut self, v: usize) -> Self {
        self.0.push(v as u32);
        self
    }
    pub(crate) fn f(mut self, v: f32) -> Self {
        self.0.push(v.to_bits());
        self
    }
}

/// Workgroup counts for `groups` workgroups of a 1-D kernel: folded into a
/// second dimension beyond the per-dimension limit (the prelude's
/// `linear_id` undoes it).
pub(crate) fn grid_1d(groups: u64) -> (u32, u32) {
    const MAX: u64 = 65535;
    if groups <= MAX {
        (groups.max(1) as u32, 1)
    } else {
        (MAX as u32, groups.div_ceil(MAX) as u32)
    }
}
