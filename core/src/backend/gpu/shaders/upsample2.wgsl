// Bilinear ×2 upsampling, align_corners = false. x_off / y_off: where the
// first plane of this dispatch starts in the bound windows.

struct P { planes: u32, h: u32, w: u32, x_off: u32, y_off: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> y: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

// Source taps and weight of output coordinate o along an axis of n.
fn taps(o: u32, n: u32) -> vec3<f32> {
    let src = max((f32(o) + 0.5) * 0.5 - 0.5, 0.0);
    let i0 = min(u32(floor(src)), n - 1u);
    let i1 = min(i0 + 1u, n - 1u);
    return vec3<f32>(f32(i0), f32(i1), src - f32(i0));
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let ho = p.h * 2u;
    let wo = p.w * 2u;
    if (idx >= p.planes * ho * wo) {
        return;
    }
    let ox = idx % wo;
    let oy = (idx / wo) % ho;
    let q = idx / (wo * ho);
    let tx = taps(ox, p.w);
    let ty = taps(oy, p.h);
    let base = p.x_off + q * p.h * p.w;
    let x0 = u32(tx.x);
    let x1 = u32(tx.y);
    let y0 = u32(ty.x);
    let y1 = u32(ty.y);
    let top = x[base + y0 * p.w + x0] * (1.0 - tx.z) + x[base + y0 * p.w + x1] * tx.z;
    let bot = x[base + y1 * p.w + x0] * (1.0 - tx.z) + x[base + y1 * p.w + x1] * tx.z;
    y[p.y_off + idx] = top * (1.0 - ty.z) + bot * ty.z;
}
