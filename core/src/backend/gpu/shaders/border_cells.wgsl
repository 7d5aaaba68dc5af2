// The blurred border's cells (padding.rs `BorderCells::new`) from an 8-bit
// image already on the device: the mean of each cell's block of the padded
// canvas (0 outside the image), summed in the host's order. One thread per
// channel and cell. Pixel orders: 0 RGB, 1 BGR, 2 gray.

struct P {
    width: u32, height: u32, stride: u32, order: u32,
    left: u32, top: u32, ny: u32, nx: u32,
}

@group(0) @binding(0) var<storage, read> img: array<u32>;
// [y0, y1) of the ny cell rows, then [x0, x1) of the nx cell columns.
@group(0) @binding(1) var<storage, read> ranges: array<u32>;
@group(0) @binding(2) var<storage, read_write> cells: array<f32>;
@group(0) @binding(3) var<uniform> p: P;

fn byte_at(i: u32) -> f32 {
    return f32((img[i / 4u] >> (8u * (i % 4u))) & 255u);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    let per = p.ny * p.nx;
    if (idx >= 3u * per) {
        return;
    }
    let c = idx / per;
    let cy = (idx % per) / p.nx;
    let cx = idx % p.nx;
    let y0 = ranges[2u * cy];
    let y1 = ranges[2u * cy + 1u];
    let x0 = ranges[2u * p.ny + 2u * cx];
    let x1 = ranges[2u * p.ny + 2u * cx + 1u];
    var ch = c;
    if (p.order == 1u) {
        ch = 2u - c;
    }
    var sum = 0.0;
    for (var y = y0; y < y1; y++) {
        for (var x = x0; x < x1; x++) {
            let ix = i32(x) - i32(p.left);
            let iy = i32(y) - i32(p.top);
            var v = 0.0;
            if (ix >= 0 && iy >= 0 && ix < i32(p.width) && iy < i32(p.height)) {
                let row = u32(iy) * p.stride;
                if (p.order == 2u) {
                    v = byte_at(row + u32(ix));
                } else {
                    v = byte_at(row + 3u * u32(ix) + ch);
                }
            }
            sum += v;
        }
    }
    cells[idx] = sum / f32((y1 - y0) * (x1 - x0));
}
