// Convolution as an implicit GEMM, one image per z:
//   out[z, m, n] = act(bias[m] + Σ_k W(m, k) · X(z, k, n))
// m = output channel, n = output pixel (oy·wo + ox), k = (ci, ky, kx).
// The tiles are tiles.wgsl's: 16-deep slices of W and of the im2col matrix
// are staged in workgroup memory, the im2col matrix is never stored.
// `transposed`: W is a stride-1 transposed convolution's [ci, co, kh, kw]
// weight read flipped (the padding passed is already kh−1−pad).
// Banded use (tensors beyond the binding limit): this dispatch computes the
// `ho` output rows from `oy_base` on, reading input rows `iy_base` ..
// `iy_base + h_win` from a slice; `h` is the whole input's height, so the
// zero padding is only applied at the real image borders.

struct P {
    co: u32, ci: u32, h: u32, w: u32,
    kh: u32, kw: u32, stride: u32, ph: u32,
    pw: u32, ho: u32, wo: u32, has_bias: u32,
    act: u32, transposed: u32, n_base: u32, h_win: u32,
    iy_base: u32, oy_base: u32, _p0: u32, _p1: u32,
}

@group(0) @binding(0) var<storage, read> x: array<f32>;
@group(0) @binding(1) var<storage, read> wt: array<f32>;
@group(0) @binding(2) var<storage, read> bias: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

fn load_w(m: u32, k: u32) -> f32 {
    let kk = p.kh * p.kw;
    let kdim = p.ci * kk;
    if (m >= p.co || k >= kdim) {
        return 0.0;
    }
    if (p.transposed == 0u) {
        return wt[m * kdim + k];
    }
    let c = k / kk;
    let r = k % kk;
    let ky = r / p.kw;
    let kx = r % p.kw;
    return wt[((c * p.co + m) * p.kh + (p.kh - 1u - ky)) * p.kw + (p.kw - 1u - kx)];
}

fn load_x(z: u32, k: u32, n: u32) -> f32 {
    let kk = p.kh * p.kw;
    let npix = p.ho * p.wo;
    if (k >= p.ci * kk || n >= npix) {
        return 0.0;
    }
    let c = k / kk;
    if (kk == 1u && p.stride == 1u && p.ph == 0u && p.pw == 0u) {
        return x[(z * p.ci + c) * p.h_win * p.w + (p.oy_base - p.iy_base) * p.w + n];
    }
    let r = k % kk;
    let ky = r / p.kw;
    let kx = r % p.kw;
    let oy = p.oy_base + n / p.wo;
    let ox = n % p.wo;
    let iy = i32(oy * p.stride + ky) - i32(p.ph);
    let ix = i32(ox * p.stride + kx) - i32(p.pw);
    if (iy < 0 || ix < 0 || iy >= i32(p.h) || ix >= i32(p.w)) {
        return 0.0;
    }
    return x[((z * p.ci + c) * p.h_win + u32(iy) - p.iy_base) * p.w + u32(ix)];
}

@compute @workgroup_size(16, 16)
fn main(@builtin(local_invocation_id) lid: vec3<u32>,
        @builtin(local_invocation_index) li: u32,
        @builtin(workgroup_id) wid: vec3<u32>) {
    let z = wid.z;
    let m0 = wid.y * 64u;
    let n0 = p.n_base + wid.x * 64u;
    let kdim = p.ci * p.kh * p.kw;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) {
        acc[i] = 0.0;
    }
    for (var k0 = 0u; k0 < kdim; k0 += 16u) {
        for (var r = 0u; r < 4u; r++) {
            let e = li + 256u * r;
            tile_a[e % 16u][e / 16u] = T(load_w(m0 + e / 16u, k0 + e % 16u));
            tile_b[e / 64u][e % 64u] = T(load_x(z, k0 + e / 64u, n0 + e % 64u));
        }
        workgroupBarrier();
        accumulate_slice(lid, &acc);
        workgroupBarrier();
    }
    let npix = p.ho * p.wo;
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + lid.y + 16u * i;
        if (m >= p.co) {
            continue;
        }
        var b0 = 0.0;
        if (p.has_bias != 0u) {
            b0 = bias[m];
        }
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + lid.x + 16u * j;
            if (n < npix) {
                y[(z * p.co + m) * npix + n] = activate(acc[i * 4u + j] + b0, p.act);
            }
        }
    }
}
