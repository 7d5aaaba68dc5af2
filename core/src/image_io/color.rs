//! Colour-mapped previews of disparity maps (Turbo colormap).

use std::path::Path;

use super::{FloatMap, RgbImage, write_rgb_png};

/// Colours a map with the Turbo colormap: the low end of the range is dark
/// blue, the high end dark red, values outside the range are clamped to it
/// and non-finite pixels are black.
///
/// The range defaults to the min and max of the finite values; a reversed
/// `(hi, lo)` range reverses the colormap; a degenerate one (empty, equal or
/// non-finite bounds) paints every valid pixel with the middle colour.
/// Pixels missing from a map whose data is shorter than its dimensions are
/// black too.
pub fn colorize(map: &FloatMap, range: Option<(f32, f32)>) -> RgbImage {
    let (lo, hi) = range.unwrap_or_else(|| finite_range(&map.data));
    let span = hi - lo;
    let degenerate = !(span.is_finite() && span != 0.0 && lo.is_finite());
    let n = map.width.saturating_mul(map.height);
    let mut data = Vec::with_capacity(n.saturating_mul(3));
    for i in 0..n {
        match map.data.get(i) {
            Some(&v) if v.is_finite() => {
                let t = if degenerate { 0.5 } else { (v - lo) / span };
                data.extend(turbo(t));
            }
            _ => data.extend([0, 0, 0]),
        }
    }
    RgbImage {
        width: map.width,
        height: map.height,
        data,
    }
}

/// Writes [`colorize`]'s result as an 8-bit RGB PNG.
pub fn write_color(
    path: &Path,
    map: &FloatMap,
    range: Option<(f32, f32)>,
) -> Result<(), super::ImageIoError> {
    map.check()?;
    write_rgb_png(path, &colorize(map, range))
}

/// Min and max of the finite values, or NaNs when there are none.
fn finite_range(data: &[f32]) -> (f32, f32) {
    data.iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc: Option<(f32, f32)>, &v| {
            Some(acc.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))))
        })
        .unwrap_or((f32::NAN, f32::NAN))
}

/// Turbo at `t` in [0, 1] (clamped), via the degree-5 polynomial fit by
/// Ruofei Du (Google, 2019, Apache-2.0) of Anton Mikhailov's Turbo table.
fn turbo(t: f32) -> [u8; 3] {
    const R: [f32; 6] = [
        0.135_721_38,
        4.615_392_6,
        -42.660_32,
        132.131_08,
        -152.942_39,
        59.286_38,
    ];
    const G: [f32; 6] = [
        0.091_402_61,
        2.194_188_4,
        4.842_966_6,
        -14.185_033,
        4.277_298_6,
        2.829_566,
    ];
    const B: [f32; 6] = [
        0.106_673_3,
        12.641_946,
        -60.582_05,
        110.362_77,
        -89.903_11,
        27.348_25,
    ];
    let t = if t.is_nan() { 0.5 } else { t.clamp(0.0, 1.0) };
    let eval = |c: &[f32; 6]| {
        let v = c.iter().rev().fold(0.0, |acc, k| acc * t + k);
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    };
    [eval(&R), eval(&G), eval(&B)]
}

#[cfg(test)]
mod tests {
    use super::super::test_util::{data_file, scratch_dir};
    use super::super::{read_pfm, read_rgb};
    use super::*;

    #[test]
    fn ends_of_the_range_get_the_ends_of_the_colormap() {
        let map = FloatMap::new(5, 1, vec![10.0, f32::INFINITY, 20.0, f32::NAN, 15.0]).unwrap();
        let img = colorize(&map, None);
        assert_eq!((img.width, img.height), (5, 1));
        assert_eq!(img.pixel(0, 0), turbo(0.0));
        assert_eq!(img.pixel(2, 0), turbo(1.0));
        assert_eq!(img.pixel(4, 0), turbo(0.5));
        assert_eq!(img.pixel(1, 0), [0, 0, 0]);
        assert_eq!(img.pixel(3, 0), [0, 0, 0]);
        // Turbo: dark low end, blue at 0.2, green-yellow middle, red at 0.8,
        // dark red high end; neither end black, so invalid pixels stand out.
        type Check = fn([u8; 3]) -> bool;
        let checks: [(f32, Check); 5] = [
            (0.0, |[r, g, b]| r.min(g).min(b) > 0 && r.max(g).max(b) < 64),
            (0.2, |[r, _, b]| b > 200 && r < 80),
            (0.5, |[r, g, b]| g > 200 && r > 100 && b < 128),
            (0.8, |[r, g, b]| r > 200 && g < 128 && b < 64),
            (1.0, |[r, g, b]| r > 100 && g < 32 && b < 16),
        ];
        for (t, ok) in checks {
            assert!(ok(turbo(t)), "turbo({t}) = {:?}", turbo(t));
        }
    }

    #[test]
    fn given_range_clamps_and_reverses() {
        let map = FloatMap::new(4, 1, vec![-5.0, 0.0, 100.0, 1000.0]).unwrap();
        let img = colorize(&map, Some((0.0, 100.0)));
        assert_eq!(img.pixel(0, 0), turbo(0.0));
        assert_eq!(img.pixel(1, 0), turbo(0.0));
        assert_eq!(img.pixel(2, 0), turbo(1.0));
        assert_eq!(img.pixel(3, 0), turbo(1.0));
        let rev = colorize(&map, Some((100.0, 0.0)));
        assert_eq!(rev.pixel(1, 0), turbo(1.0));
        assert_eq!(rev.pixel(2, 0), turbo(0.0));
    }

    #[test]
    fn degenerate_inputs_do_not_panic() {
        let flat = FloatMap::new(2, 1, vec![3.0, 3.0]).unwrap();
        assert_eq!(colorize(&flat, None).pixel(1, 0), turbo(0.5));
        let none = FloatMap::new(2, 1, vec![f32::NAN, f32::INFINITY]).unwrap();
        assert_eq!(colorize(&none, None).data, vec![0; 6]);
        let odd = FloatMap::new(1, 1, vec![1.0]).unwrap();
        assert_eq!(
            colorize(&odd, Some((f32::NAN, 2.0))).pixel(0, 0),
            turbo(0.5)
        );
        let short = FloatMap {
            width: 2,
            height: 1,
            data: vec![1.0],
        };
        let img = colorize(&short, Some((0.0, 1.0)));
        assert_eq!(img.data, [turbo(1.0), [0, 0, 0]].concat());
    }

    #[test]
    fn writes_motorcycle_preview() {
        let gt = read_pfm(&data_file("motorcycle_disp0GT.pfm")).unwrap();
        let dir = scratch_dir("color");
        let path = dir.join("gt.png");
        write_color(&path, &gt, None).unwrap();
        let img = read_rgb(&path).unwrap();
        assert_eq!((img.width, img.height), (741, 500));
        assert_eq!(img, colorize(&gt, None));
        // Unknown top-left pixel is black; known bottom-left is coloured.
        assert_eq!(img.pixel(0, 0), [0, 0, 0]);
        assert_ne!(img.pixel(0, 499), [0, 0, 0]);
        let bad = FloatMap {
            width: 3,
            height: 3,
            data: vec![],
        };
        assert!(write_color(&dir.join("bad.png"), &bad, None).is_err());
    }
}
