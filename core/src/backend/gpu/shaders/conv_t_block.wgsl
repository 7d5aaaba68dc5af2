// Transposed convolution with kernel = stride and no padding: every input
// pixel paints its own s×s block of the output.
//   y[z, o, Y, X] = act(bias[o] + Σ_i x[z, i, Y/s, X/s] · w[i, o, Y%s, X%s])

struct P { n: u32, ci: u32, co: u32, h: u32, w: u32, s: u32, has_bias: u32, act: u32 }

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> wt: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let ho = p.h * p.s;
    let wo = p.w * p.s;
    if (idx >= p.n * p.co * ho * wo) {
        return;
    }
    let xx = idx % wo;
    let yy = (idx / wo) % ho;
    let o = (idx / (wo * ho)) % p.co;
    let z = idx / (wo * ho * p.co);
    let src = (yy / p.s) * p.w + xx / p.s;
    let tap = (yy % p.s) * p.s + xx % p.s;
    var acc = 0.0;
    for (var i = 0u; i < p.ci; i++) {
        acc = fma(x[(z * p.ci + i) * p.h * p.w + src], wt[(i * p.co + o) * p.s * p.s + tap], acc);
    }
    if (p.has_bias != 0u) {
        acc += bias[o];
    }
    y[idx] = activate(acc, p.act);
}
