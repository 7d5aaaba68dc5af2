// LayerNorm over the channels of each pixel, one thread per pixel (reads are
// coalesced across neighbouring pixels). affine = 0: no weight and bias.

struct P { n: u32, c: u32, hw: u32, affine: u32, eps: f32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> g: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    if (idx >= p.n * p.hw) {
        return;
    }
    let img = idx / p.hw;
    let px = idx % p.hw;
    let base = img * p.c * p.hw + px;
    var mean = 0.0;
    for (var c = 0u; c < p.c; c++) {
        mean += x[base + c * p.hw];
    }
    mean /= f32(p.c);
    var var_ = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let d = x[base + c * p.hw] - mean;
        var_ += d * d;
    }
    let inv = inverseSqrt(var_ / f32(p.c) + p.eps);
    for (var c = 0u; c < p.c; c++) {
        var v = (x[base + c * p.hw] - mean) * inv;
        if (p.affine != 0u) {
            v = v * g[c] + b[c];
        }
        y[base + c * p.hw] = v;
    }
}
