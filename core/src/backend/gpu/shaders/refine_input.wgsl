// Global refinement input: mask = conf > 0.2,
// input = [disp/100·mask, logit(mask·conf, 0.1)].

struct P { len: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> disp: array<f32>;
@group(0) @binding(1) var<storage, read> conf: array<f32>;
@group(0) @binding(2) var<storage, read_write> input: array<f32>;
@group(0) @binding(3) var<storage, read_write> mask: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    let m = select(0.0, 1.0, conf[i] > 0.2);
    mask[i] = m;
    input[i] = disp[i] / 100.0 * m;
    input[p.len + i] = logit_eps(m * conf[i], 0.1);
}
