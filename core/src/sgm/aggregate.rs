//! Matching costs and their 8-path aggregation over strips of rows.
//!
//! Two workers aggregate each strip at once, each into its own `u16` sum
//! volume: one the four paths that come from above and from the left
//! (↓ ↘ ↙ →), the other the four from below and from the right (↑ ↖ ↗ ←).
//! The paths from above carry their last row from one strip to the next. The
//! paths from below would need the strips in the other order, so with more
//! than one strip a first pass runs them alone from the bottom up and keeps
//! their rows at each strip boundary: every strip then starts from exactly
//! the values a whole-frame pass has there, and the sums are the same bits.

use rayon::prelude::*;

use super::census::Census;
use super::select::{self, Selected};
use super::simd::{Level, multiversion};
use super::{MIN_STRIP_ROWS, SgmError, SgmParams, SgmPlan, default_max_disparity, unit_done};
use crate::network::band::UnitGate;

/// Cost of a disparity whose match lies outside the right image: about the
/// cost of a poor match, so the smoothness terms carry the surface's
/// disparity into the left border instead of the cost choosing one.
const OUTSIDE_COST: u8 = 24;

/// Guard value beside each pixel's disparities in the path buffers: larger
/// than any aggregated cost, so `d ± 1` never reaches past the range.
const SENTINEL: u16 = 0x7fff;

/// Largest P2: keeps the sum of eight paths (each ≤ 62 + P2) inside `u16`.
const MAX_P2: u16 = 8000;

/// Volume bytes per pixel and disparity: the cost (`u8`) and two sums.
const VOLUME_BYTES: u64 = 5;

/// Without a budget, strips keep the working memory near this.
pub const DEFAULT_BUDGET: u64 = 1 << 30;

/// Bytes per pixel that live for the whole pass: both census images, the
/// luminance, and the selected disparity, margin and class.
const FRAME_BYTES: u64 = 8 + 8 + 1 + 4 + 4 + 1;

/// Bytes per pixel of the post-processing scratch, its largest step: hole
/// filling's candidate codes (2) and its eight planes of the nearest valid
/// code per direction (16). The median holds 9 (keys, validity, output),
/// the speckle labels 8.
const POST_BYTES: u64 = 2 + 16;

fn check(width: usize, height: usize, params: &SgmParams) -> Result<(i32, usize), SgmError> {
    if width == 0 || height == 0 {
        return Err(SgmError::View(crate::input::ViewError::Empty {
            width,
            height,
        }));
    }
    let min = params.min_disparity;
    let width_i32 = i32::try_from(width).unwrap_or(i32::MAX);
    let max = params.max_disparity.unwrap_or_else(|| {
        default_max_disparity(width)
            .min(width_i32)
            .max(min.saturating_add(1))
    });
    let w = i64::try_from(width).unwrap_or(i64::MAX);
    let (lo, hi) = (i64::from(min), i64::from(max));
    if hi <= lo || hi - lo > 4096 || hi > w || lo <= -w {
        return Err(SgmError::Range { min, max, width });
    }
    if params.p1 == 0 || params.p2 <= params.p1 || params.p2 > MAX_P2 {
        return Err(SgmError::Param {
            name: "p2",
            value: format!("{} (p1 {})", params.p2, params.p1),
            why: "needs 0 < p1 < p2 ≤ 8000",
        });
    }
    if params.uniqueness >= 100 {
        return Err(SgmError::Param {
            name: "uniqueness",
            value: params.uniqueness.to_string(),
            why: "is a percentage below 100",
        });
    }
    if !(params.speckle_range >= 0.0 && params.speckle_range.is_finite()) {
        return Err(SgmError::Param {
            name: "speckle_range",
            value: params.speckle_range.to_string(),
            why: "must be a finite number ≥ 0",
        });
    }
    Ok((min, (hi - lo) as usize))
}

/// Predicted peak of a plan with `strips` strips.
fn peak(width: usize, height: usize, d: usize, strips: usize) -> u64 {
    let (w, h, dd) = (width as u64, height as u64, d as u64);
    let rows = height.div_ceil(strips) as u64;
    let row_buf = w * (dd + 2) * 2 + w * 2;
    // Per worker: three path rows from the previous row, three being
    // written, and the horizontal path's two pixels.
    let buffers = 2 * 6 * row_buf;
    let boundaries = (strips as u64 - 1) * 3 * row_buf;
    let strip = rows * w * dd * VOLUME_BYTES + buffers + boundaries;
    h * w * FRAME_BYTES + strip.max(h * w * POST_BYTES)
}

pub(super) fn plan(
    width: usize,
    height: usize,
    params: &SgmParams,
    memory_budget: Option<u64>,
) -> Result<SgmPlan, SgmError> {
    let (min_disparity, disparities) = check(width, height, params)?;
    if let Some(v) = params.paths.from_above_streamed() {
        // Streamed: one pass whatever the budget; only its floor can fail.
        let (w, h) = (width as u64, height as u64);
        let peak = h * w * FRAME_BYTES
            + super::stream::buffer_bytes(width, disparities, v).max(h * w * POST_BYTES);
        if let Some(budget) = memory_budget.filter(|&b| b < peak) {
            return Err(SgmError::BudgetTooSmall {
                width,
                height,
                disparities,
                budget,
                minimum: peak,
            });
        }
        return Ok(SgmPlan {
            width,
            height,
            min_disparity,
            disparities,
            strip_rows: height,
            strips: 1,
            peak_bytes: peak,
            minimum_bytes: peak,
            paths: params.paths,
        });
    }
    let most = height.div_ceil(MIN_STRIP_ROWS).max(1);
    let (mut minimum, mut best_k) = (u64::MAX, 1);
    for k in 1..=most {
        let p = peak(width, height, disparities, k);
        if p < minimum {
            (minimum, best_k) = (p, k);
        }
    }
    let budget = memory_budget.unwrap_or(DEFAULT_BUDGET.max(minimum));
    if budget < minimum {
        return Err(SgmError::BudgetTooSmall {
            width,
            height,
            disparities,
            budget,
            minimum,
        });
    }
    let strips = (1..=best_k)
        .find(|&k| peak(width, height, disparities, k) <= budget)
        .unwrap_or(best_k);
    let strip_rows = height.div_ceil(strips);
    Ok(SgmPlan {
        width,
        height,
        min_disparity,
        disparities,
        strip_rows,
        strips: height.div_ceil(strip_rows),
        peak_bytes: peak(width, height, disparities, strips),
        minimum_bytes: minimum,
        paths: params.paths,
    })
}

/// One path direction's rows: the previous row's aggregated costs and the
/// row being written, each pixel's `d` values framed by two sentinels, and
/// each pixel's minimum.
pub(super) struct PathRows {
    pub prev: Vec<u16>,
    pub prev_min: Vec<u16>,
    pub cur: Vec<u16>,
    pub cur_min: Vec<u16>,
}

impl PathRows {
    pub fn new(w: usize, d: usize) -> Self {
        let mut row = vec![0u16; w * (d + 2)];
        for px in row.chunks_exact_mut(d + 2) {
            px[0] = SENTINEL;
            px[d + 1] = SENTINEL;
        }
        Self {
            prev: row.clone(),
            prev_min: vec![0; w],
            cur: row,
            cur_min: vec![0; w],
        }
    }

    pub fn swap(&mut self) {
        std::mem::swap(&mut self.prev, &mut self.cur);
        std::mem::swap(&mut self.prev_min, &mut self.cur_min);
    }

    fn copy_prev_from(&mut self, other: &PathRows) {
        self.prev.copy_from_slice(&other.prev);
        self.prev_min.copy_from_slice(&other.prev_min);
    }
}

/// Lanes of `d` handled at once: one 256-bit register of `u16`.
const LANES: usize = 16;

/// `N` path steps at one pixel into `out` (framed like `prev`), their sum
/// stored in `sum` (or added to it with `ADD`); returns each path's minimum.
/// One pass over `d` in lanes of 16, so the cost and the sum are read and
/// written once and the accumulators stay in registers; the AVX2 kernel
/// where `fast`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub(super) fn path_step<const N: usize, const ADD: bool>(
    cost: &[u8],
    prev: [&[u16]; N],
    prev_min: [u16; N],
    p1: u16,
    p2: [u16; N],
    out: &mut [&mut [u16]; N],
    sum: &mut [u16],
    fast: bool,
) -> [u16; N] {
    #[cfg(target_arch = "x86_64")]
    if fast {
        // SAFETY: `fast` is set only where the CPU has AVX2 (`Frame::new`).
        let r =
            unsafe { super::kernel::step_avx2::<N, ADD>(cost, prev, prev_min, p1, p2, out, sum) };
        if let Some(r) = r {
            return r;
        }
    }
    let _ = fast;
    let d = cost.len();
    let jump: [u16; N] = std::array::from_fn(|k| prev_min[k].saturating_add(p2[k]));
    let full = d / LANES * LANES;
    let mut mins = [[u16::MAX; LANES]; N];
    for i in (0..full).step_by(LANES) {
        let cs = &cost[i..i + LANES];
        let mut c = [0u16; LANES];
        for l in 0..LANES {
            c[l] = u16::from(cs[l]);
        }
        let mut acc = [0u16; LANES];
        if ADD {
            acc.copy_from_slice(&sum[i..i + LANES]);
        }
        for k in 0..N {
            let v = path_lanes(&c, &prev[k][i..], p1, jump[k], prev_min[k]);
            out[k][i + 1..i + 1 + LANES].copy_from_slice(&v);
            acc = add_lanes(acc, v);
            mins[k] = min_lanes(mins[k], v);
        }
        sum[i..i + LANES].copy_from_slice(&acc);
    }
    let mut result = mins.map(|m| m.into_iter().fold(u16::MAX, u16::min));
    for i in full..d {
        let c = u16::from(cost[i]);
        let mut acc = if ADD { sum[i] } else { 0 };
        for k in 0..N {
            let pv = &prev[k][i..i + 3];
            let v = path_value(c, pv[1], pv[0], pv[2], p1, jump[k], prev_min[k]);
            out[k][i + 1] = v;
            acc = acc.wrapping_add(v);
            result[k] = result[k].min(v);
        }
        sum[i] = acc;
    }
    result
}

/// One path's value at one disparity from the previous pixel's `d`, `d − 1`
/// and `d + 1`; `best ≥ prev_min` and `best − prev_min ≤ P2`, so nothing
/// overflows.
#[inline(always)]
pub(super) fn path_value(
    c: u16,
    centre: u16,
    lower: u16,
    upper: u16,
    p1: u16,
    jump: u16,
    prev_min: u16,
) -> u16 {
    let best = centre
        .min(lower.saturating_add(p1))
        .min(upper.saturating_add(p1))
        .min(jump);
    c.wrapping_add(best.wrapping_sub(prev_min))
}

/// [`path_value`] for [`LANES`] disparities from `prev`, which starts at the
/// disparity below the first (the sentinel for the first chunk). Computed
/// into a value, not in place, so nothing can alias and it stays in a
/// register.
#[inline(always)]
fn path_lanes(c: &[u16; LANES], prev: &[u16], p1: u16, jump: u16, prev_min: u16) -> [u16; LANES] {
    let prev = &prev[..LANES + 2];
    let mut v = [0u16; LANES];
    for l in 0..LANES {
        v[l] = path_value(c[l], prev[l + 1], prev[l], prev[l + 2], p1, jump, prev_min);
    }
    v
}

#[inline(always)]
fn add_lanes(a: [u16; LANES], b: [u16; LANES]) -> [u16; LANES] {
    let mut r = [0u16; LANES];
    for l in 0..LANES {
        r[l] = a[l].wrapping_add(b[l]);
    }
    r
}

#[inline(always)]
fn min_lanes(a: [u16; LANES], b: [u16; LANES]) -> [u16; LANES] {
    let mut r = [0u16; LANES];
    for l in 0..LANES {
        r[l] = a[l].min(b[l]);
    }
    r
}

/// The path start: `L = C` (an all-zero previous pixel gives exactly that).
pub(super) fn zero_pixel(d: usize) -> Vec<u16> {
    let mut z = vec![0u16; d + 2];
    z[0] = SENTINEL;
    z[d + 1] = SENTINEL;
    z
}

/// Everything a strip's workers read.
pub(super) struct Frame<'a> {
    pub w: usize,
    pub h: usize,
    pub d: usize,
    pub p1: u16,
    /// P2 after the intensity adaptation, by the intensity step.
    pub p2: [u16; 256],
    pub gray: &'a [u8],
    /// Whether the AVX2 path step may run (the pass's level has AVX2).
    pub fast: bool,
}

impl<'a> Frame<'a> {
    pub fn new(w: usize, h: usize, d: usize, params: &SgmParams, gray: &'a [u8]) -> Self {
        Self {
            w,
            h,
            d,
            p1: params.p1,
            p2: p2_table(params),
            gray,
            fast: Level::detect() != Level::Generic,
        }
    }

    #[inline]
    pub fn p2_between(&self, a: usize, b: usize) -> u16 {
        self.p2[usize::from(self.gray[a].abs_diff(self.gray[b]))]
    }
}

pub(super) fn p2_table(params: &SgmParams) -> [u16; 256] {
    let mut t = [params.p2; 256];
    if params.p2_gamma > 0 {
        let g = u32::from(params.p2_gamma);
        for (delta, v) in t.iter_mut().enumerate() {
            let adapted = u32::from(params.p2) * g / (g + delta as u32);
            *v = adapted.max(u32::from(params.p1) + 1) as u16;
        }
    }
    t
}

/// Matching costs of rows `y0..y0 + rows`: `C(y, x, d) = popcount(L(y, x) ^
/// R(y, x − min − d))` (`rc` holds the right rows reversed), [`OUTSIDE_COST`]
/// where that column is outside.
#[allow(clippy::too_many_arguments)]
fn costs(
    level: Level,
    lc: &Census,
    rc: &Census,
    w: usize,
    d: usize,
    min: i32,
    y0: usize,
    out: &mut [u8],
) {
    out.par_chunks_mut(w * d).enumerate().for_each(|(r, row)| {
        let y = y0 + r;
        cost_row(
            level,
            &lc[y * w..(y + 1) * w],
            &rc[y * w..(y + 1) * w],
            d,
            min,
            row,
        );
    });
}

multiversion! {
    fn cost_row_vector(lrow: &[u64], reversed: &[u64], d: usize, min: i32, out: &mut [u8]) = cost_row_body;
}

/// One row's costs (see [`costs`]). With AVX2 but not AVX-512 the scalar
/// `popcnt` is used: the compiler's byte-table version spends two vector
/// instructions per cost and more to pack the counts into bytes, and AMD's
/// Zen 1 splits each 256-bit instruction in two. The costs are the same
/// bits; one `perf` profile before and one after (not alternated, on a
/// loaded Zen 1) gave this stage 26 and 23 ms on the Motorcycle pair.
pub(super) fn cost_row(
    level: Level,
    lrow: &[u64],
    reversed: &[u64],
    d: usize,
    min: i32,
    out: &mut [u8],
) {
    #[cfg(target_arch = "x86_64")]
    if level == Level::Avx2 {
        #[target_feature(enable = "popcnt")]
        fn scalar(lrow: &[u64], reversed: &[u64], d: usize, min: i32, out: &mut [u8]) {
            cost_row_body(lrow, reversed, d, min, out);
        }
        // SAFETY: `Level::Avx2` is detected only where the CPU has popcnt.
        return unsafe { scalar(lrow, reversed, d, min, out) };
    }
    cost_row_vector(level, lrow, reversed, d, min, out);
}

#[inline(always)]
fn cost_row_body(lrow: &[u64], reversed: &[u64], d: usize, min: i32, out: &mut [u8]) {
    let w = lrow.len() as i64;
    // `reversed` is the right row reversed (`census_pair`): disparity index
    // i of column x is entry w − 1 − x + min + i there, so each pixel's
    // costs are one forward run.
    for (x, px) in out.chunks_exact_mut(d).enumerate() {
        let l = lrow[x];
        // Disparity index i matches column x − min − i: inside for lo..hi.
        let first = x as i64 - i64::from(min);
        let hi = (first + 1).clamp(0, d as i64) as usize;
        let lo = ((first - w + 1).clamp(0, d as i64) as usize).min(hi);
        px[..lo].fill(OUTSIDE_COST);
        px[hi..].fill(OUTSIDE_COST);
        if hi > lo {
            let start = (w - 1 - first + lo as i64) as usize;
            let src = &reversed[start..start + (hi - lo)];
            for (c, &r) in px[lo..hi].iter_mut().zip(src) {
                *c = (l ^ r).count_ones() as u8;
            }
        }
    }
}

// The paths from above and from the left over one strip, stored in `sum`;
// those from below (and, with `sum`, from the right), bottom row first.
multiversion! {
    fn paths_down(f: &Frame<'_>, y0: usize, cost: &[u8], rows: &mut [PathRows; 3], sum: &mut [u16]) = paths_down_body;
}

multiversion! {
    fn paths_up(f: &Frame<'_>, y0: usize, cost: &[u8], rows: &mut [PathRows; 3], sum: Option<&mut [u16]>) = paths_up_body;
}

#[inline(always)]
fn paths_down_body(
    f: &Frame<'_>,
    y0: usize,
    cost: &[u8],
    rows: &mut [PathRows; 3],
    sum: &mut [u16],
) {
    paths_body::<false>(f, y0, cost, rows, Some(sum));
}

#[inline(always)]
fn paths_up_body(
    f: &Frame<'_>,
    y0: usize,
    cost: &[u8],
    rows: &mut [PathRows; 3],
    sum: Option<&mut [u16]>,
) {
    paths_body::<true>(f, y0, cost, rows, sum);
}

/// Four paths over one strip. Down (`UP = false`): rows top to bottom,
/// columns left to right, paths ↓ ↘ ↙ from the row above and → from the
/// left. Up: rows bottom to top, columns right to left, paths ↑ ↖ ↗ from the
/// row below and ← from the right. Without `sum` (the first pass) the sums
/// go to a scratch pixel and only the rows kept for the next strip matter.
#[inline(always)]
fn paths_body<const UP: bool>(
    f: &Frame<'_>,
    y0: usize,
    cost: &[u8],
    rows: &mut [PathRows; 3],
    mut sum: Option<&mut [u16]>,
) {
    let (w, h, d) = (f.w, f.h, f.d);
    let zero = zero_pixel(d);
    let mut horiz = [zero.clone(), zero.clone()];
    let mut scratch = vec![0u16; d];
    let n = cost.len() / (w * d);
    let slot = |x: usize| x * (d + 2)..(x + 1) * (d + 2);
    // A path's previous pixel `(column, P2)` in the previous row's
    // buffers, or the path's start.
    #[inline(always)]
    fn pick<'a>(
        prev: &'a [u16],
        mins: &[u16],
        at: Option<(usize, u16)>,
        zero: &'a [u16],
        p2_flat: u16,
    ) -> (&'a [u16], u16, u16) {
        let d2 = zero.len();
        match at {
            Some((cx, p2)) => (&prev[cx * d2..(cx + 1) * d2], mins[cx], p2),
            None => (zero, 0, p2_flat),
        }
    }
    for r in 0..n {
        let r = if UP { n - 1 - r } else { r };
        let y = y0 + r;
        // The row the vertical and diagonal paths come from, if inside.
        let from = if UP {
            (y + 1 < h).then_some(y + 1)
        } else {
            y.checked_sub(1)
        };
        let [vert, diag, anti] = rows;
        let mut hmin = 0u16;
        for step in 0..w {
            let x = if UP { w - 1 - step } else { step };
            let i = y * w + x;
            // Columns "behind" (where the horizontal path comes from) and
            // "ahead" along the row.
            let behind = if UP {
                (x + 1 < w).then_some(x + 1)
            } else {
                x.checked_sub(1)
            };
            let ahead = if UP {
                x.checked_sub(1)
            } else {
                (x + 1 < w).then_some(x + 1)
            };
            let c = &cost[(r * w + x) * d..][..d];
            let s = match sum.as_deref_mut() {
                Some(v) => &mut v[(r * w + x) * d..][..d],
                None => &mut scratch[..],
            };
            let at = |col: Option<usize>| match (from, col) {
                (Some(fy), Some(cx)) => Some((cx, f.p2_between(i, fy * w + cx))),
                _ => None,
            };
            let (pv, mv, qv) = pick(&vert.prev, &vert.prev_min, at(Some(x)), &zero, f.p2[0]);
            let (pd, md, qd) = pick(&diag.prev, &diag.prev_min, at(behind), &zero, f.p2[0]);
            let (pa, ma, qa) = pick(&anti.prev, &anti.prev_min, at(ahead), &zero, f.p2[0]);
            let [hp, hc] = &mut horiz;
            let (ph, mh, qh) = match behind {
                Some(bx) => (&hp[..], hmin, f.p2_between(i, y * w + bx)),
                None => (&zero[..], 0, f.p2[0]),
            };
            let (cv, cd, ca) = (
                &mut vert.cur[slot(x)],
                &mut diag.cur[slot(x)],
                &mut anti.cur[slot(x)],
            );
            let m = path_step::<4, false>(
                c,
                [pv, pd, pa, ph],
                [mv, md, ma, mh],
                f.p1,
                [qv, qd, qa, qh],
                &mut [cv, cd, ca, hc],
                s,
                f.fast,
            );
            vert.cur_min[x] = m[0];
            diag.cur_min[x] = m[1];
            anti.cur_min[x] = m[2];
            hmin = m[3];
            horiz.swap(0, 1);
        }
        for pr in rows.iter_mut() {
            pr.swap();
        }
    }
}

fn path_rows(w: usize, d: usize) -> [PathRows; 3] {
    [
        PathRows::new(w, d),
        PathRows::new(w, d),
        PathRows::new(w, d),
    ]
}

/// Aggregates every strip of `plan` and selects each row's disparities.
#[allow(clippy::too_many_arguments)]
pub(super) fn run(
    lc: &Census,
    rc: &Census,
    gray: &[u8],
    w: usize,
    h: usize,
    params: &SgmParams,
    plan: &SgmPlan,
    gate: Option<&dyn UnitGate>,
) -> Result<Selected, SgmError> {
    let d = plan.disparities;
    let min = plan.min_disparity;
    let f = Frame::new(w, h, d, params, gray);
    let strip_rows = plan.strip_rows.max(1);
    let strips: Vec<(usize, usize)> = (0..h)
        .step_by(strip_rows)
        .map(|y0| (y0, strip_rows.min(h - y0)))
        .collect();
    let mut cost = vec![0u8; strip_rows * w * d];
    let level = Level::detect();

    // First pass (several strips only): the paths from below, bottom strip
    // first, keeping their rows at the top of every strip but the first.
    let mut boundaries: Vec<Option<[PathRows; 3]>> = (0..strips.len()).map(|_| None).collect();
    if strips.len() > 1 {
        let mut rows = path_rows(w, d);
        for (s, &(y0, n)) in strips.iter().enumerate().skip(1).rev() {
            let cost = &mut cost[..n * w * d];
            costs(level, lc, rc, w, d, min, y0, cost);
            paths_up(level, &f, y0, cost, &mut rows, None);
            let mut kept = path_rows(w, d);
            for (k, r) in kept.iter_mut().zip(&rows) {
                k.copy_prev_from(r);
            }
            boundaries[s] = Some(kept);
            unit_done(gate, "aggregate")?;
        }
    }

    let mut selected = Selected::new(w, h);
    let mut sum_down = vec![0u16; strip_rows * w * d];
    let mut sum_up = vec![0u16; strip_rows * w * d];
    let mut down_rows = path_rows(w, d);
    for (s, &(y0, n)) in strips.iter().enumerate() {
        let len = n * w * d;
        let cost = &mut cost[..len];
        costs(level, lc, rc, w, d, min, y0, cost);
        let cost = &*cost;
        // The paths from below start from the next strip's kept rows.
        let mut up_rows = match boundaries.get_mut(s + 1).and_then(Option::take) {
            Some(kept) => kept,
            None => path_rows(w, d),
        };
        let (a, b) = (&mut sum_down[..len], &mut sum_up[..len]);
        rayon::join(
            || paths_down(level, &f, y0, cost, &mut down_rows, a),
            || paths_up(level, &f, y0, cost, &mut up_rows, Some(b)),
        );
        select::strip(
            level,
            cost,
            &sum_down[..len],
            &sum_up[..len],
            w,
            d,
            min,
            params,
            y0,
            &mut selected,
        );
        unit_done(gate, "aggregate")?;
    }
    Ok(selected)
}
