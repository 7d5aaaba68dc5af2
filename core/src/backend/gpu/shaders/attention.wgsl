// Softmax attention of one head, 64 queries per workgroup, fused: keys and
// values stream through workgroup memory KT at a time and an online softmax
// rescales the running output, so no score matrix is ever stored.
// Tokens are channel-planar: token t of channel c is at (img·d + c)·hw + t.
// Also writes each query's softmax maximum and sum (for the position term).

const HD: u32 = {{HD}}u;
const KT: u32 = {{KT}}u;

struct P { d: u32, hw: u32, seq_len: u32, seqs: u32, heads: u32, cross: u32, scale: f32, _p: u32 }

@group(0) @binding(0) var<storage, read> q: array<f32>;
@group(0) @binding(1) var<storage, read> k: array<f32>;
@group(0) @binding(2) var<storage, read> v: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;
@group(0) @binding(4) var<storage, read_write> stats: array<f32>;
@group(0) @binding(5) var<uniform> p: P;

var<workgroup> ks: array<f32, HD * KT>; // [c][j]
var<workgroup> vs: array<f32, HD * KT>;

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wid: vec3<u32>, @builtin(local_invocation_index) li: u32) {
    let task = wid.y;
    let head = task % p.heads;
    let seq = (task / p.heads) % p.seqs;
    let img = task / (p.heads * p.seqs);
    var kv_img = img;
    if (p.cross != 0u) {
        kv_img = 1u - img;
    }
    let p0 = seq * p.seq_len;
    let i = wid.x * 64u + li;
    let valid = i < p.seq_len;
    let ch0 = head * HD;
    let q_off = (img * p.d + ch0) * p.hw + p0 + i;
    let kv_off = (kv_img * p.d + ch0) * p.hw + p0;
    var qv: array<f32, HD>;
    var o: array<f32, HD>;
    for (var c = 0u; c < HD; c++) {
        o[c] = 0.0;
        qv[c] = 0.0;
        if (valid) {
            qv[c] = q[q_off + c * p.hw];
        }
    }
    var m = -3.0e38;
    var l = 0.0;
    var s: array<f32, KT>;
    for (var j0 = 0u; j0 < p.seq_len; j0 += KT) {
        for (var e = li; e < HD * KT; e += 64u) {
            let c = e / KT;
            let j = j0 + e % KT;
            var kv = 0.0;
            var vv = 0.0;
            if (j < p.seq_len) {
                kv = k[kv_off + c * p.hw + j];
                vv = v[kv_off + c * p.hw + j];
            }
            ks[e] = kv;
            vs[e] = vv;
        }
        workgroupBarrier();
        if (valid) {
            let n = min(KT, p.seq_len - j0);
            var tmax = -3.0e38;
            for (var jj = 0u; jj < n; jj++) {
                var dot = 0.0;
                for (var c = 0u; c < HD; c++) {
                    dot = fma(qv[c], ks[c * KT + jj], dot);
                }
                s[jj] = dot * p.scale;
                tmax = max(tmax, s[jj]);
            }
            let m_new = max(m, tmax);
            let corr = exp(m - m_new);
            l *= corr;
            for (var c = 0u; c < HD; c++) {
                o[c] *= corr;
            }
            for (var jj = 0u; jj < n; jj++) {
                let e = exp(s[jj] - m_new);
                l += e;
                for (var c = 0u; c < HD; c++) {
                    o[c] = fma(e, vs[c * KT + jj], o[c]);
                }
            }
            m = m_new;
        }
        workgroupBarrier();
    }
    if (valid) {
        let inv = 1.0 / l;
        for (var c = 0u; c < HD; c++) {
            out[q_off + c * p.hw] = o[c] * inv;
        }
        let t = task * p.seq_len + i;
        stats[2u * t] = m;
        stats[2u * t + 1u] = l;
    }
}
