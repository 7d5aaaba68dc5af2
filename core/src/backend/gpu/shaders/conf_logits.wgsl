// [logit(conf, 0.01), logit(occ, 0.01)]

struct P { len: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> conf: array<f32>;
@group(0) @binding(1) var<storage, read> occ: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
@group(0) @binding(3) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    out[i] = logit_eps(conf[i], 0.01);
    out[p.len + i] = logit_eps(occ[i], 0.01);
}
