//! Sizes that are not multiples of 32 (NETWORK.md §9): pad with a blurred
//! copy of the image, run, crop back.

/// Where a frame sits inside its padded, 32-aligned canvas.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PaddedLayout {
    pub width: usize,
    pub height: usize,
    pub padded_width: usize,
    pub padded_height: usize,
    /// Padding before the image (the smaller half).
    pub left: usize,
    pub top: usize,
}

impl PaddedLayout {
    pub fn new(width: usize, height: usize) -> Self {
        let padded_width = width.div_ceil(32) * 32;
        let padded_height = height.div_ceil(32) * 32;
        Self {
            width,
            height,
            padded_width,
            padded_height,
            left: (padded_width - width) / 2,
            top: (padded_height - height) / 2,
        }
    }

    pub fn is_identity(&self) -> bool {
        self.width == self.padded_width && self.height == self.padded_height
    }

    /// Crops a padded row-major plane back to the frame, into `out`
    /// (`width · height` values).
    pub fn crop_into(&self, plane: &[f32], out: &mut [f32]) {
        for (y, dst) in out
            .chunks_exact_mut(self.width)
            .take(self.height)
            .enumerate()
        {
            let row = (y + self.top) * self.padded_width + self.left;
            dst.copy_from_slice(&plane[row..row + self.width]);
        }
    }
}

/// Cells of adaptive average pooling of `len` samples into `n` cells:
/// cell i covers `floor(i·len/n) .. ceil((i+1)·len/n)`.
pub(crate) fn pool_ranges(len: usize, n: usize) -> Vec<(usize, usize)> {
    (0..n)
        .map(|i| (i * len / n, ((i + 1) * len).div_ceil(n)))
        .collect()
}

/// Bilinear taps from `n` cells to `out` samples, align_corners = false.
fn upsample_taps(n: usize, out: usize) -> Vec<(usize, usize, f32)> {
    let scale = upsample_scale(n, out);
    (0..out)
        .map(|o| {
            let src = ((o as f32 + 0.5) * scale - 0.5).max(0.0);
            let i0 = (src.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

/// The blurred border of a padded frame: adaptive average pooling of the
/// zero-padded canvas into `ny × nx` cells per channel (`[3, ny, nx]`),
/// bilinearly upsampled back to the canvas outside the frame.
#[derive(Clone, Debug, PartialEq)]
pub struct BorderCells {
    pub ny: usize,
    pub nx: usize,
    pub cells: Vec<f32>,
}

impl BorderCells {
    /// The cells of the frame `pixel(x, y) -> [r, g, b]` in `layout`.
    pub fn new(layout: &PaddedLayout, pixel: impl Fn(usize, usize) -> [u8; 3]) -> Self {
        let (wp, hp) = (layout.padded_width, layout.padded_height);
        // Cells from the *original* size; at least one per axis for tiny frames.
        let ny = (layout.height / 32).max(1);
        let nx = (layout.width / 32).max(1);
        let rows = pool_ranges(hp, ny);
        let cols = pool_ranges(wp, nx);
        let value = |c: usize, x: usize, y: usize| -> f32 {
            let (ix, iy) = (
                x as isize - layout.left as isize,
                y as isize - layout.top as isize,
            );
            if ix < 0 || iy < 0 || ix >= layout.width as isize || iy >= layout.height as isize {
                0.0
            } else {
                pixel(ix as usize, iy as usize)[c] as f32
            }
        };
        let mut cells = vec![0.0f32; 3 * ny * nx];
        for c in 0..3 {
            for (cy, &(y0, y1)) in rows.iter().enumerate() {
                for (cx, &(x0, x1)) in cols.iter().enumerate() {
                    let mut sum = 0.0f32;
                    for y in y0..y1 {
                        for x in x0..x1 {
                            sum += value(c, x, y);
                        }
                    }
                    cells[(c * ny + cy) * nx + cx] = sum / ((y1 - y0) * (x1 - x0)) as f32;
                }
            }
        }
        BorderCells { ny, nx, cells }
    }
}

/// `n / out` in f32: the scale of the bilinear taps from `n` cells to `out`
/// samples (a GPU kernel computes the same taps from it).
pub fn upsample_scale(n: usize, out: usize) -> f32 {
    n as f32 / out as f32
}

/// The padded planar image `[3, Hp, Wp]` (values 0..255) of an interleaved
/// RGB frame given by `pixel(x, y) -> [r, g, b]`.
pub fn pad_image(layout: &PaddedLayout, pixel: impl Fn(usize, usize) -> [u8; 3]) -> Vec<f32> {
    let (wp, hp) = (layout.padded_width, layout.padded_height);
    let mut out = vec![0.0f32; 3 * wp * hp];
    if !layout.is_identity() {
        let BorderCells { ny, nx, cells } = BorderCells::new(layout, &pixel);
        let ty = upsample_taps(ny, hp);
        let tx = upsample_taps(nx, wp);
        for c in 0..3 {
            let cell = |y: usize, x: usize| cells[(c * ny + y) * nx + x];
            for (y, &(y0, y1, fy)) in ty.iter().enumerate() {
                for (x, &(x0, x1, fx)) in tx.iter().enumerate() {
                    let top = cell(y0, x0) * (1.0 - fx) + cell(y0, x1) * fx;
                    let bot = cell(y1, x0) * (1.0 - fx) + cell(y1, x1) * fx;
                    out[(c * hp + y) * wp + x] = top * (1.0 - fy) + bot * fy;
                }
            }
        }
    }
    for y in 0..layout.height {
        for x in 0..layout.width {
            let p = pixel(x, y);
            for c in 0..3 {
                out[(c * hp + y + layout.top) * wp + x + layout.left] = p[c] as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_is_split_with_the_smaller_half_first() {
        let l = PaddedLayout::new(110, 75);
        assert_eq!((l.padded_width, l.padded_height), (128, 96));
        assert_eq!((l.left, l.top), (9, 10));
        let l = PaddedLayout::new(2448, 2048);
        assert_eq!(
            (l.padded_width, l.padded_height, l.left, l.top),
            (2464, 2048, 8, 0)
        );
    }

    #[test]
    fn aligned_frames_pass_through_and_crop_inverts_padding() {
        let l = PaddedLayout::new(64, 32);
        assert!(l.is_identity());
        let img = pad_image(&l, |x, y| [(x % 256) as u8, (y % 256) as u8, 7]);
        assert_eq!(img[5], 5.0);
        assert_eq!(img[64 * 32 + 64 * 3], 3.0);
        let l = PaddedLayout::new(40, 33);
        let plane: Vec<f32> = (0..l.padded_width * l.padded_height)
            .map(|i| i as f32)
            .collect();
        let mut c = vec![f32::NAN; 40 * 33];
        l.crop_into(&plane, &mut c);
        assert_eq!(c[0], (l.top * l.padded_width + l.left) as f32);
        // Last value: bottom-right pixel of the frame inside the padding.
        let last = (l.top + 32) * l.padded_width + l.left + 39;
        assert_eq!(c[40 * 33 - 1], last as f32);
    }

    #[test]
    fn pool_cells_may_overlap() {
        assert_eq!(pool_ranges(96, 2), vec![(0, 48), (48, 96)]);
        assert_eq!(pool_ranges(10, 3), vec![(0, 4), (3, 7), (6, 10)]);
    }
}
