//! After the selection: median smoothing, speckle removal, hole filling,
//! and the confidence and occlusion planes.

use rayon::prelude::*;

use super::select::{Selected, class};
use super::{SgmParams, SgmPlan};
use crate::model::OutputPlanes;

pub(super) fn finish(
    mut sel: Selected,
    w: usize,
    h: usize,
    params: &SgmParams,
    plan: &SgmPlan,
    planes: OutputPlanes<'_>,
) {
    median3(&mut sel, w, h);
    if params.speckle_size > 0 {
        remove_speckles(&mut sel, w, h, params.speckle_size, params.speckle_range);
    }
    let floor = plan.min_disparity as f32;
    if let Some(conf) = planes.confidence {
        conf.par_iter_mut()
            .zip(&sel.confidence)
            .zip(&sel.class)
            .for_each(|((c, &m), &k)| {
                *c = if k == class::VALID { m } else { 0.0 };
            });
    }
    if let Some(occ) = planes.occlusion {
        occ.par_iter_mut().zip(&sel.class).for_each(|(o, &k)| {
            *o = if matches!(k, class::OCCLUDED | class::OUTSIDE) {
                0.0
            } else {
                1.0
            };
        });
    }
    if let Some(disp) = planes.disparity {
        if params.fill {
            fill(&sel, w, h, floor, disp);
        } else {
            disp.par_iter_mut()
                .zip(&sel.disp)
                .zip(&sel.class)
                .for_each(|((o, &v), &k)| *o = if k == class::VALID { v } else { f32::NAN });
        }
    }
}

/// 3×3 median of the valid disparities around each valid pixel (the valid
/// pixel itself always counts).
fn median3(sel: &mut Selected, w: usize, h: usize) {
    let src = &sel.disp;
    let cls = &sel.class;
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut window = [0.0f32; 9];
        for (x, o) in row.iter_mut().enumerate() {
            let i = y * w + x;
            if cls[i] != class::VALID {
                *o = src[i];
                continue;
            }
            let mut n = 0;
            for yy in y.saturating_sub(1)..(y + 2).min(h) {
                for xx in x.saturating_sub(1)..(x + 2).min(w) {
                    let j = yy * w + xx;
                    if cls[j] == class::VALID {
                        window[n] = src[j];
                        n += 1;
                    }
                }
            }
            *o = if n == 9 {
                median9(&window)
            } else {
                let win = &mut window[..n];
                win.sort_unstable_by(f32::total_cmp);
                win[n / 2]
            };
        }
    });
    sel.disp = out;
}

/// The median of nine values in `f32::total_cmp` order, by a 19-exchange
/// network on order-preserving integer keys (branch-free, unlike a sort).
pub(super) fn median9(v: &[f32; 9]) -> f32 {
    // Flipping the magnitude bits of negatives makes the signed integer
    // order the total order of the floats.
    let key = |x: f32| {
        let b = x.to_bits() as i32;
        b ^ (((b >> 31) as u32) >> 1) as i32
    };
    let mut k = v.map(key);
    let mut sort2 = |a: usize, b: usize| {
        let (x, y) = (k[a], k[b]);
        k[a] = x.min(y);
        k[b] = x.max(y);
    };
    for (a, b) in [
        (1, 2),
        (4, 5),
        (7, 8),
        (0, 1),
        (3, 4),
        (6, 7),
        (1, 2),
        (4, 5),
        (7, 8),
        (0, 3),
        (5, 8),
        (4, 7),
        (3, 6),
        (1, 4),
        (2, 5),
        (4, 7),
        (4, 2),
        (6, 4),
        (4, 2),
    ] {
        sort2(a, b);
    }
    let m = k[4];
    f32::from_bits((m ^ (((m >> 31) as u32) >> 1) as i32) as u32)
}

/// Marks 4-connected regions of valid pixels (neighbours within `range`)
/// smaller than `size` as mismatches.
fn remove_speckles(sel: &mut Selected, w: usize, h: usize, size: usize, range: f32) {
    const UNSEEN: u32 = u32::MAX;
    let mut label = vec![UNSEEN; w * h];
    let mut stack = Vec::new();
    let mut region = Vec::new();
    for start in 0..w * h {
        if label[start] != UNSEEN || sel.class[start] != class::VALID {
            continue;
        }
        label[start] = start as u32;
        stack.push(start);
        region.clear();
        while let Some(i) = stack.pop() {
            region.push(i);
            let (x, y) = (i % w, i / w);
            let v = sel.disp[i];
            let mut visit = |j: usize| {
                if label[j] == UNSEEN
                    && sel.class[j] == class::VALID
                    && (sel.disp[j] - v).abs() <= range
                {
                    label[j] = start as u32;
                    stack.push(j);
                }
            };
            if x > 0 {
                visit(i - 1);
            }
            if x + 1 < w {
                visit(i + 1);
            }
            if y > 0 {
                visit(i - w);
            }
            if y + 1 < h {
                visit(i + w);
            }
        }
        if region.len() < size {
            for &i in &region {
                sel.class[i] = class::MISMATCH;
            }
        }
    }
}

/// Fills every pixel that is not valid from the nearest valid pixels along
/// eight directions: occluded ones (and those outside the right view) with
/// the second smallest of them (the background side, as in Hirschmüller's
/// SGM), mismatches with their median. Valid pixels keep their value; with
/// no valid pixel at all the frame is `floor`.
///
/// The nearest valid value along each direction comes from sweeps that keep
/// one row of state, so the cost is eight passes whatever the holes' size;
/// candidates are kept to 1/8 pixel (`u16`, 0 = none).
#[allow(clippy::needless_range_loop)] // several arrays indexed by column
fn fill(sel: &Selected, w: usize, h: usize, floor: f32, out: &mut [f32]) {
    // Each valid pixel's candidate code once (0 where it is not valid).
    let mut code = vec![0u16; w * h];
    code.par_iter_mut()
        .zip(&sel.disp)
        .zip(&sel.class)
        .for_each(|((c, &v), &k)| {
            if k == class::VALID {
                *c = (((v - floor + 1.0) * 8.0).round()).clamp(1.0, 65535.0) as u16;
            }
        });
    let valid = |i: usize| code[i] != 0;
    let enc = |i: usize| code[i];
    let mut cand = vec![[0u16; 8]; w * h];
    // Along the row, both ways.
    cand.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut last = 0u16;
        for x in 0..w {
            row[x][0] = last;
            if valid(y * w + x) {
                last = enc(y * w + x);
            }
        }
        last = 0;
        for x in (0..w).rev() {
            row[x][1] = last;
            if valid(y * w + x) {
                last = enc(y * w + x);
            }
        }
    });
    // Down the columns and diagonals, then up them: one row of state each.
    for (slot, rows) in [(2usize, false), (5, true)] {
        let mut state = [vec![0u16; w], vec![0u16; w], vec![0u16; w]];
        let mut next = state.clone();
        let order: Vec<usize> = if rows {
            (0..h).rev().collect()
        } else {
            (0..h).collect()
        };
        let mut prev_row: Option<usize> = None;
        for &y in &order {
            if let Some(py) = prev_row {
                for x in 0..w {
                    let pick = |sx: Option<usize>, st: &Vec<u16>| match sx {
                        Some(sx) if valid(py * w + sx) => enc(py * w + sx),
                        Some(sx) => st[sx],
                        None => 0,
                    };
                    next[0][x] = pick(Some(x), &state[0]);
                    next[1][x] = pick(x.checked_sub(1), &state[1]);
                    next[2][x] = pick((x + 1 < w).then_some(x + 1), &state[2]);
                }
                std::mem::swap(&mut state, &mut next);
            }
            for x in 0..w {
                let c = &mut cand[y * w + x];
                c[slot] = state[0][x];
                c[slot + 1] = state[1][x];
                c[slot + 2] = state[2][x];
            }
            prev_row = Some(y);
        }
    }
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let mut found = [0u16; 8];
        for (x, o) in row.iter_mut().enumerate() {
            let i = y * w + x;
            let k = sel.class[i];
            if k == class::VALID {
                *o = sel.disp[i];
                continue;
            }
            let mut n = 0;
            for &c in &cand[i] {
                if c != 0 {
                    found[n] = c;
                    n += 1;
                }
            }
            let f = &mut found[..n];
            f.sort_unstable();
            let pick = match n {
                0 => None,
                1 => Some(f[0]),
                _ if matches!(k, class::OCCLUDED | class::OUTSIDE) => Some(f[1]),
                _ => Some(f[n / 2]),
            };
            *o = pick.map_or(floor, |c| f32::from(c) / 8.0 - 1.0 + floor);
        }
    });
}
