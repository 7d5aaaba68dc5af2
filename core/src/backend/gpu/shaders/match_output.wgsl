// Disparity, confidence and occlusion of every pixel of a chunk of rows from
// the Sinkhorn potentials: p_ij = exp(s_ij + u_i + v_j + log(2w)) (0 where
// masked), argmax (first maximum; pinned pixels take the given column), then
// the ±2 window around it: disparity i − Σ p·j / Σ p (with 1e-4 in both),
// confidence Σ window p, occlusion Σ_j p. Optionally stores the p rows.

struct P { w: u32, row0: u32, rows: u32, allow_negative: u32, log_norm: f32, pinned: u32, keep: u32, _p: u32 }

@group(0) @binding(0) var<storage, read> s: array<f32>;
@group(0) @binding(1) var<storage, read> uv: array<f32>;
@group(0) @binding(2) var<storage, read> pinned: array<u32>;
@group(0) @binding(3) var<storage, read_write> disp: array<f32>;
@group(0) @binding(4) var<storage, read_write> conf: array<f32>;
@group(0) @binding(5) var<storage, read_write> occ: array<f32>;
@group(0) @binding(6) var<storage, read_write> prob: array<f32>;
@group(0) @binding(7) var<uniform> p: P;

fn prob_at(sb: u32, ub: u32, i: u32, j: u32) -> f32 {
    let m = p.w + 1u;
    if (p.allow_negative == 0u && j > i) {
        return 0.0;
    }
    return exp(s[sb + i * m + j] + uv[ub + i] + uv[ub + m + j] + p.log_norm);
}

@compute @workgroup_size(256)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
        @builtin(local_invocation_index) li: u32) {
    let idx = linear_id(wid, nwg, li);
    if (idx >= p.rows * p.w) {
        return;
    }
    let r = idx / p.w;
    let i = idx % p.w;
    let m = p.w + 1u;
    let sb = r * m * m;
    let ub = r * 2u * m;
    let pixel = (p.row0 + r) * p.w + i;
    var best = 0u;
    var best_p = prob_at(sb, ub, i, 0u);
    var visible = 0.0;
    for (var j = 0u; j < p.w; j++) {
        let pj = prob_at(sb, ub, i, j);
        visible += pj;
        if (pj > best_p) {
            best = j;
            best_p = pj;
        }
        if (p.keep != 0u) {
            prob[pixel * p.w + j] = pj;
        }
    }
    for (var t = 0u; t < p.pinned; t++) {
        if (pinned[2u * t] == pixel && pinned[2u * t + 1u] < p.w) {
            best = pinned[2u * t + 1u];
            break;
        }
    }
    let lo = select(0u, best - 2u, best >= 2u);
    let hi = min(best + 2u, p.w - 1u);
    var cf = 0.0;
    var weighted = 0.0;
    for (var j = lo; j <= hi; j++) {
        let pj = prob_at(sb, ub, i, j);
        cf += pj;
        weighted += pj * f32(j);
    }
    let matched = (weighted + 1e-4) / (cf + 1e-4);
    disp[pixel] = f32(i) - matched;
    conf[pixel] = cf;
    occ[pixel] = visible;
}
