// y = (x − mean_g)·inv_g·weight[c] + bias[c] for channel c in group g.
// x and y are bound from element `base` of the tensor on.

struct P { len: u32, plane: u32, channels: u32, per_group: u32, base: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> stats: array<f32>;
@group(0) @binding(2) var<storage, read> weight: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;
@group(0) @binding(5) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    let q = (p.base + i) / p.plane; // image·channels + channel
    let c = q % p.channels;
    let groups = p.channels / p.per_group;
    let g = (q / p.channels) * groups + c / p.per_group;
    y[i] = (x[i] - stats[2u * g]) * stats[2u * g + 1u] * weight[c] + bias[c];
}
