//! Aggregation along the paths that never look back up the frame: the two
//! horizontal ones (→ ←) and those from the row above (↓, or ↓ ↘ ↙), as
//! OpenCV's single-pass modes do. Every path a pixel needs is then complete
//! once its row is reached, so the frame streams row by row through buffers
//! of a few rows: no cost or sum volume, no strips, whatever the frame size.
//!
//! Two stages run as a pipeline, one block of [`BLOCK_ROWS`] rows apart: the
//! first computes a block's costs and horizontal paths (its rows in
//! parallel) while the second runs the paths from above over the block
//! before and selects its disparities. With one thread they run one after
//! the other; the bits are the same either way.

use super::aggregate::{Frame, PathRows, cost_row, path_step, zero_pixel};
use super::census::Census;
use super::select::{RowSelector, Selected};
use super::simd::{Level, multiversion};
use super::{SgmError, SgmParams, SgmPlan, unit_done};
use crate::network::band::UnitGate;
use rayon::prelude::*;

/// Rows per work unit told to the gate (a multiple of [`BLOCK_ROWS`]).
pub(super) const UNIT_ROWS: usize = 64;

/// Rows the first stage computes while the second drains the previous ones:
/// enough work per hand-over that the two threads seldom wait for each other.
const BLOCK_ROWS: usize = 8;
const _: () = assert!(UNIT_ROWS.is_multiple_of(BLOCK_ROWS));

/// One row's costs and the sum of its horizontal paths.
struct HorizontalRow {
    cost: Vec<u8>,
    sum: Vec<u16>,
}

impl HorizontalRow {
    fn new(w: usize, d: usize) -> Self {
        Self {
            cost: vec![0; w * d],
            sum: vec![0; w * d],
        }
    }
}

/// Bytes the streaming pass holds besides the frame-sized buffers, for `v`
/// paths from above.
pub(super) fn buffer_bytes(w: usize, d: usize, v: usize) -> u64 {
    let (w, d, v) = (w as u64, d as u64, v as u64);
    // Two blocks of rows in flight (costs u8 + sums u16) and each path from
    // above's two rows of framed u16 values and minima.
    2 * BLOCK_ROWS as u64 * (w * d * 3) + v * 2 * (w * (d + 2) * 2 + w * 2)
}

/// Told each row's path sums as soon as they are complete (the tests).
pub(super) type RowSums<'a> = &'a mut (dyn FnMut(usize, &[u16]) + Send);

/// The pass: `v` (1 or 3) paths from above. Returns the whole frame's
/// selection.
#[allow(clippy::too_many_arguments)]
pub(super) fn run(
    lc: &Census,
    rc: &Census,
    gray: &[u8],
    params: &SgmParams,
    plan: &SgmPlan,
    v: usize,
    gate: Option<&dyn UnitGate>,
    mut each_row: Option<RowSums<'_>>,
) -> Result<Selected, SgmError> {
    let (w, h, d) = (plan.width, plan.height, plan.disparities);
    let f = Frame::new(w, h, d, params, gray);
    let level = Level::detect();
    // Two blocks of rows in flight: the first stage fills one (its rows
    // are independent, so in parallel) while the second drains the other.
    let mut bufs: Vec<HorizontalRow> = (0..2 * BLOCK_ROWS)
        .map(|_| HorizontalRow::new(w, d))
        .collect();
    // The paths from above: each one's previous row and the one it writes.
    let mut vert: Vec<PathRows> = (0..v).map(|_| PathRows::new(w, d)).collect();
    let mut selector = RowSelector::new(level, w, d, plan.min_disparity, params);
    let mut selected = Selected::new(w, h);
    let blocks = h.div_ceil(BLOCK_ROWS);
    let mut rows_done = 0;
    for t in 0..=blocks {
        let (even, odd) = bufs.split_at_mut(BLOCK_ROWS);
        let (fill, done) = if t % 2 == 0 { (even, odd) } else { (odd, even) };
        let (vert, selector, selected) = (&mut vert, &mut selector, &mut selected);
        let each_row = &mut each_row;
        let f = &f;
        rayon::join(
            || {
                let y0 = t * BLOCK_ROWS;
                let n = BLOCK_ROWS.min(h.saturating_sub(y0));
                fill[..n].par_iter_mut().enumerate().for_each(|(r, buf)| {
                    let y = y0 + r;
                    let (l, r) = (&lc[y * w..(y + 1) * w], &rc[y * w..(y + 1) * w]);
                    cost_row(level, l, r, d, plan.min_disparity, &mut buf.cost);
                    horizontal(level, f, y, &buf.cost, &mut buf.sum);
                });
            },
            || {
                let Some(b) = t.checked_sub(1) else { return };
                let y0 = b * BLOCK_ROWS;
                for (r, buf) in done.iter_mut().enumerate().take(BLOCK_ROWS.min(h - y0)) {
                    let y = y0 + r;
                    from_above(level, f, y, &buf.cost, vert, &mut buf.sum);
                    if let Some(cb) = each_row.as_deref_mut() {
                        cb(y, &buf.sum);
                    }
                    selector.select(y, &buf.cost, &buf.sum, selected);
                }
            },
        );
        if t > 0 {
            rows_done = (t * BLOCK_ROWS).min(h);
            if rows_done % UNIT_ROWS == 0 || rows_done == h {
                unit_done(gate, "aggregate")?;
            }
        }
    }
    debug_assert_eq!(rows_done, h);
    Ok(selected)
}

multiversion! {
    fn horizontal(f: &Frame<'_>, y: usize, cost: &[u8], sum: &mut [u16]) = horizontal_body;
}

/// The → and ← paths of row `y`, summed into `sum`.
#[inline(always)]
fn horizontal_body(f: &Frame<'_>, y: usize, cost: &[u8], sum: &mut [u16]) {
    let (w, d) = (f.w, f.d);
    let zero = zero_pixel(d);
    let mut px = [zero.clone(), zero.clone()];
    for pass in 0..2 {
        let mut last_min = 0u16;
        for step_no in 0..w {
            let (x, behind) = if pass == 0 {
                (step_no, step_no.checked_sub(1))
            } else {
                (w - 1 - step_no, (step_no > 0).then(|| w - step_no))
            };
            let i = y * w + x;
            let [prev, cur] = &mut px;
            let (pv, mv, q) = match behind {
                Some(bx) => (&prev[..], last_min, f.p2_between(i, y * w + bx)),
                None => (&zero[..], 0, f.p2[0]),
            };
            let c = &cost[x * d..(x + 1) * d];
            let s = &mut sum[x * d..(x + 1) * d];
            let m = if pass == 0 {
                path_step::<1, false>(c, [pv], [mv], f.p1, [q], &mut [&mut cur[..]], s, f.fast)
            } else {
                path_step::<1, true>(c, [pv], [mv], f.p1, [q], &mut [&mut cur[..]], s, f.fast)
            };
            last_min = m[0];
            px.swap(0, 1);
        }
    }
}

multiversion! {
    fn from_above(f: &Frame<'_>, y: usize, cost: &[u8], rows: &mut [PathRows], sum: &mut [u16]) = from_above_body;
}

/// The paths from the row above over row `y`: ↓ alone, or ↓ ↘ ↙ (as many as
/// `rows`), added to the horizontal paths' `sum`.
#[inline(always)]
fn from_above_body(f: &Frame<'_>, y: usize, cost: &[u8], rows: &mut [PathRows], sum: &mut [u16]) {
    match rows {
        [vert] => {
            let zero = zero_pixel(f.d);
            for x in 0..f.w {
                let (pv, mv, q) = above(f, y, x, Some(x), &vert.prev, &vert.prev_min, &zero);
                let c = &cost[x * f.d..(x + 1) * f.d];
                let s = &mut sum[x * f.d..(x + 1) * f.d];
                let slot = x * (f.d + 2)..(x + 1) * (f.d + 2);
                let m = path_step::<1, true>(
                    c,
                    [pv],
                    [mv],
                    f.p1,
                    [q],
                    &mut [&mut vert.cur[slot]],
                    s,
                    f.fast,
                );
                vert.cur_min[x] = m[0];
            }
            vert.swap();
        }
        [vert, diag, anti] => {
            let zero = zero_pixel(f.d);
            for x in 0..f.w {
                let (pv, mv, qv) = above(f, y, x, Some(x), &vert.prev, &vert.prev_min, &zero);
                let (pd, md, qd) =
                    above(f, y, x, x.checked_sub(1), &diag.prev, &diag.prev_min, &zero);
                let (pa, ma, qa) = above(
                    f,
                    y,
                    x,
                    (x + 1 < f.w).then_some(x + 1),
                    &anti.prev,
                    &anti.prev_min,
                    &zero,
                );
                let c = &cost[x * f.d..(x + 1) * f.d];
                let s = &mut sum[x * f.d..(x + 1) * f.d];
                let slot = x * (f.d + 2)..(x + 1) * (f.d + 2);
                let m = path_step::<3, true>(
                    c,
                    [pv, pd, pa],
                    [mv, md, ma],
                    f.p1,
                    [qv, qd, qa],
                    &mut [
                        &mut vert.cur[slot.clone()],
                        &mut diag.cur[slot.clone()],
                        &mut anti.cur[slot],
                    ],
                    s,
                    f.fast,
                );
                vert.cur_min[x] = m[0];
                diag.cur_min[x] = m[1];
                anti.cur_min[x] = m[2];
            }
            for r in [vert, diag, anti] {
                r.swap();
            }
        }
        _ => {}
    }
}

/// A path's previous pixel in the row above — its framed values, minimum and
/// P2 — or the path's start on the first row and past the sides.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn above<'a>(
    f: &Frame<'_>,
    y: usize,
    x: usize,
    col: Option<usize>,
    prev: &'a [u16],
    prev_min: &[u16],
    zero: &'a [u16],
) -> (&'a [u16], u16, u16) {
    match (y.checked_sub(1), col) {
        (Some(py), Some(cx)) => {
            let d2 = f.d + 2;
            (
                &prev[cx * d2..(cx + 1) * d2],
                prev_min[cx],
                f.p2_between(y * f.w + x, py * f.w + cx),
            )
        }
        _ => (zero, 0, f.p2[0]),
    }
}
