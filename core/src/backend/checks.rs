//! The argument rules of the operations, shared by every backend: one rule
//! and one message per operation, checked before a backend allocates or
//! touches memory.

use super::{AttentionLayout, AttentionWeights, BackendError};
use crate::network::position::FEATURES_PER_AXIS;
use crate::tensor::HostTensor;

/// A tensor's `[batch, channels, height, width]`.
pub(crate) type Shape = [usize; 4];

/// What the checks need of a backend's weight: its dimensions and length.
pub(crate) trait WeightDims {
    fn dims(&self) -> &[usize];
    fn values(&self) -> usize;
}

impl WeightDims for HostTensor {
    fn dims(&self) -> &[usize] {
        &self.shape
    }

    fn values(&self) -> usize {
        self.data.len()
    }
}

fn shape_err(msg: String) -> BackendError {
    BackendError::Shape(msg)
}

pub(crate) fn same_shape(a: Shape, b: Shape, what: &str) -> Result<(), BackendError> {
    if a == b {
        Ok(())
    } else {
        Err(shape_err(format!("{what}: {a:?} vs {b:?}")))
    }
}

/// A `[1, 1, h, w]` map's `[h, w]`.
pub(crate) fn single_channel(s: Shape, what: &str) -> Result<[usize; 2], BackendError> {
    match s {
        [1, 1, h, w] => Ok([h, w]),
        s => Err(shape_err(format!(
            "{what}: expected a [1, 1, h, w] map, got {s:?}"
        ))),
    }
}

/// A bias, when there is one, has one value per output channel.
pub(crate) fn bias<W: WeightDims>(b: Option<&W>, n: usize, what: &str) -> Result<(), BackendError> {
    match b {
        Some(b) if b.values() != n => Err(shape_err(format!(
            "{what}: bias of {} values for {n} channels",
            b.values()
        ))),
        _ => Ok(()),
    }
}

fn weight_rank<W: WeightDims>(w: &W, dims: usize, what: &str) -> Result<(), BackendError> {
    if w.dims().len() != dims || w.values() != w.dims().iter().product::<usize>() {
        return Err(shape_err(format!(
            "{what}: weight of rank {} (want {dims})",
            w.dims().len()
        )));
    }
    Ok(())
}

/// A convolution's output size, `(ho, wo)`.
pub(crate) fn conv_output(
    (h, wd): (usize, usize),
    (kh, kw): (usize, usize),
    stride: usize,
    pad: (usize, usize),
) -> Result<(usize, usize), BackendError> {
    if h + 2 * pad.0 < kh || wd + 2 * pad.1 < kw || stride == 0 {
        return Err(shape_err(format!(
            "conv2d: input {h}x{wd} too small for kernel {kh}x{kw}"
        )));
    }
    Ok((
        (h + 2 * pad.0 - kh) / stride + 1,
        (wd + 2 * pad.1 - kw) / stride + 1,
    ))
}

/// A convolution's weight `[co, ci, kh, kw]` against its input.
pub(crate) fn conv2d<W: WeightDims>(x: Shape, w: &W) -> Result<(), BackendError> {
    weight_rank(w, 4, "conv2d")?;
    if w.dims()[1] != x[1] {
        return Err(shape_err(format!(
            "conv2d: input has {} channels, weight {:?}",
            x[1],
            w.dims()
        )));
    }
    Ok(())
}

/// How a transposed convolution is computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum ConvTranspose {
    /// Stride 1: a convolution with the kernel flipped and padding `k − 1 − pad`.
    AsConvolution,
    /// Kernel equal to the stride, no padding: every input pixel paints its
    /// own block of output pixels.
    Blocks,
}

/// A transposed convolution's weight `[ci, co, kh, kw]`, stride and padding.
pub(crate) fn conv_transpose2d<W: WeightDims>(
    x: Shape,
    w: &W,
    stride: usize,
    pad: usize,
) -> Result<ConvTranspose, BackendError> {
    weight_rank(w, 4, "conv_transpose2d")?;
    let d = w.dims();
    let (ci, kh, kw) = (x[1], d[2], d[3]);
    if d[0] != ci {
        return Err(shape_err(format!(
            "conv_transpose2d: input has {ci} channels, weight {d:?}"
        )));
    }
    if stride == 1 {
        if pad >= kh || pad >= kw {
            return Err(BackendError::Unsupported(format!(
                "conv_transpose2d: padding {pad} for kernel {kh}x{kw}"
            )));
        }
        return Ok(ConvTranspose::AsConvolution);
    }
    if kh != stride || kw != stride || pad != 0 {
        return Err(BackendError::Unsupported(format!(
            "conv_transpose2d: kernel {kh}x{kw}, stride {stride}, padding {pad}"
        )));
    }
    Ok(ConvTranspose::Blocks)
}

/// A 1×1 projection's weight `[co, ci]` and bias; returns `co`.
pub(crate) fn linear<W: WeightDims>(x: Shape, w: &W, b: Option<&W>) -> Result<usize, BackendError> {
    let ci = x[1];
    let co = w.dims().first().copied().unwrap_or(0);
    if co == 0 || w.values() != co * ci {
        return Err(shape_err(format!(
            "linear: weight {:?} for {ci} input channels",
            w.dims()
        )));
    }
    bias(b, co, "linear")?;
    Ok(co)
}

/// Channel concatenation: every part has the same batch and size; returns
/// the output shape.
pub(crate) fn concat(parts: &[Shape]) -> Result<Shape, BackendError> {
    let &[n, _, h, w] = parts
        .first()
        .ok_or_else(|| shape_err("concat of nothing".into()))?;
    if parts.iter().any(|p| p[0] != n || p[2] != h || p[3] != w) {
        return Err(shape_err(format!("concat of {parts:?}")));
    }
    Ok([n, parts.iter().map(|p| p[1]).sum(), h, w])
}

pub(crate) fn rows(start: usize, end: usize, h: usize) -> Result<(), BackendError> {
    if start > end || end > h {
        return Err(shape_err(format!("rows {start}..{end} of {h}")));
    }
    Ok(())
}

/// Writing `src`'s rows at `row0` of image `batch` of `dst`: one image, or
/// (`batch` 0) a whole batch of the same size. Returns whether it is the
/// whole batch.
pub(crate) fn write_rows(
    dst: Shape,
    src: Shape,
    batch: usize,
    row0: usize,
) -> Result<bool, BackendError> {
    let [n, c, h, w] = dst;
    let [sn, sc, sh, sw] = src;
    let same_batch = sn == n && n > 1 && batch == 0;
    if !(same_batch || sn == 1) || sc != c || sw != w || batch >= n || row0 + sh > h {
        return Err(shape_err(format!(
            "write rows {row0}.. of {src:?} into image {batch} of {dst:?}"
        )));
    }
    Ok(same_batch)
}

pub(crate) fn channels(start: usize, len: usize, c: usize) -> Result<(), BackendError> {
    if start + len > c {
        return Err(shape_err(format!(
            "channels {start}..{} of {c}",
            start + len
        )));
    }
    Ok(())
}

pub(crate) fn batch_item(index: usize, n: usize) -> Result<(), BackendError> {
    if index >= n {
        return Err(shape_err(format!("batch item {index} of {n}")));
    }
    Ok(())
}

pub(crate) fn group_norm<W: WeightDims>(
    x: Shape,
    groups: usize,
    w: &W,
    b: &W,
) -> Result<(), BackendError> {
    let c = x[1];
    if groups == 0 || !c.is_multiple_of(groups) || w.values() != c || b.values() != c {
        return Err(shape_err(format!(
            "group_norm: {c} channels, {groups} groups"
        )));
    }
    Ok(())
}

pub(crate) fn layer_norm<W: WeightDims>(
    x: Shape,
    affine: Option<(&W, &W)>,
) -> Result<(), BackendError> {
    let c = x[1];
    if let Some((g, b)) = affine
        && (g.values() != c || b.values() != c)
    {
        return Err(shape_err(format!(
            "layer_norm: affine of {} for {c} channels",
            g.values()
        )));
    }
    Ok(())
}

pub(crate) fn avg_pool2(x: Shape) -> Result<(), BackendError> {
    if !x[2].is_multiple_of(2) || !x[3].is_multiple_of(2) {
        return Err(shape_err(format!("2x2 pooling of odd size {x:?}")));
    }
    Ok(())
}

/// An attention layer's weights against its input; returns the head dimension.
pub(crate) fn attention<W: WeightDims>(
    x: Shape,
    w: &AttentionWeights<W>,
    layout: AttentionLayout,
    cross: bool,
) -> Result<usize, BackendError> {
    let [n, d, _, _] = x;
    if cross && n != 2 {
        return Err(shape_err(format!(
            "cross attention needs a batch of 2, got {n}"
        )));
    }
    if w.heads == 0 || d % w.heads != 0 {
        return Err(shape_err(format!(
            "attention: {d} channels in {} heads",
            w.heads
        )));
    }
    for (name, t) in [("q", &w.q), ("k", &w.k), ("v", &w.v), ("proj", &w.proj)] {
        if t.dims().first() != Some(&d) || t.values() != d * d {
            return Err(shape_err(format!(
                "attention {name} weight {:?} for {d} channels",
                t.dims()
            )));
        }
    }
    if w.v_bias.values() != d {
        return Err(shape_err(format!(
            "attention v bias of {} for {d} channels",
            w.v_bias.values()
        )));
    }
    let hd = d / w.heads;
    if let Some((pw, pb)) = &w.position {
        if layout == AttentionLayout::Row {
            return Err(BackendError::Unsupported(
                "position term on row attention".into(),
            ));
        }
        if pw.values() != hd * 2 * FEATURES_PER_AXIS || pb.values() != hd {
            return Err(shape_err(format!(
                "pe_proj {:?} for head dim {hd}",
                pw.dims()
            )));
        }
    }
    Ok(hd)
}

/// The global matching's two feature maps `[1, C, h, w]`.
pub(crate) fn global_matching(left: Shape, right: Shape) -> Result<(), BackendError> {
    if left[0] != 1 || right != left {
        return Err(shape_err(format!(
            "global matching of {left:?} and {right:?}"
        )));
    }
    Ok(())
}

/// The correlation lookup's feature maps `[1, C, h, w]` and disparity `[1, 1, h, w]`.
pub(crate) fn correlation(left: Shape, right: Shape, disp: Shape) -> Result<(), BackendError> {
    let [n, _, h, w] = left;
    if n != 1 || right != left || disp != [1, 1, h, w] {
        return Err(shape_err(format!(
            "correlation of {left:?}, {right:?} with disparity {disp:?}"
        )));
    }
    Ok(())
}

/// A local refinement step's maps; returns `[h, w]`.
pub(crate) fn local_update(
    disparity: Shape,
    delta: Shape,
    conf_occ_update: Shape,
    logits: Shape,
) -> Result<[usize; 2], BackendError> {
    let [h, w] = single_channel(disparity, "local update")?;
    same_shape(disparity, delta, "local update")?;
    if conf_occ_update != [1, 2, h, w] || logits != [1, 2, h, w] {
        return Err(shape_err("local update: confidence/occlusion maps".into()));
    }
    Ok([h, w])
}

/// Convex upsampling of `[1, 1, h, w]` maps by a `[1, 9, h·f, w·f]` mask,
/// one scale per map; returns `[h, w]`.
pub(crate) fn convex_combine(
    values: &[Shape],
    scales: usize,
    mask: Shape,
    factor: usize,
) -> Result<[usize; 2], BackendError> {
    let [mn, mc, mh, mw] = mask;
    let first = values
        .first()
        .ok_or_else(|| shape_err("convex combine of nothing".into()))?;
    let [_, _, h, w] = *first;
    if mn != 1 || mc != 9 || mh != h * factor || mw != w * factor || scales != values.len() {
        return Err(shape_err(format!(
            "convex combine: mask {mask:?} for maps {first:?}"
        )));
    }
    if values.iter().any(|v| *v != [1, 1, h, w]) {
        return Err(shape_err("convex combine: maps of different sizes".into()));
    }
    Ok([h, w])
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weight(shape: &[usize]) -> HostTensor {
        HostTensor::zeros(shape.to_vec())
    }

    #[test]
    fn conv_rules() {
        assert!(conv2d([1, 3, 8, 8], &weight(&[4, 3, 3, 3])).is_ok());
        assert!(conv2d([1, 2, 8, 8], &weight(&[4, 3, 3, 3])).is_err());
        assert!(conv2d([1, 3, 8, 8], &weight(&[4, 3, 3])).is_err());
        assert_eq!(conv_output((8, 7), (3, 3), 2, (1, 1)).ok(), Some((4, 4)));
        assert!(conv_output((1, 1), (3, 3), 1, (0, 0)).is_err());
        assert!(conv_output((8, 8), (3, 3), 0, (1, 1)).is_err());
        let w = weight(&[3, 5, 2, 2]);
        assert_eq!(
            conv_transpose2d([1, 3, 4, 4], &w, 2, 0).ok(),
            Some(ConvTranspose::Blocks)
        );
        assert_eq!(
            conv_transpose2d([1, 3, 4, 4], &w, 1, 1).ok(),
            Some(ConvTranspose::AsConvolution)
        );
        assert!(matches!(
            conv_transpose2d([1, 3, 4, 4], &w, 1, 2),
            Err(BackendError::Unsupported(_))
        ));
        assert!(matches!(
            conv_transpose2d([1, 3, 4, 4], &w, 3, 0),
            Err(BackendError::Unsupported(_))
        ));
        assert!(conv_transpose2d([1, 5, 4, 4], &w, 2, 0).is_err());
    }

    #[test]
    fn a_weight_whose_data_disagrees_with_its_shape_is_refused() {
        let short = HostTensor {
            shape: vec![4, 3, 3, 3],
            data: vec![0.0; 10],
        };
        assert!(conv2d([1, 3, 8, 8], &short).is_err());
    }

    #[test]
    fn linear_and_norm_rules() {
        let w = weight(&[6, 4]);
        assert_eq!(linear([1, 4, 2, 2], &w, None).ok(), Some(6));
        assert!(linear([1, 5, 2, 2], &w, None).is_err());
        assert!(linear([1, 4, 2, 2], &w, Some(&weight(&[5]))).is_err());
        assert!(group_norm([1, 6, 2, 2], 3, &weight(&[6]), &weight(&[6])).is_ok());
        assert!(group_norm([1, 6, 2, 2], 4, &weight(&[6]), &weight(&[6])).is_err());
        assert!(group_norm([1, 6, 2, 2], 0, &weight(&[6]), &weight(&[6])).is_err());
        assert!(layer_norm([1, 6, 2, 2], Some((&weight(&[6]), &weight(&[5])))).is_err());
        assert!(layer_norm::<HostTensor>([1, 6, 2, 2], None).is_ok());
    }

    #[test]
    fn layout_rules() {
        assert_eq!(
            concat(&[[2, 3, 4, 5], [2, 1, 4, 5]]).ok(),
            Some([2, 4, 4, 5])
        );
        assert!(concat(&[[2, 3, 4, 5], [1, 1, 4, 5]]).is_err());
        assert!(concat(&[]).is_err());
        assert!(rows(2, 1, 4).is_err() && rows(1, 5, 4).is_err() && rows(0, 4, 4).is_ok());
        assert_eq!(
            write_rows([2, 3, 8, 5], [2, 3, 2, 5], 0, 6).ok(),
            Some(true)
        );
        assert_eq!(
            write_rows([2, 3, 8, 5], [1, 3, 2, 5], 1, 6).ok(),
            Some(false)
        );
        assert!(write_rows([2, 3, 8, 5], [1, 3, 2, 5], 1, 7).is_err());
        assert!(write_rows([2, 3, 8, 5], [1, 3, 2, 5], 2, 0).is_err());
        assert!(channels(2, 3, 5).is_ok() && channels(3, 3, 5).is_err());
        assert!(batch_item(1, 2).is_ok() && batch_item(2, 2).is_err());
        assert!(avg_pool2([1, 1, 4, 6]).is_ok() && avg_pool2([1, 1, 4, 5]).is_err());
    }

    #[test]
    fn attention_rules() {
        let d = 8;
        let square = || weight(&[d, d]);
        let mut w = AttentionWeights {
            heads: 2,
            q: square(),
            k: square(),
            v: square(),
            v_bias: weight(&[d]),
            proj: square(),
            position: Some((weight(&[4, 2 * FEATURES_PER_AXIS]), weight(&[4]))),
        };
        assert_eq!(
            attention([1, d, 3, 3], &w, AttentionLayout::Grid, false).ok(),
            Some(4)
        );
        assert!(matches!(
            attention([1, d, 3, 3], &w, AttentionLayout::Row, false),
            Err(BackendError::Unsupported(_))
        ));
        assert!(attention([1, d, 3, 3], &w, AttentionLayout::Grid, true).is_err());
        w.heads = 3;
        assert!(attention([1, d, 3, 3], &w, AttentionLayout::Grid, false).is_err());
        w.heads = 2;
        w.v_bias = weight(&[d + 1]);
        assert!(attention([2, d, 3, 3], &w, AttentionLayout::Grid, true).is_err());
    }

    #[test]
    fn refinement_rules() {
        assert!(global_matching([1, 4, 3, 5], [1, 4, 3, 5]).is_ok());
        assert!(global_matching([2, 4, 3, 5], [2, 4, 3, 5]).is_err());
        assert!(correlation([1, 4, 3, 5], [1, 4, 3, 5], [1, 1, 3, 5]).is_ok());
        assert!(correlation([1, 4, 3, 5], [1, 4, 3, 5], [1, 1, 3, 4]).is_err());
        let map = [1, 1, 3, 5];
        assert_eq!(
            local_update(map, map, [1, 2, 3, 5], [1, 2, 3, 5]).ok(),
            Some([3, 5])
        );
        assert!(local_update(map, [1, 1, 3, 4], [1, 2, 3, 5], [1, 2, 3, 5]).is_err());
        assert!(local_update(map, map, [1, 1, 3, 5], [1, 2, 3, 5]).is_err());
        assert_eq!(
            convex_combine(&[map, map], 2, [1, 9, 12, 20], 4).ok(),
            Some([3, 5])
        );
        assert!(convex_combine(&[map, map], 1, [1, 9, 12, 20], 4).is_err());
        assert!(convex_combine(&[map, [1, 1, 3, 4]], 2, [1, 9, 12, 20], 4).is_err());
        assert!(convex_combine(&[], 0, [1, 9, 12, 20], 4).is_err());
    }
}
