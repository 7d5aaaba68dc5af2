// raw = mask·disp + (1 − mask)·update with mask = conf > 0.2; out = max(raw, 0)
// when clamping.

struct P { len: u32, clamp: u32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> disp: array<f32>;
@group(0) @binding(1) var<storage, read> conf: array<f32>;
@group(0) @binding(2) var<storage, read> update: array<f32>;
@group(0) @binding(3) var<storage, read_write> raw: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;
@group(0) @binding(5) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    let m = select(0.0, 1.0, conf[i] > 0.2);
    let r = m * disp[i] + (1.0 - m) * update[i];
    raw[i] = r;
    out[i] = select(r, max(r, 0.0), p.clamp != 0u);
}
