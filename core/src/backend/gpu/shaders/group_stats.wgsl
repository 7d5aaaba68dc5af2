// Mean and 1/sqrt(var + eps) of each contiguous group of `per` values, one
// workgroup per group; compensated sums keep large groups accurate.

// This dispatch covers groups g0 .. g0 + total; its first group starts at
// x_off in the bound window of x.
struct P { per: u32, eps: f32, total: u32, g0: u32, x_off: u32, _p0: u32, _p1: u32, _p2: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read_write> stats: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

var<workgroup> part: array<f32, 256>;

fn reduce(li: u32, v: f32) -> f32 {
    part[li] = v;
    workgroupBarrier();
    for (var s = 128u; s > 0u; s >>= 1u) {
        if (li < s) {
            part[li] += part[li + s];
        }
        workgroupBarrier();
    }
    let total = part[0];
    workgroupBarrier();
    return total;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let g = wid.x + wid.y * 65535u;
    if (g >= p.total) {
        return;
    }
    let base = p.x_off + g * p.per;
    var sum = 0.0;
    var comp = 0.0;
    for (var i = li; i < p.per; i += 256u) {
        let t = x[base + i] - comp;
        let s = sum + t;
        comp = (s - sum) - t;
        sum = s;
    }
    let mean = reduce(li, sum) / f32(p.per);
    sum = 0.0;
    comp = 0.0;
    for (var i = li; i < p.per; i += 256u) {
        let d = x[base + i] - mean;
        let t = d * d - comp;
        let s = sum + t;
        comp = (s - sum) - t;
        sum = s;
    }
    let var_ = reduce(li, sum) / f32(p.per);
    if (li == 0u) {
        stats[2u * (p.g0 + g)] = mean;
        stats[2u * (p.g0 + g) + 1u] = inverseSqrt(var_ + p.eps);
    }
}
