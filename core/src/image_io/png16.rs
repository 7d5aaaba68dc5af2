//! Float maps as 16-bit grayscale PNG: KITTI disparities and probabilities.

use std::path::Path;

use image::{DynamicImage, ExtendedColorType};

use super::{FloatMap, ImageIoError, MEMORY, check_len, decode, decode_bytes, write_png};

/// How a float map is quantised to 16 bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Png16Kind {
    /// KITTI disparity: `round(d * 256)` clamped to `1..=65535` for a finite
    /// `d > 0`; 0 marks an invalid pixel (non-finite or `<= 0`) and reads
    /// back as `f32::INFINITY`.
    Disparity,
    /// A probability: `round(p * 65535)` clamped to `0..=65535`, NaN as 0.
    Probability,
    /// Depth in metres as millimetres (the ROS / RealSense convention):
    /// `round(z * 1000)` for a finite `z > 0` up to 65.535 m; 0 is "no
    /// depth" (none, or farther than 16 bits of millimetres hold) and reads
    /// back as 0.
    DepthMm,
}

impl Png16Kind {
    fn encode(self, v: f32) -> u16 {
        // `as` saturates; the clamps only make the intended range explicit.
        match self {
            Self::Disparity if v.is_finite() && v > 0.0 => {
                (v * 256.0).round().clamp(1.0, 65535.0) as u16
            }
            Self::Disparity => 0,
            Self::Probability if v.is_nan() => 0,
            Self::Probability => (v * 65535.0).round().clamp(0.0, 65535.0) as u16,
            Self::DepthMm if v.is_finite() && v > 0.0 => {
                let mm = (v * 1000.0).round();
                if (1.0..=65535.0).contains(&mm) {
                    mm as u16
                } else {
                    0
                }
            }
            Self::DepthMm => 0,
        }
    }

    fn decode(self, v: u16) -> f32 {
        match self {
            Self::Disparity if v == 0 => f32::INFINITY,
            Self::Disparity => f32::from(v) / 256.0,
            Self::Probability => f32::from(v) / 65535.0,
            Self::DepthMm => f32::from(v) / 1000.0,
        }
    }
}

/// Writes a map as a 16-bit grayscale PNG, quantised as `kind` says.
pub fn write_png16(path: &Path, map: &FloatMap, kind: Png16Kind) -> Result<(), ImageIoError> {
    map.check()?;
    let bytes: Vec<u8> = map
        .data
        .iter()
        .flat_map(|&v| kind.encode(v).to_ne_bytes())
        .collect();
    write_png(path, &bytes, map.width, map.height, ExtendedColorType::L16)
}

/// Reads a 16-bit grayscale image (PNG, or a 16-bit PGM) written as `kind`.
/// Other colour types are refused rather than rescaled, since an 8-bit image
/// has no meaningful KITTI decoding.
pub fn read_png16(path: &Path, kind: Png16Kind) -> Result<FloatMap, ImageIoError> {
    to_map(decode(path)?, path, kind)
}

/// [`read_png16`] on bytes in memory; errors name the path `<memory>`.
pub fn parse_png16(bytes: &[u8], kind: Png16Kind) -> Result<FloatMap, ImageIoError> {
    to_map(decode_bytes(bytes)?, Path::new(MEMORY), kind)
}

fn to_map(img: DynamicImage, path: &Path, kind: Png16Kind) -> Result<FloatMap, ImageIoError> {
    let img = match img {
        DynamicImage::ImageLuma16(img) => img,
        other => {
            return Err(ImageIoError::Decode {
                path: path.to_path_buf(),
                reason: format!("expected 16-bit grayscale, found {:?}", other.color()),
            });
        }
    };
    let (w, h) = (img.width() as usize, img.height() as usize);
    let data: Vec<f32> = img.into_raw().into_iter().map(|v| kind.decode(v)).collect();
    check_len(w, h, 1, data.len())?;
    Ok(FloatMap {
        width: w,
        height: h,
        data,
    })
}

#[cfg(test)]
mod tests {
    use super::super::test_util::scratch_dir;
    use super::*;

    fn raw_values(path: &Path) -> Vec<u16> {
        image::open(path).unwrap().into_luma16().into_raw()
    }

    #[test]
    fn disparity_round_trip_within_quantum() {
        let dir = scratch_dir("png16-disp");
        let path = dir.join("d.png");
        let valid: Vec<f32> = (0..200).map(|i| 0.01 + i as f32 * 1.237).collect();
        let mut data = valid.clone();
        data.extend([
            0.0,
            -3.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            1e-6,
            1e9,
        ]);
        let map = FloatMap::new(data.len(), 1, data).unwrap();
        write_png16(&path, &map, Png16Kind::Disparity).unwrap();
        let back = read_png16(&path, Png16Kind::Disparity).unwrap();
        assert_eq!((back.width, back.height), (map.width, 1));
        for (a, b) in valid.iter().zip(&back.data) {
            assert!((a - b).abs() <= 0.5 / 256.0 + 1e-6, "{a} -> {b}");
        }
        let tail = &back.data[valid.len()..];
        assert_eq!(
            &tail[..5],
            &[f32::INFINITY; 5],
            "invalid values read back as unknown"
        );
        // Tiny positive stays valid (1/256), huge saturates.
        assert_eq!(&tail[5..], &[1.0 / 256.0, 65535.0 / 256.0]);

        let raw = raw_values(&path);
        assert_eq!(raw[1], (1.247f32 * 256.0).round() as u16);
        assert_eq!(&raw[valid.len()..], &[0, 0, 0, 0, 0, 1, 65535]);
    }

    #[test]
    fn parse_png16_reads_bytes_like_read_png16_a_file() {
        let dir = scratch_dir("png16-bytes");
        let path = dir.join("p.png");
        let map = FloatMap::new(3, 2, vec![0.0, 0.25, 0.5, 0.75, 1.0, f32::NAN]).unwrap();
        write_png16(&path, &map, Png16Kind::Probability).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(
            parse_png16(&bytes, Png16Kind::Probability).unwrap(),
            read_png16(&path, Png16Kind::Probability).unwrap()
        );
        let err = parse_png16(&bytes[..40], Png16Kind::Disparity).unwrap_err();
        assert!(err.to_string().contains("<memory>"), "{err}");
    }

    #[test]
    fn zero_reads_as_invalid() {
        let dir = scratch_dir("png16-zero");
        let path = dir.join("kitti.png");
        let img = image::ImageBuffer::<image::Luma<u16>, _>::from_raw(3, 1, vec![0u16, 256, 65535])
            .unwrap();
        img.save(&path).unwrap();
        let map = read_png16(&path, Png16Kind::Disparity).unwrap();
        assert_eq!(map.data, vec![f32::INFINITY, 1.0, 65535.0 / 256.0]);
        let map = read_png16(&path, Png16Kind::Probability).unwrap();
        assert_eq!(map.data, vec![0.0, 256.0 / 65535.0, 1.0]);
    }

    #[test]
    fn probability_round_trip_within_quantum() {
        let dir = scratch_dir("png16-prob");
        let path = dir.join("p.png");
        let valid: Vec<f32> = (0..=100)
            .map(|i| i as f32 / 100.0)
            .chain([0.123_456_7, 0.999_99])
            .collect();
        let mut data = valid.clone();
        data.extend([f32::NAN, -0.5, 1.5, f32::INFINITY]);
        let map = FloatMap::new(data.len(), 1, data).unwrap();
        write_png16(&path, &map, Png16Kind::Probability).unwrap();
        let back = read_png16(&path, Png16Kind::Probability).unwrap();
        for (a, b) in valid.iter().zip(&back.data) {
            assert!((a - b).abs() <= 0.5 / 65535.0 + 1e-7, "{a} -> {b}");
        }
        assert_eq!(&back.data[valid.len()..], &[0.0, 0.0, 1.0, 1.0]);
        assert_eq!(raw_values(&path)[valid.len()..], [0, 0, 65535, 65535]);
    }

    #[test]
    fn two_dimensional_layout_is_preserved() {
        let dir = scratch_dir("png16-2d");
        let path = dir.join("m.png");
        let map = FloatMap::new(3, 2, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        write_png16(&path, &map, Png16Kind::Disparity).unwrap();
        assert_eq!(read_png16(&path, Png16Kind::Disparity).unwrap(), map);
    }

    #[test]
    fn refuses_8_bit_and_bad_maps() {
        let dir = scratch_dir("png16-err");
        let path = dir.join("g8.png");
        image::GrayImage::new(2, 2).save(&path).unwrap();
        let err = read_png16(&path, Png16Kind::Disparity).unwrap_err();
        assert!(
            matches!(err, ImageIoError::Decode { .. }) && err.to_string().contains("L8"),
            "{err}"
        );
        let bad = FloatMap {
            width: 2,
            height: 2,
            data: vec![1.0],
        };
        assert!(matches!(
            write_png16(&dir.join("b.png"), &bad, Png16Kind::Probability),
            Err(ImageIoError::SizeMismatch { .. })
        ));
    }
}
