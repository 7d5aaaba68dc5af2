//! Dense CPU kernels over NCHW tensors: convolutions (im2col + GEMM, in row
//! bands so the column buffer stays small), norms, activations, resampling.

use rayon::prelude::*;

use super::CpuTensor;
use super::gemm::{MatMut, MatRef, matmul};
use crate::backend::checks::{self, ConvTranspose};
use crate::backend::{Activation, BackendError, RowMoments};
use crate::tensor::HostTensor;

/// Upper bound on the im2col buffer of one band, in floats (16 MiB).
const IM2COL_BUDGET: usize = 4 << 20;

pub(crate) fn threads() -> usize {
    rayon::current_num_threads()
}

#[inline]
pub(crate) fn gelu(x: f32) -> f32 {
    0.5 * x * (1.0 + libm::erff(x * std::f32::consts::FRAC_1_SQRT_2))
}

#[inline]
pub(crate) fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

#[inline]
fn activate(x: f32, act: Activation) -> f32 {
    match act {
        Activation::None => x,
        Activation::Gelu => gelu(x),
        Activation::Relu => x.max(0.0),
        Activation::Sigmoid => sigmoid(x),
        Activation::Tanh => x.tanh(),
    }
}

/// Applies `act` in place, in parallel.
pub(crate) fn apply_activation(data: &mut [f32], act: Activation) {
    if act == Activation::None {
        return;
    }
    data.par_chunks_mut(4096).for_each(|chunk| {
        for v in chunk {
            *v = activate(*v, act);
        }
    });
}

/// Adds a per-channel bias and applies an activation to `[c, plane]` data.
fn bias_and_activation(data: &mut [f32], plane: usize, bias: Option<&[f32]>, act: Activation) {
    if plane == 0 {
        return;
    }
    data.par_chunks_mut(plane)
        .enumerate()
        .for_each(|(ch, row)| {
            let b = bias.map_or(0.0, |b| b[ch % b.len()]);
            for v in row.iter_mut() {
                *v = activate(*v + b, act);
            }
        });
}

fn bias_slice<'a>(
    b: Option<&'a HostTensor>,
    n: usize,
    what: &str,
) -> Result<Option<&'a [f32]>, BackendError> {
    checks::bias(b, n, what)?;
    Ok(b.map(|b| b.data.as_slice()))
}

/// 2-D convolution, weight `[co, ci, kh, kw]`, zero padding `(ph, pw)`.
pub(crate) fn conv2d(
    x: &CpuTensor,
    w: &HostTensor,
    b: Option<&HostTensor>,
    stride: usize,
    pad: (usize, usize),
    act: Activation,
) -> Result<CpuTensor, BackendError> {
    checks::conv2d(x.shape, w)?;
    let [n, ci, h, wd] = x.shape;
    let (co, kh, kw) = (w.shape[0], w.shape[2], w.shape[3]);
    let bias = bias_slice(b, co, "conv2d")?;
    let (ho, wo) = checks::conv_output((h, wd), (kh, kw), stride, pad)?;
    let mut out = CpuTensor::zeros([n, co, ho, wo]);
    let k = ci * kh * kw;
    let wmat = MatRef::row_major(&w.data, co, k);
    let pointwise = kh == 1 && kw == 1 && stride == 1 && pad == (0, 0);
    let band_rows = (IM2COL_BUDGET / (k * wo).max(1)).clamp(1, ho.max(1));
    let mut cols = if pointwise {
        Vec::new()
    } else {
        vec![0.0f32; k * band_rows * wo]
    };
    for img in 0..n {
        let xin = &x.data[img * ci * h * wd..(img + 1) * ci * h * wd];
        let dst = &mut out.data[img * co * ho * wo..(img + 1) * co * ho * wo];
        if pointwise {
            matmul(
                wmat,
                MatRef::row_major(xin, ci, h * wd),
                MatMut::row_major(dst, co, ho * wo),
                false,
                threads(),
            );
            continue;
        }
        let mut y0 = 0;
        while y0 < ho {
            let rows = band_rows.min(ho - y0);
            let npix = rows * wo;
            let cols = &mut cols[..k * npix];
            cols.par_chunks_mut(npix).enumerate().for_each(|(kk, row)| {
                let c = kk / (kh * kw);
                let ky = (kk / kw) % kh;
                let kx = kk % kw;
                let plane = &xin[c * h * wd..(c + 1) * h * wd];
                for oy in 0..rows {
                    let iy = ((y0 + oy) * stride + ky) as isize - pad.0 as isize;
                    let out_row = &mut row[oy * wo..(oy + 1) * wo];
                    if iy < 0 || iy >= h as isize {
                        out_row.fill(0.0);
                        continue;
                    }
                    let src = &plane[iy as usize * wd..(iy as usize + 1) * wd];
                    // Output columns whose input column ox·s + kx − pw lies inside the row.
                    let first = pad.1.saturating_sub(kx).div_ceil(stride).min(wo);
                    let last = if wd + pad.1 > kx {
                        ((wd - 1 + pad.1 - kx) / stride + 1).min(wo)
                    } else {
                        0
                    };
                    let last = last.max(first);
                    out_row[..first].fill(0.0);
                    out_row[last..].fill(0.0);
                    if last == first {
                        continue;
                    }
                    let ix0 = first * stride + kx - pad.1;
                    if stride == 1 {
                        out_row[first..last].copy_from_slice(&src[ix0..ix0 + (last - first)]);
                    } else {
                        for (v, ix) in out_row[first..last].iter_mut().zip((ix0..).step_by(stride))
                        {
                            *v = src[ix];
                        }
                    }
                }
            });
            let band = MatMut {
                data: &mut *dst,
                offset: y0 * wo,
                rows: co,
                cols: npix,
                row_stride: ho * wo,
                col_stride: 1,
            };
            matmul(
                wmat,
                MatRef::row_major(cols, k, npix),
                band,
                false,
                threads(),
            );
            y0 += rows;
        }
    }
    bias_and_activation(&mut out.data, ho * wo, bias, act);
    Ok(out)
}

/// Transposed convolution, weight `[ci, co, kh, kw]`. Supported: stride 1
/// (any kernel; a convolution with the flipped kernel) and kernel == stride
/// with no padding (each input pixel paints its own k×k output block).
pub(crate) fn conv_transpose2d(
    x: &CpuTensor,
    w: &HostTensor,
    b: Option<&HostTensor>,
    stride: usize,
    pad: usize,
    act: Activation,
) -> Result<CpuTensor, BackendError> {
    let kind = checks::conv_transpose2d(x.shape, w, stride, pad)?;
    let [n, ci, h, wd] = x.shape;
    let (co, kh, kw) = (w.shape[1], w.shape[2], w.shape[3]);
    if kind == ConvTranspose::AsConvolution {
        // y[o] = Σ x[i] w[i,o,k] at o = i + k - pad: a convolution with the
        // kernel flipped, channels swapped and padding k-1-pad.
        let mut flipped = HostTensor::zeros(vec![co, ci, kh, kw]);
        for i in 0..ci {
            for o in 0..co {
                for ky in 0..kh {
                    for kx in 0..kw {
                        flipped.data[((o * ci + i) * kh + ky) * kw + kx] =
                            w.data[((i * co + o) * kh + (kh - 1 - ky)) * kw + (kw - 1 - kx)];
                    }
                }
            }
        }
        return conv2d(x, &flipped, b, 1, (kh - 1 - pad, kw - 1 - pad), act);
    }
    let bias = bias_slice(b, co, "conv_transpose2d")?;
    let (ho, wo) = (h * stride, wd * stride);
    let taps = co * kh * kw;
    let wt = MatRef::row_major(&w.data, ci, taps).transposed();
    let mut out = CpuTensor::zeros([n, co, ho, wo]);
    let mut tmp = vec![0.0f32; taps * h * wd];
    for img in 0..n {
        let xin = &x.data[img * ci * h * wd..(img + 1) * ci * h * wd];
        matmul(
            wt,
            MatRef::row_major(xin, ci, h * wd),
            MatMut::row_major(&mut tmp, taps, h * wd),
            false,
            threads(),
        );
        let dst = &mut out.data[img * co * ho * wo..(img + 1) * co * ho * wo];
        dst.par_chunks_mut(ho * wo)
            .enumerate()
            .for_each(|(o, plane)| {
                for dy in 0..kh {
                    for dx in 0..kw {
                        let src = &tmp[((o * kh + dy) * kw + dx) * h * wd..][..h * wd];
                        for y in 0..h {
                            let row = &mut plane[(y * stride + dy) * wo..][..wo];
                            for xx in 0..wd {
                                row[xx * stride + dx] = src[y * wd + xx];
                            }
                        }
                    }
                }
            });
    }
    bias_and_activation(&mut out.data, ho * wo, bias, act);
    Ok(out)
}

/// GroupNorm with affine parameters; statistics in f64.
pub(crate) fn group_norm(
    mut x: CpuTensor,
    groups: usize,
    weight: &HostTensor,
    bias: &HostTensor,
    eps: f64,
) -> Result<CpuTensor, BackendError> {
    checks::group_norm(x.shape, groups, weight, bias)?;
    let [n, c, h, w] = x.shape;
    // Per image: the same row-by-row statistics as a frame gathered in bands,
    // so both ways give the same values bit for bit.
    for img in 0..n {
        let plane = &mut x.data[img * c * h * w..(img + 1) * c * h * w];
        let mut moments = RowMoments::new(c, h, w);
        add_row_moments(plane, [c, h, w], 0, &mut moments)?;
        apply_group_norm(plane, [c, h, w], groups, &moments, weight, bias, eps);
    }
    Ok(x)
}

/// Adds `(Σx, Σx²)` of every channel row of one image `[c, h, w]` to `into`
/// at rows `row0..row0 + h`.
pub(crate) fn add_row_moments(
    data: &[f32],
    [c, h, w]: [usize; 3],
    row0: usize,
    into: &mut RowMoments,
) -> Result<(), BackendError> {
    if into.channels != c || into.width != w || row0 + h > into.rows {
        return Err(BackendError::Shape(format!(
            "row moments of [{c}, {h}, {w}] at row {row0} into [{}, {}, {}]",
            into.channels, into.rows, into.width
        )));
    }
    let rows = into.rows;
    into.sums
        .par_chunks_mut(rows)
        .zip(data.par_chunks(h * w))
        .for_each(|(dst, plane)| {
            for (y, row) in plane.chunks(w).enumerate() {
                let (mut s, mut q) = (0.0f64, 0.0f64);
                for &v in row {
                    let v = v as f64;
                    s += v;
                    q += v * v;
                }
                dst[row0 + y] = [s, q];
            }
        });
    Ok(())
}

/// GroupNorm of one image `[c, h, w]` with statistics gathered beforehand.
pub(crate) fn apply_group_norm(
    data: &mut [f32],
    [c, h, w]: [usize; 3],
    groups: usize,
    moments: &RowMoments,
    weight: &HostTensor,
    bias: &HostTensor,
    eps: f64,
) {
    let stats = moments.group_stats(groups, eps);
    let cg = c / groups.max(1);
    data.par_chunks_mut(h * w)
        .enumerate()
        .for_each(|(ch, plane)| {
            let (mean, inv) = stats[ch / cg.max(1)];
            let (gw, gb) = (weight.data[ch] as f64, bias.data[ch] as f64);
            for v in plane {
                *v = ((*v as f64 - mean) * inv * gw + gb) as f32;
            }
        });
}

/// LayerNorm over the channels of every pixel, optionally affine.
pub(crate) fn layer_norm(
    x: &CpuTensor,
    affine: Option<(&HostTensor, &HostTensor)>,
    eps: f64,
) -> Result<CpuTensor, BackendError> {
    checks::layer_norm(x.shape, affine)?;
    let [n, c, h, w] = x.shape;
    let mut out = CpuTensor::zeros(x.shape);
    let hw = h * w;
    // Parallel over blocks of pixels; each block walks the channels.
    const BLOCK: usize = 256;
    for img in 0..n {
        let src = &x.data[img * c * hw..(img + 1) * c * hw];
        let dst_ptr = SyncPtr(out.data[img * c * hw..].as_mut_ptr());
        (0..hw.div_ceil(BLOCK)).into_par_iter().for_each(|blk| {
            let p0 = blk * BLOCK;
            let len = BLOCK.min(hw - p0);
            let mut mean = [0.0f64; BLOCK];
            let mut var = [0.0f64; BLOCK];
            for ch in 0..c {
                let row = &src[ch * hw + p0..ch * hw + p0 + len];
                for (m, &v) in mean.iter_mut().zip(row) {
                    *m += v as f64;
                }
            }
            for m in &mut mean[..len] {
                *m /= c as f64;
            }
            for ch in 0..c {
                let row = &src[ch * hw + p0..ch * hw + p0 + len];
                for ((s, &v), m) in var.iter_mut().zip(row).zip(&mean) {
                    *s += (v as f64 - m).powi(2);
                }
            }
            for s in &mut var[..len] {
                *s = 1.0 / (*s / c as f64 + eps).sqrt();
            }
            for ch in 0..c {
                let (g, b) =
                    affine.map_or((1.0, 0.0), |(g, b)| (g.data[ch] as f64, b.data[ch] as f64));
                let row = &src[ch * hw + p0..ch * hw + p0 + len];
                for (i, &v) in row.iter().enumerate() {
                    let y = ((v as f64 - mean[i]) * var[i] * g + b) as f32;
                    // SAFETY: block `blk` alone writes pixels p0..p0+len of each channel of this image.
                    unsafe { *dst_ptr.get().add(ch * hw + p0 + i) = y };
                }
            }
        });
    }
    Ok(out)
}

/// A raw pointer that may cross threads; users guarantee disjoint writes.
#[derive(Clone, Copy)]
pub(crate) struct SyncPtr(pub *mut f32);
// SAFETY: only used for writes to disjoint index sets, documented at each use.
unsafe impl Send for SyncPtr {}
unsafe impl Sync for SyncPtr {}
impl SyncPtr {
    #[inline]
    pub(crate) fn get(self) -> *mut f32 {
        self.0
    }
}

/// 2x2 average pooling, stride 2 (sizes are even by construction).
pub(crate) fn avg_pool2(x: &CpuTensor) -> CpuTensor {
    let [n, c, h, w] = x.shape;
    let (ho, wo) = (h / 2, w / 2);
    let mut out = CpuTensor::zeros([n, c, ho, wo]);
    out.data
        .par_chunks_mut((ho * wo).max(1))
        .enumerate()
        .for_each(|(plane, dst)| {
            let src = &x.data[plane * h * w..(plane + 1) * h * w];
            for y in 0..ho {
                for xx in 0..wo {
                    let s = src[2 * y * w + 2 * xx]
                        + src[2 * y * w + 2 * xx + 1]
                        + src[(2 * y + 1) * w + 2 * xx]
                        + src[(2 * y + 1) * w + 2 * xx + 1];
                    dst[y * wo + xx] = s * 0.25;
                }
            }
        });
    out
}

/// Source index pair and weight of bilinear ×2 upsampling (align_corners=false).
#[inline]
fn upsample_taps(o: usize, n: usize) -> (usize, usize, f32) {
    let src = ((o as f32 + 0.5) * 0.5 - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(n - 1);
    let i1 = (i0 + 1).min(n - 1);
    (i0, i1, src - i0 as f32)
}

/// Bilinear ×2 upsampling with align_corners=false.
pub(crate) fn upsample_bilinear2(x: &CpuTensor) -> CpuTensor {
    let [n, c, h, w] = x.shape;
    let (ho, wo) = (h * 2, w * 2);
    let mut out = CpuTensor::zeros([n, c, ho, wo]);
    let xt: Vec<_> = (0..wo).map(|o| upsample_taps(o, w)).collect();
    out.data
        .par_chunks_mut(ho * wo)
        .enumerate()
        .for_each(|(plane, dst)| {
            let src = &x.data[plane * h * w..(plane + 1) * h * w];
            for oy in 0..ho {
                let (y0, y1, fy) = upsample_taps(oy, h);
                for (ox, &(x0, x1, fx)) in xt.iter().enumerate() {
                    let top = src[y0 * w + x0] * (1.0 - fx) + src[y0 * w + x1] * fx;
                    let bot = src[y1 * w + x0] * (1.0 - fx) + src[y1 * w + x1] * fx;
                    dst[oy * wo + ox] = top * (1.0 - fy) + bot * fy;
                }
            }
        });
    out
}

/// Channel concatenation of tensors with equal batch and spatial size.
pub(crate) fn concat_channels(parts: &[&CpuTensor]) -> Result<CpuTensor, BackendError> {
    let shapes: Vec<_> = parts.iter().map(|p| p.shape).collect();
    let [n, c, h, w] = checks::concat(&shapes)?;
    let mut data = Vec::with_capacity(n * c * h * w);
    for img in 0..n {
        for p in parts {
            let per = p.shape[1] * h * w;
            data.extend_from_slice(&p.data[img * per..(img + 1) * per]);
        }
    }
    Ok(CpuTensor {
        shape: [n, c, h, w],
        data,
    })
}
