// The relative-position term of the grid attention (NETWORK.md §2), added to
// the attention output of each query i of one head:
//   out_i += pe_w · (Σ_j a_ij P[i, j]) + pe_b,  P[i, j] = 0.5·[tx[x_i − x_j + gw − 1], ty[y_i − y_j + gh − 1]]
// a_ij is recomputed from q, k and the softmax statistics of the attention
// kernel; P is read from the two per-axis tables, never materialised.

const HD: u32 = {{HD}}u;

struct P { d: u32, hw: u32, gw: u32, gh: u32, heads: u32, scale: f32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> q: array<f32>;
@group(0) @binding(1) var<storage, read> k: array<f32>;
@group(0) @binding(2) var<storage, read> stats: array<f32>;
@group(0) @binding(3) var<storage, read> tx: array<f32>;
@group(0) @binding(4) var<storage, read> ty: array<f32>;
@group(0) @binding(5) var<storage, read> pe_w: array<f32>;
@group(0) @binding(6) var<storage, read> pe_b: array<f32>;
@group(0) @binding(7) var<storage, read_write> out: array<f32>;
@group(0) @binding(8) var<uniform> p: P;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let task = wid.y;
    let head = task % p.heads;
    let img = task / p.heads;
    let i = wid.x * 64u + li;
    if (i >= p.hw) {
        return;
    }
    let ch0 = head * HD;
    let base = (img * p.d + ch0) * p.hw;
    var qv: array<f32, HD>;
    for (var c = 0u; c < HD; c++) {
        qv[c] = q[base + c * p.hw + i];
    }
    let t = task * p.hw + i;
    let m = stats[2u * t];
    let inv = 1.0 / stats[2u * t + 1u];
    let xi = i % p.gw;
    let yi = i / p.gw;
    var feat: array<f32, 32>;
    for (var f = 0u; f < 32u; f++) {
        feat[f] = 0.0;
    }
    for (var j = 0u; j < p.hw; j++) {
        var dot = 0.0;
        for (var c = 0u; c < HD; c++) {
            dot = fma(qv[c], k[base + c * p.hw + j], dot);
        }
        let a = exp(dot * p.scale - m) * inv;
        let rx = (xi + p.gw - 1u - j % p.gw) * 16u;
        let ry = (yi + p.gh - 1u - j / p.gw) * 16u;
        for (var f = 0u; f < 16u; f++) {
            feat[f] = fma(a, tx[rx + f], feat[f]);
            feat[16u + f] = fma(a, ty[ry + f], feat[16u + f]);
        }
    }
    for (var c = 0u; c < HD; c++) {
        var s = 0.0;
        for (var f = 0u; f < 32u; f++) {
            s = fma(pe_w[c * 32u + f], feat[f], s);
        }
        out[base + c * p.hw + i] += 0.5 * s + pe_b[c];
    }
}
