// Batched strided matrix product, one batch item per z:
//   C(z, m, n) = act(Σ_k A(z, m, k) · B(z, k, n) + bias)
// with A(z, m, k) = a[a_off + z·a_z + m·a_m + k·a_k] and likewise B and C,
// bias per m (bias_mode 1) or per n (2). The tiles are tiles.wgsl's.

struct P {
    m: u32, n: u32, k: u32, act: u32,
    a_off: u32, a_z: u32, a_m: u32, a_k: u32,
    b_off: u32, b_z: u32, b_k: u32, b_n: u32,
    c_off: u32, c_z: u32, c_m: u32, c_n: u32,
    bias_mode: u32, n_base: u32, _p0: u32, _p1: u32,
}

@group(0) @binding(0) var<storage, read> a: array<f32>;
@group(0) @binding(1) var<storage, read> b: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> c: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

fn load_a(z: u32, m: u32, k: u32) -> f32 {
    if (m >= p.m || k >= p.k) {
        return 0.0;
    }
    return a[p.a_off + z * p.a_z + m * p.a_m + k * p.a_k];
}

fn load_b(z: u32, k: u32, n: u32) -> f32 {
    if (k >= p.k || n >= p.n) {
        return 0.0;
    }
    return b[p.b_off + z * p.b_z + k * p.b_k + n * p.b_n];
}

@compute @workgroup_size(16, 16)
fn main(@builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(workgroup_id) wid: vec3<u32>) {
    let z = wid.z;
    let m0 = wid.y * 64u;
    let n0 = p.n_base + wid.x * 64u;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = 0.0;
    }
    for (var k0 = 0u; k0 < p.k; k0 += 16u) {
        for (var r = 0u; r < 4u; r++) {
            let e = li + 256u * r;
            tile_a[e % 16u][e / 16u] = T(load_a(z, m0 + e / 16u, k0 + e % 16u));
            tile_b[e / 64u][e % 64u] = T(load_b(z, k0 + e / 64u, n0 + e % 64u));
        }
        workgroupBarrier();
        accumulate_slice(lid, &acc);
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + lid.y + 16u * i;
        if (m >= p.m) {
            continue;
        }
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + lid.x + 16u * j;
            if (n < p.n) {
                var v = acc[i * 4u + j];
                if (p.bias_mode == 1u) {
                    v += bias[m];
                } else if (p.bias_mode == 2u) {
                    v += bias[n];
                }
                c[p.c_off + z * p.c_z + m * p.c_m + n * p.c_n] = activate(v, p.act);
            }
        }
    }
}
