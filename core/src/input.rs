//! Input pixels: borrowed 8-bit views of any stride and channel order, and
//! the network input built from them on the host. Below both the model and
//! the backends (a device backend builds the input from the same views).

use crate::image_io::RgbImage;
use crate::padding::{PaddedLayout, pad_image};

/// Why an [`ImageView`] cannot be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ViewError {
    #[error("image of {width}x{height} pixels: both sides must be at least 1")]
    Empty { width: usize, height: usize },
    #[error(
        "image buffer of {len} bytes is too short for {width}x{height} pixels with row stride {stride}"
    )]
    ShortBuffer {
        len: usize,
        width: usize,
        height: usize,
        stride: usize,
    },
}

/// Byte order of one pixel of an [`ImageView`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PixelOrder {
    /// 3 bytes: R, G, B.
    Rgb,
    /// 3 bytes: B, G, R (OpenCV's default).
    Bgr,
    /// 1 byte of luminance, used for all three channels.
    Gray,
}

impl PixelOrder {
    pub const fn bytes_per_pixel(self) -> usize {
        match self {
            PixelOrder::Rgb | PixelOrder::Bgr => 3,
            PixelOrder::Gray => 1,
        }
    }
}

/// An 8-bit image borrowed from elsewhere (a decoded file, shared memory),
/// read in place: rows `row_stride` bytes apart, pixels in `format` order.
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    pub width: usize,
    pub height: usize,
    /// Bytes from one row to the next (≥ width · bytes per pixel).
    pub row_stride: usize,
    pub format: PixelOrder,
    pub data: &'a [u8],
}

impl<'a> From<&'a RgbImage> for ImageView<'a> {
    fn from(img: &'a RgbImage) -> Self {
        Self::rgb(img.width, img.height, &img.data)
    }
}

impl<'a> ImageView<'a> {
    /// Packed RGB rows (`row_stride = 3 · width`).
    pub fn rgb(width: usize, height: usize, data: &'a [u8]) -> Self {
        Self {
            width,
            height,
            row_stride: 3 * width,
            format: PixelOrder::Rgb,
            data,
        }
    }

    /// Checks that the view's rows lie inside its data.
    pub fn check(&self) -> Result<(), ViewError> {
        if self.width == 0 || self.height == 0 {
            return Err(ViewError::Empty {
                width: self.width,
                height: self.height,
            });
        }
        let row = self.width.checked_mul(self.format.bytes_per_pixel());
        let needed = row.filter(|&r| self.row_stride >= r).and_then(|r| {
            self.row_stride
                .checked_mul(self.height - 1)
                .and_then(|v| v.checked_add(r))
        });
        match needed {
            Some(n) if n <= self.data.len() => Ok(()),
            _ => Err(ViewError::ShortBuffer {
                len: self.data.len(),
                width: self.width,
                height: self.height,
                stride: self.row_stride,
            }),
        }
    }

    /// RGB of pixel (x, y); in bounds after [`ImageView::check`].
    #[inline]
    pub(crate) fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let row = y * self.row_stride;
        match self.format {
            PixelOrder::Rgb => {
                let i = row + 3 * x;
                [self.data[i], self.data[i + 1], self.data[i + 2]]
            }
            PixelOrder::Bgr => {
                let i = row + 3 * x;
                [self.data[i + 2], self.data[i + 1], self.data[i]]
            }
            PixelOrder::Gray => {
                let v = self.data[row + x];
                [v, v, v]
            }
        }
    }
}

/// 0..255 to the network's [-1, 1].
#[inline]
pub(crate) fn normalise(v: f32) -> f32 {
    (v / 255.0 - 0.5) * 2.0
}

/// The network input `[2, 3, Hp, Wp]` of a checked pair, built on the host.
pub(crate) fn host_input(
    left: ImageView<'_>,
    right: ImageView<'_>,
    layout: &PaddedLayout,
) -> Vec<f32> {
    let mut input = host_image(left, layout);
    input.extend(host_image(right, layout));
    input
}

/// One image of the network input, `[3, Hp, Wp]`, built on the host.
pub(crate) fn host_image(view: ImageView<'_>, layout: &PaddedLayout) -> Vec<f32> {
    let mut padded = pad_image(layout, |x, y| view.pixel(x, y));
    padded.iter_mut().for_each(|v| *v = normalise(*v));
    padded
}

/// The pair's preview input: `view` downscaled by `factor` (2 or 4 in
/// practice) to `ceil(w/f) × ceil(h/f)` packed RGB pixels, each the rounded
/// mean of its `f × f` block (blocks at the right and bottom edges average
/// the pixels they have). A view that fails [`ImageView::check`] gives that
/// error.
pub fn downscale(view: ImageView<'_>, factor: usize) -> Result<RgbImage, ViewError> {
    view.check()?;
    let f = factor.max(1);
    let (w, h) = (view.width.div_ceil(f), view.height.div_ceil(f));
    let mut data = Vec::with_capacity(3 * w * h);
    for by in 0..h {
        let rows = by * f..((by + 1) * f).min(view.height);
        for bx in 0..w {
            let cols = bx * f..((bx + 1) * f).min(view.width);
            let mut sum = [0u32; 3];
            let mut n = 0u32;
            for y in rows.clone() {
                for x in cols.clone() {
                    let p = view.pixel(x, y);
                    for c in 0..3 {
                        sum[c] += u32::from(p[c]);
                    }
                    n += 1;
                }
            }
            for s in sum {
                // n ≥ 1: every block holds at least one pixel.
                data.push(((s + n / 2) / n.max(1)) as u8);
            }
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn downscale_averages_blocks_and_keeps_partial_edges() {
        // 5x3 gray ramp: value = 10·x + y.
        let data: Vec<u8> = (0..3)
            .flat_map(|y| (0..5).map(move |x| (10 * x + y) as u8))
            .collect();
        let view = ImageView {
            width: 5,
            height: 3,
            row_stride: 5,
            format: PixelOrder::Gray,
            data: &data,
        };
        let small = downscale(view, 2).unwrap();
        assert_eq!((small.width, small.height), (3, 2));
        // Block (0,0): x 0..2, y 0..2 → (0+10+1+11)/4 = 5.5 → 6 (round half up).
        assert_eq!(small.data[0..3], [6, 6, 6]);
        // Block (2,0): x 4, y 0..2 → (40+41)/2 = 40.5 → 41.
        assert_eq!(small.data[6..9], [41, 41, 41]);
        // Block (2,1): x 4, y 2 → 42.
        assert_eq!(small.data[15..18], [42, 42, 42]);
        // BGR order is read as RGB.
        let bgr = [1u8, 2, 3, 4, 5, 6];
        let v = ImageView {
            width: 2,
            height: 1,
            row_stride: 6,
            format: PixelOrder::Bgr,
            data: &bgr,
        };
        assert_eq!(downscale(v, 2).unwrap().data, [5, 4, 3]);
        let bad = ImageView {
            width: 4,
            height: 4,
            row_stride: 4,
            format: PixelOrder::Gray,
            data: &bgr,
        };
        assert!(downscale(bad, 2).is_err());
    }
}
