//! The CPU backend: ndarray-free dense kernels on rayon and the `gemm` crate.

mod attention;
mod convex;
pub(crate) mod gemm;
mod matching;
mod ops;

use rayon::prelude::*;

use super::{
    Activation, AttentionLayout, AttentionWeights, Backend, BackendError, LocalStep, MatchResult,
    RowMoments, checks,
};
use crate::tensor::HostTensor;

/// An NCHW activation in host memory.
#[derive(Clone, Debug, PartialEq)]
pub struct CpuTensor {
    pub shape: [usize; 4],
    pub data: Vec<f32>,
}

impl CpuTensor {
    pub fn zeros(shape: [usize; 4]) -> Self {
        Self {
            shape,
            data: vec![0.0; shape.iter().product()],
        }
    }
}

/// The CPU backend; uses the current rayon thread pool.
#[derive(Clone, Copy, Debug, Default)]
pub struct CpuBackend;

/// `logit(x, e)` with x clamped to [e, 1−e].
#[inline]
fn logit(x: f32, eps: f32) -> f32 {
    let x = x.clamp(eps, 1.0 - eps);
    (x / (1.0 - x)).ln()
}

impl Backend for CpuBackend {
    type Tensor = CpuTensor;
    type Weight = HostTensor;

    fn describe(&self) -> String {
        format!("cpu ({} threads)", rayon::current_num_threads())
    }

    fn weight(&self, t: HostTensor) -> Result<HostTensor, BackendError> {
        Ok(t)
    }

    fn weight_shape<'a>(&self, w: &'a HostTensor) -> &'a [usize] {
        &w.shape
    }

    fn upload(&self, shape: [usize; 4], data: Vec<f32>) -> Result<CpuTensor, BackendError> {
        if shape.iter().product::<usize>() != data.len() {
            return Err(BackendError::Shape(format!(
                "upload of {} values as {shape:?}",
                data.len()
            )));
        }
        Ok(CpuTensor { shape, data })
    }

    fn download(&self, t: &CpuTensor) -> Result<HostTensor, BackendError> {
        Ok(HostTensor {
            shape: t.shape.to_vec(),
            data: t.data.clone(),
        })
    }

    fn read_plane(&self, t: &CpuTensor, f: &mut dyn FnMut(&[f32])) -> Result<(), BackendError> {
        f(&t.data);
        Ok(())
    }

    fn shape(&self, t: &CpuTensor) -> [usize; 4] {
        t.shape
    }

    fn conv2d(
        &self,
        x: &CpuTensor,
        w: &HostTensor,
        b: Option<&HostTensor>,
        stride: usize,
        pad: (usize, usize),
        act: Activation,
    ) -> Result<CpuTensor, BackendError> {
        ops::conv2d(x, w, b, stride, pad, act)
    }

    fn conv_transpose2d(
        &self,
        x: &CpuTensor,
        w: &HostTensor,
        b: Option<&HostTensor>,
        stride: usize,
        pad: usize,
        act: Activation,
    ) -> Result<CpuTensor, BackendError> {
        ops::conv_transpose2d(x, w, b, stride, pad, act)
    }

    fn linear(
        &self,
        x: &CpuTensor,
        w: &HostTensor,
        b: Option<&HostTensor>,
        act: Activation,
    ) -> Result<CpuTensor, BackendError> {
        let mut y = attention::linear(x, w, b)?;
        ops::apply_activation(&mut y.data, act);
        Ok(y)
    }

    fn activation(&self, mut x: CpuTensor, act: Activation) -> Result<CpuTensor, BackendError> {
        ops::apply_activation(&mut x.data, act);
        Ok(x)
    }

    fn add(&self, mut a: CpuTensor, b: &CpuTensor) -> Result<CpuTensor, BackendError> {
        checks::same_shape(a.shape, b.shape, "add")?;
        a.data
            .par_iter_mut()
            .zip(&b.data)
            .for_each(|(x, y)| *x += y);
        Ok(a)
    }

    fn mul(&self, mut a: CpuTensor, b: &CpuTensor) -> Result<CpuTensor, BackendError> {
        checks::same_shape(a.shape, b.shape, "mul")?;
        a.data
            .par_iter_mut()
            .zip(&b.data)
            .for_each(|(x, y)| *x *= y);
        Ok(a)
    }

    fn scale(&self, x: &CpuTensor, s: f32) -> Result<CpuTensor, BackendError> {
        Ok(CpuTensor {
            shape: x.shape,
            data: x.data.iter().map(|v| v * s).collect(),
        })
    }

    fn concat(&self, parts: &[&CpuTensor]) -> Result<CpuTensor, BackendError> {
        ops::concat_channels(parts)
    }

    fn zeros(&self, shape: [usize; 4]) -> Result<CpuTensor, BackendError> {
        Ok(CpuTensor::zeros(shape))
    }

    fn slice_rows(
        &self,
        x: &CpuTensor,
        start: usize,
        end: usize,
    ) -> Result<CpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::rows(start, end, h)?;
        let rows = end - start;
        let mut data = Vec::with_capacity(n * c * rows * w);
        for plane in x.data.chunks(h * w) {
            data.extend_from_slice(&plane[start * w..end * w]);
        }
        Ok(CpuTensor {
            shape: [n, c, rows, w],
            data,
        })
    }

    fn write_rows(
        &self,
        dst: &mut CpuTensor,
        src: &CpuTensor,
        batch: usize,
        row0: usize,
    ) -> Result<(), BackendError> {
        let [n, c, h, w] = dst.shape;
        let sh = src.shape[2];
        if checks::write_rows(dst.shape, src.shape, batch, row0)? {
            // Same batch: every image's rows.
            for img in 0..n {
                let one = self.batch_item(src, img)?;
                self.write_rows(dst, &one, img, row0)?;
            }
            return Ok(());
        }
        for ch in 0..c {
            let d = &mut dst.data[((batch * c + ch) * h + row0) * w..][..sh * w];
            d.copy_from_slice(&src.data[ch * sh * w..(ch + 1) * sh * w]);
        }
        Ok(())
    }

    fn slice_channels(
        &self,
        x: &CpuTensor,
        start: usize,
        len: usize,
    ) -> Result<CpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::channels(start, len, c)?;
        let plane = h * w;
        let mut data = Vec::with_capacity(n * len * plane);
        for img in 0..n {
            data.extend_from_slice(
                &x.data[(img * c + start) * plane..(img * c + start + len) * plane],
            );
        }
        Ok(CpuTensor {
            shape: [n, len, h, w],
            data,
        })
    }

    fn batch_item(&self, x: &CpuTensor, index: usize) -> Result<CpuTensor, BackendError> {
        let [n, c, h, w] = x.shape;
        checks::batch_item(index, n)?;
        let per = c * h * w;
        Ok(CpuTensor {
            shape: [1, c, h, w],
            data: x.data[index * per..(index + 1) * per].to_vec(),
        })
    }

    fn group_norm(
        &self,
        x: CpuTensor,
        groups: usize,
        w: &HostTensor,
        b: &HostTensor,
    ) -> Result<CpuTensor, BackendError> {
        ops::group_norm(x, groups, w, b, 1e-5)
    }

    fn gathers_row_moments(&self) -> bool {
        // `group_norm` reduces the same row moments in the same order.
        true
    }

    fn add_row_moments(
        &self,
        x: &CpuTensor,
        row0: usize,
        into: &mut RowMoments,
    ) -> Result<(), BackendError> {
        let [n, c, h, w] = x.shape;
        checks::batch_item(0, n)?;
        if n != 1 {
            return Err(BackendError::Shape(format!(
                "row moments of a batch of {n}: want 1"
            )));
        }
        ops::add_row_moments(&x.data, [c, h, w], row0, into)
    }

    fn group_norm_with(
        &self,
        mut x: CpuTensor,
        groups: usize,
        moments: &RowMoments,
        w: &HostTensor,
        b: &HostTensor,
    ) -> Result<CpuTensor, BackendError> {
        checks::group_norm(x.shape, groups, w, b)?;
        let [n, c, h, wd] = x.shape;
        if n != 1 || moments.channels != c || moments.width != wd {
            return Err(BackendError::Shape(format!(
                "GroupNorm of {:?} with statistics of [{}, {}, {}]",
                x.shape, moments.channels, moments.rows, moments.width
            )));
        }
        ops::apply_group_norm(&mut x.data, [c, h, wd], groups, moments, w, b, 1e-5);
        Ok(x)
    }

    fn layer_norm(
        &self,
        x: &CpuTensor,
        affine: Option<(&HostTensor, &HostTensor)>,
    ) -> Result<CpuTensor, BackendError> {
        ops::layer_norm(x, affine, 1e-5)
    }

    fn avg_pool2(&self, x: &CpuTensor) -> Result<CpuTensor, BackendError> {
        checks::avg_pool2(x.shape)?;
        Ok(ops::avg_pool2(x))
    }

    fn upsample2(&self, x: &CpuTensor) -> Result<CpuTensor, BackendError> {
        Ok(ops::upsample_bilinear2(x))
    }

    fn gate_mix(
        &self,
        mut out: CpuTensor,
        gate: &CpuTensor,
        a: &CpuTensor,
        b: &CpuTensor,
    ) -> Result<CpuTensor, BackendError> {
        checks::same_shape(out.shape, gate.shape, "gate_mix")?;
        checks::same_shape(out.shape, a.shape, "gate_mix")?;
        checks::same_shape(out.shape, b.shape, "gate_mix")?;
        out.data
            .par_iter_mut()
            .zip(&gate.data)
            .zip(&a.data)
            .zip(&b.data)
            .for_each(|(((o, &g), &x), &y)| {
                let g = g.clamp(0.01, 0.99);
                *o += g * x + (1.0 - g) * y;
            });
        Ok(out)
    }

    fn gru_mix(
        &self,
        mut h: CpuTensor,
        z: &CpuTensor,
        q: &CpuTensor,
    ) -> Result<CpuTensor, BackendError> {
        checks::same_shape(h.shape, z.shape, "gru_mix")?;
        checks::same_shape(h.shape, q.shape, "gru_mix")?;
        h.data
            .par_iter_mut()
            .zip(&z.data)
            .zip(&q.data)
            .for_each(|((hv, &zv), &qv)| {
                *hv = (1.0 - zv) * *hv + zv * qv;
            });
        Ok(h)
    }

    fn attention(
        &self,
        x: &CpuTensor,
        w: &AttentionWeights<HostTensor>,
        layout: AttentionLayout,
        cross: bool,
    ) -> Result<CpuTensor, BackendError> {
        attention::attention(x, w, layout, cross)
    }

    fn global_matching(
        &self,
        left: &CpuTensor,
        right: &CpuTensor,
        allow_negative: bool,
        keep_probability: bool,
        pinned: &[(usize, usize)],
    ) -> Result<(MatchResult<CpuTensor>, Option<CpuTensor>), BackendError> {
        matching::global_matching(left, right, allow_negative, keep_probability, pinned)
    }

    fn correlation(
        &self,
        left: &CpuTensor,
        right: &CpuTensor,
        disparity: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor), BackendError> {
        matching::correlation(left, right, disparity)
    }

    fn global_refine_input(
        &self,
        disparity: &CpuTensor,
        confidence: &CpuTensor,
    ) -> Result<(CpuTensor, CpuTensor), BackendError> {
        let [h, w] = checks::single_channel(disparity.shape, "global refine")?;
        checks::same_shape(disparity.shape, confidence.shape, "global refine")?;
        let plane = h * w;
        let mut input = CpuTensor::zeros([1, 2, h, w]);
        let mut mask = CpuTensor::zeros([1, 1, h, w]);
        for i in 0..plane {
            let m = if confidence.data[i] > 0.2 { 1.0 } else { 0.0 };
            mask.data[i] = m;
            input.data[i] = disparity.data[i] / 100.0 * m;
            input.data[plane + i] = logit(m * confidence.data[i], 0.1);
        }
        Ok((input, mask))
    }

    fn global_refine_merge(
        &self,
        disparity: &CpuTensor,
        confidence: &CpuTensor,
        update: &CpuTensor,
        clamp: bool,
    ) -> Result<(CpuTensor, CpuTensor), BackendError> {
        checks::single_channel(disparity.shape, "global merge")?;
        checks::same_shape(disparity.shape, confidence.shape, "global merge")?;
        checks::same_shape(disparity.shape, update.shape, "global merge")?;
        let raw: Vec<f32> = (0..disparity.data.len())
            .map(|i| {
                let m = if confidence.data[i] > 0.2 { 1.0 } else { 0.0 };
                m * disparity.data[i] + (1.0 - m) * update.data[i]
            })
            .collect();
        let out = raw
            .iter()
            .map(|&d| if clamp { d.max(0.0) } else { d })
            .collect();
        Ok((
            CpuTensor {
                shape: disparity.shape,
                data: raw,
            },
            CpuTensor {
                shape: disparity.shape,
                data: out,
            },
        ))
    }

    fn confidence_logits(
        &self,
        confidence: &CpuTensor,
        occlusion: &CpuTensor,
    ) -> Result<CpuTensor, BackendError> {
        let [h, w] = checks::single_channel(confidence.shape, "confidence logits")?;
        checks::same_shape(confidence.shape, occlusion.shape, "confidence logits")?;
        let mut data: Vec<f32> = confidence.data.iter().map(|&c| logit(c, 0.01)).collect();
        data.extend(occlusion.data.iter().map(|&o| logit(o, 0.01)));
        Ok(CpuTensor {
            shape: [1, 2, h, w],
            data,
        })
    }

    fn local_update(
        &self,
        disparity: &CpuTensor,
        delta: &CpuTensor,
        conf_occ_update: &CpuTensor,
        logits: &CpuTensor,
        clamp: bool,
    ) -> Result<LocalStep<CpuTensor>, BackendError> {
        let [h, w] = checks::local_update(
            disparity.shape,
            delta.shape,
            conf_occ_update.shape,
            logits.shape,
        )?;
        let plane = h * w;
        let mut step = LocalStep {
            disparity_raw: CpuTensor::zeros([1, 1, h, w]),
            disparity: CpuTensor::zeros([1, 1, h, w]),
            confidence: CpuTensor::zeros([1, 1, h, w]),
            occlusion_raw: CpuTensor::zeros([1, 1, h, w]),
            occlusion: CpuTensor::zeros([1, 1, h, w]),
        };
        for i in 0..plane {
            let raw = disparity.data[i] + delta.data[i];
            let d = if clamp { raw.max(0.0) } else { raw };
            let conf = ops::sigmoid(conf_occ_update.data[i] + logits.data[i]);
            let occ = ops::sigmoid(conf_occ_update.data[plane + i] + logits.data[plane + i]);
            let column = (i % w) as f32;
            step.disparity_raw.data[i] = raw;
            step.disparity.data[i] = d;
            step.confidence.data[i] = conf;
            step.occlusion_raw.data[i] = occ;
            step.occlusion.data[i] = if column - d >= 0.0 { occ } else { 0.0 };
        }
        Ok(step)
    }

    fn convex_combine(
        &self,
        values: &[&CpuTensor],
        scales: &[f32],
        mask: &CpuTensor,
        factor: usize,
    ) -> Result<Vec<CpuTensor>, BackendError> {
        convex::convex_combine(values, scales, mask, factor)
    }
}
