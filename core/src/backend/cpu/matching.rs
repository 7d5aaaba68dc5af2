//! Global matching (NETWORK.md §4) one image row at a time, and the
//! correlation lookups of §6 computed from the features.

use rayon::prelude::*;

use super::CpuTensor;
use super::gemm::{MatMut, MatRef, matmul};
use super::ops::SyncPtr;
use crate::backend::{BackendError, MatchResult, checks};

/// Value that masks negative-disparity matches (the reference's −1e4, not −∞).
const MASKED: f32 = -1e4;

fn lse(values: impl Iterator<Item = f32> + Clone) -> f32 {
    let max = values.clone().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = values.map(|v| (v - max).exp()).sum();
    max + sum.max(1e-30).ln()
}

/// Optimal-transport matching of the layer-normed left and right features
/// (`[1, C, h, w]` each): disparity, confidence and occlusion at 1/4 scale.
/// With `keep_probability` the probability rows `[h, w, w]` are returned
/// (the golden check); otherwise no volume outlives its row. `pinned` fixes
/// the argmax of listed pixels.
pub(crate) fn global_matching(
    left: &CpuTensor,
    right: &CpuTensor,
    allow_negative: bool,
    keep_probability: bool,
    pinned: &[(usize, usize)],
) -> Result<(MatchResult<CpuTensor>, Option<CpuTensor>), BackendError> {
    checks::global_matching(left.shape, right.shape)?;
    let [_, c, h, w] = left.shape;
    let hw = h * w;
    let mut disp = CpuTensor::zeros([1, 1, h, w]);
    let mut conf = CpuTensor::zeros([1, 1, h, w]);
    let mut occ = CpuTensor::zeros([1, 1, h, w]);
    let mut prob = keep_probability.then(|| CpuTensor::zeros([1, h, w, w]));
    let outs = [
        SyncPtr(disp.data.as_mut_ptr()),
        SyncPtr(conf.data.as_mut_ptr()),
        SyncPtr(occ.data.as_mut_ptr()),
    ];
    let prob_ptr = prob.as_mut().map(|p| SyncPtr(p.data.as_mut_ptr()));
    // Marginals in float32, as the reference computes them.
    let log_mu = (1.0f32 / (2 * w) as f32).ln();
    let log_bin = (w as f32 / (2 * w) as f32).ln();
    let log_norm = ((2 * w) as f32).ln();
    let m = w + 1;
    (0..h).into_par_iter().for_each(|row| {
        // s: (w+1)×(w+1), the real block then a dustbin row and column of 0.
        let mut s = vec![0.0f32; m * m];
        matmul(
            MatRef {
                data: &left.data,
                offset: row * w,
                rows: w,
                cols: c,
                row_stride: 1,
                col_stride: hw,
            },
            MatRef {
                data: &right.data,
                offset: row * w,
                rows: c,
                cols: w,
                row_stride: hw,
                col_stride: 1,
            },
            MatMut {
                data: &mut s,
                offset: 0,
                rows: w,
                cols: w,
                row_stride: m,
                col_stride: 1,
            },
            false,
            1,
        );
        if !allow_negative {
            for i in 0..w {
                s[i * m + i + 1..i * m + w].fill(MASKED);
            }
        }
        let log_marg = |idx: usize| if idx < w { log_mu } else { log_bin };
        let mut u = vec![0.0f32; m];
        let mut v = vec![0.0f32; m];
        for round in 0..3 {
            for j in 0..m {
                let col = (0..m).map(|i| s[i * m + j] + if round == 0 { 0.0 } else { u[i] });
                v[j] = log_marg(j) - lse(col);
            }
            for i in 0..m {
                let r = &s[i * m..(i + 1) * m];
                u[i] = log_marg(i) - lse(r.iter().zip(&v).map(|(a, b)| a + b));
            }
        }
        let mut p = vec![0.0f32; w];
        for i in 0..w {
            let mut best = 0;
            for j in 0..w {
                let masked = !allow_negative && j > i;
                p[j] = if masked {
                    0.0
                } else {
                    (s[i * m + j] + u[i] + v[j] + log_norm).exp()
                };
                if p[j] > p[best] {
                    best = j;
                }
            }
            if let Some(&(_, col)) = pinned
                .iter()
                .find(|&&(px, col)| px == row * w + i && col < w)
            {
                best = col;
            }
            let lo = best.saturating_sub(2);
            let hi = (best + 2).min(w - 1);
            let window = &p[lo..=hi];
            let cf: f32 = window.iter().sum();
            let weighted: f32 = window
                .iter()
                .enumerate()
                .map(|(k, &pv)| pv * (lo + k) as f32)
                .sum();
            let matched = (weighted + 1e-4) / (cf + 1e-4);
            let visible: f32 = p.iter().sum();
            let values = [i as f32 - matched, cf, visible];
            for (ptr, value) in outs.iter().zip(values) {
                // SAFETY: each row task writes only its own row's pixels.
                unsafe { *ptr.get().add(row * w + i) = value };
            }
            if let Some(pp) = prob_ptr {
                for (j, &pv) in p.iter().enumerate() {
                    // SAFETY: as above, row `row` of the probability volume.
                    unsafe { *pp.get().add((row * w + i) * w + j) = pv };
                }
            }
        }
    });
    Ok((
        MatchResult {
            disparity: disp,
            confidence: conf,
            occlusion: occ,
        },
        prob,
    ))
}

/// Linear interpolation of `f(col)` at `x`, taps outside `0..len` count 0.
#[inline]
fn lerp_taps(x: f32, len: usize) -> [(usize, f32); 2] {
    let x0 = x.floor();
    let frac = x - x0;
    let i0 = x0 as isize;
    let valid = |i: isize| i >= 0 && i < len as isize;
    let a = if valid(i0) {
        (i0 as usize, 1.0 - frac)
    } else {
        (0, 0.0)
    };
    let b = if valid(i0 + 1) {
        ((i0 + 1) as usize, frac)
    } else {
        (0, 0.0)
    };
    [a, b]
}

/// Correlation lookups of radius 4 at full and half width for disparity `d`:
/// `corr1[k] = L_i · lerp(R)(i − d + k)`, `corr2[k] = L_i · lerp(R2)(i/2 − d/2 + k)`,
/// `R2` the pairwise-averaged right features. Returns two `[1, 9, h, w]` maps.
pub(crate) fn correlation(
    left: &CpuTensor,
    right: &CpuTensor,
    disp: &CpuTensor,
) -> Result<(CpuTensor, CpuTensor), BackendError> {
    checks::correlation(left.shape, right.shape, disp.shape)?;
    let [_, c, h, w] = left.shape;
    let hw = h * w;
    let w2 = w / 2;
    let mut c1 = CpuTensor::zeros([1, 9, h, w]);
    let mut c2 = CpuTensor::zeros([1, 9, h, w]);
    let p1 = SyncPtr(c1.data.as_mut_ptr());
    let p2 = SyncPtr(c2.data.as_mut_ptr());
    (0..h).into_par_iter().for_each(|row| {
        // Channel-last copies of this row make the dot products contiguous.
        let mut lr = vec![0.0f32; w * c];
        let mut rr = vec![0.0f32; w * c];
        for ch in 0..c {
            for x in 0..w {
                lr[x * c + ch] = left.data[ch * hw + row * w + x];
                rr[x * c + ch] = right.data[ch * hw + row * w + x];
            }
        }
        let mut r2 = vec![0.0f32; w2 * c];
        for m in 0..w2 {
            for ch in 0..c {
                r2[m * c + ch] = (rr[2 * m * c + ch] + rr[(2 * m + 1) * c + ch]) * 0.5;
            }
        }
        let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
        for i in 0..w {
            let d = disp.data[row * w + i];
            let li = &lr[i * c..(i + 1) * c];
            for k in 0..9 {
                let off = k as f32 - 4.0;
                let mut v1 = 0.0;
                for (j, wt) in lerp_taps(i as f32 - d + off, w) {
                    if wt != 0.0 {
                        v1 += wt * dot(li, &rr[j * c..(j + 1) * c]);
                    }
                }
                let mut v2 = 0.0;
                for (j, wt) in lerp_taps(i as f32 / 2.0 - d / 2.0 + off, w2) {
                    if wt != 0.0 {
                        v2 += wt * dot(li, &r2[j * c..(j + 1) * c]);
                    }
                }
                // SAFETY: each row task writes only its own row of both maps.
                unsafe {
                    *p1.get().add(k * hw + row * w + i) = v1;
                    *p2.get().add(k * hw + row * w + i) = v2;
                }
            }
        }
    });
    Ok((c1, c2))
}
