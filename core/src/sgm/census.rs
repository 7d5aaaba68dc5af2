//! Luminance and the 9×7 census transform.

use rayon::prelude::*;

use super::simd::{Level, multiversion};
use crate::input::ImageView;

/// Half window: 9 columns (±4) × 7 rows (±3), the centre left out: 62 bits.
const HALF_W: usize = 4;
const HALF_H: usize = 3;

/// Census bits of a window (row-major, one `u64` per pixel).
pub(super) type Census = Vec<u64>;

/// The 8-bit luminance of a view, row-major (BT.601 weights).
pub(super) fn luminance(view: ImageView<'_>) -> Vec<u8> {
    let (w, h) = (view.width, view.height);
    let mut out = vec![0u8; w * h];
    out.par_chunks_mut(w.max(1))
        .enumerate()
        .for_each(|(y, row)| {
            for (x, v) in row.iter_mut().enumerate() {
                let [r, g, b] = view.pixel(x, y);
                let l = (77 * u32::from(r) + 150 * u32::from(g) + 29 * u32::from(b) + 128) >> 8;
                *v = l.min(255) as u8;
            }
        });
    out
}

/// The census transform of a luminance image: bit set where the neighbour
/// is darker than the centre; borders replicate the edge pixels.
pub(super) fn census(gray: &[u8], w: usize, h: usize) -> Census {
    // Rows padded by replication so the inner loop has no bounds to clamp.
    let pw = w + 2 * HALF_W;
    let mut padded = vec![0u8; pw * h];
    padded.par_chunks_mut(pw).enumerate().for_each(|(y, row)| {
        let src = &gray[y * w..(y + 1) * w];
        row[..HALF_W].fill(src[0]);
        row[HALF_W..HALF_W + w].copy_from_slice(src);
        row[HALF_W + w..].fill(src[w - 1]);
    });
    let mut out = vec![0u64; w * h];
    let level = Level::detect();
    out.par_chunks_mut(w).enumerate().for_each_init(
        || vec![0u8; 8 * w],
        |planes, (y, bits)| {
            census_row(
                level,
                &gray[y * w..(y + 1) * w],
                &padded,
                y,
                h,
                planes,
                bits,
            );
        },
    );
    out
}

multiversion! {
    fn census_row(centre: &[u8], padded: &[u8], y: usize, h: usize, planes: &mut [u8], bits: &mut [u64]) = census_row_body;
}

#[inline(always)]
fn census_row_body(
    centre: &[u8],
    padded: &[u8],
    y: usize,
    h: usize,
    planes: &mut [u8],
    bits: &mut [u64],
) {
    let w = centre.len();
    let pw = w + 2 * HALF_W;
    // The 62 comparisons go to eight byte planes (eight bits each, the last
    // six), so the loops run 32 pixels to a 256-bit register instead of four;
    // the planes are packed into each pixel's word at the end. Which bit holds
    // which neighbour does not matter: both views use the same order.
    planes.fill(0);
    let mut k = 0usize;
    for dy in -(HALF_H as isize)..=HALF_H as isize {
        let sy = (y as isize + dy).clamp(0, h as isize - 1) as usize;
        let src = &padded[sy * pw..(sy + 1) * pw];
        for dx in 0..=2 * HALF_W {
            if dy == 0 && dx == HALF_W {
                continue;
            }
            let n = &src[dx..dx + w];
            let plane = &mut planes[(k / 8) * w..(k / 8 + 1) * w];
            for ((b, &c), &v) in plane.iter_mut().zip(centre).zip(n) {
                *b = (*b << 1) | u8::from(v < c);
            }
            k += 1;
        }
    }
    for (x, out) in bits.iter_mut().enumerate() {
        let mut word = 0u64;
        for j in 0..8 {
            word |= u64::from(planes[j * w + x]) << (8 * j);
        }
        *out = word;
    }
}

/// The left census, the right census with each row reversed (column `x` at
/// `w − 1 − x`, the order the costs read it in), and the left luminance
/// (for the adaptive P2).
pub(super) fn census_pair(left: ImageView<'_>, right: ImageView<'_>) -> (Census, Census, Vec<u8>) {
    let (w, h) = (left.width, left.height);
    let ((lg, lc), rc) = rayon::join(
        || {
            let g = luminance(left);
            let c = census(&g, w, h);
            (g, c)
        },
        || {
            let mut c = census(&luminance(right), w, h);
            c.par_chunks_mut(w).for_each(<[u64]>::reverse);
            c
        },
    );
    (lc, rc, lg)
}
