// In place on `o`:
//   op 0 (FeatureFusion): o += g·a + (1−g)·b, g = clamp(gate, 0.01, 0.99)
//   op 1 (GRU update):    o = (1−z)·o + z·q   (gate = z, a = q, b unused)

struct P { len: u32, op: u32, _p0: u32, _p1: u32 }

@group(0) @binding(0) var<storage, read> gate: array<f32>;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read_write> o: array<f32>;
@group(0) @binding(4) var<uniform> p: P;

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let i = linear_id(wid, nwg, li);
    if (i >= p.len) {
        return;
    }
    if (p.op == 0u) {
        let g = clamp(gate[i], 0.01, 0.99);
        o[i] = o[i] + (g * a[i] + (1.0 - g) * b[i]);
    } else {
        let z = gate[i];
        o[i] = (1.0 - z) * o[i] + z * a[i];
    }
}
