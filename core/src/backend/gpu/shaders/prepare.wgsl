// The network input of one image from its raw 8-bit pixels: planar RGB on
// the padded canvas, the border from the blurred cells (padding.rs), then
// normalised to [-1, 1] as (v / 255 − 0.5) · 2.
// Pixel orders: 0 RGB, 1 BGR, 2 gray (bytes per pixel 3, 3, 1).

struct P {
    width: u32, height: u32, stride: u32, order: u32,
    wp: u32, hp: u32, left: u32, top: u32,
    ny: u32, nx: u32, scale_y: f32, scale_x: f32,

}

@group(0) @binding(0) var<storage, read> raw: array<u32>;
@group(0) @binding(1) var<storage, read> cells: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;
@group(0) @binding(3) var<uniform> p: P;

fn byte_at(i: u32) -> f32 {
    return f32((raw[i / 4u] >> (8u * (i % 4u))) & 255u);
}

// Bilinear taps of output o from n cells (padding.rs `upsample_taps`).
fn taps(o: u32, n: u32, scale: f32) -> vec3<f32> {
    let src = max((f32(o) + 0.5) * scale - 0.5, 0.0);
    let i0 = min(u32(floor(src)), n - 1u);
    let i1 = min(i0 + 1u, n - 1u);
    return vec3<f32>(f32(i0), f32(i1), src - f32(i0));
}

fn cell(c: u32, y: u32, x: u32) -> f32 {
    return cells[(c * p.ny + y) * p.nx + x];
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let plane = p.wp * p.hp;
    if (idx >= 3u * plane) {
        return;
    }
    let c = idx / plane;
    let y = (idx % plane) / p.wp;
    let x = idx % p.wp;
    var v: f32;
    let ix = i32(x) - i32(p.left);
    let iy = i32(y) - i32(p.top);
    if (ix >= 0 && iy >= 0 && ix < i32(p.width) && iy < i32(p.height)) {
        let row = u32(iy) * p.stride;
        if (p.order == 2u) {
            v = byte_at(row + u32(ix));
        } else {
            var ch = c;
            if (p.order == 1u) {
                ch = 2u - c;
            }
            v = byte_at(row + 3u * u32(ix) + ch);
        }
    } else {
        let ty = taps(y, p.ny, p.scale_y);
        let tx = taps(x, p.nx, p.scale_x);
        let y0 = u32(ty.x);
        let y1 = u32(ty.y);
        let x0 = u32(tx.x);
        let x1 = u32(tx.y);
        let top = cell(c, y0, x0) * (1.0 - tx.z) + cell(c, y0, x1) * tx.z;
        let bot = cell(c, y1, x0) * (1.0 - tx.z) + cell(c, y1, x1) * tx.z;
        v = top * (1.0 - ty.z) + bot * ty.z;
    }
    out[idx] = (v / 255.0 - 0.5) * 2.0;
}
