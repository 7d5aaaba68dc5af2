// Three log-domain Sinkhorn rounds on the (w+1)² score matrix of each image
// row of a chunk (the real block plus a dustbin row and column), one
// workgroup per row; the potentials u, v go to `uv` for the output kernel.
// Masks negative-disparity matches (j > i) with −1e4 first, as the reference.

struct P { w: u32, allow_negative: u32, log_mu: f32, log_bin: f32 }

@group(0) @binding(0) var<storage, read_write> s: array<f32>;
@group(0) @binding(1) var<storage, read_write> uv: array<f32>;
@group(0) @binding(2) var<uniform> p: P;

fn log_marg(idx: u32) -> f32 {
    return select(p.log_bin, p.log_mu, idx < p.w);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let m = p.w + 1u;
    let sb = wid.x * m * m;
    let ub = wid.x * 2u * m;
    let vb = ub + m;
    if (p.allow_negative == 0u) {
        for (var e = li; e < p.w * p.w; e += 256u) {
            let i = e / p.w;
            let j = e % p.w;
            if (j > i) {
                s[sb + i * m + j] = -1e4;
            }
        }
    }
    for (var e = li; e < m; e += 256u) {
        uv[ub + e] = 0.0;
    }
    storageBarrier();
    workgroupBarrier();
    for (var round = 0u; round < 3u; round++) {
        for (var j = li; j < m; j += 256u) {
            var mx = -3.0e38;
            for (var i = 0u; i < m; i++) {
                mx = max(mx, s[sb + i * m + j] + uv[ub + i]);
            }
            var sum = 0.0;
            for (var i = 0u; i < m; i++) {
                sum += exp(s[sb + i * m + j] + uv[ub + i] - mx);
            }
            uv[vb + j] = log_marg(j) - (mx + log(max(sum, 1e-30)));
        }
        storageBarrier();
        workgroupBarrier();
        for (var i = li; i < m; i += 256u) {
            var mx = -3.0e38;
            for (var j = 0u; j < m; j++) {
                mx = max(mx, s[sb + i * m + j] + uv[vb + j]);
            }
            var sum = 0.0;
            for (var j = 0u; j < m; j++) {
                sum += exp(s[sb + i * m + j] + uv[vb + j] - mx);
            }
            uv[ub + i] = log_marg(i) - (mx + log(max(sum, 1e-30)));
        }
        storageBarrier();
        workgroupBarrier();
    }
}
