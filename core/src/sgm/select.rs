//! Winner-take-all on the path sums, sub-pixel refinement, uniqueness and
//! the left-right check, one row at a time.

use rayon::prelude::*;

use super::SgmParams;
use super::simd::{Level, multiversion};

/// What a pixel's selection found.
pub(super) mod class {
    /// Passed the uniqueness and left-right checks.
    pub const VALID: u8 = 0;
    /// Failed the left-right check where the right view sees something
    /// nearer: hidden in the right image.
    pub const OCCLUDED: u8 = 1;
    /// Failed the uniqueness or left-right check otherwise (an unreliable
    /// match of a visible pixel), or removed as a speckle.
    pub const MISMATCH: u8 = 2;
    /// The match lies left of the right image's border: not visible there.
    pub const OUTSIDE: u8 = 3;
}

/// The whole frame's selection: disparity (pixels, sub-pixel), the
/// confidence the cost curve gives (see [`confidence`]) and the class of
/// every pixel.
pub(super) struct Selected {
    pub disp: Vec<f32>,
    pub confidence: Vec<f32>,
    pub class: Vec<u8>,
}

impl Selected {
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            disp: vec![0.0; w * h],
            confidence: vec![0.0; w * h],
            class: vec![class::MISMATCH; w * h],
        }
    }
}

/// Selects the rows `y0..` of one strip from its two path-sum volumes.
#[allow(clippy::too_many_arguments)]
pub(super) fn strip(
    level: Level,
    cost: &[u8],
    down: &[u16],
    up: &[u16],
    w: usize,
    d: usize,
    min: i32,
    params: &SgmParams,
    y0: usize,
    out: &mut Selected,
) {
    let n = down.len() / (w * d);
    let range = y0 * w..(y0 + n) * w;
    let disp = &mut out.disp[range.clone()];
    let margin = &mut out.confidence[range.clone()];
    let class = &mut out.class[range];
    let checks = Checks {
        uniqueness: u32::from(params.uniqueness),
        lr_tolerance: i32::from(params.lr_tolerance),
        min,
        fast: level != Level::Generic,
    };
    disp.par_chunks_mut(w)
        .zip(margin.par_chunks_mut(w))
        .zip(class.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || Row::new(w, d),
            |scratch, (r, ((disp, margin), class))| {
                let vol = r * w * d..(r + 1) * w * d;
                let (c, a, b) = (&cost[vol.clone()], &down[vol.clone()], &up[vol]);
                select_row(
                    level,
                    scratch,
                    c,
                    Sums::Two(a, b),
                    checks,
                    disp,
                    margin,
                    class,
                );
            },
        );
}

/// Selects one row at a time from the sums of its paths (the streaming
/// pass), with its own scratch.
pub(super) struct RowSelector {
    level: Level,
    row: Row,
    checks: Checks,
    w: usize,
}

impl RowSelector {
    pub fn new(level: Level, w: usize, d: usize, min: i32, params: &SgmParams) -> Self {
        Self {
            level,
            row: Row::new(w, d),
            checks: Checks {
                uniqueness: u32::from(params.uniqueness),
                lr_tolerance: i32::from(params.lr_tolerance),
                min,
                fast: level != Level::Generic,
            },
            w,
        }
    }

    /// Row `y` from its costs and sums (`w × d` each).
    pub fn select(&mut self, y: usize, cost: &[u8], sum: &[u16], out: &mut Selected) {
        let row = y * self.w..(y + 1) * self.w;
        select_row(
            self.level,
            &mut self.row,
            cost,
            Sums::One(sum),
            self.checks,
            &mut out.disp[row.clone()],
            &mut out.confidence[row.clone()],
            &mut out.class[row],
        );
    }
}

/// Aggregated-cost margin (`1 − best / second best`, the second best more
/// than one disparity away) that counts as half confident.
pub const HALF_MARGIN: f32 = 0.05;

/// Census distance of an unrelated match (half of the 62 bits).
pub const RANDOM_COST: f32 = 31.0;

/// A pixel's confidence in [0, 1] from its cost curve: the winner's margin
/// over the runner-up, `margin / (margin + HALF_MARGIN)` (it never saturates,
/// so it ranks even the best pixels), times how much better than chance its
/// own census distance is, `max(0, 1 − cost / RANDOM_COST)`.
/// The margin alone trusts a pixel whose costs are all poor but smoothed
/// into agreement by its neighbours; the raw cost says it matched nothing.
#[inline(always)]
pub(super) fn confidence(best: u16, second: u16, raw_cost: u8) -> f32 {
    let margin = if second == u16::MAX || second == 0 {
        1.0
    } else {
        1.0 - f32::from(best) / f32::from(second)
    };
    let matched = (1.0 - f32::from(raw_cost) / RANDOM_COST).max(0.0);
    margin / (margin + HALF_MARGIN) * matched
}

#[derive(Clone, Copy)]
struct Checks {
    uniqueness: u32,
    lr_tolerance: i32,
    min: i32,
    /// The AVX2 kernels may run (the pass's level has AVX2).
    fast: bool,
}

/// A row's path sums: whole, or in two parts (the eight-path pass keeps
/// the paths from above and from below apart).
#[derive(Clone, Copy)]
enum Sums<'a> {
    One(&'a [u16]),
    Two(&'a [u16], &'a [u16]),
}

/// Per-thread scratch of one row.
struct Row {
    /// One pixel's sums where they come in two parts.
    sum: Vec<u16>,
    best: Vec<u16>,
    /// Per right-image column, reversed (column `xr` at `w − 1 − xr`): the
    /// smallest sum matching it and that match's disparity index (the
    /// smaller index among equal sums; `u16::MAX` for none).
    right: Vec<u16>,
    right_index: Vec<u16>,
}

impl Row {
    fn new(w: usize, d: usize) -> Self {
        Self {
            sum: vec![0; d],
            best: vec![0; w],
            right: vec![u16::MAX; w],
            right_index: vec![u16::MAX; w],
        }
    }
}

/// The smallest of `v` (`u16::MAX` when empty).
#[inline(always)]
fn smallest(v: &[u16]) -> u16 {
    v.iter().copied().fold(u16::MAX, u16::min)
}

/// The smallest sum, its first index (the smallest `d` among equal sums)
/// and the smallest sum more than one index away from it.
#[inline(always)]
fn winner(s: &[u16], fast: bool) -> (u16, usize, u16) {
    #[cfg(target_arch = "x86_64")]
    if fast {
        // SAFETY: `fast` is set only where the CPU has AVX2.
        if let Some(r) = unsafe { super::kernel::winner_avx2(s) } {
            return r;
        }
    }
    let _ = fast;
    let d = s.len();
    let bs = smallest(s);
    let bi = s.iter().position(|&v| v == bs).unwrap_or(0);
    let second = smallest(&s[..bi.saturating_sub(1)]).min(smallest(&s[(bi + 2).min(d)..]));
    (bs, bi, second)
}

/// `s = a + b`, wrapping (the sums never reach `u16::MAX`).
#[inline(always)]
fn add(a: &[u16], b: &[u16], s: &mut [u16], fast: bool) {
    #[cfg(target_arch = "x86_64")]
    if fast {
        // SAFETY: `fast` is set only where the CPU has AVX2.
        if unsafe { super::kernel::add_avx2(a, b, s) }.is_some() {
            return;
        }
    }
    let _ = fast;
    for ((v, &p), &q) in s.iter_mut().zip(a).zip(b) {
        *v = p.wrapping_add(q);
    }
}

/// The right view's running best per column: where `s[k] < best[k]`, the
/// sum and its index `first + k` replace it. A column's candidates come in
/// increasing index, so keeping the old one on a tie keeps the smallest.
#[inline(always)]
fn right_min(best: &mut [u16], index: &mut [u16], s: &[u16], first: u16, fast: bool) {
    #[cfg(target_arch = "x86_64")]
    if fast {
        // SAFETY: `fast` is set only where the CPU has AVX2.
        if unsafe { super::kernel::right_min_avx2(best, index, s, first) }.is_some() {
            return;
        }
    }
    let _ = fast;
    for (((b, i), &v), k) in best.iter_mut().zip(index.iter_mut()).zip(s).zip(first..) {
        if v < *b {
            *b = v;
            *i = k;
        }
    }
}

multiversion! {
    fn select_row(row: &mut Row, cost: &[u8], sums: Sums<'_>, checks: Checks, disp: &mut [f32], margin: &mut [f32], class: &mut [u8]) = select_row_body;
}

#[inline(always)]
#[allow(clippy::too_many_arguments, clippy::needless_range_loop)]
fn select_row_body(
    row: &mut Row,
    cost: &[u8],
    sums: Sums<'_>,
    checks: Checks,
    disp: &mut [f32],
    margin: &mut [f32],
    class: &mut [u8],
) {
    let w = disp.len();
    let d = row.sum.len();
    let min = checks.min;
    row.right.fill(u16::MAX);
    row.right_index.fill(u16::MAX);
    for x in 0..w {
        let px = x * d..(x + 1) * d;
        let s: &[u16] = match sums {
            Sums::One(v) => &v[px],
            Sums::Two(a, b) => {
                add(&a[px.clone()], &b[px], &mut row.sum, checks.fast);
                &row.sum
            }
        };
        let (bs, bi, second) = winner(s, checks.fast);
        // The right view's best match for each of its columns: disparity
        // index i of column x is column x − min − i there.
        let first = x as i64 - i64::from(min);
        let hi = (first + 1).clamp(0, d as i64) as usize;
        let lo = ((first - w as i64 + 1).clamp(0, d as i64) as usize).min(hi);
        // `right` is kept reversed (column xr at w − 1 − xr), so these are
        // one forward run.
        if hi > lo {
            let start = (w as i64 - 1 - first + lo as i64) as usize;
            right_min(
                &mut row.right[start..start + (hi - lo)],
                &mut row.right_index[start..start + (hi - lo)],
                &s[lo..hi],
                lo as u16,
                checks.fast,
            );
        }
        // Parabola through the winner and its neighbours.
        let mut sub = bi as f32;
        if bi > 0 && bi + 1 < d {
            let (l, c, r) = (f32::from(s[bi - 1]), f32::from(bs), f32::from(s[bi + 1]));
            let denom = l + r - 2.0 * c;
            if denom > 0.0 {
                sub += ((l - r) / (2.0 * denom)).clamp(-0.5, 0.5);
            }
        }
        row.best[x] = bi as u16;
        disp[x] = min as f32 + sub;
        margin[x] = confidence(bs, second, cost[x * d + bi]);
        // Unique: every cost away from the winner beats it by the margin.
        let unique = u32::from(second) * (100 - checks.uniqueness) >= u32::from(bs) * 100;
        class[x] = if unique {
            class::VALID
        } else {
            class::MISMATCH
        };
    }
    // Left-right check of the unique winners.
    for x in 0..w {
        if class[x] != class::VALID {
            continue;
        }
        let bi = i64::from(row.best[x]);
        let xr = x as i64 - i64::from(min) - bi;
        if !(0..w as i64).contains(&xr) {
            class[x] = class::OUTSIDE;
            continue;
        }
        let dr = i32::from(row.right_index[w - 1 - xr as usize]);
        if (dr - bi as i32).abs() > checks.lr_tolerance {
            class[x] = class::MISMATCH;
        }
    }
    // Occluded or mismatched: a failed pixel is occluded when, matched at
    // the disparity of the background on its left (the nearest valid pixel
    // there), it lands where the right view sees something nearer.
    let mut background: Option<i64> = None;
    for x in 0..w {
        match class[x] {
            class::VALID => background = Some(i64::from(row.best[x])),
            class::MISMATCH => {
                if let Some(bg) = background {
                    let xr = x as i64 - i64::from(min) - bg;
                    if (0..w as i64).contains(&xr) {
                        let dr = i64::from(row.right_index[w - 1 - xr as usize]);
                        if dr > bg + i64::from(checks.lr_tolerance) {
                            class[x] = class::OCCLUDED;
                        }
                    }
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod kernel_tests {
    use super::*;

    /// Sums with many ties (values from a small set), `d` from 1 to 100.
    fn sums(seed: u64, d: usize) -> Vec<u16> {
        let mut x = seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
        (0..d)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                100 + (x % 6) as u16
            })
            .collect()
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn vector_and_portable_scans_agree() {
        // Every machine this is built for has AVX2; say so rather than skip.
        assert!(
            std::arch::is_x86_feature_detected!("avx2"),
            "this test compares the AVX2 scans and needs an AVX2 CPU"
        );
        for d in 1..=100 {
            for seed in 0..20 {
                let s = sums(seed * 131 + d as u64, d);
                assert_eq!(winner(&s, true), winner(&s, false), "d {d} seed {seed}");
                let (mut b1, mut i1) = (sums(seed + 7, d), vec![9u16; d]);
                let (mut b2, mut i2) = (b1.clone(), i1.clone());
                right_min(&mut b1, &mut i1, &s, 3, true);
                right_min(&mut b2, &mut i2, &s, 3, false);
                assert_eq!((b1, i1), (b2, i2), "d {d} seed {seed}");
            }
        }
    }

    #[test]
    fn the_winner_is_the_first_smallest_and_the_runner_up_skips_its_neighbours() {
        let s = [5u16, 3, 1, 2, 1, 9, 4];
        // First of the two 1s; 3, 1 (index 1..=3) are its neighbours.
        assert_eq!(winner(&s, false), (1, 2, 1));
        let s = [7u16, 1, 2, 8, 9];
        assert_eq!(winner(&s, false), (1, 1, 8));
        assert_eq!(winner(&[4u16], false), (4, 0, u16::MAX));
    }
}
