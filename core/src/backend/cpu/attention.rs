//! Multi-head attention over channel-planar tokens, one query block at a time
//! (the score matrix of a whole image never exists), with the relative
//! position term of NETWORK.md §2 computed from per-axis attention mass.

use rayon::prelude::*;

use super::CpuTensor;
use super::gemm::{MatMut, MatRef, matmul};
use super::ops::{SyncPtr, threads};
use crate::backend::{AttentionLayout, AttentionWeights, BackendError, checks};
use crate::network::position::{FEATURES_PER_AXIS, PositionTables};
use crate::tensor::HostTensor;

/// Upper bound on one task's score block, in floats.
const SCORE_BUDGET: usize = 1 << 18;

/// `y = W·x (+ b)` over the channels of every pixel; `W` is `[out, in]` or `[out, in, 1, 1]`.
pub(crate) fn linear(
    x: &CpuTensor,
    w: &HostTensor,
    b: Option<&HostTensor>,
) -> Result<CpuTensor, BackendError> {
    let co = checks::linear(x.shape, w, b)?;
    let [n, ci, h, wd] = x.shape;
    let hw = h * wd;
    let mut out = CpuTensor::zeros([n, co, h, wd]);
    for img in 0..n {
        matmul(
            MatRef::row_major(&w.data, co, ci),
            MatRef::row_major(&x.data[img * ci * hw..(img + 1) * ci * hw], ci, hw),
            MatMut::row_major(&mut out.data[img * co * hw..(img + 1) * co * hw], co, hw),
            false,
            threads(),
        );
    }
    if let Some(b) = b {
        out.data
            .par_chunks_mut(hw)
            .enumerate()
            .for_each(|(i, plane)| {
                let bias = b.data[i % co];
                plane.iter_mut().for_each(|v| *v += bias);
            });
    }
    Ok(out)
}

/// `proj(attention(x))`: the increment an attention block adds to its input.
/// `x` is already layer-normed; with `cross`, image 0 attends to image 1 and
/// image 1 to image 0 with the same weights.
pub(crate) fn attention(
    x: &CpuTensor,
    w: &AttentionWeights<HostTensor>,
    layout: AttentionLayout,
    cross: bool,
) -> Result<CpuTensor, BackendError> {
    let hd = checks::attention(x.shape, w, layout, cross)?;
    let [n, d, h, wd] = x.shape;
    let q = linear(x, &w.q, None)?;
    let k = linear(x, &w.k, None)?;
    let v = linear(x, &w.v, Some(&w.v_bias))?;
    let hw = h * wd;
    let (seq_len, seqs) = match layout {
        AttentionLayout::Row => (wd, h),
        AttentionLayout::Grid => (hw, 1),
    };
    let tables = w.position.as_ref().map(|_| PositionTables::new(h, wd));
    let qblock = (SCORE_BUDGET / seq_len.max(1)).clamp(1, seq_len.max(1));
    let qblocks = seq_len.div_ceil(qblock);
    let mut out = CpuTensor::zeros([n, d, h, wd]);
    let out_ptr = SyncPtr(out.data.as_mut_ptr());
    let scale = (hd as f32).powf(-0.5);
    let tasks = n * seqs * w.heads * qblocks;
    (0..tasks).into_par_iter().for_each(|task| {
        let qb = task % qblocks;
        let head = (task / qblocks) % w.heads;
        let seq = (task / (qblocks * w.heads)) % seqs;
        let img = task / (qblocks * w.heads * seqs);
        let kv_img = if cross { 1 - img } else { img };
        let p0 = seq * seq_len;
        let i0 = qb * qblock;
        let rows = qblock.min(seq_len - i0);
        let ch0 = head * hd;
        let q_off = (img * d + ch0) * hw + p0 + i0;
        let kv_off = (kv_img * d + ch0) * hw + p0;
        // scores[i, j] = q_i · k_j
        let mut scores = vec![0.0f32; rows * seq_len];
        matmul(
            MatRef {
                data: &q.data,
                offset: q_off,
                rows,
                cols: hd,
                row_stride: 1,
                col_stride: hw,
            },
            MatRef {
                data: &k.data,
                offset: kv_off,
                rows: hd,
                cols: seq_len,
                row_stride: hw,
                col_stride: 1,
            },
            MatMut::row_major(&mut scores, rows, seq_len),
            false,
            1,
        );
        for row in scores.chunks_mut(seq_len) {
            let mut max = f32::NEG_INFINITY;
            for s in row.iter_mut() {
                *s *= scale;
                max = max.max(*s);
            }
            let mut sum = 0.0f32;
            for s in row.iter_mut() {
                *s = (*s - max).exp();
                sum += *s;
            }
            let inv = 1.0 / sum;
            row.iter_mut().for_each(|s| *s *= inv);
        }
        // o[c, i] = Σ_j v[c, j] a[i, j]
        let mut o = vec![0.0f32; hd * rows];
        matmul(
            MatRef {
                data: &v.data,
                offset: kv_off,
                rows: hd,
                cols: seq_len,
                row_stride: hw,
                col_stride: 1,
            },
            MatRef::row_major(&scores, rows, seq_len).transposed(),
            MatMut::row_major(&mut o, hd, rows),
            false,
            1,
        );
        if let (Some(t), Some((pw, pb))) = (&tables, &w.position) {
            add_position_term(&mut o, &scores, t, i0, rows, hd, pw, pb);
        }
        for c in 0..hd {
            for i in 0..rows {
                // SAFETY: this task alone owns channels ch0..ch0+hd, pixels p0+i0..p0+i0+rows of image img.
                unsafe {
                    *out_ptr.get().add((img * d + ch0 + c) * hw + p0 + i0 + i) = o[c * rows + i]
                };
            }
        }
    });
    drop((q, k, v));
    linear(&out, &w.proj, None)
}

/// `o[:, i] += pe_proj(Σ_j a_ij P[i, j])`, with `Σ_j a_ij P[i,j]` folded into
/// the attention mass per x offset and per y offset.
#[allow(clippy::too_many_arguments)]
fn add_position_term(
    o: &mut [f32],
    scores: &[f32],
    t: &PositionTables,
    i0: usize,
    rows: usize,
    hd: usize,
    pw: &HostTensor,
    pb: &HostTensor,
) {
    let (gh, gw) = (t.h, t.w);
    let f = FEATURES_PER_AXIS;
    let mut mass_x = vec![0.0f32; gw];
    let mut mass_y = vec![0.0f32; gh];
    for i in 0..rows {
        let a = &scores[i * gh * gw..(i + 1) * gh * gw];
        mass_x.fill(0.0);
        for (yj, row) in a.chunks(gw).enumerate() {
            mass_y[yj] = row.iter().sum();
            for (m, &p) in mass_x.iter_mut().zip(row) {
                *m += p;
            }
        }
        let token = i0 + i;
        let (yi, xi) = (token / gw, token % gw);
        let mut feat = [0.0f32; 2 * FEATURES_PER_AXIS];
        for (xj, &m) in mass_x.iter().enumerate() {
            let row = &t.x[(xi + gw - 1 - xj) * f..][..f];
            for k in 0..f {
                feat[k] += m * row[k];
            }
        }
        for (yj, &m) in mass_y.iter().enumerate() {
            let row = &t.y[(yi + gh - 1 - yj) * f..][..f];
            for k in 0..f {
                feat[f + k] += m * row[k];
            }
        }
        for c in 0..hd {
            let wrow = &pw.data[c * 2 * f..(c + 1) * 2 * f];
            let s: f32 = wrow.iter().zip(&feat).map(|(a, b)| a * b).sum();
            o[c * rows + i] += 0.5 * s + pb.data[c];
        }
    }
}
