// 2×2 average pooling, stride 2. x_off / y_off: where the first plane of
// this dispatch starts in the bound windows.

struct P { planes: u32, h: u32, w: u32, x_off: u32, y_off: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let ho = p.h / 2u;
    let wo = p.w / 2u;
    if (idx >= p.planes * ho * wo) {
        return;
    }
    let ox = idx % wo;
    let oy = (idx / wo) % ho;
    let q = idx / (wo * ho);
    let s = p.x_off + q * p.h * p.w + 2u * oy * p.w + 2u * ox;
    y[p.y_off + idx] = (x[s] + x[s + 1u] + x[s + p.w] + x[s + p.w + 1u]) * 0.25;
}
