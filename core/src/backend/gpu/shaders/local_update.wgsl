// One refinement update: raw = disp + delta, disp = max(raw, 0) when
// clamping, conf = σ(dc + cl), occ_raw = σ(do + ol), occ = occ_raw where the
// match column x − disp lies inside the image, else 0.

struct P { len: u32, w: u32, clamp: u32, _p: u32 }

@group(0) @binding(0) var<storage, read> disp: array<f32>;
@group(0) @binding(1) var<storage, read> delta: array<f32>;
@group(0) @binding(2) var<storage, read> upd: array<f32>;
@group(0) @binding(3) var<storage, read> logits: array<f32>;
@group(0) @binding(4) var<storage, read_write> disp_raw: array<f32>;
@group(0) @binding(5) var<storage, read_write> disp_out: array<f32>;
@group(0) @binding(6) var<storage, read_write> conf: array<f32>;
@group(0) @binding(7) var<storage, read_write> occ_raw: array<f32>;
@group(0) @binding(8) var<storage, read_write> occ: array<f32>;
@group(0) @binding(9) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    let raw = disp[i] + delta[i];
    let d = select(raw, max(raw, 0.0), p.clamp != 0u);
    let o = sigmoid(upd[p.len + i] + logits[p.len + i]);
    disp_raw[i] = raw;
    disp_out[i] = d;
    conf[i] = sigmoid(upd[i] + logits[i]);
    occ_raw[i] = o;
    occ[i] = select(0.0, o, f32(i % p.w) - d >= 0.0);
}
