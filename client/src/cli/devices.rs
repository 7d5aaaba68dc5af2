//! `s2m2 devices`: the GPU adapters wgpu finds, with their limits and features.

use std::fmt::Write as _;

use clap::Args;
use s2m2_core::backend::gpu::list_adapters;

use super::{Outcome, emit};

#[derive(Debug, Args)]
pub struct DevicesArgs {
    /// The list as JSON on stdout.
    #[arg(long)]
    json: bool,
}

pub fn run(args: DevicesArgs) -> anyhow::Result<Outcome> {
    let adapters = list_adapters();
    if args.json {
        emit(&format!("{}\n", serde_json::to_string_pretty(&adapters)?))?;
        return Ok(Outcome::Success);
    }
    let mut out = String::new();
    if adapters.is_empty() {
        out.push_str(
            "no GPU adapter found (on Debian, `apt-get install mesa-vulkan-drivers libvulkan1` \
             adds the software one, lavapipe)\n",
        );
    }
    let mib = |b: u64| b as f64 / (1024.0 * 1024.0);
    for (i, a) in adapters.iter().enumerate() {
        let _ = writeln!(
            out,
            "{i}: {} ({}, {}{}), driver {} {}",
            a.name,
            a.backend,
            a.device_type,
            if a.software { ", software" } else { "" },
            a.driver,
            a.driver_info
        );
        let _ = writeln!(
            out,
            "   storage binding {:.0} MiB, buffer {:.0} MiB, workgroup storage {} KiB, \
             {} invocations/workgroup, {} workgroups/dimension, {} storage buffers/stage",
            mib(a.max_storage_buffer_binding_size),
            mib(a.max_buffer_size),
            a.max_compute_workgroup_storage_size / 1024,
            a.max_compute_invocations_per_workgroup,
            a.max_compute_workgroups_per_dimension,
            a.max_storage_buffers_per_shader_stage
        );
        let _ = writeln!(
            out,
            "   features: shader-f16 {}, timestamp-query {}, subgroup {}",
            yes(a.shader_f16),
            yes(a.timestamp_query),
            yes(a.subgroup)
        );
    }
    emit(&out)?;
    Ok(Outcome::Success)
}

fn yes(b: bool) -> &'static str {
    if b { "yes" } else { "no" }
}
