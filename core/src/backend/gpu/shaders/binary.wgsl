// In place: a += b (op 0) or a *= b (op 1).

struct P { len: u32, op: u32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> b: array<f32>;
@group(0) @binding(1) var<storage, read_write> a: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i < p.len) {
        if (p.op == 0u) {
            a[i] = a[i] + b[i];
        } else {
            a[i] = a[i] * b[i];
        }
    }
}
