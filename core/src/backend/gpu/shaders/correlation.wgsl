// Correlation lookups of radius 4 (NETWORK.md §6), one thread per pixel,
// from the features directly: corr1[k] = L_i · lerp(R)(i − d + k − 4) and
// corr2[k] = L_i · lerp(R2)(i/2 − d/2 + k − 4), R2 the pairwise means of R;
// taps outside the row count 0.

struct P { c: u32, h: u32, w: u32, _p: u32 }

@group(0) @binding(0) var<storage, read> lf: array<f32>;
@group(0) @binding(1) var<storage, read> rf: array<f32>;
@group(0) @binding(2) var<storage, read> disp: array<f32>;
@group(0) @binding(3) var<storage, read_write> c1: array<f32>;
@group(0) @binding(4) var<storage, read_write> c2: array<f32>;
@group(0) @binding(5) var<uniform> p: P;

fn dot_full(px: u32, row: u32, j: u32) -> f32 {
    let hw = p.h * p.w;
    var acc = 0.0;
    for (var c = 0u; c < p.c; c++) {
        acc += lf[c * hw + px] * rf[c * hw + row * p.w + j];
    }
    return acc;
}

fn dot_half(px: u32, row: u32, j: u32) -> f32 {
    let hw = p.h * p.w;
    var acc = 0.0;
    for (var c = 0u; c < p.c; c++) {
        let r = rf[c * hw + row * p.w + 2u * j];
        let r1 = rf[c * hw + row * p.w + 2u * j + 1u];
        acc += lf[c * hw + px] * ((r + r1) * 0.5);
    }
    return acc;
}

fn dot_at(px: u32, row: u32, j: u32, half: bool) -> f32 {
    if (half) {
        return dot_half(px, row, j);
    }
    return dot_full(px, row, j);
}

// Σ over the two linear-interpolation taps of x inside 0..len.
fn lookup(px: u32, row: u32, x: f32, len: u32, half: bool) -> f32 {
    let x0 = floor(x);
    let frac = x - x0;
    var v = 0.0;
    if (x0 >= 0.0 && x0 < f32(len)) {
        let wt = 1.0 - frac;
        if (wt != 0.0) {
            v += wt * dot_at(px, row, u32(x0), half);
        }
    }
    let x1 = x0 + 1.0;
    if (x1 >= 0.0 && x1 < f32(len)) {
        if (frac != 0.0) {
            v += frac * dot_at(px, row, u32(x1), half);
        }
    }
    return v;
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let px = linear_id(wid, nwg, li);
    let hw = p.h * p.w;
    if (px >= hw) {
        return;
    }
    let row = px / p.w;
    let i = px % p.w;
    let d = disp[px];
    let w2 = p.w / 2u;
    for (var k = 0u; k < 9u; k++) {
        let off = f32(k) - 4.0;
        c1[k * hw + px] = lookup(px, row, f32(i) - d + off, p.w, false);
        c2[k * hw + px] = lookup(px, row, f32(i) / 2.0 - d / 2.0 + off, w2, true);
    }
}
