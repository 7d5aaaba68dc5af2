//! Element types a checkpoint may store, and their conversion to f32.
//!
//! Conversions read little-endian bytes straight from the (mapped) file into the
//! output `Vec<f32>`, so no intermediate copy of a tensor is ever made.

/// A floating-point element type that loads (converted to f32).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Elem {
    F32,
    F16,
    BF16,
    F64,
}

impl Elem {
    pub(super) fn size(self) -> usize {
        match self {
            Elem::F16 | Elem::BF16 => 2,
            Elem::F32 => 4,
            Elem::F64 => 8,
        }
    }

    pub(super) fn name(self) -> &'static str {
        match self {
            Elem::F32 => "float32",
            Elem::F16 => "float16",
            Elem::BF16 => "bfloat16",
            Elem::F64 => "float64",
        }
    }
}

/// Exact IEEE half → single conversion (every f16 is representable as f32).
pub(super) fn f16_to_f32(bits: u16) -> f32 {
    let sign = u32::from(bits >> 15) << 31;
    let exp = u32::from((bits >> 10) & 0x1f);
    let mant = u32::from(bits & 0x3ff);
    let out = match (exp, mant) {
        (0, 0) => sign,
        (0, _) => {
            // Subnormal: shift the mantissa up until its leading one becomes implicit.
            let shift = mant.leading_zeros() - 21; // 1..=10
            let mant = (mant << shift) & 0x3ff;
            sign | ((113 - shift) << 23) | (mant << 13)
        }
        (0x1f, _) => sign | 0x7f80_0000 | (mant << 13), // inf, and NaN keeping its payload
        _ => sign | ((exp + 112) << 23) | (mant << 13),
    };
    f32::from_bits(out)
}

/// bfloat16 is the upper half of an f32.
pub(super) fn bf16_to_f32(bits: u16) -> f32 {
    f32::from_bits(u32::from(bits) << 16)
}

/// Converts `numel` elements of a strided view into `storage` (raw little-endian
/// bytes of elements of type `elem`).
///
/// The caller has checked that every index the view reaches,
/// `offset + Σ (size[i]-1)·stride[i]`, lies inside `storage`, and that
/// `numel = Π size[i]` is affordable.
pub(super) fn gather(
    elem: Elem,
    storage: &[u8],
    offset: usize,
    size: &[usize],
    stride: &[usize],
    numel: usize,
) -> Vec<f32> {
    match elem {
        Elem::F32 => gather_as::<4>(storage, offset, size, stride, numel, f32::from_le_bytes),
        Elem::F64 => gather_as::<8>(storage, offset, size, stride, numel, |b| {
            f64::from_le_bytes(b) as f32
        }),
        Elem::F16 => gather_as::<2>(storage, offset, size, stride, numel, |b| {
            f16_to_f32(u16::from_le_bytes(b))
        }),
        Elem::BF16 => gather_as::<2>(storage, offset, size, stride, numel, |b| {
            bf16_to_f32(u16::from_le_bytes(b))
        }),
    }
}

fn gather_as<const W: usize>(
    storage: &[u8],
    offset: usize,
    size: &[usize],
    stride: &[usize],
    numel: usize,
    convert: impl Fn([u8; W]) -> f32,
) -> Vec<f32> {
    let (elems, _) = storage.as_chunks::<W>();
    let mut out = Vec::with_capacity(numel);
    if numel == 0 {
        return out;
    }
    if is_row_major(size, stride) {
        out.extend(elems[offset..offset + numel].iter().map(|&b| convert(b)));
        return out;
    }
    // Walk the view in row-major order with an odometer over its indices.
    let mut index = vec![0usize; size.len()];
    let mut at = offset;
    for _ in 0..numel {
        out.push(convert(elems[at]));
        for d in (0..size.len()).rev() {
            index[d] += 1;
            if index[d] < size[d] {
                at += stride[d];
                break;
            }
            at -= stride[d] * (size[d] - 1);
            index[d] = 0;
        }
    }
    out
}

/// Whether a view of these sizes and strides is plain contiguous row-major
/// (dimensions of size 1 may carry any stride).
fn is_row_major(size: &[usize], stride: &[usize]) -> bool {
    let mut expected = 1usize;
    for (&n, &s) in size.iter().zip(stride).rev() {
        if n != 1 && s != expected {
            return false;
        }
        expected = expected.saturating_mul(n);
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An independent definition: value = (-1)^s · 2^(e-15) · (1 + m/1024), or subnormal.
    fn f16_reference(bits: u16) -> f64 {
        let s = if bits >> 15 == 1 { -1.0 } else { 1.0 };
        let e = i32::from((bits >> 10) & 0x1f);
        let m = f64::from(bits & 0x3ff);
        match e {
            0 => s * m * 2f64.powi(-24),
            31 if m == 0.0 => s * f64::INFINITY,
            31 => f64::NAN,
            _ => s * (1.0 + m / 1024.0) * 2f64.powi(e - 15),
        }
    }

    #[test]
    fn f16_conversion_is_exact_for_all_65536_values() {
        for bits in 0..=u16::MAX {
            let got = f16_to_f32(bits);
            let want = f16_reference(bits);
            if want.is_nan() {
                assert!(got.is_nan(), "{bits:#06x}");
                // The quiet bit and payload survive the widening.
                assert_eq!(got.to_bits() & 0x007f_e000, u32::from(bits & 0x3ff) << 13);
            } else {
                assert_eq!(f64::from(got), want, "{bits:#06x}");
                assert_eq!(got.is_sign_negative(), bits >> 15 == 1, "{bits:#06x}");
            }
        }
    }

    #[test]
    fn bf16_known_values() {
        assert_eq!(bf16_to_f32(0x3f80), 1.0);
        assert_eq!(bf16_to_f32(0xc040), -3.0);
        assert_eq!(bf16_to_f32(0x4049), 3.140625);
        assert_eq!(bf16_to_f32(0x7f80), f32::INFINITY);
    }

    #[test]
    fn gather_transposed_and_broadcast_views() {
        let storage: Vec<u8> = (0..6).flat_map(|v| (v as f32).to_le_bytes()).collect();
        // The transpose of a 2×3 matrix.
        assert_eq!(
            gather(Elem::F32, &storage, 0, &[3, 2], &[1, 3], 6),
            [0., 3., 1., 4., 2., 5.]
        );
        // Stride 0 repeats an element; an offset skips the start.
        assert_eq!(
            gather(Elem::F32, &storage, 4, &[2, 2], &[0, 1], 4),
            [4., 5., 4., 5.]
        );
        // A 0-d tensor is one element.
        assert_eq!(gather(Elem::F32, &storage, 2, &[], &[], 1), [2.]);
        assert!(is_row_major(&[2, 1, 3], &[3, 99, 1]));
        assert!(!is_row_major(&[3, 2], &[1, 3]));
    }
}
