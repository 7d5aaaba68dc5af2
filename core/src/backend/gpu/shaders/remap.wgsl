// A raw 8-bit image sampled bilinearly at every entry of a remap table
// (rectify.rs `remap_bilinear`): neighbours outside the image count as 0,
// zero weights are skipped, the sum is rounded half up and clamped. One
// thread per output word (4 bytes of the packed rectified rows).

struct P {
    width: u32, height: u32, stride: u32, channels: u32,
    out_bytes: u32,
}

@group(0) @binding(0) var<storage, read> raw: array<u32>;
// (x, y) source position of each output pixel.
@group(0) @binding(1) var<storage, read> map: array<vec2<f32>>;
@group(0) @binding(2) var<storage, read_write> out: array<u32>;
@group(0) @binding(3) var<uniform> p: P;

fn byte_at(i: u32) -> f32 {
    return f32((raw[i / 4u] >> (8u * (i % 4u))) & 255u);
}

fn sample(pixel: u32, c: u32) -> u32 {
    let at = map[pixel];
    let x = at.x;
    let y = at.y;
    // Beyond one pixel outside every neighbour is 0 (also NaN).
    if (!(x > -1.0 && y > -1.0 && x < f32(p.width) && y < f32(p.height))) {
        return 0u;
    }
    let fx = floor(x);
    let fy = floor(y);
    let ax = x - fx;
    let ay = y - fy;
    let x0 = i32(fx);
    let y0 = i32(fy);
    var acc = 0.0;
    for (var dy = 0; dy < 2; dy++) {
        var wy = 1.0 - ay;
        if (dy == 1) {
            wy = ay;
        }
        for (var dx = 0; dx < 2; dx++) {
            var wx = 1.0 - ax;
            if (dx == 1) {
                wx = ax;
            }
            let w = wx * wy;
            let sx = x0 + dx;
            let sy = y0 + dy;
            if (w == 0.0 || sx < 0 || sy < 0 || sx >= i32(p.width) || sy >= i32(p.height)) {
                continue;
            }
            acc += w * byte_at(u32(sy) * p.stride + u32(sx) * p.channels + c);
        }
    }
    return u32(clamp(floor(acc + 0.5), 0.0, 255.0));
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let word = linear_id(wid, nwg, li);
    if (word * 4u >= p.out_bytes) {
        return;
    }
    var packed = 0u;
    for (var b = 0u; b < 4u; b++) {
        let i = word * 4u + b;
        if (i >= p.out_bytes) {
            break;
        }
        packed |= sample(i / p.channels, i % p.channels) << (8u * b);
    }
    out[word] = packed;
}
