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
/// pixel itself always counts). Where all nine are valid (most pixels) the
/// median comes from a sorting network run over whole rows at once; the
/// others run the same network on their valid values, padded
/// ([`median_of_first`]).
fn median3(sel: &mut Selected, w: usize, h: usize) {
    let src = &sel.disp;
    let cls = &sel.class;
    let keys: Vec<i32> = src.par_iter().map(|&v| order_key(v)).collect();
    let valid: Vec<u8> = cls
        .par_iter()
        .map(|&k| u8::from(k == class::VALID))
        .collect();
    let mut out = vec![0.0f32; w * h];
    let interior = w.saturating_sub(2);
    out.par_chunks_mut(w).enumerate().for_each_init(
        || {
            (
                std::array::from_fn::<Vec<i32>, 9, _>(|_| vec![0; interior]),
                vec![0u8; interior],
            )
        },
        |(k, count), (y, row)| {
            // Interior pixels: each window's nine keys as nine rows, the
            // network applied to whole rows, and how many of the nine are
            // valid.
            let full_rows = y >= 1 && y + 1 < h && interior > 0;
            if full_rows {
                count.fill(0);
                for r in 0..3 {
                    let line = (y + r - 1) * w;
                    for c in 0..3 {
                        k[3 * r + c].copy_from_slice(&keys[line + c..line + c + interior]);
                        for (n, &v) in count.iter_mut().zip(&valid[line + c..line + c + interior]) {
                            *n += v;
                        }
                    }
                }
                for &(a, b) in &MEDIAN9_NETWORK {
                    exchange(k, a, b);
                }
            }
            for (x, o) in row.iter_mut().enumerate() {
                let i = y * w + x;
                if cls[i] != class::VALID {
                    *o = src[i];
                    continue;
                }
                if full_rows && (1..=interior).contains(&x) && count[x - 1] == 9 {
                    *o = from_order_key(k[4][x - 1]);
                    continue;
                }
                let mut window = [0i32; 9];
                let mut n = 0;
                for yy in y.saturating_sub(1)..(y + 2).min(h) {
                    for xx in x.saturating_sub(1)..(x + 2).min(w) {
                        let j = yy * w + xx;
                        if cls[j] == class::VALID {
                            window[n] = keys[j];
                            n += 1;
                        }
                    }
                }
                *o = from_order_key(median_of_first(window, n));
            }
        },
    );
    sel.disp = out;
}

/// Row `a` becomes the smaller and row `b` the larger of the two, lane by
/// lane.
fn exchange(k: &mut [Vec<i32>; 9], a: usize, b: usize) {
    let (lo, hi) = if a < b {
        let (p, q) = k.split_at_mut(b);
        (&mut p[a], &mut q[0])
    } else {
        let (p, q) = k.split_at_mut(a);
        (&mut q[0], &mut p[b])
    };
    for (x, y) in lo.iter_mut().zip(hi.iter_mut()) {
        let (p, q) = (*x, *y);
        *x = p.min(q);
        *y = p.max(q);
    }
}

/// Paeth's 19 exchanges that leave the median of nine in position 4.
const MEDIAN9_NETWORK: [(usize, usize); 19] = [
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
];

/// An integer whose signed order is `f32::total_cmp`'s order: flipping the
/// magnitude bits of negatives.
#[inline(always)]
fn order_key(x: f32) -> i32 {
    let b = x.to_bits() as i32;
    b ^ (((b >> 31) as u32) >> 1) as i32
}

#[inline(always)]
fn from_order_key(k: i32) -> f32 {
    f32::from_bits((k ^ (((k >> 31) as u32) >> 1) as i32) as u32)
}

/// The median of nine values in `f32::total_cmp` order, by a 19-exchange
/// network on order-preserving integer keys (branch-free, unlike a sort).
#[cfg(test)]
pub(super) fn median9(v: &[f32; 9]) -> f32 {
    from_order_key(median9_keys(v.map(order_key)))
}

/// Element `n / 2` in order of the first `n` (1..=9) keys: padded below
/// and above all of them so that the network's middle is that element.
#[inline(always)]
pub(super) fn median_of_first(mut k: [i32; 9], n: usize) -> i32 {
    let n = n.clamp(1, 9);
    let below = 4 - n / 2;
    k.copy_within(0..n, below);
    k[..below].fill(i32::MIN);
    k[below + n..].fill(i32::MAX);
    median9_keys(k)
}

#[inline(always)]
fn median9_keys(mut k: [i32; 9]) -> i32 {
    for (a, b) in MEDIAN9_NETWORK {
        let (x, y) = (k[a], k[b]);
        k[a] = x.min(y);
        k[b] = x.max(y);
    }
    k[4]
}

/// Marks 4-connected regions of valid pixels (neighbours within `range`)
/// smaller than `size` as mismatches. The regions come from one raster scan
/// joining each pixel to its left and upper neighbours in a union-find
/// forest (path halving), then one pass counting each root's pixels.
fn remove_speckles(sel: &mut Selected, w: usize, h: usize, size: usize, range: f32) {
    let n = w * h;
    let mut parent: Vec<u32> = (0..n as u32).collect();
    fn root(parent: &mut [u32], mut i: u32) -> u32 {
        while parent[i as usize] != i {
            let up = parent[parent[i as usize] as usize];
            parent[i as usize] = up;
            i = up;
        }
        i
    }
    fn join(parent: &mut [u32], a: u32, b: u32) {
        let (ra, rb) = (root(parent, a), root(parent, b));
        if ra != rb {
            parent[ra.max(rb) as usize] = ra.min(rb);
        }
    }
    let valid = |i: usize| sel.class[i] == class::VALID;
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if !valid(i) {
                continue;
            }
            let v = sel.disp[i];
            if x > 0 && valid(i - 1) && (sel.disp[i - 1] - v).abs() <= range {
                join(&mut parent, i as u32, (i - 1) as u32);
            }
            if y > 0 && valid(i - w) && (sel.disp[i - w] - v).abs() <= range {
                join(&mut parent, i as u32, (i - w) as u32);
            }
        }
    }
    let mut count = vec![0u32; n];
    for i in 0..n {
        if valid(i) {
            let r = root(&mut parent, i as u32);
            parent[i] = r;
            count[r as usize] += 1;
        }
    }
    for i in 0..n {
        if sel.class[i] == class::VALID && (count[parent[i] as usize] as usize) < size {
            sel.class[i] = class::MISMATCH;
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
    // The nearest valid code along each direction, one plane per
    // direction (0 = none): along the rows both ways, then down and up the
    // columns and both diagonals, each sweep keeping one row of state.
    let mut planes: [Vec<u16>; 8] = std::array::from_fn(|_| vec![0u16; w * h]);
    let (along_rows, columns) = planes.split_at_mut(2);
    let (left, right) = along_rows.split_at_mut(1);
    left[0]
        .par_chunks_mut(w)
        .zip(right[0].par_chunks_mut(w))
        .zip(code.par_chunks(w))
        .for_each(|((l, r), c)| {
            let mut last = 0u16;
            for (o, &v) in l.iter_mut().zip(c) {
                *o = last;
                if v != 0 {
                    last = v;
                }
            }
            last = 0;
            for (o, &v) in r.iter_mut().zip(c).rev() {
                *o = last;
                if v != 0 {
                    last = v;
                }
            }
        });
    let (downs, ups) = columns.split_at_mut(3);
    let code = &code;
    rayon::join(
        || sweep_columns(code, w, h, false, downs),
        || sweep_columns(code, w, h, true, ups),
    );
    let planes = &planes;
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
            for p in planes {
                let c = p[i];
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

/// The nearest valid code straight down (`planes[0]`), down to the right
/// (from up-left, `[1]`) and down to the left (`[2]`) from each pixel's row
/// before it, or the same upwards with `up`.
fn sweep_columns(code: &[u16], w: usize, h: usize, up: bool, planes: &mut [Vec<u16>]) {
    let [vert, diag, anti] = planes else { return };
    for step in 1..h {
        let (y, py) = if up {
            (h - 1 - step, h - step)
        } else {
            (step, step - 1)
        };
        let c = &code[py * w..(py + 1) * w];
        // Where the row before has a valid pixel its code, else what that
        // pixel saw.
        let (cur, prev) = two_rows(vert, w, y, py);
        for x in 0..w {
            cur[x] = if c[x] != 0 { c[x] } else { prev[x] };
        }
        let (cur, prev) = two_rows(diag, w, y, py);
        for x in 1..w {
            cur[x] = if c[x - 1] != 0 { c[x - 1] } else { prev[x - 1] };
        }
        let (cur, prev) = two_rows(anti, w, y, py);
        for x in 0..w - 1 {
            cur[x] = if c[x + 1] != 0 { c[x + 1] } else { prev[x + 1] };
        }
    }
}

/// Row `y` of a plane to write and row `py` (another) to read.
fn two_rows(p: &mut [u16], w: usize, y: usize, py: usize) -> (&mut [u16], &[u16]) {
    if py < y {
        let (before, after) = p.split_at_mut(y * w);
        (&mut after[..w], &before[py * w..(py + 1) * w])
    } else {
        let (before, after) = p.split_at_mut(py * w);
        (&mut before[y * w..(y + 1) * w], &after[..w])
    }
}
