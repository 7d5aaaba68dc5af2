//! Convex 3×3 combinations (NETWORK.md §7): softmax over 9 mask logits, then a
//! weighted sum of replicate-padded neighbours, fused in one pass.

use rayon::prelude::*;

use super::CpuTensor;
use crate::backend::{BackendError, checks};

#[inline]
fn softmax9(logits: [f32; 9]) -> [f32; 9] {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut e = logits.map(|l| (l - max).exp());
    let sum: f32 = e.iter().sum();
    e.iter_mut().for_each(|v| *v /= sum);
    e
}

/// Combines each single-channel map of `values` (`[1, 1, h, w]`) at the
/// resolution of `mask` (`[1, 9, factor·h, factor·w]`): output pixel (Y, X)
/// takes the 3×3 neighbourhood of source pixel (Y/factor, X/factor) weighted
/// by `softmax(mask[:, Y, X])`. `scales[i]` multiplies map `i` first.
pub(crate) fn convex_combine(
    values: &[&CpuTensor],
    scales: &[f32],
    mask: &CpuTensor,
    factor: usize,
) -> Result<Vec<CpuTensor>, BackendError> {
    let shapes: Vec<_> = values.iter().map(|v| v.shape).collect();
    let [h, w] = checks::convex_combine(&shapes, scales.len(), mask.shape, factor)?;
    let [_, _, mh, mw] = mask.shape;
    let plane = mh * mw;
    let mut outs: Vec<CpuTensor> = values
        .iter()
        .map(|_| CpuTensor::zeros([1, 1, mh, mw]))
        .collect();
    let mut rows: Vec<Vec<&mut [f32]>> = (0..mh).map(|_| Vec::new()).collect();
    for out in outs.iter_mut() {
        for (y, r) in out.data.chunks_mut(mw).enumerate() {
            rows[y].push(r);
        }
    }
    rows.into_par_iter().enumerate().for_each(|(oy, mut dst)| {
        let sy = oy / factor;
        let ys = [sy.saturating_sub(1), sy, (sy + 1).min(h - 1)];
        for ox in 0..mw {
            let sx = ox / factor;
            let xs = [sx.saturating_sub(1), sx, (sx + 1).min(w - 1)];
            let mut logits = [0.0f32; 9];
            for (k, l) in logits.iter_mut().enumerate() {
                *l = mask.data[k * plane + oy * mw + ox];
            }
            let wt = softmax9(logits);
            for ((v, scale), out) in values.iter().zip(scales).zip(dst.iter_mut()) {
                let mut acc = 0.0f32;
                for (dy, &yy) in ys.iter().enumerate() {
                    for (dx, &xx) in xs.iter().enumerate() {
                        acc += wt[dy * 3 + dx] * (v.data[yy * w + xx] * scale);
                    }
                }
                out[ox] = acc;
            }
        }
    });
    Ok(outs)
}
