// Strided copy of `planes` runs of `len` values:
//   dst[dst_off + q·dst_stride + i] = src[src_off + q·src_stride + i]
// Concatenation, slices and row writes are all this.

struct P { planes: u32, len: u32, src_off: u32, src_stride: u32, dst_off: u32, dst_stride: u32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> src: array<f32>;
@group(0) @binding(1) var<storage, read_write> dst: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    if (idx >= p.planes * p.len) {
        return;
    }
    let q = idx / p.len;
    let i = idx % p.len;
    dst[p.dst_off + q * p.dst_stride + i] = src[p.src_off + q * p.src_stride + i];
}
