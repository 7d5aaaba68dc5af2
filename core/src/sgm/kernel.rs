//! The path step written out in AVX2 intrinsics: the compiler's own
//! vectorisation of the portable step spends about twice the instructions
//! per lane block (bounds checks, accumulators spilled to the stack). The
//! portable `aggregate::path_step` defines the result; the tests check
//! that both give the same bits. The selection's winner scan and the right
//! view's running minimum are here for the same reason.

/// `N` path steps at one pixel, as the portable `aggregate::path_step`: `out[k]`
/// and `prev[k]` framed (`d + 2` values, sentinels at both ends), `sum` the
/// `d` sums (stored, or added to with `ADD`); returns each path's minimum.
/// `None` when a slice is too short for `d = cost.len()` (nothing written).
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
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

/// `s = a + b` (wrapping, as the portable sum). `None` when the slices
/// are not all `s.len()` long.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn add_avx2(a: &[u16], b: &[u16], s: &mut [u16]) -> Option<()> {
    use std::arch::x86_64::*;
    let d = s.len();
    if a.len() != d || b.len() != d {
        return None;
    }
    let full = d / 16 * 16;
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 ≤ d for all three slices (checked above).
        unsafe {
            let v = _mm256_add_epi16(
                _mm256_loadu_si256(a.as_ptr().add(i) as *const __m256i),
                _mm256_loadu_si256(b.as_ptr().add(i) as *const __m256i),
            );
            _mm256_storeu_si256(s.as_mut_ptr().add(i) as *mut __m256i, v);
        }
        i += 16;
    }
    for k in full..d {
        s[k] = a[k].wrapping_add(b[k]);
    }
    Some(())
}

/// One pixel's selection scan over its sums `s`: the smallest, its first
/// index, and the smallest more than one index away from it (`u16::MAX`
/// if none). `None` when `s` holds fewer than 16 sums.
///
/// Branch-free over whole registers (the last one overlapping the one
/// before where `s.len()` is not a multiple of 16): where the winner lies
/// differs from pixel to pixel, so an early exit mispredicts.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn winner_avx2(s: &[u16]) -> Option<(u16, usize, u16)> {
    use std::arch::x86_64::*;
    let d = s.len();
    if d < 16 {
        return None;
    }
    let p = s.as_ptr();
    let last = d - 16;
    // SAFETY: every load reads 16 values at an offset ≤ d − 16.
    let load = |at: usize| unsafe { _mm256_loadu_si256(p.add(at.min(last)) as *const __m256i) };
    let chunks = d.div_ceil(16);
    let mut m = load(last);
    for c in 0..chunks {
        m = _mm256_min_epu16(m, load(16 * c));
    }
    let best = hmin(m);
    // The first index holding it: the chunks from the last to the first,
    // each one that holds it overwriting the answer.
    let bv = _mm256_set1_epi16(best as i16);
    let mut bi = 0;
    for c in (0..chunks).rev() {
        let at = (16 * c).min(last);
        let mask = _mm256_movemask_epi8(_mm256_cmpeq_epi16(load(at), bv)) as u32;
        let here = at + mask.trailing_zeros() as usize / 2;
        bi = if mask != 0 { here } else { bi };
    }
    // The runner-up: the winner and its neighbours masked out. Indices stay
    // below 4096 + 16, so signed compares are exact.
    let (lo, hi) = (bi.saturating_sub(1), (bi + 1).min(d - 1));
    let lov = _mm256_set1_epi16(lo as i16);
    let hiv = _mm256_set1_epi16(hi as i16);
    let step = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let mut secv = _mm256_set1_epi16(-1);
    for c in 0..chunks {
        let at = (16 * c).min(last);
        let idx = _mm256_add_epi16(_mm256_set1_epi16(at as i16), step);
        let outside = _mm256_or_si256(_mm256_cmpgt_epi16(lov, idx), _mm256_cmpgt_epi16(idx, hiv));
        // Lanes inside lo..=hi become u16::MAX.
        let v = _mm256_or_si256(
            load(at),
            _mm256_andnot_si256(outside, _mm256_set1_epi16(-1)),
        );
        secv = _mm256_min_epu16(secv, v);
    }
    Some((best, bi, hmin(secv)))
}

/// The right view's running best per column, as the portable
/// `select::right_min`: where `s[k] < best[k]`, `best[k] = s[k]` and
/// `index[k] = first + k`. `None` when a slice is shorter than `best`.
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
pub(super) unsafe fn right_min_avx2(
    best: &mut [u16],
    index: &mut [u16],
    s: &[u16],
    first: u16,
) -> Option<()> {
    use std::arch::x86_64::*;
    let n = best.len();
    if s.len() < n || index.len() < n {
        return None;
    }
    let full = n / 16 * 16;
    let step = _mm256_setr_epi16(0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 14, 15);
    let mut i = 0;
    while i < full {
        // SAFETY: i + 16 ≤ n ≤ every slice's length (checked above).
        unsafe {
            let v = _mm256_loadu_si256(s.as_ptr().add(i) as *const __m256i);
            let bp = best.as_mut_ptr().add(i) as *mut __m256i;
            let ip = index.as_mut_ptr().add(i) as *mut __m256i;
            let old = _mm256_loadu_si256(bp);
            let m = _mm256_min_epu16(v, old);
            // Equal to the old best: it stays (ties keep the smaller index,
            // which came first).
            let keep = _mm256_cmpeq_epi16(m, old);
            let idx =
                _mm256_add_epi16(_mm256_set1_epi16(first.wrapping_add(i as u16) as i16), step);
            _mm256_storeu_si256(bp, m);
            _mm256_storeu_si256(ip, _mm256_blendv_epi8(idx, _mm256_loadu_si256(ip), keep));
        }
        i += 16;
    }
    for k in full..n {
        if s[k] < best[k] {
            best[k] = s[k];
            index[k] = first.wrapping_add(k as u16);
        }
    }
    Some(())
}

/// The smallest of sixteen `u16` lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
#[inline]
fn hmin(v: std::arch::x86_64::__m256i) -> u16 {
    use std::arch::x86_64::*;
    let m = _mm_min_epu16(_mm256_castsi256_si128(v), _mm256_extracti128_si256::<1>(v));
    _mm_extract_epi16::<0>(_mm_minpos_epu16(m)) as u16
}
