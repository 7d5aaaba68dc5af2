//! The path step written out in AVX2 intrinsics: the compiler's own
//! vectorisation of the portable step spends about twice the instructions
//! per lane block (bounds checks, accumulators spilled to the stack). The
//! portable step in [`super::stream`] defines the result; the tests check
//! that both give the same bits.

/// `N` path steps at one pixel, as [`super::stream`]'s portable step: `out[k]`
/// and `prev[k]` framed (`d + 2` values, sentinels at both ends), `sum` the
/// `d` sums (stored, or added to with `ADD`); returns each path's minimum.
/// `None` when a slice is too short for `d = cost.len()` (nothing written).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn step_avx2<const N: usize, const ADD: bool>(
    cost: &[u8],
    prev: [&[u16]; N],
    prev_min: [u16; N],
    p1: u16,
    p2: [u16; N],
    out: &mut [&mut [u16]; N],
    sum: &mut [u16],
) -> Option<[u16; N]> {
    use std::arch::x86_64::*;
    let d = cost.len();
    if sum.len() < d || prev.iter().any(|p| p.len() < d + 2) || out.iter().any(|o| o.len() < d + 2)
    {
        return None;
    }
    let full = d / 16 * 16;
    let p1v = _mm256_set1_epi16(p1 as i16);
    let jump: [u16; N] = std::array::from_fn(|k| prev_min[k].saturating_add(p2[k]));
    let jumpv: [__m256i; N] = std::array::from_fn(|k| _mm256_set1_epi16(jump[k] as i16));
    let minv: [__m256i; N] = std::array::from_fn(|k| _mm256_set1_epi16(prev_min[k] as i16));
    let mut mins = [_mm256_set1_epi16(-1); N];
    let cp = cost.as_ptr();
    let sp = sum.as_mut_ptr();
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 ≤ full ≤ d, and every slice holds d (+ 2) values,
        // checked above; loads and stores are unaligned.
        unsafe {
            let c = _mm256_cvtepu8_epi16(_mm_loadu_si128(cp.add(i) as *const __m128i));
            let mut acc = if ADD {
                _mm256_loadu_si256(sp.add(i) as *const __m256i)
            } else {
                _mm256_setzero_si256()
            };
            for k in 0..N {
                let pp = prev[k].as_ptr().add(i);
                let lower = _mm256_loadu_si256(pp as *const __m256i);
                let centre = _mm256_loadu_si256(pp.add(1) as *const __m256i);
                let upper = _mm256_loadu_si256(pp.add(2) as *const __m256i);
                let best = _mm256_min_epu16(
                    _mm256_min_epu16(centre, jumpv[k]),
                    _mm256_min_epu16(_mm256_adds_epu16(lower, p1v), _mm256_adds_epu16(upper, p1v)),
                );
                let v = _mm256_add_epi16(c, _mm256_sub_epi16(best, minv[k]));
                _mm256_storeu_si256(out[k].as_mut_ptr().add(i + 1) as *mut __m256i, v);
                acc = _mm256_add_epi16(acc, v);
                mins[k] = _mm256_min_epu16(mins[k], v);
            }
            _mm256_storeu_si256(sp.add(i) as *mut __m256i, acc);
        }
        i += 16;
    }
    let mut result = [u16::MAX; N];
    for k in 0..N {
        let m = _mm_min_epu16(
            _mm256_castsi256_si128(mins[k]),
            _mm256_extracti128_si256::<1>(mins[k]),
        );
        result[k] = _mm_extract_epi16::<0>(_mm_minpos_epu16(m)) as u16;
    }
    for i in full..d {
        let c = u16::from(cost[i]);
        let mut acc = if ADD { sum[i] } else { 0 };
        for k in 0..N {
            let pv = &prev[k][i..i + 3];
            let v = super::aggregate::path_value(c, pv[1], pv[0], pv[2], p1, jump[k], prev_min[k]);
            out[k][i + 1] = v;
            acc = acc.wrapping_add(v);
            result[k] = result[k].min(v);
        }
        sum[i] = acc;
    }
    Some(result)
}
