//! Winner-take-all on the path sums, sub-pixel refinement, uniqueness and
//! the left-right check, one row at a time.

use rayon::prelude::*;

use super::SgmParams;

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

/// The whole frame's selection: disparity (pixels, sub-pixel), the cost
/// margin `1 − best / second best` and the class of every pixel.
pub(super) struct Selected {
    pub disp: Vec<f32>,
    pub margin: Vec<f32>,
    pub class: Vec<u8>,
}

impl Selected {
    pub fn new(w: usize, h: usize) -> Self {
        Self {
            disp: vec![0.0; w * h],
            margin: vec![0.0; w * h],
            class: vec![class::MISMATCH; w * h],
        }
    }
}

/// Selects the rows `y0..` of one strip from its two path-sum volumes.
#[allow(clippy::too_many_arguments)]
pub(super) fn strip(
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
    let margin = &mut out.margin[range.clone()];
    let class = &mut out.class[range];
    disp.par_chunks_mut(w)
        .zip(margin.par_chunks_mut(w))
        .zip(class.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || Row::new(w, d),
            |scratch, (r, ((disp, margin), class))| {
                let vol = r * w * d..(r + 1) * w * d;
                scratch.select(&down[vol.clone()], &up[vol], min, params, disp, margin, class);
            },
        );
}

/// Per-thread scratch of one row.
struct Row {
    sum: Vec<u16>,
    best: Vec<u16>,
    /// Per right-image column: `(sum << 16) | d` of its best match.
    right: Vec<u32>,
}

impl Row {
    fn new(w: usize, d: usize) -> Self {
        Self {
            sum: vec![0; d],
            best: vec![0; w],
            right: vec![u32::MAX; w],
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn select(
        &mut self,
        down: &[u16],
        up: &[u16],
        min: i32,
        params: &SgmParams,
        disp: &mut [f32],
        margin: &mut [f32],
        class: &mut [u8],
    ) {
        let w = disp.len();
        let d = self.sum.len();
        self.right.fill(u32::MAX);
        let uniq = u32::from(params.uniqueness);
        for x in 0..w {
            let (a, b) = (&down[x * d..(x + 1) * d], &up[x * d..(x + 1) * d]);
            let s = &mut self.sum;
            for i in 0..d {
                s[i] = a[i].wrapping_add(b[i]);
            }
            let (mut bi, mut bs) = (0usize, u16::MAX);
            for (i, &v) in s.iter().enumerate() {
                if v < bs {
                    (bi, bs) = (i, v);
                }
            }
            // Second best away from the winner's neighbours.
            let second = s
                .iter()
                .enumerate()
                .filter(|&(i, _)| i.abs_diff(bi) > 1)
                .map(|(_, &v)| v)
                .min()
                .unwrap_or(u16::MAX);
            // The right view's best match for each of its columns.
            let first = x as i64 - i64::from(min);
            for (i, &v) in s.iter().enumerate() {
                let xr = first - i as i64;
                if (0..w as i64).contains(&xr) {
                    let key = (u32::from(v) << 16) | i as u32;
                    let slot = &mut self.right[xr as usize];
                    *slot = (*slot).min(key);
                }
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
            self.best[x] = bi as u16;
            disp[x] = min as f32 + sub;
            margin[x] = if second == u16::MAX || second == 0 {
                1.0
            } else {
                1.0 - f32::from(bs) / f32::from(second)
            };
            // Unique: every cost away from the winner beats it by `uniq` %.
            let unique = u32::from(second) * (100 - uniq) >= u32::from(bs) * 100;
            class[x] = if unique { class::VALID } else { class::MISMATCH };
        }
        let tol = i32::from(params.lr_tolerance);
        for x in 0..w {
            if class[x] != class::VALID {
                continue;
            }
            let bi = i64::from(self.best[x]);
            let xr = x as i64 - i64::from(min) - bi;
            if !(0..w as i64).contains(&xr) {
                class[x] = class::OUTSIDE;
                continue;
            }
            let dr = (self.right[xr as usize] & 0xffff) as i32;
            let bl = bi as i32;
            if (dr - bl).abs() > tol {
                class[x] = if dr > bl { class::OCCLUDED } else { class::MISMATCH };
            }
        }
    }
}
