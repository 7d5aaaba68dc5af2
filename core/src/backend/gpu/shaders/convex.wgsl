// Convex 3×3 combination (NETWORK.md §7): output pixel (Y, X) is the
// softmax(mask[:, Y, X])-weighted sum of the replicate-padded 3×3
// neighbourhood of source pixel (Y/f, X/f), each value scaled first.
// This dispatch computes `rows` output rows from `oy_base` on; `mask` and
// `out` hold just those rows.

struct P { h: u32, w: u32, factor: u32, scale: f32, oy_base: u32, rows: u32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> values: array<f32>;
@group(0) @binding(1) var<storage, read> mask: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
@group(0) @binding(3) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let mw = p.w * p.factor;
    let plane = p.rows * mw;
    if (idx >= plane) {
        return;
    }
    let oy = p.oy_base + idx / mw;
    let ox = idx % mw;
    let sy = oy / p.factor;
    let sx = ox / p.factor;
    var l: array<f32, 9>;
    var mx = -3.0e38;
    for (var k = 0u; k < 9u; k++) {
        l[k] = mask[k * plane + idx];
        mx = max(mx, l[k]);
    }
    var sum = 0.0;
    for (var k = 0u; k < 9u; k++) {
        l[k] = exp(l[k] - mx);
        sum += l[k];
    }
    let ys = array<u32, 3>(select(0u, sy - 1u, sy > 0u), sy, min(sy + 1u, p.h - 1u));
    let xs = array<u32, 3>(select(0u, sx - 1u, sx > 0u), sx, min(sx + 1u, p.w - 1u));
    var acc = 0.0;
    for (var dy = 0u; dy < 3u; dy++) {
        for (var dx = 0u; dx < 3u; dx++) {
            acc += (l[dy * 3u + dx] / sum) * (values[ys[dy] * p.w + xs[dx]] * p.scale);
        }
    }
    out[idx] = acc;
}
